"""Label correctness against simulator ground truth."""

import cv2
import numpy as np
import pytest

from coa_hybrid.data.collect import DemoRecorder
from coa_hybrid.data.recorder import object_box
from coa_hybrid.sim.env import Environment
from coa_hybrid.affordances.labels import LabelConfig, kmeans_medoids, mask_box, spatial_points
from planners.path import resample_polyline
from coa_hybrid.evaluation.runner import RunConfig, environment_info, run_episode
from coa_hybrid.sim.scene import mirror_shapes
from coa_hybrid.tasks import make_task
from planners.placement import free_placements


@pytest.fixture(scope="module")
def env():
    e = Environment(make_task("CleanTrash", obstacles=True))
    yield e
    e.close()


def _vertices(env, obj):
    m, d = env.model, env.data
    out = []
    for g in range(m.ngeom):
        if m.geom(g).name.startswith(obj + "/"):
            R, p, s = d.geom_xmat[g].reshape(3, 3), d.geom_xpos[g], m.geom_size[g]
            out += [p + R @ (np.array([a, b, c]) * s) for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)]
    return np.array(out)


def _iou(a, b):
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def test_object_box_matches_projected_vertices_when_unoccluded(env):
    cfg, tested = LabelConfig(), 0
    for seed in range(6):
        env.reset(seed)
        cam = env.camera("front")
        seg = env.render("front", rgb=False, seg=True).seg
        for t in env.layout.trash:
            uv, _ = cam.project(_vertices(env, t.name))
            hull = cv2.contourArea(cv2.convexHull(uv.astype(np.float32)))
            visible = (seg == env.object_names.index(t.name)).sum()
            if visible < 0.8 * hull:
                continue  # (partly) occluded: the IoU bound is for unoccluded objects
            box = object_box(env, "front", t.name, cfg)
            vbox = (uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max())
            assert _iou(box, vbox) >= 0.8
            centre, _ = cam.project(env.object_position(t.name)[None])
            assert box[0] <= centre[0, 0] <= box[2] and box[1] <= centre[0, 1] <= box[3]
            tested += 1
    assert tested >= 6


def test_hidden_object_has_no_box():
    seg = np.zeros((8, 8), int)
    assert mask_box(seg, 3) is None
    seg[2, 5] = 3
    assert mask_box(seg, 3) == (5.0, 2.0, 6.0, 3.0)
    assert mask_box(seg, 3, min_pixels=2) is None


def test_spatial_points_are_free_and_inside_the_bin(env):
    for seed in range(3):
        env.reset(seed)
        shapes = mirror_shapes(env.model, env.data)
        t = env.layout.trash[0].name
        obj = [s for s in shapes if s.name == t]
        others = [s for s in shapes if s.name != t]
        region = env.task.placement_region(env.layout, t)
        pts = spatial_points(region, obj, env.object_position(t), others, LabelConfig(), np.random.default_rng(0))
        assert 1 <= len(pts) <= LabelConfig().n_spatial
        cx, cy = region.centre_xy
        assert np.all(np.abs(pts[:, 0] - cx) <= region.half_xy[0]) and np.all(np.abs(pts[:, 1] - cy) <= region.half_xy[1])
        assert np.all(free_placements(pts, obj, env.object_position(t), others))
        # and a wall-hugging placement is rejected
        wall = np.array([[cx + region.half_xy[0], cy, pts[0, 2]]])
        assert not free_placements(wall, obj, env.object_position(t), others)[0]


def test_kmeans_medoids_drops_outliers_and_returns_members(rng):
    a = rng.normal([0, 0], 0.01, (60, 2))
    b = rng.normal([1, 1], 0.01, (40, 2))
    outlier = np.array([[5.0, 5.0]])
    pts = np.vstack([a, b, outlier])
    med = kmeans_medoids(pts, 3, outlier_share=0.1)
    assert len(med) == 2
    assert all(any(np.allclose(m, p) for p in pts) for m in med)
    assert np.linalg.norm(med[0]) < 0.05  # largest cluster first


def test_resample_polyline_is_even_and_on_the_path():
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    r = resample_polyline(pts, 5)
    np.testing.assert_allclose(r, [[0, 0], [0.5, 0], [1, 0], [1, 0.5], [1, 1]])
    np.testing.assert_allclose(resample_polyline(pts[:1], 3), np.zeros((3, 2)))


@pytest.fixture(scope="module")
def demo(env, panda):
    recs = []
    rep = run_episode(env, 2, RunConfig(task="CleanTrash", obstacles=True), panda=panda, sha="t",
                      env_info=environment_info(), observers=[lambda e: recs.append(DemoRecorder(e)) or recs[-1]])
    assert rep["outcome"]["success"]
    return recs[0]


def test_movement_points_follow_the_recorded_gripper_path_within_a_pixel(env, demo):
    cam = demo.label_camera
    tcp = np.array(demo.tcp)
    horizon = int(round(LabelConfig().horizon / env.config.control_dt))
    move = demo.arrays["affordance"]["movement_points"]
    for i, st in enumerate(demo.steps[::7]):
        c = st["control_index"]
        uv, _ = cam.project(tcp[c: c + horizon + 1])
        for p in move[i * 7]:
            if len(uv) == 1:
                d = np.linalg.norm(uv[0] - p)
            else:
                a, b = uv[:-1], uv[1:]
                ab = b - a
                t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
                d = np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1))
            assert d <= 1.0


def test_selection_drops_object_and_grasp_while_holding(demo):
    aff = demo.arrays["affordance"]
    holding = np.array([s["holding"] for s in demo.steps])
    assert holding.any() and (~holding).any()
    assert not aff["select_mask"][holding, 0].any() and not aff["select_mask"][holding, 1].any()
    assert aff["select_mask"][holding, 2].all() and aff["select_mask"][:, 3].all()
    # before the first grasp every affordance is there (the trash is visible at the start)
    assert aff["select_mask"][0].all()
    status = aff["object_status"]
    assert set(status[holding]) == {"held"} and status[0] == "visible"
    # a step without a box says why: the object is hidden from the camera (or held, or done)
    no_box = ~aff["select_mask"][:, 0]
    assert set(status[no_box]) <= {"hidden", "held", "none"}
    # the text says the same as the arrays
    from coa_hybrid.affordances.text import parse
    for i in range(0, len(aff["text"]), 9):
        assert parse(str(aff["text"][i])).chain.select_mask == tuple(aff["select_mask"][i])


def test_grasp_label_projects_the_grasp_the_expert_made(demo):
    aff = demo.arrays["affordance"]
    cam = demo.label_camera
    first = demo.steps[0]["target"]
    uv, _ = cam.project(demo.grasp_points[first])
    np.testing.assert_allclose(aff["grasp_points"][0], uv, atol=1e-3)


def test_spatial_points_of_a_working_region_are_its_own_points():
    """Where the object works rather than rests (a nail's head, a peg: `free=False`) the spatial
    points are the region's, at its height, though the object placed there would overlap others."""
    from coa_hybrid.sim.env import Environment
    from coa_hybrid.tasks import make_task

    env = Environment(make_task("NailHammer", obstacles=True))
    env.reset(0)
    shapes = mirror_shapes(env.model, env.data)
    obj = [s for s in shapes if s.name == "hammer"]
    others = [s for s in shapes if s.name != "hammer"]
    region = env.task.placement_region(env.layout, "hammer")
    assert not region.free
    pts = spatial_points(region, obj, env.object_position("hammer"), others, LabelConfig(), np.random.default_rng(0))
    assert 1 <= len(pts) <= LabelConfig().n_spatial and np.allclose(pts[:, 2], region.z)
    cx, cy = region.centre_xy
    assert np.all(np.abs(pts[:, 0] - cx) <= region.half_xy[0]) and np.all(np.abs(pts[:, 1] - cy) <= region.half_xy[1])
    assert not np.any(free_placements(pts, obj, env.object_position("hammer"), others))  # the hammer would be in the block
    env.close()
