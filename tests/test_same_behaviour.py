"""benchmarks/same_behaviour.py: two records compare identical only when their reports match
byte for byte (the git sha and the checkout's folder aside), and their datasets and weights do."""

import importlib.util
import shutil
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _tool():
    spec = importlib.util.spec_from_file_location("same_behaviour", ROOT / "benchmarks" / "same_behaviour.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _record(folder: Path, sha: str, where: str) -> Path:
    (folder / "planner_0").mkdir(parents=True)
    (folder / "planner_0" / "episode_0000.json").write_text(
        f'{{\n  "run": {{"git_sha": "{sha}"}},\n  "checks": [{{"message": "policy coa from {where}/checkpoints/ck"}}],\n'
        '  "outcome": {"success": true, "duration_s": 9.12}\n}\n')
    for name in ("planner.h5", "dagger.h5"):
        with h5py.File(folder / name, "w") as f:
            f.attrs["git_sha"] = sha
            f.create_dataset("data/demo_0/actions", data=np.arange(8.0))
    (folder / "ck").mkdir()
    (folder / "ck" / "model.safetensors").write_bytes(b"weights")
    return folder


def test_records_compare_identical_only_when_they_are(tmp_path, capsys):
    tool = _tool()
    a = _record(tmp_path / "a", "1111", "/tmp/one")
    b = _record(tmp_path / "b", "2222", "/work/two")
    assert tool.compare(a, b) == 0  # another commit, another checkout: the same behaviour
    report = b / "planner_0" / "episode_0000.json"
    report.write_text(report.read_text().replace("9.12", "9.120000001"))
    assert tool.compare(a, b) == 1
    assert "planner_0/episode_0000.json: reports differ" in capsys.readouterr().out
    shutil.copy(a / "planner_0" / "episode_0000.json", report)
    with h5py.File(b / "dagger.h5", "a") as f:
        f["data/demo_0/actions"][3] = -1.0
    assert tool.compare(a, b) == 1
    (b / "ck" / "model.safetensors").write_bytes(b"other")
    assert tool.compare(a, b) == 1
    assert "weights differ" in capsys.readouterr().out
