"""NailHammer: seeded layouts, the nail's slide (a light push does not move it, a firm one does), the
success, drop and disturbance predicates on hand-built states, the strike goals, the grasp between
the pads (the handle, not the head), and a planner episode."""

import json

import mujoco
import numpy as np
import pytest

from coa_hybrid.agents.planner.grasps import Grasps
from coa_hybrid.cli import main
from coa_hybrid.sim.env import Environment
from coa_hybrid.sim.scene import mirror_shapes
from coa_hybrid.tasks import Strike, make_task
from coa_hybrid.tasks.nail_hammer import (BACKOFF, BLOCK, CAN, CAN_RADIUS, DRIVEN, FACE_CLEAR, HAMMER, HANDLE_HALF,
                                          NAIL, NAIL_FRICTION, PROUD, STRIKE_PAST, nail_face, strike_direction)
from tests.scenes import hold, put


def _drive_to(env, depth: float) -> None:
    j = env.model.joint(f"{NAIL}_slide")
    env.data.qpos[j.qposadr[0]] = depth
    env.data.qvel[j.dofadr[0]] = 0
    mujoco.mj_forward(env.model, env.data)


@pytest.mark.parametrize("seed", range(20))
def test_layouts_are_seeded_and_the_can_stands_clear(seed):
    task = make_task("NailHammer", obstacles=True)
    a, b = (task.sample_layout(np.random.default_rng(seed)) for _ in range(2))
    assert a == b and a.can_xy is not None
    assert make_task("NailHammer").sample_layout(np.random.default_rng(seed)).can_xy is None
    assert a.hammer_xy[1] < a.block_xy[1] - 0.3  # the hammer on the right, the block on the left
    can = np.array(a.can_xy)
    assert np.linalg.norm(can - a.hammer_xy) > CAN_RADIUS + 0.16
    assert np.linalg.norm(can - nail_face(a)[:2]) > CAN_RADIUS + 0.22
    d = strike_direction(a)
    assert d[1] > 0.9 and abs(np.linalg.norm(d) - 1) < 1e-12  # the nail points at the robot's right


def test_the_nail_sticks_out_of_the_block_and_only_a_firm_push_drives_it():
    env = Environment(make_task("NailHammer"))
    env.reset(3)
    lay, task = env.layout, env.task
    assert np.allclose(env.object_position(NAIL), nail_face(lay), atol=5e-4)  # the block settles
    assert task.depth(env.model, env.data) == pytest.approx(0.0, abs=1e-6)
    nail = env.model.body(NAIL).id
    d = strike_direction(lay)
    env.data.xfrc_applied[nail, :3] = 0.5 * NAIL_FRICTION * d  # a light push: friction holds it
    hold(env, 25)
    assert task.depth(env.model, env.data) < 1e-4
    env.data.xfrc_applied[nail, :3] = 3 * NAIL_FRICTION * d
    hold(env, 25)
    assert task.depth(env.model, env.data) > 0.005
    env.data.xfrc_applied[nail, :3] = 0
    left = task.depth(env.model, env.data)
    hold(env, 25)
    assert task.depth(env.model, env.data) == pytest.approx(left, abs=1e-4)  # it stays where it was driven
    assert not env.disturbed()  # the block stands still
    env.close()


def test_success_needs_the_nail_driven_and_the_hammer_never_dropped():
    env = Environment(make_task("NailHammer", obstacles=True))
    env.reset(5)
    lay, task = env.layout, env.task
    (goal,) = task.pick_place_goals(env.model, env.data, lay)
    assert isinstance(goal, Strike) and goal.obj == HAMMER and goal.target == NAIL
    d, face = strike_direction(lay), nail_face(lay)
    assert np.allclose(np.array(goal.start_xyz), face - BACKOFF * d, atol=5e-4)
    assert np.allclose(np.array(goal.end_xyz), face + STRIKE_PAST * d, atol=5e-4)
    assert goal.set_down[:2] == lay.hammer_xy
    _drive_to(env, DRIVEN - 0.004)  # nearly driven: the strike stops short of the block's face
    (goal,) = task.pick_place_goals(env.model, env.data, lay)
    past = float((np.array(goal.end_xyz) - env.object_position(NAIL)) @ d)
    assert 0 < past < STRIKE_PAST and PROUD - (DRIVEN - 0.004) - past == pytest.approx(FACE_CLEAR)
    assert not env.success()
    _drive_to(env, DRIVEN + 0.001)
    hold(env, 5)
    assert env.success() and task.pick_place_goals(env.model, env.data, lay) == []
    assert [c[1] for c in task.outcome_checks(env.model, env.data, lay)] == [True, True]
    put(env, HAMMER, [0.45, -0.25, 0.25])  # in the air, touching nothing: it falls
    hold(env, 10)
    assert task.dropped and not env.success()
    assert [c[0] for c in task.outcome_checks(env.model, env.data, lay) if not c[1]] == ["hammer_not_dropped"]
    env.reset(5)
    assert not env.task.dropped  # a new episode
    assert set(env.protected()) == {BLOCK, CAN} and not env.disturbed()
    env.data.qpos[env.model.joint(f"{BLOCK}_free").qposadr[0]] += 0.01
    env.step(np.concatenate([env.commanded_q, [0.08]]))
    assert "moved" in env.disturbed()[BLOCK]
    env.close()


def test_a_set_down_is_not_a_drop():
    env = Environment(make_task("NailHammer"))
    env.reset(2)
    p = env.object_position(HAMMER)
    put(env, HAMMER, [p[0], p[1], p[2] + 0.016], env.data.xquat[env.model.body(HAMMER).id].copy())
    hold(env, 25)
    assert not env.task.dropped and env.object_position(HAMMER)[2] == pytest.approx(HANDLE_HALF[2], abs=2e-3)
    env.close()


def test_the_grasp_width_is_the_handle_between_the_pads_not_the_head():
    env = Environment(make_task("NailHammer"))
    env.reset(0)
    shapes = mirror_shapes(env.model, env.data, {HAMMER})
    grip, yaw = env.object_position(HAMMER), env.layout.hammer_yaw
    # fingers closing across the handle (the TCP x axis along it: yaw = the hammer's): the handle only
    assert Grasps.closing_width(shapes, grip, yaw) == pytest.approx(2 * HANDLE_HALF[1], abs=1e-6)
    # closing along the handle: its whole length is between the pads, too wide for the hand
    assert Grasps.closing_width(shapes, grip, yaw + np.pi / 2) > 0.15
    env.close()


@pytest.mark.slow
def test_planner_episode_drives_the_nail(tmp_path):
    assert main(["run", "--task", "NailHammer", "--obstacles", "--mode", "planner", "--seed", "1000",
                 "--out", str(tmp_path / "r"), "--quiet"]) == 0
    rep = json.loads((tmp_path / "r" / "episode_0000.json").read_text())
    assert rep["outcome"]["success"] and not rep["outcome"]["disturbed"] and not rep["execution"]["contacts"]
    assert all(c["status"] != "fail" for c in rep["checks"])
    ids = [c["id"] for c in rep["checks"]]
    assert {"grasp[hammer]", "ik[strike[nail]]", "collision[strike[nail]]", "nail_driven", "hammer_not_dropped",
            "undisturbed[block]", "undisturbed[paint_can]", "ik[release[hammer]]"} <= set(ids)
    assert ids.count("collision[strike[nail]]") >= 3  # a strike drives it some millimetres, not all the way
