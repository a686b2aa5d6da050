"""`coa-hybrid ablate`: statistics, and a small real ablation in worker processes."""

import json

import pytest

from coa_hybrid.evaluation.ablate import mcnemar_exact, wilson_interval
from coa_hybrid.cli import main


def test_wilson_interval_matches_known_values():
    lo, hi = wilson_interval(7, 10)
    assert lo == pytest.approx(0.3968, abs=1e-3) and hi == pytest.approx(0.8922, abs=1e-3)
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(0, 20)[1] == pytest.approx(0.1611, abs=1e-3)
    assert wilson_interval(20, 20)[1] == 1.0


def test_mcnemar_exact():
    a = [True] * 8 + [False] * 2
    b = [False] * 8 + [True] * 2
    r = mcnemar_exact(a, b)
    assert r["a_only"] == 8 and r["b_only"] == 2
    assert r["p_value"] == pytest.approx(2 * (1 + 10 + 45) / 1024)
    assert mcnemar_exact(a, a)["p_value"] == 1.0
    with pytest.raises(ValueError):
        mcnemar_exact(a, b[:3])


@pytest.mark.slow
def test_ablation_runs_every_row_on_the_same_seeds(ck, tmp_path, capsys):
    out = tmp_path / "abl"
    assert main(["ablate", "--task", "CleanTrash", "--episodes", "2", "--seed", "7", "--workers", "2",
                 "--modes", "planner,learned,verified", "--variants", "coa,noselect", "--checkpoint", str(ck),
                 "--worlds", "perceived,oracle", "--time-limit", "3", "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "ablation.json").read_text())
    assert [(r["mode"], r["variant"], r["world"]) for r in doc["rows"]] == [
        ("planner", "-", "oracle"), ("learned", "coa", "perceived"), ("learned", "noselect", "perceived"),
        ("verified", "coa", "perceived"), ("verified", "coa", "oracle"), ("verified", "noselect", "perceived"),
        ("verified", "noselect", "oracle")]
    assert doc["seeds"] == [7, 8]
    for r in doc["rows"]:
        assert 0.0 <= r["ci_low"] <= r["success_rate"] <= r["ci_high"] <= 1.0
    planner = doc["rows"][0]
    assert planner["steps_per_s"] > 0
    verified = doc["rows"][3]
    assert "mean_frechet_m" in verified and "grasp_unreachable_share" in verified
    # every row's episodes are in its own run directory, with the run's summary
    for name in ("planner", "learned-coa", "verified-noselect", "verified-coa-oracle"):
        reps = [json.loads((out / name / f"episode_{i:04d}.json").read_text()) for i in range(2)]
        assert [r["run"]["seed"] for r in reps] == [7, 8]
        assert all(r["run"]["world"] == ("oracle" if name in ("planner", "verified-coa-oracle") else "perceived")
                   for r in reps)
        assert (out / name / "summary.json").exists()
    # the selection-off variant predicted every affordance at every decision
    noselect = json.loads((out / "learned-noselect" / "episode_0000.json").read_text())
    assert all(all(a["select"]) for a in noselect["affordances"] if a.get("select") is not None)
    assert {p["a"] for p in doc["paired"]} >= {"planner", "verified-coa"}
    for row in doc["rows"][3:]:  # who finished the segments, in every verified row
        assert {"policy_segments", "fallback_segments", "episodes_without_fallback"} <= set(row)
    assert (out / "ablation.png").stat().st_size > 1000 and "McNemar" in (out / "ablation.md").read_text()
    assert "| verified | coa |" in capsys.readouterr().out
    assert main(["ablate", "--task", "CleanTrash", "--episodes", "1", "--variants", "gpt"]) == 2
    assert main(["ablate", "--task", "CleanTrash", "--episodes", "1", "--worlds", "dream"]) == 2
    assert main(["ablate", "--task", "CleanTrash", "--episodes", "1", "--modes", "learned", "--variants", "dp",
                 "--checkpoint", str(ck)]) == 2
