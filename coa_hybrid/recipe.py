"""`coa-hybrid recipe CONFIG.toml`: the whole pipeline that makes a policy, in one file.

A recipe names datasets (`[dataset.<name>]`: one `collect` each, a DAgger round when it names a
training step's checkpoint with `dagger`), training steps (`[train.<name>]`: one `train` each, on
named datasets, from a named step's checkpoint with `init_from`), an evaluation (`[evaluate]`: one
`ablate` of the result) and which training step's checkpoint is the result (`[recipe] result`).
Every other key is the command's flag by name (`batch_size` = `--batch-size`; true: the flag
alone). Each step is one command line of the CLI, run in dependency order; its output is keyed by
a hash of its section, the code version and its inputs' keys, so a step whose output is complete
is skipped and an interrupted one resumes (`collect` continues its file, `train --resume` its
checkpoint, `ablate --resume` its runs). `recipe.json` (in the output folder and beside the
result's weights) records the config, every step's command, key, time and output hash, the
commit and versions, and the evaluation table.
"""

from __future__ import annotations

import hashlib
import json
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from coa_hybrid.errors import UserInputError
from models.checkpoint import file_sha256, weights_sha256

KINDS = ("dataset", "train", "evaluate")
#: the command each kind of step runs
COMMANDS = {"dataset": "collect", "train": "train", "evaluate": "ablate"}
#: keys a step's section holds that are not flags of its command
REFERENCES = {"dataset": ("dagger", "obstacles"), "train": ("data", "init_from", "decoding", "nproc"), "evaluate": ()}
#: seconds per unit a step is estimated at before this run has measured one of its kind (collect:
#: a demo, a DAgger demo; train: a step at batch 64; ablate: an episode a mode), from the bundle's
#: own December runs on 2 cores (2,750 demos in about 5 h, 20,000 head steps in 56 min)
ESTIMATES = {"collect": 7.0, "dagger": 12.0, "train": 0.17, "ablate": 20.0}


@dataclass
class Step:
    """One command of the recipe: `id` ("train.full"), its section, the steps it reads (`deps`),
    its key (a hash), its output path, and its state: done, partial (resumed) or pending."""

    kind: str
    name: str
    section: dict[str, Any]
    deps: tuple[str, ...]
    key: str = ""
    out: Path = Path()
    argv: list[str] = field(default_factory=list)
    then: list[list[str]] = field(default_factory=list)  # commands run after argv, within the step
    nproc: int = 1  # a train step's processes (> 1: a torchrun job, `train --ddp`)
    state: str = "pending"

    def commands(self) -> str:
        """The step's command lines as a user would type them."""
        first = "coa-hybrid " + " ".join(self.argv) if self.nproc == 1 else \
            f"torchrun --standalone --nproc-per-node {self.nproc} -m coa_hybrid.cli {' '.join(self.argv)}"
        return " && ".join([first] + ["coa-hybrid " + " ".join(a) for a in self.then])

    @property
    def id(self) -> str:
        return f"{self.kind}.{self.name}" if self.kind != "evaluate" else "evaluate"


def load(path: Path) -> dict[str, Any]:
    """The recipe file, checked for its tables and references; a one-line error otherwise."""
    path = Path(path)
    if not path.is_file():
        raise UserInputError(f"no recipe at {path}")
    try:
        cfg = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UserInputError(f"{path} is not valid TOML: {exc}") from None
    unknown = set(cfg) - {"recipe", *KINDS}
    if unknown:
        raise UserInputError(f"{path}: unknown table [{sorted(unknown)[0]}]; a recipe has [recipe], "
                             "[dataset.<name>], [train.<name>] and [evaluate]")
    head = cfg.get("recipe", {})
    for key in ("task", "result"):
        if not isinstance(head.get(key), str):
            raise UserInputError(f"{path}: [recipe] needs {key} = \"...\"")
    if head["result"] not in cfg.get("train", {}):
        raise UserInputError(f"{path}: [recipe] result = {head['result']!r} names no [train.<name>] "
                             f"(there are: {', '.join(cfg.get('train', {})) or 'none'})")
    return cfg


def _steps(cfg: dict[str, Any], path: Path) -> list[Step]:
    """Every step with the ids it depends on, in dependency order (a cycle is an error)."""
    steps: dict[str, Step] = {}
    for kind in ("dataset", "train"):
        for name, sec in cfg.get(kind, {}).items():
            if not isinstance(sec, dict):
                raise UserInputError(f"{path}: [{kind}.{name}] must be a table")
            deps = []
            if kind == "dataset" and "dagger" in sec:
                deps.append(f"train.{sec['dagger']}")
            if kind == "train":
                data = sec.get("data")
                if not isinstance(data, list) or not data:
                    raise UserInputError(f"{path}: [train.{name}] needs data = [\"<dataset name>\", ...]")
                deps += [f"dataset.{d}" for d in data]
                if "init_from" in sec:
                    deps.append(f"train.{sec['init_from']}")
            steps[f"{kind}.{name}"] = Step(kind, name, sec, tuple(deps))
    if "evaluate" in cfg:
        steps["evaluate"] = Step("evaluate", "evaluate", cfg["evaluate"], (f"train.{cfg['recipe']['result']}",))
    for s in steps.values():
        for d in s.deps:
            if d not in steps:
                raise UserInputError(f"{path}: [{s.id}] reads {d}, which the recipe does not define")
    order: list[Step] = []
    state: dict[str, str] = {}

    def visit(sid: str, trail: tuple[str, ...]) -> None:
        if state.get(sid) == "done":
            return
        if sid in trail:
            raise UserInputError(f"{path}: the steps depend on each other in a cycle: {' -> '.join(trail + (sid,))}")
        for d in steps[sid].deps:
            visit(d, trail + (sid,))
        state[sid] = "done"
        order.append(steps[sid])

    for sid in steps:
        visit(sid, ())
    return order


def _flags(section: dict[str, Any], skip: tuple[str, ...], where: str) -> list[str]:
    out = []
    for key, value in section.items():
        if key in skip:
            continue
        flag = "--" + key.replace("_", "-")
        if value is True:
            out.append(flag)
        elif value is False:
            continue
        elif isinstance(value, (int, float, str)):
            out += [flag, str(value)]
        elif isinstance(value, list) and all(isinstance(v, (int, float, str)) for v in value):
            out += [flag, ",".join(map(str, value))]
        else:
            raise UserInputError(f"{where}: {key} must be a number, a string, true/false or a list of those")
    return out


def _output_hash(step: Step) -> str:
    if step.kind == "dataset":
        return file_sha256(step.out)
    return weights_sha256(step.out) if step.kind == "train" else file_sha256(step.out / "ablation.json")


def _started(step: Step) -> bool:
    """Whether an interrupted run of the step left something to resume."""
    if step.kind == "dataset":
        return step.out.is_file()
    if step.kind == "train":
        return (step.out / "train_state.json").is_file()
    return step.out.is_dir() and any(step.out.iterdir())


def plan(cfg: dict[str, Any], path: Path, root: Path, code: str, parse: Callable[[list[str]], Any] | None = None,
         quiet: bool = False, workers: int | None = None) -> list[Step]:
    """Every step with its key, output, state and command line (each checked by `parse`, the CLI's
    parser, before anything runs). `workers`: episodes at once in the collection and evaluation
    steps whose sections do not say (how a step runs, not what it makes: not in the keys)."""
    head = cfg["recipe"]
    task = ["--task", head["task"]] + (["--obstacles"] if head.get("obstacles", False) else [])
    steps = _steps(cfg, path)
    by_id = {s.id: s for s in steps}
    for s in steps:
        blob = {"kind": s.kind, "name": s.name, "section": s.section, "task": task, "code": code,
                "inputs": [by_id[d].key for d in s.deps]}
        s.key = hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()
        tag = f"{s.name}-{s.key[:12]}"
        s.out = root / {"dataset": f"data/{tag}.h5", "train": f"checkpoints/{tag}", "evaluate": f"eval-{s.key[:12]}"}[s.kind]
        s.state = "done" if _marker(root, s).is_file() and s.out.exists() else "partial" if _started(s) else "pending"
        where = f"{path} [{s.id}]"
        flags = _flags(s.section, REFERENCES[s.kind], where) + (["--quiet"] if quiet else [])
        if workers is not None and s.kind != "train" and "workers" not in s.section:
            flags += ["--workers", str(workers)]
        if s.kind == "dataset":
            obstacles = s.section.get("obstacles", head.get("obstacles", False))
            s.argv = ["collect", "--task", head["task"], *(["--obstacles"] if obstacles else []), "--out", str(s.out),
                      *flags]
            if "dagger" in s.section:
                s.argv += ["--dagger", str(by_id[f"train.{s.section['dagger']}"].out)]
        elif s.kind == "train":
            s.argv = ["train", *[a for d in s.section["data"] for a in ("--data", str(by_id[f"dataset.{d}"].out))],
                      "--out", str(s.out), *flags]
            if "init_from" in s.section:
                s.argv += ["--init-from", str(by_id[f"train.{s.section['init_from']}"].out)]
            s.nproc = s.section.get("nproc", 1)
            if not isinstance(s.nproc, int) or isinstance(s.nproc, bool) or s.nproc < 1:
                raise UserInputError(f"{where}: nproc must be an integer >= 1 (processes of the training job)")
            if s.nproc > 1:
                s.argv.append("--ddp")
            if "decoding" in s.section:  # the decoding the checkpoint keeps (`coa-hybrid checkpoint`)
                if not isinstance(s.section["decoding"], dict):
                    raise UserInputError(f"{where}: decoding must be a table, e.g. {{samples = 16, in_range = true}}")
                s.then = [["checkpoint", str(s.out), *_flags(s.section["decoding"], (), where)]]
        else:
            s.argv = ["ablate", *task, "--checkpoint", str(by_id[s.deps[0]].out), "--out", str(s.out), *flags]
        if s.state == "partial" and s.kind != "dataset":
            s.argv.append("--resume")
        if parse is not None:
            for argv in (s.argv, *s.then):
                try:
                    parse(argv)
                except UserInputError as exc:
                    raise UserInputError(f"{where}: {exc}") from None
    return steps


def _marker(root: Path, step: Step) -> Path:
    return root / "steps" / f"{step.id}-{step.key[:12]}.json"


def _units(step: Step) -> tuple[float, str]:
    """How much work a step is (episodes, steps) and the estimate's kind."""
    sec = step.section
    if step.kind == "dataset":
        return float(sec.get("episodes", 1)), "dagger" if "dagger" in sec else "collect"
    if step.kind == "train":
        return float(sec.get("steps", 3000)) * float(sec.get("batch_size", 16)) / 64.0, "train"
    modes = sec.get("modes", ["planner", "learned", "verified"])
    return float(sec.get("episodes", 1)) * len(modes if isinstance(modes, list) else str(modes).split(",")), "ablate"


def run(path: Path, *, out: Path | None, execute: Callable[[list[str]], int], parse=None, dry_run: bool = False,
        quiet: bool = False, code: str = "unknown", environment: dict | None = None, workers: int | None = None
        ) -> dict[str, Any]:
    """Run (or with `dry_run` only show) the recipe's steps in order; returns recipe.json's content."""
    path = Path(path)
    cfg = load(path)
    root = Path(out) if out is not None else Path("recipes") / path.stem
    steps = plan(cfg, path, root, code, parse, quiet, workers)
    rate = dict(ESTIMATES)
    total_est = sum(_units(s)[0] * rate[_units(s)[1]] for s in steps if s.state != "done")
    print(f"recipe {path} -> {root}: {len(steps)} steps, {sum(s.state == 'done' for s in steps)} done, "
          f"about {total_est / 60:.0f} min of work left" + (" (dry run)" if dry_run else ""))
    timings = []
    for i, s in enumerate(steps, 1):
        units, kind = _units(s)
        line = f"[{i}/{len(steps)}] {s.id} ({s.key[:12]}) {s.state}"
        if dry_run or s.state == "done":
            print(f"{line}: {s.commands()}" if dry_run else f"{line}: skipped")
            timings.append({"step": s.id, "ran": False, "seconds": _read_marker(root, s).get("seconds", 0.0)
                            if s.state == "done" else None})
            continue
        print(f"{line}, estimated {units * rate[kind] / 60:.1f} min: {s.commands()}", flush=True)
        t0 = time.perf_counter()
        code_ = execute(s.argv) if s.nproc == 1 else _torchrun(s.argv, s.nproc)
        for argv in s.then:
            code_ = code_ or execute(argv)
        seconds = time.perf_counter() - t0
        if code_ == 130:  # interrupted: what is done is kept, the same command resumes
            raise KeyboardInterrupt
        if code_ != 0:
            raise UserInputError(f"{s.id} failed (exit {code_}); fix it and run the recipe again: the steps done "
                                 f"are kept. The command: {s.commands()}")
        rate[kind] = seconds / max(units, 1e-9)  # the next steps of this kind are estimated from this one
        _marker(root, s).parent.mkdir(parents=True, exist_ok=True)
        _marker(root, s).write_text(json.dumps({"key": s.key, "argv": s.argv, "seconds": round(seconds, 3),
                                                "sha256": _output_hash(s)}, indent=2) + "\n")
        s.state = "done"
        timings.append({"step": s.id, "ran": True, "seconds": round(seconds, 3)})
        print(f"[{i}/{len(steps)}] {s.id}: done in {seconds:.1f} s", flush=True)
    if dry_run:
        return {"steps": [{"id": s.id, "key": s.key, "state": s.state, "argv": s.argv} for s in steps]}
    return _write_record(cfg, path, root, steps, timings, code, environment or {})


def _torchrun(argv: list[str], nproc: int) -> int:
    """A train step as a torchrun job of `nproc` processes on this machine (gloo)."""
    import os
    import subprocess
    import sys

    job = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(nproc),
           "-m", "coa_hybrid.cli", *argv]
    return subprocess.call(job, env={**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")})


def _read_marker(root: Path, step: Step) -> dict[str, Any]:
    try:
        return json.loads(_marker(root, step).read_text())
    except (OSError, ValueError):
        return {}


def _write_record(cfg, path: Path, root: Path, steps: list[Step], timings: list[dict], code: str,
                  environment: dict) -> dict[str, Any]:
    """recipe.json in the output folder and beside the result's weights; the time table printed."""
    result = next(s for s in steps if s.id == f"train.{cfg['recipe']['result']}")
    evaluation = None
    ev = next((s for s in steps if s.kind == "evaluate"), None)
    if ev is not None and (ev.out / "ablation.json").is_file():
        evaluation = json.loads((ev.out / "ablation.json").read_text()).get("rows")
    record = {"config": cfg, "config_file": str(path), "commit": code, "environment": environment,
              "result": str(result.out), "result_weights_sha256": _read_marker(root, result).get("sha256"),
              "steps": [{"id": s.id, "key": s.key, "command": s.commands(), "output": str(s.out),
                         **{k: v for k, v in _read_marker(root, s).items() if k in ("seconds", "sha256")}}
                        for s in steps],
              "evaluation": evaluation}
    text = json.dumps(record, indent=2, default=str) + "\n"
    (root / "recipe.json").write_text(text)
    (result.out / "recipe.json").write_text(text)
    total = sum(t["seconds"] or 0.0 for t in timings) or 1.0
    print(f"{'step':28s} {'':8s} {'seconds':>9s} {'share':>6s}   (where the time went)")
    for t in timings:
        sec = t["seconds"] or 0.0
        print(f"{t['step']:28s} {'ran' if t['ran'] else 'skipped':8s} {sec:9.1f} {sec / total:6.0%}")
    print(f"result: {result.out} (recipe.json beside it)")
    return record
