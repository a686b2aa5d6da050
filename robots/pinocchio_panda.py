"""The Panda in Pinocchio: arm-only kinematics plus collision geometry.

`load_pinocchio_panda()` returns the reduced model (fingers locked open) and a
GeometryModel whose self-collision pairs exclude the SRDF's disabled pairs.
Geometry comes from the capsule model for the links and hand (fast: a few us a
state) and from the mesh URDF's box fingers (accurate where grasps happen).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

from robots.description import PANDA, TCP_FRAME, PandaDescription
from robots.errors import InvalidFrame
from robots.limits import FINGER_JOINT_NAMES, FINGER_MAX, JOINT_NAMES

#: Geometry sources of `load_pinocchio_panda`.
GEOMETRY_KINDS = ("capsule", "mesh")


@dataclass(frozen=True)
class PinocchioPanda:
    """Immutable arm model (nq = 7) and its robot collision geometry."""

    model: pin.Model
    geom_model: pin.GeometryModel
    tcp_frame_id: int
    finger_opening: float  # each finger [m], as locked in the model
    geometry: str = "capsule"  # which of GEOMETRY_KINDS the collision geometry is

    def frame_id(self, name: str) -> int:
        if not self.model.existFrame(name):
            raise InvalidFrame(name, [f.name for f in self.model.frames])
        return self.model.getFrameId(name)

    @functools.cached_property
    def _fk_data(self) -> pin.Data:  # fk's work space, made once (cached_property writes past the frozen fields)
        return self.model.createData()

    def fk(self, q: np.ndarray, frame: str = TCP_FRAME) -> pin.SE3:
        """World pose of `frame` at joint positions q (7,): T_world_frame."""
        pin.framesForwardKinematics(self.model, self._fk_data, np.asarray(q, dtype=float))
        return self._fk_data.oMf[self.tcp_frame_id if frame == TCP_FRAME else self.frame_id(frame)].copy()


def _merge_capsules(geom: pin.GeometryModel) -> list[pin.GeometryObject]:
    """The capsule URDF writes each capsule as a cylinder plus two end spheres; make them one
    coal.Capsule (a third of the objects, the same volume)."""
    out, used = [], set()
    objs = list(geom.geometryObjects)
    for i, cyl in enumerate(objs):
        if not isinstance(cyl.geometry, coal.Cylinder):
            continue
        r, h = cyl.geometry.radius, cyl.geometry.halfLength
        axis = cyl.placement.rotation[:, 2]
        ends = [cyl.placement.translation + s * h * axis for s in (-1.0, 1.0)]
        caps = [j for j, o in enumerate(objs) if isinstance(o.geometry, coal.Sphere) and o.parentFrame == cyl.parentFrame
                and abs(o.geometry.radius - r) < 1e-9
                and min(np.linalg.norm(o.placement.translation - e) for e in ends) < 1e-3]
        if len(caps) != 2:
            continue
        used.update([i, *caps])
        out.append(pin.GeometryObject(cyl.name, cyl.parentJoint, cyl.parentFrame, cyl.placement,
                                      coal.Capsule(r, 2.0 * h)))
    out.extend(o for j, o in enumerate(objs) if j not in used)
    return out


def _collision_models(desc: PandaDescription, geometry: str) -> tuple[pin.Model, pin.GeometryModel]:
    model, mesh_geom = pin.buildModelsFromUrdf(
        str(desc.urdf_path), package_dirs=desc.package_dirs, geometry_types=pin.GeometryType.COLLISION
    )
    if geometry == "mesh":
        return model, mesh_geom
    _, caps_geom = pin.buildModelsFromUrdf(
        str(desc.capsule_urdf_path), package_dirs=desc.package_dirs, geometry_types=pin.GeometryType.COLLISION
    )
    geom = pin.GeometryModel()
    finger_links = ("panda_leftfinger", "panda_rightfinger")
    for obj in _merge_capsules(caps_geom):
        if not obj.name.startswith(finger_links):
            geom.addGeometryObject(obj)
    for obj in mesh_geom.geometryObjects:
        if obj.name.startswith(finger_links):
            geom.addGeometryObject(obj)
    return model, geom


def load_pinocchio_panda(
    *, geometry: str = "capsule", finger_opening: float = FINGER_MAX, desc: PandaDescription = PANDA
) -> PinocchioPanda:
    """Build the arm model with fingers locked at `finger_opening` [m] and self-collision pairs.

    geometry: "capsule" (links as capsules, box fingers) or "mesh" (link STLs).
    """
    if geometry not in GEOMETRY_KINDS:
        raise ValueError(f"geometry must be one of {GEOMETRY_KINDS}, got {geometry!r}")
    if not 0.0 <= finger_opening <= FINGER_MAX:
        raise ValueError(f"finger_opening must be in [0, {FINGER_MAX}] m, got {finger_opening}")
    full, geom = _collision_models(desc, geometry)
    geom.addAllCollisionPairs()
    pin.removeCollisionPairs(full, geom, str(desc.srdf_path))
    q0 = pin.neutral(full)
    lock = []
    for name in FINGER_JOINT_NAMES:
        jid = full.getJointId(name)
        q0[full.joints[jid].idx_q] = finger_opening
        lock.append(jid)
    model, (geom_reduced,) = pin.buildReducedModel(full, [geom], lock, q0)
    assert tuple(model.names[1:]) == JOINT_NAMES, model.names
    return PinocchioPanda(model, geom_reduced, model.getFrameId(TCP_FRAME), finger_opening, geometry)
