"""Affordance pixels lifted to 3D with a calibrated camera and its depth image.

A grasp's TCP pixel shows the object's top: the fingers close half way between that height and
the support, so the TCP point is taken on its ray at that height, the pad pixels on theirs at
the same height. A placement point is where the object's centre comes to rest, often hidden
behind a bin wall: it is lifted on its ray to the region's resting height. A movement point is
in the air: it is lifted on its ray at a height interpolated from the TCP's height now to the
chain's goal height, never behind the surface the depth image shows.
"""

from __future__ import annotations

import numpy as np

from coa_hybrid.affordances.types import AffordanceChain
from robots.cameras import PinholeCamera, depth_at, pixel_index


def lift_surface(camera: PinholeCamera, uv: np.ndarray, depth: np.ndarray, robot_mask: np.ndarray | None = None,
                 support_z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """World points (k, 3) of pixels uv (k, 2) on the surfaces the depth image (H, W) [m] shows, and
    (k,) bool which are; pixels outside the image, without depth or showing the robot
    (robot_mask (H, W) bool) are lifted onto the support plane at support_z [m] instead."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    z = depth_at(depth, uv)
    ok = camera.in_image(uv) & np.isfinite(z) & (z > 0)
    if robot_mask is not None:
        ij = pixel_index(uv, depth.shape[1], depth.shape[0])
        ok &= ~robot_mask[ij[:, 1], ij[:, 0]]
    pts = camera.unproject(uv, np.where(ok, z, 1.0))
    if not np.all(ok):
        pts[~ok] = camera.at_height(uv[~ok], np.full(int(np.sum(~ok)), support_z))[0]
    return pts, ok


def lift_grasp(camera: PinholeCamera, uv: np.ndarray, depth: np.ndarray, robot_mask: np.ndarray | None = None,
               support_z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Grasp pixels uv (k, 2) (TCP first, then the pads) -> world points (k, 3) at the closing
    height, half way from the surface the TCP pixel shows down to the support, and (k,) bool
    whether the TCP pixel showed a surface (the pads count as on it)."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    surf, on = lift_surface(camera, uv[:1], depth, robot_mask, support_z)
    z = support_z + 0.5 * max(0.0, surf[0, 2] - support_z)
    pts = camera.at_height(uv, np.full(len(uv), z))[0]
    return pts, np.concatenate([on, np.ones(len(uv) - 1, bool)])


def lift_movement(camera: PinholeCamera, uv: np.ndarray, depth: np.ndarray, z_start: float, z_goal: float,
                  floor: float = 0.0) -> np.ndarray:
    """World points (m, 3) of a movement polyline uv (m, 2): on each ray at the height interpolated
    from z_start to z_goal [m] by arc length in the image, at least `floor` [m] (along the optical
    axis) in front of the surface the depth image (H, W) shows at that pixel."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    seg = np.linalg.norm(np.diff(uv, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    frac = s / s[-1] if s[-1] > 1e-9 else np.linspace(0.0, 1.0, len(uv))
    pts = camera.at_height(uv, z_start + frac * (z_goal - z_start))[0]
    z_surf = depth_at(depth, uv)
    o = camera.T_world_cam[:3, 3]
    z_pt = (pts - o) @ camera.T_world_cam[:3, 2]  # depth along the optical axis
    behind = camera.in_image(uv) & np.isfinite(z_surf) & (z_surf > 0) & (z_pt > z_surf - floor)
    if np.any(behind):
        scale = np.maximum(z_surf[behind] - floor, 1e-3) / z_pt[behind]
        pts[behind] = o + (pts[behind] - o) * scale[:, None]
    return pts


def lift_targets(chain: AffordanceChain, camera: PinholeCamera, depth: np.ndarray) -> AffordanceChain:
    """The chain's grasp and placement points lifted by the depth image (H, W) [m] at their pixels;
    object and movement dropped."""
    return chain.without("object", "movement").lifted(camera, depth)
