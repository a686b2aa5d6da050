"""The policy's configuration: one typed dataclass, validated (after lerobot's configs)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

#: Ablation variants of the paper: full CoA (text + visual affordance), the plain diffusion
#: policy baseline ("dp": no affordances), text affordance only, visual affordance only.
VARIANTS = ("coa", "dp", "text", "visual")
AFFORDANCE_KINDS = ("object", "grasp", "spatial", "movement")
#: What conditions the action head besides the chain: "scene", the backbone's features of the
#: images, proprioception and instruction; "chain", the robot's state and the chain only (its
#: grasp and placement points also lifted to 3D relative to the TCP), so the head cannot lean on
#: image features it memorized (trained by `coa-hybrid train --stage head`).
HEAD_CONDITIONS = ("scene", "chain")
#: The head's state features in "chain" mode (computed by the caller, not by the model), by
#: feature set (`PolicyConfig.head_features`). 1: joints + fingers standardized (9), TCP position
#: and x, y axes (9), lifted grasp and placement points relative to the TCP (6). 2 adds the grasp
#: offset at centimetre scale (3), the turn from the gripper's closing axis to the grasp's finger
#: axis as a doubled angle (2) and which of grasp and placement the chain holds (2). 3 adds the
#: wrist's turn to the planner's branch of that grasp as an angle (2). Each set extends the last.
HEAD_STATE_DIMS = {1: 24, 2: 31, 3: 33}
#: What the action head's actions are, and their size: "joints", joint targets relative to the
#: joints at the decision step + gripper (8); "tcp", TCP targets anchored on the chain's lifted
#: grasp or placement + gripper (7; coa_hybrid.policy.action_space), for a "chain" head only.
ACTION_SPACES = {"joints": 8, "tcp": 7}
#: where the two finger widths sit in the proprioception (after the 7 joints)
FINGERS = slice(7, 9)


@dataclass(frozen=True)
class PolicyConfig:
    """Shapes: images (n_cameras, 3, image_size, image_size) per observation step; proprio
    (proprio_dim,); actions (horizon, action_dim). Chain geometry: n_grasp, n_spatial,
    n_movement points, coordinates normalized to [0, 1] of the label camera's image.

    variant: one of VARIANTS; dynamic_selection: predict which affordances matter and drop the
    others (off: every affordance is always used); head_condition: one of HEAD_CONDITIONS."""

    variant: str = "coa"
    dynamic_selection: bool = True
    n_cameras: int = 2
    image_size: int = 64
    patch_size: int = 8
    n_obs: int = 2
    proprio_dim: int = 16
    action_dim: int = 8
    horizon: int = 8
    d_model: int = 96
    n_heads: int = 4
    n_layers: int = 3
    overlay_layers: int = 2
    fusion_layers: int = 2
    max_text_len: int = 16
    vocab: tuple[str, ...] = field(default=("<pad>", "<unk>"))
    n_grasp: int = 3
    n_spatial: int = 3
    n_movement: int = 8
    diffusion_steps: int = 100
    inference_steps: int = 10
    unet_channels: tuple[int, ...] = (64, 128)
    dropout: float = 0.0
    # the chain head's locator: a conv stem over the label camera's current frame at this size
    locator_size: int = 128
    locator_channels: tuple[int, ...] = (16, 32)
    locator_window: int = 2  # cells each side of the most likely one that a point averages over (0: all)
    # the grasp points' most likely cell is sought within this many cells of the object box
    # centre's (0: anywhere): the grasp on the object the chain names (models.locator)
    grasp_anchor_radius: int = 0
    label_camera_index: int = 0  # which of the cameras the chain's pixels refer to
    head_condition: str = "scene"
    # the action head reads the grasp's two finger pads (points 1 and 2) in one image order, not
    # as labelled: the Panda's gripper is the same turned half a turn, so the pads' order is no
    # information, and a chain that predicts them swapped would turn the wrist half a turn
    symmetric_grasp: bool = False
    # which head state features a "chain" head reads (HEAD_STATE_DIMS); 1 for checkpoints saved
    # before feature set 2 existed
    head_features: int = 1
    # what the action head predicts (ACTION_SPACES); action_dim must be its size
    action_space: str = "joints"
    # dynamic selection reads the current finger widths (the last observation step's proprio 7-8,
    # standardized) directly, beside the backbone's context: the paper's selection from
    # proprioception, without the fingers' two numbers diluted among the scene's tokens
    select_fingers: bool = False
    # dynamic selection predicts one of the 16 patterns of selected affordances (a softmax over
    # whole patterns, SELECT_PATTERNS) rather than four independent bits: the labels use a few
    # patterns, and independent bits combine freely into rare ones (an object without its grasp)
    select_patterns: bool = False

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size ({self.image_size}) must be a multiple of patch_size ({self.patch_size})")
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")
        if not 1 <= self.inference_steps <= self.diffusion_steps:
            raise ValueError("need 1 <= inference_steps <= diffusion_steps")
        for name in ("n_cameras", "n_obs", "horizon", "n_layers", "n_grasp", "n_spatial", "n_movement"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.label_camera_index < self.n_cameras:
            raise ValueError(f"label_camera_index must be in [0, {self.n_cameras - 1}], got {self.label_camera_index}")
        if self.locator_size % 4 or len(self.locator_channels) != 2 or any(c % 8 for c in self.locator_channels):
            raise ValueError("locator_size must be a multiple of 4 and locator_channels two multiples of 8")
        if self.locator_window < 0 or self.grasp_anchor_radius < 0:
            raise ValueError(f"locator_window and grasp_anchor_radius must be >= 0, got {self.locator_window} and "
                             f"{self.grasp_anchor_radius}")
        if self.head_condition not in HEAD_CONDITIONS:
            raise ValueError(f"head_condition must be one of {HEAD_CONDITIONS}, got {self.head_condition!r}")
        if self.head_condition == "chain" and self.variant == "dp":
            raise ValueError("head_condition 'chain' needs affordances; the dp variant has none")
        if self.symmetric_grasp and self.n_grasp != 3:
            raise ValueError(f"symmetric_grasp needs the grasp as TCP + two finger pads (n_grasp 3), got {self.n_grasp}")
        if self.head_features not in HEAD_STATE_DIMS:
            raise ValueError(f"head_features must be one of {sorted(HEAD_STATE_DIMS)}, got {self.head_features}")
        if self.action_space not in ACTION_SPACES:
            raise ValueError(f"action_space must be one of {sorted(ACTION_SPACES)}, got {self.action_space!r}")
        if self.action_dim != ACTION_SPACES[self.action_space]:
            raise ValueError(f"action_space {self.action_space!r} has actions of {ACTION_SPACES[self.action_space]}, "
                             f"got action_dim {self.action_dim}")
        if self.action_space == "tcp" and self.head_condition != "chain":
            raise ValueError("action_space 'tcp' is anchored on the lifted chain: it needs head_condition 'chain'")
        if self.select_fingers and (self.variant == "dp" or self.proprio_dim < FINGERS.stop):
            raise ValueError("select_fingers needs a selection (a variant with affordances) and the fingers in the "
                             f"proprioception (proprio_dim >= {FINGERS.stop})")
        if self.select_patterns and self.variant == "dp":
            raise ValueError("select_patterns needs a selection (a variant with affordances)")
        if self.n_movement < 2:
            raise ValueError("n_movement must be >= 2")
        object.__setattr__(self, "vocab", tuple(self.vocab))
        object.__setattr__(self, "unet_channels", tuple(self.unet_channels))
        object.__setattr__(self, "locator_channels", tuple(self.locator_channels))

    @property
    def head_state_dim(self) -> int:
        return HEAD_STATE_DIMS[self.head_features]

    @property
    def uses_text(self) -> bool:
        return self.variant in ("coa", "text")

    @property
    def uses_visual(self) -> bool:
        return self.variant in ("coa", "visual")

    @property
    def uses_affordances(self) -> bool:
        return self.variant != "dp"

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)

    @classmethod
    def from_json(cls, text: str) -> "PolicyConfig":
        d = json.loads(text)
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown config keys {sorted(unknown)}")
        return cls(**d)
