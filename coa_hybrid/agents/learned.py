"""The learned path (`--mode learned`): a trained CoA policy in closed loop, its chain and its
actions used as they are (the verified mode checks them).

At the policy rate (every `record_every` control steps, 10 Hz) the agent renders the cameras it
was trained on, predicts the affordance chain and action chunks, draws the chain on the current
frame for the visual branch, and executes the first `execute` actions of the chunk it chooses
(`Decoding`), each reached linearly over one policy period. A head that does not see the scene
also gets the robot's state and the chain lifted by the label camera's depth.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from functools import partial
from typing import Any, Callable, NamedTuple

import numpy as np
import torch

from coa_hybrid.affordances.overlay import draw_chain
from coa_hybrid.affordances.tensors import chain_to_pixels, pixels_to_chain
from coa_hybrid.affordances.text import serialize
from coa_hybrid.affordances.types import AffordanceChain
from coa_hybrid.agents.base import Actuator, DecisionLog, EpisodeEnd, decision_loop
from coa_hybrid.agents.planner.execution import PlanStats
from coa_hybrid.constants import gripper_command
from coa_hybrid.errors import UnsafeCommandError, UserInputError
from coa_hybrid.policy import action_space
from coa_hybrid.policy.decoding import Decoding, choose_chunk, in_range_mask
from coa_hybrid.policy.features import chain_anchor, head_state_features
from coa_hybrid.policy.loading import LoadedPolicy
from coa_hybrid.report import Check, FailureCategory, SafetyReport
from coa_hybrid.sim.cell import Cell
from coa_hybrid.sim.rendering import Later
from models.policy import ChainTensors
from planners.path import interpolate_chunk
from robots.limits import FRANKA_LIMITS


class Decision(NamedTuple):
    """What a decision gives: the actions to execute (execute, 8) in robot units, the chain that
    conditioned them and the chain the policy predicted (label-camera pixels; the same unless
    refined; None for a policy without a chain)."""

    actions: np.ndarray
    chain: AffordanceChain | None
    predicted: AffordanceChain | None


@dataclass
class _Decision:
    """One decision's inputs and what the policy's callbacks saw: the label camera's frame and
    depth (a frame in flight, `Cell.render_later`'s, until a head reads it; None: rendered then),
    the joints q (7,), the chain as predicted (before `refine`), and the TCP action space's anchor
    (2,)."""

    frame: np.ndarray
    q: np.ndarray
    depth: np.ndarray | Later | None
    refine: Callable[[AffordanceChain], AffordanceChain] | None
    predicted: list[AffordanceChain] = field(default_factory=list)
    anchor: np.ndarray | None = None


class PolicyAgent:
    """A policy deciding in closed loop; as the learned mode's agent, `run` sends its chunks as they are."""

    #: the cameras' frames of a decision rasterized side by side, and the label camera's depth while
    #: the policy computes (`Cell.render_later`); False: one after the other, each when read (the
    #: same images; `benchmarks/bench_policy.py` measures both)
    render_ahead: bool = True

    def __init__(self, cell: Cell, report: SafetyReport, loaded: LoadedPolicy, *, instruction: str, label: str,
                 time_limit: float, decoding: Decoding = Decoding(), actuator: Actuator | None = None,
                 log: DecisionLog | None = None):
        """label: the word the chain names its object by; time_limit: the episode's [s]."""
        if tuple(cell.image_wh) != tuple(loaded.image_wh):
            raise UserInputError(f"the policy was trained on {loaded.image_wh} images, the environment renders "
                                 f"{cell.image_wh[0]}x{cell.image_wh[1]}")
        loaded.check_decoding(decoding)
        self.cell, self.report, self.lp = cell, report, loaded
        self.decoding = decoding
        # the previous chunk's unexecuted actions (absolute) and the time they start at, for
        # Decoding.samples > 1
        self._planned: tuple[float, np.ndarray] | None = None
        # Decoding.track: the previous chain's object and grasp points (model units), while it selected them
        self._tracked: torch.Tensor | None = None
        self.time_limit = time_limit
        self.instruction = instruction
        self.actuator = actuator or Actuator(cell)
        self.log = log or DecisionLog(report)
        self.generator = torch.Generator().manual_seed(cell.seed)
        self.history: deque = deque(maxlen=loaded.policy.cfg.n_obs)
        self.label = label
        self.out_of_range = 0  # with Decoding.in_range: chunks drawn with a target past the joint range
        self.predictions = 0  # decide() calls, and those whose chunks or chain held a non-finite number
        self.nonfinite = 0
        # what an episode observer may draw: the latest chain (label-camera pixels)
        self.last_chain: AffordanceChain | None = None
        self.last_learned_chain: AffordanceChain | None = None
        self.chain_width = loaded.image_wh[0]
        self.preview_tcp, self.preview_points = None, {}
        self.stats = PlanStats()  # it plans nothing
        self.interventions: dict[str, int] = {}
        self.intervention_total = 0

    def _observe(self) -> np.ndarray:
        if self.render_ahead:
            later = [self.cell.render_later(c, rgb=True) for c in self.lp.cameras]
            frames = [f.result().rgb for f in later]
        else:
            frames = [self.cell.render(c, rgb=True).rgb for c in self.lp.cameras]
        self.history.append((np.stack(frames), self.cell.proprio().astype(np.float32)))
        while len(self.history) < self.history.maxlen:
            self.history.appendleft(self.history[0])
        return frames[self.lp.cameras.index(self.lp.label_camera)] if self.lp.label_camera in self.lp.cameras else \
            self.cell.render(self.lp.label_camera).rgb

    def _batch(self) -> dict[str, Any]:
        rgb = np.stack([h[0] for h in self.history])  # (n_obs, n_cam, H, W, 3)
        proprio = np.stack([h[1] for h in self.history])
        words, pad = self.lp.tokenizer.encode([self.instruction])
        return {
            "rgb": torch.from_numpy(rgb).permute(0, 1, 4, 2, 3).float().unsqueeze(0) / 255.0,
            "proprio": torch.from_numpy(self.lp.normalizer.normalize_proprio(proprio)).unsqueeze(0),
            "words": words, "words_pad": pad,
        }

    def _pixels(self, chain: ChainTensors) -> AffordanceChain:
        return chain_to_pixels(chain, 0, self.lp.image_wh, self.lp.label_camera, self.label)

    def _refine(self, d: _Decision, chain: ChainTensors) -> ChainTensors:
        c = self._pixels(chain)
        d.predicted.append(c)
        return pixels_to_chain(d.refine(c), chain, self.lp.image_wh)

    def _draw(self, d: _Decision, chain: ChainTensors) -> torch.Tensor:
        img = draw_chain(d.frame.copy(), self._pixels(chain))
        return torch.from_numpy(img).permute(2, 0, 1).float().unsqueeze(0) / 255.0

    def _head_state(self, d: _Decision, chain: ChainTensors) -> torch.Tensor:
        """The robot's state and the chain lifted by the label camera's depth (a head that does not
        see the scene); for TCP actions, also the chain's anchor."""
        cam = self.lp.label_camera
        if isinstance(d.depth, Later):
            d.depth = d.depth.result().depth
        depth = d.depth if d.depth is not None else self.cell.render(cam, rgb=False, depth=True).depth
        pixels = self._pixels(chain)
        f = head_state_features(self.history[-1][1], self.lp.normalizer, pixels, self.cell.camera(cam), depth,
                                self.lp.policy.cfg.head_features)
        if self.lp.policy.cfg.action_space == "tcp":
            d.anchor = chain_anchor(pixels, self.cell.camera(cam), depth, action_space.tcp_poses(d.q)[0][0])
        return torch.from_numpy(f).unsqueeze(0)

    def _absolute(self, d: _Decision, a: np.ndarray) -> tuple[np.ndarray, bool]:
        """A normalized chunk (H, A) as absolute joint targets + gripper (H, 8), and whether the IK
        reached every target (TCP actions; joint actions always do)."""
        norm = self.lp.normalizer
        if self.lp.policy.cfg.action_space == "tcp":
            targets, reached = action_space.decode(norm.unnormalize_actions(a), d.q, d.anchor, rest=action_space.REST)
            return targets, bool(reached.all())
        return norm.to_absolute(a, d.q), True

    def _normalized(self, d: _Decision, targets: np.ndarray) -> np.ndarray:
        norm = self.lp.normalizer
        if self.lp.policy.cfg.action_space == "tcp":
            return norm.normalize_actions(action_space.encode_targets(targets, d.q, d.anchor))
        return norm.to_relative(targets, d.q)

    def _choose(self, d: _Decision, chunks: np.ndarray) -> np.ndarray:
        """The chunk (H, 8) to execute among the samples (K, H, A), in robot units (`Decoding`)."""
        planned = None
        if self._planned is not None and abs(self._planned[0] - self.cell.t) < 1e-6:
            planned = self._normalized(d, self._planned[1])
        allowed = absolute = None
        if self.decoding.in_range:
            decoded = [self._absolute(d, a) for a in chunks]
            absolute = np.stack([a for a, _ in decoded])
            allowed = in_range_mask(absolute, FRANKA_LIMITS.q_min, FRANKA_LIMITS.q_max) & \
                np.array([reached for _, reached in decoded])
            self.out_of_range += int((~allowed).sum())
        k = choose_chunk(chunks, planned, allowed)
        return absolute[k] if absolute is not None else self._absolute(d, chunks[k])[0]

    def decide(self, refine: Callable[[AffordanceChain], AffordanceChain] | None = None,
               depth: np.ndarray | None = None) -> Decision:
        """One decision; `refine` replaces the predicted chain before it conditions the head, and
        `depth` (H, W) [m] is the label camera's depth now, if the caller has rendered it already."""
        frame = self._observe()
        if depth is None and self.render_ahead and self.lp.policy.cfg.head_condition == "chain":
            depth = self.cell.render_later(self.lp.label_camera, rgb=False, depth=True)
        batch = self._batch()
        d = _Decision(frame, self.history[-1][1][:7].astype(float), depth, refine)
        actions, chain = self.lp.policy.predict(batch, draw=partial(self._draw, d), generator=self.generator,
                                                refine=partial(self._refine, d) if refine is not None else None,
                                                head_state=partial(self._head_state, d), samples=self.decoding.samples,
                                                track=(self._tracked, self.decoding.track)
                                                if self._tracked is not None else None,
                                                steps=self.decoding.ddim_steps or None)
        if self.decoding.track and chain is not None:
            keep = bool(chain.select[0, 0]) and bool(chain.select[0, 1])  # object and grasp selected
            self._tracked = self.lp.policy.tracked_points(chain).detach() if keep else None
        self.predictions += 1
        if not (np.isfinite(actions.numpy()).all() and (chain is None or chain.finite())):
            self.nonfinite += 1
        used = self._pixels(chain) if chain is not None else None
        acts = self._choose(d, actions.numpy())
        period = self.lp.record_every * self.cell.control_dt
        n = self.decoding.execute
        self._planned = (self.cell.t + n * period, acts[n:]) if n < len(acts) else None
        return Decision(acts[:n], used, d.predicted[0] if d.predicted else used)

    # ---- the learned mode ----------------------------------------------------------------------
    def run(self) -> FailureCategory | None:
        """Decide and send until the task succeeds, the time is up, or a command is refused."""
        return decision_loop(self.cell, self.time_limit, self._step)

    def _step(self) -> EpisodeEnd | None:
        cell = self.cell
        acts, chain, _ = self.decide()
        self.last_chain = chain
        entry = self.log.add({
            "step": self.log.decisions, "t": round(cell.t, 4),
            "predicted": serialize(chain) if chain is not None else None,
            "select": list(chain.select_mask) if chain is not None else None,
            "verdict": "used as predicted (learned mode: not verified)",
        })
        self.log.decisions += 1
        try:
            self.send_chunk(acts)
        except UnsafeCommandError as exc:
            entry["rejected_command"] = str(exc)
            return EpisodeEnd(FailureCategory.UNSAFE_COMMAND)
        return None

    def chunk_motion(self, acts: np.ndarray) -> np.ndarray:
        """The joint commands (k * record_every, 7) that `send_chunk` sends."""
        return interpolate_chunk(self.cell.commanded_q, acts, self.lp.record_every)

    def send_chunk(self, acts: np.ndarray) -> None:
        """Send the actions (k, 8) as they are; the environment refuses (UnsafeCommandError) a
        command outside the joint range."""
        n = self.lp.record_every
        for i, q in enumerate(self.chunk_motion(acts)):
            self.actuator.send(q, gripper_command(acts[i // n][7]))

    def finish(self, report: SafetyReport) -> None:
        """The checkpoint's check (each decision was logged as it was made)."""
        report.add(self.checkpoint_check())

    def checkpoint_check(self) -> Check:
        """The checkpoint that decided, and whether its outputs were numbers: it fails
        (E_POLICY_NONFINITE) when a prediction's chunks or chain held a NaN or an infinity (weights or
        statistics gone bad; the environment and the safety filter refuse such commands)."""
        lp, ok = self.lp, self.nonfinite == 0
        return Check("checkpoint", "input", "pass" if ok else "fail", "OK" if ok else "E_POLICY_NONFINITE",
                     f"policy {lp.policy.cfg.variant} from {lp.name} (weights sha256 {lp.sha256[:12]}): "
                     f"{self.nonfinite} of its {self.predictions} predictions with a non-finite output",
                     value=float(self.nonfinite), threshold=0.0, unit="predictions")

    def command_checks(self, report: SafetyReport) -> None:
        """No commands beyond those the runner checks."""

    def execution(self) -> dict[str, Any]:
        return {"out_of_range_chunks": self.out_of_range} if self.decoding.in_range else {}
