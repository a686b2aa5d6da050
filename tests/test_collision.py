import numpy as np
import pytest

from planners.collision import CollisionQuery, CollisionWorld
from planners.path import check_path, densify
from planners.shapes import Shape, box_shape
from robots.limits import HOME_Q

TABLE = box_shape("table", [0.35, 0.0, -0.02], [0.65, 0.75, 0.02])


@pytest.fixture
def world(panda):
    w = CollisionWorld(panda)
    w.set_obstacles([TABLE])
    return w


def test_home_is_free_and_the_table_is_below(world):
    res = world.check(HOME_Q)
    assert not res.in_collision and res.pairs == ()
    assert 0.2 < res.min_distance < 0.6


def test_colliding_pair_is_named(world, panda):
    q = HOME_Q.copy()
    q[1] = 1.0  # bend forward into the table
    res = world.check(q)
    assert res.in_collision
    assert any(b == "table" for _, b in res.pairs)
    assert res.min_distance < 0


def test_margin_and_ignore(world, pose_q):
    q = pose_q([0.5, 0.0, 0.12])  # finger tips ~1.0 cm above the table
    d, _ = world.clearance(q)
    assert world.is_valid(q, CollisionQuery(margin=0.5 * d))
    assert not world.is_valid(q, CollisionQuery(margin=2.0 * d))
    assert world.is_valid(q, CollisionQuery(margin=2.0 * d, ignore=frozenset({"table"})))
    assert world.is_valid(q, CollisionQuery(margin=2.0 * d, margins=(("table", 0.5 * d),)))


def test_thin_wall_between_sparse_waypoints_is_caught(world, pose_q):
    a = pose_q([0.45, -0.20, 0.30])
    b = pose_q([0.45, 0.20, 0.30], a)
    wall = box_shape("wall", [0.45, 0.0, 0.30], [0.10, 0.002, 0.10])  # 4 mm thick
    world.set_obstacles([TABLE, wall])
    assert world.is_valid(a) and world.is_valid(b)  # both ends free: only a dense check sees the wall
    chk = check_path(world, np.stack([a, b]))
    assert not chk.ok and chk.first_invalid > 0
    assert chk.largest_step <= chk.resolution + 1e-12


def test_held_object_collides_with_obstacles(world, panda, pose_q):
    q = pose_q([0.5, 0.0, 0.30])
    T_tcp = panda.fk(q).homogeneous
    held = Shape("cup", "box", (0.02, 0.02, 0.10), T_tcp)  # 20 cm tall box in the hand
    post = box_shape("post", T_tcp[:3, 3] - [0, 0, 0.12], [0.03, 0.03, 0.03])  # its top 9 cm below the TCP
    world.set_obstacles([TABLE, post])
    assert world.is_valid(q)
    world.attach([held], q)
    assert not world.is_valid(q)
    assert any(a == "held:cup" for a, _ in world.check(q).pairs)
    world.detach()
    assert world.is_valid(q)


def test_shapes_validate():
    with pytest.raises(ValueError, match="kind must be one of"):
        Shape("x", "cone", (0.1,), np.eye(4))
    with pytest.raises(ValueError, match="half extents"):
        Shape("x", "box", (0.1, -1, 0.1), np.eye(4))


def test_densify_keeps_waypoints_and_bounds_steps(rng):
    path = rng.uniform(-2, 2, size=(5, 7))
    dense = densify(path, 0.01)
    assert np.max(np.abs(np.diff(dense, axis=0))) <= 0.01 + 1e-12
    for p in path:
        assert np.min(np.abs(dense - p).max(axis=1)) < 1e-12


def test_validity_agrees_with_clearance_and_margin(panda):
    """Property: without self-collision, a state is valid under margin m exactly when the
    obstacle clearance is at least m (up to the distance solver's tolerance)."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from robots.limits import FRANKA_LIMITS

    world = CollisionWorld(panda)
    world.set_obstacles([TABLE, box_shape("pillar", [0.45, 0.1, 0.25], [0.05, 0.05, 0.25]),
                         Shape("ball", "sphere", (0.08,), np.block([[np.eye(3), np.array([[0.3], [-0.3], [0.4]])],
                                                                    [np.zeros((1, 3)), np.ones((1, 1))]]))])

    @settings(max_examples=150, deadline=None)
    @given(st.lists(st.floats(0.0, 1.0), min_size=7, max_size=7), st.sampled_from([0.0, 0.01, 0.05]))
    def prop(u, margin):
        q = FRANKA_LIMITS.q_min + np.array(u) * (FRANKA_LIMITS.q_max - FRANKA_LIMITS.q_min)
        query = CollisionQuery(margin=margin, self_collision=False)
        d, _ = world.clearance(q, query)
        if abs(d - margin) < 1e-4:
            return  # on the boundary: either answer is right
        assert world.is_valid(q, query) == (d > margin)

    prop()
