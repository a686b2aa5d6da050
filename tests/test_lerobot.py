"""LeRobot v3.0 export and import: the round trip, lerobot's schema, roll-over, foreign datasets.

lerobot itself cannot be installed beside the pinned CPU torch (0.4.x needs torch < 2.11 and imports
torchvision, which fails beside torch 2.13's CPU build), so the export is read here the way
`LeRobotDataset` reads it: info.json's features become Hugging Face `datasets` features
(lerobot.datasets.utils.get_hf_features_from_features), the frames load with
`datasets.Dataset.from_parquet`, the tasks with pandas, each episode's video span by timestamps.
"""

import json
import shutil

import h5py
import numpy as np
import pytest

import av
import datasets
import pandas as pd
import pyarrow.parquet as pq

import coa_hybrid.data.lerobot as lr
from coa_hybrid.cli import main
from coa_hybrid.data.store import demo_names


@pytest.fixture(scope="module")
def exported(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot") / "ct"
    assert main(["dataset", "export", str(data), "--format", "lerobot", "--out", str(out), "--quiet"]) == 0
    return out


def _hf_features(features: dict) -> datasets.Features:
    """lerobot.datasets.utils.get_hf_features_from_features (lerobot 0.4.4), as it is."""
    out = {}
    for key, ft in features.items():
        shape = tuple(ft["shape"])
        if ft["dtype"] == "video":
            continue
        if shape == (1,):
            out[key] = datasets.Value(dtype=ft["dtype"])
        elif len(shape) == 1:
            out[key] = datasets.Sequence(length=shape[0], feature=datasets.Value(dtype=ft["dtype"]))
        else:
            out[key] = getattr(datasets, f"Array{len(shape)}D")(shape=shape, dtype=ft["dtype"])
    return datasets.Features(out)


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    if a.dtype.kind in "fc":
        return a.shape == b.shape and np.array_equal(a, b, equal_nan=True)
    return a.shape == b.shape and bool((a == b).all())


def test_export_loads_as_lerobot_reads_it(exported, data, tmp_path):
    info = json.loads((exported / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10
    for key in ("robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size", "data_files_size_in_mb",
                "video_files_size_in_mb", "splits", "data_path", "video_path", "features"):
        assert key in info
    feats = info["features"]
    assert feats["observation.state"]["shape"] == [16] and feats["action"]["shape"] == [8]
    assert feats["observation.images.front"]["dtype"] == "video"
    assert feats["observation.images.front"]["info"]["video.codec"] == "h264"
    assert all("/" not in k for k in feats)  # lerobot refuses '/' in feature names
    frames = datasets.Dataset.from_parquet(sorted(str(p) for p in (exported / "data").glob("*/*.parquet")),
                                           features=_hf_features(feats), cache_dir=str(tmp_path / "hf"))
    assert len(frames) == info["total_frames"]
    episodes = datasets.Dataset.from_parquet(sorted(str(p) for p in (exported / "meta/episodes").glob("*/*.parquet")),
                                             cache_dir=str(tmp_path / "hf"))
    tasks = pd.read_parquet(exported / "meta/tasks.parquet")
    stats = json.loads((exported / "meta/stats.json").read_text())
    assert np.array(stats["observation.images.front"]["mean"]).shape == (3, 1, 1)
    assert stats["action"]["count"] == [info["total_frames"]] and len(stats["action"]["q99"]) == 8
    with h5py.File(data) as f:
        names = demo_names(f)
        assert len(episodes) == info["total_episodes"] == len(names)
        rows = frames.with_format("numpy")
        for e, name in enumerate(names):
            ep, demo = episodes[e], f["data"][name]
            a, b = ep["dataset_from_index"], ep["dataset_to_index"]
            part = rows[a:b]
            assert (part["episode_index"] == e).all() and (part["frame_index"] == np.arange(b - a)).all()
            assert np.allclose(part["timestamp"], np.arange(b - a) / 10, atol=1e-6)
            assert _same(part["action"], demo["actions"][()])
            assert _same(part["observation.state"], demo["obs/proprio"][()])
            assert _same(part["affordance.grasp_points"], demo["affordance/grasp_points"][()])
            assert _same(part["observation.depth.wrist"], demo["obs/wrist_depth"][()])
            assert list(part["affordance.text"]) == list(demo["affordance/text"].asstr()[()])
            assert int(tasks.loc[ep["tasks"][0]].task_index) == part["task_index"][0]
            assert ep["tasks"] == [demo.attrs["instruction"]]
            key = "observation.images.front"
            video = exported / info["video_path"].format(video_key=key, chunk_index=ep[f"videos/{key}/chunk_index"],
                                                         file_index=ep[f"videos/{key}/file_index"])
            got = lr._decode(av, video, ep[f"videos/{key}/from_timestamp"], b - a, 10)
            err = np.abs(got.astype(int) - demo["obs/front_rgb"][()])
            assert err.mean() < 3.0, err.mean()  # H.264 at crf 12, yuv420p: ~1.8 grey levels on average


def test_round_trip_gives_back_the_demos(exported, data, tmp_path):
    back = tmp_path / "back.h5"
    assert main(["dataset", "import", str(exported), "--format", "lerobot", "--out", str(back), "--quiet"]) == 0
    with h5py.File(data) as f, h5py.File(back) as g:
        assert demo_names(f) == demo_names(g)
        assert g["meta"].attrs["task"] == f["meta"].attrs["task"]
        for name in demo_names(f):
            a, b = f["data"][name], g["data"][name]
            keys = []
            a.visititems(lambda k, o: keys.append(k) if isinstance(o, h5py.Dataset) else None)
            for k in keys:
                if k.endswith("_rgb"):
                    assert np.abs(a[k][()].astype(int) - b[k][()]).mean() < 3.0
                elif a[k].dtype.kind == "O":
                    assert list(a[k].asstr()[()]) == list(b[k].asstr()[()]), k
                else:
                    assert _same(a[k][()], b[k][()]), k
            for k, v in a.attrs.items():
                assert np.array_equal(np.asarray(v), np.asarray(b.attrs[k])), k


def test_export_is_byte_identical_and_rolls_over(data, tmp_path, monkeypatch):
    assert main(["dataset", "export", str(data), "--format", "lerobot", "--out", str(tmp_path / "a"), "--quiet"]) == 0
    assert main(["dataset", "export", str(data), "--format", "lerobot", "--out", str(tmp_path / "b"), "--quiet"]) == 0
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert files and all((tmp_path / "a" / p).read_bytes() == (tmp_path / "b" / p).read_bytes() for p in files)
    # past the size limits every episode goes to the next file, and the import still finds it
    monkeypatch.setattr(lr, "DATA_FILE_MB", 1e-6)
    monkeypatch.setattr(lr, "VIDEO_FILE_MB", 1e-6)
    lr.export_lerobot(data, tmp_path / "small", progress=False)
    assert len(list((tmp_path / "small/data").glob("*/*.parquet"))) == 2
    assert len(list((tmp_path / "small/videos/observation.images.wrist").glob("*/*.mp4"))) == 2
    ep = pq.read_table(tmp_path / "small/meta/episodes/chunk-000/file-000.parquet").to_pylist()[1]
    assert ep["data/file_index"] == 1 and ep["videos/observation.images.front/from_timestamp"] == 0.0
    lr.import_lerobot(tmp_path / "small", tmp_path / "small.h5", progress=False)
    with h5py.File(data) as f, h5py.File(tmp_path / "small.h5") as g:
        for name in demo_names(f):
            assert _same(f["data"][name]["actions"][()], g["data"][name]["actions"][()])
            assert np.abs(f["data"][name]["obs/wrist_rgb"][()].astype(int) - g["data"][name]["obs/wrist_rgb"][()]).mean() < 3


def _foreign(exported, root):
    """The export as another tool would write it: no coa-hybrid sidecar, no depth, poses or labels."""
    shutil.copytree(exported, root)
    (root / lr.SIDECAR).unlink()
    info = json.loads((root / "meta/info.json").read_text())
    info["features"] = {k: v for k, v in info["features"].items()
                        if not k.startswith(("affordance.", "observation.depth.", "observation.camera_pose."))}
    (root / "meta/info.json").write_text(json.dumps(info))
    for p in (root / "data").glob("*/*.parquet"):
        t = pq.read_table(p)
        pq.write_table(t.select([c for c in t.column_names if c in info["features"]]), p)


def test_a_foreign_dataset_imports_without_labels_and_trains_the_dp_variant(exported, tmp_path, capsys):
    _foreign(exported, tmp_path / "foreign")
    out = tmp_path / "foreign.h5"
    assert main(["dataset", "import", str(tmp_path / "foreign"), "--format", "lerobot", "--out", str(out)]) == 2
    assert "--task" in capsys.readouterr().err and not out.exists()
    assert main(["dataset", "import", str(tmp_path / "foreign"), "--format", "lerobot", "--out", str(out),
                 "--task", "CleanTrash", "--obstacles", "--quiet"]) == 0
    assert "--variant dp" in capsys.readouterr().out
    with h5py.File(out) as g:
        demo = g["data"]["demo_0"]
        assert not demo["affordance/select_mask"][()].any() and np.isnan(demo["affordance/grasp_points"][()]).all()
        assert "obs/front_depth" not in demo and demo["obs/front_rgb"].shape[1:] == (128, 128, 3)
        assert demo.attrs["task"] == "CleanTrash" and demo.attrs["label_camera"] == "front"
    assert main(["train", "--data", str(out), "--out", str(tmp_path / "dp"), "--variant", "dp", "--steps", "2",
                 "--batch-size", "2", "--quiet"]) == 0


@pytest.mark.parametrize("break_it, words", [
    (lambda info: info.update(codebase_version="v2.1"), "v2.1"),
    (lambda info: info["features"]["action"].update(shape=[7]), "action"),
    (lambda info: info.update(fps=30), "30 fps"),
])
def test_import_refuses_what_it_cannot_read(exported, tmp_path, capsys, break_it, words):
    root = tmp_path / "bad"
    shutil.copytree(exported, root)
    info = json.loads((root / "meta/info.json").read_text())
    break_it(info)
    (root / "meta/info.json").write_text(json.dumps(info))
    assert main(["dataset", "import", str(root), "--format", "lerobot", "--out", str(tmp_path / "x.h5")]) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err and not (tmp_path / "x.h5").exists()


def test_export_never_overwrites(exported, data, capsys):
    before = (exported / "meta/info.json").read_bytes()
    assert main(["dataset", "export", str(data), "--format", "lerobot", "--out", str(exported)]) == 2
    assert "exists" in capsys.readouterr().err and (exported / "meta/info.json").read_bytes() == before
