"""Drawing on camera frames: the planner's movement and points, in the affordance colours.

Conventions of the paper's visual prompts: points thick and high-contrast, the
movement trajectory thin and low-saliency. Colours are RGB.
"""

from __future__ import annotations

import cv2
import numpy as np

from robots.cameras import project

COLOURS = {
    "object": (255, 200, 0),
    "grasp": (255, 40, 40),
    "spatial": (40, 120, 255),
    "movement": (40, 220, 120),
}


def draw_polyline(img: np.ndarray, uv: np.ndarray, colour: tuple[int, int, int], thickness: int = 1) -> None:
    pts = np.round(uv).astype(np.int32).reshape(-1, 1, 2)
    if len(pts) >= 2:
        cv2.polylines(img, [pts], False, colour, thickness, lineType=cv2.LINE_AA)


def draw_point(img: np.ndarray, uv: np.ndarray, colour: tuple[int, int, int], radius: int = 5) -> None:
    """A thick, high-contrast point: semi-transparent filled disc with a white rim."""
    c = tuple(int(round(v)) for v in uv)
    layer = img.copy()
    cv2.circle(layer, c, radius, colour, -1, lineType=cv2.LINE_AA)
    cv2.addWeighted(layer, 0.6, img, 0.4, 0, dst=img)
    cv2.circle(img, c, radius, (255, 255, 255), 1, lineType=cv2.LINE_AA)


def draw_world(img: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, *,
               movement: np.ndarray | None = None, points: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """Project world-frame movement (N, 3) and named points (3,) into img (H, W, 3) in place.
    Point names "grasp*" take the grasp colour, others the spatial colour."""
    if movement is not None and len(movement) >= 2:
        uv, z = project(movement, K, T_world_cam)
        draw_polyline(img, uv[z > 0], COLOURS["movement"], 1)
    for name, p in (points or {}).items():
        uv, z = project(np.asarray(p)[None], K, T_world_cam)
        if z[0] > 0:
            draw_point(img, uv[0], COLOURS["grasp" if name.startswith("grasp") else "spatial"], 5)
    return img


def caption(img: np.ndarray, text: str) -> np.ndarray:
    cv2.rectangle(img, (0, 0), (img.shape[1], 18), (0, 0, 0), -1)
    cv2.putText(img, text, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    return img
