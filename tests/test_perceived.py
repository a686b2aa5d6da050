"""The verified mode in the perceived world: it reads only what a robot cell gives (the test fails
if it touches the simulator's model, data, objects or task state), its fallback executes a
verified chain, and the report says who finished each segment."""

import sys

import coa_hybrid  # noqa: F401  (MUJOCO_GL before mujoco)
import numpy as np
import pytest

from coa_hybrid.affordances.labels import mask_box
from coa_hybrid.affordances.types import AffordanceChain, GraspAffordance, ObjectAffordance, SpatialAffordance
from coa_hybrid.agents.perceived import PerceivedAgent
from coa_hybrid.evaluation.runner import RunConfig, environment_info, run_episode
from coa_hybrid.policy.loading import BUNDLED_CHECKPOINT, load_policy
from coa_hybrid.report import SafetyReport
from coa_hybrid.sim.cell import Cell
from coa_hybrid.sim.env import EnvConfig, Environment
from coa_hybrid.tasks import make_task

#: what only the simulator knows
PRIVILEGED = frozenset({"model", "data", "layout", "task", "object_position", "object_names", "success", "disturbed",
                        "displacements", "monitor", "finger_pad_positions"})
#: who may read it: the simulator itself, the episode's harness (runner, observers), the mode's
#: builder (it hands the agent its cell), and this test
TRUSTED = ("coa_hybrid.sim.", "coa_hybrid.evaluation.", "coa_hybrid.agents.modes", __name__)


class GuardedEnvironment(Environment):
    """An environment whose privileged state raises when code outside TRUSTED reads it."""

    def __getattribute__(self, name):
        if name in PRIVILEGED:
            caller = sys._getframe(1).f_globals.get("__name__", "")
            if not caller.startswith(TRUSTED):
                raise PermissionError(f"{caller} read the simulator's {name}")
        return object.__getattribute__(self, name)


@pytest.fixture(scope="module")
def bundled():
    return load_policy(BUNDLED_CHECKPOINT)


def _perceived_agent(panda, bundled, seed: int = 3) -> tuple[Environment, PerceivedAgent]:
    """A CleanTrash scene with the pot reset to `seed`, and a perceived agent on its cell (the
    test closes the environment)."""
    env = Environment(make_task("CleanTrash", obstacles=True), EnvConfig())
    env.reset(seed)
    agent = PerceivedAgent(Cell(env, env.success), SafetyReport(run={}), bundled, panda=panda,
                           instruction="clean the table", label="trash", time_limit=60.0)
    return env, agent


@pytest.mark.slow
def test_the_perceived_agent_reads_nothing_but_the_cell(panda, bundled):
    env = GuardedEnvironment(make_task("CleanTrash", obstacles=True), EnvConfig())
    kw = dict(panda=panda, sha="test", env_info=environment_info(), policy=bundled)
    rep = run_episode(env, 3, RunConfig(task="CleanTrash", obstacles=True, mode="verified", time_limit=12.0), **kw)
    assert rep["run"]["world"] == "perceived" and rep["execution"]["steps"] > 300
    assert rep["execution"]["segments"] and any("verdicts" in a for a in rep["affordances"])
    # the guard bites: the oracle world reads the simulator's geometry from inside the agent
    with pytest.raises(PermissionError, match="coa_hybrid.agents"):
        run_episode(env, 3, RunConfig(task="CleanTrash", obstacles=True, mode="verified", world="oracle",
                                      time_limit=2.0), **kw)
    env.close()


def test_the_fallback_executes_a_hand_made_chain(panda, bundled):
    """A chain made by hand (the wad's box, a grasp across it, a placement in the bin) is verified
    and executed by the fallback alone: the planner grasps the wad, carries it, and drops it in
    the bin; both segments are the fallback's."""
    env, agent = _perceived_agent(panda, bundled)
    report = agent.report
    agent.filter.reset(env.commanded_q)
    agent.segments.begin("pick", "trash_0", env.t)
    f = env.render("front", rgb=False, depth=True, seg=True)
    cam = f.camera
    wad = env.object_position("trash_0")
    region = env.task.placement_region(env.layout, "trash_0")
    chain = AffordanceChain(
        "front", ObjectAffordance("trash", mask_box(f.seg, env.object_names.index("trash_0"))),
        GraspAffordance.from_world(cam, np.vstack([wad, wad + [0, -0.02, 0], wad + [0, 0.02, 0]])))
    agent.world.perceive()
    vc = agent.verify(chain, cam, f.depth)
    assert vc.verdicts["object"].status == "accepted" and vc.verdicts["grasp"].usable
    assert agent.checks.grasp is not None and np.linalg.norm(agent.checks.grasp.point[:2] - wad[:2]) < 0.015
    assert agent._fallback("stalled") is None and agent.holding
    assert next(c for c in report.checks if c.id.startswith("grasp[")).status == "pass"
    f = env.render("front", rgb=False, depth=True)
    bin_pt = np.array([*region.centre_xy, region.z])
    # a placement on the bin's rim is never taken for one: the object rests inside or nowhere
    from coa_hybrid.tasks.clean_trash import BIN_HEIGHT, BIN_INNER_HALF, BIN_WALL_HALF_THICKNESS

    agent.world.perceive()
    rim = BIN_INNER_HALF + BIN_WALL_HALF_THICKNESS
    for d in ([rim, 0], [-rim, 0], [0, rim], [0, -rim]):
        top = np.array([*(np.array(region.centre_xy) + d), BIN_HEIGHT])
        vc = agent.verify(AffordanceChain("front", spatial=SpatialAffordance.from_world(f.camera, top[None])),
                          f.camera, f.depth)
        if vc.verdicts["spatial"].usable:
            assert np.all(np.abs(vc.verdicts["spatial"].world[:, :2] - region.centre_xy) < BIN_INNER_HALF), d
    agent.checks.release = None
    vc = agent.verify(AffordanceChain("front", spatial=SpatialAffordance.from_world(f.camera, bin_pt[None])),
                      f.camera, f.depth)
    assert vc.verdicts["spatial"].usable and agent.checks.release is not None
    assert np.linalg.norm(agent.checks.release[:2] - bin_pt[:2]) < 0.03 and agent.checks.release[2] > 0.15  # above the walls
    assert agent._fallback("stalled") is None and not agent.holding
    for _ in range(50):  # the wad falls into the bin
        env.step(np.concatenate([env.commanded_q, [0.08]]))
    assert env.task.in_bin(env.model, env.data, env.layout, "trash_0")
    assert [(s["kind"], s["finished_by"]) for s in agent.segments.segments] == [("pick", "fallback"),
                                                                                   ("place", "fallback")]
    assert not env.disturbed() and not env.monitor.contacts
    # the wad in the bin is one the hand put there: it is not a target any more
    f = env.render("front", rgb=False, depth=True, seg=True)
    agent.world.perceive()
    box = mask_box(f.seg, env.object_names.index("trash_0"))
    vc = agent.verify(AffordanceChain("front", ObjectAffordance("trash", box)), f.camera, f.depth)
    assert vc.verdicts["object"].code == "E_OBJECT_PLACED"
    env.close()


def test_a_grasp_on_bare_table_is_rejected_or_refined_onto_the_verified_object(panda, bundled):
    env, agent = _perceived_agent(panda, bundled)
    f = env.render("front", rgb=False, depth=True, seg=True)
    wad = env.object_position("trash_0")
    bare = np.array([wad[0] - 0.1, wad[1], 0.0])  # 10 cm from the wad, nothing there
    grasp = GraspAffordance.from_world(f.camera, np.vstack([bare, bare + [0, -0.02, 0], bare + [0, 0.02, 0]]))
    agent.world.perceive()
    assert np.linalg.norm(agent.world.scene.occupied[:, :2] - bare[:2], axis=1).min() > 0.05
    alone = agent.verify(AffordanceChain("front", grasp=grasp), f.camera, f.depth)
    assert alone.verdicts["grasp"].code == "E_GRASP_EMPTY" and agent.checks.grasp is None
    box = ObjectAffordance("trash", mask_box(f.seg, env.object_names.index("trash_0")))
    vc = agent.verify(AffordanceChain("front", box, grasp), f.camera, f.depth)
    g = vc.verdicts["grasp"]
    assert vc.verdicts["object"].usable and g.code == "R_GRASP_ON_OBJECT"
    assert np.linalg.norm(g.world[0, :2] - wad[:2]) < 0.015 and np.linalg.norm(agent.checks.grasp.point[:2] - wad[:2]) < 0.015
    env.close()


def test_a_fallback_without_a_verified_chain_asks_again_then_fails(panda, bundled):
    env, agent = _perceived_agent(panda, bundled)
    agent.filter.reset(env.commanded_q)
    ends = [agent._fallback("stalled") for _ in range(25)]
    assert ends[:20] == [None] * 20 and ends[-1].failure == "no_verified_chain"
    assert agent.interventions["fallback_without_chain"] == 25 and env.monitor.steps == 0  # nothing moved
    assert agent.interventions["looked_again"] == 1  # once, from home (where it already was)
    env.close()


def test_after_a_stop_without_a_chain_the_filter_continues_from_what_was_sent(panda, bundled):
    """The stop's last commands still move: the next chunk is limited against them, not against
    a robot assumed at rest (that assumption let a chunk start at 7.51 rad/s^2 on joint 2)."""
    env, agent = _perceived_agent(panda, bundled)
    q = env.commanded_q
    moving = q + np.outer([1.0, 2.0, 3.0], [0.0, 0.006, 0.0, 0.0, 0.0, 0.0, 0.0])  # 0.3 rad/s on joint 2
    agent.filter.reset(q)
    for m in moving:
        agent.actuator.send(m, agent.gripper)
    agent.filter.follow(moving)
    assert agent._fallback("stalled") is None and env.monitor.steps > 3  # it braked
    np.testing.assert_array_equal(agent.filter.history, agent.actuator.recent())
    assert not np.allclose(*agent.actuator.recent()[-2:])  # the last two commands differ
    env.close()


def test_a_fallback_pick_that_finds_no_grasp_looks_again_then_fails(panda, bundled):
    """A verified grasp the planner cannot reach (the view may be at fault): the hand opens, the
    robot goes home and the policy is asked again, twice; the third failure ends the episode."""
    from coa_hybrid.agents.planner.chain import GraspTarget
    from coa_hybrid.errors import EpisodeAborted

    env, agent = _perceived_agent(panda, bundled)
    agent.filter.reset(env.commanded_q)
    agent.segments.begin("pick", "object", env.t)
    for k in range(2):
        agent.checks.grasp = GraspTarget(np.array([0.95, 0.6, 0.02]), (0.0, np.pi))  # out of reach
        assert agent._fallback("stalled") is None and not agent.holding
        assert agent.checks.grasp is None and agent.interventions["failed_picks"] == k + 1
    assert agent.segments.segments[0]["reason"] == "ik_failed: asked again from home"
    assert agent.interventions["looked_again"] == 2 and agent.interventions["looked_again_failed"] == 0
    agent.checks.grasp = GraspTarget(np.array([0.95, 0.6, 0.02]), (0.0, np.pi))
    with pytest.raises(EpisodeAborted, match="ik_failed"):
        agent._fallback("stalled")
    env.close()


@pytest.mark.slow
def test_a_rejected_chunk_sends_only_the_braking_stop(panda, bundled, monkeypatch):
    """Every third chunk the filter passes is turned into a rejection while the arm moves: what
    the agent sends next is exactly the filter's stop, nothing of the chunk."""
    from coa_hybrid.agents.base import Actuator
    from planners.safety_filter import SafetyFilter

    events = []
    real_filter, real_stop, real_send = SafetyFilter.filter, SafetyFilter.stop, Actuator.send

    def filter_(self, chunk, query):
        r = real_filter(self, chunk, query)
        events.append(("filter", None))
        if r.ok and len([e for e in events if e[0] == "filter"]) % 3 == 0:
            self.counts["accepted"] -= 1
            return self._reject("E_ACTION_COLLISION", "test: rejected")  # its state untouched, as a rejection
        return r

    def stop(self, query=None):
        r = real_stop(self, query)
        events.append(("stop", r.q.copy()))
        return r

    def send(self, q, gripper):
        events.append(("send", np.array(q, float)))
        return real_send(self, q, gripper)

    monkeypatch.setattr(SafetyFilter, "filter", filter_)
    monkeypatch.setattr(SafetyFilter, "stop", stop)
    monkeypatch.setattr(Actuator, "send", send)
    env = Environment(make_task("CleanTrash", obstacles=True), EnvConfig())
    run_episode(env, 1049, RunConfig(task="CleanTrash", obstacles=True, mode="verified", time_limit=4.0),
                panda=panda, sha="test", env_info=environment_info(), policy=bundled)
    env.close()
    braked = 0
    for i, (kind, _) in enumerate(events):
        if kind != "filter" or i + 1 >= len(events) or events[i + 1][0] != "stop":
            continue
        stop_q = events[i + 1][1]
        sent = [q for k, q in events[i + 2:i + 2 + len(stop_q)] if k == "send"]
        assert len(sent) == len(stop_q) and all(np.array_equal(a, b) for a, b in zip(sent, stop_q))
        braked += len(stop_q) > 0
    assert braked >= 2  # rejections while moving, each answered by a real stop


def test_riding_takes_what_moved_with_the_hand_and_not_what_stood_still():
    """`riding` on hand-made points: a blob carried rigidly by the hand (moved and turned) rides;
    a wall the hand slid along does not (it was there before), nor points seen for the first time
    where the hand's frame had nothing."""
    from scipy.spatial.transform import Rotation

    from coa_hybrid.agents.world import riding, snapshot

    res = 0.01
    rng = np.random.default_rng(0)
    T0 = np.eye(4)
    T0[:3, 3] = [0.5, 0.0, 0.4]
    T1 = np.eye(4)
    T1[:3, :3] = Rotation.from_euler("xyz", [0.1, -0.2, 0.3]).as_matrix()
    T1[:3, 3] = [0.45, 0.06, 0.47]
    blob_local = rng.uniform(-0.015, 0.015, (40, 3)) + [0.0, 0.045, 0.0]  # off the hand's centre
    blob0, blob1 = blob_local + T0[:3, 3], blob_local @ T1[:3, :3].T + T1[:3, 3]
    wall = np.stack(np.meshgrid(0.56, np.arange(-0.1, 0.1, res), np.arange(0.3, 0.6, res)), -1).reshape(-1, 3)
    before = snapshot(T0, np.vstack([blob0, wall]), np.vstack([blob0, wall]), res)
    assert riding(before, blob1, T1, res).all()
    T_slid = T0.copy()
    T_slid[:3, 3] += [0.0, 0.0, 0.05]  # straight up along the wall
    assert not riding(before, wall, T_slid, res).any()
    fresh = rng.uniform(-0.03, 0.03, (40, 3)) + T1[:3, 3] + [0.0, -0.05, 0.0]  # the other side of the hand
    assert not riding(before, fresh, T1, res).any()
    assert riding(before, np.empty((0, 3)), T1, res).shape == (0,)


def test_a_held_object_the_box_missed_joins_it_as_the_hand_carries_it(panda, pose_q):
    """A hand that closed with no target holds the default 4 cm box; a wad carried 4.5 cm off its
    centre (as a wad gripped by its edge) rides with it as the hand rises: after 3 cm of motion the
    box grows to hold it and its points leave the scene, while a wad standing beside the hand's
    way stays in the scene."""
    import mujoco

    from coa_hybrid.agents.world import PerceivedWorld
    from planners.perception import PerceptionConfig

    env = Environment(make_task("CleanTrash", obstacles=True), EnvConfig())
    env.reset(2)  # two wads
    try:
        cell = Cell(env, env.success)
        world = PerceivedWorld(cell, panda, PerceptionConfig())
        carried, still = env.task.manipulands(env.layout)[:2]
        m = env.model

        def place(name, xyz):
            adr = m.jnt_qposadr[m.body(name).jntadr[0]]
            env.data.qpos[adr: adr + 3] = xyz

        base = env.object_position(carried) + [0.0, 0.0, 0.25]
        q = env.commanded_q
        for k in range(7):
            q = pose_q(base + [0.0, 0.0, 0.01 * k], q)
            env.data.qpos[env._arm_qpos] = q
            env.data.qpos[env._finger_qpos] = 0.01
            mujoco.mj_forward(m, env.data)
            T = env.tcp_pose()
            place(carried, T[:3, :3] @ [0.0, 0.045, 0.0] + T[:3, 3])
            place(still, base - T[:3, :3] @ [0.0, 0.075, 0.0] + [0.0, 0.0, 0.03])  # the other side
            mujoco.mj_forward(m, env.data)
            world.perceive()
            if k == 0:
                world.attach()
                assert world.held.size == (0.02, 0.02, 0.02)
        lo, hi = world.held_box()
        wad, other = env.object_position(carried), env.object_position(still)
        assert np.all((wad >= lo) & (wad <= hi)), (wad, lo, hi)
        pts = world.scene.occupied
        assert np.sum(np.linalg.norm(pts - wad, axis=1) < 0.03) == 0  # the carried wad left the scene
        assert np.sum(np.linalg.norm(pts - other, axis=1) < 0.03) >= 4  # the standing one did not
        assert not np.all((other >= lo) & (other <= hi))
    finally:
        env.close()
