"""`coa-hybrid show`: the affordance chain drawn on the frames of a dataset demo or a live rollout."""

from __future__ import annotations

from pathlib import Path

import cv2
import imageio.v2 as imageio
import numpy as np

from coa_hybrid.affordances.text import parse
from coa_hybrid.data.store import demo_names, open_dataset
from coa_hybrid.errors import UserInputError
from coa_hybrid.affordances.overlay import caption, draw_chain


def overlay_frames(rgb: np.ndarray, texts: list[str], *, scale: int = 3, camera: str = "front") -> list[np.ndarray]:
    """Each frame (T, H, W, 3) upscaled `scale` times with its chain text parsed and drawn."""
    out = []
    for i, (img, text) in enumerate(zip(rgb, texts)):
        big = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
        chain = parse(text, camera=camera).chain.scaled(scale)
        draw_chain(big, chain)
        caption(big, f"step {i}  select {''.join('OGSM'[k] if m else '-' for k, m in enumerate(chain.select_mask))}")
        out.append(big)
    return out


def load_demo(path: Path, demo: int) -> tuple[np.ndarray, list[str], str]:
    with open_dataset(path) as f:
        names = demo_names(f)
        if not 0 <= demo < len(names):
            raise UserInputError(f"--demo must be in [0, {len(names) - 1}] for {path}, got {demo}")
        g = f["data"][names[demo]]
        camera = str(g.attrs["label_camera"])
        rgb = g["obs"][f"{camera}_rgb"][()]
        texts = [t.decode() if isinstance(t, bytes) else str(t) for t in g["affordance"]["text"][()]]
    return rgb, texts, camera


def write_overlays(frames: list[np.ndarray], out: Path, *, every: int = 10, video: bool = False, fps: int = 10) -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for i in range(0, len(frames), max(1, every)):
        p = out / f"step_{i:04d}.png"
        imageio.imwrite(p, frames[i])
        written.append(p)
    if video:
        p = out / "overlay.mp4"
        with imageio.get_writer(str(p), fps=fps, codec="libx264", quality=7, macro_block_size=16,
                                ffmpeg_log_level="error") as w:
            for fr in frames:
                w.append_data(fr)
        written.append(p)
    return written


def record_live(task: str, obstacles: bool, seed: int) -> tuple[np.ndarray, list[str], str]:
    """Roll out one planner-only episode and label it, as `collect` would."""
    from coa_hybrid.data.recorder import LABEL_CAMERA, DemoRecorder
    from coa_hybrid.sim.env import Environment
    from coa_hybrid.evaluation.runner import RunConfig, environment_info, run_episode
    from coa_hybrid.tasks import make_task
    from robots.pinocchio_panda import load_pinocchio_panda

    env = Environment(make_task(task, obstacles=obstacles))
    recs: list = []
    run_episode(env, seed, RunConfig(task=task, obstacles=obstacles), panda=load_pinocchio_panda(), sha="live",
                env_info=environment_info(), observers=[lambda e: recs.append(DemoRecorder(e)) or recs[-1]])
    env.close()
    arrays = recs[0].arrays
    return arrays["obs"][f"{LABEL_CAMERA}_rgb"], list(arrays["affordance"]["text"]), LABEL_CAMERA
