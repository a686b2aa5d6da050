"""The action head's TCP action space (`PolicyConfig.action_space` "tcp", `train --stage head
--action-space tcp`), anchored on the chain.

Each action of a chunk is 7 numbers: the TCP's target position, in x and y relative to the
chain's *anchor* and in z absolute [m]; its target orientation relative to the *natural*
orientation at the TCP's position at the decision step (`reference_rotation`: top-down, at
`planners.poses.natural_yaw`, the home posture with the base turned towards that point, which
leaves joint 7 mid-range), as a rotation vector in world axes [rad]; and the gripper width [m].
The anchor is the chain's grasp lifted to 3D by the label camera's depth (the mean of its
points, as the head's state features lift it), or, where the chain has no grasp, its placement
points, or, where it has neither, the TCP itself.

Why: in the joint space (the default, relative joint targets) the head must turn the grasp's
offset, which it reads in its condition, into a joint motion that ends on it, and it ends
centimetres off. Relative to the anchor, the end of a descent onto the grasp is the same few
numbers for every wad anywhere on the table (translation equivariance in x-y), so the head's
precision at the grasp is the chain's. Height stays absolute: the table and the wads' heights
do not move, while a grasp point lifted from the pads' pixels reads the table's depth or the
wad's by a few pixels' difference. The orientation's frame depends on where the TCP is, not on
how the wrist is turned: a head's small bias in the turn does not add up over the decisions.
The planner's demos stay near the natural orientation: half their targets within 0.34 rad of
it, 90% within 1.3 rad.

The chunk is turned back into joint targets by resolved-rate IK from the joints at the decision
step (`planners.ik.follow_poses`), without bounds: a pose past the joint range gives targets
past it, handled as any joint target past its range (`Decoding.in_range`, the environment's
check). A pose the IK does not reach within `REACH_TOL` in position or `TURN_TOL` in orientation
is reported as not reached.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pinocchio as pin

from planners.ik import follow_poses
from planners.poses import home_yaw, natural_yaw, top_down_pose
from robots.limits import HOME_Q

#: the largest remaining IK position error [m] of a TCP target that still counts as reached
REACH_TOL = 2e-3
#: the largest remaining IK orientation error [rad] of a TCP target that still counts as reached
TURN_TOL = 0.05
#: the posture the IK's null-space pull tends to (the agent's `decode(rest=...)`): the home
#: posture, the branch the expert's IK seeds on (`benchmarks/replay_redundancy.py` measures it)
REST = HOME_Q


@lru_cache(maxsize=1)
def home_tcp_yaw() -> float:
    """The TCP yaw [rad] of the home posture (`planners.poses.home_yaw` of `arm()`)."""
    return home_yaw(arm())


def reference_rotation(tcp: np.ndarray) -> np.ndarray:
    """(3, 3) the orientation a chunk's target orientations are relative to: top-down, at the
    natural yaw at the decision step's TCP position (3,)."""
    return top_down_pose(np.zeros(3), natural_yaw(np.asarray(tcp, float), home_tcp_yaw()))[:3, :3]


@lru_cache(maxsize=1)
def arm():
    """The arm's Pinocchio model, loaded once per process: the kinematics of this action space and
    of the head's state features (`training_data.head_state_features`)."""
    from robots.pinocchio_panda import load_pinocchio_panda
    return load_pinocchio_panda()


def tcp_poses(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics of joint positions q (N, >= 7): TCP positions (N, 3), rotations (N, 3, 3)."""
    panda = arm()
    q = np.atleast_2d(np.asarray(q, float))[:, :7]
    poses = [panda.fk(row) for row in q]
    return np.array([T.translation for T in poses]), np.array([T.rotation for T in poses])


def anchor_point(grasp: np.ndarray | None, placement: np.ndarray | None, tcp: np.ndarray) -> np.ndarray:
    """(2,) the x-y the chunk's positions are relative to: the lifted grasp (3,) if the chain has
    one, else the lifted placement, else the TCP."""
    for p in (grasp, placement, tcp):
        if p is not None:
            return np.asarray(p, float)[:2].copy()
    raise ValueError("anchor_point needs at least the TCP")


def encode(positions: np.ndarray, rotations: np.ndarray, gripper: np.ndarray, tcp: np.ndarray,
           anchor: np.ndarray) -> np.ndarray:
    """(H, 7) unnormalized TCP actions from the chunk's target TCP poses (positions (H, 3),
    rotations (H, 3, 3)) and gripper widths (H,), relative to the anchor's x-y (2,) and to the
    reference orientation of the TCP position at the decision step tcp (3,) (`reference_rotation`)."""
    out = np.empty((len(positions), 7))
    out[:, :3] = positions
    out[:, :2] -= anchor
    R_ref = reference_rotation(tcp)
    out[:, 3:6] = [pin.log3(R @ R_ref.T) for R in rotations]
    out[:, 6] = gripper
    return out


def encode_targets(targets: np.ndarray, q_now: np.ndarray, anchor: np.ndarray) -> np.ndarray:
    """`encode` of a chunk of absolute joint targets + gripper (H, 8), from the joints q_now (7,)."""
    p, R = tcp_poses(targets)
    return encode(p, R, np.asarray(targets)[:, 7], tcp_poses(q_now)[0][0], anchor)


def decode(actions: np.ndarray, q_now: np.ndarray, anchor: np.ndarray, rest: np.ndarray | None = None
           ) -> tuple[np.ndarray, np.ndarray]:
    """Unnormalized TCP actions (H, 7) -> absolute joint targets + gripper (H, 8), by resolved-rate
    IK from q_now (7,), and whether the IK reached each target (H,): within `REACH_TOL` of its
    position and `TURN_TOL` of its orientation. `rest` (7,): the posture the arm's redundancy is
    pulled towards (the agent passes `REST`)."""
    a = np.asarray(actions, float)
    positions = a[:, :3].copy()
    positions[:, :2] += anchor
    R_ref = reference_rotation(tcp_poses(q_now)[0][0])
    rotations = np.array([pin.exp3(w) @ R_ref for w in a[:, 3:6]])
    q, err, turn = follow_poses(arm(), np.asarray(q_now, float)[:7], positions, rotations, rest=rest)
    return np.concatenate([q, a[:, 6:7]], axis=1), (err <= REACH_TOL) & (turn <= TURN_TOL)


#: how far the base may turn from home [rad] while the arm keeps the home branch, where the
#: expert's IK seeds first; past it the expert has swung the elbow over (around the pot)
HOME_BRANCH_BASE = 1.0


def on_home_branch(q: np.ndarray) -> bool:
    """Whether the joints (T, >=7) keep the base within `HOME_BRANCH_BASE` of home throughout."""
    return bool(np.abs(np.asarray(q)[:, 0] - HOME_Q[0]).max() < HOME_BRANCH_BASE)


def replay(targets: np.ndarray, q0: np.ndarray, rest: np.ndarray | None = REST, execute: int = 4
           ) -> tuple[np.ndarray, np.ndarray]:
    """A demo's absolute joint targets + gripper (T, 8) replayed kinematically through the space:
    each decision (`execute` actions, as the agent executes them) encodes the next targets about
    the replayed joints, anchored on the TCP, and decodes them back by IK; the replay goes on from
    where that left the arm, not from the demo's joints, so a redundancy the IK resolves otherwise
    than the expert adds up as in a closed loop. Returns the replayed targets (T, 8) and whether
    each was reached (T,). q0: the demo's first joints."""
    q, out, reached = np.asarray(q0, float)[:7], [], []
    for t in range(0, len(targets), execute):
        chunk = np.asarray(targets[t:t + execute], float)
        anchor = tcp_poses(q)[0][0, :2]
        got, ok = decode(encode_targets(chunk, q, anchor), q, anchor, rest=rest)
        out.append(got)
        reached.append(ok)
        q = got[-1, :7]
    return np.concatenate(out), np.concatenate(reached)
