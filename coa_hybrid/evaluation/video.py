"""Rollout videos: the overview camera every few control steps, with the overlays drawn in."""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import numpy as np

from coa_hybrid.sim.env import Environment
from coa_hybrid.affordances.types import AffordanceChain
from coa_hybrid.affordances.overlay import ALT_COLOURS, caption, draw_chain, draw_world


class RolloutRecorder:
    """An episode observer: `on_step(expert)` after every control step captures a frame (every
    few steps) with the expert's planned movement and points; `finish()` writes the mp4 (H.264)
    to `path` when one is given."""

    def __init__(self, env: Environment, *, camera: str = "overview", width: int = 512, height: int = 384,
                 fps: int = 25, label: str = "", path: Path | None = None):
        self.path = path
        self.env, self.camera, self.width, self.height = env, camera, width, height
        self.every = max(1, int(round(1.0 / (fps * env.config.control_dt))))
        self.fps = fps
        self.label = label
        self.frames: list[np.ndarray] = []

    def capture(self, movement: np.ndarray | None = None, points: dict[str, np.ndarray] | None = None,
                chain: AffordanceChain | None = None, chain_width: int | None = None,
                learned: AffordanceChain | None = None) -> None:
        """Render a frame (every `every`-th step) with the movement (N, 3) and points drawn in, and
        a chain in this camera's pixels at `chain_width` px wide (rescaled to the video). With
        `learned` (verified mode), two panels side by side: the learned chain (thin, second
        palette) on the left, the verified chain on the right."""
        if self.env.monitor.steps % self.every:
            return
        frame = self.env.render(self.camera, width=self.width, height=self.height, shadows=True)
        img = frame.rgb.copy()
        draw_world(img, frame.K, frame.T_world_cam, movement=movement, points=points)
        left = img.copy() if learned is not None else None
        f = self.width / chain_width if chain_width else 1.0
        if chain is not None and chain.camera == self.camera and chain_width:
            draw_chain(img, chain.scaled(f))
        caption(img, f"{self.label}  t={self.env.t:5.2f}s" + ("  verified" if left is not None else ""))
        if left is not None:
            if learned.camera == self.camera and chain_width:
                draw_chain(left, learned.scaled(f), colours=ALT_COLOURS, thin=True)
            caption(left, f"{self.label}  t={self.env.t:5.2f}s  learned")
            img = np.hstack([left, img])
        self.frames.append(img)

    def on_step(self, actor) -> None:
        """actor: the planner expert (planned movement, points), the policy agent (its chain) or
        the verified agent (learned and verified chains)."""
        self.capture(actor.preview_tcp, actor.preview_points, actor.last_chain, actor.chain_width,
                     actor.last_learned_chain)

    def finish(self, report=None) -> None:
        if self.path is not None:
            self.save(self.path)

    def save(self, path: Path) -> None:
        if not self.frames:
            return
        with imageio.get_writer(str(path), fps=self.fps, codec="libx264", quality=7, macro_block_size=16,
                                ffmpeg_log_level="error") as w:
            for f in self.frames:
                w.append_data(f)
