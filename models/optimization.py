"""The optimisation loop: AdamW with linear warmup and cosine decay, gradient clipping, and an
exponential moving average of the weights (what ships), validated and saved periodically.

Batches are drawn statelessly: the indices of step k come from a generator seeded with
(seed, k), so a resumed run continues with exactly the batches it would have seen.

Under torch.distributed (DDP over gloo, `torchrun`), every process draws the same indices, takes
its contiguous share of the batch (rows r*B/W .. (r+1)*B/W), draws that share's diffusion noise
from the whole batch's draws, and the gradients are averaged over the processes before the
update: the same step as one process on the whole batch, up to float rounding (and except loss
terms that average over the labels present, which each process averages over its own share).
Process 0 validates, saves and shows the progress bar.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from models.checkpoint import restore_optimizer
from models.policy import CoAPolicy

#: the validation draws' seed is the run's seed plus this
VALIDATION_SEED_OFFSET = 991
#: step k's dropout masks and diffusion noise are seeded with seed * this + k
STEP_SEED_STRIDE = 1_000_003
WEIGHT_DECAY = 1e-4
GRAD_CLIP = 1.0

Batch = dict
#: (model, batch, generator) -> {"total": loss, ...}
Loss = Callable[[CoAPolicy, Batch, torch.Generator], dict[str, torch.Tensor]]


@dataclass
class TrainingRun:
    """What the loop optimises: `policy` (its parameters that require grad), the average that ships
    (`ema`, None for a new run) and the optimizer's saved state (`optim`) when resumed from step
    `step0` with its `log`; batches by index from the training (`n_train`) and validation
    (`n_val`) items; the loss."""

    policy: CoAPolicy
    ema: CoAPolicy | None
    optim: dict
    step0: int
    log: list
    n_train: int
    n_val: int
    train_batch: Callable[[np.ndarray], Batch]
    val_batch: Callable[[np.ndarray], Batch] | None
    loss: Loss


@dataclass(frozen=True)
class LoopConfig:
    """steps: the last step; lr: peak learning rate after `warmup` linear steps, then cosine to 0;
    ema_decay: of the shipped average (0: the raw weights); validation every `val_every` steps on
    `val_batches` batches; desc: the progress bar's label."""

    steps: int
    batch_size: int
    lr: float
    warmup: int
    ema_decay: float
    val_every: int
    val_batches: int
    seed: int
    quiet: bool = False
    desc: str = "train"


def world() -> tuple[int, int]:
    """(this process's rank, the number of processes) of torch.distributed, or (0, 1)."""
    d = torch.distributed
    if d.is_available() and d.is_initialized():
        return d.get_rank(), d.get_world_size()
    return 0, 1


def _mean_over_processes(tensors: list[torch.Tensor], n: int) -> None:
    """Average tensors in place over the processes (one all-reduce of them flattened)."""
    if not tensors:
        return
    flat = torch.cat([t.reshape(-1) for t in tensors])
    torch.distributed.all_reduce(flat)
    flat /= n
    i = 0
    for t in tensors:
        t.copy_(flat[i:i + t.numel()].view_as(t))
        i += t.numel()


def lr_at(step: int, cfg: LoopConfig) -> float:
    """The learning rate of a step: linear warmup, then cosine decay to 0 at `steps`."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))))


def _validate(run: TrainingRun, ema: CoAPolicy, cfg: LoopConfig) -> dict[str, float] | None:
    """Each loss term on the validation items, on the weights that ship (the average)."""
    if run.val_batch is None:
        return None
    g = torch.Generator().manual_seed(cfg.seed + VALIDATION_SEED_OFFSET)
    rng = np.random.default_rng(cfg.seed + VALIDATION_SEED_OFFSET)
    with torch.no_grad():
        losses = [run.loss(ema, run.val_batch(rng.integers(0, run.n_val, cfg.batch_size)), g)
                  for _ in range(cfg.val_batches)]
    return {k: float(np.mean([float(x[k]) for x in losses])) for k in losses[0]}


def _average(ema: CoAPolicy, policy: CoAPolicy, frozen: set[str], decay: float) -> None:
    with torch.no_grad():
        for name, pe, pt in zip(ema.state_dict(), ema.state_dict().values(), policy.state_dict().values()):
            if name in frozen:
                continue
            if pe.dtype.is_floating_point:
                pe.mul_(decay).add_(pt.detach(), alpha=1.0 - decay)
            else:
                pe.copy_(pt)


def fit(run: TrainingRun, cfg: LoopConfig,
        save: Callable[[CoAPolicy, torch.optim.Optimizer, CoAPolicy, int, list], None]) -> tuple[dict, float]:
    """Optimise from `run.step0` to `cfg.steps`; at each validation `save(ema, optimizer, policy,
    step, log)`. Returns the last step's losses and the wall time [s]."""
    policy, log = run.policy, run.log
    rank, n = world()
    if cfg.batch_size % n:
        raise ValueError(f"a batch of {cfg.batch_size} does not split over {n} processes")
    share = cfg.batch_size // n
    policy.train()
    ema = run.ema if run.ema is not None else copy.deepcopy(policy)
    ema.eval()
    for p in ema.parameters():
        p.requires_grad_(False)
    trainable = [p for p in policy.parameters() if p.requires_grad]
    frozen = {n for n, p in policy.named_parameters() if not p.requires_grad}  # the average keeps them exactly
    opt = torch.optim.AdamW(trainable, lr=cfg.lr, weight_decay=WEIGHT_DECAY)
    if run.optim:
        restore_optimizer(opt, run.optim)
    bar = tqdm(range(run.step0, cfg.steps), initial=run.step0, total=cfg.steps, desc=cfg.desc,
               disable=cfg.quiet or rank > 0, dynamic_ncols=True)
    t0, last = time.perf_counter(), {}
    for step in bar:
        rng = np.random.default_rng([cfg.seed, step])
        idx = rng.integers(0, run.n_train, cfg.batch_size)
        batch = run.train_batch(idx[rank * share:(rank + 1) * share])
        if n > 1:
            batch["rows"] = (rank * share, (rank + 1) * share, cfg.batch_size)
        torch.manual_seed(cfg.seed * STEP_SEED_STRIDE + step)  # dropout masks: a resumed run draws the same ones
        losses = run.loss(policy, batch, torch.Generator().manual_seed(cfg.seed * STEP_SEED_STRIDE + step))
        opt.zero_grad()
        losses["total"].backward()
        if n > 1:
            for p in trainable:
                if p.grad is None:
                    p.grad = torch.zeros_like(p)
            _mean_over_processes([p.grad for p in trainable], n)
        torch.nn.utils.clip_grad_norm_(trainable, GRAD_CLIP)
        for group in opt.param_groups:
            group["lr"] = lr_at(step, cfg)
        opt.step()
        _average(ema, policy, frozen, min(cfg.ema_decay, (1.0 + step) / (10.0 + step)))
        values = [v.detach().clone().reshape(1) for v in losses.values()]
        if n > 1:
            _mean_over_processes(values, n)
        last = {k: float(v) for k, v in zip(losses, values)}
        if rank == 0 and ((step + 1) % cfg.val_every == 0 or step + 1 == cfg.steps):
            val = _validate(run, ema, cfg)
            entry = {"step": step + 1, "train": last, "val": val, "val_total": val["total"] if val else None}
            log.append(entry)
            save(ema, opt, policy, step + 1, log)
            bar.set_postfix(loss=f"{last['total']:.3f}", val=f"{entry['val_total']:.3f}" if entry["val_total"] else "-")
    bar.close()
    if n > 1:
        torch.distributed.barrier()  # process 0's last save is done before any process returns
    return last, time.perf_counter() - t0
