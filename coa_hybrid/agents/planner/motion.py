"""The planner's motions between configurations: the straight joint line or a waypoint over the
top where they are free, else OMPL; timed by TOPP-RA within the limits (Ruckig segments where
the spline strays), then executed through the `Executor`'s checks."""

from __future__ import annotations

import zlib
from typing import Callable

import numpy as np

from coa_hybrid.agents.base import Robot
from coa_hybrid.agents.planner.config import ExpertConfig
from coa_hybrid.agents.planner.execution import Executor, max_speed
from coa_hybrid.agents.planner.solver import PoseSolver
from coa_hybrid.constants import GRIPPER_WIDTH_MAX
from coa_hybrid.errors import EpisodeAborted
from coa_hybrid.report import Check, FailureCategory, SafetyReport
from coa_hybrid.sim.scene import TABLE_TOP_Z
from planners.collision import CollisionQuery
from planners.ik import IKProblem, solve_ik
from planners.ompl_planner import PlanResult, plan_joint_path
from planners.path import check_path, path_length
from planners.poses import tcp_yaw, top_down_pose
from planners.timing import JointTrajectory, on_the_path, parameterize_path

#: heights [m] the hand backs straight up by, in turn, to leave the clearance margin (`Motions.back_out`)
RETREAT_HEIGHTS = (0.03, 0.06, 0.1, 0.15)
#: one high route of `Motions.travel`: the configurations at the top of the rise and above the
#: goal (None where that vertical move is not needed)
HighRoute = tuple["np.ndarray | None", "np.ndarray | None"]


class Motions:
    """Plans, times and executes the moves of one episode (OMPL seeded per query from the seed)."""

    def __init__(self, robot: Robot, report: SafetyReport, executor: Executor, solver: PoseSolver,
                 config: ExpertConfig, sync: Callable[[], None]):
        """sync: brings the collision world up to date before each plan."""
        self.robot, self.report, self.executor, self.solver, self.cfg = robot, report, executor, solver, config
        self.sync = sync
        self.world, self.panda = executor.world, executor.panda
        self._n_plans = 0

    def back_out(self, contact: CollisionQuery, gripper: float) -> bool:
        """If the arm is inside the clearance margin (OMPL would refuse the start), back the hand
        straight up out of it (RETREAT_HEIGHTS in turn), the way checked against `contact` (what it
        may already touch left out); whether it moved."""
        self.sync()
        q = self.robot.commanded_q
        transit = self.cfg.transit_query()
        if self.world.is_valid(q, transit):
            return False
        T = self.robot.tcp_pose()
        for dz in RETREAT_HEIGHTS:
            T_up = T.copy()
            T_up[2, 3] += dz
            q_up = self.solver.solve(T_up, q, transit, max_jump=self.cfg.max_straight_jump).q
            if q_up is not None and check_path(self.world, np.stack([q, q_up]), contact, clearance_every=0).ok:
                self.executor.straight(q_up, "retreat", contact, gripper=gripper)
                return True
        return False

    def _seed(self) -> int:
        self._n_plans += 1
        return zlib.crc32(f"{self.robot.seed}:{self._n_plans}".encode())

    def _direct(self, q_start: np.ndarray, q_goal: np.ndarray, query: CollisionQuery) -> tuple[np.ndarray | None, str]:
        """The simplest free path, before any sampling: the straight joint line, else straight lines
        through one waypoint with the TCP at one of `via_heights` above the midpoint of the two TCP
        positions. The same query gives the same path (OMPL's trees sweep differently each time)."""
        line = np.stack([q_start, q_goal])
        if check_path(self.world, line, query, clearance_every=0).ok:
            return line, "straight joint line"
        a, b = self.panda.fk(q_start), self.panda.fk(q_goal)
        yaw = tcp_yaw(b.homogeneous)
        q_seed = 0.5 * (q_start + q_goal)
        longest = self.cfg.via_ratio * max(float(np.linalg.norm(q_goal - q_start)), 0.3)
        for height in self.cfg.via_heights:
            mid = 0.5 * (a.translation + b.translation)
            mid[2] = max(mid[2], height)
            res = solve_ik(self.panda, IKProblem(top_down_pose(mid, yaw), q_seed, q_posture=q_seed),
                           solver=self.cfg.ik_solver)
            if not (res.ok and self.world.is_valid(res.q, query)):
                continue
            via = np.stack([q_start, res.q, q_goal])
            if path_length(via) <= longest and check_path(self.world, via, query, clearance_every=0).ok:
                return via, f"via the waypoint {np.round(mid, 3).tolist()}"
        return None, ""

    def _plan(self, q_start: np.ndarray, q_goal: np.ndarray, query: CollisionQuery) -> PlanResult:
        """OMPL, re-run with new seeds (up to `replans` times) while the path is longer than
        `detour_ratio` times the straight joint distance; the shortest path is kept."""
        straight = float(np.linalg.norm(q_goal - q_start))
        best: PlanResult | None = None
        stats = self.executor.stats
        for _ in range(1 + self.cfg.replans):
            res = plan_joint_path(q_start, q_goal, lambda q: self.world.is_valid(q, query),
                                  config=self.cfg.planner, seed=self._seed(),
                                  motion_valid=lambda a, b, n: self.world.motion_valid(a, b, n, query))
            stats.plan_calls += 1
            stats.planner_states_checked += res.states_checked
            if not res.ok:
                return res if best is None else best
            if best is None or path_length(res.path) < path_length(best.path):
                best = res
            if path_length(best.path) <= self.cfg.detour_ratio * straight + 1e-9:
                break
        return best

    def move_to(self, q_goal: np.ndarray, name: str, query: CollisionQuery, *, gripper: float = GRIPPER_WIDTH_MAX
                ) -> None:
        """Plan from the commanded state to q_goal, time it, re-check it densely, execute it."""
        self.sync()
        q_start = self.robot.commanded_q
        path, how = self._direct(q_start, q_goal, query)
        if path is not None:
            res = PlanResult(path, "exact", 0.0, 0)
        else:
            res = self._plan(q_start, q_goal, query)
            how = f"{self.cfg.planner.planner}: {len(res.path) if res.ok else 0} waypoints at {self.cfg.planner.resolution} rad"
        if not res.ok:
            code = {"invalid_start": "E_START_IN_COLLISION", "invalid_goal": "E_GOAL_IN_COLLISION"}.get(
                res.status, "E_PLAN_FAILED")
            pair = self.world.check(q_start if res.status == "invalid_start" else q_goal, query,
                                    clearance=False).pairs
            self.report.add(Check(f"plan[{name}]", "plan", "fail", code, f"OMPL {res.status}; colliding: {pair}"))
            raise EpisodeAborted(FailureCategory.PLAN_FAILED)
        self.report.add(Check(f"plan[{name}]", "plan", "pass", "OK", how, value=float(len(res.path)),
                              unit="waypoints"))
        traj, _ = on_the_path(self.world, res.path, query, self._time_path(res.path), dt=self.robot.control_dt,
                              limits=self.executor.limits)  # the executor checks what it runs itself
        self.executor.execute(traj, name, query, gripper)

    def follow(self, path: np.ndarray, name: str, query: CollisionQuery, *, gripper: float, speed: float = 1.0) -> None:
        """Time the joint path (N, 7) from the commanded state through every waypoint (TOPP-RA; the
        velocity and acceleration limits scaled by `speed` in (0, 1]), re-check it densely, execute it
        (a sweep: no planning, the path is the task's)."""
        traj = self._time_path(np.vstack([self.robot.commanded_q, path]), speed)
        if traj is None:
            self.report.add(Check(f"timing[{name}]", "plan", "fail", "E_PLAN_FAILED", "TOPP-RA found no timing"))
            raise EpisodeAborted(FailureCategory.PLAN_FAILED)
        self.executor.execute(traj, name, query, gripper)

    def travel(self, q_goal: np.ndarray, name: str, query: CollisionQuery, *, vertical: CollisionQuery,
               gripper: float = GRIPPER_WIDTH_MAX) -> None:
        """`move_to` q_goal; with `travel_height`, over the top where it can: straight up to that TCP
        height, across, straight down onto q_goal (the vertical moves under `vertical`'s margins). The
        route is reported as a `travel[name]` check, and skipped, with the reason, where a vertical
        move has no IK solution on its branch or collides."""
        h = self.cfg.travel_height
        if h <= 0:
            return self.move_to(q_goal, name, query, gripper=gripper)
        self.sync()
        route, reason = self._high_route(q_goal, h, query, vertical)
        self.report.add(Check(f"travel[{name}]", "plan", "pass" if route else "skipped", "OK",
                              f"over the top at {h:.2f} m: {reason}" if route else
                              f"not over the top at {h:.2f} m ({reason}): planned directly"))
        if route is None:
            return self.move_to(q_goal, name, query, gripper=gripper)
        q_up, q_high = route
        if q_up is not None:
            self.executor.straight(q_up, f"rise[{name}]", vertical, gripper=gripper)
        self.move_to(q_goal if q_high is None else q_high, name, query, gripper=gripper)
        if q_high is not None:
            self.executor.straight(q_goal, f"descend[{name}]", vertical, gripper=gripper)

    def _raised(self, q: np.ndarray, T: np.ndarray, z: float, what: str, query: CollisionQuery,
                vertical: CollisionQuery) -> tuple[np.ndarray | None, str]:
        """The configuration above q with the TCP (pose T) raised to height z [m], or None and why."""
        dz, T[2, 3] = z - T[2, 3], z
        scale = max(1.0, dz / self.cfg.grasp.lift_height)  # max_straight_jump holds for a lift; longer moves turn further
        q_top, reason, _ = self.solver.straight(T, q, vertical, f"the straight {what} collides", scale)
        if q_top is None:
            return None, f"{what}: {reason}"
        if not self.world.is_valid(q_top, query):
            return None, f"the top of the {what} is inside the transit margin"
        return q_top, ""

    def _high_route(self, q_goal: np.ndarray, height: float, query: CollisionQuery, vertical: CollisionQuery
                    ) -> tuple[HighRoute | None, str]:
        """`travel`'s route and what it is, or None and why not."""
        z = TABLE_TOP_Z + height
        ends = [(q, self.panda.fk(q).homogeneous, what) for q, what in ((self.robot.commanded_q, "rise"),
                                                                          (q_goal, "descent"))]
        below = [bool(T[2, 3] < z - 1e-3) for _, T, _ in ends]
        if not any(below):
            return None, "the hand and the goal are both at the height or above"
        tops: list[np.ndarray | None] = [None, None]
        for i, (q, T, what) in enumerate(ends):
            if below[i]:
                tops[i], reason = self._raised(q, T, z, what, query, vertical)
                if tops[i] is None:
                    return None, reason
        return (tops[0], tops[1]), ", ".join(["up"] * below[0] + ["across"] + ["down"] * below[1])

    def _time_path(self, path: np.ndarray, speed: float = 1.0) -> JointTrajectory | None:
        """TOPP-RA within the joint limits (velocity and acceleration scaled by `speed`), slowed down
        (up to 4 times) until the TCP stays under the configured Cartesian speed."""
        dt, limits = self.robot.control_dt, self.executor.limits
        if speed != 1.0:
            limits = limits.scaled(velocity=speed, acceleration=speed, jerk=1.0)
        v_cap = self.cfg.timing.cartesian_speed
        traj = None
        for _ in range(5):
            traj = parameterize_path(path, dt=dt, limits=limits)
            if traj is None:
                return None
            v = max_speed(self.executor.tcp_path(traj.q), dt)
            if v <= v_cap:
                return traj
            f = 0.95 * v_cap / v
            limits = limits.scaled(velocity=f, acceleration=f, jerk=1.0)
        return traj
