"""Depth sensor noise for the cell's cameras (`--depth-noise`): a stated model of a
structured-light camera (Intel RealSense D400-like), seeded per episode.

- axial noise: Gaussian, standard deviation AXIAL * z^2 [m] at depth z [m] (2 mm at 1 m);
- dropout: a share DROPOUT of pixels returns no depth (0), in holes of HOLE pixels across;
- flying pixels: where neighbouring depths differ by more than EDGE [m], a pixel takes a depth
  between the two with probability FLYING (the sensor mixes foreground and background).
"""

from __future__ import annotations

import numpy as np

DEPTH_NOISES = ("none", "realsense")
AXIAL = 0.002  # [1/m]
DROPOUT = 0.02
HOLE = 2
EDGE = 0.05  # [m]
FLYING = 0.5
#: numpy seeds [episode seed, salt] of the noise's random stream
DEPTH_NOISE_SALT = 0xDE9


class DepthNoise:
    """Applies the model to each depth image, in the order they are taken."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng([int(seed), DEPTH_NOISE_SALT])

    def __call__(self, depth: np.ndarray) -> np.ndarray:
        clean = np.asarray(depth, np.float64)
        d = clean.copy()
        h, w = d.shape
        # flying pixels: at a true depth step to the right or below, mix the two sides
        for axis in (0, 1):
            near = np.roll(clean, -1, axis=axis)
            step = np.abs(near - clean) > EDGE
            if axis == 0:
                step[-1, :] = False
            else:
                step[:, -1] = False
            fly = step & (self.rng.random((h, w)) < FLYING)
            mix = self.rng.random(int(fly.sum()))
            d[fly] = clean[fly] + mix * (near[fly] - clean[fly])
        valid = d > 0
        d[valid] += self.rng.normal(0.0, 1.0, int(valid.sum())) * AXIAL * d[valid] ** 2
        # dropout in small holes
        seeds = self.rng.random((h, w)) < DROPOUT / HOLE ** 2
        holes = np.zeros((h, w), bool)
        for dy in range(HOLE):
            for dx in range(HOLE):
                holes |= np.roll(np.roll(seeds, dy, axis=0), dx, axis=1)
        d[holes] = 0.0
        return np.maximum(d, 0.0).astype(np.float32)
