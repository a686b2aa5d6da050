"""The `coa-hybrid` command line.

Exit codes: 0 when the command completed (whatever the task outcome), 2 for bad
input (one line naming the valid choices, no traceback), 1 for an internal error.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import traceback
from pathlib import Path

from coa_hybrid.data.lerobot import FORMATS
from coa_hybrid.constants import MAX_SEED, MAX_WORKERS, TRAIN_STAGES, WINDOW_DRAWS, WORLDS
from coa_hybrid.policy.decoding import MAX_SAMPLES
from coa_hybrid.sim.noise import DEPTH_NOISES
from coa_hybrid.errors import ConfigError, UserInputError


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


def _decoding(args: argparse.Namespace):
    """The Decoding the command line names, or None where it names none (the checkpoint's own)."""
    from coa_hybrid.policy.decoding import Decoding

    named = {k: getattr(args, k) for k in ("execute", "samples", "in_range", "track", "ddim_steps")
             if getattr(args, k) is not None}
    return Decoding(**named) if named else None


def _add_run(sub, modes: tuple[str, ...], tasks: list[str]) -> None:
    r = sub.add_parser("run", help="roll out episodes of a task and write safety reports")
    r.add_argument("--task", required=True, choices=tasks, help="task name (see `coa-hybrid tasks`)")
    r.add_argument("--obstacles", action="store_true", help="add the task's obstacles (CleanTrash: a flower pot)")
    r.add_argument("--mode", default=None, choices=modes,
                   help="how movement is produced (default: verified with the bundled checkpoint, else planner)")
    r.add_argument("--episodes", type=_positive_int, default=1, help="number of rollouts (default 1)")
    r.add_argument("--seed", type=_seed, default=0, help="seed of the first episode; episode i uses seed+i")
    r.add_argument("--out", type=Path, default=None, help="run directory (default runs/<task>-<mode>-<time>)")
    r.add_argument("--video", action="store_true", help="write episode_XXXX.mp4 with the overlays drawn in")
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
    r.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_collect(sub, tasks: list[str]) -> None:
    c = sub.add_parser("collect", help="record planner-only demonstrations with affordance labels (HDF5)")
    c.add_argument("--task", required=True, choices=tasks)
    c.add_argument("--obstacles", action="store_true")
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
    s.add_argument("--seed", type=_seed, default=0, help="with --task")
    s.add_argument("--out", type=Path, required=True, help="folder for step_XXXX.png (and overlay.mp4)")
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
                        "selection; chain: fine-tune the backbone and chain head")
    t.add_argument("--init-from", type=Path, default=None,
                   help="with --stage head, select or chain: the trained checkpoint to start from")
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
    t.add_argument("--quiet", action="store_true")


def _add_ablate_checkpoint_tasks(sub, modes: tuple[str, ...], tasks: list[str]) -> None:
    from coa_hybrid.evaluation.ablate import ABLATION_VARIANTS
    from planners.ompl_planner import COMPILED, PLANNERS
    from robots.pinocchio_panda import GEOMETRY_KINDS

    a = sub.add_parser("ablate", help="every mode (and variant) on the same seeds: table, paired tests, plot")
    a.add_argument("--task", required=True, choices=tasks, help="task name (see `coa-hybrid tasks`)")
    a.add_argument("--obstacles", action="store_true")
    a.add_argument("--episodes", type=_positive_int, required=True)
    a.add_argument("--seed", type=_seed, default=0)
    a.add_argument("--out", type=Path, default=None, help="output directory (default runs/ablate-<task>-<time>)")
    a.add_argument("--workers", type=_int_at_least(1, f"an integer in 1..{MAX_WORKERS} (this machine's cores)",
                                                   MAX_WORKERS), default=1, help="parallel worker processes")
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
                           metavar="{run,collect,dataset,show,train,ablate,checkpoint,plan,tasks}")
    sub.required = True
    tasks = sorted(TASKS)
    _add_run(sub, RUN_MODES, tasks)
    _add_collect(sub, tasks)
    _add_dataset_and_show(sub, tasks)
    _add_train(sub)
    _add_ablate_checkpoint_tasks(sub, RUN_MODES, tasks)
    return p


def _cmd_run(args: argparse.Namespace) -> int:
    from coa_hybrid.evaluation.runner import RunConfig, default_mode, run

    cfg = RunConfig(task=args.task, obstacles=args.obstacles, mode=args.mode or default_mode(), episodes=args.episodes,
                    seed=args.seed, out=args.out, video=args.video, quiet=args.quiet, instruction=args.instruction,
                    checkpoint=args.checkpoint, time_limit=args.time_limit, decoding=_decoding(args), world=args.world,
                    depth_noise=args.depth_noise, resume=args.resume)
    out, s = run(cfg)
    print(f"{s['task']} [{s['mode']}{', obstacles' if s['obstacles'] else ''}]: "
          f"success {s['successes']}/{s['episodes']} ({s['success_rate']:.0%}), "
          f"collisions {s['collision_episodes']}, disturbed {s['disturbed_episodes']}, "
          f"limit violations {s['violation_episodes']}"
          + (f", segments by the policy {s['policy_segments']} / by the fallback {s['fallback_segments']}"
             if "policy_segments" in s else "") + f"; reports in {out}")
    return 0


def _cmd_ablate(args: argparse.Namespace) -> int:
    from coa_hybrid.evaluation.ablate import AblateConfig, ablate

    cfg = AblateConfig(task=args.task, episodes=args.episodes, obstacles=args.obstacles, seed=args.seed, out=args.out,
                       workers=args.workers, modes=args.modes, variants=args.variants, checkpoint=args.checkpoint,
                       checkpoint_dir=args.checkpoint_dir, quiet=args.quiet, time_limit=args.time_limit,
                       decoding=_decoding(args), worlds=args.worlds, depth_noise=args.depth_noise,
                       resume=args.resume)
    out, doc = ablate(cfg)
    print((out / "ablation.md").read_text().rstrip())
    print(f"tables and plot in {out}")
    return 0


def _given(args: argparse.Namespace, **names: str) -> dict:
    """{field: value} of the flags given (not None), named by field: `_given(args, field="flag_attr")`."""
    return {field: getattr(args, attr) for field, attr in names.items() if getattr(args, attr) is not None}


def _cmd_collect(args: argparse.Namespace) -> int:
    from coa_hybrid.agents.dagger import DaggerConfig
    from coa_hybrid.agents.planner import ExpertConfig
    from coa_hybrid.data.collect import CollectConfig, collect

    expert = ExpertConfig(perturbation=args.perturb, travel_height=args.travel_height, wrist_margin=args.wrist_margin,
                          **_given(args, clearance="clearance"))
    dagger = DaggerConfig(miss_handover=args.miss_handover, approach_handover=args.approach_handover,
                          **_given(args, handover_max="handover_max", handover_min="handover_min",
                                   stop_margin="stop_margin"))
    cfg = CollectConfig(task=args.task, out=args.out, episodes=args.episodes, obstacles=args.obstacles,
                        seed=args.seed, quiet=args.quiet, expert=expert, policy=args.dagger, dagger=dagger,
                        decoding=_decoding(args))
    r = collect(cfg, command=" ".join(["coa-hybrid", *sys.argv[1:]]))
    print(f"{r['path']}: {r['demos']} demos ({r['new_demos']} new, {r['rejected']} episodes rejected of "
          f"{r['attempted']}), {r['wall_time_s']} s, {r['demos_per_min']} demos/min, {r['file_mb']} MB"
          + ("" if r["complete"] else " -- stopped at the attempt cap before reaching --episodes"))
    return 0


def _cmd_dataset(args: argparse.Namespace) -> int:
    from coa_hybrid.data.store import dataset_info

    if args.dataset_command == "export":
        from coa_hybrid.data.lerobot import export_lerobot

        info = export_lerobot(args.path, args.out, progress=not args.quiet)
        print(f"{args.out}: LeRobot {info['codebase_version']}, {info['total_episodes']} episodes, "
              f"{info['total_frames']} frames at {info['fps']} fps, {info['total_tasks']} tasks, "
              f"features {', '.join(info['features'])}")
        return 0
    if args.dataset_command == "import":
        from coa_hybrid.data.lerobot import import_lerobot

        r = import_lerobot(args.path, args.out, task=args.task, obstacles=args.obstacles,
                           command=" ".join(["coa-hybrid", *sys.argv[1:]]), progress=not args.quiet)
        print(f"{r['path']}: {r['demos']} demos, {r['steps']} steps imported from {args.path}"
              + ("" if r["labelled"] else "; no affordance labels: train it with --variant dp"))
        return 0
    info = dataset_info(args.path)
    cov = ", ".join(f"{k} {v:.0%}" for k, v in info["label_coverage"].items())
    expert = ", ".join(f"{k.replace('_', ' ')} {' / '.join('not recorded' if v is None else f'{v:g} {unit}' for v in vs)}"
                       for (k, vs), unit in zip(info["expert"].items(), ("m", "rad", "m", "rad")))
    print(f"{info['path']}: {info['task']} (obstacles={info['obstacles']}), {info['demos']} demos, "
          f"{info['steps']} steps, mean length {info['mean_length']:.1f}, cameras {', '.join(info['cameras'])} "
          f"{'x'.join(map(str, info['image_hw']))}, {info['rejected']} of {info['attempted']} episodes rejected, "
          f"label coverage: {cov}, expert: {expert}, {info['file_mb']} MB")
    return 0


def _cmd_show(args: argparse.Namespace) -> int:
    from coa_hybrid.data.show import load_demo, overlay_frames, record_live, write_overlays

    if args.data is not None:
        rgb, texts, camera = load_demo(args.data, args.demo)
    else:
        rgb, texts, camera = record_live(args.task, args.obstacles, args.seed)
    written = write_overlays(overlay_frames(rgb, texts, camera=camera), args.out, every=args.every, video=args.video)
    print(f"wrote {len(written)} files to {args.out}")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from coa_hybrid.training.config import HeadOptions, SelectOptions, TrainConfig, WindowOptions
    from coa_hybrid.training.stages import train

    r = train(TrainConfig(
        data=args.data, out=args.out, variant=args.variant, dynamic_selection=not args.no_selection, steps=args.steps,
        batch_size=args.batch_size, lr=args.lr, val_every=args.val_every, seed=args.seed, resume=args.resume,
        quiet=args.quiet, ema_decay=args.ema_decay, dropout=args.dropout, stage=args.stage, init_from=args.init_from,
        head=HeadOptions(symmetric_grasp=args.symmetric_grasp, predicted_chain=args.predicted_chain,
                         head_features=args.head_features, action_space=args.action_space),
        select=SelectOptions(select_fingers=args.select_fingers, select_patterns=args.select_patterns),
        windows=WindowOptions(draws=args.draws)))
    val = f"{r['val_total']:.4f}" if r["val_total"] is not None else "n/a"
    print(f"{r['out']}: {r['steps']} steps, train loss {r['train']['total']:.4f}, validation loss {val} "
          f"({r['train_demos']} train / {r['val_demos']} validation demos), {r['wall_time_s']} s")
    return 0


def _cmd_checkpoint(args: argparse.Namespace) -> int:
    from coa_hybrid.policy.loading import check_decoding, load_policy
    from coa_hybrid.policy.decoding import Decoding, save_decoding
    from models.checkpoint import CheckpointError, load_checkpoint

    named = _decoding(args)
    if named is not None and args.default_decoding:
        raise UserInputError("--default-decoding forgets the kept decoding: give it without --execute, --samples, "
                             "--in-range, --track and --ddim-steps")
    try:  # a folder that is not a checkpoint gets nothing written (a malformed decoding file may be replaced)
        policy, state, _ = load_checkpoint(args.path)
    except CheckpointError as exc:
        raise UserInputError(str(exc)) from None
    if named is not None:
        check_decoding(policy.cfg, named, str(args.path))  # never keep a decoding every later run would refuse
    if named is not None or args.default_decoding:
        save_decoding(args.path, named or Decoding())
    lp = load_policy(args.path)
    cfg = lp.policy.cfg
    val = next((e["val_total"] for e in reversed(state.get("log", [])) if e.get("val_total") is not None), None)
    decoding = lp.decoding or Decoding()
    print(f"{args.path}: variant {cfg.variant}, selection {'on' if cfg.dynamic_selection else 'off'}, "
          f"head {cfg.head_condition}" + (f" (features {cfg.head_features}, {cfg.action_space} actions)"
                                            if cfg.head_condition == "chain" else "")
          + (", selection reads the fingers" if cfg.select_fingers else "")
          + (", selection over patterns" if cfg.select_patterns else "")
          + f", stage {state.get('stage', 'full')}, {state.get('step', 0)} steps, validation loss "
          f"{'n/a' if val is None else f'{val:.4f}'}, weights sha256 {lp.sha256[:12]}; decoding: execute "
          f"{decoding.execute}, samples {decoding.samples}, in range {'on' if decoding.in_range else 'off'}, track "
          f"{decoding.track or 'off'}, DDIM steps {decoding.ddim_steps or cfg.inference_steps} "
          f"({'kept in the checkpoint' if lp.decoding is not None else 'the default'})")
    return 0


def _cmd_plan(args: argparse.Namespace) -> int:
    from coa_hybrid.evaluation.plan import plan_moveit

    print(plan_moveit(args.scene, args.request, out=args.out, seed=args.seed, geometry=args.geometry,
                      planner=args.planner, video=args.video))
    return 0  # the outcome is the report's, as for `run`


def _cmd_tasks(args: argparse.Namespace) -> int:
    from coa_hybrid.tasks import TASKS

    for name in sorted(TASKS):
        cls = TASKS[name]
        print(f"{name:12s} variants: {', '.join(cls.variants):20s} {cls.description}")
    return 0


def _interrupt(signum, frame) -> None:
    """SIGTERM is handled as SIGINT: what was finished is kept and summarised."""
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _interrupt) if main_thread else None
    try:
        args = build_parser().parse_args(argv)
        commands = {"run": _cmd_run, "collect": _cmd_collect, "dataset": _cmd_dataset, "show": _cmd_show,
                    "train": _cmd_train, "tasks": _cmd_tasks, "ablate": _cmd_ablate,
                    "checkpoint": _cmd_checkpoint, "plan": _cmd_plan}
        return commands[args.command](args)
    except (UserInputError, ConfigError) as e:
        print(f"coa-hybrid: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("coa-hybrid: interrupted; the episodes finished are kept and summarised (`run` and `ablate`: "
              "the same command with --resume completes them)", file=sys.stderr)
        return 130
    except Exception:  # noqa: BLE001 - the one place that turns a bug into exit code 1
        traceback.print_exc()
        return 1
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


def entry() -> None:
    """Console-script entry point."""
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    sys.exit(code)


if __name__ == "__main__":
    entry()
