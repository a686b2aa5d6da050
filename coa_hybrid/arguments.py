"""The `coa-hybrid` command line's arguments: one sub-parser a command, each flag with its type,
default and the one-line message naming what is valid (docs/cli.md is their reference)."""

from __future__ import annotations

import argparse
from pathlib import Path

from coa_hybrid.data.lerobot import FORMATS
from coa_hybrid.constants import DEFAULT_DISTILL_STEPS, MAX_SEED, MAX_WORKERS, TRAIN_STAGES, WINDOW_DRAWS, WORLDS
from coa_hybrid.evaluation.backends import BACKENDS
from coa_hybrid.policy.decoding import MAX_SAMPLES
from coa_hybrid.sim.noise import DEPTH_NOISES
from coa_hybrid.errors import UserInputError


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage error as one line and exit code 2."""

    def error(self, message: str):  # noqa: D401 - argparse API
        raise UserInputError(message)


def _int_at_least(minimum: int, what: str, maximum: int | None = None):
    """An argparse type: an integer >= minimum (and <= maximum), with a message naming what is valid."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text[:40]!r}") from None
        if v < minimum or (maximum is not None and v > maximum):
            raise argparse.ArgumentTypeError(f"must be {what}, got {v}")
        return v

    return parse


def _csv(valid: tuple[str, ...]):
    """An argparse type: comma-separated names, each one of `valid`."""

    def parse(text: str) -> tuple[str, ...]:
        items = tuple(t.strip() for t in text.split(",") if t.strip())
        bad = [t for t in items if t not in valid]
        if bad or not items:
            raise argparse.ArgumentTypeError(f"unknown {bad or text!r}; valid: {','.join(valid)}")
        return items

    return parse


_positive_int = _int_at_least(1, "a positive integer")
_seed = _int_at_least(0, f"an integer in 0..{MAX_SEED}", MAX_SEED)


def _decoding_arguments(p: argparse.ArgumentParser, keep: bool = False) -> None:
    """How a policy's chunks become commands (`Decoding`); naming any of these flags sets the whole
    decoding (the others at their defaults), naming none uses the checkpoint's own."""
    use = "kept as the checkpoint's decoding: " if keep else ""
    p.add_argument("--execute", type=_positive_int, default=None,
                   help=f"{use}actions of each chunk executed before the next decision (default 4)")
    p.add_argument("--samples", type=_int_at_least(1, f"an integer in 1..{MAX_SAMPLES}", MAX_SAMPLES), default=None,
                   help=f"{use}chunks drawn a decision; the one most coherent with the last is executed (default 1)")
    p.add_argument("--in-range", action="store_true", default=None,
                   help=f"{use}with --samples >= 2: choose only among chunks inside the joint range")
    p.add_argument("--track", type=_int_at_least(0, "an integer >= 0 (locator cells; 0: off)"), default=None,
                   help=f"{use}locate the object and grasp within this many locator cells of the last decision's "
                        "(default 0: off)")
    p.add_argument("--ddim-steps", type=_int_at_least(0, "an integer >= 0 (DDIM steps; 0: the checkpoint's own)"),
                   default=None, help=f"{use}DDIM steps a chunk (default 0: the checkpoint's own)")


def decoding_of(args: argparse.Namespace):
    """The Decoding the command line names, or None where it names none (the checkpoint's own)."""
    from coa_hybrid.policy.decoding import Decoding

    named = {k: getattr(args, k) for k in ("execute", "samples", "in_range", "track", "ddim_steps")
             if getattr(args, k) is not None}
    return Decoding(**named) if named else None


def _backend_arguments(p: argparse.ArgumentParser) -> None:
    """Where the episodes run (evaluation.backends)."""
    p.add_argument("--workers", type=_int_at_least(1, f"an integer in 1..{MAX_WORKERS} (this machine's cores)",
                                                   MAX_WORKERS), default=1,
                   help="episodes at once: worker processes, or the local Ray's CPUs (default 1)")
    p.add_argument("--backend", choices=BACKENDS, default="local",
                   help="local (this process or a process pool; default) or ray (one Ray task an episode)")
    p.add_argument("--address", default=None,
                   help="with --backend ray: a running Ray cluster (e.g. auto, ray://HOST:10001); default: a local Ray")


def _variant_argument(p, note: str = "") -> None:
    from coa_hybrid.sim.variants import VARIANTS

    p.add_argument("--variant", default="default", choices=VARIANTS,
                   help=f"the scene's visual variant{note}: {', '.join(VARIANTS)} (docs/tasks.md)")


def _add_run(sub, modes: tuple[str, ...], tasks: list[str]) -> None:
    r = sub.add_parser("run", help="roll out episodes of a task and write safety reports")
    r.add_argument("--task", required=True, choices=tasks, help="task name (see `coa-hybrid tasks`)")
    r.add_argument("--obstacles", action="store_true", help="add the task's obstacles (CleanTrash: a flower pot)")
    _variant_argument(r)
    r.add_argument("--mode", default=None, choices=modes,
                   help="how movement is produced (default: verified with the bundled checkpoint, else planner)")
    r.add_argument("--episodes", type=_positive_int, default=1, help="number of rollouts (default 1)")
    r.add_argument("--seed", type=_seed, default=0, help="seed of the first episode; episode i uses seed+i")
    r.add_argument("--out", type=Path, default=None, help="run directory (default runs/<task>-<mode>-<time>)")
    r.add_argument("--video", action="store_true", help="write episode_XXXX.mp4 with the overlays drawn in")
    r.add_argument("--rerun", type=Path, default=None, metavar="FILE.rrd",
                   help="write a Rerun recording of the episode (several episodes: FILE_XXXX.rrd)")
    r.add_argument("--instruction", default=None, help="instruction text (default: sampled from the task's)")
    r.add_argument("--checkpoint", type=Path, default=None,
                   help="policy for --mode learned/verified (default: the bundled checkpoints/coa_cleantrash)")
    r.add_argument("--time-limit", type=float, default=None, help="simulated seconds an episode may take "
                   "(default: the task's)")
    r.add_argument("--world", default=None, choices=WORLDS,
                   help="--mode verified: check against what depth shows (perceived, the default) or the "
                        "simulator's geometry (oracle)")
    r.add_argument("--depth-noise", default="none", choices=DEPTH_NOISES,
                   help="what the depth cameras add: none (exact, the default) or realsense (docs/cli.md)")
    _decoding_arguments(r)
    r.add_argument("--resume", action="store_true",
                   help="complete the run in --out (the same command; only the episodes it lacks are run)")
    _backend_arguments(r)
    r.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_collect(sub, tasks: list[str]) -> None:
    c = sub.add_parser("collect", help="record planner-only demonstrations with affordance labels (HDF5)")
    c.add_argument("--task", required=True, choices=tasks)
    c.add_argument("--obstacles", action="store_true")
    _variant_argument(c)
    c.add_argument("--episodes", type=_positive_int, required=True, help="demos to keep (failed episodes are rejected)")
    c.add_argument("--seed", type=_seed, default=0, help="first seed (a resumed file continues where it stopped)")
    c.add_argument("--out", type=Path, required=True, help="HDF5 file, e.g. data/cleantrash.h5 (resumed if it exists)")
    c.add_argument("--perturb", type=float, default=0.0, metavar="RAD",
                   help="DART: execute each segment with a smooth joint offset of this std, record the clean plan")
    c.add_argument("--clearance", type=float, default=None, metavar="M",
                   help="margin the expert keeps from every obstacle in transit (default 0.01)")
    c.add_argument("--travel-height", type=float, default=0.0, metavar="M",
                   help="go over the top at this TCP height above the table (0.25-0.5; default 0: off)")
    c.add_argument("--wrist-margin", type=float, default=0.0, metavar="RAD",
                   help="take a grasp with joint 7 this near a stop only when no other works (default 0: off)")
    c.add_argument("--dagger", type=Path, default=None, metavar="CHECKPOINT",
                   help="DAgger: this policy drives until it hands over; only the planner's part is recorded")
    c.add_argument("--handover-max", type=float, default=None, metavar="S",
                   help="with --dagger: the latest drawn hand-over time (default 25)")
    c.add_argument("--handover-min", type=float, default=None, metavar="S",
                   help="with --dagger: the earliest drawn hand-over time (default 0.5)")
    c.add_argument("--stop-margin", type=float, default=None, metavar="RAD",
                   help="with --dagger: hand over when a wrist target comes this near its stop (default 0.5)")
    c.add_argument("--miss-handover", action="store_true",
                   help="with --dagger: also hand over when the fingers have shut on nothing")
    c.add_argument("--approach-handover", type=float, default=0.0, metavar="M",
                   help="with --dagger: hand over at the first approach within M of the target after the drawn time")
    _decoding_arguments(c)
    _backend_arguments(c)
    c.add_argument("--quiet", action="store_true")


def _add_dataset_and_show(sub, tasks: list[str]) -> None:
    d = sub.add_parser("dataset", help="inspect a dataset, or export / import it as LeRobot v3.0")
    dsub = d.add_subparsers(dest="dataset_command", parser_class=_Parser, metavar="{info,export,import}")
    dsub.required = True
    di = dsub.add_parser("info", help="demos, steps, mean length, label coverage")
    di.add_argument("path", type=Path)
    de = dsub.add_parser("export", help="write an HDF5 collection as a LeRobot v3.0 dataset (parquet + mp4)")
    de.add_argument("path", type=Path, help="a dataset written by `collect`")
    de.add_argument("--format", required=True, choices=FORMATS)
    de.add_argument("--out", type=Path, required=True, help="a new folder for the LeRobot dataset")
    de.add_argument("--quiet", action="store_true")
    dm = dsub.add_parser("import", help="write a LeRobot v3.0 dataset of the Panda as an HDF5 collection")
    dm.add_argument("path", type=Path, help="the LeRobot dataset's folder (meta/info.json inside)")
    dm.add_argument("--format", required=True, choices=FORMATS)
    dm.add_argument("--out", type=Path, required=True, help="a new HDF5 file")
    dm.add_argument("--task", choices=tasks, default=None,
                    help="the task of a dataset another tool wrote (one this project exported names its own)")
    dm.add_argument("--obstacles", action="store_true", help="with --task: the demos had the task's obstacles")
    dm.add_argument("--quiet", action="store_true")
    s = sub.add_parser("show", help="draw the affordance chain on the frames of a demo or a live rollout")
    src = s.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", type=Path, help="a dataset written by `collect`")
    src.add_argument("--task", choices=tasks, help="roll out this task live instead")
    s.add_argument("--demo", type=_seed, default=0, help="demo index in --data (default 0)")
    s.add_argument("--obstacles", action="store_true", help="with --task")
    _variant_argument(s, " (with --task)")
    s.add_argument("--seed", type=_seed, default=0, help="with --task")
    s.add_argument("--out", type=Path, default=None, help="folder for step_XXXX.png (and overlay.mp4)")
    s.add_argument("--rerun", type=Path, default=None, metavar="FILE.rrd",
                   help="write a Rerun recording: cameras, depth, poses, labels in 2D and 3D, joints and actions")
    s.add_argument("--every", type=_positive_int, default=10, help="write every N-th step as a PNG")
    s.add_argument("--video", action="store_true", help="also write overlay.mp4 of every step")


def _add_train(sub) -> None:
    from models.config import ACTION_SPACES, HEAD_STATE_DIMS, VARIANTS

    t = sub.add_parser("train", help="train the CoA policy (or an ablation variant) on a dataset")
    t.add_argument("--data", type=Path, required=True, action="append",
                   help="a dataset written by `collect`; repeat to pool several")
    t.add_argument("--out", type=Path, required=True, help="checkpoint folder (safetensors + JSON)")
    t.add_argument("--variant", default="coa", choices=VARIANTS,
                   help="coa (text + visual affordances), dp (no affordances), text, visual")
    t.add_argument("--no-selection", action="store_true", help="turn dynamic affordance selection off")
    t.add_argument("--steps", type=_positive_int, default=3000)
    t.add_argument("--batch-size", type=_positive_int, default=16)
    t.add_argument("--lr", type=float, default=3e-4)
    t.add_argument("--val-every", type=_positive_int, default=250, help="validate and save every N steps")
    t.add_argument("--ema-decay", type=float, default=0.999, help="weight averaging of the shipped weights (0: off)")
    t.add_argument("--dropout", type=float, default=0.0, help="dropout in the Transformer layers (a new run only)")
    t.add_argument("--seed", type=_seed, default=0)
    t.add_argument("--resume", action="store_true", help="continue the checkpoint in --out")
    t.add_argument("--stage", default="full", choices=TRAIN_STAGES,
                   help="full: from scratch; head: a new action head on the chain; select: fine-tune dynamic "
                        "selection; chain: fine-tune the backbone and chain head; distill: the head's DDIM in fewer "
                        "steps")
    t.add_argument("--init-from", type=Path, default=None,
                   help="with --stage head, select, chain or distill: the trained checkpoint to start from")
    t.add_argument("--symmetric-grasp", action="store_true",
                   help="with --stage head: the head reads the finger pads in image order, not as labelled")
    t.add_argument("--head-features", type=int, default=None, choices=sorted(HEAD_STATE_DIMS),
                   help="with --stage head: the head's state feature set (docs/cli.md); default: the init's, else 1")
    t.add_argument("--action-space", default=None, choices=sorted(ACTION_SPACES),
                   help="with --stage head: joints or tcp actions; default: the init's, else joints")
    t.add_argument("--predicted-chain", type=float, default=0.0, metavar="P",
                   help="with --stage head: the share of steps conditioned on the init's predicted chain (default 0)")
    t.add_argument("--select-fingers", action="store_true",
                   help="with --stage select: the selection reads the finger widths directly")
    t.add_argument("--select-patterns", action="store_true",
                   help="with --stage select: the selection predicts one of 16 patterns, not four bits")
    t.add_argument("--draws", default="balanced", choices=WINDOW_DRAWS,
                   help="with --stage select or chain: balanced (rare states more often, the default) or uniform")
    t.add_argument("--distill-steps", type=_positive_int, default=DEFAULT_DISTILL_STEPS, metavar="K",
                   help=f"with --stage distill: the DDIM steps the distilled head samples in (default "
                        f"{DEFAULT_DISTILL_STEPS})")
    t.add_argument("--teacher-steps", type=_positive_int, default=None, metavar="K",
                   help="with --stage distill: the init's DDIM steps it learns from (default: the init's decoding's)")
    t.add_argument("--rollouts", type=_positive_int, default=0, metavar="N",
                   help="with --stage distill: learn on the init's own conditions in N learned-mode episodes of the "
                        "data's task, not the demos' chains")
    t.add_argument("--rollout-workers", type=_positive_int, default=1, metavar="N",
                   help="with --stage distill --rollouts: episodes at once (default 1)")
    t.add_argument("--rollout-time", type=float, default=None, metavar="S",
                   help="with --stage distill --rollouts: each episode's simulated seconds (default: the task's)")
    t.add_argument("--ddp", action="store_true",
                   help="train across the processes of a torchrun job (gloo): each a share of every batch")
    t.add_argument("--quiet", action="store_true")


def _add_ablate_checkpoint_tasks(sub, modes: tuple[str, ...], tasks: list[str]) -> None:
    from coa_hybrid.evaluation.ablate import ABLATION_VARIANTS
    from planners.ompl_planner import COMPILED, PLANNERS
    from robots.pinocchio_panda import GEOMETRY_KINDS

    a = sub.add_parser("ablate", help="every mode (and variant) on the same seeds: table, paired tests, plot")
    a.add_argument("--task", required=True, choices=tasks, help="task name (see `coa-hybrid tasks`)")
    a.add_argument("--obstacles", action="store_true")
    _variant_argument(a, " (the policies' are --variants)")
    a.add_argument("--episodes", type=_positive_int, required=True)
    a.add_argument("--seed", type=_seed, default=0)
    a.add_argument("--out", type=Path, default=None, help="output directory (default runs/ablate-<task>-<time>)")
    _backend_arguments(a)
    a.add_argument("--modes", type=_csv(modes), default=("planner", "learned", "verified"),
                   help=f"comma-separated, from {','.join(modes)}")
    a.add_argument("--variants", type=_csv(ABLATION_VARIANTS), default=("coa",),
                   help=f"comma-separated, from {','.join(ABLATION_VARIANTS)} (noselect: coa without dynamic selection)")
    a.add_argument("--checkpoint", type=Path, default=None, help="the coa checkpoint (default: the bundled one)")
    a.add_argument("--checkpoint-dir", type=Path, default=None, help="other variants' checkpoints: DIR/<variant>")
    a.add_argument("--time-limit", type=float, default=None, help="simulated seconds per episode (default: the task's)")
    a.add_argument("--worlds", type=_csv(WORLDS), default=("perceived",),
                   help=f"the verified rows' worlds, comma-separated, from {','.join(WORLDS)} (default perceived)")
    a.add_argument("--depth-noise", default="none", choices=DEPTH_NOISES, help="as for `run`")
    a.add_argument("--resume", action="store_true",
                   help="complete the ablation in --out (the same command; only the episodes it lacks are run)")
    _decoding_arguments(a)
    a.add_argument("--quiet", action="store_true")
    k = sub.add_parser("checkpoint", help="describe a policy checkpoint; with decoding flags, keep them as its decoding")
    k.add_argument("path", type=Path, help="a checkpoint folder written by `coa-hybrid train`")
    _decoding_arguments(k, keep=True)
    k.add_argument("--default-decoding", action="store_true",
                   help="forget the decoding the checkpoint keeps (run it with the defaults)")
    sub.add_parser("tasks", help="list the tasks and their variants")
    rc = sub.add_parser("recipe", help="make a policy end to end from one TOML file: datasets, training, evaluation")
    rc.add_argument("config", type=Path, help="the recipe, e.g. configs/tiny.toml")
    rc.add_argument("--out", type=Path, default=None, help="its folder (default recipes/<config name>)")
    rc.add_argument("--dry-run", action="store_true", help="print each step's state and command; run nothing")
    rc.add_argument("--quiet", action="store_true", help="no progress bars inside the steps")
    rc.add_argument("--workers", type=_int_at_least(1, f"an integer in 1..{MAX_WORKERS} (this machine's cores)",
                                                    MAX_WORKERS), default=None,
                    help="episodes at once in every collection and evaluation step whose table does not set "
                         "workers (not part of the steps' keys: the outputs are the same)")
    pl = sub.add_parser("plan", help="plan one MoveIt problem (planning scene + motion-plan request YAML)")
    pl.add_argument("--scene", type=Path, required=True, help="a MoveIt planning-scene YAML")
    pl.add_argument("--request", type=Path, required=True, help="a MoveIt motion-plan request YAML (joint goal)")
    pl.add_argument("--out", type=Path, default=None, help="output directory (default runs/plan-<request>-<time>)")
    pl.add_argument("--seed", type=_seed, default=0, help="the planner's seed")
    pl.add_argument("--video", action="store_true", help="also write trajectory.mp4 (the arm among the obstacles)")
    pl.add_argument("--geometry", choices=GEOMETRY_KINDS, default="mesh",
                    help="the Panda's collision model: its link meshes (MoveIt's, the simulator's; default) or the "
                         "project's capsules (coarser, faster)")
    pl.add_argument("--planner", choices=(COMPILED, *sorted(PLANNERS)), default=COMPILED,
                    help="RRT-Connect compiled on the batched checks (default) or one of OMPL's planners")


def build_parser() -> argparse.ArgumentParser:
    from coa_hybrid.agents.modes import RUN_MODES
    from coa_hybrid.tasks import TASKS

    p = _Parser(prog="coa-hybrid", description="Chain-of-Affordance manipulation checked by motion planning.")
    sub = p.add_subparsers(dest="command", parser_class=_Parser,
                           metavar="{run,collect,dataset,show,train,ablate,checkpoint,plan,recipe,tasks}")
    sub.required = True
    tasks = sorted(TASKS)
    _add_run(sub, RUN_MODES, tasks)
    _add_collect(sub, tasks)
    _add_dataset_and_show(sub, tasks)
    _add_train(sub)
    _add_ablate_checkpoint_tasks(sub, RUN_MODES, tasks)
    return p
