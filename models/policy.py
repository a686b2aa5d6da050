"""The Chain-of-Affordance policy (CoA-VLA at a size that trains on a CPU).

    images (B, n_obs, n_cam, 3, S, S), proprio (B, n_obs, P), instruction tokens (B, L)
      -> backbone: ViT patch tokens + instruction tokens + one proprio token + a chain token,
         a Transformer over all of them
      -> chain head (structured): selection logits from the chain token (4 independent bits, or
         with `select_patterns` one of the 16 patterns of bits), then the geometry
         of each affordance (object box, grasp / spatial points, movement polyline) in [0, 1]:
         every point located by attention soft-argmax over the label frame (models.locator),
         the box's size and which placement points exist by MLPs
      -> co-injection: text-affordance tokens (the chain embedding and each selected affordance
         through MLPs) + visual-affordance patch tokens (the chain drawn on the frame, encoded by
         a second ViT), fused by two Transformer blocks
      -> FiLM-conditioned diffusion head -> action chunk (B, H, A) in [-1, 1]

With `head_condition="chain"` the head does not see the backbone's scene features: the fusion's
first token is the robot's state (joints, fingers, TCP pose and the chain's grasp and placement
points lifted to 3D relative to the TCP, `head_state` (B, cfg.head_state_dim), computed by the
caller) in place of the scene vector, and the chain-embedding token is left out. The backbone
and chain head are then trained first and frozen (`head_loss` trains the rest).

Structured heads rather than autoregressive text: coordinates are always well formed and one
forward pass predicts the whole chain (fast on a CPU); the text form is produced from them by
the serializer, and the parser still guards every text that comes from elsewhere.
Drawing the predicted chain needs the overlay renderer, which lives outside this package: the
caller passes `draw(chain) -> (B, 3, S, S)`.
"""

from __future__ import annotations

from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from typing import Callable, Iterator

import torch
from torch import nn

from models.config import FINGERS, PolicyConfig
from models.diffusion import DiffusionHead
from models.locator import PointLocator
from models.vit import PatchEncoder

SELECT_OBJECT, SELECT_GRASP, SELECT_SPATIAL, SELECT_MOVEMENT = range(4)
#: weight of the locator's cross-entropy (the cell of each point) in the chain loss
LOCATE_WEIGHT = 0.1  # (models.losses)
#: the modules (and parameter) that condition and run the action head
HEAD_PARTS = ("head", "text_tokens", "kind_emb", "overlay_vision", "fusion", "state_encoder")
#: dynamic selection's patterns (`PolicyConfig.select_patterns`): row p selects affordance k
#: (object, grasp, spatial, movement) where bit 3 - k of p is set, so 15 selects all, 3 spatial
#: and movement (holding), 1 movement alone
_PATTERN_BITS = 2 ** torch.arange(3, -1, -1)  # affordance k's bit in a pattern's index: 8, 4, 2, 1
SELECT_PATTERNS = (torch.arange(16).unsqueeze(1) & _PATTERN_BITS) > 0


def pattern_index(select: torch.Tensor) -> torch.Tensor:
    """(B, 4) bool selection -> (B,) its row in SELECT_PATTERNS."""
    return (select.long() * _PATTERN_BITS).sum(1)


@dataclass
class Context:
    """What the backbone saw: `vector` (B, 2d), the chain token and the pooled scene; and, for
    the chain head's locator, the label camera's current frame and its patch tokens."""

    vector: torch.Tensor
    label_frame: torch.Tensor
    label_tokens: torch.Tensor
    fingers: torch.Tensor | None = None  # (B, 2) the last step's standardized finger widths


@dataclass
class ChainTensors:
    """A chain as tensors: select (B, 4) bool; box (B, 4); grasp (B, k_g, 2); spatial (B, k_s, 2);
    movement (B, m, 2), all in [0, 1] of the label camera's image; valid masks where known."""

    select: torch.Tensor
    box: torch.Tensor
    grasp: torch.Tensor
    spatial: torch.Tensor
    movement: torch.Tensor
    spatial_valid: torch.Tensor | None = None
    select_logits: torch.Tensor | None = None
    embedding: torch.Tensor | None = None
    point_logits: torch.Tensor | None = None  # (B, n_points, cells): the locator's, for its loss
    spatial_logits: torch.Tensor | None = None  # (B, k_s): which placement points exist, for its loss

    def finite(self) -> bool:
        """Whether the box and every point are numbers (no NaN, no infinity)."""
        return all(bool(torch.isfinite(t).all()) for t in (self.box, self.grasp, self.spatial, self.movement))


def unordered_pads(grasp: torch.Tensor) -> torch.Tensor:
    """(B, 3, 2) TCP + two finger pads -> the same with the pads in one image order (the one
    further left first; the upper one first where they are level): the same for a grasp and
    its half-turn, which the gripper cannot tell apart."""
    d = grasp[:, 2] - grasp[:, 1]
    swap = ((d[:, 0] < 0) | ((d[:, 0] == 0) & (d[:, 1] < 0))).view(-1, 1, 1)
    return torch.where(swap, grasp[:, [0, 2, 1]], grasp)


@contextmanager
def standard_attention() -> Iterator[None]:
    """torch's attention without its fused inference path ("fast path"): on CPU that path's masked
    softmax takes 2 ms a layer over the backbone's 274 tokens, the standard path's 0.1 ms (the
    same function; 1e-6 apart)."""
    before = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        yield
    finally:
        torch.backends.mha.set_fastpath_enabled(before)


def _mlp(d_in: int, d_out: int, d_hidden: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))


class CoAPolicy(nn.Module):
    #: `predict` on the compiled U-Net and torch's standard attention path; False: torch's modules
    #: and its fused attention path (the reference `benchmarks/bench_policy.py` times it against)
    compiled_inference = True
    #: a list: `predict` appends each head condition (B, C) to it (the conditions a policy meets in
    #: closed loop, which `train --stage distill --rollouts` trains a student on); None: nothing kept
    recorded_conditions: list | None = None

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.vision = PatchEncoder(cfg.image_size, cfg.patch_size, d, 1, cfg.n_heads, cfg.dropout)
        self.camera_emb = nn.Parameter(torch.zeros(cfg.n_obs, cfg.n_cameras, 1, d))
        self.word_emb = nn.Embedding(len(cfg.vocab), d, padding_idx=0)
        self.word_pos = nn.Parameter(torch.zeros(1, cfg.max_text_len, d))
        self.proprio = _mlp(cfg.n_obs * cfg.proprio_dim, d, d)
        self.chain_query = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        layer = nn.TransformerEncoderLayer(d, cfg.n_heads, 4 * d, cfg.dropout, batch_first=True, norm_first=True)
        self.backbone = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        k_g, k_s, m = cfg.n_grasp, cfg.n_spatial, cfg.n_movement
        self.geometry_sizes = (4, 2 * k_g, 2 * k_s, 2 * m)
        if cfg.uses_affordances:
            self.select_head = _mlp(2 * d + (2 if cfg.select_fingers else 0),
                                    len(SELECT_PATTERNS) if cfg.select_patterns else 4, d)
            # points: the box centre, the grasp points, the placement points, the movement polyline
            self.locator = PointLocator(cfg.locator_size, cfg.locator_channels, d, 2 * d, 1 + k_g + k_s + m,
                                        cfg.locator_window, anchored=tuple(range(1, 1 + k_g)),
                                        anchor_radius=cfg.grasp_anchor_radius)
            self.shape_head = _mlp(2 * d, 2 + k_s, d)  # the box's size; which placement points exist
            self.chain_embed = _mlp(2 * d, d, d)
        if cfg.uses_text:
            # one token for the chain embedding, one per affordance (suppressed when not selected)
            self.text_tokens = nn.ModuleList([_mlp(d, d, d)] + [_mlp(n, d, d) for n in self.geometry_sizes])
            self.kind_emb = nn.Parameter(torch.zeros(1, 5, d))
        if cfg.uses_visual:
            self.overlay_vision = PatchEncoder(cfg.image_size, cfg.patch_size, d, cfg.overlay_layers, cfg.n_heads,
                                               cfg.dropout)
        if cfg.head_condition == "chain":
            self.state_encoder = nn.Sequential(nn.Linear(cfg.head_state_dim, d), nn.GELU(), nn.Linear(d, d), nn.GELU(),
                                               nn.Linear(d, d))
        if cfg.uses_affordances:
            fuse = nn.TransformerEncoderLayer(d, cfg.n_heads, 4 * d, cfg.dropout, batch_first=True, norm_first=True)
            self.fusion = nn.TransformerEncoder(fuse, cfg.fusion_layers, enable_nested_tensor=False)
        cond_dim = 2 * d if cfg.uses_affordances else d
        self.head = DiffusionHead(cfg.action_dim, cfg.horizon, cond_dim, cfg.diffusion_steps, cfg.inference_steps,
                                  cfg.unet_channels)

    # ---- stage 1: context and chain ------------------------------------------------------------
    def encode(self, images: torch.Tensor, proprio: torch.Tensor, words: torch.Tensor, words_pad: torch.Tensor
               ) -> Context:
        """(B, n_obs, n_cam, 3, S, S), (B, n_obs, P), (B, L), (B, L) -> the context: the chain
        token and the pooled scene (B, 2d), with the label frame and its tokens."""
        b, n_obs, n_cam = images.shape[:3]
        patches = self.vision(images.flatten(0, 2))  # (B*n_obs*n_cam, N, d)
        patches = patches.view(b, n_obs, n_cam, -1, patches.shape[-1]) + self.camera_emb
        patches = patches.flatten(1, 3)
        w = self.word_emb(words) + self.word_pos[:, : words.shape[1]]
        p = self.proprio(proprio.flatten(1)).unsqueeze(1)
        q = self.chain_query.expand(b, -1, -1)
        x = torch.cat([q, p, w, patches], dim=1)
        pad = torch.cat([torch.zeros(b, 2, dtype=torch.bool), words_pad,
                         torch.zeros(b, patches.shape[1], dtype=torch.bool)], dim=1)
        h = self.norm(self.backbone(x, src_key_padding_mask=pad))
        n = patches.shape[1] // (n_obs * n_cam)
        first = 2 + w.shape[1] + ((n_obs - 1) * n_cam + self.cfg.label_camera_index) * n
        return Context(torch.cat([h[:, 0], h[:, 1:].mean(1)], dim=1), images[:, -1, self.cfg.label_camera_index],
                       h[:, first: first + n], proprio[:, -1, FINGERS])

    def select_logits(self, context: Context) -> torch.Tensor:
        """Dynamic selection's logits from the context (and, with `select_fingers`, the fingers):
        (B, 4), one per affordance, or with `select_patterns` (B, 16), one per SELECT_PATTERNS row."""
        v = context.vector
        if self.cfg.select_fingers:
            v = torch.cat([v, context.fingers], dim=1)
        return self.select_head(v)

    def selection(self, logits: torch.Tensor) -> torch.Tensor:
        """`select_logits` -> (B, 4) bool: the bits with positive logits, or the most likely pattern."""
        if self.cfg.select_patterns:
            return SELECT_PATTERNS[logits.argmax(1)]
        return logits > 0

    def predict_chain(self, context: Context, track: tuple[torch.Tensor, int] | None = None) -> ChainTensors:
        """Selection first (dynamic affordance selection), then the geometry of the affordances.
        `track` = (points (B, 1 + n_grasp, 2), radius [cells]): the box centre and grasp points are
        located within `radius` locator cells of those (`tracked_points` of the previous chain)."""
        cfg = self.cfg
        v = context.vector
        logits = self.select_logits(context)
        if cfg.dynamic_selection:
            select = self.selection(logits)
        else:
            select = torch.ones(logits.shape[0], 4, dtype=torch.bool)
        points, point_logits = self.locator(context.label_frame, context.label_tokens, v, track)
        shape = self.shape_head(v)
        half = 0.5 * torch.sigmoid(shape[:, :2])
        centre = points[:, 0]
        box = torch.cat([(centre - half).clamp(0.0, 1.0), (centre + half).clamp(0.0, 1.0)], dim=1)
        k_g, k_s = cfg.n_grasp, cfg.n_spatial
        return ChainTensors(select, box, points[:, 1: 1 + k_g], points[:, 1 + k_g: 1 + k_g + k_s],
                            points[:, 1 + k_g + k_s:], shape[:, 2:] > 0, logits, self.chain_embed(v), point_logits,
                            shape[:, 2:])

    # ---- stage 2: co-injection and actions -------------------------------------------------------
    def condition(self, context: Context | None, chain: ChainTensors | None, overlay: torch.Tensor | None,
                  head_state: torch.Tensor | None = None) -> torch.Tensor:
        """The diffusion head's condition: the context (or, with head_condition "chain", the robot's
        state `head_state`), fused with the chain's text tokens and the overlay's patch tokens
        (when the variant uses them)."""
        cfg = self.cfg
        if not cfg.uses_affordances:
            return context.vector[:, cfg.d_model:]
        if cfg.head_condition == "chain":
            if head_state is None:
                raise ValueError("head_condition 'chain' needs head_state (B, cfg.head_state_dim)")
            first = self.state_encoder(head_state)
        else:
            first = context.vector[:, : cfg.d_model]
        b = first.shape[0]
        tokens, pad = [first.unsqueeze(1)], [torch.zeros(b, 1, dtype=torch.bool)]
        if cfg.uses_text:
            select = chain.select if cfg.dynamic_selection else torch.ones_like(chain.select)
            grasp = unordered_pads(chain.grasp) if cfg.symmetric_grasp else chain.grasp
            parts = [chain.box, grasp.flatten(1), chain.spatial.flatten(1), chain.movement.flatten(1)]
            # the chain-embedding token (index 0) comes from the backbone: only when the scene is used
            kinds = [k for k in range(5) if k or cfg.head_condition == "scene"]
            if b == 1 and not torch.is_grad_enabled():
                # one decision at inference: an unselected affordance is not computed at all
                # (dynamic selection's saving); the same result as masking it out below
                keep = [k for k in kinds if k == 0 or bool(select[0, k - 1])]
                t = [self.text_tokens[k](chain.embedding if k == 0 else parts[k - 1]) for k in keep]
                if t:
                    tokens.append(torch.stack(t, 1) + self.kind_emb[:, keep])
                    pad.append(torch.zeros(1, len(keep), dtype=torch.bool))
            else:
                t = [self.text_tokens[0](chain.embedding)] if 0 in kinds else []
                for k, part in enumerate(parts):
                    t.append(self.text_tokens[k + 1](part) * select[:, k: k + 1])  # unselected: zero
                tokens.append(torch.stack(t, 1) + self.kind_emb[:, kinds])
                pad.append(torch.cat([torch.zeros(b, len(kinds) - 4, dtype=torch.bool), ~select], 1))  # not attended
        if cfg.uses_visual:
            if overlay is None:
                raise ValueError(f"variant {cfg.variant!r} needs the overlay image")
            tokens.append(self.overlay_vision(overlay))
            pad.append(torch.zeros(b, tokens[-1].shape[1], dtype=torch.bool))
        x = torch.cat(tokens, 1)
        fused = self.fusion(x, src_key_padding_mask=torch.cat(pad, 1))
        own = first if cfg.head_condition == "chain" else context.vector[:, cfg.d_model:]
        return torch.cat([own, fused[:, 0]], dim=1)

    # ---- training and inference -----------------------------------------------------------------
    def is_select_parameter(self, name: str) -> bool:
        """Whether a parameter (by its state-dict name) is dynamic selection's (what `select_loss` trains)."""
        return name.split(".")[0] == "select_head"

    def is_chain_parameter(self, name: str) -> bool:
        """Whether a parameter is the backbone's or the chain head's (what `chain_loss` trains):
        everything that neither conditions nor runs the action head."""
        return not self.is_head_parameter(name)

    def is_head_parameter(self, name: str) -> bool:
        """Whether a parameter (by its state-dict name) conditions or runs the action head (what
        `head_loss` trains); the others are the backbone's and the chain head's."""
        return name.split(".")[0] in HEAD_PARTS

    def widened_state(self, state_dict: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """`state_dict` of a policy whose input layers read fewer inputs than this one's, widened with
        zero weights for the added inputs, so the widened policy computes what the old one did until
        training gives them weight: a chain head's state encoder on a smaller head feature set (each
        set extends the one before, models.config.HEAD_STATE_DIMS), and a selection without
        `select_fingers` (the fingers come after the context). A selection of four bits becomes one
        over patterns (`select_patterns`) that scores each pattern by half the sum of its bits'
        signed logits: its softmax is the product of the bits' sigmoids, the same selection."""
        out = dict(state_dict)
        if self.cfg.uses_affordances and self.cfg.select_patterns and out["select_head.2.weight"].shape[0] == 4:
            signs = 2.0 * SELECT_PATTERNS.float() - 1.0  # (16, 4)
            for key in ("select_head.2.weight", "select_head.2.bias"):
                out[key] = 0.5 * signs.to(out[key].dtype) @ out[key]
        for key, module in (("state_encoder.0.weight", "state_encoder"), ("select_head.0.weight", "select_head")):
            if key not in out or not hasattr(self, module):
                continue
            w, n = out[key], getattr(self, module)[0].in_features
            if w.shape[1] > n:
                raise ValueError(f"{module} reads {w.shape[1]} inputs in the state given, {n} in this policy: "
                                 "it cannot narrow")
            out[key] = torch.cat([w, w.new_zeros(w.shape[0], n - w.shape[1])], dim=1)
        return out

    @staticmethod
    def tracked_points(chain: ChainTensors) -> torch.Tensor:
        """(B, 1 + n_grasp, 2) the points `predict_chain(track=...)` follows: the object box's centre,
        then the grasp points."""
        return torch.cat([(0.5 * (chain.box[:, :2] + chain.box[:, 2:])).unsqueeze(1), chain.grasp], 1)

    @torch.no_grad()
    def predict(self, batch: dict, draw: Callable[[ChainTensors], torch.Tensor] | None = None,
                generator: torch.Generator | None = None,
                refine: Callable[[ChainTensors], ChainTensors] | None = None,
                head_state: Callable[[ChainTensors], torch.Tensor] | None = None, samples: int = 1,
                track: tuple[torch.Tensor, int] | None = None, steps: int | None = None
                ) -> tuple[torch.Tensor, ChainTensors | None]:
        """Action chunks (B * samples, H, A) in [-1, 1] (`samples` consecutive rows per input, drawn
        in one batch) and the chain that conditioned them (None for the dp variant).
        `refine(chain)` replaces the predicted chain before it conditions the head (the
        verified chain); `draw(chain)` renders it onto the current frame for the visual branch;
        `head_state(chain)` gives the robot's state features for head_condition "chain"; `track`
        (see `predict_chain`) keeps the object and grasp near where they were; `steps`: DDIM steps
        (default the config's `inference_steps`). With `compiled_inference` (the default) the head's
        U-Net is the compiled one and attention takes torch's standard path (the faster here)."""
        with standard_attention() if self.compiled_inference else nullcontext():
            context = self.encode(batch["rgb"], batch["proprio"], batch["words"], batch["words_pad"])
            chain = self.predict_chain(context, track) if self.cfg.uses_affordances else None
            if chain is not None and refine is not None:
                chain = refine(chain)
            overlay = None
            if self.cfg.uses_visual:
                if draw is None:
                    raise ValueError(f"variant {self.cfg.variant!r} needs draw(chain) for its visual branch")
                overlay = draw(chain)
            state = None
            if self.cfg.head_condition == "chain":
                if head_state is None:
                    raise ValueError("head_condition 'chain' needs head_state(chain) for the action head")
                state = head_state(chain)
            cond = self.condition(context, chain, overlay, state)
            if self.recorded_conditions is not None:
                self.recorded_conditions.append(cond.detach().clone())
            return self.head.sample(cond.repeat_interleave(samples, dim=0), generator, steps,
                                    compiled=self.compiled_inference), chain
