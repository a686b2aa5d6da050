"""HangCup: pick up each cup by its handle and hang it on a peg of the rack.

A mug rack (a heavy base, a post, two pegs near its top pointing left and right, a knob on each
tip, tilted up a little) stands left of centre, turned a little; two cups with loop handles stand
on the robot's right at random places and yaws. A cup hangs when a peg runs through its handle and
it touches neither the table nor the rack's base; the task succeeds when every cup hangs. Moving
the rack by more than 5 mm (tipping it does), or the robot touching it, disturbs it. With
`obstacles`, a bottle stands between the cups and the rack (protected too). Ranges in metres, in
the robot's frame (x forward, y left, the table top at z = 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from coa_hybrid.sim.scene import TABLE, TABLE_TOP_Z, world_geom, yaw_quat
from coa_hybrid.tasks.base import Instructions, PickPlace, PlacementRegion, Task, register
from coa_hybrid.tasks.parts import add_loop_handle, add_standing_cylinder

RACK, BOTTLE = "rack", "bottle"
CUPS = ("cup_0", "cup_1")
#: each cup's peg: the first cup hung goes on the left one (1), away from the cups on the right,
#: where a cup hanging on the right peg (0) would be in the way of the hand picking the second
PEG_OF = {"cup_0": 1, "cup_1": 0}
RACK_REGION, RACK_YAW = ((0.52, 0.60), (0.02, 0.12)), 0.3
CUP_REGION, CUP_SPACING = ((0.36, 0.56), (-0.40, -0.14)), 0.15  # the cups' centres; apart at least
#: a cup keeps this from under the right peg and its threading line, beyond its radius (the hand
#: comes down onto its handle from above, and spans 25 cm) [m]
CUP_TO_PEG = 0.14
#: the rack: base half extents, the post's radius; the pegs' height range at the post, length
#: from the post, radius, upward tilt [rad], the knob's radius
BASE_HALF, POST_RADIUS = (0.07, 0.07, 0.008), 0.012
PEG_Z, PEG_LENGTH, PEG_RADIUS, PEG_TILT, KNOB = (0.19, 0.23), 0.10, 0.005, 0.06, 0.007
#: the cup: radius, half height; its handle: bars BAR thick (half), HANDLE_HALF_Y across; the hole
#: between the wall and the outer bar HOLE_WIDTH wide, HOLE_HEIGHT tall, its top TOP_BELOW under
#: the cup's rim (less the bar)
CUP_RADIUS, CUP_HALF_HEIGHT = 0.03, 0.04
BAR, HANDLE_HALF_Y, HOLE_WIDTH, HOLE_HEIGHT, TOP_BELOW = 0.004, 0.006, 0.03, 0.05, 0.01
#: the cup's body frame: its origin at the top bar's middle (where the fingers close), x from the
#: cup's axis out through the handle, z up; the cup's centre lies at CUP_CENTRE in it
GRIP_X = CUP_RADIUS + HOLE_WIDTH / 2
GRIP_Z = CUP_HALF_HEIGHT - TOP_BELOW
CUP_CENTRE = (-GRIP_X, 0.0, -GRIP_Z)
#: the hole's middle, below the grip (in the body frame) [m]
HOLE_DROP = BAR + HOLE_HEIGHT / 2
#: a cup is threaded from this far past the peg's root to HANG_AT from it; the hand rises this far
HANG_FROM, HANG_AT, RETREAT = PEG_LENGTH + 0.035, 0.045, 0.08
BOTTLE_RADIUS, BOTTLE_HALF_HEIGHT = 0.035, 0.10
BOTTLE_REGION = ((0.32, 0.62), (-0.30, 0.0))
#: the bottle keeps this from the cups' centres, the right peg's threading line and the rack's
#: centre, beyond its radius [m]
BOTTLE_CLEAR = (0.16, 0.15, 0.18)


@dataclass(frozen=True)
class HangCupLayout:
    rack_xy: tuple[float, float]
    rack_yaw: float
    peg_z: float
    cups: tuple[tuple[float, float, float], ...]  # each cup's centre (x, y) and yaw (its handle's way)
    bottle_xy: tuple[float, float] | None


def peg_axis(layout: HangCupLayout, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Peg i's root on the post's surface (3,) and its unit direction (3,) (world): peg 0 points to
    the rack's right (-y), peg 1 to its left."""
    side = -1.0 if i == 0 else 1.0
    c, s = np.cos(layout.rack_yaw), np.sin(layout.rack_yaw)
    y_axis = np.array([-s, c, 0.0]) * side
    root = np.array([*layout.rack_xy, TABLE_TOP_Z + layout.peg_z]) + POST_RADIUS * y_axis
    u = np.cos(PEG_TILT) * y_axis + np.array([0, 0, np.sin(PEG_TILT)])
    return root, u


def grip_position(centre_xy: tuple[float, float], yaw: float) -> np.ndarray:
    """(3,) where the fingers close on a standing cup's handle (its body's origin) [m]."""
    return np.array([centre_xy[0] + GRIP_X * np.cos(yaw), centre_xy[1] + GRIP_X * np.sin(yaw),
                     TABLE_TOP_Z + CUP_HALF_HEIGHT + GRIP_Z])


@register
class HangCup(Task):
    name = "HangCup"
    description = "both cups hung on the rack's pegs by their handles; --obstacles: a bottle in the way"
    time_limit = 90.0  # two picks and hangs

    def try_layout(self, rng: np.random.Generator) -> HangCupLayout | None:
        rack = (float(rng.uniform(*RACK_REGION[0])), float(rng.uniform(*RACK_REGION[1])))
        cups: list[tuple[float, float, float]] = []
        for _ in range(len(CUPS)):
            xy = rng.uniform(*np.array(CUP_REGION).T)
            yaw = float(rng.uniform(-np.pi, np.pi))
            if any(np.hypot(xy[0] - c[0], xy[1] - c[1]) < CUP_SPACING for c in cups):
                return None
            cups.append((float(xy[0]), float(xy[1]), yaw))
        layout = HangCupLayout(rack, float(rng.uniform(-RACK_YAW, RACK_YAW)), float(rng.uniform(*PEG_Z)), tuple(cups), None)
        root, u = peg_axis(layout, 0)  # the right peg reaches out over the table towards the cups
        line = [root[:2] + s * u[:2] for s in np.linspace(0.0, HANG_FROM, 4)]
        if any(np.hypot(*(np.array(c[:2]) - q)) < CUP_RADIUS + CUP_TO_PEG for c in cups for q in line):
            return None
        if not self.obstacles:
            return layout
        # on the way from the cups to the rack, clear of the cups' reach and of the right peg's threading line
        p = rng.uniform(*np.array(BOTTLE_REGION).T)
        root, u = peg_axis(layout, 0)
        line = [root[:2] + s * u[:2] for s in (HANG_AT, HANG_FROM)]
        if min(np.hypot(p[0] - c[0], p[1] - c[1]) for c in cups) < BOTTLE_RADIUS + BOTTLE_CLEAR[0] \
                or min(np.hypot(*(p - q)) for q in line) < BOTTLE_RADIUS + BOTTLE_CLEAR[1] \
                or np.hypot(*(p - np.array(rack))) < BOTTLE_RADIUS + BOTTLE_CLEAR[2]:
            return None
        return HangCupLayout(rack, layout.rack_yaw, layout.peg_z, tuple(cups), (float(p[0]), float(p[1])))

    def build_scene(self, spec: mujoco.MjSpec, layout: HangCupLayout) -> None:
        wb = spec.worldbody
        spec.option.noslip_iterations = 3  # a cup held by its handle, off its centre of mass, would creep round
        box, cyl, cap, sph = (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_CAPSULE,
                              mujoco.mjtGeom.mjGEOM_SPHERE)
        rack = wb.add_body(name=RACK, pos=[*layout.rack_xy, TABLE_TOP_Z], quat=yaw_quat(layout.rack_yaw))
        rack.add_freejoint(name=f"{RACK}_free")
        wood = dict(rgba=[0.45, 0.30, 0.18, 1], friction=[1.0, 0.02, 0.001])
        world_geom(rack, RACK, "base", type=box, size=list(BASE_HALF), pos=[0, 0, BASE_HALF[2]], density=4000.0, **wood)
        top = layout.peg_z + 0.012
        world_geom(rack, RACK, "post", type=cyl, size=[POST_RADIUS, (top - 2 * BASE_HALF[2]) / 2, 0],
                   pos=[0, 0, (top + 2 * BASE_HALF[2]) / 2], density=800.0, **wood)
        for i in range(2):
            side = -1.0 if i == 0 else 1.0
            a = side * np.cos(PEG_TILT), np.sin(PEG_TILT)
            mid = np.array([0, side * POST_RADIUS, layout.peg_z]) + PEG_LENGTH / 2 * np.array([0, a[0], a[1]])
            tilt = -side * (np.pi / 2 - PEG_TILT)  # the capsule's axis (z) turned onto the peg's way about x
            world_geom(rack, RACK, f"peg{i}", type=cap, size=[PEG_RADIUS, PEG_LENGTH / 2, 0], pos=list(mid),
                       quat=[np.cos(tilt / 2), np.sin(tilt / 2), 0, 0], density=800.0, **wood)
            tip = np.array([0, side * POST_RADIUS, layout.peg_z]) + PEG_LENGTH * np.array([0, a[0], a[1]])
            world_geom(rack, RACK, f"knob{i}", type=sph, size=[KNOB, 0, 0], pos=list(tip), density=800.0, **wood)
        colours = ([0.90, 0.90, 0.85, 1], [0.30, 0.55, 0.80, 1])
        for name, (x, y, yaw), rgba in zip(CUPS, layout.cups, colours):
            cup = wb.add_body(name=name, pos=list(grip_position((x, y), yaw)), quat=yaw_quat(yaw))
            cup.add_freejoint(name=f"{name}_free")
            kw = dict(rgba=rgba, density=350.0, friction=[1.0, 0.05, 0.001], condim=4)
            world_geom(cup, name, "body", type=cyl, size=[CUP_RADIUS, CUP_HALF_HEIGHT, 0], pos=list(CUP_CENTRE), **kw)
            add_loop_handle(cup, name, hole_width=HOLE_WIDTH, hole_height=HOLE_HEIGHT, bar=BAR, half_y=HANDLE_HALF_Y, **kw)
        if layout.bottle_xy is not None:
            add_standing_cylinder(spec, BOTTLE, layout.bottle_xy, radius=BOTTLE_RADIUS, half_height=BOTTLE_HALF_HEIGHT,
                                  part="glass", rgba=[0.25, 0.55, 0.35, 1], density=600.0)

    def instructions(self, layout: HangCupLayout) -> Instructions:
        plain = ("hang the cups on the rack", "hang each cup on a peg of the mug rack by its handle")
        return Instructions(plain=plain, vague=("put the cups away", "clear the cups off the table"))

    def manipulands(self, layout: HangCupLayout) -> tuple[str, ...]:
        return CUPS

    def protected(self, layout: HangCupLayout) -> tuple[str, ...]:
        return (RACK,) + ((BOTTLE,) if layout.bottle_xy is not None else ())

    def object_label(self, obj: str) -> str:
        return "cup"

    def hang_point(self, layout: HangCupLayout, i: int, at: float = HANG_AT) -> np.ndarray:
        """(3,) the point `at` [m] along peg i's axis: where the middle of a hung cup's handle's hole goes."""
        root, u = peg_axis(layout, i)
        return root + at * u

    def placement_region(self, layout: HangCupLayout, obj: str) -> PlacementRegion:
        """Cup i: its peg, where the handle hangs (the TCP's height: the hole's middle under the grip)."""
        p = self.hang_point(layout, PEG_OF[obj])
        return PlacementRegion(RACK, (float(p[0]), float(p[1])), (0.01, 0.01), float(p[2] + HOLE_DROP), free=False)

    def on_peg(self, model: mujoco.MjModel, data: mujoco.MjData, cup: str) -> int | None:
        """The peg that runs through the cup's handle (it crosses the handle's plane inside the
        hole), or None."""
        b = model.body(cup).id
        R, o = data.xmat[b].reshape(3, 3), data.xpos[b]
        for i in range(2):
            g = model.geom(f"{RACK}/peg{i}").id
            axis, c = data.geom_xmat[g].reshape(3, 3)[:, 2], data.geom_xpos[g]
            half = float(model.geom_size[g][1]) + KNOB
            a, z = R.T @ (c - half * axis - o), R.T @ (c + half * axis - o)  # the peg's ends, in the cup's frame
            if a[1] * z[1] >= 0:
                continue
            p = a + a[1] / (a[1] - z[1]) * (z - a)
            if -HOLE_WIDTH / 2 <= p[0] <= HOLE_WIDTH / 2 and -BAR - HOLE_HEIGHT <= p[2] <= -BAR:
                return i
        return None

    def resting(self, model: mujoco.MjModel, data: mujoco.MjData, cup: str) -> bool:
        """Whether the cup touches the table or the rack's base."""
        b = model.body(cup).id
        below = {model.geom(f"{TABLE}/top").id, model.geom(f"{RACK}/base").id}
        return any((model.geom_bodyid[c.geom1] == b and c.geom2 in below) or
                   (model.geom_bodyid[c.geom2] == b and c.geom1 in below) for c in data.contact[: data.ncon])

    def hanging(self, model: mujoco.MjModel, data: mujoco.MjData, cup: str) -> bool:
        return self.on_peg(model, data, cup) is not None and not self.resting(model, data, cup)

    def success(self, model: mujoco.MjModel, data: mujoco.MjData, layout: HangCupLayout) -> bool:
        return all(self.hanging(model, data, c) for c in CUPS)

    def outcome_checks(self, model: mujoco.MjModel, data: mujoco.MjData, layout: HangCupLayout
                       ) -> list[tuple[str, bool, str]]:
        out = []
        for c in CUPS:
            peg, rests = self.on_peg(model, data, c), self.resting(model, data, c)
            what = (f"{c} hangs on peg {peg}" if peg is not None and not rests else
                    f"{c} on peg {peg} but resting on the table or the rack's base" if peg is not None else
                    f"{c} on no peg")
            out.append((f"hanging[{c}]", peg is not None and not rests, what))
        return out

    def pick_place_goals(self, model: mujoco.MjModel, data: mujoco.MjData, layout: HangCupLayout) -> list[PickPlace]:
        """Each cup not hanging yet onto its own peg (`PEG_OF`), threaded along the peg towards the post."""
        return [PickPlace(c, tuple(map(float, self.hang_point(layout, PEG_OF[c]))), retreat=RETREAT,
                          along=tuple(map(float, self.hang_point(layout, PEG_OF[c], HANG_FROM))),
                          point=(0.0, 0.0, -HOLE_DROP))
                for c in CUPS if not self.hanging(model, data, c)]
