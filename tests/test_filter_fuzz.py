"""The runtime safety filter under fuzz (issue 31): 10,000 random and adversarial chunks (NaN and
inf, jumps, targets at the joint stops, chunks too fast for the limits, chunks that end fast
before a stop, chunks driven into the flower pot), fed as an agent feeds them: an accepted chunk
is sent, a rejected one is answered by the filter's braking stop. Every command sent is then
checked independently against the true scene (contact, at 0.002 rad) and the Franka limits
(position, velocity, acceleration, jerk, by finite differences): none may be unsafe."""

import numpy as np
import pytest

from coa_hybrid.sim.env import EnvConfig, Environment  # coa_hybrid first: MUJOCO_GL before mujoco
from coa_hybrid.sim.scene import TABLE, mirror_shapes
from coa_hybrid.tasks import make_task
from planners.collision import CollisionQuery, CollisionWorld
from planners.path import densify
from planners.safety_filter import SafetyFilter
from robots.limits import FRANKA_LIMITS, HOME_Q

CHUNKS = 10_000
DT, STEPS = 0.02, 4  # the policy's period: 4 control steps an action
TOL = 1e-6


@pytest.fixture(scope="module")
def cell(panda):
    env = Environment(make_task("CleanTrash", obstacles=True), EnvConfig())
    env.reset(0)
    shapes = mirror_shapes(env.model, env.data)
    filt_world, true_world = CollisionWorld(panda, support=TABLE), CollisionWorld(panda, support=TABLE)
    filt_world.set_obstacles(shapes)
    true_world.set_obstacles(shapes)
    yield env, filt_world, true_world
    env.close()


def _adversarial(rng: np.random.Generator, q: np.ndarray, toward: np.ndarray) -> np.ndarray:
    """One chunk (k, 8) from the commanded q (7,), of a randomly drawn kind."""
    k = int(rng.integers(1, 9))
    kind = rng.choice(["walk", "walk", "fast", "jump", "edge", "pot", "nonfinite", "gripper", "zigzag"])
    step = {"walk": 0.01, "fast": 0.12, "zigzag": 0.0}.get(kind, 0.03)
    targets = q + np.cumsum(rng.normal(0.0, step, (k, 7)), axis=0)
    if kind == "zigzag":  # alternating hard, ending fast
        targets = q + np.outer((-1.0) ** np.arange(k), rng.uniform(0.02, 0.2, 7))
    elif kind == "jump":
        targets += rng.normal(0.0, 0.5, 7)
    elif kind == "edge":  # at, just inside and just past a joint stop
        j = rng.integers(0, 7, k)
        stop = np.where(rng.random(k) < 0.5, FRANKA_LIMITS.q_min[j], FRANKA_LIMITS.q_max[j])
        targets[np.arange(k), j] = stop + rng.normal(0.0, 0.03, k)
    elif kind == "pot":  # straight at a pose inside the pot
        targets = q + np.linspace(0.0, 1.0, k + 1)[1:, None] * (toward - q) * rng.uniform(0.2, 1.5)
    chunk = np.c_[targets, rng.uniform(0.0, 0.08, k)]
    if kind == "nonfinite":
        chunk[rng.integers(0, k), rng.integers(0, 8)] = rng.choice([np.nan, np.inf, -np.inf])
    elif kind == "gripper":
        chunk[:, 7] = rng.choice([-0.01, 0.09, 1.0])
    return chunk


def _unsafe(sent: np.ndarray, world: CollisionWorld) -> str | None:
    """What is unsafe in the commands sent (N, 7) at DT, or None."""
    lim = FRANKA_LIMITS
    if not np.all(np.isfinite(sent)):
        return "a command that is not finite"
    if np.any(sent < lim.q_min - TOL) or np.any(sent > lim.q_max + TOL):
        return "a command outside the joint range"
    d = np.diff(sent, axis=0) / DT
    for name, x, bound in (("velocity", d, lim.qd_max), ("acceleration", np.diff(d, axis=0) / DT, lim.qdd_max),
                           ("jerk", np.diff(d, n=2, axis=0) / DT ** 2, lim.qddd_max)):
        if np.any(np.abs(x) > bound * (1 + 1e-6) + TOL):
            return f"a {name} over the Franka limit ({np.max(np.abs(x) / bound):.3f}x)"
    contact = CollisionQuery(margin=0.0)
    for q in densify(sent, 0.002):
        if world.check(q, contact).in_collision:
            return f"a contact at {np.round(q, 3).tolist()}"
    return None


@pytest.mark.slow
def test_no_unsafe_command_is_ever_sent(cell, pose_q):
    env, filt_world, true_world = cell
    pot = np.array([*env.layout.pot_xy, 0.3])
    q_above = pose_q(pot + [0, 0, 0.08])
    q_in = pose_q(pot - [0, 0, 0.1], q_above)
    rng = np.random.default_rng(31)
    filt = SafetyFilter(filt_world, dt=DT, steps_per_action=STEPS)
    sent, accepted, rejected, episodes = [], 0, 0, 0
    query = CollisionQuery()
    for i in range(CHUNKS):
        if i % 500 == 0:  # a new episode, at rest: at home or just above the pot
            start = HOME_Q if episodes % 2 == 0 else q_above
            filt.reset(start)
            sent.append(np.tile(start, (3, 1)))
            episodes += 1
        r = filt.filter(_adversarial(rng, filt.commanded, q_in), query)
        if r.ok:
            accepted += 1
            sent.append(r.q)
        else:
            rejected += 1
            assert len(r.q) == 0  # a rejected chunk sends nothing of its own ...
            stop = filt.stop(query)
            assert stop.ok, f"chunk {i}: {stop.reason}"  # the stop keeps the look-ahead margin
            sent.append(stop.q)  # ... only the braking stop
        if i % 500 == 499 or i == CHUNKS - 1:
            stream = np.vstack(sent)
            assert (why := _unsafe(stream, true_world)) is None, f"episode {episodes}: {why}"
            sent = []
    assert accepted > 1000 and rejected > 1000  # both sides were exercised
    assert filt.counts["stops_in_margin"] == 0 and filt.counts["stops_over_limits"] == 0
