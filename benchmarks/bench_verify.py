"""Verification cost on the CPU, measured in one run:

1. one chain verified without refinement (object, grasp, two placements, an 8-point movement
   that is already safe): aim <= 5 ms;
2. one chain whose movement cuts through the flower pot, re-planned by OMPL: median aim <= 20 ms;
3. perception + verification per decision of the verified agent in the perceived world (three
   depth views fused, the octree rebuilt, the chain verified against it) and in the oracle world
   (the chain verified against the simulator's shapes), on the same policy and seeds: aim
   perceived <= 20 ms median;
4. the verified control loop (verification + safety filter, planner fallback off so only the
   loop itself is timed) against the learned-only loop, on the same policy and seed.

    python benchmarks/bench_verify.py [--checkpoint checkpoints/coa_cleantrash] [--layouts 20]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from coa_hybrid.agents.learned import PolicyAgent
from coa_hybrid.agents.perceived import PerceivedAgent
from coa_hybrid.agents.verified import HybridConfig, VerifiedAgent
from coa_hybrid.policy.loading import BUNDLED_CHECKPOINT, load_policy
from coa_hybrid.report import SafetyReport
from coa_hybrid.sim.cell import Cell, object_word
from coa_hybrid.sim.env import Environment
from coa_hybrid.sim.scene import TABLE, mirror_shapes
from coa_hybrid.tasks import make_task
from planners.collision import CollisionQuery, CollisionWorld
from planners.ik import IKProblem, solve_ik
from planners.placement import PLACEMENT_LIFT
from planners.verify import ChainVerifier
from robots.limits import HOME_Q
from robots.pinocchio_panda import load_pinocchio_panda


def _ik(panda, xyz, q0):
    T = panda.fk(HOME_Q).homogeneous.copy()
    T[:3, 3] = xyz
    r = solve_ik(panda, IKProblem(T, q0))
    return r.q if r.ok else None


def chains(env: Environment, panda, layouts: int):
    """The benchmark's chains, layout by layout: (seed, "plain" or "refined", verify) where verify()
    verifies the chain and gives (seconds, the four verdicts by kind). "plain": object, grasp, two
    placements and an 8-point movement straight up; "refined" (layouts with a pot): the movement
    through the pot. One world for every layout, its obstacles set anew before each chain, as an
    agent's world is for each decision."""
    world = CollisionWorld(panda, support=TABLE)
    v = ChainVerifier(panda, world)
    for seed in range(layouts):
        env.reset(seed)
        shapes = mirror_shapes(env.model, env.data)
        world.set_obstacles(shapes)
        target = env.task.manipulands(env.layout)[0]
        p = env.object_position(target)
        region = env.task.placement_region(env.layout, target)
        cx, cy = region.centre_xy
        lo = np.array([cx - region.half_xy[0], cy - region.half_xy[1], region.z - 0.01])
        hi = np.array([cx + region.half_xy[0], cy + region.half_xy[1], region.z + 0.01])
        obj = [s for s in shapes if s.name == target]
        others = [s for s in shapes if s.name not in (target, TABLE)]
        q_query = CollisionQuery(margin=0.01)
        q0 = _ik(panda, p + [0, 0, 0.15], HOME_Q)
        if q0 is None or not world.is_valid(q0, q_query):
            continue
        z = region.z + PLACEMENT_LIFT
        spatial = np.array([[cx, cy, z], [cx + 0.03, cy - 0.02, z]])
        grasp = np.vstack([p + [0, 0, 0.01], p + [0, -0.02, 0], p + [0, 0.02, 0]])

        def verify(movement, seed=seed, target=target, p=p, shapes=shapes, obj=obj, others=others, lo=lo, hi=hi,
                   region=region, q0=q0, grasp=grasp, spatial=spatial, q_query=q_query):
            world.set_obstacles(shapes)  # anew, as for each decision: the batched checks' model is rebuilt
            t0 = time.perf_counter()
            verdicts = {
                "object": v.verify_object((40.0, 40.0, 50.0, 50.0), (128, 128), {target: (41.0, 41.0, 50.0, 50.0)}),
                "grasp": v.verify_grasp(grasp, q0, target),
                "spatial": v.verify_spatial(spatial, lo, hi, object_shapes=obj, reference=p, obstacles=others,
                                            release_height=0.2, q_current=q0, resting_z=region.z),
                "movement": v.verify_movement(movement, q0, q_query, seed=seed)}
            return time.perf_counter() - t0, verdicts

        yield seed, "plain", lambda verify=verify, p=p: verify(np.linspace(p + [0, 0, 0.15], p + [0, 0, 0.3], 8))
        if env.layout.pot_xy is not None:
            pot = np.array([*env.layout.pot_xy, 0.08])
            through = np.array([p + [0, 0, 0.15], pot - [0, 0, 0.03], pot, pot + [0, 0, 0.03],
                                [*env.layout.bin_xy, 0.2]])
            yield seed, "refined", lambda verify=verify, through=through: verify(through)


def chain_timings(env: Environment, panda, layouts: int) -> dict[str, list[float]]:
    out = {"plain": [], "plain_accepted": [], "refined": [], "refined_ok": []}
    for _, kind, verify in chains(env, panda, layouts):
        dt, verdicts = verify()
        out[kind].append(dt)
        want = "accepted" if kind == "plain" else "refined"
        out[f"{kind}_{'accepted' if kind == 'plain' else 'ok'}"].append(verdicts["movement"].status == want)
    return out


def _timed(obj, name: str, into: dict[int, float], key) -> None:
    """Wrap obj.name so that each call's wall time [s] is recorded under key() (the first call for
    a key only: the planner's own perceptions in a fallback are not a decision's)."""
    inner = getattr(obj, name)

    def call(*a, **k):
        t0 = time.perf_counter()
        try:
            return inner(*a, **k)
        finally:
            into.setdefault(key(), time.perf_counter() - t0)

    setattr(obj, name, call)


def decision_cost(env: Environment, panda, lp, world: str, seeds: range, sim_seconds: float) -> dict[str, list]:
    """Per decision [s]: perception (perceived world only: the views fused, the octrees rebuilt)
    and chain verification, as the agent runs its episodes (with its fallbacks)."""
    out: dict[str, list] = {"perceive": [], "verify": [], "total": []}
    for seed in seeds:
        env.reset(seed)
        rep = SafetyReport(run={})
        perceive: dict[int, float] = {}
        verify: dict[int, float] = {}
        if world == "oracle":
            agent = VerifiedAgent(env, rep, lp, panda=panda, instruction="clean the table", time_limit=sim_seconds)
        else:
            agent = PerceivedAgent(Cell(env, env.success), rep, lp, panda=panda, instruction="clean the table",
                                   label=object_word(env), time_limit=sim_seconds)
            _timed(agent.world, "perceive", perceive, lambda: (agent.log.decisions, agent.in_fallback))
        _timed(agent, "verify", verify, lambda: agent.log.decisions)
        agent.run()
        for d, v in sorted(verify.items()):
            p = perceive.get((d, False), 0.0)
            out["verify"].append(v)
            out["total"].append(v + p)
            if world == "perceived":
                out["perceive"].append(p)
    return out


def loop_rate(env: Environment, panda, lp, verified: bool, sim_seconds: float) -> tuple[float, float]:
    """(control steps per wall second, decisions per wall second)."""
    env.reset(0)
    rep = SafetyReport(run={})
    if verified:
        agent = VerifiedAgent(env, rep, lp, panda=panda, instruction="clean the table", time_limit=sim_seconds,
                              config=HybridConfig(patience=1e9, max_rejections=10 ** 9))
    else:
        agent = PolicyAgent(Cell(env, env.success), rep, lp, instruction="clean the table", label="trash",
                            time_limit=sim_seconds)
    t0 = time.perf_counter()
    agent.run()
    wall = time.perf_counter() - t0
    return env.monitor.steps / wall, agent.log.decisions / wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--layouts", type=int, default=20)
    ap.add_argument("--sim-seconds", type=float, default=6.0)
    ap.add_argument("--episodes", type=int, default=3, help="episodes per world for the per-decision cost")
    args = ap.parse_args()
    panda = load_pinocchio_panda()
    env = Environment(make_task("CleanTrash", obstacles=True))
    chain_timings(env, panda, 1)  # warm-up: the compiled kernels loaded
    t = chain_timings(env, panda, args.layouts)
    plain, refined = 1e3 * np.array(t["plain"]), 1e3 * np.array(t["refined"])
    print(f"chain verification, no refinement ({len(plain)} layouts, movement accepted in "
          f"{int(np.sum(t['plain_accepted']))}): median {np.median(plain):.2f} ms, p95 {np.percentile(plain, 95):.2f} ms "
          f"(aim <= 5 ms)")
    print(f"chain verification with OMPL refinement through the pot ({len(refined)} layouts, refined in "
          f"{int(np.sum(t['refined_ok']))}): median {np.median(refined):.1f} ms, p95 {np.percentile(refined, 95):.1f} ms "
          f"(aim median <= 20 ms); {np.median(refined) / np.median(plain):.1f}x the plain chain")
    ckpt = args.checkpoint or (BUNDLED_CHECKPOINT if (BUNDLED_CHECKPOINT / "model.safetensors").exists() else None)
    if ckpt is None:
        print("control loop: no checkpoint (train one, or pass --checkpoint) -- skipped")
        return
    lp = load_policy(ckpt)
    seeds = range(1000, 1000 + args.episodes)
    cost = {w: decision_cost(env, panda, lp, w, seeds, args.sim_seconds) for w in ("oracle", "perceived")}
    o, pc = (1e3 * np.array(cost[w]["total"]) for w in ("oracle", "perceived"))
    per = 1e3 * np.array(cost["perceived"]["perceive"])
    ver = 1e3 * np.array(cost["perceived"]["verify"])
    print(f"per decision ({len(seeds)} episodes x {args.sim_seconds} s): oracle verification median "
          f"{np.median(o):.1f} ms (p95 {np.percentile(o, 95):.1f}, {len(o)} decisions); perceived perception + "
          f"verification median {np.median(pc):.1f} ms (p95 {np.percentile(pc, 95):.1f}, {len(pc)} decisions: "
          f"perception {np.median(per):.1f}, verification {np.median(ver):.1f}) (aim <= 20 ms); "
          f"perceived / oracle {np.median(pc) / np.median(o):.2f}x")
    learned = loop_rate(env, panda, lp, False, args.sim_seconds)
    verified = loop_rate(env, panda, lp, True, args.sim_seconds)
    print(f"control loop ({ckpt}, {args.sim_seconds} s simulated each): learned {learned[0]:.0f} steps/s "
          f"({learned[1]:.1f} decisions/s), verified {verified[0]:.0f} steps/s ({verified[1]:.1f} decisions/s): "
          f"verified runs at {verified[0] / learned[0]:.2f}x the learned loop")


if __name__ == "__main__":
    main()
