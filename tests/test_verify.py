"""The verifier and the runtime safety filter on hand-made unsafe chains and chunks."""

import numpy as np
import pytest
from hypothesis import given, strategies as st
from hypothesis.extra.numpy import arrays

from coa_hybrid.sim.env import EnvConfig, Environment  # coa_hybrid first: MUJOCO_GL before mujoco
from coa_hybrid.sim.scene import TABLE, mirror_shapes
from coa_hybrid.tasks import make_task
from coa_hybrid.tasks.clean_trash import BIN_INNER_HALF, POT
from planners.collision import CollisionQuery, CollisionWorld
from planners.path import check_path
from planners.placement import PLACEMENT_LIFT
from planners.safety_filter import SafetyFilter
from planners.timing import check_limits
from coa_hybrid.affordances.lifting import lift_movement
from planners.verify import ChainVerifier, box_iou, discrete_frechet
from robots.limits import FRANKA_LIMITS, HOME_Q, PLANNING_INSET

SEED = 0  # a layout with the pot between the trash and the bin


@pytest.fixture(scope="module")
def scene(panda):
    env = Environment(make_task("CleanTrash", obstacles=True), EnvConfig())
    env.reset(SEED)
    world = CollisionWorld(panda, support=TABLE)
    world.set_obstacles(mirror_shapes(env.model, env.data))
    yield env, world, ChainVerifier(panda, world)
    env.close()


# ---- geometry ----------------------------------------------------------------------------------
finite = st.floats(-1.0, 1.0, allow_nan=False, width=32)


@given(arrays(float, st.tuples(st.integers(1, 6), st.just(3)), elements=finite),
       arrays(float, st.tuples(st.integers(1, 6), st.just(3)), elements=finite))
def test_frechet_is_a_symmetric_distance_bounded_by_the_endpoints(a, b):
    d = discrete_frechet(a, b)
    assert d == pytest.approx(discrete_frechet(b, a))
    assert d >= max(np.linalg.norm(a[0] - b[0]), np.linalg.norm(a[-1] - b[-1])) - 1e-9
    assert discrete_frechet(a, a) == 0.0


@given(arrays(float, (5, 3), elements=finite), arrays(float, (5, 3), elements=finite))
def test_frechet_never_exceeds_the_pointwise_distance(a, b):
    assert discrete_frechet(a, b) <= np.max(np.linalg.norm(a - b, axis=1)) + 1e-9


def test_box_iou():
    assert box_iou((0, 0, 2, 2), (0, 0, 2, 2)) == 1.0
    assert box_iou((0, 0, 2, 2), (1, 0, 3, 2)) == pytest.approx(1 / 3)
    assert box_iou((0, 0, 1, 1), (2, 2, 3, 3)) == 0.0


def test_rays_reach_the_asked_height_at_the_same_pixel(scene):
    env = scene[0]
    cam = env.camera("front")
    uv = np.array([[20.0, 30.0], [64.0, 64.0], [100.0, 90.0]])
    pts, reached = cam.at_height(uv, np.array([0.0, 0.1, 0.3]))
    assert reached.all()
    np.testing.assert_allclose(pts[:, 2], [0.0, 0.1, 0.3], atol=1e-9)
    np.testing.assert_allclose(cam.project(pts)[0], uv, atol=1e-6)


def test_a_movement_is_never_lifted_behind_the_surface(scene):
    env = scene[0]
    f = env.render("front", rgb=False, depth=True)
    cam = f.camera
    uv = np.array([[40.0, 60.0], [64.0, 64.0], [90.0, 70.0]])
    pts = lift_movement(cam, uv, f.depth, -0.2, -0.2, floor=0.01)  # asked to go below the table
    depth_of_pts = (np.linalg.inv(cam.T_world_cam) @ np.c_[pts, np.ones(3)].T)[2]
    ij = np.rint(uv).astype(int)
    assert np.all(depth_of_pts <= f.depth[ij[:, 1], ij[:, 0]] - 0.01 + 1e-6)


# ---- object --------------------------------------------------------------------------------------
def test_object_box_checks(scene):
    v = scene[2]
    seg = {"trash_0": (48.0, 55.0, 54.0, 62.0)}
    assert v.verify_object((47.0, 54.0, 55.0, 62.0), (128, 128), seg).match == "trash_0"
    assert v.verify_object((90.0, 10.0, 99.0, 20.0), (128, 128), seg).code == "E_OBJECT_MISMATCH"
    assert v.verify_object((50.0, 50.0, 50.5, 60.0), (128, 128), seg).code == "E_BOX_DEGENERATE"
    assert v.verify_object((np.nan, 0.0, 5.0, 5.0), (128, 128), seg).code == "E_NAN"
    assert v.verify_object(None, (128, 128), seg).status == "rejected"


# ---- grasp ---------------------------------------------------------------------------------------
def test_a_grasp_on_the_trash_is_reachable_and_one_outside_reach_is_rejected(scene):
    env, world, v = scene
    p = env.object_position("trash_0")
    pads = p + np.array([[0.0, -0.02, 0.0], [0.0, 0.02, 0.0]])
    ok = v.verify_grasp(np.vstack([p + [0, 0, 0.01], pads]), HOME_Q, "trash_0")
    assert ok.usable and ok.q.shape == (2, 7)
    q_pre, q_grasp = ok.q
    assert world.is_valid(q_pre, v.transit_query())
    assert check_path(world, ok.q, v.near_query("trash_0")).ok
    np.testing.assert_allclose(ok.world[0, :2], p[:2], atol=1e-9)

    far = v.verify_grasp(np.array([[1.5, 0.0, 0.02]]), HOME_Q, "trash_0")
    assert far.status == "rejected" and far.code == "E_GRASP_OUT_OF_REACH" and far.q is None
    nan = v.verify_grasp(np.array([[np.nan, 0.0, 0.02]]), HOME_Q, "trash_0")
    assert nan.code == "E_NAN"


def test_a_grasp_inside_the_pot_is_rejected_for_collision(scene):
    env, _, v = scene
    pot = np.array([*env.layout.pot_xy, 0.06])
    r = v.verify_grasp(np.array([pot]), HOME_Q, "trash_0")
    assert r.status == "rejected" and r.code == "E_GRASP_COLLISION"


# ---- spatial -------------------------------------------------------------------------------------
def _spatial(env, v, points):
    region = env.task.placement_region(env.layout, "trash_0")
    lo = np.array([*(np.array(region.centre_xy) - region.half_xy), region.z - 0.01])
    hi = np.array([*(np.array(region.centre_xy) + region.half_xy), region.z + 0.01])
    shapes = mirror_shapes(env.model, env.data)
    obj = [s for s in shapes if s.name == "trash_0"]
    others = [s for s in shapes if s.name not in ("trash_0", TABLE)]
    return v.verify_spatial(points, lo, hi, object_shapes=obj, reference=env.object_position("trash_0"),
                            obstacles=others, release_height=0.2, q_current=HOME_Q, resting_z=region.z), region


def test_placement_inside_the_bin_wall_is_dropped(scene):
    env, _, v = scene
    region = env.task.placement_region(env.layout, "trash_0")
    cx, cy = region.centre_xy
    z = region.z + PLACEMENT_LIFT
    centre = [cx, cy, z]
    wall = [cx + BIN_INNER_HALF - 0.002, cy, z]  # the wad's centre 2 mm from the wall: it intersects it
    r, _ = _spatial(env, v, np.array([centre, wall]))
    assert r.status == "refined" and r.code == "R_SPATIAL_DROPPED" and r.dropped == (1,)
    assert len(r.world) == 1 and r.world[0, :2] == pytest.approx([cx, cy])
    only_wall, _ = _spatial(env, v, np.array([wall]))
    assert only_wall.status == "rejected" and only_wall.code == "E_SPATIAL_UNSAFE"
    outside, _ = _spatial(env, v, np.array([[cx + 0.3, cy, z]]))
    assert outside.code == "E_SPATIAL_OUTSIDE"
    nan, _ = _spatial(env, v, np.array([[np.nan, cy, z]]))
    assert nan.code == "E_NAN"


# ---- movement ------------------------------------------------------------------------------------
def test_a_movement_through_the_pot_is_replanned_around_it(scene, panda, pose_q):
    env, world, v = scene
    pot = np.array([*env.layout.pot_xy, 0.08])
    start = panda.fk(HOME_Q).translation
    q_query = CollisionQuery(margin=0.01)
    # from above the trash, straight through the pot's body, to above the bin
    p0 = env.object_position("trash_0") + [0, 0, 0.15]
    bin_xy = np.array(env.layout.bin_xy)
    p1 = np.array([*bin_xy, 0.2])
    q0 = pose_q(p0)
    assert world.is_valid(q0, q_query)
    pts = np.array([p0, pot + [0, 0, -0.02], pot, pot + [0, 0, 0.02], p1])
    r = v.verify_movement(pts, q0, q_query)
    assert r.status == "refined" and r.code == "R_MOVEMENT_REPLANNED" and r.repaired > 0
    assert check_path(world, r.q, q_query).ok  # the refined joint path keeps the 1 cm margin
    assert r.frechet > 0.0 and len(r.world) == len(pts)
    assert not np.allclose(start, r.world[0])
    clear = v.verify_movement(np.array([p0, p0 + [0, 0, 0.05]]), q0, q_query)
    assert clear.status == "accepted" and clear.repaired == 0.0 and clear.frechet < 0.01
    assert v.verify_movement(np.array([p0, [np.nan, 0, 0]]), q0, q_query).code == "E_NAN"


# ---- the runtime safety filter -------------------------------------------------------------------
@pytest.fixture
def filt(scene):
    world = scene[1]
    f = SafetyFilter(world, dt=0.02, steps_per_action=5)
    f.reset(HOME_Q)
    return f


def _chunk(offsets, joint=0, gripper=0.08):
    c = np.tile(np.r_[HOME_Q, gripper], (len(offsets), 1))
    c[:, joint] += offsets
    return c


def test_filter_passes_a_gentle_chunk_unchanged(filt):
    r = filt.filter(_chunk([0.005, 0.01, 0.015, 0.02]), CollisionQuery())
    assert r.ok and r.code == "OK" and not r.smoothed and r.q.shape == (20, 7)
    np.testing.assert_allclose(r.q[-1], _chunk([0.02])[0, :7])


def test_filter_smooths_a_fast_chunk_into_the_limits(filt):
    r = filt.filter(_chunk([0.05, 0.1, 0.15, 0.2]), CollisionQuery())
    assert r.ok and r.smoothed and r.code == "R_ACTION_SMOOTHED"
    assert check_limits(np.vstack([np.tile(HOME_Q, (3, 1)), r.q]), 0.02).ok
    stop = filt.stop(CollisionQuery())
    assert stop.ok and check_limits(np.vstack([r.q, stop.q]), 0.02).ok


@pytest.mark.parametrize("chunk, code", [
    (_chunk([0.0, np.nan, 0.0, 0.0]), "E_ACTION_NONFINITE"),
    (_chunk([0.0, 0.0, 0.0, 10.0]), "E_ACTION_Q_LIMIT"),
    (_chunk([0.6, 0.6, 0.6, 0.6]), "E_ACTION_DISCONTINUOUS"),
    (_chunk([0.2, -0.2, 0.2, -0.2]), "E_ACTION_INFEASIBLE"),
    (np.zeros((4, 7)), "E_ACTION_SHAPE"),
    (_chunk([0.0, 0.0, 0.0, 0.0], gripper=0.09), "E_ACTION_GRIPPER"),
])
def test_filter_rejects_unsafe_chunks_and_sends_nothing(filt, chunk, code):
    r = filt.filter(chunk, CollisionQuery())
    assert not r.ok and r.code == code and len(r.q) == 0
    assert np.array_equal(filt.commanded, HOME_Q)  # nothing moved the filter's state


def test_filter_looks_ahead_for_collisions(scene, filt, pose_q):
    env, world, v = scene
    # a chunk that dives the hand into the pot from just above it
    pot = np.array([*env.layout.pot_xy, 0.3])
    q_above = pose_q(pot + [0, 0, 0.08])
    assert world.is_valid(q_above, CollisionQuery(margin=0.01))
    filt.reset(q_above)
    q_in = pose_q(pot - [0, 0, 0.1], q_above)
    chunk = np.c_[np.linspace(q_above, q_in, 13)[1:], np.full(12, 0.08)]
    r = filt.filter(chunk, CollisionQuery())
    assert not r.ok and r.code == "E_ACTION_COLLISION" and POT in r.reason


def test_filter_follows_commands_sent_without_it_and_stops_from_their_motion(filt):
    moving = np.tile(HOME_Q, (3, 1))
    moving[:, 0] += [0.0, 0.03, 0.06]  # 1.5 rad/s on joint 1, sent by someone else
    filt.follow(moving)
    assert np.array_equal(filt.commanded, moving[-1])
    stop = filt.stop(CollisionQuery())
    assert stop.ok and len(stop.q) > 1 and stop.q[-1, 0] > moving[-1, 0]  # it brakes, it does not jump
    assert check_limits(np.vstack([moving, stop.q]), 0.02).ok
    filt.follow(HOME_Q)  # a single command: at rest there
    assert len(filt.stop(CollisionQuery()).q) == 0


def test_filter_limits_are_the_franka_ones(filt):
    assert np.array_equal(filt.limits.q_max, FRANKA_LIMITS.q_max)


# ---- a whole chain in pixels, through the verified agent's lifting -------------------------------
def test_a_pixel_chain_is_lifted_verified_and_refined(ck, panda):
    from coa_hybrid.affordances.types import (AffordanceChain, GraspAffordance, MovementAffordance, ObjectAffordance,
                                       SpatialAffordance)
    from coa_hybrid.policy.loading import load_policy
    from coa_hybrid.affordances.text import parse
    from coa_hybrid.agents.verified import VerifiedAgent
    from coa_hybrid.affordances.labels import mask_box
    from coa_hybrid.report import SafetyReport

    env = Environment(make_task("CleanTrash", obstacles=True), EnvConfig())
    env.reset(SEED)
    agent = VerifiedAgent(env, SafetyReport(run={}), load_policy(ck), panda=panda, instruction="clean the table")
    f = env.render("front", rgb=False, depth=True, seg=True)
    cam = f.camera
    p = env.object_position("trash_0")
    region = env.task.placement_region(env.layout, "trash_0")
    pot = np.array([*env.layout.pot_xy, 0.1])
    tcp = env.tcp_pose()[:3, 3]
    chain = AffordanceChain(
        "front",
        ObjectAffordance("trash", mask_box(f.seg, env.object_names.index("trash_0"))),
        GraspAffordance.from_world(cam, np.vstack([p, p + [0, -0.02, 0], p + [0, 0.02, 0]])),
        SpatialAffordance.from_world(cam, np.array([[*region.centre_xy, region.z]])),
        MovementAffordance.from_world(cam, np.vstack([tcp, np.linspace(pot + [0, 0, 0.1], pot, 4)])))
    vc = agent.verify(chain, cam, f.depth, f.seg)
    v = vc.verdicts
    assert v["object"].status == "accepted" and v["object"].match == "trash_0"
    assert v["grasp"].usable and np.linalg.norm(v["grasp"].world[0, :2] - p[:2]) < 0.01
    assert v["spatial"].status == "accepted"
    assert v["movement"].status in ("refined", "rejected") and v["movement"].status != "accepted"
    # what conditions the head: accepted as predicted, refined re-projected, rejected removed
    assert vc.verified.object == chain.object and vc.verified.spatial == chain.spatial
    assert (vc.verified.movement is None) == (v["movement"].status == "rejected")
    # an empty text is an empty chain: rejected as a whole
    empty = agent.verify(parse("", camera="front").chain, cam, f.depth, f.seg)
    assert empty.verdicts["chain"].code == "E_EMPTY_CHAIN" and empty.verified.empty
    # NaN in the text never becomes a point: the parser drops it, the affordance is missing
    nan = parse("grasp: [nan, 5], [3, 4]. movement: [1, 2], [inf, 3]", camera="front")
    assert nan.problems and nan.chain.movement is None
    env.close()


def test_a_retreat_may_leave_the_trash_behind_but_never_the_pot(ck, panda, pose_q):
    """When the policy leaves a finger on a wad, the planner's start is in collision: the retreat
    straight up may leave that wad behind unchecked, never the protected pot."""
    from itertools import product

    from coa_hybrid.policy.loading import load_policy
    from coa_hybrid.agents.verified import VerifiedAgent
    from coa_hybrid.report import SafetyReport

    env = Environment(make_task("CleanTrash", obstacles=True), EnvConfig())
    env.reset(SEED)
    agent = VerifiedAgent(env, SafetyReport(run={}), load_policy(ck), panda=panda, instruction="clean the table")
    agent.expert.sync_world()
    world = agent.expert.world

    def touching(centre, name, z):
        for dx, dy in product((0.0, 0.03, -0.03, 0.045, -0.045), repeat=2):
            q = pose_q(np.array([centre[0] + dx, centre[1] + dy, z]))
            if name in {b for _, b in world.check(q, CollisionQuery(margin=0.0)).pairs}:
                return q
        raise AssertionError(f"no pose touching {name}")

    wad = env.object_position("trash_0")
    q = touching(wad, "trash_0", wad[2] + 0.01)
    assert "trash_0" in agent.supervisor.left_behind(q)
    pot = env.layout.pot_xy
    q = touching(pot, "flower_pot", 0.12)
    assert "flower_pot" not in agent.supervisor.left_behind(q)
    env.close()


def test_filter_keeps_room_to_brake_before_a_joint_stop(scene):
    """Targets inside the range are not enough: a chunk that ends fast near a stop is rejected,
    because the stop from its end (and the servo's velocity feed-forward on the way) would pass
    it. Far enough from the stop the same motion passes, and its stop stays inside."""
    lead = np.full(7, 0.1)  # the simulated servo's Kv / Kp
    hi = FRANKA_LIMITS.q_max[6] - PLANNING_INSET
    dt = 0.02

    def moving_towards_the_stop(end_gap):
        f = SafetyFilter(scene[1], dt=dt, steps_per_action=5, servo_lead=lead)
        end = HOME_Q.copy()
        end[6] = hi - end_gap
        recent = np.tile(end, (3, 1))
        recent[:, 6] -= 0.2 + 0.04 * np.arange(3)[::-1]  # 2 rad/s on joint 7, sent before
        f.follow(recent)
        return f, np.r_[end, 0.08][None]  # one more policy period at 2 rad/s

    f, chunk = moving_towards_the_stop(0.02)
    r = f.filter(chunk, CollisionQuery())
    assert not r.ok and r.code == "E_ACTION_BRAKE_RANGE" and "panda_joint7" in r.reason
    f, chunk = moving_towards_the_stop(0.6)
    r = f.filter(chunk, CollisionQuery())
    assert r.ok, r.reason
    path = np.vstack([r.q, f.stop(CollisionQuery()).q])
    assert np.all(path[:, 6] <= FRANKA_LIMITS.q_max[6])
    assert np.all(path[1:, 6] + lead[6] * np.diff(path[:, 6]) / dt <= FRANKA_LIMITS.q_max[6])
    assert f.beyond_range(path[0], path[1:]) is None
    # the same check without a feed-forward: positions only
    g = SafetyFilter(scene[1], dt=dt, steps_per_action=5)
    fast = np.tile(HOME_Q, (2, 1))
    fast[:, 6] = [hi - 0.02, hi + 0.01]  # inside the range, at 1.5 rad/s: the command is 0.15 rad ahead
    assert g.beyond_range(fast[0], fast[1:]) is None
    assert "servo command" in f.beyond_range(fast[0], fast[1:])


def test_a_grasp_counts_only_once_the_fingers_have_stopped_on_the_object(ck, panda):
    """The verified and DAgger agents judge the policy's grasp after each chunk. Mid-way through
    closing the fingers are wider than GRASP_MIN_WIDTH whether or not they will close on the
    wad: judged then, an empty hand was taken for a grasp (and the DAgger planner then carried
    nothing to the bin, labelled "held"). Without gravity the wad stays where it is put."""
    from coa_hybrid.policy.loading import load_policy
    from coa_hybrid.constants import GRASP_MIN_WIDTH
    from coa_hybrid.agents.verified import VerifiedAgent
    from coa_hybrid.report import SafetyReport

    env = Environment(make_task("CleanTrash", obstacles=True), EnvConfig())

    def close_on(offset_z: float) -> tuple[bool, VerifiedAgent, float]:
        """Close the hand with trash_0 at the TCP + offset_z: (held while the fingers still
        moved, the agent, the final opening)."""
        env.reset(SEED)
        env.model.opt.gravity[:] = 0.0
        agent = VerifiedAgent(env, SafetyReport(run={}), load_policy(ck), panda=panda, instruction="clean the table")
        joint = env.model.joint("trash_0_free")
        adr, dof = joint.qposadr[0], joint.dofadr[0]
        env.data.qpos[adr: adr + 3] = env.tcp_pose()[:3, 3] + [0.0, 0.0, offset_z]
        env.data.qvel[dof: dof + 6] = 0.0
        agent.supervisor.gripper = 0.0  # the policy commanded the gripper closed
        early = False
        for _ in range(60):  # 1.2 s: long enough to close
            env.step(np.concatenate([env.commanded_q, [0.0]]))
            moving = env.finger_speed() > 0.01
            agent.supervisor.update_holding()
            early |= moving and agent.expert.holding
        return early, agent, env.observe().gripper_width

    early, agent, width = close_on(-0.045)  # below the fingertips, within HOLD_TOLERANCE: nothing between them
    assert not early and not agent.expert.holding and width < GRASP_MIN_WIDTH
    early, agent, width = close_on(0.0)  # between the pads
    assert not early and agent.expert.holding and width > GRASP_MIN_WIDTH
    # the wad slips out: once the fingers have shut on nothing, the hand holds nothing
    joint = env.model.joint("trash_0_free")
    env.data.qpos[joint.qposadr[0]: joint.qposadr[0] + 3] += [0.0, 0.0, -0.1]
    for _ in range(40):
        env.step(np.concatenate([env.commanded_q, [0.0]]))
        agent.supervisor.update_holding()
    assert not agent.expert.holding and env.observe().gripper_width < GRASP_MIN_WIDTH
    env.close()


def test_the_runtime_filter_check_fails_when_a_stop_entered_the_margin(scene, pose_q):
    """The report's runtime_filter check is computed from the stops the filter sent: pass while
    no stop touches anything, fail (E_STOP_COLLISION) once one does."""
    from collections import Counter

    from coa_hybrid.agents.supervision import VERIFIED_KINDS, summary_checks
    from coa_hybrid.report import SafetyReport

    env, world, _ = scene
    pot = np.array([*env.layout.pot_xy, 0.3])
    q_above = pose_q(pot + [0, 0, 0.035])
    assert world.is_valid(q_above, CollisionQuery())  # 3.5 cm above the pot: clear of the margin
    q_in = pose_q(pot - [0, 0, 0.1], q_above)
    f = SafetyFilter(world, dt=0.02, steps_per_action=5)

    def runtime_filter():
        report = SafetyReport(run={})
        summary_checks(report, {k: Counter() for k in VERIFIED_KINDS}, f.counts, 0)
        return next(c for c in report.checks if c.id == "runtime_filter")

    f.reset(q_above)
    assert f.stop(CollisionQuery()).ok and runtime_filter().status == "pass"
    step = 0.05 * (q_in - q_above) / np.max(np.abs(q_in - q_above))  # 2.5 rad/s straight down at the pot
    f.follow(np.array([q_above - 2 * step, q_above - step, q_above]))  # sent by someone else
    assert not f.stop(CollisionQuery()).ok  # braking from there carries the hand into the pot
    check = runtime_filter()
    assert check.status == "fail" and check.code == "E_STOP_COLLISION" and check.value == 1.0


def test_the_runtime_filter_check_fails_when_a_stop_went_past_the_limits(filt):
    """Commands sent without the filter at twice joint 1's speed limit: the stop from there (Ruckig
    starts from the state clipped into its limits) breaks the acceleration limit against what was
    really sent, and the check says so."""
    from collections import Counter

    from coa_hybrid.agents.supervision import VERIFIED_KINDS, summary_checks
    from coa_hybrid.report import SafetyReport

    moving = np.tile(HOME_Q, (3, 1))
    moving[:, 0] += [0.0, 0.09, 0.18]  # 4.5 rad/s on joint 1 (limit 2.175)
    filt.follow(moving)
    filt.stop(CollisionQuery())
    assert filt.counts["stops_over_limits"] == 1 and filt.worst_stop is not None
    report = SafetyReport(run={})
    summary_checks(report, {k: Counter() for k in VERIFIED_KINDS}, filt.counts, 0)
    check = next(c for c in report.checks if c.id == "runtime_filter")
    assert check.status == "fail" and check.code == "E_STOP_LIMITS"
