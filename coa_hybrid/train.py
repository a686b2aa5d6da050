"""`coa-hybrid train`: fit the CoA policy (any ablation variant) on a demonstration dataset.

Batches are drawn statelessly: the indices of step k come from a generator seeded with
(seed, k), so a resumed run continues with exactly the batches it would have seen.
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from coa_hybrid.errors import UserInputError
from coa_hybrid.tasks import TASKS
from coa_hybrid.training_data import DemoWindows
from models.checkpoint import CheckpointError, load_checkpoint, restore_optimizer, save_checkpoint
from models.config import VARIANTS, PolicyConfig
from models.policy import CoAPolicy
from models.tokenizer import Tokenizer, build_vocab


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

    def __post_init__(self) -> None:
        object.__setattr__(self, "data", (Path(self.data),) if isinstance(self.data, (str, Path))
                           else tuple(Path(p) for p in self.data))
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


def train(cfg: TrainConfig) -> dict:
    torch.manual_seed(cfg.seed)
    probe = DemoWindows(cfg.data, n_obs=cfg.n_obs, horizon=cfg.horizon)
    # the last val_fraction of each file's demos validates, so every dataset is in both splits
    train_idx, val_idx, start = [], [], 0
    for n in probe.demos_per_file:
        k = int(round(cfg.val_fraction * n)) if n > 1 else 0
        train_idx += range(start, start + n - k)
        val_idx += range(start + n - k, start + n)
        start += n
    n_demos, n_val = start, len(val_idx)
    train_ds = DemoWindows(cfg.data, n_obs=cfg.n_obs, horizon=cfg.horizon, demos=train_idx)
    val_ds = DemoWindows(cfg.data, n_obs=cfg.n_obs, horizon=cfg.horizon, demos=val_idx) if n_val else None
    out = Path(cfg.out)
    label = next(iter(probe.label_camera.values()))  # the camera the chain's pixels refer to
    step0, log = 0, []
    if cfg.resume and (out / "config.json").exists():
        try:
            policy, state, optim = load_checkpoint(out)
        except CheckpointError as exc:
            raise UserInputError(str(exc)) from None
        ema = copy.deepcopy(policy)  # the weights file holds the average; the raw weights come back
        raw = {k[len("__train__."):]: v for k, v in optim.items() if k.startswith("__train__.")}
        if raw:
            policy.load_state_dict(raw)
        policy.train()
        step0, log = int(state.get("step", 0)), state.get("log", [])
    else:
        if out.exists() and any(out.iterdir()) and not cfg.resume:
            raise UserInputError(f"{out} already holds a checkpoint; pass --resume to continue it, or another --out")
        vocab = task_vocabulary(list(probe.instruction.values()))
        if label not in probe.cameras:
            raise UserInputError(f"the chain's camera {label!r} is not among the trained cameras {probe.cameras}")
        w, h = (int(v) for v in probe.image_wh)
        pcfg = PolicyConfig(variant=cfg.variant, dynamic_selection=cfg.dynamic_selection, n_obs=cfg.n_obs,
                            horizon=cfg.horizon, vocab=vocab, label_camera_index=probe.cameras.index(label),
                            locator_size=min(w, h) // 4 * 4, dropout=cfg.dropout)
        policy, optim = CoAPolicy(pcfg), {}
        ema = copy.deepcopy(policy)
    ema.eval()
    for p in ema.parameters():
        p.requires_grad_(False)
    tok = Tokenizer(policy.cfg.vocab, policy.cfg.max_text_len)
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=1e-4)
    if optim:
        restore_optimizer(opt, optim)

    def val_loss() -> dict[str, float] | None:
        """Each loss term on the validation demos, on the weights that ship (the average)."""
        if val_ds is None:
            return None
        g = torch.Generator().manual_seed(cfg.seed + 991)
        rng = np.random.default_rng(cfg.seed + 991)
        with torch.no_grad():
            losses = [ema.loss(_batch(val_ds, rng.integers(0, len(val_ds), cfg.batch_size), tok), g)
                      for _ in range(cfg.val_batches)]
        return {k: float(np.mean([float(x[k]) for x in losses])) for k in losses[0]}

    def lr_at(step: int) -> float:
        if step < cfg.warmup:
            return cfg.lr * (step + 1) / cfg.warmup
        return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))))

    bar = tqdm(range(step0, cfg.steps), initial=step0, total=cfg.steps, desc=f"train {cfg.variant}", disable=cfg.quiet,
               dynamic_ncols=True)
    t0, last = time.perf_counter(), {}
    for step in bar:
        rng = np.random.default_rng([cfg.seed, step])
        batch = _batch(train_ds, rng.integers(0, len(train_ds), cfg.batch_size), tok)
        torch.manual_seed(cfg.seed * 1_000_003 + step)  # dropout masks: a resumed run draws the same ones
        losses = policy.loss(batch, torch.Generator().manual_seed(cfg.seed * 1_000_003 + step))
        opt.zero_grad()
        losses["total"].backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        for group in opt.param_groups:
            group["lr"] = lr_at(step)
        opt.step()
        with torch.no_grad():
            decay = min(cfg.ema_decay, (1.0 + step) / (10.0 + step))
            for pe, pt in zip(ema.state_dict().values(), policy.state_dict().values()):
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
                "normalizer": train_ds.normalizer.to_json(), "cameras": list(train_ds.cameras),
                "label_camera": label, "image_wh": train_ds.image_wh.tolist(),
                "record_every": train_ds.record_every, "data": [str(p) for p in cfg.data]})
            bar.set_postfix(loss=f"{last['total']:.3f}", val=f"{entry['val_total']:.3f}" if entry["val_total"] else "-")
    bar.close()
    if step0 >= cfg.steps:
        raise UserInputError(f"{out} is already trained to step {step0} >= --steps {cfg.steps}")
    return {"out": str(out), "steps": cfg.steps, "train": last, "val_total": log[-1]["val_total"] if log else None,
            "wall_time_s": round(time.perf_counter() - t0, 1), "train_demos": n_demos - n_val, "val_demos": n_val}
