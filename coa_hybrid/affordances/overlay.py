"""The visual form of a Chain of Affordance: drawn onto a camera frame with OpenCV.

As in the paper's visual prompts: the object box and the grasp / spatial points
thick and high-contrast (semi-transparent fill, white rim), the movement
trajectory thin and low-saliency; each affordance type in its own colour (RGB).
Sizes scale with the image so a 128 px policy frame and a 512 px video frame
read the same.
"""

from __future__ import annotations

import cv2
import numpy as np

from coa_hybrid.affordances.types import AffordanceChain
from robots.cameras import project

COLOURS = {
    "object": (255, 200, 0),
    "grasp": (255, 40, 40),
    "spatial": (40, 120, 255),
    "movement": (40, 220, 120),
}
#: A second palette for a chain drawn beside another (e.g. verified next to learned).
ALT_COLOURS = {
    "object": (255, 120, 220),
    "grasp": (255, 150, 0),
    "spatial": (0, 220, 255),
    "movement": (255, 255, 255),
}


def _scale(img: np.ndarray) -> float:
    return max(img.shape[0], img.shape[1]) / 256.0


def draw_polyline(img: np.ndarray, uv: np.ndarray, colour: tuple[int, int, int], thickness: int = 1,
                  alpha: float = 0.7) -> None:
    """A thin, low-saliency line through pixels uv (N, 2), blended in place."""
    pts = np.round(np.asarray(uv, float) * 16).astype(np.int32).reshape(-1, 1, 2)
    if len(pts) < 2:
        return
    layer = img.copy()
    cv2.polylines(layer, [pts], False, colour, thickness, lineType=cv2.LINE_AA, shift=4)
    cv2.addWeighted(layer, alpha, img, 1.0 - alpha, 0, dst=img)


def draw_point(img: np.ndarray, uv, colour: tuple[int, int, int], radius: int = 5) -> None:
    """A thick, high-contrast point: semi-transparent filled disc with a white rim."""
    c = tuple(int(round(v * 16)) for v in uv)
    layer = img.copy()
    cv2.circle(layer, c, radius * 16, colour, -1, lineType=cv2.LINE_AA, shift=4)
    cv2.addWeighted(layer, 0.65, img, 0.35, 0, dst=img)
    cv2.circle(img, c, radius * 16, (255, 255, 255), 1, lineType=cv2.LINE_AA, shift=4)


def draw_box(img: np.ndarray, box, colour: tuple[int, int, int], thickness: int = 2) -> None:
    """A thick box with a light translucent fill."""
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    layer = img.copy()
    cv2.rectangle(layer, (x0, y0), (x1, y1), colour, -1)
    cv2.addWeighted(layer, 0.18, img, 0.82, 0, dst=img)
    cv2.rectangle(img, (x0, y0), (x1, y1), colour, thickness, lineType=cv2.LINE_AA)


def draw_chain(img: np.ndarray, chain: AffordanceChain, *, colours: dict[str, tuple[int, int, int]] = COLOURS,
               kinds: tuple[str, ...] = ("object", "grasp", "spatial", "movement"), thin: bool = False) -> np.ndarray:
    """Draw the selected affordances of `chain` (in this image's pixels) onto img (H, W, 3) in place;
    `thin`: half-size marks (a chain shown for comparison)."""
    s = _scale(img) * (0.5 if thin else 1.0)
    if chain.movement is not None and "movement" in kinds:
        draw_polyline(img, chain.movement.uv, colours["movement"], max(1, int(round(s))), alpha=0.6)
    if chain.object is not None and "object" in kinds:
        draw_box(img, chain.object.box, colours["object"], max(1, int(round(2 * s))))
    for kind in ("spatial", "grasp"):
        a = getattr(chain, kind)
        if a is not None and kind in kinds:
            for p in a.points:
                draw_point(img, p, colours[kind], max(2, int(round(4 * s))))
    return img


def draw_world(img: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, *,
               movement: np.ndarray | None = None, points: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """Project world-frame movement (N, 3) and named points (3,) into img (H, W, 3) in place.
    Point names "grasp*" take the grasp colour, others the spatial colour."""
    s = _scale(img)
    if movement is not None and len(movement) >= 2:
        uv, z = project(movement, K, T_world_cam)
        draw_polyline(img, uv[z > 0], COLOURS["movement"], max(1, int(round(s))))
    for name, p in (points or {}).items():
        uv, z = project(np.asarray(p)[None], K, T_world_cam)
        if z[0] > 0:
            draw_point(img, uv[0], COLOURS["grasp" if name.startswith("grasp") else "spatial"], max(2, int(round(4 * s))))
    return img


def caption(img: np.ndarray, text: str) -> np.ndarray:
    h = max(12, int(round(18 * _scale(img) / 2)))
    cv2.rectangle(img, (0, 0), (img.shape[1], h), (0, 0, 0), -1)
    cv2.putText(img, text, (4, h - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.42 * h / 18, (255, 255, 255), 1, cv2.LINE_AA)
    return img
