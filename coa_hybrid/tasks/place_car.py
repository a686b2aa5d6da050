"""PlaceCar: put the toy car into the drawer and close it (open it first if it is closed).

A drawer unit (a heavy cabinet standing free on the table, its drawer on a damped slide joint,
pulled out towards the robot by a tab on its front) stands on the robot's left; a toy car (a body,
a cabin, four wheels) lies on the right at a random place and yaw. The drawer starts closed or
open. The task succeeds when the car lies in the drawer and the drawer is closed; moving the
cabinet by more than 5 mm, or the robot touching it, disturbs it (the drawer and the car may be
touched). With `obstacles`, a mug stands between the car and the drawer unit (protected too).
Ranges in metres, in the robot's frame (x forward, y left, the table top at z = 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from coa_hybrid.sim.scene import TABLE_TOP_Z, world_geom, yaw_quat
from coa_hybrid.tasks.base import Instructions, PickPlace, PlacementRegion, Slide, Task, object_position, register
from coa_hybrid.tasks.parts import add_standing_cylinder

CAR, DRAWER, UNIT, MUG = "car", "drawer", "drawer_unit", "mug"
UNIT_REGION = ((0.60, 0.66), (0.16, 0.26))  # the cabinet's centre
CAR_REGION = ((0.40, 0.56), (-0.32, -0.10))
#: the cabinet's outer half extents and wall half thickness; the drawer's tray inside it
UNIT_HALF, WALL = (0.11, 0.125, 0.05), 0.005
TRAY_HALF = (0.10, 0.11, 0.02)  # outer, its bottom on the cabinet's floor
#: the drawer's front rises this far above its tray's walls
FRONT_RISE = 0.02
#: the top of the tray's bottom (on the cabinet's floor) [m]
TRAY_FLOOR = TABLE_TOP_Z + 2 * WALL + 2 * WALL
#: how far the drawer opens [m] (the slide's range), and how open counts as open / closed
TRAVEL, OPEN, CLOSED = 0.17, 0.15, 0.006
#: the tab on the drawer's front: how far it stands out, its half thickness (y), half height
TAB_OUT, TAB_HALF_Y, TAB_HALF_Z = 0.08, 0.006, 0.012
#: the tab's centre height (at the top of the drawer's front) [m]
TAB_Z = TABLE_TOP_Z + 2 * WALL + 2 * TRAY_HALF[2] + FRONT_RISE - TAB_HALF_Z
#: the hand closes on the tab (at the front's top) this far out from the front: its palm (a 5 cm
#: capsule about the closing axis) stays clear of the cabinet's top; a push goes this far past closed
GRIP_OUT, OVERSHOOT = 0.065, 0.004
#: the car: chassis half extents, wheel radius
CAR_HALF, WHEEL = (0.045, 0.022, 0.010), 0.013
#: the car is dropped with the TCP this far above the cabinet's top (the palm, a 5 cm capsule
#: 2.3 cm above the TCP, clear of it at any wrist yaw); a hand that lets go of the tab rises this far
RELEASE_ABOVE, RETREAT = 0.012, 0.08
MUG_RADIUS, MUG_HALF_HEIGHT = 0.035, 0.05
#: the mug stands this far from the car beyond its radius (the hand reaches 0.125 m along its fingers' axis)
MUG_CLEARANCE = 0.16


@dataclass(frozen=True)
class PlaceCarLayout:
    unit_xy: tuple[float, float]
    car_xy: tuple[float, float]
    car_yaw: float
    car_rgba: tuple[float, float, float, float]
    start_open: bool
    mug_xy: tuple[float, float] | None


def front_x(unit_xy: tuple[float, float]) -> float:
    """The closed drawer's front face (x) [m] for the cabinet at `unit_xy`; the open drawer's is this
    less its opening."""
    return unit_xy[0] - UNIT_HALF[0] + WALL


@register
class PlaceCar(Task):
    name = "PlaceCar"
    description = "the toy car into the drawer, then the drawer closed (opened first when it is closed); " \
                  "--obstacles: a mug in the way"
    time_limit = 90.0  # up to three skills: pull, pick and place, push

    def try_layout(self, rng: np.random.Generator) -> PlaceCarLayout | None:
        unit = (float(rng.uniform(*UNIT_REGION[0])), float(rng.uniform(*UNIT_REGION[1])))
        car = (float(rng.uniform(*CAR_REGION[0])), float(rng.uniform(*CAR_REGION[1])))
        rgba = ((0.85, 0.15, 0.12, 1), (0.15, 0.35, 0.85, 1), (0.95, 0.75, 0.10, 1))[int(rng.integers(3))]
        start_open = bool(rng.uniform() < 0.5)
        yaw = float(rng.uniform(-np.pi, np.pi))
        mug = None
        if self.obstacles:  # between the car and the drawer's front, off the car's straight way there
            f = rng.uniform(0.35, 0.65)
            front = np.array([front_x(unit) - OPEN - 0.02, unit[1] - 0.02])
            p = np.array(car) + f * (front - np.array(car)) + rng.uniform(-0.03, 0.03, 2)
            if np.hypot(*(p - np.array(car))) < MUG_RADIUS + MUG_CLEARANCE or p[1] > unit[1] - UNIT_HALF[1] - MUG_RADIUS - 0.10:
                return None
            mug = (float(p[0]), float(p[1]))
        return PlaceCarLayout(unit, car, yaw, rgba, start_open, mug)

    def build_scene(self, spec: mujoco.MjSpec, layout: PlaceCarLayout) -> None:
        wb = spec.worldbody
        box, cyl = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER
        ux, uy = layout.unit_xy
        hx, hy, hz = UNIT_HALF
        wood, light = [0.55, 0.38, 0.24, 1], [0.80, 0.68, 0.50, 1]
        unit = wb.add_body(name=UNIT, pos=[ux, uy, TABLE_TOP_Z])
        unit.add_freejoint(name=f"{UNIT}_free")
        kw = dict(rgba=wood, density=1500.0, friction=[1.0, 0.02, 0.001])
        for part, size, pos in (("floor", [hx, hy, WALL], [0, 0, WALL]), ("top", [hx, hy, WALL], [0, 0, 2 * hz - WALL]),
                                ("back", [WALL, hy, hz], [hx - WALL, 0, hz]), ("left", [hx, WALL, hz], [0, hy - WALL, hz]),
                                ("right", [hx, WALL, hz], [0, -hy + WALL, hz])):
            world_geom(unit, UNIT, part, type=box, size=size, pos=pos, **kw)
        tx, ty, tz = TRAY_HALF
        drawer = unit.add_body(name=DRAWER, pos=[-hx + tx + WALL, 0, 2 * WALL + tz])
        drawer.add_joint(name=f"{DRAWER}_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0],
                         range=[-TRAVEL, 0.0], damping=6.0, frictionloss=0.3, armature=0.05)
        kw = dict(rgba=light, density=500.0, friction=[0.8, 0.02, 0.001])
        for part, size, pos in (("bottom", [tx, ty, WALL], [0, 0, -tz + WALL]),
                                ("front", [WALL, ty + 0.008, tz + FRONT_RISE / 2], [-tx + WALL, 0, FRONT_RISE / 2]),
                                ("rear", [WALL, ty, tz], [tx - WALL, 0, 0]),
                                ("left", [tx, WALL, tz], [0, ty - WALL, 0]), ("right", [tx, WALL, tz], [0, -ty + WALL, 0])):
            world_geom(drawer, DRAWER, part, type=box, size=size, pos=pos, **kw)
        world_geom(drawer, DRAWER, "tab", type=box, size=[TAB_OUT / 2, TAB_HALF_Y, TAB_HALF_Z],
                   pos=[-tx - TAB_OUT / 2, 0, tz + FRONT_RISE - TAB_HALF_Z], rgba=[0.3, 0.3, 0.32, 1], density=500.0)
        cx, cy = layout.car_xy
        car = wb.add_body(name=CAR, pos=[cx, cy, TABLE_TOP_Z + WHEEL + CAR_HALF[2]], quat=yaw_quat(layout.car_yaw))
        car.add_freejoint(name=f"{CAR}_free")
        # the fingers close on the body's flat sides (the wheels sit under it): it must not pitch in the hand
        paint = dict(rgba=list(layout.car_rgba), density=400.0, friction=[1.0, 0.05, 0.001], condim=4)
        world_geom(car, CAR, "body", type=box, size=list(CAR_HALF), **paint)
        world_geom(car, CAR, "cabin", type=box, size=[0.55 * CAR_HALF[0], 0.8 * CAR_HALF[1], 0.008],
                   pos=[-0.005, 0, CAR_HALF[2] + 0.008], **paint)
        axle = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0]  # wheels turned about x: their axis along y
        for k, (dx, dy) in enumerate([(1, 1), (1, -1), (-1, 1), (-1, -1)]):
            world_geom(car, CAR, f"wheel{k}", type=cyl, size=[WHEEL, 0.005, 0], quat=axle,
                       pos=[dx * 0.65 * CAR_HALF[0], dy * (CAR_HALF[1] - 0.006), -CAR_HALF[2] + 0.001],
                       rgba=[0.1, 0.1, 0.1, 1], density=600.0, friction=[1.0, 0.02, 0.001])
        if layout.mug_xy is not None:
            add_standing_cylinder(spec, MUG, layout.mug_xy, radius=MUG_RADIUS, half_height=MUG_HALF_HEIGHT,
                                  rgba=[0.9, 0.9, 0.85, 1], density=500.0)

    def initial_state(self, model: mujoco.MjModel, data: mujoco.MjData, layout: PlaceCarLayout) -> None:
        """The drawer open at the start when the layout says so."""
        if layout.start_open:
            data.qpos[model.joint(f"{DRAWER}_slide").qposadr[0]] = -OPEN

    def opening(self, model: mujoco.MjModel, data: mujoco.MjData) -> float:
        """How far the drawer is out [m]."""
        return float(-data.qpos[model.joint(f"{DRAWER}_slide").qposadr[0]])

    def instructions(self, layout: PlaceCarLayout) -> Instructions:
        plain = ("put the car in the drawer and close it", "place the toy car into the drawer, then close the drawer")
        return Instructions(plain=plain, vague=("put the toy away", "tidy the car away"))

    def manipulands(self, layout: PlaceCarLayout) -> tuple[str, ...]:
        return (CAR, DRAWER)

    def protected(self, layout: PlaceCarLayout) -> tuple[str, ...]:
        return (UNIT,) + ((MUG,) if layout.mug_xy is not None else ())

    def placement_region(self, layout: PlaceCarLayout, obj: str) -> PlacementRegion:
        """The car: the open drawer's part out of the cabinet; the drawer: where its tab moves."""
        fx, uy = front_x(layout.unit_xy), layout.unit_xy[1]
        if obj == DRAWER:
            return PlacementRegion(DRAWER, (fx - GRIP_OUT - OPEN / 2, uy), (OPEN / 2 + 0.01, TAB_HALF_Y), TAB_Z,
                                   free=False)
        return PlacementRegion(DRAWER, (fx - OPEN / 2, uy), (OPEN / 2 - CAR_HALF[1] - 0.01, TRAY_HALF[1] - 0.05),
                               TRAY_FLOOR + WHEEL + CAR_HALF[2])

    def car_in_drawer(self, model: mujoco.MjModel, data: mujoco.MjData, layout: PlaceCarLayout) -> bool:
        """The car's centre inside the tray, below its walls' top."""
        p = object_position(model, data, CAR)
        d = data.xpos[model.body(DRAWER).id]
        inside = abs(p[0] - d[0]) < TRAY_HALF[0] - 2 * WALL and abs(p[1] - d[1]) < TRAY_HALF[1] - 2 * WALL
        return bool(inside and p[2] < d[2] + TRAY_HALF[2])

    def success(self, model: mujoco.MjModel, data: mujoco.MjData, layout: PlaceCarLayout) -> bool:
        return self.car_in_drawer(model, data, layout) and self.opening(model, data) < CLOSED

    def outcome_checks(self, model: mujoco.MjModel, data: mujoco.MjData, layout: PlaceCarLayout
                       ) -> list[tuple[str, bool, str]]:
        inside, opening = self.car_in_drawer(model, data, layout), self.opening(model, data)
        return [("car_in_drawer", inside, f"the car {'in' if inside else 'not in'} the drawer"),
                ("drawer_closed", opening < CLOSED, f"the drawer {opening * 1000:.0f} mm open (closed: < {CLOSED * 1000:.0f} mm)")]

    def pick_place_goals(self, model: mujoco.MjModel, data: mujoco.MjData, layout: PlaceCarLayout
                         ) -> list[PickPlace | Slide]:
        inside, opening = self.car_in_drawer(model, data, layout), self.opening(model, data)
        closed_x, uy, z = front_x(layout.unit_xy), layout.unit_xy[1], TAB_Z
        fx = closed_x - opening
        if inside:
            if opening < CLOSED:
                return []
            return [Slide(DRAWER, (fx - GRIP_OUT, uy, z), (closed_x - GRIP_OUT + OVERSHOOT, uy, z), 0.0, RETREAT,
                          carries=(CAR,))]
        pull = Slide(DRAWER, (fx - GRIP_OUT, uy, z), (closed_x - OPEN - GRIP_OUT, uy, z), 0.0, RETREAT)
        place = PickPlace(CAR, (closed_x - OPEN / 2, uy, TABLE_TOP_Z + 2 * UNIT_HALF[2] + RELEASE_ABOVE))
        return ([pull] if opening < OPEN - 0.01 else []) + [place]

