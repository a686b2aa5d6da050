"""A run directory owned by one process at a time, and completed by `--resume`.

`run` and `ablate` claim their `--out` before anything is written: the claim is a lock file
created exclusively (`.lock`: the owner's pid, host and command), so a second writer gets a
one-line error naming the owner instead of mixing episodes into the same folder. The lock of a
process that died (a SIGKILL, a power cut) is recognised on the same host and taken over. The
directory's `run.json` records the command's settings; `--resume` completes a directory (the
missing episodes only) when the settings are the same, and refuses where they differ or where
there is nothing to resume.
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import sys
from pathlib import Path
from typing import Any

from coa_hybrid.errors import UserInputError
from coa_hybrid.report import clean, write_json

LOCK = ".lock"
MANIFEST = "run.json"


def settings_json(cfg: Any, skip: tuple[str, ...] = ("out", "quiet", "resume", "workers", "backend", "address")) -> dict[str, Any]:
    """A config dataclass's settings as JSON (paths as text, nested dataclasses as dicts), without
    the fields that do not change what a run computes."""

    def value(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {k: value(x) for k, x in dataclasses.asdict(v).items()}
        if isinstance(v, Path):
            return str(v)
        if isinstance(v, (list, tuple)):
            return [value(x) for x in v]
        if isinstance(v, dict):
            return {str(k): value(x) for k, x in v.items()}
        return v

    return {f.name: value(getattr(cfg, f.name)) for f in dataclasses.fields(cfg) if f.name not in skip}


def _alive(owner: dict[str, Any]) -> bool:
    """Whether the process that holds a lock may still be running (a lock from another host is
    assumed held)."""
    if owner.get("host") != socket.gethostname():
        return True
    try:
        os.kill(int(owner["pid"]), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError, KeyError, TypeError):
        return True
    return True


class RunDirectory:
    """`with RunDirectory(path, settings, resume=...) as rd:` owns `path` until the block ends.

    settings: what the command computes (`settings_json`), compared on `--resume`; kind: the
    word the messages use ("run", "ablation")."""

    def __init__(self, path: Path, settings: dict[str, Any], *, resume: bool = False, kind: str = "run"):
        self.path, self.settings, self.resume, self.kind = Path(path), clean(settings), resume, kind
        self._created = self._locked = self._wrote_manifest = False

    # ---- claiming ----------------------------------------------------------------------------
    def __enter__(self) -> "RunDirectory":
        try:
            self._make()
            self._lock()
            self._check_contents()
        except BaseException:
            self._release()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self._release()

    def _make(self) -> None:
        p = self.path
        try:
            exists = p.exists()
            if exists and not p.is_dir():
                raise UserInputError(f"--out {p} is a file, not a directory; choose a directory")
            if self.resume and not exists:
                raise UserInputError(f"--resume: there is no {self.kind} to resume at {p}")
            p.mkdir(parents=True, exist_ok=True)
            self._created = not exists
            probe = p / f"{LOCK}.probe.{os.getpid()}"
            probe.write_text("")
            probe.unlink()
        except OSError as exc:
            raise UserInputError(f"cannot write the {self.kind} directory --out {str(p)[:120]}: "
                                 f"{exc.strerror or exc}") from None

    def _lock(self) -> None:
        lock = self.path / LOCK
        me = {"pid": os.getpid(), "host": socket.gethostname(), "command": " ".join(sys.argv)[:500]}
        for _ in range(2):
            try:
                fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    owner = json.loads(lock.read_text() or "{}")
                except (OSError, ValueError):
                    owner = {}
                if not owner or _alive(owner):
                    raise UserInputError(
                        f"{self.path} is being written by process {owner.get('pid', '?')} on "
                        f"{owner.get('host', '?')} ({owner.get('command', 'unknown command')}); wait for it to "
                        "finish or choose another --out") from None
                lock.unlink(missing_ok=True)  # its owner is gone: take the directory over
                continue
            with os.fdopen(fd, "w") as f:
                json.dump(me, f)
            self._locked = True
            return
        raise UserInputError(f"{self.path} is being claimed by another process; choose another --out")

    def _check_contents(self) -> None:
        p, manifest = self.path, self.path / MANIFEST
        if manifest.exists():
            if not self.resume:
                raise UserInputError(f"output directory {p} already holds a {self.kind}; add --resume to complete "
                                     "it, or choose another --out")
            try:
                old = json.loads(manifest.read_text())["settings"]
            except (OSError, ValueError, KeyError, TypeError):
                raise UserInputError(f"--resume: {manifest} is not readable; choose another --out") from None
            differ = sorted(k for k in set(old) | set(self.settings) if old.get(k) != self.settings.get(k))
            if differ:
                k = differ[0]
                raise UserInputError(f"--resume: {p} was run with other settings ({', '.join(differ)}; {k}: "
                                     f"{old.get(k)!r} there, {self.settings.get(k)!r} now); repeat its command")
            return
        held = [q.name for q in p.iterdir() if q.name != LOCK]
        if held:
            raise UserInputError(f"output directory {p} already holds files ({', '.join(sorted(held)[:3])}); "
                                 "choose another --out")
        if self.resume:
            raise UserInputError(f"--resume: there is no {self.kind} to resume at {p}")
        write_json(manifest, {"kind": self.kind, "settings": self.settings})
        self._wrote_manifest = True

    def _release(self) -> None:
        """Unlock; a claim that wrote nothing but its manifest (a start that failed) leaves the
        directory as it found it."""
        p = self.path
        if self._wrote_manifest and p.is_dir() and {q.name for q in p.iterdir()} <= {MANIFEST, LOCK}:
            (p / MANIFEST).unlink(missing_ok=True)
        if self._locked:
            (p / LOCK).unlink(missing_ok=True)
            self._locked = False
        if self._created and p.is_dir() and not any(p.iterdir()):
            p.rmdir()

    # ---- what is there -----------------------------------------------------------------------
    def finished(self, seeds: list[int], sub: str = "") -> dict[int, dict[str, Any]]:
        """The episode reports already written under `sub`, by index into `seeds` (checked to be
        that seed's)."""
        folder = self.path / sub
        done = {}
        for i, seed in enumerate(seeds):
            f = folder / f"episode_{i:04d}.json"
            if not f.exists():
                continue
            try:
                rep = json.loads(f.read_text())
                ok = rep["run"]["seed"] == seed
            except (OSError, ValueError, KeyError, TypeError):
                ok = False
            if not ok:
                raise UserInputError(f"--resume: {f} is not the report of seed {seed}; choose another --out")
            done[i] = rep
        return done
