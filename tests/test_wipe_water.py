"""WipeWater: seeded layouts, the wiping rule on hand-built states (a sponge on the table wipes what
it covers, a sponge in the air or on its side does not), the standing objects protected, the
footprint test, and planner episodes that wipe every spot."""

import json

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from coa_hybrid.cli import main
from tests.scenes import hold, put
from coa_hybrid.sim.env import Environment
from coa_hybrid.tasks import make_task
from coa_hybrid.tasks.wipe_water import SPONGE, SPOT_OFFSET, STAND_OFF, STRIP_LENGTH, footprint_covers


@pytest.mark.parametrize("seed", range(20))
def test_layouts_are_seeded_with_the_spots_on_a_strip_and_the_objects_beside_it(seed):
    task = make_task("WipeWater", obstacles=True)
    a, b = (task.sample_layout(np.random.default_rng(seed)) for _ in range(2))
    assert a == b and 2 <= len(a.standing) <= 3 and 3 <= len(a.spots) <= 5
    assert len(make_task("WipeWater").sample_layout(np.random.default_rng(seed)).standing) == 1
    (x, y0), (x1, y1) = a.strip
    assert x == x1 and STRIP_LENGTH[0] <= y1 - y0 <= STRIP_LENGTH[1]
    assert min(a.sponge_half[:2]) > SPOT_OFFSET  # the sponge covers the strip at any yaw
    ys = [s.xy[1] for s in a.spots]
    assert ys == sorted(ys)  # right to left
    for s in a.spots:
        assert abs(s.xy[0] - x) <= SPOT_OFFSET and y0 - 0.011 <= s.xy[1] <= y1 + 0.011
    for o in a.standing:
        assert abs(o.xy[0] - x) >= o.size + STAND_OFF[0]  # beside the strip, beyond the hand's reach of it
        assert o.kind != "vase" or o.xy[0] > x  # a tall vase stands in front, away from the arm


def test_a_sponge_on_the_table_wipes_what_it_covers_and_only_then():
    env = Environment(make_task("WipeWater", obstacles=True))
    env.reset(4)
    lay, hz = env.layout, env.layout.sponge_half[2]
    assert env.task.wiped(env.model, lay) == [False] * len(lay.spots) and not env.success()
    first = lay.spots[0].xy
    put(env, SPONGE, [first[0], first[1], hz + 0.05])  # in the air above the first spot: nothing
    env.step(np.concatenate([env.commanded_q, [0.08]]))
    assert not any(env.task.wiped(env.model, lay))
    put(env, SPONGE, [first[0], first[1], hz + 0.0005])  # on the table over it: that one only
    hold(env, 10)
    assert env.task.wiped(env.model, lay) == [True] + [False] * (len(lay.spots) - 1)
    checks = env.task.outcome_checks(env.model, env.data, lay)
    assert [c[1] for c in checks] == env.task.wiped(env.model, lay) and "wiped" in checks[0][2]
    assert env.task.pick_place_goals(env.model, env.data, lay)[0].sweep  # still wet: wipe
    on_side = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0]  # turned over onto its long side: not wiping
    last = lay.spots[-1].xy
    put(env, SPONGE, [last[0], last[1], lay.sponge_half[1] + 0.0005], on_side)
    hold(env, 10)
    assert not env.task.wiped(env.model, lay)[-1]
    for s in lay.spots:  # across them all, flat
        put(env, SPONGE, [s.xy[0], s.xy[1], hz + 0.0005])
        hold(env, 3)
    assert env.success() and env.task.pick_place_goals(env.model, env.data, lay) == []
    assert not env.disturbed()
    name = lay.standing[0].name
    env.data.qpos[env.model.joint(f"{name}_free").qposadr[0]] += 0.01
    env.step(np.concatenate([env.commanded_q, [0.08]]))
    assert "moved" in env.disturbed()[name]
    env.close()


@settings(max_examples=200, deadline=None)
@given(st.floats(-np.pi, np.pi), st.floats(0.02, 0.05), st.floats(0.02, 0.05), st.floats(-0.1, 0.1), st.floats(-0.1, 0.1))
def test_the_footprint_holds_exactly_the_points_of_its_box(yaw, hx, hy, u, v):
    """A point at (u, v) in the box's own frame is covered exactly when |u| <= hx and |v| <= hy."""
    c, s = np.cos(yaw), np.sin(yaw)
    centre = np.array([0.5, 0.1])
    p = centre + np.array([c * u - s * v, s * u + c * v])
    inside = abs(u) <= hx - 1e-9 and abs(v) <= hy - 1e-9
    outside = abs(u) >= hx + 1e-9 or abs(v) >= hy + 1e-9
    got = bool(footprint_covers(centre, yaw, (hx, hy), p[None])[0])
    assert got if inside else (not got if outside else True)


@pytest.mark.slow
def test_planner_episodes_wipe_every_spot(tmp_path):
    assert main(["run", "--task", "WipeWater", "--obstacles", "--mode", "planner", "--episodes", "2", "--seed", "1000",
                 "--out", str(tmp_path / "r"), "--quiet"]) == 0
    for i in range(2):
        rep = json.loads((tmp_path / "r" / f"episode_{i:04d}.json").read_text())
        assert rep["outcome"]["success"] and not rep["execution"]["contacts"] and not rep["outcome"]["disturbed"]
        assert all(c["status"] != "fail" for c in rep["checks"])
        ids = [c["id"] for c in rep["checks"]]
        assert "collision[sweep[sponge]]" in ids and "collision[retreat[sponge]]" in ids
        assert sum(i.startswith("wiped[spot") for i in ids) >= 3
