"""The training view of a demonstration dataset: a torch `Dataset` of windows.

Each item is one decision step t of one demo:

    rgb          (n_obs, n_cam, 3, H, W) float32 in [0, 1]   observation history (t-n_obs+1 .. t)
    proprio      (n_obs, 16) float32, standardized with the dataset's statistics
    actions      (horizon, 8) float32 in [-1, 1]              the action chunk (t .. t+horizon-1): joint
                                                              targets relative to the joints at t, and
                                                              the gripper width
    overlay      (3, H, W) float32 in [0, 1]                  the chain drawn on the label camera's frame t
    select_mask  (4,) bool                                    object, grasp, spatial, movement present
    text         str                                          the chain text at t
    instruction  str                                          the demo's instruction
    box (4,), grasp (k_g, 2), spatial (k_s, 2), movement (m, 2) float32 in [0, 1] of the label
    camera's image (0 where absent), spatial_valid (k_s,) bool  the chain's geometry

Histories repeat the first frame before a demo starts; chunks repeat the last action
after it ends (the robot holds still). Normalization statistics live in the file.

`HeadSamples` is the view for training a head that does not see the scene (`train --stage
head`): every step's chain, action chunk, overlay and `head_state` (the robot's state with the
chain's grasp and placement points lifted to 3D, `head_state_features`) held in memory, no
images besides the overlay.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from tqdm import tqdm

from coa_hybrid.policy import action_space
from coa_hybrid.policy.action_space import anchor_point, arm
from coa_hybrid.affordances.types import AffordanceChain, GraspAffordance
from coa_hybrid.affordances.text import parse
from coa_hybrid.data.store import demo_names, open_dataset
from coa_hybrid.errors import UserInputError
from coa_hybrid.affordances.overlay import draw_chain
from models.config import ACTION_SPACES, HEAD_STATE_DIMS
from planners.poses import closing_yaw, natural_yaw, wrap
from robots.cameras import PinholeCamera

#: lifted points relative to the TCP [m] are scaled by this (to about unit size) for the head
LIFT_SCALE = 5.0
#: feature set 2's grasp offset is tanh(offset / FINE_SCALE) [m]: about linear within 2 cm, where
#: the gripper closes, and saturated beyond 5 cm, where LIFT_SCALE's features already resolve it
FINE_SCALE = 0.02


@dataclass(frozen=True)
class Normalizer:
    """Actions to [-1, 1] by their min/max; proprioception standardized by mean/std.

    Joint targets are learned relative to the joint positions at the decision step
    (`relative_actions`): a chunk is a small motion from where the arm is, not an absolute
    posture whose wrist angle the images barely show."""

    action_min: np.ndarray
    action_max: np.ndarray
    proprio_mean: np.ndarray
    proprio_std: np.ndarray
    # what the actions are (models.config.ACTION_SPACES): "joints", joint targets relative to the
    # joints; "tcp", TCP targets anchored on the chain (coa_hybrid.policy.action_space)
    space: str = "joints"

    @classmethod
    def relative_from_demos(cls, demos: Sequence[h5py.Group], horizon: int) -> "Normalizer":
        """Min/max of chunk actions relative to the joints at each step, and the mean/std of the
        proprioception, over the demo groups (from one file or several)."""
        lo, hi = np.full(8, np.inf), np.full(8, -np.inf)
        proprio = []
        for g in demos:
            a, p = g["actions"][()], g["obs"]["proprio"][()]
            q, T = p[:, :7], len(a)
            proprio.append(p.astype(np.float64))
            for k in range(horizon):
                idx = np.minimum(np.arange(T) + k, T - 1)
                rel = np.concatenate([a[idx, :7] - q, a[idx, 7:]], axis=1)
                lo, hi = np.minimum(lo, rel.min(0)), np.maximum(hi, rel.max(0))
        p = np.concatenate(proprio)
        return cls(lo, hi, p.mean(0), p.std(0))

    def to_absolute(self, actions: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Normalized relative actions (H, 8) -> absolute joint targets, given the joints q (7,)."""
        self._joint_space()
        a = self.unnormalize_actions(actions)
        a[:, :7] += q
        return a

    def to_relative(self, actions: np.ndarray, q: np.ndarray) -> np.ndarray:
        self._joint_space()
        return self.normalize_actions(relative_joints(actions, q))

    def _joint_space(self) -> None:
        if self.space != "joints":
            raise ValueError(f"these statistics are of {self.space!r} actions (coa_hybrid.policy.action_space), not joints")

    def _span(self) -> np.ndarray:
        return np.maximum(self.action_max - self.action_min, 1e-6)

    def normalize_actions(self, a: np.ndarray) -> np.ndarray:
        return (2.0 * (a - self.action_min) / self._span() - 1.0).astype(np.float32)

    def unnormalize_actions(self, a: np.ndarray) -> np.ndarray:
        return ((np.asarray(a) + 1.0) * 0.5 * self._span() + self.action_min).astype(np.float32)

    def normalize_proprio(self, p: np.ndarray) -> np.ndarray:
        return ((p - self.proprio_mean) / np.maximum(self.proprio_std, 1e-6)).astype(np.float32)

    def to_json(self) -> dict:
        d = {k: np.asarray(getattr(self, k)).tolist() for k in ("action_min", "action_max", "proprio_mean", "proprio_std")}
        return {**d, "actions": _SPACE_TAGS[self.space]}

    @classmethod
    def from_json(cls, d: dict) -> "Normalizer":
        space = {tag: s for s, tag in _SPACE_TAGS.items()}.get(d.get("actions"))
        if space is None:
            raise ValueError(f"the checkpoint's actions are {d.get('actions')!r}, not one of "
                             f"{sorted(_SPACE_TAGS.values())} (an older format)")
        return cls(*(np.asarray(d[k], dtype=np.float64) for k in
                     ("action_min", "action_max", "proprio_mean", "proprio_std")), space=space)


#: how train_state.json names each action space's actions ("anchored_tcp" was the TCP space's first
#: version, its turn relative to the TCP's: such a checkpoint is refused, not decoded in the new frame)
_SPACE_TAGS = {"joints": "relative_joints", "tcp": "anchored_tcp_natural_yaw"}


def relative_joints(actions: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Unnormalized joint-space actions: targets + gripper (H, 8) with the joints q (7,) subtracted."""
    rel = np.array(actions, dtype=np.float64)
    rel[:, :7] -= q
    return rel


def _rows(dset: h5py.Dataset, idx: np.ndarray) -> np.ndarray:
    """dset[idx] for sorted indices with repeats (h5py reads a slice; numpy repeats the rows)."""
    lo, hi = int(idx.min()), int(idx.max())
    return dset[lo: hi + 1][idx - lo]


def chain_fields(aff: h5py.Group, t, wh: np.ndarray) -> dict[str, np.ndarray]:
    """The chain's geometry at step(s) t of a demo's affordance group, normalized to [0, 1] of
    the label camera's image (0 where absent): box, grasp, spatial, movement, spatial_valid."""
    box = aff["object_bbox"][t] / np.concatenate([wh, wh])
    spatial = aff["spatial_points"][t] / wh
    out = {"spatial_valid": ~np.isnan(spatial[..., 0])}
    for field, value in (("box", box), ("grasp", aff["grasp_points"][t] / wh), ("spatial", spatial),
                         ("movement", aff["movement_points"][t] / wh)):
        out[field] = np.nan_to_num(value.astype(np.float32), nan=0.0)
    return out


def head_state_features(proprio: np.ndarray, normalizer: "Normalizer", chain: AffordanceChain, camera: PinholeCamera,
                        depth: np.ndarray, features: int = 1) -> np.ndarray:
    """(HEAD_STATE_DIMS[features],) what a head that does not see the scene knows of the robot and
    the chain. Feature set 1: joints + fingers standardized (9); the TCP's position and x, y axes
    by forward kinematics (9); the mean of the chain's grasp points and of its placement points,
    lifted to 3D by the depth image of the chain's camera and taken relative to the TCP, times
    LIFT_SCALE (6; zero where the chain has none). The 2D chain alone leaves the depth along the
    camera's ray open.

    Feature set 2 adds (`grasp_features`, zero where the chain has no grasp): that grasp offset
    at centimetre scale, tanh(offset / FINE_SCALE) (3), since at LIFT_SCALE the last 2 cm before a
    closing span 0.1 units; the turn from the gripper's closing axis to the finger pads' axis as
    (cos 2a, sin 2a) (2), the same for pads swapped and for a gripper turned half a turn (it is
    symmetric), so the wrist's remaining turn is in the condition rather than left to the pads'
    pixels; and whether the chain holds a grasp and placement points (2).

    Feature set 3 adds (cos d, sin d) of the turn d to the branch of that grasp the planner takes
    (`natural_turn`, 2; zero where the angle terms are): a turn a and a + pi close the gripper
    alike, and only one of them keeps joint 7 off its stop."""
    if features not in HEAD_STATE_DIMS:
        raise ValueError(f"head features must be one of {sorted(HEAD_STATE_DIMS)}, got {features}")
    out = np.zeros(HEAD_STATE_DIMS[features], dtype=np.float32)
    out[:9] = normalizer.normalize_proprio(proprio)[:9]
    T = arm().fk(np.asarray(proprio[:7], dtype=float))
    p, R = T.translation, T.rotation
    out[9:12], out[12:15], out[15:18] = p, R[:, 0], R[:, 1]
    lifted = lift_targets(chain, camera, depth)
    for k, a in ((0, lifted.grasp), (1, lifted.spatial)):
        if a is not None:
            out[18 + 3 * k: 21 + 3 * k] = LIFT_SCALE * (np.mean(a.world, axis=0) - p)
    if features >= 2:
        if lifted.grasp is not None:
            g = grasp_features(lifted.grasp, camera, p, R[:, 1], turn=features >= 3)
            out[24:29] = g[:5]
            out[31:33] = g[5:]
        out[29:31] = lifted.grasp is not None, lifted.spatial is not None
    return out


def lift_targets(chain: AffordanceChain, camera: PinholeCamera, depth: np.ndarray) -> AffordanceChain:
    """The chain's grasp and placement points lifted to 3D by the depth image of its camera (what the
    head's state features and the TCP action space's anchor read); object and movement dropped."""
    return chain.without("object", "movement").lifted(camera, depth)


def chain_anchor(chain: AffordanceChain, camera: PinholeCamera, depth: np.ndarray, tcp: np.ndarray) -> np.ndarray:
    """(2,) the TCP action space's anchor (`coa_hybrid.policy.action_space`): the x-y of the mean of the
    chain's lifted grasp points, else of its lifted placement points, else of the TCP (3,)."""
    lifted = lift_targets(chain, camera, depth)
    return anchor_point(*(None if a is None else np.mean(a.world, axis=0) for a in (lifted.grasp, lifted.spatial)),
                        tcp)


def pads_on_plane(uv: np.ndarray, camera: PinholeCamera, z: float) -> np.ndarray | None:
    """World points (N, 3) where the camera rays through pixels `uv` (N, 2) cross the horizontal
    plane at height z [m]; None where a ray runs (nearly) parallel to it or the plane is behind."""
    origin = camera.unproject(uv, np.zeros(len(uv)))
    ray = camera.unproject(uv, np.ones(len(uv))) - origin
    if np.any(np.abs(ray[:, 2]) < 1e-6):
        return None
    s = (z - origin[:, 2]) / ray[:, 2]
    return None if np.any(s <= 0) else origin + s[:, None] * ray


def grasp_features(grasp: GraspAffordance, camera: PinholeCamera, tcp: np.ndarray, closing_axis: np.ndarray,
                   turn: bool = False) -> np.ndarray:
    """(5,) feature set 2's grasp terms from a lifted grasp (TCP point, then the two finger pads):
    tanh((mean of its points - tcp) / FINE_SCALE), and (cos 2a, sin 2a) of the horizontal angle a
    from `closing_axis` (the gripper's y axis, along which the fingers close) to the pads' axis.
    The pads are lifted onto the horizontal plane through the grasp's first point (the pads' own
    pixels often read the table's depth beside the object). The angle terms are 0 for a grasp
    without two pads, or where the axes are (nearly) vertical.

    With `turn`, (7,): feature set 3 adds (cos d, sin d) of the wrist's turn d about the vertical
    on the branch the planner takes (`natural_turn`, from the yaw whose fingers close along
    `closing_axis`; d = a mod pi), 0 where the angle terms are."""
    out = np.zeros(7 if turn else 5, dtype=np.float32)
    world = np.asarray(grasp.world, float)
    out[:3] = np.tanh((world.mean(axis=0) - tcp) / FINE_SCALE)
    if len(world) >= 3:
        pads = pads_on_plane(np.asarray(grasp.uv, float)[1:3], camera, float(world[0, 2]))
        if pads is not None:
            axis = pads[1, :2] - pads[0, :2]
            if np.linalg.norm(axis) > 1e-6 and np.linalg.norm(closing_axis[:2]) > 1e-6:
                a = np.arctan2(axis[1], axis[0]) - np.arctan2(closing_axis[1], closing_axis[0])
                out[3:5] = np.cos(2 * a), np.sin(2 * a)
                if turn:
                    d = natural_turn(axis, closing_yaw(closing_axis[:2]), world[0])
                    out[5:7] = np.cos(d), np.sin(d)
    return out


def natural_turn(pads_axis: np.ndarray, yaw: float, grasp_xyz: np.ndarray) -> float:
    """The turn [rad, -pi..pi) from the TCP yaw `yaw` to the grasp yaw that closes along the
    horizontal `pads_axis` (2,) on the planner's branch: the gripper is symmetric, so the yaw and
    the yaw half a turn on close the same; the planner takes the one nearer the natural yaw at
    the grasp point (`planners.poses.natural_yaw`), which keeps joint 7 mid-range. The doubled
    angle (cos 2a, sin 2a) cannot tell the two apart."""
    target = closing_yaw(pads_axis)
    nat = natural_yaw(grasp_xyz, action_space.home_tcp_yaw())
    if abs(wrap(target - nat)) > np.pi / 2:
        target += np.pi
    return wrap(target - yaw)


class HeadSamples:
    """Every step of the demos in memory for `train --stage head`: actions (N, H, A) in [-1, 1],
    head_state (N, head state dim), the chain's geometry, and (with `overlay_size`) the chain drawn
    on the label camera's frame, resized to overlay_size as the overlay encoder sees it (uint8).

    `action_space` (models.config.ACTION_SPACES): "joints", each chunk's joint targets relative to
    the joints at its step; "tcp", its TCP targets anchored on that step's chain
    (`coa_hybrid.policy.action_space`, the anchor from the chain that conditions the head: the label, or
    the predicted chain where one is used). `proprio_normalizer`: the statistics the backbone was
    trained with (kept); the actions are normalized by the range of the demos `stats_demos` (indices into all the files' demos, file
    0's first; all by default: pass the training split), or, with `keep_action_range`, by the
    normalizer's own range (a fine-tuned head keeps the scale it was trained on). `demo_index`
    (N,): each step's demo.

    `chain_policy` with `predicted_fraction` p > 0: at a share p of the steps (drawn per demo from
    `seed`), the chain that conditions the head is the one `chain_policy`'s backbone and chain
    head predict from that step's observation history (its selection, geometry, overlay and
    lifted points, exactly as the agent computes them in closed loop), not the label: the head
    learns the expert's action from the chain it will be given, errors included (a missed
    grasp the selection reads as "held", grasp points on another wad). `predicted` (N,): which
    steps got a predicted chain."""

    def __init__(self, paths: Sequence[Path], proprio_normalizer: Normalizer, *, horizon: int = 8,
                 stats_demos: Sequence[int] | None = None, keep_action_range: bool = False,
                 overlay_size: int | None = None, quiet: bool = False, chain_policy=None,
                 predicted_fraction: float = 0.0, cameras: Sequence[str] = ("front", "wrist"), seed: int = 0,
                 head_features: int = 1, action_space: str = "joints"):
        if action_space not in ACTION_SPACES:
            raise ValueError(f"action space must be one of {sorted(ACTION_SPACES)}, got {action_space!r}")
        self.action_space = action_space
        if not 0.0 <= predicted_fraction <= 1.0:
            raise UserInputError(f"--predicted-chain must be in [0, 1], got {predicted_fraction}")
        if predicted_fraction > 0 and chain_policy is None:
            raise ValueError("predicted_fraction > 0 needs the chain_policy that predicts the chains")
        self.chain_policy, self.predicted_fraction = chain_policy, float(predicted_fraction)
        if chain_policy is not None:
            from models.tokenizer import Tokenizer

            self.tokenizer = Tokenizer(chain_policy.cfg.vocab, chain_policy.cfg.max_text_len)
        self.cameras, self.seed, self.head_features = tuple(cameras), int(seed), int(head_features)
        self.proprio_normalizer = proprio_normalizer
        self.paths = (Path(paths),) if isinstance(paths, (str, Path)) else tuple(Path(p) for p in paths)
        files = [open_dataset(p) for p in self.paths]
        try:
            groups = [f["data"][n] for f in files for n in demo_names(f)]
            if not groups:
                raise UserInputError(f"{', '.join(map(str, self.paths))} hold no demos")
            if keep_action_range:
                if proprio_normalizer.space != self.action_space:
                    raise ValueError(f"the kept action range is of {proprio_normalizer.space!r} actions, not "
                                     f"{self.action_space!r}")
                self.normalizer = proprio_normalizer
            elif self.action_space == "joints":
                stats = Normalizer.relative_from_demos(
                    groups if stats_demos is None else [groups[d] for d in stats_demos], horizon)
                self.normalizer = replace(proprio_normalizer, action_min=stats.action_min, action_max=stats.action_max,
                                          space="joints")
            parts: dict[str, list[np.ndarray]] = {}
            predicted = []
            for d, g in enumerate(tqdm(groups, desc="head samples", disable=quiet, dynamic_ncols=True)):
                arrays, used = self._demo(g, horizon, overlay_size, d)
                predicted.append(used)
                for k, v in arrays.items():
                    parts.setdefault(k, []).append(v)
        finally:
            for f in files:
                f.close()
        raw = parts.pop("raw_actions")  # (T, H, A) per demo, unnormalized
        if not keep_action_range and self.action_space != "joints":  # the range of the demos' own chunks
            picked = np.concatenate(raw if stats_demos is None else [raw[d] for d in stats_demos])
            self.normalizer = replace(proprio_normalizer, action_min=picked.min(axis=(0, 1)),
                                      action_max=picked.max(axis=(0, 1)), space=self.action_space)
        parts["actions"] = [self.normalizer.normalize_actions(r) for r in raw]
        self.demo_index = np.concatenate([np.full(len(a), d) for d, a in enumerate(parts["actions"])])
        self.arrays = {k: np.concatenate(v) for k, v in parts.items()}
        self.predicted = np.concatenate(predicted)

    def _predicted_chains(self, g: h5py.Group, steps: np.ndarray, cam: str, wh: tuple[int, int],
                          proprio: np.ndarray, batch: int = 64
                          ) -> dict[int, tuple[dict[str, np.ndarray], AffordanceChain]]:
        """For each of `steps`: the chain `chain_policy` predicts from the step's observation history
        (as `agent.PolicyAgent` feeds it: the same cameras, history and normalization), as the head
        reads it (normalized geometry and selection) and in pixels (for the overlay and lifting).
        `proprio` (T, 16): the demo's, as recorded."""
        from coa_hybrid.agents.learned import chain_to_pixels

        policy = self.chain_policy
        n_obs, T = policy.cfg.n_obs, len(proprio)
        rgb = {c: g["obs"][f"{c}_rgb"][()] for c in self.cameras}
        proprio = self.proprio_normalizer.normalize_proprio(proprio).astype(np.float32)
        words, pad = self.tokenizer.encode([str(g.attrs["instruction"])])
        out = {}
        for i in range(0, len(steps), batch):
            chunk = steps[i: i + batch]
            hist = np.clip(chunk[:, None] + np.arange(-n_obs + 1, 1)[None], 0, T - 1)  # (B, n_obs)
            images = np.stack([rgb[c][hist] for c in self.cameras], axis=2)  # (B, n_obs, n_cam, H, W, 3)
            with torch.no_grad():
                context = policy.encode(torch.from_numpy(images).permute(0, 1, 2, 5, 3, 4).float() / 255.0,
                                        torch.from_numpy(proprio[hist]), words.expand(len(chunk), -1),
                                        pad.expand(len(chunk), -1))
                chain = policy.predict_chain(context)
            for j, t in enumerate(chunk):
                fields = {"select_mask": chain.select[j].numpy(), "box": chain.box[j].numpy(),
                          "grasp": chain.grasp[j].numpy(), "spatial": chain.spatial[j].numpy(),
                          "movement": chain.movement[j].numpy(), "spatial_valid": chain.spatial_valid[j].numpy()}
                out[int(t)] = (fields, chain_to_pixels(chain, j, wh, cam, "object"))
        return out

    def _demo(self, g: h5py.Group, horizon: int, overlay_size: int | None, d: int
              ) -> tuple[dict[str, np.ndarray], np.ndarray]:
        cam = str(g.attrs["label_camera"])
        actions, proprio = g["actions"][()], g["obs"]["proprio"][()]
        depth, poses = g["obs"][f"{cam}_depth"][()], g["obs"][f"{cam}_T_world_cam"][()]
        frames = g["obs"][f"{cam}_rgb"][()] if overlay_size else None
        h, w = depth.shape[1:]
        K = np.asarray(g.attrs[f"{cam}_K"], dtype=float)
        T = len(actions)
        texts = [v.decode() if isinstance(v, bytes) else str(v) for v in g["affordance"]["text"][()]]
        out = chain_fields(g["affordance"], slice(None), np.array([w, h], dtype=np.float32))
        out["select_mask"] = g["affordance"]["select_mask"][()].astype(bool)
        chunks = np.minimum(np.arange(T)[:, None] + np.arange(horizon)[None], T - 1)  # (T, H) action rows
        if self.action_space == "joints":
            out["raw_actions"] = np.stack([relative_joints(actions[chunks[t]], proprio[t, :7]) for t in range(T)])
        else:  # TCP actions: every target's and step's pose once, each chunk anchored on its step's chain
            target_p, target_R = action_space.tcp_poses(actions)
            now_p = action_space.tcp_poses(proprio)[0]
            raw = np.empty((T, horizon, ACTION_SPACES["tcp"]))
        used = np.zeros(T, dtype=bool)
        pred = {}
        if self.predicted_fraction > 0:
            used = np.random.default_rng([self.seed, d, 0xC4A1]).random(T) < self.predicted_fraction
            pred = self._predicted_chains(g, np.flatnonzero(used), cam, (w, h), proprio)
            for t, (fields, _) in pred.items():
                for k, v in fields.items():
                    out[k][t] = v
        states, drawn = [], []
        for t in range(T):
            chain = pred[t][1] if t in pred else parse(texts[t], camera=cam).chain
            camera = PinholeCamera(cam, K, poses[t].astype(float), w, h)
            states.append(head_state_features(proprio[t], self.proprio_normalizer, chain, camera, depth[t],
                                              self.head_features))
            if self.action_space == "tcp":
                c = chunks[t]
                raw[t] = action_space.encode(target_p[c], target_R[c], actions[c, 7], now_p[t],
                                             chain_anchor(chain, camera, depth[t], now_p[t]))
            if frames is not None:
                drawn.append(draw_chain(frames[t].copy(), chain))
        out["head_state"] = np.stack(states)
        if self.action_space == "tcp":
            out["raw_actions"] = raw
        if frames is not None:
            img = torch.from_numpy(np.stack(drawn)).permute(0, 3, 1, 2).float()
            if img.shape[-1] != overlay_size or img.shape[-2] != overlay_size:  # as models.vit.PatchEncoder does
                img = torch.nn.functional.interpolate(img, size=(overlay_size, overlay_size), mode="bilinear",
                                                      align_corners=False, antialias=True)
            out["overlay"] = img.round().clamp(0, 255).to(torch.uint8).numpy()
        return out, used

    def __len__(self) -> int:
        return len(self.arrays["actions"])

    def batch(self, idx: np.ndarray) -> dict[str, torch.Tensor]:
        out = {k: torch.from_numpy(v[idx]) for k, v in self.arrays.items()}
        if "overlay" in out:
            out["overlay"] = out["overlay"].float() / 255.0
        return out


class DemoWindows(Dataset):
    """Windows of observation history + action chunk + chain of datasets written by `collect`.

    `paths`: one file or several (e.g. CleanTrash with and without the pot); `demos`: indices
    into the demos of all files in order (file 0's demos first); `normalizer`: the statistics to
    normalize with (those a trained backbone saw), instead of these demos' own."""

    def __init__(self, paths: Path | Sequence[Path], *, n_obs: int = 2, horizon: int = 8,
                 cameras: Sequence[str] = ("front", "wrist"), demos: Sequence[int] | None = None, overlay: bool = True,
                 normalizer: Normalizer | None = None):
        if n_obs < 1 or horizon < 1:
            raise ValueError(f"n_obs and horizon must be >= 1, got {n_obs} and {horizon}")
        self.paths = (Path(paths),) if isinstance(paths, (str, Path)) else tuple(Path(p) for p in paths)
        if not self.paths:
            raise UserInputError("no dataset given")
        self.n_obs, self.horizon, self.cameras, self.overlay = n_obs, horizon, tuple(cameras), overlay
        files: list[h5py.File] = []
        try:
            files.extend(open_dataset(p) for p in self.paths)
            keys = [(i, n) for i, f in enumerate(files) for n in demo_names(f)]
            self.demos_per_file = [sum(1 for i, _ in keys if i == k) for k in range(len(files))]
            if demos is not None:
                bad = [d for d in demos if not 0 <= d < len(keys)]
                if bad:
                    raise UserInputError(f"demo indices {bad} out of range [0, {len(keys) - 1}]")
                keys = [keys[d] for d in demos]
            if not keys:
                raise UserInputError(f"{', '.join(map(str, self.paths))} hold no demos")
            groups = {k: files[k[0]]["data"][k[1]] for k in keys}
            first = groups[keys[0]]
            have = {k[: -len("_rgb")] for k in first["obs"] if k.endswith("_rgb")}
            missing = [c for c in self.cameras if c not in have]
            if missing:
                raise UserInputError(f"cameras {missing} not in the dataset; it has {sorted(have)}")
            self.normalizer = normalizer or Normalizer.relative_from_demos(list(groups.values()), horizon)
            self.label_camera = {k: str(g.attrs["label_camera"]) for k, g in groups.items()}
            self.instruction = {k: str(g.attrs["instruction"]) for k, g in groups.items()}
            self.record_every = int(first.attrs["record_every"])
            cam = self.label_camera[keys[0]]
            h, w = first["obs"][f"{cam}_rgb"].shape[1:3]
            self.image_wh = np.array([w, h], dtype=np.float32)
            for k, g in groups.items():
                if int(g.attrs["record_every"]) != self.record_every or g["obs"][f"{cam}_rgb"].shape[1:3] != (h, w):
                    raise UserInputError(f"demo {k[1]} of {self.paths[k[0]]} was recorded at another rate or image "
                                         "size than the first demo; train on datasets collected alike")
            self.lengths = {k: int(g["actions"].shape[0]) for k, g in groups.items()}
        finally:
            for f in files:
                f.close()
        self.index = [(k, t) for k in keys for t in range(self.lengths[k])]
        self._files: dict[int, h5py.File] = {}

    def __len__(self) -> int:
        return len(self.index)

    def selection_groups(self, shut_width: float, open_width: float) -> np.ndarray:
        """(len,) an integer group per window: its selection label and whether the fingers are
        shut (closer than shut_width [m]), part-closed or open (wider than open_width): what
        `train --stage select` balances, since a hand shut on nothing is rare in any demo.
        -1 for a window whose label contradicts the fingers: the object "held", yet the fingers
        shut (it slipped out, or a DAgger round before the holding fix took an empty hand for a
        grasp)."""
        keys: dict[tuple, int] = {}
        out = np.empty(len(self.index), dtype=np.int64)
        files = {i: h5py.File(p, "r") for i, p in enumerate(self.paths)}
        try:
            i = 0
            for key in dict.fromkeys(k for k, _ in self.index):
                g = files[key[0]]["data"][key[1]]
                sel = g["affordance"]["select_mask"][()].astype(bool)
                held = np.array([s in (b"held", "held") for s in g["affordance"]["object_status"][()]])
                p = g["obs"]["proprio"][()]
                width = p[:, 7] + p[:, 8]
                fingers = np.where(width < shut_width, 0, np.where(width > open_width, 2, 1))
                for t in range(self.lengths[key]):
                    contradicts = held[t] and fingers[t] == 0
                    out[i] = -1 if contradicts else keys.setdefault((*sel[t].tolist(), int(fingers[t])), len(keys))
                    i += 1
        finally:
            for f in files.values():
                f.close()
        return out

    def _group(self, key: tuple[int, str]) -> h5py.Group:
        if key[0] not in self._files:  # opened lazily: one handle per worker process
            self._files[key[0]] = h5py.File(self.paths[key[0]], "r")
        return self._files[key[0]]["data"][key[1]]

    def __getitem__(self, i: int) -> dict:
        key, t = self.index[i]
        g = self._group(key)
        T = self.lengths[key]
        obs_t = np.clip(np.arange(t - self.n_obs + 1, t + 1), 0, T - 1)
        act_t = np.clip(np.arange(t, t + self.horizon), 0, T - 1)
        rgb = np.stack([_rows(g["obs"][f"{c}_rgb"], obs_t) for c in self.cameras], axis=1)  # (n_obs, n_cam, H, W, 3)
        text = g["affordance"]["text"][t]
        text = text.decode() if isinstance(text, bytes) else str(text)
        item = {
            "rgb": torch.from_numpy(rgb).permute(0, 1, 4, 2, 3).float() / 255.0,
            "proprio": torch.from_numpy(self.normalizer.normalize_proprio(_rows(g["obs"]["proprio"], obs_t))),
            "actions": torch.from_numpy(self.normalizer.to_relative(_rows(g["actions"], act_t),
                                                                    g["obs"]["proprio"][t, :7])),
            "select_mask": torch.from_numpy(g["affordance"]["select_mask"][t].astype(bool)),
            "text": text,
            "instruction": self.instruction[key],
        }
        item.update({k: torch.from_numpy(v) for k, v in chain_fields(g["affordance"], t, self.image_wh).items()})
        if self.overlay:
            cam = self.label_camera[key]
            frame = g["obs"][f"{cam}_rgb"][t].copy()
            draw_chain(frame, parse(text, camera=cam).chain)
            item["overlay"] = torch.from_numpy(frame).permute(2, 0, 1).float() / 255.0
        return item
