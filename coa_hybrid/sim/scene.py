"""The shared scene: the Panda on a table, lights, the fixed cameras; and the mirror of the
MuJoCo scene into planner shapes (one source of truth for collision geometry)."""

from __future__ import annotations

import mujoco
import numpy as np

from coa_hybrid.constants import PHYSICS_DT
from planners.shapes import Shape
from robots.cameras import CAMERAS, CameraSpec
from robots.mujoco_panda import WORLD_CONAFFINITY, WORLD_CONTYPE, build_panda_spec

TABLE = "table"
#: Table top height in the world (the robot base stands on it at the origin) [m].
TABLE_TOP_Z = 0.0
TABLE_HALF = (0.65, 0.75, 0.02)
TABLE_CENTER_XY = (0.40, 0.0)

_GEOM_KIND = {
    mujoco.mjtGeom.mjGEOM_BOX: "box",
    mujoco.mjtGeom.mjGEOM_SPHERE: "sphere",
    mujoco.mjtGeom.mjGEOM_CYLINDER: "cylinder",
    mujoco.mjtGeom.mjGEOM_CAPSULE: "capsule",
    mujoco.mjtGeom.mjGEOM_ELLIPSOID: "ellipsoid",
}


def world_geom(body: mujoco.MjsBody, obj: str, part: str, **kw) -> mujoco.MjsGeom:
    """A geom of scene object `obj` that collides with the robot and other objects. It is named
    "<obj>/<part>": the object name survives MuJoCo fusing static bodies into the world."""
    geom = body.add_geom(name=f"{obj}/{part}", **kw)
    geom.contype, geom.conaffinity = WORLD_CONTYPE, WORLD_CONAFFINITY
    return geom


def build_base_spec(cameras: tuple[CameraSpec, ...] = CAMERAS) -> mujoco.MjSpec:
    """Panda + table + floor + lights + fixed cameras; tasks add their objects to it."""
    spec = build_panda_spec(cameras=cameras)
    spec.modelname = "coa_scene"
    spec.option.timestep = PHYSICS_DT
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 960
    spec.visual.quality.shadowsize = 2048
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
                     rgb1=[0.55, 0.65, 0.78], rgb2=[0.12, 0.14, 0.18], width=256, height=256)
    wb = spec.worldbody
    floor = wb.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1],
                        pos=[0, 0, TABLE_TOP_Z - 0.75], rgba=[0.55, 0.55, 0.6, 1])
    floor.contype, floor.conaffinity = WORLD_CONTYPE, WORLD_CONAFFINITY  # dropped objects land on it
    table = wb.add_body(name=TABLE, pos=[TABLE_CENTER_XY[0], TABLE_CENTER_XY[1], TABLE_TOP_Z - TABLE_HALF[2]])
    world_geom(table, TABLE, "top", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(TABLE_HALF),
               rgba=[0.78, 0.66, 0.50, 1], friction=[1.0, 0.01, 0.001])
    wb.add_light(name="key", pos=[0.6, -0.4, 2.0], dir=[-0.2, 0.2, -1.0], diffuse=[0.7, 0.7, 0.7], castshadow=True)
    wb.add_light(name="fill", pos=[1.5, 0.8, 1.5], dir=[-1.0, -0.5, -1.0], diffuse=[0.35, 0.35, 0.35], castshadow=False)
    for cam in cameras:
        if cam.body is None:
            wb.add_camera(name=cam.name, pos=list(cam.pos), xyaxes=list(cam.mujoco_xyaxes()), fovy=cam.fovy_deg)
    return spec


def yaw_quat(yaw: float) -> list[float]:
    """The MuJoCo quaternion (w, x, y, z) of a turn by `yaw` [rad] about the world z axis."""
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def object_of_geom(model: mujoco.MjModel, g: int) -> str | None:
    """The scene object a world geom belongs to ("<obj>/<part>" naming), None for others."""
    name = model.geom(g).name
    return name.split("/", 1)[0] if "/" in name else None


def mirror_shapes(model: mujoco.MjModel, data: mujoco.MjData, objects: set[str] | None = None) -> list[Shape]:
    """Planner shapes of every world-colliding primitive geom at the current state, named by the
    object (top-level body) they belong to; `objects` restricts which objects."""
    shapes = []
    for g in range(model.ngeom):
        if model.geom_contype[g] != WORLD_CONTYPE:
            continue
        kind = _GEOM_KIND.get(int(model.geom_type[g]))
        if kind is None:
            continue
        name = object_of_geom(model, g)
        if name is None or objects is not None and name not in objects:
            continue
        T = np.eye(4)
        T[:3, :3] = data.geom_xmat[g].reshape(3, 3)
        T[:3, 3] = data.geom_xpos[g]
        shapes.append(Shape(name, kind, tuple(model.geom_size[g]), T))
    return shapes
