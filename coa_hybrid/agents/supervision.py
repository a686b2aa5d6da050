"""The planner watching a policy-driven episode (the verified and DAgger agents hold one): who
holds what, whether the segment progresses, the safety filter every chunk passes, and the
planner taking a segment over (the fallback), backing out of the clearance margin first."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Callable

import numpy as np

from coa_hybrid.agents.planner import ExpertConfig, PlannerExpert
from coa_hybrid.agents.planner.config import FINGERS_SETTLED, HOLD_TOLERANCE
from coa_hybrid.agents.base import DecisionLog
from coa_hybrid.agents.learned import PolicyAgent
from coa_hybrid.constants import GRASP_MIN_WIDTH, GRIPPER_WIDTH_MAX, gripper_closed, gripper_open
from coa_hybrid.errors import ConfigError, EpisodeAborted, UnsafeCommandError
from coa_hybrid.report import Check, FailureCategory, SafetyReport
from coa_hybrid.sim.env import Environment
from coa_hybrid.tasks.base import PickPlace
from planners.collision import CollisionQuery
from planners.safety_filter import FilterConfig, SafetyFilter
from planners.verify import VerifierConfig
from robots.mujoco_panda import SERVO_LEAD
from robots.pinocchio_panda import PinocchioPanda

#: The affordances whose verdicts the verified agent counts (`Supervisor.summary_checks`).
VERIFIED_KINDS = ("object", "grasp", "spatial", "movement")


@dataclass(frozen=True)
class HybridConfig:
    """patience [s] of policy control without `progress_step` [m] of progress before the segment
    falls back to the planner; max_rejections: consecutive rejected chunks (or goal affordances)
    before it does; support_margin [m]: the chunk look-ahead's margin to the table."""

    verifier: VerifierConfig = VerifierConfig()
    filter: FilterConfig = FilterConfig()
    patience: float = 2.0
    progress_step: float = 0.02
    max_rejections: int = 2
    support_margin: float = 0.004

    def __post_init__(self) -> None:
        if self.patience <= 0 or self.progress_step <= 0 or self.max_rejections < 1:
            raise ConfigError("need patience > 0 s, progress_step > 0 m and max_rejections >= 1")


def supervised(name: str) -> property:
    """A property of a supervised agent that its supervisor holds."""
    return property(lambda agent: getattr(agent.supervisor, name), doc=f"the supervisor's {name}")


class ProgressWatch:
    """Whether a segment progresses: the best distance to its goal so far [m] and when it last
    improved [s]; a new segment (`key`) starts afresh."""

    def __init__(self, config: HybridConfig):
        self.cfg = config
        self.reset()

    def reset(self) -> None:
        self.key: tuple = ()
        self.best, self.since = float("inf"), 0.0

    def stalled(self, key: tuple, distance: float, t: float) -> bool:
        """Whether segment `key`, now `distance` [m] from its goal at time t [s], has made no
        `progress_step` of progress in `patience` seconds."""
        if key != self.key:
            self.key, self.best, self.since = key, distance, t
            return False
        if distance < self.best - self.cfg.progress_step:
            self.best, self.since = distance, t
            return False
        return t - self.since > self.cfg.patience


class SegmentLog:
    """Who finished each segment of an episode: a pick (until the hand holds its object) or a
    place (until it lets go), by the policy or the planner's fallback (`execution.segments`)."""

    def __init__(self):
        self.segments: list[dict] = []
        self._open: dict | None = None

    def begin(self, kind: str, target: str | None, t: float) -> None:
        """A segment of `kind` starts, unless one is open already (one of another kind ends unfinished)."""
        if self._open is not None and self._open["kind"] == kind:
            return
        self.close(t, "superseded")
        self._open = {"kind": kind, "target": target, "finished_by": "none", "start_s": round(t, 4)}

    def finish(self, by: str, t: float, reason: str) -> None:
        """The open segment is done, by "policy" or "fallback"."""
        if self._open is not None:
            self.segments.append({**self._open, "finished_by": by, "end_s": round(t, 4), "reason": reason})
            self._open = None

    def close(self, t: float, reason: str) -> None:
        """The open segment ends unfinished."""
        if self._open is not None:
            self.segments.append({**self._open, "end_s": round(t, 4), "reason": reason})
            self._open = None

    def discard(self) -> None:
        """The open segment had nothing to do (the task was done before it)."""
        self._open = None

    def counts(self) -> dict[str, int]:
        by = [s["finished_by"] for s in self.segments]
        return {"policy_segments": by.count("policy"), "fallback_segments": by.count("fallback")}


def supervised_run(filter: SafetyFilter, q0: np.ndarray, log: DecisionLog,
                   act: Callable[[], FailureCategory | None]) -> FailureCategory | None:
    """Run a policy-driven episode's loop `act` from rest at q0 (7,); a planner abort or a command
    the robot refuses ends it with its failure (and is logged)."""
    filter.reset(q0)
    try:
        return act()
    except EpisodeAborted as e:
        return e.category
    except UnsafeCommandError as exc:
        log.add({"step": log.decisions, "rejected_command": str(exc)})
        return FailureCategory.UNSAFE_COMMAND


def summary_checks(report: SafetyReport, verdict_counts: dict[str, Counter], filter_counts: dict[str, int],
                   fallbacks: int) -> None:
    """The verifier's verdict counts and the filter's tallies, as checks."""
    for kind in VERIFIED_KINDS:
        c = verdict_counts[kind]
        n = sum(c.values())
        report.add(Check(
            f"verify[{kind}]", "perception" if kind == "object" else ("ik" if kind == "grasp" else "plan"),
            "pass" if n else "skipped", "OK",
            f"{kind} affordances over {n} decisions: " + (", ".join(f"{s} {c[s]}" for s in sorted(c)) or "none"),
            value=float(c["rejected"]), threshold=float(n), unit="rejected"))
    fc = filter_counts
    ok = fc["stops_in_contact"] == 0 and fc["stops_over_limits"] == 0
    code = "OK" if ok else ("E_STOP_COLLISION" if fc["stops_in_contact"] else "E_STOP_LIMITS")
    report.add(Check(
        "runtime_filter", "pre_exec", "pass" if ok else "fail", code,
        f"{fc['chunks']} chunks: {fc['accepted']} sent ({fc['smoothed']} smoothed by Ruckig), {fc['rejected']} "
        f"rejected; {fc['stops']} stops sent: {fc['stops_in_margin']} came into the look-ahead margin of the world "
        f"as it is now, {fc['stops_in_contact']} into contact, {fc['stops_over_limits']} past the Franka limits; "
        f"{fallbacks} segments fell back to the planner",
        value=float(fc["stops_in_contact"] + fc["stops_over_limits"]), threshold=0.0, unit="unsafe stops"))


def intervention_total(interventions: Counter) -> int:
    """Smoothed chunks, rejected chunks and fallback segments together."""
    return int(interventions["smoothed_chunks"] + interventions["rejected_chunks"] + interventions["fallback_segments"])


class Supervisor:
    """The planner (`expert`, sharing the policy's actuator), the safety filter, and the tallies of
    interventions; `gripper` is the width [m] last commanded by the policy's side."""

    def __init__(self, env: Environment, policy: PolicyAgent, panda: PinocchioPanda, config: HybridConfig,
                 expert_config: ExpertConfig):
        self.env, self.report, self.policy, self.cfg = env, policy.report, policy, config
        self.log = policy.log
        self.expert = PlannerExpert(env, policy.report, expert_config, panda=panda, actuator=policy.actuator,
                                    time_limit=policy.time_limit)
        self.world = self.expert.world
        self.filter = SafetyFilter(self.world, dt=env.config.control_dt, steps_per_action=policy.lp.record_every,
                                   config=config.filter, servo_lead=SERVO_LEAD)
        self.interventions: Counter = Counter()
        self.in_fallback = False
        self.gripper = GRIPPER_WIDTH_MAX
        self.rejections = 0  # consecutive chunks the filter rejected
        self.goal_rejections = 0  # consecutive decisions whose goal affordance was rejected
        self.on_takeover: Callable[[], None] | None = None  # called when the planner starts a segment
        self._progress = ProgressWatch(config)
        self.segments = SegmentLog()

    # ---- the segment -------------------------------------------------------------------------
    def goal(self, obj: str | None = None) -> PickPlace | None:
        """The task's goal for obj, else its first goal (None: nothing left)."""
        goals = self.env.task.pick_place_goals(self.env.model, self.env.data, self.env.layout)
        if obj is not None:
            for g in goals:
                if g.obj == obj:
                    return g
        return goals[0] if goals else None

    def target(self, matched: str | None) -> str | None:
        """The object of the segment: the held one, else `matched` if it is left to do, else the first."""
        if self.expert.holding:
            return self.expert.target
        goals = self.env.task.pick_place_goals(self.env.model, self.env.data, self.env.layout)
        names = [g.obj for g in goals]
        return matched if matched in names else (names[0] if names else None)

    def _progress_distance(self, target: str | None) -> tuple[tuple, float]:
        env = self.env
        if target is None:
            return (), 0.0
        if self.expert.holding:
            goal = self.goal(target)
            if goal is None:
                return ("place", target), 0.0
            d = float(np.linalg.norm(env.object_position(target)[:2] - np.array(goal.release_xyz[:2])))
            return ("place", target), d
        return ("pick", target), float(np.linalg.norm(env.object_position(target) - env.tcp_pose()[:3, 3]))

    def stalled(self, target: str | None) -> bool:
        """Whether the segment has made no `progress_step` of progress in `patience` seconds."""
        return self._progress.stalled(*self._progress_distance(target), self.env.t)

    def update_holding(self) -> None:
        """After a chunk: a grasp counts (the planner's world attaches the object) once the fingers,
        commanded closed, have stopped with something between them and a manipuland's centre is
        within HOLD_TOLERANCE of the TCP; an open command, or fingers shut on nothing, release it."""
        env, ex = self.env, self.expert
        settled = env.finger_speed() < FINGERS_SETTLED
        width = env.observe().gripper_width
        if ex.holding and (gripper_open(self.gripper) or (settled and width < GRASP_MIN_WIDTH)):
            ex.detach()
            if gripper_open(self.gripper):
                self.segments.finish("policy", env.t, "released")
            else:
                self.segments.close(env.t, "the object slipped out")
        elif not ex.holding and gripper_closed(self.gripper) and settled and width > GRASP_MIN_WIDTH:
            tcp = env.tcp_pose()[:3, 3]
            names = list(env.task.manipulands(env.layout))
            d = {n: float(np.linalg.norm(env.object_position(n) - tcp)) for n in names}
            near = min(d, key=d.get) if d else None
            if near is not None and d[near] < HOLD_TOLERANCE:
                ex.attach(near)
                self.segments.finish("policy", env.t, "grasped")
        self.begin_segment()

    def begin_segment(self) -> None:
        """The segment the episode is in now: a pick of the target, or a place of the held object."""
        ex = self.expert
        self.segments.begin("place" if ex.holding else "pick", ex.target if ex.holding else self.target(None),
                            self.env.t)

    # ---- the planner takes over --------------------------------------------------------------
    def fallback(self, target: str | None, why: str, *, direct: bool = False) -> None:
        """The planner-only path for the current segment: pick the target, or place the held
        object; with `direct`, a pick straight from where the arm is when it can."""
        ex = self.expert
        self.interventions["fallback_segments"] += 1
        self.interventions[f"fallback_{why}"] += 1
        for q in self.filter.stop().q:
            ex.actuator.send(q, self.gripper)
        segment = "place" if ex.holding else "pick"
        goal = self.goal(target)
        if ex.holding and goal is not None and goal.obj != ex.target:  # the held object, to the same release
            goal = PickPlace(ex.target, goal.release_xyz)
        self.log.add({"step": self.log.decisions, "t": round(self.env.t, 4),
                      "fallback": f"{segment}[{goal.obj if goal else None}]", "reason": why})
        self.log.decisions += 1
        if goal is None:
            return
        self.in_fallback = True
        try:
            if self.on_takeover is not None:
                self.on_takeover()
            plan = ex.direct_grasp(goal.obj) if direct and not ex.holding else None
            if plan is None:
                self.retreat()
            if ex.holding:
                ex.place(goal)
                self.segments.finish("fallback", self.env.t, "released")
            elif ex.pick(goal, plan):
                self.segments.finish("fallback", self.env.t, "grasped")
        finally:
            self.in_fallback = False
            self.gripper = GRIPPER_WIDTH_MAX if not ex.holding else 0.0
        self.filter.reset(self.env.commanded_q)
        self._progress.reset()
        self.rejections = self.goal_rejections = 0
        self.begin_segment()

    def left_behind(self, q: np.ndarray) -> frozenset[str]:
        """What the arm (or its held object) touches at q that a retreat straight up may leave
        unchecked: everything but the task's protected objects."""
        protected = set(self.env.protected())
        return frozenset(b for _, b in self.world.check(q, CollisionQuery(margin=0.0), clearance=False).pairs
                         if b not in protected)

    def retreat(self) -> None:
        """If the policy left the arm inside the planner's clearance margin, back straight up out
        of it, checked for contact with all but what is already touched (never a protected
        object: touching that, there is no retreat)."""
        self.expert.sync_world()
        contact = CollisionQuery(margin=0.0, ignore=self.left_behind(self.env.commanded_q))
        if self.expert.motions.back_out(contact, self.gripper):
            self.interventions["retreats"] += 1

    # ---- the report ----------------------------------------------------------------------------
    def summary_checks(self, report: SafetyReport, verdict_counts: dict[str, Counter]) -> None:
        """The verifier's verdict counts and the filter's tallies, as checks."""
        summary_checks(report, verdict_counts, self.filter.counts, self.interventions["fallback_segments"])

    def run(self, act: Callable[[], FailureCategory | None]) -> FailureCategory | None:
        """Run a policy-driven episode's loop `act` (`supervised_run`), its segments logged."""
        self.begin_segment()
        failure = supervised_run(self.filter, self.env.commanded_q, self.log, act)
        if self.env.success():
            self.segments.discard()
        self.segments.close(self.env.t, failure or "episode ended")
        return failure

    @property
    def intervention_total(self) -> int:
        return intervention_total(self.interventions)

    @property
    def preview_tcp(self) -> np.ndarray | None:
        return self.expert.preview_tcp if self.in_fallback else None

    @property
    def preview_points(self) -> dict[str, np.ndarray]:
        return self.expert.preview_points if self.in_fallback else {}
