"""LeRobot v3.0 datasets: export a coa-hybrid HDF5 collection, and import one back.

The layout is lerobot's codebase version v3.0 (the release on the package registry, 0.4.x):

    meta/info.json                 codebase_version, fps, features (dtype, shape, names), paths, totals
    meta/stats.json                min, max, mean, std, count, q01..q99 of the numeric features and videos
    meta/tasks.parquet             the instructions (pandas index) and their task_index
    meta/episodes/chunk-000/file-000.parquet
                                   one row an episode: tasks, length, its rows in data/ and its span in
                                   each video, per-episode stats/<feature>/<stat>
    data/chunk-000/file-000.parquet
                                   one row a frame (10 Hz): the features below and timestamp,
                                   frame_index, episode_index, index, task_index
    videos/observation.images.<camera>/chunk-000/file-000.mp4
                                   the camera's frames, episodes one after another (H.264, yuv420p)
    meta/coa_hybrid.json           what LeRobot has no place for: the file's and each demo's attributes
                                   (seed, intrinsics, the safety report, ...) so that import is lossless

Features (HDF5 key -> LeRobot name): obs/proprio -> observation.state (16), actions -> action (8),
obs/<camera>_rgb -> observation.images.<camera> (video), obs/<camera>_depth ->
observation.depth.<camera> (H, W) [m], obs/<camera>_T_world_cam -> observation.camera_pose.<camera>
(4, 4), affordance/<label> -> affordance.<label> (the four labels, the chain text, the object status).
Files roll over to the next file index past DATA_FILE_MB / VIDEO_FILE_MB, as lerobot's writer does.
"""

from __future__ import annotations

import json
import shutil
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from coa_hybrid.constants import cameras_of
from coa_hybrid.errors import UserInputError

CODEBASE_VERSION = "v3.0"
ROBOT_TYPE = "franka_panda"
CHUNKS_SIZE, DATA_FILE_MB, VIDEO_FILE_MB = 1000, 100, 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
#: the video encoding: H.264 in yuv420p, a key frame every 2 frames (lerobot's g=2, for seeking)
VIDEO_CODEC, VIDEO_PIX_FMT, VIDEO_OPTIONS = "libx264", "yuv420p", {"crf": "12", "g": "2", "preset": "medium"}
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
STATE, ACTION = "observation.state", "action"
DEFAULT_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
LABELS = ("object_bbox", "grasp_points", "spatial_points", "movement_points", "movement_world", "select_mask")
LABEL_TEXTS = ("text", "object_status")
FORMATS = ("lerobot",)
SIDECAR = "meta/coa_hybrid.json"


def _video_key(camera: str) -> str:
    return f"observation.images.{camera}"


def _imports():
    try:
        import av
        import pandas
        import pyarrow
        import pyarrow.parquet
    except ImportError as exc:
        raise UserInputError(f"the LeRobot format needs the [formats] extra (pip install -e '.[formats]'): "
                             f"{exc.name} is missing") from None
    return av, pandas, pyarrow, pyarrow.parquet


def _names() -> dict[str, list[str]]:
    from robots.limits import FINGER_JOINT_NAMES, JOINT_NAMES

    return {STATE: [*JOINT_NAMES, *FINGER_JOINT_NAMES, *(f"{j}_velocity" for j in JOINT_NAMES)],
            ACTION: [*(f"{j}_target" for j in JOINT_NAMES), "gripper_width"],
            "affordance.object_bbox": ["x0", "y0", "x1", "y1"],
            "affordance.select_mask": ["object", "grasp", "spatial", "movement"]}


def _columns(demo) -> dict[str, np.ndarray]:
    """One demo's frame features (LeRobot name -> (T, ...) array), videos excluded."""
    cams = cameras_of(demo["obs"])
    cols = {STATE: demo["obs/proprio"][()], ACTION: demo["actions"][()]}
    for c in cams:
        cols[f"observation.depth.{c}"] = demo[f"obs/{c}_depth"][()]
        cols[f"observation.camera_pose.{c}"] = demo[f"obs/{c}_T_world_cam"][()]
    for k in LABELS:
        cols[f"affordance.{k}"] = demo[f"affordance/{k}"][()]
    for k in LABEL_TEXTS:
        cols[f"affordance.{k}"] = demo[f"affordance/{k}"].asstr()[()].astype(object)
    return cols


def _feature(name: str, x: np.ndarray) -> dict[str, Any]:
    dtype = "string" if x.dtype == object else "bool" if x.dtype == bool else str(x.dtype)
    shape = [1] if x.ndim == 1 else list(x.shape[1:])
    return {"dtype": dtype, "shape": shape, "names": _names().get(name)}


def _arrow_type(pa, x: np.ndarray):
    """The Arrow type lerobot's (Hugging Face datasets') features store: Value, Sequence(length) or
    ArrayND as nested lists."""
    if x.dtype == object:
        return pa.string()
    t = pa.from_numpy_dtype(x.dtype)
    for n in reversed(x.shape[1:]):
        t = pa.list_(t, n) if x.ndim == 2 else pa.list_(t)
    return t


def _arrow_column(pa, x: np.ndarray):
    if x.dtype == object or x.ndim == 1:
        return pa.array(list(x) if x.dtype == object else x, type=_arrow_type(pa, x))
    flat = pa.array(x.reshape(-1))
    for n in reversed(x.shape[1:]):
        flat = pa.FixedSizeListArray.from_arrays(flat, n) if x.ndim == 2 else \
            pa.ListArray.from_arrays(pa.array(np.arange(0, len(flat) + 1, n, dtype=np.int32)), flat)
    return flat


def _stats(x: np.ndarray, image: bool = False) -> dict[str, np.ndarray]:
    """lerobot's per-episode statistics: over frames (and pixels, per channel in [0, 1], for videos)."""
    if image:
        x = x.astype(np.float64).transpose(0, 3, 1, 2) / 255.0  # (T, 3, H, W)
        axis, keep = (0, 2, 3), True
    else:
        x, axis, keep = x.astype(np.float64), 0, x.ndim == 1
    out = {"min": np.nanmin(x, axis=axis, keepdims=keep), "max": np.nanmax(x, axis=axis, keepdims=keep),
           "mean": np.nanmean(x, axis=axis, keepdims=keep), "std": np.nanstd(x, axis=axis, keepdims=keep)}
    for q in QUANTILES:
        out[f"q{int(round(q * 100)):02d}"] = np.nanquantile(x, q, axis=axis, keepdims=keep)
    if image:
        out = {k: v[0] for k, v in out.items()}
    elif keep:
        out = {k: v.reshape(1) for k, v in out.items()}
    out["count"] = np.array([len(x)])
    return out


def _aggregate(per_episode: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """lerobot's aggregate_stats: extremes of extremes, pooled mean and variance, count-weighted quantiles."""
    n = np.array([float(s["count"][0]) for s in per_episode])
    w = n / n.sum()
    mean = sum(wi * s["mean"] for wi, s in zip(w, per_episode))
    var = sum(wi * (s["std"] ** 2 + (s["mean"] - mean) ** 2) for wi, s in zip(w, per_episode))
    out = {"min": np.min([s["min"] for s in per_episode], axis=0), "max": np.max([s["max"] for s in per_episode], axis=0),
           "mean": mean, "std": np.sqrt(var), "count": np.array([int(n.sum())])}
    for k in per_episode[0]:
        if k.startswith("q"):
            out[k] = sum(wi * s[k] for wi, s in zip(w, per_episode))
    return out


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, bytes):
        return v.decode()
    return v


class _Rolling:
    """Files of one kind (a parquet stream or a camera's video) that roll over past a size."""

    def __init__(self, root: Path, pattern: str, limit_mb: float, **fmt):
        self.root, self.pattern, self.limit, self.fmt = root, pattern, limit_mb * 2**20, fmt
        self.chunk = self.file = 0
        self.handle = None

    @property
    def path(self) -> Path:
        return self.root / self.pattern.format(chunk_index=self.chunk, file_index=self.file, **self.fmt)

    def where(self, open_new) -> tuple[int, int]:
        """The (chunk, file) the next episode goes to: the open file unless it is past the limit."""
        if self.handle is not None and self.path.stat().st_size >= self.limit:
            self.close()
            self.file += 1
            if self.file >= CHUNKS_SIZE:
                self.chunk, self.file = self.chunk + 1, 0
        if self.handle is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.handle = open_new(self.path)
            self.frames = 0
        return self.chunk, self.file

    def close(self) -> None:
        if self.handle is not None:
            self.handle.close()
            self.handle = None


class _Video:
    """One camera's mp4 being written: frames at FPS, the pts counting on across episodes."""

    def __init__(self, av, path: Path, fps: int, width: int, height: int):
        self.container = av.open(str(path), "w")
        self.stream = self.container.add_stream(VIDEO_CODEC, rate=fps, options=dict(VIDEO_OPTIONS))
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, VIDEO_PIX_FMT
        self.stream.time_base = Fraction(1, fps)
        self.av, self.pts = av, 0

    def write(self, frames: np.ndarray) -> None:
        for img in frames:
            frame = self.av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = self.pts
            self.pts += 1
            self.container.mux(self.stream.encode(frame))

    def close(self) -> None:
        self.container.mux(self.stream.encode(None))
        self.container.close()


def _video_info(av, path: Path) -> dict[str, Any]:
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        return {"video.height": s.height, "video.width": s.width, "video.codec": s.codec.canonical_name,
                "video.pix_fmt": s.pix_fmt, "video.is_depth_map": False, "video.fps": int(s.base_rate),
                "video.channels": 3, "has_audio": False}


def _frame_table(pa, cols: dict[str, np.ndarray], episode: int, start: int, task_index: int, fps: int):
    n = len(cols[STATE])
    fields = {k: _arrow_column(pa, v) for k, v in cols.items()}
    fields["timestamp"] = pa.array((np.arange(n) / fps).astype(np.float32))
    fields["frame_index"] = pa.array(np.arange(n, dtype=np.int64))
    fields["episode_index"] = pa.array(np.full(n, episode, dtype=np.int64))
    fields["index"] = pa.array(np.arange(start, start + n, dtype=np.int64))
    fields["task_index"] = pa.array(np.full(n, task_index, dtype=np.int64))
    return pa.table(fields)


def _flatten_stats(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, list]:
    return {f"stats/{k}/{s}": v.tolist() for k, st in stats.items() for s, v in st.items()}


def export_lerobot(source: Path, out: Path, *, fps: int = 10, progress: bool = True) -> dict[str, Any]:
    """Write the HDF5 collection `source` as a LeRobot v3.0 dataset in the new folder `out` (written
    beside it under a temporary name and renamed when complete). Returns info.json's content."""
    from tqdm import tqdm

    from coa_hybrid.data.store import demo_names, open_dataset

    av, pd, pa, pq = _imports()
    out = Path(out)
    if out.exists():
        raise UserInputError(f"{out} exists; choose a new folder for --out (nothing was written)")
    tmp = out.with_name(f".{out.name}.incomplete")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        with open_dataset(source) as f:
            info = _export(f, demo_names(f), tmp, fps, (av, pd, pa, pq), tqdm, progress)
        tmp.rename(out)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise UserInputError(f"cannot write {out}: {exc.strerror or exc}") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return info


def _export(f, names: list[str], root: Path, fps: int, libs, tqdm, progress: bool) -> dict[str, Any]:
    av, pd, pa, pq = libs
    if not names:
        raise UserInputError(f"{f.filename} holds no complete demo; nothing to export")
    first = f["data"][names[0]]
    cams = cameras_of(first["obs"])
    h, w = first[f"obs/{cams[0]}_rgb"].shape[1:3]
    data = _Rolling(root, DATA_PATH, DATA_FILE_MB)
    videos = {c: _Rolling(root, VIDEO_PATH, VIDEO_FILE_MB, video_key=_video_key(c)) for c in cams}
    tasks: dict[str, int] = {}
    episodes, stats, sidecar, features, total = [], [], [], {}, 0
    try:
        for e, name in enumerate(tqdm(names, desc="export", unit="demo", disable=not progress)):
            demo = f["data"][name]
            cols = _columns(demo)
            n = len(cols[STATE])
            instruction = str(demo.attrs["instruction"])
            task_index = tasks.setdefault(instruction, len(tasks))
            table = _frame_table(pa, cols, e, total, task_index, fps)
            chunk, file = data.where(lambda p: pq.ParquetWriter(p, table.schema, compression="zstd"))
            data.handle.write_table(table)
            row = {"episode_index": e, "tasks": [instruction], "length": n,
                   "data/chunk_index": chunk, "data/file_index": file,
                   "dataset_from_index": total, "dataset_to_index": total + n}
            ep_stats = {k: _stats(v) for k, v in cols.items() if v.dtype != object and v.ndim == 2}
            for c in cams:
                frames = demo[f"obs/{c}_rgb"][()]
                vc, vf = videos[c].where(lambda p: _Video(av, p, fps, w, h))
                start = videos[c].frames / fps
                videos[c].handle.write(frames)
                videos[c].frames += n
                key = _video_key(c)
                row.update({f"videos/{key}/chunk_index": vc, f"videos/{key}/file_index": vf,
                            f"videos/{key}/from_timestamp": start, f"videos/{key}/to_timestamp": start + n / fps})
                ep_stats[key] = _stats(frames, image=True)
            row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0, **_flatten_stats(ep_stats)})
            episodes.append(row)
            stats.append(ep_stats)
            sidecar.append({k: _jsonable(v) for k, v in demo.attrs.items()})
            features = features or {k: _feature(k, v) for k, v in cols.items()}
            total += n
    finally:
        data.close()
        for v in videos.values():
            v.close()
    for c in cams:
        features[_video_key(c)] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                                   "info": _video_info(av, root / VIDEO_PATH.format(
                                       video_key=_video_key(c), chunk_index=0, file_index=0))}
    for k in DEFAULT_FEATURES:
        features[k] = {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None}
    p = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    p.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episodes), p, compression="zstd")
    pd.DataFrame({"task_index": list(tasks.values())}, index=list(tasks)).to_parquet(root / "meta/tasks.parquet")
    agg = {k: _aggregate([s[k] for s in stats]) for k in stats[0]}
    _write_json(root / "meta/stats.json", {k: {s: v.tolist() for s, v in st.items()} for k, st in agg.items()})
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": ROBOT_TYPE, "total_episodes": len(names),
            "total_frames": total, "total_tasks": len(tasks), "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILE_MB, "video_files_size_in_mb": VIDEO_FILE_MB, "fps": fps,
            "splits": {"train": f"0:{len(names)}"}, "data_path": DATA_PATH, "video_path": VIDEO_PATH,
            "features": features}
    _write_json(root / "meta/info.json", info)
    _write_json(root / SIDECAR, {"source": Path(f.filename).name,
                                 "meta": {k: _jsonable(v) for k, v in f["meta"].attrs.items()}, "episodes": sidecar})
    return info


def _write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")


#: the label arrays an imported demo gets when the LeRobot dataset has none (absent: NaN, unselected)
ABSENT_LABELS = {"object_bbox": (4,), "grasp_points": (3, 2), "spatial_points": (3, 2), "movement_points": (8, 2),
                 "movement_world": (8, 3)}


def _check_info(root: Path) -> dict[str, Any]:
    path = root / "meta/info.json"
    if not path.is_file():
        raise UserInputError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    info = json.loads(path.read_text())
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise UserInputError(f"{root} is a LeRobot {info.get('codebase_version')} dataset; import reads "
                             f"{CODEBASE_VERSION} (convert it with lerobot's convert_dataset_v21_to_v30)")
    feats = info["features"]
    for key, shape in ((STATE, [16]), (ACTION, [8])):
        if list(feats.get(key, {}).get("shape", [])) != shape:
            raise UserInputError(f"{root}: {key} must be a feature of shape {shape} (the Panda's "
                                 f"{'q, fingers, qd' if key == STATE else '7 joint targets and gripper width'})")
    if not any(v["dtype"] == "video" for v in feats.values()):
        raise UserInputError(f"{root} has no video feature (observation.images.<camera>)")
    if info["fps"] != 10:
        raise UserInputError(f"{root} is recorded at {info['fps']} fps; the policy runs at 10")
    return info


def _decode(av, path: Path, start: float, n: int, fps: int) -> np.ndarray:
    """Frames start .. start + n/fps of a video, each found by its timestamp."""
    out = [None] * n
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        c.seek(int(start / s.time_base), stream=s, backward=True, any_frame=False)
        for frame in c.decode(s):
            k = int(round((float(frame.pts * s.time_base) - start) * fps))
            if k >= n:
                break
            if k >= 0:
                out[k] = frame.to_ndarray(format="rgb24")
    missing = [k for k, x in enumerate(out) if x is None]
    if missing:
        raise UserInputError(f"{path} has no frame at {start + missing[0] / fps:.3f} s ({len(missing)} missing)")
    return np.stack(out)


def _numpy(column, shape: list[int]) -> np.ndarray:
    if str(column.type) == "string":
        return np.array(column.to_pylist(), dtype=object)
    flat = column.combine_chunks()
    while str(flat.type).startswith(("list", "fixed_size_list")):  # nested lists down to the values
        flat = flat.flatten()
    x = flat.to_numpy(zero_copy_only=False)
    return x.reshape(len(column), *shape) if shape != [1] else x


def import_lerobot(root: Path, out: Path, *, task: str | None = None, obstacles: bool = False,
                   command: str = "", progress: bool = True) -> dict[str, Any]:
    """Write the LeRobot v3.0 dataset at `root` as a coa-hybrid HDF5 collection at the new path `out`.
    A dataset this project exported comes back whole (its meta/coa_hybrid.json); another one needs
    `task` (and `obstacles`), and its demos carry what it holds: no depth, no labels where it has none."""
    from tqdm import tqdm

    from coa_hybrid.data.store import open_for_collection, update_stats, write_demo
    from coa_hybrid.evaluation.runner import environment_info, git_sha

    av, pd, pa, pq = _imports()
    root, out = Path(root), Path(out)
    info = _check_info(root)
    if out.exists():
        raise UserInputError(f"{out} exists; choose a new file for --out (nothing was written)")
    side = json.loads((root / SIDECAR).read_text()) if (root / SIDECAR).is_file() else None
    meta = side["meta"] if side else None
    if meta is None and task is None:
        raise UserInputError(f"{root} was not exported by coa-hybrid: name its task with --task")
    task, obstacles = (meta["task"], bool(meta["obstacles"])) if meta else (task, obstacles)
    episodes = pq.read_table(sorted((root / "meta/episodes").glob("*/*.parquet"))).to_pylist()
    tmp = out.with_name(f".{out.name}.incomplete")
    tmp.unlink(missing_ok=True)
    try:
        f = open_for_collection(tmp, task=task, obstacles=obstacles, fingerprint={**environment_info(), "git_sha": git_sha()},
                                command=command or (meta or {}).get("command", ""))
        with f:
            for i, ep in enumerate(tqdm(episodes, desc="import", unit="demo", disable=not progress)):
                arrays = _episode_arrays(root, info, ep, av, pq)
                attrs = side["episodes"][i] if side else _foreign_attrs(task, obstacles, ep, arrays)
                attrs = {k: np.asarray(v) if isinstance(v, list) else v for k, v in attrs.items() if k != "complete"}
                write_demo(f, i, arrays, attrs)
            f["meta"].attrs.update({**(meta or {}), "imported_from": str(root)})
            update_stats(f)
        tmp.rename(out)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise UserInputError(f"cannot write {out}: {exc.strerror or exc}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return {"demos": len(episodes), "steps": sum(int(e["length"]) for e in episodes), "path": str(out),
            "labelled": all(f"affordance.{k}" in info["features"] for k in LABELS)}


def _episode_arrays(root: Path, info: dict, ep: dict, av, pq) -> dict[str, Any]:
    feats, fps, n = info["features"], int(info["fps"]), int(ep["length"])
    path = root / info["data_path"].format(chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"])
    table = pq.read_table(path, filters=[("episode_index", "=", int(ep["episode_index"]))])
    table = table.sort_by("frame_index")
    col = {k: _numpy(table[k], list(v["shape"])) for k, v in feats.items() if k in table.column_names}
    obs = {"proprio": col[STATE].astype(np.float32)}
    for key, v in feats.items():
        if v["dtype"] == "video":
            cam = key.rsplit(".", 1)[-1]
            vp = root / info["video_path"].format(video_key=key, chunk_index=ep[f"videos/{key}/chunk_index"],
                                                  file_index=ep[f"videos/{key}/file_index"])
            obs[f"{cam}_rgb"] = _decode(av, vp, float(ep[f"videos/{key}/from_timestamp"]), n, fps)
        elif key.startswith("observation.depth."):
            obs[f"{key.rsplit('.', 1)[-1]}_depth"] = col[key].astype(np.float32)
        elif key.startswith("observation.camera_pose."):
            obs[f"{key.rsplit('.', 1)[-1]}_T_world_cam"] = col[key].astype(np.float32)
    aff = {}
    for k in LABELS + LABEL_TEXTS:
        name = f"affordance.{k}"
        if name in col:
            aff[k] = col[name]
        elif k in ABSENT_LABELS:
            aff[k] = np.full((n, *ABSENT_LABELS[k]), np.nan, np.float32)
        else:
            aff[k] = np.zeros((n, 4), bool) if k == "select_mask" else \
                np.array(["none" if k == "object_status" else ""] * n, dtype=object)
    return {"obs": obs, "actions": col[ACTION].astype(np.float32), "affordance": aff}


def _foreign_attrs(task: str, obstacles: bool, ep: dict, arrays: dict) -> dict[str, Any]:
    from coa_hybrid.constants import CONTROL_DT

    cams = cameras_of(arrays["obs"])
    return {"task": task, "variant": "default", "obstacles": obstacles, "seed": -1,
            "instruction": str(ep["tasks"][0]), "success": True, "label_camera": cams[0],
            "record_every": int(round(0.1 / CONTROL_DT)), "control_dt": CONTROL_DT}
