import mujoco
import numpy as np
import pytest

from robots.cameras import CAMERAS, intrinsics_matrix, mujoco_to_opencv, project, unproject
from robots.description import TCP_FRAME
from robots.errors import InvalidFrame
from robots.limits import FRANKA_LIMITS, HOME_Q, JOINT_NAMES
from robots.mujoco_panda import build_panda_spec


@pytest.fixture(scope="module")
def mj():
    model = build_panda_spec(cameras=CAMERAS).compile()
    return model, mujoco.MjData(model)


def test_limits_table_matches_the_datasheet():
    assert FRANKA_LIMITS.q_min[3] == -3.0718 and FRANKA_LIMITS.q_max[5] == 3.7525
    assert FRANKA_LIMITS.qd_max[4] == 2.61 and FRANKA_LIMITS.qdd_max[1] == 7.5 and FRANKA_LIMITS.qddd_max[6] == 10000
    assert np.all(FRANKA_LIMITS.q_min < HOME_Q) and np.all(HOME_Q < FRANKA_LIMITS.q_max)
    with pytest.raises(ValueError):
        FRANKA_LIMITS.scaled(velocity=1.5)


def test_mujoco_and_pinocchio_agree_on_the_tcp(mj, panda, rng):
    model, data = mj
    sid = model.site(TCP_FRAME).id
    for _ in range(100):
        q = rng.uniform(FRANKA_LIMITS.q_min, FRANKA_LIMITS.q_max)
        data.qpos[:7] = q
        mujoco.mj_kinematics(model, data)
        T = panda.fk(q)
        assert np.abs(data.site_xpos[sid] - T.translation).max() < 1e-6
        assert np.abs(data.site_xmat[sid].reshape(3, 3) - T.rotation).max() < 1e-6


def test_joint_order_and_actuators(mj):
    model, _ = mj
    assert [model.joint(i).name for i in range(7)] == list(JOINT_NAMES)
    assert model.nu == 8 and model.actuator(7).name == "gripper"
    np.testing.assert_allclose(model.actuator_ctrlrange[:7, 0], FRANKA_LIMITS.q_min)


def test_model_steps_at_home_without_warnings(mj):
    model, data = mj
    mujoco.mj_resetData(model, data)
    data.qpos[:7] = HOME_Q
    data.ctrl[:7] = HOME_Q
    data.ctrl[7] = data.qpos[7] = data.qpos[8] = 0.04
    for _ in range(1000):
        mujoco.mj_step(model, data)
    assert all(data.warning[i].number == 0 for i in range(len(data.warning)))
    assert np.abs(data.qpos[:7] - HOME_Q).max() < 1e-3


def test_unknown_frame_lists_the_valid_ones(panda):
    with pytest.raises(InvalidFrame, match="panda_hand_tcp"):
        panda.fk(HOME_Q, "panda_elbow")


def test_capsule_geometry_merged_and_fingers_are_boxes(panda):
    kinds = {type(o.geometry).__name__ for o in panda.geom_model.geometryObjects}
    assert kinds == {"Capsule", "Box"}
    assert len(panda.geom_model.collisionPairs) > 0


def test_projection_round_trip(rng):
    K = intrinsics_matrix(55.0, 128, 96)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rng.normal(size=3)
    p_cam = rng.uniform([-0.3, -0.3, 0.5], [0.3, 0.3, 2.0], size=(50, 3))
    pts = p_cam @ R.T + T[:3, 3]
    uv, z = project(pts, K, T)
    np.testing.assert_allclose(unproject(uv, z, K, T), pts, atol=1e-9)


def test_opencv_camera_looks_along_z(mj):
    model, data = mj
    mujoco.mj_forward(model, data)
    cid = model.camera("wrist").id
    T = mujoco_to_opencv(data.cam_xpos[cid], data.cam_xmat[cid])
    # the MuJoCo camera looks along its -z; OpenCV's z must be that direction
    np.testing.assert_allclose(T[:3, 2], -data.cam_xmat[cid].reshape(3, 3)[:, 2])
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)
