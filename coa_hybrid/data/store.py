"""Demonstration datasets in HDF5 (robomimic / LIBERO-like), one file per collection.

    /data/demo_<i>/obs/<camera>_rgb        (T, H, W, 3) uint8
    /data/demo_<i>/obs/<camera>_depth      (T, H, W) float32 [m]
    /data/demo_<i>/obs/<camera>_T_world_cam (T, 4, 4) float32
    /data/demo_<i>/obs/proprio             (T, 16) float32: q (7), fingers (2), qd (7)
    /data/demo_<i>/actions                 (T, 8) float32: joint targets (7) [rad], gripper width [m]
    /data/demo_<i>/affordance/{object_bbox (T, 4), grasp_points (T, 3, 2), spatial_points (T, k, 2),
                               movement_points (T, m, 2), movement_world (T, m, 3), select_mask (T, 4),
                               text (T,) utf-8, object_status (T,) utf-8: visible | hidden | held | none}
                               pixels of the label camera; NaN where absent
    /data/demo_<i> attrs: task, variant, seed, instruction, success, label_camera, <camera>_K, report (JSON)
    /meta attrs: schema_version, env fingerprint, creation command, task, obstacles, next_seed, ...
    /meta/stats/<key>_{mean,std,min,max}: normalization statistics over every demo

Writes are atomic per demo: a demo is written under a temporary name and renamed when
complete; on opening for collection, unfinished demos are removed, so an interrupted
collection loses at most the demo in progress and resumes where it stopped.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from coa_hybrid.constants import cameras_of
from coa_hybrid.errors import UserInputError

SCHEMA_VERSION = 1
_TMP_PREFIX = "incomplete_"
STAT_KEYS = ("actions", "obs/proprio")


def demo_names(f: h5py.File) -> list[str]:
    """Complete demos, in index order."""
    if "data" not in f:
        return []
    names = [n for n in f["data"] if n.startswith("demo_") and f["data"][n].attrs.get("complete", False)]
    return sorted(names, key=lambda n: int(n.split("_")[1]))


def open_for_collection(path: Path, *, task: str, obstacles: bool, fingerprint: dict[str, Any],
                        command: str, variant: str = "default") -> h5py.File:
    """Open (or create) a collection file; drop unfinished demos; refuse a file of another task
    (or obstacles setting, or scene variant)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        f = h5py.File(path, "a")
    except OSError as exc:
        raise UserInputError(f"cannot open {path} as an HDF5 dataset: {exc}") from None
    meta = f.require_group("meta")
    if "task" in meta.attrs:
        have = (str(meta.attrs["task"]), bool(meta.attrs["obstacles"]), str(meta.attrs.get("variant", "default")))
        if have != (task, obstacles, variant):
            f.close()
            raise UserInputError(f"{path} holds {have[0]} (obstacles={have[1]}, variant {have[2]}) demos; "
                                 f"choose another --out to collect {task} (obstacles={obstacles}, variant {variant})")
    else:
        meta.attrs.update({"schema_version": SCHEMA_VERSION, "task": task, "obstacles": obstacles, "variant": variant,
                           "fingerprint": json.dumps(fingerprint, sort_keys=True), "command": command,
                           "next_seed": -1, "attempted": 0, "rejected": 0})
    data = f.require_group("data")
    for name in list(data):
        if name.startswith(_TMP_PREFIX) or not data[name].attrs.get("complete", False):
            del data[name]
    f.flush()
    return f


def _write_tree(group: h5py.Group, tree: dict[str, Any]) -> None:
    for key, value in tree.items():
        if isinstance(value, dict):
            _write_tree(group.require_group(key), value)
        elif isinstance(value, np.ndarray) and value.dtype == object:
            group.create_dataset(key, data=value.astype(str).tolist(), dtype=h5py.string_dtype("utf-8"))
        else:
            arr = np.asarray(value)
            kw = {"compression": "gzip", "compression_opts": 4, "shuffle": True} if arr.ndim >= 3 else {}
            if arr.ndim >= 3:
                kw["chunks"] = (1, *arr.shape[1:])
            group.create_dataset(key, data=arr, **kw)


def write_demo(f: h5py.File, index: int, arrays: dict[str, Any], attrs: dict[str, Any]) -> str:
    """Write one demo atomically as /data/demo_<index>."""
    data = f["data"]
    name, tmp = f"demo_{index}", f"{_TMP_PREFIX}demo_{index}"
    if name in data:
        raise ValueError(f"{name} already exists")
    if tmp in data:
        del data[tmp]
    g = data.create_group(tmp)
    _write_tree(g, arrays)
    for k, v in attrs.items():
        g.attrs[k] = v
    f.flush()
    data.move(tmp, name)
    data[name].attrs["complete"] = True
    f.flush()
    return name


def update_stats(f: h5py.File) -> dict[str, dict[str, np.ndarray]]:
    """Normalization statistics of actions and proprioception over every demo, stored in /meta/stats."""
    names = demo_names(f)
    stats = {}
    if not names:
        return stats
    meta = f["meta"]
    if "stats" in meta:
        del meta["stats"]
    sg = meta.create_group("stats")
    for key in STAT_KEYS:
        x = np.concatenate([f["data"][n][key][()] for n in names]).astype(np.float64)
        s = {"mean": x.mean(0), "std": x.std(0), "min": x.min(0), "max": x.max(0)}
        stats[key] = s
        for stat, v in s.items():
            sg.create_dataset(f"{key.replace('/', '_')}_{stat}", data=v.astype(np.float32))
    f.flush()
    return stats


def read_stats(f: h5py.File) -> dict[str, dict[str, np.ndarray]]:
    if "stats" not in f["meta"]:
        raise UserInputError("the dataset has no normalization statistics; re-run `coa-hybrid collect` on it")
    sg = f["meta"]["stats"]
    return {key: {s: sg[f"{key.replace('/', '_')}_{s}"][()] for s in ("mean", "std", "min", "max")}
            for key in STAT_KEYS}


def open_dataset(path: Path) -> h5py.File:
    """Open a dataset read-only, with a one-line error for a missing or foreign file."""
    path = Path(path)
    if not path.is_file():
        raise UserInputError(f"no dataset at {path}")
    try:
        f = h5py.File(path, "r")
    except OSError:
        raise UserInputError(f"{path} is not an HDF5 dataset") from None
    if "meta" not in f or f["meta"].attrs.get("schema_version") != SCHEMA_VERSION:
        f.close()
        raise UserInputError(f"{path} is not a coa-hybrid dataset of schema version {SCHEMA_VERSION}")
    try:
        _check_demos(f, path)
    except BaseException:
        f.close()
        raise
    return f


#: the expert's settings each demo records as attributes (named as ExpertConfig's fields)
EXPERT_ATTRS = ("clearance", "perturbation", "travel_height", "wrist_margin")
#: what every demo must hold; the first two must be finite throughout
DEMO_KEYS = ("actions", "obs/proprio", "affordance/select_mask")


def _check_demos(f: h5py.File, path: Path) -> None:
    """A one-line error naming the demo (and the step) that lacks a required array or holds a
    value that is not finite: nothing is trained on a broken demo."""
    for name in demo_names(f):
        demo = f["data"][name]
        for key in DEMO_KEYS:
            if key not in demo:
                raise UserInputError(f"{path}: {name} has no {key}; every demo holds {', '.join(DEMO_KEYS)} "
                                     "(re-collect it with `coa-hybrid collect`)")
        for key in STAT_KEYS:
            x = demo[key][()]
            bad = ~np.isfinite(x.reshape(len(x), -1)).all(axis=1)
            if bad.any():
                raise UserInputError(f"{path}: {name} has a value that is not finite in {key} at step "
                                     f"{int(np.argmax(bad))}; nothing is trained on it (re-collect the demo)")


def _attr(group: h5py.Group, key: str) -> float | None:
    return float(group.attrs[key]) if key in group.attrs else None


def dataset_info(path: Path) -> dict[str, Any]:
    """Demos, steps, mean length, label coverage (share of steps with each affordance) and more."""
    with open_dataset(path) as f:
        names = demo_names(f)
        lengths = [int(f["data"][n]["actions"].shape[0]) for n in names]
        masks = np.concatenate([f["data"][n]["affordance"]["select_mask"][()] for n in names]) if names else \
            np.zeros((0, 4), bool)
        meta = dict(f["meta"].attrs)
        first = f["data"][names[0]] if names else None
        cameras = cameras_of(first["obs"]) if first is not None else []
        image = list(first["obs"][f"{cameras[0]}_rgb"].shape[1:3]) if cameras else []
        return {
            "path": str(path),
            "task": meta.get("task"),
            "obstacles": bool(meta.get("obstacles")),
            "variant": str(meta.get("variant", "default")),
            "demos": len(names),
            "steps": int(sum(lengths)),
            "mean_length": float(np.mean(lengths)) if lengths else 0.0,
            "attempted": int(meta.get("attempted", 0)),
            "rejected": int(meta.get("rejected", 0)),
            "cameras": cameras,
            "image_hw": image,
            "label_coverage": {k: float(masks[:, i].mean()) if len(masks) else 0.0
                               for i, k in enumerate(("object", "grasp", "spatial", "movement"))},
            # how the expert was set when each demo was recorded (None: the demo predates the setting)
            "expert": {k: sorted({_attr(f["data"][n], k) for n in names}, key=lambda v: (v is None, v))
                       for k in EXPERT_ATTRS},
            "file_mb": round(Path(path).stat().st_size / 2**20, 2),
        }


def info_line(info: dict[str, Any]) -> str:
    """`coa-hybrid dataset info`'s line."""
    cov = ", ".join(f"{k} {v:.0%}" for k, v in info["label_coverage"].items())
    expert = ", ".join(f"{k.replace('_', ' ')} {' / '.join('not recorded' if v is None else f'{v:g} {unit}' for v in vs)}"
                       for (k, vs), unit in zip(info["expert"].items(), ("m", "rad", "m", "rad")))
    variant = "" if info["variant"] == "default" else f", variant {info['variant']}"
    return (f"{info['path']}: {info['task']} (obstacles={info['obstacles']}{variant}), {info['demos']} demos, "
            f"{info['steps']} steps, mean length {info['mean_length']:.1f}, cameras {', '.join(info['cameras'])} "
            f"{'x'.join(map(str, info['image_hw']))}, {info['rejected']} of {info['attempted']} episodes rejected, "
            f"label coverage: {cov}, expert: {expert}, {info['file_mb']} MB")
