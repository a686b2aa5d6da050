"""Planner-stack timings on the CleanTrash-with-pot scene.

Prints: collision check per state [us] (capsule model, with the mesh model and coal alone as the
baselines measured in the same run; a free motion batched and one by one), IK per pose [ms] (the
compiled solver against daqp and osqp), OMPL solve median / p95 [ms] with a state a check and with a motion a check (the
same paths) and success rate over start/goal pairs, TOPP-RA per path [ms], and wall time per
rollout vs simulated time.

    python benchmarks/bench_planners.py [--pairs 100] [--rollouts 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from coa_hybrid.sim.env import Environment
from coa_hybrid.agents.planner.expert import ExpertConfig, PlannerExpert
from planners.poses import top_down_pose
from coa_hybrid.report import SafetyReport
from coa_hybrid.sim.scene import TABLE, mirror_shapes
from coa_hybrid.tasks import make_task
from planners.collision import CollisionQuery, CollisionWorld
from planners.ik import IKProblem, solve_ik
from planners.ompl_planner import plan_joint_path
from planners.path import check_path
from planners.timing import TimingConfig, jerk_limited_segment, parameterize_path
from robots.limits import FRANKA_LIMITS, HOME_Q
from robots.pinocchio_panda import load_pinocchio_panda


def _per_call(fn, items) -> float:
    """Mean seconds a call over items, after one call to warm up (compiled kernels loaded, models built)."""
    fn(items[0])
    t = time.perf_counter()
    for x in items:
        fn(x)
    return (time.perf_counter() - t) / len(items)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=100)
    ap.add_argument("--rollouts", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)

    env = Environment(make_task("CleanTrash", obstacles=True))
    env.reset(args.seed)
    shapes = mirror_shapes(env.model, env.data)
    panda = load_pinocchio_panda()
    world = CollisionWorld(panda, support=TABLE)
    world.set_obstacles(shapes)
    mesh_world = CollisionWorld(load_pinocchio_panda(geometry="mesh"), support=TABLE)
    mesh_world.set_obstacles(shapes)
    query = CollisionQuery(margin=0.01)
    qs = rng.uniform(FRANKA_LIMITS.q_min, FRANKA_LIMITS.q_max, size=(2000, 7))
    t_caps = _per_call(lambda q: world.is_valid(q, query), qs) * 1e6
    t_coal = _per_call(lambda q: world.coal_valid(q, query), qs) * 1e6
    t_mesh = _per_call(lambda q: mesh_world.is_valid(q, query), qs[:500]) * 1e6
    t_dist = _per_call(lambda q: world.clearance(q, query), qs[:1000]) * 1e6
    near = np.linspace(HOME_Q, HOME_Q + 0.8, 100)  # a motion of 100 states through free space
    t_free = _per_call(lambda q: world.first_invalid(q, query), [near] * 20) * 1e4
    t_each = _per_call(lambda q: [world.is_valid(x, query) for x in q], [near] * 5) * 1e4
    print(f"scene: CleanTrash + flower pot, seed {args.seed}, {len(shapes)} obstacle primitives")
    print(f"collision check / state  capsule {t_caps:8.1f} us   mesh {t_mesh:8.1f} us   (mesh/capsule {t_mesh / t_caps:.1f}x)   "
          f"coal alone, capsule {t_coal:.1f} us (certified/coal {t_caps / t_coal:.2f}x)")
    print(f"clearance (distance)     capsule {t_dist:8.1f} us")
    print(f"a 100-state free motion  batched {t_free:8.1f} us a state   one by one {t_each:8.1f} us   "
          f"(one by one/batched {t_each / t_free:.1f}x)")

    # IK: random reachable top-down poses over the table, from home
    poses = [top_down_pose(np.array([rng.uniform(0.3, 0.65), rng.uniform(-0.35, 0.35), rng.uniform(0.05, 0.35)]),
                           rng.uniform(-np.pi, np.pi)) for _ in range(100)]
    ik = {}
    solve_ik(panda, IKProblem(poses[0], HOME_Q))  # the compiled solver loaded
    for solver in ("compiled", "daqp", "osqp"):
        t = time.perf_counter()
        oks = [solve_ik(panda, IKProblem(T, HOME_Q), solver=solver).ok for T in poses]
        ik[solver] = ((time.perf_counter() - t) / len(poses) * 1e3, np.mean(oks))
    print(f"IK / pose                compiled {ik['compiled'][0]:6.3f} ms ({ik['compiled'][1]:.0%} ok)   "
          f"daqp {ik['daqp'][0]:6.2f} ms ({ik['daqp'][1]:.0%} ok)   osqp {ik['osqp'][0]:6.2f} ms "
          f"({ik['osqp'][1]:.0%} ok)   (compiled/daqp {ik['compiled'][0] / ik['daqp'][0]:.2f}x)")

    # OMPL: valid start/goal pairs from IK of random poses over the table
    def valid_q():
        while True:
            T = top_down_pose(np.array([rng.uniform(0.3, 0.65), rng.uniform(-0.35, 0.35), rng.uniform(0.08, 0.35)]),
                              rng.uniform(-np.pi, np.pi))
            r = solve_ik(panda, IKProblem(T, HOME_Q))
            if r.ok and world.is_valid(r.q, query):
                return r.q

    # the same queries planned with a state a call and with a motion a call (CollisionWorld.all_valid),
    # interleaved: the same paths, and the time of each
    times, batched, ok, same, paths = [], [], 0, 0, []
    for i in range(args.pairs):
        a, b = valid_q(), valid_q()
        res = plan_joint_path(a, b, lambda q: world.is_valid(q, query), seed=i)
        fast = plan_joint_path(a, b, lambda q: world.is_valid(q, query), seed=i,
                               motion_valid=lambda a, b, n: world.motion_valid(a, b, n, query))
        times.append(res.time_s * 1e3)
        batched.append(fast.time_s * 1e3)
        same += res.status == fast.status and (not res.ok or np.array_equal(res.path, fast.path))
        if fast.ok and check_path(world, fast.path, query).ok:
            ok += 1
            paths.append(fast.path)
    times, batched = np.array(times), np.array(batched)
    print(f"OMPL RRTConnect solve    median {np.median(times):7.1f} ms   p95 {np.percentile(times, 95):7.1f} ms   "
          f"(a state a check)")
    print(f"  batched motion checks  median {np.median(batched):7.1f} ms   p95 {np.percentile(batched, 95):7.1f} ms   "
          f"batched/per-state {np.median(batched / times):.2f} (median of ratios)   same paths {same}/{args.pairs}   "
          f"success {ok}/{args.pairs} (re-checked at 0.005 rad)")

    lim = TimingConfig().limits()
    t_topp = _per_call(lambda p: parameterize_path(p, dt=0.02, limits=lim), paths[:50]) * 1e3
    t_ruck = _per_call(lambda p: jerk_limited_segment(p[0], p[-1], dt=0.02, limits=lim), paths[:50]) * 1e3
    print(f"TOPP-RA / path           {t_topp:8.2f} ms   (Ruckig straight segment {t_ruck:.2f} ms, "
          f"TOPP-RA/Ruckig {t_topp / t_ruck:.1f}x)")

    wall, sim, steps = 0.0, 0.0, 0
    for k in range(args.rollouts):
        env.reset(args.seed + k)
        t = time.perf_counter()
        PlannerExpert(env, SafetyReport(run={}), ExpertConfig(), panda=panda).run()
        wall += time.perf_counter() - t
        sim += env.t
        steps += env.monitor.steps
    print(f"rollout                  {wall / args.rollouts:8.2f} s wall for {sim / args.rollouts:.2f} s simulated "
          f"({sim / wall:.1f}x real time, {steps / wall:.0f} control steps/s incl. planning)")
    env.close()


if __name__ == "__main__":
    main()
