"""The planner's grasps and releases from the objects' poses (the privileged reference: a real
cell would read them from perception), through the one grasp search (`planners.grasp`)."""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from coa_hybrid.agents.base import Robot
from coa_hybrid.agents.planner.config import DIRECT_CONE, DIRECT_NUDGE, ExpertConfig
from coa_hybrid.agents.planner.solver import PoseSolver
from coa_hybrid.errors import EpisodeAborted
from coa_hybrid.report import Check, FailureCategory, SafetyReport
from coa_hybrid.constants import GRIPPER_WIDTH_MAX
from coa_hybrid.sim.scene import TABLE_TOP_Z, mirror_shapes
from coa_hybrid.tasks.base import PickPlace
from planners.collision import CollisionQuery
from planners.grasp import GraspPose, face_yaws, grasp_poses, search_grasps
from planners.ik import PoseSolution
from planners.poses import home_yaw, natural_yaw, tcp_yaw, top_down_pose
from robots.limits import FRANKA_LIMITS

#: the wrist yaws a release tries, in quarter turns from the natural one
RELEASE_TURNS = (0, 1, -1, 2, 0.5, -0.5, 1.5, -1.5)
#: a sweep's poses lie this far apart [m]; its hand comes down onto the first from this high [m]
SWEEP_STEP, SWEEP_LIFT = 0.01, 0.05
#: the widest an object may be across the closing fingers for a grasp at that yaw [m] (the open
#: hand less 5 mm a side)
FIT_WIDTH = GRIPPER_WIDTH_MAX - 0.01
#: the parts of an object this far beyond the grasp point along the TCP x axis (the pads are 17.5 mm
#: wide, 1.25 mm more each side) are not between the fingers [m]
PAD_REACH = 0.010


class Wrist(NamedTuple):
    """One way to hold the hand along a line (`Grasps.line_configurations`): its yaw [rad], that
    in words, and the point (3,) in the TCP frame that moves along the line (None: the TCP, or the
    `offset` the line is given)."""

    yaw: float
    words: str
    offset: np.ndarray | None = None


class GraspPlan(NamedTuple):
    """Joint configurations (7,) [rad] of one grasp: above it, at it, lifted."""

    q_pre: np.ndarray
    q_grasp: np.ndarray
    q_lift: np.ndarray


def direct_reach(tcp: np.ndarray, grasp_xyz: np.ndarray) -> str | None:
    """None if a TCP at `tcp` (3,) may come straight onto `grasp_xyz` (3,): within the cone of
    DIRECT_CONE above it, or within DIRECT_NUDGE of it horizontally; else where it is, in words."""
    d = np.asarray(tcp, float) - np.asarray(grasp_xyz, float)
    side = float(np.hypot(d[0], d[1]))
    if d[2] >= DIRECT_CONE * side or side <= DIRECT_NUDGE:
        return None
    return f"TCP {d[2] * 100:.1f} cm above the grasp point and {side * 100:.1f} cm off it"


class Grasps:
    """Grasp and release configurations for the task's objects, each reported as checks."""

    def __init__(self, robot: Robot, report: SafetyReport, solver: PoseSolver, config: ExpertConfig):
        """robot: the simulator's `Environment` for the grasps from the objects' poses (`grasp_point`,
        `object_yaw`, `direct`), or a `Cell` for the others."""
        self.robot, self.report, self.solver, self.cfg = robot, report, solver, config
        self._home_yaw = home_yaw(solver.panda)
        #: the tilt [rad] of the grasp last planned: a set-down tilts the hand the same way, so that
        #: what it holds lands as it stood when picked (a tilted grasp set down upright tips it over)
        self.tilt = 0.0
        #: the wrist the line last planned went with (`line_configurations`)
        self.wrist: Wrist | None = None

    def natural_yaw(self, xyz: np.ndarray) -> float:
        """The TCP yaw of the home posture with the base turned towards xyz: joint 7 stays mid-range."""
        return natural_yaw(xyz, self._home_yaw)

    def grasp_point(self, obj: str) -> np.ndarray:
        """Where the TCP closes on obj (world, (3,)): its centre, no lower than the fingers may go."""
        p_obj = self.robot.object_position(obj)
        return np.array([p_obj[0], p_obj[1], max(p_obj[2], TABLE_TOP_Z + self.cfg.grasp.min_finger_height)])

    def object_yaw(self, obj: str) -> float:
        """obj's yaw [rad] in the world: its faces lie at this angle plus multiples of pi / 2."""
        R = self.robot.data.xmat[self.robot.model.body(obj).id].reshape(3, 3)
        return float(np.arctan2(R[1, 0], R[0, 0]))

    @staticmethod
    def closing_width(shapes, grasp_xyz: np.ndarray, yaw: float) -> float:
        """How wide an object (its `shapes`, planners.shapes.Shape) is [m] along the direction the
        fingers close in at this TCP yaw, between the pads: only its parts within PAD_REACH of the
        grasp point along the pads' width count (a hammer's handle, not its head)."""
        T = top_down_pose(grasp_xyz, yaw)
        d, across = T[:3, 1], T[:3, 0]
        lo, hi = np.inf, -np.inf
        for s in shapes:
            t = s.T_world_shape[:3, 3] - np.asarray(grasp_xyz, float)
            if abs(float(t @ across)) - Grasps.half_extent(s, across) > PAD_REACH:
                continue
            c, e = float(s.T_world_shape[:3, 3] @ d), Grasps.half_extent(s, d)
            lo, hi = min(lo, c - e), max(hi, c + e)
        return hi - lo if hi > lo else 0.0

    @staticmethod
    def half_extent(s, d: np.ndarray) -> float:
        """How far a shape (planners.shapes.Shape) reaches from its centre along the horizontal
        direction d (3,) [m]."""
        local = s.T_world_shape[:3, :3].T @ d
        if s.kind == "box":
            return float(np.abs(local) @ np.asarray(s.size))
        if s.kind == "ellipsoid":
            return float(np.sqrt(np.sum((local * np.asarray(s.size)) ** 2)))
        if s.kind == "sphere":
            return float(s.size[0])
        # a cylinder or capsule: the radius across its axis, the half length along it
        r, h = float(s.size[0]), float(s.size[1]) + (float(s.size[0]) if s.kind == "capsule" else 0.0)
        return r * float(np.sqrt(max(0.0, 1.0 - local[2] ** 2))) + h * abs(float(local[2]))

    def wrist_near_stop(self, plan: GraspPlan) -> str | None:
        """Why `plan` breaks `wrist_margin` (joint 7 within it of a stop), or None."""
        m = self.cfg.wrist_margin
        if not m:
            return None
        lo, hi = FRANKA_LIMITS.q_min[6], FRANKA_LIMITS.q_max[6]
        q7 = np.array([plan.q_pre[6], plan.q_grasp[6], plan.q_lift[6]])
        gap = float(np.min(np.minimum(q7 - lo, hi - q7)))
        return None if gap >= m else f"joint 7 {gap:.2f} rad from its stop (wrist margin {m:.2f})"

    def _report(self, obj: str, label: str, pose: GraspPose, plan: GraspPlan) -> GraspPlan:
        self.tilt = pose.tilt
        for name, T, msg, q in (("pregrasp", pose.pre, f"{label}: reachable and collision-free", plan.q_pre),
                                ("grasp", pose.grasp, "reachable, straight approach free", plan.q_grasp),
                                ("lift", pose.lift, "reachable, straight lift free", plan.q_lift)):
            self.solver.check(f"{name}[{obj}]", T, q, msg, 0.0)
        return plan

    def configurations(self, obj: str, grasp_xyz: np.ndarray, near: CollisionQuery,
                       yaws: Sequence[float] | None = None) -> GraspPlan:
        """Pre-grasp, grasp and lift for the first grasp that works: the four yaws that close on the
        object's faces (nearest the natural yaw first; or the `yaws` [rad] given), upright first,
        then tilted; the straight approach and lift free too. With `wrist_margin`, a grasp with
        joint 7 near its stop is kept only if none of the others works."""
        env, solver = self.robot, self.solver
        nat = self.natural_yaw(grasp_xyz)
        if yaws is None:  # the face yaws whose closing width the open hand spans (all, if none does)
            yaws = face_yaws(self.object_yaw(obj), nat)
            shapes = mirror_shapes(env.model, env.data, {obj})
            yaws = [y for y in yaws if self.closing_width(shapes, grasp_xyz, y) <= FIT_WIDTH] or yaws
        stages = (
            lambda pose, _: solver.solve(pose.pre, env.q, self.cfg.transit_query()),
            lambda pose, q: solver.straight(pose.grasp, q, near, "the straight approach collides"),
            lambda pose, q: solver.straight(pose.lift, q, near, "the straight lift collides"))
        found = search_grasps(grasp_poses(grasp_xyz, yaws, self.cfg.grasp), stages,
                              accept=lambda pose, q: self.wrist_near_stop(GraspPlan(*q)))
        if found.pose is not None:
            passed = len(found.deferred)
            return self._report(obj, found.pose.label + (
                f" ({passed} grasp{'s' * (passed > 1)} before it passed over: joint 7 near its stop)" if passed else ""),
                found.pose, GraspPlan(*found.q))
        if found.deferred:
            pose, q, stop = found.deferred[0]
            return self._report(obj, f"{pose.label}, {stop}", pose, GraspPlan(*q))
        tried = [f"{pose.label}: {reason}" for pose, reason in found.tried]
        solver.check(f"grasp[{obj}]", top_down_pose(grasp_xyz, nat), None, "; ".join(tried[:4]) +
                     (f"; ... {len(tried)} grasps tried" if len(tried) > 4 else ""), found.error)
        raise EpisodeAborted(FailureCategory.IK_FAILED)

    def direct(self, obj: str) -> GraspPlan | None:
        """A grasp taken straight from where the arm is (`commanded_q`), or None: for a hand already
        above or just beside the object (`direct_reach`), at the face yaw nearest the hand's own,
        upright first, then tilted; the grasp within `max_straight_jump`, the straight approach and
        lift free. A refusal is reported as a skipped `direct_grasp[obj]` check."""
        env, solver = self.robot, self.solver
        q0 = env.commanded_q
        T0 = solver.panda.fk(q0).homogeneous
        grasp_xyz = self.grasp_point(obj)
        beside = direct_reach(T0[:3, 3], grasp_xyz)
        if beside is not None:
            return self._refuse_direct(obj, f"the hand is beside {obj}, not above it: {beside}")
        near = self.cfg.near_query(obj)
        own = tcp_yaw(T0)
        stages = (
            lambda pose, _: solver.straight(pose.grasp, q0, near, "the straight approach from here collides"),
            lambda pose, q: solver.straight(pose.lift, q, near, "the straight lift collides"))
        found = search_grasps(grasp_poses(grasp_xyz, face_yaws(self.object_yaw(obj), own)[:1], self.cfg.grasp),
                              stages, accept=lambda pose, q: self.wrist_near_stop(GraspPlan(q0, *q)))
        if found.pose is None:
            tried = [f"{pose.label}: {reason}" for pose, reason in found.tried]
            return self._refuse_direct(obj, "; ".join(tried[:2]) +
                                       (f"; ... {len(tried)} tilts tried" if len(tried) > 2 else ""))
        q_grasp, q_lift = found.q
        self.tilt = found.pose.tilt
        solver.check(f"grasp[{obj}]", found.pose.grasp, q_grasp, f"{found.pose.label}: straight from here, free", 0.0)
        solver.check(f"lift[{obj}]", found.pose.lift, q_lift, "reachable, straight lift free", 0.0)
        return GraspPlan(q0, q_grasp, q_lift)

    def _refuse_direct(self, obj: str, reason: str) -> None:
        self.report.add(Check(f"direct_grasp[{obj}]", "ik", "skipped", "OK",
                              f"no grasp straight from here ({reason}): retreat, transit, approach"))
        return None

    def release_point(self, goal: PickPlace) -> np.ndarray:
        """Where the TCP opens (world, (3,)): the task's release point, raised to `travel_height`
        when that is higher (the hand opens over the bin there)."""
        p = np.array(goal.release_xyz, dtype=float)
        if self.cfg.travel_height > 0:
            p[2] = max(p[2], TABLE_TOP_Z + self.cfg.travel_height)
        return p

    def sweep_configurations(self, goal: PickPlace, offset: np.ndarray, rest_z: float, query: CollisionQuery
                             ) -> list[np.ndarray]:
        """`line_configurations` for `goal.sweep`: the held object's centre (at `offset` (3,) in the TCP
        frame) on the line at `rest_z - goal.press`, the wrist at the natural yaw of the line's middle,
        else the other three, the hand tilted as it grasped."""
        pts = np.asarray(goal.sweep, float)
        points = np.column_stack([pts, np.full(len(pts), rest_z - goal.press)])
        nat = self.natural_yaw(points.mean(axis=0))
        return self.line_configurations(f"sweep[{goal.obj}]", points, query,
                                        [Wrist(nat + k * np.pi / 2, f"wrist yaw {90 * k:+.0f} deg from natural")
                                         for k in RELEASE_TURNS[:4]], offset=offset, tilt=self.tilt)

    def line_configurations(self, name: str, points: np.ndarray, query: CollisionQuery,
                            wrists: Sequence[Wrist], *, offset: np.ndarray = np.zeros(3), tilt: float = 0.0,
                            from_here: bool = False) -> list[np.ndarray]:
        """Configurations (k + 2, 7) that move the point at `offset` (3,) in the TCP frame (0: the TCP;
        or the wrist's own) along the polyline `points` (n, 3) [m], every SWEEP_STEP, the hand top-down
        at one of `wrists` (the first that works) the whole way, tilted `tilt`: `chain_configurations`."""
        pts = np.asarray(points, float)
        steps = [pts[0]] + [a + (b - a) * t for a, b in zip(pts[:-1], pts[1:])
                            for t in np.linspace(0, 1, max(2, int(np.ceil(np.linalg.norm(b - a) / SWEEP_STEP)) + 1))[1:]]
        candidates = []
        for w in wrists:
            poses = []
            for p in steps:
                T = top_down_pose(np.zeros(3), w.yaw, tilt)
                T[:3, 3] = p - T[:3, :3] @ (offset if w.offset is None else w.offset)
                poses.append(T)
            candidates.append((w, poses))
        return self.chain_configurations(name, candidates, query, from_here=from_here)

    def chain_configurations(self, name: str, candidates: Sequence[tuple[Wrist, Sequence[np.ndarray]]],
                             query: CollisionQuery, *, from_here: bool = False) -> list[np.ndarray]:
        """Configurations (k + 2, 7) through the TCP poses (k of (4, 4)) of the first candidate
        (wrist, poses) that works: above its first pose (SWEEP_LIFT up; `from_here`: where the arm is
        commanded instead), then each pose, its IK started from the one before and its straight joint
        line free under `query`. Reported as `ik[name]`; the wrist kept as `self.wrist`."""
        reason, sol = "", PoseSolution(None, "", float("nan"))
        poses: Sequence[np.ndarray] = [np.eye(4)]
        for w, poses in candidates:
            if from_here:
                qs = [self.robot.commanded_q]
            else:
                above = poses[0].copy()
                above[2, 3] += SWEEP_LIFT
                sol = self.solver.solve(above, self.robot.q, self.cfg.transit_query())
                qs = [sol.q]
            for T in poses:
                if qs[-1] is None:
                    break
                s = self.solver.straight(T, qs[-1], query, "a step collides")
                qs.append(s.q)
                sol = s if s.q is None else sol
            if qs[-1] is not None:
                self.solver.check(name, poses[0], qs[1], f"{w.words}: {len(poses)} poses, every straight step free", 0.0)
                self.wrist = w
                return qs
            reason = sol.reason
        self.solver.check(name, poses[0], None, reason, sol.error)
        raise EpisodeAborted(FailureCategory.IK_FAILED)

    def release_configuration(self, goal: PickPlace) -> np.ndarray:
        """IK for the release pose of a goal (`release_point`): a set-down (`retreat`) with the hand
        tilted as it grasped, a drop upright."""
        return self.release_at(self.release_point(goal), goal.obj, self.tilt if goal.retreat > 0 else 0.0)

    def release_at(self, p: np.ndarray, obj: str, tilt: float = 0.0) -> np.ndarray:
        """IK for the TCP opening at p (3,) [m]: the natural yaw, else the other three wrist yaws, else
        the four halfway between (a hand setting an object down among others may need them); the hand
        tilted by `tilt` [rad] about its closing axis."""
        nat = self.natural_yaw(p)
        sol = PoseSolution(None, "", float("nan"))
        how = f", tilt {np.degrees(tilt):.0f} deg as grasped" if tilt else ""
        for k in RELEASE_TURNS:
            T = top_down_pose(p, nat + k * np.pi / 2, tilt)
            sol = self.solver.solve(T, self.robot.q, self.cfg.transit_query())
            if sol.q is not None:
                self.solver.check(f"release[{obj}]", T, sol.q,
                                  f"wrist yaw {90 * k:+.0f} deg from natural{how}: {sol.reason}", 0.0)
                return sol.q
        self.solver.check(f"release[{obj}]", top_down_pose(p, nat, tilt), None, sol.reason + how, sol.error)
        raise EpisodeAborted(FailureCategory.IK_FAILED)
