"""`coa-hybrid collect`: demonstrations of the planner-only expert (or DAgger episodes: a policy
until it hands over to the expert), recorded with their affordance labels into an HDF5 file
(docs/dataset.md); an interrupted collection resumes where it stopped.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
from tqdm import tqdm

from coa_hybrid.agents.dagger import DaggerConfig
from coa_hybrid.agents.modes import DAGGER
from coa_hybrid.agents.planner import ExpertConfig
from coa_hybrid.data.recorder import LABEL_CAMERA, POLICY_CAMERAS, DemoRecorder, RecordConfig
from coa_hybrid.data.store import EXPERT_ATTRS, demo_names, open_for_collection, update_stats, write_demo
from coa_hybrid.errors import ConfigError, UserInputError
from coa_hybrid.evaluation.backends import check_backend, imap_unordered
from coa_hybrid.evaluation.runner import (RunConfig, environment_info, git_sha, release_worker, run_episode,
                                          worker_context, worker_policy)
from coa_hybrid.sim.variants import check_variant
from coa_hybrid.policy.decoding import Decoding
from coa_hybrid.policy.loading import load_policy

#: [m] the TCP heights `--travel-height` may take: above the release pose and the pot's foliage
#: (CleanTrash), within the Panda's comfortable reach over the table
TRAVEL_HEIGHTS = (0.25, 0.5)
#: the command-line flag of each DaggerConfig field
DAGGER_FLAGS = {"handover_max": "--handover-max", "handover_min": "--handover-min", "stop_margin": "--stop-margin",
                "miss_handover": "--miss-handover", "approach_handover": "--approach-handover"}


@dataclass(frozen=True)
class CollectConfig:
    """episodes: demos to keep (successful, collision-free, nothing disturbed, no violation), with
    at most 2 * episodes + 10 attempts (4 * episodes + 10 with a policy); expert: the planner's
    settings; policy: a checkpoint that drives each episode until it hands over to the planner
    (DAgger), `dagger` saying when; decoding: how its chunks become commands (None: its own)."""

    task: str
    out: Path
    episodes: int
    obstacles: bool = False
    variant: str = "default"  # the scene variant (sim.variants.VARIANTS)
    seed: int = 0
    quiet: bool = False
    record: RecordConfig = RecordConfig()
    expert: ExpertConfig = ExpertConfig()
    policy: Path | None = None
    dagger: DaggerConfig = DaggerConfig()
    decoding: Decoding | None = None
    workers: int = 1  # attempts at once (local processes, or a local Ray's CPUs)
    backend: str = "local"  # where they run (evaluation.backends.BACKENDS)
    address: str | None = None  # with backend "ray": a running cluster

    def __post_init__(self) -> None:
        check_backend(self.backend, self.address, self.workers)
        check_variant(self.variant)
        if self.decoding is not None and self.policy is None:
            raise ConfigError("--execute, --samples, --in-range and --track decode a policy: "
                              "they need --dagger CHECKPOINT")
        if self.policy is None:
            for f in fields(DaggerConfig):
                if getattr(self.dagger, f.name) != f.default:
                    raise ConfigError(f"{DAGGER_FLAGS[f.name]} is a DAgger hand-over: it needs --dagger CHECKPOINT")
        ex = self.expert
        if self.policy is not None and ex.perturbation:
            raise ConfigError("--dagger records the planner from the policy's states: it takes no --perturb")
        if not 0.0 <= ex.perturbation <= 0.1:
            raise ConfigError(f"--perturb must be in [0, 0.1] rad, got {ex.perturbation}")
        if not ExpertConfig.near_clearance <= ex.clearance <= 0.1:
            raise ConfigError(f"--clearance must be in [{ExpertConfig.near_clearance}, 0.1] m, got {ex.clearance}")
        if ex.travel_height and not TRAVEL_HEIGHTS[0] <= ex.travel_height <= TRAVEL_HEIGHTS[1]:
            raise ConfigError(f"--travel-height must be 0 (off) or in [{TRAVEL_HEIGHTS[0]}, {TRAVEL_HEIGHTS[1]}] m, "
                              f"got {ex.travel_height}")
        if not 0.0 <= ex.wrist_margin < 1.0:
            raise ConfigError(f"--wrist-margin must be in [0, 1) rad, got {ex.wrist_margin}")
        if self.episodes < 1:
            raise ConfigError(f"--episodes must be >= 1, got {self.episodes}")
        if self.seed < 0:
            raise ConfigError(f"--seed must be >= 0, got {self.seed}")


#: the fewest recorded steps a DAgger demo keeps (1 s at the 10 Hz policy rate)
MIN_DAGGER_STEPS = 10


def keep_demo(report: dict) -> bool:
    """A planner episode: succeeded, touched nothing, no limit violated. A DAgger episode: it
    succeeded (nothing protected touched or moved; the policy's part may touch the table or the
    bin, as success allows) and the expert's part, the one recorded, kept the limits."""
    o = report["outcome"]
    if report["run"]["mode"] != "dagger":
        return bool(o["success"] and not o["collision"] and not o["disturbed"] and not o["violations"])
    checks = {c["id"]: c for c in report["checks"]}
    expert_ok = checks.get("exec_commands[expert]", {}).get("status") == "pass" and not any(
        c["id"].startswith("limits[") and c["status"] == "fail" for c in report["checks"])
    return bool(o["success"] and not report["execution"]["invalid"] and expert_ok)


def _same_expert(f, cfg: CollectConfig) -> None:
    """A resumed file keeps one expert: refuse settings other than those its demos were recorded with."""
    for name in demo_names(f):
        attrs = f["data"][name].attrs
        for key in EXPERT_ATTRS:
            flag = "--" + ("perturb" if key == "perturbation" else key.replace("_", "-"))
            if key in attrs and not np.isclose(float(attrs[key]), getattr(cfg.expert, key)):
                raise UserInputError(f"{cfg.out} holds demos recorded with {flag} {float(attrs[key]):g}, not "
                                     f"{getattr(cfg.expert, key):g}: resume it with the same settings, or collect "
                                     "into another --out")


def _policy(cfg: CollectConfig):
    """The DAgger policy (None for planner demos), loaded once a process."""
    return None if cfg.policy is None else worker_policy(("dagger", cfg.policy), lambda: load_policy(cfg.policy))


def _attempt(job: tuple) -> tuple[int, dict | None, dict | None]:
    """One episode of a collection in whichever process the backend chose: (seed, the demo's arrays
    and attributes, or None twice when the episode is not kept)."""
    cfg, seed = job
    ctx = worker_context(cfg.task, cfg.obstacles, cfg.variant)
    env, policy = ctx["env"], _policy(cfg)
    run_cfg = RunConfig(task=cfg.task, obstacles=cfg.obstacles, variant=cfg.variant, quiet=True, expert=cfg.expert,
                        mode=DAGGER if cfg.policy else "planner", dagger=cfg.dagger, decoding=cfg.decoding)
    recorders: list[DemoRecorder] = []

    def make(e):
        recorders.append(DemoRecorder(e, cfg.record, from_start=cfg.policy is None))
        return recorders[-1]

    report = run_episode(env, seed, run_cfg, panda=ctx["panda"], sha=ctx["sha"], env_info=ctx["info"],
                         observers=[make], policy=policy)
    rec = recorders[0]
    if not (keep_demo(report) and rec.arrays is not None and (cfg.policy is None or len(rec.steps) >= MIN_DAGGER_STEPS)):
        return seed, None, None
    dagger = {} if cfg.policy is None else {
        "dagger_checkpoint_sha256": policy.sha256, "handover_t": report["execution"]["handover"]["t"],
        "handover_reason": report["execution"]["handover"]["reason"]}
    cams = {f"{c}_K": env.camera(c).K for c in POLICY_CAMERAS}
    return seed, rec.arrays, {
        "task": cfg.task, "variant": env.task.variant, "obstacles": cfg.obstacles, "seed": seed,
        "instruction": report["run"]["instruction"], "success": True, "label_camera": LABEL_CAMERA,
        "record_every": cfg.record.record_every, "control_dt": env.config.control_dt,
        **{k: getattr(cfg.expert, k) for k in EXPERT_ATTRS},
        "report": json.dumps(report), **cams, **dagger}


def collect(cfg: CollectConfig, *, command: str = "") -> dict:
    """Run episodes until `cfg.episodes` demos are kept; resumes an existing file."""
    info, sha = environment_info(), git_sha()
    f = open_for_collection(cfg.out, task=cfg.task, obstacles=cfg.obstacles, variant=cfg.variant, fingerprint={**info, "git_sha": sha},
                            command=command)
    t0 = time.perf_counter()
    try:
        meta = f["meta"].attrs
        done = len(demo_names(f))
        resumed = done
        _same_expert(f, cfg)
        seed = int(meta["next_seed"]) if int(meta["next_seed"]) >= 0 else cfg.seed
        attempted, rejected = int(meta["attempted"]), int(meta["rejected"])
        cap = (4 if cfg.policy else 2) * cfg.episodes + 10
        release_worker()
        _policy(cfg)  # a checkpoint that does not load: an error before anything runs
        bar = tqdm(total=cfg.episodes, initial=done, desc=f"collect {cfg.task}", unit="demo", disable=cfg.quiet,
                   dynamic_ncols=True)
        while done < cfg.episodes and attempted < cap:
            # a round of attempts (one at a time on one worker); the results are taken in seed order,
            # so the file holds the demos a one-worker collection would, and the attempts past the last
            # demo needed are dropped uncounted
            n = min(cap - attempted, max(cfg.episodes - done, 1) if cfg.workers > 1 else 1)
            waiting: dict[int, tuple] = {}
            results = imap_unordered(_attempt, [(cfg, s) for s in range(seed, seed + n)], backend=cfg.backend,
                                     workers=cfg.workers, address=cfg.address)
            for got in results:
                waiting[got[0]] = got
                while seed in waiting and done < cfg.episodes:
                    _, arrays, attrs = waiting.pop(seed)
                    attempted += 1
                    if arrays is not None:
                        write_demo(f, done, arrays, attrs)
                        done += 1
                        bar.update(1)
                    else:
                        rejected += 1
                    seed += 1
                    meta.update({"next_seed": seed, "attempted": attempted, "rejected": rejected})
                    f.flush()
                    bar.set_postfix(kept=done, rejected=rejected)
                if done >= cfg.episodes:
                    results.close()  # stops the workers still running
                    break
        bar.close()
        release_worker()
        update_stats(f)
    finally:
        f.close()
    wall = time.perf_counter() - t0
    new = done - resumed
    return {"path": str(cfg.out), "demos": done, "new_demos": new, "resumed_from": resumed, "rejected": rejected,
            "attempted": attempted, "wall_time_s": round(wall, 1),
            "demos_per_min": round(60.0 * new / wall, 2) if wall > 0 else 0.0,
            "file_mb": round(Path(cfg.out).stat().st_size / 2**20, 2), "complete": done >= cfg.episodes}
