"""Tasks: a registry of simulated manipulation tasks with a common lifecycle."""

from coa_hybrid.tasks import clean_trash  # noqa: F401  (registers CleanTrash)
from coa_hybrid.tasks.base import TASKS, Instructions, PickPlace, PlacementRegion, Task, make_task, register

__all__ = ["TASKS", "Instructions", "PickPlace", "PlacementRegion", "Task", "make_task", "register"]
