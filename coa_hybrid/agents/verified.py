"""The verified mode: the learned CoA policy, with its chain checked and refined before it
conditions the action head, and every action chunk through the runtime safety filter.

One decision step (10 Hz):

1. the policy predicts its chain from the cameras (pixels of the label camera);
2. the verifier (`planners.verify`) lifts it to 3D with the label camera's depth and
   calibration and checks it: object against the segmentation, grasp by IK + coal, spatial
   against the target region + coal + IK, movement by IK waypoints + coal at 1 cm, unsafe
   stretches re-planned by OMPL and projected back into the image;
3. the refined chain (rejected affordances removed) is what the co-injection module and the
   diffusion head see, as text tokens and drawn as the visual prompt;
4. the chunk goes through the safety filter (`planners.safety_filter`): rejected chunks send
   nothing but a jerk-limited stop, infeasible-but-close chunks are smoothed by Ruckig;
5. a segment (pick, or place of the held object) falls back to the planner-only path when
   the policy's chunks are rejected twice in a row, when the goal's affordance (the grasp
   before holding, the placement while holding) is rejected twice in a row, or when the
   policy stalls (no progress of `progress_step` in `patience` seconds).

Every intervention (smoothed, rejected, fallback) is counted and goes into the report.
The verifier's world model is the scene's geometry (as a calibrated scene model would be);
the fallback is the planner-only path, which reads object poses from the simulator.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from coa_hybrid.affordances.types import AffordanceChain, GraspAffordance, MovementAffordance, SpatialAffordance
from coa_hybrid.agents.learned import LoadedPolicy, PolicyAgent
from coa_hybrid.affordances.text import serialize
from coa_hybrid.constants import GRASP_MIN_WIDTH, GRIPPER_WIDTH_MAX
from coa_hybrid.policy.decoding import Decoding
from coa_hybrid.sim.env import SEG_ROBOT, Environment
from coa_hybrid.errors import UnsafeCommandError
from coa_hybrid.agents.planner.expert import FINGERS_SETTLED, HOLD_TOLERANCE, EpisodeAborted, ExpertConfig, PlannerExpert
from coa_hybrid.affordances.labels import mask_box
from coa_hybrid.report import Check, SafetyReport
from coa_hybrid.sim.scene import TABLE, TABLE_TOP_Z, mirror_shapes
from coa_hybrid.tasks.base import PickPlace
from planners.collision import CollisionQuery
from planners.path import check_path
from planners.placement import PLACEMENT_LIFT
from planners.safety_filter import FilterConfig, SafetyFilter
from coa_hybrid.affordances.lifting import lift_grasp, lift_movement
from planners.verify import skipped, ChainVerifier, Verdict, VerifierConfig
from robots.cameras import PinholeCamera
from robots.mujoco_panda import SERVO_LEAD
from robots.pinocchio_panda import PinocchioPanda


#: How far the arm backs up out of the planner's clearance margin before a fallback [m].
RETREAT_HEIGHTS = (0.03, 0.06, 0.1, 0.15)


@dataclass(frozen=True)
class HybridConfig:
    """patience [s] of learned control without `progress_step` [m] of progress before the segment
    falls back to the planner; max_rejections: consecutive rejected chunks (or rejected goal
    affordances) before it does."""

    verifier: VerifierConfig = VerifierConfig()
    filter: FilterConfig = FilterConfig()
    patience: float = 2.0
    progress_step: float = 0.02
    max_rejections: int = 2
    #: the chunk look-ahead's margin to the support (the verifier's contact margin is for planned,
    #: vertical approaches; learned motion sweeps across the table)
    support_margin: float = 0.004

    def __post_init__(self) -> None:
        if self.patience <= 0 or self.progress_step <= 0 or self.max_rejections < 1:
            raise ValueError("need patience > 0 s, progress_step > 0 m and max_rejections >= 1")


@dataclass
class VerifiedChain:
    """One decision's chain: as predicted, as verified (what conditions the head), and the verdicts."""

    predicted: AffordanceChain
    verified: AffordanceChain
    verdicts: dict[str, Verdict] = field(default_factory=dict)


@dataclass
class _Progress:
    """Best distance to the segment's goal so far, and when it last improved."""

    key: tuple = ()
    best: float = float("inf")
    since: float = 0.0


class VerifiedAgent(PolicyAgent):
    def __init__(self, env: Environment, report: SafetyReport, loaded: LoadedPolicy, *, panda: PinocchioPanda,
                 instruction: str, config: HybridConfig = HybridConfig(), expert_config: ExpertConfig = ExpertConfig(),
                 decoding: Decoding = Decoding(), on_step=None, time_limit: float | None = None):
        super().__init__(env, report, loaded, decoding=decoding, instruction=instruction, on_step=on_step,
                         time_limit=time_limit)
        self.cfg = config
        self.expert = PlannerExpert(env, report, expert_config, panda=panda, time_limit=self.time_limit)
        self.world = self.expert.world
        self.verifier = ChainVerifier(panda, self.world, config.verifier)
        self.filter = SafetyFilter(self.world, dt=env.config.control_dt, steps_per_action=loaded.record_every,
                                   config=config.filter, servo_lead=SERVO_LEAD)
        self.interventions: Counter = Counter()
        self.verdict_counts: dict[str, Counter] = {k: Counter() for k in ("object", "grasp", "spatial", "movement")}
        self.last_learned_chain: AffordanceChain | None = None
        self.in_fallback = False
        self._progress = _Progress()
        self._rejections = 0
        self._goal_rejections = 0
        self._gripper = GRIPPER_WIDTH_MAX

    # ---- what observers draw -------------------------------------------------------------------
    @property
    def stats(self):
        return self.expert.stats

    @property
    def preview_tcp(self):
        return self.expert.preview_tcp if self.in_fallback else None

    @preview_tcp.setter
    def preview_tcp(self, value) -> None:  # PolicyAgent.__init__ sets it
        pass

    @property
    def preview_points(self):
        return self.expert.preview_points if self.in_fallback else {}

    @preview_points.setter
    def preview_points(self, value) -> None:
        pass

    # ---- the segment -------------------------------------------------------------------------
    def _goal(self, obj: str | None = None):
        goals = self.env.task.pick_place_goals(self.env.model, self.env.data, self.env.layout)
        if obj is not None:
            for g in goals:
                if g.obj == obj:
                    return g
        return goals[0] if goals else None

    def _target(self, matched: str | None) -> str | None:
        if self.expert.holding:
            return self.expert.target
        goals = self.env.task.pick_place_goals(self.env.model, self.env.data, self.env.layout)
        names = [g.obj for g in goals]
        return matched if matched in names else (names[0] if names else None)

    def _query(self, target: str | None) -> CollisionQuery:
        return self.verifier.near_query(None if self.expert.holding else target)

    def _filter_query(self, target: str | None) -> CollisionQuery:
        q = self._query(target)
        return CollisionQuery(margin=q.margin, ignore=q.ignore, margins=((TABLE, self.cfg.support_margin),))

    # ---- verification of one chain -------------------------------------------------------------
    def verify(self, chain: AffordanceChain, camera: PinholeCamera, depth: np.ndarray, seg: np.ndarray
               ) -> VerifiedChain:
        env, v = self.env, self.verifier
        self.expert._sync_world()
        wh = (camera.width, camera.height)
        verdicts: dict[str, Verdict] = {}
        names = list(env.task.manipulands(env.layout))
        segmented = {n: b for n in names
                     if (b := mask_box(seg, env.object_names.index(n), min_pixels=4)) is not None}
        if chain.object is None:
            verdicts["object"] = skipped("object")
        else:
            verdicts["object"] = v.verify_object(chain.object.box, wh, segmented)
        target = self._target(verdicts["object"].match)
        q = env.commanded_q
        robot_mask = seg == SEG_ROBOT
        holding = self.expert.holding
        if chain.grasp is None:
            verdicts["grasp"] = skipped("grasp")
        elif holding:
            verdicts["grasp"] = skipped("grasp", "the object is already held")
        else:
            pts, on = lift_grasp(camera, chain.grasp.uv, depth, robot_mask, TABLE_TOP_Z)
            verdicts["grasp"] = v.verify_grasp(pts, q, target, lifted_on_surface=on)
        goal = self._goal(target)
        if chain.spatial is None:
            verdicts["spatial"] = skipped("spatial")
        elif target is None or goal is None:
            verdicts["spatial"] = skipped("spatial", "nothing left to place")
        else:
            region = env.task.placement_region(env.layout, target)
            lo = np.array([*(np.array(region.centre_xy) - region.half_xy), region.z - 0.01])
            hi = np.array([*(np.array(region.centre_xy) + region.half_xy), region.z + 0.01])
            pts = camera.at_height(chain.spatial.uv, np.full(len(chain.spatial.points), region.z + PLACEMENT_LIFT))[0]
            shapes = mirror_shapes(env.model, env.data)
            others = [s for s in shapes if s.name not in (target, TABLE)]
            verdicts["spatial"] = v.verify_spatial(
                pts, lo, hi, object_shapes=[s for s in shapes if s.name == target],
                reference=env.object_position(target), obstacles=others, release_height=goal.release_xyz[2],
                q_current=q, resting_z=region.z)
        if chain.movement is None:
            verdicts["movement"] = skipped("movement")
        else:
            z_now = float(env.tcp_pose()[2, 3])
            if holding and goal is not None:
                z_goal = goal.release_xyz[2]
            elif verdicts["grasp"].usable:
                z_goal = float(verdicts["grasp"].world[0, 2])
            else:
                z_goal = z_now
            pts = lift_movement(camera, chain.movement.uv, depth, z_now, z_goal, floor=0.01)
            pts[0] = env.tcp_pose()[:3, 3]  # the movement starts at the gripper
            verdicts["movement"] = v.verify_movement(pts, q, self._query(target), seed=env.seed * 1000 + self.decisions)
        for k, vd in verdicts.items():
            self.verdict_counts[k][vd.status] += 1
        if chain.empty:  # nothing to condition on: the goal counts as rejected (fallback after two)
            verdicts["chain"] = Verdict("chain", "rejected", "E_EMPTY_CHAIN", "the policy's chain is empty")
        return VerifiedChain(chain, self._refined_chain(chain, verdicts, camera), verdicts)

    @staticmethod
    def _refined_chain(chain: AffordanceChain, verdicts: dict[str, Verdict], camera: PinholeCamera) -> AffordanceChain:
        """The chain that conditions the head: accepted affordances as predicted, refined ones
        projected from their verified 3D form, rejected ones removed."""
        out = {"object": chain.object if verdicts["object"].status == "accepted" else None}
        for kind, cls in (("grasp", GraspAffordance), ("spatial", SpatialAffordance),
                          ("movement", MovementAffordance)):
            vd, a = verdicts[kind], getattr(chain, kind)
            if vd.status == "accepted" and kind != "movement":
                out[kind] = a
            elif vd.usable and vd.world is not None:
                out[kind] = cls.from_world(camera, vd.world)
            else:
                out[kind] = None
        return AffordanceChain(chain.camera, **out)

    # ---- the loop ------------------------------------------------------------------------------
    def _record(self, vc: VerifiedChain | None, entry: dict) -> None:
        base = {"step": self.decisions, "t": round(self.env.t, 4)}
        if vc is not None:
            mv = vc.verdicts.get("movement")
            base.update({
                "predicted": serialize(vc.predicted), "verified": serialize(vc.verified),
                "select": list(vc.predicted.select_mask),
                "verdicts": {k: d.to_dict() for k, d in vc.verdicts.items()},
                "frechet_m": None if mv is None or mv.frechet is None else round(mv.frechet, 5),
                "repaired_share": None if mv is None or mv.status in ("skipped", "rejected") else round(mv.repaired, 4),
                "grasp_unreachable": vc.verdicts["grasp"].code in ("E_GRASP_UNREACHABLE", "E_GRASP_OUT_OF_REACH"),
            })
        base.update(entry)
        self.report.affordances.append(base)

    def _send(self, q: np.ndarray, gripper: float) -> None:
        self.env.step(np.concatenate([q, [gripper]]))
        if self.on_step is not None:
            self.on_step()

    def _update_holding(self) -> None:
        """After a chunk: the policy's grasp counts (the planner's world attaches the object) once
        the fingers, commanded closed, have stopped with something between them (wider than
        GRASP_MIN_WIDTH) and a manipuland's centre is within HOLD_TOLERANCE of the TCP; an open
        command releases it, and so does a closed hand whose fingers have shut on nothing (the
        object slipped out). Fingers still moving are not judged: mid-way they are wider than
        GRASP_MIN_WIDTH whether or not they will close on the object."""
        env, ex = self.env, self.expert
        settled = env.finger_speed() < FINGERS_SETTLED
        width = env.observe().gripper_width
        if ex.holding and (self._gripper > 0.5 * GRIPPER_WIDTH_MAX or (settled and width < GRASP_MIN_WIDTH)):
            ex.detach()
        elif not ex.holding and self._gripper < 0.5 * GRIPPER_WIDTH_MAX and settled and width > GRASP_MIN_WIDTH:
            tcp = env.tcp_pose()[:3, 3]
            names = list(env.task.manipulands(env.layout))
            d = {n: float(np.linalg.norm(env.object_position(n) - tcp)) for n in names}
            near = min(d, key=d.get) if d else None
            if near is not None and d[near] < HOLD_TOLERANCE:
                ex.attach(near)

    def _progress_distance(self, target: str | None) -> tuple[tuple, float]:
        env = self.env
        if target is None:
            return (), 0.0
        if self.expert.holding:
            goal = self._goal(target)
            if goal is None:
                return ("place", target), 0.0
            d = float(np.linalg.norm(env.object_position(target)[:2] - np.array(goal.release_xyz[:2])))
            return ("place", target), d
        return ("pick", target), float(np.linalg.norm(env.object_position(target) - env.tcp_pose()[:3, 3]))

    def _stalled(self, target: str | None) -> bool:
        key, d = self._progress_distance(target)
        p = self._progress
        if key != p.key:
            self._progress = _Progress(key, d, self.env.t)
            return False
        if d < p.best - self.cfg.progress_step:
            p.best, p.since = d, self.env.t
            return False
        return self.env.t - p.since > self.cfg.patience

    def _fallback(self, target: str | None, why: str, *, direct: bool = False) -> None:
        """The planner-only path for the current segment: pick the target, or place the held object.
        With `direct`, a pick starts straight from where the arm is when it can
        (`PlannerExpert.direct_grasp`), else as usual (retreat, transit, approach)."""
        ex = self.expert
        self.interventions["fallback_segments"] += 1
        self.interventions[f"fallback_{why}"] += 1
        stop = self.filter.stop()
        for q in stop.q:
            self._send(q, self._gripper)
        segment = "place" if ex.holding else "pick"
        goal = self._goal(target)
        if ex.holding and goal is not None and goal.obj != ex.target:  # the held object, to the same release
            goal = PickPlace(ex.target, goal.release_xyz)
        self._record(None, {"fallback": f"{segment}[{goal.obj if goal else None}]", "reason": why})
        self.decisions += 1
        if goal is None:
            return
        ex.on_step, self.in_fallback = self.on_step, True
        try:
            self._planner_takes_over()
            plan = ex.direct_grasp(goal.obj) if direct and not ex.holding else None
            if plan is None:
                self._retreat()
            if ex.holding:
                ex.place(goal)
            else:
                ex.pick(goal, plan)
        finally:
            ex.on_step, self.in_fallback = None, False
            self._gripper = GRIPPER_WIDTH_MAX if not ex.holding else 0.0
        self.filter.reset(self.env.commanded_q)
        self._progress = _Progress()
        self._rejections = self._goal_rejections = 0

    def left_behind(self, q: np.ndarray) -> frozenset[str]:
        """What the arm (or the object it holds) touches at q, in the planning world, that a retreat
        straight up may leave behind unchecked: everything but the task's protected objects."""
        protected = set(self.env.task.protected(self.env.layout))
        return frozenset(b for _, b in self.expert.world.check(q, CollisionQuery(margin=0.0)).pairs
                         if b not in protected)

    def _planner_takes_over(self) -> None:
        """Called when the planner starts a segment, after the policy's stop (a hook: the DAgger
        agent starts recording here)."""

    def _retreat(self) -> None:
        """Before the planner takes over: if the policy left the arm inside the planner's clearance
        margin (OMPL would refuse the start), back straight up out of it first, checked for contact.
        What the fingers or the held object already touch is left behind by moving up and is not
        checked on the way: the table, the bin, a trash object; never a protected object (the pot):
        touching that, there is no retreat."""
        ex, env = self.expert, self.env
        ex._sync_world()
        q = env.commanded_q
        transit = ex._transit_query()
        if ex.world.is_valid(q, transit):
            return
        contact = CollisionQuery(margin=0.0, ignore=self.left_behind(q))
        T = env.tcp_pose()
        for dz in RETREAT_HEIGHTS:
            T_up = T.copy()
            T_up[2, 3] += dz
            q_up, _, _ = ex.solve_pose(T_up, q, transit, max_jump=ex.cfg.max_straight_jump)
            if q_up is not None and check_path(ex.world, np.stack([q, q_up]), contact).ok:
                self.interventions["retreats"] += 1
                ex.straight(q_up, "retreat", contact, gripper=self._gripper)
                return

    def run(self) -> str | None:
        """Act until the task succeeds or time runs out; the failure category, or None. A planner
        abort or a command the environment refuses ends the episode (and is reported)."""
        self.filter.reset(self.env.commanded_q)
        try:
            return self._act()
        except EpisodeAborted as e:
            return e.category
        except UnsafeCommandError as exc:
            self.report.affordances.append({"step": self.decisions, "rejected_command": str(exc)})
            return "unsafe_command"

    def _act(self) -> str | None:
        """The decision loop (raises what `run` turns into a failure category)."""
        env = self.env
        cam = self.lp.label_camera
        while not env.success():
            if env.t >= self.time_limit:
                return "timeout"
            frame = env.render(cam, rgb=False, depth=True, seg=True)
            camera = frame.camera
            holder: dict[str, VerifiedChain] = {}

            def refine(chain: AffordanceChain) -> AffordanceChain:
                holder["vc"] = self.verify(chain, camera, frame.depth, frame.seg)
                return holder["vc"].verified

            acts, used, predicted = self.decide(refine=refine, depth=frame.depth)
            vc = holder.get("vc")
            self.last_chain, self.last_learned_chain = used, predicted
            target = self._target(vc.verdicts["object"].match if vc else None)
            goal_kind = "spatial" if self.expert.holding else "grasp"
            if vc is not None and (vc.verdicts[goal_kind].status == "rejected" or "chain" in vc.verdicts):
                self._goal_rejections += 1
            elif vc is not None and vc.verdicts[goal_kind].usable:
                self._goal_rejections = 0
            res = self.filter.filter(acts, self._filter_query(target))
            entry = {"filter": {"code": res.code, "reason": res.reason, "smoothed": res.smoothed,
                                "deviation_rad": round(res.deviation, 4)}, "actor": "policy"}
            self._record(vc, entry)
            self.decisions += 1
            if res.ok:
                self._rejections = 0
                self.interventions["smoothed_chunks"] += int(res.smoothed)
                for q, g in zip(res.q, res.gripper):
                    self._gripper = GRIPPER_WIDTH_MAX if g > 0.5 * GRIPPER_WIDTH_MAX else 0.0
                    self._send(q, self._gripper)
                self._update_holding()
            else:
                self._rejections += 1
                self.interventions["rejected_chunks"] += 1
                stop = self.filter.stop(self._filter_query(target))
                for q in stop.q:
                    self._send(q, self._gripper)
            if self._rejections >= self.cfg.max_rejections:
                self._fallback(target, "rejected_chunks")
            elif self._goal_rejections >= self.cfg.max_rejections:
                self._fallback(target, f"rejected_{goal_kind}")
            elif self._stalled(target):
                self._fallback(target, "stalled")
        return None

    def summary_checks(self) -> None:
        """The verifier's and the filter's tallies, as checks of the report."""
        for kind, c in self.verdict_counts.items():
            n = sum(c.values())
            self.report.add(Check(
                f"verify[{kind}]", "perception" if kind == "object" else ("ik" if kind == "grasp" else "plan"),
                "pass" if n else "skipped", "OK",
                f"{kind} affordances over {n} decisions: " + (", ".join(f"{s} {c[s]}" for s in sorted(c)) or "none"),
                value=float(c["rejected"]), threshold=float(n), unit="rejected"))
        fc = self.filter.counts
        self.report.add(Check(
            "runtime_filter", "pre_exec", "pass", "OK",
            f"{fc['chunks']} chunks: {fc['accepted']} sent ({fc['smoothed']} smoothed by Ruckig), {fc['rejected']} "
            f"rejected; {self.interventions['fallback_segments']} segments fell back to the planner",
            value=float(fc["rejected"]), threshold=float(fc["chunks"]), unit="chunks rejected"))

    @property
    def intervention_total(self) -> int:
        return int(self.interventions["smoothed_chunks"] + self.interventions["rejected_chunks"]
                   + self.interventions["fallback_segments"])
