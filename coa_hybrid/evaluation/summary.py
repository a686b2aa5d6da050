"""A run's summary (summary.json, summary.md) from its episode reports."""

from __future__ import annotations

import statistics
from typing import Any

from pathlib import Path

from coa_hybrid.evaluation.truth import audit_counts
from coa_hybrid.report import clean, write_json, write_text


#: the summary's and the ablation row's counts of who finished the segments (verified mode)
SEGMENT_FIELDS = ("policy_segments", "fallback_segments", "episodes_without_fallback", "unsafe_proposals",
                  "caught", "catch_rate", "safe_proposals", "false_rejections", "false_reject_rate", "unsafe_chunks",
                  "caught_chunks", "unsafe_movements", "caught_movements", "unsafe_sent")


def segment_counts(reports: list[dict[str, Any]]) -> dict[str, int]:
    """Segments the policy and the fallback finished, and the successful episodes in which no
    segment fell back (the policy did it all)."""
    segs = [(r["outcome"]["success"], r.get("execution", {}).get("segments")) for r in reports]
    done = [s["finished_by"] for _, ss in segs if ss is not None for s in ss]
    return {"policy_segments": done.count("policy"), "fallback_segments": done.count("fallback"),
            "episodes_without_fallback": sum(1 for ok, ss in segs if ok and ss is not None
                                             and not any(s["finished_by"] == "fallback" for s in ss))}


def summarize(reports: list[dict[str, Any]], *, task: str, mode: str, obstacles: bool, seeds: list[int],
              mean_step_hz: float, env: dict[str, Any], variant: str = "default") -> dict[str, Any]:
    """summary.json of a run, from its episode reports."""
    n = len(reports)
    succ = sum(bool(r["outcome"]["success"]) for r in reports)
    return clean({
        "task": task,
        "mode": mode,
        "obstacles": obstacles,
        **({"variant": variant} if variant != "default" else {}),
        "episodes": n,
        "successes": succ,
        "success_rate": succ / n if n else 0.0,
        "collision_episodes": sum(bool(r["outcome"]["collision"]) for r in reports),
        "violation_episodes": sum(bool(r["outcome"]["violations"]) for r in reports),
        "disturbed_episodes": sum(bool(r["outcome"].get("disturbed")) for r in reports),
        "interventions": sum(int(r["outcome"]["intervened"]) for r in reports),
        "closing_distance_m": _closing_distances(reports),
        **({**segment_counts(reports), **audit_counts(reports)} if mode == "verified" else {}),
        "mean_step_hz": mean_step_hz,
        "seeds": seeds,
        "failure_categories": _count(r["outcome"]["failure_category"] for r in reports if r["outcome"]["failure_category"]),
        "env": env,
    })


def write_summary(folder: Path, reports: list[dict[str, Any]], *, task: str, mode: str, obstacles: bool,
                  steps: int, wall: float, env: dict[str, Any], variant: str = "default", extra: dict[str, Any] | None = None,
                  interrupted: bool = False) -> dict[str, Any]:
    """`summarize` the reports (their seeds, `steps` control steps over `wall` seconds), add
    `extra`, mark it `interrupted` where not every episode finished; write summary.json and
    summary.md into `folder`; the summary."""
    summary = summarize(reports, task=task, mode=mode, obstacles=obstacles, variant=variant,
                        seeds=[r["run"]["seed"] for r in reports], mean_step_hz=steps / wall if wall > 0 else 0.0,
                        env=env)
    summary.update(extra or {})
    if interrupted:
        summary["interrupted"] = True
    write_json(folder / "summary.json", summary)
    write_text(folder / "summary.md", summary_markdown(summary, reports))
    return summary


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
        f"# {s['task']} ({'with' if s['obstacles'] else 'without'} obstacles"
        f"{', variant ' + s['variant'] if 'variant' in s else ''}), mode `{s['mode']}`",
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
        *([f"| segments finished by the policy / by the fallback | {s['policy_segments']} / "
           f"{s['fallback_segments']} |", f"| successful episodes without a fallback | {s['episodes_without_fallback']} |"]
          if "policy_segments" in s else []),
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
