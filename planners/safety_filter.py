"""The runtime safety filter: every action chunk a policy proposes is checked before any of it
reaches the robot.

In order, a chunk (k, 8) of joint targets + gripper width is

1. rejected if it has a non-finite entry (`E_ACTION_NONFINITE`) or a joint target outside
   the Franka range less the planner's 0.05 rad inset (`E_ACTION_Q_LIMIT`): never clamped;
2. rejected if its first target is farther than `start_tolerance` from the commanded state
   (`E_ACTION_DISCONTINUOUS`);
3. interpolated to the control rate and checked against the velocity, acceleration and jerk
   limits, continuing from the last commands sent; if it violates them, Ruckig (online, one
   control step at a time, start-to-target only) tracks it within the limits; when the
   tracked motion strays more than `max_deviation` from the chunk, the chunk is infeasible
   (`E_ACTION_INFEASIBLE`);
4. rejected if the motion that would be sent, followed by the jerk-limited stop from its end,
   leaves the joint range, or drives the servo's command (position plus its velocity
   feed-forward, `servo_lead`) past it (`E_ACTION_BRAKE_RANGE`): a chunk that ends fast near a
   stop leaves no room to brake;
5. rejected if that motion and stop come within `lookahead_margin` of an obstacle (coal, at
   the check resolution: `E_ACTION_COLLISION`): whatever comes next, the robot can always
   brake safely.

A rejected chunk sends nothing; `stop()` gives the jerk-limited braking motion from the
current state instead (the robot never halts from speed in one step). Accepted chunks are
marked `smoothed` when Ruckig changed them; both count as interventions upstream.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
import ruckig

from planners.errors import ConfigError
from planners.collision import CollisionQuery, CollisionWorld
from planners.path import CHECK_RESOLUTION, PathCheck, check_path, densify, interpolate_chunk
from planners.timing import LimitCheck, check_limits
from robots.limits import FRANKA_LIMITS, JOINT_NAMES, PLANNING_INSET, JointLimits

#: Ruckig tracks within this share of the limits, so finite differences of its samples stay inside them.
SMOOTHING_SCALE = 0.9
#: the longest stop the filter plans [s]; one that ends sooner has come to rest
BRAKE_MAX_TIME = 1.0


@dataclass(frozen=True)
class FilterConfig:
    """start_tolerance: largest jump of a chunk's first target from the commanded joints [rad];
    max_deviation: largest distance of the smoothed motion from the chunk [rad];
    lookahead_margin: clearance the motion must keep [m] (the planner's transit clearance: learned
    motion is tracked less tightly than a timed plan); gripper_max: widest gripper command [m]."""

    start_tolerance: float = 0.25
    max_deviation: float = 0.15
    lookahead_margin: float = 0.01
    resolution: float = CHECK_RESOLUTION
    gripper_max: float = 0.08
    limit_inset: float = PLANNING_INSET  # targets keep this far from the joint stops, like the planner's [rad]

    def __post_init__(self) -> None:
        for name in ("start_tolerance", "max_deviation", "lookahead_margin", "resolution", "gripper_max",
                     "limit_inset"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ConfigError(f"{name} must be a finite value > 0, got {v}")


@dataclass(frozen=True)
class FilterResult:
    """ok: the motion may be sent; q (N, 7), gripper (N,): the commands at the control rate
    (empty when rejected); smoothed: Ruckig changed the chunk; deviation: largest distance of the
    sent motion from the chunk [rad]; limits: the limit check of what is sent (or of the raw
    chunk when it was infeasible); lookahead: the collision check of what is sent."""

    ok: bool
    code: str
    reason: str
    q: np.ndarray = field(repr=False)
    gripper: np.ndarray = field(repr=False)
    smoothed: bool = False
    deviation: float = 0.0
    limits: LimitCheck | None = field(default=None, repr=False)
    lookahead: PathCheck | None = field(default=None, repr=False)


class SafetyFilter:
    """Stateful: it remembers the last commands it let through (for continuity and limits)."""

    def __init__(self, world: CollisionWorld, *, dt: float, steps_per_action: int,
                 limits: JointLimits = FRANKA_LIMITS, config: FilterConfig = FilterConfig(),
                 servo_lead: np.ndarray | None = None):
        """servo_lead (7,) [s]: the servo's velocity feed-forward (its command is q + servo_lead * qd,
        clamped to the joint range by the simulator); None: position targets only."""
        if dt <= 0 or steps_per_action < 1:
            raise ValueError(f"need dt > 0 and steps_per_action >= 1, got {dt} and {steps_per_action}")
        self.world, self.dt, self.n, self.limits, self.cfg = world, dt, steps_per_action, limits, config
        self.servo_lead = np.zeros(7) if servo_lead is None else np.asarray(servo_lead, float)
        self._history: deque = deque(maxlen=3)
        self._at_rest = False  # a stop ran to its end: the robot is at rest whatever the last samples' differences
        self.counts = {"chunks": 0, "accepted": 0, "smoothed": 0, "rejected": 0, "stops": 0, "stops_in_margin": 0,
                       "stops_in_contact": 0, "stops_over_limits": 0}
        self.worst_stop: LimitCheck | None = None  # the stop that went furthest past the limits, if any

    def reset(self, q: np.ndarray) -> None:
        """The robot is at rest at q (7,) (after a reset or a motion the filter did not send)."""
        self.follow(q)

    def follow(self, recent: np.ndarray) -> None:
        """Commands were sent without the filter: its state (for continuity, limits and the stop)
        comes from the last of them, (N >= 1, 7) at the control rate."""
        recent = np.atleast_2d(np.asarray(recent, float))[-3:]
        self._at_rest = False
        self._history.clear()
        self._history.extend([recent[0].copy()] * (3 - len(recent)) + [r.copy() for r in recent])

    def range(self) -> tuple[np.ndarray, np.ndarray]:
        """The joint targets a chunk may hold: the Franka range less `limit_inset` (lo, hi)."""
        return self.limits.q_min + self.cfg.limit_inset, self.limits.q_max - self.cfg.limit_inset

    def beyond_range(self, p0: np.ndarray, motion: np.ndarray) -> str | None:
        """Where a motion (N, 7) at the control rate from p0 leaves the joint range, in position or
        in the servo's command (q + servo_lead * qd), or None."""
        path = np.vstack([p0, motion])
        q = path[1:]
        cmd = q + self.servo_lead * np.diff(path, axis=0) / self.dt
        for name, x in (("position", q), ("servo command", cmd)):
            out = (x < self.limits.q_min) | (x > self.limits.q_max)
            if np.any(out):
                i, j = np.argwhere(out)[0]
                return (f"{JOINT_NAMES[j]} {name} {x[i, j]:.4f} rad at step {i} outside "
                        f"[{self.limits.q_min[j]:.4f}, {self.limits.q_max[j]:.4f}]")
        return None

    def lookahead(self, p0: np.ndarray, motion: np.ndarray, query: CollisionQuery) -> PathCheck:
        """The collision check of a motion (N, 7) from p0 at the look-ahead margin."""
        return check_path(self.world, np.vstack([p0, motion]), _with_margin(query, self.cfg.lookahead_margin),
                          resolution=self.cfg.resolution, clearance_every=0)

    @property
    def commanded(self) -> np.ndarray:
        return self._history[-1].copy()

    @property
    def history(self) -> np.ndarray:
        """(3, 7) the last three commands sent [rad]."""
        return np.array(self._history)

    def proposed_motion(self, chunk: np.ndarray, history: np.ndarray) -> np.ndarray:
        """What a chunk (k, 8) asks for after the commands `history` (3, 7): its targets at the
        control rate as they would be sent unsmoothed, then the jerk-limited stop from their end
        (N, 7); the first row is the last command."""
        return self.with_stop(history, interpolate_chunk(history[-1], np.asarray(chunk, float), self.n))

    def with_stop(self, history: np.ndarray, motion: np.ndarray) -> np.ndarray:
        """A motion (N, 7) at the control rate after the commands `history` (3, 7), then the
        jerk-limited stop from its end (M, 7); the first row is the last command."""
        motion = np.asarray(motion, float)
        brake = self._brake(*self._fd_state(np.vstack([history, motion])[-3:]))
        return np.vstack([history[-1:], motion] + ([brake] if len(brake) else []))

    def _fd_state(self, last: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p, v, a) at the newest of the last three commands (3, 7), by finite differences."""
        p, v = last[-1], (last[-1] - last[-2]) / self.dt
        a = (last[-1] - 2 * last[-2] + last[-3]) / self.dt ** 2
        return p, v, a

    def _state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p, v, a) of the robot as commanded: at rest after a stop that ran to its end (Ruckig
        ends it at zero velocity and acceleration; the differences of its last samples do not)."""
        if self._at_rest:
            return self._history[-1].copy(), np.zeros(7), np.zeros(7)
        return self._fd_state(np.array(self._history))

    def _reject(self, code: str, reason: str, **kw) -> FilterResult:
        self.counts["rejected"] += 1
        return FilterResult(False, code, reason, np.empty((0, 7)), np.empty(0), **kw)

    def filter(self, chunk: np.ndarray, query: CollisionQuery) -> FilterResult:
        """Check (and if needed smooth) the chunk (k, 8); on success the filter's state moves to
        the end of the motion, which the caller must then send in full."""
        self.counts["chunks"] += 1
        a = np.asarray(chunk, float)
        if a.ndim != 2 or a.shape[1] != 8 or len(a) == 0:
            return self._reject("E_ACTION_SHAPE", f"chunk must have shape (k, 8), got {a.shape}")
        if not np.all(np.isfinite(a)):
            bad = np.argwhere(~np.isfinite(a))[0]
            return self._reject("E_ACTION_NONFINITE", f"action {bad[0]} entry {bad[1]} is not finite")
        lo, hi = self.range()
        out = (a[:, :7] < lo) | (a[:, :7] > hi)
        if np.any(out):
            i, j = np.argwhere(out)[0]
            return self._reject("E_ACTION_Q_LIMIT", f"action {i}: {JOINT_NAMES[j]} target {a[i, j]:.4f} rad outside "
                                f"[{lo[j]:.4f}, {hi[j]:.4f}] (the Franka range less {self.cfg.limit_inset} rad)")
        g = a[:, 7]
        if np.any(g < 0) or np.any(g > self.cfg.gripper_max):
            return self._reject("E_ACTION_GRIPPER", f"gripper width outside [0, {self.cfg.gripper_max}] m")
        p0, v0, acc0 = self._state()
        jump = float(np.max(np.abs(a[0, :7] - p0)))
        if jump > self.cfg.start_tolerance:
            j = int(np.argmax(np.abs(a[0, :7] - p0)))
            return self._reject("E_ACTION_DISCONTINUOUS", f"first target is {jump:.3f} rad from the commanded "
                                f"{JOINT_NAMES[j]} (tolerance {self.cfg.start_tolerance} rad)")
        # the chunk at the control rate: each target reached linearly over one policy period
        ref = interpolate_chunk(p0, a, self.n)
        grip = np.repeat(a[:, 7], self.n)
        hist = np.array(self._history)
        raw = check_limits(np.vstack([hist, ref]), self.dt, limits=self.limits)
        smoothed, sent, lim = False, ref, raw
        if not raw.ok:
            sent = self._track(ref, p0, v0, acc0)
            smoothed = True
            lim = check_limits(np.vstack([hist, sent]), self.dt, limits=self.limits)
        deviation = float(np.max(np.abs(sent - ref)))
        if smoothed and (deviation > self.cfg.max_deviation or not lim.ok):
            return self._reject("E_ACTION_INFEASIBLE", f"beyond the limits ({raw.worst_kind} of {raw.worst_joint} at "
                                f"{raw.value:.3g} > {raw.threshold:.3g}) and Ruckig strays {deviation:.3f} rad "
                                f"(tolerance {self.cfg.max_deviation})", deviation=deviation, limits=raw)
        # the look-ahead covers the motion and the stop from its end: whatever the next chunk is,
        # the robot can always brake without touching anything
        brake = self._brake(*self._fd_state(np.vstack([hist, sent])[-3:]))
        ahead = np.vstack([sent, brake]) if len(brake) else sent
        past = self.beyond_range(p0, ahead)
        if past is not None:
            return self._reject("E_ACTION_BRAKE_RANGE", f"{past}, stopping from the end of the motion",
                                smoothed=smoothed, deviation=deviation, limits=lim)
        look = self.lookahead(p0, ahead, query)
        if not look.ok:
            pair = self.world.check(_dense_state(p0, ahead, look.first_invalid, self.cfg.resolution),
                                    _with_margin(query, self.cfg.lookahead_margin)).pairs
            return self._reject("E_ACTION_COLLISION", f"the motion comes within {self.cfg.lookahead_margin * 1000:.0f} mm "
                                f"of an obstacle: {list(pair)}", smoothed=smoothed, deviation=deviation, limits=lim,
                                lookahead=look)
        self._history.extend(sent[-3:] if len(sent) >= 3 else sent)
        self._at_rest = False
        self.counts["accepted"] += 1
        self.counts["smoothed"] += int(smoothed)
        reason = "within the limits and collision-free" if not smoothed else \
            f"smoothed into the limits by Ruckig (raw {raw.worst_kind} of {raw.worst_joint} at {raw.fractions[raw.worst_kind]:.1f}x)"
        return FilterResult(True, "R_ACTION_SMOOTHED" if smoothed else "OK", reason, sent, np.array(grip),
                            smoothed, deviation, lim, look)

    def _ruckig(self, p: np.ndarray, v: np.ndarray, a: np.ndarray
                ) -> tuple[ruckig.Ruckig, ruckig.InputParameter, ruckig.OutputParameter]:
        """Online Ruckig within the smoothing limits, starting from state (p, v, a) (clipped into them)."""
        otg, inp, out = ruckig.Ruckig(7, self.dt), ruckig.InputParameter(7), ruckig.OutputParameter(7)
        s = SMOOTHING_SCALE
        inp.max_velocity = list(s * self.limits.qd_max)
        inp.max_acceleration = list(s * self.limits.qdd_max)
        inp.max_jerk = list(s * self.limits.qddd_max)
        inp.min_position = list(self.limits.q_min)
        inp.max_position = list(self.limits.q_max)
        vmax, amax = s * self.limits.qd_max, s * self.limits.qdd_max
        inp.current_position, inp.current_velocity = list(p), list(np.clip(v, -vmax, vmax))
        inp.current_acceleration = list(np.clip(a, -amax, amax))
        return otg, inp, out

    def _track(self, ref: np.ndarray, p: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Ruckig following the reference (N, 7) one control step at a time from state (p, v, a)."""
        otg, inp, out = self._ruckig(p, v, a)
        vmax = SMOOTHING_SCALE * self.limits.qd_max
        sent, prev = [], p
        for r in ref:
            inp.target_position = list(r)
            inp.target_velocity = list(np.clip((r - prev) / self.dt, -0.9 * vmax, 0.9 * vmax))
            prev = r
            res = otg.update(inp, out)
            if res not in (ruckig.Result.Working, ruckig.Result.Finished):
                return np.full_like(ref, np.nan)
            sent.append(np.array(out.new_position))
            out.pass_to_input(inp)
        return np.array(sent)

    def _brake(self, p: np.ndarray, v: np.ndarray, a: np.ndarray, max_time: float = BRAKE_MAX_TIME) -> np.ndarray:
        """Positions (N, 7) of the jerk-limited stop from state (p, v, a) (velocity interface, target rest)."""
        if np.max(np.abs(v)) < 1e-9 and np.max(np.abs(a)) < 1e-9:
            return np.empty((0, 7))
        otg, inp, out = self._ruckig(p, v, a)
        inp.control_interface = ruckig.ControlInterface.Velocity
        inp.target_velocity, inp.target_acceleration = [0.0] * 7, [0.0] * 7
        sent = []
        for _ in range(int(max_time / self.dt)):
            res = otg.update(inp, out)
            sent.append(np.array(out.new_position))
            out.pass_to_input(inp)
            if res == ruckig.Result.Finished:
                break
        return np.array(sent)

    def stop(self, query: CollisionQuery | None = None) -> FilterResult:
        """The jerk-limited stop from the current state; every accepted chunk was checked together
        with this stop, so it is collision-free by construction (re-checked here anyway)."""
        p, v, a = self._state()
        sent = self._brake(p, v, a)
        if not len(sent):
            return FilterResult(True, "OK", "at rest", np.empty((0, 7)), np.empty(0))
        hist = np.array(self._history)
        self._history.extend(sent[-3:] if len(sent) >= 3 else sent)
        self._at_rest = len(sent) < int(BRAKE_MAX_TIME / self.dt)  # the brake finished before its cap
        lim = check_limits(np.vstack([hist, sent]), self.dt, limits=self.limits)
        look = check_path(self.world, np.vstack([p, sent]), query, resolution=self.cfg.resolution,
                          clearance_every=0) if query is not None else None
        ok = look is None or look.ok
        self.counts["stops"] += 1
        if not ok:  # within the margin (the world may have changed since the motion was checked): touching?
            self.counts["stops_in_margin"] += 1
            self.counts["stops_in_contact"] += int(not check_path(
                self.world, np.vstack([p, sent]), _with_margin(query, 0.0), resolution=self.cfg.resolution,
                clearance_every=0).ok)
        if not lim.ok:
            self.counts["stops_over_limits"] += 1
            if self.worst_stop is None or lim.value / lim.threshold > self.worst_stop.value / self.worst_stop.threshold:
                self.worst_stop = lim
        return FilterResult(ok, "OK" if ok else "E_STOP_COLLISION", f"braking over {len(sent) * self.dt:.2f} s",
                            sent, np.empty(0), True, 0.0, lim, look)


def _with_margin(query: CollisionQuery, margin: float) -> CollisionQuery:
    """The query with its default margin replaced (per-obstacle overrides kept)."""
    return CollisionQuery(margin=margin, ignore=query.ignore, margins=query.margins, self_collision=query.self_collision)


def _dense_state(p0: np.ndarray, sent: np.ndarray, index: int, resolution: float) -> np.ndarray:
    """The state `index` of the densified motion p0 -> sent (the one a check flagged)."""
    dense = densify(np.vstack([p0, sent]), resolution)
    return dense[max(0, min(index, len(dense) - 1))]
