"""Where episodes run: the same reports and the same demos from this process, a process pool and Ray."""

import json
import math

import h5py
import numpy as np
import pytest

from coa_hybrid.cli import main
from coa_hybrid.data.store import demo_names
from coa_hybrid.evaluation.backends import imap_unordered


@pytest.fixture(scope="module")
def ray_local():
    import ray

    yield ray
    ray.shutdown()


def test_every_backend_maps_every_job(ray_local):
    jobs = list(range(12))
    want = [math.factorial(j) for j in jobs]
    assert list(imap_unordered(math.factorial, jobs)) == want  # in this process, in order
    assert sorted(imap_unordered(math.factorial, jobs, workers=2)) == sorted(want)
    assert sorted(imap_unordered(math.factorial, jobs, backend="ray", workers=2)) == sorted(want)


@pytest.mark.slow
def test_ray_and_the_default_give_the_same_reports(tmp_path, ray_local):
    args = ["run", "--task", "CleanTrash", "--obstacles", "--mode", "planner", "--episodes", "2", "--seed", "5",
            "--quiet"]
    assert main(args + ["--out", str(tmp_path / "local")]) == 0
    assert main(args + ["--out", str(tmp_path / "ray"), "--backend", "ray", "--workers", "2"]) == 0
    for i in range(2):
        a = (tmp_path / "local" / f"episode_{i:04d}.json").read_bytes()
        assert a == (tmp_path / "ray" / f"episode_{i:04d}.json").read_bytes()
        assert json.loads(a)["run"]["seed"] == 5 + i


@pytest.mark.slow
def test_a_collection_on_two_workers_holds_the_demos_of_one(data, tmp_path):
    """`data` is collected by one worker (seeds from 3, two demos); two workers must write the same file."""
    out = tmp_path / "two.h5"
    assert main(["collect", "--task", "CleanTrash", "--obstacles", "--episodes", "2", "--seed", "3", "--out", str(out),
                 "--workers", "2", "--quiet"]) == 0
    with h5py.File(data) as f, h5py.File(out) as g:
        assert demo_names(f) == demo_names(g)
        assert g["meta"].attrs["next_seed"] == f["meta"].attrs["next_seed"]
        assert g["meta"].attrs["attempted"] == f["meta"].attrs["attempted"]
        for name in demo_names(f):
            a, b = f["data"][name], g["data"][name]
            for key in ("actions", "obs/proprio", "obs/front_rgb", "affordance/grasp_points"):
                assert np.array_equal(a[key][()], b[key][()], equal_nan=True), key
            assert a.attrs["seed"] == b.attrs["seed"] and a.attrs["report"] == b.attrs["report"]


def test_backend_flags_are_checked(tmp_path, capsys):
    assert main(["run", "--task", "CleanTrash", "--address", "auto", "--out", str(tmp_path / "x")]) == 2
    assert "--backend ray" in capsys.readouterr().err
    assert main(["ablate", "--task", "CleanTrash", "--episodes", "1", "--backend", "spark"]) == 2
    assert "local" in capsys.readouterr().err and not (tmp_path / "x").exists()
