"""The grasp search: top-down grasp poses about a point, tried in a fixed order, each through a
chain of stages (IK and collision checks given by the caller) until one passes them all.

The planner-only expert (from the object's pose), its grasp straight from where the hand is, and
the chain verifier (from the predicted grasp points) all search this way; only their stages differ.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

import numpy as np

from planners.errors import ConfigError
from planners.ik import PoseSolution
from planners.poses import top_down_pose, wrap


@dataclass(frozen=True)
class GraspConfig:
    """approach_height: pre-grasp above the grasp along the fingers [m]; lift_height: straight lift
    [m]; min_finger_height: lowest TCP height above the support [m] (the finger tips reach ~9.5 mm
    below the TCP); tilts: turns about the closing axis tried in order [rad]."""

    approach_height: float = 0.10
    lift_height: float = 0.15
    min_finger_height: float = 0.014
    tilts: tuple[float, ...] = (0.0, 0.35, -0.35, 0.6, -0.6)

    def __post_init__(self) -> None:
        for name in ("approach_height", "lift_height", "min_finger_height"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ConfigError(f"{name} must be a finite value >= 0, got {v}")


@dataclass(frozen=True)
class GraspPose:
    """One candidate: TCP poses T_world_tcp (4, 4) at the grasp, above it (pre) and lifted; its yaw
    and tilt [rad], and `turn`, the index of its yaw among those searched."""

    yaw: float
    tilt: float
    turn: int
    grasp: np.ndarray
    pre: np.ndarray
    lift: np.ndarray

    @property
    def label(self) -> str:
        return f"yaw {np.degrees(self.yaw):.0f} deg, tilt {np.degrees(self.tilt):.0f} deg"


def grasp_poses(point: np.ndarray, yaws: Sequence[float], config: GraspConfig) -> list[GraspPose]:
    """The candidates at `point` (3,) [m]: every tilt of `config` (outer) for every yaw (inner)."""
    out = []
    for tilt in config.tilts:
        for turn, yaw in enumerate(yaws):
            T = top_down_pose(point, yaw, tilt)
            pre, lift = T.copy(), T.copy()
            pre[:3, 3] -= config.approach_height * T[:3, 2]
            lift[:3, 3] += [0.0, 0.0, config.lift_height]
            out.append(GraspPose(yaw, tilt, turn, T, pre, lift))
    return out


def face_yaws(object_yaw: float, reference: float) -> list[float]:
    """The four yaws [rad] whose fingers close on the faces of an object turned by `object_yaw`,
    each within half a turn of `reference`, the nearest first."""
    return sorted((reference + wrap(object_yaw + k * np.pi / 2 - reference) for k in range(4)),
                  key=lambda y: abs(y - reference))


#: one stage of the search: (the pose, the configuration the stage before found or None) -> result
Stage = Callable[[GraspPose, "np.ndarray | None"], PoseSolution]


@dataclass(frozen=True)
class GraspSearch:
    """pose: the first candidate to pass every stage and be accepted (None: none was), with the
    configurations q its stages found; tried: (candidate, reason) of each that was not taken;
    deferred: (candidate, q, reason) of those that passed every stage but were not accepted;
    error: the position error [m] of the last IK solved."""

    pose: GraspPose | None
    q: tuple[np.ndarray, ...]
    tried: tuple[tuple[GraspPose, str], ...]
    deferred: tuple[tuple[GraspPose, tuple[np.ndarray, ...], str], ...]
    error: float


def search_grasps(poses: Iterable[GraspPose], stages: Sequence[Stage],
                  accept: Callable[[GraspPose, tuple[np.ndarray, ...]], str | None] | None = None) -> GraspSearch:
    """Try each pose through the stages in order; the first to pass them all whose configurations
    `accept` does not object to (it returns the reason, or None) is the grasp."""
    tried, deferred, error = [], [], float("nan")
    for pose in poses:
        found: list[np.ndarray] = []
        reason = ""
        for stage in stages:
            res = stage(pose, found[-1] if found else None)
            error = res.error
            if res.q is None:
                reason = res.reason
                break
            found.append(res.q)
        else:
            reason = accept(pose, tuple(found)) if accept is not None else None
            if reason is None:
                return GraspSearch(pose, tuple(found), tuple(tried), tuple(deferred), error)
            deferred.append((pose, tuple(found), reason))
        tried.append((pose, reason))
    return GraspSearch(None, (), tuple(tried), tuple(deferred), error)
