"""`coa-hybrid train`'s stages: "full" trains the whole policy from scratch on image windows;
"head" trains a new action head on the chain (the robot's state, the chain and its drawing, the
chain lifted to 3D) with the backbone and chain head frozen, or fine-tunes a head-stage
checkpoint's head; "select" fine-tunes dynamic selection alone; "chain" the backbone and chain
head with the action head kept; "distill" trains a head's U-Net to give in a few DDIM steps what the
init's head gives in many. The optimisation loop is `models.optimization.fit`."""

from __future__ import annotations

import copy
import json
from functools import partial
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from coa_hybrid.constants import GRASP_MIN_WIDTH, GRIPPER_HALF
from coa_hybrid.errors import UserInputError
from coa_hybrid.training.config import DEFAULT_HEAD_FEATURES, TrainConfig
from coa_hybrid.tasks import TASKS
from coa_hybrid.data.windows import DemoWindows, HeadSamples, Normalizer
from coa_hybrid.policy.decoding import Decoding, load_decoding, save_decoding
from models.checkpoint import CheckpointError, load_checkpoint, save_checkpoint, weights_sha256
from models import losses
from models.optimization import LoopConfig, TrainingRun, fit, world
from models.config import ACTION_SPACES, PolicyConfig
from models.policy import CoAPolicy
from models.tokenizer import Tokenizer, build_vocab

def collate(items: list[dict], tokenizer: Tokenizer) -> dict:
    batch = {k: torch.stack([it[k] for it in items]) for k in items[0] if torch.is_tensor(items[0][k])}
    batch["words"], batch["words_pad"] = tokenizer.encode([it["instruction"] for it in items])
    batch["text"] = [it["text"] for it in items]
    return batch


def _tasks_of(paths) -> list[str]:
    """The tasks the datasets hold (each file's /meta task): the vocabulary a policy trained on them reads."""
    import h5py

    out = []
    for p in paths:
        with h5py.File(p, "r") as f:
            out.append(str(f["meta"].attrs["task"]))
    return out


def task_vocabulary(extra: list[str], tasks: list[str] | None = None) -> tuple[str, ...]:
    """Every word of the instructions of `tasks` (default: every registered task), for
    generalisation to unseen phrasings of the same vocabulary, and of `extra`."""
    texts = list(extra)
    for name in sorted(TASKS) if tasks is None else sorted(set(tasks)):
        task = TASKS[name](obstacles=True)
        for seed in range(20):
            ins = task.instructions(task.sample_layout(np.random.default_rng(seed)))
            texts += list(ins.plain + ins.vague)
    return build_vocab(texts)


def _batch(ds: DemoWindows, idx: np.ndarray, tok: Tokenizer) -> dict:
    return collate([ds[int(i)] for i in idx], tok)


def _split(demos_per_file: list[int], val_fraction: float) -> tuple[list[int], list[int]]:
    """The last val_fraction of each file's demos validates, so every dataset is in both splits."""
    train_idx, val_idx, start = [], [], 0
    for n in demos_per_file:
        k = int(round(val_fraction * n)) if n > 1 else 0
        train_idx += range(start, start + n - k)
        val_idx += range(start + n - k, start + n)
        start += n
    return train_idx, val_idx


@dataclass
class StageRun:
    """A stage ready to optimise: the loop's run, what the checkpoint records beside the weights
    (`extra`), and how many demos train and validate."""

    run: TrainingRun
    extra: dict
    train_demos: int
    val_demos: int
    decoding: Decoding | None = None  # kept beside the weights (DECODING_FILE), when the stage sets one
    unit: str = "demos"  # what train_demos and val_demos count ("episodes": a distillation's rollouts)


def _resume(out: Path) -> tuple[CoAPolicy, CoAPolicy, dict, dict]:
    """(raw training weights, the average that ships, training state, optimizer tensors)."""
    try:
        policy, state, optim = load_checkpoint(out)
    except CheckpointError as exc:
        raise UserInputError(str(exc)) from None
    ema = copy.deepcopy(policy)  # the weights file holds the average; the raw weights come back
    raw = {k[len("__train__."):]: v for k, v in optim.items() if k.startswith("__train__.")}
    if raw:
        policy.load_state_dict(raw)
    return policy.train(), ema, state, optim


def _full_stage(cfg: TrainConfig) -> StageRun:
    probe = DemoWindows(cfg.data, n_obs=cfg.n_obs, horizon=cfg.horizon)
    train_idx, val_idx = _split(probe.demos_per_file, cfg.val_fraction)
    train_ds = DemoWindows(cfg.data, n_obs=cfg.n_obs, horizon=cfg.horizon, demos=train_idx)
    val_ds = DemoWindows(cfg.data, n_obs=cfg.n_obs, horizon=cfg.horizon, demos=val_idx) if val_idx else None
    out = Path(cfg.out)
    label = next(iter(probe.label_camera.values()))  # the camera the chain's pixels refer to
    step0, log, ema, optim = 0, [], None, {}
    if cfg.resume and (out / "config.json").exists():
        policy, ema, state, optim = _resume(out)
        step0, log = int(state.get("step", 0)), state.get("log", [])
    else:
        vocab = task_vocabulary(list(probe.instruction.values()), _tasks_of(cfg.data))
        if label not in probe.cameras:
            raise UserInputError(f"the chain's camera {label!r} is not among the trained cameras {probe.cameras}")
        w, h = (int(v) for v in probe.image_wh)
        pcfg = PolicyConfig(variant=cfg.variant, dynamic_selection=cfg.dynamic_selection, n_obs=cfg.n_obs,
                            horizon=cfg.horizon, vocab=vocab, label_camera_index=probe.cameras.index(label),
                            locator_size=min(w, h) // 4 * 4, dropout=cfg.dropout)
        policy = CoAPolicy(pcfg)
    tok = Tokenizer(policy.cfg.vocab, policy.cfg.max_text_len)
    extra = {"normalizer": train_ds.normalizer.to_json(), "cameras": list(train_ds.cameras), "label_camera": label,
             "image_wh": train_ds.image_wh.tolist(), "record_every": train_ds.record_every}
    run = TrainingRun(policy, ema, optim, step0, log, len(train_ds), len(val_ds) if val_ds else 0,
                      lambda idx: _batch(train_ds, idx, tok), (lambda idx: _batch(val_ds, idx, tok)) if val_ds else None,
                      losses.policy_loss)
    return StageRun(run, extra, len(train_idx), len(val_idx))


@dataclass
class _Start:
    """Where a head or select stage starts: the checkpoint loaded (the run's own when resumed),
    its average and optimizer state when resumed, and the hash of the weights it came from."""

    base: CoAPolicy
    ema: CoAPolicy | None
    state: dict
    optim: dict
    init_sha256: str | None
    resumed: bool
    source: Path


def _start(cfg: TrainConfig) -> _Start:
    out = Path(cfg.out)
    resumed = cfg.resume and (out / "config.json").exists()
    source = out if resumed else cfg.init_from
    ema, optim = None, {}
    if resumed:
        base, ema, state, optim = _resume(out)
        init_sha256 = state.get("init_sha256")
        if state.get("stage", "full") != cfg.stage:
            raise UserInputError(f"{out} was trained by --stage {state.get('stage', 'full')}; resume it with that stage")
    else:
        try:
            base, state, _ = load_checkpoint(source)
            init_sha256 = weights_sha256(source)  # of what was loaded
        except CheckpointError as exc:
            raise UserInputError(str(exc)) from None
    if "normalizer" not in state:
        raise UserInputError(f"{source} has no training state (train_state.json); it was not written by "
                             "`coa-hybrid train`")
    if not base.cfg.uses_affordances:
        raise UserInputError(f"{source} is a {base.cfg.variant!r} policy: the {cfg.stage} stage needs a chain")
    return _Start(base, ema, state, optim, init_sha256, resumed, Path(source))


def _check_same_recording(probe: DemoWindows, state: dict, source: Path) -> None:
    label = next(iter(probe.label_camera.values()))
    if label != state["label_camera"] or probe.image_wh.tolist() != list(state["image_wh"]) or \
            probe.record_every != int(state["record_every"]):
        raise UserInputError(f"the data ({label} camera, {probe.image_wh.tolist()} images, every "
                             f"{probe.record_every} steps) differ from what {source} was trained on")


def _head_samples(cfg: TrainConfig, probe: DemoWindows, policy: CoAPolicy, state: dict, keep_action_range: bool,
                  chain_policy: CoAPolicy | None = None, predicted_fraction: float = 0.0
                  ) -> tuple[HeadSamples, tuple[np.ndarray, np.ndarray], tuple[list[int], list[int]]]:
    """The head samples of `cfg.data` for `policy`'s head (the init's normalization in `state`; the
    action range the data's unless `keep_action_range`; `chain_policy`'s predicted chain at
    `predicted_fraction` of the steps), the sample rows of the training and validation demos, and
    those demos (`probe`'s split)."""
    train_idx, val_idx = _split(probe.demos_per_file, cfg.val_fraction)
    samples = HeadSamples(cfg.data, Normalizer.from_json(state["normalizer"]), horizon=policy.cfg.horizon,
                          stats_demos=train_idx, keep_action_range=keep_action_range, quiet=cfg.quiet,
                          overlay_size=policy.cfg.image_size if policy.cfg.uses_visual else None,
                          chain_policy=chain_policy, predicted_fraction=predicted_fraction,
                          cameras=tuple(state["cameras"]), seed=cfg.seed, head_features=policy.cfg.head_features,
                          action_space=policy.cfg.action_space)
    is_val = np.isin(samples.demo_index, val_idx)
    return samples, (np.flatnonzero(~is_val), np.flatnonzero(is_val)), (train_idx, val_idx)


def _head_stage(cfg: TrainConfig) -> StageRun:
    st = _start(cfg)
    base, ema, state, optim, init_sha256, resumed, source = (st.base, st.ema, st.state, st.optim, st.init_sha256,
                                                            st.resumed, st.source)
    step0, log = 0, []
    warm = False
    if resumed:
        policy, step0, log = base, int(state.get("step", 0)), state.get("log", [])
    else:
        if cfg.variant == "dp":
            raise UserInputError("--stage head conditions on the chain: choose a variant with affordances, not dp")
        is_head = base.cfg.head_condition == "chain"
        features = cfg.head.head_features or (base.cfg.head_features if is_head else DEFAULT_HEAD_FEATURES)
        space = cfg.head.action_space or (base.cfg.action_space if is_head else "joints")
        policy = CoAPolicy(replace(base.cfg, head_condition="chain", variant=cfg.variant,  # a new head, seeded
                                   dynamic_selection=cfg.dynamic_selection, symmetric_grasp=cfg.head.symmetric_grasp,
                                   head_features=features, action_space=space, action_dim=ACTION_SPACES[space]))
        # a head-stage policy of the same variant and action space passes on its head too (a
        # fine-tune, e.g. a DAgger round); onto a larger feature set, its added inputs start at zero weight
        warm = is_head and base.cfg.variant == cfg.variant and base.cfg.head_features <= features and \
            base.cfg.action_space == space
        kept = {k: v for k, v in base.state_dict().items() if warm or not policy.is_head_parameter(k)}
        if warm and base.cfg.head_features < features:
            kept = policy.widened_state(kept)
        missing, unexpected = policy.load_state_dict(kept, strict=False)
        assert not unexpected and all(policy.is_head_parameter(k) for k in missing), (missing, unexpected)
    for name, p in policy.named_parameters():  # the backbone and chain head stay as trained
        p.requires_grad_(policy.is_head_parameter(name))
    probe = DemoWindows(cfg.data, horizon=policy.cfg.horizon, cameras=tuple(state["cameras"]), overlay=False)
    _check_same_recording(probe, state, source)
    samples, (tr, va), (train_idx, val_idx) = _head_samples(cfg, probe, policy, state, warm or resumed,
                                                            base if cfg.head.predicted_chain else None,
                                                            cfg.head.predicted_chain)
    extra = {k: state[k] for k in ("cameras", "label_camera", "image_wh", "record_every")}
    extra.update(normalizer=samples.normalizer.to_json(), stage="head",
                 init_from=str(state["init_from"] if resumed else cfg.init_from),
                 init_sha256=init_sha256, head_warm_start=bool(state.get("head_warm_start") if resumed else warm),
                 predicted_chain_steps=int(samples.predicted.sum()))
    run = TrainingRun(policy, ema, optim, step0, log, len(tr), len(va), lambda idx: samples.batch(tr[idx]),
                      (lambda idx: samples.batch(va[idx])) if len(va) else None,
                      losses.head_loss)
    return StageRun(run, extra, len(train_idx), len(val_idx))


def window_weights(groups: np.ndarray, draws: str) -> np.ndarray:
    """Each training window's draw weight from its selection-and-fingers group (-1: its label
    contradicts the fingers, weight 0): "balanced", 1/sqrt(the size of its group), so that the
    rare states (a hand shut on nothing) are seen; "uniform", 1 (WINDOW_DRAWS)."""
    counts = np.bincount(groups[groups >= 0], minlength=1)
    weight = 1.0 / np.sqrt(np.maximum(counts[np.maximum(groups, 0)], 1)) if draws == "balanced" else np.ones(len(groups))
    return np.where(groups >= 0, weight, 0.0)


def _window_stage(cfg: TrainConfig) -> StageRun:
    """The fine-tunes on image windows, from a checkpoint with a chain: "select" trains the
    selection MLP alone (on the frozen backbone's context), "chain" the backbone and the chain
    head (the action head and its conditioning stay bit for bit). Both keep the init's
    normalization and draw the windows balanced by selection and fingers."""
    st = _start(cfg)
    policy, state = st.base, st.state
    step0, log = (int(state.get("step", 0)), state.get("log", [])) if st.resumed else (0, [])
    select = cfg.stage == "select"
    if not select and policy.cfg.head_condition != "chain":
        raise UserInputError(f"{st.source}'s action head reads the backbone's scene features, so --stage chain "
                             "(which keeps that head) would move its input: start from a --stage head checkpoint")
    wider_cfg = replace(policy.cfg, select_fingers=policy.cfg.select_fingers or cfg.select.select_fingers,
                        select_patterns=policy.cfg.select_patterns or cfg.select.select_patterns)
    if select and wider_cfg != policy.cfg:  # (a resumed run has it already)
        wider = CoAPolicy(wider_cfg)
        wider.load_state_dict(wider.widened_state(policy.state_dict()))
        policy = wider
    trains = policy.is_select_parameter if select else policy.is_chain_parameter
    for name, p in policy.named_parameters():  # the rest stays as trained
        p.requires_grad_(trains(name))
    normalizer = Normalizer.from_json(state["normalizer"])  # the statistics the backbone was trained with

    def windows(demos: list[int] | None) -> DemoWindows:
        return DemoWindows(cfg.data, n_obs=policy.cfg.n_obs, horizon=policy.cfg.horizon,
                           cameras=tuple(state["cameras"]), demos=demos, overlay=False, normalizer=normalizer)

    probe = windows(None)
    _check_same_recording(probe, state, st.source)
    train_idx, val_idx = _split(probe.demos_per_file, cfg.val_fraction)
    train_ds = windows(train_idx)
    val_ds = windows(val_idx) if val_idx else None
    tok = Tokenizer(policy.cfg.vocab, policy.cfg.max_text_len)
    # the loop's uniform indices map through the draw weights' CDF
    groups = train_ds.selection_groups(GRASP_MIN_WIDTH, GRIPPER_HALF)
    counts = np.bincount(groups[groups >= 0])
    cdf = np.cumsum(window_weights(groups, cfg.windows.draws))
    cdf /= cdf[-1]

    def drawn(idx: np.ndarray) -> np.ndarray:
        return np.minimum(np.searchsorted(cdf, (np.asarray(idx) + 0.5) / len(train_ds)), len(train_ds) - 1)

    extra = {k: state[k] for k in ("normalizer", "cameras", "label_camera", "image_wh", "record_every")}
    extra.update(stage=cfg.stage, init_from=str(state["init_from"] if st.resumed else cfg.init_from),
                 init_sha256=st.init_sha256, selection_groups=int(len(counts)), draws=cfg.windows.draws,
                 contradicting_windows=int((groups < 0).sum()))
    if not select and "head_warm_start" in state:  # what a head-stage checkpoint records of its head
        extra["head_warm_start"] = state["head_warm_start"]
    loss = (lambda model, batch, g: losses.select_loss(model, batch)) if select else \
        (lambda model, batch, g: losses.chain_loss(model, batch))
    run = TrainingRun(policy, st.ema, st.optim, step0, log, len(train_ds), len(val_ds) if val_ds else 0,
                      lambda idx: _batch(train_ds, drawn(idx), tok),
                      (lambda idx: _batch(val_ds, idx, tok)) if val_ds else None, loss)
    return StageRun(run, extra, len(train_idx), len(val_idx))


def _distill_stage(cfg: TrainConfig) -> StageRun:
    """A head that samples in `cfg.distill.distill_steps` DDIM steps what the init's head samples in its
    teacher steps, from the same noise and condition (`losses.distill_loss`): the init's policy
    with only the U-Net learning, from the init's weights; the conditions are the head stage's
    (the demos' chains, drawings and lifted states, the init's normalization), or with
    `rollouts` the init's own in closed loop on the data's task (`training.rollouts`). The
    checkpoint keeps the init's decoding with the student's own steps."""
    st = _start(cfg)
    state = st.state
    source = Path(state["init_from"]) if st.resumed else st.source  # the teacher
    kept = load_decoding(source)
    if st.resumed:
        policy, step0, log = st.base, int(state.get("step", 0)), state.get("log", [])
        try:
            teacher_policy, _, _ = load_checkpoint(source)
        except CheckpointError as exc:
            raise UserInputError(f"--resume needs the teacher {source}: {exc}") from None
        if weights_sha256(source) != st.init_sha256:
            raise UserInputError(f"{source} changed since {cfg.out} began distilling it (weights sha256 "
                                 f"{str(st.init_sha256)[:12]}); distill it again into another --out")
        teacher_steps = int(state["teacher_steps"])
    else:
        if st.base.cfg.head_condition != "chain":
            raise UserInputError(f"{st.source}'s action head reads the backbone's scene features; --stage distill "
                                 "distils a head on the chain (a --stage head checkpoint)")
        teacher_policy, step0, log = st.base, 0, []
        teacher_steps = cfg.distill.teacher_steps or (kept.ddim_steps if kept else 0) or st.base.cfg.inference_steps
        policy = CoAPolicy(replace(st.base.cfg, inference_steps=cfg.distill.distill_steps))
        policy.load_state_dict(st.base.state_dict())
    if teacher_steps > teacher_policy.head.steps or policy.cfg.inference_steps >= teacher_steps:
        raise UserInputError(f"--distill-steps {policy.cfg.inference_steps} must be fewer than the teacher's "
                             f"{teacher_steps} DDIM steps (at most {teacher_policy.head.steps})")
    teacher = teacher_policy.head.eval().requires_grad_(False)
    for name, p in policy.named_parameters():  # the U-Net alone: the condition stays the teacher's
        p.requires_grad_(name.startswith("head.net."))
    probe = DemoWindows(cfg.data, horizon=policy.cfg.horizon, cameras=tuple(state["cameras"]), overlay=False)
    _check_same_recording(probe, state, source)
    extra = {k: state[k] for k in ("normalizer", "cameras", "label_camera", "image_wh", "record_every")}
    extra.update(stage="distill", init_from=str(source), init_sha256=st.init_sha256, teacher_steps=teacher_steps)
    for key in ("head_warm_start", "predicted_chain_steps"):  # what a head-stage checkpoint records of its head
        if key in state:
            extra[key] = state[key]
    if cfg.distill.rollouts:  # the teacher's own closed-loop conditions, the last episodes validating
        import h5py

        from coa_hybrid.training.rollouts import ROLLOUT_SEED, rollout_conditions

        with h5py.File(cfg.data[0], "r") as f:
            meta = f["meta"].attrs
            task, obstacles, variant = str(meta["task"]), bool(meta["obstacles"]), str(meta.get("variant", "default"))
        episodes = rollout_conditions(source, task, obstacles, variant, cfg.distill.rollouts,
                                      cfg.distill.rollout_workers, cfg.quiet, cfg.distill.rollout_time)
        n_val = max(1, int(round(cfg.val_fraction * len(episodes)))) if len(episodes) > 1 and cfg.val_fraction else 0
        conds = {"train": np.concatenate(episodes[:len(episodes) - n_val]),
                 "val": np.concatenate(episodes[len(episodes) - n_val:]) if n_val else np.zeros((0, 0), np.float32)}
        extra["rollouts"] = {"task": task, "obstacles": obstacles, "variant": variant, "episodes": len(episodes),
                             "first_seed": ROLLOUT_SEED, "decisions": int(sum(len(e) for e in episodes))}
        sizes, demos = (len(conds["train"]), len(conds["val"])), (len(episodes) - n_val, n_val)

        def batch(part: str, idx: np.ndarray) -> dict:
            return {"cond": torch.from_numpy(conds[part][idx])}
    else:  # the head stage's conditions: the demos' chains, drawings and lifted states
        samples, (tr, va), (train_idx, val_idx) = _head_samples(cfg, probe, policy, state, True)
        rows = {"train": tr, "val": va}
        sizes, demos = (len(tr), len(va)), (len(train_idx), len(val_idx))

        def batch(part: str, idx: np.ndarray) -> dict:
            return samples.batch(rows[part][idx])
    decoding = replace(kept or Decoding(), ddim_steps=0)  # the student's own steps
    run = TrainingRun(policy, st.ema, st.optim, step0, log, sizes[0], sizes[1], partial(batch, "train"),
                      partial(batch, "val") if sizes[1] else None,
                      partial(losses.distill_loss, teacher=teacher, teacher_steps=teacher_steps))
    return StageRun(run, extra, demos[0], demos[1], decoding, "episodes" if cfg.distill.rollouts else "demos")


def _join_processes() -> int:
    """Join the torchrun job this process belongs to (gloo on the CPU); its rank."""
    import os

    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        raise UserInputError("--ddp trains across the processes torchrun starts: torchrun --nproc-per-node N "
                             "-m coa_hybrid.cli train ... --ddp")
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group("gloo")
    return torch.distributed.get_rank()


def train(cfg: TrainConfig) -> dict:
    """Train one stage (`cfg.stage`) and save the checkpoint at each validation; a summary. With
    `cfg.ddp`, one of the processes of a torchrun job (models.optimization: each takes a share of
    every batch, the gradients averaged); process 0 writes the checkpoint."""
    rank = _join_processes() if cfg.ddp else 0
    try:
        return _train(cfg, rank)
    finally:
        if cfg.ddp:
            torch.distributed.destroy_process_group()


def _train(cfg: TrainConfig, rank: int) -> dict:
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    if not cfg.resume and out.exists() and any(out.iterdir()):
        raise UserInputError(f"{out} already holds a checkpoint; pass --resume to continue it, or another --out")
    if cfg.resume and not (out / "config.json").is_file():
        raise UserInputError(f"--resume: there is no checkpoint to resume in {out}; train without --resume to start one")
    stage = {"full": _full_stage, "head": _head_stage, "distill": _distill_stage}.get(cfg.stage, _window_stage)(cfg)
    run = stage.run
    loop = LoopConfig(steps=cfg.steps, batch_size=cfg.batch_size, lr=cfg.lr, warmup=cfg.warmup,
                      ema_decay=cfg.ema_decay, val_every=cfg.val_every, val_batches=cfg.val_batches, seed=cfg.seed,
                      quiet=cfg.quiet, desc=f"train {cfg.variant} ({cfg.stage})")

    def save(ema: CoAPolicy, opt: torch.optim.Optimizer, policy: CoAPolicy, step: int, log: list) -> None:
        save_checkpoint(out, ema, optimizer=opt, train_model=policy, extra={
            "step": step, "log": log, "train_config": json.loads(json.dumps(asdict(cfg), default=str)),
            **stage.extra, "data": [str(p) for p in cfg.data], "processes": world()[1]})
        if stage.decoding is not None:
            save_decoding(out, stage.decoding)

    last, wall = fit(run, loop, save)
    if run.step0 >= cfg.steps:
        raise UserInputError(f"{out} is already trained to step {run.step0} >= --steps {cfg.steps}")
    log = run.log
    return {"out": str(out), "steps": cfg.steps, "train": last, "val_total": log[-1]["val_total"] if log else None,
            "wall_time_s": round(wall, 1), "train_demos": stage.train_demos, "val_demos": stage.val_demos, "unit": stage.unit,
            "rank": rank}
