"""The planner-only path: a scripted pick-and-place expert on privileged object poses.

For each object the task still wants moved: a top-down grasp pose from the object's
pose, IK (QP) for pre-grasp, grasp and lift, an OMPL transit around the obstacles,
a Ruckig straight-line approach and lift, close, OMPL transfer with the object
attached to the hand, release over the target. Every planned segment is re-checked
densely for collisions and against the Franka limits before it is executed, and
every check goes into the rollout's safety report.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from coa_hybrid.constants import GRASP_MIN_WIDTH
from coa_hybrid.sim.env import Environment
from coa_hybrid.report import Check, SafetyReport
from coa_hybrid.sim.scene import TABLE, TABLE_TOP_Z, mirror_shapes
from coa_hybrid.tasks.base import PickPlace
from planners.collision import CollisionQuery, CollisionWorld
from planners.ik import IK_SOLVERS, IKProblem, IKResult, solve_ik
from planners.ompl_planner import PlannerConfig, PlanResult, plan_joint_path
from planners.path import CHECK_RESOLUTION, PathCheck, check_path
from planners.poses import home_yaw, natural_yaw, tcp_yaw, top_down_pose, wrap
from planners.timing import (
    LIMIT_UNITS,
    JointTrajectory,
    TimingConfig,
    check_limits,
    jerk_limited_segment,
    parameterize_path,
)
from robots.limits import FRANKA_LIMITS, HOME_Q
from robots.pinocchio_panda import PinocchioPanda, load_pinocchio_panda

GRIPPER_OPEN = 0.08  # [m]
GRIPPER_CLOSED = 0.0
#: Finger speed below which the fingers have stopped (closed on something or on nothing) [m/s].
FINGERS_SETTLED = 0.002
#: A held object's centre stays this close to the TCP [m]; farther means it was dropped.
HOLD_TOLERANCE = 0.05
UNREACHABLE = "unreachable"
#: `PlannerExpert.direct_grasp`: the TCP's height above the grasp point must be at least this
#: times its horizontal distance (within 45 degrees of the vertical: the fingers come down on it)
DIRECT_CONE = 1.0
#: ... or its horizontal distance at most this [m], at any height: a nudge sideways, within the
#: open fingers' reach (the pads 4 cm either side of the TCP), as a hand that came down short makes
DIRECT_NUDGE = 0.025


@dataclass(frozen=True)
class ExpertConfig:
    """Distances in [m], times in [s].

    clearance: margin kept from every obstacle in transit; near_clearance: from the other
    obstacles during the short vertical approach and lift; contact_margin: margin to the
    table while the fingers are near it (approach, grasp, lift); approach_height, lift_height:
    straight vertical moves above the grasp; min_finger_height: lowest TCP height above the
    table (the finger tips reach ~9.5 mm below the TCP); transfer_timing: the slower limits
    used while an object is held (a fast swing shakes it out of the fingers); travel_height:
    with it (> 0), the transit to each pre-grasp and the transfer to the release go over the
    top (`PlannerExpert.travel`): straight up to this TCP height, across at it, straight down
    onto the pre-grasp; the hand opens over the bin at that height (`release_point`). So the
    hand never sweeps low past an obstacle (an imitator cuts the corner between the lift and
    the transfer: it carries too low); 0, the default, is off. wrist_margin: with it (> 0), a
    grasp that brings joint 7 within this much of a stop is taken only when no other works
    (`grasp_configurations`), and a grasp straight from the policy's hand is refused for it
    (`direct_grasp`); the expert takes joint 7 to 0.05 rad of its stop in some demos, and an
    imitator that overshoots it by that much ends the episode; 0, the default, is off."""

    planner: PlannerConfig = PlannerConfig()
    timing: TimingConfig = TimingConfig()
    transfer_timing: TimingConfig = TimingConfig(velocity_scale=0.3, acceleration_scale=0.15)
    clearance: float = 0.01
    near_clearance: float = 0.005
    contact_margin: float = 0.002
    approach_height: float = 0.10
    lift_height: float = 0.15
    min_finger_height: float = 0.014
    close_time: float = 0.6
    release_time: float = 0.8
    settle_tolerance: float = 0.003  # [rad]
    max_attempts: int = 2  # picks of one object before the episode gives up
    ik_solver: str = "daqp"
    ik_attempts: int = 16
    replans: int = 4
    detour_ratio: float = 1.5
    via_heights: tuple[float, ...] = (0.36, 0.46)  # TCP heights of over-the-top waypoints tried before OMPL
    via_ratio: float = 3.0  # longest accepted via path, times the straight joint distance
    max_straight_jump: float = 0.6  # [rad] largest joint change of the straight approach and lift
    travel_height: float = 0.0  # [m] TCP height above the table of the over-the-top route; 0: off
    wrist_margin: float = 0.0  # [rad] grasps keeping joint 7 this far from its stops first; 0: off
    grasp_tilts: tuple[float, ...] = (0.0, 0.35, -0.35, 0.6, -0.6)  # [rad] about the closing axis
    # [rad] demonstrations with corrections (DART): each executed segment is sent with a smooth joint
    # offset, zero at both ends and of this standard deviation per joint at its middle, while the
    # planned (clean) target is what the expert intends and what a recorder records; 0: off
    perturbation: float = 0.0

    def __post_init__(self) -> None:
        for name in ("clearance", "near_clearance", "contact_margin", "approach_height", "lift_height",
                     "min_finger_height", "close_time", "release_time", "settle_tolerance", "via_ratio", "max_straight_jump",
                     "perturbation", "travel_height", "wrist_margin"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a finite value >= 0, got {v}")
        if self.max_attempts < 1 or self.ik_attempts < 1 or self.replans < 0 or self.detour_ratio < 1.0:
            raise ValueError("max_attempts and ik_attempts must be >= 1, replans >= 0, detour_ratio >= 1")
        if self.ik_solver not in IK_SOLVERS:
            raise ValueError(f"ik_solver must be one of {IK_SOLVERS}, got {self.ik_solver!r}")


@dataclass
class PlanStats:
    """Aggregated over an episode's executed segments."""

    segments: int = 0
    min_clearance: float = float("inf")
    closest_pair: tuple[str, str] = ("", "")
    states_checked: int = 0
    planner_states_checked: int = 0
    fractions: dict[str, float] = field(default_factory=lambda: {k: 0.0 for k in (*LIMIT_UNITS, "cartesian_v")})
    largest_step: float = 0.0
    plan_calls: int = 0

    def add(self, check: PathCheck, limits_fractions: dict[str, float], largest_step: float) -> None:
        self.segments += 1
        if check.min_clearance < self.min_clearance:
            self.min_clearance, self.closest_pair = check.min_clearance, check.closest_pair
        self.states_checked += check.states_checked
        for k, v in limits_fractions.items():
            self.fractions[k] = max(self.fractions[k], v)
        self.largest_step = max(self.largest_step, largest_step)


@dataclass(frozen=True)
class GraspPlan:
    """Joint configurations (7,) of one grasp: above it, at it, lifted."""

    q_pre: np.ndarray
    q_grasp: np.ndarray
    q_lift: np.ndarray


class EpisodeAborted(Exception):
    """Raised inside the expert when a check fails; the episode ends with verdict `aborted`."""

    def __init__(self, category: str):
        super().__init__(category)
        self.category = category


class PlannerExpert:
    """Runs one episode of the planner-only path on an `Environment` that was just reset."""

    def __init__(self, env: Environment, report: SafetyReport, config: ExpertConfig = ExpertConfig(),
                 *, panda: PinocchioPanda | None = None, on_step: Callable[[], None] | None = None,
                 time_limit: float | None = None):
        self.env = env
        self.report = report
        self.cfg = config
        self.panda = panda or load_pinocchio_panda()
        self.world = CollisionWorld(self.panda, support=TABLE)
        self.stats = PlanStats()
        self.on_step = on_step
        self.time_limit = env.task.time_limit if time_limit is None else time_limit
        self.rng = np.random.default_rng(env.seed)
        self.preview_tcp: np.ndarray | None = None  # (N, 3) planned TCP path of the running segment
        self.preview_points: dict[str, np.ndarray] = {}
        # what the labeller reads: the object being worked on, whether it is held, and for each
        # grasped object the world points of the grasp (TCP, left pad, right pad) when it closed
        self.target: str | None = None
        self.holding = False
        self.grasp_points: dict[str, np.ndarray] = {}
        self._n_plans = 0
        # the target the expert intends at this control step (the clean plan, also under perturbation)
        self.intended_q: np.ndarray = env.commanded_q
        self._perturb_rng = np.random.default_rng([int(env.seed), 0xDA27])
        self._home_yaw = home_yaw(self.panda)

    @property
    def _limits(self):
        cfg = self.cfg.transfer_timing if self.world.held_name else self.cfg.timing
        return cfg.limits()

    # ---- queries -----------------------------------------------------------------------------
    def _transit_query(self) -> CollisionQuery:
        return CollisionQuery(margin=self.cfg.clearance)

    def _near_query(self, target: str) -> CollisionQuery:
        return CollisionQuery(margin=self.cfg.near_clearance, ignore=frozenset({target}),
                              margins=((TABLE, self.cfg.contact_margin),))

    def _sync_world(self) -> None:
        """Mirror every scene object except the held one from the MuJoCo state."""
        m, d = self.env.model, self.env.data
        held = self.world.held_name
        self.world.set_obstacles(s for s in mirror_shapes(m, d) if s.name != held)

    # ---- the episode -------------------------------------------------------------------------
    def run(self) -> str | None:
        """Run until the task has nothing left, time runs out, or a check fails.
        Returns the failure category, or None."""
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
                    raise EpisodeAborted("pick_failed")
                if env.t > self.time_limit:
                    raise EpisodeAborted("timeout")
                self.pick_and_place(goal)
            self.target = None
            self.move_to(HOME_Q, "return_home", self._transit_query())
        except EpisodeAborted as e:
            return e.category
        return None

    def pick_and_place(self, goal: PickPlace) -> None:
        if self.pick(goal):
            self.place(goal)

    def grasp_point(self, obj: str) -> np.ndarray:
        """Where the TCP closes on obj (world, (3,)): its centre, no lower than the fingers may go."""
        p_obj = self.env.object_position(obj)
        return np.array([p_obj[0], p_obj[1], max(p_obj[2], TABLE_TOP_Z + self.cfg.min_finger_height)])

    def pick(self, goal: PickPlace, plan: "GraspPlan | None" = None) -> bool:
        """Transit, approach, close, lift; on a grasp the object is attached. Returns whether it is held.
        With `plan` (a `direct_grasp` from where the arm is), the approach starts here: no transit."""
        env, cfg = self.env, self.cfg
        self._sync_world()
        grasp_xyz = self.grasp_point(goal.obj)
        self.preview_points = {"grasp": grasp_xyz, "release": self.release_point(goal)}
        self.target = goal.obj
        near = self._near_query(goal.obj)

        g = plan
        if g is None:
            g = self.grasp_configurations(goal.obj, grasp_xyz, near)
            self.travel(g.q_pre, f"transit_to_pregrasp[{goal.obj}]", self._transit_query(), vertical=near)
        self.straight(g.q_grasp, f"approach[{goal.obj}]", near, gripper=GRIPPER_OPEN)
        self.hold(GRIPPER_CLOSED, cfg.close_time)
        width = env.observe().gripper_width
        grasped = width > GRASP_MIN_WIDTH
        if grasped:
            self.grasp_points[goal.obj] = np.vstack([env.tcp_pose()[:3, 3], env.finger_pad_positions()])
        self.report.add(Check(
            f"grasp[{goal.obj}]", "exec", "pass" if grasped else "fail", "OK" if grasped else "E_GRASP_MISSED",
            f"finger opening after closing on {goal.obj}", value=width, threshold=GRASP_MIN_WIDTH, unit="m",
            margin=width - GRASP_MIN_WIDTH))
        self.straight(g.q_lift, f"lift[{goal.obj}]", near, gripper=GRIPPER_CLOSED)
        if not grasped:
            self.hold(GRIPPER_OPEN, cfg.release_time)
            return False
        self.attach(goal.obj)
        return True

    def attach(self, obj: str) -> None:
        """The object is in the hand: the collision world carries it from now on."""
        self._sync_world()
        self.world.attach(mirror_shapes(self.env.model, self.env.data, {obj}), self.env.q)
        self.target, self.holding = obj, True

    def detach(self) -> None:
        self.world.detach()
        self.holding = False

    def place(self, goal: PickPlace) -> None:
        """Transfer the held object to the release pose, check it is still held, release."""
        env, cfg = self.env, self.cfg
        self.target = goal.obj
        self.preview_points = {"release": self.release_point(goal)}
        q_rel = self.release_configuration(goal)
        self.travel(q_rel, f"transfer[{goal.obj}]", self._transit_query(), vertical=self._near_query(goal.obj),
                    gripper=GRIPPER_CLOSED)
        gap = float(np.linalg.norm(env.object_position(goal.obj) - env.tcp_pose()[:3, 3]))
        held_ok = gap < HOLD_TOLERANCE
        self.report.add(Check(
            f"holding[{goal.obj}]", "exec", "pass" if held_ok else "fail", "OK" if held_ok else "E_OBJECT_DROPPED",
            f"{goal.obj} still in the hand at the release pose" if held_ok else
            f"{goal.obj} not in the hand at the release pose ({gap * 1000:.0f} mm from the TCP): dropped on the way",
            value=gap, threshold=HOLD_TOLERANCE, unit="m",
            margin=HOLD_TOLERANCE - gap))
        self.hold(GRIPPER_OPEN, cfg.release_time)
        self.detach()

    # ---- building blocks ---------------------------------------------------------------------
    def solve_pose(self, T_world_tcp: np.ndarray, q_seed: np.ndarray, query: CollisionQuery,
                   max_jump: float | None = None) -> tuple[np.ndarray | None, str, float]:
        """A collision-free IK solution close to q_seed, or None with the reason.

        Tries q_seed first; if that solution is missing or in collision, solves from random
        seeds (near the home posture first, then anywhere) and keeps the valid solution nearest
        q_seed (a far branch means a wild swing); with `max_jump` [rad], solutions farther than
        that from q_seed in any joint do not count (a short straight move must stay on its branch).
        Returns (q or None, reason, position error [m] of the best solution)."""
        best: IKResult | None = None
        colliding: tuple = ()
        valid: list[np.ndarray] = []
        jumped = 0
        for attempt in range(self.cfg.ik_attempts):
            if attempt == 0:
                seed_q = q_seed
            elif attempt <= self.cfg.ik_attempts // 2:  # the home branch first: no base flips, no elbow flips
                seed_q = np.clip(self.rng.normal(HOME_Q, 0.5), FRANKA_LIMITS.q_min, FRANKA_LIMITS.q_max)
            else:
                seed_q = self.rng.uniform(FRANKA_LIMITS.q_min, FRANKA_LIMITS.q_max)
            res = solve_ik(self.panda, IKProblem(T_world_tcp, seed_q, q_posture=q_seed), solver=self.cfg.ik_solver)
            if best is None or res.position_error < best.position_error:
                best = res
            if res.ok and max_jump is not None and float(np.max(np.abs(res.q - q_seed))) > max_jump:
                jumped += 1
                continue
            if res.ok and self.world.is_valid(res.q, query):
                if attempt == 0:
                    return res.q, "reachable and collision-free", res.position_error
                valid.append(res.q)
                if len(valid) >= 3:
                    break
            elif res.ok:
                colliding = self.world.check(res.q, query).pairs
        if valid:
            q = min(valid, key=lambda v: float(np.max(np.abs(v - q_seed))))
            return q, f"reachable and collision-free ({len(valid)} branches, nearest kept)", 0.0
        if not best.ok:
            reason = UNREACHABLE
        elif colliding:
            reason = f"every solution in collision, e.g. {list(colliding)}"
        else:
            reason = f"every solution {jumped}x more than {max_jump} rad from the start (another branch)"
        return None, reason, best.position_error

    def _ik_check(self, name: str, T_world_tcp: np.ndarray, q: np.ndarray | None, reason: str, err: float) -> Check:
        tol = IKProblem.position_tol
        code = "OK" if q is not None else ("E_IK_COLLISION" if "collision" in reason or "collides" in reason
                                           else "E_IK_UNREACHABLE")
        return self.report.add(Check(
            f"ik[{name}]", "ik", "pass" if q is not None else "fail", code,
            f"TCP at {np.round(T_world_tcp[:3, 3], 3).tolist()}: {reason}",
            value=err, threshold=tol, unit="m", margin=tol - err))

    def ik(self, T_world_tcp: np.ndarray, q_seed: np.ndarray, name: str, query: CollisionQuery) -> np.ndarray:
        """`solve_pose`, reported as a check; aborts the episode when there is no solution."""
        q, reason, err = self.solve_pose(T_world_tcp, q_seed, query)
        self._ik_check(name, T_world_tcp, q, reason, err)
        if q is None:
            raise EpisodeAborted("ik_failed")
        return q

    def grasp_configurations(self, obj: str, grasp_xyz: np.ndarray, near: CollisionQuery) -> "GraspPlan":
        """Pre-grasp, grasp and lift IK for the first grasp that works: the four finger yaws that
        close on the object's faces (nearest the natural yaw first, see `natural_yaw`), upright first, then tilted
        about the closing axis (leaning away from what is in the way). The straight approach
        and the straight lift must be free too. With `wrist_margin`, a grasp that takes joint 7
        near its stop is kept only if none of the others works. Every kept configuration is
        reported as a check."""
        env, cfg = self.env, self.cfg
        base = self._object_yaw(obj)
        nat = self.natural_yaw(grasp_xyz)
        yaws = sorted((nat + wrap(base + k * np.pi / 2 - nat) for k in range(4)), key=lambda y: abs(y - nat))
        tried = []
        err = float("nan")
        near_stop = []  # the grasps found that take joint 7 within wrist_margin of a stop, in order

        def keep(label, poses, plan):
            for (name, T, msg), q in zip(poses, (plan.q_pre, plan.q_grasp, plan.q_lift)):
                self._ik_check(f"{name}[{obj}]", T, q, msg if name != "pregrasp" else f"{label}: {msg}", 0.0)
            return plan

        for tilt in cfg.grasp_tilts:
            for yaw in yaws:
                T_grasp = top_down_pose(grasp_xyz, yaw, tilt)
                T_pre, T_lift = T_grasp.copy(), T_grasp.copy()
                T_pre[:3, 3] -= cfg.approach_height * T_grasp[:3, 2]
                T_lift[:3, 3] += [0.0, 0.0, cfg.lift_height]
                label = f"yaw {np.degrees(yaw):.0f} deg, tilt {np.degrees(tilt):.0f} deg"
                q_pre, reason, err = self.solve_pose(T_pre, env.q, self._transit_query())
                q_grasp = q_lift = None
                if q_pre is not None:
                    q_grasp, reason, err = self._straight_pose(T_grasp, q_pre, near, "the straight approach collides")
                if q_grasp is not None:
                    q_lift, reason, err = self._straight_pose(T_lift, q_grasp, near, "the straight lift collides")
                if q_lift is not None:
                    poses = (("pregrasp", T_pre, "reachable and collision-free"),
                             ("grasp", T_grasp, "reachable, straight approach free"),
                             ("lift", T_lift, "reachable, straight lift free"))
                    plan = GraspPlan(q_pre, q_grasp, q_lift)
                    stop = self._wrist_near_stop(plan)
                    if stop is None:
                        passed = len(near_stop)
                        return keep(label + (f" ({passed} grasp{'s' * (passed > 1)} before it passed over: joint 7 "
                                             f"near its stop)" if passed else ""), poses, plan)
                    near_stop.append((f"{label}, {stop}", poses, plan))
                    reason = stop
                tried.append(f"{label}: {reason}")
        if near_stop:
            return keep(*near_stop[0])
        self._ik_check(f"grasp[{obj}]", top_down_pose(grasp_xyz, nat), None, "; ".join(tried[:4]) +
                       (f"; ... {len(tried)} grasps tried" if len(tried) > 4 else ""), err)
        raise EpisodeAborted("ik_failed")

    def _wrist_near_stop(self, plan: "GraspPlan") -> str | None:
        """Why `plan` breaks `wrist_margin` (joint 7 within it of a stop), or None."""
        m = self.cfg.wrist_margin
        if not m:
            return None
        lo, hi = FRANKA_LIMITS.q_min[6], FRANKA_LIMITS.q_max[6]
        q7 = np.array([plan.q_pre[6], plan.q_grasp[6], plan.q_lift[6]])
        gap = float(np.min(np.minimum(q7 - lo, hi - q7)))
        return None if gap >= m else f"joint 7 {gap:.2f} rad from its stop (wrist margin {m:.2f})"

    def _object_yaw(self, obj: str) -> float:
        """obj's yaw [rad] in the world: its faces lie at this angle plus multiples of pi / 2."""
        R = self.env.data.xmat[self.env.model.body(obj).id].reshape(3, 3)
        return float(np.arctan2(R[1, 0], R[0, 0]))

    def _straight_pose(self, T_world_tcp: np.ndarray, q_from: np.ndarray, query: CollisionQuery,
                       collides: str, scale: float = 1.0) -> tuple[np.ndarray | None, str, float]:
        """`solve_pose` for a short straight move from q_from: a solution within
        `max_straight_jump` (times `scale`, for a longer move) of it whose straight joint line from
        q_from is free under `query`, or None with the reason (`collides` when the line is what
        fails), and the position error."""
        q, reason, err = self.solve_pose(T_world_tcp, q_from, query, max_jump=scale * self.cfg.max_straight_jump)
        if q is not None and not check_path(self.world, np.stack([q_from, q]), query).ok:
            return None, collides, err
        return q, reason, err

    def direct_grasp(self, obj: str) -> "GraspPlan | None":
        """A grasp taken straight from where the arm is (`commanded_q`), or None: for a hand already
        above or just beside the object, as a policy leaves it when it comes close (collect --dagger
        --approach-handover). The TCP must be placed as `direct_reach` allows (no long sideways
        sweep into the object). The wrist yaw is the one of the four that close on the object's
        faces nearest the hand's own, upright first, then tilted; the grasp within
        `max_straight_jump` of here, and the straight approach from here and the straight lift
        free of contact (the near query). Each kept configuration is reported as a check, and a
        refusal as a skipped `direct_grasp[obj]` check with its reason."""
        env, cfg = self.env, self.cfg
        self._sync_world()
        q0 = env.commanded_q
        T0 = self.panda.fk(q0).homogeneous
        grasp_xyz = self.grasp_point(obj)
        beside = direct_reach(T0[:3, 3], grasp_xyz)
        if beside is not None:
            return self._refuse_direct(obj, f"the hand is beside {obj}, not above it: {beside}")
        near = self._near_query(obj)
        base, own = self._object_yaw(obj), tcp_yaw(T0)
        yaw = own + min((wrap(base + k * np.pi / 2 - own) for k in range(4)), key=abs)
        tried = []
        for tilt in cfg.grasp_tilts:
            T_grasp = top_down_pose(grasp_xyz, yaw, tilt)
            T_lift = T_grasp.copy()
            T_lift[:3, 3] += [0.0, 0.0, cfg.lift_height]
            label = f"yaw {np.degrees(yaw):.0f} deg, tilt {np.degrees(tilt):.0f} deg"
            q_grasp, reason, _ = self._straight_pose(T_grasp, q0, near, "the straight approach from here collides")
            q_lift = None
            if q_grasp is not None:
                q_lift, reason, _ = self._straight_pose(T_lift, q_grasp, near, "the straight lift collides")
            stop = None if q_lift is None else self._wrist_near_stop(GraspPlan(q0, q_grasp, q_lift))
            if q_lift is None or stop is not None:
                tried.append(f"{label}: {reason if stop is None else stop}")
                continue
            self._ik_check(f"grasp[{obj}]", T_grasp, q_grasp, f"{label}: straight from here, free", 0.0)
            self._ik_check(f"lift[{obj}]", T_lift, q_lift, "reachable, straight lift free", 0.0)
            return GraspPlan(q0, q_grasp, q_lift)
        return self._refuse_direct(obj, "; ".join(tried[:2]) + (f"; ... {len(tried)} tilts tried" if len(tried) > 2 else ""))

    def _refuse_direct(self, obj: str, reason: str) -> None:
        """Report why `direct_grasp` takes no grasp from here; None."""
        self.report.add(Check(f"direct_grasp[{obj}]", "ik", "skipped", "OK",
                              f"no grasp straight from here ({reason}): retreat, transit, approach"))
        return None

    def natural_yaw(self, xyz: np.ndarray) -> float:
        """The TCP yaw of the home posture with the base turned towards xyz: joint 7 stays mid-range.
        (Choosing the yaw nearest the current wrist lets the wrist drift onto its stop over several
        picks, and the arm then folds into odd postures to make up for it.)"""
        return natural_yaw(xyz, self._home_yaw)

    def release_point(self, goal: PickPlace) -> np.ndarray:
        """Where the TCP opens (world, (3,)): the task's release point, raised to `travel_height`
        when that is higher (the hand opens over the bin there, and never comes down beside an
        obstacle that stands taller than the release point)."""
        p = np.array(goal.release_xyz, dtype=float)
        if self.cfg.travel_height > 0:
            p[2] = max(p[2], TABLE_TOP_Z + self.cfg.travel_height)
        return p

    def release_configuration(self, goal: PickPlace) -> np.ndarray:
        """IK for the release pose: the natural yaw, else the other three wrist yaws in turn."""
        env = self.env
        p = self.release_point(goal)
        nat = self.natural_yaw(p)
        for k in (0, 1, -1, 2):
            T = top_down_pose(p, nat + k * np.pi / 2)
            q, reason, err = self.solve_pose(T, env.q, self._transit_query())
            if q is not None:
                self._ik_check(f"release[{goal.obj}]", T, q, f"wrist yaw {90 * k:+d} deg from natural: {reason}", 0.0)
                return q
        self._ik_check(f"release[{goal.obj}]", top_down_pose(p, nat), None, reason, err)
        raise EpisodeAborted("ik_failed")

    def _seed(self) -> int:
        self._n_plans += 1
        return zlib.crc32(f"{self.env.seed}:{self._n_plans}".encode())

    def _direct(self, q_start: np.ndarray, q_goal: np.ndarray, query: CollisionQuery) -> tuple[np.ndarray | None, str]:
        """The simplest collision-free path, before any sampling: the straight joint line, else
        straight lines through one waypoint with the TCP at one of `via_heights` above the midpoint
        of the two TCP positions (over the obstacles). Both are checked densely. Same query, same
        path: demonstrations stay consistent from episode to episode, where OMPL's random
        trees give a different sweep every time."""
        line = np.stack([q_start, q_goal])
        if check_path(self.world, line, query, clearance_every=1 << 30).ok:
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
            if _path_length(via) <= longest and check_path(self.world, via, query, clearance_every=1 << 30).ok:
                return via, f"via the waypoint {np.round(mid, 3).tolist()}"
        return None, ""

    def _plan(self, q_start: np.ndarray, q_goal: np.ndarray, query: CollisionQuery) -> PlanResult:
        """OMPL, re-run with new seeds (up to `replans` times) while the path is a detour: longer
        than `detour_ratio` times the straight joint distance; the shortest path is kept. Long
        sweeps are slow, and a held object can be shaken loose on them."""
        straight = float(np.linalg.norm(q_goal - q_start))
        best: PlanResult | None = None
        for _ in range(1 + self.cfg.replans):
            res = plan_joint_path(q_start, q_goal, lambda q: self.world.is_valid(q, query),
                                  config=self.cfg.planner, seed=self._seed())
            self.stats.plan_calls += 1
            self.stats.planner_states_checked += res.states_checked
            if not res.ok:
                return res if best is None else best
            if best is None or _path_length(res.path) < _path_length(best.path):
                best = res
            if _path_length(best.path) <= self.cfg.detour_ratio * straight + 1e-9:
                break
        return best

    def move_to(self, q_goal: np.ndarray, name: str, query: CollisionQuery, *, gripper: float = GRIPPER_OPEN) -> None:
        """OMPL from the commanded state to q_goal, TOPP-RA timing, dense re-check, execute."""
        self._sync_world()
        q_start = self.env.commanded_q
        path, how = self._direct(q_start, q_goal, query)
        if path is not None:
            res = PlanResult(path, "exact", 0.0, 0)
        else:
            res = self._plan(q_start, q_goal, query)
            how = f"{self.cfg.planner.planner}: {len(res.path) if res.ok else 0} waypoints at {self.cfg.planner.resolution} rad"
        if not res.ok:
            code = {"invalid_start": "E_START_IN_COLLISION", "invalid_goal": "E_GOAL_IN_COLLISION"}.get(
                res.status, "E_PLAN_FAILED")
            pair = self.world.check(q_start if res.status == "invalid_start" else q_goal, query).pairs
            self.report.add(Check(f"plan[{name}]", "plan", "fail", code, f"OMPL {res.status}; colliding: {pair}"))
            raise EpisodeAborted("plan_failed")
        self.report.add(Check(f"plan[{name}]", "plan", "pass", "OK", how, value=float(len(res.path)),
                              unit="waypoints"))
        traj = self._time_path(res.path)
        if traj is not None and not check_path(self.world, traj.q, query).ok:
            traj = None  # the spline strayed off the checked path: fall back to exact straight segments
        if traj is None:
            parts = [jerk_limited_segment(a, b, dt=self.env.config.control_dt, limits=self._limits)
                     for a, b in zip(res.path[:-1], res.path[1:])]
            traj = JointTrajectory(np.vstack([parts[0].q] + [p.q[1:] for p in parts[1:]]), parts[0].dt, "ruckig")
        self.execute(traj, name, query, gripper)

    def travel(self, q_goal: np.ndarray, name: str, query: CollisionQuery, *, vertical: CollisionQuery,
               gripper: float = GRIPPER_OPEN) -> None:
        """`move_to` q_goal; with `travel_height`, over the top where it can: straight up from here to
        that TCP height (if below it), `move_to` the pose at that height above q_goal's TCP (q_goal
        itself if it is at the height or above), straight down onto q_goal (if below). The vertical
        moves keep `vertical`'s margins (those of the approach and lift; the IK branch may turn
        `max_straight_jump` per `lift_height` of height), the move across `query`'s. The route is
        reported as a `travel[name]` check; where a vertical move has no IK solution on its branch
        or collides, or neither is needed, the route is skipped, with the reason, and q_goal is
        reached by `move_to` as without it."""
        h = self.cfg.travel_height
        if h <= 0:
            return self.move_to(q_goal, name, query, gripper=gripper)
        self._sync_world()
        route, reason = self._high_route(q_goal, h, query, vertical)
        self.report.add(Check(f"travel[{name}]", "plan", "pass" if route else "skipped", "OK",
                              f"over the top at {h:.2f} m: {reason}" if route else
                              f"not over the top at {h:.2f} m ({reason}): planned directly"))
        if route is None:
            return self.move_to(q_goal, name, query, gripper=gripper)
        q_up, q_high = route
        if q_up is not None:
            self.straight(q_up, f"rise[{name}]", vertical, gripper=gripper)
        self.move_to(q_goal if q_high is None else q_high, name, query, gripper=gripper)
        if q_high is not None:
            self.straight(q_goal, f"descend[{name}]", vertical, gripper=gripper)

    def _high_route(self, q_goal: np.ndarray, height: float, query: CollisionQuery, vertical: CollisionQuery
                    ) -> tuple[tuple[np.ndarray | None, np.ndarray | None] | None, str]:
        """(q_up, q_high) of `travel`'s route, each None where that vertical move is not needed
        (here or the goal at the height or above), and what the route is; or None and why not."""
        z = TABLE_TOP_Z + height

        def scale(dz: float) -> float:  # max_straight_jump holds for a lift_height; longer moves turn further
            return max(1.0, dz / self.cfg.lift_height)

        def raised(q: np.ndarray, T: np.ndarray, what: str) -> tuple[np.ndarray | None, str]:
            dz, T[2, 3] = z - T[2, 3], z
            q_top, reason, _ = self._straight_pose(T, q, vertical, f"the straight {what} collides", scale(dz))
            if q_top is None:
                return None, f"{what}: {reason}"
            if not self.world.is_valid(q_top, query):
                return None, f"the top of the {what} is inside the transit margin"
            return q_top, ""

        ends = [(q, self.panda.fk(q).homogeneous, what) for q, what in ((self.env.commanded_q, "rise"),
                                                                          (q_goal, "descent"))]
        below = [bool(T[2, 3] < z - 1e-3) for _, T, _ in ends]
        if not any(below):
            return None, "the hand and the goal are both at the height or above"
        tops: list[np.ndarray | None] = [None, None]
        for i, (q, T, what) in enumerate(ends):
            if below[i]:
                tops[i], reason = raised(q, T, what)
                if tops[i] is None:
                    return None, reason
        return (tops[0], tops[1]), ", ".join(["up"] * below[0] + ["across"] + ["down"] * below[1])

    def _tcp_path(self, q: np.ndarray) -> np.ndarray:
        """TCP positions (N, 3) [m] of joint positions q (N, 7)."""
        return np.array([self.panda.fk(qi).translation for qi in q])

    def _time_path(self, path: np.ndarray) -> JointTrajectory | None:
        """TOPP-RA within the joint limits, slowed down (up to 4 times) until the TCP stays under
        the configured Cartesian speed."""
        dt, limits = self.env.config.control_dt, self._limits
        v_cap = self.cfg.timing.cartesian_speed
        traj = None
        for _ in range(5):
            traj = parameterize_path(path, dt=dt, limits=limits)
            if traj is None:
                return None
            v = _max_speed(self._tcp_path(traj.q), dt)
            if v <= v_cap:
                return traj
            f = 0.95 * v_cap / v
            limits = limits.scaled(velocity=f, acceleration=f, jerk=1.0)
        return traj

    def straight(self, q_goal: np.ndarray, name: str, query: CollisionQuery, *, gripper: float) -> None:
        """A jerk-limited straight joint-space move (Ruckig, phase-synchronized), checked, executed."""
        traj = jerk_limited_segment(self.env.commanded_q, q_goal, dt=self.env.config.control_dt, limits=self._limits)
        self.execute(traj, name, query, gripper)

    def execute(self, traj: JointTrajectory, name: str, query: CollisionQuery, gripper: float) -> None:
        """Re-check the trajectory densely and against the Franka limits; execute only if both pass."""
        chk = check_path(self.world, traj.q, query, resolution=CHECK_RESOLUTION)
        margin_needed = query.margin_for(chk.closest_pair[1])
        self.report.add(Check(
            f"collision[{name}]", "pre_exec", "pass" if chk.ok else "fail", "OK" if chk.ok else "E_PATH_COLLISION",
            f"{chk.states_checked} states at {chk.resolution} rad; closest {chk.closest_pair[0]}-{chk.closest_pair[1]}",
            value=chk.min_clearance, threshold=margin_needed, unit="m", margin=chk.min_clearance - margin_needed,
            worst_index=chk.first_invalid if not chk.ok else None))
        lim = check_limits(traj.q, traj.dt, limits=FRANKA_LIMITS, q_prev=self.env.commanded_q)
        self.report.add(Check(
            f"limits[{name}]", "pre_exec", "pass" if lim.ok else "fail",
            "OK" if lim.ok else f"E_LIMIT_{lim.worst_kind.upper()}",
            "max use of Franka limits: " + ", ".join(f"{k} {v:.0%}" for k, v in lim.fractions.items()),
            value=lim.value, threshold=lim.threshold, unit=LIMIT_UNITS[lim.worst_kind], margin=lim.margin,
            worst_joint=lim.worst_joint, worst_index=lim.worst_index))
        tcp = self._tcp_path(traj.q)
        v_tcp = _max_speed(tcp, traj.dt)
        v_max = FRANKA_LIMITS.cartesian_v_max
        self.report.add(Check(
            f"cartesian[{name}]", "pre_exec", "pass" if v_tcp <= v_max else "fail",
            "OK" if v_tcp <= v_max else "E_LIMIT_CARTESIAN_V", "largest TCP speed", value=v_tcp, threshold=v_max,
            unit="m/s", margin=v_max - v_tcp))
        if not chk.ok:
            raise EpisodeAborted("unsafe_plan")
        if not lim.ok or v_tcp > v_max:
            raise EpisodeAborted("limit_violation")
        self.stats.add(chk, {**lim.fractions, "cartesian_v": v_tcp / v_max}, lim.largest_step)
        self.preview_tcp = tcp[:: max(1, len(tcp) // 60)]
        offsets = self._perturbation(len(traj.q) - 1)
        for q, dq in zip(traj.q[1:], offsets):
            self._step(q, gripper, dq)
        self._settle(gripper)
        self.preview_tcp = None

    def _perturbation(self, n: int) -> np.ndarray:
        """(n, 7) joint offsets for a segment of n steps: sin^2 from zero back to zero, a random
        direction of `perturbation` rad standard deviation per joint (zero when off)."""
        if self.cfg.perturbation <= 0 or n < 2:
            return np.zeros((n, 7))
        s = np.arange(1, n + 1) / n
        return np.sin(np.pi * s)[:, None] ** 2 * self._perturb_rng.normal(0.0, self.cfg.perturbation, 7)

    def _step(self, q: np.ndarray, gripper: float, offset: np.ndarray | None = None) -> None:
        """Send q (+ the perturbation's offset, within the joint range) for one control step."""
        self.intended_q = np.array(q, dtype=float)
        sent = q if offset is None else np.clip(q + offset, FRANKA_LIMITS.q_min, FRANKA_LIMITS.q_max)
        self.env.step(np.concatenate([sent, [gripper]]))
        if self.on_step is not None:
            self.on_step()

    def _settle(self, gripper: float, max_time: float = 1.0) -> None:
        """Hold the last target until the arm has caught up (or max_time [s] passed)."""
        target = self.env.commanded_q
        for _ in range(int(max_time / self.env.config.control_dt)):
            if np.max(np.abs(self.env.q - target)) < self.cfg.settle_tolerance:
                break
            self._step(target, gripper)

    def hold(self, gripper: float, duration: float) -> None:
        """Keep the arm still and command the gripper for `duration` [s]."""
        target = self.env.commanded_q
        for _ in range(int(round(duration / self.env.config.control_dt))):
            self._step(target, gripper)


def direct_reach(tcp: np.ndarray, grasp_xyz: np.ndarray) -> str | None:
    """None if a TCP at `tcp` (3,) may come straight onto `grasp_xyz` (3,): within the cone of
    DIRECT_CONE above it, or within DIRECT_NUDGE of it horizontally; else where it is, in words."""
    d = np.asarray(tcp, float) - np.asarray(grasp_xyz, float)
    side = float(np.hypot(d[0], d[1]))
    if d[2] >= DIRECT_CONE * side or side <= DIRECT_NUDGE:
        return None
    return f"TCP {d[2] * 100:.1f} cm above the grasp point and {side * 100:.1f} cm off it"


def _path_length(path: np.ndarray) -> float:
    """Joint-space length [rad] of a path (k, 7)."""
    return float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))


def _max_speed(points: np.ndarray, dt: float) -> float:
    """Largest speed [m/s] along points (N, 3) sampled every dt [s]."""
    if len(points) < 2:
        return 0.0
    return float(np.max(np.linalg.norm(np.diff(points, axis=0), axis=1)) / dt)

