"""The planner-only expert's skills beyond pick and place: slide (a drawer by its tab), strike (a
held tool's face driven along a line), pour (a held vessel turned about its lip). A mixin of
`PlannerExpert`: each reads the simulator and plans, checks and executes through its parts."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from coa_hybrid.agents.planner.grasps import Wrist
from coa_hybrid.constants import GRIPPER_WIDTH_MAX
from coa_hybrid.tasks.base import PickPlace, Pour, Slide, Strike
from planners.poses import top_down_pose, wrap

#: a pour's poses lie this far apart in tilt [rad]
POUR_STEP = 0.1
#: the turn past the tilt where the tea starts to run goes at this share of the timing's speed
POUR_SPEED = 0.25
#: the wrist yaws a pour tries, turned from the one that puts the lip radially outwards [rad]:
#: sideways first (a pour away from the robot turns the hand's fingers back towards the base past
#: about 80 degrees of tilt, out of the Panda's reach; sideways it reaches past 105)
POUR_TURNS = (np.pi / 2, -np.pi / 2, np.pi / 3, -np.pi / 3, 0.0)



class Skills:
    """Slide, strike and pour, for `PlannerExpert` (which has the `env`, `cfg`, `executor`,
    `motions`, `grasps`, `panda`, `in_hand` and the pick, place and retreat these build on)."""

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
        lip = self.in_hand(goal.obj, goal.lip)  # the lip in the TCP frame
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
