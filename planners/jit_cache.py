"""numba's on-disk cache, kept honest across modules.

numba keys a cached function on its own source file only, yet compiled code that calls another
module's compiled functions embeds them: after a change to `planners/batch.py`, `planners/rrt.py`'s
cached search would still run the former checks. `drop_stale(__file__, [dependencies])`, called
by such a module at import, keeps a hash of its dependencies' sources beside its cache files and
removes those files when the hash differs (numba compiles them again on first use).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numba


def cache_dirs(module_file: str | Path) -> list[Path]:
    """Where numba keeps a module's cache: its `__pycache__`, or under NUMBA_CACHE_DIR."""
    src = Path(module_file).resolve()
    dirs = [src.parent / "__pycache__"]
    if numba.config.CACHE_DIR:
        dirs.append(Path(numba.config.CACHE_DIR) / os.path.splitdrive(str(src.parent))[1].lstrip(os.sep))
    return dirs


def drop_stale(module_file: str | Path, dependencies: list[str | Path]) -> bool:
    """Remove the module's numba cache files when its dependencies' sources changed since they
    were written (or no hash was kept); True when files were removed."""
    src = Path(module_file)
    digest = hashlib.sha256(b"".join(Path(d).read_bytes() for d in dependencies)).hexdigest()
    removed = False
    for d in cache_dirs(src):
        stamp = d / f"{src.stem}.deps"
        if not d.is_dir() or (stamp.is_file() and stamp.read_text() == digest):
            continue
        for f in list(d.glob(f"{src.stem}.*.nbi")) + list(d.glob(f"{src.stem}.*.nbc")):
            f.unlink(missing_ok=True)
            removed = True
        try:
            stamp.write_text(digest)
        except OSError:  # a read-only cache: numba does not write there either
            pass
    return removed
