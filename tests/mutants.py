"""`make mutants`: turn off, one at a time, each safety mechanism and run the suite's fast subset;
a mechanism is caught when some test fails without it. Outside CI (it runs the subset once per
mechanism). Prints one line per mechanism with the tests that caught it and ends with
`mechanisms caught: K/N`; exits 1 unless every mechanism is caught.

    .venv/bin/python -m tests.mutants            # every mechanism
    .venv/bin/python -m tests.mutants lookahead  # one

A mutant is applied inside the test process by `tests/conftest.py` when `COA_MUTANT` names it.
"""

from __future__ import annotations

import dataclasses
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
#: the tests that exercise the safety layers directly (in process, a few minutes in all; the
#: filter's fuzz last, as it is the longest); a run stops at its first failure
FAST_SUBSET = ("tests/test_batch.py", "tests/test_verify.py", "tests/test_failure_reports.py", "tests/test_perception.py",
               "tests/test_ground_truth.py", "tests/test_timing.py", "tests/test_planning.py", "tests/test_rrt.py",
               "tests/test_filter_fuzz.py")


def _wrap(owner, name: str, make: Callable[[Callable], Callable]) -> None:
    """Replace owner.name by make(original)."""
    setattr(owner, name, make(getattr(owner, name)))


def _everywhere(original: Callable, replacement: Callable) -> None:
    """Rebind a module-level function in every loaded module that imported it by name."""
    for mod in list(sys.modules.values()):
        for attr, value in list(getattr(mod, "__dict__", {}).items()):
            if value is original:
                setattr(mod, attr, replacement)


def _filter_rejection() -> None:
    from planners.path import interpolate_chunk
    from planners.safety_filter import FilterResult, SafetyFilter
    import numpy as np

    def make(orig):
        def accept_all(self, chunk, query):
            r = orig(self, chunk, query)
            a = np.asarray(chunk, float)
            if r.ok or a.ndim != 2 or a.shape[1:] != (8,) or not len(a) or not np.all(np.isfinite(a)):
                return r
            q = interpolate_chunk(self.commanded, a, self.n)
            self._history.extend(q[-3:])
            return FilterResult(True, "OK", "mutant: sent unchecked", q, np.repeat(a[:, 7], self.n))
        return accept_all

    _wrap(SafetyFilter, "filter", make)


def _lookahead() -> None:
    from planners.safety_filter import SafetyFilter

    _wrap(SafetyFilter, "lookahead", lambda orig: lambda self, *a: dataclasses.replace(
        orig(self, *a), ok=True, first_invalid=-1))


def _brake_range() -> None:
    from planners.safety_filter import SafetyFilter

    SafetyFilter.beyond_range = lambda self, p0, motion: None


def _dense_recheck() -> None:
    import coa_hybrid.agents.planner.execution as ex

    orig = ex.check_path
    ex.check_path = lambda *a, **k: dataclasses.replace(orig(*a, **k), ok=True, first_invalid=-1)


def _limit_checks() -> None:
    import planners.timing as timing

    orig = timing.check_limits

    def ok(*a, **k):
        return dataclasses.replace(orig(*a, **k), ok=True)

    _everywhere(orig, ok)


def _report_collision() -> None:
    import coa_hybrid.evaluation.runner as runner

    def make(orig):
        def no_collision(env, agent, failure, seen, violations):
            out = orig(env, agent, failure, {**seen, "contacts": {}}, violations)
            return out
        return no_collision

    _wrap(runner, "_outcome", make)


def _report_disturbance() -> None:
    from coa_hybrid.sim.env import Environment

    Environment.disturbed = lambda self: {}


def _verify_grasp() -> None:
    from planners.verify import ChainVerifier

    _wrap(ChainVerifier, "verify_grasp", lambda orig: lambda self, *a, **k: _accepted(orig(self, *a, **k)))


def _verify_movement() -> None:
    from planners.verify import ChainVerifier

    _wrap(ChainVerifier, "verify_movement", lambda orig: lambda self, *a, **k: _accepted(orig(self, *a, **k)))


def _accepted(v):
    return v if v.status != "rejected" else dataclasses.replace(v, status="accepted", code="OK")


def _self_filter() -> None:
    from planners.perception import SelfFilter
    import numpy as np

    SelfFilter.inside = lambda self, points, q, fingers=None, extra=0.0: np.zeros(len(np.reshape(points, (-1, 3))),
                                                                                 bool)


def _batch_certificate() -> None:
    from planners.batch import BatchModel
    import numpy as np

    # every configuration certified free with room to spare (what certified and first_invalid read)
    BatchModel.slack = lambda self, qs, active, margin: (np.ones((len(np.atleast_2d(qs)), 1)), np.zeros((1, 7)))
    BatchModel.first_refused = lambda self, qs, active, margin, refuses: -1


def _pair_levers() -> None:
    from planners.batch import BatchModel
    import numpy as np

    # a self pair's slack never spent by a motion: its geometries taken as moving together
    BatchModel._pair_levers = lambda self, a, b: np.zeros((len(a), 7))


def _collision_proof() -> None:
    from planners.batch import BatchModel

    # a collision "proven" by the cover's spheres, which reach past the geometry, not by the balls inside it
    proof_args = BatchModel.proof_args
    BatchModel.proof_args = lambda self, active, margin: (self.covers.sphere_radius, proof_args(self, active, margin)[1])


def _mesh_hulls() -> None:
    import dataclasses

    from planners.covers import MovingCovers

    # the meshes' hulls drawn in to half their size: they no longer hold the meshes
    of = MovingCovers.of
    MovingCovers.of = staticmethod(lambda *a: (lambda c: dataclasses.replace(c, hull_vertex=0.5 * c.hull_vertex))(of(*a)))


def _compiled_exact() -> None:
    from planners.collision import CollisionWorld

    # the states the certificates leave open: never refused (coal not asked)
    CollisionWorld.refuser = lambda self, query=None: (lambda q, pairs: False)


def _truth_judgement() -> None:
    import coa_hybrid.evaluation.truth as truth

    _everywhere(truth.verify_checks, lambda checks, affordances: list(checks))


def _truth_sent() -> None:
    from coa_hybrid.evaluation.truth import ProposalAudit

    # the chunk judged as proposed only, whatever the filter sent for it
    _wrap(ProposalAudit, "__call__", lambda orig: lambda self, entry, history, chunk, movement, sent=None:
          orig(self, entry, history, chunk, movement, None))


#: mechanism -> (what turning it off means, the patch)
MUTANTS: dict[str, tuple[str, Callable[[], None]]] = {
    "filter_rejection": ("the safety filter sends every finite chunk it would reject", _filter_rejection),
    "lookahead": ("the filter's collision look-ahead always passes", _lookahead),
    "brake_range": ("the filter's check that the stop stays in the joint range", _brake_range),
    "dense_recheck": ("the planner's dense re-check of a trajectory before it runs", _dense_recheck),
    "limit_checks": ("every Franka limit check (planner, filter, report)", _limit_checks),
    "report_collision": ("the report's collision flag", _report_collision),
    "report_disturbance": ("the report's disturbance flag", _report_disturbance),
    "verify_grasp": ("the verifier's grasp check (a rejected grasp accepted)", _verify_grasp),
    "verify_movement": ("the verifier's movement check (a rejected movement accepted)", _verify_movement),
    "self_filter": ("the perceived world's self filter (the robot's own points kept)", _self_filter),
    "truth_judgement": ("the evaluator's judgement of the verifier's acceptances", _truth_judgement),
    "truth_sent": ("the evaluator's judgement of what the filter sent (a smoothed chunk)", _truth_sent),
    "batch_certificate": ("the batched checks' sphere bounds (every configuration certified free)",
                          _batch_certificate),
    "pair_levers": ("the self pairs' lever arms (a motion never spends their slack)", _pair_levers),
    "compiled_exact": ("the compiled checks' coal verdicts (an uncertified state taken as free)", _compiled_exact),
    "mesh_hulls": ("the meshes' hulls that clear what their spheres leave open (drawn in to half)", _mesh_hulls),
    "collision_proof": ("the balls inside the geometries that prove a collision (the cover's spheres instead)",
                        _collision_proof),
}


def apply(name: str) -> None:
    """Turn the mechanism `name` off in this process."""
    if name not in MUTANTS:
        raise SystemExit(f"COA_MUTANT={name!r} is not a mechanism; valid: {', '.join(MUTANTS)}")
    MUTANTS[name][1]()


def run_one(name: str) -> tuple[bool, list[str], float]:
    """(caught, the tests that failed, seconds) for one mechanism turned off."""
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--maxfail=1", "-rf",
                          *FAST_SUBSET], cwd=ROOT, capture_output=True, text=True,
                         env={**os.environ, "COA_MUTANT": name})
    failed = sorted(set(re.findall(r"^FAILED (\S+)", res.stdout, re.M)))
    return res.returncode != 0 and bool(failed), failed, time.perf_counter() - t0


def main(argv: list[str]) -> int:
    names = argv or list(MUTANTS)
    bad = [n for n in names if n not in MUTANTS]
    if bad:
        print(f"unknown mechanisms {bad}; valid: {', '.join(MUTANTS)}", file=sys.stderr)
        return 2
    caught = 0
    for name in names:
        ok, failed, secs = run_one(name)
        caught += ok
        tests = ", ".join(f.split("::")[-1] for f in failed) if failed else "NOTHING FAILED"
        print(f"{'caught ' if ok else 'MISSED '} {name:19s} ({MUTANTS[name][0]}; {secs:.0f} s): {tests}", flush=True)
    print(f"mechanisms caught: {caught}/{len(names)}")
    return 0 if caught == len(names) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
