"""Gripper poses used by the planner and the verifier: top-down grasps about the world z axis."""

from __future__ import annotations

import numpy as np

from robots.limits import HOME_Q


def top_down_pose(position: np.ndarray, yaw: float, tilt: float = 0.0) -> np.ndarray:
    """T_world_tcp (4, 4): TCP at `position` (3,), fingers pointing down, closing along the
    TCP y axis, rotated by `yaw` [rad] about the world z axis (yaw 0 = the home orientation),
    then tilted by `tilt` [rad] about the closing axis (the pads still face the same faces)."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, 0] = [c, s, 0.0]
    T[:3, 2] = [0.0, 0.0, -1.0]
    T[:3, 1] = [s, -c, 0.0]  # z cross x
    ct, st = np.cos(tilt), np.sin(tilt)
    T[:3, :3] = T[:3, :3] @ np.array([[ct, 0.0, st], [0.0, 1.0, 0.0], [-st, 0.0, ct]])
    T[:3, 3] = position
    return T


def tcp_yaw(T_world_tcp: np.ndarray) -> float:
    """The yaw [rad] of a TCP pose about the world z axis (of its x axis)."""
    return float(np.arctan2(T_world_tcp[1, 0], T_world_tcp[0, 0]))


def closing_yaw(direction_xy: np.ndarray) -> float:
    """The yaw of a top-down pose whose fingers close along the horizontal direction (2,)
    (the TCP y axis of `top_down_pose` is (sin yaw, -cos yaw))."""
    return float(np.arctan2(direction_xy[0], -direction_xy[1]))


def home_yaw(panda) -> float:
    """The TCP yaw [rad] of the home posture HOME_Q, by `panda`'s forward kinematics."""
    return tcp_yaw(panda.fk(HOME_Q).homogeneous)


def natural_yaw(xyz: np.ndarray, home_yaw: float) -> float:
    """The TCP yaw [rad] of the home posture (whose TCP yaw is `home_yaw`) with the base turned
    towards the world point xyz: a grasp there at this yaw leaves joint 7 mid-range."""
    return wrap(float(np.arctan2(xyz[1], xyz[0])) + home_yaw)


def wrap(a: float) -> float:
    """An angle wrapped to [-pi, pi)."""
    return float((a + np.pi) % (2 * np.pi) - np.pi)
