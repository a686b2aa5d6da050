"""Rerun recordings: a verified episode and a dataset demo written, then read back with Rerun's own reader."""

import json
from collections import defaultdict

import h5py
import numpy as np
import pytest
from rerun.chunk import RrdReader

from coa_hybrid.cli import main
from coa_hybrid.evaluation.runner import rerun_path


def _read(path) -> dict[str, dict[str, list]]:
    """entity path -> column -> values over every chunk (Rerun's RrdReader)."""
    out: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for chunk in RrdReader(str(path)).stream().collect().stream():
        rb = chunk.to_record_batch()
        for name in rb.schema.names:
            out[chunk.entity_path][name] += rb.column(name).to_pylist()
    return out


@pytest.mark.slow
def test_a_verified_episode_recording_reads_back(tmp_path):
    rrd = tmp_path / "ep.rrd"
    assert main(["run", "--task", "CleanTrash", "--obstacles", "--mode", "verified", "--seed", "4000",
                 "--time-limit", "4", "--rerun", str(rrd), "--out", str(tmp_path / "run"), "--quiet"]) == 0
    report = json.loads((tmp_path / "run/episode_0000.json").read_text())
    rec = _read(rrd)
    steps = report["execution"]["steps"]
    # the arm's links and the cameras at 10 Hz, the scene's geometry once
    link = rec["/world/bodies/panda_link7"]
    assert len(link["Transform3D:translation"]) == steps // 5 + 1
    assert any(p.startswith("/world/bodies/flower_pot/") and "Boxes3D:half_sizes" in c or "Cylinders3D:radii" in c
               for p, c in rec.items())
    assert len(rec["/world/cameras/front/image"]["EncodedImage:blob"]) == steps // 5 + 1
    assert rec["/world/cameras/front/image"]["Pinhole:image_from_camera"]
    # both chains on the label camera and in 3D; the perceived voxels
    for which in ("learned", "verified"):
        assert any(v for v in rec[f"/world/cameras/front/image/{which}/movement"]["LineStrips2D:strips"] if v)
    assert any(v for v in rec["/world/chain/verified/grasp"].get("Points3D:positions", []) if v) or \
        any(v for v in rec["/world/chain/verified/movement"].get("LineStrips3D:strips", []) if v)
    assert rec["/world/perceived"]["Points3D:positions"]
    # the executed TCP path: one point a control step, from the start
    strip = np.array(rec["/world/tcp/executed"]["LineStrips3D:strips"][0][0])
    assert len(strip) == steps and np.linalg.norm(strip[0] - [0.307, 0.0, 0.487]) < 0.01
    # the filter's decisions on the timeline, at the report's times; every check at the end
    decisions = [e for e in report["affordances"] if isinstance(e.get("filter"), dict)]
    texts = [t[0] for t in rec["/safety/filter"]["TextLog:text"]]
    said = [t for t in texts if not t.startswith("fallback")]
    assert len(decisions) >= 1 and len(said) == len(decisions)
    assert all(e["filter"]["code"] in t for e, t in zip(decisions, said))
    times = [t.total_seconds() for t, text in zip(rec["/safety/filter"]["sim_time"], texts)
             if not text.startswith("fallback")]
    assert np.allclose(sorted(times), sorted(e["t"] for e in decisions), atol=1e-6)
    assert len(rec["/safety/checks"]["TextLog:text"]) == len(report["checks"])


def test_a_demo_recording_reads_back(data, tmp_path):
    rrd = tmp_path / "demo.rrd"
    assert main(["show", "--data", str(data), "--demo", "1", "--rerun", str(rrd)]) == 0
    rec = _read(rrd)
    with h5py.File(data) as f:
        name = sorted(f["data"], key=lambda n: int(n.split("_")[1]))[1]
        demo = f["data"][name]
        n = len(demo["actions"])
        assert len(rec["/world/cameras/wrist/image"]["EncodedImage:blob"]) == n
        assert len(rec["/world/cameras/front/depth"]["DepthImage:buffer"]) == n
        assert np.allclose(rec["/robot/action/7"]["Scalars:scalars"], demo["actions"][:, 7][:, None])
        assert np.allclose(np.array(rec["/world/cameras/wrist"]["Transform3D:translation"])[:, 0],
                           demo["obs/wrist_T_world_cam"][:, :3, 3], atol=1e-6)
        moves = rec["/world/cameras/front/image/label/movement"]["LineStrips2D:strips"]
        assert len(moves) == n and all(m for m in moves)  # the movement label is on every step


def test_recording_paths_and_bad_input(tmp_path, capsys):
    assert rerun_path(tmp_path / "r.rrd", 0, 1) == tmp_path / "r.rrd"
    assert rerun_path(tmp_path / "r.rrd", 3, 5) == tmp_path / "r_0003.rrd"
    assert main(["run", "--task", "CleanTrash", "--rerun", str(tmp_path / "r.mp4"), "--out", str(tmp_path / "x")]) == 2
    assert ".rrd" in capsys.readouterr().err
    assert main(["show", "--task", "CleanTrash"]) == 2
    assert "--rerun" in capsys.readouterr().err
