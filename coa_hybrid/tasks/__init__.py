"""Tasks: a registry of simulated manipulation tasks with a common lifecycle."""

from coa_hybrid.tasks import clean_trash, place_bread  # noqa: F401  (registers CleanTrash, PlaceBread)
from coa_hybrid.tasks.base import TASKS, Instructions, PickPlace, PlacementRegion, Task, make_task, register

__all__ = ["TASKS", "Instructions", "PickPlace", "PlacementRegion", "Task", "make_task", "register"]
