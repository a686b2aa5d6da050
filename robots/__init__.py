"""Robot descriptions: the Franka Panda for MuJoCo and Pinocchio from one URDF."""

import os

# Software EGL is the headless renderer that works here (osmesa and glfw do not); it must be
# chosen before mujoco is first imported, and every package imports robots first.
os.environ.setdefault("MUJOCO_GL", "egl")

from robots.cameras import CameraSpec, intrinsics_matrix
from robots.description import PANDA, PandaDescription
from robots.limits import FRANKA_LIMITS, HOME_Q, JointLimits

__all__ = [
    "CameraSpec",
    "FRANKA_LIMITS",
    "HOME_Q",
    "JointLimits",
    "PANDA",
    "PandaDescription",
    "intrinsics_matrix",
]
