import numpy as np
import pytest

from coa_hybrid.errors import UnknownTaskError, UserInputError
from coa_hybrid.sim.env import Environment
from coa_hybrid.tasks import TASKS, make_task
from coa_hybrid.tasks.clean_trash import BIN_INNER_HALF, POT, POT_RADIUS, _segment_distance


def test_registry_and_unknown_task():
    assert "CleanTrash" in TASKS
    with pytest.raises(UnknownTaskError, match="valid tasks: CleanTrash"):
        make_task("MakeCoffee")
    with pytest.raises(UserInputError, match="valid variants"):
        make_task("CleanTrash", variant="night")


@pytest.mark.parametrize("seed", range(20))
def test_layouts_are_seeded_and_the_pot_blocks_a_straight_path(seed):
    task = make_task("CleanTrash", obstacles=True)
    a = task.sample_layout(np.random.default_rng(seed))
    b = task.sample_layout(np.random.default_rng(seed))
    assert a == b
    assert 1 <= len(a.trash) <= 3
    pot = np.array(a.pot_xy)
    bin_xy = np.array(a.bin_xy)
    assert any(_segment_distance(pot, np.array(t.xy), bin_xy) < POT_RADIUS for t in a.trash)
    for t in a.trash:
        assert np.linalg.norm(np.array(t.xy) - pot) > POT_RADIUS + 0.1
    xy = np.array([t.xy for t in a.trash])
    assert np.all(np.linalg.norm(xy[:, None] - xy[None], axis=-1)[~np.eye(len(xy), dtype=bool)] > 0.1)


def test_no_pot_without_obstacles():
    layout = make_task("CleanTrash").sample_layout(np.random.default_rng(0))
    assert layout.pot_xy is None


def test_instructions_plain_and_vague():
    task = make_task("CleanTrash", obstacles=True)
    ins = task.instructions(task.sample_layout(np.random.default_rng(0)))
    assert "clean the table" in ins.vague
    assert any("bin" in p for p in ins.plain)


def test_success_only_when_every_item_is_in_the_bin():
    env = Environment(make_task("CleanTrash", obstacles=True))
    env.reset(4)
    assert not env.success()
    m, d = env.model, env.data
    bx, by = env.layout.bin_xy
    for k, t in enumerate(env.layout.trash):
        adr = m.joint(f"{t.name}_free").qposadr[0]
        d.qpos[adr:adr + 3] = [bx + 0.5 * BIN_INNER_HALF * (k - 1), by, 0.03 + 0.05 * k]
        d.qvel[m.joint(f"{t.name}_free").dofadr[0]:][:6] = 0
    for _ in range(300):
        env.step(np.concatenate([env.commanded_q, [0.08]]))
    assert env.success()
    assert POT not in env.disturbed()


def test_pushing_the_pot_counts_as_disturbing_it():
    env = Environment(make_task("CleanTrash", obstacles=True))
    env.reset(1)
    m, d = env.model, env.data
    adr = m.joint(f"{POT}_free").qposadr[0]
    d.qpos[adr] += 0.01  # 1 cm shove
    env.step(np.concatenate([env.commanded_q, [0.08]]))
    assert "moved" in env.disturbed()[POT]


@pytest.mark.parametrize("obstacles", [False, True])
def test_every_scene_compiles_rests_and_steps_without_warnings(obstacles):
    env = Environment(make_task("CleanTrash", obstacles=obstacles))
    for seed in range(6):
        env.reset(seed)
        start = {t.name: env.object_position(t.name) for t in env.layout.trash}
        for _ in range(100):
            env.step(np.concatenate([env.commanded_q, [0.08]]))
        assert not env.monitor.warnings
        for name, p0 in start.items():  # resting objects stay put
            assert np.linalg.norm(env.object_position(name) - p0) < 1e-3
        assert not env.disturbed()
    env.close()


def test_the_monitor_records_when_and_with_what_the_robot_first_touched_an_object():
    env = Environment(make_task("CleanTrash", obstacles=True))
    env.reset(1)
    for _ in range(5):
        env.step(np.concatenate([env.commanded_q, [0.08]]))
    assert POT not in env.monitor.first_contacts
    m, d = env.model, env.data
    adr = m.joint(f"{POT}_free").qposadr[0]
    tcp = env.tcp_pose()[:3, 3]
    d.qpos[adr:adr + 2] = tcp[:2]  # the pot under the hand, its top in the fingers
    d.qpos[adr + 2] = tcp[2] - 0.12
    t0 = env.t
    for _ in range(3):
        env.step(np.concatenate([env.commanded_q, [0.08]]))
    t, body = env.monitor.first_contacts[POT]
    assert t0 < t <= env.t and POT in env.monitor.protected_contacts
    assert body.startswith("panda_"), body  # a robot body, by name
