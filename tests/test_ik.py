import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planners.ik import IKProblem, solve_ik, solve_ik_restarts
from robots.limits import FRANKA_LIMITS, HOME_Q, PLANNING_INSET

LO = FRANKA_LIMITS.q_min + PLANNING_INSET
HI = FRANKA_LIMITS.q_max - PLANNING_INSET


def _rotation_error(R_a, R_b):
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


@pytest.mark.parametrize("solver", ["compiled", "daqp", "osqp"])
def test_reaches_random_reachable_poses(panda, rng, solver):
    n_ok = 0
    for _ in range(25):
        q_true = rng.uniform(LO, HI)
        T = panda.fk(q_true).homogeneous
        res = solve_ik_restarts(panda, IKProblem(T, HOME_Q), rng=rng, solver=solver)
        if not res.ok:
            continue
        n_ok += 1
        T_got = panda.fk(res.q)
        assert np.linalg.norm(T_got.translation - T[:3, 3]) < 1e-3
        assert _rotation_error(T_got.rotation, T[:3, :3]) < 0.01
        assert np.all(res.q >= LO - 1e-9) and np.all(res.q <= HI + 1e-9)
    assert n_ok >= 24


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_ik_from_a_nearby_seed_converges_and_stays_in_limits(panda, seed):
    rng = np.random.default_rng(seed)
    q_true = rng.uniform(LO + 0.2, HI - 0.2)
    q0 = np.clip(q_true + rng.normal(0, 0.1, 7), LO, HI)
    res = solve_ik(panda, IKProblem(panda.fk(q_true).homogeneous, q0))
    assert res.ok, (res.position_error, res.orientation_error)
    assert np.all(res.q >= LO - 1e-9) and np.all(res.q <= HI + 1e-9)


def test_unreachable_pose_is_reported_not_faked(panda):
    T = np.eye(4)
    T[:3, 3] = [2.0, 0.0, 0.5]  # 2 m away: out of reach
    res = solve_ik(panda, IKProblem(T, HOME_Q))
    assert not res.ok and res.position_error > 0.5


def test_bad_problem_is_rejected(panda):
    with pytest.raises(ValueError, match="T_world_target"):
        IKProblem(np.eye(3), HOME_Q)
    with pytest.raises(ValueError, match="IK solver"):
        solve_ik(panda, IKProblem(np.eye(4), HOME_Q), solver="cvxopt")


def test_the_direct_daqp_call_is_what_qpsolvers_would_return(rng):
    """The IK's QP goes to daqp directly (qpsolvers' wrapping cost a fifth of an IK); the same
    problem through qpsolvers gives the same step, bit for bit, and None where it finds none."""
    import qpsolvers

    from planners.ik import _solve_qp

    for _ in range(50):
        J = rng.normal(size=(6, 7))
        P = J.T @ J + 1e-3 * np.eye(7)
        c = rng.normal(size=7)
        lb, ub = -rng.uniform(0.01, 0.2, 7), rng.uniform(0.01, 0.2, 7)
        np.testing.assert_array_equal(_solve_qp(P, c, lb, ub, "daqp"), qpsolvers.solve_qp(P, c, lb=lb, ub=ub,
                                                                                           solver="daqp"))
    infeasible = (np.eye(7), np.zeros(7), np.full(7, 0.1), np.full(7, -0.1))  # lb > ub
    assert _solve_qp(*infeasible, "daqp") is None and qpsolvers.solve_qp(*infeasible[:2], lb=infeasible[2],
                                                                            ub=infeasible[3], solver="daqp") is None


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 2**31 - 1), st.booleans(), st.booleans())
def test_the_compiled_solver_takes_the_reference_solvers_steps(panda, seed, at_stops, far):
    """The compiled IK solves the same QP each iteration as the daqp reference (an exact active-set
    method for the joint box): the same verdict, and where both converge the same joints, also with
    joints at their stops and with poses out of reach."""
    rng = np.random.default_rng(seed)
    q_true = rng.uniform(LO, HI)
    if at_stops:
        m = rng.random(7) < 0.4
        q_true[m] = np.where(rng.random(m.sum()) < 0.5, LO[m], HI[m])
    T = panda.fk(q_true).homogeneous.copy()
    if far:
        T[:3, 3] += rng.normal(0.0, 0.3, 3)
    problem = IKProblem(T, np.clip(q_true + rng.normal(0, 0.3, 7), LO, HI), q_posture=HOME_Q if seed % 2 else None)
    ref, got = solve_ik(panda, problem, solver="daqp"), solve_ik(panda, problem, solver="compiled")
    assert got.ok == ref.ok
    assert np.all(got.q >= LO - 1e-12) and np.all(got.q <= HI + 1e-12)
    if ref.ok:
        # the same iterates to rounding; at the stops rounding can end the loop one step apart
        np.testing.assert_allclose(got.q, ref.q, atol=1e-3)
        assert abs(got.iterations - ref.iterations) <= 2


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_compiled_box_qp_is_the_optimum(seed):
    """The compiled box QP against daqp on random problems with bounds on both sides of zero."""
    from planners.ik import _box_qp, _solve_qp

    rng = np.random.default_rng(seed)
    J = rng.normal(size=(6, 7))
    P = J.T @ J + rng.uniform(1e-6, 1e-2) * np.eye(7)
    c = rng.normal(size=7) * rng.uniform(0.01, 10)
    lb, ub = -rng.uniform(0.0, 0.3, 7), rng.uniform(0.0, 0.3, 7)
    x = np.empty(7)
    assert _box_qp(P, c, lb, ub, x)
    assert np.all(x >= lb) and np.all(x <= ub)
    ref = _solve_qp(P, c, lb, ub, "daqp")
    f = lambda v: 0.5 * v @ P @ v + c @ v  # noqa: E731
    assert f(x) <= f(ref) + 1e-9 * max(1.0, abs(f(ref)))
    np.testing.assert_allclose(x, ref, atol=1e-6)


def test_rotation_log_near_a_half_turn():
    """The compiled rotation vector of rotations near and at pi (where the axis comes from the diagonal)."""
    import pinocchio as pin

    from planners.ik import _log3

    rng = np.random.default_rng(3)
    for angle in (0.0, 1e-9, 1e-5, 0.5, np.pi - 1e-3, np.pi - 1e-6, np.pi):
        for _ in range(5):
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            R = pin.exp3(angle * axis)
            w = _log3(R)
            np.testing.assert_allclose(pin.exp3(w), R, atol=1e-9)
            assert np.linalg.norm(w) == pytest.approx(angle, abs=1e-9)
