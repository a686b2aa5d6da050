"""What execution did, watched at every physics step: robot contacts with anything but the
task's manipulands, protected objects touched, MuJoCo warnings, and each gripper closing."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import mujoco
import numpy as np

from coa_hybrid.sim.scene import TABLE

_WARNINGS = {int(v): k for k, v in mujoco.mjtWarning.__members__.items() if k != "mjNWARNING"}
#: Warnings that make a rollout invalid (the physics diverged or was reset).
FATAL_WARNINGS = ("mjWARN_BADQACC", "mjWARN_BADQPOS", "mjWARN_BADQVEL")


class ContactScene(NamedTuple):
    """An episode's lookups for the watch: which geoms are the robot's (ngeom,) bool, each geom's
    scene object (or None), the manipulands the robot may touch, the objects it must not."""

    robot_geom: np.ndarray
    geom_object: list[str | None]
    allowed: frozenset[str]
    protected: frozenset[str]
    model: mujoco.MjModel


@dataclass
class ExecutionMonitor:
    """What happened during execution, accumulated over the episode."""

    steps: int = 0
    contacts: dict[str, float] = field(default_factory=dict)  # object -> max penetration [m]
    first_contacts: dict[str, tuple[float, str]] = field(default_factory=dict)  # object -> (t [s], robot body)
    protected_contacts: set[str] = field(default_factory=set)
    warnings: dict[str, int] = field(default_factory=dict)
    commanded: list[np.ndarray] = field(default_factory=list)
    max_qd_fraction: float = 0.0
    max_qd_joint: str = ""
    clamped_controls: int = 0
    # each time the gripper is commanded closed: when, the nearest manipuland, and how far the TCP
    # was from its centre (how well the grasp was aimed; the expert's are within a millimetre)
    closings: list[dict] = field(default_factory=list)

    def watch(self, data: mujoco.MjData, scene: ContactScene) -> None:
        """After a physics step: the robot's contacts (the table only where it penetrates) and warnings."""
        for i in range(data.ncon):
            c = data.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            r1, r2 = scene.robot_geom[g1], scene.robot_geom[g2]
            if r1 == r2:
                continue
            other = scene.geom_object[g2 if r1 else g1]
            if other is None or other in scene.allowed:
                continue
            if other == TABLE and c.dist > 0:
                continue
            self.contacts[other] = max(self.contacts.get(other, 0.0), float(-c.dist))
            if other not in self.first_contacts:
                link = int(scene.model.geom_bodyid[g1 if r1 else g2])
                self.first_contacts[other] = (round(float(data.time), 4), scene.model.body(link).name)
            if other in scene.protected:
                self.protected_contacts.add(other)
        for w, name in _WARNINGS.items():
            count = int(data.warning[w].number)
            if count:
                self.warnings[name] = count

    def record_closing(self, t: float, tcp: np.ndarray, position: Callable[[str], np.ndarray],
                       allowed: frozenset[str]) -> None:
        """The gripper was commanded closed at time t [s] with the TCP at tcp (3,) [m]."""
        dist, obj = min(((float(np.linalg.norm(position(o) - tcp)), o) for o in allowed), default=(None, None))
        self.closings.append({"t": round(t, 4), "object": obj, "tcp_distance_m": dist})
