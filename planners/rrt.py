"""RRT-Connect compiled (numba) on the batched certificates, with coal's verdicts.

`plan_in_world(world, query, start, goal)` plans a joint path in a `CollisionWorld`: with an OMPL
planner (`PlannerConfig.planner`, the default RRTConnect) through `plan_joint_path` and the
world's batched motion checks, or with `COMPILED` ("BatchRRTConnect"), RRT-Connect written out
here and compiled, which checks its states in the compiled kernel of `planners.batch`:

- A state whose every unit (a moving geometry against the obstacles, a self pair) clears its
  margin by the spheres' lower bound is free, and so is every state of a straight joint motion
  from it that moves each unit less than its slack (the lever arms): a motion is checked at
  `resolution` [rad] a joint, like OMPL's discrete motion validator, but a certificate decides
  the run of states it covers in one step.
- A state the certificate leaves open is asked of coal (`CollisionWorld.refuser`, about the open
  units' pairs only), from inside the compiled loop: the verdicts are coal's, state for state,
  as `is_valid` gives them.

The search is OMPL's RRT-Connect (range 0.2 of the joint box's diagonal, one step towards a
uniform sample, then the other tree greedily towards the new state, the trees swapped); the path
is then shortened (the first state joined to the furthest it sees, and so on; then random
shortcuts between points on the path). Seeded: the same seed, world and query give the same path.
The dense re-check and the timing are the caller's (`planners.moveit.plan_problem`). Octrees are
not in the compiled bounds: a world with a point cloud plans with OMPL.
"""

from __future__ import annotations

import time

import numba
import numpy as np

from planners.batch import _scratch, _slack_state
from planners.collision import CollisionQuery, CollisionWorld
from planners.errors import ConfigError
from planners.ompl_planner import COMPILED, PlannerConfig, PlanResult, plan_joint_path, planning_ends
from robots.limits import FRANKA_LIMITS, JointLimits

#: The random shortcuts tried on a solution (after the greedy pass)
SHORTCUTS = 64

_TRAPPED, _ADVANCED, _REACHED = 0, 1, 2

#: Coal's verdict on the states a certificate leaves open (`CollisionWorld.refuser`), while a plan runs
_EXACT: list = [None]


def _refused(q: np.ndarray, units: np.ndarray) -> bool:
    return _EXACT[0](q, units)


def _now() -> float:
    return time.perf_counter()


@numba.njit(cache=True)
def _work(args, lever):  # pragma: no cover - compiled
    """`_motion_free`'s work arrays: the kernel's scratch, a state's slacks, a state, each unit's motion a step."""
    return (_scratch(args[0], args[2], args[6], args[9]), np.empty(lever.shape[0]), np.empty(7),
            np.empty(lever.shape[0]))


@numba.njit(cache=True)
def _motion_free(a, b, resolution, args, lever, work, counter):  # pragma: no cover - compiled
    """Whether the states a + (b - a) * k / n, k = 1..n (n: b - a cut at `resolution` a joint) are
    free; a certified state decides the states after it that its slack covers."""
    scratch, out, q, step = work
    far = 0.0
    for j in range(a.shape[0]):
        far = max(far, abs(b[j] - a[j]))
    n = max(1, int(np.ceil(far / resolution)))
    for u in range(lever.shape[0]):  # the most a unit moves from one state to the next
        step[u] = 0.0
        for j in range(a.shape[0]):
            step[u] += abs(b[j] - a[j]) / n * lever[u, j]
    k = 1
    while k <= n:
        for j in range(a.shape[0]):
            q[j] = a[j] + (b[j] - a[j]) * (k / n)
        counter[0] += 1
        _slack_state(q, *args, scratch, out)
        skip, certified = n - k, True
        for u in range(out.shape[0]):
            if out[u] <= 0:
                certified = False
                break
            if step[u] > 0:
                c = int(out[u] / step[u])  # the states k + 1..k + c move this unit less than its slack
                if c * step[u] >= out[u]:
                    c -= 1
                skip = min(skip, c)
        if certified:
            k += skip + 1
            continue
        units = out <= 0
        with numba.objmode(bad="boolean"):
            bad = _refused(q, units)
        if bad:
            return False
        k += 1
    return True


@numba.njit(cache=True)
def _grow(nodes, parent, size, t, target, max_range, resolution, args, lever, work, counter,
          new):  # pragma: no cover - compiled
    """One step of tree t from its nearest node towards target (at most max_range, L2): the new
    node added when the motion there is free. _TRAPPED, _ADVANCED or _REACHED (the target added)."""
    best, near = np.inf, 0
    for i in range(size[t]):
        d = 0.0
        for j in range(7):
            d += (nodes[t, i, j] - target[j]) ** 2
        if d < best:
            best, near = d, i
    dist = np.sqrt(best)
    reached = dist <= max_range
    for j in range(7):
        new[j] = target[j] if reached else nodes[t, near, j] + (target[j] - nodes[t, near, j]) * (max_range / dist)
    if dist < 1e-12 or not _motion_free(nodes[t, near], new, resolution, args, lever, work, counter):
        return _TRAPPED
    nodes[t, size[t]] = new
    parent[t, size[t]] = near
    size[t] += 1
    return _REACHED if reached else _ADVANCED


@numba.njit(cache=True)
def _chain(nodes, parent, size, t):  # pragma: no cover - compiled
    """Tree t's newest node back to its root, (k, 7)."""
    idx = [size[t] - 1]
    while idx[-1] != 0:
        idx.append(parent[t, idx[-1]])
    out = np.empty((len(idx), 7))
    for i in range(len(idx)):
        out[i] = nodes[t, idx[i]]
    return out


@numba.njit(cache=True)
def _rrt_connect(start, goal, lo, hi, max_range, resolution, max_checks, deadline, seed, args, lever
                 ):  # pragma: no cover - compiled
    """RRT-Connect from start to goal in the box [lo, hi]: (path (k, 7) or (0, 7), checks)."""
    np.random.seed(seed)
    work = _work(args, lever)
    counter = np.zeros(1, np.int64)
    cap = 1024
    nodes, parent, size = np.empty((2, cap, 7)), np.zeros((2, cap), np.int64), np.ones(2, np.int64)
    nodes[0, 0], nodes[1, 0] = start, goal
    sample, new, added = np.empty(7), np.empty(7), np.empty(7)
    t, it = 0, 0
    while counter[0] < max_checks:
        it += 1
        if it % 64 == 0:
            with numba.objmode(now="float64"):
                now = _now()
            if now > deadline:
                break
        if size.max() + 2 >= cap:  # room for this step and the other tree's connection
            cap *= 2
            grown_nodes, grown_parent = np.empty((2, cap, 7)), np.zeros((2, cap), np.int64)
            grown_nodes[:, : cap // 2], grown_parent[:, : cap // 2] = nodes, parent
            nodes, parent = grown_nodes, grown_parent
        for j in range(7):
            sample[j] = lo[j] + (hi[j] - lo[j]) * np.random.random()
        if _grow(nodes, parent, size, t, sample, max_range, resolution, args, lever, work, counter,
                 new) != _TRAPPED:
            added[:] = nodes[t, size[t] - 1]
            other, status = 1 - t, _ADVANCED
            while status == _ADVANCED and counter[0] < max_checks and size[other] + 1 < cap:
                status = _grow(nodes, parent, size, other, added, max_range, resolution, args, lever, work,
                               counter, new)
            if status == _REACHED:  # both trees' newest nodes are `added`
                return np.vstack((_chain(nodes, parent, size, 0)[::-1], _chain(nodes, parent, size, 1)[1:])), \
                    counter[0]
        t = 1 - t
    return np.empty((0, 7)), counter[0]


@numba.njit(cache=True)
def _shorten(path, tries, resolution, seed, args, lever):  # pragma: no cover - compiled
    """The path shortened: each kept state joined to the furthest later state it sees, then
    `tries` random shortcuts between two points on the path, kept when free (and the pieces of
    the two segments they cut, checked at their own states). (path, checks)."""
    np.random.seed(seed)
    work = _work(args, lever)
    counter = np.zeros(1, np.int64)
    keep, i = [0], 0
    while i < path.shape[0] - 1:
        j = path.shape[0] - 1
        while j > i + 1 and not _motion_free(path[i], path[j], resolution, args, lever, work, counter):
            j -= 1
        keep.append(j)
        i = j
    out = np.empty((len(keep), 7))
    for k in range(len(keep)):
        out[k] = path[keep[k]]
    for _ in range(tries):
        if out.shape[0] < 3:
            break
        seg = np.empty(out.shape[0] - 1)
        for k in range(seg.shape[0]):
            seg[k] = np.sqrt(np.sum((out[k + 1] - out[k]) ** 2))
        s = np.cumsum(seg)
        u, v = np.random.random() * s[-1], np.random.random() * s[-1]
        if u > v:
            u, v = v, u
        ku, kv = np.searchsorted(s, u), np.searchsorted(s, v)  # the segments the points lie on
        if kv - ku < 1:
            continue
        pu = out[ku] + (out[ku + 1] - out[ku]) * ((u - (s[ku] - seg[ku])) / max(seg[ku], 1e-12))
        pv = out[kv] + (out[kv + 1] - out[kv]) * ((v - (s[kv] - seg[kv])) / max(seg[kv], 1e-12))
        # the pieces left of the two segments are checked too: their states are new ones
        if not (_motion_free(pu, pv, resolution, args, lever, work, counter)
                and _motion_free(out[ku], pu, resolution, args, lever, work, counter)
                and _motion_free(pv, out[kv + 1], resolution, args, lever, work, counter)):
            continue
        shorter = np.empty((ku + 1 + 2 + out.shape[0] - kv - 1, 7))
        shorter[: ku + 1] = out[: ku + 1]
        shorter[ku + 1], shorter[ku + 2] = pu, pv
        shorter[ku + 3:] = out[kv + 1:]
        out = shorter
    return out, counter[0]


def plan_in_world(world: CollisionWorld, query: CollisionQuery, start: np.ndarray, goal: np.ndarray, *,
                  config: PlannerConfig = PlannerConfig(), seed: int = 0, limits: JointLimits = FRANKA_LIMITS
                  ) -> PlanResult:
    """A collision-free joint path from start (7,) to goal (7,) in `world` under `query`, with
    config.planner: `COMPILED` here, an OMPL planner through `plan_joint_path` with the world's
    batched motion checks. The same statuses and checks budget either way."""
    if config.planner != COMPILED:
        return plan_joint_path(start, goal, lambda q: world.is_valid(q, query), config=config, seed=seed,
                               limits=limits, motion_valid=lambda a, b, n: world.motion_valid(a, b, n, query))
    t0 = time.perf_counter()
    start, goal, lo, hi, refused = planning_ends(start, goal, lambda q: world.is_valid(q, query), config, limits)
    if refused:
        return PlanResult(None, refused, time.perf_counter() - t0, 1 if refused == "invalid_start" else 2)
    batch, arrays = world._batch_model(query)
    if batch.obstacles.trees:
        raise ConfigError(f"{COMPILED} plans among primitives; a world with an octree plans with an OMPL planner")
    args, lever = batch.kernel_args(*arrays)
    if not len(lever):  # nothing under check
        return PlanResult(np.stack([start, goal]), "exact", time.perf_counter() - t0, 2)
    _EXACT[0] = world.refuser(query)
    try:
        path, checks = _rrt_connect(start, goal, lo, hi, 0.2 * float(np.linalg.norm(hi - lo)), config.resolution,
                                    config.max_checks, t0 + config.timeout, int(seed) % (2**31), args, lever)
        if not len(path):
            return PlanResult(None, "no_solution", time.perf_counter() - t0, int(checks) + 2)
        if config.simplify != "none":
            path, more = _shorten(np.ascontiguousarray(path), SHORTCUTS, config.resolution, int(seed) % (2**31),
                                  args, lever)
            checks += more
    finally:
        _EXACT[0] = None
    path[0], path[-1] = start, goal
    return PlanResult(path, "exact", time.perf_counter() - t0, int(checks) + 2)
