"""Collision checks of many configurations at once (compiled by numba), with coal's verdicts.

`CollisionWorld.first_invalid(path, query)` asks this module first. Every robot geometry (capsules,
the fingers' boxes, link meshes) and every held shape is covered by spheres (`cover`): each point
of the geometry lies in one of them, so a sphere centre's distance to an obstacle, less its
radius, is a lower bound of the geometry's distance to it. A configuration whose every checked
pair clears its margin by that bound is free for certain (`BatchModel.certified`), and stays so
while the joints move its points less than that slack (`BatchModel.slack`: lever arms along the
chain); the rest are asked of coal one by one (the pairs left open), so the verdicts are coal's,
state for state, and a planner that checks with either gets the same paths.

Lower bounds to obstacles: exact point distances to boxes, spheres, cylinders and capsules, to an
ellipsoid's bounding sphere, and to an octree the nearest occupied voxel's centre less the
largest voxel's half diagonal. Self pairs (the SRDF's) and a held object against the arm: sphere
against sphere. Each pair is first tried with the two geometries' bounding spheres; only the
pairs that this does not clear are tried sphere by sphere.
"""

from __future__ import annotations

import functools
import hashlib
import heapq
from dataclasses import dataclass
from pathlib import Path

import coal
import numba
import numpy as np
import pinocchio as pin
from scipy.spatial import cKDTree

#: Spacing of the spheres along a capsule, a cylinder or a box edge, as a fraction of the
#: geometry's radius (capsules: the cover is sqrt(1 + 0.3**2 / 4) - 1 = 1.1% wider than the capsule)
SPACING = 0.3
#: The spacing of spheres in a box [m] (the fingers' boxes: about 2 cm a side)
BOX_SPACING = 0.012
#: What a certificate clears beyond the margin [m], for coal's own tolerance
TOLERANCE = 1e-6
#: A mesh's cover: balls centred inside it (on a grid of MESH_GRID [m], or coarser past
#: MESH_GRID_POINTS points), each a bulge wider than its centre's distance to the surface, chosen
#: greedily until they hold every patch (its triangles cut to at most MESH_PATCH [m] an edge); the
#: least bulge of MESH_BULGES [m] that needs at most MESH_SPHERES balls. A mesh no such cover holds
#: (an open one) is covered patch group by patch group (`_split_cover`, patches of <= SPLIT_PATCH [m])
MESH_PATCH = 0.01
MESH_GRID = 0.01
MESH_GRID_POINTS = 8000
MESH_BULGES = (0.002, 0.003, 0.004, 0.005, 0.006, 0.008, 0.010, 0.012, 0.016, 0.020, 0.025, 0.032)
MESH_SPHERES = 64
SPLIT_PATCH = 0.02


#: The covers of the Panda's link meshes (`mesh_cover`'s, keyed by `mesh_key`): about 40 s to compute
#: (`python -m planners.batch` writes them again)
MESH_COVERS_FILE = Path(__file__).parent / "data" / "mesh_covers.npz"
_MESH_COVERS: dict[str, tuple[np.ndarray, np.ndarray]] = {}


def mesh_key(vertices: np.ndarray, triangles: np.ndarray) -> str:
    """A mesh's name for its cover: the hash of its vertices (float64) and triangles (int64)."""
    data = np.asarray(vertices, np.float64).tobytes() + np.asarray(triangles, np.int64).tobytes()
    return hashlib.sha256(data).hexdigest()[:20]


@functools.lru_cache(maxsize=1)
def _shipped_covers() -> dict[str, np.ndarray]:
    if not MESH_COVERS_FILE.exists():
        return {}
    with np.load(MESH_COVERS_FILE) as f:
        return {k: f[k] for k in f.files}


def write_mesh_covers(meshes: list[coal.BVHModelBase], path: Path = MESH_COVERS_FILE) -> dict[str, int]:
    """Compute `mesh_cover` for each mesh and write them to `path` (npz, `<mesh_key>/centres`,
    `<mesh_key>/radii`): {key: balls}."""
    arrays, sizes = {}, {}
    for g in meshes:
        vertices, triangles = _mesh_arrays(g)
        key = mesh_key(vertices, triangles)
        arrays[f"{key}/centres"], arrays[f"{key}/radii"] = mesh_cover(vertices, triangles)
        sizes[key] = len(arrays[f"{key}/radii"])
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays)
    return sizes


def _mesh_arrays(g: coal.BVHModelBase) -> tuple[np.ndarray, np.ndarray]:
    vertices = np.asarray(g.vertices(), float)
    triangles = np.array([[t[0], t[1], t[2]] for t in (g.tri_indices(i) for i in range(g.num_tris))], int)
    return vertices, triangles.reshape(-1, 3)


def cover(geometry: coal.CollisionGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Spheres (centres (k, 3) in the geometry's frame, radii (k,)) whose union holds every point of
    `geometry` (a coal Sphere, Capsule, Cylinder, Box, Ellipsoid or triangle mesh)."""
    if isinstance(geometry, coal.Sphere):
        return np.zeros((1, 3)), np.array([geometry.radius])
    if isinstance(geometry, (coal.Capsule, coal.Cylinder)):
        r, h = float(geometry.radius), float(geometry.halfLength)
        n = max(1, int(np.ceil(2 * h / (SPACING * r))))
        z = np.linspace(-h, h, n + 1)  # the end centres cover a capsule's caps and a cylinder's discs
        radius = np.hypot(r, h / n)  # a point between two centres is within this of one of them
        return np.column_stack([np.zeros((n + 1, 2)), z]), np.full(n + 1, radius)
    if isinstance(geometry, coal.Box):
        half = np.asarray(geometry.halfSide, float)
        n = np.maximum(1, np.ceil(2 * half / BOX_SPACING)).astype(int)
        cell = 2 * half / n
        axes = [-half[i] + cell[i] * (np.arange(n[i]) + 0.5) for i in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        return centres, np.full(len(centres), 0.5 * float(np.linalg.norm(cell)))
    if isinstance(geometry, coal.Ellipsoid):
        return np.zeros((1, 3)), np.array([float(np.max(geometry.radii))])
    if isinstance(geometry, coal.BVHModelBase):
        vertices, triangles = _mesh_arrays(geometry)
        key = mesh_key(vertices, triangles)  # a robot's meshes are covered once (shipped, or once a process)
        if key not in _MESH_COVERS:
            shipped = _shipped_covers()
            _MESH_COVERS[key] = ((shipped[f"{key}/centres"], shipped[f"{key}/radii"]) if f"{key}/radii" in shipped
                                 else mesh_cover(vertices, triangles))
        return tuple(a.copy() for a in _MESH_COVERS[key])
    raise TypeError(f"no sphere cover for {type(geometry).__name__}; covered: Sphere, Capsule, Cylinder, Box, "
                    "Ellipsoid, a mesh (BVHModel)")


def _patches(vertices: np.ndarray, triangles: np.ndarray, edge: float) -> np.ndarray:
    """(P, 3, 3) triangles whose union is the mesh's, none with an edge over `edge` (each triangle cut
    into m * m by a barycentric grid, m from its longest edge)."""
    tri = vertices[triangles]  # (T, 3, 3)
    longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    cuts = np.maximum(1, np.ceil(longest / edge).astype(int))
    out = []
    for m in np.unique(cuts):
        a, b, c = (tri[cuts == m][:, k] for k in range(3))
        i, j = (g.ravel() for g in np.meshgrid(np.arange(m), np.arange(m), indexing="ij"))
        up, down = i + j < m, i + j < m - 1  # the grid's upright and inverted cells
        corners = [np.stack([np.c_[i, j], np.c_[i + 1, j], np.c_[i, j + 1]], 1)[up],
                   np.stack([np.c_[i + 1, j], np.c_[i + 1, j + 1], np.c_[i, j + 1]], 1)[down]]
        uv = np.concatenate(corners) / m  # (C, 3, 2) barycentric (u along ab, v along ac)
        out.append(a[:, None, None] + (b - a)[:, None, None] * uv[None, ..., :1]
                   + (c - a)[:, None, None] * uv[None, ..., 1:])
    return np.concatenate([o.reshape(-1, 3, 3) for o in out])


@numba.njit(cache=True)
def _ball(points: np.ndarray) -> tuple[np.ndarray, float]:  # pragma: no cover - compiled
    """A small ball holding every point (Badoiu-Clarkson: near the smallest): centre, radius."""
    c = np.empty(3)
    for i in range(3):
        c[i] = 0.5 * (points[:, i].min() + points[:, i].max())
    for k in range(1, 100):
        far, best = 0, -1.0
        for p in range(points.shape[0]):
            d = (points[p, 0] - c[0]) ** 2 + (points[p, 1] - c[1]) ** 2 + (points[p, 2] - c[2]) ** 2
            if d > best:
                far, best = p, d
        c += (points[far] - c) / (k + 1)
    r = 0.0
    for p in range(points.shape[0]):
        r = max(r, (points[p, 0] - c[0]) ** 2 + (points[p, 1] - c[1]) ** 2 + (points[p, 2] - c[2]) ** 2)
    return c, np.sqrt(r)


def mesh_cover(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Spheres (centres (k, 3), radii (k,)) whose union holds every point of the triangle mesh: its
    triangles cut into patches, each patch wholly in one ball (the ball holds its corners, and so
    the patch). Balls centred inside the mesh (a grid's points of winding number > 1/2), each a
    bulge wider than its centre's distance to the surface, so that none reaches further than the
    bulge past the surface of a closed mesh, are chosen greedily (the one holding most patches not
    yet held), with the least bulge of MESH_BULGES that holds every patch in MESH_SPHERES balls
    (bisected); else (an open mesh, a sliver) `_split_cover`. Like coal, this covers the surface:
    a mesh is its triangles."""
    vertices, triangles = np.asarray(vertices, float), np.asarray(triangles, int)
    patches = _patches(vertices, triangles, MESH_PATCH)
    lo, hi = vertices.min(0), vertices.max(0)
    spacing = max(MESH_GRID, float(np.prod(np.maximum(hi - lo, MESH_GRID)) / MESH_GRID_POINTS) ** (1 / 3))
    axes = [np.arange(lo[i] + 0.5 * spacing, hi[i], spacing) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    depth = _depths(np.ascontiguousarray(grid), np.ascontiguousarray(vertices[triangles])) if len(grid) \
        else np.zeros(0)
    centres, depth = grid[depth > 0], depth[depth > 0]
    best, low, high = None, 0, len(MESH_BULGES) - 1
    while len(centres) and low <= high:  # the least bulge whose greedy cover fits
        mid = (low + high) // 2
        chosen = _greedy_cover(centres, depth + MESH_BULGES[mid], patches)
        if chosen is not None and len(chosen) <= MESH_SPHERES:
            best, high = (centres[chosen], depth[chosen] + MESH_BULGES[mid]), mid - 1
        else:
            low = mid + 1
    return best if best is not None else _split_cover(_patches(vertices, triangles, SPLIT_PATCH))


def _greedy_cover(centres: np.ndarray, radii: np.ndarray, patches: np.ndarray) -> np.ndarray | None:
    """The balls (indices into centres (n, 3), radii (n,)) chosen one by one, the one holding most
    patches (P, 3, 3) not yet held first (lazily re-counted), until
    every patch is held; None when some patch is in no ball, or past MESH_SPHERES balls."""
    mid = patches.mean(axis=1)
    reach = np.linalg.norm(patches - mid[:, None], axis=2).max(axis=1)
    tree = cKDTree(mid)
    holds = []
    for c, r, near in zip(centres, radii, tree.query_ball_point(centres, radii + reach.max())):
        near = np.asarray(near, int)
        inside = (np.linalg.norm(patches[near] - c, axis=2) <= r).all(axis=1)
        holds.append(near[inside])
    if not holds:
        return None
    held_any = np.zeros(len(patches), bool)
    held_any[np.concatenate(holds)] = True
    if not held_any.all():
        return None
    held = np.zeros(len(patches), bool)
    heap = [(-len(h), i) for i, h in enumerate(holds)]
    heapq.heapify(heap)
    chosen = []
    while not held.all() and heap and len(chosen) <= MESH_SPHERES:
        count, i = heapq.heappop(heap)
        fresh = int(np.count_nonzero(~held[holds[i]]))
        if fresh == 0:
            continue
        if heap and fresh < -heap[0][0]:  # counted again, fewer now: another may hold more
            heapq.heappush(heap, (-fresh, i))
            continue
        chosen.append(i)
        held[holds[i]] = True
    return np.array(chosen, int) if held.all() else None


@numba.njit(cache=True)
def _depths(points, tri):  # pragma: no cover - compiled
    """(N,) each point's distance to the nearest triangle (N, 3, 3) where its winding number is over
    1/2 (inside a closed mesh), else -1."""
    out = np.empty(points.shape[0])
    for n in range(points.shape[0]):
        p = points[n]
        winding, nearest = 0.0, np.inf
        for k in range(tri.shape[0]):
            a, b, c = tri[k, 0] - p, tri[k, 1] - p, tri[k, 2] - p
            la, lb, lc = np.sqrt(np.sum(a * a)), np.sqrt(np.sum(b * b)), np.sqrt(np.sum(c * c))
            det = a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0]) \
                + a[2] * (b[0] * c[1] - b[1] * c[0])
            den = la * lb * lc + np.sum(a * b) * lc + np.sum(a * c) * lb + np.sum(b * c) * la
            winding += 2.0 * np.arctan2(det, den)  # the triangle's signed solid angle (van Oosterom-Strackee)
            nearest = min(nearest, _triangle_distance(p, tri[k, 0], tri[k, 1], tri[k, 2]))
        out[n] = nearest if abs(winding) / (4 * np.pi) > 0.5 else -1.0  # either orientation of the triangles
    return out


@numba.njit(cache=True)
def _triangle_distance(p, a, b, c):  # pragma: no cover - compiled
    """The distance from p to the triangle abc (Ericson, Real-Time Collision Detection 5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.sum(ab * ap), np.sum(ac * ap)
    if d1 <= 0 and d2 <= 0:
        return np.sqrt(np.sum(ap * ap))
    bp = p - b
    d3, d4 = np.sum(ab * bp), np.sum(ac * bp)
    if d3 >= 0 and d4 <= d3:
        return np.sqrt(np.sum(bp * bp))
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        x = ap - ab * (d1 / (d1 - d3))
        return np.sqrt(np.sum(x * x))
    cp = p - c
    d5, d6 = np.sum(ab * cp), np.sum(ac * cp)
    if d6 >= 0 and d5 <= d6:
        return np.sqrt(np.sum(cp * cp))
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        x = ap - ac * (d2 / (d2 - d6))
        return np.sqrt(np.sum(x * x))
    va = d3 * d6 - d5 * d4
    if va <= 0 and (d4 - d3) >= 0 and (d5 - d6) >= 0:
        x = bp - (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)))
        return np.sqrt(np.sum(x * x))
    den = 1.0 / (va + vb + vc)
    x = ap - ab * (vb * den) - ac * (vc * den)
    return np.sqrt(np.sum(x * x))


def _split_cover(patches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Balls (centres (k, 3), radii (k,)) holding every patch (P, 3, 3), each patch wholly in one:
    the groups are split, the one whose ball bulges most past the patches (radius less its
    centre's distance to the group's nearest patch) first, along whichever principal axis shrinks
    that most, until MESH_BULGES[0] or MESH_SPHERES."""
    mid = patches.mean(axis=1)

    def group(idx: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, float]:
        c, r = _ball(np.ascontiguousarray(patches[idx].reshape(-1, 3)))
        return r - float(np.min(np.linalg.norm(mid[idx] - c, axis=1))), idx, c, r

    groups = [group(np.arange(len(patches)))]
    while len(groups) < MESH_SPHERES:
        worst = max(range(len(groups)), key=lambda g: groups[g][0])
        bulge, idx = groups[worst][:2]
        if bulge <= MESH_BULGES[0] or len(idx) < 2:
            break
        pts = mid[idx] - mid[idx].mean(0)
        best = None
        for axis in np.linalg.svd(pts, full_matrices=False)[2]:
            t = pts @ axis
            left = t <= np.median(t)
            if left.all():
                continue
            halves = (group(idx[left]), group(idx[~left]))
            if best is None or max(h[0] for h in halves) < max(h[0] for h in best):
                best = halves
        if best is None:
            break
        groups[worst:worst + 1] = best
    return np.array([g[2] for g in groups]), np.array([g[3] for g in groups])


def _transform(M: pin.SE3, points: np.ndarray) -> np.ndarray:
    return points @ M.rotation.T + M.translation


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
def _slack_kernel(qs, placements, parents, joint, centre, radius, start, count, s_centre, s_radius,
                  kind, R, t, size, need, pair_a, pair_b, pair_margin, out):  # pragma: no cover - compiled
    """`BatchModel.slack`'s primitives and self pairs, state by state: out (N, G + M) (the G
    columns only when `need` has obstacles)."""
    scratch = _scratch(placements, joint, count, kind)
    for n in range(qs.shape[0]):
        _slack_state(qs[n], placements, parents, joint, centre, radius, start, count, s_centre, s_radius, kind, R,
                     t, size, need, pair_a, pair_b, pair_margin, scratch, out[n])


@numba.njit(cache=True)
def _scratch(placements, joint, count, kind):  # pragma: no cover - compiled
    """The work arrays of `_slack_state`: joint poses, geometry centres, two geometries' spheres, close obstacles."""
    return (np.empty((placements.shape[0], 4, 4)), np.empty((joint.shape[0], 3)), np.empty((count.max(), 3)),
            np.empty((count.max(), 3)), np.empty(kind.shape[0], np.int64))


@numba.njit(cache=True)
def _slack_state(q, placements, parents, joint, centre, radius, start, count, s_centre, s_radius, kind, R, t, size,
                 need, pair_a, pair_b, pair_margin, scratch, out):  # pragma: no cover - compiled
    """One configuration q (7,)'s slack of each unit into out (G + M,) (`_slack_kernel`)."""
    T, world, pa, pb, close = scratch
    n_joints, n_geoms, n_obst = placements.shape[0], joint.shape[0], kind.shape[0]
    first_pair = n_geoms if n_obst > 0 else 0  # the obstacle columns, one a geometry, when there are obstacles
    T[0] = placements[0]
    for j in range(1, n_joints):  # T[j] = T[parent] @ placements[j] @ Rz(q[j - 1]), written out
        c, s = np.cos(q[j - 1]), np.sin(q[j - 1])
        A, P = T[parents[j]], placements[j]
        for r in range(3):
            m0 = A[r, 0] * P[0, 0] + A[r, 1] * P[1, 0] + A[r, 2] * P[2, 0]
            m1 = A[r, 0] * P[0, 1] + A[r, 1] * P[1, 1] + A[r, 2] * P[2, 1]
            T[j, r, 0] = c * m0 + s * m1
            T[j, r, 1] = c * m1 - s * m0
            T[j, r, 2] = A[r, 0] * P[0, 2] + A[r, 1] * P[1, 2] + A[r, 2] * P[2, 2]
            T[j, r, 3] = A[r, 0] * P[0, 3] + A[r, 1] * P[1, 3] + A[r, 2] * P[2, 3] + A[r, 3]
        T[j, 3, 0], T[j, 3, 1], T[j, 3, 2], T[j, 3, 3] = 0.0, 0.0, 0.0, 1.0
    for g in range(n_geoms):
        Tj = T[joint[g]]
        for i in range(3):
            world[g, i] = Tj[i, 0] * centre[g, 0] + Tj[i, 1] * centre[g, 1] + Tj[i, 2] * centre[g, 2] + Tj[i, 3]
    for g in range(first_pair):
        best, near = np.inf, 0
        for k in range(n_obst):
            if kind[k] >= 0 and need[g, k] > -np.inf:
                d = _bound(k, kind, R, t, size, world[g, 0], world[g, 1], world[g, 2]) \
                    - radius[g] - need[g, k]
                if d > 0:  # bounds each of g's spheres too: they lie in its bounding sphere
                    best = min(best, d)
                else:
                    close[near] = k
                    near += 1
        if near:  # sphere by sphere against the obstacles the bounding sphere does not clear
            _points(T[joint[g]], s_centre, start[g], count[g], pa)
            for i in range(count[g]):
                for c in range(near):
                    k = close[c]
                    best = min(best, _bound(k, kind, R, t, size, pa[i, 0], pa[i, 1], pa[i, 2])
                               - s_radius[start[g] + i] - need[g, k])
        out[g] = best
    for m in range(pair_a.shape[0]):
        a, b = pair_a[m], pair_b[m]
        dx, dy, dz = world[a, 0] - world[b, 0], world[a, 1] - world[b, 1], world[a, 2] - world[b, 2]
        d = np.sqrt(dx * dx + dy * dy + dz * dz) - radius[a] - radius[b] - pair_margin[m]
        if d <= 0:  # sphere against sphere
            _points(T[joint[a]], s_centre, start[a], count[a], pa)
            _points(T[joint[b]], s_centre, start[b], count[b], pb)
            d = np.inf
            for i in range(count[a]):
                # b's spheres lie in its bounding sphere: their distance to sphere i is at least this
                dx, dy, dz = pa[i, 0] - world[b, 0], pa[i, 1] - world[b, 1], pa[i, 2] - world[b, 2]
                di = np.sqrt(dx * dx + dy * dy + dz * dz) - s_radius[start[a] + i] - radius[b] - pair_margin[m]
                if di <= 0:
                    di = np.inf
                    for j in range(count[b]):
                        dx, dy, dz = pa[i, 0] - pb[j, 0], pa[i, 1] - pb[j, 1], pa[i, 2] - pb[j, 2]
                        di = min(di, np.sqrt(dx * dx + dy * dy + dz * dz) - s_radius[start[a] + i]
                                 - s_radius[start[b] + j] - pair_margin[m])
                d = min(d, di)
        out[first_pair + m] = d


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
        for k, (g, M) in enumerate(geometries):
            self.R[k], self.t[k] = M.rotation.T, M.translation  # world -> local: local = R @ (p - t)
            if isinstance(g, coal.Box):
                self.kind[k], self.size[k] = KINDS.index("box"), g.halfSide
            elif isinstance(g, (coal.Sphere, coal.Ellipsoid)):
                self.kind[k] = KINDS.index("point")
                self.size[k, 0] = g.radius if isinstance(g, coal.Sphere) else float(np.max(g.radii))
            elif isinstance(g, (coal.Cylinder, coal.Capsule)):
                self.kind[k] = KINDS.index("cylinder" if isinstance(g, coal.Cylinder) else "capsule")
                self.size[k, :2] = g.radius, g.halfLength
            elif isinstance(g, coal.OcTree):
                boxes = np.asarray(g.toBoxes(), float).reshape(-1, 6)
                if len(boxes):
                    self.trees.append((k, cKDTree(_transform(M, boxes[:, :3])),
                                       float(np.max(boxes[:, 3])) * np.sqrt(3) / 2))
                else:
                    self.trees.append((k, None, 0.0))
            else:
                raise TypeError(f"no distance bound for an obstacle of type {type(g).__name__}")

    def lower_bound(self, points: np.ndarray) -> np.ndarray:
        flat = np.ascontiguousarray(np.asarray(points, float).reshape(-1, 3))
        out = np.empty((len(flat), self.n))
        _bounds_kernel(flat, self.kind, self.R, self.t, self.size, out)
        for k, tree, half_diagonal in self.trees:
            out[:, k] = np.inf if tree is None else tree.query(flat)[0] - half_diagonal
        return out.reshape(np.shape(points)[:-1] + (self.n,))


@dataclass(frozen=True)
class _Covers:
    """The moving geometries (the arm's and a held object's) as spheres: joint (G,), bounding
    sphere centre (G, 3) in the joint's frame and radius (G,); each sphere's geometry (S,),
    centre (S, 3) in its joint's frame and radius (S,)."""

    joint: np.ndarray
    centre: np.ndarray
    radius: np.ndarray
    owner: np.ndarray
    sphere_centre: np.ndarray
    sphere_radius: np.ndarray


class BatchModel:
    """A `CollisionWorld`'s geometry and pairs for batched checks (built by the world, rebuilt
    with it). `pairs` are the world's pairs in its order; obstacle pairs (a moving geometry
    against a static one) and moving pairs (both on the arm)."""

    def __init__(self, model: pin.Model, geom_model: pin.GeometryModel, moving: list[int], static: list[int]):
        if not all(model.joints[j].shortname() == "JointModelRZ" for j in range(1, model.njoints)):
            raise ValueError("batched checks need an arm of revolute-z joints (the Panda's)")
        self.placements = np.array([model.jointPlacements[j].homogeneous for j in range(model.njoints)])
        self.parents = [int(model.parents[j]) for j in range(model.njoints)]
        self._parents = np.array(self.parents, np.int64)
        self._query_arrays: tuple[tuple[bytes, bytes], tuple] | None = None  # the last query's (key, arrays)
        objs = list(geom_model.geometryObjects)
        index = {gid: i for i, gid in enumerate(moving)}
        joint, centre, radius, owner, s_centre, s_radius = [], [], [], [], [], []
        for i, gid in enumerate(moving):
            o = objs[gid]
            c, r = cover(o.geometry)
            c = _transform(o.placement, c)
            mid = 0.5 * (c.min(0) + c.max(0))
            joint.append(o.parentJoint)
            centre.append(mid)
            radius.append(float(np.max(np.linalg.norm(c - mid, axis=1) + r)))
            owner.extend([i] * len(r))
            s_centre.append(c)
            s_radius.append(r)
        self.covers = _Covers(np.array(joint, int), np.array(centre), np.array(radius), np.array(owner, int),
                              np.vstack(s_centre), np.concatenate(s_radius))
        self._spheres_of = [np.flatnonzero(self.covers.owner == i) for i in range(len(moving))]
        self._sphere_start = np.array([s[0] for s in self._spheres_of])  # a geometry's spheres are contiguous
        self._sphere_count = np.array([len(s) for s in self._spheres_of])
        # lever[j - 1, g]: the most any sphere centre of g can be from joint j's origin (a bound along
        # the chain: the joints' offsets after j, then the centre's offset in its own joint's frame)
        offset = [float(np.linalg.norm(self.placements[j][:3, 3])) for j in range(model.njoints)]
        self.lever = np.zeros((model.njoints - 1, len(moving)))
        for g in range(len(moving)):
            reach = float(np.max(np.linalg.norm(self.covers.sphere_centre[self._spheres_of[g]], axis=1)))
            reach = max(reach, float(np.linalg.norm(self.covers.centre[g])))
            j = int(self.covers.joint[g])
            while j > 0:
                self.lever[j - 1, g] = reach
                reach += offset[j]
                j = self.parents[j]
        s_index = {gid: k for k, gid in enumerate(static)}
        self.obstacles = Obstacles([(objs[gid].geometry, objs[gid].placement) for gid in static])
        obst, mov = [], []
        for p, cp in enumerate(geom_model.collisionPairs):
            a, b = int(cp.first), int(cp.second)
            if a in index and b in index:
                mov.append((p, index[a], index[b]))
            elif a in index and b in s_index:
                obst.append((p, index[a], s_index[b]))
            elif b in index and a in s_index:
                obst.append((p, index[b], s_index[a]))
            else:
                raise ValueError(f"pair {p} is between two static geometries")
        self.obstacle_pairs = np.array(obst, int).reshape(-1, 3)
        self.moving_pairs = np.array(mov, int).reshape(-1, 3)

    def joint_transforms(self, qs: np.ndarray) -> np.ndarray:
        """World poses (N, njoints, 4, 4) of the joints at configurations qs (N, 7)."""
        n = len(qs)
        T = np.empty((n, len(self.parents), 4, 4))
        T[:, 0] = self.placements[0]
        c, s = np.cos(qs), np.sin(qs)
        rz = np.zeros((n, 4, 4))
        rz[:, 2, 2] = rz[:, 3, 3] = 1.0
        for j in range(1, len(self.parents)):
            rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1] = c[:, j - 1], -s[:, j - 1], s[:, j - 1], c[:, j - 1]
            T[:, j] = T[:, self.parents[j]] @ self.placements[j] @ rz
        return T

    def certified(self, qs: np.ndarray, active: np.ndarray, margin: np.ndarray) -> np.ndarray:
        """(N,) True where configuration qs[n] is free for certain: every active pair (active (P,)
        over the world's pairs) clears its margin (P,) [m] by the spheres' lower bound."""
        return (self.slack(qs, active, margin)[0] > 0).all(axis=1)

    def slack(self, qs: np.ndarray, active: np.ndarray, margin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """How far each configuration qs (N, 7) is certified free: slack (N, X) [m] of X units (each
        moving geometry against the obstacles, each self pair under check), the bound less the
        margin, and each unit's lever arms (X, 7) [m/rad]: a move dq of the joints moves a unit's
        points by at most |dq| @ lever.T (a point's distance to joint j's axis is at most
        lever[., j]), so the certificate holds along any motion that moves each unit less than its
        slack. A configuration is certified when every slack is positive. Each geometry is first
        bounded by its bounding sphere, sphere by sphere only where that does not clear; the
        primitives and the self pairs in the compiled `_slack_kernel`, octrees after it."""
        qs = np.ascontiguousarray(np.atleast_2d(np.asarray(qs, float)))
        args, lever = self.kernel_args(active, margin)
        if not len(lever):
            return np.full((len(qs), 1), np.inf), np.zeros((1, 7))
        out = np.empty((len(qs), len(lever)))
        _slack_kernel(qs, *args, out)
        if self.obstacles.trees:
            n_obstacle = len(self.covers.joint)
            out[:, :n_obstacle] = np.minimum(out[:, :n_obstacle], self._tree_slack(qs, self._query(active, margin)[0]))
        return out, lever

    def kernel_args(self, active: np.ndarray, margin: np.ndarray) -> tuple[tuple, np.ndarray]:
        """The compiled `_slack_state`'s model and query arrays (after q, before its scratch), and the
        units' lever arms (X, 7); octrees are not in them (`slack` bounds those after the kernel)."""
        cv, obstacles = self.covers, self.obstacles
        need, pair_a, pair_b, pair_margin, lever, _ = self._query(active, margin)
        return (self.placements, self._parents, cv.joint, cv.centre, cv.radius, self._sphere_start,
                self._sphere_count, cv.sphere_centre, cv.sphere_radius, obstacles.kind, obstacles.R, obstacles.t,
                obstacles.size, need, pair_a, pair_b, pair_margin), lever

    def _query(self, active: np.ndarray, margin: np.ndarray) -> tuple:
        """The kernel's arrays for a query's pairs (kept for its next call): need (G, K) [m] (the
        margin a moving geometry keeps from each obstacle, -inf where unchecked), the self pairs
        under check (a, b, margin), the units' lever arms (X, 7) and each unit's pairs (the world's
        pair indices)."""
        key = (active.tobytes(), margin.tobytes())
        if self._query_arrays is None or self._query_arrays[0] != key:
            need = np.full((len(self.covers.joint), self.obstacles.n), -np.inf)
            op = self.obstacle_pairs[active[self.obstacle_pairs[:, 0]]]
            need[op[:, 1], op[:, 2]] = margin[op[:, 0]] + TOLERANCE
            mp = self.moving_pairs[active[self.moving_pairs[:, 0]]]
            # a self pair's two geometries move apart at most by both their lever arms
            levers = ([self.lever.T] if self.obstacles.n else []) + [self.lever.T[mp[:, 1]] + self.lever.T[mp[:, 2]]]
            units = ([op[op[:, 1] == g, 0] for g in range(len(self.covers.joint))] if self.obstacles.n else []) \
                + [mp[i:i + 1, 0] for i in range(len(mp))]
            self._query_arrays = key, (need, mp[:, 1].copy(), mp[:, 2].copy(), margin[mp[:, 0]] + TOLERANCE,
                                       np.vstack(levers), units)
        return self._query_arrays[1]

    def unit_pairs(self, active: np.ndarray, margin: np.ndarray) -> list[np.ndarray]:
        """The world's pairs (indices) under check in each unit (X) of `slack`'s columns."""
        return self._query(active, margin)[5]

    def _tree_slack(self, qs: np.ndarray, need: np.ndarray) -> np.ndarray:
        """(N, G): the slack of each moving geometry against the octrees (their k-d trees)."""
        cv = self.covers
        trees = np.array([k for k, _, _ in self.obstacles.trees])  # the octrees' columns
        T = self.joint_transforms(qs)
        Tg = T[:, cv.joint]  # (N, G, 4, 4)
        centres = (Tg[..., :3, :3] @ cv.centre[:, :, None])[..., 0] + Tg[..., :3, 3]
        slack = (self.obstacles.lower_bound(centres)[..., trees] - cv.radius[:, None]
                 - need[:, trees]).min(axis=2)  # (N, G)
        rows, gs = np.nonzero(slack <= 0)  # sphere by sphere where the bounding one fails, all at once
        if len(rows):
            counts = self._sphere_count[gs]
            first = np.cumsum(counts) - counts  # where each (state, geometry) pair's spheres start
            pair = np.repeat(np.arange(len(rows)), counts)
            sph = self._sphere_start[gs][pair] + np.arange(len(pair)) - first[pair]
            Tj = T[rows[pair], cv.joint[gs[pair]]]  # (P, 4, 4)
            pts = (Tj[:, :3, :3] @ cv.sphere_centre[sph][:, :, None])[..., 0] + Tj[:, :3, 3]
            lb = self.obstacles.lower_bound(pts)[:, trees] - cv.sphere_radius[sph][:, None] - need[gs[pair]][:, trees]
            slack[rows, gs] = np.minimum.reduceat(lb.min(axis=1), first)
        return slack


if __name__ == "__main__":  # python -m planners.batch: the Panda's mesh covers written again
    from robots.pinocchio_panda import load_pinocchio_panda

    panda = load_pinocchio_panda(geometry="mesh")
    written = write_mesh_covers([o.geometry for o in panda.geom_model.geometryObjects
                                 if isinstance(o.geometry, coal.BVHModelBase)])
    print(f"{MESH_COVERS_FILE}: {len(written)} meshes, {sum(written.values())} balls")
