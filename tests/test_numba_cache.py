"""numba's cache folder keyed by the kernels' sources (pipeline/_numba_cache.py): a change to
any file holding a kernel gives a fresh folder (numba alone would keep a cross-file callee's
old machine code), a change elsewhere does not."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from pipeline import _numba_cache

ROOT = Path(__file__).resolve().parents[1]


def _tree(tmp_path: Path) -> Path:
    for pkg in _numba_cache._PACKAGES:
        (tmp_path / pkg).mkdir()
    (tmp_path / "pipeline" / "kern.py").write_text("@njit(cache=True)\ndef f(x):\n    return x\n")
    (tmp_path / "calibration" / "cam.py").write_text("@njit\ndef g(x):\n    return 2 * x\n")
    (tmp_path / "pipeline" / "plain.py").write_text("def h():\n    return 1\n")
    return tmp_path


def test_the_hash_follows_every_kernel_file_and_nothing_else(tmp_path, monkeypatch):
    monkeypatch.setattr(_numba_cache, "_ROOT", _tree(tmp_path))
    first = _numba_cache.kernel_sources_hash()
    (tmp_path / "pipeline" / "plain.py").write_text("def h():\n    return 2\n")
    assert _numba_cache.kernel_sources_hash() == first
    # the callee's file (another package) changes: the callers' cache must not be reused
    (tmp_path / "calibration" / "cam.py").write_text("@njit\ndef g(x):\n    return 3 * x\n")
    second = _numba_cache.kernel_sources_hash()
    assert second != first
    (tmp_path / "pipeline" / "kern.py").write_text("@njit(cache=True)\ndef f(x):\n    return -x\n")
    assert _numba_cache.kernel_sources_hash() not in (first, second)


def _numba_cache_dir(env: dict) -> str:
    code = "import calibration, numba.core.config as c; print(c.CACHE_DIR)"
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True, check=True
    )
    return out.stdout.strip()


def test_numba_reads_the_folder_whichever_package_comes_first(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["XDG_CACHE_HOME"] = str(tmp_path)
    want = tmp_path / "cathtrack" / "numba" / _numba_cache.kernel_sources_hash()
    assert _numba_cache_dir(env) == str(want) and want.is_dir()
    # a folder the user chose is kept
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "mine")
    assert _numba_cache_dir(env) == str(tmp_path / "mine")
