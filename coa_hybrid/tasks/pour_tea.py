"""PourTea: put the cup on the tray, then pick up the teapot by its handle and pour the tea into the cup.

A teapot (an open pot of twelve wall panels, a loop handle always facing the robot) stands on the
robot's right with 50 small spheres of tea in it; an empty cup stands on the left; a tray lies in
front. The task succeeds when the cup stands upright on the tray with at least `TEA_IN` of the tea
in it. With `obstacles`, a sugar jar stands on the table between them (protected: touching or
moving it disturbs it). Ranges in metres, in the robot's frame (x forward, y left, the table top
at z = 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from coa_hybrid.sim.scene import TABLE_TOP_Z, world_geom, yaw_quat
from coa_hybrid.tasks.base import Instructions, PickPlace, PlacementRegion, Pour, Task, register
from coa_hybrid.tasks.parts import add_loop_handle, add_standing_cylinder, add_vessel
from robots.mujoco_panda import WORLD_CONTYPE

POT, CUP, TRAY, TEA, JAR = "teapot", "cup", "tray", "tea", "sugar_jar"
POT_REGION, POT_YAW = ((0.40, 0.50), (-0.30, -0.18)), 0.2  # the pot's centre; its handle within this of facing the base
CUP_REGION = ((0.36, 0.50), (0.16, 0.30))
TRAY_REGION, TRAY_HALF = ((0.56, 0.62), (-0.05, 0.06)), (0.08, 0.07, 0.006)
#: the pot: walls' middle radius, half thickness, half height, panels; its handle's hole, bars
POT_RADIUS, POT_WALL, POT_HALF_HEIGHT, POT_SIDES = 0.05, 0.004, 0.045, 12
HOLE_WIDTH, HOLE_HEIGHT, BAR, HANDLE_HALF_Y, TOP_BELOW = 0.025, 0.04, 0.004, 0.006, 0.01
#: the pot's body frame: its origin at the handle's top bar (where the fingers close), x from the
#: pot's axis out through the handle, z up; the pot's centre at POT_CENTRE in it
GRIP_X = POT_RADIUS + POT_WALL + HOLE_WIDTH / 2
POT_CENTRE = (-GRIP_X, 0.0, -(POT_HALF_HEIGHT - TOP_BELOW))
#: the rim opposite the handle, where the tea leaves the pot (body frame)
LIP = (POT_CENTRE[0] - POT_RADIUS - POT_WALL, 0.0, POT_CENTRE[2] + POT_HALF_HEIGHT)
#: the cup: walls' middle radius, half thickness, half height, panels
CUP_RADIUS, CUP_WALL, CUP_HALF_HEIGHT, CUP_SIDES = 0.03, 0.003, 0.035, 10
#: the tea: spheres, their radius, the grid they start on in the pot
TEA_COUNT, TEA_RADIUS, TEA_SPACING = 50, 0.005, 0.0105
#: the share of the tea that must end in the cup
TEA_IN = 0.6
#: the pour: the lip this far above the cup's rim and this far off its axis towards the pot (against
#: the way the tea runs off it); it
#: comes down `DESCENT` between the tilts `TILT_DOWN` of the turn to `TILT` [rad] (kept up until
#: the pot's bottom has swung back past the cup's rim)
LIP_ABOVE, LIP_BACK, DESCENT, TILT_DOWN, TILT = 0.015, 0.025, 0.09, (0.5, 1.4), 1.85
#: set-downs: the cup and the pot released this far above where they rest; the hand rises RETREAT
RELEASE_GAP, RETREAT = 0.012, 0.08
JAR_RADIUS, JAR_HALF_HEIGHT = 0.035, 0.05
JAR_REGION = ((0.34, 0.62), (-0.16, 0.12))
#: the jar keeps this from the pot, the cup and the tray's centre, beyond its radius [m]
JAR_CLEAR = (0.17, 0.14, 0.17)
#: the tea's contact bits: it collides with the scene's objects (their WORLD_CONTYPE, in its
#: affinity) and with itself, not with the robot (whose affinity lacks the bit) nor the background;
#: the planner, which mirrors only WORLD_CONTYPE geoms, does not see it
TEA_CONTYPE = 8
#: the tea's contacts (its geoms' priority makes them the contact's): frictionless (condim 1: one
#: constraint row each, three times faster than the scene's elliptic cones) and overdamped (MuJoCo's
#: solref time constant [s] and damping ratio), so that drops do not bounce out of the cup
TEA_SOLREF = (0.01, 8.0)
TEA_CONAFFINITY = TEA_CONTYPE | WORLD_CONTYPE


@dataclass(frozen=True)
class PourTeaLayout:
    pot_xy: tuple[float, float]  # the pot's centre
    pot_yaw: float  # its handle's way (the body's x axis)
    cup_xy: tuple[float, float]
    tray_xy: tuple[float, float]
    jar_xy: tuple[float, float] | None


def grip_position(layout: PourTeaLayout) -> np.ndarray:
    """(3,) where the fingers close on the standing pot's handle (its body's origin) [m]."""
    c, s = np.cos(layout.pot_yaw), np.sin(layout.pot_yaw)
    return np.array([layout.pot_xy[0] + GRIP_X * c, layout.pot_xy[1] + GRIP_X * s,
                     TABLE_TOP_Z + POT_HALF_HEIGHT - POT_CENTRE[2]])


def tea_grid() -> np.ndarray:
    """(TEA_COUNT, 3) the tea's start in the pot's frame (about its centre): a square grid, bottom up."""
    r = POT_RADIUS - POT_WALL - TEA_RADIUS - 0.003
    n = int(np.floor(r / TEA_SPACING))
    ring = [(i * TEA_SPACING, j * TEA_SPACING) for i in range(-n, n + 1) for j in range(-n, n + 1)
            if np.hypot(i, j) * TEA_SPACING <= r]
    z0 = -POT_HALF_HEIGHT + 2 * POT_WALL + TEA_RADIUS + 0.001
    pts = [(x, y, z0 + k * TEA_SPACING) for k in range(TEA_COUNT // len(ring) + 1) for x, y in ring]
    return np.array(pts[:TEA_COUNT])


@register
class PourTea(Task):
    name = "PourTea"
    description = "the cup onto the tray, then tea poured into it from the teapot, held by its handle; " \
                  "--obstacles: a sugar jar in the way"
    time_limit = 90.0

    def try_layout(self, rng: np.random.Generator) -> PourTeaLayout | None:
        pot = rng.uniform(*np.array(POT_REGION).T)
        yaw = float(np.arctan2(-pot[1], -pot[0]) + rng.uniform(-POT_YAW, POT_YAW))  # the handle towards the base
        cup = rng.uniform(*np.array(CUP_REGION).T)
        tray = rng.uniform(*np.array(TRAY_REGION).T)
        jar = None
        if self.obstacles:
            jar = rng.uniform(*np.array(JAR_REGION).T)
            for q, clear in zip((pot, cup, tray), JAR_CLEAR):
                if np.hypot(*(jar - q)) < JAR_RADIUS + clear:
                    return None
            jar = (float(jar[0]), float(jar[1]))
        return PourTeaLayout((float(pot[0]), float(pot[1])), yaw, (float(cup[0]), float(cup[1])),
                             (float(tray[0]), float(tray[1])), jar)

    def build_scene(self, spec: mujoco.MjSpec, layout: PourTeaLayout) -> None:
        wb = spec.worldbody
        spec.option.noslip_iterations = 3  # the pot, held by its handle off its centre of mass, would creep round
        box, sph = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_SPHERE
        tray = wb.add_body(name=TRAY, pos=[*layout.tray_xy, TABLE_TOP_Z + TRAY_HALF[2]])
        tray.add_freejoint(name=f"{TRAY}_free")
        world_geom(tray, TRAY, "board", type=box, size=list(TRAY_HALF), rgba=[0.30, 0.30, 0.34, 1], density=1200.0,
                   friction=[1.0, 0.02, 0.001])
        pot = wb.add_body(name=POT, pos=list(grip_position(layout)), quat=yaw_quat(layout.pot_yaw))
        pot.add_freejoint(name=f"{POT}_free")
        porcelain = dict(rgba=[0.85, 0.45, 0.30, 1], density=500.0, friction=[1.0, 0.05, 0.001], condim=4)
        add_vessel(pot, POT, POT_CENTRE, radius=POT_RADIUS, half_height=POT_HALF_HEIGHT, wall=POT_WALL,
                   sides=POT_SIDES, **porcelain)
        add_loop_handle(pot, POT, hole_width=HOLE_WIDTH, hole_height=HOLE_HEIGHT, bar=BAR, half_y=HANDLE_HALF_Y,
                        **porcelain)
        cup = wb.add_body(name=CUP, pos=[*layout.cup_xy, TABLE_TOP_Z + CUP_HALF_HEIGHT])
        cup.add_freejoint(name=f"{CUP}_free")
        add_vessel(cup, CUP, (0.0, 0.0, 0.0), radius=CUP_RADIUS, half_height=CUP_HALF_HEIGHT, wall=CUP_WALL,
                   sides=CUP_SIDES, rgba=[0.92, 0.92, 0.88, 1], density=600.0, friction=[1.0, 0.05, 0.001], condim=4)
        # the tea: loose spheres in the pot that collide with the scene's objects and each other, not
        # with the robot, and are no obstacle of the planner (contact bit TEA_CONTYPE)
        c, s = np.cos(layout.pot_yaw), np.sin(layout.pot_yaw)
        centre = grip_position(layout) + np.array([c * POT_CENTRE[0], s * POT_CENTRE[0], POT_CENTRE[2]])
        for i, p in enumerate(tea_grid()):
            b = wb.add_body(name=f"{TEA}_{i}", pos=list(centre + p))
            b.add_freejoint(name=f"{TEA}_{i}_free")
            g = b.add_geom(name=f"{TEA}/drop{i}", type=sph, size=[TEA_RADIUS, 0, 0], rgba=[0.55, 0.32, 0.10, 1],
                           density=1000.0, condim=1, priority=1, solref=list(TEA_SOLREF))
            g.contype, g.conaffinity = TEA_CONTYPE, TEA_CONAFFINITY
        if layout.jar_xy is not None:
            add_standing_cylinder(spec, JAR, layout.jar_xy, radius=JAR_RADIUS, half_height=JAR_HALF_HEIGHT, part="glass",
                                  rgba=[0.80, 0.80, 0.95, 1], density=700.0)

    def instructions(self, layout: PourTeaLayout) -> Instructions:
        plain = ("put the cup on the tray and pour the tea", "pour a cup of tea: the cup on the tray first",
                 "place the cup on the tray, then pour tea into it from the teapot")
        return Instructions(plain=plain, vague=("make me a cup of tea", "serve the tea"))

    def manipulands(self, layout: PourTeaLayout) -> tuple[str, ...]:
        return (CUP, POT)

    def protected(self, layout: PourTeaLayout) -> tuple[str, ...]:
        return (JAR,) if layout.jar_xy is not None else ()

    def placement_region(self, layout: PourTeaLayout, obj: str) -> PlacementRegion:
        """The cup: the tray; the pot: above the cup on the tray, where its lip pours."""
        if obj == CUP:
            return PlacementRegion(TRAY, layout.tray_xy, (TRAY_HALF[0] - 0.04, TRAY_HALF[1] - 0.04),
                                   TABLE_TOP_Z + 2 * TRAY_HALF[2] + CUP_HALF_HEIGHT)
        return PlacementRegion(CUP, layout.tray_xy, (0.01, 0.01),
                               TABLE_TOP_Z + 2 * TRAY_HALF[2] + 2 * CUP_HALF_HEIGHT + LIP_ABOVE, free=False)

    def tea_positions(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        return np.array([data.xpos[model.body(f"{TEA}_{i}").id] for i in range(TEA_COUNT)])

    def in_vessel(self, model: mujoco.MjModel, data: mujoco.MjData, obj: str, centre: tuple[float, float, float],
                  radius: float, half_height: float) -> np.ndarray:
        """(TEA_COUNT,) bool: the drops inside the vessel `obj` (its walls' middle `radius`, centred at
        `centre` in its frame; up to a drop's radius above its rim)."""
        b = model.body(obj).id
        R, o = data.xmat[b].reshape(3, 3), data.xpos[b]
        local = (self.tea_positions(model, data) - o) @ R - np.asarray(centre)
        return (np.hypot(local[:, 0], local[:, 1]) < radius) & (np.abs(local[:, 2]) < half_height + TEA_RADIUS)

    def tea_in_cup(self, model: mujoco.MjModel, data: mujoco.MjData) -> int:
        return int(self.in_vessel(model, data, CUP, (0, 0, 0), CUP_RADIUS, CUP_HALF_HEIGHT).sum())

    def tea_in_pot(self, model: mujoco.MjModel, data: mujoco.MjData) -> int:
        return int(self.in_vessel(model, data, POT, POT_CENTRE, POT_RADIUS, POT_HALF_HEIGHT).sum())

    def cup_upright(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        return bool(data.xmat[model.body(CUP).id][8] > np.cos(np.radians(20)))

    def cup_on_tray(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        c, t = data.xpos[model.body(CUP).id], data.xpos[model.body(TRAY).id]
        on = abs(c[0] - t[0]) < TRAY_HALF[0] and abs(c[1] - t[1]) < TRAY_HALF[1]
        return bool(on and c[2] > t[2] + TRAY_HALF[2] + 0.5 * CUP_HALF_HEIGHT)

    def success(self, model: mujoco.MjModel, data: mujoco.MjData, layout: PourTeaLayout) -> bool:
        return (self.cup_on_tray(model, data) and self.cup_upright(model, data)
                and self.tea_in_cup(model, data) >= TEA_IN * TEA_COUNT)

    def outcome_checks(self, model: mujoco.MjModel, data: mujoco.MjData, layout: PourTeaLayout
                       ) -> list[tuple[str, bool, str]]:
        n, on, up = self.tea_in_cup(model, data), self.cup_on_tray(model, data), self.cup_upright(model, data)
        return [("cup_on_tray", on, f"the cup {'on' if on else 'not on'} the tray"),
                ("cup_upright", up, "the cup " + ("upright" if up else "knocked over")),
                ("tea_in_cup", n >= TEA_IN * TEA_COUNT,
                 f"{n} of {TEA_COUNT} drops of tea in the cup (at least {TEA_IN:.0%})")]

    def pick_place_goals(self, model: mujoco.MjModel, data: mujoco.MjData, layout: PourTeaLayout
                         ) -> list[PickPlace | Pour]:
        need = int(np.ceil(TEA_IN * TEA_COUNT))
        in_cup, in_pot = self.tea_in_cup(model, data), self.tea_in_pot(model, data)
        top = TABLE_TOP_Z + 2 * TRAY_HALF[2]
        set_cup = PickPlace(CUP, (*layout.tray_xy, top + CUP_HALF_HEIGHT + RELEASE_GAP), retreat=RETREAT)
        if not self.cup_on_tray(model, data):
            return [set_cup] + ([] if in_cup + in_pot < need else [self._pour(model, data, layout, set_cup.release_xyz)])
        if in_cup >= need or in_cup + in_pot < need:  # poured, or too much spilt to pour enough
            return []
        c = data.xpos[model.body(CUP).id]
        return [self._pour(model, data, layout, (float(c[0]), float(c[1]), float(c[2])))]

    def _pour(self, model: mujoco.MjModel, data: mujoco.MjData, layout: PourTeaLayout,
              cup: tuple[float, float, float]) -> Pour:
        """Pour into the cup standing at `cup` (3,) [m]: the lip above its rim, a little towards the robot."""
        over = (cup[0], cup[1], cup[2] + CUP_HALF_HEIGHT + LIP_ABOVE)
        grip = grip_position(layout)
        return Pour(POT, CUP, LIP, tuple(map(float, over)), TILT, TILT_DOWN, DESCENT,
                    (float(grip[0]), float(grip[1]), float(grip[2] + RELEASE_GAP)), RETREAT, lip_back=LIP_BACK)

