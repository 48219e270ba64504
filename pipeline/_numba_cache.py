"""numba's cache folder, one per content of the files that hold compiled kernels.

Why: numba keys a cached kernel on its own file only. A kernel that calls a kernel of another
file (``calibration.camera._project_nb`` from the refinements' kernels, ``refine_kernels``'
from ``tip_kernels``, ...) keeps the old callee's machine code after that file changes, and
silently computes with it (numba's documented limitation, numba/numba#1833). So the cache
lives in ``~/.cache/cathtrack/numba/<hash>`` (``$XDG_CACHE_HOME`` if set), the hash taken over
every file of ``pipeline`` and ``calibration`` that holds a kernel: any change to one of them
starts a fresh cache (one compile, ~30-60 s), and a tree checked out again finds its own.

A ``NUMBA_CACHE_DIR`` set by the user is kept. This must run before numba is imported (it
reads the variable once): both packages' ``__init__`` call :func:`configure`.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
import time
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]
_PACKAGES = ("pipeline", "calibration")
_KEEP_S = 14 * 86400  # other trees' caches untouched for two weeks are removed


def kernel_sources_hash() -> str:
    """16 hex digits over the path and content of every ``.py`` file that holds a kernel."""
    h = hashlib.blake2b(digest_size=8)
    for pkg in _PACKAGES:
        for path in sorted((_ROOT / pkg).rglob("*.py")):
            data = path.read_bytes()
            if b"njit" in data:
                h.update(path.relative_to(_ROOT).as_posix().encode())
                h.update(data)
    return h.hexdigest()


def configure() -> str | None:
    """Set ``NUMBA_CACHE_DIR`` (unless set, or numba already imported); returns the folder."""
    if "NUMBA_CACHE_DIR" in os.environ:
        return os.environ["NUMBA_CACHE_DIR"]
    if "numba" in sys.modules:  # too late: numba has read its configuration
        return None
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "cathtrack" / "numba"
    folder = base / kernel_sources_hash()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        os.utime(folder)  # in use: kept by the others' clean-up
    except OSError:
        return None  # no writable cache home: numba's default (beside the sources)
    os.environ["NUMBA_CACHE_DIR"] = str(folder)
    _remove_stale(base, folder)
    return str(folder)


def _remove_stale(base: Path, keep: Path) -> None:
    now = time.time()
    for other in base.iterdir():
        try:
            if other != keep and other.is_dir() and now - other.stat().st_mtime > _KEEP_S:
                shutil.rmtree(other, ignore_errors=True)
        except OSError:
            pass
