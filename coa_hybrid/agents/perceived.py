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

import numpy as np

from coa_hybrid.affordances.types import AffordanceChain
from coa_hybrid.agents.base import Audit, EpisodeEnd, decision_loop
from coa_hybrid.agents.learned import PolicyAgent
from coa_hybrid.agents.perceived_checks import PerceivedChecks
from coa_hybrid.agents.planner import ExpertConfig
from coa_hybrid.agents.planner.chain import ChainPlanner
from coa_hybrid.agents.planner.config import FINGERS_SETTLED, HOLD_TOLERANCE
from coa_hybrid.agents.supervision import (HybridConfig, ProgressWatch, SegmentLog,
                                           intervention_total, summary_checks, supervised_run)
from coa_hybrid.agents.verified import VerifiedChain, decision_entry
from coa_hybrid.agents.world import PerceivedWorld
from coa_hybrid.errors import EpisodeAborted
from coa_hybrid.constants import GRASP_MIN_WIDTH, GRIPPER_WIDTH_MAX, gripper_closed, gripper_command, gripper_open
from coa_hybrid.policy.decoding import Decoding
from coa_hybrid.policy.loading import LoadedPolicy
from coa_hybrid.report import FailureCategory, SafetyReport
from coa_hybrid.sim.cell import Cell
from coa_hybrid.sim.scene import TABLE
from planners.collision import CollisionQuery
from planners.perception import PerceptionConfig
from planners.safety_filter import SafetyFilter
from robots.cameras import PinholeCamera
from robots.mujoco_panda import SERVO_LEAD
from robots.pinocchio_panda import PinocchioPanda

#: decisions the agent asks the policy again when a fallback has no verified chain to execute;
#: after LOOK_AGAIN_AFTER of them (picking) it goes home first and asks from there
MAX_CHAINLESS, LOOK_AGAIN_AFTER = 20, 3
#: the fallback pick failures (no grasp, no path) an episode survives, asking the policy again
RETRIED, MAX_FAILED_PICKS = (FailureCategory.IK_FAILED, FailureCategory.PLAN_FAILED), 2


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
        self.policy = PolicyAgent(cell, report, loaded, decoding=decoding, instruction=instruction, label=label,
                                  time_limit=time_limit)
        self.actuator, self.log, self.time_limit = self.policy.actuator, self.policy.log, time_limit
        self.world = PerceivedWorld(cell, panda, PerceptionConfig(depth_sigma=cell.depth_sigma))
        self.checks = PerceivedChecks(cell, self.world, panda, config.verifier)
        self.filter = SafetyFilter(self.world.world, dt=cell.control_dt, steps_per_action=loaded.record_every,
                                   config=config.filter, servo_lead=SERVO_LEAD)
        self.planner = ChainPlanner(cell, report, self.world, panda, expert_config, self.actuator)
        self.stats = self.planner.executor.stats
        self.interventions: Counter = Counter()
        self.segments = SegmentLog()
        self.progress = ProgressWatch(config)
        self.holding = False
        self.gripper = GRIPPER_WIDTH_MAX
        self.rejections = self.goal_rejections = self.chainless = 0
        self.in_fallback = False
        self.last_chain = self.last_learned_chain = None  # AffordanceChain (label-camera pixels)
        self.last_verdicts: dict = {}  # the last decision's verdicts (their 3D points), for recordings
        self.chain_width = self.policy.chain_width

    # ---- what observers and the episode runner read --------------------------------------------
    @property
    def preview_tcp(self):
        return self.planner.preview_tcp if self.in_fallback else None

    preview_points = property(lambda self: self.planner.preview_points if self.in_fallback else {})

    perceived_points = property(lambda self: self.world.scene.occupied, doc="the occupied voxels (N, 3) [m]")

    @property
    def intervention_total(self) -> int:
        return intervention_total(self.interventions)

    def finish(self, report: SafetyReport) -> None:
        self.policy.finish(report)
        self.segments.close(self.cell.t, "episode ended")
        summary_checks(report, self.checks.verdict_counts, self.filter.counts, self.interventions["fallback_segments"])

    def command_checks(self, report: SafetyReport) -> None:
        """No commands beyond those the runner checks."""

    def execution(self) -> dict[str, Any]:
        return {"segments": self.segments.segments, **self.policy.execution()}

    # ---- verification in the perceived world ---------------------------------------------------
    def verify(self, chain: AffordanceChain, camera: PinholeCamera, depth: np.ndarray) -> VerifiedChain:
        """This decision's chain checked and refined in the perceived world."""
        return self.checks.verify(chain, camera, depth, holding=self.holding,
                                  seed=self.cell.seed * 1000 + self.log.decisions)

    def _filter_query(self) -> CollisionQuery:
        """Near the target: it ignored (the fingers close on it), the table at the support margin."""
        q = self.checks.query(self.holding)
        return CollisionQuery(margin=q.margin, ignore=q.ignore, margins=((TABLE, self.cfg.support_margin),))

    # ---- who holds what, and progress ----------------------------------------------------------
    def _target_label(self) -> str:
        c = self.world.target.centre if self.world.target is not None else None
        return "object" if c is None else f"object at {np.round(c[:2], 2).tolist()}"

    def _begin_segment(self) -> None:
        self.segments.begin("place" if self.holding else "pick", self._target_label() if not self.holding else
                            "held object", self.cell.t)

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
                self.checks.let_go()
            else:
                self.segments.close(self.cell.t, "the object slipped out")
                self.checks.forget_grasp()
        elif not self.holding and gripper_closed(self.gripper) and settled and width > GRASP_MIN_WIDTH:
            target = self.world.target
            tcp = self.cell.tcp_pose()[:3, 3]
            if target is not None and np.linalg.norm(target.centre - tcp) > HOLD_TOLERANCE:
                self.world.set_target(None)  # the hand closed on something else than the target
            self.holding = True
            self.world.attach()
            self.segments.finish(by, self.cell.t, "grasped")
        self._begin_segment()

    # ---- the planner takes over ----------------------------------------------------------------
    def _fallback(self, why: str) -> EpisodeEnd | None:
        """Execute the verified chain: place the held object at the verified release, or pick the
        target at its verified grasp. Without one, the policy is asked again (a bounded number of
        decisions) and then the segment fails."""
        goal = self.checks.release if self.holding else self.checks.grasp
        if goal is None:
            self.chainless += 1
            self.interventions["fallback_without_chain"] += 1
            if self.chainless > MAX_CHAINLESS:
                self.segments.close(self.cell.t, f"no verified chain to execute ({why})")
                return EpisodeEnd(FailureCategory.NO_VERIFIED_CHAIN)
            for q in self.filter.stop().q:
                self.actuator.send(q, self.gripper)
            self._retreat()  # out of the clearance margin, so that the policy's next chunks can pass
            if self.chainless == LOOK_AGAIN_AFTER and not self.holding:
                self._look_again()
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
                self.checks.let_go()
            else:
                if self.checks.grasp_cluster is not None:  # the object that grasp was verified on
                    self.world.set_target(self.checks.grasp_cluster)
                try:
                    picked = self.planner.pick(goal, self._target_label())
                except EpisodeAborted as e:
                    if e.category not in RETRIED or self.interventions["failed_picks"] >= MAX_FAILED_PICKS:
                        raise
                    picked = self._pick_failed(e.category)
                if picked:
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

    def _pick_failed(self, category: FailureCategory) -> bool:
        """A fallback pick found no grasp or no path (in a world seen from depth, the view may be
        at fault): open the hand, forget the target, look again from home; the policy is asked
        anew. False: nothing picked."""
        self.interventions["failed_picks"] += 1
        self.segments.close(self.cell.t, f"{category}: asked again from home")
        self.planner.executor.hold(GRIPPER_WIDTH_MAX, self.planner.cfg.release_time)
        self.gripper = GRIPPER_WIDTH_MAX
        self.checks.forget_grasp()
        self._retreat()  # clear of the target while it is still known as one
        self.world.set_target(None)
        self._look_again()
        return False

    def _look_again(self) -> None:
        """Back to the home posture, where the policy's view of the table is the one it starts
        from, to be asked again from there (from where it is, where no path home is found)."""
        self.interventions["looked_again"] += 1
        self.in_fallback = True
        try:
            self.interventions["retreats"] += self.planner.back_out(self.gripper)
            self.interventions["looked_again_failed"] += not self.planner.go_home(self.gripper)
        finally:
            self.in_fallback = False
        self.progress.reset()

    def _retreat(self) -> None:
        """If the policy left the arm inside the clearance margin, back straight up out of it."""
        self.interventions["retreats"] += self.planner.back_out(self.gripper)

    # ---- the loop ------------------------------------------------------------------------------
    def _record(self, vc: VerifiedChain | None, entry: dict) -> dict:
        return self.log.add(decision_entry(self.log.decisions, self.cell.t, vc, entry))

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
        label = self.policy.lp.label_camera  # its depth is one of the views just fused, as a rule
        frame = self.world.frames.get(label) or self.cell.render(label, rgb=False, depth=True)
        holder: dict[str, VerifiedChain] = {}

        def refine(chain: AffordanceChain) -> AffordanceChain:
            holder["vc"] = self.verify(chain, frame.camera, frame.depth)
            return holder["vc"].verified

        acts, used, predicted = self.policy.decide(refine=refine, depth=frame.depth)
        vc = holder.get("vc")
        self.last_chain, self.last_learned_chain, self.last_verdicts = used, predicted, vc.verdicts if vc else {}
        goal_kind = "spatial" if self.holding else "grasp"
        if vc is not None and (vc.verdicts[goal_kind].status == "rejected" or "chain" in vc.verdicts):
            self.goal_rejections += 1
        elif vc is not None and vc.verdicts[goal_kind].usable:
            self.goal_rejections = 0
        if self.holding and self.checks.opens_too_early(acts):  # an intervention: the hand stays closed
            self.interventions["kept_hold"] += 1
            acts = acts.copy()
            acts[:, 7] = 0.0
        history = self.filter.history
        res = self.filter.filter(acts, self._filter_query())
        entry = self._record(vc, {"filter": {"code": res.code, "reason": res.reason, "smoothed": res.smoothed,
                                             "deviation_rad": round(res.deviation, 4)}, "actor": "policy"})
        if self.audit is not None:
            self.audit(entry, history, acts, self.checks.movement, res.q if res.ok else None)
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
        if self.progress.stalled(*self.checks.progress(self.holding), self.cell.t):
            return self._fallback("stalled")
        return None
