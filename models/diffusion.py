"""The diffusion action head: a FiLM-conditioned 1D U-Net over action chunks (Diffusion Policy
style), a DDPM noise schedule for training and DDIM sampling in a few steps at inference."""

from __future__ import annotations

import math

import torch
from torch import nn

from models import unet_compiled


def cosine_alphas_cumprod(steps: int) -> torch.Tensor:
    """alpha_bar_t, t = 0..steps-1 (Nichol & Dhariwal's cosine schedule)."""
    s = 0.008
    t = torch.linspace(0, steps, steps + 1, dtype=torch.float64) / steps
    f = torch.cos((t + s) / (1 + s) * math.pi / 2) ** 2
    ab = f / f[0]
    betas = (1 - ab[1:] / ab[:-1]).clamp(max=0.999)
    return torch.cumprod(1 - betas, 0).float()


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """(B,) integer steps -> (B, dim) sinusoidal embedding."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None]
    return torch.cat([args.sin(), args.cos()], dim=1)


class FiLMResBlock(nn.Module):
    """Conv1d residual block whose features are scaled and shifted by the condition (FiLM)."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int):
        super().__init__()
        self.conv1 = nn.Sequential(nn.Conv1d(c_in, c_out, 3, padding=1), nn.GroupNorm(8, c_out), nn.Mish())
        self.conv2 = nn.Sequential(nn.Conv1d(c_out, c_out, 3, padding=1), nn.GroupNorm(8, c_out), nn.Mish())
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.conv1(x)
        scale, shift = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = h * (1 + scale) + shift
        return self.conv2(h) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """(B, H, A) noisy actions, (B,) steps, (B, C) condition -> (B, H, A) predicted noise."""

    def __init__(self, action_dim: int, cond_dim: int, channels: tuple[int, ...] = (128, 256)):
        super().__init__()
        t_dim = channels[0]
        self.t_mlp = nn.Sequential(nn.Linear(t_dim, 4 * t_dim), nn.Mish(), nn.Linear(4 * t_dim, t_dim))
        self.t_dim = t_dim
        c_dim = cond_dim + t_dim
        self.down = nn.ModuleList()
        c_prev = action_dim
        for c in channels:
            self.down.append(FiLMResBlock(c_prev, c, c_dim))
            c_prev = c
        self.mid = FiLMResBlock(c_prev, c_prev, c_dim)
        self.up = nn.ModuleList()
        for c in reversed(channels[:-1]):
            self.up.append(FiLMResBlock(c_prev + c, c, c_dim))
            c_prev = c
        self.out = nn.Conv1d(c_prev, action_dim, 1)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        c = torch.cat([cond, self.t_mlp(timestep_embedding(t, self.t_dim))], dim=1)
        h = x.transpose(1, 2)
        skips = []
        for blk in self.down:
            h = blk(h, c)
            skips.append(h)
        h = self.mid(h, c)
        for blk, s in zip(self.up, reversed(skips[:-1])):
            h = blk(torch.cat([h, s], dim=1), c)
        return self.out(h).transpose(1, 2)


class DiffusionHead(nn.Module):
    """Trains by predicting the noise added to action chunks; samples with DDIM."""

    def __init__(self, action_dim: int, horizon: int, cond_dim: int, steps: int, inference_steps: int,
                 channels: tuple[int, ...]):
        super().__init__()
        self.action_dim, self.horizon, self.steps, self.inference_steps = action_dim, horizon, steps, inference_steps
        self.net = ConditionalUnet1D(action_dim, cond_dim, channels)
        self.register_buffer("alphas_cumprod", cosine_alphas_cumprod(steps), persistent=False)

    def loss(self, actions: torch.Tensor, cond: torch.Tensor, generator: torch.Generator | None = None,
             rows: tuple[int, int, int] | None = None) -> torch.Tensor:
        """DDPM loss: actions (B, H, A) in [-1, 1], cond (B, C). `rows` = (start, stop, total): these
        B rows are rows start..stop of a batch of `total` (one process's share under DDP), and take
        the timesteps and noise that batch's rows draw, so the processes together draw what one would."""
        b = actions.shape[0]
        start, stop, total = rows if rows is not None else (0, b, b)
        if stop - start != b:
            raise ValueError(f"rows {start}..{stop} do not match the {b} actions")
        t = torch.randint(0, self.steps, (total,), generator=generator)[start:stop]
        noise = torch.randn((total, *actions.shape[1:]), generator=generator)[start:stop]
        ab = self.alphas_cumprod[t].view(b, 1, 1)
        noisy = ab.sqrt() * actions + (1 - ab).sqrt() * noise
        return nn.functional.mse_loss(self.net(noisy, t, cond), noise)

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, generator: torch.Generator | None = None, steps: int | None = None,
               compiled: bool = True) -> torch.Tensor:
        """DDIM (eta = 0) from noise in `steps` steps (default `inference_steps`): (B, C) -> (B, H, A)
        in [-1, 1]. `compiled`: the U-Net by `models.unet_compiled` (the same function to float32
        rounding, about 3x faster), else by its torch modules."""
        x = torch.randn((cond.shape[0], self.horizon, self.action_dim), generator=generator)
        return self.denoise(x, cond, steps, compiled)

    def denoise(self, x: torch.Tensor, cond: torch.Tensor, steps: int | None = None,
                compiled: bool = False) -> torch.Tensor:
        """DDIM (eta = 0) from the noise x (B, H, A) under cond (B, C) in `steps` steps (default
        `inference_steps`): the chunks (B, H, A) in [-1, 1], the noise's deterministic image. On the
        torch modules (not `compiled`) it is differentiable: `train --stage distill` trains a head's
        few steps to give what a teacher's many give from the same noise."""
        steps = self.inference_steps if steps is None else steps
        if not 1 <= steps <= self.steps:
            raise ValueError(f"DDIM steps must be in 1..{self.steps}, got {steps}")
        b = cond.shape[0]
        ts = torch.linspace(self.steps - 1, 0, steps).round().long()
        if compiled:
            packed = unet_compiled.pack(self.net)
            by_cond, by_step = unet_compiled.film_terms(self.net, cond,
                                                        self.net.t_mlp(timestep_embedding(ts, self.net.t_dim)))
        for i, t in enumerate(ts):
            ab = self.alphas_cumprod[t]
            if compiled:
                eps = torch.from_numpy(unet_compiled.forward(packed, x.numpy(), by_cond, by_step, i))
            else:
                eps = self.net(x, t.repeat(b), cond)
            x0 = ((x - (1 - ab).sqrt() * eps) / ab.sqrt()).clamp(-1.0, 1.0)
            ab_prev = self.alphas_cumprod[ts[i + 1]] if i + 1 < len(ts) else torch.tensor(1.0)
            x = ab_prev.sqrt() * x0 + (1 - ab_prev).sqrt() * eps
        return x
