"""Demonstrations: record planner-only episodes with observations, actions and affordance labels.

`DemoRecorder` is an episode observer. It records at the policy rate (every
`record_every` control steps): the policy cameras' RGB and depth, proprioception,
the commanded action, the target's box from the segmentation render, and what the
expert is doing; at every control step it records the TCP position (the future
path the movement affordance is drawn from). `finish()` turns that into labels.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from coa_hybrid.affordances.types import (AffordanceChain, GraspAffordance, MovementAffordance, ObjectAffordance,
                                   SpatialAffordance)
from coa_hybrid.affordances.text import serialize
from coa_hybrid.agents.dagger import DaggerConfig
from coa_hybrid.policy.decoding import Decoding
from coa_hybrid.data.store import demo_names, open_for_collection, update_stats, write_demo
from coa_hybrid.sim.env import EnvConfig, Environment
from coa_hybrid.errors import UserInputError
from coa_hybrid.agents.planner.expert import ExpertConfig
from coa_hybrid.affordances.labels import LabelConfig, mask_box, spatial_points
from planners.path import resample_polyline
from coa_hybrid.sim.scene import mirror_shapes
from coa_hybrid.tasks import make_task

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
            raise ValueError(f"record_every must be >= 1, got {self.record_every}")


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


#: [m] the TCP heights `--travel-height` may take: above the release pose and the pot's foliage
#: (CleanTrash), within the Panda's comfortable reach over the table
TRAVEL_HEIGHTS = (0.25, 0.5)


@dataclass(frozen=True)
class CollectConfig:
    """episodes: demos to keep (successful, collision-free, nothing disturbed, no violation);
    at most 2 * episodes + 10 episodes are attempted."""

    task: str
    out: Path
    episodes: int
    obstacles: bool = False
    seed: int = 0
    quiet: bool = False
    record: RecordConfig = RecordConfig()
    perturbation: float = 0.0  # [rad] the expert's corrective-demonstration offsets (ExpertConfig)
    clearance: float = ExpertConfig.clearance  # [m] the expert's margin from every obstacle in transit
    travel_height: float = ExpertConfig.travel_height  # [m] the expert's over-the-top TCP height; 0: off
    wrist_margin: float = ExpertConfig.wrist_margin  # [rad] the expert's joint-7 margin from its stops; 0: off
    dagger: Path | None = None  # a policy checkpoint: record DAgger episodes (coa_hybrid.agents.dagger) instead
    handover_max: float = DaggerConfig.handover_max  # [s] with dagger: the latest hand-over to the expert
    handover_min: float = DaggerConfig.handover_min  # [s] with dagger: the earliest drawn hand-over
    stop_margin: float = DaggerConfig.stop_margin  # [rad] with dagger: hand over this close to a wrist stop
    miss_handover: bool = DaggerConfig.miss_handover  # with dagger: hand over when the fingers shut on nothing
    approach_handover: float = DaggerConfig.approach_handover  # [m] with dagger: hand over at an approach this close
    # with dagger: how the policy's chunks become commands before the hand-over; None: the checkpoint's
    decoding: Decoding | None = None

    def __post_init__(self) -> None:
        self.dagger_config()  # validates
        if self.decoding is not None and self.dagger is None:
            raise UserInputError("--execute, --samples, --in-range and --track decode a policy: "
                                 "they need --dagger CHECKPOINT")
        if self.miss_handover and self.dagger is None:
            raise UserInputError("--miss-handover is a DAgger hand-over: it needs --dagger CHECKPOINT")
        if self.approach_handover and self.dagger is None:
            raise UserInputError("--approach-handover is a DAgger hand-over: it needs --dagger CHECKPOINT")
        if self.dagger is not None and self.perturbation:
            raise UserInputError("--dagger records the planner from the policy's states: it takes no --perturb")
        if not 0.0 <= self.perturbation <= 0.1:
            raise UserInputError(f"--perturb must be in [0, 0.1] rad, got {self.perturbation}")
        if not ExpertConfig.near_clearance <= self.clearance <= 0.1:
            raise UserInputError(f"--clearance must be in [{ExpertConfig.near_clearance}, 0.1] m, got {self.clearance}")
        if self.travel_height and not TRAVEL_HEIGHTS[0] <= self.travel_height <= TRAVEL_HEIGHTS[1]:
            raise UserInputError(f"--travel-height must be 0 (off) or in [{TRAVEL_HEIGHTS[0]}, {TRAVEL_HEIGHTS[1]}] m, "
                                 f"got {self.travel_height}")
        if not 0.0 <= self.wrist_margin < 1.0:
            raise UserInputError(f"--wrist-margin must be in [0, 1) rad, got {self.wrist_margin}")
        if self.episodes < 1:
            raise UserInputError(f"--episodes must be >= 1, got {self.episodes}")
        if self.seed < 0:
            raise UserInputError(f"--seed must be >= 0, got {self.seed}")

    def dagger_config(self) -> DaggerConfig:
        """When a --dagger episode hands over to the planner (validated)."""
        return DaggerConfig(handover_max=self.handover_max, handover_min=self.handover_min,
                            stop_margin=self.stop_margin, miss_handover=self.miss_handover,
                            approach_handover=self.approach_handover)


#: the fewest recorded steps a DAgger demo keeps (1 s at the 10 Hz policy rate)
MIN_DAGGER_STEPS = 10


def keep_demo(report: dict) -> bool:
    """A planner episode: succeeded, touched nothing, no limit violated. A DAgger episode: it
    succeeded (nothing protected touched or moved; the policy's part may touch the table or the
    bin, as success allows) and the expert's part, the one recorded, kept the limits."""
    o = report["outcome"]
    if report["run"]["mode"] != "dagger":
        return bool(o["success"] and not o["collision"] and not o["disturbed"] and not o["violations"])
    checks = {c["id"]: c for c in report["checks"]}
    expert_ok = checks.get("exec_commands[expert]", {}).get("status") == "pass" and not any(
        c["id"].startswith("limits[") and c["status"] == "fail" for c in report["checks"])
    return bool(o["success"] and not report["execution"]["invalid"] and expert_ok)


def collect(cfg: CollectConfig, *, command: str = "") -> dict:
    """Run the planner-only expert until `cfg.episodes` demos are kept; resumes an existing file."""
    from coa_hybrid.evaluation.runner import DAGGER, RunConfig, environment_info, git_sha, run_episode
    from robots.pinocchio_panda import load_pinocchio_panda

    task = make_task(cfg.task, obstacles=cfg.obstacles)
    info, sha = environment_info(), git_sha()
    f = open_for_collection(cfg.out, task=cfg.task, obstacles=cfg.obstacles, fingerprint={**info, "git_sha": sha},
                            command=command)
    t0 = time.perf_counter()
    try:
        meta = f["meta"].attrs
        done = len(demo_names(f))
        resumed = done
        seed = int(meta["next_seed"]) if int(meta["next_seed"]) >= 0 else cfg.seed
        attempted, rejected = int(meta["attempted"]), int(meta["rejected"])
        cap = (4 if cfg.dagger else 2) * cfg.episodes + 10
        env = Environment(task, EnvConfig())
        panda = load_pinocchio_panda()
        policy = None
        if cfg.dagger is not None:
            from coa_hybrid.policy.loading import load_policy
            policy = load_policy(cfg.dagger)
        run_cfg = RunConfig(task=cfg.task, obstacles=cfg.obstacles, quiet=True, perturbation=cfg.perturbation,
                            clearance=cfg.clearance, travel_height=cfg.travel_height, wrist_margin=cfg.wrist_margin, mode=DAGGER if cfg.dagger else "planner",
                            dagger=cfg.dagger_config(), decoding=cfg.decoding)
        bar = tqdm(total=cfg.episodes, initial=done, desc=f"collect {cfg.task}", unit="demo", disable=cfg.quiet,
                   dynamic_ncols=True)
        while done < cfg.episodes and attempted < cap:
            recorders: list[DemoRecorder] = []

            def make(e, recorders=recorders):
                recorders.append(DemoRecorder(e, cfg.record, from_start=cfg.dagger is None))
                return recorders[-1]

            report = run_episode(env, seed, run_cfg, panda=panda, sha=sha, env_info=info, observers=[make],
                                 policy=policy)
            attempted += 1
            rec = recorders[0]
            if keep_demo(report) and rec.arrays is not None and (cfg.dagger is None or
                                                                len(rec.steps) >= MIN_DAGGER_STEPS):
                dagger = {} if cfg.dagger is None else {
                    "dagger_checkpoint_sha256": policy.sha256, "handover_t": report["execution"]["handover"]["t"],
                    "handover_reason": report["execution"]["handover"]["reason"]}
                cams = {f"{c}_K": env.camera(c).K for c in POLICY_CAMERAS}
                write_demo(f, done, rec.arrays, {
                    "task": cfg.task, "variant": task.variant, "obstacles": cfg.obstacles, "seed": seed,
                    "instruction": report["run"]["instruction"], "success": True, "label_camera": LABEL_CAMERA,
                    "record_every": cfg.record.record_every, "control_dt": env.config.control_dt,
                    "perturbation": cfg.perturbation, "clearance": cfg.clearance,
                    "travel_height": cfg.travel_height, "wrist_margin": cfg.wrist_margin,
                    "report": json.dumps(report), **cams, **dagger})
                done += 1
                bar.update(1)
            else:
                rejected += 1
            seed += 1
            meta.update({"next_seed": seed, "attempted": attempted, "rejected": rejected})
            f.flush()
            bar.set_postfix(kept=done, rejected=rejected)
        bar.close()
        env.close()
        update_stats(f)
    finally:
        f.close()
    wall = time.perf_counter() - t0
    new = done - resumed
    return {"path": str(cfg.out), "demos": done, "new_demos": new, "resumed_from": resumed, "rejected": rejected,
            "attempted": attempted, "wall_time_s": round(wall, 1),
            "demos_per_min": round(60.0 * new / wall, 2) if wall > 0 else 0.0,
            "file_mb": round(Path(cfg.out).stat().st_size / 2**20, 2), "complete": done >= cfg.episodes}
