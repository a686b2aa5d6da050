"""How often dynamic selection reads the hand wrongly in closed loop: learned episodes of each
checkpoint on the same seeds, every decision's selection (held: the grasp not selected) against
the simulator's hand, by the fingers' state, with each checkpoint's error rates against the
first one's (the baseline) from the same run.

    python benchmarks/selection_probe.py checkpoints/coa_cleantrash checkpoints/other [--seeds 1002 1011]

The hand holds something when its fingers are between GRASP_MIN_WIDTH (4 mm) and half open with
a wad's centre within the planner's HOLD_TOLERANCE (5 cm) of the TCP and off the table (its
centre 3 cm above the table: the labels call a wad held from the lift, not while the fingers
close on it). Fingers: shut (under 4 mm apart), part-closed, or open (wider than 75 mm). Each decision is judged on the state in which
it was taken (its first control step). Episodes run as `run --mode learned` runs them, with the
checkpoint's kept decoding and the task's time limit.
"""

from __future__ import annotations

import argparse
import collections
from pathlib import Path

import numpy as np
from tqdm import tqdm

from coa_hybrid.policy.loading import load_policy
from coa_hybrid.constants import GRASP_MIN_WIDTH, GRIPPER_WIDTH_MAX
from coa_hybrid.sim.env import Environment
from coa_hybrid.agents.planner.expert import HOLD_TOLERANCE
from coa_hybrid.evaluation.runner import RunConfig, environment_info, run_episode
from coa_hybrid.sim.scene import TABLE_TOP_Z
from coa_hybrid.tasks import make_task
from robots.pinocchio_panda import load_pinocchio_panda

OPEN_WIDTH = 0.075  # [m]: fingers this far apart are open (fully open: GRIPPER_WIDTH_MAX)
LIFTED = 0.03  # [m]: a wad whose centre is this far above the table is off it


def hand_holds(env: Environment, width: float) -> bool:
    """Whether the hand, its fingers `width` [m] apart, holds a wad (the module's docstring)."""
    if not GRASP_MIN_WIDTH < width < 0.5 * GRIPPER_WIDTH_MAX:
        return False
    tcp = env.tcp_pose()[:3, 3]
    return any(np.linalg.norm(p - tcp) < HOLD_TOLERANCE and p[2] > TABLE_TOP_Z + LIFTED
               for p in map(env.object_position, env.task.manipulands(env.layout)))


def fingers_state(width: float) -> str:
    return "shut" if width < GRASP_MIN_WIDTH else "open" if width > OPEN_WIDTH else "part-closed"


class DecisionProbe:
    """An episode observer: at each decision's first control step, the hand as the simulator has it."""

    def __init__(self, env: Environment):
        self.env, self.states, self._seen = env, [], 0

    def on_step(self, agent) -> None:
        if agent.log.decisions > self._seen:
            self._seen = agent.log.decisions
            width = self.env.observe().gripper_width
            self.states.append((hand_holds(self.env, width), fingers_state(width)))

    def finish(self, report: dict) -> None:
        pass


def probe(checkpoint: Path, seeds: list[int]) -> tuple[collections.Counter, int]:
    """Counts of (truth, fingers, selection says held) over every decision, and the successes."""
    policy, panda, info = load_policy(checkpoint), load_pinocchio_panda(), environment_info()
    env = Environment(make_task("CleanTrash", obstacles=True))
    counts, wins = collections.Counter(), 0
    for seed in tqdm(seeds, desc=str(checkpoint), leave=False):
        probes = []

        def make(e: Environment) -> DecisionProbe:
            probes.append(DecisionProbe(e))
            return probes[-1]

        cfg = RunConfig(task="CleanTrash", obstacles=True, mode="learned", seed=seed, checkpoint=checkpoint)
        report = run_episode(env, seed, cfg, panda=panda, sha="probe", env_info=info, observers=[make], policy=policy)
        wins += bool(report["outcome"]["success"])
        said = [a["select"] is not None and not a["select"][1] for a in report["affordances"]]
        for (holds, fingers), says in zip(probes[0].states, said):
            counts[("holds" if holds else "empty", fingers, says)] += 1
    return counts, wins


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", type=Path, nargs="+", help="the first is the baseline")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1002, 1011, 1044, 1046])
    args = ap.parse_args()
    results = {c: probe(c, args.seeds) for c in args.checkpoints}
    rows = [("empty", f, True) for f in ("open", "part-closed", "shut")] + [("holds", "part-closed", False)]
    base = results[args.checkpoints[0]][0]
    print(f"seeds {' '.join(map(str, args.seeds))}; decisions where the selection reads the hand wrongly")
    print("| checkpoint | successes | " + " | ".join(f"{t} hand, fingers {f}, read as "
                                                  f"{'held' if s else 'empty'}" for t, f, s in rows) + " |")
    print("|---" * (2 + len(rows)) + "|")
    for c, (counts, wins) in results.items():
        cells = []
        for t, f, s in rows:
            n = counts[(t, f, s)] + counts[(t, f, not s)]
            rate = counts[(t, f, s)] / n if n else float("nan")
            nb = base[(t, f, s)] + base[(t, f, not s)]
            b = base[(t, f, s)] / nb if nb else float("nan")
            ratio = f", {rate / b:.2f}x" if n and nb and b > 0 else ""
            cells.append(f"{counts[(t, f, s)]}/{n} ({100 * rate:.0f}%{ratio})" if n else "-")
        print(f"| {c} | {wins}/{len(args.seeds)} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
