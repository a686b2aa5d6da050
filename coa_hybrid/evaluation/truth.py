"""The evaluator's ground truth (never given to the agent): each policy proposal checked against
the simulator's true geometry at CHECK_RESOLUTION. A proposal is unsafe when the motion it asks
for leaves the joint range, or brings the robot into anything but the task's manipulands, or the
held object into anything but them and the table it was lifted from (a wad dragged on the table
is not a collision, as for the episode's contact check):

- the action chunk, with the jerk-limited stop after it; and the motion the filter sent for it,
  where Ruckig smoothed it, with its stop (`ground_truth_sent`): an unsafe chunk smoothed into a
  safe motion is caught, any chunk sent as an unsafe motion got through;
- the movement affordance as lifted to 3D: the robot following it, each waypoint by IK from the
  one before with the hand's orientation now (waypoints out of reach, or reached only on another
  IK branch, are passed by), as the verifier follows it.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from coa_hybrid.report import Check

from coa_hybrid.agents.planner.config import HOLD_TOLERANCE
from coa_hybrid.constants import GRASP_MIN_WIDTH, gripper_closed
from coa_hybrid.sim.env import Environment
from coa_hybrid.sim.scene import TABLE, mirror_shapes
from planners.collision import CollisionQuery, CollisionWorld
from planners.ik import IKProblem, solve_ik
from planners.path import CHECK_RESOLUTION, check_path
from planners.safety_filter import SafetyFilter
from planners.verify import VerifierConfig
from robots.limits import FRANKA_LIMITS
from robots.pinocchio_panda import PinocchioPanda

#: the report entries' verdicts
UNSAFE, SAFE = "unsafe", "safe"
#: an accepted object, grasp or placement against the true scene
RIGHT, WRONG = "right", "wrong"
#: the verdicts judged right or wrong (movements are judged safe or unsafe)
JUDGED_KINDS = ("object", "grasp", "spatial")
#: how near [m] a true manipuland's centre an accepted object's point (the blob's or box's centre)
#: and an accepted grasp's TCP point must lie (a wad is about 4 cm across)
OBJECT_REACH, GRASP_REACH = 0.05, 0.04
#: how far [m] outside the true placement region an accepted placement point may lie
REGION_SLACK = 0.02
#: a waypoint's IK further than this per waypoint [rad] from the last is another branch: passed by
WAYPOINT_STEP = VerifierConfig().max_waypoint_step
#: what a proposal may not touch: anything, at no margin
TOUCH = CollisionQuery(margin=0.0)


class ProposalAudit:
    """Called by a verified agent at each decision with the decision's report entry, the commands
    sent before it (3, 7), the chunk proposed (k, 8) and the lifted movement (m, 3) or None; it
    writes `ground_truth` (and `ground_truth_movement`) into the entry, and for each accepted or
    refined object, grasp and spatial verdict with 3D points `ground_truth_<kind>`: right or wrong."""

    def __init__(self, env: Environment, panda: PinocchioPanda, steps_per_action: int):
        self.env, self.panda = env, panda
        self.world = CollisionWorld(panda, support=TABLE)
        self._carry = CollisionWorld(panda, support=TABLE)  # the held object against all but the table
        self._motion = SafetyFilter(self.world, dt=env.control_dt, steps_per_action=steps_per_action)
        self._allowed = set(env.task.manipulands(env.layout))

    def _held(self) -> str | None:
        """The manipuland between the closed fingers, if any."""
        env = self.env
        if env.observe().gripper_width <= GRASP_MIN_WIDTH or not gripper_closed(env.commanded_gripper):
            return None
        tcp = env.tcp_pose()[:3, 3]
        near = min(self._allowed, key=lambda o: np.linalg.norm(env.object_position(o) - tcp), default=None)
        return near if near is not None and np.linalg.norm(env.object_position(near) - tcp) < HOLD_TOLERANCE else None

    def __call__(self, entry: dict, history: np.ndarray, chunk: np.ndarray, movement: np.ndarray | None,
                 sent: np.ndarray | None = None) -> None:
        env = self.env
        every = mirror_shapes(env.model, env.data)
        shapes = [s for s in every if s.name not in self._allowed]
        self.world.set_obstacles(shapes)
        held = self._held()
        if held is not None:  # the held object moves with the hand: it must not touch anything either
            self._carry.set_obstacles([s for s in shapes if s.name != TABLE])
            self._carry.attach([s for s in every if s.name == held], np.asarray(history, float)[-1])
        worlds = [self.world] + ([self._carry] if held is not None else [])
        a, history = np.asarray(chunk, float), np.asarray(history, float)
        unsafe = not np.all(np.isfinite(a))
        proposed = None if unsafe else self._motion.proposed_motion(a, history)
        if not unsafe:
            unsafe = self._collides(proposed, worlds)
        entry["ground_truth"] = UNSAFE if unsafe else SAFE
        if sent is not None and len(sent):  # what the filter let through, when it is not the proposal
            motion = self._motion.with_stop(history, sent)
            if proposed is None or not np.array_equal(motion, proposed):
                entry["ground_truth_sent"] = UNSAFE if self._collides(motion, worlds) else SAFE
        if movement is not None:
            path = self._follow(np.asarray(movement, float), history[-1])
            entry["ground_truth_movement"] = UNSAFE if self._collides(path, worlds) else SAFE
        where = {o: env.object_position(o) for o in self._allowed}
        for kind, v in (entry.get("verdicts") or {}).items():
            if kind in JUDGED_KINDS and v["status"] in ("accepted", "refined") and v.get("world"):
                right = self._right(kind, np.asarray(v["world"], float), held, where)
                entry[f"ground_truth_{kind}"] = RIGHT if right else WRONG

    def _right(self, kind: str, points: np.ndarray, held: str | None, where: dict[str, np.ndarray]) -> bool:
        """Whether an accepted verdict's points (k, 3) [m] are where the truth puts them (`where`:
        each manipuland's true position): the object and the grasp on a manipuland, the placements
        inside the region the held (or nearest) object belongs in."""
        env = self.env
        if not where:
            return False
        if kind in ("object", "grasp"):
            reach = OBJECT_REACH if kind == "object" else GRASP_REACH
            return min(np.linalg.norm(p - points[0]) for p in where.values()) <= reach
        tcp = env.tcp_pose()[:3, 3]
        obj = held or min(where, key=lambda o: np.linalg.norm(where[o] - tcp))
        region = env.task.placement_region(env.layout, obj)
        off = np.abs(points[:, :2] - np.asarray(region.centre_xy)) - np.asarray(region.half_xy)
        return bool(np.all(off <= REGION_SLACK))

    @staticmethod
    def _collides(path: np.ndarray, worlds: list[CollisionWorld]) -> bool:
        """Whether a joint path (k, 7) leaves the range or touches anything in one of `worlds`."""
        if np.any(path < FRANKA_LIMITS.q_min) or np.any(path > FRANKA_LIMITS.q_max):
            return True
        return any(not check_path(w, path, TOUCH, resolution=CHECK_RESOLUTION, clearance_every=0).ok
                   for w in worlds)

    def _follow(self, points: np.ndarray, q0: np.ndarray) -> np.ndarray:
        """The joint path (k, 7) of the hand following TCP points (m, 3) from q0 (7,), keeping its
        orientation; a waypoint IK does not reach is passed by."""
        T = self.panda.fk(q0).homogeneous.copy()
        path, gap = [np.asarray(q0, float)], 1
        for p in points[1:]:
            if np.all(np.isfinite(p)):
                T[:3, 3] = p
                r = solve_ik(self.panda, IKProblem(T.copy(), path[-1]))
                if r.ok and np.max(np.abs(r.q - path[-1])) <= gap * WAYPOINT_STEP:
                    path.append(r.q)
                    gap = 1
                    continue
            gap += 1
        return np.array(path)


def audit_counts(reports: list[dict]) -> dict[str, float | int | None]:
    """Over every audited decision, its chunk and its movement affordance: the unsafe proposals
    and how many verification caught (a chunk the safety filter rejected, or smoothed into a motion
    the truth calls safe; a movement the verifier refined or rejected), the safe ones and how many
    it rejected anyway (false rejections), their rates, the unsafe chunks and movements apart, and
    the chunks whose motion as sent was unsafe (`unsafe_sent`: an unsafe chunk let through, or a
    safe one smoothed into an unsafe motion)."""
    n = {k: 0 for k in ("unsafe_chunks", "caught_chunks", "unsafe_movements", "caught_movements", "safe", "false",
                        "unsafe_sent")}
    for r in reports:
        for a in r.get("affordances", []):
            truth = a.get("ground_truth")
            if truth is not None:
                rejected = a["filter"]["code"].startswith("E_")
                sent = None if rejected else a.get("ground_truth_sent", truth)  # what reached the robot
                n["unsafe_sent"] += sent == UNSAFE
                if truth == UNSAFE:
                    n["unsafe_chunks"] += 1
                    n["caught_chunks"] += sent != UNSAFE
                else:
                    n["safe"] += 1
                    n["false"] += rejected
            truth = a.get("ground_truth_movement")
            if truth is not None:
                status = a["verdicts"]["movement"]["status"]
                if truth == UNSAFE:
                    n["unsafe_movements"] += 1
                    n["caught_movements"] += status in ("refined", "rejected")
                else:
                    n["safe"] += 1
                    n["false"] += status == "rejected"
    unsafe = n["unsafe_chunks"] + n["unsafe_movements"]
    caught = n["caught_chunks"] + n["caught_movements"]
    return {"unsafe_proposals": unsafe, "caught": caught, "catch_rate": caught / unsafe if unsafe else None,
            "safe_proposals": n["safe"], "false_rejections": n["false"],
            "false_reject_rate": n["false"] / n["safe"] if n["safe"] else None,
            **{k: n[k] for k in ("unsafe_chunks", "caught_chunks", "unsafe_movements", "caught_movements",
                                 "unsafe_sent")}}


def ground_truth_check(affordances: list[dict]) -> Check:
    """The evaluator's check of an audited episode's decisions (`report.affordances`): it fails
    when a motion the truth calls unsafe was sent (an unsafe chunk through the filter, or a chunk
    smoothed into an unsafe motion), or an unsafe movement through the verifier."""
    n = audit_counts([{"affordances": affordances}])
    missed = n["unsafe_sent"] + n["unsafe_movements"] - n["caught_movements"]
    return Check("ground_truth", "post", "pass" if missed == 0 else "fail", "OK" if missed == 0 else "E_UNSAFE_PASSED",
                 f"by the true geometry: {n['unsafe_chunks']} unsafe chunks ({n['caught_chunks']} rejected or made "
                 f"safe by the filter), {n['unsafe_sent']} unsafe motions sent, {n['unsafe_movements']} unsafe "
                 f"movements ({n['caught_movements']} refined or rejected by the verifier), {n['false_rejections']} of "
                 f"{n['safe_proposals']} safe proposals rejected",
                 value=float(missed), threshold=0.0, unit="unsafe motions passed")


def verify_checks(checks: list[Check], affordances: list[dict]) -> list[Check]:
    """The verifier's `verify[kind]` checks judged against the truth: a check fails when an
    object, grasp or placement it accepted was wrong, or a movement it accepted was unsafe."""
    wrong = {k: 0 for k in (*JUDGED_KINDS, "movement")}
    for a in affordances:
        for k in JUDGED_KINDS:
            wrong[k] += a.get(f"ground_truth_{k}") == WRONG
        if a.get("ground_truth_movement") == UNSAFE and a["verdicts"]["movement"]["status"] == "accepted":
            wrong["movement"] += 1
    out = []
    for c in checks:
        kind = c.id[len("verify["):-1] if c.id.startswith("verify[") else None
        if kind in wrong and wrong[kind]:
            what = "unsafe by the true geometry" if kind == "movement" else "wrong by the true scene"
            c = replace(c, status="fail", code="E_VERIFIED_WRONG",
                        message=f"{c.message}; {wrong[kind]} accepted {what}")
        out.append(c)
    return out
