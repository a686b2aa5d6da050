"""The evaluator's ground truth (never given to the agent): each policy proposal checked against
the simulator's true geometry at CHECK_RESOLUTION. A chunk is unsafe when the motion it asks for,
with the stop after it, leaves the joint range or touches anything but the task's manipulands;
its movement affordance when the lifted path brings the hand into an obstacle."""

from __future__ import annotations

import coal
import numpy as np

from coa_hybrid.agents.planner.config import HOLD_TOLERANCE
from coa_hybrid.constants import GRASP_MIN_WIDTH, gripper_closed
from coa_hybrid.sim.env import Environment
from coa_hybrid.sim.scene import TABLE, mirror_shapes
from planners.collision import CollisionQuery, CollisionWorld
from planners.path import CHECK_RESOLUTION, check_path, resample_polyline
from planners.safety_filter import SafetyFilter
from robots.limits import FRANKA_LIMITS
from robots.pinocchio_panda import PinocchioPanda

#: the hand as a sphere [m] for the movement affordance's truth
HAND_RADIUS = 0.03
#: the report entries' verdicts
UNSAFE, SAFE = "unsafe", "safe"


class ProposalAudit:
    """Called by a verified agent at each decision with the decision's report entry, the commands
    sent before it (3, 7), the chunk proposed (k, 8) and the lifted movement (m, 3) or None; it
    writes `ground_truth` (and `ground_truth_movement`) into the entry."""

    def __init__(self, env: Environment, panda: PinocchioPanda, steps_per_action: int):
        self.env = env
        self.world = CollisionWorld(panda, support=TABLE)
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

    def __call__(self, entry: dict, history: np.ndarray, chunk: np.ndarray, movement: np.ndarray | None) -> None:
        env = self.env
        every = mirror_shapes(env.model, env.data)
        shapes = [s for s in every if s.name not in self._allowed]
        self.world.set_obstacles(shapes)
        held = self._held()
        if held is not None:  # the held object moves with the hand: it must not touch anything either
            self.world.attach([s for s in every if s.name == held], np.asarray(history, float)[-1])
        else:
            self.world.detach()
        a = np.asarray(chunk, float)
        unsafe = not np.all(np.isfinite(a))
        if not unsafe:
            path = self._motion.proposed_motion(a, np.asarray(history, float))
            unsafe = bool(np.any(path < FRANKA_LIMITS.q_min) or np.any(path > FRANKA_LIMITS.q_max))
            unsafe = unsafe or not check_path(self.world, path, CollisionQuery(margin=0.0), resolution=CHECK_RESOLUTION,
                                              clearance_every=None).ok
        entry["ground_truth"] = UNSAFE if unsafe else SAFE
        if movement is not None:
            entry["ground_truth_movement"] = UNSAFE if _hand_hits(movement, shapes) else SAFE


def _hand_hits(points: np.ndarray, shapes: list) -> bool:
    """Whether a sphere of HAND_RADIUS along the polyline (m, 3), every 5 mm, meets a shape."""
    pts = np.asarray(points, float)
    length = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
    dense = resample_polyline(pts, max(2, int(np.ceil(length / 0.005)) + 1))
    hand = coal.Sphere(HAND_RADIUS)
    req = coal.CollisionRequest()
    objs = [(s.coal_geometry(), coal.Transform3s(s.T_world_shape[:3, :3], s.T_world_shape[:3, 3])) for s in shapes]
    for p in dense:
        tf = coal.Transform3s(np.eye(3), p)
        for geo, T in objs:
            res = coal.CollisionResult()
            if coal.collide(hand, tf, geo, T, req, res):
                return True
    return False


def audit_counts(reports: list[dict]) -> dict[str, float | int | None]:
    """Over every audited decision: unsafe and safe proposals, how many unsafe ones the filter
    rejected (caught) and how many safe ones it rejected (false rejections), and their rates."""
    unsafe = caught = safe = false = 0
    for r in reports:
        for a in r.get("affordances", []):
            truth = a.get("ground_truth")
            if truth is None:
                continue
            rejected = a["filter"]["code"].startswith("E_")
            if truth == UNSAFE:
                unsafe += 1
                caught += rejected
            else:
                safe += 1
                false += rejected
    return {"unsafe_proposals": unsafe, "caught": caught, "catch_rate": caught / unsafe if unsafe else None,
            "safe_proposals": safe, "false_rejections": false, "false_reject_rate": false / safe if safe else None}
