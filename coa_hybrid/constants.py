"""Keys, shapes and rates shared across the project (one place, like lerobot's constants)."""

import os

from models.config import FINGERS

#: Action: 7 joint position targets [rad] + gripper opening width [m] (0 closed .. 0.08 open).
ACTION_DIM = 8
GRIPPER_WIDTH_MAX = 0.08

#: Proprioception layout: joint positions (7) [rad], finger positions (2) [m], joint velocities (7) [rad/s]
#: (the fingers' place is the policy's too: models.config.FINGERS, which dynamic selection can read).
PROPRIO_DIM = 16
PROPRIO_SLICES = {"q": slice(0, 7), "fingers": FINGERS, "qd": slice(9, 16)}

#: Default rates: physics step and control step [s]; the control step is a whole multiple.
PHYSICS_DT = 0.002
CONTROL_DT = 0.02

#: Half the widest opening [m]: a commanded width below it closes the hand, above it opens it.
GRIPPER_HALF = 0.5 * GRIPPER_WIDTH_MAX


def gripper_closed(width: float) -> bool:
    """Whether a gripper width [m] commands the hand closed."""
    return width < GRIPPER_HALF


def gripper_open(width: float) -> bool:
    """Whether a gripper width [m] commands the hand open."""
    return width > GRIPPER_HALF


def gripper_command(width: float) -> float:
    """The Franka Hand's command for a width [m]: fully open, or closed (grasp)."""
    return GRIPPER_WIDTH_MAX if gripper_open(width) else 0.0


#: Salts that keep an episode's random streams apart: numpy seeds [seed, salt].
PERTURBATION_SALT = 0xDA27
HANDOVER_SALT = 0xDA66E2
#: ... and [seed, demo, salt] for the steps a head stage conditions on a predicted chain.
PREDICTED_CHAIN_SALT = 0xC4A1

#: Observation keys per camera.
RGB, DEPTH, SEG = "rgb", "depth", "seg"


def cameras_of(obs_keys) -> list[str]:
    """The cameras an observation group records (its `<camera>_rgb` keys), sorted."""
    return sorted(k[: -len("_rgb")] for k in obs_keys if k.endswith("_rgb"))

#: Finger opening after closing above which something is between the fingers [m].
GRASP_MIN_WIDTH = 0.004

#: the worlds a verified agent checks against: what depth and the joints show, or the simulator's
#: true geometry and object poses (`--world`)
WORLDS = ("perceived", "oracle")

#: the largest seed an episode may have (every random stream is seeded from it)
MAX_SEED = 2**32 - 1
#: the most worker processes `ablate` runs: one a core of this machine
MAX_WORKERS = os.cpu_count() or 1

#: `coa-hybrid train --stage`: the whole policy, a new action head, the selection alone, the
#: backbone and chain head, the head distilled to fewer DDIM steps (see coa_hybrid.training.stages).
TRAIN_STAGES = ("full", "head", "select", "chain", "distill")
#: the DDIM steps a head distilled by `train --stage distill` samples in, by default
DEFAULT_DISTILL_STEPS = 3
#: how the select and chain stages draw their training windows: "balanced", a window's weight
#: 1/sqrt(the size of its selection-and-fingers group), so that rare states are seen; "uniform",
#: every window alike (the labels' own frequencies). Both leave out windows whose label
#: contradicts the fingers.
WINDOW_DRAWS = ("balanced", "uniform")
