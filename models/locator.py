"""Where the chain's points are: attention soft-argmax over a high-resolution feature map.

Regressing pixel coordinates from a pooled Transformer token is hard to learn from a few
hundred demonstrations (a first model predicted nearly the same trash box for every layout).
The locator gives the chain head the inductive bias of keypoint networks instead: a small
convolutional stem over the label camera's current frame at full resolution, plus the
backbone's (upsampled) patch tokens of that frame for context, form a grid of keys; each
point of the chain is a query from the chain context, and its coordinates are the expectation
of the grid cell centres under the softmax of query . key (translation-equivariant, sub-cell
precise, and supervised both by the coordinates and by a cross-entropy on the cell).

The expectation is taken in a window of cells around the most likely cell (`window` cells
each side; 0: the whole grid). Over the whole grid, two plausible places (two pieces of trash
the expert might take first) average to a point between them, on neither; the window keeps
the stronger mode. On 100 unseen CleanTrash layouts the bundled chain head's first grasp
point was 4.4 px off at the 90th percentile over the whole grid and 1.8 px with a 2-cell
window (median 0.7 -> 0.5 px).
"""

from __future__ import annotations

import torch
from torch import nn


class PointLocator(nn.Module):
    """(B, 3, S, S) frame + (B, n, d) backbone patch tokens of it + (B, c) context
    -> n_points coordinates (B, n_points, 2) in [0, 1] and their logits over the grid
    (B, n_points, G*G), G = S / 4. `window`: cells each side of the most likely one that the
    coordinates' expectation covers (0: all)."""

    def __init__(self, image_size: int, channels: tuple[int, ...], d_model: int, context_dim: int, n_points: int,
                 window: int = 0, anchored: tuple[int, ...] = (), anchor_radius: int = 0):
        super().__init__()
        if window < 0 or anchor_radius < 0:
            raise ValueError(f"window and anchor_radius must be >= 0 cells, got {window} and {anchor_radius}")
        if any(not 0 < i < n_points for i in anchored):
            raise ValueError(f"anchored points must be in 1..{n_points - 1} (point 0 is the anchor), got {anchored}")
        self.image_size, self.n_points, self.d, self.window = image_size, n_points, d_model, window
        self.anchored, self.anchor_radius = tuple(anchored), anchor_radius
        c1, c2 = channels
        self.stem = nn.Sequential(
            nn.Conv2d(3, c1, 3, stride=2, padding=1), nn.GroupNorm(8, c1), nn.GELU(),
            nn.Conv2d(c1, c2, 3, stride=2, padding=1), nn.GroupNorm(8, c2), nn.GELU(),
            nn.Conv2d(c2, c2, 3, stride=1, padding=1), nn.GroupNorm(8, c2), nn.GELU(),
            nn.Conv2d(c2, d_model, 1))
        self.grid = image_size // 4
        g = self.grid
        self.pos = nn.Parameter(torch.randn(1, g * g, d_model) * 0.02)
        self.token_proj = nn.Linear(d_model, d_model)
        self.queries = nn.Linear(context_dim, n_points * d_model)
        centres = (torch.arange(g, dtype=torch.float32) + 0.5) / g
        yy, xx = torch.meshgrid(centres, centres, indexing="ij")
        self.register_buffer("cells", torch.stack([xx.flatten(), yy.flatten()], 1), persistent=False)  # (G*G, 2)

    def forward(self, frame: torch.Tensor, tokens: torch.Tensor, context: torch.Tensor,
                track: tuple[torch.Tensor, int] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """`track` = (points (B, T, 2) in [0, 1], radius [cells]): the first T points are located
        only within `radius` cells of those (each axis), as the previous decision put them (see
        `_tracked`); the returned logits are the unmasked ones."""
        s = self.image_size
        if frame.shape[-1] != s or frame.shape[-2] != s:
            frame = nn.functional.interpolate(frame, size=(s, s), mode="bilinear", align_corners=False, antialias=True)
        b, g = frame.shape[0], self.grid
        keys = self.stem(frame * 2.0 - 1.0).flatten(2).transpose(1, 2)  # (B, G*G, d)
        n = int(round(tokens.shape[1] ** 0.5))
        up = self.token_proj(tokens).transpose(1, 2).reshape(b, self.d, n, n)
        up = nn.functional.interpolate(up, size=(g, g), mode="nearest").flatten(2).transpose(1, 2)
        keys = keys + up + self.pos
        q = self.queries(context).view(b, self.n_points, self.d)
        logits = torch.einsum("bpd,bnd->bpn", q, keys) / self.d ** 0.5
        masked = logits if track is None else self._tracked(logits, *track)
        return torch.softmax(self._windowed(masked), dim=-1) @ self.cells, logits

    def _near(self, centre: torch.Tensor, cells: int) -> torch.Tensor:
        """(B, P, 1) cell indices -> (B, P, G*G) whether each cell is within `cells` of them (each axis)."""
        g = self.grid
        ij = torch.arange(g * g, device=centre.device)
        return (((ij // g) - centre // g).abs() <= cells) & (((ij % g) - centre % g).abs() <= cells)

    def _tracked(self, logits: torch.Tensor, points: torch.Tensor, radius: int) -> torch.Tensor:
        """(B, P, G*G) logits with the first T = points.shape[1] points' cells farther than `radius`
        cells (each axis) from the cells of `points` (B, T, 2) at -inf. Tracking: at run time the
        previous decision's object and grasp points say where the target is. Without it, each
        decision locates them afresh, and in closed loop they jump: between two pieces of trash
        about equally near the bin, and onto the gripper itself once it is low over the table
        (in the demonstrations the gripper is at the grasp when it closes)."""
        if radius < 0:
            raise ValueError(f"tracking radius must be >= 0 cells, got {radius}")
        t = points.shape[1]
        if not 0 < t <= logits.shape[1]:
            raise ValueError(f"tracking needs 1..{logits.shape[1]} points, got {t}")
        far = ~self._near(self.cell_index(points).unsqueeze(-1), radius)  # (B, T, G*G)
        mask = torch.zeros_like(logits, dtype=torch.bool)
        mask[:, :t] = far
        return logits.masked_fill(mask, float("-inf"))

    def _windowed(self, logits: torch.Tensor) -> torch.Tensor:
        """(B, P, G*G) logits with every cell outside the window around the argmax at -inf. With
        `anchored` points and an `anchor_radius`, those points' argmax is taken only within
        anchor_radius cells of point 0's: each point is located on its own, so with several
        pieces of trash in view the grasp could sit on one and the object on another; anchored,
        the grasp is on the object the chain names, as a chain decoded in order would be."""
        best = logits.argmax(-1, keepdim=True)  # (B, P, 1)
        if self.anchored and self.anchor_radius:
            anchored = torch.zeros(logits.shape[1], dtype=torch.bool, device=logits.device)
            anchored[list(self.anchored)] = True
            outside = anchored.view(1, -1, 1) & ~self._near(best[:, :1], self.anchor_radius)  # (B, P, G*G)
            if not self.window:  # the anchored points' expectation stays near the anchor
                return logits.masked_fill(outside, float("-inf"))
            best = logits.masked_fill(outside, float("-inf")).argmax(-1, keepdim=True)
        if not self.window:
            return logits
        return logits.masked_fill(~self._near(best, self.window), float("-inf"))

    def cell_index(self, points: torch.Tensor) -> torch.Tensor:
        """(..., 2) coordinates in [0, 1] -> the index of the grid cell holding them (clamped to
        the grid: points off the image count at its border)."""
        g = self.grid
        ij = (points.clamp(0.0, 1.0 - 1e-6) * g).long()
        return ij[..., 1] * g + ij[..., 0]
