"""WipeWater: pick up the sponge and wipe the water spots off the table, right to left, touching
none of the things standing there.

A sponge (a soft-looking box) lies on the robot's right at a random place and yaw. Three to five
water spots (thin discs that collide with nothing) lie along a strip running right to left (y up)
in front of the robot; one object (a vase, a cup or a box) stands beside the strip, two or three
with `obstacles`. A spot is wiped when the sponge, touching the table, covers its centre; the task
succeeds when every spot is wiped. Touching or moving a standing object disturbs it. Ranges in
metres, in the robot's frame (x forward, y left, the table top at z = 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from coa_hybrid.sim.scene import TABLE, TABLE_TOP_Z, world_geom, yaw_quat
from coa_hybrid.sim.variants import BACKGROUND_CONTYPE
from coa_hybrid.tasks.base import Instructions, PickPlace, PlacementRegion, Task, register

SPONGE, WATER = "sponge", "water"
SPONGE_REGION = ((0.40, 0.54), (-0.40, -0.30))  # x and y ranges of the sponge's centre
#: the strip: its line's x, where it starts (its right end's y) and how long it runs to the left
STRIP_X, STRIP_START, STRIP_LENGTH = (0.46, 0.58), (-0.20, -0.14), (0.24, 0.34)
#: spots: how many, radius, how far a centre lies off the strip's line
SPOTS, SPOT_RADIUS, SPOT_OFFSET = (3, 5), (0.018, 0.028), 0.010
SPOT_HALF_HEIGHT = 0.0005
#: the sponge's half extents: its footprint covers the strip at any yaw (min half extent > SPOT_OFFSET)
SPONGE_HALF = ((0.036, 0.044), (0.026, 0.030), 0.02)
#: the standing objects: kind, radius or half side [m], half height range [m], colour
STANDING = (("vase", 0.04, (0.07, 0.10), (0.25, 0.45, 0.70, 1)), ("cup", 0.035, (0.04, 0.05), (0.90, 0.90, 0.85, 1)),
            ("box", 0.035, (0.03, 0.05), (0.60, 0.35, 0.20, 1)))
#: a standing object keeps this from the strip's line beyond its own size (the hand spans ~0.2 m)
STAND_OFF = (0.13, 0.19)
#: the hand presses the sponge this far into the table while it wipes [m], starts and ends the
#: sweep this far beyond the strip's ends, and rises this far when it lets go
PRESS, OVERRUN, RETREAT = 0.003, 0.015, 0.08
#: the geom group a wiped spot moves to (MuJoCo's renderer hides groups 3-5 by default)
WIPED_GROUP = 3


@dataclass(frozen=True)
class Spot:
    xy: tuple[float, float]
    radius: float


@dataclass(frozen=True)
class Standing:
    name: str
    kind: str
    xy: tuple[float, float]
    size: float  # radius (vase, cup) or half side (box) [m]
    half_height: float
    rgba: tuple[float, float, float, float]


@dataclass(frozen=True)
class WipeWaterLayout:
    sponge_xy: tuple[float, float]
    sponge_yaw: float
    sponge_half: tuple[float, float, float]
    strip: tuple[tuple[float, float], tuple[float, float]]  # the line's right and left ends (xy)
    spots: tuple[Spot, ...]
    standing: tuple[Standing, ...]


def spot_geoms(model: mujoco.MjModel, layout: WipeWaterLayout) -> list[int]:
    return [model.geom(f"{WATER}/spot{i}").id for i in range(len(layout.spots))]


def footprint_covers(centre: np.ndarray, yaw: float, half_xy: tuple[float, float], points: np.ndarray) -> np.ndarray:
    """(N,) bool: points (N, 2) inside a box footprint at `centre` (2,), turned by `yaw`, half extents half_xy."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = np.atleast_2d(points) - centre
    local = d @ np.array([[c, -s], [s, c]])
    return np.all(np.abs(local) <= half_xy, axis=1)


@register
class WipeWater(Task):
    name = "WipeWater"
    description = "the water spots wiped off with the sponge, right to left, touching none of the things standing there; " \
                  "--obstacles: 2-3 of them (else 1)"
    time_limit = 60.0

    def try_layout(self, rng: np.random.Generator) -> WipeWaterLayout | None:
        half = (float(rng.uniform(*SPONGE_HALF[0])), float(rng.uniform(*SPONGE_HALF[1])), SPONGE_HALF[2])
        sponge = (float(rng.uniform(*SPONGE_REGION[0])), float(rng.uniform(*SPONGE_REGION[1])))
        x, y0 = float(rng.uniform(*STRIP_X)), float(rng.uniform(*STRIP_START))
        y1 = y0 + float(rng.uniform(*STRIP_LENGTH))
        n = int(rng.integers(SPOTS[0], SPOTS[1] + 1))
        r = rng.uniform(*SPOT_RADIUS, size=n)
        ys = np.linspace(y0, y1, n) + rng.uniform(-0.01, 0.01, size=n)
        spots = tuple(Spot((float(x + rng.uniform(-SPOT_OFFSET, SPOT_OFFSET)), float(yi)), float(ri)) for yi, ri in zip(ys, r))
        standing: list[Standing] = []
        for i in range(int(rng.integers(2, 4)) if self.obstacles else 1):
            kind, size, hh, rgba = STANDING[int(rng.integers(len(STANDING)))]
            for _ in range(100):
                # in front of the strip or behind it; a vase, as tall as the wrist above the sponge, in front
                side = 1.0 if rng.uniform() < 0.5 or kind == "vase" else -1.0
                xy = np.array([x + side * (size + rng.uniform(*STAND_OFF)), rng.uniform(y0 - 0.04, y1 + 0.04)])
                clear = all(np.hypot(*(xy - np.array(o.xy))) > o.size + size + 0.06 for o in standing)
                if clear and np.hypot(*(xy - np.array(sponge))) > size + 0.16 and 0.30 <= xy[0] <= 0.78:
                    break
            else:
                return None
            standing.append(Standing(f"{kind}_{i}", kind, (float(xy[0]), float(xy[1])), size,
                                     float(rng.uniform(*hh)), rgba))
        return WipeWaterLayout(sponge, float(rng.uniform(-np.pi, np.pi)), half, ((x, y0), (x, y1)), spots,
                               tuple(standing))

    def build_scene(self, spec: mujoco.MjSpec, layout: WipeWaterLayout) -> None:
        wb = spec.worldbody
        box, cyl = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER
        water = wb.add_body(name=WATER, pos=[0, 0, TABLE_TOP_Z])
        for i, s in enumerate(layout.spots):  # seen, never touched: no contact (the background's bit)
            g = water.add_geom(name=f"{WATER}/spot{i}", type=cyl, size=[s.radius, SPOT_HALF_HEIGHT, 0],
                               pos=[s.xy[0], s.xy[1], SPOT_HALF_HEIGHT + 0.0003], rgba=[0.35, 0.6, 0.95, 0.75])
            g.contype, g.conaffinity = BACKGROUND_CONTYPE, 0
        hx, hy, hz = layout.sponge_half
        body = wb.add_body(name=SPONGE, pos=[*layout.sponge_xy, TABLE_TOP_Z + hz], quat=yaw_quat(layout.sponge_yaw))
        body.add_freejoint(name=f"{SPONGE}_free")
        world_geom(body, SPONGE, "foam", type=box, size=[hx, hy, 0.75 * hz], pos=[0, 0, 0.25 * hz],
                   rgba=[0.95, 0.85, 0.25, 1], density=150.0, friction=[0.5, 0.01, 0.001], condim=4)
        world_geom(body, SPONGE, "scourer", type=box, size=[hx, hy, 0.25 * hz], pos=[0, 0, -0.75 * hz],
                   rgba=[0.20, 0.55, 0.30, 1], density=150.0, friction=[0.5, 0.01, 0.001], condim=4)
        for o in layout.standing:
            b = wb.add_body(name=o.name, pos=[*o.xy, TABLE_TOP_Z + o.half_height])
            b.add_freejoint(name=f"{o.name}_free")
            kw = dict(rgba=list(o.rgba), density=600.0, friction=[1.0, 0.02, 0.001])
            if o.kind == "box":
                world_geom(b, o.name, "body", type=box, size=[o.size, o.size, o.half_height], **kw)
            else:
                world_geom(b, o.name, "body", type=cyl, size=[o.size, o.half_height, 0], **kw)

    def instructions(self, layout: WipeWaterLayout) -> Instructions:
        plain = ("wipe the water off the table with the sponge", "use the sponge to wipe up the water",
                 "wipe the water from right to left with the sponge")
        return Instructions(plain=plain, vague=("clean up the spill", "the table is wet"))

    def manipulands(self, layout: WipeWaterLayout) -> tuple[str, ...]:
        return (SPONGE,)

    def protected(self, layout: WipeWaterLayout) -> tuple[str, ...]:
        return tuple(o.name for o in layout.standing)

    def object_label(self, obj: str) -> str:
        return obj.split("_")[0]

    def placement_region(self, layout: WipeWaterLayout, obj: str) -> PlacementRegion:
        """The wet strip: where the sponge goes."""
        (x, y0), (_, y1) = layout.strip
        return PlacementRegion(WATER, (x, (y0 + y1) / 2), (SPOT_OFFSET, (y1 - y0) / 2), TABLE_TOP_Z + layout.sponge_half[2])

    def wiped(self, model: mujoco.MjModel, layout: WipeWaterLayout) -> list[bool]:
        return [bool(model.geom_group[g] == WIPED_GROUP) for g in spot_geoms(model, layout)]

    def after_step(self, model: mujoco.MjModel, data: mujoco.MjData, layout: WipeWaterLayout) -> None:
        """Wipe the spots the sponge covers while it touches the table."""
        sponge, table = model.body(SPONGE).id, model.geom(f"{TABLE}/top").id  # the table is fused into the world
        if not any(table in (c.geom1, c.geom2) and sponge in (model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2])
                   for c in data.contact[: data.ncon]):
            return
        R = data.xmat[sponge].reshape(3, 3)
        if R[2, 2] < 0.9:  # on its side or edge: not wiping
            return
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
        centres = np.array([s.xy for s in layout.spots])
        covered = footprint_covers(data.xpos[sponge][:2], yaw, layout.sponge_half[:2], centres)
        for g, hit in zip(spot_geoms(model, layout), covered):
            if hit:
                model.geom_group[g] = WIPED_GROUP

    def outcome_checks(self, model: mujoco.MjModel, data: mujoco.MjData, layout: WipeWaterLayout
                       ) -> list[tuple[str, bool, str]]:
        return [(f"wiped[spot{i}]", done, f"water spot {i} at ({s.xy[0]:.3f}, {s.xy[1]:.3f}) m: "
                 + ("wiped" if done else "still wet")) for i, (s, done) in enumerate(zip(layout.spots, self.wiped(model, layout)))]

    def success(self, model: mujoco.MjModel, data: mujoco.MjData, layout: WipeWaterLayout) -> bool:
        return all(self.wiped(model, layout))

    def pick_place_goals(self, model: mujoco.MjModel, data: mujoco.MjData, layout: WipeWaterLayout) -> list[PickPlace]:
        if self.success(model, data, layout):
            return []
        (x, y0), (_, y1) = layout.strip
        line = ((x, y0 - OVERRUN), (x, y1 + OVERRUN))  # right to left
        end = (x, y1 + OVERRUN, TABLE_TOP_Z + layout.sponge_half[2])
        return [PickPlace(SPONGE, end, retreat=RETREAT, sweep=line, press=PRESS)]
