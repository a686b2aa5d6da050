"""`coa-hybrid train`: fit the CoA policy (any ablation variant) on a demonstration dataset.

Batches are drawn statelessly: the indices of step k come from a generator seeded with
(seed, k), so a resumed run continues with exactly the batches it would have seen.

Four stages. "full" trains every part of the policy from scratch on image windows. "head"
starts from a trained checkpoint (`init_from`), freezes its backbone and chain head, and trains
a new action head that does not see the scene (head_condition "chain": the robot's state, the
chain and its overlay, the chain's points lifted to 3D) on every step held in memory. Started
from a head-stage checkpoint of the same variant, it fine-tunes that head instead (a DAgger
round on aggregated data). "select" starts from any checkpoint with affordances and fine-tunes
dynamic affordance selection alone (the selection MLP on the frozen backbone's context) on
image windows: the states the first stage never saw (a hand closed on nothing, from DAgger
demos) without touching the chain's geometry or the action head. "chain" fine-tunes the
backbone and the whole chain head (selection and geometry) the same way, the action head kept:
the chain a head-stage policy reads, learned from the demos that head was trained on.
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from coa_hybrid.constants import GRASP_MIN_WIDTH, GRIPPER_WIDTH_MAX, TRAIN_STAGES, WINDOW_DRAWS
from coa_hybrid.errors import UserInputError
from coa_hybrid.tasks import TASKS
from coa_hybrid.data.windows import DemoWindows, HeadSamples, Normalizer
from models.checkpoint import (CheckpointError, load_checkpoint, restore_optimizer, save_checkpoint,
                               weights_sha256)
from models.config import ACTION_SPACES, HEAD_STATE_DIMS, VARIANTS, PolicyConfig
from models.policy import CoAPolicy
from models.tokenizer import Tokenizer, build_vocab

#: the state features of a new action head (`--head-features`, models.config.HEAD_STATE_DIMS)
DEFAULT_HEAD_FEATURES = 1


@dataclass(frozen=True)
class TrainConfig:
    data: tuple[Path, ...]  # one dataset or several (demos of all are pooled)
    out: Path
    variant: str = "coa"
    dynamic_selection: bool = True
    steps: int = 3000
    batch_size: int = 16
    lr: float = 3e-4
    val_every: int = 250
    val_batches: int = 4
    val_fraction: float = 0.1
    seed: int = 0
    n_obs: int = 2
    horizon: int = 8
    resume: bool = False
    quiet: bool = False
    ema_decay: float = 0.999  # weights that ship: an exponential moving average (0: the raw weights)
    warmup: int = 200  # steps of linear learning-rate warmup, then cosine decay to 0 at `steps`
    dropout: float = 0.0  # in the Transformer layers (of a new run; a resumed run keeps its own)
    stage: str = "full"  # one of TRAIN_STAGES
    init_from: Path | None = None  # the checkpoint whose backbone and chain head the head stage keeps
    symmetric_grasp: bool = False  # head stage: the head reads the finger pads unordered (PolicyConfig)
    predicted_chain: float = 0.0  # head stage: share of steps conditioned on the init's predicted chain
    # head stage: the head's state features (HEAD_STATE_DIMS); None: the init's for a fine-tune of a
    # head-stage checkpoint, else DEFAULT_HEAD_FEATURES
    head_features: int | None = None
    # head stage: what the new head's actions are (ACTION_SPACES); None: the init's for a fine-tune
    # of a head-stage checkpoint, else "joints"
    action_space: str | None = None
    # select stage: the selection reads the finger widths directly (PolicyConfig.select_fingers);
    # from an init without it, the fingers' inputs start at zero weight
    select_fingers: bool = False
    # select stage: the selection predicts whole patterns (PolicyConfig.select_patterns); from an
    # init with four bits, the patterns start as the bits' product (the same selection)
    select_patterns: bool = False
    # select and chain stages: how the training windows are drawn (WINDOW_DRAWS)
    draws: str = "balanced"

    def __post_init__(self) -> None:
        object.__setattr__(self, "data", (Path(self.data),) if isinstance(self.data, (str, Path))
                           else tuple(Path(p) for p in self.data))
        if self.stage not in TRAIN_STAGES:
            raise UserInputError(f"unknown stage {self.stage!r}; valid stages: {', '.join(TRAIN_STAGES)}")
        if self.init_from is not None:
            object.__setattr__(self, "init_from", Path(self.init_from))
        if self.stage != "full" and self.init_from is None and not self.resume:
            raise UserInputError(f"--stage {self.stage} needs --init-from CHECKPOINT (a policy trained with "
                                 "`coa-hybrid train`)")
        if self.stage == "full" and self.init_from is not None:
            raise UserInputError("--init-from is for --stage head, select or chain; --stage full trains from scratch")
        if self.symmetric_grasp and self.stage != "head":
            raise UserInputError("--symmetric-grasp is for --stage head (it changes what the action head reads)")
        if self.predicted_chain and self.stage != "head":
            raise UserInputError("--predicted-chain is for --stage head (it changes the chain the action head reads)")
        if self.head_features is not None and self.stage != "head":
            raise UserInputError("--head-features is for --stage head (it changes what the action head reads)")
        if self.head_features is not None and self.head_features not in HEAD_STATE_DIMS:
            raise UserInputError(f"unknown head feature set {self.head_features}; valid: "
                                 f"{', '.join(map(str, sorted(HEAD_STATE_DIMS)))}")
        if self.action_space is not None and self.stage != "head":
            raise UserInputError("--action-space is for --stage head (it changes what the action head predicts)")
        if self.action_space is not None and self.action_space not in ACTION_SPACES:
            raise UserInputError(f"unknown action space {self.action_space!r}; valid: {', '.join(ACTION_SPACES)}")
        if self.select_fingers and self.stage != "select":
            raise UserInputError("--select-fingers is for --stage select (it changes what dynamic selection reads)")
        if self.select_patterns and self.stage != "select":
            raise UserInputError("--select-patterns is for --stage select (it changes what dynamic selection predicts)")
        if self.draws not in WINDOW_DRAWS:
            raise UserInputError(f"unknown draws {self.draws!r}; valid: {', '.join(WINDOW_DRAWS)}")
        if self.draws != "balanced" and self.stage not in ("select", "chain"):
            raise UserInputError("--draws is for --stage select or chain (the stages that draw image windows)")
        if not 0.0 <= self.predicted_chain <= 1.0:
            raise UserInputError(f"--predicted-chain must be in [0, 1], got {self.predicted_chain}")
        if self.variant not in VARIANTS:
            raise UserInputError(f"unknown variant {self.variant!r}; valid variants: {', '.join(VARIANTS)}")
        for name in ("steps", "batch_size", "val_every", "val_batches", "n_obs", "horizon"):
            if getattr(self, name) < 1:
                raise UserInputError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.dropout < 1:
            raise UserInputError(f"--dropout must be in [0, 1), got {self.dropout}")
        if not 0 <= self.ema_decay < 1 or self.warmup < 0:
            raise UserInputError("--ema-decay must be in [0, 1) and the warmup >= 0 steps")
        if not 0 < self.lr < 1 or not 0 <= self.val_fraction < 1:
            raise UserInputError("--lr must be in (0, 1) and the validation fraction in [0, 1)")


def collate(items: list[dict], tokenizer: Tokenizer) -> dict:
    batch = {k: torch.stack([it[k] for it in items]) for k in items[0] if torch.is_tensor(items[0][k])}
    batch["words"], batch["words_pad"] = tokenizer.encode([it["instruction"] for it in items])
    batch["text"] = [it["text"] for it in items]
    return batch


def task_vocabulary(extra: list[str]) -> tuple[str, ...]:
    """Every word of every task's instructions (for generalisation to unseen phrasings of
    the same vocabulary) and of `extra`."""
    texts = list(extra)
    for cls in TASKS.values():
        task = cls(obstacles=True)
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
class _Run:
    """What the training loop needs from a stage: the model being optimized (and its state
    when resumed), batches by index, the loss, and what the checkpoint records."""

    policy: CoAPolicy
    optim: dict
    step0: int
    log: list
    n_train: int
    n_val: int
    train_batch: object  # (indices) -> batch
    val_batch: object | None
    loss: object  # (model, batch, generator) -> dict of losses
    extra: dict
    train_demos: int
    val_demos: int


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


def _full_stage(cfg: TrainConfig) -> tuple[_Run, CoAPolicy | None]:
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
        vocab = task_vocabulary(list(probe.instruction.values()))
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
    run = _Run(policy, optim, step0, log, len(train_ds), len(val_ds) if val_ds else 0,
               lambda idx: _batch(train_ds, idx, tok), (lambda idx: _batch(val_ds, idx, tok)) if val_ds else None,
               lambda model, batch, g: model.loss(batch, g), extra, len(train_idx), len(val_idx))
    return run, ema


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


def _head_stage(cfg: TrainConfig) -> tuple[_Run, CoAPolicy | None]:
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
        features = cfg.head_features or (base.cfg.head_features if is_head else DEFAULT_HEAD_FEATURES)
        space = cfg.action_space or (base.cfg.action_space if is_head else "joints")
        policy = CoAPolicy(replace(base.cfg, head_condition="chain", variant=cfg.variant,  # a new head, seeded
                                   dynamic_selection=cfg.dynamic_selection, symmetric_grasp=cfg.symmetric_grasp,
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
    train_idx, val_idx = _split(probe.demos_per_file, cfg.val_fraction)
    samples = HeadSamples(cfg.data, Normalizer.from_json(state["normalizer"]), horizon=policy.cfg.horizon,
                          stats_demos=train_idx, keep_action_range=warm or resumed, quiet=cfg.quiet,
                          overlay_size=policy.cfg.image_size if policy.cfg.uses_visual else None,
                          chain_policy=base if cfg.predicted_chain else None, predicted_fraction=cfg.predicted_chain,
                          cameras=tuple(state["cameras"]), seed=cfg.seed, head_features=policy.cfg.head_features,
                          action_space=policy.cfg.action_space)
    is_val = np.isin(samples.demo_index, val_idx)
    tr, va = np.flatnonzero(~is_val), np.flatnonzero(is_val)
    extra = {k: state[k] for k in ("cameras", "label_camera", "image_wh", "record_every")}
    extra.update(normalizer=samples.normalizer.to_json(), stage="head",
                 init_from=str(state["init_from"] if resumed else cfg.init_from),
                 init_sha256=init_sha256, head_warm_start=bool(state.get("head_warm_start") if resumed else warm),
                 predicted_chain_steps=int(samples.predicted.sum()))
    run = _Run(policy, optim, step0, log, len(tr), len(va), lambda idx: samples.batch(tr[idx]),
               (lambda idx: samples.batch(va[idx])) if len(va) else None,
               lambda model, batch, g: model.head_loss(batch, g), extra, len(train_idx), len(val_idx))
    return run, ema


def window_weights(groups: np.ndarray, draws: str) -> np.ndarray:
    """Each training window's draw weight from its selection-and-fingers group (-1: its label
    contradicts the fingers, weight 0): "balanced", 1/sqrt(the size of its group), so that the
    rare states (a hand shut on nothing) are seen; "uniform", 1 (WINDOW_DRAWS)."""
    counts = np.bincount(groups[groups >= 0], minlength=1)
    weight = 1.0 / np.sqrt(np.maximum(counts[np.maximum(groups, 0)], 1)) if draws == "balanced" else np.ones(len(groups))
    return np.where(groups >= 0, weight, 0.0)


def _window_stage(cfg: TrainConfig) -> tuple[_Run, CoAPolicy | None]:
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
    wider_cfg = replace(policy.cfg, select_fingers=policy.cfg.select_fingers or cfg.select_fingers,
                        select_patterns=policy.cfg.select_patterns or cfg.select_patterns)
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
    groups = train_ds.selection_groups(GRASP_MIN_WIDTH, 0.5 * GRIPPER_WIDTH_MAX)
    counts = np.bincount(groups[groups >= 0])
    cdf = np.cumsum(window_weights(groups, cfg.draws))
    cdf /= cdf[-1]

    def drawn(idx: np.ndarray) -> np.ndarray:
        return np.minimum(np.searchsorted(cdf, (np.asarray(idx) + 0.5) / len(train_ds)), len(train_ds) - 1)

    extra = {k: state[k] for k in ("normalizer", "cameras", "label_camera", "image_wh", "record_every")}
    extra.update(stage=cfg.stage, init_from=str(state["init_from"] if st.resumed else cfg.init_from),
                 init_sha256=st.init_sha256, selection_groups=int(len(counts)), draws=cfg.draws,
                 contradicting_windows=int((groups < 0).sum()))
    if not select and "head_warm_start" in state:  # what a head-stage checkpoint records of its head
        extra["head_warm_start"] = state["head_warm_start"]
    loss = (lambda model, batch, g: model.select_loss(batch)) if select else \
        (lambda model, batch, g: model.chain_loss(batch))
    run = _Run(policy, st.optim, step0, log, len(train_ds), len(val_ds) if val_ds else 0,
               lambda idx: _batch(train_ds, drawn(idx), tok),
               (lambda idx: _batch(val_ds, idx, tok)) if val_ds else None,
               loss, extra, len(train_idx), len(val_idx))
    return run, st.ema


def train(cfg: TrainConfig) -> dict:
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    if not cfg.resume and out.exists() and any(out.iterdir()):
        raise UserInputError(f"{out} already holds a checkpoint; pass --resume to continue it, or another --out")
    run, ema = {"full": _full_stage, "head": _head_stage}.get(cfg.stage, _window_stage)(cfg)
    policy, step0, log = run.policy, run.step0, run.log
    policy.train()
    if ema is None:
        ema = copy.deepcopy(policy)
    ema.eval()
    for p in ema.parameters():
        p.requires_grad_(False)
    trainable = [p for p in policy.parameters() if p.requires_grad]
    frozen = {n for n, p in policy.named_parameters() if not p.requires_grad}  # the average keeps them exactly
    opt = torch.optim.AdamW(trainable, lr=cfg.lr, weight_decay=1e-4)
    if run.optim:
        restore_optimizer(opt, run.optim)

    def val_loss() -> dict[str, float] | None:
        """Each loss term on the validation demos, on the weights that ship (the average)."""
        if run.val_batch is None:
            return None
        g = torch.Generator().manual_seed(cfg.seed + 991)
        rng = np.random.default_rng(cfg.seed + 991)
        with torch.no_grad():
            losses = [run.loss(ema, run.val_batch(rng.integers(0, run.n_val, cfg.batch_size)), g)
                      for _ in range(cfg.val_batches)]
        return {k: float(np.mean([float(x[k]) for x in losses])) for k in losses[0]}

    def lr_at(step: int) -> float:
        if step < cfg.warmup:
            return cfg.lr * (step + 1) / cfg.warmup
        return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))))

    bar = tqdm(range(step0, cfg.steps), initial=step0, total=cfg.steps, desc=f"train {cfg.variant} ({cfg.stage})",
               disable=cfg.quiet, dynamic_ncols=True)
    t0, last = time.perf_counter(), {}
    for step in bar:
        rng = np.random.default_rng([cfg.seed, step])
        batch = run.train_batch(rng.integers(0, run.n_train, cfg.batch_size))
        torch.manual_seed(cfg.seed * 1_000_003 + step)  # dropout masks: a resumed run draws the same ones
        losses = run.loss(policy, batch, torch.Generator().manual_seed(cfg.seed * 1_000_003 + step))
        opt.zero_grad()
        losses["total"].backward()
        torch.nn.utils.clip_grad_norm_(trainable, 1.0)
        for group in opt.param_groups:
            group["lr"] = lr_at(step)
        opt.step()
        with torch.no_grad():
            decay = min(cfg.ema_decay, (1.0 + step) / (10.0 + step))
            for name, pe, pt in zip(ema.state_dict(), ema.state_dict().values(), policy.state_dict().values()):
                if name in frozen:
                    continue
                if pe.dtype.is_floating_point:
                    pe.mul_(decay).add_(pt.detach(), alpha=1.0 - decay)
                else:
                    pe.copy_(pt)
        last = {k: float(v.detach()) for k, v in losses.items()}
        if (step + 1) % cfg.val_every == 0 or step + 1 == cfg.steps:
            val = val_loss()
            entry = {"step": step + 1, "train": last, "val": val, "val_total": val["total"] if val else None}
            log.append(entry)
            save_checkpoint(out, ema, optimizer=opt, train_model=policy, extra={
                "step": step + 1, "log": log, "train_config": json.loads(json.dumps(asdict(cfg), default=str)),
                **run.extra, "data": [str(p) for p in cfg.data]})
            bar.set_postfix(loss=f"{last['total']:.3f}", val=f"{entry['val_total']:.3f}" if entry["val_total"] else "-")
    bar.close()
    if step0 >= cfg.steps:
        raise UserInputError(f"{out} is already trained to step {step0} >= --steps {cfg.steps}")
    return {"out": str(out), "steps": cfg.steps, "train": last, "val_total": log[-1]["val_total"] if log else None,
            "wall_time_s": round(time.perf_counter() - t0, 1), "train_demos": run.train_demos,
            "val_demos": run.val_demos}
