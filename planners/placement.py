"""Free placements: which candidate positions leave an object clear of the scene (coal)."""

from __future__ import annotations

from typing import Sequence

import coal
import numpy as np

from planners.collision import least
from planners.shapes import Shape


#: Placements are tested this far above the resting height, so resting on the floor is not a collision [m].
PLACEMENT_LIFT = 0.002


def _transform(T: np.ndarray) -> coal.Transform3s:
    return coal.Transform3s(T[:3, :3], T[:3, 3])


def placement_clearance(candidates: np.ndarray, object_shapes: Sequence[Shape], reference: np.ndarray,
                        obstacles: Sequence[Shape]) -> np.ndarray:
    """Distance [m] from the object (its shapes, translated so that `reference` (3,) lands on each
    candidate (N, 3)) to the nearest obstacle shape; negative: penetration; inf: no obstacles."""
    pts = np.atleast_2d(np.asarray(candidates, float))
    if not object_shapes:
        raise ValueError("placement_clearance needs the object's shapes")
    ref = np.asarray(reference, float)
    obj = [(s.coal_geometry(), s.T_world_shape, s.bounding_radius) for s in object_shapes]
    obs = [(s.coal_geometry(), _transform(s.T_world_shape)) for s in obstacles]
    centres = np.array([s.T_world_shape[:3, 3] for s in obstacles]).reshape(-1, 3)
    radii = np.array([s.bounding_radius for s in obstacles])
    req, out = coal.DistanceRequest(), np.full(len(pts), np.inf)
    for i, p in enumerate(pts):
        for g, T, r in obj:
            T_moved = T.copy()
            T_moved[:3, 3] += p - ref
            tf = _transform(T_moved)
            # coal asked only where the bounding spheres' distance could still beat the nearest so far
            bound = np.linalg.norm(centres - T_moved[:3, 3], axis=1) - radii - r
            out[i] = min(out[i], least(bound, lambda k: (coal.distance(g, tf, *obs[k], req, coal.DistanceResult()),
                                                         None))[0])
    return out


def free_placements(candidates: np.ndarray, object_shapes: Sequence[Shape], reference: np.ndarray,
                    obstacles: Sequence[Shape], *, margin: float = 0.0) -> np.ndarray:
    """(N,) bool: the object placed at each candidate keeps more than `margin` [m] from every obstacle."""
    return placement_clearance(candidates, object_shapes, reference, obstacles) > margin
