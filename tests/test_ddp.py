"""Training across processes: a 2-process DDP job under torchrun (gloo, CPU) takes the same steps as
one process on the same global batch."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

from coa_hybrid.cli import main

ROOT = Path(__file__).resolve().parents[1]
#: what float rounding between the two reductions (the batch's mean in one process, the mean of two
#: halves' means over gloo) leaves after 20 Adam steps, in weights and in the logged losses
WEIGHT_ATOL, LOSS_RTOL = 1e-5, 1e-4


def _args(data, ck, out) -> list[str]:
    return ["train", "--stage", "head", "--init-from", str(ck), "--data", str(data), "--out", str(out), "--steps", "20",
            "--batch-size", "4", "--val-every", "10", "--quiet"]


@pytest.mark.slow
def test_two_processes_take_the_steps_of_one(data, ck, tmp_path):
    assert main(_args(data, ck, tmp_path / "one")) == 0
    job = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                          "-m", "coa_hybrid.cli", *_args(data, ck, tmp_path / "two"), "--ddp"],
                         cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True,
                         timeout=600)
    assert job.returncode == 0, job.stdout[-2000:] + job.stderr[-2000:]
    assert job.stdout.count("20 steps") == 1  # one line for the job
    one, two = load_file(tmp_path / "one" / "model.safetensors"), load_file(tmp_path / "two" / "model.safetensors")
    assert one.keys() == two.keys()
    worst = max(float(np.abs(one[k] - two[k]).max()) for k in one)
    assert worst < WEIGHT_ATOL, worst
    s1 = json.loads((tmp_path / "one" / "train_state.json").read_text())
    s2 = json.loads((tmp_path / "two" / "train_state.json").read_text())
    assert s2["processes"] == 2 and s1["processes"] == 1
    assert [e["step"] for e in s1["log"]] == [e["step"] for e in s2["log"]] == [10, 20]
    for a, b in zip(s1["log"], s2["log"]):
        assert np.isclose(a["train"]["total"], b["train"]["total"], rtol=LOSS_RTOL)
    assert s1["log"][0]["train"]["total"] != s1["log"][1]["train"]["total"]  # it trained


def test_ddp_outside_torchrun_is_refused(data, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("RANK", raising=False)
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "x"), "--ddp", "--steps", "2"]) == 2
    assert "torchrun" in capsys.readouterr().err and not (tmp_path / "x").exists()
