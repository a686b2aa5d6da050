"""The command line under fuzz (issue 31): argument lists drawn from every command's flags and
from good, bad and hostile values never end in a traceback: exit 0 or 2. The commands' heavy
work (rollouts, collection, training) is replaced by a recorder, so what is fuzzed is the parsing
and every config's validation, which is where user input is judged."""

import shutil

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from coa_hybrid import cli
from coa_hybrid.policy.loading import BUNDLED_CHECKPOINT

COMMANDS = ["run", "collect", "dataset", "show", "train", "ablate", "checkpoint", "tasks", "fly"]
FLAGS = ["--task", "--obstacles", "--mode", "--episodes", "--seed", "--out", "--video", "--instruction",
         "--checkpoint", "--time-limit", "--world", "--depth-noise", "--execute", "--samples", "--in-range", "--track",
         "--ddim-steps",
         "--resume", "--quiet", "--perturb", "--clearance", "--travel-height", "--wrist-margin", "--dagger",
         "--handover-max", "--handover-min", "--stop-margin", "--approach-handover", "--data", "--variant",
         "--steps", "--batch-size", "--lr", "--val-every", "--ema-decay", "--dropout", "--stage", "--init-from",
         "--head-features", "--action-space", "--predicted-chain", "--draws", "--workers", "--modes",
         "--variants", "--worlds", "--demo", "--every", "--default-decoding", "info", "-h", "--rerun", "--format",
         "export", "import"]
VALUES = ["CleanTrash", "NoSuchTask", "planner", "learned", "verified", "perceived", "oracle", "realsense", "coa",
          "dp", "full", "head", "0", "1", "2", "-1", "3.5", "1e309", "nan", "inf", "-inf", "18446744073709551616",
          "100000000", "", " ", "abc", "\udcff", "x" * 300, "/proc/coa-x", "/nonexistent/dir/x.h5",
          "ck", "planner,learned", "planner,,", "0.25", "0.6", "lerobot", "x.rrd", "/proc/coa-x.rrd"]


@pytest.fixture()
def no_heavy_work(monkeypatch, tmp_path):
    """Replace what would run episodes or train by a stand-in that accepts the validated config."""
    import coa_hybrid.data.collect as collect
    import coa_hybrid.data.show as show
    import coa_hybrid.evaluation.ablate as ablate
    import coa_hybrid.evaluation.runner as runner
    import coa_hybrid.training.stages as stages

    summary = {"task": "CleanTrash", "mode": "planner", "obstacles": False, "successes": 0, "episodes": 1,
               "success_rate": 0.0, "collision_episodes": 0, "disturbed_episodes": 0, "violation_episodes": 0}
    monkeypatch.setattr(runner, "run", lambda cfg: (tmp_path, summary))
    (tmp_path / "ablation.md").write_text("table\n")
    monkeypatch.setattr(ablate, "ablate", lambda cfg: (tmp_path, {}))
    monkeypatch.setattr(collect, "collect", lambda cfg, command="": {
        "path": "x", "demos": 0, "new_demos": 0, "rejected": 0, "attempted": 0, "wall_time_s": 0,
        "demos_per_min": 0, "file_mb": 0, "complete": True})
    monkeypatch.setattr(stages, "train", lambda cfg: {"out": "x", "steps": 0, "train": {"total": 0.0},
                                                      "val_total": None, "train_demos": 0, "val_demos": 0,
                                                      "wall_time_s": 0})
    monkeypatch.setattr(show, "live_demo", lambda *a: (_ for _ in ()).throw(cli.UserInputError("stand-in")))
    shutil.copytree(BUNDLED_CHECKPOINT, tmp_path / "ck")  # "ck": a checkpoint `checkpoint` may write into
    monkeypatch.chdir(tmp_path)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.sampled_from(COMMANDS), st.lists(st.one_of(st.sampled_from(FLAGS), st.sampled_from(VALUES)), max_size=8))
def test_no_argument_list_ends_in_a_traceback(no_heavy_work, capsys, command, rest):
    try:
        code = cli.main([command, *rest])
    except SystemExit as e:  # --help prints and exits 0
        code = e.code
    err = capsys.readouterr().err
    assert code in (0, 2), f"exit {code} for {[command, *rest]}:\n{err[-2000:]}"
    assert "Traceback" not in err
