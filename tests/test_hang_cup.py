"""HangCup: seeded layouts, the grasp between the pads (the handle's bar, not the cup), the hanging
predicate on hand-built states (a cup on a peg swings and hangs, one on the table does not), the
goals (each cup threaded onto its own peg), the rack's disturbance, and a planner episode."""

import json

import numpy as np
import pytest

from coa_hybrid.agents.planner.grasps import Grasps
from coa_hybrid.cli import main
from coa_hybrid.sim.env import Environment
from coa_hybrid.sim.scene import mirror_shapes
from coa_hybrid.tasks import make_task
from coa_hybrid.tasks.hang_cup import (BOTTLE, BOTTLE_CLEAR, BOTTLE_RADIUS, CUP_SPACING, CUPS, HANDLE_HALF_Y, HANG_AT, HANG_FROM,
                                       HOLE_DROP, PEG_OF, RACK, peg_axis)
from tests.scenes import hold, put


def _hang(env, cup: str, peg: int) -> None:
    """Put `cup` upright with its handle's hole on peg `peg`, the handle's plane across the peg."""
    root, u = peg_axis(env.layout, peg)
    grip = root + HANG_AT * u + np.array([0, 0, HOLE_DROP])
    yaw = np.arctan2(u[1], u[0]) + np.pi / 2  # the cup's x (out through the handle) across the peg
    put(env, cup, grip, (np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)))


@pytest.mark.parametrize("seed", range(20))
def test_layouts_are_seeded_and_the_cups_stand_apart(seed):
    task = make_task("HangCup", obstacles=True)
    a, b = (task.sample_layout(np.random.default_rng(seed)) for _ in range(2))
    assert a == b and a.bottle_xy is not None
    assert make_task("HangCup").sample_layout(np.random.default_rng(seed)).bottle_xy is None
    (x0, y0, _), (x1, y1, _) = a.cups
    assert np.hypot(x0 - x1, y0 - y1) >= CUP_SPACING and max(y0, y1) < a.rack_xy[1] - 0.1
    assert min(np.hypot(*(np.array(a.bottle_xy) - c[:2])) for c in a.cups) > BOTTLE_RADIUS + BOTTLE_CLEAR[0]
    for i, side in ((0, -1), (1, 1)):
        root, u = peg_axis(a, i)
        assert side * u[1] > 0.9 and u[2] > 0  # peg 0 to the right, peg 1 to the left, both tilted up a little


def test_the_grasp_width_is_the_handle_between_the_pads_not_the_cup():
    env = Environment(make_task("HangCup"))
    env.reset(0)
    for cup, (_, _, yaw) in zip(CUPS, env.layout.cups):
        shapes = mirror_shapes(env.model, env.data, {cup})
        grip = env.object_position(cup)
        assert Grasps.closing_width(shapes, grip, yaw) == pytest.approx(2 * HANDLE_HALF_Y, abs=1e-3)
        assert Grasps.closing_width(shapes, grip, yaw + np.pi / 2) > 0.06  # along the handle: the cup too
    env.close()


def test_a_cup_on_a_peg_hangs_one_on_the_table_does_not():
    env = Environment(make_task("HangCup", obstacles=True))
    env.reset(4)
    lay, task = env.layout, env.task
    goals = task.pick_place_goals(env.model, env.data, lay)
    assert [g.obj for g in goals] == list(CUPS)
    for g in goals:
        root, u = peg_axis(lay, PEG_OF[g.obj])
        start, end = np.array(g.along), np.array(g.release_xyz)
        assert np.allclose(start - end, (HANG_FROM - HANG_AT) * u)  # along the peg, towards the post
    assert not any(task.hanging(env.model, env.data, c) for c in CUPS)
    assert all(task.resting(env.model, env.data, c) for c in CUPS)
    _hang(env, CUPS[0], 1)
    hold(env, 100)  # it drops onto the peg and swings round under it
    assert task.on_peg(env.model, env.data, CUPS[0]) == 1 and task.hanging(env.model, env.data, CUPS[0])
    assert [g.obj for g in task.pick_place_goals(env.model, env.data, lay)] == [CUPS[1]] and not env.success()
    _hang(env, CUPS[1], 0)
    hold(env, 100)
    assert env.success() and task.pick_place_goals(env.model, env.data, lay) == []
    assert [c[1] for c in task.outcome_checks(env.model, env.data, lay)] == [True, True]
    assert not env.disturbed()  # two cups on it: the rack stands still
    put(env, CUPS[1], [0.45, -0.25, 0.2])  # off the peg: it falls onto the table
    hold(env, 60)
    assert task.on_peg(env.model, env.data, CUPS[1]) is None and not env.success()
    assert set(env.protected()) == {RACK, BOTTLE}
    env.data.qpos[env.model.joint(f"{RACK}_free").qposadr[0]] += 0.01
    env.step(np.concatenate([env.commanded_q, [0.08]]))
    assert "moved" in env.disturbed()[RACK]
    env.close()


@pytest.mark.slow
def test_planner_episode_hangs_both_cups(tmp_path):
    assert main(["run", "--task", "HangCup", "--obstacles", "--mode", "planner", "--seed", "1000",
                 "--out", str(tmp_path / "r"), "--quiet"]) == 0
    rep = json.loads((tmp_path / "r" / "episode_0000.json").read_text())
    assert rep["outcome"]["success"] and not rep["outcome"]["disturbed"] and not rep["execution"]["contacts"]
    assert all(c["status"] != "fail" for c in rep["checks"])
    ids = {c["id"] for c in rep["checks"]}
    for cup in CUPS:
        assert {f"grasp[{cup}]", f"ik[hang[{cup}]]", f"collision[hang[{cup}]]", f"hanging[{cup}]",
                f"collision[retreat[{cup}]]"} <= ids
