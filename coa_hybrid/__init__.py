"""coa-hybrid: Chain-of-Affordance manipulation checked by classical motion planning."""

import os

# Headless rendering through software EGL; must be set before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
