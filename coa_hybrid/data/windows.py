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
after it ends (the robot holds still). Normalization comes from the demos (`Normalizer.relative_from_demos`).

`HeadSamples` is the view for training a head that does not see the scene (`train --stage
head`): every step's chain, action chunk, overlay and `head_state` (the robot's state with the
chain's grasp and placement points lifted to 3D, `head_state_features`) held in memory, no
images besides the overlay.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from tqdm import tqdm

from coa_hybrid.affordances.overlay import draw_chain
from coa_hybrid.affordances.tensors import chain_fields, chain_to_pixels
from coa_hybrid.affordances.text import parse
from coa_hybrid.affordances.types import AffordanceChain
from coa_hybrid.constants import PREDICTED_CHAIN_SALT, cameras_of
from coa_hybrid.data.store import demo_names, open_dataset
from coa_hybrid.errors import ConfigError, UserInputError
from coa_hybrid.policy import action_space
from coa_hybrid.policy.features import Normalizer, chain_anchor, head_state_features, relative_joints
from models.config import ACTION_SPACES
from robots.cameras import PinholeCamera


def _rows(dset: h5py.Dataset, idx: np.ndarray) -> np.ndarray:
    """dset[idx] for sorted indices with repeats (h5py reads a slice; numpy repeats the rows)."""
    lo, hi = int(idx.min()), int(idx.max())
    return dset[lo: hi + 1][idx - lo]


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
            raise ConfigError(f"--predicted-chain must be in [0, 1], got {predicted_fraction}")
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
            used = np.random.default_rng([self.seed, d, PREDICTED_CHAIN_SALT]).random(T) < self.predicted_fraction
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
            have = set(cameras_of(first["obs"]))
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
