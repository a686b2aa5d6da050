"""A trained policy loaded from its checkpoint folder, ready to act (one-line errors for bad folders)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from coa_hybrid.errors import UserInputError
from coa_hybrid.policy.decoding import Decoding, load_decoding
from coa_hybrid.policy.features import Normalizer
from models.checkpoint import CheckpointError, load_checkpoint, weights_sha256
from models.policy import CoAPolicy
from models.tokenizer import Tokenizer


INFERENCE_THREADS = 1

#: Where the bundled checkpoint lives (the repository's checkpoints/ folder).
BUNDLED_CHECKPOINT = Path(__file__).resolve().parents[2] / "checkpoints" / "coa_cleantrash"

@dataclass
class LoadedPolicy:
    policy: CoAPolicy
    normalizer: Normalizer
    tokenizer: Tokenizer
    cameras: tuple[str, ...]
    label_camera: str
    image_wh: tuple[int, int]
    record_every: int
    path: Path
    sha256: str  # of the weights file, for the reports
    decoding: Decoding | None = None  # the one the checkpoint keeps (decoding.DECODING_FILE), if any

    @property
    def name(self) -> str:
        """The checkpoint as the reports name it: its path inside the checkout, else its folder's
        name (a report's bytes do not depend on where the project lives)."""
        root = BUNDLED_CHECKPOINT.parents[1]
        try:
            return self.path.resolve().relative_to(root).as_posix()
        except ValueError:
            return self.path.resolve().name

    def check_decoding(self, decoding: Decoding) -> None:
        """`check_decoding` for this policy."""
        check_decoding(self.policy.cfg, decoding, self.name)


def check_decoding(cfg, decoding: Decoding, name: str) -> None:
    """A one-line error for a decoding the policy of config `cfg` (models.config.PolicyConfig),
    named `name`, cannot run: a chunk executed past its end, more DDIM steps than its diffusion
    steps, tracking without the chain that selects the object."""
    if decoding.execute > cfg.horizon:
        raise UserInputError(f"--execute {decoding.execute} is more than the policy's chunk of {cfg.horizon} "
                             f"actions; valid: 1..{cfg.horizon}")
    if decoding.ddim_steps > cfg.diffusion_steps:
        raise UserInputError(f"--ddim-steps {decoding.ddim_steps} is more than the policy's {cfg.diffusion_steps} "
                             f"diffusion "
                             f"steps; valid: 0..{cfg.diffusion_steps} (0: its own {cfg.inference_steps})")
    if decoding.track and not (cfg.uses_affordances and cfg.dynamic_selection):
        raise UserInputError(f"--track follows the object while the chain selects it: it needs a policy with "
                             f"affordances and dynamic selection, not {name} (variant {cfg.variant}, "
                             f"selection {'on' if cfg.dynamic_selection else 'off'}); use --track 0")


def load_policy(path: Path) -> LoadedPolicy:
    """A checkpoint written by `coa-hybrid train`, ready to act; one-line errors for bad folders."""
    try:
        policy, state, _ = load_checkpoint(path)
    except CheckpointError as exc:
        raise UserInputError(str(exc)) from None
    if "normalizer" not in state:
        raise UserInputError(f"{path} has no normalization statistics (train_state.json); it was not written by "
                             "`coa-hybrid train`")
    # batch-1 inference is a stream of small ops: one thread is faster than two fighting over two
    # cores with the simulator (28 ms vs 600 ms a decision here while another process trains)
    torch.set_num_threads(INFERENCE_THREADS)
    try:
        normalizer = Normalizer.from_json(state["normalizer"])
    except (ValueError, KeyError) as exc:
        raise UserInputError(f"{path}: {exc}; retrain it with `coa-hybrid train`") from None
    return LoadedPolicy(policy.eval(), normalizer,
                        Tokenizer(policy.cfg.vocab, policy.cfg.max_text_len), tuple(state["cameras"]),
                        state["label_camera"], tuple(int(v) for v in state["image_wh"]), int(state["record_every"]),
                        Path(path), weights_sha256(Path(path)), load_decoding(Path(path)))


def describe_checkpoint(path: Path, state: dict) -> str:
    """`coa-hybrid checkpoint`'s line: the policy's variant, head, training and decoding."""
    lp = load_policy(path)
    cfg = lp.policy.cfg
    val = next((e["val_total"] for e in reversed(state.get("log", [])) if e.get("val_total") is not None), None)
    decoding = lp.decoding or Decoding()
    return (f"{path}: variant {cfg.variant}, selection {'on' if cfg.dynamic_selection else 'off'}, "
            f"head {cfg.head_condition}" + (f" (features {cfg.head_features}, {cfg.action_space} actions)"
                                              if cfg.head_condition == "chain" else "")
            + (", selection reads the fingers" if cfg.select_fingers else "")
            + (", selection over patterns" if cfg.select_patterns else "")
            + f", stage {state.get('stage', 'full')}, {state.get('step', 0)} steps, validation loss "
            f"{'n/a' if val is None else f'{val:.4f}'}, weights sha256 {lp.sha256[:12]}; decoding: execute "
            f"{decoding.execute}, samples {decoding.samples}, in range {'on' if decoding.in_range else 'off'}, track "
            f"{decoding.track or 'off'}, DDIM steps {decoding.ddim_steps or cfg.inference_steps} "
            f"({'kept in the checkpoint' if lp.decoding is not None else 'the default'})")
