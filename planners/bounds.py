"""Lower bounds of a point's distance to each static obstacle (`Obstacles`), compiled (numba) for
the batched checks (`planners.batch`): exact distances to boxes, spheres, cylinders and capsules,
an ellipsoid's bounding sphere's, and to an octree the nearest occupied voxel's centre less the
largest voxel's half diagonal; and from a convex hull of points (a link mesh's vertices) to a
primitive, by GJK (`_hull_gap`)."""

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


#: The GJK iterations `_hull_gap` takes at most, and the gap [m] between its upper and lower bounds
#: of the distance at which it stops
GJK_ITERATIONS, GJK_GAP = 32, 1e-6


@numba.njit(cache=True)
def _obstacle_support(k, kind, R, t, size, dx, dy, dz, out):  # pragma: no cover - compiled
    """out (3,) = a point of obstacle k furthest along the world direction (dx, dy, dz)."""
    lx = R[k, 0, 0] * dx + R[k, 0, 1] * dy + R[k, 0, 2] * dz
    ly = R[k, 1, 0] * dx + R[k, 1, 1] * dy + R[k, 1, 2] * dz
    lz = R[k, 2, 0] * dx + R[k, 2, 1] * dy + R[k, 2, 2] * dz
    sx = sy = sz = 0.0
    if kind[k] == 0:
        sx = size[k, 0] if lx >= 0 else -size[k, 0]
        sy = size[k, 1] if ly >= 0 else -size[k, 1]
        sz = size[k, 2] if lz >= 0 else -size[k, 2]
    elif kind[k] == 2:
        radial = np.sqrt(lx * lx + ly * ly)
        if radial > 0:
            sx, sy = size[k, 0] * lx / radial, size[k, 0] * ly / radial
        sz = size[k, 1] if lz >= 0 else -size[k, 1]
    else:  # a ball about the centre (kind 1) or about the axis' segment (a capsule, 3)
        norm = np.sqrt(lx * lx + ly * ly + lz * lz)
        if norm > 0:
            sx, sy, sz = size[k, 0] * lx / norm, size[k, 0] * ly / norm, size[k, 0] * lz / norm
        if kind[k] == 3:
            sz += size[k, 1] if lz >= 0 else -size[k, 1]
    for r in range(3):  # local -> world: R is world -> local
        out[r] = R[k, 0, r] * sx + R[k, 1, r] * sy + R[k, 2, r] * sz + t[k, r]


@numba.njit(cache=True)
def _hull_support(T, verts, first, n, dx, dy, dz, out):  # pragma: no cover - compiled
    """out (3,) = the point of verts[first:first + n] moved by T (4, 4) furthest along (dx, dy, dz)."""
    lx = T[0, 0] * dx + T[1, 0] * dy + T[2, 0] * dz
    ly = T[0, 1] * dx + T[1, 1] * dy + T[2, 1] * dz
    lz = T[0, 2] * dx + T[1, 2] * dy + T[2, 2] * dz
    best, arg = -np.inf, first
    for i in range(first, first + n):
        d = verts[i, 0] * lx + verts[i, 1] * ly + verts[i, 2] * lz
        if d > best:
            best, arg = d, i
    p = verts[arg]
    for r in range(3):
        out[r] = T[r, 0] * p[0] + T[r, 1] * p[1] + T[r, 2] * p[2] + T[r, 3]


@numba.njit(cache=True)
def _nearest_on_simplex(P, m, v, G, rhs, mu, x):  # pragma: no cover - compiled
    """The point of the simplex P[:m] (m <= 4 points) nearest the origin into v (3,); P keeps only
    the points of the face it lies on; their count. Every face is tried (affine projection, kept
    when its barycentric coordinates are >= 0). G (3, 3), rhs, mu, x (3,): work arrays."""
    best, keep = np.inf, 1
    idx = np.empty(4, np.int64)
    for mask in range(1, 1 << m):
        s = 0
        for i in range(m):
            if mask & (1 << i):
                idx[s] = i
                s += 1
        q0 = P[idx[0]]
        for a in range(s - 1):
            pa = P[idx[a + 1]]
            rhs[a] = -((pa[0] - q0[0]) * q0[0] + (pa[1] - q0[1]) * q0[1] + (pa[2] - q0[2]) * q0[2])
            for c in range(s - 1):
                pc = P[idx[c + 1]]
                G[a, c] = (pa[0] - q0[0]) * (pc[0] - q0[0]) + (pa[1] - q0[1]) * (pc[1] - q0[1]) \
                    + (pa[2] - q0[2]) * (pc[2] - q0[2])
        if not _solve(G, rhs, s - 1, mu):
            continue
        lam0, ok = 1.0, True
        for a in range(s - 1):
            lam0 -= mu[a]
            if mu[a] < -1e-12:
                ok = False
        if not ok or lam0 < -1e-12:
            continue
        for r in range(3):
            x[r] = q0[r]
            for a in range(s - 1):
                x[r] += mu[a] * (P[idx[a + 1], r] - q0[r])
        d = x[0] * x[0] + x[1] * x[1] + x[2] * x[2]
        if d < best:
            best, keep = d, mask
            v[:] = x
    count = 0
    for i in range(m):
        if keep & (1 << i):
            P[count] = P[i]
            count += 1
    return count


@numba.njit(cache=True)
def _solve(G, rhs, n, mu):  # pragma: no cover - compiled
    """mu[:n] solving G[:n, :n] mu = rhs[:n] in place (Gaussian elimination, partial pivoting: G
    and rhs are overwritten); False when G is singular to working precision."""
    scale = 1e-300
    for i in range(n):
        scale = max(scale, abs(G[i, i]))
    for c in range(n):
        piv = c
        for r in range(c + 1, n):
            if abs(G[r, c]) > abs(G[piv, c]):
                piv = r
        if abs(G[piv, c]) <= 1e-14 * scale:
            return False
        for j in range(n):
            G[c, j], G[piv, j] = G[piv, j], G[c, j]
        rhs[c], rhs[piv] = rhs[piv], rhs[c]
        for r in range(c + 1, n):
            f = G[r, c] / G[c, c]
            for j in range(c, n):
                G[r, j] -= f * G[c, j]
            rhs[r] -= f * rhs[c]
    for r in range(n - 1, -1, -1):
        acc = rhs[r]
        for j in range(r + 1, n):
            acc -= G[r, j] * mu[j]
        mu[r] = acc / G[r, r]
    return True


@numba.njit(cache=True)
def _hull_gap(T, verts, first, n, k, kind, R, t, size):  # pragma: no cover - compiled
    """A lower bound [m] of the distance between the convex hull of the points verts[first:first
    + n] moved by T (4, 4) and obstacle k (0 where they meet): GJK on their Minkowski difference,
    each iterate's direction u giving the bound min over the difference of u . x (the hull's
    least extent along u less the obstacle's greatest; valid for any u, so the bound rests on the
    support points alone), stopped once the iterate's norm (an upper bound) is within GJK_GAP."""
    P, v, a, b = np.empty((4, 3)), np.empty(3), np.empty(3), np.empty(3)
    G, rhs, mu, x = np.empty((3, 3)), np.empty(3), np.empty(3), np.empty(3)
    _hull_support(T, verts, first, n, 1.0, 0.0, 0.0, a)
    for r in range(3):
        v[r] = a[r] - t[k, r]  # a point of the difference: the obstacle's origin lies inside it
    P[0] = v
    m, best = 1, -np.inf
    for _ in range(GJK_ITERATIONS):
        norm = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        if norm < 1e-12:
            return 0.0
        ux, uy, uz = v[0] / norm, v[1] / norm, v[2] / norm
        _hull_support(T, verts, first, n, -ux, -uy, -uz, a)
        _obstacle_support(k, kind, R, t, size, ux, uy, uz, b)
        gap = ux * (a[0] - b[0]) + uy * (a[1] - b[1]) + uz * (a[2] - b[2])
        best = max(best, gap)
        if norm - best <= GJK_GAP or m == 4:
            break
        for r in range(3):
            P[m, r] = a[r] - b[r]
        m = _nearest_on_simplex(P, m + 1, v, G, rhs, mu, x)
    return max(best, 0.0) if best > -np.inf else 0.0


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
