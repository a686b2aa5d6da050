"""How a policy's action chunks become commands: how many actions a decision executes, and
how many chunks it draws to choose from (numpy only, so the command line can build it without
loading torch). A checkpoint folder may keep the decoding it is meant to be run with
(`DECODING_FILE`); `run`, `ablate` and `collect --dagger` use it unless the command line names one."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from coa_hybrid.errors import ConfigError, UserInputError
from coa_hybrid.report import write_text


#: the most chunks a decision may draw: each is one diffusion sample in one batch, so this bounds
#: the memory and the time of a decision (256 take about 2 s and 0.3 GB here)
MAX_SAMPLES = 256


@dataclass(frozen=True)
class Decoding:
    """How the agent turns the policy's chunks into commands.

    execute: actions of each chunk executed before the next decision (1..the horizon); samples:
    chunks drawn a decision in one batch, the one kept being the most coherent with what the last
    chunk planned for the same steps (backward coherence, Bidirectional Decoding, Liu et al. 2024),
    or the medoid at the first decision and after a rejection or hand-over; in_range: with
    samples > 1, choose only among chunks whose every joint target lies inside the joint range
    (and, for TCP actions, is reached by the IK), all of them when none is; track: locate the
    object and grasp within this many locator cells of the last decision's while the chain
    selects them (0: off); ddim_steps: DDIM steps a chunk (0: the checkpoint's own `inference_steps`)."""

    execute: int = 4
    samples: int = 1
    in_range: bool = False
    track: int = 0
    ddim_steps: int = 0

    def __post_init__(self) -> None:
        if self.execute < 1:
            raise ConfigError(f"--execute must be >= 1 action a decision, got {self.execute}")
        if not 1 <= self.samples <= MAX_SAMPLES:
            raise ConfigError(f"--samples must be 1..{MAX_SAMPLES} chunks a decision, got {self.samples}")
        if self.in_range and self.samples < 2:
            raise ConfigError("--in-range chooses among the chunks drawn: it needs --samples 2 or more")
        if self.track < 0:
            raise ConfigError(f"--track must be >= 0 locator cells (0: off), got {self.track}")
        if self.ddim_steps < 0:
            raise ConfigError(f"--ddim-steps must be >= 0 DDIM steps a chunk (0: the checkpoint's own), "
                              f"got {self.ddim_steps}")

    def to_json(self) -> dict:
        """The decoding as the reports and `DECODING_FILE` write it (in_range, track and ddim_steps only
        when on)."""
        return {"execute": self.execute, "samples": self.samples, **({"in_range": True} if self.in_range else {}),
                **({"track": self.track} if self.track else {}),
                **({"ddim_steps": self.ddim_steps} if self.ddim_steps else {})}


#: The optional file of a checkpoint folder that names the decoding it is run with by default
#: (`coa-hybrid checkpoint CK --samples K ...` writes it).
DECODING_FILE = "decoding.json"


def load_decoding(folder: Path) -> Decoding | None:
    """The decoding kept in checkpoint `folder` (`DECODING_FILE`), or None where it keeps none.
    A malformed file is a one-line error naming the valid keys."""
    path = Path(folder) / DECODING_FILE
    if not path.is_file():
        return None
    fields = {"execute": int, "samples": int, "in_range": bool, "track": int, "ddim_steps": int}
    valid = ("a JSON object of execute (int >= 1), samples (int >= 1), in_range (true/false), track (int >= 0) "
             "and ddim_steps (int >= 0)")
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserInputError(f"{path} is not readable JSON ({exc}); it must be {valid}") from None
    if not isinstance(doc, dict) or not set(doc) <= set(fields) or \
            any(type(v) is not fields[k] for k, v in doc.items()):
        raise UserInputError(f"{path} must be {valid}, got {json.dumps(doc)[:120]}")
    try:
        return Decoding(**doc)
    except ConfigError as exc:
        raise UserInputError(f"{path}: {exc}") from None


def save_decoding(folder: Path, decoding: Decoding) -> Path | None:
    """Keep `decoding` in checkpoint `folder` as the one it runs with; the default decoding removes
    the file (there is nothing to keep). Returns the file written, or None."""
    path = Path(folder) / DECODING_FILE
    if decoding == Decoding():
        path.unlink(missing_ok=True)
        return None
    write_text(path, json.dumps(decoding.to_json(), indent=2) + "\n")
    return path


def in_range_mask(chunks: np.ndarray, q_min: np.ndarray, q_max: np.ndarray) -> np.ndarray:
    """(K,) bool: which of the chunks (K, H, >= 7), absolute joint targets first, keep every
    target inside [q_min, q_max]."""
    q = chunks[..., :len(q_min)]
    return np.all((q >= q_min) & (q <= q_max), axis=(1, 2))


def choose_chunk(candidates: np.ndarray, planned: np.ndarray | None, allowed: np.ndarray | None = None) -> int:
    """Index of the chunk to execute among `candidates` (K, H, A), normalized: the one nearest
    `planned` (n, A), the previous chunk's unexecuted actions in the same units, over its first
    n steps; without `planned`, the medoid (the smallest sum of Euclidean distances to the
    others: robust to an outlier, where squared distances would pull towards the mean).
    `allowed` (K,) bool: only those are chosen from (all, if none is allowed)."""
    if allowed is not None and allowed.any() and not allowed.all():
        idx = np.flatnonzero(allowed)
        return int(idx[choose_chunk(candidates[idx], planned)])
    if len(candidates) == 1:
        return 0
    if planned is not None and len(planned):
        n = min(len(planned), candidates.shape[1])
        cost = ((candidates[:, :n] - planned[None, :n]) ** 2).sum(axis=(1, 2))
    else:
        cost = np.sqrt(((candidates[:, None] - candidates[None]) ** 2).sum(axis=(2, 3))).sum(axis=1)
    return int(np.argmin(cost))
