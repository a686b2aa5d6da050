"""CleanTrash: put every piece of trash on the table into the bin.

1-3 crumpled-paper wads (a squashed box with two smaller, twisted lumps on top)
lie at random places and yaws;
the bin is an open box. With `obstacles`, a flower pot (pot + stem + foliage,
dynamic, top-heavy: it can topple) stands on the straight path between the trash
and the bin; touching it or moving it more than 5 mm disturbs it.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from coa_hybrid.sim.scene import TABLE_TOP_Z, world_geom, yaw_quat
from coa_hybrid.tasks.base import Instructions, PickPlace, PlacementRegion, Task, object_position, register

BIN = "bin"
POT = "flower_pot"
BIN_INNER_HALF = 0.09  # [m]
BIN_WALL_HALF_THICKNESS = 0.004
BIN_HEIGHT = 0.11
POT_RADIUS = 0.055
POT_HEIGHT = 0.12
FOLIAGE_RADIUS = 0.05
FOLIAGE_Z = 0.23  # centre above the table [m]
TRASH_REGION = ((0.38, 0.62), (-0.34, -0.04))  # x and y ranges [m]
BIN_REGION = ((0.42, 0.58), (0.26, 0.36))
TRASH_COLOURS = ((0.93, 0.93, 0.88, 1), (0.85, 0.80, 0.62, 1), (0.75, 0.85, 0.95, 1))


@dataclass(frozen=True)
class TrashItem:
    """A wad: a core box of half extents `half` [m] at `xy`, rotated `yaw` [rad], with lumps
    (dx, dy, half, twist) on top: boxes of half extent `half` turned by `twist` [rad] about z."""

    name: str
    xy: tuple[float, float]
    yaw: float
    half: tuple[float, float, float]
    lumps: tuple[tuple[float, float, float, float], ...]
    rgba: tuple[float, float, float, float]

    @property
    def radius(self) -> float:
        """Half height of the core: the grasp height above the table [m]."""
        return self.half[2]


@dataclass(frozen=True)
class CleanTrashLayout:
    trash: tuple[TrashItem, ...]
    bin_xy: tuple[float, float]
    pot_xy: tuple[float, float] | None


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * ab)))


@register
class CleanTrash(Task):
    name = "CleanTrash"
    description = "trash into the bin; --obstacles adds a flower pot that must not be touched"
    time_limit = 90.0

    def try_layout(self, rng: np.random.Generator) -> CleanTrashLayout | None:
        bin_xy = np.array([rng.uniform(*BIN_REGION[0]), rng.uniform(*BIN_REGION[1])])
        n = int(rng.integers(1, 4))
        items: list[TrashItem] = []
        for i in range(n):
            for _ in range(100):
                xy = np.array([rng.uniform(*TRASH_REGION[0]), rng.uniform(*TRASH_REGION[1])])
                if all(np.linalg.norm(xy - np.array(t.xy)) > 0.10 for t in items):
                    break
            else:
                return None
            half = (float(rng.uniform(0.016, 0.021)), float(rng.uniform(0.016, 0.021)), float(rng.uniform(0.014, 0.018)))
            lumps = []
            for sign in (-1.0, 1.0):
                dx, dy = sign * 0.35 * half[0], float(rng.uniform(-0.15, 0.15)) * half[1]
                # a lump never overhangs the core: the fingers close on the core's flat faces
                hb = 0.9 * min(half[0] - abs(dx), half[1] - abs(dy)) / np.sqrt(2.0)
                lumps.append((dx, dy, float(hb), float(rng.uniform(0.3, 1.2))))
            items.append(TrashItem(f"trash_{i}", (float(xy[0]), float(xy[1])), float(rng.uniform(-np.pi, np.pi)),
                                   half, tuple(lumps), TRASH_COLOURS[i]))
        pot_xy = None
        if self.obstacles:
            centroid = np.mean([t.xy for t in items], axis=0)
            for _ in range(100):
                f = rng.uniform(0.45, 0.6)
                lateral = rng.uniform(-0.025, 0.025)
                d = bin_xy - centroid
                normal = np.array([-d[1], d[0]]) / (np.linalg.norm(d) + 1e-12)
                p = centroid + f * d + lateral * normal
                far_from_trash = all(np.linalg.norm(p - np.array(t.xy)) > POT_RADIUS + 0.115 for t in items)
                far_from_bin = np.max(np.abs(p - bin_xy)) > BIN_INNER_HALF + POT_RADIUS + 0.04
                # the forearm reaches each item from the base: keep the pot out of that corridor
                off_reach = all(_segment_distance(p, np.zeros(2), np.array(t.xy)) > POT_RADIUS + 0.10 for t in items)
                if far_from_trash and far_from_bin and off_reach:
                    pot_xy = (float(p[0]), float(p[1]))
                    break
            else:
                return None
            # it must stand on the straight trash-to-bin line of at least one item
            if not any(_segment_distance(np.array(pot_xy), np.array(t.xy), bin_xy) < POT_RADIUS for t in items):
                return None
        return CleanTrashLayout(tuple(items), (float(bin_xy[0]), float(bin_xy[1])), pot_xy)

    def build_scene(self, spec: mujoco.MjSpec, layout: CleanTrashLayout) -> None:
        wb = spec.worldbody
        box, sphere, cyl = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CYLINDER
        bx, by = layout.bin_xy
        bin_body = wb.add_body(name=BIN, pos=[bx, by, TABLE_TOP_Z])
        grey = [0.35, 0.38, 0.42, 1]
        t, h, a = BIN_WALL_HALF_THICKNESS, BIN_HEIGHT / 2, BIN_INNER_HALF + BIN_WALL_HALF_THICKNESS
        world_geom(bin_body, BIN, "floor", type=box, size=[a + t, a + t, t], pos=[0, 0, t], rgba=grey)
        for k, (px, py, sx, sy) in enumerate([(a, 0, t, a + t), (-a, 0, t, a + t), (0, a, a + t, t), (0, -a, a + t, t)]):
            world_geom(bin_body, BIN, f"wall{k}", type=box, size=[sx, sy, h], pos=[px, py, h], rgba=grey)
        for item in layout.trash:
            body = wb.add_body(name=item.name, pos=[item.xy[0], item.xy[1], TABLE_TOP_Z + item.half[2]],
                               quat=yaw_quat(item.yaw))
            body.add_freejoint(name=f"{item.name}_free")
            kw = dict(rgba=list(item.rgba), density=250.0, friction=[1.0, 0.02, 0.001], condim=4)
            world_geom(body, item.name, "core", type=box, size=list(item.half), **kw)
            for k, (dx, dy, hb, twist) in enumerate(item.lumps):
                world_geom(body, item.name, f"lump{k}", type=box, size=[hb, hb, 0.6 * hb],
                           pos=[dx, dy, item.half[2]], quat=yaw_quat(twist), **kw)
        if layout.pot_xy is not None:
            px, py = layout.pot_xy
            pot = wb.add_body(name=POT, pos=[px, py, TABLE_TOP_Z])
            pot.add_freejoint(name=f"{POT}_free")
            terracotta, green = [0.72, 0.36, 0.22, 1], [0.20, 0.55, 0.22, 1]
            world_geom(pot, POT, "pot", type=cyl, size=[POT_RADIUS, POT_HEIGHT / 2, 0], pos=[0, 0, POT_HEIGHT / 2],
                       rgba=terracotta, density=500.0)
            stem_half = (FOLIAGE_Z - POT_HEIGHT) / 2
            world_geom(pot, POT, "stem", type=cyl, size=[0.01, stem_half, 0], pos=[0, 0, POT_HEIGHT + stem_half],
                       rgba=green, density=300.0)
            world_geom(pot, POT, "foliage", type=sphere, size=[FOLIAGE_RADIUS, 0, 0], pos=[0, 0, FOLIAGE_Z],
                       rgba=green, density=150.0)

    def instructions(self, layout: CleanTrashLayout) -> Instructions:
        several = len(layout.trash) > 1
        plain = ("put all the trash in the bin", "throw the paper balls into the bin") if several else (
            "put the trash in the bin", "throw the paper ball into the bin")
        if layout.pot_xy is not None:
            plain = plain + ("put the trash in the bin without touching the flower pot",)
        return Instructions(plain=plain, vague=("clean the table", "tidy up the table"))

    def manipulands(self, layout: CleanTrashLayout) -> tuple[str, ...]:
        return tuple(t.name for t in layout.trash)

    def protected(self, layout: CleanTrashLayout) -> tuple[str, ...]:
        return (POT,) if layout.pot_xy is not None else ()

    def object_label(self, obj: str) -> str:
        return "trash" if obj.startswith("trash_") else obj.replace("_", " ")

    def placement_region(self, layout: CleanTrashLayout, obj: str) -> PlacementRegion:
        item = next(t for t in layout.trash if t.name == obj)
        floor_top = TABLE_TOP_Z + 2 * BIN_WALL_HALF_THICKNESS
        return PlacementRegion(BIN, layout.bin_xy, (BIN_INNER_HALF, BIN_INNER_HALF), floor_top + item.half[2])

    def in_bin(self, model: mujoco.MjModel, data: mujoco.MjData, layout: CleanTrashLayout, obj: str) -> bool:
        p = object_position(model, data, obj)
        bx, by = layout.bin_xy
        inside_xy = abs(p[0] - bx) < BIN_INNER_HALF and abs(p[1] - by) < BIN_INNER_HALF
        return bool(inside_xy and TABLE_TOP_Z < p[2] < TABLE_TOP_Z + BIN_HEIGHT)

    def success(self, model: mujoco.MjModel, data: mujoco.MjData, layout: CleanTrashLayout) -> bool:
        return all(self.in_bin(model, data, layout, t.name) for t in layout.trash)

    def pick_place_goals(self, model: mujoco.MjModel, data: mujoco.MjData, layout: CleanTrashLayout) -> list[PickPlace]:
        left = [t for t in layout.trash if not self.in_bin(model, data, layout, t.name)]
        bx, by = layout.bin_xy
        release = (bx, by, TABLE_TOP_Z + BIN_HEIGHT + 0.09)
        # nearest to the bin first: its transfer is the shortest
        left.sort(key=lambda t: np.hypot(t.xy[0] - bx, t.xy[1] - by))
        return [PickPlace(t.name, release) for t in left]
