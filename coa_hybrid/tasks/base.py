"""The task lifecycle (after dm_control's composer tasks) and the task registry.

A task is configured once (`obstacles`, `variant`), then for every episode:

1. `sample_layout(rng)`: a frozen, seed-determined description of the scene (`try_layout`
   drawn until it holds);
2. `build_scene(spec, layout)`: adds the task's objects to the MuJoCo spec; the variant's
   dressing (`sim.variants`) comes after, from its own random stream;
3. the environment compiles, sets `initial_state(...)` (a drawer that starts open), settles and
   steps the scene, calling `after_step(...)` after every control step (the water a sponge wiped);
4. `success(...)`, `disturbed(...)` judge the episode, `outcome_checks(...)` report its parts;
   `pick_place_goals(...)` tells the planner-only expert what is left to do (`PickPlace`, `Slide`,
   `Strike`, `Pour`).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import ClassVar

import mujoco
import numpy as np

from coa_hybrid.errors import UnknownTaskError, UserInputError
from coa_hybrid.sim.variants import VARIANTS


@dataclass(frozen=True)
class Instructions:
    """Plain instructions name the object; vague ones ("clean the table") must be resolved."""

    plain: tuple[str, ...]
    vague: tuple[str, ...]

    def choose(self, rng: np.random.Generator) -> str:
        pool = self.plain + self.vague
        return pool[int(rng.integers(len(pool)))]


@dataclass(frozen=True)
class PickPlace:
    """Move `obj` (a scene object) and release it with the TCP at `release_xyz` (3,) [m] (world);
    then, with `retreat` [m] > 0, rise straight up that far (a hand that set the object down is still
    around it; a hand that dropped it into a bin is not).

    With a `sweep` (xy points (k, 2) [m], k >= 2) the object is drawn over the table instead: set
    down on the first point, pressed `press` [m] into the table, its centre drawn through the rest,
    released on the last (a sponge wiping); `release_xyz` is then the last point at the object's
    resting height. With `along` (3,) [m] the TCP comes to `release_xyz` on the straight line from
    there, the fingers closing along it (a cup's handle threaded onto a peg); with `point` (3,) [m]
    (in obj's body frame: the middle of the handle's hole) that point of the held object travels the
    line instead of the TCP, where it is in the hand."""

    obj: str
    release_xyz: tuple[float, float, float]
    retreat: float = 0.0
    sweep: tuple[tuple[float, float], ...] = ()
    press: float = 0.0
    along: tuple[float, float, float] | None = None
    point: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class Slide:
    """Move `obj` (a drawer) along a line by its handle: the fingers close on it with the TCP at
    `start_xyz` (3,) [m] (world), top-down at wrist `yaw` [rad] (or half a turn from it; they close
    along the TCP y axis), the TCP goes straight to `end_xyz` (a pull, or a push), the hand opens
    and rises `retreat` [m]. `carries`: the objects that ride along (in the drawer)."""

    obj: str
    start_xyz: tuple[float, float, float]
    end_xyz: tuple[float, float, float]
    yaw: float
    retreat: float = 0.0
    carries: tuple[str, ...] = ()

    @property
    def release_xyz(self) -> tuple[float, float, float]:
        """Where the hand lets go (what a `PickPlace` calls its release)."""
        return self.end_xyz


@dataclass(frozen=True)
class Strike:
    """Drive `target` (a nail) with the tool `obj` (a hammer), held by its handle: the flat end of
    the tool's cylinder geom `face` ("<obj>/<part>") is brought to `start_xyz` (3,) [m] (world), its
    face turned along the strike, and driven straight to `end_xyz` (past the target's head) and back,
    at most `strikes` times, each strike's line asked of the task anew; then the tool is set down
    with the TCP at `set_down` (3,) [m] and the hand rises `retreat` [m]."""

    obj: str
    target: str
    face: str
    start_xyz: tuple[float, float, float]
    end_xyz: tuple[float, float, float]
    set_down: tuple[float, float, float]
    retreat: float = 0.0
    strikes: int = 6

    @property
    def release_xyz(self) -> tuple[float, float, float]:
        """Where the hand lets go (what a `PickPlace` calls its release)."""
        return self.set_down


@dataclass(frozen=True)
class Pour:
    """Pour out of `obj` (a teapot, held by its handle) into `into` (a cup): the point `lip` (3,) of
    obj's body frame (its rim on the far side from the handle) is brought to `over_xyz` (3,) [m]
    (world; `lip_back` [m] short of it against the way the tea runs off the lip) raised by
    `descent` [m], and obj turned about the fingers' closing axis, its lip side
    down, to `tilt` [rad], the lip coming down onto `over_xyz` between the tilts `tilt_down` (2,)
    [rad] (the vessel's bottom swings up and back first, clear of the target's rim) and staying
    there; held `pause` [s], turned back, then obj is set down with the TCP at `set_down` (3,) [m]
    and the hand rises `retreat` [m]."""

    obj: str
    into: str
    lip: tuple[float, float, float]
    over_xyz: tuple[float, float, float]
    tilt: float
    tilt_down: tuple[float, float]
    descent: float
    set_down: tuple[float, float, float]
    retreat: float = 0.0
    pause: float = 1.0
    lip_back: float = 0.0

    @property
    def release_xyz(self) -> tuple[float, float, float]:
        """Where the hand lets go (what a `PickPlace` calls its release)."""
        return self.set_down


@dataclass(frozen=True)
class PlacementRegion:
    """Where a moved object may end up: a horizontal rectangle centred at `centre_xy` (2,) with
    half extents `half_xy` (2,) [m]; a placed object's centre sits at height `z` [m]. `free`: the
    object rests there, so its spatial points are where it fits among the others; false for where
    it works instead (the nail's head a hammer strikes, the peg a cup hangs on, the cup a pot pours
    into): the region's own points."""

    name: str
    centre_xy: tuple[float, float]
    half_xy: tuple[float, float]
    z: float
    free: bool = True


class Task(abc.ABC):
    name: ClassVar[str]
    description: ClassVar[str]
    #: the scene variants it runs in (`sim.variants`: visual generalization)
    variants: ClassVar[tuple[str, ...]] = VARIANTS
    #: Episode time limit [s] of simulated time.
    time_limit: ClassVar[float] = 60.0

    def __init__(self, *, obstacles: bool = False, variant: str = "default"):
        if variant not in self.variants:
            raise UserInputError(f"unknown variant {variant!r} for {self.name}; valid variants: {', '.join(self.variants)}")
        self.obstacles = bool(obstacles)
        self.variant = variant

    #: draws of `try_layout` before a layout is given up on
    layout_tries: ClassVar[int] = 1000

    def sample_layout(self, rng: np.random.Generator):
        """A frozen dataclass describing this episode's scene: `try_layout` until one holds."""
        for _ in range(self.layout_tries):
            layout = self.try_layout(rng)
            if layout is not None:
                return layout
        raise RuntimeError(f"could not sample a {self.name} layout")  # pragma: no cover

    @abc.abstractmethod
    def try_layout(self, rng: np.random.Generator):
        """One draw of the scene, or None where it breaks a constraint of the task (then drawn again)."""

    @abc.abstractmethod
    def build_scene(self, spec: mujoco.MjSpec, layout) -> None:
        """Add the task's objects to `spec` (geoms named "<object>/<part>")."""

    @abc.abstractmethod
    def instructions(self, layout) -> Instructions:
        ...

    @abc.abstractmethod
    def manipulands(self, layout) -> tuple[str, ...]:
        """Objects the robot is meant to touch."""

    def protected(self, layout) -> tuple[str, ...]:
        """Objects the robot must not disturb (touch, or move by more than `disturb_threshold`)."""
        return ()

    #: Displacement of a protected object that counts as disturbing it [m].
    disturb_threshold: ClassVar[float] = 0.005

    def object_label(self, obj: str) -> str:
        """The word the chain text uses for a scene object (e.g. every trash item is "trash")."""
        return obj

    @abc.abstractmethod
    def placement_region(self, layout, obj: str) -> PlacementRegion:
        """Where `obj` should go (the spatial affordance samples free points here)."""

    @abc.abstractmethod
    def success(self, model: mujoco.MjModel, data: mujoco.MjData, layout) -> bool:
        ...

    def outcome_checks(self, model: mujoco.MjModel, data: mujoco.MjData, layout) -> list[tuple[str, bool, str]]:
        """The parts of success the report checks one by one: (check id, done, what), e.g. each water spot."""
        return []

    def initial_state(self, model: mujoco.MjModel, data: mujoco.MjData, layout) -> None:
        """Set what the layout says beyond the bodies' poses (a drawer that starts open), before the
        scene settles."""

    def after_step(self, model: mujoco.MjModel, data: mujoco.MjData, layout) -> None:
        """Called after every control step: a task whose state is more than its bodies' (the water a
        sponge wiped) updates it here, in the episode's model."""

    @abc.abstractmethod
    def pick_place_goals(self, model: mujoco.MjModel, data: mujoco.MjData, layout) -> list[PickPlace | Slide | Strike | Pour]:
        """What is left to do, in the order the expert should do it."""


TASKS: dict[str, type[Task]] = {}


def register(cls: type[Task]) -> type[Task]:
    """Class decorator: make a task available by its `name`."""
    if cls.name in TASKS:
        raise ValueError(f"task {cls.name!r} registered twice")
    TASKS[cls.name] = cls
    return cls


def make_task(name: str, *, obstacles: bool = False, variant: str = "default") -> Task:
    if name not in TASKS:
        raise UnknownTaskError(name, sorted(TASKS))
    return TASKS[name](obstacles=obstacles, variant=variant)


def object_position(model: mujoco.MjModel, data: mujoco.MjData, obj: str) -> np.ndarray:
    """World position of an object's body (the object is a body of the same name)."""
    return data.xpos[model.body(obj).id].copy()

