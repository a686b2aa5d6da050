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


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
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
