"""A collision world perceived from depth: the points of depth images, the robot's own points
removed by its collision geometry at the measured joints (inflated, as MoveIt's self filter
does), the table (the static workspace model) left to its plane, the rest fused over recent views
in a voxel map and handed to coal as an OcTree.

Fusion keeps what the arm hides now: a voxel seen once stays until a later view sees through it
(its pixel's depth lies beyond it) or the robot's geometry comes to hold it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin
from scipy.ndimage import label, minimum_filter

from planners.errors import ConfigError
from robots.cameras import PinholeCamera
from robots.limits import FINGER_MAX
from robots.pinocchio_panda import PinocchioPanda

FINGER_LINKS = ("panda_leftfinger", "panda_rightfinger")
#: padding [m] added to the self filter's margin per link: link 5's mesh bulges up to 4 cm past
#: its two capsules (measured on depth renders at random postures)
LINK_PADDING = {"panda_link5": 0.04}


@dataclass(frozen=True)
class PerceptionConfig:
    """resolution: the voxel (octree leaf) size [m]; self_margin: the robot's geometry inflated by
    this for its self filter [m]; table_z: the table plane's height [m] and table_margin: points
    this close above it are the table's [m]; max_depth: depth beyond this is not used [m];
    see_through: a stored voxel is dropped when a view sees this far beyond it [m].

    For a noisy sensor, depth_sigma is its stated axial noise (standard deviation depth_sigma * z^2
    [m] at depth z, from its datasheet; 0: exact depth). Then a pixel whose depth differs from each
    of its four neighbours by more than max(speckle_jump, 4 sigma) is a speckle or a flying pixel
    (mixed between a foreground and a background) and is not used; the table claims the points
    within table_margin + 3 sigma of its plane, and the robot's self filter grows by 3 sigma and
    removes the robot's shadow (`SelfFilter.shadowed`)."""

    resolution: float = 0.01
    self_margin: float = 0.01
    table_z: float = 0.0
    table_margin: float = 0.005
    max_depth: float = 2.5
    see_through: float = 0.02
    depth_sigma: float = 0.0
    speckle_jump: float = 0.01

    def __post_init__(self) -> None:
        for name in ("resolution", "self_margin", "table_margin", "max_depth", "see_through", "speckle_jump"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ConfigError(f"{name} must be a finite value > 0, got {v}")
        if not (np.isfinite(self.depth_sigma) and self.depth_sigma >= 0):
            raise ConfigError(f"depth_sigma must be a finite value >= 0 (0: exact depth), got {self.depth_sigma}")

    def sigma(self, z: np.ndarray) -> np.ndarray:
        """The sensor's axial noise [m] at depths z [m]."""
        return self.depth_sigma * np.asarray(z, float) ** 2

    def table_claims(self, heights: np.ndarray, z: np.ndarray) -> np.ndarray:
        """(N,) bool: which points, at heights [m] seen at depths z [m], the table's plane explains."""
        return np.asarray(heights) <= self.table_z + self.table_margin + 3.0 * self.sigma(z)


def depth_points(camera: PinholeCamera, depth: np.ndarray, max_depth: float = np.inf,
                 keep: np.ndarray | None = None) -> np.ndarray:
    """World points (N, 3) [m] of every pixel of a depth image (H, W) [m] with a finite depth in
    (0, max_depth) (and where `keep` (H, W) is True)."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    z = depth.reshape(-1).astype(float)
    ok = np.isfinite(z) & (z > 0) & (z < max_depth)
    if keep is not None:
        ok &= np.asarray(keep, bool).reshape(-1)
    uv = np.column_stack([u.reshape(-1), v.reshape(-1)]).astype(float)[ok] + 0.5  # pixel centres
    return camera.unproject(uv, z[ok])


def speckle_free(depth: np.ndarray, config: PerceptionConfig) -> np.ndarray:
    """(H, W) bool: the pixels whose depth some 4-neighbour confirms (within max(speckle_jump,
    4 sigma)); a speckle or a flying pixel between a foreground and a background matches none."""
    d = np.where(np.isfinite(depth) & (depth > 0), np.asarray(depth, float), np.nan)
    jump = np.maximum(config.speckle_jump, 4.0 * config.sigma(np.nan_to_num(d)))
    padded = np.pad(d, 1, constant_values=np.nan)
    confirmed = np.zeros(d.shape, bool)
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        n = padded[dy:dy + d.shape[0], dx:dx + d.shape[1]]
        with np.errstate(invalid="ignore"):
            confirmed |= np.abs(n - d) <= jump
    return confirmed


class SelfFilter:
    """Which points lie inside the robot's collision geometry (capsules and boxes) at given joints
    and finger openings, the geometry inflated by `margin` [m]."""

    def __init__(self, panda: PinocchioPanda, margin: float):
        self.panda, self.margin = panda, float(margin)
        self._data = panda.model.createData()
        self._gdata = pin.GeometryData(panda.geom_model)
        self._objects = list(panda.geom_model.geometryObjects)
        self._padding = [LINK_PADDING.get(panda.model.frames[o.parentFrame].name, 0.0) for o in self._objects]
        self._finger = [next((k for k, name in enumerate(FINGER_LINKS)
                              if panda.model.frames[o.parentFrame].name == name), None) for o in self._objects]

    def placements(self, q: np.ndarray, fingers: np.ndarray | None = None) -> list[tuple[object, np.ndarray]]:
        """(coal geometry, T_world_geom (4, 4)) of each collision body at joints q (7,) [rad], the
        fingers (2,) [m] each at its measured opening (None: the model's, fully open)."""
        pin.updateGeometryPlacements(self.panda.model, self._data, self.panda.geom_model, self._gdata,
                                     np.asarray(q, float))
        poses = [self._gdata.oMg[i].homogeneous for i in range(len(self._objects))]
        if fingers is not None:
            centres = [np.mean([poses[i][:3, 3] for i, f in enumerate(self._finger) if f == k], axis=0)
                       for k in range(2)]
            inward = centres[1] - centres[0]
            inward /= max(np.linalg.norm(inward), 1e-9)
            for i, f in enumerate(self._finger):
                if f is not None:  # the model's fingers stand fully open: move each in to its opening
                    shift = (FINGER_MAX - float(fingers[f])) * (inward if f == 0 else -inward)
                    poses[i] = poses[i].copy()
                    poses[i][:3, 3] += shift
        return [(o.geometry, T) for o, T in zip(self._objects, poses)]

    def _inflated(self, n: int, q: np.ndarray, fingers: np.ndarray | None, extra: np.ndarray | float):
        """(geometry, T_world_geom (4, 4), its own inflation [m], each of n points' inflation (n,) [m])
        of each collision body: the margin, the link's padding, and the point's `extra`."""
        e = np.broadcast_to(np.asarray(extra, float), (n,))
        for (geo, T), pad in zip(self.placements(q, fingers), self._padding):
            yield geo, T, self.margin + pad, self.margin + pad + e

    def inside(self, points: np.ndarray, q: np.ndarray, fingers: np.ndarray | None = None,
               extra: np.ndarray | float = 0.0) -> np.ndarray:
        """(N,) bool: which points (N, 3) [m] lie inside the inflated robot, each point's inflation
        grown by `extra` (N,) [m] (a noisy point's uncertainty)."""
        pts = np.asarray(points, float).reshape(-1, 3)
        out = np.zeros(len(pts), bool)
        for geo, T, _, m in self._inflated(len(pts), q, fingers, extra):
            local = (pts - T[:3, 3]) @ T[:3, :3]
            if isinstance(geo, coal.Capsule):
                on_axis = np.zeros_like(local)
                on_axis[:, 2] = np.clip(local[:, 2], -geo.halfLength, geo.halfLength)
                out |= np.linalg.norm(local - on_axis, axis=1) <= geo.radius + m
            elif isinstance(geo, coal.Box):
                out |= np.all(np.abs(local) <= np.asarray(geo.halfSide) + m[:, None], axis=1)
            elif isinstance(geo, coal.Sphere):
                out |= np.linalg.norm(local, axis=1) <= geo.radius + m
            else:  # pragma: no cover - the Panda's collision model holds capsules and boxes only
                raise TypeError(f"self filter: no rule for {type(geo).__name__}")
        return out

    def shadowed(self, points: np.ndarray, origin: np.ndarray, q: np.ndarray, fingers: np.ndarray | None = None,
                 extra: np.ndarray | float = 0.0) -> np.ndarray:
        """(N,) bool: which points (N, 3) [m] the camera at `origin` (3,) sees past the inflated
        robot: the ray to them grazes it (as MoveIt's self filter removes the robot's shadow). A
        noisy sensor's pixels at the robot's silhouette mix the robot's depth with what lies
        behind it; these are such points. Boxes are taken as their circumscribed spheres; a body
        the camera is on (within its inflation) casts no shadow."""
        pts = np.asarray(points, float).reshape(-1, 3)
        c = np.asarray(origin, float)
        out = np.zeros(len(pts), bool)
        for geo, T, own, m in self._inflated(len(pts), q, fingers, extra):
            if isinstance(geo, coal.Capsule):
                axis = T[:3, 2] * geo.halfLength
                a, b, r = T[:3, 3] - axis, T[:3, 3] + axis, geo.radius
            else:
                half = np.asarray(geo.halfSide) if isinstance(geo, coal.Box) else np.zeros(3)
                a = b = T[:3, 3]
                r = float(np.linalg.norm(half)) + (geo.radius if isinstance(geo, coal.Sphere) else 0.0)
            if _segment_distance(c, c[None], a, b)[0] <= r + own:
                continue  # the camera rides on this body (the wrist camera): its rays start beside it
            out |= _segment_distance(c, pts, a, b) <= r + m
        return out


def _segment_distance(c: np.ndarray, p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) distances [m] between the segments c-p (c (3,), p (N, 3)) and a-b (3,) each."""
    d1, d2, r = p - c, b - a, c - a
    aa = np.einsum("ij,ij->i", d1, d1)
    ee = float(d2 @ d2)
    ff = float(d2 @ r)
    bb = d1 @ d2
    cc = d1 @ r
    denom = aa * ee - bb * bb
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > 1e-12, np.clip((bb * ff - cc * ee) / denom, 0.0, 1.0), 0.0)
        t = (bb * s + ff) / ee if ee > 1e-12 else np.zeros_like(s)
    t = np.clip(t, 0.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(aa > 1e-12, np.clip((t * bb - cc) / aa, 0.0, 1.0), 0.0)
    closest = c + s[:, None] * d1 - (a + t[:, None] * d2)
    return np.linalg.norm(closest, axis=1)


class VoxelMap:
    """Occupied voxels (of `resolution` [m]) fused over views; world frame."""

    def __init__(self, config: PerceptionConfig):
        self.cfg = config
        self._keys = np.empty((0, 3), np.int64)

    def __len__(self) -> int:
        return len(self._keys)

    @property
    def centres(self) -> np.ndarray:
        """(N, 3) [m] the occupied voxels' centres."""
        return (self._keys + 0.5) * self.cfg.resolution

    def component(self, points: np.ndarray, reach: float) -> np.ndarray | None:
        """The centres (M, 3) [m] of the occupied voxels connected (26-neighbourhood) to those of
        `points` (N, 3) [m], the points' own voxels included; None when that component spans more
        than `reach` [m] horizontally (the points belong to something larger)."""
        res = self.cfg.resolution
        seeds = self.keys_of(points)
        pad = int(np.ceil(reach / res)) + 1
        lo, hi = seeds.min(axis=0) - pad, seeds.max(axis=0) + pad
        near = self._keys[np.all((self._keys >= lo) & (self._keys <= hi), axis=1)]
        grid = np.zeros(tuple(hi - lo + 1), bool)
        grid[tuple((near - lo).T)] = True
        grid[tuple((seeds - lo).T)] = True
        labels, _ = label(grid, structure=np.ones((3, 3, 3), bool))
        keys = np.argwhere(np.isin(labels, np.unique(labels[tuple((seeds - lo).T)]))) + lo
        span = (keys.max(axis=0) - keys.min(axis=0) + 1) * res
        return None if max(span[0], span[1]) > reach else (keys + 0.5) * res

    def clear(self) -> None:
        self._keys = np.empty((0, 3), np.int64)

    def keys_of(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) int64: the voxel of each point (N, 3) [m]."""
        return voxel_keys(points, self.cfg.resolution)

    def add(self, points: np.ndarray) -> None:
        keys = np.vstack([self._keys, self.keys_of(points)])
        _, first = np.unique(packed_keys(keys), return_index=True)
        self._keys = keys[first]

    def drop(self, mask: np.ndarray) -> None:
        """Forget the voxels where mask (N,) is True."""
        self._keys = self._keys[~np.asarray(mask, bool)]

    def seen_through(self, camera: PinholeCamera, depth: np.ndarray) -> np.ndarray:
        """(N,) bool: the voxels this view sees past: the nearest depth around their pixel (3 x 3,
        so that a thin object's edge voxels, whose centres fall just off its silhouette, stay)
        lies `see_through` beyond them, or their own pixel shows the table beyond them (a voxel
        that low is within `see_through` of the table). A pixel without depth sees nothing."""
        if not len(self._keys):
            return np.zeros(0, bool)
        centres = self.centres
        uv, z = camera.project(centres)
        h, w = depth.shape
        idx = np.flatnonzero((z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h))
        ij = np.floor(uv[idx]).astype(int)
        d = np.asarray(depth, float)
        d = np.where(np.isfinite(d) & (d > 0) & (d < self.cfg.max_depth), d, 0.0)  # no depth: 0
        own = d[ij[:, 1], ij[:, 0]]
        near = minimum_filter(d, size=3, mode="nearest")[ij[:, 1], ij[:, 0]]  # a hole nearby wins: 0
        z_in = z[idx]
        on_table = self.cfg.table_claims(camera.unproject(uv[idx], own)[:, 2], own)
        out = np.zeros(len(z), bool)
        out[idx] = ((near > 0) & (near > z_in + self.cfg.see_through)) | ((own > 0) & on_table & (own > z_in))
        return out

    def octree(self, keep: np.ndarray | None = None) -> coal.OcTree | None:
        """The voxels (where `keep` (N,) is True, all by default) as a coal OcTree, None when empty."""
        pts = self.centres if keep is None else self.centres[np.asarray(keep, bool)]
        return coal.makeOctree(pts, self.cfg.resolution) if len(pts) else None


class PerceivedScene:
    """The scene as the robot's cameras show it: `integrate` each view with the joints and finger
    openings it was taken at; `occupied` are the fused voxel centres (N, 3) [m]."""

    def __init__(self, panda: PinocchioPanda, config: PerceptionConfig = PerceptionConfig()):
        self.cfg = config
        self.robot = SelfFilter(panda, config.self_margin)
        self.voxels = VoxelMap(config)

    @property
    def occupied(self) -> np.ndarray:
        return self.voxels.centres

    def view_points(self, camera: PinholeCamera, depth: np.ndarray, q: np.ndarray,
                    fingers: np.ndarray | None = None, *, per_voxel: bool = False) -> np.ndarray:
        """The points (N, 3) of one view that are neither the robot's nor the table's; per_voxel:
        only the first point of each voxel, which decides for its voxel (what the map stores; the
        self filter then runs once a voxel)."""
        cfg = self.cfg
        noisy = cfg.depth_sigma > 0
        pts = depth_points(camera, depth, cfg.max_depth, speckle_free(depth, cfg) if noisy else None)
        z = camera.project(pts)[1] if noisy else np.zeros(len(pts))
        kept = ~cfg.table_claims(pts[:, 2], z)
        pts, z = pts[kept], z[kept]
        if per_voxel:
            _, first = np.unique(packed_keys(self.voxels.keys_of(pts)), return_index=True)
            first = np.sort(first)
            pts, z = pts[first], z[first]
        extra = 3.0 * cfg.sigma(z)
        robot = self.robot.inside(pts, q, fingers, extra)
        if noisy:
            robot |= self.robot.shadowed(pts, camera.T_world_cam[:3, 3], q, fingers, extra)
        return pts[~robot]

    def integrate(self, views: Sequence[tuple[PinholeCamera, np.ndarray]], q: np.ndarray,
                  fingers: np.ndarray | None = None, held: "np.ndarray | None" = None) -> None:
        """Fuse views (camera, depth (H, W) [m]) taken, in order, at joints q (7,) and finger
        openings (2,) [m]; `held` (2, 3): the corners (lo, hi) of the box the held object fills,
        whose points are the robot's now."""
        for camera, depth in views:
            self.voxels.drop(self.voxels.seen_through(camera, depth))
            pts = self.view_points(camera, depth, q, fingers, per_voxel=True)
            if held is not None:
                pts = pts[~_in_box(pts, held)]
            self.voxels.add(pts)
        stored = self.voxels.centres  # what the robot (or its held object) has come to fill
        gone = self.robot.inside(stored, q, fingers)
        if held is not None:
            gone |= _in_box(stored, held)
        self.voxels.drop(gone)


#: voxel keys are packed into one int64 each, KEY_BITS bits a coordinate (offset to be positive)
KEY_BITS = 21


def voxel_keys(points: np.ndarray, resolution: float) -> np.ndarray:
    """(N, 3) int64: the voxel (of `resolution` [m]) of each point (N, 3) [m]."""
    return np.floor(np.asarray(points, float).reshape(-1, 3) / resolution).astype(np.int64)


def packed_keys(keys: np.ndarray) -> np.ndarray:
    """(N,) int64 codes of voxel keys (N, 3), one per voxel, sorted as the keys (x, then y, z)."""
    k = np.asarray(keys, np.int64) + (1 << (KEY_BITS - 1))
    return (k[:, 0] << (2 * KEY_BITS)) | (k[:, 1] << KEY_BITS) | k[:, 2]


def _in_box(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    lo, hi = np.asarray(box, float)
    return np.all((points >= lo) & (points <= hi), axis=1)
