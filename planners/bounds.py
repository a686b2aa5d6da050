"""Lower bounds of a point's distance to each static obstacle (`Obstacles`), compiled (numba) for
the batched checks (`planners.batch`): exact distances to boxes, spheres, cylinders and capsules,
an ellipsoid's bounding sphere's, and to an octree the nearest occupied voxel's centre less the
largest voxel's half diagonal."""

from __future__ import annotations

import coal
import numba
import numpy as np
import pinocchio as pin
from scipy.spatial import cKDTree

from planners.covers import transformed

#: How far an octree's nearest voxel is looked for [m]: a point with none as near is bounded by this
#: (far more than a state's certificate needs; the k-d tree stops early)
TREE_REACH = 0.25
#: The obstacle kinds the compiled kernel bounds, by their index in it
KINDS = ("box", "point", "cylinder", "capsule")


@numba.njit(cache=True, inline="always")
def _bound(k: int, kind: np.ndarray, R: np.ndarray, t: np.ndarray, size: np.ndarray, x: float, y: float, z: float
           ) -> float:  # pragma: no cover - compiled
    """A lower bound of the distance from the world point (x, y, z) to obstacle k (`Obstacles`)."""
    px, py, pz = x - t[k, 0], y - t[k, 1], z - t[k, 2]
    lx = R[k, 0, 0] * px + R[k, 0, 1] * py + R[k, 0, 2] * pz
    ly = R[k, 1, 0] * px + R[k, 1, 1] * py + R[k, 1, 2] * pz
    lz = R[k, 2, 0] * px + R[k, 2, 1] * py + R[k, 2, 2] * pz
    if kind[k] == 0:
        dx, dy, dz = max(abs(lx) - size[k, 0], 0.0), max(abs(ly) - size[k, 1], 0.0), max(abs(lz) - size[k, 2], 0.0)
        return np.sqrt(dx * dx + dy * dy + dz * dz)
    if kind[k] == 1:
        return np.sqrt(lx * lx + ly * ly + lz * lz) - size[k, 0]
    radial = np.sqrt(lx * lx + ly * ly)
    axial = max(abs(lz) - size[k, 1], 0.0)
    if kind[k] == 2:
        d = max(radial - size[k, 0], 0.0)
        return np.sqrt(d * d + axial * axial)
    return np.sqrt(radial * radial + axial * axial) - size[k, 0]


@numba.njit(cache=True)
def _points(T: np.ndarray, local: np.ndarray, first: int, n: int, out: np.ndarray) -> None:
    """out[:n] = the points local[first:first + n] moved by T (4, 4)."""
    for i in range(n):
        p = local[first + i]
        for r in range(3):
            out[i, r] = T[r, 0] * p[0] + T[r, 1] * p[1] + T[r, 2] * p[2] + T[r, 3]


@numba.njit(cache=True)
def _bounds_kernel(points, kind, R, t, size, out):  # pragma: no cover - compiled
    for p in range(points.shape[0]):
        for k in range(kind.shape[0]):
            if kind[k] >= 0:
                out[p, k] = _bound(k, kind, R, t, size, points[p, 0], points[p, 1], points[p, 2])


class Obstacles:
    """Static obstacles (coal geometries posed in the world) and lower bounds of a point's distance
    to each: `lower_bound(points (..., 3))` -> (..., K) [m] (0 inside). Primitives are bounded by
    the compiled `_bound` (kind, world -> local rotation R, origin t, size as arrays), octrees
    by a k-d tree of their voxels' centres."""

    def __init__(self, geometries: list[tuple[coal.CollisionGeometry, pin.SE3]]):
        self.n = len(geometries)
        self.kind = np.full(self.n, -1, np.int64)  # -1: an octree (self.trees)
        self.R, self.t, self.size = np.zeros((self.n, 3, 3)), np.zeros((self.n, 3)), np.zeros((self.n, 3))
        self.trees: list[tuple[int, cKDTree | None, float]] = []
        # whether `_bound` is the exact distance (an ellipsoid's is its bounding sphere's), and the diameter [m]
        self.exact, self.diameter = np.zeros(self.n, bool), np.zeros(self.n)
        for k, (g, M) in enumerate(geometries):
            self.R[k], self.t[k] = M.rotation.T, M.translation  # world -> local: local = R @ (p - t)
            if isinstance(g, coal.Box):
                self.kind[k], self.size[k] = KINDS.index("box"), g.halfSide
                self.diameter[k] = 2 * float(np.linalg.norm(g.halfSide))
            elif isinstance(g, (coal.Sphere, coal.Ellipsoid)):
                self.kind[k] = KINDS.index("point")
                self.size[k, 0] = g.radius if isinstance(g, coal.Sphere) else float(np.max(g.radii))
                self.diameter[k] = 2 * self.size[k, 0]
            elif isinstance(g, (coal.Cylinder, coal.Capsule)):
                self.kind[k] = KINDS.index("cylinder" if isinstance(g, coal.Cylinder) else "capsule")
                self.size[k, :2] = g.radius, g.halfLength
                self.diameter[k] = 2 * (float(np.hypot(g.radius, g.halfLength)) if isinstance(g, coal.Cylinder)
                                        else g.radius + g.halfLength)
            elif isinstance(g, coal.OcTree):
                boxes = np.asarray(g.toBoxes(), float).reshape(-1, 6)
                if len(boxes):
                    self.trees.append((k, cKDTree(transformed(M, boxes[:, :3])),
                                       float(np.max(boxes[:, 3])) * np.sqrt(3) / 2))
                else:
                    self.trees.append((k, None, 0.0))
            else:
                raise TypeError(f"no distance bound for an obstacle of type {type(g).__name__}")
            self.exact[k] = isinstance(g, (coal.Box, coal.Sphere, coal.Cylinder, coal.Capsule))

    def lower_bound(self, points: np.ndarray) -> np.ndarray:
        flat = np.ascontiguousarray(np.asarray(points, float).reshape(-1, 3))
        out = np.empty((len(flat), self.n))
        _bounds_kernel(flat, self.kind, self.R, self.t, self.size, out)
        for k, tree, half_diagonal in self.trees:  # nothing nearer than TREE_REACH: TREE_REACH bounds it
            out[:, k] = np.inf if tree is None else \
                np.minimum(tree.query(flat, distance_upper_bound=TREE_REACH)[0], TREE_REACH) - half_diagonal
        return out.reshape(np.shape(points)[:-1] + (self.n,))
