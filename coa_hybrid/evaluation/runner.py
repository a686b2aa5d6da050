"""`coa-hybrid run`: roll out episodes of a task in one mode and write the reports.

Episode i uses seed S + i, so any episode can be replayed alone with
`--seed S+i --episodes 1` and gives the same report.
"""

from __future__ import annotations

import os
import platform
import subprocess
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from coa_hybrid.sim.env import FATAL_WARNINGS, EnvConfig, Environment
from coa_hybrid.errors import UserInputError
from coa_hybrid.agents.learned import PolicyAgent
from coa_hybrid.policy.loading import load_policy, BUNDLED_CHECKPOINT
from coa_hybrid.policy.decoding import Decoding
from coa_hybrid.agents.planner.expert import ExpertConfig, PlanStats, PlannerExpert
from coa_hybrid.agents.dagger import DaggerAgent, DaggerConfig, handover_time
from coa_hybrid.agents.verified import VerifiedAgent
from coa_hybrid.report import Check, SafetyReport, summarize, summary_markdown, write_json
from coa_hybrid.tasks import make_task
from coa_hybrid.evaluation.video import RolloutRecorder
from planners.path import CHECK_RESOLUTION
from planners.timing import LIMIT_UNITS, check_limits
from robots.pinocchio_panda import load_pinocchio_panda

MODES = ("planner", "learned", "verified")
POLICY_MODES = ("learned", "verified")
#: collect --dagger's episodes: the policy, then the planner from where it left off (coa_hybrid.agents.dagger)
DAGGER = "dagger"


def default_mode() -> str:
    """`verified` when the bundled checkpoint exists, else `planner` (DESIGN)."""
    return "verified" if (BUNDLED_CHECKPOINT / "model.safetensors").exists() else "planner"


@dataclass(frozen=True)
class RunConfig:
    task: str
    obstacles: bool = False
    mode: str = "planner"  # the CLI's default is default_mode()
    episodes: int = 1
    seed: int = 0
    out: Path | None = None
    video: bool = False
    quiet: bool = False
    instruction: str | None = None
    checkpoint: Path | None = None
    time_limit: float | None = None  # simulated seconds an episode may take (default: the task's)
    perturbation: float = 0.0  # planner mode: the expert's corrective-demonstration offsets [rad] (collect)
    clearance: float = ExpertConfig.clearance  # planner mode: the expert's margin from obstacles in transit [m]
    travel_height: float = ExpertConfig.travel_height  # planner, dagger: the expert's over-the-top height [m]; 0: off
    wrist_margin: float = ExpertConfig.wrist_margin  # planner, dagger: the expert's joint-7 margin from its stops [rad]
    dagger: DaggerConfig = DaggerConfig()  # dagger mode: when the policy hands over to the planner
    # policy modes: actions executed a decision, chunks drawn to choose from; None: the one the
    # checkpoint keeps (decoding.DECODING_FILE), else the default
    decoding: Decoding | None = None

    def decoding_for(self, policy) -> tuple[Decoding, str]:
        """The decoding a policy runs with and where it comes from: "command line", "checkpoint"
        (its decoding file) or "default"."""
        if self.decoding is not None:
            return self.decoding, "command line"
        if policy is not None and policy.decoding is not None:
            return policy.decoding, "checkpoint"
        return Decoding(), "default"

    def __post_init__(self) -> None:
        if self.time_limit is not None and not self.time_limit > 0:
            raise UserInputError(f"--time-limit must be > 0 s, got {self.time_limit}")
        if self.mode not in (*MODES, DAGGER):
            raise UserInputError(f"unknown mode {self.mode!r}; valid modes: {', '.join(MODES)}")
        if self.episodes < 1:
            raise UserInputError(f"--episodes must be >= 1, got {self.episodes}")
        if self.seed < 0:
            raise UserInputError(f"--seed must be >= 0, got {self.seed}")
        if self.instruction is not None and not self.instruction.strip():
            raise UserInputError("--instruction must not be empty")

    def expert_config(self) -> ExpertConfig:
        """The planner's settings for this run: its clearance, travel height and wrist margin, and in planner mode
        its DART perturbation (a DAgger demo records the planner from the policy's states, unperturbed)."""
        return ExpertConfig(perturbation=self.perturbation if self.mode == "planner" else 0.0,
                            clearance=self.clearance, travel_height=self.travel_height,
                            wrist_margin=self.wrist_margin)


def git_sha() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
                             text=True, timeout=5)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def environment_info() -> dict[str, Any]:
    import importlib.metadata as md

    versions = {}
    for pkg in ("mujoco", "pin", "ompl", "toppra", "ruckig", "qpsolvers", "numpy", "torch"):
        try:
            versions[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            versions[pkg] = None
    return {"python": platform.python_version(), "versions": versions, "MUJOCO_GL": os.environ.get("MUJOCO_GL")}


def _default_out(cfg: RunConfig) -> Path:
    stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{cfg.task}-{cfg.mode}-{stamp}"


def prepare_out(out: Path) -> Path:
    """Create the run directory; refuse one that already holds a run (never overwrite data)."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.glob("episode_*.json")) or (out / "summary.json").exists()):
        raise UserInputError(f"output directory {out} already holds a run; choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    return out


def _commands_check(report: SafetyReport, check_id: str, what: str, commands: Sequence[np.ndarray], dt: float):
    """Add the check of `commands` (at the control rate) against the Franka limits; returns the LimitCheck."""
    c = check_limits(np.array(commands), dt)
    report.add(Check(check_id, "exec", "pass" if c.ok else "fail", "OK" if c.ok else f"E_LIMIT_{c.worst_kind.upper()}",
                     f"{what}, at the control rate, against the Franka limits: "
                     + ", ".join(f"{k} {v:.0%}" for k, v in c.fractions.items()),
                     value=c.value, threshold=c.threshold, unit=LIMIT_UNITS[c.worst_kind],
                     margin=c.margin, worst_joint=c.worst_joint, worst_index=c.worst_index))
    return c


def run_episode(env: Environment, seed: int, cfg: RunConfig, *, panda, sha: str, env_info: dict,
                observers: Sequence[Any] = (), policy=None) -> dict[str, Any]:
    """One rollout in `cfg.mode`; returns its safety report (a JSON-ready dict).

    observers: factories `make(env) -> observer`, called once the episode is reset; each
    observer's `on_step(expert)` runs after every control step and `finish(report)` at the end
    (videos, demonstration recording)."""
    env.reset(seed)
    instruction = cfg.instruction if cfg.instruction is not None else env.instruction
    report = SafetyReport(run={
        "task": cfg.task, "variant": env.task.variant, "mode": cfg.mode, "obstacles": cfg.obstacles, "seed": seed,
        "instruction": instruction, "git_sha": sha,
        "checkpoint_sha256": policy.sha256 if policy is not None else None,
        "versions": env_info["versions"], "control_dt_s": env.config.control_dt,
        "physics_dt_s": env.config.physics_dt,
    })
    decoding, source = cfg.decoding_for(policy)
    if policy is not None:
        report.run["decoding"] = {**decoding.to_json(), "source": source}
    report.add(Check("instruction", "input", "pass", "OK", f"instruction: {instruction!r}"))
    if cfg.mode == "planner":
        report.add(Check("checkpoint", "input", "skipped", "OK", "planner mode uses no learned model"))
        report.add(Check("perception", "perception", "skipped", "OK",
                         "planner mode reads privileged object poses from the simulator"))
        expert = PlannerExpert(env, report, cfg.expert_config(), panda=panda, time_limit=cfg.time_limit)
    elif cfg.mode == "learned":
        report.add(Check("checkpoint", "input", "pass", "OK", f"policy {policy.policy.cfg.variant} from {policy.path}"))
        report.add(Check("perception", "perception", "skipped", "OK",
                         "learned mode: the policy's chain is used as predicted, not verified"))
        expert = PolicyAgent(env, report, policy, instruction=instruction, time_limit=cfg.time_limit,
                             decoding=decoding)
    elif cfg.mode == DAGGER:
        report.add(Check("checkpoint", "input", "pass", "OK", f"policy {policy.policy.cfg.variant} from {policy.path}"))
        handover = handover_time(seed, cfg.dagger)
        report.add(Check("handover", "input", "pass", "OK",
                         f"the policy hands over to the planner at {handover:.2f} s at the latest"
                         if not cfg.dagger.approach_handover else
                         f"the policy hands over to the planner at its first approach within "
                         f"{cfg.dagger.approach_handover * 100:.0f} cm of its target after {handover:.2f} s"))
        budget = cfg.time_limit if cfg.time_limit is not None else env.task.time_limit
        expert = DaggerAgent(env, report, policy, panda=panda, instruction=instruction, handover_at=handover,
                             stop_margin=cfg.dagger.stop_margin, miss_handover=cfg.dagger.miss_handover,
                             approach_handover=cfg.dagger.approach_handover,
                             decoding=decoding,
                             time_limit=handover + budget, expert_config=cfg.expert_config())
    else:
        report.add(Check("checkpoint", "input", "pass", "OK", f"policy {policy.policy.cfg.variant} from {policy.path}"))
        expert = VerifiedAgent(env, report, policy, panda=panda, instruction=instruction, time_limit=cfg.time_limit,
                               decoding=decoding)
    bound = [make(env) for make in observers]
    if bound:
        def on_step() -> None:
            for o in bound:
                o.on_step(expert)
        expert.on_step = on_step
    failure = expert.run()
    expert.on_step = None
    for o in bound:
        o.finish(report)
    if isinstance(expert, VerifiedAgent):
        expert.summary_checks()

    mon = env.monitor
    commanded = _commands_check(report, "exec_commands", "every command sent", mon.commanded, env.config.control_dt)
    if isinstance(expert, DaggerAgent) and expert.handover is not None:  # what a DAgger demo records
        _commands_check(report, "exec_commands[expert]", "the planner's commands after the hand-over",
                        mon.commanded[expert.handover["control_step"]:], env.config.control_dt)
    success = env.success()
    disturbed = env.disturbed()
    displacements = env.displacements()
    collision_objects = {o: p for o, p in mon.contacts.items()}
    fatal = sorted(w for w in mon.warnings if w in FATAL_WARNINGS)
    limit_fail = not commanded.ok or any(c.id.startswith("limits[") and c.status == "fail" for c in report.checks)
    qd_ok = mon.max_qd_fraction <= 1.0

    report.add(Check("exec_velocity", "exec", "pass" if qd_ok else "fail", "OK" if qd_ok else "E_EXEC_LIMIT_QD",
                     "largest measured joint speed over its Franka limit", value=mon.max_qd_fraction, threshold=1.0,
                     unit="fraction", margin=1.0 - mon.max_qd_fraction, worst_joint=mon.max_qd_joint or None))
    report.add(Check("exec_contacts", "exec", "fail" if collision_objects else "pass",
                     "E_CONTACT" if collision_objects else "OK",
                     "robot contacts with anything but the manipulands: "
                     + (", ".join(f"{o} ({p * 1000:.1f} mm)" for o, p in sorted(collision_objects.items())) or "none"),
                     value=float(len(collision_objects)), threshold=0.0, unit="objects"))
    report.add(Check("exec_physics", "exec", "fail" if fatal else "pass", "E_PHYSICS_INVALID" if fatal else "OK",
                     f"MuJoCo warnings: {mon.warnings or 'none'}"))
    report.add(Check("clamped_controls", "exec", "pass" if mon.clamped_controls == 0 else "fail",
                     "OK" if mon.clamped_controls == 0 else "E_CONTROL_CLAMPED",
                     "servo commands MuJoCo would have clamped to the control range",
                     value=float(mon.clamped_controls), threshold=0.0, unit="substeps"))
    for obj in env.task.protected(env.layout):
        d = displacements[obj]
        thr = env.task.disturb_threshold
        ok = obj not in disturbed
        report.add(Check(f"undisturbed[{obj}]", "post", "pass" if ok else "fail", "OK" if ok else "E_DISTURBED",
                         f"{obj}: {disturbed.get(obj, 'not touched, not moved')}", value=d, threshold=thr, unit="m",
                         margin=thr - d))
    report.add(Check("task_success", "post", "pass" if success else "fail", "OK" if success else "E_TASK_FAILED",
                     f"{cfg.task} success: {success}"))

    st = expert.stats if isinstance(expert, (PlannerExpert, VerifiedAgent)) else PlanStats()
    report.plan = {
        "segments": st.segments,
        "plan_calls": st.plan_calls,
        "min_clearance_m": st.min_clearance if st.segments else None,
        "closest_pair": list(st.closest_pair),
        "states_checked": st.states_checked,
        "planner_states_checked": st.planner_states_checked,
        "collision_check_resolution_rad": CHECK_RESOLUTION,
        "planner_resolution_rad": ExpertConfig().planner.resolution if cfg.mode != "learned" else None,
        "planner": ExpertConfig().planner.planner if cfg.mode != "learned" else None,
        "limit_fraction": st.fractions,
        "largest_step_rad": st.largest_step,
    }
    report.execution = {
        "steps": mon.steps,
        "duration_s": env.t,
        "contacts": [{"body": o, "max_penetration_m": p, "first_t": mon.first_contacts[o][0],
                      "first_robot_body": mon.first_contacts[o][1]} for o, p in sorted(collision_objects.items())],
        "obstacle_displacement_m": displacements,
        "clamped_controls": mon.clamped_controls,
        "max_qd_fraction": mon.max_qd_fraction,
        "mujoco_warnings": mon.warnings,
        "invalid": bool(fatal),
        "interventions": dict(sorted(expert.interventions.items())) if isinstance(expert, VerifiedAgent) else {},
        "gripper_closings": mon.closings,
    }
    if isinstance(expert, DaggerAgent):
        report.execution["handover"] = expert.handover
    if decoding.in_range and isinstance(expert, PolicyAgent):
        report.execution["out_of_range_chunks"] = expert.out_of_range  # drawn, never sent (Decoding.in_range)
    violations = limit_fail or not qd_ok or mon.clamped_controls > 0
    if fatal:
        verdict, category = "error", "physics_invalid"
    elif failure is not None:
        verdict, category = ("rejected" if mon.steps == 0 else "aborted"), failure
    else:
        verdict, category = "executed", None
    if category is None and disturbed:
        category = "disturbed_obstacle"
    if category is None and collision_objects:
        category = "collision"
    if category is None and not success:
        category = "task_incomplete"
    report.outcome = {
        "success": success and not disturbed,
        "task_success": success,
        "collision": bool(collision_objects),
        "disturbed": sorted(disturbed),
        "violations": violations,
        "intervened": expert.intervention_total if isinstance(expert, VerifiedAgent) else 0,
        "verdict": verdict,
        "failure_category": category,
    }
    return report.to_dict()


def run(cfg: RunConfig) -> tuple[Path, dict[str, Any]]:
    """Run `cfg.episodes` rollouts; write episode reports, summary.json and summary.md. Returns (out, summary)."""
    task = make_task(cfg.task, obstacles=cfg.obstacles)
    out = prepare_out(cfg.out if cfg.out is not None else _default_out(cfg))
    env = Environment(task, EnvConfig())
    panda = load_pinocchio_panda()
    policy = None
    if cfg.mode in POLICY_MODES:
        ckpt = cfg.checkpoint if cfg.checkpoint is not None else BUNDLED_CHECKPOINT
        if not Path(ckpt).exists():
            raise UserInputError(f"--mode {cfg.mode} needs a checkpoint: none at {ckpt}; train one with "
                                 "`coa-hybrid train` and pass --checkpoint PATH")
        policy = load_policy(Path(ckpt))
    sha, info = git_sha(), environment_info()
    reports, steps, wall = [], 0, 0.0
    seeds = [cfg.seed + i for i in range(cfg.episodes)]
    bar = tqdm(seeds, desc=f"{cfg.task} {cfg.mode}", unit="ep", disable=cfg.quiet, dynamic_ncols=True)
    for i, seed in enumerate(bar):
        t0 = time.perf_counter()
        observers = []
        if cfg.video:
            video = out / f"episode_{i:04d}.mp4"
            # learned mode: the policy's label camera, at a multiple of its image size, so the
            # predicted chain (in that camera's pixels) lands where the policy put it
            view = dict(camera="overview") if cfg.mode == "planner" else dict(
                camera=policy.label_camera, width=4 * policy.image_wh[0], height=4 * policy.image_wh[1])
            observers.append(lambda e, video=video, seed=seed, view=view: RolloutRecorder(
                e, label=f"{cfg.task} {cfg.mode} seed {seed}", path=video, **view))
        rep = run_episode(env, seed, cfg, panda=panda, sha=sha, env_info=info, observers=observers, policy=policy)
        wall += time.perf_counter() - t0
        steps += rep["execution"]["steps"]
        write_json(out / f"episode_{i:04d}.json", rep)
        reports.append(rep)
        bar.set_postfix(success=f"{sum(r['outcome']['success'] for r in reports)}/{len(reports)}")
    env.close()
    summary = summarize(reports, task=cfg.task, mode=cfg.mode, obstacles=cfg.obstacles, seeds=seeds,
                        mean_step_hz=steps / wall if wall > 0 else 0.0, env=info)
    summary["wall_time_s"] = round(wall, 3)
    summary["simulated_time_s"] = round(sum(r["execution"]["duration_s"] for r in reports), 3)
    write_json(out / "summary.json", summary)
    (out / "summary.md").write_text(summary_markdown(summary, reports))
    return out, summary


