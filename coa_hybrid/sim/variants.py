"""Visual generalization: the scene variants every task runs in (the paper's distractors,
lighting and background conditions).

A variant dresses a task's scene after the task has built it; it never changes the task's layout:
the dressing is drawn from its own random stream (the episode seed and `VARIANT_SALT`), so a seed
gives the same layout, instruction and objects in every variant.

- `distractors`: two to four objects that have nothing to do with the task (blocks, cans, balls
  in random colours) stand on the free table, kept `DISTRACTOR_CLEARANCE` from every object of
  the task and `HAND_CLEARANCE` from what the robot grasps and from where it goes (the hand goes
  there). They are real objects: the robot must not touch or move them (they join the task's
  protected objects).
- `lighting`: the lights take random colours, the key light a random direction.
- `background`: the table and the floor get procedural textures in random colours, and walls
  and clutter stand beyond the robot's reach. These collide with nothing: the collision model
  and what the planner sees are those of the default scene; the cameras see them.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, replace

import mujoco
import numpy as np

from coa_hybrid.errors import ConfigError
from coa_hybrid.sim.scene import TABLE, TABLE_TOP_Z, world_geom, yaw_quat

VARIANTS = ("default", "distractors", "lighting", "background")
#: the second entropy word of the dressing's random stream ([seed, VARIANT_SALT])
VARIANT_SALT = 0x5CE7E
#: where distractors stand: x and y ranges [m] of their centres, at least DISTRACTOR_BASE_CLEARANCE
#: from the robot's base, DISTRACTOR_CLEARANCE [m] from a task object, a placement region and each other
DISTRACTOR_REGION = ((0.28, 0.74), (-0.46, 0.46))
DISTRACTOR_BASE_CLEARANCE, DISTRACTOR_CLEARANCE = 0.32, 0.04
#: ... and this from an object the robot grasps and from where it goes: the hand is about 0.2 m across
#: its closing fingers
HAND_CLEARANCE = 0.11
DISTRACTOR_KINDS = ("block", "can", "ball")
#: background pieces stand at least this far from the robot's base [m] (the Panda reaches 0.855 m)
BACKGROUND_CLEARANCE = 1.05
#: the contact bit of background pieces: no robot or world geom's affinity has it, so they collide
#: with nothing, and they are not visual-only geoms (the robot's URDF compiler discards those)
BACKGROUND_CONTYPE = 4


@dataclass(frozen=True)
class Distractor:
    name: str
    kind: str  # one of DISTRACTOR_KINDS
    xy: tuple[float, float]
    yaw: float
    size: tuple[float, float, float]  # MuJoCo geom size: box half extents, cylinder (r, half h), sphere (r)
    rgba: tuple[float, float, float, float]

    @property
    def radius(self) -> float:
        """The radius of the circle it covers on the table [m]."""
        return float(np.hypot(self.size[0], self.size[1])) if self.kind == "block" else float(self.size[0])

    @property
    def half_height(self) -> float:
        return float(self.size[2] if self.kind == "block" else self.size[1] if self.kind == "can" else self.size[0])


@dataclass(frozen=True)
class Light:
    name: str
    diffuse: tuple[float, float, float]
    dir: tuple[float, float, float] | None = None  # None: the default scene's


@dataclass(frozen=True)
class Piece:
    """A background piece: a box at `pos` with half extents `half`, textured or plain."""

    name: str
    pos: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw: float
    texture: "Texture | None"
    rgba: tuple[float, float, float, float]


@dataclass(frozen=True)
class Texture:
    """A procedural MuJoCo texture: `builtin` "checker" or "gradient", two colours, random marks."""

    builtin: str
    rgb1: tuple[float, float, float]
    rgb2: tuple[float, float, float]
    mark_rgb: tuple[float, float, float]
    random: float  # the fraction of texels the marks take
    repeat: tuple[float, float]


@dataclass(frozen=True)
class Dressing:
    """What a variant adds to one episode's scene."""

    variant: str
    distractors: tuple[Distractor, ...] = ()
    lights: tuple[Light, ...] = ()
    headlight: tuple[float, float, float] | None = None
    table: Texture | None = None
    floor: Texture | None = None
    pieces: tuple[Piece, ...] = ()

    @property
    def distractor_names(self) -> tuple[str, ...]:
        return tuple(d.name for d in self.distractors)


def check_variant(variant: str) -> None:
    if variant not in VARIANTS:
        raise ConfigError(f"unknown variant {variant!r}; valid variants: {', '.join(VARIANTS)}")


def dressing_rng(seed: int) -> np.random.Generator:
    """The dressing's random stream for episode `seed` (apart from the layout's)."""
    return np.random.default_rng([int(seed), VARIANT_SALT])


def _colour(rng: np.random.Generator, s: tuple[float, float], v: tuple[float, float]) -> tuple[float, float, float]:
    r, g, b = colorsys.hsv_to_rgb(float(rng.uniform(0, 1)), float(rng.uniform(*s)), float(rng.uniform(*v)))
    return (round(r, 4), round(g, 4), round(b, 4))


def occupied_circles(spec: mujoco.MjSpec, bodies: list[str]) -> list[tuple[str, np.ndarray, float]]:
    """The table circles (body name, centre (2,), radius [m]) covering each geom of the named
    top-level bodies (its bounding circle at the body's position plus the geom's offset; the body's
    rotation, when it has one, is covered by the offset's length)."""
    out = []
    for name in bodies:
        body = spec.body(name)
        turned = not np.allclose(body.quat, [1, 0, 0, 0])
        for g in body.geoms:
            s = np.asarray(g.size, float)
            bound = {mujoco.mjtGeom.mjGEOM_BOX: np.linalg.norm(s[:2]), mujoco.mjtGeom.mjGEOM_SPHERE: s[0],
                     mujoco.mjtGeom.mjGEOM_CYLINDER: s[0], mujoco.mjtGeom.mjGEOM_CAPSULE: s[0],
                     mujoco.mjtGeom.mjGEOM_ELLIPSOID: max(s[0], s[1])}.get(g.type, np.linalg.norm(s))
            offset = np.asarray(g.pos, float)[:2]
            centre = np.asarray(body.pos, float)[:2]
            if turned:  # the offset turns with the body: a circle about the body's position covers it
                out.append((name, centre, float(np.linalg.norm(offset) + bound)))
            else:
                out.append((name, centre + offset, float(bound)))
    return out


def _distractors(rng: np.random.Generator, keep_out: list[tuple[np.ndarray, float]],
                 regions: list[tuple[np.ndarray, np.ndarray]]) -> tuple[Distractor, ...]:
    """Two to four distractors clear of `keep_out` circles and `regions` (centre (2,), half (2,))."""
    out: list[Distractor] = []
    for i in range(int(rng.integers(2, 5))):
        kind = DISTRACTOR_KINDS[int(rng.integers(len(DISTRACTOR_KINDS)))]
        if kind == "block":
            size = (float(rng.uniform(0.018, 0.032)), float(rng.uniform(0.018, 0.032)), float(rng.uniform(0.018, 0.04)))
        elif kind == "can":
            size = (float(rng.uniform(0.022, 0.032)), float(rng.uniform(0.025, 0.045)), 0.0)
        else:
            size = (float(rng.uniform(0.02, 0.03)), 0.0, 0.0)
        rgba = (*_colour(rng, (0.5, 1.0), (0.5, 1.0)), 1.0)
        yaw = float(rng.uniform(-np.pi, np.pi))
        probe = Distractor("", kind, (0.0, 0.0), yaw, size, rgba)
        for _ in range(200):
            xy = np.array([rng.uniform(*DISTRACTOR_REGION[0]), rng.uniform(*DISTRACTOR_REGION[1])])
            r = probe.radius + DISTRACTOR_CLEARANCE
            if np.linalg.norm(xy) < DISTRACTOR_BASE_CLEARANCE + probe.radius:
                continue
            if any(np.linalg.norm(xy - c) < r + rc for c, rc in keep_out):
                continue
            if any(np.all(np.abs(xy - c) < h + probe.radius + HAND_CLEARANCE) for c, h in regions):
                continue
            break
        else:
            continue  # no room for this one: fewer distractors
        d = replace(probe, name=f"distractor_{i}", xy=(float(xy[0]), float(xy[1])))
        keep_out = keep_out + [(xy, d.radius)]
        out.append(d)
    return tuple(out)


def _texture(rng: np.random.Generator, repeat: float) -> Texture:
    return Texture("checker" if rng.uniform() < 0.5 else "gradient", _colour(rng, (0.3, 1.0), (0.3, 1.0)),
                   _colour(rng, (0.3, 1.0), (0.3, 1.0)), _colour(rng, (0.5, 1.0), (0.6, 1.0)),
                   float(rng.uniform(0.01, 0.08)), (float(repeat * rng.uniform(0.5, 1.5)),) * 2)


def _background(rng: np.random.Generator) -> tuple[Piece, ...]:
    """Two walls behind and left of the robot and six to ten blocks of clutter in front of them,
    all at least BACKGROUND_CLEARANCE from the base, standing on the floor."""
    floor = TABLE_TOP_Z - 0.75
    pieces = [Piece("backdrop_back", (-1.25, 0.0, floor + 0.9), (0.02, 1.6, 0.9), 0.0, _texture(rng, 6), (1, 1, 1, 1)),
              Piece("backdrop_left", (0.4, 1.35, floor + 0.9), (1.6, 0.02, 0.9), 0.0, _texture(rng, 6), (1, 1, 1, 1))]
    for i in range(int(rng.integers(6, 11))):
        while True:
            a = rng.uniform(np.pi / 2, 1.15 * np.pi)  # from the left round to behind the base
            d = rng.uniform(BACKGROUND_CLEARANCE + 0.22, BACKGROUND_CLEARANCE + 0.45)  # a piece's half diagonal < 0.22
            xy = d * np.array([np.cos(a), np.sin(a)])
            if xy[1] < 1.25:
                break
        half = (float(rng.uniform(0.05, 0.15)), float(rng.uniform(0.05, 0.15)), float(rng.uniform(0.15, 0.6)))
        tex = _texture(rng, 2) if rng.uniform() < 0.5 else None
        pieces.append(Piece(f"clutter_{i}", (float(xy[0]), float(xy[1]), floor + half[2]), half,
                            float(rng.uniform(-np.pi, np.pi)), tex, (*_colour(rng, (0.4, 1.0), (0.4, 1.0)), 1.0)))
    return tuple(pieces)


def sample_dressing(variant: str, rng: np.random.Generator, spec: mujoco.MjSpec, task_bodies: list[str],
                    manipulands: tuple[str, ...], regions: list[tuple[np.ndarray, np.ndarray]]) -> Dressing:
    """The dressing of one episode of `variant`, drawn from `rng` (`dressing_rng`); `task_bodies`:
    the top-level bodies the task built into `spec`, `manipulands` those the robot grasps;
    `regions`: where they go (centre (2,), half extents (2,))."""
    check_variant(variant)
    if variant == "distractors":
        keep_out = [(c, r + (HAND_CLEARANCE - DISTRACTOR_CLEARANCE if name in manipulands else 0.0))
                    for name, c, r in occupied_circles(spec, task_bodies)]
        return Dressing(variant, distractors=_distractors(rng, keep_out, regions))
    if variant == "lighting":
        key_dir = (float(rng.uniform(-0.6, 0.6)), float(rng.uniform(-0.6, 0.6)), -1.0)
        lights = (Light("key", _colour(rng, (0.4, 0.9), (0.6, 0.95)), key_dir),
                  Light("fill", _colour(rng, (0.4, 0.9), (0.25, 0.5))))
        return Dressing(variant, lights=lights, headlight=_colour(rng, (0.3, 0.8), (0.2, 0.45)))
    if variant == "background":
        return Dressing(variant, table=_texture(rng, 8), floor=_texture(rng, 12), pieces=_background(rng))
    return Dressing(variant)


def _material(spec: mujoco.MjSpec, name: str, tex: Texture) -> str:
    builtin = {"checker": mujoco.mjtBuiltin.mjBUILTIN_CHECKER, "gradient": mujoco.mjtBuiltin.mjBUILTIN_GRADIENT}
    spec.add_texture(name=name, type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=builtin[tex.builtin], rgb1=list(tex.rgb1),
                     rgb2=list(tex.rgb2), mark=mujoco.mjtMark.mjMARK_RANDOM, markrgb=list(tex.mark_rgb),
                     random=tex.random, width=128, height=128)
    m = spec.add_material(name=name, texrepeat=list(tex.repeat), texuniform=True)
    m.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = name
    return name


def apply_dressing(spec: mujoco.MjSpec, dressing: Dressing) -> None:
    """Add `dressing` to a scene's spec (the task's objects already in it)."""
    wb = spec.worldbody
    kinds = {"block": mujoco.mjtGeom.mjGEOM_BOX, "can": mujoco.mjtGeom.mjGEOM_CYLINDER,
             "ball": mujoco.mjtGeom.mjGEOM_SPHERE}
    for d in dressing.distractors:
        body = wb.add_body(name=d.name, pos=[d.xy[0], d.xy[1], TABLE_TOP_Z + d.half_height], quat=yaw_quat(d.yaw))
        body.add_freejoint(name=f"{d.name}_free")
        world_geom(body, d.name, d.kind, type=kinds[d.kind], size=list(d.size), rgba=list(d.rgba), density=400.0,
                   condim=6 if d.kind == "ball" else 4, friction=[1.0, 0.05, 0.02] if d.kind == "ball" else [1.0, 0.02, 0.001])
    for light in dressing.lights:
        spec_light = spec.light(light.name)
        spec_light.diffuse = list(light.diffuse)
        if light.dir is not None:
            spec_light.dir = list(light.dir)
    if dressing.headlight is not None:
        spec.visual.headlight.diffuse = list(dressing.headlight)
        spec.visual.headlight.ambient = [0.3 * c for c in dressing.headlight]
    if dressing.table is not None or dressing.floor is not None:
        spec.compiler.discardvisual = False  # else the compiler drops every texture (the robot has no visual-only geoms)
    if dressing.table is not None:
        table = spec.geom(f"{TABLE}/top")
        table.material, table.rgba = _material(spec, "variant_table", dressing.table), [1, 1, 1, 1]
    if dressing.floor is not None:
        floor = spec.geom("floor")
        floor.material, floor.rgba = _material(spec, "variant_floor", dressing.floor), [1, 1, 1, 1]
    for p in dressing.pieces:
        g = wb.add_geom(name=p.name, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(p.half), pos=list(p.pos),
                        quat=yaw_quat(p.yaw), rgba=list(p.rgba))
        if p.texture is not None:
            g.material, g.rgba = _material(spec, f"variant_{p.name}", p.texture), [1, 1, 1, 1]
        g.contype, g.conaffinity = BACKGROUND_CONTYPE, 0
