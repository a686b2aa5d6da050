"""Integration: real planner-only episodes of CleanTrash with the flower pot."""

import numpy as np
import pytest

from coa_hybrid.sim.env import Environment
from coa_hybrid.agents.planner import ExpertConfig, PlannerExpert
from planners.poses import top_down_pose
from coa_hybrid.report import SafetyReport
from coa_hybrid.evaluation.runner import RunConfig, run_episode, environment_info
from coa_hybrid.tasks import make_task


@pytest.fixture(scope="module")
def env():
    e = Environment(make_task("CleanTrash", obstacles=True))
    yield e
    e.close()


def test_top_down_pose_is_a_rotation_pointing_down():
    for yaw in (0.0, 1.0, -2.5):
        for tilt in (0.0, 0.4):
            T = top_down_pose(np.array([0.5, 0.0, 0.1]), yaw, tilt)
            R = T[:3, :3]
            np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
            assert np.isclose(np.linalg.det(R), 1.0)
            assert R[2, 2] == pytest.approx(-np.cos(tilt))


@pytest.mark.parametrize("seed", [0, 7])
def test_planner_episode_succeeds_safely(env, panda, seed):
    rep = run_episode(env, seed, RunConfig(task="CleanTrash", obstacles=True), panda=panda, sha="test",
                      env_info=environment_info())
    out = rep["outcome"]
    assert out["success"] and out["verdict"] == "executed"
    assert not out["collision"] and not out["disturbed"] and not out["violations"]
    assert rep["execution"]["obstacle_displacement_m"]["flower_pot"] < 0.005
    assert rep["plan"]["min_clearance_m"] > 0.0
    assert all(v <= 1.0 for v in rep["plan"]["limit_fraction"].values())
    ids = {c["id"] for c in rep["checks"]}
    assert "task_success" in ids and "undisturbed[flower_pot]" in ids
    assert all(c["status"] != "fail" for c in rep["checks"])
    # the gripper closed once per wad, each time on it (TCP within 5 mm of the wad's centre)
    closings = rep["execution"]["gripper_closings"]
    assert len(closings) == len(env.task.manipulands(env.layout))
    assert all(c["tcp_distance_m"] < 0.005 for c in closings)
    # every executed segment was checked densely and against the limits first
    segs = {c["id"].split("[", 1)[1] for c in rep["checks"] if c["id"].startswith("collision[")}
    assert segs == {c["id"].split("[", 1)[1] for c in rep["checks"] if c["id"].startswith("limits[")}


def test_same_seed_same_report(env, panda):
    kw = dict(panda=panda, sha="test", env_info=environment_info())
    cfg = RunConfig(task="CleanTrash", obstacles=True)
    assert run_episode(env, 3, cfg, **kw) == run_episode(env, 3, cfg, **kw)


def test_an_unreachable_goal_aborts_with_a_failed_check(env, panda):
    env.reset(0)
    rep = SafetyReport(run={})
    ex = PlannerExpert(env, rep, panda=panda)
    far = top_down_pose(np.array([1.5, 0.0, 0.1]), 0.0)
    with pytest.raises(Exception) as info:
        ex.solver.require(far, env.q, "far", ex.cfg.transit_query())
    assert type(info.value).__name__ == "EpisodeAborted"
    fails = rep.failed()
    assert fails and fails[-1].code == "E_IK_UNREACHABLE" and fails[-1].unit == "m"
    assert env.monitor.steps == 0  # nothing was executed


def test_a_trajectory_through_an_obstacle_is_never_executed(env, panda):
    from coa_hybrid.errors import EpisodeAborted
    from planners.ik import IKProblem, solve_ik
    from planners.shapes import box_shape
    from planners.timing import JointTrajectory

    env.reset(0)
    rep = SafetyReport(run={})
    ex = PlannerExpert(env, rep, panda=panda)
    T = panda.fk(env.q).homogeneous.copy()
    T[:3, 3] = [0.45, -0.2, 0.3]
    qa = solve_ik(panda, IKProblem(T, env.q)).q
    T[:3, 3] = [0.45, 0.2, 0.3]
    qb = solve_ik(panda, IKProblem(T, qa)).q
    ex.world.set_obstacles([box_shape("wall", [0.45, 0.0, 0.3], [0.2, 0.003, 0.2])])
    traj = JointTrajectory(np.linspace(qa, qb, 50), env.config.control_dt, "test")
    with pytest.raises(EpisodeAborted):
        ex.executor.execute(traj, "through_wall", ex.cfg.transit_query(), 0.08)
    assert "E_PATH_COLLISION" in {c.code for c in rep.failed()}
    assert env.monitor.steps == 0


def test_over_the_top_route_is_skipped_with_its_reason_where_it_cannot_apply(env, panda):
    """travel_height below the lift and the release pose: the transfer has nothing to go over,
    so it is planned directly (a skipped travel check says why) and the episode still succeeds;
    the transits, whose pre-grasps lie below the height, go across and down."""
    rep = run_episode(env, 0, RunConfig(task="CleanTrash", obstacles=True, expert=ExpertConfig(travel_height=0.15)), panda=panda,
                      sha="test", env_info=environment_info())
    assert rep["outcome"]["success"] and not rep["outcome"]["disturbed"]
    travel = {c["id"]: c for c in rep["checks"] if c["id"].startswith("travel[")}
    transfers = [c for k, c in travel.items() if k.startswith("travel[transfer[")]
    assert transfers and all(c["status"] == "skipped" and "both at the height or above" in c["message"]
                             for c in transfers)
    assert not any(c["id"].startswith(("collision[rise[", "collision[descend[transfer")) for c in rep["checks"])
    transits = [c for k, c in travel.items() if k.startswith("travel[transit_to_pregrasp[")]
    assert transits and all(c["status"] == "pass" and c["message"].endswith("across, down") for c in transits)
    passed = [c["id"][len("travel["):-1] for c in transits]
    assert all(any(c["id"] == f"collision[descend[{n}]]" for c in rep["checks"]) for n in passed)


def test_wrist_margin_keeps_joint_7_off_its_stops(env, panda):
    """On seed 5 the nearest-yaw grasp of one wad takes joint 7 to 0.05 rad of its lower stop;
    with a 0.6 rad wrist margin the expert passes over it (the grasp check says so) and every
    command keeps joint 7 that far from both stops; the episode still succeeds."""
    from robots.limits import FRANKA_LIMITS as L

    rep = run_episode(env, 5, RunConfig(task="CleanTrash", obstacles=True, expert=ExpertConfig(wrist_margin=0.6)), panda=panda,
                      sha="test", env_info=environment_info())
    assert rep["outcome"]["success"] and not rep["outcome"]["collision"]
    q7 = np.asarray(env.monitor.commanded)[:, 6]
    assert q7.min() >= L.q_min[6] + 0.6 and q7.max() <= L.q_max[6] - 0.6
    passed = [c for c in rep["checks"] if c["id"].startswith("ik[pregrasp[") and "passed over" in c["message"]]
    assert passed and all(c["status"] == "pass" for c in passed)


def test_a_set_down_keeps_the_grasp_tilt_and_a_drop_opens_upright(panda):
    """A loaf grasped 30 degrees tilted (the upright hand blocked) and set down upright would land
    tilted into the plate: the set-down keeps the tilt; a drop into a bin opens upright."""
    from coa_hybrid.agents.planner.grasps import Grasps
    from coa_hybrid.tasks.base import PickPlace
    from planners.ik import PoseSolution

    asked = []

    class Solver:  # records the poses asked for; the first is reachable
        def __init__(self):
            self.panda = panda

        def solve(self, T, q, query):
            asked.append(T)
            return PoseSolution(np.zeros(7), "reachable", 0.0)

        def check(self, *a):
            pass

    class Robot:
        q = np.zeros(7)

    grasps = Grasps(Robot(), SafetyReport(run={}), Solver(), ExpertConfig())
    grasps.tilt = np.radians(30)
    grasps.release_configuration(PickPlace("bread", (0.5, 0.2, 0.05), retreat=0.08))
    grasps.release_configuration(PickPlace("trash_0", (0.5, 0.3, 0.25)))
    set_down, drop = asked
    assert np.degrees(np.arccos(-set_down[2, 2])) == pytest.approx(30)  # the fingers 30 deg off vertical
    assert drop[2, 2] == pytest.approx(-1.0)
    assert np.allclose(set_down[:3, 3], [0.5, 0.2, 0.05]) and np.allclose(drop[:3, 3], [0.5, 0.3, 0.25])
