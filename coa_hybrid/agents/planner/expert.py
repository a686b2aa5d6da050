"""The planner-only path (`--mode planner`): a scripted pick-and-place expert on the objects' poses.

For each object the task still wants moved: a top-down grasp from the object's pose (IK for
pre-grasp, grasp and lift), a transit around the obstacles, a straight approach, close, a straight
lift, a transfer with the object attached to the hand, release over the target. Every segment is
re-checked densely for collisions and against the Franka limits before it is executed, and every
check goes into the rollout's safety report. It reads the simulator's object poses: the
privileged reference the learned and verified modes are compared against.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from coa_hybrid.agents.base import Actuator
from coa_hybrid.agents.planner.config import HOLD_TOLERANCE, ExpertConfig
from coa_hybrid.agents.planner.execution import Executor, grasp_check, PlanStats
from coa_hybrid.agents.planner.grasps import GraspPlan, Grasps, Wrist
from coa_hybrid.agents.planner.motion import Motions
from coa_hybrid.agents.planner.skills import Skills
from coa_hybrid.agents.planner.solver import PoseSolver
from coa_hybrid.constants import GRASP_MIN_WIDTH, GRIPPER_WIDTH_MAX
from coa_hybrid.errors import EpisodeAborted, TimeUp
from coa_hybrid.report import Check, FailureCategory, SafetyReport
from coa_hybrid.sim.env import Environment
from coa_hybrid.sim.scene import TABLE, mirror_shapes
from coa_hybrid.tasks.base import PickPlace, Pour, Slide, Strike
from planners.collision import CollisionWorld
from planners.poses import closing_yaw
from robots.limits import HOME_Q
from robots.pinocchio_panda import PinocchioPanda, load_pinocchio_panda



class PlannerExpert(Skills):
    """Runs one episode of the planner-only path on an `Environment` that was just reset.

    What a demonstration's labels read: `target` (the object worked on), `holding`, and
    `grasp_points` (object -> the world points (3, 3) of the TCP and both pads when it closed)."""

    def __init__(self, env: Environment, report: SafetyReport, config: ExpertConfig = ExpertConfig(),
                 *, panda: PinocchioPanda | None = None, actuator: Actuator | None = None,
                 time_limit: float | None = None):
        self.env, self.report, self.cfg = env, report, config
        self.panda = panda or load_pinocchio_panda()
        self.world = CollisionWorld(self.panda, support=TABLE)
        self.actuator = actuator or Actuator(env)
        self.time_limit = env.task.time_limit if time_limit is None else time_limit
        self.solver = PoseSolver(self.panda, self.world, report, config, env.seed)
        self.executor = Executor(env, report, self.world, self.panda, config, self.actuator)
        self.motions = Motions(env, report, self.executor, self.solver, config, self.sync_world)
        self.grasps = Grasps(env, report, self.solver, config)
        self.preview_points: dict[str, np.ndarray] = {}
        self.last_chain = self.last_learned_chain = self.chain_width = None  # it draws no chain
        self.interventions: dict[str, int] = {}
        self.intervention_total = 0
        self.target: str | None = None
        self.holding = False
        self.grasp_points: dict[str, np.ndarray] = {}
        self.rest_z = 0.0  # the height [m] the object last grasped rested at
        self.held_offset = np.zeros(3)  # the held object's centre in the TCP frame [m]

    # ---- what observers and the episode runner read --------------------------------------------
    @property
    def stats(self) -> PlanStats:
        return self.executor.stats

    @property
    def preview_tcp(self) -> np.ndarray | None:
        return self.executor.preview_tcp

    @property
    def intended_q(self) -> np.ndarray:
        return self.executor.intended_q

    def finish(self, report: SafetyReport) -> None:
        """Nothing to sum up: every check was reported as it ran."""

    def command_checks(self, report: SafetyReport) -> None:
        """No commands beyond those the runner checks."""

    def execution(self) -> dict[str, Any]:
        return {}

    # ---- the episode -------------------------------------------------------------------------
    def sync_world(self) -> None:
        """Mirror every scene object except the held one from the simulator."""
        m, d = self.env.model, self.env.data
        held = self.world.held_name
        self.world.set_obstacles(s for s in mirror_shapes(m, d) if s.name != held)

    def run(self) -> FailureCategory | None:
        """Pick and place until the task has nothing left, time runs out, or a check fails; then home."""
        env, task = self.env, self.env.task
        attempts: dict[str, int] = {}
        try:
            while True:
                goals = task.pick_place_goals(env.model, env.data, env.layout)
                if not goals:
                    break
                goal = goals[0]
                attempts[goal.obj] = attempts.get(goal.obj, 0) + 1
                if attempts[goal.obj] > self.cfg.max_attempts:
                    raise EpisodeAborted(FailureCategory.PICK_FAILED)
                if isinstance(goal, Slide):
                    self.slide(goal)
                elif isinstance(goal, Strike):
                    self.strike(goal)
                elif isinstance(goal, Pour):
                    self.pour(goal)
                elif self.pick(goal):
                    self.place(goal)
            self.target = None
            self.motions.move_to(HOME_Q, "return_home", self.cfg.transit_query())
        except EpisodeAborted as e:
            return e.category
        except TimeUp:
            return FailureCategory.TIMEOUT
        return None

    def direct_grasp(self, obj: str) -> GraspPlan | None:
        """`Grasps.direct` in the world as it is now."""
        self.sync_world()
        return self.grasps.direct(obj)

    def pick(self, goal: PickPlace, plan: GraspPlan | None = None) -> bool:
        """Transit, approach, close, lift; a grasped object is attached. Whether it is held. With
        `plan` (a `direct_grasp` from where the arm is) the approach starts here, with no transit."""
        env, cfg, ex = self.env, self.cfg, self.executor
        self.sync_world()
        grasp_xyz = self.grasps.grasp_point(goal.obj)
        self.preview_points = {"grasp": grasp_xyz, "release": self.grasps.release_point(goal)}
        self.target = goal.obj
        near = cfg.near_query(goal.obj)
        g = plan
        if g is None:
            g = self.grasps.configurations(goal.obj, grasp_xyz, near)
            self.motions.travel(g.q_pre, f"transit_to_pregrasp[{goal.obj}]", cfg.transit_query(), vertical=near)
        ex.straight(g.q_grasp, f"approach[{goal.obj}]", near, gripper=GRIPPER_WIDTH_MAX)
        grasped = self.close_on(goal.obj) > GRASP_MIN_WIDTH
        if grasped:
            self.rest_z = float(env.object_position(goal.obj)[2])
        ex.straight(g.q_lift, f"lift[{goal.obj}]", near, gripper=0.0)
        if not grasped:
            ex.hold(GRIPPER_WIDTH_MAX, cfg.release_time)
            return False
        self.attach(goal.obj)
        return True

    def close_on(self, obj: str) -> float:
        """Close the gripper on `obj`; where it closed on something, keep the grasp's points (the
        TCP and both pads); report the grasp. The finger opening [m]."""
        self.executor.close(self.cfg.close_time)
        width = self.env.observe().gripper_width
        if width > GRASP_MIN_WIDTH:
            self.grasp_points[obj] = np.vstack([self.env.tcp_pose()[:3, 3], self.env.finger_pad_positions()])
        self.report.add(grasp_check(obj, width))
        return width

    def attach(self, obj: str) -> None:
        """The object is in the hand: the collision world carries it from now on."""
        self.sync_world()
        self.world.attach(mirror_shapes(self.env.model, self.env.data, {obj}), self.env.q)
        self.target, self.holding = obj, True
        self.held_offset = self.in_hand(obj)  # the object's centre, TCP frame

    def in_hand(self, obj: str, point: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
        """(3,) the point `point` of `obj`'s body frame (its origin by default) in the TCP frame, where
        the simulator has them now [m]."""
        m, d = self.env.model, self.env.data
        T, b = self.env.tcp_pose(), m.body(obj).id
        p = d.xpos[b] + d.xmat[b].reshape(3, 3) @ np.asarray(point, float)
        return T[:3, :3].T @ (p - T[:3, 3])

    def detach(self) -> None:
        self.world.detach()
        self.holding = False

    def place(self, goal: PickPlace) -> None:
        """Transfer the held object to the release pose, check it is still held, release."""
        env, cfg = self.env, self.cfg
        self.target = goal.obj
        self.preview_points = {"release": self.grasps.release_point(goal)}
        if goal.sweep:
            query = cfg.tool_query(goal.obj)
            q_above, q_down, *q_sweep = self.grasps.sweep_configurations(goal, self.held_offset, self.rest_z, query)
            self.motions.travel(q_above, f"transfer[{goal.obj}]", cfg.transit_query(),
                                vertical=cfg.near_query(goal.obj), gripper=0.0)
            self.executor.straight(q_down, f"set_down[{goal.obj}]", query, gripper=0.0)
            self.motions.follow(np.array(q_sweep), f"sweep[{goal.obj}]", query, gripper=0.0)
        elif goal.along is not None:  # the last stretch straight, the fingers closing along it
            query = cfg.close_query()
            way = np.array(goal.release_xyz) - np.array(goal.along)
            yaw = closing_yaw(way[:2])
            # the object's point, where it is in the hand now; else the TCP
            offset = np.zeros(3) if goal.point is None else self.in_hand(goal.obj, goal.point)
            q_above, q_start, *q_line = self.grasps.line_configurations(
                f"hang[{goal.obj}]", np.array([goal.along, goal.release_xyz]), query,
                [Wrist(yaw, "the fingers closing along the line"), Wrist(yaw + np.pi, "the same, turned half round")],
                offset=offset, tilt=self.grasps.tilt)
            self.motions.travel(q_above, f"transfer[{goal.obj}]", cfg.transit_query(), vertical=query, gripper=0.0)
            self.executor.straight(q_start, f"align[{goal.obj}]", query, gripper=0.0)
            self.motions.follow(np.array(q_line), f"hang[{goal.obj}]", query, gripper=0.0)
        else:
            q_rel = self.grasps.release_configuration(goal)
            self.motions.travel(q_rel, f"transfer[{goal.obj}]", cfg.transit_query(), vertical=cfg.near_query(goal.obj),
                                gripper=0.0)
        gap = float(np.linalg.norm(env.object_position(goal.obj) - env.tcp_pose()[:3, 3]))
        held_ok = gap < HOLD_TOLERANCE
        self.report.add(Check(
            f"holding[{goal.obj}]", "exec", "pass" if held_ok else "fail", "OK" if held_ok else "E_OBJECT_DROPPED",
            f"{goal.obj} still in the hand at the release pose" if held_ok else
            f"{goal.obj} not in the hand at the release pose ({gap * 1000:.0f} mm from the TCP): dropped on the way",
            value=gap, threshold=HOLD_TOLERANCE, unit="m", margin=HOLD_TOLERANCE - gap))
        self.executor.hold(GRIPPER_WIDTH_MAX, cfg.release_time)
        self.detach()
        if goal.retreat > 0:
            self.retreat(goal)

    def retreat(self, goal: PickPlace | Slide) -> None:
        """Straight up by `goal.retreat` from the object just set down (it ignored, as on the lift)."""
        self.sync_world()
        T = self.env.tcp_pose()
        T[2, 3] += goal.retreat
        near = self.cfg.near_query(goal.obj)
        sol = self.solver.straight(T, self.env.q, near, "the straight retreat collides")
        self.solver.check(f"retreat[{goal.obj}]", T, sol.q, sol.reason, sol.error)
        if sol.q is None:
            raise EpisodeAborted(FailureCategory.IK_FAILED)
        self.executor.straight(sol.q, f"retreat[{goal.obj}]", near, gripper=GRIPPER_WIDTH_MAX)
