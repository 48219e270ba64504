"""Atomic file writing, shared by the pipeline and the calibration workflow.

A run folder, a recording, a rig file or a report is either the old file or the new one,
never half of each: the text goes to a temporary file in the same folder, then replaces the
target with one rename (atomic on POSIX within a file system).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def _umask() -> int:
    # /proc first: os.umask() can only be read by setting it, which races with other threads.
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def default_mode(directory: bool = False) -> int:
    """The mode ``open()`` / ``mkdir()`` would give under the umask. ``mkstemp``/``mkdtemp``
    make 0600/0700, which would hide run folders and recordings from a lab's other users."""
    return (0o777 if directory else 0o666) & ~_umask()


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write a file atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            os.fchmod(f.fileno(), default_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write a UTF-8 text file atomically (see :func:`atomic_write_bytes`)."""
    atomic_write_bytes(path, text.encode())


__all__ = ["atomic_write_bytes", "atomic_write_text", "default_mode"]
