"""Compiled forward kinematics of a chain of revolute-z joints (the Panda's), for the batched
collision checks (`planners.batch`) and the compiled IK (`planners.ik`).

`placements` (J, 4, 4) are Pinocchio's joint placements (joint 0 the universe), `parents` (J,)
the joints' parents; joint j turns about its own z axis by q[j - 1].
"""

from __future__ import annotations

import numba
import numpy as np
import pinocchio as pin


def chain_arrays(model: pin.Model) -> tuple[np.ndarray, np.ndarray]:
    """The kernels' (placements (J, 4, 4), parents (J,)) of a Pinocchio model of revolute-z joints."""
    if not all(model.joints[j].shortname() == "JointModelRZ" for j in range(1, model.njoints)):
        raise ValueError("the compiled kinematics need an arm of revolute-z joints (the Panda's)")
    placements = np.array([model.jointPlacements[j].homogeneous for j in range(model.njoints)])
    return placements, np.array([int(model.parents[j]) for j in range(model.njoints)], np.int64)


@numba.njit(cache=True, inline="always")
def joint_poses(q, placements, parents, T):  # pragma: no cover - compiled
    """T[j] (J, 4, 4) = the world pose of joint j at q (7,): T[parent] @ placements[j] @ Rz(q[j - 1])."""
    T[0] = placements[0]
    for j in range(1, placements.shape[0]):
        c, s = np.cos(q[j - 1]), np.sin(q[j - 1])
        A, P = T[parents[j]], placements[j]
        for r in range(3):
            m0 = A[r, 0] * P[0, 0] + A[r, 1] * P[1, 0] + A[r, 2] * P[2, 0]
            m1 = A[r, 0] * P[0, 1] + A[r, 1] * P[1, 1] + A[r, 2] * P[2, 1]
            T[j, r, 0] = c * m0 + s * m1
            T[j, r, 1] = c * m1 - s * m0
            T[j, r, 2] = A[r, 0] * P[0, 2] + A[r, 1] * P[1, 2] + A[r, 2] * P[2, 2]
            T[j, r, 3] = A[r, 0] * P[0, 3] + A[r, 1] * P[1, 3] + A[r, 2] * P[2, 3] + A[r, 3]
        T[j, 3, 0], T[j, 3, 1], T[j, 3, 2], T[j, 3, 3] = 0.0, 0.0, 0.0, 1.0
