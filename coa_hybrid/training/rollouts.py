"""The head conditions a policy meets in closed loop: its learned-mode decisions on episodes of a
task, each decision's condition (`CoAPolicy.recorded_conditions`), for `train --stage distill
--rollouts N` (a student learns its teacher where the teacher acts, not only on the demos'
chains). The episodes are the learned mode's own (`evaluation.runner.run_episode`), on seeds
ROLLOUT_SEED, ROLLOUT_SEED + 1, ...: the same seeds give the same conditions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from coa_hybrid.evaluation.backends import imap_unordered
from coa_hybrid.evaluation.runner import RunConfig, release_worker, run_episode, worker_context, worker_policy
from coa_hybrid.policy.loading import load_policy

#: the first rollout's seed (apart from the seeds the project evaluates and collects on)
ROLLOUT_SEED = 700_000


def _conditions_job(job: tuple[RunConfig, int, int]) -> tuple[int, np.ndarray]:
    cfg, i, seed = job
    ctx = worker_context(cfg.task, cfg.obstacles, cfg.variant)
    loaded = worker_policy(("learned", cfg.checkpoint), lambda: load_policy(cfg.checkpoint))
    loaded.policy.recorded_conditions = []
    try:
        run_episode(ctx["env"], seed, cfg, panda=ctx["panda"], sha=ctx["sha"], env_info=ctx["info"], policy=loaded)
        return i, torch.cat(loaded.policy.recorded_conditions).numpy()
    finally:
        loaded.policy.recorded_conditions = None


def rollout_conditions(checkpoint: Path, task: str, obstacles: bool, variant: str, episodes: int,
                       workers: int = 1, quiet: bool = False, time_limit: float | None = None) -> list[np.ndarray]:
    """Per episode i (seed ROLLOUT_SEED + i), the (decisions, C) conditions `checkpoint`'s head was
    given in the learned mode, with the checkpoint's decoding, in `time_limit` [s] (None: the
    task's own)."""
    cfg = RunConfig(task=task, obstacles=obstacles, variant=variant, mode="learned", checkpoint=Path(checkpoint),
                    episodes=episodes, seed=ROLLOUT_SEED, quiet=True, workers=workers, time_limit=time_limit)
    out: list[np.ndarray | None] = [None] * episodes
    jobs = [(cfg, i, ROLLOUT_SEED + i) for i in range(episodes)]
    try:
        for i, conds in tqdm(imap_unordered(_conditions_job, jobs, workers=workers), total=episodes,
                             desc="rollout conditions", disable=quiet, dynamic_ncols=True):
            out[i] = conds
    finally:
        release_worker()
    return out
