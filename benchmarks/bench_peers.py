"""The project's planner against mplib 0.2.1 (ManiSkill's: C++ OMPL + FCL, its own TOPP-RA) on
the same robot geometry and scenes, query by query in one run (`make bench-peers`).

The Panda for mplib is written from the project's own model: the capsule URDF's links (each
capsule a cylinder and two spheres: the same volume), the mesh URDF's box fingers, the same SRDF
pairs, the fingers at 0.04 m. The scenes are CleanTrash with the flower pot (seeds 0..S-1), each
obstacle grown by the project's 1 cm transit margin for mplib (it keeps none), the table allowed
against the base links as the project allows it. The queries are collision-free for both:
configurations over the table from IK of random top-down poses. For each, in alternating order:

- project: what the planner expert does before a segment moves (`planners.moveit.plan_problem`
  with the expert's planner settings): the straight joint line when the dense check finds it free
  (timed by Ruckig on the line), else `plan_in_world` (the expert's OMPL RRTConnect with batched
  motion checks, or with `--planner BatchRRTConnect` RRT-Connect compiled on them), TOPP-RA timing
  at 50 Hz (exact straight segments where the spline strays), the dense 0.005 rad re-check and
  the Franka limits (the joint inset included; not the clearance `coa-hybrid plan` reports);
- mplib: its OMPL (`planner.plan`) and `plan_qpos` (OMPL + its TOPP-RA at 50 Hz), both
  RRTConnect with OMPL's own range, as the project's (`plan_qpos` alone would use 0.1 rad), and
  the project's 10 s cap.

Both timed trajectories are then re-checked by the project's exact checker at 0.005 rad with no
margin: a trajectory inside an obstacle is unsafe, whoever planned it. mplib runs in its own
environment (`.venv-peers`: it pins numpy 1.26); `make bench-peers` sets it up.

    python benchmarks/bench_peers.py [--seeds 4] [--pairs 25] [--planner RRTConnect|BatchRRTConnect]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from coa_hybrid.sim.env import Environment
from coa_hybrid.sim.scene import TABLE, mirror_shapes
from coa_hybrid.tasks import make_task
from planners.collision import BASE_LINKS, TRANSIT_CLEARANCE, CollisionQuery, CollisionWorld
from planners.ik import IKProblem, solve_ik
from planners.moveit import MotionRequest, plan_problem
from planners.ompl_planner import COMPILED, PlannerConfig
from planners.path import check_path, path_length
from planners.poses import top_down_pose
from planners.shapes import Shape
from robots.description import PANDA
from robots.limits import HOME_Q
from robots.pinocchio_panda import load_pinocchio_panda

ROOT = Path(__file__).resolve().parents[1]
PEERS_PYTHON = ROOT / ".venv-peers" / "bin" / "python"
WORKER = Path(__file__).resolve().parent / "peers" / "mplib_worker.py"
DT = 0.02  # the control period the trajectories are timed at [s]
FINGERS = 0.04  # each finger [m], as in the project's model


def _without_visuals(urdf: ET.ElementTree) -> ET.ElementTree:
    for link in urdf.getroot().iter("link"):
        for v in link.findall("visual"):
            link.remove(v)
    return urdf


def panda_urdf(out: Path, geometry: str = "capsule") -> Path:
    """The project's collision model of the Panda as one URDF without visuals: "capsule" is the
    capsule URDF's links and the mesh URDF's finger boxes (primitives only), "mesh" the mesh URDF's
    link meshes (their files by a path relative to `out`, as mplib reads them) and finger boxes."""
    if geometry == "mesh":
        urdf = _without_visuals(ET.parse(PANDA.urdf_path))
        for m in urdf.getroot().iter("mesh"):
            m.set("filename", os.path.relpath(PANDA.collision_mesh_dir / Path(m.get("filename")).name, out.parent))
        urdf.write(out)
        return out
    caps = _without_visuals(ET.parse(PANDA.capsule_urdf_path))
    mesh = ET.parse(PANDA.urdf_path)
    fingers = {link.get("name"): link.findall("collision") for link in mesh.getroot().iter("link")
               if link.get("name") in ("panda_leftfinger", "panda_rightfinger")}
    for link in caps.getroot().iter("link"):
        if link.get("name") in fingers:
            for c in link.findall("collision"):
                link.remove(c)
            for c in fingers[link.get("name")]:
                link.append(c)
    for c in caps.getroot().iter("collision"):
        if c.find("geometry/mesh") is not None:
            raise SystemExit(f"the peers' Panda must be primitives only; a mesh collision is left in {c}")
    caps.write(out)
    return out


class Peer:
    """The mplib worker process."""

    def __init__(self, urdf: Path):
        if not PEERS_PYTHON.exists():
            raise SystemExit(f"no {PEERS_PYTHON}: run `make bench-peers` (it installs mplib 0.2.1 there)")
        self.proc = subprocess.Popen([str(PEERS_PYTHON), str(WORKER)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True, bufsize=1)
        joints = self.ask(op="robot", urdf=str(urdf), srdf=str(PANDA.srdf_path))["joints"]
        if joints[:7] != [f"panda_joint{i}" for i in range(1, 8)]:
            raise SystemExit(f"mplib reads the joints as {joints}")

    def ask(self, **msg) -> dict:
        self.proc.stdin.write(json.dumps(msg) + "\n")
        line = self.proc.stdout.readline()
        if not line:
            raise SystemExit("the mplib worker stopped (see its error above)")
        return json.loads(line)

    def scene(self, shapes: list[Shape], grow: float, allowed: list[tuple[str, str]]) -> None:
        """The obstacles, each grown by `grow` [m], and the pairs (robot link, obstacle name) allowed."""
        obstacles = [{"name": s.name, "kind": s.kind, "size": [v + grow for v in s.size],
                      "pose": s.T_world_shape.tolist()} for s in shapes]
        self.ask(op="scene", obstacles=obstacles, allowed=[list(p) for p in allowed])

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=30)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=4, help="CleanTrash layouts (seeds 0..S-1)")
    ap.add_argument("--pairs", type=int, default=25, help="queries a layout")
    ap.add_argument("--planner", choices=("RRTConnect", COMPILED), default="RRTConnect",
                    help="the project's planner: the expert's (OMPL's RRTConnect) or RRT-Connect compiled")
    args = ap.parse_args()
    panda = load_pinocchio_panda()
    env = Environment(make_task("CleanTrash", obstacles=True))
    query, touching = CollisionQuery(margin=TRANSIT_CLEARANCE), CollisionQuery(margin=0.0)
    rows: dict[str, dict[str, list]] = {k: {"ok": [], "t": [], "len": [], "unsafe": []} for k in
                                         ("project", "mplib")}
    mplib_ompl, ratios, invalid_for_mplib, straight = [], [], 0, []
    with tempfile.TemporaryDirectory() as tmp:
        peer = Peer(panda_urdf(Path(tmp) / "panda_primitives.urdf"))
        for seed in range(args.seeds):
            env.reset(seed)
            shapes = mirror_shapes(env.model, env.data)
            world = CollisionWorld(panda, support=TABLE)
            world.set_obstacles(shapes)
            peer.scene(shapes, TRANSIT_CLEARANCE, [(link, TABLE) for link in BASE_LINKS])
            rng = np.random.default_rng(seed)

            def valid_q() -> np.ndarray:
                nonlocal invalid_for_mplib
                while True:
                    T = top_down_pose(np.array([rng.uniform(0.3, 0.65), rng.uniform(-0.35, 0.35),
                                                rng.uniform(0.08, 0.35)]), rng.uniform(-np.pi, np.pi))
                    r = solve_ik(panda, IKProblem(T, HOME_Q))
                    if r.ok and world.is_valid(r.q, query):
                        if peer.ask(op="valid", q=r.q.tolist(), fingers=FINGERS)["valid"]:
                            return r.q
                        invalid_for_mplib += 1

            for i in range(args.pairs):
                a, b = valid_q(), valid_q()
                k = seed * args.pairs + i

                def ours():
                    res = plan_problem(world, query, MotionRequest(f"query{k}", a, b, FINGERS, "panda_arm"), dt=DT,
                                       seed=k, config=PlannerConfig(args.planner), clearance=False)
                    if res.how == "straight joint line":
                        straight.append(k)
                    return res.ok, res.total_s, None if res.trajectory is None else res.trajectory.q

                def theirs():
                    r = peer.ask(op="plan", start=a.tolist(), goal=b.tolist(), seed=k, dt=DT, fingers=FINGERS)
                    mplib_ompl.append(r["plan_s"])
                    return r["status"] == "exact", r["total_s"], None if r["positions"] is None else \
                        np.asarray(r["positions"])[:, :7]

                runs = (ours, theirs) if k % 2 == 0 else (theirs, ours)
                got = {fn.__name__: fn() for fn in runs}
                for name, key in (("ours", "project"), ("theirs", "mplib")):
                    ok, t, q = got[name]
                    rows[key]["ok"].append(ok)
                    rows[key]["t"].append(t)
                    rows[key]["len"].append(path_length(q) if q is not None else np.nan)
                    rows[key]["unsafe"].append(q is not None and not check_path(world, q, touching,
                                                                                 clearance_every=0).ok)
                ratios.append(got["ours"][1] / got["theirs"][1])
                print(f"\rqueries {k + 1}/{args.seeds * args.pairs}", end="", file=sys.stderr, flush=True)
        peer.close()
    print(file=sys.stderr)
    n = args.seeds * args.pairs
    print(f"CleanTrash + pot, seeds 0-{args.seeds - 1}, the project's planner {args.planner}, {n} queries "
          f"collision-free for both ({invalid_for_mplib} configurations valid for the project only were drawn again); "
          "2-core CPU, one run")
    blocked = np.setdiff1d(np.arange(n), straight)
    for which, idx in ((f"all {n} queries", np.arange(n)),
                       (f"the {len(blocked)} whose straight joint line is blocked", blocked)):
        if not len(idx):
            continue
        print(f"{which}:")
        print(f"  {'':34s} {'success':>9s} {'median':>9s} {'p95':>9s} {'path [rad]':>11s} {'inside an obstacle':>19s}")
        for key, what in (("project", "project (plan + timing + re-check)"), ("mplib", "mplib plan_qpos (plan + TOPP-RA)")):
            r = {f: np.asarray(v)[idx] for f, v in rows[key].items()}
            t = r["t"] * 1e3
            print(f"  {what:34s} {r['ok'].sum():>4d}/{len(idx):<4d} {np.median(t):7.1f}ms {np.percentile(t, 95):7.1f}ms "
                  f"{np.nanmedian(r['len']):11.2f} {r['unsafe'].sum():>13d}/{len(idx)}")
        t = np.asarray(mplib_ompl)[idx] * 1e3
        print(f"  {'mplib OMPL only':34s} {'':9s} {np.median(t):7.1f}ms {np.percentile(t, 95):7.1f}ms")
        print(f"  project/mplib: {np.median(np.asarray(ratios)[idx]):.2f} (median of per-query ratios, planning + timing)")
    env.close()


if __name__ == "__main__":
    main()
