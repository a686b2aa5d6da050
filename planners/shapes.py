"""Primitive collision shapes of the scene, as plain data, and their coal geometry."""

from __future__ import annotations

from dataclasses import dataclass, field

import coal
import numpy as np

#: kind -> meaning of `size`
SHAPE_KINDS = {
    "box": "half extents (hx, hy, hz) [m]",
    "sphere": "radius (r,) [m]",
    "cylinder": "radius and half length (r, h) [m], axis z",
    "capsule": "radius and half length (r, h) [m], axis z",
    "ellipsoid": "radii (rx, ry, rz) [m]",
}
_SIZE_LEN = {"box": 3, "sphere": 1, "cylinder": 2, "capsule": 2, "ellipsoid": 3}


@dataclass(frozen=True)
class Shape:
    """One primitive of a named scene body, posed in the world: T_world_shape (4, 4)."""

    name: str
    kind: str
    size: tuple[float, ...]
    T_world_shape: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        if self.kind not in SHAPE_KINDS:
            raise ValueError(f"shape {self.name}: kind must be one of {sorted(SHAPE_KINDS)}, got {self.kind!r}")
        size = tuple(float(s) for s in self.size)
        if len(size) < _SIZE_LEN[self.kind] or any(s <= 0 for s in size[: _SIZE_LEN[self.kind]]):
            raise ValueError(f"shape {self.name}: {self.kind} size is {SHAPE_KINDS[self.kind]}, got {self.size}")
        object.__setattr__(self, "size", size[: _SIZE_LEN[self.kind]])
        T = np.asarray(self.T_world_shape, dtype=float)
        if T.shape != (4, 4):
            raise ValueError(f"shape {self.name}: T_world_shape must be (4, 4), got {T.shape}")
        object.__setattr__(self, "T_world_shape", T)

    def coal_geometry(self) -> coal.CollisionGeometry:
        s = self.size
        if self.kind == "box":
            return coal.Box(2 * s[0], 2 * s[1], 2 * s[2])
        if self.kind == "sphere":
            return coal.Sphere(s[0])
        if self.kind == "cylinder":
            return coal.Cylinder(s[0], 2 * s[1])
        if self.kind == "capsule":
            return coal.Capsule(s[0], 2 * s[1])
        return coal.Ellipsoid(*s)

    @property
    def bounding_radius(self) -> float:
        """The radius [m] of a sphere about the shape's origin that holds all of it."""
        s = self.size
        if self.kind == "box":
            return float(np.linalg.norm(s))
        if self.kind == "cylinder":
            return float(np.hypot(s[0], s[1]))
        if self.kind == "capsule":
            return s[0] + s[1]
        return max(s)

    def moved(self, T_new_old: np.ndarray) -> "Shape":
        """The same shape with its pose premultiplied by T_new_old (4, 4)."""
        return Shape(self.name, self.kind, self.size, T_new_old @ self.T_world_shape)


def box_shape(name: str, center: np.ndarray, half_extents: np.ndarray) -> Shape:
    """An axis-aligned box (convenience for tests and fixtures)."""
    T = np.eye(4)
    T[:3, 3] = center
    return Shape(name, "box", tuple(half_extents), T)
