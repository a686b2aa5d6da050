"""The verifier's verdicts on the benchmark's chains (benchmarks/bench_verify.py: 20 CleanTrash
layouts, a plain chain and one through the pot each) are pinned: made faster, it must still say
what it said before (tests/data/verify_verdicts.json, recorded before the compiled IK and the
certified single-state checks: `python tests/test_verify_pinned.py` rewrites it, on purpose only)."""

import importlib.util
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PINNED = ROOT / "tests" / "data" / "verify_verdicts.json"
LAYOUTS = 20


def _bench():
    spec = importlib.util.spec_from_file_location("bench_verify", ROOT / "benchmarks" / "bench_verify.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def verdicts(env, panda) -> list[dict]:
    """Each chain's seed, kind and each affordance's status, code, match, dropped points and
    repaired share (to 0.01)."""
    rows = []
    for seed, kind, verify in _bench().chains(env, panda, LAYOUTS):
        _, found = verify()
        rows.append({"seed": seed, "chain": kind, **{
            k: [v.status, v.code, v.match, list(v.dropped), round(v.repaired, 2)] for k, v in found.items()}})
    return rows


def test_the_benchmark_chains_get_the_pinned_verdicts(panda):
    from coa_hybrid.sim.env import Environment
    from coa_hybrid.tasks import make_task

    got, want = verdicts(Environment(make_task("CleanTrash", obstacles=True)), panda), json.loads(PINNED.read_text())
    assert len(want) >= 2 * LAYOUTS - 5 and {r["chain"] for r in want} == {"plain", "refined"}
    assert got == want


if __name__ == "__main__":
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.path.insert(0, str(ROOT))
    from coa_hybrid.sim.env import Environment
    from coa_hybrid.tasks import make_task
    from robots.pinocchio_panda import load_pinocchio_panda

    rows = verdicts(Environment(make_task("CleanTrash", obstacles=True)), load_pinocchio_panda())
    PINNED.write_text("[\n" + ",\n".join(json.dumps(r) for r in rows) + "\n]\n")
    print(f"{len(rows)} chains -> {PINNED}")
