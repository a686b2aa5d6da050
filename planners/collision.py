"""The collision world: the robot's Pinocchio GeometryModel plus the scene's obstacles, in coal.

Build once per scene with `CollisionWorld(panda)`, mirror the obstacles with
`set_obstacles`, then ask `is_valid(q, query)` (fast: the batched certificate first,
coal on the pairs it leaves open), `first_invalid(path, query)` for many states, or
`check(q, query)` (names every colliding pair and the clearance).
A `CollisionQuery` says which obstacles to ignore and what margin to keep.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Iterable, Sequence

import coal
import numpy as np
import pinocchio as pin

from planners.batch import BatchModel
from planners.covers import MovingCovers
from planners.shapes import Shape
from robots.pinocchio_panda import PinocchioPanda

#: Margin kept from every obstacle in transit [m] (planned and learned motion alike).
TRANSIT_CLEARANCE = 0.01
#: Margin kept from the support while the fingers are near it (approach, grasp, lift) [m].
CONTACT_MARGIN = 0.002
#: Robot links whose capsules rest on the support surface (the table) by construction.
BASE_LINKS = ("panda_link0", "panda_link1")
#: `first_invalid` certifies every this many states of a path first ...
PATH_STRIDE = 8
#: ... and asks coal alone about a path of at most this many states among octrees
FEW_STATES = 8
#: Links a held object may touch (it is between the fingers).
GRIPPER_LINKS = ("panda_link7", "panda_hand", "panda_leftfinger", "panda_rightfinger")


@dataclass(frozen=True)
class CollisionQuery:
    """What counts as a collision.

    margin: obstacles nearer than this to the robot or the held object collide [m];
    ignore: obstacle names not checked at all (e.g. the object about to be grasped);
    margins: per-obstacle margin overrides, as (name, margin [m]) pairs;
    self_collision: check the SRDF-filtered self-collision pairs;
    allowed: pairs of names (robot links, obstacles) not checked, each pair sorted (a MoveIt
    allowed collision matrix).
    """

    margin: float = TRANSIT_CLEARANCE
    ignore: frozenset[str] = frozenset()
    margins: tuple[tuple[str, float], ...] = ()
    self_collision: bool = True
    allowed: frozenset[tuple[str, str]] = frozenset()

    def __post_init__(self) -> None:
        if not np.isfinite(self.margin) or self.margin < 0:
            raise ValueError(f"margin must be a finite distance >= 0 [m], got {self.margin}")
        object.__setattr__(self, "ignore", frozenset(self.ignore))
        object.__setattr__(self, "allowed", frozenset(tuple(sorted(p)) for p in self.allowed))
        for name, m in self.margins:
            if not np.isfinite(m) or m < 0:
                raise ValueError(f"margin for {name!r} must be >= 0 [m], got {m}")

    def checks(self, kind: str, a: str, b: str) -> bool:
        """Whether the pair (a, b) of `kind` ("self" or "obstacle") is checked under this query."""
        if tuple(sorted((a, b))) in self.allowed:
            return False
        return self.self_collision if kind == "self" else b not in self.ignore

    def margin_for(self, obstacle: str) -> float:
        for name, m in self.margins:
            if name == obstacle:
                return m
        return self.margin


@dataclass(frozen=True)
class CollisionResult:
    """in_collision under the query; min_distance: smallest robot/held-to-obstacle distance [m]
    (negative: penetration) with the pair that achieves it; pairs: every colliding pair."""

    in_collision: bool
    min_distance: float
    closest_pair: tuple[str, str]
    pairs: tuple[tuple[str, str], ...]


@dataclass(frozen=True)
class _PairInfo:
    kind: str  # "self" | "obstacle"
    a: str  # robot link or "held:<name>"
    b: str  # obstacle name (or robot link for self pairs)


class _Pairs:
    """A world's coal pairs in its GeometryModel's order (`add` them, then `freeze`): each pair's
    kind and names (`info`) and its two geometries (`ids` (P, 2)); what a query makes of them."""

    def __init__(self) -> None:
        self.info: list[_PairInfo] = []
        self._ij: list[tuple[int, int]] = []

    def add(self, i: int, j: int, kind: str, a: str, b: str) -> None:
        self._ij.append((i, j))
        self.info.append(_PairInfo(kind, a, b))

    def freeze(self) -> None:
        self.ids = np.array(self._ij, int).reshape(-1, 2)
        self._ordered = np.sort(self.ids, axis=1).T  # each pair's geometries, the first the smaller
        self.is_self = np.array([p.kind == "self" for p in self.info], bool)
        self._b = np.array([p.b for p in self.info], str)
        self._arrays: dict[CollisionQuery, tuple[np.ndarray, np.ndarray]] = {}

    def arrays(self, query: CollisionQuery) -> tuple[np.ndarray, np.ndarray]:
        """Which pairs the query checks (P,) and their margins (P,) [m] (self pairs 0), kept:
        `CollisionQuery.checks` and `margin_for`, pair by pair."""
        if query not in self._arrays:
            active = np.where(self.is_self, query.self_collision, ~np.isin(self._b, list(query.ignore)))
            if query.allowed:
                active &= np.array([tuple(sorted((p.a, p.b))) not in query.allowed for p in self.info], bool)
            margin = np.full(len(self._b), query.margin)
            for name, m in reversed(query.margins):  # the first of a name's margins is the one that counts
                margin[self._b == name] = m
            margin[self.is_self] = 0.0
            self._arrays[query] = active, margin
        return self._arrays[query]

    def colliding(self, gd: pin.GeometryData) -> tuple[tuple[str, str], ...]:
        """The (a, b) names of gd's active pairs in collision after its last check, sorted, once each."""
        return tuple(sorted({(p.a, p.b) for k, p in enumerate(self.info)
                             if gd.activeCollisionPairs[k] and gd.collisionResults[k].isCollision()}))

    def apply(self, gm: pin.GeometryModel, gd: pin.GeometryData, query: CollisionQuery, with_self: bool) -> None:
        """Turn gd's pairs on (with their margins) or off as the query says, in two calls."""
        active, margin = self.arrays(query)
        active = active & (with_self | ~self.is_self)
        n = gm.ngeoms
        on, margins = np.zeros((n, n), bool), np.zeros((n, n))  # by the pairs' geometries (first < second)
        i, j = self._ordered
        on[i, j], margins[i, j] = active, np.where(active, margin, 0.0)
        gd.setActiveCollisionPairs(gm, on, True)
        gd.setSecurityMargins(gm, margins, True, False)


class CollisionWorld:
    """Robot + obstacles + an optional held object. The Pinocchio model is shared and immutable;
    the GeometryModel is rebuilt when obstacles or the held object change (a few times an episode)."""

    def __init__(self, panda: PinocchioPanda, *, support: str | None = "table"):
        self.panda = panda
        self.support = support
        self._robot_geoms = list(panda.geom_model.geometryObjects)
        self._self_pairs = [(p.first, p.second) for p in panda.geom_model.collisionPairs]
        self._obstacles: list[Shape] = []
        self._held: list[tuple[str, pin.SE3]] = []  # (name, T_joint7_shape)
        self._held_shapes: list[Shape] = []
        self._clouds: dict[str, coal.OcTree] = {}
        self._data = panda.model.createData()
        self._covers: MovingCovers | None = None  # the moving geometries' covers, kept until attach/detach
        self._rebuild()

    # ---- scene -------------------------------------------------------------------------------
    @property
    def obstacle_names(self) -> list[str]:
        return sorted({s.name for s in self._obstacles})

    @property
    def held_name(self) -> str | None:
        return self._held[0][0] if self._held else None

    def set_obstacles(self, shapes: Iterable[Shape]) -> None:
        self._obstacles = list(shapes)
        self._rebuild()

    def set_clouds(self, clouds: dict[str, coal.OcTree | None]) -> None:
        """Obstacles perceived as octrees (world frame), by name (None or absent: none)."""
        self._clouds = {name: tree for name, tree in clouds.items() if tree is not None}
        self._rebuild()

    @property
    def cloud_names(self) -> list[str]:
        return sorted(self._clouds)

    def attach(self, shapes: Sequence[Shape], q: np.ndarray) -> None:
        """Attach an object (its world shapes at configuration q) to the hand; its own name is
        removed from the obstacles."""
        if not shapes:
            raise ValueError("attach needs at least one shape")
        names = {s.name for s in shapes}
        if len(names) != 1:
            raise ValueError(f"attach takes the shapes of one object, got {sorted(names)}")
        model = self.panda.model
        pin.forwardKinematics(model, self._data, np.asarray(q, float))
        T_world_j7 = self._data.oMi[model.njoints - 1]
        self._held = [(s.name, T_world_j7.actInv(pin.SE3(s.T_world_shape))) for s in shapes]
        self._held_shapes = list(shapes)
        self._obstacles = [s for s in self._obstacles if s.name not in names]
        self._covers = None
        self._rebuild()

    def detach(self) -> None:
        self._held, self._held_shapes = [], []
        self._covers = None
        self._rebuild()

    def held_pose(self, q: np.ndarray) -> np.ndarray:
        """T_world_shape (4, 4) of the held object's first shape at joints q (7,)."""
        if not self._held:
            raise ValueError("nothing is held")
        model = self.panda.model
        pin.forwardKinematics(model, self._data, np.asarray(q, float))
        return (self._data.oMi[model.njoints - 1] * self._held[0][1]).homogeneous

    def _rebuild(self) -> None:
        gm = pin.GeometryModel()
        for obj in self._robot_geoms:
            gm.addGeometryObject(obj)
        pairs = _Pairs()
        link_of = [self.panda.model.frames[o.parentFrame].name for o in self._robot_geoms]
        for i, j in self._self_pairs:
            pairs.add(i, j, "self", link_of[i], link_of[j])
        n_robot = len(self._robot_geoms)
        obstacle_ids = []
        for k, shape in enumerate(self._obstacles):
            obj = pin.GeometryObject(f"{shape.name}#{k}", 0, 0, pin.SE3(shape.T_world_shape), shape.coal_geometry())
            obstacle_ids.append((gm.addGeometryObject(obj), shape.name))
        for name, tree in self._clouds.items():
            obj = pin.GeometryObject(f"{name}#cloud", 0, 0, pin.SE3.Identity(), tree)
            obstacle_ids.append((gm.addGeometryObject(obj), name))
        j7 = self.panda.model.njoints - 1
        held_ids = []
        for k, ((name, T_j7_s), shape) in enumerate(zip(self._held, self._held_shapes)):
            obj = pin.GeometryObject(f"held:{name}#{k}", j7, 0, T_j7_s, shape.coal_geometry())
            held_ids.append((gm.addGeometryObject(obj), f"held:{name}"))
        for gid, oname in obstacle_ids:
            for r in range(n_robot):
                if self.support is not None and oname == self.support and link_of[r] in BASE_LINKS:
                    continue
                pairs.add(r, gid, "obstacle", link_of[r], oname)
            for hid, hname in held_ids:
                pairs.add(hid, gid, "obstacle", hname, oname)
        for hid, hname in held_ids:
            for r in range(n_robot):
                if link_of[r] not in GRIPPER_LINKS:
                    pairs.add(r, hid, "obstacle", hname, link_of[r])
        pairs.freeze()
        for i, j in pairs.ids:
            gm.addCollisionPair(pin.CollisionPair(int(i), int(j)))
        self.geom_model = gm
        self._pair_table, self._pairs = pairs, pairs.info
        self._moving = list(range(n_robot)) + [hid for hid, _ in held_ids]
        self._static = [gid for gid, _ in obstacle_ids]
        self._batch: BatchModel | None = None  # built on the first batched check
        self._refusers: dict[CollisionQuery, Callable[[np.ndarray, np.ndarray], bool]] = {}
        self._gd_check = pin.GeometryData(gm)
        self._gd_dist = pin.GeometryData(gm)
        self._applied: dict[int, CollisionQuery | None] = {id(self._gd_check): None, id(self._gd_dist): None}

    # ---- queries -----------------------------------------------------------------------------
    def _apply(self, gd: pin.GeometryData, query: CollisionQuery, *, with_self: bool) -> None:
        if self._applied[id(gd)] != query:
            self._pair_table.apply(self.geom_model, gd, query, with_self)
            self._applied[id(gd)] = query

    def is_valid(self, q: np.ndarray, query: CollisionQuery = CollisionQuery()) -> bool:
        """True when q (7,) is collision-free under the query: coal's verdict, asked only about the
        pairs the certificate (`BatchModel.slack`) leaves open (`first_invalid` of one state)."""
        return self.first_invalid(np.asarray(q, float)[None], query) < 0

    def coal_valid(self, q: np.ndarray, query: CollisionQuery = CollisionQuery()) -> bool:
        """`is_valid` by coal alone over every pair under the query: what certified verdicts are held to."""
        self._apply(self._gd_check, query, with_self=True)
        return not pin.computeCollisions(self.panda.model, self._data, self.geom_model, self._gd_check,
                                         np.asarray(q, float), True)

    def first_invalid(self, qs: np.ndarray, query: CollisionQuery = CollisionQuery()) -> int:
        """The index of the first configuration of the path qs (N, 7) (its states joined by straight
        joint motions) that `is_valid` refuses, -1 when none: the same verdicts, batched. A
        certificate (`BatchModel.slack`) covers the path's states around it as far as the joints'
        motion along the path stays under its slack, so in free space a few states decide; coal
        decides the uncertified. Among primitives the path is walked in order in the compiled
        `BatchModel.first_refused`; with an octree every `PATH_STRIDE`-th state first, then those
        none of these covers."""
        qs = np.atleast_2d(np.asarray(qs, float))
        n = len(qs)
        if n <= FEW_STATES and self._clouds:  # the octrees' bounds are not compiled: coal alone is faster
            return next((i for i, q in enumerate(qs) if not self.coal_valid(q, query)), -1)
        batch, arrays = self._batch_model(query)
        if not batch.obstacles.trees:  # primitives: compiled, in order
            return batch.first_refused(qs, *arrays, self.refuser(query))
        sample = np.unique(np.r_[np.arange(0, n, PATH_STRIDE), n - 1])
        slack, lever = batch.slack(qs[sample], *arrays)
        ok = (slack > 0).all(axis=1)
        covered = _covered(qs, sample[ok], slack[ok], lever)
        first = self._first_refused(qs, sample[~ok], slack[~ok] <= 0, query, covered)
        rest = np.flatnonzero(~covered[:first])  # every state left before it is asked itself
        if len(rest):
            open_ = batch.slack(qs[rest], *arrays)[0] <= 0
            ok = ~open_.any(axis=1)
            first = min(first, self._first_refused(qs, rest[~ok], open_[~ok], query, covered))
        return -1 if first == n else first

    def _first_refused(self, qs: np.ndarray, ks: np.ndarray, open_: np.ndarray, query: CollisionQuery,
                       covered: np.ndarray) -> int:
        """The first of the indices ks (ascending) whose configuration coal refuses, len(qs) when
        none; those it accepts before it are marked in `covered`. open_ (len(ks), X): the units
        the certificate left open at each; coal is asked about their pairs only (the rest cannot
        collide), so the verdict is coal's for the whole configuration."""
        refuses = self.refuser(query)
        batch, arrays = self._batch_model(query)
        unit_pairs = batch.unit_pairs(*arrays)
        for k, units in zip(ks, open_):
            if refuses(qs[k], np.concatenate([unit_pairs[u] for u in np.flatnonzero(units)] + [[]]).astype(int)):
                return int(k)
            covered[k] = True
        return len(qs)

    def refuser(self, query: CollisionQuery = CollisionQuery()) -> Callable[[np.ndarray, np.ndarray], bool]:
        """`refuses(q, pairs)`: coal's verdict on q (7,) where the certificate (`BatchModel.slack`)
        left the world's pairs `pairs` (indices) open, True when one of them collides (the others
        cannot); for many calls (the query applied once, until the world changes)."""
        if query in self._refusers:
            return self._refusers[query]
        model, data, gm, gd = self.panda.model, self._data, self.geom_model, self._gd_check

        def refuses(q: np.ndarray, pairs: np.ndarray) -> bool:
            if self._applied[id(gd)] is not query:
                self._apply(gd, query, with_self=True)
            pin.updateGeometryPlacements(model, data, gm, gd, q)
            return any(pin.computeCollision(gm, gd, int(p)) for p in pairs)

        self._refusers[query] = refuses
        return refuses

    def motion_valid(self, a: np.ndarray, b: np.ndarray, n: int, query: CollisionQuery = CollisionQuery()) -> bool:
        """Whether the n configurations a + (b - a) * k / n, k = 1..n, are all valid (`first_invalid`)."""
        a, b = np.asarray(a, float), np.asarray(b, float)
        return self.first_invalid(a + (b - a) * (np.arange(1, n + 1) / n)[:, None], query) < 0

    def _certified(self, qs: np.ndarray, query: CollisionQuery) -> np.ndarray:
        """(N,) which configurations the batched bounds certify free (the rest are coal's to decide)."""
        batch, arrays = self._batch_model(query)
        return batch.certified(qs, *arrays)

    def _batch_model(self, query: CollisionQuery) -> tuple[BatchModel, tuple[np.ndarray, np.ndarray]]:
        """The batch model of the world as it is, and the query's pair arrays (active, margin) (P,)."""
        if self._batch is None:
            if self._covers is None:
                self._covers = MovingCovers.of(self.panda.model, self.geom_model, self._moving)
            self._batch = BatchModel(self.panda.model, self.geom_model, self._moving, self._static, self._covers,
                                     self._pair_table.ids)
        return self._batch, self._pair_table.arrays(query)

    def check(self, q: np.ndarray, query: CollisionQuery = CollisionQuery(), *, clearance: bool = True
              ) -> CollisionResult:
        """Every colliding pair under the query, and the obstacle clearance at q (7,) (clearance=False:
        nan, for a caller that names the pairs only: a distance query to an octree costs ~2 ms)."""
        q = np.asarray(q, float)
        self._apply(self._gd_check, query, with_self=True)
        hit = pin.computeCollisions(self.panda.model, self._data, self.geom_model, self._gd_check, q, False)
        d, pair = self.clearance(q, query) if clearance else (float("nan"), ("", ""))
        return CollisionResult(bool(hit), d, pair, self._pair_table.colliding(self._gd_check) if hit else ())

    def clearance(self, q: np.ndarray, query: CollisionQuery = CollisionQuery()) -> tuple[float, tuple[str, str]]:
        """Smallest distance [m] between the robot (or held object) and a checked obstacle, with the pair."""
        self._apply(self._gd_dist, query, with_self=False)
        if not (self._pair_table.arrays(query)[0] & ~self._pair_table.is_self).any():  # no obstacle pair checked
            return float("inf"), ("", "")
        k = pin.computeDistances(self.panda.model, self._data, self.geom_model, self._gd_dist, np.asarray(q, float))
        p = self._pairs[k]
        return float(self._gd_dist.distanceResults[k].min_distance), (p.a, p.b)

    def min_clearance(self, qs: np.ndarray, query: CollisionQuery = CollisionQuery()
                      ) -> tuple[float, tuple[str, str], int]:
        """The smallest `clearance` over the configurations qs (N, 7), its pair and the first state
        that has it: what asking each state in turn gives, with coal asked only about the states whose
        certified lower bound (`BatchModel.slack` at zero margin) could still beat the best so far."""
        qs = np.atleast_2d(np.asarray(qs, float))
        batch, arrays = self._batch_model(replace(query, margin=0.0, margins=()))
        slack, _ = batch.slack(qs, *arrays)
        first = batch.unit_first_pairs(*arrays)  # a unit's pairs are all of one kind: obstacle or self
        units = np.flatnonzero((first >= 0) & ~self._pair_table.is_self[first])
        bound = slack[:, units].min(axis=1) if len(units) else np.full(len(qs), np.inf)
        best, at, pair = least(bound, lambda i: self.clearance(qs[i], query))
        return best, pair, at


def least(bound: np.ndarray, value: Callable[[int], tuple[float, object]]) -> tuple[float, int, object]:
    """The smallest value(i)[0] over i < N (inf when N = 0), the first i that has it and its value(i)[1];
    `bound` (N,) bounds each from below where positive, and value is asked only where the bound could
    still win: in ascending order of the bounds, until one passes the best."""
    best, at, extra = float("inf"), -1, None
    for i in np.argsort(bound, kind="stable"):
        if at >= 0 and bound[i] > 0 and bound[i] >= best:
            if bound[i] > best:
                break  # no state after it can beat the best
            if i > at:
                continue  # a tie at best at most, and a later state
        d, e = value(int(i))
        if at < 0 or d < best or (d == best and i < at):
            best, at, extra = d, int(i), e
    return best, at, extra


def _covered(qs: np.ndarray, at: np.ndarray, slack: np.ndarray, lever: np.ndarray) -> np.ndarray:
    """(N,) which states of the path qs (N, 7) the certificates of its states `at` (M,) cover: a
    unit (X of them) moves at most |dq| @ lever.T (X, 7) along each step, so state j is covered by
    state i while every unit's motion between them, summed along the path, stays under its slack
    (M, X) at i."""
    n = len(qs)
    covered = np.zeros(n + 1, int)  # a difference array of the covered intervals
    if len(at):
        bound = np.vstack([np.zeros(len(lever)), np.cumsum(np.abs(np.diff(qs, axis=0)) @ lever.T, axis=0)])
        # every unit's column of (monotone) bounds in one sorted array, each offset past the one before
        width = float(bound[-1].max()) + 1.0
        offset = width * np.arange(bound.shape[1])
        flat = (bound + offset).T.ravel()
        cols = n * np.arange(bound.shape[1])
        centre = bound[at] + offset  # (M, X)
        lo = (np.searchsorted(flat, np.maximum(centre - slack, offset - 0.5), "right") - cols).max(axis=1)
        hi = (np.searchsorted(flat, np.minimum(centre + slack, offset + width - 0.5), "left") - cols).min(axis=1)
        np.add.at(covered, lo, 1)
        np.add.at(covered, np.maximum(hi, lo), -1)
    return np.cumsum(covered[:-1]) > 0
