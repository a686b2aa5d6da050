"""MotionBenchMaker (MoveIt scenes and joint-goal requests) through the project's planner, and
through mplib on the same problems in the same run.

    python benchmarks/bench_mbm.py DIR... [--limit N] [--without-mplib] [--geometry mesh|capsule]
        [--planner BatchRRTConnect|RRTConnect] [--plot FILE.png]

Each DIR holds `sceneNNNN.yaml` / `requestNNNN.yaml` pairs (one family). A problem is valid when
its start and goal are collision-free in the project's model of the Panda (by default its link
meshes, MoveIt's and MBM's, and box fingers; `--geometry capsule`: the project's coarser capsules;
the fingers at the request's width within the Panda's 0.04 m travel, no margin, the scene's
allowed collision matrix) and within the Franka joint limits; invalid ones are counted and listed,
not planned. Each solution is `planners.moveit.plan_problem`'s: the straight line when free, else
`--planner` (RRT-Connect compiled on the batched checks, or OMPL's with them), timed, re-checked at
0.005 rad (not the clearance `coa-hybrid plan` reports); the time is all of it (the planning
alone, search and shortcuts as VAMP's figure counts, is printed beside it); cost = joint-space
path length of the planned path (L2). mplib runs `plan_qpos` on the valid problems, interleaved, on
the same geometry (`benchmarks/bench_peers.py`: the same URDF's meshes or capsules); both
trajectories are re-checked by the project's exact checker. VAMP's published figure is printed
beside them as the reference it is. `--plot` draws each planner's times, problem by problem in
ascending order (the solved ones; a log scale), with VAMP's published median.
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
from pathlib import Path

import numpy as np

from planners.moveit import MOVEIT_CHECKS, load_request, load_scene, plan_problem, problem_world
from planners.ompl_planner import COMPILED, PlannerConfig
from planners.path import check_path, path_length
from robots.limits import FINGER_MAX, FRANKA_LIMITS, JOINT_NAMES

#: VAMP's README, all seven MBM Panda families, AMD Ryzen 9 7950X, one core (not re-run here)
VAMP = "VAMP (published: 7 families, Ryzen 9 7950X, 1 core): solved 699/700, median 0.099 ms, p95 0.442 ms, cost 4.90"


def problems(folder: Path) -> list[tuple[Path, Path]]:
    pairs = []
    for scene in sorted(folder.glob("scene*.yaml")):
        number = re.sub(r"\D", "", scene.stem)
        request = folder / f"request{number}.yaml"
        if request.exists():
            pairs.append((scene, request))
    if not pairs:
        raise SystemExit(f"{folder}: no sceneNNNN.yaml / requestNNNN.yaml pairs")
    return pairs


def _summary(label: str, valid: int, n: int, solved: list[bool], times: list[float], costs: list[float],
             unsafe: int, planning: list[float] | None = None) -> str:
    t = np.array(times) * 1e3 if times else np.array([np.nan])
    plan = "" if not planning else \
        f" (planning alone, before timing and the re-check: {1e3 * np.median(planning):.1f} ms)"
    return (f"{label}: solved {sum(solved)}/{valid} valid of {n}, median {np.median(t):.1f} ms{plan}, "
            f"p95 {np.percentile(t, 95):.1f} ms, median cost {np.median(costs) if costs else float('nan'):.2f}, "
            f"{unsafe} solutions the exact re-check rejects")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path)
    ap.add_argument("--limit", type=int, default=None, help="the first N problems of each family")
    ap.add_argument("--without-mplib", action="store_true", help="the project only")
    ap.add_argument("--geometry", choices=("mesh", "capsule"), default="mesh", help="the Panda's collision model")
    ap.add_argument("--planner", choices=(COMPILED, "RRTConnect"), default=COMPILED,
                    help="the project's planner: RRT-Connect compiled on the batched checks, or OMPL's")
    ap.add_argument("--plot", type=Path, default=None, help="a PNG of the solved problems' times, sorted")
    args = ap.parse_args()
    peer = None
    tmp = tempfile.TemporaryDirectory()
    if not args.without_mplib:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from bench_peers import Peer, panda_urdf

        peer = Peer(panda_urdf(Path(tmp.name) / "panda.urdf", args.geometry))
    total = {k: [] for k in ("ok", "t", "plan", "cost", "unsafe", "mok", "mt", "mcost", "munsafe")}
    n_all = valid_all = 0
    panda = None
    for folder in args.dirs:
        fam = {k: [] for k in total}
        pairs = problems(folder)[: args.limit]
        invalid, unsolved = [], []
        for i, (scene_path, request_path) in enumerate(pairs):
            scene, request = load_scene(scene_path), load_request(request_path)
            world, query = problem_world(scene, request.fingers, panda, geometry=args.geometry)
            panda = world.panda
            beyond = [(end, JOINT_NAMES[j]) for end in ("start", "goal") for j in
                      np.flatnonzero((getattr(request, end) < FRANKA_LIMITS.q_min - 1e-9)
                                     | (getattr(request, end) > FRANKA_LIMITS.q_max + 1e-9))]
            if beyond:  # the Panda cannot be there
                invalid.append(f"{scene_path.stem} ({beyond[0][0]}: {beyond[0][1]} beyond its limit)")
                continue
            if not (world.is_valid(request.start, query) and world.is_valid(request.goal, query)):
                end = "start" if not world.is_valid(request.start, query) else "goal"
                invalid.append(f"{scene_path.stem} ({end}: {world.check(getattr(request, end), query).pairs[:2]})")
                continue

            def ours():
                res = plan_problem(world, query, request, seed=i, clearance=False,
                                   config=PlannerConfig(args.planner, limit_inset=0.0, max_checks=MOVEIT_CHECKS))
                if not res.ok:
                    unsolved.append(f"{scene_path.stem} ({res.status})")
                fam["ok"].append(res.ok)
                fam["t"].append(res.total_s)
                fam["plan"].append(res.plan_s)
                if res.ok:
                    fam["cost"].append(path_length(res.path))
                fam["unsafe"].append(res.ok and not check_path(world, res.trajectory.q, query, clearance_every=0).ok)

            def theirs():
                fingers = FINGER_MAX if request.fingers is None else min(request.fingers, FINGER_MAX)
                peer.scene(list(scene.shapes), 0.0, sorted(scene.allowed))
                r = peer.ask(op="plan", start=request.start.tolist(), goal=request.goal.tolist(), seed=i, dt=0.02,
                             fingers=fingers)
                ok = r["status"] == "exact"
                q = np.asarray(r["positions"])[:, :7] if ok else None
                fam["mok"].append(ok)
                fam["mt"].append(r["total_s"])
                if ok:
                    fam["mcost"].append(path_length(q))
                fam["munsafe"].append(ok and not check_path(world, q, query, clearance_every=0).ok)

            runs = [ours] if peer is None else ([ours, theirs] if i % 2 == 0 else [theirs, ours])
            for run in runs:
                run()
            print(f"\r{folder.name}: {i + 1}/{len(pairs)}", end="", file=sys.stderr, flush=True)
        print(file=sys.stderr)
        valid = len(pairs) - len(invalid)
        print(_summary(f"{folder.name} project", valid, len(pairs), fam["ok"], fam["t"], fam["cost"],
                       sum(fam["unsafe"]), fam["plan"]))
        if peer is not None:
            print(_summary(f"{folder.name} mplib  ", valid, len(pairs), fam["mok"], fam["mt"], fam["mcost"],
                           sum(fam["munsafe"])))
        if invalid:
            print(f"  invalid in the project's model ({len(invalid)}): {', '.join(invalid)}")
        if unsolved:
            print(f"  valid, not solved by the project ({len(unsolved)}): {', '.join(unsolved)}")
        for k in total:
            total[k] += fam[k]
        n_all, valid_all = n_all + len(pairs), valid_all + valid
    print(_summary("mbm", valid_all, n_all, total["ok"], total["t"], total["cost"], sum(total["unsafe"]),
                   total["plan"]))
    if peer is not None:
        print(_summary("mbm mplib", valid_all, n_all, total["mok"], total["mt"], total["mcost"], sum(total["munsafe"])))
        ratio = np.median(np.array(total["t"]) / np.array(total["mt"]))
        print(f"project/mplib: {ratio:.2f} (median of per-problem ratios)")
        peer.close()
    print(VAMP)
    if args.plot is not None:
        plot_times(args.plot, {"project": (total["t"], total["ok"]), "mplib": (total["mt"], total["mok"])}, valid_all,
                   " + ".join(d.name for d in args.dirs))
        print(f"plot: {args.plot}")
    tmp.cleanup()


def plot_times(path: Path, runs: dict[str, tuple[list[float], list[bool]]], valid: int, families: str) -> None:
    """Each planner's solved problems' times [ms], sorted (a planner that did not run is left out),
    on a log scale, with VAMP's published median."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=120)
    for label, (times, ok) in runs.items():
        t = np.sort(1e3 * np.asarray(times)[np.asarray(ok, bool)]) if times else np.array([])
        if len(t):
            ax.plot(np.arange(1, len(t) + 1), t, label=f"{label}: {len(t)}/{valid} solved, median {np.median(t):.1f} ms")
    ax.axhline(0.099, color="grey", linestyle="--", label="VAMP's published median (another CPU)")
    ax.set_yscale("log")
    ax.set_xlabel("problems solved, fastest first")
    ax.set_ylabel("plan + time + re-check [ms]")
    ax.set_title(f"MotionBenchMaker: {families}", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    main()
