"""The planner-only expert's settings and thresholds."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coa_hybrid.errors import ConfigError
from coa_hybrid.sim.scene import TABLE
from planners.collision import CONTACT_MARGIN, TRANSIT_CLEARANCE, CollisionQuery
from planners.grasp import GraspConfig
from planners.ik import DEFAULT_IK_SOLVER, IK_SOLVERS
from planners.ompl_planner import PlannerConfig
from planners.timing import TimingConfig

#: Finger speed below which the fingers have stopped (closed on something or on nothing) [m/s].
FINGERS_SETTLED = 0.002
#: A held object's centre stays this close to the TCP [m]; farther means it was dropped.
HOLD_TOLERANCE = 0.05
#: A grasp straight from where the hand is (`Grasps.direct`): the TCP's height above the grasp
#: point is at least this times its horizontal distance (within 45 degrees of the vertical) ...
DIRECT_CONE = 1.0
#: ... or its horizontal distance at most this [m] (a nudge within the open fingers' reach).
DIRECT_NUDGE = 0.025


@dataclass(frozen=True)
class ExpertConfig:
    """Distances [m], times [s], angles [rad].

    clearance: kept from every obstacle in transit; near_clearance: from the other obstacles on
    the short vertical approach and lift; contact_margin: to the table while the fingers are
    near it; transfer_timing: the slower limits while an object is held; travel_height: > 0 routes
    transits and transfers over the top at this TCP height above the table (`Motions.travel`);
    wrist_margin: > 0 takes a grasp with joint 7 this near a stop only when no other works;
    perturbation: DART offsets of this std per joint at each segment's middle (0: off)."""

    planner: PlannerConfig = PlannerConfig()
    timing: TimingConfig = TimingConfig()
    transfer_timing: TimingConfig = TimingConfig(velocity_scale=0.3, acceleration_scale=0.15)
    grasp: GraspConfig = GraspConfig()
    clearance: float = TRANSIT_CLEARANCE
    near_clearance: float = 0.005
    contact_margin: float = CONTACT_MARGIN
    close_time: float = 0.6
    release_time: float = 0.8
    settle_tolerance: float = 0.003
    max_attempts: int = 2  # picks of one object before the episode gives up
    ik_solver: str = DEFAULT_IK_SOLVER
    ik_attempts: int = 16
    replans: int = 4
    detour_ratio: float = 1.5
    via_heights: tuple[float, ...] = (0.36, 0.46)  # TCP heights of over-the-top waypoints tried before OMPL
    via_ratio: float = 3.0  # longest accepted via path, times the straight joint distance
    max_straight_jump: float = 0.6  # largest joint change of a straight approach or lift
    travel_height: float = 0.0
    wrist_margin: float = 0.0
    perturbation: float = 0.0

    def __post_init__(self) -> None:
        for name in ("clearance", "near_clearance", "contact_margin", "close_time", "release_time", "settle_tolerance",
                     "via_ratio", "max_straight_jump", "perturbation", "travel_height", "wrist_margin"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ConfigError(f"{name} must be a finite value >= 0, got {v}")
        if self.max_attempts < 1 or self.ik_attempts < 1 or self.replans < 0 or self.detour_ratio < 1.0:
            raise ConfigError("max_attempts and ik_attempts must be >= 1, replans >= 0, detour_ratio >= 1")
        if self.ik_solver not in IK_SOLVERS:
            raise ConfigError(f"ik_solver must be one of {IK_SOLVERS}, got {self.ik_solver!r}")

    def transit_query(self) -> CollisionQuery:
        """In transit: every obstacle at the clearance."""
        return CollisionQuery(margin=self.clearance)

    def near_query(self, target: str) -> CollisionQuery:
        """On the vertical approach and lift: the target ignored, the table at the contact margin."""
        return CollisionQuery(margin=self.near_clearance, ignore=frozenset({target}),
                              margins=((TABLE, self.contact_margin),))

    def close_query(self) -> CollisionQuery:
        """Working close to an obstacle on purpose (a handle threaded onto a peg): every obstacle,
        the held object's too, at the near clearance, the table at the contact margin."""
        return CollisionQuery(margin=self.near_clearance, margins=((TABLE, self.contact_margin),))

    def tool_query(self, held: str, touches: str = TABLE) -> CollisionQuery:
        """Working with the held tool `held`: it may touch `touches` (the table it wipes, the nail it
        strikes), nothing else may; the table at the contact margin."""
        return CollisionQuery(margin=self.near_clearance, margins=((TABLE, self.contact_margin),),
                              allowed=frozenset({(f"held:{held}", touches)}))
