import numpy as np
import pytest

from coa_hybrid.affordances.types import (AffordanceChain, GraspAffordance, MovementAffordance, ObjectAffordance,
                                   SpatialAffordance)
from coa_hybrid.sim.env import Environment
from coa_hybrid.affordances.overlay import COLOURS, draw_chain
from coa_hybrid.tasks import make_task


@pytest.fixture(scope="module")
def camera():
    env = Environment(make_task("CleanTrash", obstacles=True))
    env.reset(0)
    cams = {c: env.camera(c) for c in ("front", "side", "wrist")}
    env.close()
    return cams


@pytest.mark.parametrize("name", ["front", "side", "wrist"])
def test_world_to_pixels_to_world_round_trip_is_exact(camera, name, rng):
    cam = camera[name]
    # points in front of the camera: along rays through random pixels at random depths
    uv = rng.uniform([0, 0], [cam.width, cam.height], size=(20, 2))
    world = cam.unproject(uv, rng.uniform(0.2, 2.0, 20))
    for cls in (GraspAffordance, SpatialAffordance, MovementAffordance):
        a = cls.from_world(cam, world)
        _, z = cam.project(world)
        back = a.lifted(cam, z)
        np.testing.assert_allclose(np.array(back.world), world, atol=1e-6)


def test_lifting_from_a_depth_image_reads_the_pixel(camera):
    cam = camera["front"]
    depth = np.full((cam.height, cam.width), 1.0, np.float32)
    chain = AffordanceChain("front", ObjectAffordance("trash", (10, 10, 20, 30)), GraspAffordance(((15.0, 20.0),)))
    lifted = chain.lifted(cam, depth)
    np.testing.assert_allclose(cam.project(np.array(lifted.grasp.world))[1], [1.0], atol=1e-9)
    np.testing.assert_allclose(cam.project(np.array([lifted.object.world]))[0], [[15.0, 20.0]], atol=1e-6)


def test_select_mask_and_validation():
    c = AffordanceChain("front", spatial=SpatialAffordance(((1, 2),)), movement=MovementAffordance(((1, 2), (3, 4))))
    assert c.select_mask == (False, False, True, True)
    assert c.without("spatial").select_mask == (False, False, False, True)
    assert AffordanceChain().empty
    with pytest.raises(ValueError, match="x0 < x1"):
        ObjectAffordance("trash", (5, 5, 1, 9))
    with pytest.raises(ValueError, match="at least 2"):
        MovementAffordance(((1, 2),))
    with pytest.raises(ValueError, match="unknown affordance"):
        c.without("placement")
    assert c.scaled(2.0).movement.points == ((2.0, 4.0), (6.0, 8.0))


def test_overlay_draws_each_affordance_in_its_colour_and_movement_thinner():
    img = np.zeros((128, 128, 3), np.uint8)
    chain = AffordanceChain("front", ObjectAffordance("trash", (20, 20, 50, 40)), GraspAffordance(((35, 30),)),
                            SpatialAffordance(((90, 90),)), MovementAffordance(((10, 110), (120, 110))))
    out = draw_chain(img.copy(), chain)
    assert out[20, 30].tolist() != [0, 0, 0]  # the box edge
    # the spatial point's centre carries its colour's dominant channel
    assert np.argmax(out[90, 90]) == int(np.argmax(COLOURS["spatial"]))
    assert np.argmax(out[30, 35]) == int(np.argmax(COLOURS["grasp"]))
    # the movement line is thin: a column through it changes only a few pixels
    col = np.any(out[:, 70] != 0, axis=1)
    assert 1 <= col[100:120].sum() <= 3
    # and low-saliency: dimmer than the points
    assert out[100:120, 70].max() < out[90, 90].max()
