"""Parts the tasks build their objects from: a standing cylinder, a loop handle, a hollow vessel
(of primitives, so that particles stay inside it)."""

from __future__ import annotations

import mujoco
import numpy as np

from coa_hybrid.sim.scene import TABLE_TOP_Z, world_geom


def add_standing_cylinder(spec: mujoco.MjSpec, obj: str, xy: tuple[float, float], *, radius: float,
                          half_height: float, part: str = "body", **kw) -> mujoco.MjsBody:
    """A free body `obj` standing on the table at `xy` (2,) [m]: one upright cylinder, geom
    "<obj>/<part>" (a mug, a can, a bottle: the obstacles of `--obstacles`)."""
    body = spec.worldbody.add_body(name=obj, pos=[xy[0], xy[1], TABLE_TOP_Z + half_height])
    body.add_freejoint(name=f"{obj}_free")
    world_geom(body, obj, part, type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[radius, half_height, 0], **kw)
    return body


def add_loop_handle(body: mujoco.MjsBody, obj: str, *, hole_width: float, hole_height: float, bar: float,
                    half_y: float, **kw) -> None:
    """A loop handle of three bars (boxes `bar` thick (half), `half_y` across) in the body's x-z
    plane, its top bar's middle at the body's origin: the hole (`hole_width` along x, centred on the
    origin; `hole_height` down from under the top bar) between the vessel's wall at x = -hole_width/2
    and the outer bar; the top and bottom bars reach 8 mm into the wall. Geoms "<obj>/handle_top",
    "<obj>/handle_bottom", "<obj>/handle_outer"."""
    box = mujoco.mjtGeom.mjGEOM_BOX
    bar_x = hole_width / 2 + bar  # the outer bar's middle
    span = (hole_width + 2 * bar + 0.008) / 2
    for part, size, pos in (("handle_top", [span, half_y, bar], [bar_x + bar - span, 0, 0]),
                            ("handle_bottom", [span, half_y, bar], [bar_x + bar - span, 0, -hole_height - 2 * bar]),
                            ("handle_outer", [bar, half_y, hole_height / 2 + 2 * bar], [bar_x, 0, -bar - hole_height / 2])):
        world_geom(body, obj, part, type=box, size=size, pos=pos, **kw)


def add_vessel(body: mujoco.MjsBody, obj: str, centre: tuple[float, float, float], *, radius: float,
               half_height: float, wall: float, sides: int, **kw) -> None:
    """An open vessel centred at `centre` (3,) in the body's frame: a bottom disc and `sides` wall
    boxes (`wall` thick (half), overlapping a little) on a circle of `radius` (the walls' middle),
    `half_height` up and down from the centre. Geoms "<obj>/bottom", "<obj>/wall<k>"."""
    c = np.asarray(centre, float)
    world_geom(body, obj, "bottom", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[radius + wall, wall, 0],
               pos=list(c - [0, 0, half_height - wall]), **kw)
    half_chord = radius * np.tan(np.pi / sides) + wall
    for k in range(sides):
        a = 2 * np.pi * k / sides
        world_geom(body, obj, f"wall{k}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[wall, half_chord, half_height],
                   pos=list(c + radius * np.array([np.cos(a), np.sin(a), 0])),
                   quat=[np.cos(a / 2), 0, 0, np.sin(a / 2)], **kw)
