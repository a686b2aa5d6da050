"""`coa-hybrid train`'s settings: the run's, and each stage's own options (docs/cli.md)."""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

from coa_hybrid.constants import DEFAULT_DISTILL_STEPS, TRAIN_STAGES, WINDOW_DRAWS
from coa_hybrid.errors import ConfigError
from models.config import ACTION_SPACES, HEAD_STATE_DIMS, VARIANTS

#: the state features of a new action head (`--head-features`, models.config.HEAD_STATE_DIMS)
DEFAULT_HEAD_FEATURES = 1


@dataclass(frozen=True)
class HeadOptions:
    """`--stage head`: symmetric_grasp: the head reads the finger pads unordered; predicted_chain:
    the share of steps (0-1) conditioned on the init's predicted chain, not the label;
    head_features: the head's state features (None: the init's for a head-stage init, else
    DEFAULT_HEAD_FEATURES); action_space: what it predicts (None: the init's, else "joints")."""

    symmetric_grasp: bool = False
    predicted_chain: float = 0.0
    head_features: int | None = None
    action_space: str | None = None

    def __post_init__(self) -> None:
        if self.head_features is not None and self.head_features not in HEAD_STATE_DIMS:
            raise ConfigError(f"unknown head feature set {self.head_features}; valid: "
                              f"{', '.join(map(str, sorted(HEAD_STATE_DIMS)))}")
        if self.action_space is not None and self.action_space not in ACTION_SPACES:
            raise ConfigError(f"unknown action space {self.action_space!r}; valid: {', '.join(ACTION_SPACES)}")
        if not 0.0 <= self.predicted_chain <= 1.0:
            raise ConfigError(f"--predicted-chain must be in [0, 1], got {self.predicted_chain}")


@dataclass(frozen=True)
class SelectOptions:
    """`--stage select`: the selection reads the finger widths directly (`select_fingers`), or
    predicts whole patterns (`select_patterns`); from an init without them they start neutral."""

    select_fingers: bool = False
    select_patterns: bool = False


@dataclass(frozen=True)
class WindowOptions:
    """`--stage select` and `chain`: how the training windows are drawn (WINDOW_DRAWS)."""

    draws: str = "balanced"

    def __post_init__(self) -> None:
        if self.draws not in WINDOW_DRAWS:
            raise ConfigError(f"unknown draws {self.draws!r}; valid: {', '.join(WINDOW_DRAWS)}")


@dataclass(frozen=True)
class DistillOptions:
    """`--stage distill`: distill_steps, the DDIM steps the distilled head samples in (it becomes the
    checkpoint's `inference_steps`); teacher_steps, those of the init it learns from (None: the
    init's decoding's `ddim_steps`, else its own `inference_steps`); rollouts: the conditions come from
    the init's own learned-mode decisions on this many episodes of the data's task
    (`training.rollouts`, `rollout_workers` at once, `rollout_time` [s] each, None: the task's)
    instead of the demos' chains (0)."""

    distill_steps: int = DEFAULT_DISTILL_STEPS
    teacher_steps: int | None = None
    rollouts: int = 0
    rollout_workers: int = 1
    rollout_time: float | None = None

    def __post_init__(self) -> None:
        if self.distill_steps < 1 or (self.teacher_steps is not None and self.teacher_steps < 1):
            raise ConfigError(f"--distill-steps and --teacher-steps must be >= 1 DDIM step, got {self.distill_steps} and "
                              f"{self.teacher_steps}")
        if self.rollout_time is not None and not self.rollout_time > 0:
            raise ConfigError(f"--rollout-time must be > 0 s, got {self.rollout_time}")
        if self.rollouts < 0 or self.rollout_workers < 1:
            raise ConfigError(f"--rollouts must be >= 0 episodes and --rollout-workers >= 1, got {self.rollouts} and "
                              f"{self.rollout_workers}")


#: each stage-only option group, the stages it is for
STAGE_OPTIONS = {"head": ("head",), "select": ("select",), "windows": ("select", "chain"), "distill": ("distill",)}


@dataclass(frozen=True)
class TrainConfig:
    """data: one dataset or several (their demos pooled); init_from: the checkpoint a head, select
    or chain stage starts from; ema_decay: of the shipped average (0: the raw weights); warmup:
    linear learning-rate steps before the cosine decay; dropout: in the Transformer layers (a new
    run only)."""

    data: tuple[Path, ...]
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
    ema_decay: float = 0.999
    warmup: int = 200
    dropout: float = 0.0
    stage: str = "full"
    init_from: Path | None = None
    head: HeadOptions = HeadOptions()
    select: SelectOptions = SelectOptions()
    windows: WindowOptions = WindowOptions()
    distill: DistillOptions = DistillOptions()
    ddp: bool = False  # one process of a torchrun job: a share of every batch, gradients averaged

    def __post_init__(self) -> None:
        object.__setattr__(self, "data", (Path(self.data),) if isinstance(self.data, (str, Path))
                           else tuple(Path(p) for p in self.data))
        if self.stage not in TRAIN_STAGES:
            raise ConfigError(f"unknown stage {self.stage!r}; valid stages: {', '.join(TRAIN_STAGES)}")
        if self.init_from is not None:
            object.__setattr__(self, "init_from", Path(self.init_from))
        if self.stage != "full" and self.init_from is None and not self.resume:
            raise ConfigError(f"--stage {self.stage} needs --init-from CHECKPOINT (a policy trained with "
                              "`coa-hybrid train`)")
        if self.stage == "full" and self.init_from is not None:
            raise ConfigError("--init-from is for --stage head, select, chain or distill; --stage full trains from "
                              "scratch")
        for group, stages in STAGE_OPTIONS.items():
            options = getattr(self, group)
            given = [f.name for f in fields(options) if getattr(options, f.name) != f.default]
            if given and self.stage not in stages:
                raise ConfigError(f"--{given[0].replace('_', '-')} is for --stage {' or '.join(stages)}")
        if self.variant not in VARIANTS:
            raise ConfigError(f"unknown variant {self.variant!r}; valid variants: {', '.join(VARIANTS)}")
        for name in ("steps", "batch_size", "val_every", "val_batches", "n_obs", "horizon"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.dropout < 1:
            raise ConfigError(f"--dropout must be in [0, 1), got {self.dropout}")
        if not 0 <= self.ema_decay < 1 or self.warmup < 0:
            raise ConfigError("--ema-decay must be in [0, 1) and the warmup >= 0 steps")
        if not 0 < self.lr < 1 or not 0 <= self.val_fraction < 1:
            raise ConfigError("--lr must be in (0, 1) and the validation fraction in [0, 1)")
