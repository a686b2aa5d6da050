"""`coa-hybrid recipe`: the tiny recipe end to end, interrupted and resumed, then skipped whole; the
plan's keys; a broken recipe refused before anything runs."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from coa_hybrid import recipe
from coa_hybrid.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "configs" / "tiny.toml"


@pytest.mark.slow
def test_the_tiny_recipe_survives_a_kill_and_then_skips_every_step(tmp_path, capsys):
    out = tmp_path / "tiny"
    env = {**os.environ, "MUJOCO_GL": "egl"}
    # the console script, as a user runs it
    proc = subprocess.Popen([str(Path(sys.executable).parent / "coa-hybrid"), "recipe", str(TINY), "--out", str(out),
                             "--quiet"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 240
    while not list((out / "steps").glob("dataset.expert-*.json")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    time.sleep(1.0)  # into the next step
    proc.send_signal(signal.SIGINT)
    log = proc.communicate(timeout=120)[0]
    assert proc.returncode == 130, log
    first = next((out / "steps").glob("dataset.expert-*.json"))
    before = first.read_text()
    assert not (out / "recipe.json").exists()
    # the same command finishes it: the expert's demos are kept, the rest runs or resumes
    assert main(["recipe", str(TINY), "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "dataset.expert (" in text and "done: skipped" in text and first.read_text() == before
    rec = json.loads((out / "recipe.json").read_text())
    assert [s["id"] for s in rec["steps"]] == ["dataset.expert", "train.full", "dataset.dagger", "train.head",
                                               "evaluate"]
    result = Path(rec["result"])
    assert (result / "model.safetensors").is_file() and json.loads((result / "recipe.json").read_text()) == rec
    assert rec["evaluation"][0]["mode"] == "learned" and rec["evaluation"][0]["episodes"] == 1
    assert all(len(s["sha256"]) == 64 for s in rec["steps"]) and rec["commit"]
    assert "--dagger" in rec["steps"][2]["command"] and "--init-from" in rec["steps"][3]["command"]
    # a third call runs nothing
    assert main(["recipe", str(TINY), "--out", str(out), "--quiet"]) == 0
    assert capsys.readouterr().out.count("done: skipped") == 5


def _write(tmp_path, text: str) -> Path:
    p = tmp_path / "r.toml"
    p.write_text(text)
    return p


BASE = """
[recipe]
task = "CleanTrash"
result = "b"
[dataset.d]
episodes = 2
[train.a]
data = ["d"]
steps = 3
[train.b]
data = ["d"]
init_from = "a"
steps = 5
"""


def test_keys_follow_what_a_step_reads(tmp_path):
    cfg = recipe.load(_write(tmp_path, BASE))
    keys = {s.id: s.key for s in recipe.plan(cfg, tmp_path / "r.toml", tmp_path, "sha1")}
    assert list(keys) == ["dataset.d", "train.a", "train.b"]  # dependency order
    again = {s.id: s.key for s in recipe.plan(cfg, tmp_path / "r.toml", tmp_path, "sha1")}
    assert again == keys
    changed = recipe.load(_write(tmp_path, BASE.replace("steps = 3", "steps = 4")))
    new = {s.id: s.key for s in recipe.plan(changed, tmp_path / "r.toml", tmp_path, "sha1")}
    assert new["dataset.d"] == keys["dataset.d"] and new["train.a"] != keys["train.a"]
    assert new["train.b"] != keys["train.b"]  # it starts from train.a's checkpoint
    code = {s.id: s.key for s in recipe.plan(cfg, tmp_path / "r.toml", tmp_path, "sha2")}
    assert all(code[k] != keys[k] for k in keys)  # another code version
    steps = recipe.plan(cfg, tmp_path / "r.toml", tmp_path, "sha1", parse=build_parser().parse_args)
    assert steps[2].argv[steps[2].argv.index("--init-from") + 1] == str(steps[1].out)


def test_a_dry_run_runs_nothing(tmp_path, capsys):
    assert main(["recipe", str(TINY), "--out", str(tmp_path / "x"), "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert text.count("pending: coa-hybrid ") == 5 and not (tmp_path / "x").exists()


@pytest.mark.parametrize("edit, words", [
    (lambda t: t.replace('result = "b"', 'result = "zz"'), "names no [train"),
    (lambda t: t + '[train.c]\ndata = ["d"]\ninit_from = "c"\n', "cycle"),
    (lambda t: t.replace("steps = 3", "stepz = 3"), "[train.a]"),
    (lambda t: t.replace('data = ["d"]\nsteps = 3', 'data = ["nope"]\nsteps = 3'), "dataset.nope"),
    (lambda t: t + "[extra]\n", "unknown table"),
    (lambda t: t.replace("[recipe]", "[recipe"), "not valid TOML"),
])
def test_a_broken_recipe_is_refused_before_anything_runs(tmp_path, capsys, edit, words):
    path = _write(tmp_path, edit(BASE))
    assert main(["recipe", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err and not (tmp_path / "out").exists()


def test_a_train_step_on_several_processes_is_a_torchrun_job(tmp_path):
    cfg = recipe.load(_write(tmp_path, BASE.replace("steps = 5", "steps = 5\nnproc = 2")))
    b = recipe.plan(cfg, tmp_path / "r.toml", tmp_path, "sha1", parse=build_parser().parse_args)[-1]
    assert b.nproc == 2 and b.argv[-1] == "--ddp"
    assert b.commands().startswith("torchrun --standalone --nproc-per-node 2 -m coa_hybrid.cli train ")
    bad = recipe.load(_write(tmp_path, BASE.replace("steps = 5", "steps = 5\nnproc = 0")))
    with pytest.raises(recipe.UserInputError, match="nproc"):
        recipe.plan(bad, tmp_path / "r.toml", tmp_path, "sha1")


def test_workers_run_collection_and_evaluation_without_changing_the_keys(tmp_path):
    text = BASE + "[dataset.e]\nepisodes = 2\nworkers = 1\n[evaluate]\nepisodes = 2\n"
    cfg = recipe.load(_write(tmp_path, text))
    plain = recipe.plan(cfg, tmp_path / "r.toml", tmp_path, "sha1")
    two = recipe.plan(cfg, tmp_path / "r.toml", tmp_path, "sha1", parse=build_parser().parse_args, workers=2)
    assert [s.key for s in two] == [s.key for s in plain]  # how a step runs is not what it makes
    flags = {s.id: s.argv[s.argv.index("--workers") + 1] if "--workers" in s.argv else None for s in two}
    assert flags == {"dataset.d": "2", "dataset.e": "1", "train.a": None, "train.b": None, "evaluate": "2"}
    assert "--workers" not in " ".join(a for s in plain for a in s.argv if s.id != "dataset.e")
