"""DAgger data (`collect --dagger`): the learned policy drives until a hand-over, then the
planner-only expert finishes the episode from the state the policy left, and only the expert's
part is recorded (its labels on states the policy reached).

The policy acts as in the learned mode (its chain as predicted, its chunks sent as they are),
watched so that the episode stays clean enough to finish. It hands over to the planner at a time
drawn per seed; when its next chunk would leave the joint range, bring a wrist joint within
`stop_margin` of its stop, turn the arm through its redundancy (`self_motion`), or come within
the look-ahead margin of a protected object; when it stalls; with `approach_handover`, at its
first approach after the drawn time; with `miss_handover`, when the fingers shut on nothing.
The planner then backs out of its clearance margin, finishes the segment and the task.
"""


from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np

from coa_hybrid.agents.base import EpisodeEnd, decision_loop
from coa_hybrid.agents.learned import PolicyAgent
from coa_hybrid.agents.planner import ExpertConfig
from coa_hybrid.agents.planner.config import FINGERS_SETTLED
from coa_hybrid.agents.supervision import VERIFIED_KINDS, HybridConfig, Supervisor, supervised
from coa_hybrid.constants import GRASP_MIN_WIDTH, HANDOVER_SALT, gripper_closed, gripper_command
from coa_hybrid.errors import ConfigError
from coa_hybrid.policy.decoding import Decoding
from coa_hybrid.policy.loading import LoadedPolicy
from coa_hybrid.report import Check, FailureCategory, SafetyReport, add_command_check
from coa_hybrid.sim.cell import Cell, object_word
from coa_hybrid.sim.env import Environment
from coa_hybrid.sim.scene import mirror_shapes
from planners.collision import CollisionQuery
from robots.limits import JointLimits
from robots.pinocchio_panda import PinocchioPanda


@dataclass(frozen=True)
class DaggerConfig:
    """handover_max [s]: the latest hand-over (simulated time); handover_min [s]: the earliest;
    stop_margin [rad]: hand over when a wrist joint's target comes this close to its stop (planner
    demos keep joints 5-7 at least 0.67 rad from their stops; the base and the elbow come closer);
    miss_handover: hand over when the fingers have shut on nothing; approach_handover [m]: from the drawn time on, hand over
    when the empty, open hand comes this close to its target's grasp point, and let the planner
    grasp straight from there (0: off, hand over at the drawn time)."""

    handover_max: float = 25.0
    handover_min: float = 0.5
    stop_margin: float = 0.5
    miss_handover: bool = False
    approach_handover: float = 0.0

    def __post_init__(self) -> None:
        if self.handover_min < 0.0:
            raise ConfigError(f"--handover-min must be >= 0 s, got {self.handover_min}")
        if not self.handover_min < self.handover_max:
            raise ConfigError(f"--handover-max must be > --handover-min ({self.handover_min} s), "
                                 f"got {self.handover_max}")
        if not 0.0 <= self.stop_margin < 1.0:
            raise ConfigError(f"--stop-margin must be in [0, 1) rad, got {self.stop_margin}")
        if not 0.0 <= self.approach_handover <= APPROACH_MAX:
            raise ConfigError(f"--approach-handover must be in [0, {APPROACH_MAX}] m (0: off), "
                                 f"got {self.approach_handover}")


#: the largest `DaggerConfig.approach_handover` [m]: farther, the hand is not approaching yet
APPROACH_MAX = 0.15
#: the joints `DaggerConfig.stop_margin` watches: the wrist (joints 5-7)
WRIST = slice(4, 7)


def handover_time(seed: int, config: DaggerConfig) -> float:
    """The seed's hand-over time [s]: the same seed hands over at the same time."""
    rng = np.random.default_rng([int(seed), HANDOVER_SALT])
    return float(rng.uniform(config.handover_min, config.handover_max))


#: `self_motion`: a joint moving more than this [rad] over a chunk ... (the expert's demos: 0.13
#: rad at the 99th percentile of 0.4 s windows with the TCP within 3 cm, 0.43 at most)
SELF_MOTION_JOINT = 0.45
#: ... while the TCP stays within this [m] of where it starts
SELF_MOTION_TCP = 0.03


def self_motion(q_now: np.ndarray, targets: np.ndarray, fk, *, joint_step: float = SELF_MOTION_JOINT,
                tcp_still: float = SELF_MOTION_TCP) -> bool:
    """Whether the chunk's joint targets (N, 7), from the joints q_now, turn some joint by more
    than `joint_step` [rad] while every target keeps the TCP within `tcp_still` [m] of its
    position at q_now (fk(q) -> pin.SE3 of the TCP)."""
    if np.max(np.abs(targets - q_now)) <= joint_step:
        return False
    p0 = fk(q_now).translation
    return all(np.linalg.norm(fk(q).translation - p0) < tcp_still for q in targets)


def missed_grasp(commanded_width: float, width: float, finger_speed: float, holding: bool) -> bool:
    """Whether the hand, commanded closed (`commanded_width` below half the opening), has shut on
    nothing: the fingers have stopped (slower than FINGERS_SETTLED) under GRASP_MIN_WIDTH apart
    with no object held. Fingers still moving are not judged."""
    return (gripper_closed(commanded_width) and finger_speed < FINGERS_SETTLED and width < GRASP_MIN_WIDTH
            and not holding)


def joint_watch(targets: np.ndarray, allowed: tuple[np.ndarray, np.ndarray], limits: JointLimits,
                stop_margin: float) -> str | None:
    """"q_limit" if a joint target (N, 7) is outside `allowed` (lo, hi: the safety filter's range),
    "near_stop" if a wrist target is within `stop_margin` of its stop, else None."""
    lo, hi = allowed
    if np.any(targets < lo) or np.any(targets > hi):
        return "q_limit"
    wrist = targets[:, WRIST]
    if np.any(wrist < limits.q_min[WRIST] + stop_margin) or np.any(wrist > limits.q_max[WRIST] - stop_margin):
        return "near_stop"
    return None


class DaggerAgent:
    """The learned policy until the hand-over, then the planner (see the module docstring).

    `recording` turns True when the expert takes over; `target`, `holding`, `intended_q` and
    `grasp_points` are the expert's (what a `DemoRecorder` labels the steps with)."""

    def __init__(self, env: Environment, report: SafetyReport, loaded: LoadedPolicy, *, panda: PinocchioPanda,
                 instruction: str, handover_at: float, config: DaggerConfig = DaggerConfig(),
                 expert_config: ExpertConfig = ExpertConfig(), decoding: Decoding = Decoding(),
                 time_limit: float | None = None):
        self.env, self.report, self.cfg = env, report, config
        self.policy = PolicyAgent(Cell(env, env.success), report, loaded, decoding=decoding, instruction=instruction,
                                  label=object_word(env), time_limit=env.task.time_limit if time_limit is None
                                  else time_limit)
        self.actuator, self.log, self.time_limit = self.policy.actuator, self.policy.log, self.policy.time_limit
        self.hybrid = HybridConfig()
        self.supervisor = Supervisor(env, self.policy, panda, self.hybrid, expert_config)
        self.supervisor.on_takeover = self._takeover
        self.expert, self.filter = self.supervisor.expert, self.supervisor.filter
        self.stats, self.interventions = self.expert.stats, self.supervisor.interventions
        self.handover_at = float(handover_at)
        self.recording = False
        self.handover: dict | None = None
        self.last_chain = self.last_learned_chain = None
        self.chain_width = self.policy.chain_width

    # ---- what the recorder and the episode runner read: the expert's intent --------------------
    preview_tcp = supervised("preview_tcp")
    preview_points = supervised("preview_points")
    intervention_total = supervised("intervention_total")

    @property
    def target(self) -> str | None:
        return self.expert.target

    @property
    def holding(self) -> bool:
        return self.expert.holding

    @property
    def intended_q(self) -> np.ndarray:
        return self.expert.intended_q if self.recording else self.env.commanded_q

    @property
    def grasp_points(self) -> dict[str, np.ndarray]:
        return self.expert.grasp_points

    def finish(self, report: SafetyReport) -> None:
        """The hand-over's and the checkpoint's checks, the supervisor's tallies (the policy's part is
        neither verified nor filtered: all zero)."""
        report.add(self.handover_check())
        self.policy.finish(report)
        self.supervisor.summary_checks(report, {k: Counter() for k in VERIFIED_KINDS})

    def handover_check(self) -> Check:
        """Whether the policy handed over when the seed's rule says: by the time rule at the first
        decision at or after the drawn time, by the approach rule not before it (a safety reason
        hands over at any time). It fails (E_HANDOVER_TIME) when the policy drove past its
        hand-over, or was relieved of an approach before the drawn time. value: the hand-over's
        time (the episode's end when there was none) / threshold: the bound it must keep [s]."""
        p = self.policy
        period = p.decoding.execute * p.lp.record_every * self.env.config.control_dt
        latest = self.handover_at + period - 1e-6  # decisions come every `period`
        h = self.handover
        t = h["t"] if h is not None else round(self.env.t, 4)
        reason = h["reason"] if h is not None else None
        rule = (f"at its first approach within {self.cfg.approach_handover * 100:.0f} cm of its target after "
                f"{self.handover_at:.2f} s" if self.cfg.approach_handover else f"at {self.handover_at:.2f} s")
        if reason == "approach":
            ok, bound = t >= self.handover_at, self.handover_at
            margin = t - bound
        elif reason is None and self.cfg.approach_handover:  # no approach came: the policy may drive on
            ok, bound, margin = True, None, None
        elif reason in (None, "time"):
            ok, bound = t <= latest, latest
            margin = bound - t
        else:  # a safety reason: the planner takes over at once
            ok, bound, margin = True, None, None
        what = "no hand-over" if h is None else f"handed over at {t:.2f} s ({reason})"
        return Check("handover", "input", "pass" if ok else "fail", "OK" if ok else "E_HANDOVER_TIME",
                     f"the policy hands over to the planner {rule}: {what}", value=t, threshold=bound,
                     unit="s", margin=margin)

    def command_checks(self, report: SafetyReport) -> None:
        """What a DAgger demo records, the planner's commands after the hand-over, against the limits."""
        if self.handover is not None:
            add_command_check(report, "exec_commands[expert]", "the planner's commands after the hand-over",
                              self.env.monitor.commanded[self.handover["control_step"]:], self.env.config.control_dt)

    def execution(self) -> dict[str, Any]:
        return {"handover": self.handover, **self.policy.execution()}

    # ---- the episode ---------------------------------------------------------------------------
    def _takeover(self) -> None:
        self.recording = True  # the expert's part starts here (after the policy's stop)

    def _handover(self, target: str | None, why: str) -> EpisodeEnd:
        """The planner finishes the segment, then the task, then returns home."""
        env, sup = self.env, self.supervisor
        self.handover = {"t": round(env.t, 4), "reason": why, "decisions": self.log.decisions,
                         "control_step": env.monitor.steps}
        self.filter.follow(np.array(env.monitor.commanded[-3:]))  # the stop starts from the policy's motion
        self.log.add({"step": self.log.decisions, "handover": why, "t": round(env.t, 4)})
        sup.fallback(target, why, direct=why == "approach")
        if self.expert.holding:  # the fallback picked: place it too
            sup.fallback(target, why)
        return EpisodeEnd(self.expert.run())

    def _unsafe(self, acts: np.ndarray, target: str | None) -> str | None:
        """Why the chunk must not be sent (a target outside the joint range, a wrist target within
        `stop_margin` of its stop, a self-motion, or a motion into a protected object's look-ahead
        margin), or None."""
        why = joint_watch(acts[:, :7], self.filter.range(), self.filter.limits, self.cfg.stop_margin)
        if why is not None:
            return why
        if self_motion(self.env.q, acts[:, :7], self.expert.panda.fk):
            return "self_motion"
        self.expert.sync_world()
        env = self.env
        protected = set(env.protected())  # the rest may be touched, as in the learned mode
        others = {s.name for s in mirror_shapes(env.model, env.data)} - protected
        watch = CollisionQuery(margin=self.hybrid.verifier.clearance, ignore=frozenset(others))
        if not self.filter.lookahead(env.commanded_q, self.policy.chunk_motion(acts), watch).ok:
            return "collision"
        return None

    def _approaching(self, target: str | None) -> bool:
        """Whether the open, empty hand's TCP is within `approach_handover` of target's grasp point."""
        if target is None or self.expert.holding or gripper_closed(self.supervisor.gripper):
            return False
        gap = self.env.tcp_pose()[:3, 3] - self.expert.grasps.grasp_point(target)
        return float(np.linalg.norm(gap)) < self.cfg.approach_handover

    def run(self) -> FailureCategory | None:
        """The policy until the hand-over, then the planner."""
        return self.supervisor.run(lambda: decision_loop(self.policy.cell, self.time_limit, self._step))

    def _step(self) -> EpisodeEnd | None:
        env, sup = self.env, self.supervisor
        target = sup.target(None)
        if env.t >= self.handover_at:
            if not self.cfg.approach_handover:
                return self._handover(target, "time")
            if self._approaching(target):
                return self._handover(target, "approach")
        acts, used, _ = self.policy.decide()
        self.last_chain = self.last_learned_chain = used
        why = self._unsafe(acts, target)
        self.log.add({"step": self.log.decisions, "t": round(env.t, 4), "actor": "policy", "unsafe": why})
        self.log.decisions += 1
        if why is not None:
            return self._handover(target, why)
        self.policy.send_chunk(acts)  # as the learned mode sends it
        sup.gripper = gripper_command(acts[-1, 7])
        sup.update_holding()
        if self.cfg.miss_handover and missed_grasp(sup.gripper, env.observe().gripper_width, env.finger_speed(),
                                                   self.expert.holding):
            return self._handover(target, "missed_grasp")
        if sup.stalled(target):
            return self._handover(target, "stalled")
        return None
