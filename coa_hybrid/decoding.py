"""How a policy's action chunks become commands: how many actions a decision executes, and
how many chunks it draws to choose from (numpy only, so the command line can build it without
loading torch)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coa_hybrid.errors import UserInputError


@dataclass(frozen=True)
class Decoding:
    """How the agent turns the policy's chunks into commands.

    execute: actions of each chunk executed before the next decision (1..the horizon).
    samples: chunks drawn per decision (one batch through the diffusion head). With more than
    one, the agent keeps the chunk most coherent with what the previous chunk planned for the
    same steps (backward coherence, as in Bidirectional Decoding, Liu et al. 2024): the
    smallest squared distance, in normalized action units, over the steps the two share. At
    the first decision, or when the last chunk was not executed to the end (a verified
    rejection, a planner hand-over), it keeps the medoid of the samples (the one nearest the
    others): the dominant mode rather than an outlier."""

    execute: int = 4
    samples: int = 1

    def __post_init__(self) -> None:
        if self.execute < 1:
            raise UserInputError(f"--execute must be >= 1 action a decision, got {self.execute}")
        if self.samples < 1:
            raise UserInputError(f"--samples must be >= 1 chunk a decision, got {self.samples}")


def choose_chunk(candidates: np.ndarray, planned: np.ndarray | None) -> int:
    """Index of the chunk to execute among `candidates` (K, H, A), normalized: the one nearest
    `planned` (n, A), the previous chunk's unexecuted actions in the same units, over its first
    n steps; without `planned`, the medoid (the smallest sum of Euclidean distances to the
    others: robust to an outlier, where squared distances would pull towards the mean)."""
    if len(candidates) == 1:
        return 0
    if planned is not None and len(planned):
        n = min(len(planned), candidates.shape[1])
        cost = ((candidates[:, :n] - planned[None, :n]) ** 2).sum(axis=(1, 2))
    else:
        cost = np.sqrt(((candidates[:, None] - candidates[None]) ** 2).sum(axis=(2, 3))).sum(axis=1)
    return int(np.argmin(cost))
