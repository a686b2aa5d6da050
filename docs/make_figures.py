"""Regenerate the README figures: `python docs/make_figures.py` (writes docs/images/*.png)."""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import numpy as np

from coa_hybrid.policy.loading import BUNDLED_CHECKPOINT
from coa_hybrid.sim.cell import Cell
from coa_hybrid.sim.env import Environment
from coa_hybrid.agents.planner.expert import PlannerExpert
from coa_hybrid.report import SafetyReport
from coa_hybrid.tasks import make_task
from coa_hybrid.evaluation.video import RolloutRecorder

OUT = Path(__file__).resolve().parent / "images"


def main(seed: int = 2) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    env = Environment(make_task("CleanTrash", obstacles=True))
    env.reset(seed)
    rec = RolloutRecorder(env, width=480, height=360, fps=10, label=f"CleanTrash planner seed {seed}")
    expert = PlannerExpert(env, SafetyReport(run={}))
    expert.actuator.on_step = lambda: rec.capture(expert.preview_tcp, expert.preview_points)
    expert.run()
    frames = rec.frames
    picks = [frames[int(f * (len(frames) - 1))] for f in (0.08, 0.2, 0.33, 0.45)]
    grid = np.vstack([np.hstack(picks[:2]), np.hstack(picks[2:])])
    imageio.imwrite(OUT / "rollout.png", grid)
    env.reset(seed)
    views = [env.render(c, width=320, height=240, shadows=True).rgb for c in ("front", "side", "wrist", "overview")]
    imageio.imwrite(OUT / "cameras.png", np.hstack(views))
    env.close()
    affordance_figure(seed)
    print(f"wrote {OUT / 'rollout.png'}, {OUT / 'cameras.png'} and {OUT / 'affordances.png'}")
    if (BUNDLED_CHECKPOINT / "model.safetensors").exists():
        verified_figure(seed)
        learned_figure((1000, 1001, 1002, 1003))
        print(f"wrote {OUT / 'verified.png'} and {OUT / 'learned.png'}")


def learned_figure(seeds: tuple[int, ...]) -> None:
    """The bundled policy's first predicted chain on layouts no demonstration was recorded on,
    drawn on its front camera (learned mode: as predicted)."""
    from coa_hybrid.agents.learned import PolicyAgent
    from coa_hybrid.policy.loading import load_policy

    lp = load_policy(BUNDLED_CHECKPOINT)
    env = Environment(make_task("CleanTrash", obstacles=True))
    shots = []
    for seed in seeds:
        env.reset(seed)
        agent = PolicyAgent(Cell(env, env.success), SafetyReport(run={}), lp, instruction=env.instruction, label="trash",
                            time_limit=0.1)
        rec = RolloutRecorder(env, camera="front", width=384, height=384, fps=5, label=f"seed {seed}")
        agent.actuator.on_step = lambda: rec.on_step(agent)
        agent.run()
        shots.append(rec.frames[0])
    env.close()
    imageio.imwrite(OUT / "learned.png", np.vstack([np.hstack(shots[:2]), np.hstack(shots[2:])]))


def verified_figure(seed: int, decisions: tuple[int, ...] = (1, 3)) -> None:
    """Learned (left, thin, second palette) and verified (right) chains of the bundled policy at
    two decisions of a verified rollout, on the policy's front camera."""
    from coa_hybrid.policy.loading import load_policy
    from coa_hybrid.agents.verified import VerifiedAgent
    from robots.pinocchio_panda import load_pinocchio_panda

    env = Environment(make_task("CleanTrash", obstacles=True))
    env.reset(seed)
    lp = load_policy(BUNDLED_CHECKPOINT)
    agent = VerifiedAgent(env, SafetyReport(run={}), lp, panda=load_pinocchio_panda(), instruction=env.instruction,
                          time_limit=0.4 * (max(decisions) + 1))
    rec = RolloutRecorder(env, camera="front", width=384, height=384, fps=5, label=f"seed {seed}")
    shots: dict[int, np.ndarray] = {}

    def on_step() -> None:
        n = len(rec.frames)
        rec.on_step(agent)
        if len(rec.frames) > n and agent.log.decisions in decisions and agent.log.decisions not in shots:
            shots[agent.log.decisions] = rec.frames[-1]

    agent.actuator.on_step = on_step
    agent.run()
    env.close()
    imageio.imwrite(OUT / "verified.png", np.vstack([shots[d] for d in decisions if d in shots]))


def affordance_figure(seed: int) -> None:
    """One frame per affordance type (and the whole chain) from a labelled live rollout."""
    from coa_hybrid.affordances.text import parse
    from coa_hybrid.affordances.overlay import caption, draw_chain
    from coa_hybrid.data.show import record_live
    import cv2

    rgb, texts, camera = record_live("CleanTrash", True, seed)
    picks = {"object": 0, "grasp": 0, "spatial": 0, "movement": 0, "chain": 0}
    holding = next(i for i, t in enumerate(texts) if not t.startswith("object"))
    picks["movement"] = picks["spatial"] = holding + 5
    panels = []
    for kind, i in picks.items():
        big = cv2.resize(rgb[i], (384, 384), interpolation=cv2.INTER_NEAREST)
        chain = parse(texts[i], camera=camera).chain.scaled(3)
        draw_chain(big, chain, kinds=("object", "grasp", "spatial", "movement") if kind == "chain" else (kind,))
        caption(big, kind if kind != "chain" else "the chain at step 0")
        panels.append(big)
    imageio.imwrite(OUT / "affordances.png", np.hstack(panels))


if __name__ == "__main__":
    main()
