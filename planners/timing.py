"""Time parameterization within the Franka limits, and the limit check of a trajectory.

- `parameterize_path`: TOPP-RA (velocity + acceleration limits, `planners.topp`) along a cubic spline
  through a densified joint path; time-optimal for the scaled limits.
- `jerk_limited_segment`: Ruckig start-to-goal along the straight joint-space line
  that was collision-checked (the path parameter is timed, so it cannot stray).
  (Only start and target states: Ruckig's intermediate waypoints are a cloud service.)
- `check_limits`: finite differences of the commanded positions at the control
  rate against q, qd, qdd, qddd limits; names the worst joint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import ruckig

from planners import topp
from planners.errors import ConfigError
from planners.collision import CollisionQuery, CollisionWorld
from planners.path import PathCheck, check_path, densify
from robots.limits import FRANKA_LIMITS, JOINT_NAMES, JointLimits

LIMIT_KINDS = ("q", "qd", "qdd", "qddd")
LIMIT_UNITS = {"q": "rad", "qd": "rad/s", "qdd": "rad/s^2", "qddd": "rad/s^3"}


@dataclass(frozen=True)
class JointTrajectory:
    """Positions sampled every dt [s]: q (N, 7) at t = dt * (0..N-1); q[0] is the start state."""

    q: np.ndarray
    dt: float
    method: str

    @property
    def duration(self) -> float:
        return self.dt * (len(self.q) - 1)


@dataclass(frozen=True)
class TimingConfig:
    """Fractions of the Franka limits a planned motion may use, in (0, 1]; cartesian_speed: the
    TCP speed planned motions keep under [m/s] (the Franka limit is 1.7 m/s)."""

    velocity_scale: float = 0.5
    acceleration_scale: float = 0.3
    jerk_scale: float = 0.02
    cartesian_speed: float = 1.0

    def __post_init__(self) -> None:
        self.limits()  # validates the scales
        if not 0.0 < self.cartesian_speed <= FRANKA_LIMITS.cartesian_v_max:
            raise ConfigError(f"cartesian_speed must be in (0, {FRANKA_LIMITS.cartesian_v_max}] m/s, "
                             f"got {self.cartesian_speed}")

    def limits(self, base: JointLimits = FRANKA_LIMITS) -> JointLimits:
        return base.scaled(self.velocity_scale, self.acceleration_scale, self.jerk_scale)


def parameterize_path(
    path: np.ndarray, *, dt: float, limits: JointLimits, waypoint_spacing: float = 0.05
) -> JointTrajectory | None:
    """TOPP-RA (`planners.topp`, compiled) along a natural cubic spline through `path` (k, 7)
    densified to `waypoint_spacing` [rad], on a grid of max(200, 3 k') points; starts and ends at
    rest. None when TOPP-RA finds no parameterization."""
    path = np.asarray(path, float)
    dense = densify(path, waypoint_spacing) if len(path) > 1 else path
    dense = dense[np.concatenate([[True], np.linalg.norm(np.diff(dense, axis=0), axis=1) > 1e-9])]
    if len(dense) < 2:  # no motion: the start, held
        return JointTrajectory(path[:1].copy(), dt, "toppra")
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    spline = topp.NaturalSpline(s, dense)
    grid = np.linspace(0.0, s[-1], max(200, 3 * len(dense)))
    sd = topp.time_optimal(spline(grid, 1), spline(grid, 2), grid, limits.qd_max, limits.qdd_max)
    if sd is None:
        return None
    ts = topp.grid_times(grid, sd)
    if not np.isfinite(ts[-1]):
        return None
    n = int(np.ceil(ts[-1] / dt))
    t = np.minimum(np.arange(n + 1) * dt, ts[-1])
    q = spline(topp.path_positions(grid, sd, ts, t))
    q[0], q[-1] = path[0], path[-1]
    return JointTrajectory(q, dt, "toppra")


def jerk_limited_segment(q0: np.ndarray, q1: np.ndarray, *, dt: float, limits: JointLimits) -> JointTrajectory:
    """Ruckig rest-to-rest motion q0 -> q1 (7,) exactly on the straight joint-space line.

    Ruckig times the path parameter s in [0, 1] with the tightest per-joint bounds
    (v_s = min_i qd_max_i / |d_i|, likewise for acceleration and jerk), so q = q0 + s d never
    leaves the checked line and no joint exceeds its limit. (Ruckig's own phase
    synchronization falls back to time synchronization, off the line, on some inputs.)"""
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    d = q1 - q0
    moving = np.abs(d) > 1e-12
    if not np.any(moving):
        return JointTrajectory(q0[None].copy(), dt, "ruckig")
    inv = 1.0 / np.abs(d[moving])
    otg = ruckig.Ruckig(1)
    inp = ruckig.InputParameter(1)
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [0.0], [0.0]
    inp.target_position, inp.target_velocity, inp.target_acceleration = [1.0], [0.0], [0.0]
    inp.max_velocity = [float(np.min(limits.qd_max[moving] * inv))]
    inp.max_acceleration = [float(np.min(limits.qdd_max[moving] * inv))]
    inp.max_jerk = [float(np.min(limits.qddd_max[moving] * inv))]
    traj = ruckig.Trajectory(1)
    result = otg.calculate(inp, traj)
    if result not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise ValueError(f"ruckig could not time the segment: {result}")
    n = int(np.ceil(traj.duration / dt))
    t = np.minimum(np.arange(n + 1) * dt, traj.duration)
    s_t = np.array([traj.at_time(float(ti))[0][0] for ti in t])
    s_t[0], s_t[-1] = 0.0, 1.0
    return JointTrajectory(q0 + np.outer(s_t, d), dt, "ruckig")


def on_the_path(world: CollisionWorld, path: np.ndarray, query: CollisionQuery, timed: JointTrajectory | None, *,
                dt: float, limits: JointLimits, clearance_every: int | None = 0
                ) -> tuple[JointTrajectory, PathCheck | None]:
    """The trajectory that runs a checked path (k, 7), with the dense check of it when one was
    made: `timed` (a TOPP-RA spline through it) when it stays free under `query` (checked densely,
    `check_path`'s `clearance_every`), else exact rest-to-rest straight segments between the
    waypoints (a spline can stray off the checked lines near an obstacle), not checked here."""
    if timed is not None:
        chk = check_path(world, timed.q, query, clearance_every=clearance_every)
        if chk.ok:
            return timed, chk
    parts = [jerk_limited_segment(a, b, dt=dt, limits=limits) for a, b in zip(path[:-1], path[1:])]
    return JointTrajectory(np.vstack([parts[0].q] + [p.q[1:] for p in parts[1:]]), parts[0].dt, "ruckig"), None


@dataclass(frozen=True)
class LimitCheck:
    """Limit usage of a commanded trajectory.

    fractions: largest |value| / limit per kind (q uses distance from the range's centre over
    its half-width, so 1.0 is at a limit); ok: every fraction <= 1; worst_*: the largest
    excess (or usage), with the joint name, index (sample) and value/threshold in units;
    margin: how far the worst value is inside its limit (negative: beyond it)."""

    ok: bool
    fractions: dict[str, float]
    worst_kind: str
    worst_joint: str
    worst_index: int
    value: float
    threshold: float
    margin: float
    largest_step: float


def derivatives(q: np.ndarray, dt: float, *, q_prev: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Finite-difference qd, qdd, qddd (each (N-1, 7), (N-2, 7), (N-3, 7)) of positions q (N, 7).

    q_prev, if given, is prepended (with rest before it) so the first command's jump counts."""
    q = np.asarray(q, float)
    if q_prev is not None:
        q = np.vstack([q_prev, q_prev, q_prev, q])
    qd = np.diff(q, axis=0) / dt
    qdd = np.diff(qd, axis=0) / dt
    qddd = np.diff(qdd, axis=0) / dt
    return {"qd": qd, "qdd": qdd, "qddd": qddd}


def check_limits(
    q: np.ndarray, dt: float, *, limits: JointLimits = FRANKA_LIMITS, q_prev: np.ndarray | None = None
) -> LimitCheck:
    """Check commanded positions q (N, 7) sent every dt [s] against `limits`."""
    q = np.asarray(q, float)
    if q.ndim != 2 or q.shape[1] != 7:
        raise ValueError(f"q must have shape (N, 7), got {q.shape}")
    if not np.all(np.isfinite(q)):
        bad = np.argwhere(~np.isfinite(q))[0]
        return LimitCheck(False, {k: float("inf") for k in LIMIT_KINDS}, "q", JOINT_NAMES[bad[1]], int(bad[0]),
                          float("nan"), 0.0, float("-inf"), float("inf"))
    centre = 0.5 * (limits.q_max + limits.q_min)
    half = 0.5 * (limits.q_max - limits.q_min)
    series = {"q": (np.abs(q - centre), half)}
    d = derivatives(q, dt, q_prev=q_prev)
    series["qd"] = (np.abs(d["qd"]), limits.qd_max)
    series["qdd"] = (np.abs(d["qdd"]), limits.qdd_max)
    series["qddd"] = (np.abs(d["qddd"]), limits.qddd_max)
    fractions, worst = {}, None
    for kind, (vals, lim) in series.items():
        if vals.size == 0:
            fractions[kind] = 0.0
            continue
        ratio = vals / lim
        i, j = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
        fractions[kind] = float(ratio[i, j])
        if kind == "q":
            value, threshold = float(q[i, j]), float(limits.q_max[j] if q[i, j] > centre[j] else limits.q_min[j])
            margin = float(lim[j] - vals[i, j])
        else:
            value, threshold = float(vals[i, j]), float(lim[j])
            margin = threshold - value
        if worst is None or ratio[i, j] > worst[0]:
            worst = (float(ratio[i, j]), kind, j, int(i), value, threshold, margin)
    _, kind, j, i, value, threshold, margin = worst
    step = float(np.max(np.abs(np.diff(q, axis=0)))) if len(q) > 1 else 0.0
    ok = all(f <= 1.0 for f in fractions.values())
    return LimitCheck(ok, fractions, kind, JOINT_NAMES[j], i, value, threshold, margin, step)
