"""Hand-built states for the task tests: put a free body somewhere, let the scene run with the arm still."""

import numpy as np


def put(env, body: str, xyz, quat=(1, 0, 0, 0)) -> None:
    """Set free body `body` at xyz (3,) [m] with orientation quat (w, x, y, z), at rest."""
    m, d = env.model, env.data
    j = m.joint(f"{body}_free")
    d.qpos[j.qposadr[0]:j.qposadr[0] + 3] = xyz
    d.qpos[j.qposadr[0] + 3:j.qposadr[0] + 7] = quat
    d.qvel[j.dofadr[0]:j.dofadr[0] + 6] = 0


def hold(env, steps: int) -> None:
    """Step the scene `steps` control steps with the arm where it was commanded and the hand open."""
    for _ in range(steps):
        env.step(np.concatenate([env.commanded_q, [0.08]]))
