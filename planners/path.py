"""Joint-space paths: dense interpolation and the dense re-check of a path against the world."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planners.collision import CollisionQuery, CollisionWorld

#: The resolution every final path is re-checked at [rad], whatever the planner used.
CHECK_RESOLUTION = 0.005


def densify(path: np.ndarray, resolution: float) -> np.ndarray:
    """Insert states so that no joint moves more than `resolution` [rad] between neighbours.

    path: (k, n) -> (m, n), keeping every original waypoint."""
    path = np.asarray(path, float)
    if path.ndim != 2 or len(path) == 0:
        raise ValueError(f"path must have shape (k, n) with k >= 1, got {path.shape}")
    if resolution <= 0:
        raise ValueError(f"resolution must be > 0 [rad], got {resolution}")
    if len(path) == 1:
        return path.copy()
    a, d = path[:-1], np.diff(path, axis=0)
    n = np.maximum(1, np.ceil(np.max(np.abs(d), axis=1) / resolution)).astype(int)  # states each segment adds
    seg = np.repeat(np.arange(len(n)), n)
    k = np.arange(len(seg)) - np.repeat(np.cumsum(n) - n, n) + 1  # 1..n within each segment
    t = (k / n[seg])[:, None]
    return np.vstack([path[:1], a[seg] + t * d[seg]])


def resample_polyline(points: np.ndarray, m: int) -> np.ndarray:
    """m points (m, d) evenly spaced by arc length along the polyline points (N, d)."""
    pts = np.asarray(points, float)
    if len(pts) == 1:
        return np.repeat(pts, m, axis=0)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] < 1e-12:
        return np.repeat(pts[:1], m, axis=0)
    t = np.linspace(0.0, s[-1], m)
    return np.column_stack([np.interp(t, s, pts[:, k]) for k in range(pts.shape[1])])


def interpolate_chunk(q0: np.ndarray, targets: np.ndarray, steps: int) -> np.ndarray:
    """The commands (k * steps, n) of a chunk of targets (k, >= n) from q0 (n,): each target reached
    linearly over `steps` control steps."""
    prev, out, n = q0, [], len(q0)
    for row in targets:
        out += [prev + (row[:n] - prev) * (k / steps) for k in range(1, steps + 1)]
        prev = row[:n]
    return np.array(out)


def path_length(path: np.ndarray) -> float:
    """Joint-space length [rad] of a path (k, n)."""
    return float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))


@dataclass(frozen=True)
class PathCheck:
    """Result of re-checking a path densely.

    ok: every interpolated state is valid; states_checked: how many; resolution [rad];
    min_clearance [m] and the pair achieving it; first_invalid: index into the densified
    path of the first invalid state (-1 if none); largest_step [rad] between checked states."""

    ok: bool
    states_checked: int
    resolution: float
    min_clearance: float
    closest_pair: tuple[str, str]
    first_invalid: int
    largest_step: float


def check_path(
    world: CollisionWorld,
    path: np.ndarray,
    query: CollisionQuery = CollisionQuery(),
    *,
    resolution: float = CHECK_RESOLUTION,
    clearance_every: int | None = 4,
) -> PathCheck:
    """Re-check `path` (k, 7) at `resolution`, computing clearance on every `clearance_every`-th
    state and on the first and last (None: on those two only; 0: on none, min_clearance nan, for
    callers that only ask whether the path is free: a distance query to a point-cloud octree costs
    ~2 ms)."""
    dense = densify(path, resolution)
    first_invalid = world.first_invalid(dense, query)  # batched, the same verdicts as is_valid
    every = len(dense) if clearance_every is None else max(1, clearance_every)
    idx = [] if clearance_every == 0 else sorted(set(range(0, len(dense), every)) | {len(dense) - 1})
    best, pair = (float("nan"), ("", "")) if clearance_every == 0 else world.min_clearance(dense[idx], query)[:2]
    step = float(np.max(np.abs(np.diff(dense, axis=0)))) if len(dense) > 1 else 0.0
    n_checked = len(dense) if first_invalid < 0 else first_invalid + 1
    return PathCheck(first_invalid < 0, n_checked, resolution, best, pair, first_invalid, step)
