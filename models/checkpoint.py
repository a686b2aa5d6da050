"""Checkpoints: weights as safetensors (the optimizer state in a second safetensors file, for
resuming), the config (vocabulary included) and training state as JSON. Never a pickle.
Loading checks the files and says what is wrong in one line."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from models.config import PolicyConfig
from models.policy import CoAPolicy

WEIGHTS, OPTIMIZER, CONFIG, STATE = "model.safetensors", "optimizer.safetensors", "config.json", "train_state.json"


class CheckpointError(ValueError):
    """A checkpoint folder that is missing, incomplete or does not match its config."""


def save_checkpoint(folder: Path, policy: CoAPolicy, *, extra: dict | None = None,
                    optimizer: torch.optim.Optimizer | None = None, train_model: CoAPolicy | None = None) -> Path:
    """Write weights, config and (optionally) optimizer state + training info atomically-ish
    (each file via a temporary name). `policy` is what ships (the EMA weights when training
    keeps an average); `train_model`, the raw weights being optimized, goes with the optimizer
    state so that training resumes exactly."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous().clone() for k, v in policy.state_dict().items()}
    tmp = folder / (WEIGHTS + ".tmp")
    save_file(tensors, str(tmp))
    tmp.replace(folder / WEIGHTS)
    if optimizer is not None:  # a separate file: the weights alone are what a release ships
        opt = {f"__optim__.{pid}.{k}": v.detach().contiguous().clone()
               for pid, group in optimizer.state_dict()["state"].items() for k, v in group.items() if torch.is_tensor(v)}
        if train_model is not None:
            opt.update({f"__train__.{k}": v.detach().contiguous().clone() for k, v in train_model.state_dict().items()})
        tmp = folder / (OPTIMIZER + ".tmp")
        save_file(opt, str(tmp))
        tmp.replace(folder / OPTIMIZER)
    (folder / (CONFIG + ".tmp")).write_text(policy.cfg.to_json())
    (folder / (CONFIG + ".tmp")).replace(folder / CONFIG)
    if extra is not None:
        (folder / (STATE + ".tmp")).write_text(json.dumps(extra, indent=2))
        (folder / (STATE + ".tmp")).replace(folder / STATE)
    return folder


def file_sha256(path: Path) -> str:
    """The SHA-256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def weights_sha256(folder: Path) -> str:
    """The SHA-256 of a checkpoint's weights file (what reports and derived checkpoints cite)."""
    return file_sha256(Path(folder) / WEIGHTS)


def restore_optimizer(optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor]) -> None:
    """Load optimizer tensors saved by `save_checkpoint` back into `optimizer`."""
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, v in tensors.items():
        if not key.startswith("__optim__."):
            continue
        _, pid, name = key.split(".", 2)
        state.setdefault(int(pid), {})[name] = v
    sd = optimizer.state_dict()
    optimizer.load_state_dict({"state": state, "param_groups": sd["param_groups"]})


def load_checkpoint(folder: Path) -> tuple[CoAPolicy, dict, dict[str, torch.Tensor]]:
    """(policy in eval mode, training state dict ({} if none), optimizer tensors (and the raw
    training weights under `__train__.`, when the weights file holds an average))."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CheckpointError(f"no checkpoint folder at {folder}")
    for name in (WEIGHTS, CONFIG):
        if not (folder / name).is_file():
            raise CheckpointError(f"{folder} is not a checkpoint: {name} is missing")
    try:
        cfg = PolicyConfig.from_json((folder / CONFIG).read_text())
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{folder / CONFIG} is not a valid policy config: {exc}") from None
    try:
        tensors = load_file(str(folder / WEIGHTS))
    except (SafetensorError, OSError, RuntimeError) as exc:
        raise CheckpointError(f"{folder / WEIGHTS} is not a readable safetensors file: {exc}") from None
    if (folder / OPTIMIZER).is_file():
        try:
            tensors.update(load_file(str(folder / OPTIMIZER)))
        except (SafetensorError, OSError, RuntimeError) as exc:
            raise CheckpointError(f"{folder / OPTIMIZER} is not a readable safetensors file: {exc}") from None
    optim = {k: v for k, v in tensors.items() if k.startswith(("__optim__.", "__train__."))}
    weights = {k: v for k, v in tensors.items() if not k.startswith(("__optim__.", "__train__."))}
    try:
        policy = CoAPolicy(cfg)
        missing, unexpected = policy.load_state_dict(weights, strict=False)
    except (RuntimeError, ValueError, TypeError, AssertionError) as exc:  # shapes the config does not give
        detail = " ".join(str(exc).split())[:200]
        raise CheckpointError(f"{folder} does not match its config ({CONFIG}): {detail}") from None
    if missing or unexpected:
        raise CheckpointError(f"{folder} does not match its config: missing {sorted(missing)[:3]}, "
                              f"unexpected {sorted(unexpected)[:3]}")
    try:
        state = json.loads((folder / STATE).read_text()) if (folder / STATE).is_file() else {}
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{folder / STATE} is not readable JSON: {exc}") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{folder / STATE} is not a JSON object")
    return policy.eval(), state, optim
