"""Every code in the report's codes tables is reached by a test through the code that produces it
(issue 38). This file reaches those no other test did: the verifier's object, grasp, spatial and
movement refusals, the planner's IK, planning, limit and speed refusals, and a grasp that closes
on nothing or an object that leaves the hand (faults injected into the simulator mid-episode).
The last test checks the tables against the whole suite."""

import re
from pathlib import Path

import mujoco
import numpy as np
import pytest

from coa_hybrid.agents.planner import ExpertConfig, PlannerExpert
from coa_hybrid.errors import EpisodeAborted
from coa_hybrid.evaluation.runner import RunConfig, environment_info, run_episode
from coa_hybrid.report import FailureCategory, SafetyReport
from coa_hybrid.sim.env import EnvConfig, Environment
from coa_hybrid.sim.scene import TABLE, mirror_shapes
from coa_hybrid.tasks import make_task
from planners.collision import CollisionQuery, CollisionWorld
from planners.ompl_planner import PlannerConfig
from planners.shapes import Shape
from planners.timing import JointTrajectory, jerk_limited_segment
from planners.verify import ChainVerifier
from robots.limits import FRANKA_LIMITS, HOME_Q

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def env():
    e = Environment(make_task("CleanTrash", obstacles=True), EnvConfig())
    yield e
    e.close()


@pytest.fixture()
def scene(env, panda):
    env.reset(0)
    world = CollisionWorld(panda, support=TABLE)
    world.set_obstacles(mirror_shapes(env.model, env.data))
    return env, world, ChainVerifier(panda, world)


def _code(report: SafetyReport, check_id: str) -> str:
    return next(c.code for c in report.checks if c.id == check_id)


# ---- the verifier ------------------------------------------------------------------------------
def test_the_verifier_refuses_a_missing_or_outside_box_and_an_unseen_object(scene):
    v = scene[2]
    seg = {"trash_0": (48.0, 55.0, 54.0, 62.0)}
    assert v.verify_object(None, (128, 128), seg).code == "E_OBJECT_MISSING"
    assert v.verify_object((130.0, 130.0, 140.0, 140.0), (128, 128), seg).code == "E_BOX_OUTSIDE"
    assert v.verify_object((47.0, 54.0, 55.0, 62.0), (128, 128), {}).code == "E_OBJECT_NOT_SEEN"


def test_the_verifier_refuses_an_unreachable_grasp_and_says_what_it_adjusted(scene):
    env, _, v = scene
    high = v.verify_grasp(np.array([[0.3, 0.0, 1.1]]), HOME_Q, "trash_0")  # within the reach circle, 1 m up
    assert high.status == "rejected" and high.code == "E_GRASP_UNREACHABLE" and high.q is None
    p = env.object_position("trash_0")
    point_only = v.verify_grasp(np.array([p + [0, 0, 0.01]]), HOME_Q, "trash_0")  # no pads: no closing axis
    assert point_only.status == "refined" and point_only.code == "R_GRASP_ADJUSTED"
    assert "no closing axis" in point_only.reason and point_only.q.shape == (2, 7)


def test_the_verifier_refuses_no_placement_points(scene):
    env, _, v = scene
    region = env.task.placement_region(env.layout, "trash_0")
    lo = np.array([*(np.array(region.centre_xy) - region.half_xy), region.z - 0.01])
    hi = np.array([*(np.array(region.centre_xy) + region.half_xy), region.z + 0.01])
    r = v.verify_spatial(np.zeros((0, 3)), lo, hi, object_shapes=[], reference=np.zeros(3), obstacles=[],
                         release_height=0.2, q_current=HOME_Q)
    assert r.status == "rejected" and r.code == "E_SPATIAL_MISSING"


def test_the_verifier_refuses_a_movement_from_inside_the_margin_or_into_the_pot(scene, pose_q):
    env, world, v = scene
    pot = np.array([*env.layout.pot_xy, 0.06])
    q_in = pose_q(pot, pose_q(pot + [0, 0, 0.3]))
    start = v.verify_movement(np.array([pot, pot + [0, 0, 0.2]]), q_in, CollisionQuery())
    assert start.code == "E_START_IN_COLLISION"
    tcp = np.asarray(env.tcp_pose())[:3, 3]
    into = v.verify_movement(np.array([tcp, pot]), HOME_Q, CollisionQuery())
    assert into.status == "rejected" and into.code == "E_MOVEMENT_UNSAFE"


# ---- the planner -------------------------------------------------------------------------------
@pytest.fixture()
def expert(env, panda):
    env.reset(0)
    return PlannerExpert(env, SafetyReport(run={}), ExpertConfig(planner=PlannerConfig(max_checks=200)), panda=panda)


def test_the_planner_refuses_an_ik_goal_in_the_pot_and_a_plan_to_it(expert, env, pose_q):
    pot = np.array([*env.layout.pot_xy, 0.06])
    T = expert.panda.fk(HOME_Q).homogeneous.copy()
    T[:3, 3] = pot
    expert.sync_world()
    with pytest.raises(EpisodeAborted) as e:
        expert.solver.require(T, HOME_Q, "in_pot", CollisionQuery())
    assert e.value.category == FailureCategory.IK_FAILED and _code(expert.report, "ik[in_pot]") == "E_IK_COLLISION"
    with pytest.raises(EpisodeAborted) as e:
        expert.motions.move_to(pose_q(pot, pose_q(pot + [0, 0, 0.3])), "to_pot", CollisionQuery())
    assert e.value.category == FailureCategory.PLAN_FAILED
    assert _code(expert.report, "plan[to_pot]") == "E_GOAL_IN_COLLISION"


def test_the_planner_refuses_to_start_inside_an_obstacle_and_reports_a_search_that_fails(expert, env, pose_q):
    tcp = np.asarray(env.tcp_pose())[:3, 3]
    shapes = mirror_shapes(env.model, env.data)
    expert.motions.sync = lambda: None  # the world as set here
    crate = np.eye(4)
    crate[:3, 3] = tcp
    expert.world.set_obstacles(shapes + [Shape("crate", "box", (0.06, 0.06, 0.06), crate)])
    with pytest.raises(EpisodeAborted):
        expert.motions.move_to(pose_q([0.4, -0.3, 0.3]), "out_of_the_crate", CollisionQuery())
    assert _code(expert.report, "plan[out_of_the_crate]") == "E_START_IN_COLLISION"
    # a wall from 20 cm off the base axis outwards, higher than the arm reaches: turning joint 1
    # from home to behind the robot (the other way round is past its stop) leaves only the arm
    # folded upright, which 200 state checks do not find
    yaw = -1.25
    wall = np.eye(4)
    wall[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    wall[:3, 3] = [0.55 * np.cos(yaw), 0.55 * np.sin(yaw), 0.8]
    expert.world.set_obstacles(shapes + [Shape("wall", "box", (0.35, 0.02, 0.8), wall)])
    behind = HOME_Q.copy()
    behind[0] = -2.5
    assert expert.world.is_valid(behind, CollisionQuery()) and expert.world.is_valid(HOME_Q, CollisionQuery())
    with pytest.raises(EpisodeAborted):
        expert.motions.move_to(behind, "behind_the_wall", CollisionQuery())
    assert _code(expert.report, "plan[behind_the_wall]") == "E_PLAN_FAILED"


def test_the_planner_refuses_a_trajectory_past_a_joint_stop_or_too_fast_at_the_hand(expert, env):
    s = (1 - np.cos(np.linspace(0.0, np.pi, 400))) / 2  # a slow, smooth ramp 5 cm past joint 7's stop
    over = HOME_Q + np.outer(s, np.eye(7)[6] * (FRANKA_LIMITS.q_max[6] + 0.05 - HOME_Q[6]))
    with pytest.raises(EpisodeAborted):
        expert.executor.execute(JointTrajectory(over, 0.02, "test"), "past_the_stop", CollisionQuery(), 0.08)
    assert _code(expert.report, "limits[past_the_stop]") == "E_LIMIT_Q"
    q0 = np.array([-1.601, 0.341, 0.17, -1.731, 0.458, 3.02, -1.609])
    q1 = np.array([-0.016, -1.377, 0.075, -0.726, 2.839, 1.778, -1.158])
    fast = jerk_limited_segment(q0, q1, dt=0.02, limits=FRANKA_LIMITS)  # every joint within its limits
    with pytest.raises(EpisodeAborted):
        expert.executor.execute(fast, "swing", CollisionQuery(), 0.08)
    check = next(c for c in expert.report.checks if c.id == "cartesian[swing]")
    assert check.code == "E_LIMIT_CARTESIAN_V" and check.value > check.threshold == FRANKA_LIMITS.cartesian_v_max


# ---- faults injected mid-episode ------------------------------------------------------------------
class _Teleport:
    """An observer that moves the trash away when `when(env, agent)` first holds."""

    def __init__(self, env, when):
        self.env, self.when, self.done = env, when, False

    def on_step(self, agent) -> None:
        if not self.done and self.when(self.env, agent):
            m, d = self.env.model, self.env.data
            adr = m.jnt_qposadr[m.body("trash_0").jntadr[0]]
            d.qpos[adr:adr + 3] = [0.3, -0.45, 0.03]  # onto the table, out of the hand's way
            d.qvel[m.body("trash_0").dofadr[0]:m.body("trash_0").dofadr[0] + 6] = 0.0
            mujoco.mj_forward(m, d)
            self.done = True

    def finish(self, report) -> None: ...


def _planner_episode(env, panda, when) -> dict:
    cfg = RunConfig(task="CleanTrash", obstacles=True, mode="planner", time_limit=40.0)
    return run_episode(env, 0, cfg, panda=panda, sha="test", env_info=environment_info(),
                       observers=[lambda e: _Teleport(e, when)])


def test_fingers_that_close_on_nothing_and_a_wad_that_leaves_the_hand_are_reported(env, panda):
    def near_and_open(e, agent):
        tcp = e.tcp_pose()[:3, 3]
        return agent.target == "trash_0" and not agent.holding and np.linalg.norm(
            tcp - e.object_position("trash_0")) < 0.03

    rep = _planner_episode(env, panda, near_and_open)
    missed = [c for c in rep["checks"] if c["id"] == "grasp[trash_0]" and c["code"] == "E_GRASP_MISSED"]
    assert missed and missed[0]["status"] == "fail"

    def carried_high(e, agent):
        return agent.holding and e.tcp_pose()[2, 3] > 0.25

    rep = _planner_episode(env, panda, carried_high)
    dropped = [c for c in rep["checks"] if c["id"] == "holding[trash_0]"]
    assert dropped and dropped[0]["status"] == "fail" and dropped[0]["code"] == "E_OBJECT_DROPPED"


# ---- the tables against the suite ----------------------------------------------------------------
#: codes the tables list that no control step can produce, and why
UNREACHABLE = {
    "E_LIMIT_QDDD": "at 50 Hz a jerk over the Franka limit (7500 rad/s^3) needs an acceleration step "
                    "over 150 rad/s^2, ten times the acceleration limit, which is always the worse ratio",
}


def test_every_code_in_the_tables_is_reached_by_some_test():
    docs = (ROOT / "docs" / "report.md").read_text() + (ROOT / "README.md").read_text()
    codes = set(re.findall(r"`([ER]_[A-Z0-9_]*[A-Z0-9])`", docs))
    assert len(codes) > 40
    suite = "".join(p.read_text() for p in (ROOT / "tests").glob("test_*.py") if p.name != "test_codes.py")
    suite += Path(__file__).read_text().split("# ---- the tables against the suite")[0]
    unreached = sorted(c for c in codes if c not in suite and c not in UNREACHABLE)
    assert not unreached, f"codes no test reaches: {unreached}"
