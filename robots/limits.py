"""Franka Emika Panda joint limits (Franka's published control parameters).

This table is the one place these numbers live. Violating a limit is an error
that is reported, never silently clamped (like libfranka and MoveIt).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

JOINT_NAMES: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINT_NAMES: tuple[str, ...] = ("panda_finger_joint1", "panda_finger_joint2")


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits, each of shape (7,).

    q_min, q_max: position [rad]; qd_max: velocity [rad/s];
    qdd_max: acceleration [rad/s^2]; qddd_max: jerk [rad/s^3].
    """

    q_min: np.ndarray
    q_max: np.ndarray
    qd_max: np.ndarray
    qdd_max: np.ndarray
    qddd_max: np.ndarray
    cartesian_v_max: float  # [m/s]
    cartesian_a_max: float  # [m/s^2]

    def __post_init__(self) -> None:
        for name in ("q_min", "q_max", "qd_max", "qdd_max", "qddd_max"):
            arr = np.asarray(getattr(self, name), dtype=float)
            if arr.shape != (7,):
                raise ValueError(f"{name} must have shape (7,), got {arr.shape}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if np.any(self.q_min >= self.q_max):
            raise ValueError("q_min must be below q_max for every joint")

    def scaled(self, velocity: float = 1.0, acceleration: float = 1.0, jerk: float = 1.0) -> "JointLimits":
        """Limits with the derivative bounds multiplied by the given factors (0, 1]."""
        for name, f in (("velocity", velocity), ("acceleration", acceleration), ("jerk", jerk)):
            if not 0.0 < f <= 1.0:
                raise ValueError(f"{name} scale must be in (0, 1], got {f}")
        return JointLimits(
            self.q_min, self.q_max, self.qd_max * velocity, self.qdd_max * acceleration,
            self.qddd_max * jerk, self.cartesian_v_max * velocity, self.cartesian_a_max * acceleration,
        )


FRANKA_LIMITS = JointLimits(
    q_min=np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]),
    q_max=np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]),
    qd_max=np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61]),
    qdd_max=np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0]),
    qddd_max=np.array([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0]),
    cartesian_v_max=1.7,
    cartesian_a_max=13.0,
)

#: Ready pose (the SRDF's "default" group state), gripper pointing down.
HOME_Q = np.array([0.0, -0.785398, 0.0, -2.35619, 0.0, 1.5707, 0.785398])
HOME_Q.setflags(write=False)

#: Distance planners keep from each joint limit [rad]: a planned state never sits on a hard stop.
PLANNING_INSET = 0.05

#: Finger joint range [m] (each finger); the gripper opens to 2 * FINGER_MAX.
FINGER_MAX = 0.04
