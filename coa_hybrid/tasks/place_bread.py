"""PlaceBread: put the bread on an empty spot of the plate, touching none of the fruit on it.

A loaf (a box with a rounded top: two boxes) lies at a random place and yaw on the robot's right;
a plate (fixed, a flat cylinder with a rim) stands on its left with fruit on it at random spots:
one fruit, or with `obstacles` two or three (apples, oranges, plums: spheres that do not roll,
rolling friction). The bread must end resting on the plate, touching no fruit; moving a fruit
by more than 5 mm (or the robot touching one) disturbs it. Ranges in metres, in the robot's frame
(x forward, y left, the table top at z = 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from coa_hybrid.sim.scene import TABLE_TOP_Z, world_geom, yaw_quat
from coa_hybrid.tasks.base import Instructions, PickPlace, PlacementRegion, Task, object_position, register

BREAD, PLATE = "bread", "plate"
BREAD_REGION = ((0.40, 0.60), (-0.32, -0.08))  # x and y ranges of the loaf's centre
PLATE_REGION = ((0.46, 0.58), (0.14, 0.28))
PLATE_RADIUS, PLATE_HALF_HEIGHT, RIM = 0.13, 0.005, 0.008
PLATE_TOP = TABLE_TOP_Z + 2 * PLATE_HALF_HEIGHT
#: the fruit: name, radius [m], colour
FRUITS = (("apple", 0.030, (0.78, 0.12, 0.12, 1)), ("orange", 0.032, (0.95, 0.55, 0.10, 1)),
          ("plum", 0.022, (0.42, 0.15, 0.45, 1)))
#: what the bread's footprint keeps from a fruit's side, and from the plate's edge, when its spot is chosen
SPOT_CLEARANCE = 0.015
#: the open fingers reach this far from the TCP [m]: the footprint is never smaller
FINGER_REACH = 0.055
#: the TCP opens this far above the bread's resting grasp height (it drops onto the plate), then
#: rises this far straight up
RELEASE_GAP, RETREAT = 0.016, 0.08
#: what the loaf keeps from the rim when its spot is chosen (beyond the rim itself) [m]
RIM_CLEARANCE = 0.012
#: the bread counts as on the plate when its centre lies this far inside the plate's edge, at most this high
ON_PLATE_INSET, ON_PLATE_MAX_Z = 0.02, 0.06


@dataclass(frozen=True)
class Fruit:
    name: str
    kind: str
    xy: tuple[float, float]
    radius: float
    rgba: tuple[float, float, float, float]


@dataclass(frozen=True)
class PlaceBreadLayout:
    bread_xy: tuple[float, float]
    bread_yaw: float
    bread_half: tuple[float, float, float]
    plate_xy: tuple[float, float]
    fruits: tuple[Fruit, ...]
    spot_xy: tuple[float, float]  # the empty spot the expert puts the bread on (the most room)


def footprint_radius(half: tuple[float, float, float]) -> float:
    """The radius of the circle the loaf, or the open fingers holding it, cover at any yaw [m]."""
    return max(float(np.hypot(half[0], half[1])), FINGER_REACH)


def best_spot(plate_xy: np.ndarray, fruits: tuple[Fruit, ...], reach: float) -> tuple[np.ndarray, float]:
    """The point of the plate (its centre within `PLATE_RADIUS - reach`) farthest from every fruit's
    side, on a 5 mm grid, and that room [m]: a circle of radius room - SPOT_CLEARANCE fits there."""
    r = PLATE_RADIUS - reach
    g = np.arange(-r, r + 1e-9, 0.005)
    pts = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    pts = plate_xy + pts[np.hypot(pts[:, 0], pts[:, 1]) <= r]
    room = np.full(len(pts), np.inf)
    for f in fruits:
        room = np.minimum(room, np.hypot(*(pts - np.array(f.xy)).T) - f.radius)
    i = int(np.argmax(room))
    return pts[i], float(room[i])


@register
class PlaceBread(Task):
    name = "PlaceBread"
    description = "the bread onto an empty spot of the plate, touching no fruit; --obstacles: 2-3 fruits (else 1)"
    time_limit = 60.0  # one object to move (CleanTrash: up to three)

    def try_layout(self, rng: np.random.Generator) -> PlaceBreadLayout | None:
        half = (float(rng.uniform(0.040, 0.050)), float(rng.uniform(0.022, 0.027)), float(rng.uniform(0.018, 0.024)))
        bread = (float(rng.uniform(*BREAD_REGION[0])), float(rng.uniform(*BREAD_REGION[1])))
        plate = np.array([rng.uniform(*PLATE_REGION[0]), rng.uniform(*PLATE_REGION[1])])
        n = int(rng.integers(2, 4)) if self.obstacles else 1
        fruits: list[Fruit] = []
        for i in range(n):
            kind, radius, rgba = FRUITS[int(rng.integers(len(FRUITS)))]
            for _ in range(100):
                a, d = rng.uniform(-np.pi, np.pi), np.sqrt(rng.uniform(0, 1)) * (PLATE_RADIUS - radius - RIM)
                xy = plate + d * np.array([np.cos(a), np.sin(a)])
                if all(np.hypot(*(xy - np.array(f.xy))) > f.radius + radius + 0.01 for f in fruits):
                    break
            else:
                return None
            fruits.append(Fruit(f"{kind}_{i}", kind, (float(xy[0]), float(xy[1])), radius, rgba))
        reach = footprint_radius(half) + SPOT_CLEARANCE
        spot, room = best_spot(plate, tuple(fruits), reach - SPOT_CLEARANCE + RIM + RIM_CLEARANCE)
        if room < reach:
            return None  # no empty spot for the loaf: draw again
        return PlaceBreadLayout(bread, float(rng.uniform(-np.pi, np.pi)), half, (float(plate[0]), float(plate[1])),
                                tuple(fruits), (float(spot[0]), float(spot[1])))

    def build_scene(self, spec: mujoco.MjSpec, layout: PlaceBreadLayout) -> None:
        wb = spec.worldbody
        box, sphere, cyl = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CYLINDER
        px, py = layout.plate_xy
        plate = wb.add_body(name=PLATE, pos=[px, py, TABLE_TOP_Z])
        white = [0.93, 0.93, 0.90, 1]
        world_geom(plate, PLATE, "base", type=cyl, size=[PLATE_RADIUS, PLATE_HALF_HEIGHT, 0],
                   pos=[0, 0, PLATE_HALF_HEIGHT], rgba=white)
        for k in range(12):  # the rim: low boxes around the edge
            a = 2 * np.pi * k / 12
            world_geom(plate, PLATE, f"rim{k}", type=box, size=[0.004, 0.035, RIM / 2],
                       pos=[(PLATE_RADIUS - 0.004) * np.cos(a), (PLATE_RADIUS - 0.004) * np.sin(a),
                            2 * PLATE_HALF_HEIGHT + RIM / 2], quat=yaw_quat(a), rgba=white)
        bx, by = layout.bread_xy
        hx, hy, hz = layout.bread_half
        body = wb.add_body(name=BREAD, pos=[bx, by, TABLE_TOP_Z + hz], quat=yaw_quat(layout.bread_yaw))
        body.add_freejoint(name=f"{BREAD}_free")
        crust = dict(rgba=[0.76, 0.52, 0.25, 1], density=300.0, friction=[1.0, 0.02, 0.001], condim=4)
        world_geom(body, BREAD, "loaf", type=box, size=[hx, hy, hz], **crust)
        world_geom(body, BREAD, "top", type=box, size=[0.85 * hx, 0.7 * hy, 0.25 * hz], pos=[0, 0, hz], **crust)
        for f in layout.fruits:
            fb = wb.add_body(name=f.name, pos=[f.xy[0], f.xy[1], PLATE_TOP + f.radius])
            fb.add_freejoint(name=f"{f.name}_free")
            world_geom(fb, f.name, "flesh", type=sphere, size=[f.radius, 0, 0], rgba=list(f.rgba), density=900.0,
                       condim=6, friction=[1.0, 0.05, 0.02])

    def instructions(self, layout: PlaceBreadLayout) -> Instructions:
        plain = ("put the bread on the plate", "place the bread on an empty spot of the plate",
                 "put the bread on the plate without touching the fruit")
        return Instructions(plain=plain, vague=("serve the bread", "set the bread out for breakfast"))

    def manipulands(self, layout: PlaceBreadLayout) -> tuple[str, ...]:
        return (BREAD,)

    def protected(self, layout: PlaceBreadLayout) -> tuple[str, ...]:
        return tuple(f.name for f in layout.fruits)

    def object_label(self, obj: str) -> str:
        return obj.split("_")[0]

    def placement_region(self, layout: PlaceBreadLayout, obj: str) -> PlacementRegion:
        r = (PLATE_RADIUS - footprint_radius(layout.bread_half)) / np.sqrt(2.0)  # the square inside the reach
        return PlacementRegion(PLATE, layout.plate_xy, (float(r), float(r)), PLATE_TOP + layout.bread_half[2])

    def on_plate(self, model: mujoco.MjModel, data: mujoco.MjData, layout: PlaceBreadLayout) -> bool:
        p = object_position(model, data, BREAD)
        inside = np.hypot(p[0] - layout.plate_xy[0], p[1] - layout.plate_xy[1]) < PLATE_RADIUS - ON_PLATE_INSET
        return bool(inside and PLATE_TOP < p[2] < PLATE_TOP + ON_PLATE_MAX_Z)

    def touching_fruit(self, model: mujoco.MjModel, data: mujoco.MjData, layout: PlaceBreadLayout) -> list[str]:
        """The fruit the bread touches now."""
        bread = model.body(BREAD).id
        fruit = {model.body(f.name).id: f.name for f in layout.fruits}
        out = set()
        for c in data.contact[: data.ncon]:
            a, b = model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2]
            if bread in (a, b) and (a in fruit or b in fruit):
                out.add(fruit[a if a in fruit else b])
        return sorted(out)

    def success(self, model: mujoco.MjModel, data: mujoco.MjData, layout: PlaceBreadLayout) -> bool:
        return self.on_plate(model, data, layout) and not self.touching_fruit(model, data, layout)

    def pick_place_goals(self, model: mujoco.MjModel, data: mujoco.MjData, layout: PlaceBreadLayout) -> list[PickPlace]:
        if self.on_plate(model, data, layout):
            return []
        x, y = layout.spot_xy
        return [PickPlace(BREAD, (x, y, PLATE_TOP + layout.bread_half[2] + RELEASE_GAP), retreat=RETREAT)]
