"""The camera rig: two fixed views (front, side) and a wrist camera.

Conventions: `K` is the 3x3 pinhole intrinsics in pixels; `T_world_cam` is the
4x4 pose of the camera in the world in the OpenCV convention (x right, y down,
z forward). MuJoCo cameras look along their -z with y up; `mujoco_to_opencv`
converts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: MuJoCo camera axes -> OpenCV camera axes (flip y and z).
R_MJCAM_CVCAM = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class CameraSpec:
    """A camera. Fixed cameras give `pos` and `lookat` in the world [m];
    a mounted camera gives `body` and `pos`/`lookat` in that body's frame."""

    name: str
    fovy_deg: float
    pos: tuple[float, float, float]
    lookat: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    body: str | None = None

    def __post_init__(self) -> None:
        if not 1.0 < self.fovy_deg < 179.0:
            raise ValueError(f"camera {self.name}: fovy_deg must be in (1, 179), got {self.fovy_deg}")
        if np.allclose(self.pos, self.lookat):
            raise ValueError(f"camera {self.name}: pos and lookat coincide")

    def mujoco_xyaxes(self) -> np.ndarray:
        """The camera's x and y axes (6,) in its parent frame, MuJoCo convention."""
        fwd = np.asarray(self.lookat, float) - np.asarray(self.pos, float)
        fwd /= np.linalg.norm(fwd)
        x = np.cross(fwd, np.asarray(self.up, float))
        if np.linalg.norm(x) < 1e-9:
            raise ValueError(f"camera {self.name}: up is parallel to the view direction")
        x /= np.linalg.norm(x)
        y = np.cross(x, fwd)
        return np.concatenate([x, y])


def intrinsics_matrix(fovy_deg: float, width: int, height: int) -> np.ndarray:
    """Pinhole intrinsics (3, 3) of a MuJoCo camera with square pixels."""
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def mujoco_to_opencv(cam_xpos: np.ndarray, cam_xmat: np.ndarray) -> np.ndarray:
    """T_world_cam (4, 4), OpenCV axes, from MuJoCo's camera position (3,) and rotation (9,)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(cam_xmat, float).reshape(3, 3) @ R_MJCAM_CVCAM
    T[:3, 3] = cam_xpos
    return T


def project(points_world: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and depths (N,) [m] of world points (N, 3)."""
    pts = np.atleast_2d(np.asarray(points_world, float))
    T_cam_world = np.linalg.inv(T_world_cam)
    p_cam = pts @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = p_cam[:, 2]
    uv = (p_cam @ K.T)[:, :2] / z[:, None]
    return uv, z


def unproject(uv: np.ndarray, depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """World points (N, 3) of pixels (N, 2) at depths (N,) [m] along the optical axis."""
    uv = np.atleast_2d(np.asarray(uv, float))
    z = np.asarray(depth, float).reshape(-1)
    ones = np.ones((uv.shape[0], 1))
    rays = np.hstack([uv, ones]) @ np.linalg.inv(K).T
    p_cam = rays * z[:, None]
    return p_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]


#: a camera ray whose height changes by less than this per unit depth [m] counts as level
RAY_LEVEL = 1e-9


def pixel_index(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """(k, 2) integer (column, row) of pixels uv (k, 2): rounded to the nearest pixel, clamped into the image."""
    return np.clip(np.rint(np.asarray(uv, float).reshape(-1, 2)).astype(int), 0, [width - 1, height - 1])


def depth_at(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(k,) the depth image (H, W) [m] read at pixels uv (k, 2) (`pixel_index`)."""
    h, w = depth.shape
    ij = pixel_index(uv, w, h)
    return depth[ij[:, 1], ij[:, 0]].astype(float)


@dataclass(frozen=True)
class PinholeCamera:
    """A calibrated camera: intrinsics K (3, 3) [px] for a width x height image, and its pose
    T_world_cam (4, 4), OpenCV axes."""

    name: str
    K: np.ndarray
    T_world_cam: np.ndarray
    width: int
    height: int

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) and depths (N,) [m] of world points (N, 3)."""
        return project(points_world, self.K, self.T_world_cam)

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """World points (N, 3) of pixels (N, 2) at depths (N,) [m] along the optical axis."""
        return unproject(uv, depth, self.K, self.T_world_cam)

    def at_height(self, uv: np.ndarray, heights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (k, 3) where the rays through pixels uv (k, 2) reach world heights (k,) [m], and
        (k,) bool whether each ray reaches its height (ahead of the camera, not level); a ray that
        does not gets its point at unit depth."""
        uv = np.asarray(uv, float).reshape(-1, 2)
        o = self.T_world_cam[:3, 3]
        d = self.unproject(uv, np.ones(len(uv))) - o
        level = np.abs(d[:, 2]) < RAY_LEVEL
        s = (np.asarray(heights, float) - o[2]) / np.where(level, -RAY_LEVEL, d[:, 2])
        reaches = ~level & (s > 0)
        return o + np.where(s > 0, s, 1.0)[:, None] * d, reaches

    def in_image(self, uv: np.ndarray) -> np.ndarray:
        """(N,) bool: the pixel lies inside the image."""
        uv = np.atleast_2d(uv)
        return (uv[:, 0] >= 0) & (uv[:, 0] < self.width) & (uv[:, 1] >= 0) & (uv[:, 1] < self.height)


#: The default rig. Front and side are like the paper's two ZED cameras, framed on the
#: workspace (what the policy sees); the wrist camera rides on the hand looking along the
#: fingers; the overview camera frames the whole robot for videos and figures.
FRONT = CameraSpec("front", 55.0, pos=(1.22, 0.0, 0.78), lookat=(0.47, 0.02, 0.03))
OVERVIEW = CameraSpec("overview", 50.0, pos=(1.75, 0.0, 1.05), lookat=(0.30, 0.02, 0.22))
SIDE = CameraSpec("side", 55.0, pos=(0.45, -1.45, 0.85), lookat=(0.35, 0.05, 0.2))
WRIST = CameraSpec("wrist", 70.0, pos=(0.06, 0.0, 0.03), lookat=(0.0, 0.0, 0.25), up=(1.0, 0.0, 0.0), body="panda_hand")
CAMERAS: tuple[CameraSpec, ...] = (FRONT, SIDE, WRIST, OVERVIEW)
