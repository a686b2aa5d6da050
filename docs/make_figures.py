"""Regenerate the README figures: `python docs/make_figures.py` (writes docs/images/*.png)."""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import numpy as np

from coa_hybrid.env import Environment
from coa_hybrid.expert import PlannerExpert
from coa_hybrid.report import SafetyReport
from coa_hybrid.tasks import make_task
from coa_hybrid.video import RolloutRecorder

OUT = Path(__file__).resolve().parent / "images"


def main(seed: int = 2) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    env = Environment(make_task("CleanTrash", obstacles=True))
    env.reset(seed)
    rec = RolloutRecorder(env, width=480, height=360, fps=10, label=f"CleanTrash planner seed {seed}")
    expert = PlannerExpert(env, SafetyReport(run={}))
    expert.on_step = lambda: rec.capture(expert.preview_tcp, expert.preview_points)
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


def affordance_figure(seed: int) -> None:
    """One frame per affordance type (and the whole chain) from a labelled live rollout."""
    from coa_hybrid.chain_text import parse
    from coa_hybrid.overlay import caption, draw_chain
    from coa_hybrid.show import record_live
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
