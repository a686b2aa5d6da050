"""PlaceCar: seeded layouts, the drawer's slide (damped, it stays where it is left), the success and
disturbance predicates on hand-built states, the goals in order (pull, place, push), and planner
episodes from a closed and from an open drawer."""

import json

import numpy as np
import pytest

from coa_hybrid.cli import main
from tests.scenes import hold, put
from coa_hybrid.sim.env import Environment
from coa_hybrid.tasks import Slide, make_task
from coa_hybrid.tasks.place_car import (CAR, CLOSED, DRAWER, MUG, MUG_CLEARANCE, MUG_RADIUS, OPEN, TRAY_FLOOR, UNIT,
                                        front_x)


def _open_to(env, opening: float) -> None:
    j = env.model.joint(f"{DRAWER}_slide")
    env.data.qpos[j.qposadr[0]] = -opening
    env.data.qvel[j.dofadr[0]] = 0


@pytest.mark.parametrize("seed", range(20))
def test_layouts_are_seeded_and_the_drawer_starts_as_drawn(seed):
    task = make_task("PlaceCar", obstacles=True)
    a, b = (task.sample_layout(np.random.default_rng(seed)) for _ in range(2))
    assert a == b and a.mug_xy is not None
    assert make_task("PlaceCar").sample_layout(np.random.default_rng(seed)).mug_xy is None
    assert a.car_xy[1] < a.unit_xy[1] - 0.2  # the car on the right of the drawer unit
    mug, car = np.array(a.mug_xy), np.array(a.car_xy)
    assert np.linalg.norm(mug - car) > MUG_RADIUS + MUG_CLEARANCE and mug[1] < a.unit_xy[1] - 0.2


def test_the_drawer_starts_open_or_closed_and_stays_where_it_is_left():
    env = Environment(make_task("PlaceCar"))
    starts = set()
    for seed in range(8):
        env.reset(seed)
        opening = env.task.opening(env.model, env.data)
        starts.add(env.layout.start_open)
        assert opening == pytest.approx(OPEN if env.layout.start_open else 0.0, abs=1e-3)
        _open_to(env, 0.07)
        hold(env, 30)
        assert env.task.opening(env.model, env.data) == pytest.approx(0.07, abs=2e-3)  # damped, no spring
        assert not env.disturbed()  # the cabinet stands still
    assert starts == {True, False}
    env.close()


def test_success_needs_the_car_in_the_closed_drawer_and_the_goals_follow_the_state():
    env = Environment(make_task("PlaceCar", obstacles=True))
    seed = next(s for s in range(20) if not make_task("PlaceCar", obstacles=True).sample_layout(
        np.random.default_rng(s)).start_open)
    env.reset(seed)
    lay = env.layout
    goals = env.task.pick_place_goals(env.model, env.data, lay)
    assert [type(g).__name__ for g in goals] == ["Slide", "PickPlace"] and goals[1].obj == CAR
    pull = goals[0]
    assert pull.end_xyz[0] < pull.start_xyz[0] and pull.carries == ()  # towards the robot
    _open_to(env, OPEN)
    hold(env, 5)
    goals = env.task.pick_place_goals(env.model, env.data, lay)
    assert [g.obj for g in goals] == [CAR]  # open: place the car
    inside = (front_x(lay.unit_xy) - OPEN / 2, lay.unit_xy[1], TRAY_FLOOR + 0.03)
    put(env, CAR, inside)
    hold(env, 60)
    assert env.task.car_in_drawer(env.model, env.data, lay) and not env.success()  # still open
    (push,) = env.task.pick_place_goals(env.model, env.data, lay)
    assert isinstance(push, Slide) and push.end_xyz[0] > push.start_xyz[0] and push.carries == (CAR,)
    _open_to(env, 0.0)  # closed, the car carried in with it
    put(env, CAR, (inside[0] + OPEN, inside[1], inside[2]))
    hold(env, 60)
    assert env.task.opening(env.model, env.data) < CLOSED and env.success()
    assert env.task.pick_place_goals(env.model, env.data, lay) == []
    assert [c[1] for c in env.task.outcome_checks(env.model, env.data, lay)] == [True, True]
    put(env, CAR, [0.45, -0.2, 0.03])  # back on the table: not in the drawer
    hold(env, 60)
    assert not env.success() and not env.task.car_in_drawer(env.model, env.data, lay)
    assert set(env.protected()) == {UNIT, MUG} and not env.disturbed()
    env.data.qpos[env.model.joint(f"{UNIT}_free").qposadr[0]] += 0.01
    env.step(np.concatenate([env.commanded_q, [0.08]]))
    assert "moved" in env.disturbed()[UNIT]
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("start_open", [False, True])
def test_planner_episodes_open_place_and_close(tmp_path, start_open):
    seed = next(s for s in range(1000, 1100) if make_task("PlaceCar", obstacles=True).sample_layout(
        np.random.default_rng(s)).start_open == start_open)
    assert main(["run", "--task", "PlaceCar", "--obstacles", "--mode", "planner", "--seed", str(seed),
                 "--out", str(tmp_path / "r"), "--quiet"]) == 0
    rep = json.loads((tmp_path / "r" / "episode_0000.json").read_text())
    assert rep["outcome"]["success"] and not rep["outcome"]["disturbed"] and not rep["execution"]["contacts"]
    assert all(c["status"] != "fail" for c in rep["checks"])
    ids = [c["id"] for c in rep["checks"]]
    assert ("collision[pull[drawer]]" in ids) == (not start_open) and "collision[push[drawer]]" in ids
    assert "car_in_drawer" in ids and "drawer_closed" in ids and "grasp[drawer]" in ids
