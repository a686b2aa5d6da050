"""Tasks: a registry of simulated manipulation tasks with a common lifecycle."""

from coa_hybrid.tasks import clean_trash, hang_cup, nail_hammer, place_bread, place_car, pour_tea, wipe_water  # noqa: F401  (registers the tasks)
from coa_hybrid.tasks.base import TASKS, Instructions, PickPlace, PlacementRegion, Pour, Slide, Strike, Task, make_task, register

__all__ = ["TASKS", "Instructions", "PickPlace", "PlacementRegion", "Pour", "Slide", "Strike", "Task", "make_task", "register"]
