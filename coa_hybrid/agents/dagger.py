"""DAgger data: the learned policy drives until a hand-over, then the planner-only expert
finishes the episode from the state the policy left, and only the expert's part is recorded.

Behaviour cloning on planner demos sees only the expert's own states; the policy drifts off them
and has no label there (the compounding-error problem). Here the policy acts as in the learned
mode (its chain as predicted, not verified, its chunks sent as they are), watched so that the
episode stays clean enough to finish. It hands over to the planner

- at a time drawn per seed (`handover_at`, uniform in [handover_min, handover_max]),
- when its next chunk would leave the joint range or come within the safety filter's look-ahead
  margin of a protected object (the pot): the policy was about to end the episode on an unsafe
  command or to disturb what it must not touch (the table, the bin and the trash it may touch,
  as success allows),
- when its next chunk takes a wrist joint (5-7) within `stop_margin` of its stop: over several
  picks the policy's wrist drifts towards a stop where no demonstration goes (the expert keeps the
  wrist mid-range, `PlannerExpert.natural_yaw`), so the expert's labels there turn it back,
- when its next chunk moves a joint by more than SELF_MOTION_JOINT while the TCP stays within
  SELF_MOTION_TCP (`self_motion`): the 7-DoF arm turning through its redundancy, which relative
  joint targets leave free; the policy's base and wrist turn together onto joint 7's stop that
  way, where the expert never goes,
- when it stalls (no progress of `HybridConfig.progress_step` in `patience` seconds),
- with `approach_handover` (a distance), not at the drawn time but at the first approach after
  it: once the policy, its hand open and empty, has brought the TCP within that distance of its
  target's grasp point. The planner then takes the grasp straight from there when it can
  (`PlannerExpert.direct_grasp`), so the labels of the policy's own approach say where to go on
  to and where to close (the policy's closings fall short of the expert's, and no other
  hand-over labels those states),
- with `miss_handover`, when the fingers, commanded closed, have shut on nothing (`missed_grasp`):
  a missed or slipped grasp. The expert never closes on nothing, so the policy has no label
  there and carries the empty hand on to the bin; the expert's labels re-open and re-grasp,

whichever comes first. The planner then backs out of its clearance margin (the verified mode's
retreat), finishes the current segment (picks the target, or places what is held) and the rest
of the task, and returns home. A `DemoRecorder` with `from_start=False` records from the retreat
on: observations of states the policy reached, labelled by the expert.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coa_hybrid.constants import GRASP_MIN_WIDTH, GRIPPER_WIDTH_MAX
from coa_hybrid.errors import UserInputError
from coa_hybrid.agents.planner.expert import FINGERS_SETTLED
from coa_hybrid.agents.verified import VerifiedAgent
from coa_hybrid.sim.scene import mirror_shapes
from planners.collision import CollisionQuery
from robots.limits import JointLimits


@dataclass(frozen=True)
class DaggerConfig:
    """handover_max [s]: the latest hand-over (simulated time); handover_min [s]: the earliest;
    stop_margin [rad]: hand over when a wrist joint's target comes this close to its stop (planner
    demos keep joints 5-7 at least 0.67 rad from their stops; the base and the elbow come closer);
    miss_handover: hand over when the fingers have shut on nothing (off by default: rounds
    collected before it reproduce); approach_handover [m]: from the drawn time on, hand over
    when the empty, open hand comes this close to its target's grasp point, and let the planner
    grasp straight from there (0: off, hand over at the drawn time)."""

    handover_max: float = 25.0
    handover_min: float = 0.5
    stop_margin: float = 0.5
    miss_handover: bool = False
    approach_handover: float = 0.0

    def __post_init__(self) -> None:
        if self.handover_min < 0.0:
            raise UserInputError(f"--handover-min must be >= 0 s, got {self.handover_min}")
        if not self.handover_min < self.handover_max:
            raise UserInputError(f"--handover-max must be > --handover-min ({self.handover_min} s), "
                                 f"got {self.handover_max}")
        if not 0.0 <= self.stop_margin < 1.0:
            raise UserInputError(f"--stop-margin must be in [0, 1) rad, got {self.stop_margin}")
        if not 0.0 <= self.approach_handover <= APPROACH_MAX:
            raise UserInputError(f"--approach-handover must be in [0, {APPROACH_MAX}] m (0: off), "
                                 f"got {self.approach_handover}")


#: the largest `DaggerConfig.approach_handover` [m]: farther, the hand is not approaching yet
APPROACH_MAX = 0.15
#: the joints `DaggerConfig.stop_margin` watches: the wrist (joints 5-7)
WRIST = slice(4, 7)


def handover_time(seed: int, config: DaggerConfig) -> float:
    """The seed's hand-over time [s]: the same seed hands over at the same time."""
    rng = np.random.default_rng([int(seed), 0xDA66E2])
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
    return (commanded_width < 0.5 * GRIPPER_WIDTH_MAX and finger_speed < FINGERS_SETTLED and width < GRASP_MIN_WIDTH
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


class DaggerAgent(VerifiedAgent):
    """The learned policy until the hand-over, then the planner (see the module docstring).

    `recording` turns True when the expert takes over; `target`, `holding`, `intended_q` and
    `grasp_points` are the expert's (what a `DemoRecorder` labels the steps with)."""

    def __init__(self, *args, handover_at: float, stop_margin: float = DaggerConfig.stop_margin,
                 miss_handover: bool = DaggerConfig.miss_handover,
                 approach_handover: float = DaggerConfig.approach_handover, **kwargs):
        super().__init__(*args, **kwargs)
        self.handover_at = float(handover_at)
        self.approach_handover = float(approach_handover)
        self.stop_margin = float(stop_margin)
        self.miss_handover = bool(miss_handover)
        self.recording = False
        self.handover: dict | None = None

    # ---- what the recorder reads: the expert's intent ------------------------------------------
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

    # ---- the episode ---------------------------------------------------------------------------
    def _planner_takes_over(self) -> None:
        self.recording = True  # the expert's part starts here (after the policy's stop)

    def _handover(self, target: str | None, why: str) -> str | None:
        """The planner finishes the segment, then the task, then returns home."""
        self.handover = {"t": round(self.env.t, 4), "reason": why, "decisions": self.decisions,
                         "control_step": self.env.monitor.steps}
        self.filter.follow(np.array(self.env.monitor.commanded[-3:]))  # the stop starts from the policy's motion
        self.report.affordances.append({"step": self.decisions, "handover": why, "t": round(self.env.t, 4)})
        self._fallback(target, why, direct=why == "approach")
        if self.expert.holding:  # the fallback picked: place it too
            self._fallback(target, why)
        self.expert.on_step = self.on_step
        try:
            return self.expert.run()
        finally:
            self.expert.on_step = None

    def _unsafe(self, acts: np.ndarray, target: str | None) -> str | None:
        """Why the chunk must not be sent (a target outside the joint range, a wrist target within
        `stop_margin` of its stop, a self-motion, or a motion into a protected object's look-ahead
        margin), or None."""
        why = joint_watch(acts[:, :7], self.filter.range(), self.filter.limits, self.stop_margin)
        if why is not None:
            return why
        if self_motion(self.env.q, acts[:, :7], self.expert.panda.fk):
            return "self_motion"
        self.expert._sync_world()
        env = self.env
        protected = set(env.task.protected(env.layout))  # the rest may be touched, as in the learned mode
        others = {s.name for s in mirror_shapes(env.model, env.data)} - protected
        watch = CollisionQuery(margin=self._query(target).margin, ignore=frozenset(others))
        if not self.filter.lookahead(env.commanded_q, self.chunk_motion(acts), watch).ok:
            return "collision"
        return None

    def _approaching(self, target: str | None) -> bool:
        """Whether the open, empty hand's TCP is within `approach_handover` of target's grasp point."""
        if target is None or self.expert.holding or self._gripper < 0.5 * GRIPPER_WIDTH_MAX:
            return False
        gap = self.env.tcp_pose()[:3, 3] - self.expert.grasp_point(target)
        return float(np.linalg.norm(gap)) < self.approach_handover

    def _act(self) -> str | None:
        env = self.env
        while not env.success():
            if env.t >= self.time_limit:
                return "timeout"
            target = self._target(None)
            if env.t >= self.handover_at:
                if not self.approach_handover:
                    return self._handover(target, "time")
                if self._approaching(target):
                    return self._handover(target, "approach")
            acts, used, _ = self.decide()
            self.last_chain = self.last_learned_chain = used
            why = self._unsafe(acts, target)
            self.report.affordances.append({"step": self.decisions, "t": round(env.t, 4), "actor": "policy",
                                            "unsafe": why})
            self.decisions += 1
            if why is not None:
                return self._handover(target, why)
            self.send_chunk(acts)  # as the learned mode sends it
            self._gripper = GRIPPER_WIDTH_MAX if acts[-1, 7] > 0.5 * GRIPPER_WIDTH_MAX else 0.0
            self._update_holding()
            if self.miss_handover and missed_grasp(self._gripper, env.observe().gripper_width, env.finger_speed(),
                                                   self.expert.holding):
                return self._handover(target, "missed_grasp")
            if self._stalled(target):
                return self._handover(target, "stalled")
        return None
