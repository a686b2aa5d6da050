"""Affordance labels computed from the simulator, with the meaning of the paper's labelling.

The paper labels real videos with GPT-4o, Grounding DINO + SAM (object boxes),
RoboPoint + clustering (placement points) and CoTracker (the gripper's path). In
simulation each is exact:

- object: the box of the target's mask in the segmentation render (clipped to the
  image); a fully hidden object has no box, and the step says so;
- grasp: the expert's grasp (TCP and both finger pads when the fingers closed), projected;
- spatial: free placements sampled in the target region, rejected when the object
  would collide (coal), clustered (k-means) with small clusters dropped as outliers,
  each cluster represented by its most central member (so every point is free);
- movement: the gripper's recorded future path over a fixed horizon, projected and
  resampled by arc length to a fixed number of points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coa_hybrid.errors import ConfigError
from coa_hybrid.tasks.base import PlacementRegion
from planners.placement import PLACEMENT_LIFT, free_placements
from planners.shapes import Shape


@dataclass(frozen=True)
class LabelConfig:
    """n_movement: points of the movement polyline; horizon: how far ahead it looks [s];
    n_spatial: clusters of placement points; spatial_samples: candidates drawn;
    outlier_share: clusters with fewer than this share of the free candidates are dropped;
    min_box_pixels: smaller masks count as hidden; box_supersample: the segmentation render for
    object boxes is this many times the image resolution (sub-pixel boxes)."""

    n_movement: int = 8
    horizon: float = 2.0
    n_spatial: int = 3
    spatial_samples: int = 150
    outlier_share: float = 0.1
    min_box_pixels: int = 4
    box_supersample: int = 2

    def __post_init__(self) -> None:
        if self.n_movement < 2 or self.n_spatial < 1 or self.spatial_samples < self.n_spatial:
            raise ConfigError("need n_movement >= 2, n_spatial >= 1, spatial_samples >= n_spatial")
        if self.horizon <= 0 or not 0 <= self.outlier_share < 1 or self.box_supersample < 1:
            raise ConfigError("need horizon > 0 s, 0 <= outlier_share < 1 and box_supersample >= 1")


def mask_box(seg: np.ndarray, index: int, *, min_pixels: int = 1) -> tuple[float, float, float, float] | None:
    """Box (x0, y0, x1, y1) [px] around the pixels of `seg` (H, W) equal to `index`, pixel edges
    included (a one-pixel mask is 1 x 1); None when fewer than `min_pixels` are visible."""
    ys, xs = np.nonzero(seg == index)
    if len(xs) < min_pixels:
        return None
    return (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))


def kmeans_medoids(points: np.ndarray, k: int, *, iterations: int = 30, outlier_share: float = 0.0) -> np.ndarray:
    """Cluster points (N, d) with k-means (deterministic farthest-point initialisation); drop
    clusters holding less than `outlier_share` of the points; return each kept cluster's member
    nearest its mean, largest cluster first."""
    pts = np.asarray(points, float)
    if len(pts) == 0:
        return pts.reshape(0, pts.shape[1] if pts.ndim == 2 else 3)
    k = min(k, len(pts))
    centres = [pts[np.argmin(np.linalg.norm(pts - pts.mean(0), axis=1))]]
    while len(centres) < k:
        d = np.min(np.linalg.norm(pts[:, None] - np.array(centres)[None], axis=2), axis=1)
        centres.append(pts[int(np.argmax(d))])
    c = np.array(centres)
    for _ in range(iterations):
        assign = np.argmin(np.linalg.norm(pts[:, None] - c[None], axis=2), axis=1)
        new = np.array([pts[assign == j].mean(0) if np.any(assign == j) else c[j] for j in range(k)])
        if np.allclose(new, c):
            break
        c = new
    assign = np.argmin(np.linalg.norm(pts[:, None] - c[None], axis=2), axis=1)
    out = []
    for j in sorted(range(k), key=lambda j: -np.sum(assign == j)):
        members = pts[assign == j]
        if len(members) == 0 or len(members) < outlier_share * len(pts):
            continue
        out.append(members[np.argmin(np.linalg.norm(members - c[j], axis=1))])
    return np.array(out)




def spatial_points(region: PlacementRegion, object_shapes: list[Shape], reference: np.ndarray,
                   obstacles: list[Shape], cfg: LabelConfig, rng: np.random.Generator) -> np.ndarray:
    """Free placement points (k, 3) [m] in `region` for the object made of `object_shapes`
    whose centre is `reference` (3,); for a region where the object works rather than rests
    (`region.free` false: a nail's head, a peg) the region's points, unchecked."""
    cx, cy = region.centre_xy
    hx, hy = region.half_xy
    cand = np.column_stack([rng.uniform(cx - hx, cx + hx, cfg.spatial_samples),
                            rng.uniform(cy - hy, cy + hy, cfg.spatial_samples),
                            np.full(cfg.spatial_samples, region.z + (PLACEMENT_LIFT if region.free else 0.0))])
    free = cand[free_placements(cand, object_shapes, reference, obstacles)] if region.free else cand
    return kmeans_medoids(free, cfg.n_spatial, outlier_share=cfg.outlier_share)
