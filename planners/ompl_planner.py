"""Joint-space motion planning with OMPL (RRTConnect by default).

Motion checks step at most `resolution` [rad] per joint (OMPL's default, a
fraction of the space extent, is ~0.13 rad for the Panda and cuts through thin
walls). The solution is simplified, then re-checked densely by the caller
(`planners.path.check_path`). Seeded: the same seed and query give the same path.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import ompl.base as ob
import ompl.geometric as og
import ompl.util as ou

from planners.errors import ConfigError, PlanningError
from robots.limits import FRANKA_LIMITS, PLANNING_INSET, JointLimits

PLANNERS: dict[str, Callable] = {
    "RRTConnect": og.RRTConnect,
    "RRT": og.RRT,
    "RRTstar": og.RRTstar,
}
for _name in ("PRM", "KPIECE1", "BKPIECE1", "LBKPIECE1", "EST", "BiEST", "SBL", "STRIDE", "BITstar"):
    if hasattr(og, _name):
        PLANNERS[_name] = getattr(og, _name)

ou.setLogLevel(ou.LogLevel.LOG_WARN)

#: RRT-Connect compiled on the batched certificates (`planners.rrt`: it plans in a CollisionWorld,
#: `plan_in_world`, not under a Python validity callable)
COMPILED = "BatchRRTConnect"

#: How a solution is shortened: "rope" pulls it tight like a rope between its ends
#: (`PathSimplifier.ropeShortcutPath`: on CleanTrash 4x faster than "max" and shorter paths);
#: "max" is OMPL's `simplifySolution` (vertex reduction, shortcuts, B-spline smoothing, repeated
#: while they shorten it); "none" keeps the planner's path.
SIMPLIFIERS = ("rope", "max", "none")


@dataclass(frozen=True)
class PlannerConfig:
    """planner: an OMPL geometric planner name (see PLANNERS) or COMPILED; resolution: max joint step between
    motion checks [rad]; timeout: wall-clock cap [s]; max_checks: deterministic budget of state
    checks; simplify: how the solution is shortened (SIMPLIFIERS); limit_inset: kept from joint
    limits [rad]."""

    planner: str = "RRTConnect"
    resolution: float = 0.01
    timeout: float = 10.0
    max_checks: int = 400_000
    simplify: str = "rope"
    limit_inset: float = PLANNING_INSET

    def __post_init__(self) -> None:
        if self.planner not in PLANNERS and self.planner != COMPILED:
            raise ConfigError(f"planner must be one of {', '.join([COMPILED, *sorted(PLANNERS)])}, "
                              f"got {self.planner!r}")
        if self.simplify not in SIMPLIFIERS:
            raise ConfigError(f"simplify must be one of {', '.join(SIMPLIFIERS)}, got {self.simplify!r}")
        if not 0 < self.resolution <= 0.01:
            raise ConfigError(f"resolution must be in (0, 0.01] rad, got {self.resolution}")
        if self.timeout <= 0 or self.max_checks <= 0:
            raise ConfigError("timeout and max_checks must be positive")


@dataclass(frozen=True)
class PlanResult:
    """path (k, 7) from start to goal (None unless status == "exact"); status: exact |
    invalid_start | invalid_goal | no_solution; time_s: wall time; states_checked: validity calls."""

    path: np.ndarray | None
    status: str
    time_s: float
    states_checked: int

    @property
    def ok(self) -> bool:
        return self.status == "exact"


def _seed_ompl(seed: int) -> None:
    # OMPL complains (at error level) when reseeded after its first RNG; reseeding is what we want:
    # every RNG built afterwards (planner, sampler, simplifier) derives from this seed.
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LogLevel.LOG_NONE)
    ou.RNG.setSeed(int(seed) % (2**31 - 2) + 1)
    ou.setLogLevel(level)


class _BatchedMotions(ob.MotionValidator):
    """OMPL's discrete motion check (the n states every `resolution` along the motion, the end
    included, the start assumed valid) asked of `motion_valid(a, b, n)` in one call a motion."""

    def __init__(self, si: ob.SpaceInformation, motion_valid: Callable[[np.ndarray, np.ndarray, int], bool],
                 counted: Callable[[int], None]):
        super().__init__(si)
        self._space, self._motion_valid, self._counted = si.getStateSpace(), motion_valid, counted

    def checkMotion(self, s1, s2) -> bool:  # noqa: N802 (OMPL's name)
        a = np.fromiter((s1[i] for i in range(7)), float, 7)
        b = np.fromiter((s2[i] for i in range(7)), float, 7)
        nd = int(self._space.validSegmentCount(s1, s2))
        self._counted(nd)
        return bool(self._motion_valid(a, b, nd))


def planning_ends(start: np.ndarray, goal: np.ndarray, valid: Callable[[np.ndarray], bool], config: PlannerConfig,
                  limits: JointLimits) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, str | None]:
    """A query's ends, as every planner takes them: (start clipped into the box, goal, the box's lo
    and hi: the limits less config.limit_inset, "invalid_start" or "invalid_goal" or None). Raises
    PlanningError unless both are finite (7,) arrays."""
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    if start.shape != (7,) or goal.shape != (7,) or not (np.all(np.isfinite(start)) and np.all(np.isfinite(goal))):
        raise PlanningError(f"start and goal must be finite (7,) arrays, got {start.shape} and {goal.shape}")
    lo = limits.q_min + config.limit_inset
    hi = limits.q_max - config.limit_inset
    refused = None
    if np.any(start < lo - 1e-9) or np.any(start > hi + 1e-9) or not valid(start):
        refused = "invalid_start"
    elif np.any(goal < lo) or np.any(goal > hi) or not valid(goal):
        refused = "invalid_goal"
    return np.clip(start, lo, hi), goal, lo, hi, refused


def plan_joint_path(
    start: np.ndarray,
    goal: np.ndarray,
    is_valid: Callable[[np.ndarray], bool],
    *,
    config: PlannerConfig = PlannerConfig(),
    seed: int = 0,
    limits: JointLimits = FRANKA_LIMITS,
    motion_valid: Callable[[np.ndarray, np.ndarray, int], bool] | None = None,
) -> PlanResult:
    """Plan a collision-free joint path from start (7,) to goal (7,) under `is_valid(q) -> bool`;
    with `motion_valid(a, b, n) -> bool` (whether is_valid holds at a + (b - a) * k / n for
    k = 1..n: `CollisionWorld.motion_valid`) each motion is checked in one call, with the same
    verdicts."""
    if config.planner == COMPILED:
        raise ConfigError(f"{COMPILED} plans in a CollisionWorld: planners.rrt.plan_in_world")
    t0 = time.perf_counter()
    n_checks = 0

    def valid(q: np.ndarray) -> bool:
        nonlocal n_checks
        n_checks += 1
        return bool(is_valid(q))

    start, goal, lo, hi, refused = planning_ends(start, goal, valid, config, limits)
    if refused:
        return PlanResult(None, refused, time.perf_counter() - t0, n_checks)

    _seed_ompl(seed)
    space = ob.RealVectorStateSpace(7)
    bounds = ob.RealVectorBounds(7)
    for i in range(7):
        bounds.setLow(i, float(lo[i]))
        bounds.setHigh(i, float(hi[i]))
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)
    ss.setStateValidityChecker(lambda st: valid(np.fromiter((st[i] for i in range(7)), float, 7)))
    si = ss.getSpaceInformation()
    si.setStateValidityCheckingResolution(config.resolution / space.getMaximumExtent())
    if motion_valid is not None:
        def counted(n: int) -> None:
            nonlocal n_checks
            n_checks += n

        si.setMotionValidator(_BatchedMotions(si, motion_valid, counted))
    s, g = space.allocState(), space.allocState()
    s[0:7] = [float(x) for x in start]
    g[0:7] = [float(x) for x in goal]
    ss.setStartAndGoalStates(s, g)
    ss.setPlanner(PLANNERS[config.planner](si))
    deadline = t0 + config.timeout
    ptc = ob.PlannerTerminationCondition(lambda: n_checks > config.max_checks or time.perf_counter() > deadline)
    ss.solve(ptc)
    if not ss.haveExactSolutionPath():
        return PlanResult(None, "no_solution", time.perf_counter() - t0, n_checks)
    path = ss.getSolutionPath()
    if config.simplify == "rope":
        og.PathSimplifier(si).ropeShortcutPath(path)
    elif config.simplify == "max":
        ss.simplifySolution()
        path = ss.getSolutionPath()
    states = np.array([[st[i] for i in range(7)] for st in path.getStates()])
    states[0], states[-1] = start, goal
    return PlanResult(states, "exact", time.perf_counter() - t0, n_checks)
