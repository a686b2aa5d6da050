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
    print(f"wrote {OUT / 'rollout.png'} and {OUT / 'cameras.png'}")


if __name__ == "__main__":
    main()
