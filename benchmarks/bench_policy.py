"""Policy steps per second on the CPU: the full CoA model with dynamic affordance selection on
and off, measured in the same run on the same weights (a checkpoint, or freshly initialised).

    python benchmarks/bench_policy.py [--checkpoint checkpoints/coa_cleantrash] [--steps 30]

A policy step is one decision: render the policy's cameras, predict the chain and an action
chunk (DDIM), draw the chain for the visual branch. Decoded as the checkpoint keeps it
(`coa-hybrid checkpoint`); where that is not the default, the default decoding (one chunk a
decision) is measured too, with selection on, for the cost of the samples, and the bundle's
former decoding (16 samples, 10 DDIM steps) for the ratio against it; and the kept decoding on
torch's own modules (`CoAPolicy.compiled_inference = False`: the U-Net's torch modules, torch's
fused attention path), the decision as it ran until 2026-12-24. Aim: 50 ms a decision.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import torch

from coa_hybrid.agents.learned import LoadedPolicy, PolicyAgent
from coa_hybrid.policy.loading import load_policy, INFERENCE_THREADS
from coa_hybrid.policy.decoding import Decoding
from coa_hybrid.sim.cell import Cell
from coa_hybrid.sim.env import Environment
from coa_hybrid.report import SafetyReport
from coa_hybrid.tasks import make_task
from coa_hybrid.training.stages import task_vocabulary
from coa_hybrid.data.windows import Normalizer
from models.config import PolicyConfig
from models.policy import CoAPolicy
from models.tokenizer import Tokenizer


#: the bundled checkpoint's decoding until 2026-12-24 (16 samples in range, 10 DDIM steps), for the ratio;
#: a distilled head run at 10 steps takes the time its teacher took
FORMER = Decoding(samples=16, in_range=True, ddim_steps=10)
#: decisions made before each measurement starts
WARM_UP = 3


def fresh_policy() -> LoadedPolicy:
    torch.set_num_threads(INFERENCE_THREADS)
    cfg = PolicyConfig(vocab=task_vocabulary([]))
    zeros, ones = np.zeros(16), np.ones(16)
    norm = Normalizer(np.r_[-np.ones(7), 0.0], np.r_[np.ones(7), 0.08], zeros, ones)
    return LoadedPolicy(CoAPolicy(cfg).eval(), norm, Tokenizer(cfg.vocab, cfg.max_text_len), ("front", "wrist"),
                        "front", (128, 128), 5, Path("fresh"), "")


def with_selection(lp: LoadedPolicy, on: bool) -> LoadedPolicy:
    cfg = dataclasses.replace(lp.policy.cfg, dynamic_selection=on)
    p = CoAPolicy(cfg).eval()
    p.load_state_dict(lp.policy.state_dict())
    return dataclasses.replace(lp, policy=p)


def frames_ahead(env: Environment, lp: LoadedPolicy, decoding: Decoding, steps: int) -> tuple[float, float]:
    """Median decision times [ms] with `PolicyAgent.render_ahead` on and off, in alternating blocks
    of episodes from the same start, each chunk sent (the views change as in an episode)."""
    times: dict[bool, list[float]] = {True: [], False: []}
    kept = PolicyAgent.render_ahead
    try:
        for block in range(2 * max(1, steps // 10)):
            for ahead in ((True, False) if block % 2 else (False, True)):
                PolicyAgent.render_ahead = ahead
                env.reset(0)
                agent = PolicyAgent(Cell(env, env.success), SafetyReport(run={}), lp, instruction="clean the table",
                                    label="trash", time_limit=90.0, decoding=decoding)
                for i in range(WARM_UP + 10):
                    t = time.perf_counter()
                    acts = agent.decide().actions
                    if i >= WARM_UP:
                        times[ahead].append(time.perf_counter() - t)
                    agent.send_chunk(acts)
    finally:
        PolicyAgent.render_ahead = kept
    return 1e3 * float(np.median(times[True])), 1e3 * float(np.median(times[False]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--steps", type=int, default=30)
    args = ap.parse_args()
    torch.manual_seed(0)
    lp = load_policy(args.checkpoint) if args.checkpoint else fresh_policy()
    env = Environment(make_task("CleanTrash", obstacles=True))
    env.reset(0)
    print(f"policy: {args.checkpoint or 'freshly initialised'}, {sum(p.numel() for p in lp.policy.parameters()) / 1e6:.2f} M "
          f"parameters, {lp.policy.cfg.inference_steps} DDIM steps, torch threads {torch.get_num_threads()}")
    decoding = lp.decoding or Decoding()

    def rate(on: bool, dec: Decoding, compiled: bool = True) -> float:
        env.reset(0)
        policy = with_selection(lp, on)
        policy.policy.compiled_inference = compiled
        # tracking follows the selection: without selection there is nothing to let go of, so it is off
        agent = PolicyAgent(Cell(env, env.success), SafetyReport(run={}), policy,
                            instruction="clean the table", label="trash", time_limit=90.0,
                            decoding=dec if on else dataclasses.replace(dec, track=0))
        for _ in range(WARM_UP):  # the first decisions of a fresh agent and cell pay one-off costs
            agent.decide()
        t = time.perf_counter()
        for _ in range(args.steps):
            agent.decide()
        return args.steps / (time.perf_counter() - t)

    steps = decoding.ddim_steps or lp.policy.cfg.inference_steps
    print(f"decoding: {decoding.samples} sample(s) a decision{', in range' if decoding.in_range else ''}"
          f"{f', track {decoding.track}' if decoding.track else ''}, {steps} DDIM steps a chunk")
    rates = {}
    for on in (True, False):
        rates[on] = rate(on, decoding)
        print(f"dynamic selection {'on ' if on else 'off'}: {rates[on]:6.1f} policy steps/s "
              f"({1e3 / rates[on]:.1f} ms a decision{'; aim <= 50 ms, 20 Hz' if on else ''})")
    print(f"on/off ratio: {rates[True] / rates[False]:.2f}x (the paper: 6 Hz vs 1 Hz on an RTX 3090, "
          "from decoding fewer autoregressive tokens)")
    ahead, one_by_one = frames_ahead(env, lp, decoding, args.steps)
    print(f"the cameras' frames rasterized side by side and the depth while the policy computes: {ahead:.1f} ms "
          f"a decision; one after the other (the decision until 2026-12-24): {one_by_one:.1f} ms; ahead/one by one "
          f"time {ahead / one_by_one:.2f} (medians, interleaved, the arm moving)")
    torch_only = rate(True, decoding, compiled=False)
    print(f"the same on torch's modules (no compiled U-Net, fused attention; the decision until 2026-12-24): "
          f"{torch_only:6.1f} policy steps/s ({1e3 / torch_only:.1f} ms); compiled/torch time "
          f"{torch_only / rates[True]:.2f}")
    if decoding != Decoding():
        one = rate(True, Decoding())
        print(f"one chunk a decision, selection on: {one:6.1f} policy steps/s; the kept decoding runs at "
              f"{rates[True] / one:.2f}x that rate")
    if dataclasses.replace(decoding, ddim_steps=steps) != FORMER:  # 0 steps: the checkpoint's own
        former = rate(True, FORMER)
        print(f"the bundle's decoding until 2026-12-24 (16 samples in range, 10 DDIM steps), "
              f"selection on: {former:6.1f} policy steps/s ({1e3 / former:.1f} ms); the kept decoding runs at "
              f"{rates[True] / former:.2f}x that rate")
    env.close()


if __name__ == "__main__":
    main()
