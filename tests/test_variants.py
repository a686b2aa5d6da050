"""The visual-generalization variants: a seed's layout is the same in every variant; distractors
stand clear of the task and are protected; lighting and background change what the cameras see
and nothing the robot can touch; planner episodes in each."""

import json

import mujoco
import numpy as np
import pytest

from coa_hybrid.cli import main
from coa_hybrid.data.store import open_for_collection
from coa_hybrid.errors import ConfigError, UserInputError
from coa_hybrid.evaluation.runner import RunConfig
from coa_hybrid.sim.env import Environment
from coa_hybrid.sim.scene import mirror_shapes
from coa_hybrid.sim.variants import (DISTRACTOR_BASE_CLEARANCE, DISTRACTOR_CLEARANCE, HAND_CLEARANCE,
                                     VARIANTS,
                                     occupied_circles)
from coa_hybrid.tasks import TASKS, make_task

TASK_NAMES = sorted(TASKS)


def _env(task: str, variant: str) -> Environment:
    return Environment(make_task(task, obstacles=True, variant=variant))


@pytest.mark.parametrize("task", TASK_NAMES)
def test_a_seed_has_one_layout_in_every_variant_and_its_own_dressing(task):
    envs = {v: _env(task, v) for v in VARIANTS}
    for seed in (0, 7):
        for env in envs.values():
            env.reset(seed)
        base = envs["default"]
        assert base.dressing.distractors == () and base.dressing.pieces == () and base.dressing.lights == ()
        for v, env in envs.items():
            assert env.layout == base.layout and env.instruction == base.instruction, v
    again = _env(task, "distractors")
    again.reset(7)
    assert again.dressing == envs["distractors"].dressing  # seeded
    again.reset(8)
    assert again.dressing != envs["distractors"].dressing
    for env in [*envs.values(), again]:
        env.close()


@pytest.mark.parametrize("task", TASK_NAMES)
def test_distractors_stand_clear_of_the_task_and_are_protected(task):
    env = _env(task, "distractors")
    for seed in range(12):
        env.reset(seed)
        ds = env.dressing.distractors
        assert 1 <= len(ds) <= 4 and set(env.dressing.distractor_names) <= set(env.protected())
        assert set(env.task.protected(env.layout)) <= set(env.protected())
        spec = mujoco.MjSpec()  # the task's objects alone, for their table circles
        env.task.build_scene(spec, env.layout)
        # the task's objects that are bodies (PourTea's tea is 50 bodies, in the pot)
        names = [n for n in env.object_names if not n.startswith("distractor_") and n != "table" and spec.body(n)]
        moved = env.task.manipulands(env.layout)
        circles = [(c, r + (HAND_CLEARANCE - DISTRACTOR_CLEARANCE) * (n in moved))
                   for n, c, r in occupied_circles(spec, names)]
        regions = [env.task.placement_region(env.layout, o) for o in env.task.manipulands(env.layout)]
        for i, d in enumerate(ds):
            xy = np.array(d.xy)
            assert np.linalg.norm(xy) >= DISTRACTOR_BASE_CLEARANCE + d.radius
            for c, r in circles + [(np.array(o.xy), o.radius) for o in ds[:i]]:
                assert np.linalg.norm(xy - c) >= r + d.radius + DISTRACTOR_CLEARANCE - 1e-9
            for reg in regions:
                gap = np.abs(xy - np.array(reg.centre_xy)) - np.array(reg.half_xy)
                assert np.any(gap >= d.radius + HAND_CLEARANCE - 1e-9)
        start = {d.name: env.object_position(d.name) for d in ds}
        for _ in range(100):
            env.step(np.concatenate([env.commanded_q, [0.08]]))
        assert not env.disturbed() and not env.monitor.warnings  # they stand still (the balls do not roll)
        assert all(np.linalg.norm(env.object_position(n) - p) < 1e-3 for n, p in start.items())
    name = env.dressing.distractor_names[0]
    env.data.qpos[env.model.joint(f"{name}_free").qposadr[0]] += 0.01
    env.step(np.concatenate([env.commanded_q, [0.08]]))
    assert "moved" in env.disturbed()[name]  # moving one is a disturbance
    env.close()


def _shapes(env):
    return [(s.name, s.kind, s.size, s.T_world_shape.round(9).tobytes()) for s in mirror_shapes(env.model, env.data)]


@pytest.mark.parametrize("variant", ["lighting", "background"])
def test_lighting_and_background_change_the_pixels_not_the_geometry(variant):
    base, env = _env("PlaceBread", "default"), _env("PlaceBread", variant)
    for seed in (1, 2):
        a, b = base.reset(seed), env.reset(seed)
        assert np.array_equal(a.proprio, b.proprio) and _shapes(base) == _shapes(env)  # what the planner sees
        assert np.array_equal(base.data.qpos, env.data.qpos)  # the same physics
        fa, fb = base.render("front", depth=True, seg=True), env.render("front", depth=True, seg=True)
        diff = np.abs(fa.rgb.astype(int) - fb.rgb.astype(int)).mean()
        assert diff > 10, diff  # a different picture
        on_table = fa.seg[fa.seg >= 0] == fb.seg[fa.seg >= 0]
        assert on_table.all()  # the same objects where they are
        if variant == "lighting":
            assert np.array_equal(fa.depth, fb.depth) and np.array_equal(fa.seg, fb.seg)
    pieces = env.dressing.pieces if variant == "background" else ()
    assert len(pieces) >= 8 if variant == "background" else True
    for p in pieces:  # out of the robot's reach (0.855 m): the base's distance to the piece's footprint
        c, s = np.cos(p.yaw), np.sin(p.yaw)
        local = np.array([[c, s], [-s, c]]) @ -np.array(p.pos[:2])
        assert np.linalg.norm(local - np.clip(local, -np.array(p.half[:2]), p.half[:2])) > 0.9
    base.close()
    env.close()


def test_a_bad_variant_is_refused_everywhere(tmp_path, capsys):
    assert main(["run", "--task", "PlaceBread", "--variant", "fog", "--mode", "planner"]) == 2
    assert "invalid choice: 'fog'" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="valid variants: default, distractors, lighting, background"):
        RunConfig(task="PlaceBread", variant="fog")
    with pytest.raises(UserInputError, match="valid variants"):
        make_task("CleanTrash", variant="fog")
    f = open_for_collection(tmp_path / "d.h5", task="PlaceBread", obstacles=True, fingerprint={}, command="")
    f.close()
    with pytest.raises(UserInputError, match="variant default"):  # one variant a file
        open_for_collection(tmp_path / "d.h5", task="PlaceBread", obstacles=True, fingerprint={}, command="",
                            variant="lighting")


def test_tasks_lists_the_variants_and_instruction_forms(capsys):
    assert main(["tasks"]) == 0
    out = capsys.readouterr().out
    for name in TASK_NAMES:
        assert f"{name}: " in out
    assert out.count("variants: default, distractors, lighting, background") == len(TASK_NAMES)
    assert "vague instructions: serve the bread" in out


def _report(folder, i=0):
    return json.loads((folder / f"episode_{i:04d}.json").read_text())


@pytest.mark.slow
def test_planner_episodes_in_the_variants(tmp_path):
    runs = {}
    for v in ("default", "lighting", "distractors"):
        assert main(["run", "--task", "PlaceBread", "--obstacles", "--variant", v, "--mode", "planner",
                     "--seed", "1003", "--out", str(tmp_path / v), "--quiet"]) == 0
        runs[v] = _report(tmp_path / v)
        assert runs[v]["run"]["variant"] == v and runs[v]["outcome"]["success"]
        assert not runs[v]["outcome"]["disturbed"] and not runs[v]["execution"]["contacts"]
    summary = json.loads((tmp_path / "lighting" / "summary.json").read_text())
    assert summary["variant"] == "lighting" and "variant lighting" in (tmp_path / "lighting" / "summary.md").read_text()
    same = {k: v for k, v in runs["lighting"].items() if k != "run"}
    assert same == {k: v for k, v in runs["default"].items() if k != "run"}  # the light moves nothing
    checks = {c["id"] for c in runs["distractors"]["checks"]}
    assert any(c.startswith("undisturbed[distractor_") for c in checks)
