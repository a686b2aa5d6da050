"""A small Vision Transformer trained from scratch: images -> patch tokens."""

from __future__ import annotations

import torch
from torch import nn


class PatchEncoder(nn.Module):
    """(B, 3, S, S) in [0, 1] -> (B, (S / p)^2, d) patch tokens (ViT: conv patchify + learned
    positions + Transformer encoder layers)."""

    def __init__(self, image_size: int, patch_size: int, d_model: int, n_layers: int, n_heads: int,
                 dropout: float = 0.0):
        super().__init__()
        self.image_size = image_size
        self.patchify = nn.Conv2d(3, d_model, kernel_size=patch_size, stride=patch_size)
        n = (image_size // patch_size) ** 2
        self.pos = nn.Parameter(torch.randn(1, n, d_model) * 0.02)
        layer = nn.TransformerEncoderLayer(d_model, n_heads, 4 * d_model, dropout, batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False) if n_layers else nn.Identity()
        self.norm = nn.LayerNorm(d_model)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.shape[-1] != self.image_size or images.shape[-2] != self.image_size:
            images = nn.functional.interpolate(images, size=(self.image_size, self.image_size), mode="bilinear",
                                               align_corners=False, antialias=True)
        x = self.patchify(images * 2.0 - 1.0).flatten(2).transpose(1, 2) + self.pos
        return self.norm(self.encoder(x))
