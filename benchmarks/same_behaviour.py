"""Record what the system does on fixed seeds, and compare two such records byte for byte.

    python benchmarks/same_behaviour.py record OUT [--seeds 0,1,2] [--time-limit S]
    python benchmarks/same_behaviour.py compare A B

`record` runs, through the command line only (so the record does not depend on the code's
layout): `run` in planner, learned and verified mode (CleanTrash with the pot) on each seed,
`collect` of planner demos and of DAgger demos, and a short `train` on those demos. `compare`
checks that the episode reports are identical byte for byte apart from `run.git_sha` (and the
folder of the checkout in the checkpoint's path), that the datasets hold
identical arrays and attributes (apart from the git sha, the command and the wall-clock fields),
and that the checkpoints' weights are identical. Exit 0 when all match.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

MODES = ("planner", "learned", "verified")
#: dataset attributes that name when, where and with which commit a file was written
VOLATILE_ATTRS = {"git_sha", "command", "created", "fingerprint", "wall_time_s", "updated"}


def _cli(*args: str) -> None:
    cmd = [sys.executable, "-m", "coa_hybrid.cli", *args]
    print("+", " ".join(args), flush=True)
    subprocess.run(cmd, check=True, env={**os.environ, "MUJOCO_GL": "egl"})


def record(out: Path, seeds: list[int], time_limit: float | None) -> None:
    out.mkdir(parents=True, exist_ok=False)
    limit = [] if time_limit is None else ["--time-limit", str(time_limit)]
    for mode in MODES:
        for seed in seeds:
            _cli("run", "--task", "CleanTrash", "--obstacles", "--mode", mode, "--seed", str(seed), "--quiet",
                 "--out", str(out / f"{mode}_{seed}"), *limit)
    _cli("collect", "--task", "CleanTrash", "--obstacles", "--episodes", "2", "--seed", str(seeds[0]),
         "--quiet", "--out", str(out / "planner.h5"))
    _cli("collect", "--task", "CleanTrash", "--obstacles", "--episodes", "1", "--seed", str(seeds[0]),
         "--handover-max", "3", "--dagger", "checkpoints/coa_cleantrash", "--quiet", "--out", str(out / "dagger.h5"))
    _cli("train", "--data", str(out / "planner.h5"), "--out", str(out / "ck"), "--steps", "3", "--batch-size", "2",
         "--quiet")


def _report(path: Path) -> bytes:
    """The report's bytes without what names the checkout: its git sha and the folder it lies in."""
    text = re.sub(r'"git_sha": "[^"]*"', '"git_sha": ""', path.read_text())
    return re.sub(r"from \S*/(checkpoints/)", r"from \1", text).encode()


def _h5_digest(path: Path) -> dict[str, str]:
    """name -> sha256 of every dataset's bytes and every group's attributes (volatile ones aside)."""
    import h5py
    import numpy as np

    out: dict[str, str] = {}

    def attrs(name: str, obj) -> None:
        items = []
        for k in sorted(obj.attrs):
            if k in VOLATILE_ATTRS:
                continue
            v = obj.attrs[k]
            if k == "report":
                d = json.loads(v)
                d["run"].pop("git_sha", None)
                v = json.dumps(d, sort_keys=True)
            items.append(f"{k}={np.asarray(v).tobytes() if isinstance(v, np.ndarray) else v!r}")
        out[f"{name}@attrs"] = hashlib.sha256("\n".join(items).encode()).hexdigest()

    def visit(name: str, obj) -> None:
        attrs(name, obj)
        if isinstance(obj, h5py.Dataset):
            data = obj[()]
            blob = data.tobytes() if data.dtype != object else repr(data.tolist()).encode()
            out[name] = hashlib.sha256(blob).hexdigest()

    with h5py.File(path, "r") as f:
        attrs("/", f)
        f.visititems(visit)
    return out


def compare(a: Path, b: Path) -> int:
    bad = []
    reports = sorted(p.relative_to(a) for p in a.glob("*/episode_*.json"))
    if not reports:
        bad.append(f"no episode reports under {a}")
    for rel in reports:
        if not (b / rel).exists():
            bad.append(f"{rel}: missing in {b}")
        elif _report(a / rel) != _report(b / rel):
            bad.append(f"{rel}: reports differ")
    for name in ("planner.h5", "dagger.h5"):
        da, db = _h5_digest(a / name), _h5_digest(b / name)
        diff = sorted(k for k in da.keys() | db.keys() if da.get(k) != db.get(k))
        if diff:
            bad.append(f"{name}: {len(diff)} entries differ, e.g. {diff[:3]}")
    wa, wb = ((p / "ck" / "model.safetensors").read_bytes() for p in (a, b))
    if wa != wb:
        bad.append("ck/model.safetensors: weights differ")
    for line in bad:
        print("DIFFERENT", line)
    print(f"{len(reports)} reports, 2 datasets, 1 checkpoint compared: "
          + ("identical" if not bad else f"{len(bad)} differences"))
    return 1 if bad else 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("out", type=Path)
    r.add_argument("--seeds", default="0,1,2")
    r.add_argument("--time-limit", type=float, default=None)
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    args = p.parse_args()
    if args.cmd == "record":
        record(args.out, [int(s) for s in args.seeds.split(",")], args.time_limit)
        return 0
    return compare(args.a, args.b)


if __name__ == "__main__":
    sys.exit(main())
