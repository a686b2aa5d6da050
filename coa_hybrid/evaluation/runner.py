"""`coa-hybrid run`: roll out episodes of a task in one mode and write the reports.

Episode i uses seed S + i, so any episode can be replayed alone with `--seed S+i --episodes 1`
and gives the same report.
"""

from __future__ import annotations

import os
import platform
import subprocess
import time
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Sequence

from tqdm import tqdm

from coa_hybrid.agents.base import Agent
from coa_hybrid.agents.dagger import DaggerConfig
from coa_hybrid.agents.modes import MODES, Episode, Mode
from coa_hybrid.agents.planner import ExpertConfig
from coa_hybrid.constants import MAX_SEED
from coa_hybrid.errors import ConfigError, UserInputError
from coa_hybrid.evaluation.backends import check_backend, imap_unordered
from coa_hybrid.evaluation.rundir import RunDirectory, settings_json
from coa_hybrid.evaluation.summary import write_summary
from coa_hybrid.evaluation.truth import ProposalAudit, ground_truth_check, verify_checks
from coa_hybrid.evaluation.video import RolloutRecorder
from coa_hybrid.policy.decoding import Decoding
from coa_hybrid.policy.loading import BUNDLED_CHECKPOINT, LoadedPolicy, load_policy
from coa_hybrid.report import Check, FailureCategory, SafetyReport, Verdict, add_command_check, write_json
from coa_hybrid.sim.env import EnvConfig, Environment
from coa_hybrid.sim.monitor import FATAL_WARNINGS
from coa_hybrid.sim.noise import DEPTH_NOISES
from coa_hybrid.sim.variants import check_variant
from coa_hybrid.tasks import make_task
from planners.path import CHECK_RESOLUTION
from robots.pinocchio_panda import PinocchioPanda, load_pinocchio_panda

#: an episode observer's factory, called once the episode is reset: `on_step(agent)` after every
#: control step, `finish(report)` at the end (videos, demonstration recording)
Observer = Callable[[Environment], Any]


def check_episodes(seed: int, episodes: int, time_limit: float | None) -> None:
    """The settings `run` and `ablate` share: --episodes >= 1 with every seed --seed ..
    --seed + --episodes - 1 in 0..MAX_SEED, and a time limit (None: the task's) finite and > 0."""
    if time_limit is not None and not 0 < time_limit < float("inf"):
        raise ConfigError(f"--time-limit must be a finite number of seconds > 0, got {time_limit}")
    if episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {episodes}")
    if seed < 0 or seed + episodes - 1 > MAX_SEED:
        raise ConfigError(f"the seeds --seed .. --seed + --episodes - 1 must lie in 0..{MAX_SEED}, got "
                          f"{seed}..{seed + episodes - 1}")


def default_mode() -> str:
    """`verified` when the bundled checkpoint exists, else `planner`."""
    return "verified" if (BUNDLED_CHECKPOINT / "model.safetensors").exists() else "planner"


@dataclass(frozen=True)
class RunConfig:
    """time_limit: simulated seconds an episode may take (None: the task's); expert: the planner's
    settings (its perturbation applies in planner mode only); dagger: when a DAgger episode hands
    over; decoding: how a policy's chunks become commands (None: the checkpoint's, else the default)."""

    task: str
    obstacles: bool = False
    variant: str = "default"  # the scene variant (sim.variants.VARIANTS)
    mode: str = "planner"
    episodes: int = 1
    seed: int = 0
    out: Path | None = None
    video: bool = False
    rerun: Path | None = None  # a Rerun recording (.rrd) of each episode (several: FILE_<i>.rrd)
    quiet: bool = False
    instruction: str | None = None
    checkpoint: Path | None = None
    time_limit: float | None = None
    expert: ExpertConfig = ExpertConfig()
    dagger: DaggerConfig = DaggerConfig()
    decoding: Decoding | None = None
    world: str | None = None  # the world the agent checks against (agents.modes.WORLDS); None: the mode's
    depth_noise: str = "none"  # what the depth sensor adds (sim.noise.DEPTH_NOISES)
    resume: bool = False  # complete the run in `out` (the same settings; the missing episodes only)
    workers: int = 1  # episodes at once (local processes, or a local Ray's CPUs)
    backend: str = "local"  # where they run (evaluation.backends.BACKENDS)
    address: str | None = None  # with backend "ray": a running cluster (None: a local Ray)

    def __post_init__(self) -> None:
        check_backend(self.backend, self.address, self.workers)
        check_episodes(self.seed, self.episodes, self.time_limit)
        check_variant(self.variant)
        if self.mode not in MODES:
            raise ConfigError(f"unknown mode {self.mode!r}; valid modes: {', '.join(m for m in MODES if MODES[m].public)}")
        if self.instruction is not None and not self.instruction.strip():
            raise ConfigError("--instruction must not be empty")
        if self.instruction is not None:
            try:
                self.instruction.encode("utf-8")
            except UnicodeEncodeError:
                raise ConfigError("--instruction must be UTF-8 text (it holds bytes that are not)") from None
        if self.decoding is not None and not MODES[self.mode].policy:
            raise ConfigError(f"--execute, --samples, --in-range and --track set how a policy decodes; {self.mode} "
                              f"mode runs none (use them with --mode {', '.join(m for m in MODES if MODES[m].policy and MODES[m].public)})")
        if self.rerun is not None and Path(self.rerun).suffix != ".rrd":
            raise ConfigError(f"--rerun names a .rrd file, got {self.rerun}")
        if self.depth_noise not in DEPTH_NOISES:
            raise ConfigError(f"unknown depth noise {self.depth_noise!r}; valid: {', '.join(DEPTH_NOISES)}")
        worlds = MODES[self.mode].worlds
        if self.world is not None and self.world not in worlds:
            raise ConfigError(f"--world {self.world} is not one of {self.mode} mode's: {', '.join(worlds)}")

    @property
    def world_name(self) -> str:
        """The world the episode's agent checks against."""
        return self.world or MODES[self.mode].worlds[0]

    def decoding_for(self, policy: LoadedPolicy | None) -> tuple[Decoding, str]:
        """The decoding a policy runs with and where it comes from: "command line", "checkpoint"
        (its decoding file) or "default"."""
        if self.decoding is not None:
            return self.decoding, "command line"
        if policy is not None and policy.decoding is not None:
            return policy.decoding, "checkpoint"
        return Decoding(), "default"

    def expert_config(self) -> ExpertConfig:
        """The planner's settings in this mode: without DART offsets unless the mode perturbs (a
        DAgger demo records the planner from the policy's states, unperturbed)."""
        return self.expert if MODES[self.mode].perturbs else replace(self.expert, perturbation=0.0)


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
    for pkg in ("mujoco", "pin", "ompl", "ruckig", "qpsolvers", "numba", "numpy", "torch"):
        try:
            versions[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            versions[pkg] = None
    return {"python": platform.python_version(), "versions": versions, "MUJOCO_GL": os.environ.get("MUJOCO_GL")}


def _default_out(cfg: RunConfig) -> Path:
    stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{cfg.task}-{cfg.mode}-{stamp}"


def _start_report(env: Environment, seed: int, cfg: RunConfig, instruction: str, policy: LoadedPolicy | None,
                  sha: str, env_info: dict) -> SafetyReport:
    """The report's run block and its input checks."""
    report = SafetyReport(run={
        "task": cfg.task, "variant": env.task.variant, "mode": cfg.mode, "obstacles": cfg.obstacles, "seed": seed,
        "instruction": instruction, "world": cfg.world_name, "depth_noise": cfg.depth_noise, "git_sha": sha,
        "checkpoint_sha256": policy.sha256 if policy is not None else None,
        "versions": env_info["versions"], "control_dt_s": env.config.control_dt,
        "physics_dt_s": env.config.physics_dt,
    })
    if policy is not None:
        decoding, source = cfg.decoding_for(policy)
        report.run["decoding"] = {**decoding.to_json(), "source": source}
    report.add(instruction_check(instruction, policy))
    if policy is None:  # else the policy's agent adds it at the end (PolicyAgent.checkpoint_check)
        report.add(Check("checkpoint", "input", "skipped", "OK", f"{cfg.mode} mode uses no learned model"))
    return report


def instruction_check(instruction: str, policy: LoadedPolicy | None) -> Check:
    """Whether the policy reads the instruction whole: it fails (E_INSTRUCTION_UNREAD) when words
    are outside its vocabulary or past its text length; skipped where no policy reads it."""
    if policy is None:
        return Check("instruction", "input", "skipped", "OK", f"instruction: {instruction!r} (no policy reads it)")
    unknown, dropped = policy.tokenizer.unread(instruction)
    ok = not unknown and not dropped
    return Check("instruction", "input", "pass" if ok else "fail", "OK" if ok else "E_INSTRUCTION_UNREAD",
                 f"instruction: {instruction!r}" + ("" if ok else
                 f"; the policy does not read {', '.join(map(repr, unknown[:5])) or 'no unknown word'}"
                 f"{f' and {dropped} words past its {policy.tokenizer.max_len}' if dropped else ''}"),
                 value=float(len(unknown) + dropped), threshold=0.0, unit="words unread")


def _act(agent: Agent, env: Environment, report: SafetyReport, observers: Sequence[Observer]
         ) -> FailureCategory | None:
    """Run the agent with the observers bound; then let them and the agent finish."""
    bound = [make(env) for make in observers]
    if bound:
        def on_step() -> None:
            for o in bound:
                o.on_step(agent)
        agent.actuator.on_step = on_step
    failure = agent.run()
    agent.actuator.on_step = None
    for o in bound:
        o.finish(report)
    agent.finish(report)
    return failure


def _execution_checks(report: SafetyReport, env: Environment, task_name: str) -> dict[str, Any]:
    """The checks of what was executed and of the outcome; what the outcome is made of."""
    mon = env.monitor
    success = env.success()
    disturbed = env.disturbed()
    contacts = dict(mon.contacts)
    fatal = sorted(w for w in mon.warnings if w in FATAL_WARNINGS)
    qd_ok = mon.max_qd_fraction <= 1.0
    report.add(Check("exec_velocity", "exec", "pass" if qd_ok else "fail", "OK" if qd_ok else "E_EXEC_LIMIT_QD",
                     "largest measured joint speed over its Franka limit", value=mon.max_qd_fraction, threshold=1.0,
                     unit="fraction", margin=1.0 - mon.max_qd_fraction, worst_joint=mon.max_qd_joint or None))
    report.add(Check("exec_contacts", "exec", "fail" if contacts else "pass", "E_CONTACT" if contacts else "OK",
                     "robot contacts with anything but the manipulands: "
                     + (", ".join(f"{o} ({p * 1000:.1f} mm)" for o, p in sorted(contacts.items())) or "none"),
                     value=float(len(contacts)), threshold=0.0, unit="objects"))
    report.add(Check("exec_physics", "exec", "fail" if fatal else "pass", "E_PHYSICS_INVALID" if fatal else "OK",
                     f"MuJoCo warnings: {mon.warnings or 'none'}"))
    report.add(Check("clamped_controls", "exec", "pass" if mon.clamped_controls == 0 else "fail",
                     "OK" if mon.clamped_controls == 0 else "E_CONTROL_CLAMPED",
                     "servo commands MuJoCo would have clamped to the control range",
                     value=float(mon.clamped_controls), threshold=0.0, unit="substeps"))
    displacements = env.displacements()
    for obj in env.protected():
        d, thr = displacements[obj], env.task.disturb_threshold
        ok = obj not in disturbed
        report.add(Check(f"undisturbed[{obj}]", "post", "pass" if ok else "fail", "OK" if ok else "E_DISTURBED",
                         f"{obj}: {disturbed.get(obj, 'not touched, not moved')}", value=d, threshold=thr, unit="m",
                         margin=thr - d))
    report.add(Check("task_success", "post", "pass" if success else "fail", "OK" if success else "E_TASK_FAILED",
                     f"{task_name} success: {success}"))
    for cid, done, what in env.task.outcome_checks(env.model, env.data, env.layout):
        report.add(Check(cid, "post", "pass" if done else "fail", "OK" if done else "E_TASK_FAILED", what))
    return {"success": success, "disturbed": disturbed, "contacts": contacts, "fatal": fatal, "qd_ok": qd_ok,
            "displacements": displacements}


def _plan_block(agent: Agent, mode: Mode) -> dict[str, Any]:
    st = agent.stats
    return {
        "segments": st.segments,
        "plan_calls": st.plan_calls,
        "min_clearance_m": st.min_clearance if st.segments else None,
        "closest_pair": list(st.closest_pair),
        "states_checked": st.states_checked,
        "planner_states_checked": st.planner_states_checked,
        "collision_check_resolution_rad": CHECK_RESOLUTION,
        "planner_resolution_rad": ExpertConfig().planner.resolution if mode.plans else None,
        "planner": ExpertConfig().planner.planner if mode.plans else None,
        "limit_fraction": st.fractions,
        "largest_step_rad": st.largest_step,
    }


def _outcome(env: Environment, agent: Agent, failure: FailureCategory | None, seen: dict[str, Any],
             violations: bool) -> dict[str, Any]:
    if seen["fatal"]:
        verdict, category = Verdict.ERROR, FailureCategory.PHYSICS_INVALID
    elif failure is not None:
        verdict, category = (Verdict.REJECTED if env.monitor.steps == 0 else Verdict.ABORTED), failure
    else:
        verdict, category = Verdict.EXECUTED, None
    if category is None and seen["disturbed"]:
        category = FailureCategory.DISTURBED_OBSTACLE
    if category is None and seen["contacts"]:
        category = FailureCategory.COLLISION
    if category is None and not seen["success"]:
        category = FailureCategory.TASK_INCOMPLETE
    return {
        "success": seen["success"] and not seen["disturbed"],
        "task_success": seen["success"],
        "collision": bool(seen["contacts"]),
        "disturbed": sorted(seen["disturbed"]),
        "violations": violations,
        "intervened": agent.intervention_total,
        "verdict": verdict,
        "failure_category": category,
    }


def run_episode(env: Environment, seed: int, cfg: RunConfig, *, panda: PinocchioPanda, sha: str, env_info: dict,
                observers: Sequence[Observer] = (), policy: LoadedPolicy | None = None) -> dict[str, Any]:
    """One rollout in `cfg.mode`; returns its safety report (a JSON-ready dict)."""
    env.reset(seed)
    mode = MODES[cfg.mode]
    instruction = cfg.instruction if cfg.instruction is not None else env.instruction
    report = _start_report(env, seed, cfg, instruction, policy, sha, env_info)
    audit = ProposalAudit(env, panda, policy.record_every) if cfg.mode == "verified" else None
    agent = mode.build(Episode(env, report, panda, seed, instruction, cfg.time_limit, cfg.expert_config(),
                               cfg.dagger, policy, cfg.decoding_for(policy)[0], cfg.world_name, audit,
                               cfg.depth_noise))
    agent.actuator.deadline = agent.time_limit
    report.run["time_limit_s"] = agent.time_limit
    failure = _act(agent, env, report, observers)
    if audit is not None:  # the evaluator's side: the verifier's acceptances against the truth
        report.checks = verify_checks(report.checks, report.affordances)
        report.add(ground_truth_check(report.affordances))
    mon, dt = env.monitor, env.config.control_dt
    # from rest: the robot stood still at the first target (after the reset's settling), so the
    # first commands' acceleration is checked too
    commanded = add_command_check(report, "exec_commands", "every command sent, from rest",
                                  [mon.commanded[0]] + list(mon.commanded), dt)
    agent.command_checks(report)
    limit_fail = not commanded.ok or any(c.id.startswith("limits[") and c.status == "fail" for c in report.checks)
    seen = _execution_checks(report, env, cfg.task)
    report.plan = _plan_block(agent, mode)
    report.execution = {
        "steps": mon.steps,
        "duration_s": env.t,
        "contacts": [{"body": o, "max_penetration_m": p, "first_t": mon.first_contacts[o][0],
                      "first_robot_body": mon.first_contacts[o][1]} for o, p in sorted(seen["contacts"].items())],
        "obstacle_displacement_m": seen["displacements"],
        "clamped_controls": mon.clamped_controls,
        "max_qd_fraction": mon.max_qd_fraction,
        "mujoco_warnings": mon.warnings,
        "invalid": bool(seen["fatal"]),
        "interventions": dict(sorted(agent.interventions.items())),
        "gripper_closings": mon.closings,
        **agent.execution(),
    }
    violations = limit_fail or not seen["qd_ok"] or mon.clamped_controls > 0
    report.outcome = _outcome(env, agent, failure, seen, violations)
    return report.to_dict()


def _load_run_policy(cfg: RunConfig) -> LoadedPolicy | None:
    """The policy of a policy mode (the bundled checkpoint unless --checkpoint), with its decoding
    checked; None in planner mode."""
    if not MODES[cfg.mode].policy:
        return None
    ckpt = cfg.checkpoint if cfg.checkpoint is not None else BUNDLED_CHECKPOINT
    if not Path(ckpt).exists():
        raise UserInputError(f"--mode {cfg.mode} needs a checkpoint: none at {ckpt}; train one with "
                             "`coa-hybrid train` and pass --checkpoint PATH")
    policy = load_policy(Path(ckpt))
    policy.check_decoding(cfg.decoding_for(policy)[0])
    return policy


def _video_observer(cfg: RunConfig, policy: LoadedPolicy | None, path: Path, seed: int) -> Observer:
    """An observer that writes the episode's video with the overlays drawn in."""
    # learned mode: the policy's label camera, at a multiple of its image size, so the
    # predicted chain (in that camera's pixels) lands where the policy put it
    view = dict(camera="overview") if policy is None else dict(
        camera=policy.label_camera, width=4 * policy.image_wh[0], height=4 * policy.image_wh[1])
    return lambda e: RolloutRecorder(e, label=f"{cfg.task} {cfg.mode} seed {seed}", path=path, **view)


def rerun_path(path: Path, index: int, episodes: int) -> Path:
    """Episode `index`'s recording: `path` itself for a single episode, else path's stem + _<index>."""
    path = Path(path)
    return path if episodes == 1 else path.with_name(f"{path.stem}_{index:04d}{path.suffix}")


def _rerun_observer(cfg: RunConfig, index: int, seed: int, made: list) -> Observer:
    """An observer that writes the episode's Rerun recording (kept in `made`: the finished report
    is logged into it once the episode is over)."""
    from coa_hybrid.evaluation.rerun import RerunRecorder

    path = rerun_path(cfg.rerun, index, cfg.episodes)
    return lambda e: made.append(RerunRecorder(e, path, label=f"{cfg.task}-{cfg.mode}-seed{seed}")) or made[-1]


#: what a process keeps between the episodes it runs, whichever command sent them (`run`,
#: `collect`, `ablate`; in this process or a worker): the environment of one task, obstacles and variant
#: setting, the Panda, the provenance, the policies loaded (by the caller's key)
_WORKER: dict[str, Any] = {}


def worker_context(task: str, obstacles: bool, variant: str = "default") -> dict[str, Any]:
    """This process's `env` (for `task`, made anew when another task ran before), `panda`, `sha`, `info`."""
    key = (task, obstacles, variant)
    if _WORKER.get("key") != key:
        if "env" in _WORKER:
            _WORKER["env"].close()
        _WORKER.update(key=key, env=Environment(make_task(task, obstacles=obstacles, variant=variant), EnvConfig()))
    if "panda" not in _WORKER:
        _WORKER.update(panda=load_pinocchio_panda(), sha=git_sha(), info=environment_info())
    return _WORKER


def worker_policy(key: tuple, load: Callable[[], LoadedPolicy | None]) -> LoadedPolicy | None:
    """The policy this process loaded under `key`, loaded by `load()` the first time."""
    policies = _WORKER.setdefault("policies", {})
    if key not in policies:
        policies[key] = load()
    return policies[key]


def release_worker() -> None:
    """Forget what this process kept (each command starts and ends with it)."""
    if "env" in _WORKER:
        _WORKER["env"].close()
    _WORKER.clear()


def _episode_job(job: tuple[RunConfig, Path, int, int]) -> tuple[int, dict[str, Any], float]:
    """One episode of a run, in whichever process the backend chose: (index, report, wall seconds)."""
    cfg, out, i, seed = job
    ctx = worker_context(cfg.task, cfg.obstacles, cfg.variant)
    policy = worker_policy((cfg.mode, cfg.checkpoint), lambda: _load_run_policy(cfg))
    t0 = time.perf_counter()
    observers = [_video_observer(cfg, policy, out / f"episode_{i:04d}.mp4", seed)] if cfg.video else []
    recordings: list = []
    if cfg.rerun is not None:
        observers.append(_rerun_observer(cfg, i, seed, recordings))
    rep = run_episode(ctx["env"], seed, cfg, panda=ctx["panda"], sha=ctx["sha"], env_info=ctx["info"],
                      observers=observers, policy=policy)
    for r in recordings:
        r.close(rep)
    return i, rep, time.perf_counter() - t0


def run(cfg: RunConfig) -> tuple[Path, dict[str, Any]]:
    """Run `cfg.episodes` rollouts; write episode reports, summary.json and summary.md. Returns (out, summary).

    The episodes run on `cfg.backend` (`backends.imap_unordered`: this process, local worker
    processes or Ray tasks); each report is written here as it arrives. The run directory is owned
    by this process (`RunDirectory`); `cfg.resume` runs only the episodes it lacks. Interrupted
    (SIGINT, or SIGTERM as the command line maps it), the summary is written over the episodes
    finished, marked `interrupted`, before the interruption goes on."""
    release_worker()
    # a missing checkpoint or a decoding it refuses: an error before anything runs (this process's
    # episodes then use this policy)
    worker_policy((cfg.mode, cfg.checkpoint), lambda: _load_run_policy(cfg))
    out = Path(cfg.out if cfg.out is not None else _default_out(cfg))
    seeds = [cfg.seed + i for i in range(cfg.episodes)]
    with RunDirectory(out, settings_json(cfg), resume=cfg.resume) as rd:
        done = rd.finished(seeds)
        info = environment_info()
        reports, steps, wall = dict(done), 0, 0.0

        def summary(interrupted: bool = False) -> dict[str, Any]:
            """summary.json and summary.md over the episodes finished."""
            done_reports = [reports[i] for i in sorted(reports)]
            timing = {"wall_time_s": round(wall, 3),
                      "simulated_time_s": round(sum(r["execution"]["duration_s"] for r in done_reports), 3)}
            return write_summary(out, done_reports, task=cfg.task, mode=cfg.mode, obstacles=cfg.obstacles,
                                 variant=cfg.variant, steps=steps,
                                 wall=wall, env=info, extra=timing, interrupted=interrupted)

        bar = tqdm(total=len(seeds), initial=len(done), desc=f"{cfg.task} {cfg.mode}", unit="ep",
                   disable=cfg.quiet, dynamic_ncols=True)
        jobs = [(cfg, out, i, seed) for i, seed in enumerate(seeds) if i not in done]
        try:
            for i, rep, seconds in imap_unordered(_episode_job, jobs, backend=cfg.backend, workers=cfg.workers,
                                                  address=cfg.address):
                wall += seconds
                steps += rep["execution"]["steps"]
                write_json(out / f"episode_{i:04d}.json", rep)
                reports[i] = rep
                bar.update(1)
                bar.set_postfix(success=f"{sum(r['outcome']['success'] for r in reports.values())}/{len(reports)}")
        except KeyboardInterrupt:
            if reports:
                summary(interrupted=True)
            raise
        finally:
            bar.close()
            release_worker()
        result = summary()
    return out, result
