"""The registry: a fixed tuple of formats, each format module importable on its own."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.recording import FORMATS, get_format, open_recording
from pipeline.recording.base import RecordingFormat

PKG = Path(__file__).resolve().parents[2] / "pipeline" / "recording"

MODULES = ["base", "catheter_yaml", "folder_reader", "folder_writer", "bigmag_csv", "mcap_input"]


def test_formats_are_a_fixed_tuple_in_order():
    assert isinstance(FORMATS, tuple)
    assert all(isinstance(f, RecordingFormat) for f in FORMATS)
    assert [f.name for f in FORMATS][:3] == ["folder", "bigmag-csv", "mcap"]
    assert get_format("folder") is FORMATS[0]
    with pytest.raises(ValueError, match="unknown recording format 'nope'; known"):
        get_format("nope")


@pytest.mark.parametrize("module", MODULES)
def test_each_format_module_imports_first(module):
    subprocess.run([sys.executable, "-c", f"import pipeline.recording.{module}"], check=True)


def test_registry_has_no_deferred_import_or_global_flag():
    # The formats import only base.py; the registry imports them at the top, once.
    tree = ast.parse((PKG / "registry.py").read_text())
    for node in ast.walk(tree):
        assert not isinstance(node, ast.Global), "registry keeps a global flag"
        if isinstance(node, ast.FunctionDef):
            inner = [n for n in ast.walk(node) if isinstance(n, (ast.Import, ast.ImportFrom))]
            assert not inner, f"registry.{node.name} imports inside the function"
    for module in MODULES:
        tree = ast.parse((PKG / f"{module}.py").read_text())
        top = [n for n in tree.body if isinstance(n, ast.ImportFrom)]
        assert not [
            n.module
            for n in top
            if n.module in ("pipeline.recording.registry", "pipeline.recording")
        ], module


def test_unknown_path_names_the_formats(tmp_path):
    p = tmp_path / "x.txt"
    p.write_text("hello")
    with pytest.raises(ValueError, match="no registered recording format can read it; known"):
        open_recording(p)
