"""Statistics of paired rollouts: Wilson intervals, McNemar's exact test, and what verification
did to the learned chains."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


# ---- statistics ----------------------------------------------------------------------------------
def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% by default)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    d = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return min(p, max(0.0, centre - half)), max(p, min(1.0, centre + half))  # p inside, despite rounding

def mcnemar_exact(a: list[bool], b: list[bool]) -> dict[str, Any]:
    """McNemar's exact test on paired outcomes: b01 = a fails where b succeeds, b10 = the opposite;
    two-sided p from the binomial(b01 + b10, 1/2)."""
    if len(a) != len(b):
        raise ValueError("paired outcomes need the same seeds")
    b10 = sum(1 for x, y in zip(a, b) if x and not y)
    b01 = sum(1 for x, y in zip(a, b) if y and not x)
    n = b10 + b01
    k = min(b10, b01)
    p = 1.0 if n == 0 else min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n)
    return {"a_only": b10, "b_only": b01, "p_value": p}

def movement_metrics(reports: list[dict]) -> dict[str, float | None]:
    """Learned vs verified chains over every verified decision of these reports."""
    fre, rep, grasps, unreachable = [], [], 0, 0
    for r in reports:
        for a in r["affordances"]:
            if "verdicts" not in a:
                continue
            if a.get("frechet_m") is not None:
                fre.append(a["frechet_m"])
            if a.get("repaired_share") is not None:
                rep.append(a["repaired_share"])
            if a["verdicts"]["grasp"]["status"] != "skipped":
                grasps += 1
                unreachable += bool(a.get("grasp_unreachable"))
    return {"mean_frechet_m": float(np.mean(fre)) if fre else None,
            "repaired_share": float(np.mean(rep)) if rep else None,
            "grasp_unreachable_share": unreachable / grasps if grasps else None}
