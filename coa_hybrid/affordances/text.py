"""The text form of a Chain of Affordance: one serialization, and a strict, helpful parser.

    object: trash [112, 80, 140, 104]. grasp: [126, 92]. spatial: [60, 40], [66, 44]. movement: [126, 92], [110, 70]

Affordances come in the order object, grasp, spatial, movement; a missing one is not
selected. Coordinates are integer pixels. `parse` never raises on bad text (what a
half-trained model emits): it returns the chain it could read and a list of problems.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from coa_hybrid.affordances.types import AFFORDANCE_TYPES, KINDS, AffordanceChain, ObjectAffordance

_KEY = re.compile(r"(object|grasp|spatial|movement)\s*:", re.IGNORECASE)
_NUM = r"[-+]?\d+(?:\.\d+)?"
_POINT = re.compile(rf"\[\s*({_NUM})\s*,\s*({_NUM})\s*\]")
_OBJECT = re.compile(r"^(?P<name>[^\[\]:.]*?)\s*\[(?P<nums>[^\]]*)\](?P<rest>.*)$", re.S)
_NAME_BAD = re.compile(r"[\[\]:.]")


def _fmt(v: float) -> str:
    return str(int(round(v)))


def serialize(chain: AffordanceChain) -> str:
    """The chain as reasoning text (pixels rounded to integers)."""
    parts = []
    if chain.object is not None:
        name = chain.object.name.strip()
        if _NAME_BAD.search(name):
            raise ValueError(f"object name {name!r} must not contain '[', ']', ':' or '.'")
        parts.append(f"object: {name} [{', '.join(_fmt(v) for v in chain.object.box)}]")
    for kind in ("grasp", "spatial", "movement"):
        a = getattr(chain, kind)
        if a is not None:
            parts.append(f"{kind}: " + ", ".join(f"[{_fmt(u)}, {_fmt(v)}]" for u, v in a.points))
    return ". ".join(parts) + ("." if parts else "")


@dataclass(frozen=True)
class ParseResult:
    """chain: what could be read; problems: one message per thing that could not."""

    chain: AffordanceChain
    problems: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return not self.problems


def parse(text: str, *, camera: str = "front", width: int | None = None, height: int | None = None) -> ParseResult:
    """Parse chain text. With width/height, points and boxes outside the image are reported
    (and kept: whether to trust them is the verifier's decision)."""
    problems: list[str] = []
    if not isinstance(text, str):
        return ParseResult(AffordanceChain(camera=camera), (f"expected text, got {type(text).__name__}",))
    matches = list(_KEY.finditer(text))
    if not matches:
        problems.append("empty chain text" if not text.strip() else
                        "no affordance found (expected 'object:', 'grasp:', 'spatial:' or 'movement:')")
        return ParseResult(AffordanceChain(camera=camera), tuple(problems))
    lead = text[: matches[0].start()].strip()
    if lead:
        problems.append(f"unexpected text before the first affordance: {lead[:40]!r}")
    found: dict[str, object] = {}
    last_order = -1
    for i, m in enumerate(matches):
        kind = m.group(1).lower()
        end = matches[i + 1].start() if i + 1 < len(matches) else len(text)
        body = text[m.end():end].strip()
        if body.endswith("."):
            body = body[:-1].rstrip()
        if kind in found:
            problems.append(f"{kind} appears twice; the first is kept")
            continue
        order = KINDS.index(kind)
        if order < last_order:
            problems.append(f"{kind} is out of order (expected object, grasp, spatial, movement)")
        last_order = max(last_order, order)
        value = _parse_object(body, problems) if kind == "object" else _parse_points(kind, body, problems)
        if value is not None:
            found[kind] = value
    chain = AffordanceChain(camera=camera, **found)
    if width is not None and height is not None:
        problems.extend(_bounds_problems(chain, width, height))
    return ParseResult(chain, tuple(problems))


def _parse_object(body: str, problems: list[str]) -> ObjectAffordance | None:
    m = _OBJECT.match(body)
    if not m:
        problems.append(f"object: expected 'name [x0, y0, x1, y1]', got {body[:40]!r}")
        return None
    name = m.group("name").strip()
    rest = m.group("rest").strip(" .\n\t")
    if rest:
        problems.append(f"object: ignored text {rest[:40]!r}")
    nums = re.fullmatch(rf"\s*({_NUM})\s*,\s*({_NUM})\s*,\s*({_NUM})\s*,\s*({_NUM})\s*", m.group("nums"))
    if not name:
        problems.append("object: the name is missing")
        return None
    if not nums:
        problems.append(f"object: the box needs 4 numbers, got [{m.group('nums')[:40]}]")
        return None
    box = tuple(float(v) for v in nums.groups())
    if not (box[0] < box[2] and box[1] < box[3]):
        problems.append(f"object: degenerate box {list(box)} (need x0 < x1 and y0 < y1)")
        return None
    return ObjectAffordance(name, box)


def _parse_points(kind: str, body: str, problems: list[str]):
    pts = [(float(a), float(b)) for a, b in _POINT.findall(body)]
    leftover = _POINT.sub("", body).replace(",", " ").strip()
    if leftover:
        problems.append(f"{kind}: ignored text {leftover[:40]!r}")
    cls = AFFORDANCE_TYPES[kind]
    if len(pts) < cls.min_points:
        problems.append(f"{kind}: needs at least {cls.min_points} point(s) '[u, v]', found {len(pts)}")
        return None
    return cls(tuple(pts))


def _bounds_problems(chain: AffordanceChain, width: int, height: int) -> list[str]:
    out = []
    if chain.object is not None:
        x0, y0, x1, y1 = chain.object.box
        if x0 < 0 or y0 < 0 or x1 > width or y1 > height:
            out.append(f"object: box {list(chain.object.box)} leaves the {width}x{height} image")
    for kind in ("grasp", "spatial", "movement"):
        a = getattr(chain, kind)
        if a is not None:
            bad = [p for p in a.points if not (0 <= p[0] < width and 0 <= p[1] < height)]
            if bad:
                out.append(f"{kind}: {len(bad)} point(s) outside the {width}x{height} image")
    return out
