"""sutm stages: pure functions from typed inputs to typed outputs (no I/O).

Compiled kernels are cached by numba on disk. numba keys a cached kernel on its own source
file only, so a kernel that inlines a model from another file would survive an edit of that
model. To rule that out, the cache lives in a directory named by a hash of the source files
whose compiled functions or constants other files' kernels use (models/, trajectory.py, geometry.py,
scratch.py, rng.py, planner/, scan/faces.py, scan/certify.py, risk.py: numba freezes a global's value
into the kernel), set here before any kernel is defined: editing one of them starts a fresh cache;
numba itself invalidates a kernel when its own file changes. Override with SUTM_CACHE_DIR.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path


def _configure_numba_cache() -> None:
    here = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    shared = sorted(here.glob("models/*.py")) + sorted(here.glob("planner/*.py")) + [
        here / "trajectory.py", here / "geometry.py", here / "scratch.py", here / "rng.py",
        here / "scan" / "faces.py", here / "scan" / "certify.py", here / "risk.py"]
    for path in shared:
        digest.update(str(path.relative_to(here)).encode())
        digest.update(path.read_bytes())
    root = os.environ.get("SUTM_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "sutm", "numba")
    cache_dir = os.path.join(root, digest.hexdigest()[:16])
    import numba

    if not os.environ.get("NUMBA_CACHE_DIR"):
        numba.config.CACHE_DIR = cache_dir


_configure_numba_cache()
