"""The perceived collision world (planners.perception): depth to points, the robot's self filter,
fusion over views, and an OcTree the collision world checks paths against."""

import coa_hybrid  # noqa: F401  (MUJOCO_GL before mujoco)
import mujoco
import numpy as np
import pytest

from coa_hybrid.sim.env import SEG_ROBOT, EnvConfig, Environment
from coa_hybrid.sim.scene import TABLE, mirror_shapes
from coa_hybrid.tasks import make_task
from planners.collision import CollisionQuery, CollisionWorld
from planners.path import check_path
from planners.perception import PerceivedScene, PerceptionConfig, depth_points
from robots.limits import FRANKA_LIMITS, HOME_Q

CAMERAS = ("front", "side", "wrist")


@pytest.fixture(scope="module")
def env():
    e = Environment(make_task("CleanTrash", obstacles=True), EnvConfig())
    yield e
    e.close()


def _pose(env, q, fingers=(0.04, 0.04)):
    env.data.qpos[env._arm_qpos] = q
    env.data.qpos[env._finger_qpos] = fingers
    mujoco.mj_forward(env.model, env.data)


def test_depth_points_land_on_their_pixels(env):
    env.reset(3)
    f = env.render("front", rgb=False, depth=True)
    pts = depth_points(f.camera, f.depth)
    uv, z = f.camera.project(pts)
    h, w = f.depth.shape
    assert len(pts) == h * w  # the table and the floor fill the view
    np.testing.assert_allclose(np.floor(uv), np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1).reshape(-1, 2))
    np.testing.assert_allclose(z, f.depth.reshape(-1), rtol=1e-5)
    assert len(depth_points(f.camera, f.depth, max_depth=0.5)) == 0  # all of it farther


def test_no_robot_point_survives_the_self_filter(env, panda):
    """At random postures and finger openings, every pixel the segmentation shows as the robot
    lifts to a point inside its inflated collision geometry, in every camera; and the scene's
    own points (the pot, the wads) are kept."""
    env.reset(3)
    scene = PerceivedScene(panda)
    rng = np.random.default_rng(7)
    kept_scene = 0
    for _ in range(10):
        q = np.clip(HOME_Q + rng.normal(0.0, 0.6, 7), FRANKA_LIMITS.q_min + 0.1, FRANKA_LIMITS.q_max - 0.1)
        _pose(env, q, rng.uniform(0.0, 0.04, 2))
        fingers = env.proprio()[7:9]
        for cam in CAMERAS:
            f = env.render(cam, rgb=False, depth=True, seg=True)
            robot = np.where(f.seg == SEG_ROBOT, f.depth, 0.0)
            pts = depth_points(f.camera, robot)
            pts = pts[pts[:, 2] > scene.cfg.table_z + scene.cfg.table_margin]  # the table's are the table's
            assert scene.robot.inside(pts, q, fingers).all(), f"robot points left in {cam}"
            objects = np.where(f.seg >= 0, f.depth, 0.0)
            pts = depth_points(f.camera, objects)
            pts = pts[pts[:, 2] > 0.02]  # above the table: the bin, the pot, the wads
            kept_scene += int((~scene.robot.inside(pts, q, fingers)).sum())
    assert kept_scene > 500


def _scene_world(env, panda, cameras=CAMERAS):
    scene = PerceivedScene(panda)
    q, fingers = env.q, env.proprio()[7:9]
    for cam in cameras:
        f = env.render(cam, rgb=False, depth=True)
        scene.integrate([(f.camera, f.depth)], q, fingers)
    world = CollisionWorld(panda, support=TABLE)
    world.set_obstacles([s for s in mirror_shapes(env.model, env.data) if s.name == TABLE])  # the static model
    world.set_clouds({"scene": scene.voxels.octree()})
    return scene, world


def test_the_octree_blocks_a_path_through_the_pot_and_allows_one_above_it(env, panda, pose_q):
    env.reset(3)
    scene, world = _scene_world(env, panda)
    truth = CollisionWorld(panda, support=TABLE)
    truth.set_obstacles(mirror_shapes(env.model, env.data))
    pot = env.object_position("flower_pot")
    near = np.linalg.norm(scene.occupied[:, :2] - pot[:2], axis=1) < 0.05
    assert near.sum() > 20 and scene.occupied[near, 2].max() > 0.2  # the pot and its foliage are seen
    # through the pot at its middle height, from one side of it to the other
    side = np.array([0.0, 0.12, 0.0])
    qa, qb = pose_q(pot + [0, 0, 0.08] - side), pose_q(pot + [0, 0, 0.08] + side)
    query = CollisionQuery(margin=0.005)
    assert not check_path(truth, np.stack([qa, qb]), query).ok
    assert not check_path(world, np.stack([qa, qb]), query).ok
    # the same two ends joined high over the foliage: free in the true and the perceived world
    qa_up, qb_up = pose_q(pot + [0, 0, 0.42] - side), pose_q(pot + [0, 0, 0.42] + side)
    assert check_path(truth, np.stack([qa_up, qb_up]), query).ok
    assert check_path(world, np.stack([qa_up, qb_up]), query).ok


def test_fusion_keeps_what_is_hidden_and_drops_what_a_view_sees_through(env, panda):
    env.reset(3)
    scene = PerceivedScene(panda, PerceptionConfig())
    q, fingers = env.q, env.proprio()[7:9]
    wad = env.object_position("trash_0")
    front = env.render("front", rgb=False, depth=True)
    scene.integrate([(front.camera, front.depth)], q, fingers)
    on_wad = np.linalg.norm(scene.occupied - wad, axis=1) < 0.03
    assert on_wad.sum() >= 3
    # a view that does not show the wad (the wrist camera looks elsewhere) keeps it
    wrist = env.render("wrist", rgb=False, depth=True)
    scene.integrate([(wrist.camera, wrist.depth)], q, fingers)
    assert (np.linalg.norm(scene.occupied - wad, axis=1) < 0.03).sum() >= 3
    # the wad is taken away: the front camera now sees the table there, through the old voxels
    joint = env.model.joint("trash_0_free")
    env.data.qpos[joint.qposadr[0]: joint.qposadr[0] + 3] = [0.3, 0.6, 0.02]
    mujoco.mj_forward(env.model, env.data)
    front = env.render("front", rgb=False, depth=True)
    scene.integrate([(front.camera, front.depth)], q, fingers)
    assert (np.linalg.norm(scene.occupied - wad, axis=1) < 0.03).sum() == 0
    # a held object's box is the robot's: nothing is stored inside it
    box = np.array([wad - 0.2, wad + 0.2])
    scene.integrate([(front.camera, front.depth)], q, fingers, held=box)
    assert not np.all((scene.occupied >= box[0]) & (scene.occupied <= box[1]), axis=1).any()


def test_the_depth_noise_model(env):
    from coa_hybrid.sim.noise import AXIAL, DROPOUT, DepthNoise

    env.reset(3)
    depth = env.render("front", rgb=False, depth=True).depth
    a, b = DepthNoise(5)(depth), DepthNoise(5)(depth)
    assert np.array_equal(a, b) and not np.array_equal(a, DepthNoise(6)(depth))  # seeded per episode
    holes = (a == 0) & (depth > 0)
    assert 0.5 * DROPOUT < holes.mean() < 2 * DROPOUT
    kept = ~holes
    err, z = (a - depth)[kept], depth[kept]
    mad = lambda x: 1.4826 * np.median(np.abs(x))  # robust std: the flying pixels aside
    spread = []
    for lo, hi in ((0.7, 1.0), (1.0, 1.5)):  # the table and the scene in front of the camera
        band = (z >= lo) & (z < hi)
        assert band.sum() > 1000
        spread.append(mad(err[band]))
        assert spread[-1] == pytest.approx(AXIAL * np.median(z[band]) ** 2, rel=0.3)
    assert spread[1] > spread[0]  # grows with depth


def test_fusion_keeps_a_thin_stem_that_other_views_see_past(env, panda):
    """The flower pot's stem (2 cm across) spans one or two voxels: a view whose pixel next to
    an edge voxel shows the background must not carve it away."""
    from coa_hybrid.tasks.clean_trash import FOLIAGE_Z, POT_HEIGHT

    env.reset(2)
    pot = env.object_position("flower_pot")
    q, fingers = env.q, env.proprio()[7:9]

    def stem(scene):
        o = scene.occupied
        z = o[:, 2] - pot[2]
        return int(np.sum((np.linalg.norm(o[:, :2] - pot[:2], axis=1) < 0.025) & (z > POT_HEIGHT + 0.01)
                          & (z < FOLIAGE_Z - 0.03)))

    scene = PerceivedScene(panda, PerceptionConfig())
    frame = env.render("front", rgb=False, depth=True)
    scene.integrate([(frame.camera, frame.depth)], q, fingers)
    seen = stem(scene)
    assert seen >= 4
    for name in ("side", "wrist"):
        frame = env.render(name, rgb=False, depth=True)
        scene.integrate([(frame.camera, frame.depth)], q, fingers)
    assert stem(scene) >= seen


def test_a_component_is_one_object_or_none_when_it_belongs_to_something_larger(env, panda):
    env.reset(3)
    scene = PerceivedScene(panda, PerceptionConfig())
    q, fingers = env.q, env.proprio()[7:9]
    for name in CAMERAS:
        frame = env.render(name, rgb=False, depth=True)
        scene.integrate([(frame.camera, frame.depth)], q, fingers)
    wad = env.object_position("trash_0")
    top = scene.occupied[np.argmax(-np.linalg.norm(scene.occupied - wad, axis=1))]  # one voxel of the wad
    whole = scene.voxels.component(top[None], 0.12)
    assert whole is not None and len(whole) >= 8
    assert np.linalg.norm(whole[:, :2] - wad[:2], axis=1).max() < 0.045  # all of it the wad's
    assert np.ptp(whole[:, 0]) >= 0.02 and np.ptp(whole[:, 1]) >= 0.02  # more than one voxel across
    wall = np.array([*env.layout.bin_xy, 0.0]) + [0.0, 0.0, 0.08]
    on_bin = scene.occupied[np.argmin(np.linalg.norm(scene.occupied - wall, axis=1))]
    assert scene.voxels.component(on_bin[None], 0.12) is None  # the bin is wider than any object


def test_a_flying_pixel_between_a_foreground_and_its_background_is_not_used():
    from planners.perception import speckle_free

    cfg = PerceptionConfig(depth_sigma=0.002)
    depth = np.full((20, 20), 1.2)
    depth[5:15, 5:10] = 0.9  # a box in front of a wall
    depth[0:20, 10] = np.linspace(0.95, 1.15, 20)  # its right edge: each pixel mixed at another depth
    depth[2, 2] = 1.0  # a lone speckle on the wall
    ok = speckle_free(depth, cfg)
    assert not ok[5:15, 10].any() and not ok[2, 2]
    assert ok[5:15, 5:10].all() and ok[16:, :10].all() and ok[:, 12:].all()  # surfaces kept to their edges


def test_the_robots_shadow_is_the_points_whose_ray_grazes_it(panda):
    from planners.perception import SelfFilter

    sf = SelfFilter(panda, 0.01)
    placements = sf.placements(HOME_Q)
    capsule = next(T for geo, T in placements if isinstance(geo, __import__("coal").Capsule))
    centre = capsule[:3, 3]
    camera = centre + np.array([1.0, 0.0, 0.0])
    behind = centre - np.array([0.3, 0.0, 0.0])  # on the ray past the link
    beside = centre - np.array([0.3, 0.0, 0.0]) + np.array([0.0, 0.6, 0.0])
    shadow = sf.shadowed(np.array([behind, beside]), camera, HOME_Q)
    assert shadow.tolist() == [True, False]
    assert not sf.shadowed(np.array([beside]), centre, HOME_Q).any()  # a camera on a body: no shadow of it


def test_with_realsense_noise_the_robot_at_home_is_free_and_the_scene_is_kept(env, panda):
    """Fused from noisy depth (speckle and flying pixels dropped, the table and the self filter
    grown by 3 sigma, the robot's shadow removed), the map keeps 95% of what exact depth shows,
    adds little beside it, and leaves the robot at home clear by the margin."""
    from scipy.spatial import cKDTree

    from coa_hybrid.agents.world import PerceivedWorld
    from coa_hybrid.sim.cell import Cell
    from coa_hybrid.sim.noise import DepthNoise

    for seed in (1000, 1001):
        maps = []
        for noise in (None, DepthNoise(seed)):
            env.reset(seed)
            cell = Cell(env, env.success, noise)
            w = PerceivedWorld(cell, panda, PerceptionConfig(depth_sigma=cell.depth_sigma))
            for _ in range(3):
                w.perceive()
            maps.append(w.scene.occupied)
            if noise is not None:
                assert not w.world.check(cell.q, CollisionQuery(margin=0.01)).in_collision
        exact, noisy = maps
        assert (cKDTree(noisy).query(exact)[0] <= 0.0175).mean() >= 0.95  # recall
        assert (cKDTree(exact).query(noisy)[0] <= 0.0175).mean() >= 0.95  # precision
    unfiltered = PerceivedWorld(Cell(env, env.success, DepthNoise(1001)), panda)  # told nothing of the noise
    env.reset(1001)
    for _ in range(3):
        unfiltered.perceive()
    assert unfiltered.world.check(env.q, CollisionQuery(margin=0.01)).in_collision  # what the filters are for
