"""The verified mode (`--mode verified`): the learned CoA policy, its chain checked and refined
before it conditions the action head, every action chunk through the runtime safety filter.

One decision (10 Hz): the policy predicts its chain (label-camera pixels); it is lifted to 3D with
the label camera's depth and calibration and verified (`planners.verify`: object against the
segmentation, grasp by IK and coal, placement against the target region, movement by IK
waypoints and coal, unsafe stretches re-planned by OMPL); the refined chain conditions the head;
the chunk goes through the safety filter (rejected: a jerk-limited stop; infeasible but close:
smoothed by Ruckig). A segment falls back to the planner (`Supervisor.fallback`) after
`max_rejections` rejected chunks or goal affordances in a row, or when it stalls. The verifier's
world is the scene's geometry and the fallback reads the objects' poses: an oracle world.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from coa_hybrid.affordances.labels import mask_box
from coa_hybrid.affordances.lifting import lift_grasp, lift_movement
from coa_hybrid.affordances.text import serialize
from coa_hybrid.affordances.types import AffordanceChain, GraspAffordance, MovementAffordance, SpatialAffordance
from coa_hybrid.agents.base import Audit, EpisodeEnd, decision_loop
from coa_hybrid.agents.learned import PolicyAgent
from coa_hybrid.agents.planner import ExpertConfig
from coa_hybrid.agents.supervision import VERIFIED_KINDS, HybridConfig, Supervisor, supervised
from coa_hybrid.constants import gripper_command
from coa_hybrid.policy.decoding import Decoding
from coa_hybrid.policy.loading import LoadedPolicy
from coa_hybrid.report import FailureCategory, SafetyReport
from coa_hybrid.sim.cell import Cell, object_word
from coa_hybrid.sim.env import SEG_ROBOT, Environment
from coa_hybrid.sim.scene import TABLE, TABLE_TOP_Z, mirror_shapes
from planners.collision import CollisionQuery
from planners.placement import PLACEMENT_LIFT
from planners.verify import ChainVerifier, Verdict, skipped
from robots.cameras import PinholeCamera
from robots.pinocchio_panda import PinocchioPanda

__all__ = ["HybridConfig", "VerifiedAgent", "VerifiedChain"]


@dataclass
class VerifiedChain:
    """One decision's chain: as predicted, as verified (what conditions the head), and the verdicts."""

    predicted: AffordanceChain
    verified: AffordanceChain
    verdicts: dict[str, Verdict] = field(default_factory=dict)


def refined_chain(chain: AffordanceChain, verdicts: dict[str, Verdict], camera: PinholeCamera) -> AffordanceChain:
    """The chain that conditions the head: accepted affordances as predicted, refined ones
    projected from their verified 3D form, rejected ones removed."""
    out = {"object": chain.object if verdicts["object"].status == "accepted" else None}
    for kind, cls in (("grasp", GraspAffordance), ("spatial", SpatialAffordance), ("movement", MovementAffordance)):
        vd, a = verdicts[kind], getattr(chain, kind)
        if vd.status == "accepted" and kind != "movement":
            out[kind] = a
        elif vd.usable and vd.world is not None:
            out[kind] = cls.from_world(camera, vd.world)
        else:
            out[kind] = None
    return AffordanceChain(chain.camera, **out)


def decision_entry(step: int, t: float, vc: VerifiedChain | None, entry: dict) -> dict:
    """A verified decision's report entry: the step and time, the predicted and verified chains
    with their verdicts and movement measures (when a chain was verified), then `entry`."""
    base = {"step": step, "t": round(t, 4)}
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
    return base


class VerifiedAgent:
    """The policy (`policy`), its chains verified (`verifier`), supervised by the planner (`supervisor`)."""

    def __init__(self, env: Environment, report: SafetyReport, loaded: LoadedPolicy, *, panda: PinocchioPanda,
                 instruction: str, config: HybridConfig = HybridConfig(), expert_config: ExpertConfig = ExpertConfig(),
                 decoding: Decoding = Decoding(), time_limit: float | None = None, audit: Audit | None = None):
        self.env, self.report, self.cfg, self.audit = env, report, config, audit
        self._movement: np.ndarray | None = None  # this decision's lifted movement, for the audit
        self.policy = PolicyAgent(Cell(env, env.success), report, loaded, decoding=decoding, instruction=instruction,
                                  label=object_word(env), time_limit=env.task.time_limit if time_limit is None
                                  else time_limit)
        self.actuator, self.log, self.time_limit = self.policy.actuator, self.policy.log, self.policy.time_limit
        self.supervisor = Supervisor(env, self.policy, panda, config, expert_config)
        self.expert, self.filter = self.supervisor.expert, self.supervisor.filter
        self.stats, self.interventions = self.expert.stats, self.supervisor.interventions
        self.verifier = ChainVerifier(panda, self.supervisor.world, config.verifier)
        self.verdict_counts: dict[str, Counter] = {k: Counter() for k in VERIFIED_KINDS}
        self.last_chain: AffordanceChain | None = None
        self.last_learned_chain: AffordanceChain | None = None
        self.last_verdicts: dict = {}  # the last decision's verdicts (their 3D points), for recordings
        self.chain_width = self.policy.chain_width

    # ---- what observers and the episode runner read --------------------------------------------
    preview_tcp = supervised("preview_tcp")
    preview_points = supervised("preview_points")
    intervention_total = supervised("intervention_total")

    def finish(self, report: SafetyReport) -> None:
        self.policy.finish(report)
        self.supervisor.summary_checks(report, self.verdict_counts)

    def command_checks(self, report: SafetyReport) -> None:
        """No commands beyond those the runner checks."""

    def execution(self) -> dict[str, Any]:
        return {"segments": self.supervisor.segments.segments, **self.policy.execution()}

    def _query(self, target: str | None) -> CollisionQuery:
        return self.verifier.near_query(None if self.expert.holding else target)

    def _filter_query(self, target: str | None) -> CollisionQuery:
        q = self._query(target)
        return CollisionQuery(margin=q.margin, ignore=q.ignore, margins=((TABLE, self.cfg.support_margin),))

    # ---- verification of one chain -------------------------------------------------------------
    def verify(self, chain: AffordanceChain, camera: PinholeCamera, depth: np.ndarray, seg: np.ndarray
               ) -> VerifiedChain:
        env, v = self.env, self.verifier
        self.expert.sync_world()
        wh = (camera.width, camera.height)
        verdicts: dict[str, Verdict] = {}
        names = list(env.task.manipulands(env.layout))
        segmented = {n: b for n in names
                     if (b := mask_box(seg, env.object_names.index(n), min_pixels=4)) is not None}
        if chain.object is None:
            verdicts["object"] = skipped("object")
        else:
            verdicts["object"] = v.verify_object(chain.object.box, wh, segmented)
        target = self.supervisor.target(verdicts["object"].match)
        q = env.commanded_q
        robot_mask = seg == SEG_ROBOT
        holding = self.expert.holding
        if chain.grasp is None:
            verdicts["grasp"] = skipped("grasp")
        elif holding:
            verdicts["grasp"] = skipped("grasp", "the object is already held")
        else:
            pts, on = lift_grasp(camera, chain.grasp.uv, depth, robot_mask, TABLE_TOP_Z)
            verdicts["grasp"] = v.verify_grasp(pts, q, target, lifted_on_surface=on)
        goal = self.supervisor.goal(target)
        if chain.spatial is None:
            verdicts["spatial"] = skipped("spatial")
        elif target is None or goal is None:
            verdicts["spatial"] = skipped("spatial", "nothing left to place")
        else:
            region = env.task.placement_region(env.layout, target)
            lo = np.array([*(np.array(region.centre_xy) - region.half_xy), region.z - 0.01])
            hi = np.array([*(np.array(region.centre_xy) + region.half_xy), region.z + 0.01])
            pts = camera.at_height(chain.spatial.uv, np.full(len(chain.spatial.points), region.z + PLACEMENT_LIFT))[0]
            shapes = mirror_shapes(env.model, env.data)
            others = [s for s in shapes if s.name not in (target, TABLE)]
            verdicts["spatial"] = v.verify_spatial(
                pts, lo, hi, object_shapes=[s for s in shapes if s.name == target],
                reference=env.object_position(target), obstacles=others, release_height=goal.release_xyz[2],
                q_current=q, resting_z=region.z)
        if chain.movement is None:
            verdicts["movement"] = skipped("movement")
        else:
            z_now = float(env.tcp_pose()[2, 3])
            if holding and goal is not None:
                z_goal = goal.release_xyz[2]
            elif verdicts["grasp"].usable:
                z_goal = float(verdicts["grasp"].world[0, 2])
            else:
                z_goal = z_now
            pts = lift_movement(camera, chain.movement.uv, depth, z_now, z_goal, floor=0.01)
            pts[0] = env.tcp_pose()[:3, 3]  # the movement starts at the gripper
            self._movement = pts
            verdicts["movement"] = v.verify_movement(pts, q, self._query(target), seed=env.seed * 1000 + self.log.decisions)
        for k, vd in verdicts.items():
            self.verdict_counts[k][vd.status] += 1
        if chain.empty:  # nothing to condition on: the goal counts as rejected (fallback after two)
            verdicts["chain"] = Verdict("chain", "rejected", "E_EMPTY_CHAIN", "the policy's chain is empty")
        return VerifiedChain(chain, refined_chain(chain, verdicts, camera), verdicts)

    # ---- the loop ------------------------------------------------------------------------------
    def _record(self, vc: VerifiedChain | None, entry: dict) -> dict:
        return self.log.add(decision_entry(self.log.decisions, self.env.t, vc, entry))

    def run(self) -> FailureCategory | None:
        """Decide, verify, filter and send until the task succeeds or the time is up."""
        return self.supervisor.run(lambda: decision_loop(self.policy.cell, self.time_limit, self._step))

    def _step(self) -> EpisodeEnd | None:
        env, sup = self.env, self.supervisor
        frame = env.render(self.policy.lp.label_camera, rgb=False, depth=True, seg=True)
        holder: dict[str, VerifiedChain] = {}

        def refine(chain: AffordanceChain) -> AffordanceChain:
            holder["vc"] = self.verify(chain, frame.camera, frame.depth, frame.seg)
            return holder["vc"].verified

        self._movement = None
        acts, used, predicted = self.policy.decide(refine=refine, depth=frame.depth)
        vc = holder.get("vc")
        self.last_chain, self.last_learned_chain = used, predicted
        self.last_verdicts = vc.verdicts if vc is not None else {}
        target = sup.target(vc.verdicts["object"].match if vc else None)
        goal_kind = "spatial" if self.expert.holding else "grasp"
        if vc is not None and (vc.verdicts[goal_kind].status == "rejected" or "chain" in vc.verdicts):
            sup.goal_rejections += 1
        elif vc is not None and vc.verdicts[goal_kind].usable:
            sup.goal_rejections = 0
        history = self.filter.history
        res = self.filter.filter(acts, self._filter_query(target))
        entry = self._record(vc, {"filter": {"code": res.code, "reason": res.reason, "smoothed": res.smoothed,
                                             "deviation_rad": round(res.deviation, 4)}, "actor": "policy"})
        if self.audit is not None:
            self.audit(entry, history, acts, self._movement, res.q if res.ok else None)
        self.log.decisions += 1
        if res.ok:
            sup.rejections = 0
            sup.interventions["smoothed_chunks"] += int(res.smoothed)
            for q, g in zip(res.q, res.gripper):
                sup.gripper = gripper_command(g)
                self.actuator.send(q, sup.gripper)
            sup.update_holding()
        else:
            sup.rejections += 1
            sup.interventions["rejected_chunks"] += 1
            for q in self.filter.stop(self._filter_query(target)).q:
                self.actuator.send(q, sup.gripper)
        if sup.rejections >= self.cfg.max_rejections:
            sup.fallback(target, "rejected_chunks")
        elif sup.goal_rejections >= self.cfg.max_rejections:
            sup.fallback(target, f"rejected_{goal_kind}")
        elif sup.stalled(target):
            sup.fallback(target, "stalled")
        return None
