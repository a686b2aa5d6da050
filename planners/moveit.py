"""MoveIt planning scenes and motion-plan requests as the project's collision world and query.

`load_scene(path)` reads a MoveIt planning-scene YAML (`moveit_msgs/PlanningScene`):
`world.collision_objects` with box, sphere and cylinder primitives and their poses (each
object's `pose`, when given, composed with its `primitive_poses`), the allowed collision matrix
(`allowed_collision_matrix.entry_names` / `entry_values`) and the robot state's joints.
`load_request(path)` reads a `moveit_msgs/MotionPlanRequest` YAML: the start joint state and
the first goal's joint constraints. Poses are lists (`position: [x, y, z]`, `orientation:
[x, y, z, w]`) or mappings (`{x: .., y: .., z: ..}`); primitive types are names or MoveIt's
numbers (1 box, 2 sphere, 3 cylinder). Everything else the format allows and the project does not
(meshes, planes, cones, octomaps, attached objects, pose or orientation goals, other frames)
is refused with a one-line `SceneError` naming what is supported.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import yaml

from planners.collision import CollisionQuery, CollisionWorld
from planners.errors import ConfigError
from planners.ompl_planner import COMPILED, PlannerConfig
from planners.path import CHECK_RESOLUTION, PathCheck, check_path
from planners.rrt import edges_free, plan_in_world
from planners.shapes import Shape
from planners.timing import (JointTrajectory, LimitCheck, TimingConfig, check_limits, jerk_limited_segment,
                             on_the_path, parameterize_path)
from robots.limits import FINGER_JOINT_NAMES, FINGER_MAX, JOINT_NAMES
from robots.pinocchio_panda import PinocchioPanda, load_pinocchio_panda

#: MoveIt's SolidPrimitive numbers
PRIMITIVE_TYPES = {1: "box", 2: "sphere", 3: "cylinder", 4: "cone"}
SUPPORTED = "box, sphere and cylinder primitives"


class SceneError(ConfigError):
    """A MoveIt scene or request the project cannot read (the message names what it supports)."""


@dataclass(frozen=True)
class PlanningScene:
    """shapes: the collision objects' primitives in the planning frame; allowed: the pairs of
    names (robot links, object ids) the ACM lets touch, each sorted; q (7,) and fingers [m, each]
    of the scene's robot state (None where it gives none)."""

    name: str
    shapes: tuple[Shape, ...]
    allowed: frozenset[tuple[str, str]]
    q: np.ndarray | None
    fingers: float | None


@dataclass(frozen=True)
class MotionRequest:
    """start (7,) and goal (7,) [rad] of the arm, the fingers [m, each] at the start, the group."""

    name: str
    start: np.ndarray
    goal: np.ndarray
    fingers: float | None
    group: str


def _read(path: Path) -> dict:
    try:
        doc = yaml.safe_load(Path(path).read_text())
    except OSError as exc:
        raise SceneError(f"{path}: cannot be read ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise SceneError(f"{path}: not YAML ({' '.join(str(exc).split())[:120]})") from None
    if not isinstance(doc, dict):
        raise SceneError(f"{path}: a MoveIt message must be a YAML mapping, got {type(doc).__name__}")
    return doc


def _vector(value: Any, keys: str, where: str) -> np.ndarray:
    if isinstance(value, dict):
        try:
            value = [value[k] for k in keys]
        except KeyError as exc:
            raise SceneError(f"{where}: needs {', '.join(keys)}; {exc.args[0]} is missing") from None
    try:
        out = np.asarray(value, float)
    except (TypeError, ValueError):
        raise SceneError(f"{where}: needs {len(keys)} numbers ({', '.join(keys)}), got {value!r}") from None
    if out.shape != (len(keys),) or not np.all(np.isfinite(out)):
        raise SceneError(f"{where}: needs {len(keys)} finite numbers ({', '.join(keys)}), got {value!r}")
    return out


def _pose(value: Any, where: str) -> np.ndarray:
    """A MoveIt pose as T (4, 4)."""
    if value is None:
        return np.eye(4)
    if not isinstance(value, dict):
        raise SceneError(f"{where}: a pose is a mapping of position and orientation, got {value!r}")
    p = _vector(value.get("position", [0, 0, 0]), "xyz", f"{where}.position")
    x, y, z, w = _vector(value.get("orientation", [0, 0, 0, 1]), "xyzw", f"{where}.orientation")
    if np.sqrt(x * x + y * y + z * z + w * w) < 1e-9:
        raise SceneError(f"{where}.orientation: a quaternion must not be zero")
    T = np.eye(4)
    T[:3, :3] = pin.Quaternion(w, x, y, z).normalized().toRotationMatrix()
    T[:3, 3] = p
    return T


def _primitive(name: str, prim: Any, T: np.ndarray, where: str) -> Shape:
    if not isinstance(prim, dict):
        raise SceneError(f"{where}: a primitive is a mapping of type and dimensions, got {prim!r}")
    kind = prim.get("type")
    kind = PRIMITIVE_TYPES.get(kind, kind) if isinstance(kind, int) else str(kind).lower()
    dims = np.asarray(prim.get("dimensions", []), float).ravel()
    need = {"box": 3, "sphere": 1, "cylinder": 2}
    if kind not in need:
        raise SceneError(f"{where}: primitive type {prim.get('type')!r} is not supported; supported: {SUPPORTED}")
    if len(dims) < need[kind] or not np.all(np.isfinite(dims)) or np.any(dims[:need[kind]] <= 0):
        raise SceneError(f"{where}: a {kind} needs {need[kind]} positive dimensions, got {prim.get('dimensions')!r}")
    if kind == "box":
        return Shape(name, "box", tuple(dims[:3] / 2), T)
    if kind == "sphere":
        return Shape(name, "sphere", (dims[0],), T)
    return Shape(name, "cylinder", (dims[1], dims[0] / 2), T)  # MoveIt: [height, radius]


def _objects(world: Any, source: str) -> list[Shape]:
    if world is None:
        return []
    if not isinstance(world, dict):
        raise SceneError(f"{source}: world must be a mapping, got {world!r}")
    if world.get("octomap"):
        raise SceneError(f"{source}: world.octomap is not supported; supported: {SUPPORTED} in world.collision_objects")
    shapes: list[Shape] = []
    for i, obj in enumerate(world.get("collision_objects") or []):
        where = f"{source}: world.collision_objects[{i}]"
        if not isinstance(obj, dict) or not obj.get("id"):
            raise SceneError(f"{where}: a collision object needs an id")
        name = str(obj["id"])
        where = f"{where} ({name})"
        frame = (obj.get("header") or {}).get("frame_id", "")
        if frame not in ("", "world", "panda_link0", "/world"):
            raise SceneError(f"{where}: frame {frame!r} is not supported; supported: the planning frame "
                             "(world or panda_link0)")
        if obj.get("operation", 0) not in (0, "ADD", "add"):
            raise SceneError(f"{where}: operation {obj['operation']!r} is not supported; supported: ADD (0)")
        for unsupported in ("meshes", "planes", "subframe_names"):
            if obj.get(unsupported):
                raise SceneError(f"{where}: {unsupported} are not supported; supported: {SUPPORTED}")
        prims, poses = obj.get("primitives") or [], obj.get("primitive_poses") or []
        if len(prims) != len(poses):
            raise SceneError(f"{where}: {len(prims)} primitives but {len(poses)} primitive_poses")
        base = _pose(obj.get("pose"), f"{where}.pose")
        for k, (prim, pose) in enumerate(zip(prims, poses)):
            shapes.append(_primitive(name, prim, base @ _pose(pose, f"{where}.primitive_poses[{k}]"),
                                     f"{where}.primitives[{k}]"))
    return shapes


def _joints(state: Any, where: str) -> tuple[np.ndarray | None, float | None]:
    js = (state or {}).get("joint_state") or {}
    names, pos = list(js.get("name") or []), list(js.get("position") or [])
    if len(names) != len(pos):
        raise SceneError(f"{where}.joint_state: {len(names)} names but {len(pos)} positions")
    by = dict(zip(names, pos))
    if not by:
        return None, None
    missing = [n for n in JOINT_NAMES if n not in by]
    if missing:
        raise SceneError(f"{where}.joint_state: the Panda's joints {', '.join(missing)} are missing")
    q = np.array([float(by[n]) for n in JOINT_NAMES])
    fingers = [float(by[n]) for n in FINGER_JOINT_NAMES if n in by]
    return q, (float(np.mean(fingers)) if fingers else None)


def load_scene(path: Path | str) -> PlanningScene:
    path = Path(path)
    doc = _read(path)
    shapes = _objects(doc.get("world"), path.name)
    if (doc.get("robot_state") or {}).get("attached_collision_objects"):
        raise SceneError(f"{path.name}: robot_state.attached_collision_objects are not supported; supported: "
                         f"{SUPPORTED} in world.collision_objects")
    acm = doc.get("allowed_collision_matrix") or {}
    names, values = list(acm.get("entry_names") or []), list(acm.get("entry_values") or [])
    if len(values) != len(names) or any(len(row) != len(names) for row in values):
        raise SceneError(f"{path.name}: allowed_collision_matrix.entry_values must be {len(names)} rows of "
                         f"{len(names)} booleans")
    allowed = frozenset(tuple(sorted((a, b))) for i, a in enumerate(names) for j, b in enumerate(names)
                        if i < j and bool(values[i][j]) and bool(values[j][i]))
    q, fingers = _joints(doc.get("robot_state"), f"{path.name}: robot_state")
    return PlanningScene(path.stem, tuple(shapes), allowed, q, fingers)


def load_request(path: Path | str) -> MotionRequest:
    path = Path(path)
    doc = _read(path)
    start, fingers = _joints(doc.get("start_state"), f"{path.name}: start_state")
    if start is None:
        raise SceneError(f"{path.name}: start_state.joint_state is needed (the seven Panda joints)")
    goals = doc.get("goal_constraints") or []
    if not goals:
        raise SceneError(f"{path.name}: goal_constraints is empty; supported: one goal of joint constraints")
    goal = goals[0] or {}
    for kind in ("position_constraints", "orientation_constraints", "visibility_constraints"):
        if goal.get(kind):
            raise SceneError(f"{path.name}: {kind} goals are not supported; supported: joint_constraints")
    by = {c.get("joint_name"): c.get("position") for c in goal.get("joint_constraints") or []}
    missing = [n for n in JOINT_NAMES if n not in by]
    if missing:
        raise SceneError(f"{path.name}: goal joint_constraints lack {', '.join(missing)}")
    goal_q = _vector([by[n] for n in JOINT_NAMES], "1234567", f"{path.name}: goal joint_constraints")
    return MotionRequest(path.stem, start, goal_q, fingers, str(doc.get("group_name", "panda_arm")))


# ---- one problem, planned with the project's stack ----------------------------------------------
#: The check budget of a MoveIt problem (about 10 s of the compiled planner's states; OMPL's
#: default 400k stopped 7 of MBM's 100 bookshelf problems short of a solution)
MOVEIT_CHECKS = 2_000_000


@dataclass(frozen=True)
class ProblemPlan:
    """status: exact | invalid_start | invalid_goal | no_solution; path (k, 7) planned, trajectory
    its timed run (None unless exact), how ("straight joint line" or the planner's), plan_s (the
    path) and total_s (path, timing and the dense re-check) [s], recheck: the trajectory re-checked
    at 0.005 rad, limits: against the Franka limits, colliding: the pairs at an invalid end."""

    status: str
    path: np.ndarray | None
    trajectory: JointTrajectory | None
    how: str
    plan_s: float
    total_s: float
    recheck: PathCheck | None
    limits: LimitCheck | None
    colliding: tuple[tuple[str, str], ...]

    @property
    def ok(self) -> bool:
        return self.status == "exact" and self.recheck.ok and self.limits.ok


def problem_world(scene: PlanningScene, fingers: float | None, panda: PinocchioPanda | None = None, *,
                  geometry: str = "mesh") -> tuple[CollisionWorld, CollisionQuery]:
    """(CollisionWorld, CollisionQuery) of a MoveIt problem: the scene's primitives, no support
    surface, no margin (MoveIt keeps none), the ACM's pairs unchecked; the fingers at `fingers`
    [m, each] within the Panda's travel (the model's, not a command: wider is held at FINGER_MAX).
    `panda` is reused when its fingers are at that opening and its geometry is `geometry`: "mesh"
    (the link meshes MoveIt and the simulator use; MotionBenchMaker's problems were made with
    them) or "capsule" (the project's own, coarser model)."""
    opening = FINGER_MAX if fingers is None else float(np.clip(fingers, 0.0, FINGER_MAX))
    if panda is None or abs(panda.finger_opening - opening) > 1e-9 or panda.geometry != geometry:
        panda = load_pinocchio_panda(geometry=geometry, finger_opening=opening)
    world = CollisionWorld(panda, support=None)
    world.set_obstacles(scene.shapes)
    return world, CollisionQuery(margin=0.0, allowed=scene.allowed)


def plan_problem(world: CollisionWorld, query: CollisionQuery, request: MotionRequest, *, dt: float = 0.02,
                 seed: int = 0, config: PlannerConfig | None = None, clearance: bool = True) -> ProblemPlan:
    """Plan `request` in `world` as the planner expert plans a segment: the straight joint line
    when its dense check is free (timed by Ruckig on the line), else `plan_in_world` (by default
    the compiled RRT-Connect; TOPP-RA, or exact straight segments where the spline strays or
    passes a joint's stop); then the trajectory re-checked at 0.005 rad and against the Franka
    limits (a trajectory the re-check refuses is planned again with the motions checked at 0.005
    rad, then with the next seed too). The planner may use the whole joint range by default (no
    inset: MoveIt plans to the URDF's limits) with a budget of MOVEIT_CHECKS state checks.
    clearance=False leaves the re-check's clearance out (nan; two distance queries, about 4 ms
    with the link meshes)."""
    # MoveIt's goals may lie at the joints' stops; narrow passages (MBM's bookshelves) take more checks
    config = config or PlannerConfig(COMPILED, limit_inset=0.0, max_checks=MOVEIT_CHECKS)
    every = None if clearance else 0  # the re-check's clearance at the two ends (a distance query each), or none
    limits = TimingConfig().limits()
    t0 = time.perf_counter()
    for end, status in ((request.start, "invalid_start"), (request.goal, "invalid_goal")):
        if not world.is_valid(end, query):
            return ProblemPlan(status, None, None, "", 0.0, time.perf_counter() - t0, None, None,
                               world.check(end, query, clearance=False).pairs)
    line = np.stack([request.start, request.goal])
    if edges_free(world, query, line):
        path, how = line, "straight joint line"
        plan_s = time.perf_counter() - t0
        traj = jerk_limited_segment(request.start, request.goal, dt=dt, limits=limits)
        recheck = check_path(world, traj.q, query, clearance_every=every)
    else:
        # the planner checks its motions every `resolution`; where the dense re-check finds something
        # between two of those states, the problem is planned again at the re-check's resolution, and
        # once more with the next seed (a path that grazes an obstacle between the states both
        # resolutions check; another search rarely does)
        fine = replace(config, resolution=min(config.resolution, CHECK_RESOLUTION))
        for cfg, s in ((config, seed), (fine, seed), (fine, seed + 1)):
            res = plan_in_world(world, query, request.start, request.goal, config=cfg, seed=s)
            plan_s = time.perf_counter() - t0
            if not res.ok:
                return ProblemPlan(res.status, None, None, cfg.planner, plan_s, time.perf_counter() - t0, None,
                                   None, ())
            path, how = res.path, f"{cfg.planner}: {len(res.path)} waypoints at {cfg.resolution} rad"
            spline = parameterize_path(path, dt=dt, limits=limits)
            if spline is not None and not check_limits(spline.q, dt).ok:  # a spline past a stop the path
                spline = None  # touches (or none found): the straight segments
            traj, recheck = on_the_path(world, path, query, spline, dt=dt, limits=limits, clearance_every=every)
            if recheck is None:  # the straight segments, not checked yet
                recheck = check_path(world, traj.q, query, clearance_every=every)
            if recheck.ok:
                break
    total = time.perf_counter() - t0
    return ProblemPlan("exact", path, traj, how, plan_s, total, recheck, check_limits(traj.q, dt), ())
