"""What every agent shares: the actuator that sends commands, the log of its decisions, and the
protocol the episode runner and the episode's observers see."""

from __future__ import annotations

from collections import deque

from typing import Any, Callable, NamedTuple, Protocol

import numpy as np

from coa_hybrid.errors import TimeUp
from coa_hybrid.report import FailureCategory, SafetyReport
from coa_hybrid.sim.cell import Cell
from coa_hybrid.sim.env import Environment


class Robot(Protocol):
    """What the planner's parts need of the robot: the simulator's `Environment` or a `Cell`."""

    seed: int

    @property
    def t(self) -> float: ...

    @property
    def control_dt(self) -> float: ...

    @property
    def q(self) -> np.ndarray: ...

    @property
    def commanded_q(self) -> np.ndarray: ...

    def finger_speed(self) -> float: ...

    def step(self, action: np.ndarray) -> Any: ...


class Actuator:
    """Sends one control step to the robot (a `Cell`, or the `Environment` for the planner's
    oracle), then tells the episode's observers (`on_step`). No step starts at or after the
    `deadline` [s] of the episode's clock (None: no limit): `send` raises `TimeUp` instead."""

    def __init__(self, robot: Cell | Environment):
        self.robot = robot
        self.on_step: Callable[[], None] | None = None
        self.deadline: float | None = None
        self._recent: deque = deque(maxlen=3)

    def send(self, q: np.ndarray, gripper: float) -> None:
        """Joint targets q (7,) [rad] and the gripper width [m] for one control step."""
        if self.deadline is not None and self.robot.t >= self.deadline - 1e-9:  # t sums control_dt steps
            raise TimeUp(f"the time limit of {self.deadline:g} s is reached")
        self.robot.step(np.concatenate([q, [gripper]]))
        self._recent.append(np.array(q, float))
        if self.on_step is not None:
            self.on_step()

    def recent(self) -> np.ndarray:
        """The last joint targets sent (up to 3, 7) [rad], oldest first; the commanded joints
        when nothing was sent yet."""
        return np.array(self._recent) if self._recent else self.robot.commanded_q[None]


class DecisionLog:
    """The report's per-decision entries (`report.affordances`) and the number of decisions so far."""

    def __init__(self, report: SafetyReport):
        self.report = report
        self.decisions = 0

    def add(self, entry: dict[str, Any]) -> dict[str, Any]:
        self.report.affordances.append(entry)
        return entry


class EpisodeEnd(NamedTuple):
    """A decision that ends the episode, with its failure (None: it ended well)."""

    failure: FailureCategory | None


def decision_loop(cell: Cell, time_limit: float, decide: Callable[[], EpisodeEnd | None]
                  ) -> FailureCategory | None:
    """Call `decide` until the harness ends the episode, a decision does, or the time [s] is up
    (between decisions, or within one at the actuator's deadline)."""
    try:
        while not cell.done():
            if cell.t >= time_limit:
                return FailureCategory.TIMEOUT
            end = decide()
            if end is not None:
                return end.failure
    except TimeUp:
        return FailureCategory.TIMEOUT
    return None


#: the evaluator's check of a decision: (its report entry, the commands sent before it (3, 7), the
#: chunk proposed (k, 8), the lifted movement (m, 3) or None, the motion the filter sent for it
#: (N, 7), or None when it rejected the chunk) -> None; it writes into the entry
Audit = Callable[[dict, np.ndarray, np.ndarray, "np.ndarray | None", "np.ndarray | None"], None]


class Agent(Protocol):
    """What the episode runner needs of an agent (`coa_hybrid.agents.modes.MODES` builds them).

    Observers read, after every control step: `preview_tcp` (N, 3) and `preview_points` (name ->
    (3,)) of a planned motion, `last_chain` and `last_learned_chain` (label-camera pixels, at
    `chain_width` px wide) of a policy's decision, and for demonstration labels `target`,
    `holding`, `intended_q` (7,), `grasp_points` (object -> (3, 3)) and `recording`; recordings also
    read, where an agent has them, `last_verdicts` (kind -> Verdict, its `world` the 3D points used)
    and `perceived_points` (the perceived world's occupied voxels (N, 3))."""

    actuator: Actuator
    time_limit: float  # the episode's [s] (the runner sets it as the actuator's deadline)
    stats: Any  # PlanStats of the segments the planner executed
    interventions: dict[str, int]
    intervention_total: int

    def run(self) -> FailureCategory | None:
        """Act until the task is done, the time is up or a check fails; the failure, or None."""

    def finish(self, report: SafetyReport) -> None:
        """Add the checks that sum up the episode (after the observers have finished)."""

    def command_checks(self, report: SafetyReport) -> None:
        """Add checks of the commands sent, beside the runner's own."""

    def execution(self) -> dict[str, Any]:
        """The agent's fields of the report's `execution` block."""
