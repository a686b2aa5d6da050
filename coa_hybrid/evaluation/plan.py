"""`coa-hybrid plan`: one MoveIt problem (planning scene + motion-plan request) planned with the
project's stack, its trajectory and a safety report written to a folder."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from coa_hybrid.evaluation.runner import environment_info, git_sha
from coa_hybrid.report import Check, SafetyReport, limit_check, path_check, write_json
from planners.moveit import MOVEIT_CHECKS, load_request, load_scene, plan_problem, problem_world
from planners.ompl_planner import PlannerConfig
from robots.limits import JOINT_NAMES


def plan_moveit(scene_path: Path, request_path: Path, *, out: Path | None, seed: int, geometry: str, planner: str,
                video: bool = False) -> str:
    """Plan the problem, write trajectory.json (when solved), report.json (and trajectory.mp4 with
    `video`) to `out` (default runs/plan-<request>-<time>); returns the summary line."""
    scene, request = load_scene(scene_path), load_request(request_path)
    world, query = problem_world(scene, request.fingers, geometry=geometry)
    res = plan_problem(world, query, request, seed=seed,
                       config=PlannerConfig(planner, limit_inset=0.0, max_checks=MOVEIT_CHECKS))
    out = out or Path("runs") / f"plan-{request.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    report = SafetyReport(run={"scene": str(scene_path), "request": str(request_path), "seed": seed,
                               "geometry": geometry, "planner": planner,
                               "obstacles": len(scene.shapes), "allowed_pairs": len(scene.allowed),
                               "fingers_m": world.panda.finger_opening, "git_sha": git_sha(),
                               "versions": environment_info()["versions"]})
    for end, q in (("start", request.start), ("goal", request.goal)):
        bad = res.status == f"invalid_{end}"
        report.add(Check(end, "input", "fail" if bad else "pass", "E_START_IN_COLLISION" if bad and end == "start"
                         else "E_GOAL_IN_COLLISION" if bad else "OK",
                         f"{end} {np.round(q, 3).tolist()}" + (f"; colliding: {list(res.colliding)}" if bad else "")))
    if res.status == "exact":
        report.add(Check("plan", "plan", "pass", "OK", res.how, value=float(len(res.path)), unit="waypoints"))
        report.add(path_check("collision[trajectory]", res.recheck, 0.0))
        report.add(limit_check("limits[trajectory]", res.limits))
        write_json(out / "trajectory.json", {"joint_names": list(JOINT_NAMES), "dt_s": res.trajectory.dt,
                                             "positions": res.trajectory.q.tolist()})
        if video:
            from coa_hybrid.evaluation.video import trajectory_video

            trajectory_video(scene.shapes, res.trajectory.q, res.trajectory.dt, out / "trajectory.mp4",
                             fingers=world.panda.finger_opening, label=request.name)
    elif not res.status.startswith("invalid"):
        report.add(Check("plan", "plan", "fail", "E_PLAN_FAILED", f"{res.how}: {res.status}"))
    report.outcome = {"success": res.ok, "status": res.status,  # wall times are printed, not reported (a report
                      # is the same for the same seed, byte for byte)
                      "duration_s": None if res.trajectory is None else (len(res.trajectory.q) - 1) * res.trajectory.dt}
    report.write(out / "report.json")
    return (f"{request.name}: {res.status}" + (f", {res.how}, planned in {res.plan_s * 1e3:.1f} ms "
                                              f"({res.total_s * 1e3:.1f} ms with timing and the re-check), "
                                              f"{report.outcome['duration_s']:.2f} s of motion" if res.trajectory is not None
                                              else "") + f"; report in {out}")
