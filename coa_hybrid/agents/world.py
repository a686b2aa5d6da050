"""The perceived world of the verified agent: the cell's depth views fused into a voxel map
(`planners.perception`), split into the target's cluster and the rest of the scene, in a
collision world with the calibrated table. It knows no object by name: the target is the
cluster the verified chain's object box holds, and once grasped a box the size of that cluster
rides on the hand."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import label

from coa_hybrid.sim.cell import Cell
from coa_hybrid.sim.env import CameraFrame
from coa_hybrid.sim.scene import TABLE
from planners.collision import CollisionWorld
from planners.perception import PerceivedScene, PerceptionConfig, packed_keys, voxel_keys
from planners.shapes import Shape, box_shape
from robots.cameras import PinholeCamera
from robots.pinocchio_panda import PinocchioPanda

#: the cameras whose depth builds the world: the fixed front and side views and the wrist's
PERCEPTION_CAMERAS = ("front", "side", "wrist")
#: the obstacle names of the perceived world: the target's cluster, and the rest
TARGET, SCENE = "target", "scene"
#: a target's box is its cluster's extent grown by this horizontally and upwards [m], and reaches
#: down to the table: one view shows part of an object, the others the rest of it
TARGET_MARGIN = 0.02
#: a held object's box is its cluster's half extents grown by this [m] (one view shows part of it),
#: and the points within HELD_MARGIN of that box are the robot's
HELD_GROWTH, HELD_MARGIN = 0.01, 0.015
#: for this long after a release [s], points in the held object's box are still the robot's (the
#: object falls out of it)
RELEASE_GRACE = 0.6
#: the widest [m] (horizontally) a connected blob of voxels may be and still be one object
OBJECT_REACH = 0.12
#: the fewest points of a cluster that count as an object in a box
MIN_CLUSTER_POINTS = 4
#: points that ride with the hand are the held object's (a part of it the box missed: the views saw
#: little of it when it was grasped): a connected blob within RIDE_REACH [m] of the held object's box,
#: compared once the hand has moved RIDE_MOTION [m] (more than an object is across), that the hand's
#: frame had (RIDE_SHARE of its voxels, to a voxel) and the world had not (at most STILL_SHARE)
RIDE_REACH, RIDE_MOTION, RIDE_SHARE, STILL_SHARE = 0.05, 0.05, 0.7, 0.3
#: the 26 neighbours of a voxel and itself
_AROUND = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)])


@dataclass(frozen=True)
class Snapshot:
    """Where points were, for `riding`: T_hand (4, 4) the hand's frame then, hand_keys the packed
    voxels (sorted) of the points near the held object in that frame, world_keys the packed voxels
    (sorted) of the whole map."""

    T_hand: np.ndarray
    hand_keys: np.ndarray
    world_keys: np.ndarray


def _hand_keys(points: np.ndarray, T_hand: np.ndarray, resolution: float) -> np.ndarray:
    """(N, 3) int64: the voxel of each world point (N, 3) [m] in the hand's frame T_hand (4, 4)."""
    return voxel_keys((np.asarray(points, float) - T_hand[:3, 3]) @ T_hand[:3, :3], resolution)


def _had(keys: np.ndarray, known: np.ndarray) -> np.ndarray:
    """(N,) bool: whether a voxel next to (or at) each key (N, 3) is among the packed `known`."""
    out = np.zeros(len(keys), bool)
    for d in _AROUND:
        out |= np.isin(packed_keys(keys + d), known)
    return out


def snapshot(T_hand: np.ndarray, near: np.ndarray, occupied: np.ndarray, resolution: float) -> Snapshot:
    """The points near the held object (N, 3) in the hand's frame T_hand, and the map's (M, 3) [m]."""
    return Snapshot(np.array(T_hand, float), np.unique(packed_keys(_hand_keys(near, T_hand, resolution))),
                    np.unique(packed_keys(voxel_keys(occupied, resolution))))


def riding(before: Snapshot, points: np.ndarray, T_hand: np.ndarray, resolution: float) -> np.ndarray:
    """(N,) bool: the points (N, 3) [m] of the blobs (26-connected voxels) that rode with the hand
    since `before`: of a blob's voxels, RIDE_SHARE or more had a point of then next to them in the
    hand's frame now (T_hand (4, 4)), and at most STILL_SHARE in the world. A blob that stood still
    was there before (a wall the hand slid along too); one the views see for the first time, the
    hand's frame did not have (the hand moved further than an object is across)."""
    out = np.zeros(len(points), bool)
    if not len(points):
        return out
    here = voxel_keys(points, resolution)
    lo = here.min(axis=0) - 1
    grid = np.zeros(tuple(here.max(axis=0) - lo + 2), bool)
    grid[tuple((here - lo).T)] = True
    labels = label(grid, structure=np.ones((3, 3, 3), bool))[0][tuple((here - lo).T)]
    carried = _had(_hand_keys(points, T_hand, resolution), before.hand_keys)
    still = _had(here, before.world_keys)
    for blob in np.unique(labels):
        members = labels == blob
        if carried[members].mean() >= RIDE_SHARE and still[members].mean() <= STILL_SHARE:
            out |= members
    return out


@dataclass(frozen=True)
class Cluster:
    """The points (N, 3) [m] of one object as the depth shows it, and their box (lo, hi) (2, 3);
    `free`: it stands apart (its voxels connect to nothing wider than an object), not part of
    something larger such as a container it lies in."""

    points: np.ndarray
    free: bool = True

    @property
    def lo(self) -> np.ndarray:
        return self.points.min(axis=0)

    @property
    def hi(self) -> np.ndarray:
        return self.points.max(axis=0)

    @property
    def centre(self) -> np.ndarray:
        return 0.5 * (self.lo + self.hi)

    def box(self, margin: float = TARGET_MARGIN, floor: float = 0.0) -> np.ndarray:
        """(lo, hi) (2, 3) [m] of the object: the cluster grown by `margin`, down to `floor`."""
        lo, hi = self.lo - margin, self.hi + margin
        lo[2] = floor
        return np.stack([lo, hi])


class PerceivedWorld:
    """`perceive()` fuses the cell's views now; `world` is the collision world the verifier, the
    safety filter and the planner check against; `target` is the segment's object."""

    def __init__(self, cell: Cell, panda: PinocchioPanda, config: PerceptionConfig = PerceptionConfig(),
                 cameras: tuple[str, ...] = PERCEPTION_CAMERAS):
        self.cell, self.cameras = cell, cameras
        self.cfg = config
        self.scene = PerceivedScene(panda, config)
        self.world = CollisionWorld(panda, support=TABLE)
        self.world.set_obstacles([cell.workspace.table])
        self.target: Cluster | None = None
        self.held: Shape | None = None  # the held object's box
        self._ride: Snapshot | None = None  # where the points near it were, for `riding`
        self._released: tuple[np.ndarray, float] | None = None  # the box it fell out of, and until when
        self.frames: dict[str, CameraFrame] = {}  # the depth views of the last perceive()

    def held_box(self) -> np.ndarray | None:
        """(lo, hi) (2, 3) [m]: where the held object's points may lie now (it rides on the hand)."""
        if self.held is None:
            if self._released is not None and self.cell.t < self._released[1]:
                return self._released[0]
            return None
        T = self.world.held_pose(self.cell.q)
        half = np.abs(T[:3, :3]) @ np.asarray(self.held.size) + HELD_MARGIN  # the axis-aligned box around it
        return np.stack([T[:3, 3] - half, T[:3, 3] + half])

    def perceive(self) -> None:
        """Fuse each camera's depth now, and update the collision world."""
        q, fingers = self.cell.q, self.cell.proprio()[7:9]
        held = self.held_box()
        self.frames = {name: self.cell.render(name, rgb=False, depth=True) for name in self.cameras}
        self.scene.integrate([(f.camera, f.depth) for f in self.frames.values()], q, fingers, held=held)
        if self.held is not None:
            self._take_riders()
        self._update()

    def _take_riders(self) -> None:
        """Once the hand has moved RIDE_MOTION since the last snapshot: the points that rode with it
        (`riding`) and are not part of something larger than an object join the held object's box
        (grown in its own frame to hold them) and leave the scene."""
        T = self.world.held_pose(self.cell.q)
        before = self._ride
        if before is not None and np.linalg.norm(T[:3, 3] - before.T_hand[:3, 3]) < RIDE_MOTION:
            return
        res, pts = self.cfg.resolution, self.scene.occupied
        near = self._near_held(pts)
        ride = np.flatnonzero(near)[riding(before, pts[near], T, res)] if before is not None else np.zeros(0, int)
        if len(ride) >= MIN_CLUSTER_POINTS and self.scene.voxels.component(pts[ride], OBJECT_REACH) is not None:
            local = (pts[ride] - T[:3, 3]) @ T[:3, :3]
            half = np.asarray(self.held.size)
            a, b = np.minimum(-half, local.min(axis=0) - res / 2), np.maximum(half, local.max(axis=0) + res / 2)
            if np.all(b - a <= OBJECT_REACH):
                pose = T.copy()
                pose[:3, 3] = T[:3, :3] @ (0.5 * (a + b)) + T[:3, 3]
                self.held = Shape(TARGET, "box", tuple(0.5 * (b - a)), pose)
                self.world.attach([self.held], self.cell.q)
                gone = np.zeros(len(pts), bool)
                gone[ride] = True
                self.scene.voxels.drop(gone)
                pts = self.scene.occupied
                near = self._near_held(pts)
        self._ride = snapshot(T, pts[near], pts, res)

    def _near_held(self, pts: np.ndarray) -> np.ndarray:
        """(N,) bool: the points (N, 3) [m] within RIDE_REACH of the held object's box."""
        lo, hi = self.held_box()
        return np.all((pts >= lo - RIDE_REACH) & (pts <= hi + RIDE_REACH), axis=1)

    def _update(self) -> None:
        pts = self.scene.occupied
        in_target = np.zeros(len(pts), bool)
        if self.target is not None and self.held is None:
            lo, hi = self.target.box(floor=self.cell.workspace.table_z)
            in_target = np.all((pts >= lo) & (pts <= hi), axis=1)
        self.world.set_clouds({SCENE: self.scene.voxels.octree(~in_target),
                               TARGET: self.scene.voxels.octree(in_target) if in_target.any() else None})

    def cluster_in_box(self, box: tuple[float, float, float, float], camera: PinholeCamera,
                       depth: np.ndarray) -> Cluster | None:
        """The object a box (x0, y0, x1, y1) [px] of `camera` holds: the points of its pixels that
        stand above the table and are not the robot's, with the fused voxels connected to them
        while they stay object-sized (OBJECT_REACH); None when too few do."""
        h, w = depth.shape
        x0, y0, x1, y1 = (int(np.clip(round(v), 0, lim)) for v, lim in zip(box, (w, h, w, h)))
        if x1 <= x0 or y1 <= y0:
            return None
        crop = np.zeros_like(depth)
        crop[y0:y1, x0:x1] = depth[y0:y1, x0:x1]
        pts = self.scene.view_points(camera, crop, self.cell.q, self.cell.proprio()[7:9])
        if len(pts) < MIN_CLUSTER_POINTS:
            return None
        whole = self.scene.voxels.component(pts, OBJECT_REACH)  # what the other views add to it
        return Cluster(pts, free=False) if whole is None else Cluster(np.vstack([pts, whole]))

    def set_target(self, cluster: Cluster | None) -> None:
        """The segment's object: a cluster that overlaps the current target adds to it (each view
        shows another part of the same object), another one replaces it."""
        old = self.target
        if cluster is not None and old is not None:
            lo, hi = old.box(floor=self.cell.workspace.table_z)
            if np.all((cluster.centre >= lo) & (cluster.centre <= hi)):
                cluster = Cluster(np.vstack([old.points, cluster.points]), old.free and cluster.free)
        self.target = cluster
        self._update()

    def attach(self) -> None:
        """The target is in the hand: a box of its cluster's size rides on it, centred between the
        fingers (a 4 cm box when there is no target); its points leave the scene."""
        tcp = self.cell.tcp_pose()[:3, 3]
        half = np.full(3, 0.02)
        if self.target is not None:
            half = np.maximum(0.5 * (self.target.hi - self.target.lo), 0.005) + HELD_GROWTH
            box = self.target.box(floor=self.cell.workspace.table_z)
            self.scene.voxels.drop(np.all((self.scene.occupied >= box[0]) & (self.scene.occupied <= box[1]), axis=1))
        self.held = box_shape(TARGET, tcp, half)
        self.world.attach([self.held], self.cell.q)
        self._ride = None
        self.target = None
        self._update()

    def detach(self) -> None:
        """The hand let go: the object falls out of its box (still the robot's for RELEASE_GRACE)."""
        self._released = (self.held_box(), self.cell.t + RELEASE_GRACE) if self.held is not None else None
        self.world.detach()
        self.held, self._ride = None, None
        self._update()


def face_yaw(points_xy: np.ndarray, step: float = np.radians(3.0)) -> float:
    """The yaw [rad, 0..pi/2) of the smallest rectangle around horizontal points (N, 2): the
    direction of an object's faces as seen from above."""
    best, best_area = 0.0, np.inf
    for a in np.arange(0.0, np.pi / 2, step):
        c, s = np.cos(a), np.sin(a)
        u = points_xy @ np.array([[c, -s], [s, c]])
        area = np.ptp(u[:, 0]) * np.ptp(u[:, 1])
        if area < best_area:
            best, best_area = float(a), area
    return best


def support_height(points: np.ndarray, xy: np.ndarray, radius: float) -> float:
    """The highest perceived point [m] within `radius` [m] of the horizontal position xy (2,)
    (0 where there is none)."""
    near = np.linalg.norm(points[:, :2] - np.asarray(xy)[:2], axis=1) < radius
    return float(points[near, 2].max()) if near.any() else 0.0


