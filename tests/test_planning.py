import numpy as np
import pytest

from planners.collision import CollisionWorld
from planners.ik import IKProblem, solve_ik
from planners.ompl_planner import PLANNERS, PlannerConfig, plan_joint_path
from planners.path import check_path
from planners.shapes import box_shape
from robots.limits import HOME_Q


@pytest.fixture(scope="module")
def wall_world(panda):
    w = CollisionWorld(panda)
    w.set_obstacles([box_shape("table", [0.35, 0.0, -0.02], [0.65, 0.75, 0.02]),
                     box_shape("wall", [0.5, 0.0, 0.15], [0.15, 0.005, 0.15])])
    return w


def _q(panda, xyz):
    T = panda.fk(HOME_Q).homogeneous.copy()
    T[:3, 3] = xyz
    res = solve_ik(panda, IKProblem(T, HOME_Q))
    assert res.ok
    return res.q


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_planned_paths_are_collision_free_when_rechecked_densely(panda, wall_world, seed):
    rng = np.random.default_rng(seed)
    a = _q(panda, [rng.uniform(0.4, 0.6), rng.uniform(-0.3, -0.22), rng.uniform(0.12, 0.2)])
    b = _q(panda, [rng.uniform(0.4, 0.6), rng.uniform(0.22, 0.3), rng.uniform(0.12, 0.2)])
    assert wall_world.is_valid(a) and wall_world.is_valid(b)
    assert not check_path(wall_world, np.stack([a, b])).ok  # the straight line goes through the wall
    res = plan_joint_path(a, b, wall_world.is_valid, seed=seed)
    assert res.ok and res.states_checked > 0
    np.testing.assert_allclose(res.path[0], a)
    np.testing.assert_allclose(res.path[-1], b)
    chk = check_path(wall_world, res.path, resolution=0.002)
    assert chk.ok and chk.min_clearance > 0


def test_same_seed_same_path(panda, wall_world):
    a, b = _q(panda, [0.5, -0.25, 0.15]), _q(panda, [0.5, 0.25, 0.15])
    p1 = plan_joint_path(a, b, wall_world.is_valid, seed=7).path
    p2 = plan_joint_path(a, b, wall_world.is_valid, seed=7).path
    np.testing.assert_array_equal(p1, p2)


def test_invalid_start_and_goal_are_statuses(panda, wall_world):
    bad = HOME_Q.copy()
    bad[1] = 1.2  # into the table
    assert plan_joint_path(bad, HOME_Q, wall_world.is_valid).status == "invalid_start"
    assert plan_joint_path(HOME_Q, bad, wall_world.is_valid).status == "invalid_goal"


def test_planner_is_selectable(panda, wall_world):
    assert "RRT" in PLANNERS
    a, b = _q(panda, [0.5, -0.25, 0.15]), _q(panda, [0.5, 0.25, 0.15])
    res = plan_joint_path(a, b, wall_world.is_valid, config=PlannerConfig(planner="RRT"), seed=3)
    assert res.ok and check_path(wall_world, res.path).ok


def test_config_rejects_coarse_resolution_and_unknown_planners():
    with pytest.raises(ValueError, match="resolution"):
        PlannerConfig(resolution=0.1)
    with pytest.raises(ValueError, match="planner must be one of"):
        PlannerConfig(planner="AStar")
