"""TOPP-RA, time-optimal path parameterization by reachability analysis (Pham & Pham, 2018), for
joint velocity and acceleration bounds, compiled by numba.

The same formulation as the `toppra` package's `TOPPRA` with `JointVelocityConstraint` and
`JointAccelerationConstraint` (its default interpolation discretization) and the
`ParametrizeConstAccel` output, so the same trajectories to rounding (tests/test_timing.py pins
it against the package): a path q(s) on a grid s_0..s_N, the squared path speed x = sd^2 and path
acceleration u = sdd at each stage i with

    0 <= x_i <= min_j (qd_max_j / |q'_j(s_i)|)^2,
    |q'_j(s_i) u_i + q''_j(s_i) x_i| <= qdd_max_j,
    |(q'_j(s_i+1) + 2 D_i q''_j(s_i+1)) u_i + q''_j(s_i+1) x_i| <= qdd_max_j   (x_i+1 = x_i + 2 D_i u_i),

the controllable sets K_i computed backwards from K_N = {0} (the path ends at rest), then the
greedy forward pass from x_0 = 0: the largest u_i whose next state stays in K_i+1. The stage's
two-variable LPs are solved exactly by eliminating u (Fourier-Motzkin: every pair of a lower and
an upper bound on u gives a bound on x), about 30 constraints a stage; the package solves them by
Seidel's algorithm, one Python call each (about 10 ms a path, here 0.1 ms).
"""

from __future__ import annotations

import numba
import numpy as np

#: the package's constants: the forward pass backs off by TINY or 0.01% of x, up to MAX_TRIES times
TINY = 1e-8
SMALL = 1e-5
MAX_TRIES = 10
#: the package's cap on the path speed where no joint moves (JVEL_MAXSD)
MAX_SD = 1e8


@numba.njit(cache=True)
def _stage(i, d1, d2, deltas, amax, k_lo, k_hi, A, B, C):
    """Stage i's constraints a u + b x <= c (all but the speed bound) into A, B, C; their count."""
    n = 0
    dof = d1.shape[1]
    two_d = 2.0 * deltas[i]
    for j in range(dof):
        a1, b1 = d1[i, j], d2[i, j]
        a2, b2 = d1[i + 1, j] + two_d * d2[i + 1, j], d2[i + 1, j]
        A[n], B[n], C[n] = a1, b1, amax[j]
        A[n + 1], B[n + 1], C[n + 1] = -a1, -b1, amax[j]
        A[n + 2], B[n + 2], C[n + 2] = a2, b2, amax[j]
        A[n + 3], B[n + 3], C[n + 3] = -a2, -b2, amax[j]
        n += 4
    A[n], B[n], C[n] = two_d, 1.0, k_hi
    A[n + 1], B[n + 1], C[n + 1] = -two_d, -1.0, -k_lo
    return n + 2


@numba.njit(cache=True)
def _x_range(n, A, B, C, lo, hi):
    """The x of (u, x) feasible under n constraints a u + b x <= c and lo <= x <= hi: (lo, hi),
    lo > hi when none is. u eliminated: a pair of a lower (a < 0) and an upper (a > 0) bound on u
    gives (a_l b_k - a_k b_l) x <= a_l c_k - a_k c_l."""
    for k in range(n):
        if A[k] == 0.0:
            lo, hi = _narrow(B[k], C[k], lo, hi)
            continue
        if A[k] > 0.0:
            continue
        for m in range(n):
            if A[m] > 0.0:
                lo, hi = _narrow(A[m] * B[k] - A[k] * B[m], A[m] * C[k] - A[k] * C[m], lo, hi)
    return lo, hi


@numba.njit(cache=True, inline="always")
def _narrow(d, e, lo, hi):  # pragma: no cover - compiled
    """[lo, hi] cut by d x <= e (an empty range, (1, 0), when d = 0 and e < 0: no x)."""
    if d > 0.0:
        return lo, min(hi, e / d)
    if d < 0.0:
        return max(lo, e / d), hi
    if e < 0.0:
        return 1.0, 0.0
    return lo, hi


@numba.njit(cache=True)
def _solve(d1, d2, deltas, xmax, amax):
    """Squared path speeds x (N+1,) of the time-optimal rest-to-rest parameterization; an empty
    array when the path is not controllable."""
    N = len(deltas)
    m = 4 * d1.shape[1] + 2
    A, B, C = np.empty(m), np.empty(m), np.empty(m)
    K = np.zeros((N + 1, 2))
    for i in range(N - 1, -1, -1):
        n = _stage(i, d1, d2, deltas, amax, K[i + 1, 0], K[i + 1, 1], A, B, C)
        lo, hi = _x_range(n, A, B, C, 0.0, xmax[i])
        if lo > hi or not (np.isfinite(lo) and np.isfinite(hi)):
            return np.empty(0)
        K[i, 0], K[i, 1] = max(lo, 0.0), hi
    xs = np.zeros(N + 1)
    if SMALL < K[0, 0]:  # the start at rest is not controllable
        return np.empty(0)
    i, tries = 0, 0
    while i < N:
        n = _stage(i, d1, d2, deltas, amax, K[i + 1, 0], K[i + 1, 1], A, B, C)
        x = xs[i]
        u_lo, u_hi, ok = -np.inf, np.inf, True
        for k in range(n):
            r = C[k] - B[k] * x
            if A[k] > 0.0:
                u_hi = min(u_hi, r / A[k])
            elif A[k] < 0.0:
                u_lo = max(u_lo, r / A[k])
            elif r < 0.0:
                ok = False
        if not ok or u_lo > u_hi:  # just infeasible by rounding: back off a little, as the package does
            if tries == MAX_TRIES:
                return np.empty(0)
            xs[i] = max(x - TINY, 0.999 * x)
            tries += 1
            continue
        tries = 0
        x_next = x + 2.0 * deltas[i] * u_hi
        x_next = max(x_next - TINY, 0.9999 * x_next)
        xs[i + 1] = min(K[i + 1, 1], max(K[i + 1, 0], x_next))
        i += 1
    return xs


@numba.njit(cache=True)
def _natural_coefficients(x, y):  # pragma: no cover - compiled
    """The natural cubic spline through (x (n+1,), y (n+1, d)): c (n, 4, d), on [x_i, x_i+1]
    y = c0 + c1 t + c2 t^2 + c3 t^3 with t = x - x_i (second derivatives 0 at both ends; the
    knots' second derivatives by the tridiagonal system, Thomas' algorithm)."""
    n, d = x.shape[0] - 1, y.shape[1]
    h = np.empty(n)
    for i in range(n):
        h[i] = x[i + 1] - x[i]
    m = np.zeros((n + 1, d))  # second derivatives at the knots
    if n > 1:
        diag, rhs = np.empty(n + 1), np.empty((n + 1, d))
        for i in range(1, n):
            diag[i] = 2.0 * (h[i - 1] + h[i])
            for k in range(d):
                rhs[i, k] = 6.0 * ((y[i + 1, k] - y[i, k]) / h[i] - (y[i, k] - y[i - 1, k]) / h[i - 1])
        for i in range(2, n):  # forward elimination (sub- and super-diagonals h[i - 1], h[i])
            w = h[i - 1] / diag[i - 1]
            diag[i] -= w * h[i - 1]
            for k in range(d):
                rhs[i, k] -= w * rhs[i - 1, k]
        for i in range(n - 1, 0, -1):
            for k in range(d):
                m[i, k] = (rhs[i, k] - (h[i] * m[i + 1, k] if i < n - 1 else 0.0)) / diag[i]
    c = np.empty((n, 4, d))
    for i in range(n):
        for k in range(d):
            c[i, 0, k] = y[i, k]
            c[i, 1, k] = (y[i + 1, k] - y[i, k]) / h[i] - h[i] * (2.0 * m[i, k] + m[i + 1, k]) / 6.0
            c[i, 2, k] = 0.5 * m[i, k]
            c[i, 3, k] = (m[i + 1, k] - m[i, k]) / (6.0 * h[i])
    return c


@numba.njit(cache=True)
def _evaluate(x, c, at, order):  # pragma: no cover - compiled
    """The spline (`_natural_coefficients`) or its derivative `order` (0-2) at the points `at`;
    beyond the ends its end pieces extended."""
    n, d = c.shape[0], c.shape[2]
    out = np.empty((at.shape[0], d))
    for p in range(at.shape[0]):
        i = min(max(np.searchsorted(x, at[p], side="right") - 1, 0), n - 1)
        t = at[p] - x[i]
        for k in range(d):
            c0, c1, c2, c3 = c[i, 0, k], c[i, 1, k], c[i, 2, k], c[i, 3, k]
            if order == 0:
                out[p, k] = c0 + t * (c1 + t * (c2 + t * c3))
            elif order == 1:
                out[p, k] = c1 + t * (2.0 * c2 + 3.0 * t * c3)
            else:
                out[p, k] = 2.0 * c2 + 6.0 * t * c3
    return out


class NaturalSpline:
    """The natural cubic spline through the points y (n+1, d) at the increasing x (n+1,), compiled:
    `spline(at, order=0)` its values (order 0) or first or second derivatives at the points `at`
    (m,) -> (m, d) (scipy's `CubicSpline(x, y, bc_type="natural")` to rounding)."""

    def __init__(self, x: np.ndarray, y: np.ndarray):
        self.x = np.ascontiguousarray(x, float)
        self.c = _natural_coefficients(self.x, np.ascontiguousarray(y, float))

    def __call__(self, at: np.ndarray, order: int = 0) -> np.ndarray:
        if order not in (0, 1, 2):
            raise ValueError(f"order must be 0, 1 or 2, got {order}")
        return _evaluate(self.x, self.c, np.ascontiguousarray(at, float), order)


def speed_bounds(d1: np.ndarray, qd_max: np.ndarray) -> np.ndarray:
    """The largest squared path speed at each grid point: min_j (qd_max_j / |q'_j|)^2, at most MAX_SD^2."""
    with np.errstate(divide="ignore"):
        sd = np.min(np.where(np.abs(d1) > 0.0, qd_max / np.abs(d1), MAX_SD), axis=1)
    return np.minimum(sd, MAX_SD) ** 2


def time_optimal(d1: np.ndarray, d2: np.ndarray, grid: np.ndarray, qd_max: np.ndarray, qdd_max: np.ndarray
                 ) -> np.ndarray | None:
    """The path speeds sd (N+1,) at `grid` (N+1,) of the time-optimal rest-to-rest motion along a
    path with first and second derivatives d1, d2 (N+1, dof) there, within |qd| <= qd_max and
    |qdd| <= qdd_max (dof,); None when there is none (the path is not controllable)."""
    d1, d2 = np.ascontiguousarray(d1, float), np.ascontiguousarray(d2, float)
    xs = _solve(d1, d2, np.diff(np.asarray(grid, float)), speed_bounds(d1, np.asarray(qd_max, float)),
                np.ascontiguousarray(qdd_max, float))
    return None if xs.size == 0 else np.sqrt(xs)


def grid_times(grid: np.ndarray, sd: np.ndarray) -> np.ndarray:
    """The times [s] at which the motion of speeds sd passes the grid points, the acceleration
    constant between them (2 D_i / (sd_i + sd_i+1) an interval, the package's ParametrizeConstAccel);
    inf where two successive speeds are 0."""
    with np.errstate(divide="ignore"):
        return np.concatenate([[0.0], np.cumsum(2.0 * np.diff(grid) / (sd[:-1] + sd[1:]))])


def path_positions(grid: np.ndarray, sd: np.ndarray, ts: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Path positions s(t) at times t (within [0, ts[-1]]) of the motion of speeds sd at `grid`
    passing them at times ts (`grid_times`)."""
    us = 0.5 * (sd[1:] ** 2 - sd[:-1] ** 2) / np.diff(grid)
    idx = np.minimum(np.searchsorted(ts, t, side="right") - 1, len(us) - 1)
    tau = t - ts[idx]
    return grid[idx] + tau * sd[idx] + 0.5 * tau ** 2 * us[idx]
