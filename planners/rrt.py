"""RRT-Connect compiled (numba) on the batched certificates, with coal's verdicts.

`plan_in_world(world, query, start, goal)` plans a joint path in a `CollisionWorld`: with an OMPL
planner (`PlannerConfig.planner`, the default RRTConnect) through `plan_joint_path` and the
world's batched motion checks, or with `COMPILED` ("BatchRRTConnect"), RRT-Connect written out
here and compiled, which checks its states in the compiled kernel of `planners.batch`:

- A state whose every unit (a moving geometry against the obstacles, a self pair) clears its
  margin by the spheres' lower bound is free, and so is every state of a straight joint motion
  near it that moves each unit less than its slack (the lever arms), on either side: a motion is
  checked at `resolution` [rad] a joint, like OMPL's discrete motion validator, its end state
  first, then in bisection order (a collision is met early), a certificate deciding the run of
  states around it in one step.
- A state the certificate leaves open is asked of coal (`CollisionWorld.refuser`, about the pairs
  its spheres do not clear only, `planners.batch._open_pairs`), from inside the compiled loop: the
  verdicts are coal's, state for state, as `is_valid` gives them.

The search is OMPL's RRT-Connect (range `RANGE` of the joint box's diagonal, one step towards a
uniform sample, then the other tree greedily towards the new state, the trees swapped), started
again from nothing with the next seed after `RESTART_CHECKS` checks; the path is then shortened
(the first state joined to the furthest it sees, and so on; then `SHORTCUTS` random shortcuts
between points on the path). Seeded: the same seed, world and query give the same path.
The dense re-check and the timing are the caller's (`planners.moveit.plan_problem`). Octrees are
not in the compiled bounds: a world with a point cloud plans with OMPL.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from pathlib import Path

import numba
import numpy as np

from planners.batch import _left_to_coal, _scratch, _slack_state
from planners.collision import CollisionQuery, CollisionWorld
from planners.errors import ConfigError
from planners.jit_cache import drop_stale
from planners.ompl_planner import COMPILED, PlannerConfig, PlanResult, plan_joint_path, planning_ends
from planners.path import CHECK_RESOLUTION, check_path
from robots.limits import FRANKA_LIMITS, JointLimits

#: batch's, bounds' and kinematics' kernels are compiled into this module's: its cache goes when they change
drop_stale(__file__, [Path(__file__).with_name(n) for n in ("batch.py", "bounds.py", "kinematics.py")])

#: The longest step a tree takes, a fraction of the joint box's diagonal (OMPL's default is 0.2; a
#: shorter step threads narrow passages: MBM's bookshelves take 10-100x fewer checks at 0.05)
RANGE = 0.05
#: The random shortcuts tried on a solution (after the greedy pass)
SHORTCUTS = 8
#: The state checks one search may take before it starts again from nothing with the next seed (the
#: checks RRT-Connect needs on one problem vary over seeds by 10-100x: a new search is likelier to end
#: soon than one that has run long; MBM's bookshelves)
RESTART_CHECKS = 200_000
#: The seed of attempt a: seed + RESTART_SEED * a
RESTART_SEED = 1_000_003

_TRAPPED, _ADVANCED, _REACHED = 0, 1, 2

#: Coal's verdict on the states a certificate leaves open, `refuses(q (7,), open pairs (P,) int)`
#: (`CollisionWorld.refuser`), while a compiled search or check runs (`_calling_coal`)
_EXACT: list = [None]
#: The signal (SIGINT, SIGTERM) received while compiled code ran, None when none
_RECEIVED: list = [None]


class _Interrupted(BaseException):
    """Raised by a callback of compiled code (`_exact`, `_now`) once a signal was received: it
    leaves the compiled call cleanly, and `_calling_coal` hands the signal on."""


def _exact(q: np.ndarray, pairs: np.ndarray) -> bool:
    if _RECEIVED[0] is not None:
        raise _Interrupted
    return _EXACT[0](q, pairs)


def _now() -> float:
    if _RECEIVED[0] is not None:
        raise _Interrupted
    return time.perf_counter()


@contextlib.contextmanager
def _calling_coal(refuses):
    """Compiled code that calls back into Python (numba's objmode: coal's verdicts, the clock)
    runs inside this: `refuses` as the callback, and SIGINT / SIGTERM held by a handler that only
    records them (an exception a signal handler raises inside objmode's glue comes out as a
    TypeError: Ctrl-C would not interrupt but crash). The next callback leaves the compiled call;
    then the signal's own handler runs (KeyboardInterrupt for SIGINT)."""
    main = threading.current_thread() is threading.main_thread()
    held = [n for n in (signal.SIGINT, signal.SIGTERM) if main and signal.getsignal(n) != signal.SIG_IGN]
    handlers = {n: signal.signal(n, lambda num, frame: _RECEIVED.__setitem__(0, num)) for n in held}
    before, _EXACT[0], _RECEIVED[0] = _EXACT[0], refuses, None
    cut = False
    try:
        yield
    except _Interrupted:
        cut = True
    finally:
        _EXACT[0], received, _RECEIVED[0] = before, _RECEIVED[0], None
        for n, h in handlers.items():
            signal.signal(n, h)
    if received is not None:
        handler = handlers[received]
        if callable(handler):
            handler(received, None)
        elif handler == signal.SIG_DFL:
            os.kill(os.getpid(), received)
    if cut:  # the handler let it go on, but the compiled call was left half way
        raise KeyboardInterrupt


@numba.njit(cache=True)
def _work(args, lever, proof):  # pragma: no cover - compiled
    """`_motion_free`'s work arrays: the kernel's scratch, a state's slacks, a state, each unit's
    motion a step, the pairs left to coal (`_open_pairs`; args[17]: the units' pairs), and the
    arrays that prove a collision (`BatchModel.proof_args`)."""
    return (_scratch(args[0], args[2], args[6], args[9]), np.empty(lever.shape[0]), np.empty(7),
            np.empty(lever.shape[0]), np.empty(args[17].size, np.int64), proof)


@numba.njit(cache=True)
def _motion_free(a, b, resolution, args, lever, work, counter):  # pragma: no cover - compiled
    """Whether the states a + (b - a) * k / n, k = 1..n (n: b - a cut at `resolution` a joint) are
    free. The end state first (a motion towards a sample most often fails there), then the rest
    in bisection order (the middle of each run still open, breadth first: a collision is met
    early); a certified state decides the states on both sides of it that its slack covers; an
    uncertified one is refused when it collides for certain, else coal decides the pairs left
    open (`_left_to_coal`)."""
    scratch, out, q, step, pairs, proof = work
    far = 0.0
    for j in range(a.shape[0]):
        far = max(far, abs(b[j] - a[j]))
    n = max(1, int(np.ceil(far / resolution)))
    for u in range(lever.shape[0]):  # the most a unit moves from one state to the next
        step[u] = 0.0
        for j in range(a.shape[0]):
            step[u] += abs(b[j] - a[j]) / n * lever[u, j]
    # the runs of states still open, first in first out (at most n of them at once: they are disjoint)
    run_lo, run_hi = np.empty(n + 1, np.int64), np.empty(n + 1, np.int64)
    head, size = 0, 1
    run_lo[0], run_hi[0] = n, n
    while size:
        lo, hi = run_lo[head], run_hi[head]
        head, size = (head + 1) % (n + 1), size - 1
        k = (lo + hi + 1) // 2
        for j in range(a.shape[0]):
            q[j] = a[j] + (b[j] - a[j]) * (k / n)
        counter[0] += 1
        _slack_state(q, *args, scratch, out)
        cover, certified = n, True
        for u in range(out.shape[0]):
            if out[u] <= 0:
                certified = False
                break
            if step[u] > 0:
                c = int(out[u] / step[u])  # the states k - c..k + c move this unit less than its slack
                if c * step[u] >= out[u]:
                    c -= 1
                cover = min(cover, c)
        if not certified:
            n_open = _left_to_coal(q, out, args, proof, scratch, pairs)
            if n_open < 0:
                return False
            if n_open:  # none: the meshes' hulls clear what their spheres did not
                open_pairs = pairs[:n_open]
                with numba.objmode(bad="boolean"):
                    bad = _exact(q, open_pairs)
                if bad:
                    return False
            cover = 0
        if lo == n:  # the end state (the first run): then the states before it that it does not cover
            lo = 1
        if k - cover - 1 >= lo:
            run_lo[(head + size) % (n + 1)], run_hi[(head + size) % (n + 1)] = lo, k - cover - 1
            size += 1
        if k + cover + 1 <= hi:
            run_lo[(head + size) % (n + 1)], run_hi[(head + size) % (n + 1)] = k + cover + 1, hi
            size += 1
    return True


@numba.njit(cache=True)
def _edges_free(path, resolution, args, lever, proof, checked):  # pragma: no cover - compiled
    """Which edges path[k] -> path[k + 1] of the path (k, 7) are free at `resolution`
    (`_motion_free`), those `checked` (k - 1,) already taken as free: (free (k - 1,), checks)."""
    work, counter = _work(args, lever, proof), np.zeros(1, np.int64)
    free = np.ones(path.shape[0] - 1, np.bool_)
    for k in range(path.shape[0] - 1):
        if not checked[k]:
            free[k] = _motion_free(path[k], path[k + 1], resolution, args, lever, work, counter)
    return free, counter[0]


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
def _rrt_connect(start, goal, lo, hi, max_range, resolution, max_checks, deadline, seed, args, lever, proof
                 ):  # pragma: no cover - compiled
    """RRT-Connect from start to goal in the box [lo, hi]: (path (k, 7) or (0, 7), checks)."""
    np.random.seed(seed)
    work = _work(args, lever, proof)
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
def _shorten(path, checked, tries, resolution, seed, args, lever, proof):  # pragma: no cover - compiled
    """The path shortened: each kept state joined to the furthest later state it sees, then
    `tries` random shortcuts between two points on the path, kept when free (and the pieces of
    the two segments they cut, checked at their own states). Motions checked at `resolution`;
    `checked` (k - 1,): which of the path's edges were checked at it. (path, checked, checks):
    an edge of the result is checked when it was or when it is new."""
    np.random.seed(seed)
    work = _work(args, lever, proof)
    counter = np.zeros(1, np.int64)
    keep, known, i = [0], [True], 0
    while i < path.shape[0] - 1:
        j = path.shape[0] - 1
        while j > i + 1 and not _motion_free(path[i], path[j], resolution, args, lever, work, counter):
            j -= 1
        keep.append(j)
        known.append(j > i + 1 or checked[i])
        i = j
    out, flags = np.empty((len(keep), 7)), np.empty(len(keep) - 1, np.bool_)
    for k in range(len(keep)):
        out[k] = path[keep[k]]
        if k:
            flags[k - 1] = known[k]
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
        shorter_flags = np.ones(shorter.shape[0] - 1, np.bool_)
        shorter_flags[:ku] = flags[:ku]
        shorter_flags[ku + 3:] = flags[kv + 1:]
        out, flags = shorter, shorter_flags
    return out, flags, counter[0]


def edges_free(world: CollisionWorld, query: CollisionQuery, path: np.ndarray,
               resolution: float = CHECK_RESOLUTION) -> bool:
    """Whether every state of the path (k, 7) cut at `resolution` a joint is free: each edge checked
    compiled, in bisection order (`_motion_free`; the verdicts coal's), so a blocked edge is found
    after a few states. `check_path` names the first invalid state; this only says whether there
    is one. Among primitives (a world with an octree: `check_path`)."""
    path = np.ascontiguousarray(np.atleast_2d(np.asarray(path, float)))
    batch, arrays = world._batch_model(query)
    if batch.obstacles.trees:
        return bool(check_path(world, path, query, resolution=resolution, clearance_every=0).ok)
    if not world.is_valid(path[0], query):
        return False
    args, lever = batch.kernel_args(*arrays)
    if not len(lever) or len(path) < 2:
        return True
    with _calling_coal(world.refuser(query)):
        return bool(_edges_free(path, resolution, args, lever, batch.proof_args(*arrays),
                                np.zeros(len(path) - 1, np.bool_))[0].all())


def plan_in_world(world: CollisionWorld, query: CollisionQuery, start: np.ndarray, goal: np.ndarray, *,
                  config: PlannerConfig = PlannerConfig(), seed: int = 0, limits: JointLimits = FRANKA_LIMITS
                  ) -> PlanResult:
    """A collision-free joint path from start (7,) to goal (7,) in `world` under `query`, with
    config.planner: `COMPILED` here, an OMPL planner through `plan_joint_path` with the world's
    batched motion checks. The same statuses and checks budget either way. `COMPILED` searches at
    config.resolution, then shortens the path at the dense re-check's resolution
    (`CHECK_RESOLUTION` where finer) and checks the search's edges left in it there: an edge that
    grazes an obstacle between the states the search checked is planned again at that resolution
    (and the path shortened again), so the path passes the re-check."""
    if config.planner != COMPILED:
        return plan_joint_path(start, goal, lambda q: world.is_valid(q, query), config=config, seed=seed,
                               limits=limits, motion_valid=lambda a, b, n: world.motion_valid(a, b, n, query))
    t0 = time.perf_counter()
    start, goal, lo, hi, bad_end = planning_ends(start, goal, lambda q: world.is_valid(q, query), config, limits)
    if bad_end:
        return PlanResult(None, bad_end, time.perf_counter() - t0, 1 if bad_end == "invalid_start" else 2)
    batch, arrays = world._batch_model(query)
    if batch.obstacles.trees:
        raise ConfigError(f"{COMPILED} plans among primitives; a world with an octree plans with an OMPL planner")
    args, lever = batch.kernel_args(*arrays)
    proof = batch.proof_args(*arrays)
    if not len(lever):  # nothing under check
        return PlanResult(np.stack([start, goal]), "exact", time.perf_counter() - t0, 2)
    max_range, fine = RANGE * float(np.linalg.norm(hi - lo)), min(config.resolution, CHECK_RESOLUTION)
    # compiled (once a process, a no-op after) before the deadline is set: the search's time is its own
    _rrt_connect(start, goal, lo, hi, max_range, fine, 0, 0.0, 0, args, lever, proof)
    deadline, checks = time.perf_counter() + config.timeout, 0

    def connect(a: np.ndarray, b: np.ndarray, resolution: float, seed: int) -> np.ndarray:
        """RRT-Connect from a to b, started again with the next seed every RESTART_CHECKS checks."""
        nonlocal checks
        path, attempt = np.empty((0, 7)), 0
        while not len(path) and checks < config.max_checks and time.perf_counter() < deadline:
            path, more = _rrt_connect(a, b, lo, hi, max_range, resolution,
                                      min(RESTART_CHECKS, config.max_checks - checks), deadline,
                                      (seed + RESTART_SEED * attempt) % (2**31), args, lever, proof)
            checks, attempt = checks + int(more), attempt + 1
        return path

    def shorten(path: np.ndarray, checked: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`_shorten` at the re-check's resolution: the path and which of its edges are checked there."""
        nonlocal checks
        path, checked, more = _shorten(np.ascontiguousarray(path), checked, SHORTCUTS, fine, int(seed) % (2**31),
                                       args, lever, proof)
        checks += more
        return path, checked

    with _calling_coal(world.refuser(query)):
        path = connect(start, goal, config.resolution, int(seed))
        if len(path):  # the search checked its motions at config.resolution; its shortcuts, at the re-check's
            checked = np.full(len(path) - 1, fine >= config.resolution)
            if config.simplify != "none":
                path, checked = shorten(path, checked)
            if not checked.all():  # the search's edges left, at the re-check's resolution: one that grazes
                free, more = _edges_free(path, fine, args, lever, proof, checked)  # between the states the search
                checks += int(more)  # checked is planned again there
                pieces = [path[:1]]
                for k in range(len(path) - 1):
                    piece = path[k: k + 2] if free[k] else connect(path[k], path[k + 1], fine, int(seed) + k + 1)
                    if not len(piece):
                        path = piece
                        break
                    pieces.append(piece[1:])
                else:
                    path = np.vstack(pieces)
                    if config.simplify != "none" and not free.all():  # the pieces planned again, shortened
                        path = shorten(path, np.ones(len(path) - 1, np.bool_))[0]
        if not len(path):
            return PlanResult(None, "no_solution", time.perf_counter() - t0, int(checks) + 2)
    path[0], path[-1] = start, goal
    return PlanResult(path, "exact", time.perf_counter() - t0, int(checks) + 2)
