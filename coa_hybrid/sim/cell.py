"""The observation boundary: what a robot cell gives the learned and verified agents, and nothing
more. Its cameras' RGB and depth with their calibration, the arm's measured joints and the
gripper's fingers, the time, the commands it was sent, and a static workspace model from
calibration (the table); the end of the episode is the harness's call (`done`). The simulator's
model, data, object poses, contacts and task state stay behind it."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from coa_hybrid.sim.env import CameraFrame, Environment, Observation
from coa_hybrid.sim.rendering import Later
from coa_hybrid.sim.noise import AXIAL, DepthNoise
from coa_hybrid.sim.scene import TABLE, TABLE_CENTER_XY, TABLE_HALF, TABLE_TOP_Z
from planners.shapes import Shape, box_shape
from robots.cameras import PinholeCamera


@dataclass(frozen=True)
class Workspace:
    """The cell's static model from calibration: the table top's plane height `table_z` [m] and
    the table as a box (`table`)."""

    table_z: float
    table: Shape


def calibrated_workspace() -> Workspace:
    """The workspace every task stands in: the robot's base on the table at the origin."""
    centre = np.array([*TABLE_CENTER_XY, TABLE_TOP_Z - TABLE_HALF[2]])
    return Workspace(TABLE_TOP_Z, box_shape(TABLE, centre, np.array(TABLE_HALF)))


def object_word(env: Environment) -> str:
    """The word a task's chain names its object by (e.g. every CleanTrash wad is "trash")."""
    names = env.task.manipulands(env.layout)
    return env.task.object_label(names[0]) if names else "object"


class Cell:
    """The robot cell an agent acts in, over the simulated environment of one episode."""

    def __init__(self, env: Environment, done: Callable[[], bool], noise: DepthNoise | None = None):
        """noise: what the depth sensor adds to every depth image (None: exact depth)."""
        self._env, self._done, self._noise = env, done, noise
        self.seed = int(env.seed)
        self.control_dt = env.config.control_dt
        self.image_wh = (env.config.width, env.config.height)
        self.workspace = calibrated_workspace()

    @property
    def depth_sigma(self) -> float:
        """The depth sensor's stated axial noise coefficient (sigma = depth_sigma * z^2 [m] at depth
        z [m]; its datasheet's, 0 for exact depth): what a perception pipeline is configured with."""
        return 0.0 if self._noise is None else AXIAL

    @property
    def t(self) -> float:
        """The episode's time [s]."""
        return self._env.t

    def done(self) -> bool:
        """Whether the harness ends the episode (in simulation: the task succeeded)."""
        return self._done()

    def render(self, camera: str, *, rgb: bool = True, depth: bool = False) -> CameraFrame:
        """One camera's images now, with its calibration (no segmentation: no real camera has it)."""
        return self.render_later(camera, rgb=rgb, depth=depth).result()

    def render_later(self, camera: str, *, rgb: bool = True, depth: bool = False) -> Later:
        """`render`'s images of now, taken now and delivered when asked for (`result()`; the depth
        sensor's noise added then): the camera works while the caller does."""
        later = self._env.render_later(camera, rgb=rgb, depth=depth)
        return Later(lambda: self._sensed(later.result()))

    def _sensed(self, frame: CameraFrame) -> CameraFrame:
        if self._noise is None or frame.depth is None:
            return frame
        return replace(frame, depth=self._noise(frame.depth))

    def camera(self, name: str) -> PinholeCamera:
        """A camera's calibration now (the wrist camera's pose follows the joints)."""
        return self._env.camera(name)

    def observe(self, cameras: tuple[str, ...] = (), *, rgb: bool = True, depth: bool = False) -> Observation:
        obs = self._env.observe(cameras, rgb=rgb, depth=depth)
        return replace(obs, cameras={name: self._sensed(f) for name, f in obs.cameras.items()})

    def proprio(self) -> np.ndarray:
        """(16,) joints (7) [rad], finger openings (2) [m], joint speeds (7) [rad/s], measured."""
        return self._env.proprio()

    def tcp_pose(self) -> np.ndarray:
        """T_world_tcp (4, 4) by the arm's forward kinematics of its measured joints."""
        return self._env.tcp_pose()

    def finger_speed(self) -> float:
        """The faster finger's speed [m/s], as the gripper reports it."""
        return self._env.finger_speed()

    @property
    def q(self) -> np.ndarray:
        """The measured joints (7,) [rad]."""
        return self._env.q

    @property
    def commanded_q(self) -> np.ndarray:
        """The joint targets last sent (7,) [rad]."""
        return self._env.commanded_q

    @property
    def commanded_gripper(self) -> float:
        return self._env.commanded_gripper

    def step(self, action: np.ndarray) -> Observation:
        """Send one control step: 7 joint targets [rad] and the gripper width [m]."""
        return self._env.step(action)
