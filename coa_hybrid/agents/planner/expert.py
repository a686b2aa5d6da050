"""The planner-only path (`--mode planner`): a scripted pick-and-place expert on the objects' poses.

For each object the task still wants moved: a top-down grasp from the object's pose (IK for
pre-grasp, grasp and lift), a transit around the obstacles, a straight approach, close, a straight
lift, a transfer with the object attached to the hand, release over the target. Every segment is
re-checked densely for collisions and against the Franka limits before it is executed, and every
check goes into the rollout's safety report. It reads the simulator's object poses: the
privileged reference the learned and verified modes are compared against.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from coa_hybrid.agents.base import Actuator
from coa_hybrid.agents.planner.config import HOLD_TOLERANCE, ExpertConfig
from coa_hybrid.agents.planner.execution import Executor, grasp_check, PlanStats
from coa_hybrid.agents.planner.grasps import GraspPlan, Grasps, Wrist
from coa_hybrid.agents.planner.motion import Motions
from coa_hybrid.agents.planner.solver import PoseSolver
from coa_hybrid.constants import GRASP_MIN_WIDTH, GRIPPER_WIDTH_MAX
from coa_hybrid.errors import EpisodeAborted, TimeUp
from coa_hybrid.report import Check, FailureCategory, SafetyReport
from coa_hybrid.sim.env import Environment
from coa_hybrid.sim.scene import TABLE, mirror_shapes
from coa_hybrid.tasks.base import PickPlace, Pour, Slide, Strike
from planners.collision import CollisionWorld
from planners.poses import closing_yaw, top_down_pose, wrap
from robots.limits import HOME_Q
from robots.pinocchio_panda import PinocchioPanda, load_pinocchio_panda


#: a pour's poses lie this far apart in tilt [rad]
POUR_STEP = 0.1
#: the turn past the tilt where the tea starts to run goes at this share of the timing's speed
POUR_SPEED = 0.25
#: the wrist yaws a pour tries, turned from the one that puts the lip radially outwards [rad]:
#: sideways first (a pour away from the robot turns the hand's fingers back towards the base past
#: about 80 degrees of tilt, out of the Panda's reach; sideways it reaches past 105)
POUR_TURNS = (np.pi / 2, -np.pi / 2, np.pi / 3, -np.pi / 3, 0.0)


class PlannerExpert:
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
        T = self.env.tcp_pose()
        self.held_offset = T[:3, :3].T @ (self.env.object_position(obj) - T[:3, 3])  # the object's centre, TCP frame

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
            offset = np.zeros(3)
            if goal.point is not None:  # the object's point, where it is in the hand now
                T, b = env.tcp_pose(), env.model.body(goal.obj).id
                p = env.data.xpos[b] + env.data.xmat[b].reshape(3, 3) @ np.array(goal.point)
                offset = T[:3, :3].T @ (p - T[:3, 3])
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

    def slide(self, goal: Slide) -> None:
        """Move a drawer by its handle along `goal`'s line: come down onto the handle, close on it,
        draw the line (a pull towards the base, else a push), open, rise."""
        cfg, ex = self.cfg, self.executor
        self.sync_world()
        self.target = goal.obj
        start, end = np.array(goal.start_xyz), np.array(goal.end_xyz)
        kind = "pull" if np.hypot(*end[:2]) < np.hypot(*start[:2]) else "push"
        near = cfg.near_query(goal.obj)  # the hand may touch what it moves, nothing else; what rides along moves too
        near = replace(near, ignore=near.ignore | set(goal.carries))
        q_above, q_start, *q_line = self.grasps.line_configurations(
            f"{kind}[{goal.obj}]", np.array([start, end]), near,
            [Wrist(goal.yaw, "the task's wrist yaw"), Wrist(goal.yaw + np.pi, "the task's wrist yaw turned half round")])
        self.motions.travel(q_above, f"transit_to_{kind}[{goal.obj}]", cfg.transit_query(), vertical=near)
        ex.straight(q_start, f"approach[{goal.obj}]", near, gripper=GRIPPER_WIDTH_MAX)
        self.close_on(goal.obj)
        self.motions.follow(np.array(q_line), f"{kind}[{goal.obj}]", near, gripper=0.0)
        ex.hold(GRIPPER_WIDTH_MAX, cfg.release_time)
        if goal.retreat > 0:
            self.retreat(goal)

    def strike(self, goal: Strike) -> None:
        """Take the tool up by its handle (where it is not in the hand), bring its face to the
        strike's start, drive it along the line and back, until the task asks for no more strikes
        or `goal.strikes` were struck; then set the tool down where the goal says."""
        env, cfg, ex = self.env, self.cfg, self.executor
        if not self.holding and not self.pick(PickPlace(goal.obj, goal.set_down, goal.retreat)):
            return
        query = cfg.tool_query(goal.obj, goal.target)  # the held tool may touch the nail, nothing else may
        struck: Wrist | None = None
        for k in range(goal.strikes):
            self.detach()  # strikes turn the tool in the fingers a little: the world carries it as it is now
            self.attach(goal.obj)
            self.target = goal.target
            start, end = np.array(goal.start_xyz), np.array(goal.end_xyz)
            self.preview_points = {"strike": end}
            wrists = self.strike_wrists(goal)
            if struck is not None:  # the face that struck strikes again: the other is half a turn of the wrist away
                wrists = [w for w in wrists if w.words == struck.words]
            q_above, q_start, *q_line = self.grasps.line_configurations(
                f"strike[{goal.target}]", np.array([start, end]), query, wrists, tilt=self.grasps.tilt,
                from_here=struck is not None)
            if struck is None:
                self.motions.travel(q_above, f"transfer[{goal.obj}]", cfg.transit_query(), vertical=query, gripper=0.0)
            ex.straight(q_start, f"aim[{goal.target}]", query, gripper=0.0)
            self.motions.follow(np.array(q_line), f"strike[{goal.target}]", query, gripper=0.0)
            self.motions.follow(np.array(q_line[::-1][1:] + [q_start]), f"back_off[{goal.target}]", query, gripper=0.0)
            struck = self.grasps.wrist
            left = [g for g in env.task.pick_place_goals(env.model, env.data, env.layout) if isinstance(g, Strike)]
            if not left:
                break
            goal = left[0]
        self.target = goal.obj
        self.place(PickPlace(goal.obj, goal.set_down, goal.retreat))

    def pour(self, goal: Pour) -> None:
        """Take the vessel up by its handle (where it is not in the hand), bring its lip above the
        target raised by `goal.descent`, turn it about the fingers' closing axis, lip side down, the
        lip coming down onto the pour point and staying there; hold, turn back, rise, set it down."""
        cfg = self.cfg
        if not self.holding and not self.pick(PickPlace(goal.obj, goal.set_down, goal.retreat)):
            return
        query = cfg.close_query()
        self.preview_points = {"pour": np.array(goal.over_xyz)}
        q_above, q_start, *q_turn = self.grasps.chain_configurations(f"pour[{goal.obj}]", self.pour_poses(goal), query)
        self.motions.travel(q_above, f"transfer[{goal.obj}]", cfg.transit_query(), vertical=query, gripper=0.0)
        self.executor.straight(q_start, f"align[{goal.obj}]", query, gripper=0.0)
        tip = int(np.ceil(goal.tilt_down[1] / POUR_STEP))  # the lip on the pour point: the tea starts to run
        self.motions.follow(np.array(q_turn[:tip]), f"tip[{goal.obj}]", query, gripper=0.0)
        self.motions.follow(np.array(q_turn[tip:]), f"pour[{goal.obj}]", query, gripper=0.0, speed=POUR_SPEED)
        self.executor.hold(0.0, goal.pause)
        self.motions.follow(np.array(q_turn[::-1][1:] + [q_start]), f"unpour[{goal.obj}]", query, gripper=0.0)
        self.executor.straight(q_above, f"rise[{goal.obj}]", query, gripper=0.0)  # out of the cup's clearance
        self.place(PickPlace(goal.obj, goal.set_down, goal.retreat))

    def pour_poses(self, goal: Pour) -> list[tuple[Wrist, list[np.ndarray]]]:
        """For each wrist yaw tried (POUR_TURNS from the one that turns the lip's side away from the
        robot), the TCP poses of the turn, every POUR_STEP of tilt: the held vessel's lip (its point
        in the TCP frame, from the simulator now) `goal.lip_back` before `goal.over_xyz` against the
        way the tea runs off it, raised by
        `goal.descent` at the start, coming down on it between the tilts `goal.tilt_down`."""
        env = self.env
        T0 = env.tcp_pose()
        b = env.model.body(goal.obj).id
        lip_world = env.data.xpos[b] + env.data.xmat[b].reshape(3, 3) @ np.array(goal.lip)
        lip = T0[:3, :3].T @ (lip_world - T0[:3, 3])  # the lip in the TCP frame
        tilt0 = self.grasps.tilt
        flat = top_down_pose(np.zeros(3), 0.0, tilt0)[:3, :3] @ lip
        over = np.array(goal.over_xyz)
        away = np.arctan2(over[1], over[0]) - np.arctan2(flat[1], flat[0])  # the lip's side radially outwards
        # the way of turning that takes the lip down
        sign = 1.0 if (top_down_pose(np.zeros(3), 0.0, tilt0 + 0.2)[:3, :3] @ lip)[2] < flat[2] else -1.0
        thetas = np.linspace(0.0, goal.tilt, max(2, int(np.ceil(goal.tilt / POUR_STEP)) + 1))
        out = []
        for turn in POUR_TURNS:
            yaw = float(away + turn)
            flow = top_down_pose(np.zeros(3), yaw, tilt0)[:3, :3] @ lip  # the way the tea runs off the lip
            flow = np.array([flow[0], flow[1], 0.0]) / np.hypot(flow[0], flow[1])
            poses = []
            for th in thetas:
                T = top_down_pose(np.zeros(3), yaw, tilt0 + sign * th)
                down = np.clip((th - goal.tilt_down[0]) / (goal.tilt_down[1] - goal.tilt_down[0]), 0.0, 1.0)
                p = over - goal.lip_back * flow + np.array([0.0, 0.0, goal.descent * (1.0 - down)])
                T[:3, 3] = p - T[:3, :3] @ lip
                poses.append(T)
            out.append((Wrist(yaw, f"the lip turned {np.degrees(turn):+.0f} deg from away from the robot", lip), poses))
        return out

    def strike_wrists(self, goal: Strike) -> list[Wrist]:
        """The two wrist yaws that turn an end face of the held tool's cylinder `goal.face` along the
        strike (its outward normal along the line), each with that face's centre in the TCP frame;
        the one nearer the natural yaw first."""
        m, d = self.env.model, self.env.data
        g = m.geom(goal.face).id
        T = self.env.tcp_pose()
        R = T[:3, :3]
        centre = R.T @ (d.geom_xpos[g] - T[:3, 3])
        axis = R.T @ d.geom_xmat[g].reshape(3, 3)[:, 2]
        half = float(m.geom_size[g][1])
        way = np.array(goal.end_xyz) - np.array(goal.start_xyz)
        R0 = top_down_pose(np.zeros(3), 0.0, self.grasps.tilt)[:3, :3]
        nat = self.grasps.natural_yaw(np.array(goal.start_xyz))
        wrists = []
        for sign, words in ((1.0, "one end of the head"), (-1.0, "the other end of the head")):
            v = R0 @ (sign * axis)
            yaw = nat + wrap(np.arctan2(way[1], way[0]) - np.arctan2(v[1], v[0]) - nat)
            wrists.append(Wrist(float(yaw), f"{words} striking", centre + half * sign * axis))
        return sorted(wrists, key=lambda w: abs(w.yaw - nat))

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
