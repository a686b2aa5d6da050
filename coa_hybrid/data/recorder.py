"""Demonstrations: record planner-only episodes with observations, actions and affordance labels.

`DemoRecorder` is an episode observer. It records at the policy rate (every
`record_every` control steps): the policy cameras' RGB and depth, proprioception,
the commanded action, the target's box from the segmentation render, and what the
expert is doing; at every control step it records the TCP position (the future
path the movement affordance is drawn from). `finish()` turns that into labels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coa_hybrid.affordances.labels import LabelConfig, mask_box, spatial_points
from coa_hybrid.affordances.text import serialize
from coa_hybrid.affordances.types import (AffordanceChain, GraspAffordance, MovementAffordance, ObjectAffordance,
                                          SpatialAffordance)
from coa_hybrid.errors import ConfigError
from coa_hybrid.sim.env import Environment
from coa_hybrid.sim.scene import mirror_shapes
from planners.path import resample_polyline


#: Cameras the policy sees, and the one the affordances are drawn in.
POLICY_CAMERAS = ("front", "wrist")

LABEL_CAMERA = "front"

N_GRASP = 3  # TCP, left pad, right pad

@dataclass(frozen=True)
class RecordConfig:
    """record_every: control steps per recorded step (5 at 50 Hz control = a 10 Hz policy)."""

    record_every: int = 5
    labels: LabelConfig = LabelConfig()

    def __post_init__(self) -> None:
        if self.record_every < 1:
            raise ConfigError(f"record_every must be >= 1, got {self.record_every}")

def object_box(env: Environment, camera: str, obj: str, cfg: LabelConfig) -> tuple[float, ...] | None:
    """The box of `obj` in `camera`'s pixels (the config's image size), from a segmentation
    render at `cfg.box_supersample` times the resolution (sub-pixel boxes for small objects);
    None when the object is hidden or out of view."""
    k = cfg.box_supersample
    seg = env.render(camera, rgb=False, seg=True, width=k * env.config.width, height=k * env.config.height).seg
    box = mask_box(seg, env.object_names.index(obj), min_pixels=cfg.min_box_pixels * k * k)
    return None if box is None else tuple(v / k for v in box)

class DemoRecorder:
    """from_start=False: record only once the episode's actor says `recording` (a DAgger
    episode's expert part); the TCP path (for the movement labels) is kept from the start."""

    def __init__(self, env: Environment, config: RecordConfig = RecordConfig(), *, from_start: bool = True):
        self.env, self.cfg = env, config
        self.rng = np.random.default_rng(env.seed)
        self.tcp: list[np.ndarray] = []  # every control step
        self.steps: list[dict] = []  # every recorded step
        self._spatial: dict[str, np.ndarray] = {}
        self.arrays: dict[str, dict[str, np.ndarray] | np.ndarray] | None = None
        self._expert = None
        self._phase: int | None = None
        if from_start:
            self._phase = env.monitor.steps % config.record_every
            self._record(None)  # the state at reset

    @property
    def label_camera(self):
        return self.env.camera(LABEL_CAMERA)

    def on_step(self, expert) -> None:
        self._expert = expert
        self.tcp.append(self.env.tcp_pose()[:3, 3])
        if not getattr(expert, "recording", True):
            return
        if self._phase is None:  # the first recorded step sets the phase of the rest
            self._phase = self.env.monitor.steps % self.cfg.record_every
        if self.env.monitor.steps % self.cfg.record_every == self._phase:
            self._record(expert)

    def _record(self, expert) -> None:
        env = self.env
        if not self.tcp:
            self.tcp.append(env.tcp_pose()[:3, 3])
        frames = {c: env.render(c, rgb=True, depth=True) for c in POLICY_CAMERAS}
        target = expert.target if expert is not None else self._first_target()
        holding = bool(expert.holding) if expert is not None else False
        box = None
        if target is not None:
            box = object_box(env, LABEL_CAMERA, target, self.cfg.labels)
            if target not in self._spatial:
                self._spatial[target] = self._spatial_points(target)
        self.steps.append({
            "control_index": len(self.tcp) - 1,
            "frames": {c: (f.rgb, f.depth, f.T_world_cam) for c, f in frames.items()},
            "proprio": env.proprio(),
            # what the expert intends (its clean plan when it perturbs what it sends): the action label
            "command": np.concatenate([getattr(expert, "intended_q", env.commanded_q), [env.commanded_gripper]]),
            "target": target,
            "holding": holding,
            "box": box,
            "target_world": env.object_position(target) if target is not None else None,
        })

    def _first_target(self) -> str | None:
        goals = self.env.task.pick_place_goals(self.env.model, self.env.data, self.env.layout)
        return goals[0].obj if goals else None

    def _spatial_points(self, target: str) -> np.ndarray:
        env = self.env
        shapes = mirror_shapes(env.model, env.data)
        region = env.task.placement_region(env.layout, target)
        obj = [s for s in shapes if s.name == target]
        others = [s for s in shapes if s.name != target]
        return spatial_points(region, obj, env.object_position(target), others, self.cfg.labels, self.rng)

    def finish(self, report=None) -> None:
        """Turn the recording into the demo's arrays (`self.arrays`; None when nothing was recorded)."""
        if not self.steps:
            self._expert = None
            return
        self.grasp_points = dict(self._expert.grasp_points) if self._expert is not None else {}
        self.arrays = {"obs": self.observations(), "actions": self.actions(),
                       "affordance": self.labels(self.grasp_points)}
        self._expert = None  # the expert holds this recorder in its step hook: break the cycle
        for st in self.steps:
            del st["frames"]  # the images now live in self.arrays

    def labels(self, grasp_points: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Affordance labels, one row per recorded step (NaN where an affordance is absent).

        grasp_points: for each grasped object, the world points (3, 3) of its grasp."""
        env, cfg = self.env, self.cfg.labels
        cam = self.label_camera
        tcp = np.array(self.tcp)
        n = len(self.steps)
        horizon = max(1, int(round(cfg.horizon / env.config.control_dt)))
        k = cfg.n_spatial
        out = {
            "object_bbox": np.full((n, 4), np.nan, np.float32),
            "grasp_points": np.full((n, N_GRASP, 2), np.nan, np.float32),
            "spatial_points": np.full((n, k, 2), np.nan, np.float32),
            "movement_points": np.full((n, cfg.n_movement, 2), np.nan, np.float32),
            "select_mask": np.zeros((n, 4), bool),
            "movement_world": np.full((n, cfg.n_movement, 3), np.nan, np.float32),
        }
        texts, status = [], []
        for i, st in enumerate(self.steps):
            c = st["control_index"]
            future = tcp[c: c + horizon + 1]
            move_w = resample_polyline(future, cfg.n_movement)
            movement = MovementAffordance.from_world(cam, move_w)
            target, obj, grasp, spatial = st["target"], None, None, None
            if target is not None:
                label = env.task.object_label(target)
                if st["box"] is not None and not st["holding"]:
                    obj = ObjectAffordance(label, st["box"], world=tuple(st["target_world"]))
                if target in grasp_points and not st["holding"]:
                    grasp = GraspAffordance.from_world(cam, grasp_points[target])
                sp = self._spatial.get(target)
                if sp is not None and len(sp):
                    spatial = SpatialAffordance.from_world(cam, sp)
            chain = AffordanceChain(LABEL_CAMERA, obj, grasp, spatial, movement)
            texts.append(serialize(chain))
            status.append("none" if target is None else "held" if st["holding"] else
                          "visible" if st["box"] is not None else "hidden")
            out["select_mask"][i] = chain.select_mask
            if obj is not None:
                out["object_bbox"][i] = obj.box
            if grasp is not None:
                out["grasp_points"][i] = grasp.uv
            if spatial is not None:
                out["spatial_points"][i, : len(spatial.points)] = spatial.uv
            out["movement_points"][i] = movement.uv
            out["movement_world"][i] = move_w
        out["text"] = np.array(texts, dtype=object)
        out["object_status"] = np.array(status, dtype=object)
        return out

    def observations(self) -> dict[str, np.ndarray]:
        obs = {}
        for c in POLICY_CAMERAS:
            obs[f"{c}_rgb"] = np.stack([s["frames"][c][0] for s in self.steps]).astype(np.uint8)
            # depth to the millimetre: far smaller files, and finer than any use of it here
            obs[f"{c}_depth"] = np.round(np.stack([s["frames"][c][1] for s in self.steps]), 3).astype(np.float32)
            obs[f"{c}_T_world_cam"] = np.stack([s["frames"][c][2] for s in self.steps]).astype(np.float32)
        obs["proprio"] = np.stack([s["proprio"] for s in self.steps]).astype(np.float32)
        return obs

    def actions(self) -> np.ndarray:
        """(T, 8): the command in force at the next recorded step (where to be one policy step on)."""
        cmd = np.stack([s["command"] for s in self.steps]).astype(np.float32)
        return np.concatenate([cmd[1:], cmd[-1:]], axis=0)
