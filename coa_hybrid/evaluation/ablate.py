"""`coa-hybrid ablate`: every mode (and policy variant) on the same seeds, in parallel workers,
with a table (markdown + JSON), paired tests between modes and a bar plot.

Rows: `planner` once (no learned model), `learned` and `verified` once per variant. Variants
are checkpoints: `coa` is the bundled checkpoint (or --checkpoint), any other variant is
`<checkpoint-dir>/<variant>` (trained with `coa-hybrid train --variant ...`), except
`noselect`, which is the coa checkpoint with dynamic affordance selection turned off at
inference (every affordance predicted and injected at every step).

Statistics: the success rate with its Wilson 95% interval; McNemar's exact test on the
paired outcomes (same seeds) between the modes of one variant and against the planner; for
verified rows, what verification did to the learned chains: the mean discrete Fréchet
distance between learned and verified movement [m], the share of movement waypoints
repaired, the share of predicted grasps that were unreachable.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from coa_hybrid.policy.decoding import Decoding
from coa_hybrid.agents.modes import MODES, RUN_MODES, WORLDS
from coa_hybrid.sim.noise import DEPTH_NOISES
from coa_hybrid.sim.variants import check_variant
from coa_hybrid.errors import ConfigError, UserInputError
from coa_hybrid.evaluation.backends import check_backend, imap_unordered
from coa_hybrid.evaluation.statistics import mcnemar_exact, movement_metrics, wilson_interval
from coa_hybrid.evaluation.runner import check_episodes, release_worker
from coa_hybrid.evaluation.summary import SEGMENT_FIELDS, write_summary
from coa_hybrid.report import write_json, write_text

ABLATION_VARIANTS = ("coa", "dp", "text", "visual", "noselect")


@dataclass(frozen=True)
class AblateConfig:
    task: str
    episodes: int
    obstacles: bool = False
    seed: int = 0
    out: Path | None = None
    workers: int = 1
    scene_variant: str = "default"  # the scene's (sim.variants.VARIANTS); `variants` are the policy's
    modes: tuple[str, ...] = ("planner", "learned", "verified")
    variants: tuple[str, ...] = ("coa",)
    checkpoint: Path | None = None  # the coa variant (default: the bundled checkpoint)
    checkpoint_dir: Path | None = None  # other variants: <dir>/<variant>
    quiet: bool = False
    time_limit: float | None = None
    decoding: Decoding | None = None  # the policy rows' decoding (the same for all); None: each checkpoint's own
    worlds: tuple[str, ...] = ("perceived",)  # the worlds of the verified rows (agents.modes.WORLDS)
    depth_noise: str = "none"  # what every row's depth cameras add (sim.noise.DEPTH_NOISES)
    resume: bool = False  # complete the ablation in `out` (the same settings; the missing episodes only)
    backend: str = "local"  # where the episodes run (evaluation.backends.BACKENDS)
    address: str | None = None  # with backend "ray": a running cluster (None: a local Ray)

    def __post_init__(self) -> None:
        check_backend(self.backend, self.address, self.workers)
        bad = [w for w in self.worlds if w not in WORLDS]
        if bad or not self.worlds:
            raise ConfigError(f"unknown worlds {bad}; valid worlds: {', '.join(WORLDS)}")
        if self.depth_noise not in DEPTH_NOISES:
            raise ConfigError(f"unknown depth noise {self.depth_noise!r}; valid: {', '.join(DEPTH_NOISES)}")
        check_episodes(self.seed, self.episodes, self.time_limit)
        check_variant(self.scene_variant)
        bad = [m for m in self.modes if m not in RUN_MODES]
        if bad or not self.modes:
            raise ConfigError(f"unknown modes {bad}; valid modes: {', '.join(RUN_MODES)}")
        bad = [v for v in self.variants if v not in ABLATION_VARIANTS]
        if bad or not self.variants:
            raise ConfigError(f"unknown variants {bad}; valid variants: {', '.join(ABLATION_VARIANTS)}")

    def rows(self) -> list[tuple[str, str, str]]:
        """(mode, variant, world) of every row, planner first; a verified row per world."""
        out = [("planner", "-", "oracle")] if "planner" in self.modes else []
        for m in self.modes:
            if m != "planner":
                worlds = self.worlds if m == "verified" else MODES[m].worlds[:1]
                out += [(m, v, w) for v in self.variants for w in worlds]
        return out

    def checkpoint_for(self, variant: str) -> Path:
        from coa_hybrid.policy.loading import BUNDLED_CHECKPOINT

        if variant in ("coa", "noselect"):
            path = Path(self.checkpoint) if self.checkpoint is not None else BUNDLED_CHECKPOINT
        elif self.checkpoint_dir is None:
            raise UserInputError(f"variant {variant!r} needs its checkpoint: pass --checkpoint-dir DIR holding "
                                 f"DIR/{variant} (trained with `coa-hybrid train --variant {variant}`)")
        else:
            path = Path(self.checkpoint_dir) / variant
        if not (path / "model.safetensors").exists():
            raise UserInputError(f"no checkpoint for variant {variant!r} at {path}")
        return path


# ---- the workers ---------------------------------------------------------------------------------
def _episode(job: tuple) -> tuple[int, dict, float]:
    """One episode in a worker process: (row index, report, wall seconds)."""
    row, mode, variant, world, seed, ckpt, task, obstacles, scene, time_limit, decoding, depth_noise = job
    from coa_hybrid.policy.loading import load_policy
    from coa_hybrid.evaluation.runner import RunConfig, run_episode, worker_context, worker_policy

    def load():
        lp = load_policy(Path(ckpt))
        if variant == "noselect":
            lp.policy.cfg = replace(lp.policy.cfg, dynamic_selection=False)
        return lp

    ctx = worker_context(task, obstacles, scene)
    policy = None if ckpt is None else worker_policy(("ablate", ckpt, variant), load)
    cfg = RunConfig(task=task, obstacles=obstacles, variant=scene, mode=mode, quiet=True, time_limit=time_limit,
                    decoding=decoding if MODES[mode].policy else None,
                    world=world, depth_noise=depth_noise)
    t0 = time.perf_counter()
    rep = run_episode(ctx["env"], seed, cfg, panda=ctx["panda"], sha=ctx["sha"], env_info=ctx["info"], policy=policy)
    rep["run"]["variant_ablation"] = variant
    return row, rep, time.perf_counter() - t0


def _run_jobs(cfg: AblateConfig, jobs: list[tuple], write) -> dict[int, float]:
    """Run the jobs on the config's backend; `write(row, report)` as each finishes. Each row's wall time [s]."""
    walls: dict[int, float] = {}
    bar = tqdm(total=len(jobs), desc=f"ablate {cfg.task}", unit="ep", disable=cfg.quiet, dynamic_ncols=True)
    release_worker()  # nothing kept from an earlier command of this process
    try:
        for row, rep, wall in imap_unordered(_episode, jobs, backend=cfg.backend, workers=cfg.workers,
                                             address=cfg.address):
            write(row, rep)
            walls[row] = walls.get(row, 0.0) + wall
            bar.update(1)
    finally:
        bar.close()
        release_worker()
    return walls


def row_name(mode: str, variant: str, world: str) -> str:
    """A row's run directory and its name in the paired tests."""
    if mode == "planner":
        return mode
    return f"{mode}-{variant}" + ("-oracle" if mode == "verified" and world == "oracle" else "")


def _table_row(cfg: AblateConfig, key: tuple[str, str, str], reports: list[dict], wall: float, run_dir: Path,
               info: dict, interrupted: bool) -> dict[str, Any]:
    """Write a row's summary; its line of the table."""
    mode, variant, world = key
    summary = write_summary(run_dir, reports, task=cfg.task, mode=mode, obstacles=cfg.obstacles,
                            variant=cfg.scene_variant, steps=sum(rep["execution"]["steps"] for rep in reports), wall=wall, env=info,
                            interrupted=interrupted)
    lo, hi = wilson_interval(summary["successes"], len(reports))
    row = {"mode": mode, "variant": variant, "world": world, "episodes": len(reports),
           "successes": summary["successes"], "success_rate": summary["success_rate"], "ci_low": lo, "ci_high": hi,
           "disturbed_episodes": summary["disturbed_episodes"], "collision_episodes": summary["collision_episodes"],
           "violation_episodes": summary["violation_episodes"], "interventions": summary["interventions"],
           "steps_per_s": summary["mean_step_hz"],
           "first_closing_distance_m": summary["closing_distance_m"]["median_first"],
           "failure_categories": summary["failure_categories"]}
    if mode == "verified":
        row.update(movement_metrics(reports))
        row.update({k: summary[k] for k in SEGMENT_FIELDS})
    return row


def _paired(outcomes: dict[tuple[str, str, str], list[bool]]) -> list[dict[str, Any]]:
    """McNemar's test between the rows of one variant, and of every row against the planner."""
    paired, keys = [], list(outcomes)
    for i, a in enumerate(keys):
        for b in keys[i + 1:]:
            if a[0] == "planner" or a[1] == b[1]:
                paired.append({"a": row_name(*a), "b": row_name(*b), **mcnemar_exact(outcomes[a], outcomes[b])})
    return paired


def ablate(cfg: AblateConfig) -> tuple[Path, dict[str, Any]]:
    """Run every row on the same seeds; write each row's run directory, ablation.json/.md/.png.

    The output directory is owned by this process (`RunDirectory`); each episode's report is
    written as it finishes, so `cfg.resume` runs only the missing ones. Interrupted, the tables are
    written over the seeds every row finished, marked `interrupted`, before the interruption goes on."""
    from coa_hybrid.evaluation.rundir import RunDirectory, settings_json

    rows = cfg.rows()
    ckpts = {v: str(cfg.checkpoint_for(v)) for m, v, _ in rows if m != "planner"}
    out = Path(cfg.out if cfg.out is not None else Path("runs") / f"ablate-{cfg.task}-{time.strftime('%Y%m%d-%H%M%S')}")
    seeds = [cfg.seed + i for i in range(cfg.episodes)]
    index = {s: i for i, s in enumerate(seeds)}
    with RunDirectory(out, settings_json(cfg), resume=cfg.resume, kind="ablation") as rd:
        results = {r: {seeds[i]: rep for i, rep in rd.finished(seeds, row_name(*key)).items()}
                   for r, key in enumerate(rows)}
        jobs = [(r, m, v, w, s, ckpts.get(v), cfg.task, cfg.obstacles, cfg.scene_variant, cfg.time_limit, cfg.decoding, cfg.depth_noise)
                for r, (m, v, w) in enumerate(rows) for s in seeds if s not in results[r]]

        def write(r: int, rep: dict) -> None:
            seed = rep["run"]["seed"]
            folder = out / row_name(*rows[r])
            folder.mkdir(exist_ok=True)
            write_json(folder / f"episode_{index[seed]:04d}.json", rep)
            results[r][seed] = rep

        try:
            walls = _run_jobs(cfg, jobs, write)
        except KeyboardInterrupt:
            complete = [s for s in seeds if all(s in results[r] for r in range(len(rows)))]
            if complete:
                _write_tables(cfg, rows, results, {}, complete, ckpts, out, interrupted=True)
            raise
        doc = _write_tables(cfg, rows, results, walls, seeds, ckpts, out)
    return out, doc


def _write_tables(cfg: AblateConfig, rows: list[tuple[str, str, str]], results: dict[int, dict[int, dict]],
                  walls: dict[int, float], seeds: list[int], ckpts: dict[str, str], out: Path,
                  interrupted: bool = False) -> dict[str, Any]:
    """Each row's summary, ablation.json/.md/.png over `seeds`."""
    from coa_hybrid.evaluation.runner import environment_info

    info = environment_info()
    table, outcomes = [], {}
    for r, key in enumerate(rows):
        reports = [results[r][s] for s in seeds]
        table.append(_table_row(cfg, key, reports, walls.get(r, 0.0), out / row_name(*key), info, interrupted))
        outcomes[key] = [bool(rep["outcome"]["success"]) for rep in reports]
    doc = {"task": cfg.task, "obstacles": cfg.obstacles, **({"variant": cfg.scene_variant} if cfg.scene_variant != "default" else {}),
           "episodes": len(seeds), "seeds": seeds,
           "depth_noise": cfg.depth_noise, "rows": table,
           "paired": _paired(outcomes), "checkpoints": ckpts, "workers": cfg.workers, "backend": cfg.backend, "env": info}
    if interrupted:
        doc["interrupted"] = True
    write_json(out / "ablation.json", doc)
    write_text(out / "ablation.md", ablation_markdown(doc))
    plot_ablation(doc, out / "ablation.png")
    return doc


def _share(row: dict, part: str, whole: str) -> str:
    if whole not in row:
        return "-"
    n, k = row[whole], row[part]
    return f"{k}/{n} ({k / n:.1%})" if n else "0/0"


def _segments(row: dict) -> str:
    """The policy's and the fallback's segments, and the policy's share."""
    if "policy_segments" not in row:
        return "-"
    p, f = row["policy_segments"], row["fallback_segments"]
    return f"{p} / {f} ({p / (p + f):.0%} policy)" if p + f else "0 / 0"


def ablation_markdown(doc: dict) -> str:
    lines = [f"# Ablation: {doc['task']} ({'with' if doc['obstacles'] else 'without'} obstacles"
             f"{', variant ' + doc['variant'] if 'variant' in doc else ''}), "
             f"{doc['episodes']} episodes, seeds {doc['seeds'][0]}..{doc['seeds'][-1]}"
             + (" (interrupted: the seeds every row finished)" if doc.get("interrupted") else ""), "",
             "| mode | variant | world | success | 95% CI (Wilson) | disturbed | collisions | limit violations | "
             "interventions | segments: policy / fallback | episodes without fallback | unsafe proposals caught | "
             "safe proposals rejected | steps/s | first closing [mm] | Fréchet [m] | waypoints repaired | "
             "grasps unreachable |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def f(v, fmt):
        return "-" if v is None else format(v, fmt)

    for r in doc["rows"]:
        lines.append(
            f"| {r['mode']} | {r['variant']} | {r.get('world', '-')} | {r['success_rate']:.0%} "
            f"({r['successes']}/{r['episodes']}) | "
            f"{r['ci_low']:.0%}-{r['ci_high']:.0%} | {r['disturbed_episodes']} | {r['collision_episodes']} | "
            f"{r['violation_episodes']} | {r['interventions']} | {_segments(r)} | "
            f"{r.get('episodes_without_fallback', '-')} | {_share(r, 'caught', 'unsafe_proposals')} | "
            f"{_share(r, 'false_rejections', 'safe_proposals')} | {r['steps_per_s']:.0f} | "
            f"{f(None if r.get('first_closing_distance_m') is None else 1000 * r['first_closing_distance_m'], '.1f')} | "
            f"{f(r.get('mean_frechet_m'), '.3f')} | {f(r.get('repaired_share'), '.0%')} | "
            f"{f(r.get('grasp_unreachable_share'), '.0%')} |")
    lines += ["", "Paired (same seeds), McNemar exact test:", "", "| a | b | only a succeeds | only b succeeds | p |",
              "|---|---|---|---|---|"]
    for p in doc["paired"]:
        lines.append(f"| {p['a']} | {p['b']} | {p['a_only']} | {p['b_only']} | {p['p_value']:.3g} |")
    return "\n".join(lines) + "\n"


def plot_ablation(doc: dict, path: Path) -> None:
    """Success rate with its Wilson interval and the disturbed-obstacle share, per row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = doc["rows"]
    names = [r["mode"] if r["variant"] == "-" else f"{r['mode']}\n{r['variant']}" + (
        f"\n{r['world']}" if r["mode"] == "verified" else "") for r in rows]
    x = np.arange(len(rows))
    succ = np.array([r["success_rate"] for r in rows])
    err = np.clip([[r["success_rate"] - r["ci_low"] for r in rows], [r["ci_high"] - r["success_rate"] for r in rows]],
                  0.0, None)
    dist = np.array([r["disturbed_episodes"] / r["episodes"] for r in rows])
    fig, ax = plt.subplots(figsize=(1.6 * len(rows) + 4, 3.6), dpi=120)
    ax.bar(x - 0.2, succ, 0.4, yerr=err, capsize=4, color="#3b7dd8", label="success (95% Wilson CI)")
    ax.bar(x + 0.2, dist, 0.4, color="#e07b39", label="pot disturbed")
    ax.set_xticks(x, names)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("share of episodes")
    ax.set_title(f"{doc['task']}{' + obstacles' if doc['obstacles'] else ''}: {doc['episodes']} seeds per row")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
