"""Verification and refinement of a predicted affordance chain, against the robot and the scene.

The policy predicts its chain in one camera's pixels; the caller lifts it to 3D with the
depth image and the camera calibration. The verifier checks each affordance and gives it a
verdict:

- object: the box is finite, non-degenerate, inside the image, and overlaps a segmented
  object (perception check);
- grasp: a top-down grasp pose built from the points (TCP point, closing axis from the two
  pad points) is reachable by IK within the joint limits, collision-free at pre-grasp and
  grasp, and the straight approach between them is free;
- spatial: each placement point is finite, inside the target region, leaves the object clear
  of the scene (coal), and its release pose is reachable; bad points are dropped;
- movement: the polyline, turned into joint waypoints by IK, is collision-free at the check
  resolution with a clearance margin (default 1 cm); unsafe stretches are re-planned by
  OMPL between the safe waypoints, and the refined TCP path is returned (to be projected
  back into the image as the new movement affordance).

Statuses: `accepted` (as predicted), `refined` (repaired, the repair is what is used),
`rejected` (unusable: the caller falls back to the planner-only path for that segment),
`skipped` (not selected at this step). Codes are `OK`, `R_*` (refined) or `E_*` (rejected).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from planners.collision import CONTACT_MARGIN, TRANSIT_CLEARANCE, CollisionQuery, CollisionWorld
from planners.errors import ConfigError
from planners.grasp import GraspConfig, GraspPose, grasp_poses, search_grasps
from planners.ik import DEFAULT_IK_SOLVER, IKProblem, PoseSolution, solve_ik
from planners.ompl_planner import PlannerConfig, plan_joint_path
from planners.path import CHECK_RESOLUTION, check_path, resample_polyline
from planners.placement import PLACEMENT_LIFT, placement_clearance
from planners.poses import closing_yaw, tcp_yaw, top_down_pose
from planners.shapes import Shape
from robots.pinocchio_panda import PinocchioPanda

STATUSES = ("accepted", "refined", "rejected", "skipped")
#: Horizontal reach of the Panda from its base axis [m] (datasheet 855 mm), with a little slack.
PANDA_REACH = 0.86
#: Half the finger opening drawn for a refined grasp's pad points [m].
PAD_HALF_WIDTH = 0.02


@dataclass(frozen=True)
class VerifierConfig:
    """clearance: margin the movement keeps from obstacles [m]; contact_margin: to the support while
    near it [m]; grasp: the grasp search's geometry; support_z: support plane height [m];
    min_box_px: smallest box side [px]; min_iou: box overlap that matches a segmented object;
    max_waypoint_step: largest joint move between two movement waypoints before it counts as a
    branch flip [rad]; raise_steps: heights a blocked waypoint is raised by in turn [m]; planner:
    OMPL settings for the refinement (a small budget: refinement runs inside the control loop)."""

    clearance: float = TRANSIT_CLEARANCE
    contact_margin: float = CONTACT_MARGIN
    grasp: GraspConfig = GraspConfig()
    support_z: float = 0.0
    support: str = "table"
    min_box_px: float = 2.0
    min_iou: float = 0.25
    max_waypoint_step: float = 0.8
    raise_steps: tuple[float, ...] = (0.05, 0.1, 0.15)
    resolution: float = CHECK_RESOLUTION
    ik_solver: str = DEFAULT_IK_SOLVER
    # a small budget counted in state checks (deterministic), with a wall-clock cap far above it
    planner: PlannerConfig = PlannerConfig(max_checks=4_000, timeout=10.0, simplify="none")

    def __post_init__(self) -> None:
        for name in ("clearance", "contact_margin", "min_box_px", "max_waypoint_step", "resolution"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ConfigError(f"{name} must be a finite value >= 0, got {v}")
        if not 0 < self.min_iou <= 1:
            raise ConfigError(f"min_iou must be in (0, 1], got {self.min_iou}")


@dataclass(frozen=True)
class Verdict:
    """The verdict on one affordance.

    world: the 3D points that are used (refined where repaired) (k, 3) [m]; q: joint
    configurations (grasp: pre-grasp and grasp (2, 7); movement: the refined joint path (n, 7));
    match: the segmented object the box matched; repaired: share of movement waypoints repaired;
    frechet: discrete Fréchet distance between the predicted and the verified movement [m];
    dropped: indices of dropped spatial points."""

    kind: str
    status: str
    code: str
    reason: str
    world: np.ndarray | None = field(default=None, repr=False)
    q: np.ndarray | None = field(default=None, repr=False)
    match: str | None = None
    repaired: float = 0.0
    frechet: float | None = None
    dropped: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {self.status!r}")

    @property
    def usable(self) -> bool:
        return self.status in ("accepted", "refined")

    def to_dict(self) -> dict:
        d = {"kind": self.kind, "status": self.status, "code": self.code, "reason": self.reason}
        if self.match is not None:
            d["match"] = self.match
        if self.kind == "movement" and self.status != "skipped":
            d["repaired_share"] = round(self.repaired, 4)
            d["frechet_m"] = None if self.frechet is None else round(self.frechet, 5)
        if self.dropped:
            d["dropped"] = list(self.dropped)
        if self.world is not None:
            d["world"] = np.round(self.world, 4).tolist()
        return d


def skipped(kind: str, reason: str = "not selected at this step") -> Verdict:
    return Verdict(kind, "skipped", "OK", reason)


def _rejected(kind: str, code: str, reason: str) -> Verdict:
    return Verdict(kind, "rejected", code, reason)


def discrete_frechet(a: np.ndarray, b: np.ndarray) -> float:
    """Discrete Fréchet distance between polylines a (n, d) and b (m, d) (Eiter & Mannila)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) == 0 or len(b) == 0:
        raise ValueError("discrete_frechet needs two non-empty polylines")
    d = np.linalg.norm(a[:, None] - b[None], axis=2)
    ca = np.empty_like(d)
    n, m = d.shape
    for i in range(n):
        for j in range(m):
            if i == 0 and j == 0:
                prev = 0.0
            elif i == 0:
                prev = ca[0, j - 1]
            elif j == 0:
                prev = ca[i - 1, 0]
            else:
                prev = min(ca[i - 1, j], ca[i - 1, j - 1], ca[i, j - 1])
            ca[i, j] = max(prev, d[i, j])
    return float(ca[-1, -1])


def box_iou(a: Sequence[float], b: Sequence[float]) -> float:
    """Intersection over union of two boxes (x0, y0, x1, y1)."""
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


# ---- the verifier ------------------------------------------------------------------------------
class ChainVerifier:
    """Checks one chain's affordances against the robot (IK, limits) and the world (coal)."""

    def __init__(self, panda: PinocchioPanda, world: CollisionWorld, config: VerifierConfig = VerifierConfig()):
        self.panda, self.world, self.cfg = panda, world, config

    def near_query(self, target: str | None) -> CollisionQuery:
        """Near the target: the target ignored (it is what the fingers close on), the support at
        the contact margin, everything else at the clearance."""
        return CollisionQuery(margin=self.cfg.clearance, ignore=frozenset({target}) if target else frozenset(),
                              margins=((self.cfg.support, self.cfg.contact_margin),))

    def transit_query(self) -> CollisionQuery:
        return CollisionQuery(margin=self.cfg.clearance)

    # ---- object ------------------------------------------------------------------------------
    def verify_object(self, box: Sequence[float] | None, image_wh: tuple[int, int],
                      segmented: dict[str, Sequence[float]]) -> Verdict:
        """box (x0, y0, x1, y1) [px] against the boxes of the segmented objects (name -> box)."""
        if box is None:
            return _rejected("object", "E_OBJECT_MISSING", "no box predicted")
        b = np.asarray(box, float)
        if b.shape != (4,) or not np.all(np.isfinite(b)):
            return _rejected("object", "E_NAN", f"box is not 4 finite numbers: {b.tolist()}")
        w, h = image_wh
        if min(b[2] - b[0], b[3] - b[1]) < self.cfg.min_box_px:
            return _rejected("object", "E_BOX_DEGENERATE",
                             f"box {np.round(b, 1).tolist()} is under {self.cfg.min_box_px} px on a side")
        if b[2] <= 0 or b[3] <= 0 or b[0] >= w or b[1] >= h:
            return _rejected("object", "E_BOX_OUTSIDE", f"box {np.round(b, 1).tolist()} is outside the {w}x{h} image")
        if not segmented:
            return _rejected("object", "E_OBJECT_NOT_SEEN", "no candidate object is visible in the segmentation")
        name, iou = max(((n, box_iou(b, sb)) for n, sb in segmented.items()), key=lambda t: t[1])
        if iou < self.cfg.min_iou:
            return _rejected("object", "E_OBJECT_MISMATCH",
                             f"box overlaps no segmented object (best {name}, IoU {iou:.2f} < {self.cfg.min_iou})")
        return Verdict("object", "accepted", "OK", f"matches {name} (IoU {iou:.2f})", match=name)

    # ---- grasp -------------------------------------------------------------------------------
    def verify_grasp(self, points: np.ndarray, q_current: np.ndarray, target: str | None, *,
                     lifted_on_surface: np.ndarray | None = None) -> Verdict:
        """points (k, 3) [m]: the TCP point, then (optionally) the two pad points."""
        pts = np.asarray(points, float).reshape(-1, 3)
        if len(pts) == 0 or not np.all(np.isfinite(pts)):
            return _rejected("grasp", "E_NAN", "grasp points are missing or not finite")
        cfg = self.cfg
        p = pts[0].copy()
        if np.hypot(p[0], p[1]) > PANDA_REACH:
            return _rejected("grasp", "E_GRASP_OUT_OF_REACH",
                             f"grasp point {np.round(p, 3).tolist()} is {np.hypot(p[0], p[1]):.2f} m from the base "
                             f"axis (reach {PANDA_REACH} m)")
        notes = []
        z_floor = cfg.support_z + cfg.grasp.min_finger_height  # the finger tips reach below the TCP
        z = max(z_floor, p[2])
        if lifted_on_surface is not None and not lifted_on_surface[0]:
            z = z_floor
            notes.append("TCP pixel shows the robot: grasped at the finger floor")
        if abs(z - p[2]) > 1e-9:
            notes.append(f"height {p[2]:.3f} -> {z:.3f} m")
        p[2] = z
        T_now = self.panda.fk(q_current).homogeneous
        if len(pts) >= 3 and np.linalg.norm(pts[2, :2] - pts[1, :2]) > 1e-3:
            yaw = closing_yaw(pts[2, :2] - pts[1, :2])
        else:
            yaw = tcp_yaw(T_now)
            notes.append("no closing axis: the current wrist yaw")
        near = self.near_query(target)

        def pre_grasp(pose: GraspPose, _) -> PoseSolution:
            pre = solve_ik(self.panda, IKProblem(pose.pre, q_current), solver=cfg.ik_solver)
            if not pre.ok:
                return PoseSolution(None, "pre-grasp unreachable")
            if not self.world.is_valid(pre.q, self.transit_query()):
                return PoseSolution(None, f"pre-grasp collides: {list(self.world.check(pre.q, self.transit_query(), clearance=False).pairs)}")
            return PoseSolution(pre.q, "")

        def approach(pose: GraspPose, q_pre: np.ndarray) -> PoseSolution:
            g = solve_ik(self.panda, IKProblem(pose.grasp, q_pre), solver=cfg.ik_solver)
            if not g.ok:
                return PoseSolution(None, "grasp unreachable")
            chk = check_path(self.world, np.stack([q_pre, g.q]), near, resolution=cfg.resolution,
                             clearance_every=0)
            if not chk.ok:
                return PoseSolution(None, f"approach collides near {chk.closest_pair[0]}-{chk.closest_pair[1]}")
            return PoseSolution(g.q, "")

        found = search_grasps(grasp_poses(p, (yaw, yaw + np.pi), cfg.grasp), (pre_grasp, approach))
        why = [reason for _, reason in found.tried]
        if found.pose is None:
            unreachable = all("unreachable" in w for w in why)
            return _rejected("grasp", "E_GRASP_UNREACHABLE" if unreachable else "E_GRASP_COLLISION",
                             f"grasp at {np.round(p, 3).tolist()}, {len(why)} poses tried: " +
                             "; ".join(sorted(set(why))[:3]))
        pose = found.pose
        if pose.tilt != 0.0:
            notes.append(f"tilted {np.degrees(pose.tilt):+.0f} deg about the closing axis")
        # the hand is symmetric: the wrist turned by 180 deg is the same grasp (said, not a refinement)
        said = notes + (["wrist turned 180 deg, same closing line"] if pose.turn == 1 else [])
        axis = pose.grasp[:3, 1]
        world = np.stack([p, p - PAD_HALF_WIDTH * axis, p + PAD_HALF_WIDTH * axis])
        status = "refined" if notes else "accepted"
        return Verdict("grasp", status, "OK" if status == "accepted" else "R_GRASP_ADJUSTED",
                       "reachable, pre-grasp and approach collision-free" + (f" ({'; '.join(said)})" if said else ""),
                       world=world, q=np.stack(found.q))

    # ---- spatial -----------------------------------------------------------------------------
    def verify_spatial(self, points: np.ndarray, region_lo: np.ndarray, region_hi: np.ndarray, *,
                       object_shapes: Sequence[Shape], reference: np.ndarray, obstacles: Sequence[Shape],
                       release_height: float, q_current: np.ndarray, resting_z: float | None = None) -> Verdict:
        """points (k, 3) [m]; the region is the box region_lo..region_hi (3,) [m]; the object
        (its shapes, centred at `reference`) rests at `resting_z` (default: the point's height);
        the release pose is top-down at `release_height` [m] above each point's xy."""
        pts = np.asarray(points, float).reshape(-1, 3)
        if len(pts) == 0:
            return _rejected("spatial", "E_SPATIAL_MISSING", "no placement points")
        lo, hi = np.asarray(region_lo, float), np.asarray(region_hi, float)
        keep, dropped, why = [], [], []
        yaw = tcp_yaw(self.panda.fk(q_current).homogeneous)
        for i, p in enumerate(pts):
            if not np.all(np.isfinite(p)):
                dropped.append(i), why.append(f"point {i} not finite")
                continue
            if np.any(p[:2] < lo[:2]) or np.any(p[:2] > hi[:2]) or not lo[2] <= p[2] <= hi[2]:
                dropped.append(i), why.append(f"point {i} {np.round(p, 3).tolist()} outside the target region")
                continue
            rest = p.copy()
            if resting_z is not None:
                rest[2] = resting_z
            if object_shapes:
                test = rest + [0.0, 0.0, PLACEMENT_LIFT]
                d = float(placement_clearance(test[None], object_shapes, reference, obstacles)[0])
                if d <= 0:
                    dropped.append(i), why.append(f"point {i}: the object would intersect the scene ({d * 1000:.1f} mm)")
                    continue
            T = top_down_pose(np.array([p[0], p[1], release_height]), yaw)
            r = solve_ik(self.panda, IKProblem(T, q_current), solver=self.cfg.ik_solver)
            if not r.ok:
                dropped.append(i), why.append(f"point {i}: release pose unreachable")
                continue
            keep.append(rest)
        if not keep:
            code = "E_NAN" if all("finite" in w for w in why) else (
                "E_SPATIAL_OUTSIDE" if all("outside" in w for w in why) else "E_SPATIAL_UNSAFE")
            return _rejected("spatial", code, "; ".join(why))
        status = "refined" if dropped else "accepted"
        return Verdict("spatial", status, "OK" if not dropped else "R_SPATIAL_DROPPED",
                       "free, inside the region, reachable" + (f"; dropped: {'; '.join(why)}" if why else ""),
                       world=np.array(keep), dropped=tuple(dropped))

    # ---- movement ----------------------------------------------------------------------------
    def _waypoint(self, T_now: np.ndarray, p: np.ndarray, seed_q: np.ndarray, query: CollisionQuery,
                  gap: int = 1) -> np.ndarray | None:
        """IK for the TCP at p with its current orientation, on the branch of seed_q (`gap` waypoints
        back: the allowed joint change grows with it), collision-free."""
        T = T_now.copy()
        T[:3, 3] = p
        r = solve_ik(self.panda, IKProblem(T, seed_q), solver=self.cfg.ik_solver)
        ok = r.ok and float(np.max(np.abs(r.q - seed_q))) <= gap * self.cfg.max_waypoint_step and \
            self.world.is_valid(r.q, query)
        return r.q if ok else None

    def verify_movement(self, points: np.ndarray, q_current: np.ndarray, query: CollisionQuery, *,
                        seed: int = 0) -> Verdict:
        """points (m, 3) [m]: the predicted TCP path, starting near the TCP now. The TCP keeps its
        current orientation along it."""
        pts = np.asarray(points, float).reshape(-1, 3)
        if len(pts) < 2 or not np.all(np.isfinite(pts)):
            return _rejected("movement", "E_NAN", "movement points are missing or not finite")
        cfg = self.cfg
        T_now = self.panda.fk(q_current).homogeneous
        if not self.world.is_valid(q_current, query):
            pair = self.world.check(q_current, query, clearance=False).pairs
            return _rejected("movement", "E_START_IN_COLLISION", f"the robot is already within the margin: {list(pair)}")
        # waypoints by IK, each from the previous one (the same branch)
        qs: list[np.ndarray | None] = [np.asarray(q_current, float)]
        repaired = np.zeros(len(pts), bool)
        raised = 0
        seed_q, gap = qs[0], 1
        for i, p in enumerate(pts[1:], start=1):
            q = self._waypoint(T_now, p, seed_q, query, gap)
            for dz in cfg.raise_steps if q is None else ():
                q = self._waypoint(T_now, p + [0.0, 0.0, dz], seed_q, query, gap)
                if q is not None:  # blocked (into the table, a wall, the pot): passed over instead
                    repaired[i] = True
                    raised += 1
                    break
            qs.append(q)
            seed_q, gap = (q, 1) if q is not None else (seed_q, gap + 1)
        path = [qs[0]]
        reasons = [f"{raised} blocked waypoint(s) raised clear"] if raised else []
        replanned = False
        i = 1
        if all(q is not None for q in qs) and check_path(self.world, np.array(qs), query, resolution=cfg.resolution,
                                                        clearance_every=0).ok:
            path, i = list(qs), len(qs)  # every segment free: what the loop finds, in one batched check
        while i < len(qs):
            if qs[i] is not None and check_path(self.world, np.stack([path[-1], qs[i]]), query,
                                                resolution=cfg.resolution, clearance_every=0).ok:
                path.append(qs[i])
                i += 1
                continue
            # the next waypoint that is itself safe; OMPL from the last safe one to it
            j = next((k for k in range(i if qs[i] is not None else i + 1, len(qs)) if qs[k] is not None), None)
            if j is None:
                repaired[i:] = True
                reasons.append(f"waypoints {i}..{len(qs) - 1} unreachable or in collision: movement truncated")
                break
            res = plan_joint_path(path[-1], qs[j], lambda q: self.world.is_valid(q, query), config=cfg.planner,
                                  seed=seed + i, motion_valid=lambda a, b, n: self.world.motion_valid(a, b, n, query))
            if not res.ok:
                repaired[i:] = True
                reasons.append(f"OMPL found no way to waypoint {j} ({res.status}): movement truncated")
                break
            repaired[i: max(j, i + 1)] = True  # the waypoints the OMPL path replaces
            reasons.append(f"segment to waypoint {j} re-planned by OMPL ({len(res.path)} states)")
            path.extend(res.path[1:])
            replanned = True
            i = j + 1
        q_path = np.array(path)
        if len(q_path) < 2:
            return Verdict("movement", "rejected", "E_MOVEMENT_UNSAFE",
                           "no safe waypoint after the start: " + "; ".join(reasons), repaired=1.0)
        # the dense re-check of a re-planned path (OMPL checked its motions at its own resolution);
        # without re-planning every segment was already checked at this resolution
        if replanned and not check_path(self.world, q_path, query, resolution=cfg.resolution, clearance_every=0).ok:
            return Verdict("movement", "rejected", "E_MOVEMENT_UNSAFE", "the refined path fails the dense re-check",
                           repaired=1.0)
        tcp = np.array([self.panda.fk(q).translation for q in q_path])
        verified = resample_polyline(tcp, len(pts))
        frechet = discrete_frechet(pts, verified)
        share = float(np.mean(repaired[1:]))
        if not np.any(repaired):
            clearance = self.world.min_clearance(q_path, query)[0]
            return Verdict("movement", "accepted", "OK",
                           f"collision-free at {cfg.resolution} rad, clearance at the waypoints "
                           f"{clearance * 1000:.1f} mm", world=verified, q=q_path, repaired=0.0,
                           frechet=frechet)
        return Verdict("movement", "refined", "R_MOVEMENT_REPLANNED", "; ".join(reasons), world=verified, q=q_path,
                       repaired=share, frechet=frechet)

