"""The planner's IK: collision-free solutions near a seed, on its branch for straight moves,
each reported as an `ik[...]` check."""

from __future__ import annotations

import numpy as np

from coa_hybrid.agents.planner.config import ExpertConfig
from coa_hybrid.errors import EpisodeAborted
from coa_hybrid.report import Check, FailureCategory, SafetyReport
from planners.collision import CollisionQuery, CollisionWorld
from planners.ik import IKProblem, IKResult, PoseSolution, solve_ik
from planners.path import check_path
from robots.limits import FRANKA_LIMITS, HOME_Q
from robots.pinocchio_panda import PinocchioPanda

#: `PoseSolver.solve`'s reason when no IK solution reaches the pose
UNREACHABLE = "unreachable"


class PoseSolver:
    """IK seeded from the episode's random stream (`rng`, from the episode's seed)."""

    def __init__(self, panda: PinocchioPanda, world: CollisionWorld, report: SafetyReport, config: ExpertConfig,
                 seed: int):
        self.panda, self.world, self.report, self.cfg = panda, world, report, config
        self.rng = np.random.default_rng(seed)

    def solve(self, T_world_tcp: np.ndarray, q_seed: np.ndarray, query: CollisionQuery,
              max_jump: float | None = None) -> PoseSolution:
        """A collision-free IK solution close to q_seed (7,), or None with the reason.

        Tries q_seed first, then random seeds (near the home posture first, then anywhere) and keeps
        the valid solution nearest q_seed; with `max_jump` [rad], a solution farther than that from
        q_seed in any joint does not count (a short straight move stays on its branch)."""
        best: IKResult | None = None
        colliding: tuple = ()
        valid: list[np.ndarray] = []
        jumped = 0
        for attempt in range(self.cfg.ik_attempts):
            if attempt == 0:
                seed_q = q_seed
            elif attempt <= self.cfg.ik_attempts // 2:  # the home branch first: no base flips, no elbow flips
                seed_q = np.clip(self.rng.normal(HOME_Q, 0.5), FRANKA_LIMITS.q_min, FRANKA_LIMITS.q_max)
            else:
                seed_q = self.rng.uniform(FRANKA_LIMITS.q_min, FRANKA_LIMITS.q_max)
            res = solve_ik(self.panda, IKProblem(T_world_tcp, seed_q, q_posture=q_seed), solver=self.cfg.ik_solver)
            if best is None or res.position_error < best.position_error:
                best = res
            if res.ok and max_jump is not None and float(np.max(np.abs(res.q - q_seed))) > max_jump:
                jumped += 1
                continue
            if res.ok and self.world.is_valid(res.q, query):
                if attempt == 0:
                    return PoseSolution(res.q, "reachable and collision-free", res.position_error)
                valid.append(res.q)
                if len(valid) >= 3:
                    break
            elif res.ok:
                colliding = self.world.check(res.q, query, clearance=False).pairs
        if valid:
            q = min(valid, key=lambda v: float(np.max(np.abs(v - q_seed))))
            return PoseSolution(q, f"reachable and collision-free ({len(valid)} branches, nearest kept)", 0.0)
        if not best.ok:
            reason = UNREACHABLE
        elif colliding:
            reason = f"every solution in collision, e.g. {list(colliding)}"
        else:
            reason = f"every solution {jumped}x more than {max_jump} rad from the start (another branch)"
        return PoseSolution(None, reason, best.position_error)

    def straight(self, T_world_tcp: np.ndarray, q_from: np.ndarray, query: CollisionQuery, collides: str,
                 scale: float = 1.0) -> PoseSolution:
        """`solve` for a short straight move from q_from: within `max_straight_jump` (times `scale`)
        of it, and its straight joint line free under `query` (else the reason `collides`)."""
        q, reason, err = self.solve(T_world_tcp, q_from, query, max_jump=scale * self.cfg.max_straight_jump)
        if q is not None and not check_path(self.world, np.stack([q_from, q]), query, clearance_every=0).ok:
            return PoseSolution(None, collides, err)
        return PoseSolution(q, reason, err)

    def check(self, name: str, T_world_tcp: np.ndarray, q: np.ndarray | None, reason: str, err: float) -> Check:
        """Report an IK result as the check `ik[name]`."""
        tol = IKProblem.position_tol
        code = "OK" if q is not None else ("E_IK_COLLISION" if "collision" in reason or "collides" in reason
                                           else "E_IK_UNREACHABLE")
        return self.report.add(Check(
            f"ik[{name}]", "ik", "pass" if q is not None else "fail", code,
            f"TCP at {np.round(T_world_tcp[:3, 3], 3).tolist()}: {reason}",
            value=err, threshold=tol, unit="m", margin=tol - err))

    def require(self, T_world_tcp: np.ndarray, q_seed: np.ndarray, name: str, query: CollisionQuery) -> np.ndarray:
        """`solve`, reported as a check; the episode aborts when there is no solution."""
        q, reason, err = self.solve(T_world_tcp, q_seed, query)
        self.check(name, T_world_tcp, q, reason, err)
        if q is None:
            raise EpisodeAborted(FailureCategory.IK_FAILED)
        return q
