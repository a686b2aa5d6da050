"""Collision checks of many configurations at once (compiled by numba), with coal's verdicts.

`CollisionWorld.first_invalid(path, query)` asks this module first. Every robot geometry (capsules,
the fingers' boxes, link meshes) and every held shape is covered by spheres
(`planners.covers.cover`): each point of the geometry lies in one of them, so a sphere centre's
distance to an obstacle, less its radius, is a lower bound of the geometry's distance to it. A
configuration whose every checked pair clears its margin by that bound is free for certain (`BatchModel.certified`), and stays so
while the joints move its points less than that slack (`BatchModel.slack`: lever arms along the
chain); the rest are asked of coal one by one (the pairs left open), so the verdicts are coal's,
state for state, and a planner that checks with either gets the same paths.

The covers' spheres also prove collisions: a ball about a sphere's centre inside its geometry
(`MovingCovers.sphere_inner`) that reaches into an obstacle refuses the configuration without coal
(`_collides`, `BatchModel.collides`), where coal would refuse it too; and a link mesh's pair its
spheres leave open is cleared, before coal, by the convex hull of its vertices where that keeps
its margin (`_open_pairs`, GJK).

Lower bounds to obstacles: `planners.bounds`. Self pairs (the SRDF's) and a held object against the arm: sphere
against sphere. Each pair is first tried with the two geometries' bounding spheres; only the
pairs that this does not clear are tried sphere by sphere.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numba
import numpy as np
import pinocchio as pin

from planners.bounds import Obstacles, _bound, _hull_gap, _points
from planners.covers import MovingCovers
from planners.jit_cache import drop_stale
from planners.kinematics import chain_arrays, joint_poses

#: bounds' and kinematics' kernels are compiled into this module's: its cache goes when they change
drop_stale(__file__, [Path(__file__).with_name(n) for n in ("bounds.py", "kinematics.py")])

#: What a certificate clears beyond the margin [m], for coal's own tolerance
TOLERANCE = 1e-6
#: A moving geometry is not bounded state by state against a primitive obstacle it clears by this
#: much [m] in every configuration (the joints' range of reach about a fixed point): that clearance,
#: the least over such obstacles, caps its slack instead (`BatchModel._query`)
CULL_SLACK = 0.05


#: How deep [m] a ball inside a moving geometry must reach into an obstacle for the compiled checks
#: to refuse the configuration without coal (`_collides`): coal's verdict for certain, past its tolerance
INNER_DEPTH = 1e-4



@numba.njit(cache=True)
def _slack_kernel(qs, placements, parents, joint, centre, radius, start, count, s_centre, s_radius, kind, R, t, size,
                  need, pair_a, pair_b, pair_margin, unit_pair, hull_vertex, hull_start, hull_count,
                  out):  # pragma: no cover - compiled
    """`BatchModel.slack`'s primitives and self pairs, state by state: out (N, G + M) (the G
    columns only when `need` has obstacles)."""
    scratch = _scratch(placements, joint, count, kind)
    for n in range(qs.shape[0]):
        _slack_state(qs[n], placements, parents, joint, centre, radius, start, count, s_centre, s_radius, kind, R,
                     t, size, need, pair_a, pair_b, pair_margin, unit_pair, hull_vertex, hull_start, hull_count,
                     scratch, out[n])


@numba.njit(cache=True)
def _scratch(placements, joint, count, kind):  # pragma: no cover - compiled
    """The work arrays of `_slack_state`: joint poses, geometry centres, two geometries' spheres, close obstacles."""
    return (np.empty((placements.shape[0], 4, 4)), np.empty((joint.shape[0], 3)), np.empty((count.max(), 3)),
            np.empty((count.max(), 3)), np.empty(kind.shape[0], np.int64))


@numba.njit(cache=True)
def _slack_state(q, placements, parents, joint, centre, radius, start, count, s_centre, s_radius, kind, R, t, size,
                 need, pair_a, pair_b, pair_margin, unit_pair, hull_vertex, hull_start, hull_count, scratch,
                 out):  # pragma: no cover - compiled
    """One configuration q (7,)'s slack of each unit into out (G + M,) (`_slack_kernel`; unit_pair
    is `_open_pairs'`; the meshes' hulls are its, not this)."""
    T, world, pa, pb, close = scratch
    n_geoms, n_obst = joint.shape[0], kind.shape[0]
    first_pair = n_geoms if n_obst > 0 else 0  # the obstacle columns, one a geometry, when there are obstacles
    joint_poses(q, placements, parents, T)
    for g in range(n_geoms):
        Tj = T[joint[g]]
        for i in range(3):
            world[g, i] = Tj[i, 0] * centre[g, 0] + Tj[i, 1] * centre[g, 1] + Tj[i, 2] * centre[g, 2] + Tj[i, 3]
    for g in range(first_pair):
        best, near = need[g, n_obst], 0  # the cap: what the obstacles left out of the loop leave it
        for k in range(n_obst):
            if kind[k] >= 0 and need[g, k] > -np.inf:
                d = _bound(k, kind, R, t, size, world[g, 0], world[g, 1], world[g, 2]) \
                    - radius[g] - need[g, k]
                if d > 0:  # bounds each of g's spheres too: they lie in its bounding sphere
                    best = min(best, d)
                else:
                    close[near] = k
                    near += 1
        if near:  # sphere by sphere against the obstacles the bounding sphere does not clear
            _points(T[joint[g]], s_centre, start[g], count[g], pa)
            for i in range(count[g]):
                for c in range(near):
                    k = close[c]
                    best = min(best, _bound(k, kind, R, t, size, pa[i, 0], pa[i, 1], pa[i, 2])
                               - s_radius[start[g] + i] - need[g, k])
        out[g] = best
    for m in range(pair_a.shape[0]):
        a, b = pair_a[m], pair_b[m]
        dx, dy, dz = world[a, 0] - world[b, 0], world[a, 1] - world[b, 1], world[a, 2] - world[b, 2]
        d = np.sqrt(dx * dx + dy * dy + dz * dz) - radius[a] - radius[b] - pair_margin[m]
        if d <= 0:  # sphere against sphere
            _points(T[joint[a]], s_centre, start[a], count[a], pa)
            _points(T[joint[b]], s_centre, start[b], count[b], pb)
            d = np.inf
            for i in range(count[a]):
                # b's spheres lie in its bounding sphere: their distance to sphere i is at least this
                dx, dy, dz = pa[i, 0] - world[b, 0], pa[i, 1] - world[b, 1], pa[i, 2] - world[b, 2]
                di = np.sqrt(dx * dx + dy * dy + dz * dz) - s_radius[start[a] + i] - radius[b] - pair_margin[m]
                if di <= 0:
                    di = np.inf
                    for j in range(count[b]):
                        dx, dy, dz = pa[i, 0] - pb[j, 0], pa[i, 1] - pb[j, 1], pa[i, 2] - pb[j, 2]
                        di = min(di, np.sqrt(dx * dx + dy * dy + dz * dz) - s_radius[start[a] + i]
                                 - s_radius[start[b] + j] - pair_margin[m])
                d = min(d, di)
        out[first_pair + m] = d


@numba.njit(cache=True)
def _open_pairs(q, slack, placements, parents, joint, centre, radius, start, count, s_centre, s_radius, kind, R, t,
                size, need, pair_a, pair_b, pair_margin, unit_pair, hull_vertex, hull_start, hull_count, scratch,
                pairs):  # pragma: no cover - compiled
    """The world's pairs coal is to decide at q, whose units' slacks (X,) `_slack_state` gave: of
    a moving geometry's unit that is open, its pairs with the obstacles neither its spheres nor,
    for a mesh, its vertices' convex hull clear (`_hull_gap`, GJK: the mesh lies in the hull; the
    others cannot collide either), and each open self pair's. Into pairs (their world pair
    indices, unit_pair (X, K): unit u's pair with obstacle k, a self pair's at [u, 0]); their count."""
    T, world, pa, pb, close = scratch
    n_geoms, n_obst = joint.shape[0], kind.shape[0]
    first_pair = n_geoms if n_obst > 0 else 0
    joint_poses(q, placements, parents, T)
    n = 0
    for u in range(slack.shape[0]):
        if slack[u] > 0:
            continue
        if u >= first_pair:
            pairs[n] = unit_pair[u, 0]
            n += 1
            continue
        Tj = T[joint[u]]
        cx = Tj[0, 0] * centre[u, 0] + Tj[0, 1] * centre[u, 1] + Tj[0, 2] * centre[u, 2] + Tj[0, 3]
        cy = Tj[1, 0] * centre[u, 0] + Tj[1, 1] * centre[u, 1] + Tj[1, 2] * centre[u, 2] + Tj[1, 3]
        cz = Tj[2, 0] * centre[u, 0] + Tj[2, 1] * centre[u, 1] + Tj[2, 2] * centre[u, 2] + Tj[2, 3]
        spheres = False
        for k in range(n_obst):
            if kind[k] < 0 or need[u, k] == -np.inf or unit_pair[u, k] < 0:
                continue
            if _bound(k, kind, R, t, size, cx, cy, cz) - radius[u] - need[u, k] > 0:
                continue
            if not spheres:
                _points(Tj, s_centre, start[u], count[u], pa)
                spheres = True
            for i in range(count[u]):
                if _bound(k, kind, R, t, size, pa[i, 0], pa[i, 1], pa[i, 2]) - s_radius[start[u] + i] \
                        - need[u, k] <= 0:
                    if hull_count[u] == 0 or _hull_gap(Tj, hull_vertex, hull_start[u], hull_count[u], k, kind, R, t,
                                                       size) - need[u, k] <= 0:
                        pairs[n] = unit_pair[u, k]
                        n += 1
                    break
    return n


@numba.njit(cache=True)
def _collides(args, proof, scratch):  # pragma: no cover - compiled
    """Whether the configuration `_slack_state` has just bounded (its joint poses and geometry
    centres in scratch) collides for certain: a ball inside a moving geometry (proof = (each
    sphere's inner radius (S,), prove (G, K): the pairs this may decide)) reaches INNER_DEPTH into
    an obstacle whose distance `_bound` gives exactly. A solid geometry then meets the obstacle;
    so does a closed mesh, its triangles, when the obstacle (convex, wider than the mesh's
    bounding sphere: `BatchModel.proof_args`) also has points outside it: the segment from the
    ball to such a point crosses the mesh inside the obstacle. Coal would refuse it too."""
    joint, radius, start, count, s_centre = args[2], args[4], args[5], args[6], args[7]
    kind, R, t, size = args[9], args[10], args[11], args[12]
    s_inner, prove = proof
    T, world, pa = scratch[0], scratch[1], scratch[2]
    for g in range(prove.shape[0]):
        moved = False
        for k in range(prove.shape[1]):
            # a ball's centre lies within the bounding radius less its inner radius of the bounding centre
            if not prove[g, k] or _bound(k, kind, R, t, size, world[g, 0], world[g, 1], world[g, 2]) - radius[g] \
                    >= -INNER_DEPTH:
                continue
            if not moved:
                _points(T[joint[g]], s_centre, start[g], count[g], pa)
                moved = True
            for i in range(count[g]):
                r = s_inner[start[g] + i]
                if r > INNER_DEPTH and _bound(k, kind, R, t, size, pa[i, 0], pa[i, 1], pa[i, 2]) - r < -INNER_DEPTH:
                    return True
    return False


@numba.njit(cache=True)
def _left_to_coal(q, slack, args, proof, scratch, pairs):  # pragma: no cover - compiled
    """At a configuration q the certificates left open (its slacks (X,) and poses in scratch, from
    `_slack_state`): -1 when it collides for certain (`_collides`), else the count of the pairs
    coal is to decide, into pairs (`_open_pairs`; 0: the meshes' hulls clear them all, free)."""
    if _collides(args, proof, scratch):
        return -1
    return _open_pairs(q, slack, *args, scratch, pairs)


@numba.njit(cache=True)
def _collides_kernel(qs, args, proof, slack, out):  # pragma: no cover - compiled
    """`BatchModel.collides`: out (N,) set where `_collides` proves the state qs[n] collides."""
    scratch = _scratch(args[0], args[2], args[6], args[9])
    for n in range(qs.shape[0]):
        _slack_state(qs[n], *args, scratch, slack)
        out[n] = _collides(args, proof, scratch)


@numba.njit(cache=True)
def _first_open(qs, first, args, lever, proof, pairs):  # pragma: no cover - compiled
    """The first state from `first` on of the path qs (N, 7) (its states joined by straight joint
    motions) that the certificates leave open, and the count of its pairs for coal (`_open_pairs`,
    into pairs; a state whose open pairs the hulls clear is free), -1 where it collides for certain
    (`_collides`): (index, count), index -1 when none. Walked in order: a certified state's slacks, less each unit's motion summed along the
    path since, decide the states after it while all stay positive."""
    scratch = _scratch(args[0], args[2], args[6], args[9])
    n_units = lever.shape[0]
    out, budget = np.empty(n_units), np.full(n_units, -1.0)
    for i in range(first, qs.shape[0]):
        if i > first:
            covered = True
            for u in range(n_units):
                moved = 0.0
                for j in range(qs.shape[1]):
                    moved += abs(qs[i, j] - qs[i - 1, j]) * lever[u, j]
                budget[u] -= moved
                if budget[u] <= 0:
                    covered = False
            if covered:
                continue
        _slack_state(qs[i], *args, scratch, out)
        certified = True
        for u in range(n_units):
            if out[u] <= 0:
                certified = False
        if not certified:
            n_open = _left_to_coal(qs[i], out, args, proof, scratch, pairs)
            if n_open:
                return i, n_open
            budget[:] = -1.0  # free (the hulls clear what the spheres did not), without a certificate
            continue
        budget[:] = out
    return -1, 0


class BatchModel:
    """A `CollisionWorld`'s geometry and pairs for batched checks (built by the world, rebuilt
    with it). `pairs` are the world's pairs in its order; obstacle pairs (a moving geometry
    against a static one) and moving pairs (both on the arm). `covers`: the moving geometries'
    (`MovingCovers.of` them when not given)."""

    def __init__(self, model: pin.Model, geom_model: pin.GeometryModel, moving: list[int], static: list[int],
                 covers: MovingCovers | None = None, pairs: np.ndarray | None = None):
        self.placements, self._parents = chain_arrays(model)
        self.parents = [int(p) for p in self._parents]
        self._query_arrays: dict[tuple[bytes, bytes], tuple] = {}  # each query's kernel arrays, by its pairs
        objs = list(geom_model.geometryObjects)
        self.covers = covers if covers is not None else MovingCovers.of(model, geom_model, moving)
        self.obstacles = Obstacles([(objs[gid].geometry, objs[gid].placement) for gid in static])
        if pairs is None:
            pairs = np.array([(cp.first, cp.second) for cp in geom_model.collisionPairs], int).reshape(-1, 2)
        # each pair classified with lookup tables: a moving geometry's index (-1: not moving), a static one's
        n_geoms = int(geom_model.ngeoms)
        mov_of, stat_of = np.full(n_geoms, -1), np.full(n_geoms, -1)
        mov_of[list(moving)], stat_of[list(static)] = np.arange(len(moving)), np.arange(len(static))
        a, b = pairs[:, 0], pairs[:, 1]
        both = (mov_of[a] >= 0) & (mov_of[b] >= 0)
        a_first = (mov_of[a] >= 0) & (stat_of[b] >= 0)
        b_first = (mov_of[b] >= 0) & (stat_of[a] >= 0)
        if not np.all(both | a_first | b_first):
            raise ValueError(f"pair {int(np.argmin(both | a_first | b_first))} is between two static geometries")
        p = np.arange(len(pairs))
        self.obstacle_pairs = np.column_stack([p, np.where(a_first, mov_of[a], mov_of[b]),
                                               np.where(a_first, stat_of[b], stat_of[a])])[a_first | b_first]
        self.moving_pairs = np.column_stack([p, mov_of[a], mov_of[b]])[both]

    def joint_transforms(self, qs: np.ndarray) -> np.ndarray:
        """World poses (N, njoints, 4, 4) of the joints at configurations qs (N, 7)."""
        n = len(qs)
        T = np.empty((n, len(self.parents), 4, 4))
        T[:, 0] = self.placements[0]
        c, s = np.cos(qs), np.sin(qs)
        rz = np.zeros((n, 4, 4))
        rz[:, 2, 2] = rz[:, 3, 3] = 1.0
        for j in range(1, len(self.parents)):
            rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1] = c[:, j - 1], -s[:, j - 1], s[:, j - 1], c[:, j - 1]
            T[:, j] = T[:, self.parents[j]] @ self.placements[j] @ rz
        return T

    def certified(self, qs: np.ndarray, active: np.ndarray, margin: np.ndarray) -> np.ndarray:
        """(N,) True where configuration qs[n] is free for certain: every active pair (active (P,)
        over the world's pairs) clears its margin (P,) [m] by the spheres' lower bound."""
        return (self.slack(qs, active, margin)[0] > 0).all(axis=1)

    def collides(self, qs: np.ndarray, active: np.ndarray, margin: np.ndarray) -> np.ndarray:
        """(N,) True where configuration qs[n] collides for certain (`_collides`: a ball inside a
        moving geometry reaches into an obstacle); False says nothing. Primitive obstacles."""
        qs = np.ascontiguousarray(np.atleast_2d(np.asarray(qs, float)))
        args, lever = self.kernel_args(active, margin)
        out = np.zeros(len(qs), np.bool_)
        if len(lever):
            _collides_kernel(qs, args, self.proof_args(active, margin), np.empty(len(lever)), out)
        return out

    def slack(self, qs: np.ndarray, active: np.ndarray, margin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """How far each configuration qs (N, 7) is certified free: slack (N, X) [m] of X units (each
        moving geometry against the obstacles, each self pair under check), the bound less the
        margin, and each unit's lever arms (X, 7) [m/rad]: a move dq of the joints moves a unit's
        points by at most |dq| @ lever.T (a point's distance to joint j's axis is at most
        lever[., j]), so the certificate holds along any motion that moves each unit less than its
        slack. A configuration is certified when every slack is positive. Each geometry is first
        bounded by its bounding sphere, sphere by sphere only where that does not clear; the
        primitives and the self pairs in the compiled `_slack_kernel`, octrees after it."""
        qs = np.ascontiguousarray(np.atleast_2d(np.asarray(qs, float)))
        args, lever = self.kernel_args(active, margin)
        if not len(lever):
            return np.full((len(qs), 1), np.inf), np.zeros((1, 7))
        out = np.empty((len(qs), len(lever)))
        _slack_kernel(qs, *args, out)
        if self.obstacles.trees:
            n_obstacle = len(self.covers.joint)
            out[:, :n_obstacle] = np.minimum(out[:, :n_obstacle], self._tree_slack(qs, self._query(active, margin)[0]))
        return out, lever

    def first_refused(self, qs: np.ndarray, active: np.ndarray, margin: np.ndarray,
                      refuses: Callable[[np.ndarray, np.ndarray], bool]) -> int:
        """The index of the first configuration of the path qs (N, 7) that is not free, -1 when none,
        walked by the compiled `_first_open`: certificates decide the states their slacks cover,
        `refuses(q, pairs)` (coal, on the pairs the bounds leave open) the rest. Primitives only
        (`first_invalid` bounds octrees)."""
        qs = np.ascontiguousarray(np.atleast_2d(np.asarray(qs, float)))
        args, lever = self.kernel_args(active, margin)
        if not len(lever):
            return -1
        lever, pairs, i = np.ascontiguousarray(lever), self.pair_buffer(active, margin), 0
        proof = self.proof_args(active, margin)
        # back in Python for coal (a callback from compiled code, numba's objmode, turns a signal
        # handled inside its glue, Ctrl-C, into a TypeError): the walk goes on after a free state
        while True:
            i, n = _first_open(qs, i, args, lever, proof, pairs)
            if i < 0:
                return -1
            if n < 0 or refuses(qs[i], pairs[:n]):
                return int(i)
            i += 1

    def kernel_args(self, active: np.ndarray, margin: np.ndarray) -> tuple[tuple, np.ndarray]:
        """The compiled `_slack_state`'s model and query arrays (after q, before its scratch), and the
        units' lever arms (X, 7); octrees are not in them (`slack` bounds those after the kernel)."""
        cv, obstacles = self.covers, self.obstacles
        need, pair_a, pair_b, pair_margin, lever, _, _, unit_pair = self._query(active, margin)[:8]
        return (self.placements, self._parents, cv.joint, cv.centre, cv.radius, cv.sphere_start,
                cv.sphere_count, cv.sphere_centre, cv.sphere_radius, obstacles.kind, obstacles.R, obstacles.t,
                obstacles.size, need, pair_a, pair_b, pair_margin, unit_pair, cv.hull_vertex, cv.hull_start,
                cv.hull_count), lever

    def proof_args(self, active: np.ndarray, margin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The compiled `_collides`' arrays under a query: each sphere's inner radius (S,) and which
        pairs of a moving geometry and an obstacle it may decide (G, K): those checked, against an
        obstacle bounded exactly, and for a mesh one wider than the mesh's bounding sphere (that
        cannot lie inside it, where coal, which sees a mesh's triangles, finds nothing)."""
        return self.covers.sphere_inner, self._query(active, margin)[8]

    def pair_buffer(self, active: np.ndarray, margin: np.ndarray) -> np.ndarray:
        """An int array with room for every pair `_open_pairs` may name under the query."""
        return np.empty(self._query(active, margin)[7].size, np.int64)

    def _query(self, active: np.ndarray, margin: np.ndarray) -> tuple:
        """The kernel's arrays for a query's pairs (kept with the model): need (G, K + 1) [m] (the
        margin a moving geometry keeps from each obstacle, -inf where unchecked or where it clears
        the obstacle by CULL_SLACK in every configuration; the last column caps its slack: the
        least such clearance, inf when none), the self pairs under check (a, b, margin), the
        units' lever arms (X, 7), each unit's pairs (the world's pair indices), each unit's first
        pair (X,) (-1: none) and the obstacle pairs `_collides` may decide (G, K) (`proof_args`)."""
        key = (active.tobytes(), margin.tobytes())
        if key not in self._query_arrays:
            need = np.full((len(self.covers.joint), self.obstacles.n + 1), -np.inf)
            op = self.obstacle_pairs[active[self.obstacle_pairs[:, 0]]]
            need[op[:, 1], op[:, 2]] = margin[op[:, 0]] + TOLERANCE
            need[:, -1] = self._cull(need[:, :-1])
            mp = self.moving_pairs[active[self.moving_pairs[:, 0]]]
            lever = self.covers.lever.T
            levers = ([lever] if self.obstacles.n else []) + [self._pair_levers(mp[:, 1], mp[:, 2])]
            units = list(mp[:, :1])  # a self pair is a unit; each moving geometry's obstacle pairs are one
            if self.obstacles.n:
                by = op[np.argsort(op[:, 1], kind="stable")]
                units = np.split(by[:, 0], np.searchsorted(by[:, 1], np.arange(1, len(self.covers.joint)))) + units
            first = np.array([u[0] if len(u) else -1 for u in units], int)
            unit_pair = np.full((len(units), max(self.obstacles.n, 1)), -1, np.int64)
            n_obstacle_units = len(self.covers.joint) if self.obstacles.n else 0
            unit_pair[op[:, 1], op[:, 2]] = op[:, 0]
            unit_pair[n_obstacle_units + np.arange(len(mp)), 0] = mp[:, 0]
            # checked, bounded exactly, and for a mesh wider than its bounding sphere (`proof_args`)
            wide = self.covers.solid[:, None] | (self.obstacles.diameter[None, :] > 2 * self.covers.radius[:, None])
            prove = np.isfinite(need[:, :-1]) & self.obstacles.exact[None, :] & wide
            self._query_arrays[key] = (need, mp[:, 1].copy(), mp[:, 2].copy(), margin[mp[:, 0]] + TOLERANCE,
                                       np.vstack(levers), units, first, unit_pair, prove)
        return self._query_arrays[key]

    def _pair_levers(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """The lever arms (M, 7) of the self pairs of moving geometries a (M,) and b (M,): the two
        geometries move apart at most by both their lever arms, and only with the joints that do
        not move both alike (a joint both hang from turns the pair as one body: the joints from
        their chains' meeting link back to the base leave their distance as it is)."""
        n = len(self.parents)
        above = np.zeros((n, n), bool)  # above[j, i]: joint i is j or one it hangs from (i >= 1)
        for j in range(1, n):
            above[j] = above[self.parents[j]]
            above[j, j] = True
        ja, jb = self.covers.joint[a], self.covers.joint[b]
        both = above[ja] & above[jb]  # (M, n): the joints both geometries hang from
        lever = self.covers.lever.T
        return (lever[a] + lever[b]) * ~both[:, 1:]

    def _cull(self, need: np.ndarray) -> np.ndarray:
        """Leave out (need -inf, in place) each moving geometry's primitive obstacles that it clears
        by CULL_SLACK beyond its margin in every configuration, and return each geometry's least
        such clearance (G,) (inf where none is left out). A geometry's points lie within its
        radius of its bounding centre, and that within `lever[0]` of the first joint's origin (fixed
        in the world; a geometry on the base is where it is), so an obstacle's distance bound from
        that point less both is a bound in every configuration."""
        cv, obstacles = self.covers, self.obstacles
        base = self.placements[0] @ self.placements[1]
        fixed = np.where((cv.joint == 0)[:, None], cv.centre @ self.placements[0][:3, :3].T + self.placements[0][:3, 3],
                         base[:3, 3])
        reach = np.where(cv.joint == 0, 0.0, cv.lever[0])
        clear = obstacles.lower_bound(fixed) - (reach + cv.radius)[:, None] - need  # inf where unchecked
        out = (obstacles.kind >= 0)[None, :] & np.isfinite(need) & (clear > CULL_SLACK)
        need[out] = -np.inf
        return np.where(out, clear, np.inf).min(axis=1, initial=np.inf)

    def unit_pairs(self, active: np.ndarray, margin: np.ndarray) -> list[np.ndarray]:
        """The world's pairs (indices) under check in each unit (X) of `slack`'s columns."""
        return self._query(active, margin)[5]

    def unit_first_pairs(self, active: np.ndarray, margin: np.ndarray) -> np.ndarray:
        """(X,) the first of each unit's pairs (`unit_pairs`), -1 for a unit with none."""
        return self._query(active, margin)[6]

    def _tree_slack(self, qs: np.ndarray, need: np.ndarray) -> np.ndarray:
        """(N, G): the slack of each moving geometry against the octrees (their k-d trees)."""
        cv = self.covers
        trees = np.array([k for k, _, _ in self.obstacles.trees])  # the octrees' columns
        T = self.joint_transforms(qs)
        Tg = T[:, cv.joint]  # (N, G, 4, 4)
        centres = (Tg[..., :3, :3] @ cv.centre[:, :, None])[..., 0] + Tg[..., :3, 3]
        slack = (self.obstacles.lower_bound(centres)[..., trees] - cv.radius[:, None]
                 - need[:, trees]).min(axis=2)  # (N, G)
        rows, gs = np.nonzero(slack <= 0)  # sphere by sphere where the bounding one fails, all at once
        if len(rows):
            counts = cv.sphere_count[gs]
            first = np.cumsum(counts) - counts  # where each (state, geometry) pair's spheres start
            pair = np.repeat(np.arange(len(rows)), counts)
            sph = cv.sphere_start[gs][pair] + np.arange(len(pair)) - first[pair]
            Tj = T[rows[pair], cv.joint[gs[pair]]]  # (P, 4, 4)
            pts = (Tj[:, :3, :3] @ cv.sphere_centre[sph][:, :, None])[..., 0] + Tj[:, :3, 3]
            lb = self.obstacles.lower_bound(pts)[:, trees] - cv.sphere_radius[sph][:, None] - need[gs[pair]][:, trees]
            slack[rows, gs] = np.minimum.reduceat(lb.min(axis=1), first)
        return slack
