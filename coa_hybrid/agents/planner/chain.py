"""The planner executing a verified chain: the perceived verified agent's fallback. It picks at the
chain's verified grasp and places at its verified placement, with the planner-only path's IK,
OMPL, TOPP-RA / Ruckig and dense re-checks, in the world perceived from depth. It reads no object
pose: the grasp's points, the placement's and the depth are all it has."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coa_hybrid.agents.base import Actuator
from coa_hybrid.agents.planner.config import ExpertConfig
from coa_hybrid.agents.planner.execution import Executor, grasp_check
from coa_hybrid.agents.planner.grasps import Grasps
from coa_hybrid.agents.planner.motion import Motions
from coa_hybrid.agents.planner.solver import PoseSolver
from coa_hybrid.agents.world import TARGET, PerceivedWorld, face_yaw
from coa_hybrid.constants import GRASP_MIN_WIDTH, GRIPPER_WIDTH_MAX
from coa_hybrid.errors import EpisodeAborted
from coa_hybrid.report import Check, SafetyReport
from coa_hybrid.sim.cell import Cell
from coa_hybrid.sim.scene import TABLE
from planners.collision import CollisionQuery
from planners.grasp import face_yaws
from planners.poses import closing_yaw, tcp_yaw
from robots.limits import HOME_Q
from robots.pinocchio_panda import PinocchioPanda


@dataclass(frozen=True)
class GraspTarget:
    """Where a verified grasp closes: the TCP's point (3,) [m] and the wrist yaws [rad] that close
    along its pads' axis (the gripper is symmetric: both halves of a turn)."""

    point: np.ndarray
    yaws: tuple[float, ...]


def cluster_grasp(points: np.ndarray, table_z: float, reference_yaw: float) -> GraspTarget:
    """A grasp of a perceived object (its points (N, 3) [m]): the TCP half way up it above its
    footprint's centre, the fingers closing on its faces (the four face yaws, the one nearest
    `reference_yaw` [rad] first)."""
    pts = np.asarray(points, float)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    point = np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), table_z + 0.5 * (hi[2] - table_z)])
    return GraspTarget(point, tuple(face_yaws(face_yaw(pts[:, :2]), reference_yaw)))


def grasp_target(points: np.ndarray, T_world_tcp: np.ndarray) -> GraspTarget:
    """The target of a verified grasp's world points (k, 3) (the TCP's, then the two pads');
    without pads, the wrist's yaw now (T_world_tcp (4, 4))."""
    pts = np.asarray(points, float).reshape(-1, 3)
    if len(pts) >= 3 and np.linalg.norm(pts[2, :2] - pts[1, :2]) > 1e-3:
        yaw = closing_yaw(pts[2, :2] - pts[1, :2])
    else:
        yaw = tcp_yaw(T_world_tcp)
    return GraspTarget(pts[0].copy(), (yaw, yaw + np.pi))


class ChainPlanner:
    """Picks and places on the perceived world `world`, sending through the agent's actuator."""

    def __init__(self, cell: Cell, report: SafetyReport, world: PerceivedWorld, panda: PinocchioPanda,
                 config: ExpertConfig, actuator: Actuator):
        self.cell, self.report, self.world, self.cfg = cell, report, world, config
        self.solver = PoseSolver(panda, world.world, report, config, cell.seed)
        self.executor = Executor(cell, report, world.world, panda, config, actuator)
        self.motions = Motions(cell, report, self.executor, self.solver, config, world.perceive)
        self.grasps = Grasps(cell, report, self.solver, config)
        self.preview_points: dict[str, np.ndarray] = {}

    @property
    def preview_tcp(self) -> np.ndarray | None:
        return self.executor.preview_tcp

    def _width(self) -> float:
        fingers = self.cell.proprio()[7:9]
        return float(fingers[0] + fingers[1])

    def back_out(self, gripper: float) -> bool:
        """If the arm is inside the clearance margin, back straight up out of it, checked for
        contact with all but the target and the table it may touch; whether it moved."""
        return self.motions.back_out(CollisionQuery(margin=0.0, ignore=frozenset({TARGET, TABLE})), gripper)

    def go_home(self, gripper: float) -> bool:
        """Plan home in the perceived world and go there; False where no safe path is found."""
        try:
            self.motions.move_to(HOME_Q, "return_home", self.cfg.transit_query(), gripper=gripper)
        except EpisodeAborted:
            return False
        return True

    def pick(self, target: GraspTarget, label: str) -> bool:
        """Transit to the grasp's pre-grasp, come straight down, close, lift; whether the fingers
        closed on something (then the target rides on the hand)."""
        cfg, ex = self.cfg, self.executor
        self.world.perceive()
        self.preview_points = {"grasp": target.point}
        near = cfg.near_query(TARGET)
        g = self.grasps.configurations(label, target.point, near, yaws=target.yaws)
        self.motions.travel(g.q_pre, f"transit_to_pregrasp[{label}]", cfg.transit_query(), vertical=near)
        ex.straight(g.q_grasp, f"approach[{label}]", near, gripper=GRIPPER_WIDTH_MAX)
        ex.close(cfg.close_time)
        width = self._width()
        grasped = width > GRASP_MIN_WIDTH
        self.report.add(grasp_check(label, width))
        ex.straight(g.q_lift, f"lift[{label}]", near, gripper=0.0)
        if not grasped:
            ex.hold(GRIPPER_WIDTH_MAX, cfg.release_time)
            return False
        self.world.attach()
        return True

    def place(self, release: np.ndarray, label: str) -> None:
        """Carry the held object to open the hand at `release` (3,) [m], check it is still held, open."""
        cfg = self.cfg
        self.world.perceive()
        self.preview_points = {"release": release}
        q_rel = self.grasps.release_at(release, label)
        self.motions.travel(q_rel, f"transfer[{label}]", cfg.transit_query(), vertical=cfg.near_query(TARGET),
                            gripper=0.0)
        width = self._width()
        held = width > GRASP_MIN_WIDTH
        self.report.add(Check(
            f"holding[{label}]", "exec", "pass" if held else "fail", "OK" if held else "E_OBJECT_DROPPED",
            f"{label} still between the fingers at the release pose" if held else
            f"{label} no longer between the fingers at the release pose: dropped on the way",
            value=width, threshold=GRASP_MIN_WIDTH, unit="m", margin=width - GRASP_MIN_WIDTH))
        self.executor.hold(GRIPPER_WIDTH_MAX, cfg.release_time)
        self.world.detach()
