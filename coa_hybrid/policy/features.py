"""What the policy reads and writes besides images: the normalization of its actions and
proprioception, and the state features of an action head that does not see the scene."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import h5py
import numpy as np

from coa_hybrid.affordances.lifting import lift_targets
from coa_hybrid.affordances.types import AffordanceChain, GraspAffordance
from coa_hybrid.policy import action_space
from coa_hybrid.policy.action_space import anchor_point, arm
from models.config import HEAD_STATE_DIMS
from planners.poses import closing_yaw, natural_yaw, wrap
from robots.cameras import PinholeCamera


#: lifted points relative to the TCP [m] are scaled by this (to about unit size) for the head
LIFT_SCALE = 5.0


#: feature set 2's grasp offset is tanh(offset / FINE_SCALE) [m]: about linear within 2 cm, where
#: the gripper closes, and saturated beyond 5 cm, where LIFT_SCALE's features already resolve it
FINE_SCALE = 0.02

@dataclass(frozen=True)

class Normalizer:
    """Actions to [-1, 1] by their min/max; proprioception standardized by mean/std.

    Joint targets are learned relative to the joint positions at the decision step
    (`relative_actions`): a chunk is a small motion from where the arm is, not an absolute
    posture whose wrist angle the images barely show."""

    action_min: np.ndarray
    action_max: np.ndarray
    proprio_mean: np.ndarray
    proprio_std: np.ndarray
    # what the actions are (models.config.ACTION_SPACES): "joints", joint targets relative to the
    # joints; "tcp", TCP targets anchored on the chain (coa_hybrid.policy.action_space)
    space: str = "joints"

    @classmethod
    def relative_from_demos(cls, demos: Sequence[h5py.Group], horizon: int) -> "Normalizer":
        """Min/max of chunk actions relative to the joints at each step, and the mean/std of the
        proprioception, over the demo groups (from one file or several)."""
        lo, hi = np.full(8, np.inf), np.full(8, -np.inf)
        proprio = []
        for g in demos:
            a, p = g["actions"][()], g["obs"]["proprio"][()]
            q, T = p[:, :7], len(a)
            proprio.append(p.astype(np.float64))
            for k in range(horizon):
                idx = np.minimum(np.arange(T) + k, T - 1)
                rel = np.concatenate([a[idx, :7] - q, a[idx, 7:]], axis=1)
                lo, hi = np.minimum(lo, rel.min(0)), np.maximum(hi, rel.max(0))
        p = np.concatenate(proprio)
        return cls(lo, hi, p.mean(0), p.std(0))

    def to_absolute(self, actions: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Normalized relative actions (H, 8) -> absolute joint targets, given the joints q (7,)."""
        self._joint_space()
        a = self.unnormalize_actions(actions)
        a[:, :7] += q
        return a

    def to_relative(self, actions: np.ndarray, q: np.ndarray) -> np.ndarray:
        self._joint_space()
        return self.normalize_actions(relative_joints(actions, q))

    def _joint_space(self) -> None:
        if self.space != "joints":
            raise ValueError(f"these statistics are of {self.space!r} actions (coa_hybrid.policy.action_space), not joints")

    def _span(self) -> np.ndarray:
        return np.maximum(self.action_max - self.action_min, 1e-6)

    def normalize_actions(self, a: np.ndarray) -> np.ndarray:
        return (2.0 * (a - self.action_min) / self._span() - 1.0).astype(np.float32)

    def unnormalize_actions(self, a: np.ndarray) -> np.ndarray:
        return ((np.asarray(a) + 1.0) * 0.5 * self._span() + self.action_min).astype(np.float32)

    def normalize_proprio(self, p: np.ndarray) -> np.ndarray:
        return ((p - self.proprio_mean) / np.maximum(self.proprio_std, 1e-6)).astype(np.float32)

    def to_json(self) -> dict:
        d = {k: np.asarray(getattr(self, k)).tolist() for k in ("action_min", "action_max", "proprio_mean", "proprio_std")}
        return {**d, "actions": _SPACE_TAGS[self.space]}

    @classmethod
    def from_json(cls, d: dict) -> "Normalizer":
        space = {tag: s for s, tag in _SPACE_TAGS.items()}.get(d.get("actions"))
        if space is None:
            raise ValueError(f"the checkpoint's actions are {d.get('actions')!r}, not one of "
                             f"{sorted(_SPACE_TAGS.values())} (an older format)")
        return cls(*(np.asarray(d[k], dtype=np.float64) for k in
                     ("action_min", "action_max", "proprio_mean", "proprio_std")), space=space)


#: how train_state.json names each action space's actions (any other tag is refused, not decoded)
_SPACE_TAGS = {"joints": "relative_joints", "tcp": "anchored_tcp_natural_yaw"}


def relative_joints(actions: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Unnormalized joint-space actions: targets + gripper (H, 8) with the joints q (7,) subtracted."""
    rel = np.array(actions, dtype=np.float64)
    rel[:, :7] -= q
    return rel


#: where each head state feature lies (feature set 1: up to "placement"; 2 adds "grasp_fine" and
#: "has_points"; 3 adds "natural_turn"; models.config.HEAD_STATE_DIMS)
HEAD_FEATURES = {"joints_fingers": slice(0, 9), "tcp_position": slice(9, 12), "tcp_x": slice(12, 15),
                 "tcp_y": slice(15, 18), "grasp": slice(18, 21), "placement": slice(21, 24),
                 "grasp_fine": slice(24, 29), "has_points": slice(29, 31), "natural_turn": slice(31, 33)}


def head_state_features(proprio: np.ndarray, normalizer: "Normalizer", chain: AffordanceChain, camera: PinholeCamera,
                        depth: np.ndarray, features: int = 1) -> np.ndarray:
    """(HEAD_STATE_DIMS[features],) what a head that does not see the scene knows of the robot and
    the chain. Feature set 1: joints + fingers standardized (9); the TCP's position and x, y axes
    by forward kinematics (9); the mean of the chain's grasp points and of its placement points,
    lifted to 3D by the depth image of the chain's camera and taken relative to the TCP, times
    LIFT_SCALE (6; zero where the chain has none). The 2D chain alone leaves the depth along the
    camera's ray open.

    Feature set 2 adds (`grasp_features`, zero where the chain has no grasp): that grasp offset
    at centimetre scale, tanh(offset / FINE_SCALE) (3), since at LIFT_SCALE the last 2 cm before a
    closing span 0.1 units; the turn from the gripper's closing axis to the finger pads' axis as
    (cos 2a, sin 2a) (2), the same for pads swapped and for a gripper turned half a turn (it is
    symmetric), so the wrist's remaining turn is in the condition rather than left to the pads'
    pixels; and whether the chain holds a grasp and placement points (2).

    Feature set 3 adds (cos d, sin d) of the turn d to the branch of that grasp the planner takes
    (`natural_turn`, 2; zero where the angle terms are): a turn a and a + pi close the gripper
    alike, and only one of them keeps joint 7 off its stop."""
    if features not in HEAD_STATE_DIMS:
        raise ValueError(f"head features must be one of {sorted(HEAD_STATE_DIMS)}, got {features}")
    out = np.zeros(HEAD_STATE_DIMS[features], dtype=np.float32)
    f = HEAD_FEATURES
    out[f["joints_fingers"]] = normalizer.normalize_proprio(proprio)[:9]
    T = arm().fk(np.asarray(proprio[:7], dtype=float))
    p, R = T.translation, T.rotation
    out[f["tcp_position"]], out[f["tcp_x"]], out[f["tcp_y"]] = p, R[:, 0], R[:, 1]
    lifted = lift_targets(chain, camera, depth)
    for key, a in (("grasp", lifted.grasp), ("placement", lifted.spatial)):
        if a is not None:
            out[f[key]] = LIFT_SCALE * (np.mean(a.world, axis=0) - p)
    if features >= 2:
        if lifted.grasp is not None:
            g = grasp_features(lifted.grasp, camera, p, R[:, 1], turn=features >= 3)
            out[f["grasp_fine"]] = g[:5]
            out[f["natural_turn"]] = g[5:]
        out[f["has_points"]] = lifted.grasp is not None, lifted.spatial is not None
    return out


def chain_anchor(chain: AffordanceChain, camera: PinholeCamera, depth: np.ndarray, tcp: np.ndarray) -> np.ndarray:
    """(2,) the TCP action space's anchor (`coa_hybrid.policy.action_space`): the x-y of the mean of the
    chain's lifted grasp points, else of its lifted placement points, else of the TCP (3,)."""
    lifted = lift_targets(chain, camera, depth)
    return anchor_point(*(None if a is None else np.mean(a.world, axis=0) for a in (lifted.grasp, lifted.spatial)),
                        tcp)


def grasp_features(grasp: GraspAffordance, camera: PinholeCamera, tcp: np.ndarray, closing_axis: np.ndarray,
                   turn: bool = False) -> np.ndarray:
    """(5,) feature set 2's grasp terms from a lifted grasp (TCP point, then the two finger pads):
    tanh((mean of its points - tcp) / FINE_SCALE), and (cos 2a, sin 2a) of the horizontal angle a
    from `closing_axis` (the gripper's y axis, along which the fingers close) to the pads' axis.
    The pads are lifted onto the horizontal plane through the grasp's first point (the pads' own
    pixels often read the table's depth beside the object). The angle terms are 0 for a grasp
    without two pads, or where the axes are (nearly) vertical.

    With `turn`, (7,): feature set 3 adds (cos d, sin d) of the wrist's turn d about the vertical
    on the branch the planner takes (`natural_turn`, from the yaw whose fingers close along
    `closing_axis`; d = a mod pi), 0 where the angle terms are."""
    out = np.zeros(7 if turn else 5, dtype=np.float32)
    world = np.asarray(grasp.world, float)
    out[:3] = np.tanh((world.mean(axis=0) - tcp) / FINE_SCALE)
    if len(world) >= 3:
        pads, reached = camera.at_height(np.asarray(grasp.uv, float)[1:3], np.full(2, float(world[0, 2])))
        if reached.all():
            axis = pads[1, :2] - pads[0, :2]
            if np.linalg.norm(axis) > 1e-6 and np.linalg.norm(closing_axis[:2]) > 1e-6:
                a = np.arctan2(axis[1], axis[0]) - np.arctan2(closing_axis[1], closing_axis[0])
                out[3:5] = np.cos(2 * a), np.sin(2 * a)
                if turn:
                    d = natural_turn(axis, closing_yaw(closing_axis[:2]), world[0])
                    out[5:7] = np.cos(d), np.sin(d)
    return out


def natural_turn(pads_axis: np.ndarray, yaw: float, grasp_xyz: np.ndarray) -> float:
    """The turn [rad, -pi..pi) from the TCP yaw `yaw` to the grasp yaw that closes along the
    horizontal `pads_axis` (2,) on the planner's branch: the gripper is symmetric, so the yaw and
    the yaw half a turn on close the same; the planner takes the one nearer the natural yaw at
    the grasp point (`planners.poses.natural_yaw`), which keeps joint 7 mid-range. The doubled
    angle (cos 2a, sin 2a) cannot tell the two apart."""
    target = closing_yaw(pads_axis)
    nat = natural_yaw(grasp_xyz, action_space.home_tcp_yaw())
    if abs(wrap(target - nat)) > np.pi / 2:
        target += np.pi
    return wrap(target - yaw)
