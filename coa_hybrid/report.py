"""The safety-check report: one JSON per rollout (fields of DESIGN.md), and the run summary.

A check never passes silently: every check has a status, a code and, where it
measures something, the value, the threshold, the unit and the margin between
them; a skipped check says why. Wall-clock timings are kept out of the episode
report so that the same seed gives the same report, byte for byte.
"""

from __future__ import annotations

import json
import math
import statistics
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

STAGES = ("input", "perception", "ik", "plan", "pre_exec", "exec", "post")
STATUSES = ("pass", "fail", "skipped", "error")
VERDICTS = ("executed", "rejected", "aborted", "error")
SCHEMA_VERSION = 1


@dataclass(frozen=True)
class Check:
    """One safety check. value/threshold in `unit`; margin = how far inside the threshold
    (negative when violated); worst_joint/worst_index locate the worst sample, when relevant."""

    id: str
    stage: str
    status: str
    code: str
    message: str
    value: float | None = None
    threshold: float | None = None
    unit: str | None = None
    margin: float | None = None
    worst_joint: str | None = None
    worst_index: int | None = None

    def __post_init__(self) -> None:
        if self.stage not in STAGES:
            raise ValueError(f"check {self.id}: stage must be one of {STAGES}, got {self.stage!r}")
        if self.status not in STATUSES:
            raise ValueError(f"check {self.id}: status must be one of {STATUSES}, got {self.status!r}")
        if self.status == "skipped" and not self.message:
            raise ValueError(f"check {self.id}: a skipped check must say why")
        if not self.code.startswith(("E_", "OK")):
            raise ValueError(f"check {self.id}: code must be OK or E_..., got {self.code!r}")


def _clean(x: Any) -> Any:
    """JSON-safe: numpy scalars to Python, non-finite floats to strings, rounded for stable diffs."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if hasattr(x, "item") and callable(x.item):
        x = x.item()
    if isinstance(x, float):
        if math.isnan(x):
            return "nan"
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        return float(f"{x:.9g}")
    return x


@dataclass
class SafetyReport:
    """Accumulates one rollout's report; `to_dict()` gives the JSON document."""

    run: dict[str, Any]
    checks: list[Check] = field(default_factory=list)
    affordances: list[dict[str, Any]] = field(default_factory=list)
    plan: dict[str, Any] = field(default_factory=dict)
    execution: dict[str, Any] = field(default_factory=dict)
    outcome: dict[str, Any] = field(default_factory=dict)

    def add(self, check: Check) -> Check:
        self.checks.append(check)
        return check

    def failed(self, stages: tuple[str, ...] = STAGES) -> list[Check]:
        return [c for c in self.checks if c.stage in stages and c.status in ("fail", "error")]

    def to_dict(self) -> dict[str, Any]:
        return _clean({
            "schema_version": SCHEMA_VERSION,
            "run": self.run,
            "checks": [asdict(c) for c in self.checks],
            "affordances": self.affordances,
            "plan": self.plan,
            "execution": self.execution,
            "outcome": self.outcome,
        })

    def write(self, path: Path) -> None:
        write_json(path, self.to_dict())


def write_json(path: Path, doc: dict[str, Any]) -> None:
    """Write atomically (temp file + rename): a crash never leaves half a report."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(_clean(doc), indent=2, sort_keys=False) + "\n")
    tmp.replace(path)


def summarize(reports: list[dict[str, Any]], *, task: str, mode: str, obstacles: bool, seeds: list[int],
              mean_step_hz: float, env: dict[str, Any]) -> dict[str, Any]:
    """summary.json of a run, from its episode reports."""
    n = len(reports)
    succ = sum(bool(r["outcome"]["success"]) for r in reports)
    return _clean({
        "task": task,
        "mode": mode,
        "obstacles": obstacles,
        "episodes": n,
        "successes": succ,
        "success_rate": succ / n if n else 0.0,
        "collision_episodes": sum(bool(r["outcome"]["collision"]) for r in reports),
        "violation_episodes": sum(bool(r["outcome"]["violations"]) for r in reports),
        "disturbed_episodes": sum(bool(r["outcome"].get("disturbed")) for r in reports),
        "interventions": sum(int(r["outcome"]["intervened"]) for r in reports),
        "closing_distance_m": _closing_distances(reports),
        "mean_step_hz": mean_step_hz,
        "seeds": seeds,
        "failure_categories": _count(r["outcome"]["failure_category"] for r in reports if r["outcome"]["failure_category"]),
        "env": env,
    })


def _closing_distances(reports: list[dict[str, Any]]) -> dict[str, Any]:
    """How far from the nearest manipuland the TCP was when the gripper was commanded closed:
    median over every closing and over each episode's first one [m]."""
    closings = [r.get("execution", {}).get("gripper_closings", []) for r in reports]
    every = [c["tcp_distance_m"] for cs in closings for c in cs if c["tcp_distance_m"] is not None]
    first = [cs[0]["tcp_distance_m"] for cs in closings if cs and cs[0]["tcp_distance_m"] is not None]
    return {"closings": len(every), "median": float(statistics.median(every)) if every else None,
            "median_first": float(statistics.median(first)) if first else None}


def _count(items) -> dict[str, int]:
    out: dict[str, int] = {}
    for k in items:
        out[k] = out.get(k, 0) + 1
    return dict(sorted(out.items()))


def _mm(v: float | None) -> str:
    return "n/a" if v is None else f"{v * 1000:.1f} mm"


def summary_markdown(summary: dict[str, Any], reports: list[dict[str, Any]]) -> str:
    s = summary
    lines = [
        f"# {s['task']} ({'with' if s['obstacles'] else 'without'} obstacles), mode `{s['mode']}`",
        "",
        "| metric | value |",
        "|---|---|",
        f"| episodes | {s['episodes']} |",
        f"| success rate | {s['success_rate']:.0%} ({s['successes']}/{s['episodes']}) |",
        f"| collision episodes | {s['collision_episodes']} |",
        f"| disturbed-obstacle episodes | {s['disturbed_episodes']} |",
        f"| limit-violation episodes | {s['violation_episodes']} |",
        f"| interventions | {s['interventions']} |",
        f"| gripper closings, median TCP distance to the nearest object (first per episode) | "
        f"{_mm(s['closing_distance_m']['median'])} ({_mm(s['closing_distance_m']['median_first'])}), "
        f"{s['closing_distance_m']['closings']} closings |",
        f"| control steps per wall second | {s['mean_step_hz']:.0f} |",
        "",
        "| seed | success | verdict | failure | min clearance [m] | max qd use | sim time [s] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in reports:
        o, p, e = r["outcome"], r["plan"], r["execution"]
        lines.append(
            f"| {r['run']['seed']} | {'yes' if o['success'] else 'no'} | {o['verdict']} | {o['failure_category'] or '-'} "
            f"| {p.get('min_clearance_m', 'n/a')} | {p.get('limit_fraction', {}).get('qd', 'n/a')} "
            f"| {e.get('duration_s', 'n/a')} |")
    return "\n".join(lines) + "\n"
