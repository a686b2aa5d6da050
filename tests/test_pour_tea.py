"""PourTea: seeded layouts (the handle facing the robot), the tea (in the pot at the start, no contact
with the robot, no obstacle of the planner), the success predicate on hand-built states (the cup on
the tray, upright, the tea in it), the goals in order, the grasp on the handle, and a planner episode."""

import json

import numpy as np
import pytest

from coa_hybrid.agents.planner.grasps import Grasps
from coa_hybrid.cli import main
from coa_hybrid.sim.env import Environment
from coa_hybrid.sim.scene import mirror_shapes
from coa_hybrid.tasks import PickPlace, Pour, make_task
from coa_hybrid.tasks.pour_tea import (CUP, CUP_HALF_HEIGHT, HANDLE_HALF_Y, JAR, JAR_CLEAR, JAR_RADIUS, POT, POT_YAW,
                                       TEA, TEA_COUNT, TEA_IN, TRAY, TRAY_HALF)
from robots.mujoco_panda import ROBOT_CONAFFINITY, ROBOT_CONTYPE
from tests.scenes import hold, put


def _cup_on_tray(env) -> np.ndarray:
    t = env.object_position(TRAY)
    p = np.array([t[0], t[1], t[2] + TRAY_HALF[2] + CUP_HALF_HEIGHT + 0.002])
    put(env, CUP, p)
    hold(env, 20)
    return env.object_position(CUP)


@pytest.mark.parametrize("seed", range(20))
def test_layouts_are_seeded_and_the_handle_faces_the_robot(seed):
    task = make_task("PourTea", obstacles=True)
    a, b = (task.sample_layout(np.random.default_rng(seed)) for _ in range(2))
    assert a == b and a.jar_xy is not None
    assert make_task("PourTea").sample_layout(np.random.default_rng(seed)).jar_xy is None
    towards_base = np.arctan2(-a.pot_xy[1], -a.pot_xy[0])
    assert abs(np.angle(np.exp(1j * (a.pot_yaw - towards_base)))) <= POT_YAW + 1e-9
    for q, clear in zip((a.pot_xy, a.cup_xy, a.tray_xy), JAR_CLEAR):
        assert np.hypot(*(np.array(a.jar_xy) - q)) >= JAR_RADIUS + clear


def test_the_tea_starts_in_the_pot_and_is_no_obstacle():
    env = Environment(make_task("PourTea"))
    env.reset(0)
    m, d, task = env.model, env.data, env.task
    assert task.tea_in_pot(m, d) == TEA_COUNT and task.tea_in_cup(m, d) == 0
    hold(env, 25)
    assert task.tea_in_pot(m, d) == TEA_COUNT  # it stays in
    drops = [g for g in range(m.ngeom) if m.geom(g).name.startswith(f"{TEA}/")]
    assert len(drops) == TEA_COUNT
    for g in drops:  # no contact with the robot either way
        assert not (m.geom_contype[g] & ROBOT_CONAFFINITY) and not (ROBOT_CONTYPE & m.geom_conaffinity[g])
    assert TEA not in {s.name for s in mirror_shapes(m, d)}  # the planner does not see it
    grip = env.object_position(POT)  # the fingers close on the handle's bar, 12 mm across
    shapes = mirror_shapes(m, d, {POT})
    assert Grasps.closing_width(shapes, grip, env.layout.pot_yaw) == pytest.approx(2 * HANDLE_HALF_Y, abs=1e-3)
    env.close()


def test_success_needs_the_cup_upright_on_the_tray_with_the_tea_in_it():
    env = Environment(make_task("PourTea", obstacles=True))
    env.reset(3)
    m, d, task, lay = env.model, env.data, env.task, env.layout
    goals = task.pick_place_goals(m, d, lay)
    assert [type(g) for g in goals] == [PickPlace, Pour] and goals[0].obj == CUP and goals[1].obj == POT
    c = _cup_on_tray(env)
    assert task.cup_on_tray(m, d) and task.cup_upright(m, d) and not env.success()
    (pour,) = task.pick_place_goals(m, d, lay)
    assert isinstance(pour, Pour) and pour.into == CUP and np.allclose(pour.over_xyz[:2], c[:2])
    assert pour.over_xyz[2] > c[2] + CUP_HALF_HEIGHT  # the lip above the rim
    n = int(np.ceil(TEA_IN * TEA_COUNT))
    for i in range(n):  # that much tea in the cup: poured
        put(env, f"{TEA}_{i}", [c[0] + 0.01 * ((i % 3) - 1), c[1] + 0.01 * ((i // 3 % 3) - 1), c[2] + 0.01 * (i // 9)])
    hold(env, 30)
    assert task.tea_in_cup(m, d) >= n and env.success() and task.pick_place_goals(m, d, lay) == []
    assert [x[1] for x in task.outcome_checks(m, d, lay)] == [True, True, True]
    put(env, CUP, [c[0], c[1], c[2] + 0.04], (np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0))  # knocked over
    hold(env, 30)
    assert not task.cup_upright(m, d) and not env.success()
    assert set(env.protected()) == {JAR} and not env.disturbed()
    env.close()


@pytest.mark.slow
def test_planner_episode_pours_the_tea(tmp_path):
    assert main(["run", "--task", "PourTea", "--obstacles", "--mode", "planner", "--seed", "1000",
                 "--out", str(tmp_path / "r"), "--quiet"]) == 0
    rep = json.loads((tmp_path / "r" / "episode_0000.json").read_text())
    assert rep["outcome"]["success"] and not rep["outcome"]["disturbed"] and not rep["execution"]["contacts"]
    assert all(c["status"] != "fail" for c in rep["checks"])
    ids = {c["id"] for c in rep["checks"]}
    assert {"grasp[cup]", "grasp[teapot]", "ik[pour[teapot]]", "collision[pour[teapot]]", "collision[unpour[teapot]]",
            "cup_on_tray", "cup_upright", "tea_in_cup", "ik[release[teapot]]"} <= ids
