import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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
    named = world.check(q, clearance=False)  # the pairs only: no distance query
    assert named.in_collision and named.pairs == res.pairs and np.isnan(named.min_distance)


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


_NAMES = ["table", "post", "cup", "bin"]
_LINKS = ["panda_link5", "panda_hand", "panda_leftfinger"]


@settings(max_examples=25, deadline=None)
@given(st.floats(0.0, 0.05), st.sets(st.sampled_from(_NAMES)), st.lists(st.tuples(st.sampled_from(_NAMES),
       st.floats(0.0, 0.05)), max_size=3), st.booleans(), st.sets(st.tuples(st.sampled_from(_LINKS), st.sampled_from(_NAMES)),
       max_size=3), st.booleans())
def test_each_pair_is_set_as_the_query_says(panda, margin, ignore, margins, self_collision, allowed, holding):
    """The world turns each of its coal pairs on or off, with its security margin, exactly as
    `CollisionQuery.checks` and `margin_for` say for that pair (set in one call per query)."""
    world = CollisionWorld(panda)
    world.set_obstacles([TABLE, box_shape("post", [0.5, 0.2, 0.1], [0.03, 0.03, 0.1]),
                         box_shape("bin", [0.3, -0.3, 0.1], [0.1, 0.1, 0.1])])
    if holding:
        world.attach([box_shape("cup", [0.3, 0.0, 0.5], [0.02, 0.02, 0.05])], HOME_Q)
    query = CollisionQuery(margin=margin, ignore=frozenset(ignore), margins=tuple(margins),
                           self_collision=self_collision, allowed=frozenset(allowed))
    for gd, with_self in ((world._gd_check, True), (world._gd_dist, False)):
        world._apply(gd, CollisionQuery(margin=0.3), with_self=True)  # another query first: every pair is set anew
        world._apply(gd, query, with_self=with_self)
        for k, p in enumerate(world._pairs):
            on = query.checks(p.kind, p.a, p.b) and (with_self or p.kind != "self")
            assert gd.activeCollisionPairs[k] == on, p
            if on:
                expect = 0.0 if p.kind == "self" else query.margin_for(p.b)
                assert gd.collisionRequests[k].security_margin == pytest.approx(expect, abs=1e-15), p


def test_min_clearance_is_the_smallest_clearance_of_the_states(world, rng):
    """`min_clearance` asks coal only about the states whose lower bound could win, and gives what
    asking every state gives: the distance, its pair and the state that has it."""
    world.set_obstacles([TABLE, box_shape("post", [0.45, 0.1, 0.25], [0.03, 0.03, 0.25])])
    for query in (CollisionQuery(), CollisionQuery(margin=0.03, margins=(("table", 0.002),)),
                  CollisionQuery(ignore=frozenset({"post"}))):
        qs = HOME_Q + rng.normal(0.0, 0.4, (40, 7))
        each = [world.clearance(q, query) for q in qs]
        best = min(range(len(qs)), key=lambda i: each[i][0])
        d, pair, at = world.min_clearance(qs, query)
        # coal warm-starts from its last answer: the same state's distance can differ in the last bits
        assert d == pytest.approx(each[best][0], abs=1e-12) and (pair, at) == (each[best][1], best)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(-3, 12), st.integers(0, 4)), min_size=0, max_size=30))
def test_least_finds_the_first_smallest_value_from_lower_bounds(items):
    """Branch and bound over lower bounds: the same (value, first index) as a scan, ties included,
    with values asked only where a bound could still win."""
    from planners.collision import least

    values = np.array([v for v, _ in items], float)
    bound = values - np.array([g for _, g in items], float)  # at or under each value, some negative
    asked = []
    best, at, extra = least(bound, lambda i: (asked.append(i), (values[i], f"#{i}"))[1])
    if not items:
        assert (best, at, extra) == (float("inf"), -1, None)
        return
    assert best == values.min() and at == int(np.argmin(values)) and extra == f"#{at}"
    assert all(bound[i] <= 0 or bound[i] <= best for i in asked)


def _random_shape(rng, name):
    kind = str(rng.choice(["box", "sphere", "cylinder", "capsule", "ellipsoid"]))
    size = rng.uniform(0.01, 0.1, 3)
    T = np.eye(4)
    T[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0] * np.array([1, 1, np.sign(rng.normal())])
    T[:3, :3] *= np.sign(np.linalg.det(T[:3, :3]))
    T[:3, 3] = rng.uniform(-0.3, 0.3, 3)
    return Shape(name, kind, tuple(size), T)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_placement_clearance_is_coals_nearest_distance(seed):
    """Bounding spheres hold their shapes (a far point is at least its distance to the origin less
    the radius from each), and the placement clearance, which asks coal only where they could
    matter, is the nearest of coal's distances to every obstacle."""
    import coal

    from planners.placement import placement_clearance

    rng = np.random.default_rng(seed)
    obstacles = [_random_shape(rng, f"o{k}") for k in range(int(rng.integers(0, 8)))]
    obj = [_random_shape(rng, "obj")]
    probe = coal.Sphere(1e-9)
    for s in obstacles + obj:
        far = s.T_world_shape[:3, 3] + 5.0 * rng.normal(size=3)
        d = coal.distance(s.coal_geometry(), coal.Transform3s(s.T_world_shape[:3, :3], s.T_world_shape[:3, 3]), probe,
                          coal.Transform3s(np.eye(3), far), coal.DistanceRequest(), coal.DistanceResult())
        assert d >= np.linalg.norm(far - s.T_world_shape[:3, 3]) - s.bounding_radius - 1e-6
    ref = obj[0].T_world_shape[:3, 3]
    pts = rng.uniform(-0.3, 0.3, (5, 3))
    got = placement_clearance(pts, obj, ref, obstacles)
    for p, d in zip(pts, got):
        T = obj[0].T_world_shape.copy()
        T[:3, 3] += p - ref
        each = [coal.distance(obj[0].coal_geometry(), coal.Transform3s(T[:3, :3], T[:3, 3]), o.coal_geometry(),
                              coal.Transform3s(o.T_world_shape[:3, :3], o.T_world_shape[:3, 3]), coal.DistanceRequest(),
                              coal.DistanceResult()) for o in obstacles]
        assert d == pytest.approx(min(each, default=np.inf), abs=1e-9)
