"""The recording formats that ship with cathtrack, as one fixed tuple, and ``open_recording``.

Each format module builds its :class:`~pipeline.recording.base.RecordingFormat` from
:mod:`pipeline.recording.base` alone, so this module imports them and none imports it back.
Order matters only for paths two formats could both read (none today).
"""

from __future__ import annotations

from pathlib import Path

from pipeline.recording import bigmag_csv, folder_reader, mcap_input
from pipeline.recording.base import RecordingFormat, RecordingReader

FORMATS: tuple[RecordingFormat, ...] = (folder_reader.FORMAT, bigmag_csv.FORMAT, mcap_input.FORMAT)


def format_names() -> list[str]:
    return [f.name for f in FORMATS]


def get_format(name: str) -> RecordingFormat:
    """The format called ``name``; ``ValueError`` naming the known ones otherwise."""
    for fmt in FORMATS:
        if fmt.name == name:
            return fmt
    raise ValueError(f"unknown recording format {name!r}; known: {sorted(format_names())}")


def open_recording(path, *, format: str | None = None, **options) -> RecordingReader:
    """Open a recording with the named format, or with the first one that can read it.

    ``options`` go to the format's reader (e.g. ``on_bad_frame="raise" | "drop"``).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"recording not found: {path}")
    if format is not None:
        return get_format(format).open(path, **options)
    for fmt in FORMATS:
        if fmt.can_open(path):
            return fmt.open(path, **options)
    for fmt in FORMATS:
        reason = fmt.why_not(path) if fmt.why_not is not None else None
        if reason:
            raise ValueError(f"{path}: no registered recording format can read it: {reason}")
    raise ValueError(
        f"{path}: no registered recording format can read it; known: {sorted(format_names())}"
    )
