"""Reliability (issue 31): a run directory has one owner, an interrupted run keeps and summarises
what it finished and `--resume` completes it, the time limit holds at a control step in every
mode, and user mistakes are one line and exit 2 with nothing written."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import pytest

from coa_hybrid.cli import main
from coa_hybrid.errors import UserInputError
from coa_hybrid.evaluation import runner
from coa_hybrid.evaluation.rundir import LOCK, MANIFEST, RunDirectory
from coa_hybrid.evaluation.runner import RunConfig, run
from coa_hybrid.policy.loading import BUNDLED_CHECKPOINT


def _one_line_exit_2(args, capsys) -> str:
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], err
    return err[0]


# ---- one owner -----------------------------------------------------------------------------------
def test_a_directory_has_one_owner_and_a_dead_owners_lock_is_taken_over(tmp_path):
    out = tmp_path / "r"
    with RunDirectory(out, {"seed": 0}):
        assert json.loads((out / LOCK).read_text())["pid"] == os.getpid()
        (out / "episode_0000.json").write_text("{}")
        with pytest.raises(UserInputError, match=f"being written by process {os.getpid()}"):
            RunDirectory(out, {"seed": 0}, resume=True).__enter__()
    assert not (out / LOCK).exists() and (out / MANIFEST).exists()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (out / LOCK).write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(), "command": "killed"}))
    with RunDirectory(out, {"seed": 0}, resume=True):  # its owner was SIGKILLed: the lock is stale
        assert json.loads((out / LOCK).read_text())["pid"] == os.getpid()


def test_two_runs_into_one_out_at_once_the_second_is_refused(tmp_path):
    out = tmp_path / "r"
    cmd = [sys.executable, "-m", "coa_hybrid.cli", "run", "--task", "CleanTrash", "--mode", "planner", "--quiet",
           "--out", str(out)]
    first = subprocess.Popen(cmd + ["--episodes", "40", "--seed", "0"], stderr=subprocess.PIPE, text=True)
    while not (out / LOCK).exists():
        assert first.poll() is None
        time.sleep(0.05)
    second = subprocess.run(cmd + ["--episodes", "2", "--seed", "100"], capture_output=True, text=True, timeout=120)
    assert first.poll() is None  # still writing when the second asked
    assert second.returncode == 2 and f"being written by process {first.pid}" in second.stderr
    first.send_signal(signal.SIGINT)
    assert first.wait(timeout=120) == 130
    reports = [json.loads(p.read_text()) for p in sorted(out.glob("episode_*.json"))]
    assert [r["run"]["seed"] for r in reports] == list(range(len(reports)))  # only the first run's episodes
    assert json.loads((out / "summary.json").read_text())["seeds"] == list(range(len(reports)))


def test_a_settings_change_or_nothing_to_resume_is_refused(tmp_path):
    out = tmp_path / "r"
    with RunDirectory(out, {"seed": 0, "episodes": 3}):
        (out / "episode_0000.json").write_text("{}")
    with RunDirectory(tmp_path / "empty", {"seed": 0}):
        pass  # a claim that wrote nothing (a start that failed) leaves nothing
    assert not (tmp_path / "empty").exists()
    with pytest.raises(UserInputError, match="already holds a run; add --resume"):
        RunDirectory(out, {"seed": 0, "episodes": 3}).__enter__()
    with pytest.raises(UserInputError, match=r"other settings \(seed; seed: 0 there, 1 now\)"):
        RunDirectory(out, {"seed": 1, "episodes": 3}, resume=True).__enter__()
    with pytest.raises(UserInputError, match="no run to resume"):
        RunDirectory(tmp_path / "none", {}, resume=True).__enter__()
    assert not (tmp_path / "none").exists()


@pytest.mark.parametrize("where", ["/proc/coa-x", "afile/sub", "x" * 300])
def test_an_out_that_cannot_be_written_is_one_line(tmp_path, monkeypatch, capsys, where):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("not a directory")
    msg = _one_line_exit_2(["run", "--task", "CleanTrash", "--mode", "planner", "--quiet", "--out", where], capsys)
    assert "cannot write the run directory" in msg


def test_an_out_at_a_file_and_a_failed_start_leave_nothing(tmp_path, capsys):
    (tmp_path / "f").write_text("data")
    assert "is a file, not a directory" in _one_line_exit_2(
        ["run", "--task", "CleanTrash", "--mode", "planner", "--out", str(tmp_path / "f")], capsys)
    assert (tmp_path / "f").read_text() == "data"
    missing = tmp_path / "no_checkpoint"
    _one_line_exit_2(["run", "--task", "CleanTrash", "--mode", "learned", "--checkpoint", str(missing),
                      "--out", str(tmp_path / "new")], capsys)
    assert not (tmp_path / "new").exists()


# ---- interrupted, resumed ------------------------------------------------------------------------
def test_an_interrupted_run_is_summarised_and_resume_completes_it_as_if_never_stopped(tmp_path, monkeypatch):
    cfg = RunConfig(task="CleanTrash", mode="planner", episodes=3, seed=4, quiet=True, out=tmp_path / "r",
                    time_limit=6.0)
    real = runner.run_episode
    calls = []

    def interrupted_at_the_second(*a, **kw):
        calls.append(a[1])
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(runner, "run_episode", interrupted_at_the_second)
    with pytest.raises(KeyboardInterrupt):
        run(cfg)
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["seeds"] == [4] and summary["episodes"] == 1
    assert not (tmp_path / "r" / LOCK).exists()
    monkeypatch.setattr(runner, "run_episode", real)
    with pytest.raises(UserInputError, match="add --resume"):
        run(cfg)
    _, summary = run(RunConfig(**{**cfg.__dict__, "resume": True}))
    assert summary["seeds"] == [4, 5, 6] and "interrupted" not in summary
    _, fresh = run(RunConfig(**{**cfg.__dict__, "out": tmp_path / "fresh"}))
    for i in range(3):
        name = f"episode_{i:04d}.json"
        assert (tmp_path / "r" / name).read_bytes() == (tmp_path / "fresh" / name).read_bytes()


def test_sigterm_is_handled_like_sigint(tmp_path):
    out = tmp_path / "r"
    proc = subprocess.Popen([sys.executable, "-m", "coa_hybrid.cli", "run", "--task", "CleanTrash", "--mode", "planner",
                             "--episodes", "30", "--quiet", "--out", str(out)], stderr=subprocess.PIPE, text=True)
    while not (out / "episode_0000.json").exists():
        assert proc.poll() is None
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=120) == 130
    assert "--resume completes them" in proc.stderr.read()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and 1 <= summary["episodes"] < 30
    assert not (out / LOCK).exists()


def test_an_interrupted_ablation_keeps_the_seeds_every_row_finished_and_resumes(tmp_path, monkeypatch):
    from coa_hybrid.evaluation import ablate as ab

    cfg = ab.AblateConfig(task="CleanTrash", episodes=2, seed=0, out=tmp_path / "a", modes=("planner",), quiet=True,
                          time_limit=6.0)
    real, calls = ab._episode, []

    def interrupted_at_the_second(job):
        calls.append(job)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(job)

    monkeypatch.setattr(ab, "_episode", interrupted_at_the_second)
    with pytest.raises(KeyboardInterrupt):
        ab.ablate(cfg)
    doc = json.loads((tmp_path / "a" / "ablation.json").read_text())
    assert doc["interrupted"] is True and doc["seeds"] == [0]
    monkeypatch.setattr(ab, "_episode", real)
    _, doc = ab.ablate(ab.AblateConfig(**{**cfg.__dict__, "resume": True}))
    assert doc["seeds"] == [0, 1] and "interrupted" not in doc and doc["rows"][0]["episodes"] == 2


# ---- limits that hold ----------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["planner", "learned", "verified"])
def test_the_time_limit_holds_at_a_control_step_in_every_mode(tmp_path, mode):
    _, summary = run(RunConfig(task="CleanTrash", obstacles=True, mode=mode, seed=2, quiet=True, time_limit=1.5,
                               out=tmp_path / mode))
    rep = json.loads((tmp_path / mode / "episode_0000.json").read_text())
    assert rep["run"]["time_limit_s"] == 1.5
    assert rep["execution"]["duration_s"] <= 1.5 + 1e-9
    assert rep["outcome"]["failure_category"] == "timeout" and not rep["outcome"]["success"]


# ---- what a report and a checkpoint keep ---------------------------------------------------------
def test_a_report_does_not_depend_on_where_the_project_lives(tmp_path):
    run(RunConfig(task="CleanTrash", mode="learned", seed=1, quiet=True, time_limit=0.5, out=tmp_path / "r"))
    text = (tmp_path / "r" / "episode_0000.json").read_text()
    root = str(BUNDLED_CHECKPOINT.parents[1])
    assert root not in text and "from checkpoints/coa_cleantrash (weights sha256" in text


def test_a_decoding_no_run_could_use_is_not_kept(tmp_path, capsys):
    ck = tmp_path / "ck"
    shutil.copytree(BUNDLED_CHECKPOINT, ck)
    before = {p.name: p.read_bytes() for p in ck.iterdir()}
    assert "more than the policy's chunk" in _one_line_exit_2(["checkpoint", str(ck), "--execute", "99"], capsys)
    assert {p.name: p.read_bytes() for p in ck.iterdir()} == before


# ---- every user mistake: one line, exit 2, nothing written -----------------------------------------
@pytest.mark.parametrize("args,says", [
    (["run", "--task", "CleanTrash", "--mode", "learned", "--seed", "18446744073709551616"], "integer in 0..4294967295"),
    (["run", "--task", "CleanTrash", "--seed", "4294967295", "--episodes", "2", "--mode", "planner"],
     "must lie in 0..4294967295"),
    (["run", "--task", "CleanTrash", "--mode", "learned", "--samples", "100000000"], "integer in 1..256"),
    (["ablate", "--task", "CleanTrash", "--episodes", "1", "--workers", "999"], "this machine's cores"),
    (["run", "--task", "CleanTrash", "--mode", "planner", "--samples", "4"], "planner mode runs none"),
    (["run", "--task", "CleanTrash", "--mode", "planner", "--instruction", "clean \udcff"], "must be UTF-8 text"),
    (["run", "--task", "CleanTrash", "--mode", "planner", "--time-limit", "inf"], "finite number of seconds"),
    (["ablate", "--task", "CleanTrash", "--episodes", "1", "--time-limit", "nan"], "finite number of seconds"),
])
def test_out_of_range_and_meaningless_flags_are_refused(args, says, tmp_path, capsys):
    assert says in _one_line_exit_2(args + ["--out", str(tmp_path / "r")], capsys)
    assert not (tmp_path / "r").exists()


@pytest.fixture()
def broken_checkpoints(tmp_path):
    """The bundled checkpoint with its config.json disagreeing with its weights: d_model changed, a key gone."""
    out = {}
    for name, edit in (("wider", lambda c: {**c, "d_model": c["d_model"] * 2}),
                       ("keyless", lambda c: {k: v for k, v in c.items() if k != "vocab"})):
        ck = tmp_path / name
        shutil.copytree(BUNDLED_CHECKPOINT, ck)
        cfg = json.loads((ck / "config.json").read_text())
        (ck / "config.json").write_text(json.dumps(edit(cfg)))
        out[name] = ck
    return out


def test_a_checkpoint_whose_config_disagrees_with_its_weights_is_one_line(broken_checkpoints, data, tmp_path, capsys):
    for ck in broken_checkpoints.values():
        for args in (["checkpoint", str(ck)],
                     ["run", "--task", "CleanTrash", "--mode", "learned", "--checkpoint", str(ck), "--out",
                      str(tmp_path / "r")],
                     ["train", "--data", str(data), "--stage", "head", "--init-from", str(ck), "--out",
                      str(tmp_path / "t"), "--steps", "1"]):
            assert "does not match its config" in _one_line_exit_2(args, capsys)
    assert not (tmp_path / "r").exists() and not (tmp_path / "t").exists()


def _edited_copy(data, tmp_path, edit):
    import h5py

    path = tmp_path / "edited.h5"
    shutil.copy(data, path)
    with h5py.File(path, "a") as f:
        edit(f["data"]["demo_1"])
    return path


def test_a_demo_without_actions_or_with_nan_is_named_and_nothing_is_trained(data, tmp_path, capsys):
    def no_actions(demo):
        del demo["actions"]

    def nan_action(demo):
        a = demo["actions"][()]
        a[7, 2] = np.nan
        demo["actions"][...] = a

    import numpy as np

    path = _edited_copy(data, tmp_path, no_actions)
    assert "demo_1 has no actions" in _one_line_exit_2(["dataset", "info", str(path)], capsys)
    assert "demo_1 has no actions" in _one_line_exit_2(
        ["train", "--data", str(path), "--out", str(tmp_path / "t"), "--steps", "2"], capsys)
    path.unlink()
    path = _edited_copy(data, tmp_path, nan_action)
    msg = _one_line_exit_2(["train", "--data", str(path), "--out", str(tmp_path / "t"), "--steps", "2"], capsys)
    assert "demo_1 has a value that is not finite in actions at step 7" in msg
    assert not (tmp_path / "t").exists()


def test_resuming_nothing_or_with_another_expert_is_refused(data, tmp_path, capsys):
    msg = _one_line_exit_2(["train", "--data", str(data), "--out", str(tmp_path / "t"), "--steps", "2", "--resume"],
                           capsys)
    assert "no checkpoint to resume" in msg and not (tmp_path / "t").exists()
    copy = tmp_path / "more.h5"
    shutil.copy(data, copy)
    before = copy.read_bytes()
    msg = _one_line_exit_2(["collect", "--task", "CleanTrash", "--obstacles", "--episodes", "3", "--out", str(copy),
                            "--clearance", "0.02", "--quiet"], capsys)
    assert "recorded with --clearance 0.01, not 0.02" in msg
    assert copy.read_bytes() == before


def test_ablate_never_starts_more_workers_than_episodes(tmp_path, monkeypatch):
    from coa_hybrid.evaluation import ablate as ab, backends

    started = []

    class Context:
        def Pool(self, n):
            started.append(n)
            raise KeyboardInterrupt  # enough: the size is what is asked

    monkeypatch.setattr(backends.mp, "get_context", lambda method: Context())
    cfg = ab.AblateConfig(task="CleanTrash", episodes=1, modes=("planner",), workers=2, quiet=True, out=tmp_path / "a",
                          time_limit=3.0)
    _, doc = ab.ablate(cfg)
    assert started == [] and doc["rows"][0]["episodes"] == 1  # one episode: no pool, it ran in this process
    cfg = ab.AblateConfig(task="CleanTrash", episodes=2, modes=("planner",), workers=2, quiet=True, out=tmp_path / "b")
    with pytest.raises(KeyboardInterrupt):
        ab.ablate(cfg)
    assert started == [2]


def test_an_instruction_the_policy_cannot_read_whole_is_a_failed_check():
    from coa_hybrid.evaluation.runner import instruction_check
    from coa_hybrid.policy.loading import load_policy

    policy = load_policy(BUNDLED_CHECKPOINT)
    known = " ".join(w for w in policy.tokenizer.vocab[2:6])
    assert instruction_check(known, policy).status == "pass"
    odd = instruction_check(known + " zxqv", policy)
    assert odd.status == "fail" and odd.code == "E_INSTRUCTION_UNREAD" and "'zxqv'" in odd.message and odd.value == 1
    long = instruction_check(" ".join([policy.tokenizer.vocab[2]] * (policy.tokenizer.max_len + 3)), policy)
    assert long.status == "fail" and "3 words past" in long.message
    assert instruction_check("anything", None).status == "skipped"
