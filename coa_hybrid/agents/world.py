"""The perceived world of the verified agent: the cell's depth views fused into a voxel map
(`planners.perception`), split into the target's cluster and the rest of the scene, in a
collision world with the calibrated table. It knows no object by name: the target is the
cluster the verified chain's object box holds, and once grasped a box the size of that cluster
rides on the hand."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coa_hybrid.sim.cell import Cell
from coa_hybrid.sim.env import CameraFrame
from coa_hybrid.sim.scene import TABLE
from planners.collision import CollisionWorld
from planners.perception import PerceivedScene, PerceptionConfig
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
        self._update()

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
        self.target = None
        self._update()

    def detach(self) -> None:
        """The hand let go: the object falls out of its box (still the robot's for RELEASE_GRACE)."""
        self._released = (self.held_box(), self.cell.t + RELEASE_GRACE) if self.held is not None else None
        self.world.detach()
        self.held = None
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


