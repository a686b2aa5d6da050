"""Batched collision checks (planners.batch, CollisionWorld.first_invalid / motion_valid): the sphere
covers hold their geometry, the distance bounds are bounds, the certificates are never wrong, and
the verdicts (and so the planner's paths) are coal's."""

import coal
import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import planners.covers as covers
from planners.bounds import Obstacles
from planners.covers import MESH_SPHERES, cover, mesh_cover, mesh_key
from planners.collision import CollisionQuery, CollisionWorld
from planners.errors import ConfigError
from planners.ompl_planner import PlannerConfig, plan_joint_path
from planners.path import check_path, path_length
from planners.shapes import Shape, box_shape
from robots.limits import FRANKA_LIMITS, HOME_Q

TABLE = box_shape("table", [0.35, 0.0, -0.02], [0.65, 0.75, 0.02])


def _pose(rng) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = pin.exp3(rng.normal(size=3))
    T[:3, 3] = rng.uniform(-0.3, 0.3, 3)
    return T


def _scene(rng) -> list[Shape]:
    """The table and one of each primitive, posed at random over it."""
    shapes = [TABLE]
    for k, (kind, size) in enumerate([("box", (0.05, 0.08, 0.12)), ("sphere", (0.06,)), ("cylinder", (0.04, 0.1)),
                                      ("capsule", (0.03, 0.08)), ("ellipsoid", (0.05, 0.03, 0.08))]):
        T = _pose(rng)
        T[:3, 3] = [rng.uniform(0.25, 0.65), rng.uniform(-0.4, 0.4), rng.uniform(0.05, 0.6)]
        shapes.append(Shape(f"{kind}_{k}", kind, size, T))
    return shapes


GEOMETRIES = [coal.Sphere(0.05), coal.Capsule(0.09, 0.283), coal.Capsule(0.045, 0.01), coal.Cylinder(0.04, 0.2),
              coal.Box(0.022, 0.015, 0.02), coal.Box(0.3, 0.05, 0.01), coal.Ellipsoid(0.02, 0.05, 0.03)]


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(range(len(GEOMETRIES))), st.integers(0, 2**31))
def test_every_point_of_a_geometry_is_in_its_sphere_cover(which, seed):
    g = GEOMETRIES[which]
    rng = np.random.default_rng(seed)
    centres, radii = cover(g)
    # points inside the geometry: rejection-sampled in its bounding box, near its surface included
    g.computeLocalAABB()
    lo, hi = g.aabb_local.min_, g.aabb_local.max_
    pts = rng.uniform(lo, hi, size=(1500, 3))
    req, res = coal.CollisionRequest(), coal.CollisionResult()
    inside = []
    for p in pts:
        res.clear()
        T = coal.Transform3s(np.eye(3), p)
        if coal.collide(g, coal.Transform3s(), coal.Sphere(1e-6), T, req, res):
            inside.append(p)
    inside = np.array(inside)
    assert len(inside) > 20
    d = np.linalg.norm(inside[:, None] - centres[None], axis=2) - radii[None]
    assert np.all(d.min(axis=1) <= 1e-5)  # coal counts a probe within its tolerance as touching


def _on_the_surface(vertices: np.ndarray, triangles: np.ndarray, rng, n: int) -> np.ndarray:
    """n points on each triangle (uniform in barycentric coordinates), its corners and edges included."""
    w = np.vstack([np.eye(3), [[0.5, 0.5, 0.0], [0.0, 0.5, 0.5]], rng.dirichlet([1, 1, 1], n)])
    return np.einsum("sk,tkd->tsd", w, vertices[triangles]).reshape(-1, 3)


def _mesh(g: coal.BVHModelBase) -> tuple[np.ndarray, np.ndarray]:
    return (np.asarray(g.vertices(), float),
            np.array([[g.tri_indices(i)[k] for k in range(3)] for i in range(g.num_tris)], int))


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31))
def test_every_point_of_the_pandas_link_meshes_is_in_their_sphere_cover(mesh_panda, seed):
    rng = np.random.default_rng(seed)
    meshes = [o.geometry for o in mesh_panda.geom_model.geometryObjects if isinstance(o.geometry, coal.BVHModelBase)]
    assert len(meshes) == 9  # link0-7 and the hand
    for g in meshes:
        vertices, triangles = _mesh(g)
        centres, radii = cover(g)
        assert len(radii) <= MESH_SPHERES
        pts = _on_the_surface(vertices, triangles, rng, 20)
        d = np.linalg.norm(pts[:, None] - centres[None], axis=2) - radii[None]
        assert np.all(d.min(axis=1) <= 1e-12)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31))
def test_a_points_distance_to_a_triangle_is_exact(seed):
    """Against the triangle sampled on a barycentric grid of 300 (the nearest sample is within an
    edge / 300 of the nearest point)."""
    rng = np.random.default_rng(seed)
    a, b, c, p = rng.normal(scale=0.1, size=(4, 3))
    u, v = np.meshgrid(np.linspace(0, 1, 301), np.linspace(0, 1, 301))
    inside = u + v <= 1
    pts = a + np.outer(u[inside], b - a) + np.outer(v[inside], c - a)
    sampled = np.min(np.linalg.norm(pts - p, axis=1))
    edge = max(np.linalg.norm(b - a), np.linalg.norm(c - a))
    d = covers._triangle_distance(p, a, b, c)
    assert sampled - 2 * edge / 300 - 1e-12 <= d <= sampled + 1e-12


def test_depth_is_the_distance_to_the_surface_inside_a_closed_mesh_and_minus_one_outside():
    """A box of half sides 0.1, 0.2, 0.3 as 12 triangles, either orientation."""
    half = np.array([0.1, 0.2, 0.3])
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * half
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
                      [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    points = np.array([[0.0, 0.0, 0.0], [0.05, 0.1, -0.2], [0.0, 0.0, 0.35], [0.2, 0.0, 0.0]])
    for tri in (corners[faces], corners[faces[:, ::-1]]):
        depth = covers._depths(points, np.ascontiguousarray(tri))
        np.testing.assert_allclose(depth, [0.1, 0.05, -1.0, -1.0], atol=1e-12)


def _inside_by_parity(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray, rng) -> np.ndarray:
    """(N,) whether each point is inside the closed mesh: a ray in a random direction crosses its
    triangles an odd number of times (Moller-Trumbore, every triangle at once)."""
    tri = vertices[triangles]
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    h = np.cross(d, e2)
    a = np.einsum("ij,ij->i", e1, h)
    out = []
    for p in points:
        s = p - tri[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.einsum("ij,ij->i", s, h) / a
            qv = np.cross(s, e1)
            v = (qv @ d) / a
            t = np.einsum("ij,ij->i", e2, qv) / a
        out.append(np.count_nonzero((u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)) % 2 == 1)
    return np.array(out)


@settings(max_examples=20, deadline=None)
@given(st.sampled_from(range(len(GEOMETRIES) + 3)), st.integers(0, 2**31))
def test_a_spheres_inner_ball_lies_inside_its_geometry(mesh_panda, which, seed):
    """`inner_radii`: the ball about each cover sphere's centre lies inside the solid (primitives:
    random points of it inside by coal; the Panda's closed link meshes: no triangle in it, its
    centre inside by ray parity); an open mesh has none."""
    rng = np.random.default_rng(seed)
    meshes = [o.geometry for o in mesh_panda.geom_model.geometryObjects if isinstance(o.geometry, coal.BVHModelBase)]
    g = GEOMETRIES[which] if which < len(GEOMETRIES) else meshes[rng.integers(len(meshes))]
    centres, radii = cover(g)
    inner = covers.inner_radii(g, centres)
    assert inner.shape == radii.shape and np.all(inner >= 0) and np.all(inner <= radii + 1e-12)
    assert np.count_nonzero(inner) >= 0.5 * len(inner)  # most spheres of a cover have one
    req, res = coal.CollisionRequest(), coal.CollisionResult()
    if isinstance(g, coal.BVHModelBase):
        vertices, triangles = _mesh(g)
        assert np.all(_inside_by_parity(centres[inner > 0], vertices, triangles, rng))
        dreq, dres = coal.DistanceRequest(), coal.DistanceResult()
        for c, r in zip(centres[inner > 0], inner[inner > 0]):
            dres.clear()
            assert coal.distance(coal.Sphere(r), coal.Transform3s(np.eye(3), c), g, coal.Transform3s(), dreq,
                                 dres) >= -1e-9
        open_mesh = coal.BVHModelOBBRSS()
        open_mesh.beginModel(len(triangles) - 1, len(vertices))
        open_mesh.addVertices(vertices)
        open_mesh.addTriangles(triangles[1:])
        open_mesh.endModel()
        assert not np.any(covers.inner_radii(open_mesh, centres))
        return
    for c, r in zip(centres, inner):
        if r == 0:
            continue
        for p in c + rng.normal(size=(5, 3)) / np.sqrt(3) * r * rng.uniform(0, 0.999, (5, 1)) ** (1 / 3):
            if np.linalg.norm(p - c) < r:
                res.clear()
                assert coal.collide(g, coal.Transform3s(), coal.Sphere(1e-9), coal.Transform3s(np.eye(3), p), req, res)


@pytest.mark.parametrize("geometry", ["capsule", "mesh"])
def test_a_collision_proven_by_inner_balls_is_one_coal_finds(panda, mesh_panda, pose_q, geometry):
    """`BatchModel.collides` (what the compiled checks refuse without coal) holds only where coal
    finds a collision, a held object included, and decides most of the configurations that collide
    with an obstacle."""
    rng = np.random.default_rng(3)
    world = CollisionWorld(panda if geometry == "capsule" else mesh_panda)
    world.set_obstacles(_scene(rng))
    q_grasp = pose_q([0.5, 0.0, 0.3])
    qs = np.vstack([HOME_Q + rng.normal(scale=0.6, size=(300, 7)), q_grasp + rng.normal(scale=0.3, size=(200, 7))])
    for held in (False, True):
        if held:
            world.attach([Shape("cup", "box", (0.02, 0.02, 0.10), panda.fk(q_grasp).homogeneous)], q_grasp)
        for query in (CollisionQuery(), CollisionQuery(margin=0.0, self_collision=False)):
            batch, arrays = world._batch_model(query)
            proven = batch.collides(qs, *arrays)
            exact = np.array([world.coal_valid(q, query) for q in qs])
            assert not np.any(proven & exact), "a collision proven where coal finds none"
            if not query.self_collision:
                assert proven.sum() >= 0.6 * (~exact).sum() > 0
    world.detach()


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31))
def test_a_hulls_distance_bound_is_coals_distance_from_below(mesh_panda, seed):
    """`bounds._hull_gap` (GJK between a link mesh's vertices' hull and an obstacle) never exceeds
    coal's distance from the (convex) link mesh to the obstacle, and meets it within 0.1 mm."""
    from planners.bounds import _hull_gap

    rng = np.random.default_rng(seed)
    meshes = [o.geometry for o in mesh_panda.geom_model.geometryObjects if isinstance(o.geometry, coal.BVHModelBase)]
    g = meshes[rng.integers(len(meshes))]
    vertices = np.ascontiguousarray(_mesh(g)[0])
    shapes = _scene(rng)
    obstacles = Obstacles([(s.coal_geometry(), pin.SE3(s.T_world_shape)) for s in shapes])
    req, res = coal.DistanceRequest(), coal.DistanceResult()
    for _ in range(12):
        T = _pose(rng)
        T[:3, 3] = [rng.uniform(0.2, 0.7), rng.uniform(-0.4, 0.4), rng.uniform(0.0, 0.6)]
        for k, shape in enumerate(shapes):
            if shape.kind == "ellipsoid":  # bounded by its bounding sphere: below coal's distance, not near it
                continue
            res.clear()
            d = coal.distance(g, coal.Transform3s(T[:3, :3], T[:3, 3]), shape.coal_geometry(),
                              coal.Transform3s(shape.T_world_shape[:3, :3], shape.T_world_shape[:3, 3]), req, res)
            lb = _hull_gap(T, vertices, 0, len(vertices), k, obstacles.kind, obstacles.R, obstacles.t, obstacles.size)
            assert lb <= max(d, 0.0) + 1e-9
            if d > 1e-3:
                assert lb >= d - 1e-4


def test_the_meshes_hulls_free_what_their_spheres_leave_open_without_coal(mesh_panda, pose_q, monkeypatch):
    """The link meshes' hulls (GJK, in `_open_pairs`) clear most of the pairs the spheres leave
    open at free states near obstacles: the same verdicts as coal's, far fewer calls to coal."""
    from planners.batch import BatchModel

    rng = np.random.default_rng(5)
    world = CollisionWorld(mesh_panda)
    world.set_obstacles([s for s in _scene(rng) if s.kind != "ellipsoid"])  # bounded by its bounding sphere
    query = CollisionQuery(margin=0.0, self_collision=False)
    qs = pose_q([0.5, 0.0, 0.3]) + rng.normal(scale=0.3, size=(1500, 7))
    qs = qs[[0.001 < world.clearance(q, query)[0] < 0.015 for q in qs]]  # free, within the covers' bulge
    exact = [world.coal_valid(q, query) for q in qs]
    calls, refuser, kernel_args = [0], CollisionWorld.refuser, BatchModel.kernel_args

    def counted(self, query=CollisionQuery()):
        inner = refuser(self, query)
        return lambda q, pairs: calls.__setitem__(0, calls[0] + 1) or inner(q, pairs)

    monkeypatch.setattr(CollisionWorld, "refuser", counted)
    runs = []
    for hulls in (True, False):
        if not hulls:
            monkeypatch.setattr(BatchModel, "kernel_args", lambda self, *arrays: (
                (*kernel_args(self, *arrays)[0][:-1], np.zeros_like(kernel_args(self, *arrays)[0][-1])),
                kernel_args(self, *arrays)[1]))
        calls[0] = 0
        runs.append(([world.is_valid(q, query) for q in qs], calls[0]))
    (with_hulls, calls_with), (without, calls_without) = runs
    assert with_hulls == exact == without and len(qs) > 20
    assert calls_with < 0.3 * calls_without


def test_the_shipped_covers_are_mesh_covers_that_hug_the_links(mesh_panda):
    """Every link mesh's cover ships (planners/data/mesh_covers.npz), as `mesh_cover` makes it (two
    links computed again); each ball is centred inside its link and reaches at most 1 cm past it
    (1.6 cm for the fixed base, link0)."""
    meshes = [o.geometry for o in mesh_panda.geom_model.geometryObjects if isinstance(o.geometry, coal.BVHModelBase)]
    shipped = covers._shipped_covers()
    for k, g in enumerate(meshes):
        vertices, triangles = _mesh(g)
        key = mesh_key(vertices, triangles)
        assert f"{key}/radii" in shipped
        centres, radii = cover(g)
        depth = covers._depths(np.ascontiguousarray(centres), np.ascontiguousarray(vertices[triangles]))
        assert np.all(depth > 0) and np.max(radii - depth) <= (0.016 if k == 0 else 0.010) + 1e-12
    for g in meshes[-2:]:  # link7 and the hand: under a second each
        vertices, triangles = _mesh(g)
        key = mesh_key(vertices, triangles)
        centres, radii = mesh_cover(vertices, triangles)
        np.testing.assert_allclose(centres, shipped[f"{key}/centres"], atol=1e-9)
        np.testing.assert_allclose(radii, shipped[f"{key}/radii"], atol=1e-9)


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31))
def test_any_triangle_mesh_is_covered(seed):
    """A random mesh (random triangles of all sizes and shapes, slivers included), not only the Panda's."""
    rng = np.random.default_rng(seed)
    vertices = rng.normal(scale=rng.uniform(0.01, 0.3), size=(30, 3))
    triangles = np.array([rng.choice(30, 3, replace=False) for _ in range(40)])
    centres, radii = mesh_cover(vertices, triangles)
    pts = _on_the_surface(vertices, triangles, rng, 30)
    d = np.linalg.norm(pts[:, None] - centres[None], axis=2) - radii[None]
    assert np.all(d.min(axis=1) <= 1e-12)
    assert np.all(radii <= 0.5 * np.linalg.norm(np.ptp(vertices, axis=0)) * 1.02)  # no ball wider than the mesh


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31))
def test_the_distance_bounds_never_exceed_coals_distance(seed):
    rng = np.random.default_rng(seed)
    shapes = _scene(rng)
    obstacles = Obstacles([(s.coal_geometry(), pin.SE3(s.T_world_shape)) for s in shapes])
    pts = rng.uniform([-0.1, -0.6, -0.1], [0.9, 0.6, 0.8], size=(300, 3))
    lb = obstacles.lower_bound(pts)
    assert lb.shape == (300, len(shapes))
    probe = coal.Sphere(1e-9)
    req, res = coal.DistanceRequest(), coal.DistanceResult()
    for i in range(0, 300, 7):
        for k, s in enumerate(shapes):
            res.clear()
            d = coal.distance(s.coal_geometry(), coal.Transform3s(s.T_world_shape[:3, :3], s.T_world_shape[:3, 3]),
                              probe, coal.Transform3s(np.eye(3), pts[i]), req, res)
            assert lb[i, k] <= max(d, 0.0) + 1e-7
            if s.kind in ("box", "sphere", "cylinder", "capsule") and d > 1e-3:
                assert lb[i, k] == pytest.approx(d, abs=1e-6)  # exact outside, for these


def test_batched_forward_kinematics_is_pinocchios(panda, rng):
    world = CollisionWorld(panda)
    world.set_obstacles([TABLE])
    qs = rng.uniform(FRANKA_LIMITS.q_min, FRANKA_LIMITS.q_max, size=(20, 7))
    T = world._batch_model(CollisionQuery())[0].joint_transforms(qs)
    data = panda.model.createData()
    for q, Tq in zip(qs, T):
        pin.forwardKinematics(panda.model, data, q)
        for j in range(panda.model.njoints):
            np.testing.assert_allclose(Tq[j], data.oMi[j].homogeneous, atol=1e-12)


def _queries(names):
    return [CollisionQuery(), CollisionQuery(margin=0.0), CollisionQuery(margin=0.05, self_collision=False),
            CollisionQuery(margin=0.02, ignore=frozenset(names[1:3]), margins=((names[3], 0.0),))]


@pytest.mark.parametrize("seed, geometry", [(0, "capsule"), (1, "capsule"), (2, "capsule"), (0, "mesh")])
def test_batched_verdicts_are_coals_with_every_primitive_a_held_object_and_a_cloud(panda, mesh_panda, pose_q, seed,
                                                                                   geometry):
    """The same verdict as coal alone for every configuration, under several queries; never a
    certificate for a configuration coal finds in collision. The capsule model and the link meshes."""
    rng = np.random.default_rng(seed)
    world = CollisionWorld(panda if geometry == "capsule" else mesh_panda)
    shapes = _scene(rng)
    world.set_obstacles(shapes)
    names = [s.name for s in shapes]
    q_grasp = pose_q([0.5, 0.0, 0.3])
    qs = np.vstack([HOME_Q + rng.normal(scale=0.6, size=(300, 7)), q_grasp + rng.normal(scale=0.3, size=(200, 7))])

    def agree():
        valid = certified = 0
        motions = []
        for query in _queries(names):
            exact = np.array([world.coal_valid(q, query) for q in qs])
            assert np.array_equal(exact, [world.is_valid(q, query) for q in qs])
            cert = world._certified(qs, query)
            assert not np.any(cert & ~exact), "a certificate for a configuration in collision"
            assert world.first_invalid(qs, query) == (-1 if exact.all() else int(np.argmin(exact)))
            assert world.first_invalid(qs[exact], query) == -1
            valid, certified = valid + exact.sum(), certified + cert.sum()
            ends = qs[exact]
            for i in range(0, min(60, len(ends) - 1), 2):  # motions between valid configurations: the grid's verdict
                a, b = ends[i], ends[i + 1]
                n = int(np.ceil(np.linalg.norm(b - a) / 0.01))
                grid = a + (b - a) * (np.arange(1, n + 1) / n)[:, None]
                verdict = world.motion_valid(a, b, n, query)
                each = np.array([world.coal_valid(q, query) for q in grid])
                assert verdict == each.all()
                assert world.first_invalid(grid, query) == (-1 if verdict else int(np.argmin(each)))
                motions.append(verdict)
        assert 0.2 * len(qs) * 4 < valid < len(qs) * 4 and certified > 0.5 * valid  # both kinds, mostly certified
        assert any(motions) and not all(motions)

    agree()
    T_tcp = panda.fk(q_grasp).homogeneous
    world.attach([Shape("cup", "box", (0.02, 0.02, 0.10), T_tcp)], q_grasp)  # 20 cm tall box in the hand
    agree()
    world.detach()
    cloud = rng.uniform([0.3, -0.3, 0.0], [0.6, 0.3, 0.3], size=(400, 3))
    world.set_clouds({"cloud": coal.makeOctree(cloud, 0.01)})
    agree()


def test_the_planner_finds_the_same_paths_with_batched_motion_checks_and_pulls_them_tight(panda, pose_q):
    world = CollisionWorld(panda)
    wall = box_shape("wall", [0.45, 0.0, 0.30], [0.10, 0.01, 0.15])
    world.set_obstacles([TABLE, wall])
    query = CollisionQuery()
    a = pose_q([0.45, -0.22, 0.30])
    b = pose_q([0.45, 0.22, 0.30], a)
    for seed in range(3):
        one = plan_joint_path(a, b, lambda q: world.is_valid(q, query), seed=seed)
        batched = plan_joint_path(a, b, lambda q: world.is_valid(q, query), seed=seed,
                                  motion_valid=lambda a, b, n: world.motion_valid(a, b, n, query))
        assert one.ok and batched.ok and len(one.path) > 2  # around the wall
        np.testing.assert_array_equal(one.path, batched.path)
        assert check_path(world, batched.path, query).ok
        raw = plan_joint_path(a, b, lambda q: world.is_valid(q, query), seed=seed, config=PlannerConfig(simplify="none"))
        assert path_length(batched.path) < path_length(raw.path)  # pulled tight, never longer
    with pytest.raises(ConfigError, match="simplify must be one of rope, max, none"):
        PlannerConfig(simplify="shortcut")


def test_obstacles_out_of_a_geometrys_reach_cap_its_slack_instead(mesh_panda, monkeypatch, rng):
    """An obstacle that a geometry clears by CULL_SLACK in every configuration (the joints' reach
    about the first joint's origin) is left out of its state-by-state bounds, and that clearance
    caps its slack: never above the slack bounded against every obstacle, never changing whether a
    configuration is certified."""
    import planners.batch as batch

    world = CollisionWorld(mesh_panda, support=None)
    world.set_obstacles([box_shape("near", [0.5, 0.0, 0.3], [0.05, 0.05, 0.05]),
                         box_shape("far", [3.0, 0.0, 0.3], [0.1, 0.1, 0.1])])
    query = CollisionQuery()
    model, arrays = world._batch_model(query)
    need = model._query(*arrays)[0]
    assert np.all(np.isinf(need[:, 1])) and np.all(np.isfinite(need[:, 2]))  # "far" out for all, each capped
    assert np.isfinite(need[:, 0]).sum() > 0  # "near" bounded state by state for the arm's reach
    qs = rng.uniform(FRANKA_LIMITS.q_min, FRANKA_LIMITS.q_max, (400, 7))
    capped = model.slack(qs, *arrays)[0]
    monkeypatch.setattr(batch, "CULL_SLACK", np.inf)
    world._batch = None
    full_model, full_arrays = world._batch_model(query)
    full = full_model.slack(qs, *full_arrays)[0]
    assert np.all(np.isfinite(full_model._query(*full_arrays)[0][:, :2]).sum(axis=0) > 0)
    assert np.all(capped <= full + 1e-12) and np.array_equal(capped > 0, full > 0)
    assert (capped < full).any()  # the cap does bind somewhere


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31))
def test_a_self_pairs_lever_arms_bound_how_far_its_geometries_move_apart(mesh_panda, seed):
    """Along a straight joint motion the spheres of a self pair's two geometries close in by at
    most the motion's size against the pair's lever arms, and the joints both geometries hang
    from (which turn them as one body) are not in them."""
    rng = np.random.default_rng(seed)
    world = CollisionWorld(mesh_panda)
    world.set_obstacles([TABLE])
    model, arrays = world._batch_model(CollisionQuery())
    _, pair_a, pair_b, pair_margin, lever = model._query(*arrays)[:5]
    cv = model.covers
    pair_lever = lever[len(cv.joint):]
    assert len(pair_a) > 10 and pair_lever.shape == (len(pair_a), 7)
    shared = np.minimum(cv.joint[pair_a], cv.joint[pair_b])  # a chain: both hang from joints 1..shared
    assert all(np.all(pair_lever[m, : shared[m]] == 0) for m in range(len(pair_a)))
    assert np.all(pair_lever <= cv.lever.T[pair_a] + cv.lever.T[pair_b])

    def apart(q):  # (M,) the least distance between the pairs' spheres, less their radii
        T = model.joint_transforms(q[None])[0]
        Tj = T[cv.joint[cv.owner]]
        c = (Tj[:, :3, :3] @ cv.sphere_centre[:, :, None])[..., 0] + Tj[:, :3, 3]
        out = []
        for a, b in zip(pair_a, pair_b):
            sa, sb = cv.owner == a, cv.owner == b
            d = np.linalg.norm(c[sa][:, None] - c[sb][None], axis=2) - cv.sphere_radius[sa][:, None] \
                - cv.sphere_radius[sb][None]
            out.append(d.min())
        return np.array(out)

    q = rng.uniform(FRANKA_LIMITS.q_min, FRANKA_LIMITS.q_max)
    dq = rng.normal(scale=0.3, size=7)
    before = apart(q)
    for s in (0.25, 0.5, 1.0):
        assert np.all(apart(q + s * dq) >= before - np.abs(s * dq) @ pair_lever.T - 1e-9)
