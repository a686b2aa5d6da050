"""NailHammer: pick up the hammer by its handle and strike the nail until it is driven into the block.

A hammer (a wooden handle, a steel head across its end) lies flat on the robot's right at a random
place and yaw. A heavy wooden block stands on the left, turned a little; a nail sticks out of its
right face, horizontally, on a slide joint with friction: a light touch does not move it, a strike
drives it some millimetres. The task succeeds when the nail is driven in past `DRIVEN` and the
hammer was never dropped (it is set down, not let fall); moving the block by more than 5 mm, or the
robot touching it, disturbs it. With `obstacles`, a paint can stands between the hammer and the
block (protected too). Ranges in metres, in the robot's frame (x forward, y left, the table top at
z = 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from coa_hybrid.sim.scene import TABLE_TOP_Z, world_geom, yaw_quat
from coa_hybrid.tasks.base import Instructions, PlacementRegion, Strike, Task, register
from coa_hybrid.tasks.parts import add_standing_cylinder

HAMMER, BLOCK, NAIL, CAN = "hammer", "block", "nail", "paint_can"
HAMMER_REGION = ((0.38, 0.52), (-0.36, -0.22))  # the grip's xy
BLOCK_REGION, BLOCK_YAW = ((0.50, 0.60), (0.16, 0.24)), 0.35
#: the block's half extents: along its face (x), through it (y), and the range of its half height
BLOCK_HALF, BLOCK_HALF_Z = (0.04, 0.05), (0.045, 0.06)
#: the nail: this far below the block's top, this far off the face's middle at most; its head's
#: radius and half thickness, its shank's radius and length
NAIL_BELOW_TOP, NAIL_OFF = 0.025, 0.01
NAIL_HEAD, NAIL_HEAD_HALF, SHANK_RADIUS, SHANK_LENGTH = 0.008, 0.002, 0.0025, 0.05
#: how far the nail stands out at the start, how deep it may go, how deep counts as driven [m]
PROUD, DEPTH_MAX, DRIVEN = 0.030, 0.026, 0.020
#: the nail's slide: Coulomb friction [N] (what a strike has to beat) and damping [N s/m]
NAIL_FRICTION, NAIL_DAMPING = 2.0, 3.0
#: the hammer, in its body's frame (the origin where the fingers close, x along the handle towards
#: the head): the handle's half extents and its centre's x; the head (a cylinder across the handle,
#: along y) at HEAD_X, its radius and half length; the head's bottom level with the handle's
HANDLE_HALF, HANDLE_X = (0.085, 0.010, 0.011), 0.035
HEAD_X, HEAD_RADIUS, HEAD_HALF = 0.12, 0.016, 0.04
HEAD_Z = -HANDLE_HALF[2] + HEAD_RADIUS
HEAD_DENSITY = 2500.0
#: the contact of the hammer's head and the nail's, and the nail's range: stiff and damped in N/m
#: and N s/m (MuJoCo's negative solref), not scaled by the light nail's mass (which lets the head
#: sink in at ~2 N and the nail run centimetres past its range)
STRIKE_SOLREF = (-20000.0, -200.0)
#: the scene's noslip iterations: without them MuJoCo's soft friction lets the hammer, held off its
#: centre of mass, creep round in the fingers (about 2 degrees a second)
NOSLIP = 3
#: a strike starts with the face this far back from the nail's head and ends this far past it,
#: never nearer the block's face than FACE_CLEAR [m]; the hand rises this far after the set-down
BACKOFF, STRIKE_PAST, FACE_CLEAR, RETREAT = 0.04, 0.008, 0.007, 0.08
#: the hammer is set down with its grip this far above where it lay: a drop of about a centimetre
#: (the hand keeps its transit clearance from the table), well short of DROP_HEIGHT
SET_DOWN_ABOVE = 0.016
#: a hammer off everything, this far above where it lies, for this many control steps, was dropped
DROP_HEIGHT, DROP_STEPS = 0.02, 3
CAN_RADIUS, CAN_HALF_HEIGHT = 0.04, 0.065


@dataclass(frozen=True)
class NailHammerLayout:
    hammer_xy: tuple[float, float]
    hammer_yaw: float
    block_xy: tuple[float, float]
    block_yaw: float
    block_half_z: float
    nail_off: float  # along the block's face (its x) [m]
    can_xy: tuple[float, float] | None


def strike_direction(layout: NailHammerLayout) -> np.ndarray:
    """(3,) the way the nail goes in: the block's y axis (the nail sticks out of its -y face)."""
    return np.array([-np.sin(layout.block_yaw), np.cos(layout.block_yaw), 0.0])


def nail_face(layout: NailHammerLayout) -> np.ndarray:
    """(3,) the centre of the nail head's outer face at the start (world) [m]."""
    c, s = np.cos(layout.block_yaw), np.sin(layout.block_yaw)
    x, y = layout.nail_off, -BLOCK_HALF[1] - PROUD
    return np.array([layout.block_xy[0] + c * x - s * y, layout.block_xy[1] + s * x + c * y, nail_z(layout)])


def nail_z(layout: NailHammerLayout) -> float:
    return TABLE_TOP_Z + 2 * layout.block_half_z - NAIL_BELOW_TOP


@register
class NailHammer(Task):
    name = "NailHammer"
    description = "the nail driven into the block with the hammer, held by its handle; --obstacles: a paint can in the way"
    time_limit = 60.0

    def __init__(self, *, obstacles: bool = False, variant: str = "default"):
        super().__init__(obstacles=obstacles, variant=variant)
        self._airborne, self.dropped = 0, False

    def try_layout(self, rng: np.random.Generator) -> NailHammerLayout | None:
        hammer = (float(rng.uniform(*HAMMER_REGION[0])), float(rng.uniform(*HAMMER_REGION[1])))
        block = (float(rng.uniform(*BLOCK_REGION[0])), float(rng.uniform(*BLOCK_REGION[1])))
        layout = NailHammerLayout(hammer, float(rng.uniform(-np.pi, np.pi)), block,
                                  float(rng.uniform(-BLOCK_YAW, BLOCK_YAW)), float(rng.uniform(*BLOCK_HALF_Z)),
                                  float(rng.uniform(-NAIL_OFF, NAIL_OFF)), None)
        if not self.obstacles:
            return layout
        # between them, clear of the hammer's reach and of where the hand strikes from
        f = rng.uniform(0.35, 0.65)
        p = np.array(hammer) + f * (np.array(block) - np.array(hammer)) + rng.uniform(-0.06, 0.06, 2)
        head = np.array(hammer) + HEAD_X * np.array([np.cos(layout.hammer_yaw), np.sin(layout.hammer_yaw)])
        if min(np.hypot(*(p - np.array(hammer))), np.hypot(*(p - head))) < CAN_RADIUS + 0.16 \
                or np.hypot(*(p - nail_face(layout)[:2])) < CAN_RADIUS + 0.22:
            return None
        return NailHammerLayout(*[getattr(layout, f) for f in ("hammer_xy", "hammer_yaw", "block_xy", "block_yaw",
                                                               "block_half_z", "nail_off")], (float(p[0]), float(p[1])))

    def build_scene(self, spec: mujoco.MjSpec, layout: NailHammerLayout) -> None:
        wb = spec.worldbody
        spec.option.noslip_iterations = NOSLIP
        box, cyl = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER
        along_y = [np.cos(np.pi / 4), -np.sin(np.pi / 4), 0, 0]  # a cylinder's axis (z) turned onto y
        hx, hy = BLOCK_HALF
        hz = layout.block_half_z
        block = wb.add_body(name=BLOCK, pos=[*layout.block_xy, TABLE_TOP_Z + hz], quat=yaw_quat(layout.block_yaw))
        block.add_freejoint(name=f"{BLOCK}_free")
        world_geom(block, BLOCK, "wood", type=box, size=[hx, hy, hz], rgba=[0.62, 0.45, 0.28, 1], density=2000.0,
                   friction=[1.0, 0.02, 0.001])
        # the nail: a child of the block (no contact with it), its origin at its head's outer face
        nail = block.add_body(name=NAIL, pos=[layout.nail_off, -hy - PROUD, hz - NAIL_BELOW_TOP])
        nail.add_joint(name=f"{NAIL}_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 1, 0], range=[0.0, DEPTH_MAX],
                       frictionloss=NAIL_FRICTION, damping=NAIL_DAMPING, armature=0.01,
                       solref_limit=list(STRIKE_SOLREF))  # the driven nail stops at its range's end
        steel = dict(rgba=[0.72, 0.72, 0.75, 1], density=7800.0)
        world_geom(nail, NAIL, "head", type=cyl, size=[NAIL_HEAD, NAIL_HEAD_HALF, 0], quat=along_y,
                   pos=[0, NAIL_HEAD_HALF, 0], solref=list(STRIKE_SOLREF), **steel)
        world_geom(nail, NAIL, "shank", type=cyl, size=[SHANK_RADIUS, SHANK_LENGTH / 2, 0], quat=along_y,
                   pos=[0, 2 * NAIL_HEAD_HALF + SHANK_LENGTH / 2, 0], **steel)
        hammer = wb.add_body(name=HAMMER, pos=[*layout.hammer_xy, TABLE_TOP_Z + HANDLE_HALF[2]],
                             quat=yaw_quat(layout.hammer_yaw))
        hammer.add_freejoint(name=f"{HAMMER}_free")
        world_geom(hammer, HAMMER, "handle", type=box, size=list(HANDLE_HALF), pos=[HANDLE_X, 0, 0],
                   rgba=[0.70, 0.50, 0.30, 1], density=700.0, friction=[1.2, 0.05, 0.001], condim=4)
        world_geom(hammer, HAMMER, "head", type=cyl, size=[HEAD_RADIUS, HEAD_HALF, 0], quat=along_y,
                   pos=[HEAD_X, 0, HEAD_Z], rgba=[0.35, 0.35, 0.38, 1], density=HEAD_DENSITY, friction=[0.8, 0.02, 0.001],
                   solref=list(STRIKE_SOLREF))
        if layout.can_xy is not None:
            add_standing_cylinder(spec, CAN, layout.can_xy, radius=CAN_RADIUS, half_height=CAN_HALF_HEIGHT,
                                  rgba=[0.85, 0.25, 0.20, 1], density=600.0)

    def initial_state(self, model: mujoco.MjModel, data: mujoco.MjData, layout: NailHammerLayout) -> None:
        """A new episode: the hammer has not been dropped."""
        self._airborne, self.dropped = 0, False

    def after_step(self, model: mujoco.MjModel, data: mujoco.MjData, layout: NailHammerLayout) -> None:
        """Watch for a drop: the hammer touching nothing, above where it lay, for DROP_STEPS steps."""
        body = model.body(HAMMER).id
        touching = any(body in (model.geom_bodyid[c.geom1], model.geom_bodyid[c.geom2]) for c in data.contact[: data.ncon])
        up = data.xpos[body][2] > TABLE_TOP_Z + HANDLE_HALF[2] + DROP_HEIGHT
        self._airborne = self._airborne + 1 if up and not touching else 0
        self.dropped = self.dropped or self._airborne >= DROP_STEPS

    def depth(self, model: mujoco.MjModel, data: mujoco.MjData) -> float:
        """How far the nail has gone in [m]."""
        return float(data.qpos[model.joint(f"{NAIL}_slide").qposadr[0]])

    def instructions(self, layout: NailHammerLayout) -> Instructions:
        plain = ("hammer the nail into the block", "use the hammer to drive the nail in",
                 "pick up the hammer and hit the nail")
        return Instructions(plain=plain, vague=("the nail is sticking out", "fix the loose nail"))

    def manipulands(self, layout: NailHammerLayout) -> tuple[str, ...]:
        return (HAMMER,)

    def protected(self, layout: NailHammerLayout) -> tuple[str, ...]:
        return (BLOCK,) + ((CAN,) if layout.can_xy is not None else ())

    def placement_region(self, layout: NailHammerLayout, obj: str) -> PlacementRegion:
        """The nail's head: where the hammer's face goes."""
        p = nail_face(layout)
        return PlacementRegion(NAIL, (float(p[0]), float(p[1])), (NAIL_HEAD, NAIL_HEAD), float(p[2]), free=False)

    def success(self, model: mujoco.MjModel, data: mujoco.MjData, layout: NailHammerLayout) -> bool:
        return self.depth(model, data) >= DRIVEN and not self.dropped

    def outcome_checks(self, model: mujoco.MjModel, data: mujoco.MjData, layout: NailHammerLayout
                       ) -> list[tuple[str, bool, str]]:
        depth = self.depth(model, data)
        return [("nail_driven", depth >= DRIVEN, f"the nail {depth * 1000:.1f} mm in (driven: >= {DRIVEN * 1000:.0f} mm)"),
                ("hammer_not_dropped", not self.dropped,
                 "the hammer " + ("fell from the hand" if self.dropped else "was never dropped"))]

    def pick_place_goals(self, model: mujoco.MjModel, data: mujoco.MjData, layout: NailHammerLayout) -> list[Strike]:
        depth = self.depth(model, data)
        if depth >= DRIVEN:
            return []
        d = strike_direction(layout)
        face = data.xpos[model.body(NAIL).id]
        past = min(STRIKE_PAST, PROUD - depth - FACE_CLEAR)
        set_down = (*layout.hammer_xy, TABLE_TOP_Z + HANDLE_HALF[2] + SET_DOWN_ABOVE)
        return [Strike(HAMMER, NAIL, f"{HAMMER}/head", tuple(map(float, face - BACKOFF * d)),
                       tuple(map(float, face + past * d)), set_down, RETREAT)]
