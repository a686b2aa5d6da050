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
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from coa_hybrid.chain_text import parse
from coa_hybrid.dataset import demo_names, open_dataset
from coa_hybrid.errors import UserInputError
from coa_hybrid.overlay import draw_chain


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
        """Unnormalized relative actions (H, 8) -> absolute joint targets, given the joints q (7,)."""
        a = self.unnormalize_actions(actions)
        a[:, :7] += q
        return a

    def to_relative(self, actions: np.ndarray, q: np.ndarray) -> np.ndarray:
        rel = np.array(actions, dtype=np.float64)
        rel[:, :7] -= q
        return self.normalize_actions(rel)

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
        return {**d, "actions": "relative_joints"}

    @classmethod
    def from_json(cls, d: dict) -> "Normalizer":
        if d.get("actions") != "relative_joints":
            raise ValueError("the checkpoint's actions are not relative joint targets (an older format)")
        return cls(*(np.asarray(d[k], dtype=np.float64) for k in
                     ("action_min", "action_max", "proprio_mean", "proprio_std")))


def _rows(dset: h5py.Dataset, idx: np.ndarray) -> np.ndarray:
    """dset[idx] for sorted indices with repeats (h5py reads a slice; numpy repeats the rows)."""
    lo, hi = int(idx.min()), int(idx.max())
    return dset[lo: hi + 1][idx - lo]


class DemoWindows(Dataset):
    """Windows of observation history + action chunk + chain of datasets written by `collect`.

    `paths`: one file or several (e.g. CleanTrash with and without the pot); `demos`: indices
    into the demos of all files in order (file 0's demos first)."""

    def __init__(self, paths: Path | Sequence[Path], *, n_obs: int = 2, horizon: int = 8,
                 cameras: Sequence[str] = ("front", "wrist"), demos: Sequence[int] | None = None, overlay: bool = True):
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
            self.normalizer = Normalizer.relative_from_demos(list(groups.values()), horizon)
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
        aff = g["affordance"]
        wh = self.image_wh
        box = aff["object_bbox"][t] / np.concatenate([wh, wh])
        spatial = aff["spatial_points"][t] / wh
        item["spatial_valid"] = torch.from_numpy(~np.isnan(spatial[:, 0]))
        for field, value in (("box", box), ("grasp", aff["grasp_points"][t] / wh), ("spatial", spatial),
                             ("movement", aff["movement_points"][t] / wh)):
            item[field] = torch.from_numpy(np.nan_to_num(value.astype(np.float32), nan=0.0))
        if self.overlay:
            cam = self.label_camera[key]
            frame = g["obs"][f"{cam}_rgb"][t].copy()
            draw_chain(frame, parse(text, camera=cam).chain)
            item["overlay"] = torch.from_numpy(frame).permute(2, 0, 1).float() / 255.0
        return item
