import json
import math

import pytest

from coa_hybrid.evaluation.summary import summarize
from coa_hybrid.report import Check, SafetyReport


def test_check_validates_stage_status_and_code():
    with pytest.raises(ValueError, match="stage must be one of"):
        Check("x", "runtime", "pass", "OK", "m")
    with pytest.raises(ValueError, match="status must be one of"):
        Check("x", "plan", "maybe", "OK", "m")
    with pytest.raises(ValueError, match="must say why"):
        Check("x", "plan", "skipped", "OK", "")
    with pytest.raises(ValueError, match="code must be"):
        Check("x", "plan", "fail", "BAD", "m")


def test_report_json_is_strict_and_atomic(tmp_path):
    rep = SafetyReport(run={"seed": 1})
    rep.add(Check("clearance", "pre_exec", "pass", "OK", "m", value=math.inf, threshold=0.01, unit="m"))
    rep.add(Check("nan", "exec", "fail", "E_NAN", "m", value=float("nan")))
    path = tmp_path / "r.json"
    rep.write(path)
    doc = json.loads(path.read_text())  # strict JSON: no NaN/Infinity literals
    assert doc["checks"][0]["value"] == "inf" and doc["checks"][1]["value"] == "nan"
    assert [c.id for c in rep.failed()] == ["nan"]
    assert not list(tmp_path.glob("*.tmp"))


def test_summary_counts():
    def rep(success, collision, violations, category=None):
        return {"outcome": {"success": success, "collision": collision, "violations": violations, "intervened": 0,
                            "disturbed": [], "failure_category": category}}
    s = summarize([rep(True, False, False), rep(False, True, False, "collision"), rep(False, False, True, "x")],
                  task="T", mode="planner", obstacles=True, seeds=[0, 1, 2], mean_step_hz=10.0, env={})
    assert s["successes"] == 1 and s["success_rate"] == pytest.approx(1 / 3)
    assert s["collision_episodes"] == 1 and s["violation_episodes"] == 1
    assert s["failure_categories"] == {"collision": 1, "x": 1}
    assert s["closing_distance_m"] == {"closings": 0, "median": None, "median_first": None}
    closings = [[{"t": 1.0, "object": "a", "tcp_distance_m": 0.05}, {"t": 2.0, "object": "a", "tcp_distance_m": 0.01}],
                [], [{"t": 3.0, "object": "b", "tcp_distance_m": 0.002}]]
    reps = [{**rep(False, False, False), "execution": {"gripper_closings": c}} for c in closings]
    s = summarize(reps, task="T", mode="learned", obstacles=True, seeds=[0, 1, 2], mean_step_hz=1.0, env={})
    assert s["closing_distance_m"]["closings"] == 3 and s["closing_distance_m"]["median"] == pytest.approx(0.01)
    assert s["closing_distance_m"]["median_first"] == pytest.approx(0.026)
