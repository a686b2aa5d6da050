"""How closely the TCP action space's IK keeps the arm's redundancy where the expert had it: the
demos replayed kinematically through `action_space.encode_targets` and `decode`, for each rest
posture of the IK's null-space pull, against the demos' mean posture measured in the same run.

    python benchmarks/replay_redundancy.py data/cleantrash.h5 [more.h5 ...] [--demos 25] [--checkpoint DIR]

The baseline is the rest posture the agent used before: the mean joints of a checkpoint's
training demos (its normalizer's, with --checkpoint), else of the replayed demos.

Each demo is replayed from its first joints: every decision (4 actions, as the agent executes
them) encodes the expert's next targets about the replayed joints and decodes them back by IK,
and the replay goes on from where that left the arm, not from the expert's joints, so a
redundancy the IK chooses differently adds up as it would in a closed loop. Printed: how far
the replayed elbow and forearm (the origins of `panda_link4` to `panda_link6`, the worst of
the three) are from the expert's at each step: the median over the steps and the median over
the demos of each demo's worst, the latter's ratio to the baseline's, split between the demos
that keep the expert's home branch (the base within 1 rad of home, where its IK seeds first)
and those where it swung the elbow over (base turned further, joint 3 against it: the
expert's way around the pot when the home branch collides). The TCP itself is reached either
way (the largest TCP position error is printed); what differs is where the links the pot is
touched by go.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from coa_hybrid.policy import action_space
from coa_hybrid.data.store import demo_names

LINKS = ("panda_link4", "panda_link5", "panda_link6")
EXECUTE = 4  # actions of a chunk executed a decision (Decoding.execute's default)


def link_positions(q: np.ndarray) -> np.ndarray:
    """(3, 3) world positions of LINKS at the joints q (>= 7,)."""
    return np.array([action_space.arm().fk(q[:7], n).translation for n in LINKS])


def mm(v: float) -> str:
    """A length [m] in millimetres, "-" for a branch without demos (nan)."""
    return "-" if np.isnan(v) else f"{1000 * v:.1f} mm"


def ratio(v: float, b: float) -> str:
    return "-" if np.isnan(v) else f"{v / b:.2f}x"


def replay(actions: np.ndarray, q0: np.ndarray, rest: np.ndarray | None) -> tuple[np.ndarray, float]:
    """Each step's worst link deviation from the expert's [m] (T,), and the largest TCP position
    error the IK left [m] (`action_space.replay`)."""
    got, _ = action_space.replay(actions, q0, rest, execute=EXECUTE)
    dev = np.array([np.linalg.norm(link_positions(a) - link_positions(b), axis=1).max() for a, b in zip(got, actions)])
    gap = action_space.tcp_poses(got)[0] - action_space.tcp_poses(actions)[0]
    return dev, float(np.abs(gap).max())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path, nargs="+")
    ap.add_argument("--demos", type=int, default=25, help="demos replayed per file (default 25)")
    ap.add_argument("--checkpoint", type=Path, default=None, help="take the baseline's mean joints from its normalizer")
    args = ap.parse_args()
    demos = []
    for path in args.data:
        with h5py.File(path, "r") as f:
            for name in demo_names(f)[: args.demos]:
                g = f["data"][name]
                demos.append((g["actions"][()], g["obs"]["proprio"][()]))
    if args.checkpoint is not None:
        from coa_hybrid.policy.loading import load_policy

        mean = np.asarray(load_policy(args.checkpoint).normalizer.proprio_mean[:7], float)
    else:
        mean = np.concatenate([p[:, :7] for _, p in demos]).mean(0)
    rests = {"demos' mean posture (baseline)": mean, "no pull": None, "action_space.REST": action_space.REST}
    print(f"demos from {', '.join(map(str, args.data))}; {EXECUTE} actions a decision")
    swung = [not action_space.on_home_branch(p) for _, p in demos]
    print(f"{len(demos)} demos: {len(demos) - sum(swung)} on the home branch, {sum(swung)} swung over")
    rows = {}
    for label, rest in rests.items():
        med, worst, tcp = {False: [], True: []}, {False: [], True: []}, 0.0
        for (actions, proprio), sw in zip(tqdm(demos, desc=label, leave=False), swung):
            d, e = replay(actions, proprio[0], rest)
            med[sw].append(np.median(d))
            worst[sw].append(d.max())
            tcp = max(tcp, e)
        parts = (med[False], worst[False], med[True], worst[True])
        rows[label] = [np.median(v) if v else float("nan") for v in parts] + [tcp]
    base = rows["demos' mean posture (baseline)"]
    print("| rest posture | home branch: median | worst (median) | ratio "
          "| swung over: median | worst (median) | ratio | largest TCP error |")
    print("|---|---|---|---|---|---|---|---|")
    for label, (m0, w0, m1, w1, tcp) in rows.items():
        print(f"| {label} | {mm(m0)} | {mm(w0)} | {ratio(w0, base[1])} | {mm(m1)} | {mm(w1)} | {ratio(w1, base[3])} "
              f"| {1000 * tcp:.2f} mm |")


if __name__ == "__main__":
    main()
