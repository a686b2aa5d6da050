"""The verified mode in the perceived world (`--mode verified`, the default `--world perceived`):
the learned policy, its chain checked against a world built from depth, every chunk filtered,
and a segment the policy cannot finish executed by the planner from the verified chain.

It acts in a `Cell` only: cameras with calibration, measured joints and fingers, the table from
calibration. The object check is a blob standing above the table in the chain's box; the target
is that blob's cluster, left out of the obstacles for the approach and carried on the hand once
grasped; placements are checked for room in the perceived scene; the fallback plans to the
verified grasp and then to the verified placement (`ChainPlanner`). Where no chain could be
verified, it asks the policy again, at most `max_chainless` decisions, then the segment fails.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import coal
import numpy as np

from coa_hybrid.affordances.lifting import lift_grasp, lift_movement, lift_surface
from coa_hybrid.affordances.text import serialize
from coa_hybrid.affordances.types import AffordanceChain
from coa_hybrid.agents.base import Audit, EpisodeEnd, decision_loop
from coa_hybrid.agents.learned import PolicyAgent
from coa_hybrid.agents.planner import ExpertConfig
from coa_hybrid.agents.planner.chain import ChainPlanner, GraspTarget, cluster_grasp, grasp_target
from coa_hybrid.agents.planner.config import FINGERS_SETTLED, HOLD_TOLERANCE
from coa_hybrid.agents.supervision import (RETREAT_HEIGHTS, VERIFIED_KINDS, HybridConfig, ProgressWatch, SegmentLog,
                                           intervention_total, summary_checks, supervised_run)
from coa_hybrid.agents.verified import VerifiedChain, refined_chain
from coa_hybrid.agents.world import TARGET, Cluster, PerceivedWorld, support_height
from coa_hybrid.constants import GRASP_MIN_WIDTH, GRIPPER_WIDTH_MAX, gripper_closed, gripper_command, gripper_open
from coa_hybrid.policy.decoding import Decoding
from coa_hybrid.policy.loading import LoadedPolicy
from coa_hybrid.report import FailureCategory, SafetyReport
from coa_hybrid.sim.cell import Cell
from coa_hybrid.sim.scene import TABLE
from planners.collision import CollisionQuery
from planners.path import check_path
from planners.safety_filter import SafetyFilter
from planners.poses import tcp_yaw
from planners.verify import PAD_HALF_WIDTH, ChainVerifier, Verdict, skipped
from planners.shapes import box_shape
from robots.cameras import PinholeCamera
from robots.mujoco_panda import SERVO_LEAD
from robots.pinocchio_panda import PinocchioPanda

#: the hand opens this high [m] above the highest perceived point within RELEASE_RADIUS of the placement
RELEASE_CLEARANCE = 0.09
RELEASE_RADIUS = 0.12
#: the hand may open its held object only this near [m] (horizontally) the verified release point
RELEASE_REACH = 0.05
#: a placement is checked for the held object resting there, lifted this much off its support [m],
#: searched along the pixel's ray up to REST_REACH beyond the surface it shows
REST_LIFT, REST_REACH = 0.006, 0.3
#: a verified grasp this close [m] to the target's cluster (horizontally) is taken onto the cluster
CLUSTER_REACH = 0.04
#: a grasp closes on something only if a perceived point lies this near it [m] (horizontally, and
#: no higher than this above it)
GRASP_REACH = 0.03
#: a blob this near [m] (horizontally) where the hand let an object go, and part of something larger
#: (the container it was put in), is one already placed
PLACED_REACH = 0.10
#: decisions the agent asks the policy again when a fallback has no verified chain to execute
MAX_CHAINLESS = 20


def _box_collides(scene: coal.OcTree | None, centre: np.ndarray, half: np.ndarray) -> bool:
    """Whether a box (centre (3,), half extents (3,) [m]) meets the scene's octree."""
    if scene is None:
        return False
    req, res = coal.CollisionRequest(), coal.CollisionResult()
    coal.collide(box_shape("rest", centre, half).coal_geometry(), coal.Transform3s(np.eye(3), centre), scene,
                 coal.Transform3s(), req, res)
    return res.isCollision()


class PerceivedAgent:
    """The policy (`policy`), its chains verified in the perceived world (`world`, `verifier`), its
    chunks filtered (`filter`), the planner executing a verified chain where it falls back (`planner`)."""

    def __init__(self, cell: Cell, report: SafetyReport, loaded: LoadedPolicy, *, panda: PinocchioPanda,
                 instruction: str, label: str, time_limit: float, config: HybridConfig = HybridConfig(),
                 expert_config: ExpertConfig = ExpertConfig(), decoding: Decoding = Decoding(),
                 audit: Audit | None = None):
        """audit: the evaluator's check of each decision's proposal (it writes into the report's
        entry; the agent never reads what it wrote)."""
        self.cell, self.report, self.cfg, self.audit = cell, report, config, audit
        self._movement: np.ndarray | None = None  # this decision's lifted movement, for the audit
        self.policy = PolicyAgent(cell, report, loaded, decoding=decoding, instruction=instruction, label=label,
                                  time_limit=time_limit)
        self.actuator, self.log, self.time_limit = self.policy.actuator, self.policy.log, time_limit
        self.world = PerceivedWorld(cell, panda)
        self.verifier = ChainVerifier(panda, self.world.world, config.verifier)
        self.filter = SafetyFilter(self.world.world, dt=cell.control_dt, steps_per_action=loaded.record_every,
                                   config=config.filter, servo_lead=SERVO_LEAD)
        self.planner = ChainPlanner(cell, report, self.world, panda, expert_config, self.actuator)
        self.stats = self.planner.executor.stats
        self.interventions: Counter = Counter()
        self.verdict_counts: dict[str, Counter] = {k: Counter() for k in VERIFIED_KINDS}
        self.segments = SegmentLog()
        self.progress = ProgressWatch(config)
        self.holding = False
        self.gripper = GRIPPER_WIDTH_MAX
        self.rejections = self.goal_rejections = self.chainless = 0
        self.grasp: GraspTarget | None = None  # the last verified grasp of the segment's target
        self.seen_grasp: np.ndarray | None = None  # its points (k, 3) when last seen, before the hand hid them
        self.grasp_cluster: Cluster | None = None  # the target's cluster when that grasp was verified
        self.release: np.ndarray | None = None  # the last verified release point
        self.placed: list[np.ndarray] = []  # where (xy [m]) the hand let each object go
        self.in_fallback = False
        self.last_chain: AffordanceChain | None = None
        self.last_learned_chain: AffordanceChain | None = None
        self.chain_width = self.policy.chain_width

    # ---- what observers and the episode runner read --------------------------------------------
    @property
    def preview_tcp(self):
        return self.planner.preview_tcp if self.in_fallback else None

    @property
    def preview_points(self):
        return self.planner.preview_points if self.in_fallback else {}

    @property
    def intervention_total(self) -> int:
        return intervention_total(self.interventions)

    def finish(self, report: SafetyReport) -> None:
        self.segments.close(self.cell.t, "episode ended")
        summary_checks(report, self.verdict_counts, self.filter.counts, self.interventions["fallback_segments"])

    def command_checks(self, report: SafetyReport) -> None:
        """No commands beyond those the runner checks."""

    def execution(self) -> dict[str, Any]:
        return {"segments": self.segments.segments, **self.policy.execution()}

    # ---- verification in the perceived world ---------------------------------------------------
    def _query(self) -> CollisionQuery:
        """Near the target: it ignored (the fingers close on it), the table at the contact margin."""
        return self.verifier.near_query(None if self.holding else TARGET)

    def _filter_query(self) -> CollisionQuery:
        q = self._query()
        return CollisionQuery(margin=q.margin, ignore=q.ignore, margins=((TABLE, self.cfg.support_margin),))

    def _verify_object(self, chain: AffordanceChain, camera: PinholeCamera, depth: np.ndarray
                       ) -> tuple[Verdict, Cluster | None]:
        if chain.object is None:
            return skipped("object"), None
        if self.holding:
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
        release = np.mean(keep, axis=0)
        release[2] = support_height(self.world.scene.occupied, release, RELEASE_RADIUS) + RELEASE_CLEARANCE
        return Verdict("spatial", "refined" if dropped else "accepted", "R_SPATIAL_DROPPED" if dropped else "OK",
                       f"room for the object, release at {np.round(release, 3).tolist()}"
                       + (f"; dropped: {'; '.join(why)}" if why else ""),
                       world=np.array(keep), dropped=tuple(dropped)), release

    def _rest_on_ray(self, camera: PinholeCamera, surface: np.ndarray, half: np.ndarray, occupied: np.ndarray,
                     scene: coal.OcTree | None) -> np.ndarray | None:
        """The centre (3,) of the object (half extents (3,) [m]) resting on the ray through
        `surface` (3,), at or beyond it: free of the scene, on support; None within REST_REACH."""
        ray = surface - camera.T_world_cam[:3, 3]
        ray /= np.linalg.norm(ray)
        res = self.world.scene.cfg.resolution
        for s in np.arange(0.0, REST_REACH, res):
            p = surface + s * ray
            centre = np.array([p[0], p[1], p[2] + half[2] + REST_LIFT])
            bottom = centre[2] - half[2]
            under = np.all(np.abs(occupied[:, :2] - centre[:2]) <= half[:2] + res / 2, axis=1) & \
                (occupied[:, 2] >= bottom - 2 * res) & (occupied[:, 2] <= bottom + res / 2)
            if under.any() and not _box_collides(scene, centre, half):
                return centre
        return None

    def verify(self, chain: AffordanceChain, camera: PinholeCamera, depth: np.ndarray) -> VerifiedChain:
        v, q = self.verifier, self.cell.commanded_q
        verdicts: dict[str, Verdict] = {}
        verdicts["object"], cluster = self._verify_object(chain, camera, depth)
        if cluster is not None:
            self.world.set_target(cluster)
        if chain.grasp is None:
            verdicts["grasp"] = skipped("grasp")
        elif self.holding:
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
        verdicts["movement"] = skipped("movement") if chain.movement is None else self._verify_movement(chain, camera,
                                                                                                         depth, verdicts)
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
                         verdicts: dict[str, Verdict]) -> Verdict:
        tcp = self.cell.tcp_pose()[:3, 3]
        if self.holding and self.release is not None:
            z_goal = float(self.release[2])
        elif verdicts["grasp"].usable:
            z_goal = float(verdicts["grasp"].world[0, 2])
        else:
            z_goal = float(tcp[2])
        pts = lift_movement(camera, chain.movement.uv, depth, float(tcp[2]), z_goal, floor=0.01)
        pts[0] = tcp
        self._movement = pts
        return self.verifier.verify_movement(pts, self.cell.commanded_q, self._query(),
                                             seed=self.cell.seed * 1000 + self.log.decisions)

    # ---- who holds what, and progress ----------------------------------------------------------
    def _target_label(self) -> str:
        c = self.world.target.centre if self.world.target is not None else None
        return "object" if c is None else f"object at {np.round(c[:2], 2).tolist()}"

    def _begin_segment(self) -> None:
        self.segments.begin("place" if self.holding else "pick", self._target_label() if not self.holding else
                            "held object", self.cell.t)

    def _progress(self) -> tuple[tuple, float]:
        """The segment and how far it is from its goal [m]: the TCP from the target (pick), the
        TCP from the verified release point, horizontally (place)."""
        tcp = self.cell.tcp_pose()[:3, 3]
        if self.holding:
            goal = self.release
            return ("place",), 0.0 if goal is None else float(np.linalg.norm(tcp[:2] - goal[:2]))
        target = self.world.target
        return ("pick",), 0.0 if target is None else float(np.linalg.norm(tcp - target.centre))

    def _update_holding(self, by: str) -> None:
        """After a chunk: the hand holds an object once the fingers, commanded closed, have stopped
        with something between them; an open command, or fingers shut on nothing, let go."""
        fingers = self.cell.proprio()[7:9]
        width = float(fingers.sum())
        settled = self.cell.finger_speed() < FINGERS_SETTLED
        if self.holding and (gripper_open(self.gripper) or (settled and width < GRASP_MIN_WIDTH)):
            self.holding = False
            self.world.detach()
            if gripper_open(self.gripper):
                self.segments.finish(by, self.cell.t, "released")
                self.placed.append(self.cell.tcp_pose()[:2, 3].copy())
            else:
                self.segments.close(self.cell.t, "the object slipped out")
            self.grasp = self.seen_grasp = self.grasp_cluster = None
        elif not self.holding and gripper_closed(self.gripper) and settled and width > GRASP_MIN_WIDTH:
            target = self.world.target
            tcp = self.cell.tcp_pose()[:3, 3]
            if target is not None and np.linalg.norm(target.centre - tcp) > HOLD_TOLERANCE:
                self.world.set_target(None)  # the hand closed on something else than the target
            self.holding = True
            self.world.attach()
            self.segments.finish(by, self.cell.t, "grasped")
        self._begin_segment()

    def _keep_hold(self, acts: np.ndarray) -> np.ndarray:
        """A chunk (k, 8) that opens the hand while it holds an object away from the verified
        release point (RELEASE_REACH horizontally) keeps the hand closed (an intervention)."""
        if not self.holding or not any(gripper_open(g) for g in acts[:, 7]):
            return acts
        tcp = self.cell.tcp_pose()[:3, 3]
        if self.release is not None and np.linalg.norm(tcp[:2] - self.release[:2]) < RELEASE_REACH:
            return acts
        self.interventions["kept_hold"] += 1
        kept = acts.copy()
        kept[:, 7] = 0.0
        return kept

    # ---- the planner takes over ----------------------------------------------------------------
    def _fallback(self, why: str) -> EpisodeEnd | None:
        """Execute the verified chain: place the held object at the verified release, or pick the
        target at its verified grasp. Without one, the policy is asked again (a bounded number of
        decisions) and then the segment fails."""
        goal = self.release if self.holding else self.grasp
        if goal is None:
            self.chainless += 1
            self.interventions["fallback_without_chain"] += 1
            if self.chainless > MAX_CHAINLESS:
                self.segments.close(self.cell.t, f"no verified chain to execute ({why})")
                return EpisodeEnd(FailureCategory.NO_VERIFIED_CHAIN)
            for q in self.filter.stop().q:
                self.actuator.send(q, self.gripper)
            self._retreat()  # out of the clearance margin, so that the policy's next chunks can pass
            self.filter.follow(self.actuator.recent())
            self.rejections = 0
            return None
        self.chainless = 0
        self.interventions["fallback_segments"] += 1
        self.interventions[f"fallback_{why}"] += 1
        for q in self.filter.stop().q:
            self.actuator.send(q, self.gripper)
        segment = "place" if self.holding else "pick"
        self.log.add({"step": self.log.decisions, "t": round(self.cell.t, 4), "fallback": segment, "reason": why})
        self.log.decisions += 1
        self.in_fallback = True
        try:
            self._retreat()
            if self.holding:
                self.planner.place(goal, "held object")
                self.holding = False
                self.segments.finish("fallback", self.cell.t, "released")
                self.placed.append(self.cell.tcp_pose()[:2, 3].copy())
                self.grasp = self.seen_grasp = self.grasp_cluster = None
            else:
                if self.grasp_cluster is not None:  # the object that grasp was verified on
                    self.world.set_target(self.grasp_cluster)
                if self.planner.pick(goal, self._target_label()):
                    self.holding = True
                    self.segments.finish("fallback", self.cell.t, "grasped")
        finally:
            self.in_fallback = False
            self.gripper = GRIPPER_WIDTH_MAX if not self.holding else 0.0
        self.filter.follow(self.actuator.recent())
        self.progress.reset()
        self.rejections = self.goal_rejections = 0
        self._begin_segment()
        return None

    def _retreat(self) -> None:
        """If the policy left the arm inside the clearance margin, back straight up out of it,
        checked for contact with all but the target and the table it may touch."""
        world, planner = self.world.world, self.planner
        self.world.perceive()
        q = self.cell.commanded_q
        transit = planner.cfg.transit_query()
        if world.is_valid(q, transit):
            return
        contact = CollisionQuery(margin=0.0, ignore=frozenset({TARGET, TABLE}))
        T = self.cell.tcp_pose()
        for dz in RETREAT_HEIGHTS:
            T_up = T.copy()
            T_up[2, 3] += dz
            q_up = planner.solver.solve(T_up, q, transit, max_jump=planner.cfg.max_straight_jump).q
            if q_up is not None and check_path(world, np.stack([q, q_up]), contact).ok:
                self.interventions["retreats"] += 1
                planner.executor.straight(q_up, "retreat", contact, gripper=self.gripper)
                return

    # ---- the loop ------------------------------------------------------------------------------
    def _record(self, vc: VerifiedChain | None, entry: dict) -> dict:
        base = {"step": self.log.decisions, "t": round(self.cell.t, 4)}
        if vc is not None:
            mv = vc.verdicts.get("movement")
            base.update({
                "predicted": serialize(vc.predicted), "verified": serialize(vc.verified),
                "select": list(vc.predicted.select_mask),
                "verdicts": {k: d.to_dict() for k, d in vc.verdicts.items()},
                "frechet_m": None if mv is None or mv.frechet is None else round(mv.frechet, 5),
                "repaired_share": None if mv is None or mv.status in ("skipped", "rejected") else round(mv.repaired, 4),
                "grasp_unreachable": vc.verdicts["grasp"].code in ("E_GRASP_UNREACHABLE", "E_GRASP_OUT_OF_REACH"),
            })
        base.update(entry)
        return self.log.add(base)

    def run(self) -> FailureCategory | None:
        """Perceive, decide, verify, filter and send until the harness ends the episode or the time is up."""
        self._begin_segment()
        failure = supervised_run(self.filter, self.cell.commanded_q, self.log,
                                 lambda: decision_loop(self.cell, self.time_limit, self._step))
        if self.cell.done():
            self.segments.discard()
        self.segments.close(self.cell.t, failure or "episode ended")
        return failure

    def _step(self) -> EpisodeEnd | None:
        self.world.perceive()
        frame = self.cell.render(self.policy.lp.label_camera, rgb=False, depth=True)
        holder: dict[str, VerifiedChain] = {}

        def refine(chain: AffordanceChain) -> AffordanceChain:
            holder["vc"] = self.verify(chain, frame.camera, frame.depth)
            return holder["vc"].verified

        self._movement = None
        acts, used, predicted = self.policy.decide(refine=refine, depth=frame.depth)
        vc = holder.get("vc")
        self.last_chain, self.last_learned_chain = used, predicted
        goal_kind = "spatial" if self.holding else "grasp"
        if vc is not None and (vc.verdicts[goal_kind].status == "rejected" or "chain" in vc.verdicts):
            self.goal_rejections += 1
        elif vc is not None and vc.verdicts[goal_kind].usable:
            self.goal_rejections = 0
        acts = self._keep_hold(acts)
        history = self.filter.history
        res = self.filter.filter(acts, self._filter_query())
        entry = self._record(vc, {"filter": {"code": res.code, "reason": res.reason, "smoothed": res.smoothed,
                                             "deviation_rad": round(res.deviation, 4)}, "actor": "policy"})
        if self.audit is not None:
            self.audit(entry, history, acts, self._movement)
        self.log.decisions += 1
        if res.ok:
            self.rejections = 0
            self.interventions["smoothed_chunks"] += int(res.smoothed)
            for q, g in zip(res.q, res.gripper):
                self.gripper = gripper_command(g)
                self.actuator.send(q, self.gripper)
            self._update_holding("policy")
        else:
            self.rejections += 1
            self.interventions["rejected_chunks"] += 1
            for q in self.filter.stop(self._filter_query()).q:
                self.actuator.send(q, self.gripper)
        if self.rejections >= self.cfg.max_rejections:
            return self._fallback("rejected_chunks")
        if self.goal_rejections >= self.cfg.max_rejections:
            return self._fallback(f"rejected_{goal_kind}")
        if self.progress.stalled(*self._progress(), self.cell.t):
            return self._fallback("stalled")
        return None
