import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planners import topp
from planners.path import densify
from planners.timing import TimingConfig, check_limits, jerk_limited_segment, parameterize_path
from robots.limits import FRANKA_LIMITS, HOME_Q, JOINT_NAMES

DT = 0.02


def _ramp(joint: int, speed: float, n: int = 40) -> np.ndarray:
    """Constant-velocity motion of one joint after a smooth start, sampled every DT."""
    q = np.tile(HOME_Q, (n, 1))
    q[:, joint] += speed * DT * np.arange(n)
    return q


@pytest.mark.parametrize("joint", [0, 3, 6])
def test_velocity_limit_99_passes_101_fails_naming_the_joint(joint):
    v = FRANKA_LIMITS.qd_max[joint]
    assert check_limits(_ramp(joint, 0.99 * v), DT, limits=FRANKA_LIMITS.scaled(jerk=1.0)).fractions["qd"] < 1.0
    bad = check_limits(_ramp(joint, 1.01 * v), DT)
    assert not bad.ok and bad.worst_joint == JOINT_NAMES[joint]
    assert bad.fractions["qd"] == pytest.approx(1.01, rel=1e-6)


@pytest.mark.parametrize("kind,joint", [("qdd", 1), ("qddd", 4)])
def test_acceleration_and_jerk_limits_99_pass_101_fail(kind, joint):
    lim = getattr(FRANKA_LIMITS, f"{kind}_max")[joint]
    t = np.arange(6) * DT
    power = {"qdd": 2, "qddd": 3}[kind]
    results = {}
    for scale in (0.99, 1.01):
        q = np.tile(HOME_Q, (len(t), 1))
        # a constant second (third) derivative of exactly scale * limit, from rest
        q[:, joint] += scale * lim * t ** power / (2.0 if power == 2 else 6.0)
        q = q[: power + 2]
        chk = check_limits(q, DT, limits=FRANKA_LIMITS.scaled(1.0, 1.0, 1.0) if kind == "qdd" else FRANKA_LIMITS)
        results[scale] = chk
    assert results[0.99].fractions[kind] <= 1.0
    assert results[1.01].fractions[kind] > 1.0 and not results[1.01].ok


def test_position_limit_is_checked():
    q = np.tile(HOME_Q, (3, 1))
    q[:, 3] = FRANKA_LIMITS.q_max[3] + 0.01
    chk = check_limits(q, DT)
    assert not chk.ok and chk.worst_kind == "q" and chk.worst_joint == "panda_joint4"
    assert chk.margin == pytest.approx(-0.01) and chk.threshold == FRANKA_LIMITS.q_max[3]


def test_nan_fails_the_check():
    q = np.tile(HOME_Q, (5, 1))
    q[2, 5] = np.nan
    chk = check_limits(q, DT)
    assert not chk.ok and chk.worst_joint == "panda_joint6"


def test_toppra_respects_the_scaled_limits(rng):
    lim = TimingConfig().limits()
    path = HOME_Q + rng.uniform(-0.6, 0.6, size=(5, 7))
    traj = parameterize_path(path, dt=DT, limits=lim)
    assert traj is not None
    np.testing.assert_allclose(traj.q[0], path[0])
    np.testing.assert_allclose(traj.q[-1], path[-1])
    chk = check_limits(traj.q, DT, limits=lim)
    # TOPP-RA enforces the bounds at its grid points; between them the samples may exceed slightly
    assert chk.fractions["qd"] <= 1.02 and chk.fractions["qdd"] <= 1.25
    assert check_limits(traj.q, DT).ok  # and well inside the real Franka limits


def _toppra_package(path: np.ndarray, lim) -> np.ndarray | None:
    """The toppra package's TOPPRA on parameterize_path's spline and grid: the reference."""
    import toppra
    import toppra.algorithm as ta_algo
    import toppra.constraint as ta_constraint

    dense = densify(path, 0.05)
    dense = dense[np.concatenate([[True], np.linalg.norm(np.diff(dense, axis=0), axis=1) > 1e-9])]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    spline = toppra.SplineInterpolator(s, dense, bc_type="natural")
    grid = np.linspace(0.0, s[-1], max(200, 3 * len(dense)))
    instance = ta_algo.TOPPRA(
        [ta_constraint.JointVelocityConstraint(np.column_stack([-lim.qd_max, lim.qd_max])),
         ta_constraint.JointAccelerationConstraint(np.column_stack([-lim.qdd_max, lim.qdd_max]))],
        spline, gridpoints=grid, parametrizer="ParametrizeConstAccel")
    traj = instance.compute_trajectory(0.0, 0.0)
    if traj is None:
        return None
    t = np.minimum(np.arange(int(np.ceil(traj.duration / DT)) + 1) * DT, traj.duration)
    q = np.asarray(traj(t))
    q[0], q[-1] = path[0], path[-1]
    return q


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_compiled_toppra_gives_the_toppra_packages_trajectory(seed):
    """planners.topp solves TOPP-RA's stage LPs by eliminating u, the package by Seidel's
    algorithm: the same trajectories to rounding, on paths of 2-11 waypoints with some joints still."""
    rng = np.random.default_rng(seed)
    moving = rng.uniform(size=7) < rng.uniform(0.2, 1.0)
    moving[rng.integers(7)] = True
    path = HOME_Q + np.cumsum(rng.uniform(-0.5, 0.5, (rng.integers(2, 12), 7)) * moving, axis=0)
    lim = TimingConfig(velocity_scale=rng.uniform(0.2, 1.0), acceleration_scale=rng.uniform(0.1, 1.0)).limits()
    ours, theirs = parameterize_path(path, dt=DT, limits=lim), _toppra_package(path, lim)
    assert ours is not None and theirs is not None
    assert ours.q.shape == theirs.shape
    assert np.abs(ours.q - theirs).max() < 1e-6


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(2, 60))
def test_natural_spline_is_scipys(seed, n):
    """planners.topp.NaturalSpline: scipy's natural CubicSpline, its values and two derivatives,
    inside and just beyond the knots."""
    from scipy.interpolate import CubicSpline

    rng = np.random.default_rng(seed)
    x = np.concatenate([[0.0], np.cumsum(rng.uniform(0.005, 0.2, n - 1))])
    y = rng.normal(size=(n, 7))
    ours, theirs = topp.NaturalSpline(x, y), CubicSpline(x, y, bc_type="natural")
    at = np.concatenate([rng.uniform(-0.05, x[-1] + 0.05, 200), x])
    for order in (0, 1, 2):
        np.testing.assert_allclose(ours(at, order), theirs(at, order), rtol=1e-8, atol=1e-8)
    with pytest.raises(ValueError, match="order must be 0, 1 or 2"):
        ours(at, 3)


@pytest.mark.parametrize("distance", [0.05, 0.3, 1.5])
def test_toppra_one_joint_is_the_bang_bang_profile(distance):
    """A straight move of one joint: accelerate at the limit, cruise at the limit speed (if it is
    reached), brake at the limit; the time-optimal duration 2 sqrt(D / a) or D / v + v / a."""
    lim = TimingConfig().limits()
    j = 2
    v, a = lim.qd_max[j], lim.qdd_max[j]
    grid = np.linspace(0.0, distance, 400)
    d1 = np.zeros((len(grid), 7))
    d1[:, j] = 1.0
    sd = topp.time_optimal(d1, np.zeros_like(d1), grid, lim.qd_max, lim.qdd_max)
    expected = 2.0 * np.sqrt(distance / a) if distance < v * v / a else distance / v + v / a
    assert topp.grid_times(grid, sd)[-1] == pytest.approx(expected, rel=5e-3)
    assert sd.max() <= v * (1 + 1e-9) and sd[0] == 0.0 and sd[-1] == 0.0
    accel = np.diff(sd ** 2) / (2 * np.diff(grid))
    assert np.abs(accel).max() <= a * (1 + 1e-9)


def test_toppra_holds_a_path_without_motion():
    traj = parameterize_path(np.tile(HOME_Q, (3, 1)), dt=DT, limits=TimingConfig().limits())
    assert traj.q.shape == (1, 7) and np.array_equal(traj.q[0], HOME_Q)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_ruckig_segment_stays_on_the_straight_line_within_limits(seed):
    rng = np.random.default_rng(seed)
    q0 = HOME_Q + rng.uniform(-0.3, 0.3, 7)
    q1 = q0 + rng.uniform(-0.8, 0.8, 7)
    lim = TimingConfig().limits()
    traj = jerk_limited_segment(q0, q1, dt=DT, limits=lim)
    d = q1 - q0
    s = (traj.q - q0) @ d / (d @ d)
    off_line = traj.q - (q0 + np.outer(s, d))
    assert np.abs(off_line).max() < 1e-6  # phase synchronization: on the checked line
    assert np.all(np.diff(s) >= -1e-9)  # monotone
    fr = check_limits(traj.q, DT, limits=lim).fractions
    assert fr["qd"] <= 1.0 + 1e-6 and fr["qdd"] <= 1.0 + 1e-6
