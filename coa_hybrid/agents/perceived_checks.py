"""The chain checked in the perceived world: each affordance of the policy's chain against what
the cell's depth shows (`agents.world.PerceivedWorld`), and what the checks remember for the
fallback (the last verified grasp and the object it was verified on, the last verified release,
where the hand let objects go).

- object: the box holds a blob standing above the table (grown through the fused voxels), not
  one the hand put into something (E_OBJECT_NOT_SEEN, E_OBJECT_PLACED);
- grasp: lifted by depth (or as last seen, where the hand hides it now), on something perceived
  (E_GRASP_EMPTY), then IK and coal against the perceived world; a rejected grasp is refined onto
  the verified object's blob (R_GRASP_ON_OBJECT);
- spatial: along each pixel's ray, the first place where the held object rests on perceived
  support clear of the scene;
- movement: lifted and verified (re-planned by OMPL where unsafe) by the shared `ChainVerifier`.
"""

from __future__ import annotations

from collections import Counter

import coal
import numpy as np

from coa_hybrid.affordances.lifting import lift_grasp, lift_movement, lift_surface
from coa_hybrid.affordances.types import AffordanceChain
from coa_hybrid.agents.planner.chain import GraspTarget, cluster_grasp, grasp_target
from coa_hybrid.agents.supervision import VERIFIED_KINDS
from coa_hybrid.agents.verified import VerifiedChain, refined_chain
from coa_hybrid.agents.world import TARGET, Cluster, PerceivedWorld, support_height
from coa_hybrid.constants import gripper_open
from coa_hybrid.sim.cell import Cell
from planners.poses import tcp_yaw
from planners.shapes import box_shape
from planners.verify import PAD_HALF_WIDTH, ChainVerifier, Verdict, VerifierConfig, skipped
from robots.cameras import PinholeCamera
from robots.pinocchio_panda import PinocchioPanda

#: the hand opens this high [m] above the highest perceived point within RELEASE_RADIUS of the placement
RELEASE_CLEARANCE = 0.09
RELEASE_RADIUS = 0.12
#: the hand may open its held object only this near [m] (horizontally) the verified release point
RELEASE_REACH = 0.05
#: a placement is checked for the held object resting there, lifted this much off its support [m],
#: searched along the pixel's ray up to REST_REACH beyond the surface it shows
REST_LIFT, REST_REACH = 0.006, 0.3
#: the least share of a resting object's footprint that support must hold
SUPPORT_SHARE = 0.5
#: a verified grasp this close [m] to the target's cluster (horizontally) is taken onto the cluster
CLUSTER_REACH = 0.04
#: a grasp closes on something only if a perceived point lies this near it [m] (horizontally, and
#: no higher than this above it)
GRASP_REACH = 0.03
#: a blob this near [m] (horizontally) where the hand let an object go, and part of something larger
#: (the container it was put in), is one already placed
PLACED_REACH = 0.10


def _box_collides(scene: coal.OcTree | None, centre: np.ndarray, half: np.ndarray) -> bool:
    """Whether a box (centre (3,), half extents (3,) [m]) meets the scene's octree."""
    if scene is None:
        return False
    req, res = coal.CollisionRequest(), coal.CollisionResult()
    coal.collide(box_shape("rest", centre, half).coal_geometry(), coal.Transform3s(np.eye(3), centre), scene,
                 coal.Transform3s(), req, res)
    return res.isCollision()


class PerceivedChecks:
    """`verify` checks a chain; `grasp`, `grasp_cluster`, `release` and `placed` are what the
    fallback executes and what later checks remember; `movement` is the last lifted movement."""

    def __init__(self, cell: Cell, world: PerceivedWorld, panda: PinocchioPanda, config: VerifierConfig):
        self.cell, self.world = cell, world
        self.verifier = ChainVerifier(panda, world.world, config)
        self.verdict_counts: dict[str, Counter] = {k: Counter() for k in VERIFIED_KINDS}
        self.grasp: GraspTarget | None = None  # the last verified grasp of the segment's target
        self.seen_grasp: np.ndarray | None = None  # its points (k, 3) when last seen, before the hand hid them
        self.grasp_cluster: Cluster | None = None  # the target's cluster when that grasp was verified
        self.release: np.ndarray | None = None  # the last verified release point
        self.placed: list[np.ndarray] = []  # where (xy [m]) the hand let each object go
        self.movement: np.ndarray | None = None  # the last decision's lifted movement (m, 3), or None

    def query(self, holding: bool):
        """Near the target: it ignored (the fingers close on it), the table at the contact margin."""
        return self.verifier.near_query(None if holding else TARGET)

    def progress(self, holding: bool) -> tuple[tuple, float]:
        """The segment and how far it is from its goal [m]: the TCP from the target (pick), the
        TCP from the verified release point, horizontally (place)."""
        tcp = self.cell.tcp_pose()[:3, 3]
        if holding:
            goal = self.release
            return ("place",), 0.0 if goal is None else float(np.linalg.norm(tcp[:2] - goal[:2]))
        target = self.world.target
        return ("pick",), 0.0 if target is None else float(np.linalg.norm(tcp - target.centre))

    def opens_too_early(self, acts: np.ndarray) -> bool:
        """Whether a chunk (k, 8) would open the hand holding its object away from the verified
        release point (further than RELEASE_REACH horizontally, or with none verified)."""
        if not any(gripper_open(g) for g in acts[:, 7]):
            return False
        tcp = self.cell.tcp_pose()[:3, 3]
        return self.release is None or np.linalg.norm(tcp[:2] - self.release[:2]) >= RELEASE_REACH

    def forget_grasp(self) -> None:
        """The segment's grasp is done with (the object was let go of)."""
        self.grasp = self.seen_grasp = self.grasp_cluster = None

    def let_go(self) -> None:
        """The hand put its object down here."""
        self.placed.append(self.cell.tcp_pose()[:2, 3].copy())
        self.forget_grasp()

    def _verify_object(self, chain: AffordanceChain, camera: PinholeCamera, depth: np.ndarray, holding: bool
                       ) -> tuple[Verdict, Cluster | None]:
        if chain.object is None:
            return skipped("object"), None
        if holding:
            return skipped("object", "an object is already held"), None
        cluster = self.world.cluster_in_box(chain.object.box, camera, depth)
        if cluster is None:
            return Verdict("object", "rejected", "E_OBJECT_NOT_SEEN",
                           f"box {np.round(chain.object.box, 1).tolist()} holds nothing above the table"), None
        done = [p for p in self.placed if np.linalg.norm(cluster.centre[:2] - p) < PLACED_REACH]
        if done and not cluster.free:
            return Verdict("object", "rejected", "E_OBJECT_PLACED",
                           f"box holds the object put down at {np.round(done[0], 3).tolist()}, in what it was "
                           f"put into"), None
        return Verdict("object", "accepted", "OK", f"box holds {len(cluster.points)} points above the table, "
                       f"centred at {np.round(cluster.centre, 3).tolist()}", world=cluster.centre[None]), cluster

    def _verify_spatial(self, chain: AffordanceChain, camera: PinholeCamera, depth: np.ndarray
                        ) -> tuple[Verdict, np.ndarray | None]:
        """Each placement pixel's ray, from the surface it shows on: the first place along it where
        the held object rests on perceived support, clear of the perceived scene (a pixel that shows
        a bin's near wall rests beyond it, on the floor the other views show)."""
        pts, on = lift_surface(camera, chain.spatial.uv, depth, support_z=self.cell.workspace.table_z)
        held = self.world.held
        half = np.asarray(held.size) if held is not None else np.full(3, 0.02)
        occupied, scene = self.world.scene.occupied, self.world.scene.voxels.octree()
        keep, dropped, why = [], [], []
        for i, (p, seen) in enumerate(zip(pts, on)):
            rest = self._rest_on_ray(camera, p, half, occupied, scene) if seen else None
            if not seen:
                dropped.append(i), why.append(f"point {i} shows no surface")
            elif rest is None:
                dropped.append(i), why.append(f"point {i} {np.round(p, 3).tolist()}: no room for the object")
            else:
                keep.append(rest)
        if not keep:
            return Verdict("spatial", "rejected", "E_SPATIAL_UNSAFE", "; ".join(why)), None
        keep_arr = np.array(keep)  # the release: the kept rest nearest their mean (itself verified)
        release = keep_arr[np.argmin(np.linalg.norm(keep_arr - keep_arr.mean(axis=0), axis=1))].copy()
        release[2] = support_height(self.world.scene.occupied, release, RELEASE_RADIUS) + RELEASE_CLEARANCE
        return Verdict("spatial", "refined" if dropped else "accepted", "R_SPATIAL_DROPPED" if dropped else "OK",
                       f"room for the object, release at {np.round(release, 3).tolist()}"
                       + (f"; dropped: {'; '.join(why)}" if why else ""),
                       world=np.array(keep), dropped=tuple(dropped)), release

    def _rest_on_ray(self, camera: PinholeCamera, surface: np.ndarray, half: np.ndarray, occupied: np.ndarray,
                     scene: coal.OcTree | None) -> np.ndarray | None:
        """The centre (3,) of the object (half extents (3,) [m]) resting on the ray through
        `surface` (3,), at or beyond it: free of the scene, its footprint held by support (at
        least SUPPORT_SHARE of it: a bin's rim does not hold it); None within REST_REACH."""
        ray = surface - camera.T_world_cam[:3, 3]
        ray /= np.linalg.norm(ray)
        res = self.world.scene.cfg.resolution
        cells = np.prod(np.maximum(np.round(2 * half[:2] / res), 1.0))
        for s in np.arange(0.0, REST_REACH, res):
            p = surface + s * ray
            centre = np.array([p[0], p[1], p[2] + half[2] + REST_LIFT])
            bottom = centre[2] - half[2]
            under = np.all(np.abs(occupied[:, :2] - centre[:2]) <= half[:2], axis=1) & \
                (occupied[:, 2] >= bottom - 2 * res) & (occupied[:, 2] <= bottom + res / 2)
            if not under.any():
                continue
            held = len(np.unique(np.floor((occupied[under, :2] - centre[:2] + half[:2]) / res), axis=0))
            if held >= SUPPORT_SHARE * cells and not _box_collides(scene, centre, half):
                return centre
        return None

    def verify(self, chain: AffordanceChain, camera: PinholeCamera, depth: np.ndarray, *, holding: bool,
               seed: int) -> VerifiedChain:
        """The chain checked and refined; seed: the movement's re-planning seed."""
        self.movement = None
        v, q = self.verifier, self.cell.commanded_q
        verdicts: dict[str, Verdict] = {}
        verdicts["object"], cluster = self._verify_object(chain, camera, depth, holding)
        if cluster is not None:
            self.world.set_target(cluster)
        if chain.grasp is None:
            verdicts["grasp"] = skipped("grasp")
        elif holding:
            verdicts["grasp"] = skipped("grasp", "the object is already held")
        else:
            pts, on = lift_grasp(camera, chain.grasp.uv, depth, None, self.cell.workspace.table_z)
            surface = lift_surface(camera, chain.grasp.uv[:1], depth)[0]
            on[0] &= not self.world.scene.robot.inside(surface, self.cell.q, self.cell.proprio()[7:9])[0]
            if not on[0] and self.seen_grasp is not None:
                pts, on = self.seen_grasp, np.ones(len(self.seen_grasp), bool)  # the hand hides it now
            verdicts["grasp"] = self._grasp_on_something(pts) or v.verify_grasp(pts, q, TARGET,
                                                                                 lifted_on_surface=on)
            if on[0] and verdicts["grasp"].usable:
                self.seen_grasp = pts
            elif not verdicts["grasp"].usable:
                verdicts["grasp"] = self._grasp_on_target(verdicts["grasp"], q)
        release = None
        if chain.spatial is None:
            verdicts["spatial"] = skipped("spatial")
        else:
            verdicts["spatial"], release = self._verify_spatial(chain, camera, depth)
        verdicts["movement"] = skipped("movement") if chain.movement is None else self._verify_movement(
            chain, camera, depth, verdicts, holding, seed)
        for k, vd in verdicts.items():
            self.verdict_counts[k][vd.status] += 1
        if chain.empty:
            verdicts["chain"] = Verdict("chain", "rejected", "E_EMPTY_CHAIN", "the policy's chain is empty")
        if verdicts["grasp"].usable:
            self.grasp = self._fallback_grasp(verdicts["grasp"].world)
            target = self.world.target
            near = target is not None and np.linalg.norm(target.centre[:2] - self.grasp.point[:2]) < CLUSTER_REACH
            self.grasp_cluster = target if near else None
        if release is not None:
            self.release = release
        return VerifiedChain(chain, refined_chain(chain, verdicts, camera), verdicts)

    def _grasp_on_something(self, points: np.ndarray) -> Verdict | None:
        """None when something perceived stands between where the fingers close (within
        GRASP_REACH of the grasp point (3,) horizontally, above the table, up to GRASP_REACH over
        it); else the rejection: a grasp on bare table closes on nothing."""
        p = np.asarray(points, float).reshape(-1, 3)[0]
        stored = [self.world.scene.occupied] + ([self.world.target.points] if self.world.target is not None else [])
        pts = np.vstack(stored)
        near = (np.linalg.norm(pts[:, :2] - p[:2], axis=1) < GRASP_REACH) & (pts[:, 2] < p[2] + GRASP_REACH)
        if near.any():
            return None
        return Verdict("grasp", "rejected", "E_GRASP_EMPTY",
                       f"nothing perceived within {GRASP_REACH * 100:.0f} cm of the grasp at "
                       f"{np.round(p, 3).tolist()}: the fingers would close on nothing")

    def _grasp_on_target(self, rejected: Verdict, q: np.ndarray) -> Verdict:
        """A rejected grasp refined onto the segment's verified object: the grasp of its depth
        blob (centred above its footprint, closing on its faces), checked like any grasp by IK
        and coal; the rejection stands when there is no blob or that grasp fails too."""
        target = self.world.target
        if target is None:
            return rejected
        g = cluster_grasp(target.points, self.cell.workspace.table_z, tcp_yaw(self.cell.tcp_pose()))
        for yaw in g.yaws[:2]:  # the two closing lines (each verified with its half turn)
            axis = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
            alt = self.verifier.verify_grasp(np.stack([g.point, g.point - PAD_HALF_WIDTH * axis,
                                                       g.point + PAD_HALF_WIDTH * axis]), q, TARGET)
            if alt.usable:
                return Verdict("grasp", "refined", "R_GRASP_ON_OBJECT",
                               f"predicted grasp {rejected.code} ({rejected.reason}); refined onto the verified "
                               f"object at {np.round(g.point, 3).tolist()}: {alt.reason}", world=alt.world, q=alt.q)
        return rejected

    def _fallback_grasp(self, points: np.ndarray) -> GraspTarget:
        """What the fallback grasps: the verified grasp, taken onto the target's cluster where it
        points at it (within CLUSTER_REACH): its centre, closing on its faces."""
        chain_grasp = grasp_target(points, self.cell.tcp_pose())
        target = self.world.target
        if target is None or np.linalg.norm(target.centre[:2] - chain_grasp.point[:2]) > CLUSTER_REACH:
            return chain_grasp
        return cluster_grasp(target.points, self.cell.workspace.table_z, chain_grasp.yaws[0])

    def _verify_movement(self, chain: AffordanceChain, camera: PinholeCamera, depth: np.ndarray,
                         verdicts: dict[str, Verdict], holding: bool, seed: int) -> Verdict:
        tcp = self.cell.tcp_pose()[:3, 3]
        if holding and self.release is not None:
            z_goal = float(self.release[2])
        elif verdicts["grasp"].usable:
            z_goal = float(verdicts["grasp"].world[0, 2])
        else:
            z_goal = float(tcp[2])
        pts = lift_movement(camera, chain.movement.uv, depth, float(tcp[2]), z_goal, floor=0.01)
        pts[0] = tcp
        self.movement = pts
        return self.verifier.verify_movement(pts, self.cell.commanded_q, self.query(holding), seed=seed)
