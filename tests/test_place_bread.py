"""PlaceBread: seeded layouts with room for the loaf, the success and disturbance predicates on
hand-built states, resting fruit, and planner episodes."""

import json

import numpy as np
import pytest

from coa_hybrid.cli import main
from tests.scenes import hold, put
from coa_hybrid.sim.env import Environment
from coa_hybrid.tasks import TASKS, make_task
from coa_hybrid.tasks.place_bread import (BREAD, FINGER_REACH, PLATE_RADIUS, PLATE_TOP, RIM, SPOT_CLEARANCE,
                                          best_spot, footprint_radius)


@pytest.mark.parametrize("seed", range(25))
def test_layouts_are_seeded_with_fruit_on_the_plate_and_room_for_the_loaf(seed):
    task = make_task("PlaceBread", obstacles=True)
    a, b = (task.sample_layout(np.random.default_rng(seed)) for _ in range(2))
    assert a == b and 2 <= len(a.fruits) <= 3
    assert len(make_task("PlaceBread").sample_layout(np.random.default_rng(seed)).fruits) == 1
    plate, spot = np.array(a.plate_xy), np.array(a.spot_xy)
    reach = footprint_radius(a.bread_half)
    assert reach >= FINGER_REACH
    assert np.hypot(*(spot - plate)) <= PLATE_RADIUS - reach - RIM  # the footprint stays inside the rim
    for f in a.fruits:
        assert np.hypot(*(np.array(f.xy) - plate)) + f.radius <= PLATE_RADIUS  # on the plate
        assert np.hypot(*(np.array(f.xy) - spot)) - f.radius >= reach + SPOT_CLEARANCE  # the spot is empty
    xy = np.array([f.xy for f in a.fruits])
    gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1)[~np.eye(len(xy), dtype=bool)]
    assert np.all(gaps > 0.04)


def test_the_spot_is_the_point_with_the_most_room():
    from coa_hybrid.tasks.place_bread import Fruit

    plate = np.array([0.5, 0.2])
    one = (Fruit("apple_0", "apple", (0.55, 0.2), 0.03, (1, 0, 0, 1)),)
    spot, room = best_spot(plate, one, 0.06)
    assert spot[0] < 0.5 and abs(spot[1] - 0.2) < 0.006  # across the plate from the fruit
    assert room == pytest.approx(np.hypot(*(spot - [0.55, 0.2])) - 0.03)


def test_success_needs_the_bread_on_the_plate_and_off_the_fruit():
    env = Environment(make_task("PlaceBread", obstacles=True))
    env.reset(3)
    assert not env.success() and TASKS["PlaceBread"].name == "PlaceBread"
    lay, hz = env.layout, env.layout.bread_half[2]
    put(env, BREAD, [*lay.spot_xy, PLATE_TOP + hz + 0.002])
    hold(env, 150)
    assert env.success() and not env.disturbed()
    assert env.task.pick_place_goals(env.model, env.data, lay) == []
    fruit = lay.fruits[0]  # on the plate, but resting against a fruit
    d = np.array(fruit.xy) - np.array(lay.plate_xy)
    d /= np.linalg.norm(d)
    put(env, BREAD, [*(np.array(fruit.xy) - d * (fruit.radius + lay.bread_half[1] + 0.0005)), PLATE_TOP + hz])
    env.step(np.concatenate([env.commanded_q, [0.08]]))
    assert env.task.touching_fruit(env.model, env.data, lay) == [fruit.name]
    assert not env.success()
    put(env, BREAD, [0.45, -0.2, hz + 0.002])  # back on the table
    hold(env, 150)
    assert not env.success()
    goals = env.task.pick_place_goals(env.model, env.data, lay)
    assert [g.obj for g in goals] == [BREAD] and goals[0].retreat > 0


def test_nudging_a_fruit_disturbs_it_and_the_fruit_rests_still():
    env = Environment(make_task("PlaceBread", obstacles=True))
    for seed in range(4):
        env.reset(seed)
        start = {f.name: env.object_position(f.name) for f in env.layout.fruits}
        hold(env, 100)
        assert not env.monitor.warnings and not env.disturbed()
        for name, p0 in start.items():  # round fruit on a flat plate does not roll away
            assert np.linalg.norm(env.object_position(name) - p0) < 1e-3
    name = env.layout.fruits[0].name
    j = env.model.joint(f"{name}_free")
    env.data.qpos[j.qposadr[0]] += 0.01
    env.step(np.concatenate([env.commanded_q, [0.08]]))
    assert "moved" in env.disturbed()[name]
    env.close()


@pytest.mark.slow
def test_planner_episodes_set_the_bread_down_by_its_short_sides(tmp_path):
    assert main(["run", "--task", "PlaceBread", "--obstacles", "--mode", "planner", "--episodes", "2", "--seed", "1000",
                 "--out", str(tmp_path / "r"), "--quiet"]) == 0
    for i in range(2):
        rep = json.loads((tmp_path / "r" / f"episode_{i:04d}.json").read_text())
        assert rep["outcome"]["success"] and not rep["execution"]["contacts"]
        assert all(c["status"] != "fail" for c in rep["checks"])
        width = next(c["value"] for c in rep["checks"] if c["id"] == "grasp[bread]")
        layout_half = make_task("PlaceBread", obstacles=True).sample_layout(
            np.random.default_rng(rep["run"]["seed"])).bread_half
        assert width < 2 * layout_half[1] + 0.01  # across the loaf's short sides
        assert any(c["id"] == "collision[retreat[bread]]" and c["status"] == "pass" for c in rep["checks"])
