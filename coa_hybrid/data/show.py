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


def read_demo(path: Path, demo: int) -> tuple[dict, dict]:
    """A demo's arrays (the HDF5 layout as nested dicts; strings as str) and attributes."""
    with open_dataset(path) as f:
        names = demo_names(f)
        if not 0 <= demo < len(names):
            raise UserInputError(f"--demo must be in [0, {len(names) - 1}] for {path}, got {demo}")
        g = f["data"][names[demo]]
        arrays = {"actions": g["actions"][()],
                  "obs": {k: v[()] for k, v in g["obs"].items()},
                  "affordance": {k: v.asstr()[()] if v.dtype.kind == "O" else v[()] for k, v in g["affordance"].items()}}
        return arrays, dict(g.attrs)


def label_view(arrays: dict, attrs: dict) -> tuple[np.ndarray, list[str], str]:
    """The label camera's frames, each step's chain text, and the camera's name."""
    camera = str(attrs["label_camera"])
    texts = [t.decode() if isinstance(t, bytes) else str(t) for t in arrays["affordance"]["text"]]
    return arrays["obs"][f"{camera}_rgb"], texts, camera


def load_demo(path: Path, demo: int) -> tuple[np.ndarray, list[str], str]:
    return label_view(*read_demo(path, demo))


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


def live_demo(task: str, obstacles: bool, seed: int, variant: str = "default") -> tuple[dict, dict]:
    """Roll out one planner-only episode and label it, as `collect` would: its arrays and attributes."""
    from coa_hybrid.data.recorder import LABEL_CAMERA, POLICY_CAMERAS, DemoRecorder
    from coa_hybrid.sim.env import Environment
    from coa_hybrid.evaluation.runner import RunConfig, environment_info, run_episode
    from coa_hybrid.tasks import make_task
    from robots.pinocchio_panda import load_pinocchio_panda

    env = Environment(make_task(task, obstacles=obstacles, variant=variant))
    recs: list = []
    run_episode(env, seed, RunConfig(task=task, obstacles=obstacles, variant=variant), panda=load_pinocchio_panda(), sha="live",
                env_info=environment_info(), observers=[lambda e: recs.append(DemoRecorder(e)) or recs[-1]])
    attrs = {"task": task, "variant": variant, "seed": seed, "label_camera": LABEL_CAMERA, "control_dt": env.config.control_dt,
             "record_every": recs[0].cfg.record_every, **{f"{c}_K": env.camera(c).K for c in POLICY_CAMERAS}}
    env.close()
    return recs[0].arrays, attrs


def record_live(task: str, obstacles: bool, seed: int) -> tuple[np.ndarray, list[str], str]:
    """Roll out one planner-only episode and label it, as `collect` would."""
    return label_view(*live_demo(task, obstacles, seed))
