"""The `coa-hybrid` command line.

Exit codes: 0 when the command completed (whatever the task outcome), 2 for bad
input (one line naming the valid choices, no traceback), 1 for an internal error.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import traceback

from coa_hybrid.arguments import build_parser, decoding_of as _decoding
from coa_hybrid.errors import ConfigError, UserInputError


def _cmd_run(args: argparse.Namespace) -> int:
    from coa_hybrid.evaluation.runner import RunConfig, default_mode, run

    cfg = RunConfig(task=args.task, obstacles=args.obstacles, variant=args.variant, mode=args.mode or default_mode(), episodes=args.episodes,
                    seed=args.seed, out=args.out, video=args.video, rerun=args.rerun, quiet=args.quiet, instruction=args.instruction,
                    checkpoint=args.checkpoint, time_limit=args.time_limit, decoding=_decoding(args), world=args.world,
                    depth_noise=args.depth_noise, resume=args.resume, workers=args.workers,
                    backend=args.backend, address=args.address)
    out, s = run(cfg)
    print(f"{s['task']} [{s['mode']}{', obstacles' if s['obstacles'] else ''}"
          f"{', variant ' + s['variant'] if 'variant' in s else ''}]: "
          f"success {s['successes']}/{s['episodes']} ({s['success_rate']:.0%}), "
          f"collisions {s['collision_episodes']}, disturbed {s['disturbed_episodes']}, "
          f"limit violations {s['violation_episodes']}"
          + (f", segments by the policy {s['policy_segments']} / by the fallback {s['fallback_segments']}"
             if "policy_segments" in s else "") + f"; reports in {out}")
    return 0


def _cmd_ablate(args: argparse.Namespace) -> int:
    from coa_hybrid.evaluation.ablate import AblateConfig, ablate

    cfg = AblateConfig(task=args.task, episodes=args.episodes, obstacles=args.obstacles, scene_variant=args.variant,
                       seed=args.seed, out=args.out,
                       workers=args.workers, modes=args.modes, variants=args.variants, checkpoint=args.checkpoint,
                       checkpoint_dir=args.checkpoint_dir, quiet=args.quiet, time_limit=args.time_limit,
                       decoding=_decoding(args), worlds=args.worlds, depth_noise=args.depth_noise,
                       resume=args.resume, backend=args.backend, address=args.address)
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
    cfg = CollectConfig(task=args.task, out=args.out, episodes=args.episodes, obstacles=args.obstacles, variant=args.variant,
                        seed=args.seed, quiet=args.quiet, expert=expert, policy=args.dagger, dagger=dagger,
                        decoding=_decoding(args), workers=args.workers, backend=args.backend, address=args.address)
    r = collect(cfg, command=" ".join(["coa-hybrid", *args.argv]))
    print(f"{r['path']}: {r['demos']} demos ({r['new_demos']} new, {r['rejected']} episodes rejected of "
          f"{r['attempted']}), {r['wall_time_s']} s, {r['demos_per_min']} demos/min, {r['file_mb']} MB"
          + ("" if r["complete"] else " -- stopped at the attempt cap before reaching --episodes"))
    return 0


def _cmd_dataset(args: argparse.Namespace) -> int:
    from coa_hybrid.data.store import dataset_info, info_line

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
                           command=" ".join(["coa-hybrid", *args.argv]), progress=not args.quiet)
        print(f"{r['path']}: {r['demos']} demos, {r['steps']} steps imported from {args.path}"
              + ("" if r["labelled"] else "; no affordance labels: train it with --variant dp"))
        return 0
    print(info_line(dataset_info(args.path)))
    return 0


def _cmd_show(args: argparse.Namespace) -> int:
    from coa_hybrid.data.show import label_view, live_demo, overlay_frames, read_demo, write_overlays

    if args.out is None and args.rerun is None:
        raise UserInputError("show writes PNGs to --out DIR, a Rerun recording to --rerun FILE.rrd, or both")
    if args.rerun is not None and args.rerun.suffix != ".rrd":
        raise UserInputError(f"--rerun names a .rrd file, got {args.rerun}")
    if args.data is not None:
        arrays, attrs = read_demo(args.data, args.demo)
    else:
        arrays, attrs = live_demo(args.task, args.obstacles, args.seed, args.variant)
    if args.out is not None:
        rgb, texts, camera = label_view(arrays, attrs)
        written = write_overlays(overlay_frames(rgb, texts, camera=camera), args.out, every=args.every,
                                 video=args.video)
        print(f"wrote {len(written)} files to {args.out}")
    if args.rerun is not None:
        from coa_hybrid.evaluation.rerun import log_demo

        log_demo(args.rerun, arrays, attrs, f"{attrs.get('task', 'demo')}-seed{attrs.get('seed', args.demo)}")
        print(f"wrote the Rerun recording {args.rerun}")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from coa_hybrid.training.config import DistillOptions, HeadOptions, SelectOptions, TrainConfig, WindowOptions
    from coa_hybrid.training.stages import train

    r = train(TrainConfig(
        data=args.data, out=args.out, variant=args.variant, dynamic_selection=not args.no_selection, steps=args.steps,
        batch_size=args.batch_size, lr=args.lr, val_every=args.val_every, seed=args.seed, resume=args.resume,
        quiet=args.quiet, ema_decay=args.ema_decay, dropout=args.dropout, stage=args.stage, init_from=args.init_from,
        head=HeadOptions(symmetric_grasp=args.symmetric_grasp, predicted_chain=args.predicted_chain,
                         head_features=args.head_features, action_space=args.action_space),
        select=SelectOptions(select_fingers=args.select_fingers, select_patterns=args.select_patterns),
        windows=WindowOptions(draws=args.draws),
        distill=DistillOptions(distill_steps=args.distill_steps, teacher_steps=args.teacher_steps,
                               rollouts=args.rollouts, rollout_workers=args.rollout_workers,
                               rollout_time=args.rollout_time), ddp=args.ddp))
    if r["rank"]:
        return 0  # one line for the job, from its first process
    val = f"{r['val_total']:.4f}" if r["val_total"] is not None else "n/a"
    print(f"{r['out']}: {r['steps']} steps, train loss {r['train']['total']:.4f}, validation loss {val} "
          f"({r['train_demos']} train / {r['val_demos']} validation {r['unit']}), {r['wall_time_s']} s")
    return 0


def _cmd_checkpoint(args: argparse.Namespace) -> int:
    from coa_hybrid.policy.loading import check_decoding, describe_checkpoint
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
    print(describe_checkpoint(args.path, state))
    return 0


def _cmd_plan(args: argparse.Namespace) -> int:
    from coa_hybrid.evaluation.plan import plan_moveit

    print(plan_moveit(args.scene, args.request, out=args.out, seed=args.seed, geometry=args.geometry,
                      planner=args.planner, video=args.video))
    return 0  # the outcome is the report's, as for `run`


def _cmd_recipe(args: argparse.Namespace) -> int:
    from coa_hybrid import recipe
    from coa_hybrid.evaluation.runner import environment_info, git_sha

    recipe.run(args.config, out=args.out, execute=main, parse=build_parser().parse_args, dry_run=args.dry_run,
               quiet=args.quiet, code=git_sha(), environment=environment_info(), workers=args.workers)
    return 0


def _cmd_tasks(args: argparse.Namespace) -> int:
    from coa_hybrid.tasks import TASKS

    import numpy as np

    for name in sorted(TASKS):
        task = TASKS[name]()
        forms = task.instructions(task.sample_layout(np.random.default_rng(0)))
        print(f"{name}: {task.description}\n  variants: {', '.join(task.variants)}\n"
              f"  plain instructions: {' | '.join(forms.plain)}\n  vague instructions: {' | '.join(forms.vague)}")
    return 0


def _interrupt(signum, frame) -> None:
    """SIGTERM is handled as SIGINT: what was finished is kept and summarised."""
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _interrupt) if main_thread else None
    try:
        args = build_parser().parse_args(argv)
        args.argv = list(sys.argv[1:] if argv is None else argv)  # the command line, as a command records it
        commands = {"run": _cmd_run, "collect": _cmd_collect, "dataset": _cmd_dataset, "show": _cmd_show,
                    "train": _cmd_train, "tasks": _cmd_tasks, "ablate": _cmd_ablate,
                    "checkpoint": _cmd_checkpoint, "plan": _cmd_plan, "recipe": _cmd_recipe}
        return commands[args.command](args)
    except (UserInputError, ConfigError) as e:
        # a path or flag value that is not valid UTF-8 (surrogate-escaped bytes) is shown escaped
        print(f"coa-hybrid: error: {e}".encode("utf-8", "backslashreplace").decode("utf-8"), file=sys.stderr)
        return 2
    except BrokenPipeError:  # the output piped into a reader that stopped (`| head`)
        sys.stdout = open(os.devnull, "w")
        return 0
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
