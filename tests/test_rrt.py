"""The compiled RRT-Connect (`planners.rrt`): coal's verdicts on every motion, paths the dense
re-check accepts, seeded, and the statuses and errors of `plan_in_world`."""

import signal

import coal
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import planners.rrt as rrt
from planners.collision import CollisionQuery, CollisionWorld
from planners.errors import ConfigError
from planners.ompl_planner import COMPILED, PlannerConfig, plan_joint_path
from planners.path import check_path, densify
from planners.shapes import Shape, box_shape
from robots.limits import FRANKA_LIMITS, HOME_Q

CONFIG = PlannerConfig(COMPILED)


def _wall(panda):
    w = CollisionWorld(panda)
    w.set_obstacles([box_shape("table", [0.35, 0.0, -0.02], [0.65, 0.75, 0.02]),
                     box_shape("wall", [0.5, 0.0, 0.15], [0.15, 0.005, 0.15])])
    return w


def _clutter(panda, rng):
    """A table and eight primitives of every kind (an ellipsoid included), posed at random over it."""
    w = CollisionWorld(panda, support=None)
    shapes = [box_shape("table", [0.45, 0.0, -0.02], [0.5, 0.8, 0.02])]
    kinds = [("box", 3), ("sphere", 1), ("cylinder", 2), ("capsule", 2), ("ellipsoid", 3)]
    for k in range(8):
        kind, n = kinds[k % len(kinds)]
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
        T[:3, 3] = [rng.uniform(0.25, 0.7), rng.uniform(-0.5, 0.5), rng.uniform(0.05, 0.7)]
        shapes.append(Shape(f"{kind}_{k}", kind, tuple(rng.uniform(0.02, 0.1, n)), T))
    w.set_obstacles(shapes)
    return w


def _motion(world, query, a, b, resolution):
    batch, arrays = world._batch_model(query)
    args, lever = batch.kernel_args(*arrays)
    work = rrt._work(args, lever, batch.proof_args(*arrays))
    counter = np.zeros(1, np.int64)
    rrt._EXACT[0] = world.refuser(query)
    try:
        return rrt._motion_free(a, b, resolution, args, lever, work, counter), int(counter[0])
    finally:
        rrt._EXACT[0] = None


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31), st.sampled_from(["capsule", "mesh"]))
def test_a_motion_is_free_exactly_when_coal_accepts_each_of_its_states(panda, mesh_panda, seed, geometry):
    """The compiled motion check's verdict is coal's on the states a + (b - a) k / n, k = 1..n, of
    random motions through clutter (certificates deciding runs of them, coal the rest)."""
    rng = np.random.default_rng(seed)
    world = _clutter(panda if geometry == "capsule" else mesh_panda, rng)
    query = CollisionQuery(margin=float(rng.choice([0.0, 0.01])), self_collision=bool(rng.integers(2)))
    for _ in range(6):
        a = rng.uniform(FRANKA_LIMITS.q_min, FRANKA_LIMITS.q_max)
        b = np.clip(a + rng.normal(scale=0.5, size=7), FRANKA_LIMITS.q_min, FRANKA_LIMITS.q_max)
        n = max(1, int(np.ceil(np.max(np.abs(b - a)) / 0.01)))
        states = a + (b - a) * (np.arange(1, n + 1) / n)[:, None]
        assert _motion(world, query, a, b, 0.01)[0] == all(world.coal_valid(q, query) for q in states)


def test_certificates_decide_a_free_motion_in_a_few_states(panda):
    """Above the table, away from the wall: 30 states at 0.01 rad, a handful evaluated."""
    a = HOME_Q.copy()
    b = a + np.r_[0.0, -0.3, 0, 0, 0, 0, 0]
    verdict, evaluated = _motion(_wall(panda), CollisionQuery(), a, b, 0.01)
    assert verdict and evaluated <= 5


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("geometry", ["capsule", "mesh"])
def test_compiled_paths_pass_the_dense_recheck(panda, mesh_panda, pose_q, seed, geometry):
    world = _wall(panda if geometry == "capsule" else mesh_panda)
    rng = np.random.default_rng(seed)
    a = pose_q([rng.uniform(0.4, 0.6), rng.uniform(-0.3, -0.22), rng.uniform(0.12, 0.2)])
    b = pose_q([rng.uniform(0.4, 0.6), rng.uniform(0.22, 0.3), rng.uniform(0.12, 0.2)])
    assert world.is_valid(a) and world.is_valid(b) and not check_path(world, np.stack([a, b])).ok
    for resolution in (0.01, 0.005):  # the re-check at the planner's resolution asks the states it checked
        res = rrt.plan_in_world(world, CollisionQuery(), a, b, config=PlannerConfig(COMPILED, resolution=resolution),
                                seed=seed)
        assert res.ok and res.states_checked > 0
        np.testing.assert_array_equal(res.path[0], a)
        np.testing.assert_array_equal(res.path[-1], b)
        assert check_path(world, res.path, resolution=resolution).ok


@pytest.mark.parametrize("geometry", ["capsule", "mesh"])
def test_what_the_compiled_checks_decide_without_coal_leaves_the_paths_as_they_were(panda, mesh_panda, pose_q,
                                                                                   monkeypatch, geometry):
    """The compiled checks refuse a state whose inner balls reach into an obstacle
    (`BatchModel.proof_args`), and free one whose open pairs the meshes' hulls clear, without
    asking coal: the same paths and the same states evaluated as with coal deciding every open
    state, in fewer calls to coal."""
    from planners.batch import BatchModel

    world = _wall(panda if geometry == "capsule" else mesh_panda)
    a, b = pose_q([0.5, -0.25, 0.15]), pose_q([0.5, 0.25, 0.15])
    calls = [0]
    refuser, proof_args, kernel_args = CollisionWorld.refuser, BatchModel.proof_args, BatchModel.kernel_args

    def counted(self, query=CollisionQuery()):
        inner = refuser(self, query)
        return lambda q, pairs: calls.__setitem__(0, calls[0] + 1) or inner(q, pairs)

    def plan():
        calls[0] = 0
        res = [rrt.plan_in_world(world, CollisionQuery(), a, b, config=CONFIG, seed=seed) for seed in range(3)]
        return [r.path for r in res], [r.states_checked for r in res], calls[0]

    monkeypatch.setattr(CollisionWorld, "refuser", counted)
    paths, checks, coal_calls = plan()
    monkeypatch.setattr(BatchModel, "proof_args", lambda self, *arrays: (
        proof_args(self, *arrays)[0], np.zeros_like(proof_args(self, *arrays)[1])))
    for label, without in (("proofs", plan()), ("hulls", None)):
        if without is None:  # and the hulls off too
            monkeypatch.setattr(BatchModel, "kernel_args", lambda self, *arrays: (
                (*kernel_args(self, *arrays)[0][:-1], np.zeros_like(kernel_args(self, *arrays)[0][-1])),
                kernel_args(self, *arrays)[1]))
            without = plan()
        for p, q in zip(paths, without[0]):
            np.testing.assert_array_equal(p, q)
        assert checks == without[1] and coal_calls < 0.8 * without[2], label


def test_same_seed_same_path_and_the_shortcuts_shorten(panda, pose_q):
    world = _wall(panda)
    a, b = pose_q([0.5, -0.25, 0.15]), pose_q([0.5, 0.25, 0.15])
    p1 = rrt.plan_in_world(world, CollisionQuery(), a, b, config=CONFIG, seed=7).path
    p2 = rrt.plan_in_world(world, CollisionQuery(), a, b, config=CONFIG, seed=7).path
    np.testing.assert_array_equal(p1, p2)
    raw = rrt.plan_in_world(world, CollisionQuery(), a, b, config=PlannerConfig(COMPILED, simplify="none"), seed=7)
    length = lambda p: float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))  # noqa: E731
    assert length(p1) <= length(raw.path) + 1e-9


@pytest.mark.parametrize("seed", [0, 1])
def test_the_shortened_path_says_which_edges_it_checked(panda, pose_q, seed):
    """`_shorten` checks its new edges at its resolution; an edge of the search it keeps carries the
    search's flag (the planner checks those after it at the re-check's resolution)."""
    world, query = _wall(panda), CollisionQuery()
    a, b = pose_q([0.5, -0.25, 0.15]), pose_q([0.5, 0.25, 0.15])
    raw = rrt.plan_in_world(world, query, a, b, config=PlannerConfig(COMPILED, simplify="none"), seed=seed).path
    batch, arrays = world._batch_model(query)
    args, lever = batch.kernel_args(*arrays)
    for tries in (0, 8):
        with rrt._calling_coal(world.refuser(query)):
            out, flags, checks = rrt._shorten(np.ascontiguousarray(raw), np.zeros(len(raw) - 1, np.bool_), tries,
                                              0.005, seed, args, lever, batch.proof_args(*arrays))
        assert len(flags) == len(out) - 1 and checks > 0 and len(out) <= len(raw)
        for k in range(len(out) - 1):
            if flags[k]:  # a new edge: free at the resolution it was checked at
                assert check_path(world, out[k: k + 2], resolution=0.005).ok
            else:  # one of the search's, as it was
                i = int(np.flatnonzero((raw == out[k]).all(axis=1))[0])
                np.testing.assert_array_equal(raw[i + 1], out[k + 1])
        with rrt._calling_coal(world.refuser(query)):
            kept = rrt._shorten(np.ascontiguousarray(raw), np.ones(len(raw) - 1, np.bool_), tries, 0.005, seed,
                                args, lever, batch.proof_args(*arrays))
        np.testing.assert_array_equal(kept[0], out)
        assert kept[1].all()


def test_statuses_and_the_check_budget(panda, pose_q):
    world = _wall(panda)
    bad = HOME_Q.copy()
    bad[1] = 1.2  # into the table
    assert rrt.plan_in_world(world, CollisionQuery(), bad, HOME_Q, config=CONFIG).status == "invalid_start"
    assert rrt.plan_in_world(world, CollisionQuery(), HOME_Q, bad, config=CONFIG).status == "invalid_goal"
    a, b = pose_q([0.5, -0.25, 0.15]), pose_q([0.5, 0.25, 0.15])
    res = rrt.plan_in_world(world, CollisionQuery(), a, b, config=PlannerConfig(COMPILED, max_checks=20))
    assert res.status == "no_solution" and res.states_checked < 200


def test_the_compiled_planner_is_named_and_asks_for_a_world(panda):
    with pytest.raises(ConfigError, match=COMPILED):
        PlannerConfig("AStar")
    with pytest.raises(ConfigError, match="plan_in_world"):
        plan_joint_path(HOME_Q, HOME_Q, lambda q: True, config=CONFIG)
    world = _wall(panda)
    world.set_clouds({"cloud": coal.makeOctree(np.random.default_rng(0).uniform([0.3, -0.3, 0.0], [0.6, 0.3, 0.3],
                                                                               size=(200, 3)), 0.01)})
    with pytest.raises(ConfigError, match="octree"):
        q = HOME_Q.copy()
        q[0] += 0.5
        rrt.plan_in_world(world, CollisionQuery(), HOME_Q, q, config=CONFIG)


def test_a_search_out_of_its_checks_starts_again_with_the_next_seed(panda, pose_q, monkeypatch):
    """With too few checks for one search to reach the goal, the searches after it (each from
    nothing, the next seed) share the budget: a path within it, the same path on a second call."""
    world = _wall(panda)
    a, b = pose_q([0.5, -0.25, 0.15]), pose_q([0.5, 0.25, 0.15])
    whole = rrt.plan_in_world(world, CollisionQuery(), a, b, config=CONFIG, seed=3)
    assert whole.ok
    monkeypatch.setattr(rrt, "RESTART_CHECKS", 40)
    assert not rrt.plan_in_world(world, CollisionQuery(), a, b, config=PlannerConfig(COMPILED, max_checks=40),
                                 seed=3).ok
    many = [rrt.plan_in_world(world, CollisionQuery(), a, b, config=PlannerConfig(COMPILED, max_checks=40_000),
                              seed=3) for _ in range(2)]
    assert many[0].ok and many[0].states_checked <= 40_000 + 2
    np.testing.assert_array_equal(many[0].path, many[1].path)
    assert check_path(world, many[0].path).ok


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31), st.sampled_from(["capsule", "mesh"]))
def test_the_first_invalid_state_of_a_path_is_the_first_coal_refuses(panda, mesh_panda, seed, geometry):
    """The compiled walk along a path (certificates carried from state to state, coal on the open
    ones) names the state coal refuses first, through clutter, at either margin."""
    rng = np.random.default_rng(seed)
    world = _clutter(panda if geometry == "capsule" else mesh_panda, rng)
    query = CollisionQuery(margin=float(rng.choice([0.0, 0.01])), self_collision=bool(rng.integers(2)))
    ends = [rng.uniform(FRANKA_LIMITS.q_min, FRANKA_LIMITS.q_max)]
    for _ in range(3):
        ends.append(np.clip(ends[-1] + rng.normal(scale=0.4, size=7), FRANKA_LIMITS.q_min, FRANKA_LIMITS.q_max))
    path = densify(np.array(ends), 0.02)
    truth = next((i for i, q in enumerate(path) if not world.coal_valid(q, query)), -1)
    assert world.first_invalid(path, query) == truth


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31), st.sampled_from(["capsule", "mesh"]))
def test_a_path_is_free_edge_by_edge_exactly_when_the_dense_recheck_accepts_it(panda, mesh_panda, seed, geometry):
    rng = np.random.default_rng(seed)
    world = _clutter(panda if geometry == "capsule" else mesh_panda, rng)
    query = CollisionQuery(margin=float(rng.choice([0.0, 0.01])), self_collision=bool(rng.integers(2)))
    path = [rng.uniform(FRANKA_LIMITS.q_min, FRANKA_LIMITS.q_max)]
    for _ in range(int(rng.integers(1, 4))):
        path.append(np.clip(path[-1] + rng.normal(scale=0.3, size=7), FRANKA_LIMITS.q_min, FRANKA_LIMITS.q_max))
    path = np.array(path)
    assert rrt.edges_free(world, query, path) == check_path(world, path, query, clearance_every=0).ok


def test_ctrl_c_during_a_compiled_plan_interrupts_it(panda, pose_q, monkeypatch):
    """SIGINT while the compiled planner runs: its handler only records it (an exception a handler
    raised inside numba's objmode glue would come out as a TypeError, not a KeyboardInterrupt), the
    plan is left at the next callback with a KeyboardInterrupt, and the handlers are as before."""
    world = _wall(panda)
    a, b = pose_q([0.5, -0.25, 0.15]), pose_q([0.5, 0.25, 0.15])
    exact, calls, raised = world.refuser, [], []

    def refuser(query=CollisionQuery()):
        refuses = exact(query)

        def counting(q, pairs):
            calls.append(len(calls))
            if len(calls) == 3:  # the signal arrives: Python runs its handler where it is
                try:
                    signal.getsignal(signal.SIGINT)(signal.SIGINT, None)
                except KeyboardInterrupt:
                    raised.append(True)
                    raise
            return refuses(q, pairs)
        return counting

    monkeypatch.setattr(world, "refuser", refuser)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # Python's own, whatever the process had
    try:
        handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
        with pytest.raises(KeyboardInterrupt):
            rrt.plan_in_world(world, CollisionQuery(), a, b, config=PlannerConfig(COMPILED, max_checks=10**8),
                              seed=3)
        assert not raised and len(calls) == 3  # not raised inside the compiled call; no coal call after it
        assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers
    finally:
        signal.signal(signal.SIGINT, previous)
    assert rrt.plan_in_world(world, CollisionQuery(), a, b, config=CONFIG, seed=3).ok  # and it plans again


def test_a_changed_dependency_drops_a_modules_numba_cache(tmp_path):
    """numba keys a cache on the function's own file: `drop_stale` removes a module's cache files
    once a module compiled into it changes, and keeps them while it does not."""
    from planners.jit_cache import drop_stale

    module, dep = tmp_path / "search.py", tmp_path / "checks.py"
    module.write_text("x = 1\n")
    dep.write_text("y = 1\n")
    cache = tmp_path / "__pycache__"
    cache.mkdir()
    files = [cache / "search.plan-10.py311.nbi", cache / "search.plan-10.py311.1.nbc"]
    other = cache / "checks.other-3.py311.nbi"  # another module's: not touched
    for f in files + [other]:
        f.write_text("compiled")
    assert drop_stale(module, [dep]) and not any(f.exists() for f in files) and other.exists()
    for f in files:
        f.write_text("compiled again")
    assert not drop_stale(module, [dep]) and all(f.exists() for f in files)
    dep.write_text("y = 2\n")
    assert drop_stale(module, [dep]) and not any(f.exists() for f in files)
