import numpy as np
import pytest

from coa_hybrid.sim.env import EnvConfig, Environment
from coa_hybrid.errors import ConfigError, UnsafeCommandError, UserInputError
from coa_hybrid.tasks import make_task
from robots.cameras import project
from robots.limits import FRANKA_LIMITS, HOME_Q


@pytest.fixture(scope="module")
def env():
    e = Environment(make_task("CleanTrash", obstacles=True))
    yield e
    e.close()


def _hold(env):
    return np.concatenate([env.q, [0.08]])


def test_control_step_must_divide_the_physics_step():
    with pytest.raises(ConfigError, match="whole multiple"):
        EnvConfig(control_dt=0.025, physics_dt=0.002 * 1.5)
    assert EnvConfig(control_dt=0.02, physics_dt=0.002).substeps == 10


def test_reset_is_at_home_and_settled(env):
    obs = env.reset(3)
    np.testing.assert_allclose(obs.q, HOME_Q, atol=2e-3)
    assert obs.proprio.shape == (16,) and obs.gripper_width == pytest.approx(0.08, abs=1e-3)
    assert not env.monitor.warnings and not env.disturbed()


def test_same_seed_same_rollout_bit_for_bit(env):
    def rollout(seed):
        env.reset(seed)
        target = HOME_Q + np.array([0.3, 0.2, -0.1, 0.2, 0.0, 0.1, 0.3])
        qs = []
        for k in range(60):
            a = HOME_Q + (target - HOME_Q) * min(1.0, k / 40)
            env.step(np.concatenate([a, [0.0 if k > 30 else 0.08]]))
            qs.append(env.data.qpos.copy())
        return np.array(qs)

    a, b = rollout(11), rollout(11)
    assert np.array_equal(a, b)
    c = rollout(12)
    assert a.shape != c.shape or not np.array_equal(a, c)


@pytest.mark.parametrize("bad,match", [
    (np.full(8, np.nan), "non-finite"),
    (np.concatenate([HOME_Q + [0, 0, 0, 3.5, 0, 0, 0], [0.08]]), "panda_joint4"),
    (np.concatenate([HOME_Q, [0.2]]), "gripper width"),
    (np.zeros(7), r"shape \(8,\)"),
])
def test_unsafe_commands_are_rejected_not_clamped(env, bad, match):
    env.reset(0)
    before = env.data.qpos.copy()
    with pytest.raises(UnsafeCommandError, match=match):
        env.step(bad)
    assert np.array_equal(env.data.qpos, before)  # nothing reached the simulator


def test_position_targets_are_tracked(env):
    env.reset(0)
    target = HOME_Q + 0.2
    for k in range(100):
        env.step(np.concatenate([HOME_Q + (target - HOME_Q) * min(1.0, k / 50), [0.08]]))
    assert np.abs(env.q - target).max() < 5e-3
    assert np.all(env.q > FRANKA_LIMITS.q_min) and env.monitor.clamped_controls == 0


def test_observation_images_and_segmentation(env):
    env.reset(2)
    obs = env.observe(("front", "wrist"), rgb=True, depth=True, seg=True)
    f = obs.cameras["front"]
    assert f.rgb.shape == (128, 128, 3) and f.rgb.dtype == np.uint8
    assert f.depth.shape == (128, 128) and np.all(f.depth > 0)
    # the trash's centre projects inside its own segmentation mask
    idx = env.object_names.index("trash_0")
    uv, z = project(env.object_position("trash_0")[None], f.K, f.T_world_cam)
    u, v = np.round(uv[0]).astype(int)
    mask = f.seg == idx
    assert mask.sum() > 3
    ys, xs = np.nonzero(mask)
    assert xs.min() - 1 <= u <= xs.max() + 1 and ys.min() - 1 <= v <= ys.max() + 1
    # and the depth there agrees with the projection depth to within the object's size
    assert abs(f.depth[v, u] - z[0]) < 0.05
    assert "wrist" in obs.cameras and "side" not in obs.cameras


def test_multisampling_smooths_the_colour_edges_and_leaves_depth_and_segmentation_alone(env):
    """A colour image without MSAA differs from the fourfold one only along edges (anti-aliased);
    depth and segmentation, rendered without it, are the bits a multisampled pass gives."""
    from coa_hybrid.sim.env import FIGURE_SAMPLES

    env.reset(2)
    plain, again = env.render("front", samples=0).rgb, env.render("front", samples=0).rgb
    smooth = env.render("front", samples=FIGURE_SAMPLES).rgb
    assert np.array_equal(plain, again) and not np.array_equal(plain, smooth)
    changed = np.any(plain != smooth, axis=2)
    assert 0 < changed.mean() < 0.5  # edges, not the whole image
    assert np.abs(plain.astype(int) - smooth).mean() < 5
    assert np.array_equal(env.render("front").rgb, env.render("front", samples=env.config.samples).rgb)
    flat = env.render("wrist", rgb=False, depth=True, seg=True)
    r = env._renderers.get(env.model, env.config.width, env.config.height, FIGURE_SAMPLES)
    r.enable_depth_rendering()
    r.update_scene(env.data, camera="wrist")
    assert np.array_equal(flat.depth, r.render().astype(np.float32))
    r.disable_depth_rendering()
    with pytest.raises(ConfigError, match="samples"):
        EnvConfig(samples=3)


def test_unknown_camera_names_the_valid_ones(env):
    env.reset(0)
    with pytest.raises(UserInputError, match="front"):
        env.render("top")


def test_displacements_come_in_the_order_of_the_protected_objects_in_every_process():
    """The report's displacements are listed as `protected()` lists the objects, not in a set's
    order (which changes with the interpreter's string hashing: reports would differ between runs)."""
    import json
    import os
    import subprocess
    import sys

    code = ("from coa_hybrid.sim.env import Environment; from coa_hybrid.tasks import make_task; import json; "
            "e = Environment(make_task('WipeWater', obstacles=True)); e.reset(1000); "
            "print(json.dumps([list(e.displacements()), list(e.protected())]))")
    seen = []
    for hash_seed in ("1", "2", "3"):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                             env={**os.environ, "PYTHONHASHSEED": hash_seed, "MUJOCO_GL": "egl"}).stdout
        order, protected = json.loads(out)
        assert order == protected and len(order) >= 2
        seen.append(order)
    assert seen[0] == seen[1] == seen[2]


def test_frames_in_flight_are_the_rendered_frames(env):
    """`render_later` draws now and reads when asked: every camera's colour and depth in flight at
    once give `render`'s images of the state they were drawn at, bit for bit, and a frame past
    the streams there are (STREAMS) reads the longest in flight first, which keeps its pixels."""
    from coa_hybrid.sim.rendering import STREAMS

    env.reset(3)
    cameras = env.camera_names
    assert len(cameras) == STREAMS  # the next frame finds every stream busy
    now = {c: env.render(c, rgb=True, depth=True) for c in cameras}
    later = {c: env.render_later(c, rgb=True, depth=True) for c in cameras}
    env.step(np.concatenate([env.q + 0.05, [0.0]]))  # the arm moves: the frames in flight are of before
    again = env.render_later("front", rgb=True, depth=True)
    for c, frame in later.items():
        got = frame.result()
        assert np.array_equal(got.rgb, now[c].rgb) and np.array_equal(got.depth, now[c].depth)
        np.testing.assert_array_equal(got.T_world_cam, now[c].T_world_cam)
    moved = again.result()
    assert not np.array_equal(moved.rgb, now["front"].rgb)
    assert np.array_equal(moved.depth, env.render("front", rgb=False, depth=True).depth)
    assert later["front"].result() is later["front"].result()  # read once
    with pytest.raises(UserInputError, match="valid cameras"):
        env.render_later("nowhere")
