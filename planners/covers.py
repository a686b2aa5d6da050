"""Spheres that hold a collision geometry (`cover`): what the batched checks (`planners.batch`)
bound distances with. Each point of the geometry lies in one of the spheres, so a sphere centre's
distance to an obstacle less its radius is a lower bound of the geometry's distance to it.

Primitives are covered by construction (spheres along a capsule's or a cylinder's axis, a grid of
cells in a box); a triangle mesh by `mesh_cover` (balls centred inside it, chosen by a greedy set
cover of its surface patches). The Panda's link meshes' covers ship in `MESH_COVERS_FILE`
(`python -m planners.covers` writes them again); any other mesh is covered when first met.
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

from planners.kinematics import chain_arrays

#: Spacing of the spheres along a capsule, a cylinder or a box edge, as a fraction of the
#: geometry's radius (capsules: the cover is sqrt(1 + 0.3**2 / 4) - 1 = 1.1% wider than the capsule)
SPACING = 0.3
#: The spacing of spheres in a box [m] (the fingers' boxes: about 2 cm a side)
BOX_SPACING = 0.012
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


#: The covers of the Panda's link meshes (`mesh_cover`'s, keyed by `mesh_key`): about 30 s to compute
#: (`python -m planners.covers` writes them again)
MESH_COVERS_FILE = Path(__file__).parent / "data" / "mesh_covers.npz"
_MESH_COVERS: dict[str, tuple[np.ndarray, np.ndarray]] = {}
#: `inner_radii` of a mesh's points, by the mesh's key and the points
_MESH_INNER: dict[tuple[str, bytes], np.ndarray] = {}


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


def inner_radii(geometry: coal.CollisionGeometry, centres: np.ndarray,
                mesh: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(k,): for each point of centres (k, 3) in the geometry's frame, the radius of a ball about it
    that lies inside the solid `geometry` (0 where the point is not inside, or where the geometry
    has no inside: a mesh that is not closed). What the batched checks prove collisions with
    (`planners.batch`): an obstacle that reaches into such a ball meets the geometry. `mesh`: a
    mesh geometry's (vertices, triangles), where the caller has read them already."""
    c = np.asarray(centres, float).reshape(-1, 3)
    if isinstance(geometry, coal.Sphere):
        r = geometry.radius - np.linalg.norm(c, axis=1)
    elif isinstance(geometry, coal.Capsule):
        axis = np.column_stack([np.zeros((len(c), 2)), np.clip(c[:, 2], -geometry.halfLength, geometry.halfLength)])
        r = geometry.radius - np.linalg.norm(c - axis, axis=1)
    elif isinstance(geometry, coal.Cylinder):
        r = np.minimum(geometry.radius - np.hypot(c[:, 0], c[:, 1]), geometry.halfLength - np.abs(c[:, 2]))
    elif isinstance(geometry, coal.Box):
        r = (np.asarray(geometry.halfSide, float) - np.abs(c)).min(axis=1)
    elif isinstance(geometry, coal.Ellipsoid):  # the ball of its least radius about its centre is inside it
        r = float(np.min(geometry.radii)) - np.linalg.norm(c, axis=1)
    elif isinstance(geometry, coal.BVHModelBase):
        vertices, triangles = mesh if mesh is not None else _mesh_arrays(geometry)
        key = (mesh_key(vertices, triangles), c.tobytes())
        if key not in _MESH_INNER:
            _MESH_INNER[key] = _depths(np.ascontiguousarray(c), np.ascontiguousarray(vertices[triangles])) \
                if _closed(triangles) and len(c) else np.zeros(len(c))
        r = _MESH_INNER[key].copy()
    else:
        raise TypeError(f"no inside known for {type(geometry).__name__}; known: Sphere, Capsule, Cylinder, Box, "
                        "Ellipsoid, a mesh (BVHModel)")
    return np.maximum(r, 0.0)


def _closed(triangles: np.ndarray) -> bool:
    """Whether a triangle mesh is closed (watertight): each of its edges is shared by two triangles."""
    edges = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    return len(edges) > 0 and bool(np.all(np.unique(edges, axis=0, return_counts=True)[1] == 2))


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


if __name__ == "__main__":  # python -m planners.covers: the Panda's mesh covers written again
    from robots.pinocchio_panda import load_pinocchio_panda

    panda = load_pinocchio_panda(geometry="mesh")
    written = write_mesh_covers([o.geometry for o in panda.geom_model.geometryObjects
                                 if isinstance(o.geometry, coal.BVHModelBase)])
    print(f"{MESH_COVERS_FILE}: {len(written)} meshes, {sum(written.values())} balls")


def transformed(M: pin.SE3, points: np.ndarray) -> np.ndarray:
    """The points (N, 3) moved by the pose M."""
    return points @ M.rotation.T + M.translation


@dataclass(frozen=True)
class MovingCovers:
    """The moving geometries (the arm's and a held object's) as spheres: joint (G,), bounding
    sphere centre (G, 3) in the joint's frame and radius (G,); each sphere's geometry (S,),
    centre (S, 3) in its joint's frame and radius (S,); where each geometry's spheres start (G,)
    (they are contiguous) and how many (G,); the lever arms (7, G) (`BatchModel.slack`); each
    sphere's inner radius (S,) (`inner_radii`: the ball about its centre inside the geometry) and
    whether each geometry is a solid primitive (G,) (a mesh is its triangles); a mesh's vertices
    (V, 3) in its joint's frame, where each geometry's start (G,) and how many (G,) (0: not a
    mesh), whose convex hull holds it (`planners.bounds._hull_gap`). They change only with what
    the arm holds, so a world keeps them while its obstacles change."""

    joint: np.ndarray
    centre: np.ndarray
    radius: np.ndarray
    owner: np.ndarray
    sphere_centre: np.ndarray
    sphere_radius: np.ndarray
    sphere_start: np.ndarray
    sphere_count: np.ndarray
    lever: np.ndarray
    sphere_inner: np.ndarray
    solid: np.ndarray
    hull_vertex: np.ndarray
    hull_start: np.ndarray
    hull_count: np.ndarray

    @staticmethod
    def of(model: pin.Model, geom_model: pin.GeometryModel, moving: list[int]) -> "MovingCovers":
        """The covers of geom_model's geometries `moving` (indices) on the chain of `model`."""
        placements, parents = chain_arrays(model)
        objs = list(geom_model.geometryObjects)
        joint, centre, radius, owner, s_centre, s_radius, s_inner, hulls = [], [], [], [], [], [], [], []
        for i, gid in enumerate(moving):
            o = objs[gid]
            c, r = cover(o.geometry)
            mesh = _mesh_arrays(o.geometry) if isinstance(o.geometry, coal.BVHModelBase) else None
            s_inner.append(inner_radii(o.geometry, c, mesh))
            hulls.append(transformed(o.placement, mesh[0]) if mesh is not None else np.zeros((0, 3)))
            c = transformed(o.placement, c)
            mid = 0.5 * (c.min(0) + c.max(0))
            joint.append(o.parentJoint)
            centre.append(mid)
            radius.append(float(np.max(np.linalg.norm(c - mid, axis=1) + r)))
            owner.extend([i] * len(r))
            s_centre.append(c)
            s_radius.append(r)
        owner_arr, sphere_centre = np.array(owner, int), np.vstack(s_centre)
        spheres_of = [np.flatnonzero(owner_arr == i) for i in range(len(moving))]
        # lever[j - 1, g]: the most any sphere centre of g can be from joint j's origin (a bound along
        # the chain: the joints' offsets after j, then the centre's offset in its own joint's frame)
        offset = [float(np.linalg.norm(placements[j][:3, 3])) for j in range(model.njoints)]
        lever = np.zeros((model.njoints - 1, len(moving)))
        for g in range(len(moving)):
            reach = max(float(np.max(np.linalg.norm(sphere_centre[spheres_of[g]], axis=1))),
                        float(np.linalg.norm(centre[g])))
            j = int(joint[g])
            while j > 0:
                lever[j - 1, g] = reach
                reach += offset[j]
                j = int(parents[j])
        return MovingCovers(np.array(joint, int), np.array(centre), np.array(radius), owner_arr, sphere_centre,
                            np.concatenate(s_radius), np.array([s[0] for s in spheres_of]),
                            np.array([len(s) for s in spheres_of]), lever, np.concatenate(s_inner),
                            np.array([not isinstance(objs[gid].geometry, coal.BVHModelBase) for gid in moving]),
                            np.ascontiguousarray(np.vstack([np.zeros((0, 3))] + hulls)),
                            np.cumsum([0] + [len(h) for h in hulls])[:-1].astype(np.int64),
                            np.array([len(h) for h in hulls], np.int64))
