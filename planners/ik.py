"""Inverse kinematics as a sequence of small QPs (qpsolvers), with joint limits as bounds.

Build the problem (`IKProblem`), then solve it (`solve_ik`): each iteration solves

    min_dq  1/2 |J dq - e|^2_W + 1/2 damping |dq|^2 + 1/2 posture |dq - (q_posture - q)|^2
    s.t.    q_min + inset <= q + dq <= q_max - inset,   |dq| <= max_step

where e is the 6D pose error of the frame (world-aligned), J its Jacobian.
"""

from __future__ import annotations

import ctypes
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import NamedTuple

import daqp
import numba
import numpy as np
import pinocchio as pin
import qpsolvers
import scipy.sparse

from planners.jit_cache import drop_stale
from planners.kinematics import chain_arrays, joint_poses
from robots.description import TCP_FRAME
from robots.limits import FRANKA_LIMITS, PLANNING_INSET, JointLimits
from robots.pinocchio_panda import PinocchioPanda

#: kinematics' kernels are compiled into this module's: its cache goes when they change
drop_stale(__file__, [Path(__file__).with_name("kinematics.py")])

#: "compiled": the whole iteration in numba (`_ik_kernel`, the box QP by an exact active-set
#: method); "daqp", "osqp": Pinocchio's kinematics and the QP through that solver (the references)
IK_SOLVERS = ("compiled", "daqp", "osqp")
DEFAULT_IK_SOLVER = "compiled"


@dataclass(frozen=True)
class IKProblem:
    """Reach T_world_target (4, 4) with `frame`, starting from q_init (7,).

    position_tol [m], orientation_tol [rad]: success thresholds;
    limit_inset [rad]: distance kept from each joint limit;
    posture: pull towards q_posture (7,) (default q_init), weight >= 0, fading as the error shrinks.
    """

    T_world_target: np.ndarray = field(repr=False)
    q_init: np.ndarray = field(repr=False)
    frame: str = TCP_FRAME
    position_tol: float = 1e-4
    orientation_tol: float = 1e-3
    max_iterations: int = 100
    max_step: float = 0.3
    damping: float = 1e-6
    posture: float = 1e-3
    q_posture: np.ndarray | None = field(default=None, repr=False)
    limit_inset: float = PLANNING_INSET
    limits: JointLimits = field(default=FRANKA_LIMITS, repr=False)

    def __post_init__(self) -> None:
        T = np.asarray(self.T_world_target, float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_world_target must be a finite (4, 4) transform, got shape {T.shape}")
        q = np.asarray(self.q_init, float)
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q_init must be finite with shape (7,), got {q.shape}")
        object.__setattr__(self, "T_world_target", T)
        object.__setattr__(self, "q_init", q)


class PoseSolution(NamedTuple):
    """A configuration q (7,) [rad] that reaches a pose and passes the caller's checks, or None with
    the reason; error: the IK's position error [m]."""

    q: np.ndarray | None
    reason: str
    error: float = float("nan")


@dataclass(frozen=True)
class IKResult:
    """q (7,); ok when both errors are under tolerance; errors in [m] and [rad]."""

    q: np.ndarray
    ok: bool
    position_error: float
    orientation_error: float
    iterations: int


def _pose_error(T_world_frame: pin.SE3, T_world_target: pin.SE3) -> np.ndarray:
    """(6,) error: target minus current position [m] and rotation vector [rad], world axes."""
    e = np.empty(6)
    e[:3] = T_world_target.translation - T_world_frame.translation
    e[3:] = pin.log3(T_world_target.rotation @ T_world_frame.rotation.T)
    return e


def _solve_qp(P: np.ndarray, c: np.ndarray, lb: np.ndarray, ub: np.ndarray, solver: str) -> np.ndarray | None:
    if solver == "osqp":
        with warnings.catch_warnings():  # osqp 1.x warns that a future default will change
            warnings.simplefilter("ignore", PendingDeprecationWarning)
            warnings.filterwarnings("ignore", message="OSQP exited with status")  # judged by our own tolerance
            return qpsolvers.solve_qp(scipy.sparse.csc_matrix(P), c, lb=lb, ub=ub, solver="osqp",
                                      eps_abs=1e-9, eps_rel=1e-9, verbose=False)
    if solver == "daqp":  # what qpsolvers hands daqp for a box-constrained QP, without its wrapping
        n = len(c)
        x, _, exitflag, _ = daqp.solve(P, c, np.zeros((0, n)), ub, lb, np.zeros(n, dtype=ctypes.c_int))
        return x if exitflag > 0 else None
    return qpsolvers.solve_qp(P, c, lb=lb, ub=ub, solver=solver)


def solve_ik(panda: PinocchioPanda, problem: IKProblem, *, solver: str = DEFAULT_IK_SOLVER) -> IKResult:
    """Solve `problem` from its q_init; never leaves the (inset) joint limits."""
    if solver not in IK_SOLVERS:
        raise ValueError(f"IK solver must be one of {IK_SOLVERS}, got {solver!r}")
    if solver == "compiled":
        return _solve_compiled(panda, problem)
    model, data = panda.model, panda.model.createData()
    fid = panda.frame_id(problem.frame)
    target = pin.SE3(problem.T_world_target[:3, :3], problem.T_world_target[:3, 3])
    lo = problem.limits.q_min + problem.limit_inset
    hi = problem.limits.q_max - problem.limit_inset
    q = np.clip(problem.q_init, lo, hi)
    q_post = q.copy() if problem.q_posture is None else np.asarray(problem.q_posture, float)
    W = np.diag([1.0, 1.0, 1.0, 0.3, 0.3, 0.3])
    n = model.nv
    it = 0
    for it in range(1, problem.max_iterations + 1):
        pin.framesForwardKinematics(model, data, q)
        e = _pose_error(data.oMf[fid], target)
        if np.linalg.norm(e[:3]) < problem.position_tol and np.linalg.norm(e[3:]) < problem.orientation_tol:
            break
        J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)
        # Orientation error uses log3 of R_t R^T; its Jacobian is ~ the angular rows near the goal.
        # The posture pull fades with the error so that it never biases the converged pose.
        w_post = problem.posture * min(1.0, float(np.linalg.norm(e)))
        P = J.T @ W @ J + (problem.damping + w_post) * np.eye(n)
        c = -(J.T @ W @ e) - w_post * (q_post - q)
        lb = np.maximum(lo - q, -problem.max_step)
        ub = np.minimum(hi - q, problem.max_step)
        dq = _solve_qp(P, c, lb, ub, solver)
        if dq is None:
            break
        q = np.clip(q + dq, lo, hi)
    pin.framesForwardKinematics(model, data, q)
    e = _pose_error(data.oMf[fid], target)
    pe, oe = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
    ok = pe < problem.position_tol and oe < problem.orientation_tol
    return IKResult(q, ok, pe, oe, it)


# ---- the compiled solver ---------------------------------------------------------------------
_CHAINS: dict[tuple[int, int], tuple[pin.Model, tuple]] = {}  # (model, frame) -> its kernel arrays


def _frame_chain(panda: PinocchioPanda, frame: str) -> tuple:
    """(placements, parents, the frame's joint, its placement in that joint (4, 4), which joints move
    it (J,)) for `_ik_kernel`, built once per model and frame."""
    model, fid = panda.model, panda.frame_id(frame)
    key = (id(model), fid)
    if key not in _CHAINS:  # the model is kept with its arrays, so that its id is not reused
        placements, parents = chain_arrays(model)
        f = model.frames[fid]
        moves = np.zeros(model.njoints, np.bool_)
        j = int(f.parentJoint)
        while j > 0:
            moves[j] = True
            j = int(parents[j])
        _CHAINS[key] = model, (placements, parents, int(f.parentJoint), f.placement.homogeneous.copy(), moves)
    return _CHAINS[key][1]


def _solve_compiled(panda: PinocchioPanda, problem: IKProblem) -> IKResult:
    placements, parents, joint, M, moves = _frame_chain(panda, problem.frame)
    lo = problem.limits.q_min + problem.limit_inset
    hi = problem.limits.q_max - problem.limit_inset
    q_post = np.full(7, np.nan) if problem.q_posture is None else np.asarray(problem.q_posture, float)
    q = np.empty(7)
    it, pe, oe = _ik_kernel(problem.q_init, q_post, problem.T_world_target, lo, hi, placements, parents, joint, M,
                            moves, problem.position_tol, problem.orientation_tol, problem.max_iterations,
                            problem.max_step, problem.damping, problem.posture, q)
    return IKResult(q, pe < problem.position_tol and oe < problem.orientation_tol, pe, oe, it)


@numba.njit(cache=True)
def _log3(R):  # pragma: no cover - compiled
    """The rotation vector (3,) of the rotation R (3, 3): angle times axis, angle in [0, pi]."""
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s2 = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])  # 2 sin(angle)
    c2 = R[0, 0] + R[1, 1] + R[2, 2] - 1.0  # 2 cos(angle)
    angle = np.arctan2(s2, c2)
    if angle < 1e-6:
        return v * (0.5 * (1.0 + angle * angle / 6.0))
    if np.pi - angle > 1e-4:
        return v * (angle / s2)
    # near a half turn: the axis from the diagonal (R + R^T = 2 cos I + 2 (1 - cos) a a^T), its sign from v
    k = 0
    for i in range(1, 3):
        if R[i, i] > R[k, k]:
            k = i
    a = np.empty(3)
    one_minus = 1.0 - 0.5 * c2
    a[k] = np.sqrt(max((R[k, k] - 0.5 * c2) / one_minus, 0.0))
    for i in range(3):
        if i != k:
            a[i] = 0.5 * (R[i, k] + R[k, i]) / (one_minus * a[k])
    if a[0] * v[0] + a[1] * v[1] + a[2] * v[2] < 0:
        a = -a
    return a * angle


@numba.njit(cache=True)
def _box_qp(P, c, lb, ub, x):  # pragma: no cover - compiled
    """x = argmin 1/2 x'Px + c'x subject to lb <= x <= ub (P positive definite, lb <= 0 <= ub):
    a primal active-set method from x = 0, each working set's optimum by Cholesky; False when it
    does not settle (a degenerate cycle) or P is not positive definite."""
    n = len(c)
    state = np.zeros(n, np.int64)  # 0 free, -1 held at lb, +1 held at ub
    free, target, rhs, L = np.empty(n, np.int64), np.empty(n), np.empty(n), np.empty((n, n))
    x[:] = 0.0
    for _ in range(8 * n):
        m = 0
        for i in range(n):
            target[i] = x[i]
            if state[i] == 0:
                free[m] = i
                m += 1
        for a in range(m):  # the free joints' optimum, the held ones where they are: P_FF y = -(c_F + P_FH x_H)
            i = free[a]
            r = -c[i]
            for j in range(n):
                if state[j] != 0:
                    r -= P[i, j] * x[j]
            rhs[a] = r
            for b in range(a + 1):
                v = P[i, free[b]]
                for k in range(b):
                    v -= L[a, k] * L[b, k]
                if a == b:
                    if v <= 0.0:
                        return False
                    L[a, a] = np.sqrt(v)
                else:
                    L[a, b] = v / L[b, b]
        for a in range(m):
            for k in range(a):
                rhs[a] -= L[a, k] * rhs[k]
            rhs[a] /= L[a, a]
        for a in range(m - 1, -1, -1):
            for k in range(a + 1, m):
                rhs[a] -= L[k, a] * rhs[k]
            rhs[a] /= L[a, a]
            target[free[a]] = rhs[a]
        alpha, block = 1.0, -1
        for a in range(m):  # the longest step towards it that stays in the box
            i = free[a]
            d = target[i] - x[i]
            if d < 0 and x[i] + alpha * d < lb[i]:
                alpha, block = (lb[i] - x[i]) / d, i
            elif d > 0 and x[i] + alpha * d > ub[i]:
                alpha, block = (ub[i] - x[i]) / d, i
        for i in range(n):
            x[i] += alpha * (target[i] - x[i])
        if block >= 0:
            state[block] = -1 if target[block] < x[block] else 1
            x[block] = lb[block] if state[block] < 0 else ub[block]
            continue
        worst, most = -1, 0.0
        for i in range(n):  # a bound whose multiplier has the wrong sign is let go
            if state[i] != 0:
                g = c[i]
                for j in range(n):
                    g += P[i, j] * x[j]
                lam = g * state[i]  # at lb the gradient must be >= 0, at ub <= 0
                if -lam < most:
                    worst, most = i, -lam
        if worst < 0:
            return True
        state[worst] = 0
    return False


@numba.njit(cache=True)
def _pose_error_of(T, joint, M, target, e):  # pragma: no cover - compiled
    """The frame's world pose F = T[joint] @ M (4, 4), and into e (6,) `_pose_error`'s error."""
    A, F, R = T[joint], np.zeros((4, 4)), np.empty((3, 3))
    F[3, 3] = 1.0
    for r in range(3):
        for c in range(4):
            F[r, c] = A[r, 0] * M[0, c] + A[r, 1] * M[1, c] + A[r, 2] * M[2, c] + A[r, 3] * M[3, c]
    for r in range(3):  # R = R_target @ R_frame^T
        for c in range(3):
            R[r, c] = target[r, 0] * F[c, 0] + target[r, 1] * F[c, 1] + target[r, 2] * F[c, 2]
    e[:3] = target[:3, 3] - F[:3, 3]
    e[3:] = _log3(R)
    return F


@numba.njit(cache=True)
def _ik_kernel(q_init, q_post, target, lo, hi, placements, parents, joint, M, moves, pos_tol, ori_tol, max_it,
               max_step, damping, posture, q):  # pragma: no cover - compiled
    """`solve_ik`'s iteration (the same QP each step) into q (7,); (iterations, position error,
    orientation error). q_post all NaN: the posture is the (clipped) start."""
    n = 7
    for i in range(n):
        q[i] = min(max(q_init[i], lo[i]), hi[i])
    post = q.copy() if np.isnan(q_post[0]) else q_post
    T = np.empty((placements.shape[0], 4, 4))
    e, J, dq = np.empty(6), np.zeros((6, n)), np.empty(n)
    w = np.array([1.0, 1.0, 1.0, 0.3, 0.3, 0.3])
    it = 0
    for it in range(1, max_it + 1):
        joint_poses(q, placements, parents, T)
        F = _pose_error_of(T, joint, M, target, e)
        if np.sqrt(e[0] ** 2 + e[1] ** 2 + e[2] ** 2) < pos_tol and np.sqrt(e[3] ** 2 + e[4] ** 2 + e[5] ** 2) < ori_tol:
            break
        for j in range(1, placements.shape[0]):  # the frame's Jacobian, world axes at the frame's origin
            if moves[j]:
                z, r = T[j, :3, 2], F[:3, 3] - T[j, :3, 3]
                J[0, j - 1], J[1, j - 1], J[2, j - 1] = z[1] * r[2] - z[2] * r[1], z[2] * r[0] - z[0] * r[2], \
                    z[0] * r[1] - z[1] * r[0]
                J[3:, j - 1] = z
        w_post = posture * min(1.0, np.sqrt(np.sum(e * e)))
        JW = J.T * w
        P = JW @ J + (damping + w_post) * np.eye(n)
        c = -(JW @ e) - w_post * (post - q)
        lb, ub = np.maximum(lo - q, -max_step), np.minimum(hi - q, max_step)
        if not _box_qp(P, c, lb, ub, dq):
            break
        for i in range(n):
            q[i] = min(max(q[i] + dq[i], lo[i]), hi[i])
    joint_poses(q, placements, parents, T)
    _pose_error_of(T, joint, M, target, e)
    return it, np.sqrt(e[0] ** 2 + e[1] ** 2 + e[2] ** 2), np.sqrt(e[3] ** 2 + e[4] ** 2 + e[5] ** 2)


def solve_ik_restarts(
    panda: PinocchioPanda, problem: IKProblem, *, rng: np.random.Generator, restarts: int = 8, solver: str = DEFAULT_IK_SOLVER
) -> IKResult:
    """`solve_ik` from q_init, then from random configurations until one converges."""
    best = solve_ik(panda, problem, solver=solver)
    lim = problem.limits
    for _ in range(restarts):
        if best.ok:
            break
        q0 = rng.uniform(lim.q_min, lim.q_max)
        res = solve_ik(panda, replace(problem, q_init=q0), solver=solver)
        if res.ok or res.position_error < best.position_error:
            best = res
    return best


def follow_poses(panda: PinocchioPanda, q_start: np.ndarray, positions: np.ndarray, rotations: np.ndarray, *,
                 iterations: int = 5, tol: float = 1e-6, damping: float = 1e-4, max_step: float = 0.3,
                 rest: np.ndarray | None = None, rest_gain: float = 0.1, frame: str = TCP_FRAME
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint positions (N, 7) that put `frame` at each of N nearby poses in turn (positions (N, 3),
    rotations (N, 3, 3), world), and each pose's remaining position error [m] (N,) and
    orientation error [rad] (N,).

    Resolved-rate IK for a stream of targets a few centimetres apart (an action chunk): from the
    previous solution (`q_start` for the first), damped least-squares steps dq = J^T (J J^T +
    damping I)^-1 e on the 6D error, unweighted, each at most `max_step` rad on any joint (the
    damping and the cap keep a pose near a singularity from throwing the arm), until the error's
    norm is under `tol` or after `iterations` steps (two, for poses a few centimetres apart).
    With `rest` (7,), each pose's first step also moves the joints a share `rest_gain` of the way
    to that posture within the Jacobian's null space, which leaves the pose where it is and keeps
    the redundant arm from drifting towards its stops. Unlike `solve_ik` it has no joint bounds: a
    pose that lies past the joint range gives joints past it, which the caller checks (nothing is
    clamped)."""
    positions, rotations = np.asarray(positions, float), np.asarray(rotations, float)
    if positions.ndim != 2 or positions.shape[1] != 3 or rotations.shape != (len(positions), 3, 3):
        raise ValueError(f"need positions (N, 3) and rotations (N, 3, 3), got {positions.shape} and {rotations.shape}")
    model, data = panda.model, panda.model.createData()
    fid = panda.frame_id(frame)
    q = np.asarray(q_start, float).copy()
    out, err, turn = np.empty((len(positions), model.nq)), np.empty(len(positions)), np.empty(len(positions))
    eye = damping * np.eye(6)
    for i, (p, R) in enumerate(zip(positions, rotations)):
        target = pin.SE3(R, p)
        for k in range(iterations + 1):
            pin.framesForwardKinematics(model, data, q)
            e = _pose_error(data.oMf[fid], target)
            if k == iterations or np.linalg.norm(e) < tol:
                break
            J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)
            pinv = J.T @ np.linalg.inv(J @ J.T + eye)
            dq = pinv @ e
            if rest is not None and k == 0:
                dq += (np.eye(model.nv) - pinv @ J) @ (rest_gain * (np.asarray(rest, float) - q))
            q = q + dq * min(1.0, max_step / max(float(np.abs(dq).max()), 1e-12))
        out[i], err[i], turn[i] = q, np.linalg.norm(e[:3]), np.linalg.norm(e[3:])
    return out, err, turn
