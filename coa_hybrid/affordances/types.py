"""The four affordances of a Chain of Affordance, and the chain that holds them.

Each affordance has a 2D form in the pixels of one named camera (what the policy
reads and writes, what the text and the visual prompt show) and, where known, a
3D form in the world [m]. `from_world` projects 3D to 2D; `lifted` lifts 2D to
3D with depth. Pixel coordinates are floats here; the text form rounds them.

| kind     | 2D form                   | 3D form                       |
|----------|---------------------------|-------------------------------|
| object   | name + box (x0, y0, x1, y1) | the object's centre          |
| grasp    | 1..k points               | the points (TCP, finger pads) |
| spatial  | 1..k points               | free placement points         |
| movement | polyline of m points      | the gripper's path            |
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from robots.cameras import PinholeCamera, depth_at

KINDS = ("object", "grasp", "spatial", "movement")

Point = tuple[float, float]
Point3 = tuple[float, float, float]


def _points2(a) -> tuple[Point, ...]:
    arr = np.asarray(a, dtype=float).reshape(-1, 2)
    return tuple((float(u), float(v)) for u, v in arr)


def _points3(a) -> tuple[Point3, ...] | None:
    if a is None:
        return None
    arr = np.asarray(a, dtype=float).reshape(-1, 3)
    return tuple((float(x), float(y), float(z)) for x, y, z in arr)


@dataclass(frozen=True)
class ObjectAffordance:
    """Which object, and where: `box` = (x0, y0, x1, y1) [px], x0 < x1, y0 < y1."""

    name: str
    box: tuple[float, float, float, float]
    world: Point3 | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        box = tuple(float(v) for v in self.box)
        if len(box) != 4:
            raise ValueError(f"object box needs 4 numbers (x0, y0, x1, y1), got {self.box}")
        if not (box[0] < box[2] and box[1] < box[3]):
            raise ValueError(f"object box must have x0 < x1 and y0 < y1, got {box}")
        if not self.name.strip():
            raise ValueError("object name must not be empty")
        object.__setattr__(self, "box", box)
        if self.world is not None:
            object.__setattr__(self, "world", tuple(float(v) for v in self.world))

    @property
    def centre(self) -> Point:
        return (0.5 * (self.box[0] + self.box[2]), 0.5 * (self.box[1] + self.box[3]))


@dataclass(frozen=True)
class _PointsAffordance:
    """Pixels (k, 2) as a tuple of (u, v); `world` (k, 3) [m] where known."""

    points: tuple[Point, ...]
    world: tuple[Point3, ...] | None = field(default=None, compare=False)
    min_points = 1

    def __post_init__(self) -> None:
        pts = _points2(self.points)
        if len(pts) < self.min_points:
            raise ValueError(f"{type(self).__name__} needs at least {self.min_points} point(s), got {len(pts)}")
        if not all(np.isfinite(p).all() for p in pts):
            raise ValueError(f"{type(self).__name__} points must be finite")
        object.__setattr__(self, "points", pts)
        w = _points3(self.world)
        if w is not None and len(w) != len(pts):
            raise ValueError(f"{type(self).__name__}: {len(pts)} pixels but {len(w)} world points")
        object.__setattr__(self, "world", w)

    @property
    def uv(self) -> np.ndarray:
        return np.array(self.points, dtype=float)

    @classmethod
    def from_world(cls, camera: PinholeCamera, points_world: np.ndarray):
        uv, _ = camera.project(points_world)
        return cls(_points2(uv), _points3(points_world))

    def lifted(self, camera: PinholeCamera, depth: np.ndarray):
        """The same pixels with world points at the given depths (k,) [m] along the optical axis."""
        return replace(self, world=_points3(camera.unproject(self.uv, np.asarray(depth, float))))


class GraspAffordance(_PointsAffordance):
    """Where to hold the object: 1..k points."""


class SpatialAffordance(_PointsAffordance):
    """Where the object can go: 1..k free placement points."""


class MovementAffordance(_PointsAffordance):
    """How the gripper should travel: a polyline of m >= 2 points."""

    min_points = 2


AFFORDANCE_TYPES = {"grasp": GraspAffordance, "spatial": SpatialAffordance, "movement": MovementAffordance}


@dataclass(frozen=True)
class AffordanceChain:
    """The chain for one decision step, in the pixels of `camera`. An affordance that is None is
    not selected at this step (dynamic affordance selection)."""

    camera: str = "front"
    object: ObjectAffordance | None = None
    grasp: GraspAffordance | None = None
    spatial: SpatialAffordance | None = None
    movement: MovementAffordance | None = None

    @property
    def select_mask(self) -> tuple[bool, bool, bool, bool]:
        """Which of (object, grasp, spatial, movement) are present."""
        return tuple(getattr(self, k) is not None for k in KINDS)

    @property
    def empty(self) -> bool:
        return not any(self.select_mask)

    def without(self, *kinds: str) -> "AffordanceChain":
        for k in kinds:
            if k not in KINDS:
                raise ValueError(f"unknown affordance {k!r}; valid: {', '.join(KINDS)}")
        return replace(self, **{k: None for k in kinds})

    def scaled(self, factor: float) -> "AffordanceChain":
        """The chain in the pixels of the same camera at `factor` times the resolution."""
        out = {}
        for k in ("grasp", "spatial", "movement"):
            a = getattr(self, k)
            out[k] = None if a is None else replace(a, points=_points2(a.uv * factor))
        obj = self.object
        if obj is not None:
            obj = replace(obj, box=tuple(v * factor for v in obj.box))
        return replace(self, object=obj, **out)

    def lifted(self, camera: PinholeCamera, depth_image: np.ndarray) -> "AffordanceChain":
        """Lift every affordance to 3D by reading `depth_image` (H, W) [m] at its (rounded) pixels;
        the object is lifted at its box centre."""
        out = {}
        for k in ("grasp", "spatial", "movement"):
            a = getattr(self, k)
            out[k] = None if a is None else a.lifted(camera, depth_at(depth_image, a.uv))
        obj = self.object
        if obj is not None:
            c = np.array([obj.centre])
            obj = replace(obj, world=tuple(camera.unproject(c, depth_at(depth_image, c))[0]))
        return replace(self, object=obj, **out)
