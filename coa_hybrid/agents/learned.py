"""The learned path: a trained CoA policy in closed loop (`--mode learned`: its chain and its
actions used as they are, with no verification; the verified mode adds the checks).

At the policy rate (every `record_every` control steps, 10 Hz) the agent renders the
cameras it was trained on, predicts the affordance chain and an action chunk, draws the
predicted chain on the current frame for the visual branch, and executes the first
`execute` actions of the chunk, each interpolated linearly over the control steps of one
policy period (`Decoding`: how many actions a decision executes, and how many chunks it
draws to choose from). A head trained by `train --stage head` also gets the robot's state and the
chain's points lifted by the label camera's depth (rendered only for it). The gripper is
commanded open or closed (the Franka Hand's move/grasp).
"""

from __future__ import annotations

from collections import deque
from typing import Callable

import numpy as np
import torch

from coa_hybrid.affordances.overlay import draw_chain
from coa_hybrid.affordances.tensors import chain_to_pixels, pixels_to_chain
from coa_hybrid.affordances.text import serialize
from coa_hybrid.affordances.types import AffordanceChain
from coa_hybrid.constants import GRIPPER_WIDTH_MAX
from coa_hybrid.errors import UnsafeCommandError, UserInputError
from coa_hybrid.policy import action_space
from coa_hybrid.policy.decoding import Decoding, choose_chunk, in_range_mask
from coa_hybrid.policy.features import chain_anchor, head_state_features
from coa_hybrid.policy.loading import LoadedPolicy
from coa_hybrid.report import SafetyReport
from coa_hybrid.sim.env import Environment
from models.policy import ChainTensors
from robots.limits import FRANKA_LIMITS


class PolicyAgent:
    def __init__(self, env: Environment, report: SafetyReport, loaded: LoadedPolicy, *,
                 decoding: Decoding = Decoding(), instruction: str, on_step=None, time_limit: float | None = None):
        if env.config.width != loaded.image_wh[0] or env.config.height != loaded.image_wh[1]:
            raise UserInputError(f"the policy was trained on {loaded.image_wh} images, the environment renders "
                                 f"{env.config.width}x{env.config.height}")
        horizon = loaded.policy.cfg.horizon
        if decoding.execute > horizon:
            raise UserInputError(f"--execute {decoding.execute} is more than the policy's chunk of {horizon} actions; "
                                 f"valid: 1..{horizon}")
        if decoding.track and not (loaded.policy.cfg.uses_affordances and loaded.policy.cfg.dynamic_selection):
            raise UserInputError(f"--track follows the object while the chain selects it: it needs a policy with "
                                 f"affordances and dynamic selection, not {loaded.path} (variant "
                                 f"{loaded.policy.cfg.variant}, selection "
                                 f"{'on' if loaded.policy.cfg.dynamic_selection else 'off'}); use --track 0")
        self.env, self.report, self.lp = env, report, loaded
        self.decoding = decoding
        # the previous chunk's unexecuted actions (absolute) and the time they start at, for
        # Decoding.samples > 1
        self._planned: tuple[float, np.ndarray] | None = None
        # Decoding.track: the previous chain's object and grasp points (model units), while it selected them
        self._tracked: torch.Tensor | None = None
        self.time_limit = env.task.time_limit if time_limit is None else time_limit
        self.instruction = instruction
        self.on_step = on_step
        self.generator = torch.Generator().manual_seed(int(env.seed))
        self.history: deque = deque(maxlen=loaded.policy.cfg.n_obs)
        self.label = env.task.object_label(env.task.manipulands(env.layout)[0]) if env.task.manipulands(env.layout) \
            else "object"
        self.decisions = 0
        self.out_of_range = 0  # with Decoding.in_range: chunks drawn with a target past the joint range
        # what an episode observer may draw: the latest predicted chain (label-camera pixels)
        self.last_chain: AffordanceChain | None = None
        self.preview_tcp, self.preview_points = None, {}

    def _observe(self) -> np.ndarray:
        frames = [self.env.render(c, rgb=True).rgb for c in self.lp.cameras]
        self.history.append((np.stack(frames), self.env.proprio().astype(np.float32)))
        while len(self.history) < self.history.maxlen:
            self.history.appendleft(self.history[0])
        return frames[self.lp.cameras.index(self.lp.label_camera)] if self.lp.label_camera in self.lp.cameras else \
            self.env.render(self.lp.label_camera).rgb

    def decide(self, refine: Callable[[AffordanceChain], AffordanceChain] | None = None,
               depth: np.ndarray | None = None) -> tuple[np.ndarray, AffordanceChain | None, AffordanceChain | None]:
        """(execute, 8) actions in robot units, the chain that conditioned them and the chain the
        policy predicted (both in the label camera's pixels; the same unless `refine` replaced it).
        `depth`: the label camera's depth at this state, when the caller has rendered it already
        (a head-stage policy needs it; otherwise it is rendered here, only for such a policy)."""
        label_frame = self._observe()
        rgb = np.stack([h[0] for h in self.history])  # (n_obs, n_cam, H, W, 3)
        proprio = np.stack([h[1] for h in self.history])
        words, pad = self.lp.tokenizer.encode([self.instruction])
        batch = {
            "rgb": torch.from_numpy(rgb).permute(0, 1, 4, 2, 3).float().unsqueeze(0) / 255.0,
            "proprio": torch.from_numpy(self.lp.normalizer.normalize_proprio(proprio)).unsqueeze(0),
            "words": words, "words_pad": pad,
        }
        wh, cam = self.lp.image_wh, self.lp.label_camera
        predicted: list[AffordanceChain] = []

        def refine_tensors(chain: ChainTensors) -> ChainTensors:
            c = chain_to_pixels(chain, 0, wh, cam, self.label)
            predicted.append(c)
            return pixels_to_chain(refine(c), chain, wh)

        def draw(chain: ChainTensors) -> torch.Tensor:
            img = draw_chain(label_frame.copy(), chain_to_pixels(chain, 0, wh, cam, self.label))
            return torch.from_numpy(img).permute(2, 0, 1).float().unsqueeze(0) / 255.0

        q = self.history[-1][1][:7].astype(float)
        tcp_space = self.lp.policy.cfg.action_space == "tcp"
        anchor: list[np.ndarray] = []

        def head_state(chain: ChainTensors) -> torch.Tensor:
            """The robot's state and the chain lifted by the label camera's depth (a head that
            does not see the scene); for TCP actions, also the chain's anchor."""
            d = depth if depth is not None else self.env.render(cam, rgb=False, depth=True).depth
            pixels = chain_to_pixels(chain, 0, wh, cam, self.label)
            f = head_state_features(self.history[-1][1], self.lp.normalizer, pixels, self.env.camera(cam), d,
                                    self.lp.policy.cfg.head_features)
            if tcp_space:
                anchor.append(chain_anchor(pixels, self.env.camera(cam), d, action_space.tcp_poses(q)[0][0]))
            return torch.from_numpy(f).unsqueeze(0)

        actions, chain = self.lp.policy.predict(batch, draw=draw, generator=self.generator,
                                                refine=refine_tensors if refine is not None else None,
                                                head_state=head_state, samples=self.decoding.samples,
                                                track=(self._tracked, self.decoding.track)
                                                if self._tracked is not None else None)
        if self.decoding.track and chain is not None:
            keep = bool(chain.select[0, 0]) and bool(chain.select[0, 1])  # object and grasp selected
            self._tracked = self.lp.policy.tracked_points(chain).detach() if keep else None
        used = chain_to_pixels(chain, 0, wh, cam, self.label) if chain is not None else None
        chunks, norm = actions.numpy(), self.lp.normalizer
        if tcp_space:  # TCP targets anchored on the chain, to joints by IK (coa_hybrid.policy.action_space)
            def absolute_of(a: np.ndarray) -> tuple[np.ndarray, bool]:
                targets, reached = action_space.decode(norm.unnormalize_actions(a), q, anchor[-1],
                                                       rest=action_space.REST)
                return targets, bool(reached.all())

            def normalized(targets: np.ndarray) -> np.ndarray:
                return norm.normalize_actions(action_space.encode_targets(targets, q, anchor[-1]))
        else:
            def absolute_of(a: np.ndarray) -> tuple[np.ndarray, bool]:
                return norm.to_absolute(a, q), True

            def normalized(targets: np.ndarray) -> np.ndarray:
                return norm.to_relative(targets, q)
        planned = None
        if self._planned is not None and abs(self._planned[0] - self.env.t) < 1e-6:
            planned = normalized(self._planned[1])
        allowed = absolute = None
        if self.decoding.in_range:
            decoded = [absolute_of(a) for a in chunks]
            absolute = np.stack([a for a, _ in decoded])
            allowed = in_range_mask(absolute, FRANKA_LIMITS.q_min, FRANKA_LIMITS.q_max) & \
                np.array([reached for _, reached in decoded])
            self.out_of_range += int((~allowed).sum())
        k = choose_chunk(chunks, planned, allowed)
        acts = absolute[k] if absolute is not None else absolute_of(chunks[k])[0]
        period = self.lp.record_every * self.env.config.control_dt
        n = self.decoding.execute
        self._planned = (self.env.t + n * period, acts[n:]) if n < len(acts) else None
        return acts[:n], used, (predicted[0] if predicted else used)

    def run(self) -> str | None:
        """Act until the task succeeds or time runs out. Returns the failure category, or None."""
        env = self.env
        while not env.success():
            if env.t >= self.time_limit:
                return "timeout"
            acts, chain, _ = self.decide()
            self.last_chain = chain
            self.report.affordances.append({
                "step": self.decisions, "t": round(env.t, 4),
                "predicted": serialize(chain) if chain is not None else None,
                "select": list(chain.select_mask) if chain is not None else None,
                "verdict": "used as predicted (learned mode: not verified)",
            })
            self.decisions += 1
            try:
                self.send_chunk(acts)
            except UnsafeCommandError as exc:
                self.report.affordances[-1]["rejected_command"] = str(exc)
                return "unsafe_command"
        return None

    def chunk_motion(self, acts: np.ndarray) -> np.ndarray:
        """The joint commands (k * record_every, 7) that `send_chunk` sends: each action's target
        reached linearly over one policy period."""
        n, prev, out = self.lp.record_every, self.env.commanded_q, []
        for a in acts:
            out += [prev + (a[:7] - prev) * (k / n) for k in range(1, n + 1)]
            prev = a[:7]
        return np.array(out)

    def send_chunk(self, acts: np.ndarray) -> None:
        """Send the actions as they are (the learned mode); the environment raises
        UnsafeCommandError for a command outside the joint range."""
        n = self.lp.record_every
        for i, q in enumerate(self.chunk_motion(acts)):
            grip = GRIPPER_WIDTH_MAX if acts[i // n][7] > 0.5 * GRIPPER_WIDTH_MAX else 0.0
            self.env.step(np.concatenate([q, [grip]]))
            if self.on_step is not None:
                self.on_step()
