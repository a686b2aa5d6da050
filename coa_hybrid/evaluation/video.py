"""Rollout videos: the overview camera every few control steps, with the overlays drawn in."""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import numpy as np

from coa_hybrid.sim.env import FIGURE_SAMPLES, Environment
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
        frame = self.env.render(self.camera, width=self.width, height=self.height, shadows=True,
                               samples=FIGURE_SAMPLES)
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


def trajectory_video(shapes, q: np.ndarray, dt: float, path: Path, *, fingers: float, label: str = "",
                     fps: int = 25, width: int = 640, height: int = 480) -> int:
    """An mp4 of the Panda moving along joint positions q (N, 7), sent every dt [s], among the
    primitive `shapes` (planners.shapes.Shape: box, sphere, cylinder, capsule, ellipsoid), seen
    from the front-right and above; the fingers at `fingers` [m, each]. Returns the frames written."""
    import mujoco

    from robots.limits import FINGER_JOINT_NAMES, JOINT_NAMES
    from robots.mujoco_panda import build_panda_spec, quat_wxyz

    spec = build_panda_spec()
    spec.compiler.discardvisual = False  # the obstacles collide with nothing here: keep them
    spec.visual.global_.offwidth, spec.visual.global_.offheight = width, height
    wb = spec.worldbody
    kinds = {"box": mujoco.mjtGeom.mjGEOM_BOX, "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
             "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER, "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
             "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID}
    for k, s in enumerate(shapes):
        size = list(s.size) + [0.0] * (3 - len(s.size))
        wb.add_geom(name=f"{s.name}#{k}", type=kinds[s.kind], size=size, pos=s.T_world_shape[:3, 3],
                    quat=quat_wxyz(s.T_world_shape[:3, :3]), rgba=[0.45, 0.62, 0.85, 1.0], contype=0, conaffinity=0)
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
                     rgb1=[0.55, 0.65, 0.78], rgb2=[0.12, 0.14, 0.18], width=256, height=256)
    lowest = min([float(s.T_world_shape[2, 3]) - max(s.size) for s in shapes] + [0.0])
    wb.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[4, 4, 0.1], pos=[0, 0, lowest - 0.01],
                rgba=[0.5, 0.5, 0.55, 1], contype=0, conaffinity=0)
    wb.add_light(name="key", pos=[0.6, -0.6, 3.0], dir=[-0.2, 0.3, -1.0], diffuse=[0.8, 0.8, 0.8])
    model = spec.compile()
    data = mujoco.MjData(model)
    arm = [model.joint(n).qposadr[0] for n in JOINT_NAMES]
    hand = [model.joint(n).qposadr[0] for n in FINGER_JOINT_NAMES]
    every = max(1, int(round(1.0 / (fps * dt))))
    frames = []
    # the camera looks at the robot and the obstacles together, from the front right and above
    points = np.array([[0.0, 0.0, 0.5]] + [s.T_world_shape[:3, 3] for s in shapes])
    cam = mujoco.MjvCamera()
    cam.lookat[:] = 0.5 * (points.min(0) + points.max(0))
    cam.distance = 1.2 + 1.5 * float(np.max(points.max(0) - points.min(0)))
    cam.azimuth, cam.elevation = 45.0, -30.0
    with mujoco.Renderer(model, height=height, width=width) as renderer:
        for i in list(range(0, len(q), every)) + ([len(q) - 1] if (len(q) - 1) % every else []):
            data.qpos[arm], data.qpos[hand] = q[i], fingers
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=cam)
            frames.append(caption(renderer.render().copy(), f"{label}  t={i * dt:5.2f}s"))
    with imageio.get_writer(str(path), fps=fps, codec="libx264", quality=7, macro_block_size=16,
                            ffmpeg_log_level="error") as w:
        for f in frames:
            w.append_data(f)
    return len(frames)
