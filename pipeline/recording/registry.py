"""The recording formats that ship with cathtrack, as one fixed tuple, and ``open_recording``.

Each format module builds its :class:`~pipeline.recording.base.RecordingFormat` from
:mod:`pipeline.recording.base` alone, so this module imports them and none imports it back.
Order matters only for paths two formats could both read (none today).
"""

from __future__ import annotations

import os
from pathlib import Path

from pipeline.recording import bigmag_csv, folder_reader, mcap_input
from pipeline.recording.base import RecordingFormat, RecordingReader, RecordingSource

FORMATS: tuple[RecordingFormat, ...] = (folder_reader.FORMAT, bigmag_csv.FORMAT, mcap_input.FORMAT)


def format_names() -> list[str]:
    return [f.name for f in FORMATS]


def get_format(name: str) -> RecordingFormat:
    """The format called ``name``; ``ValueError`` naming the known ones otherwise."""
    for fmt in FORMATS:
        if fmt.name == name:
            return fmt
    raise ValueError(f"unknown recording format {name!r}; known: {sorted(format_names())}")


def _open(fmt: RecordingFormat, path: Path, options: dict) -> RecordingReader:
    try:
        return fmt.open(path, **options)
    except TypeError as e:  # an option this format's reader does not take
        if "unexpected keyword argument" not in str(e):
            raise
        name = str(e).rsplit("argument", 1)[-1].strip(" '")
        raise ValueError(
            f"{path}: the {fmt.name} recording format takes no option {name!r} "
            "(the image/field topic, rig and catheter options are for MCAP files)"
        ) from None


def open_recording(path, *, format: str | None = None, **options) -> RecordingReader:
    """Open a recording with the named format, or with the first one that can read it.

    ``path`` is a path, a :class:`RecordingSource` (a path with reader options; ``options``
    given here add to and override its own) or an already opened reader (returned as it is).
    ``options`` go to the format's reader (e.g. ``on_bad_frame="raise" | "drop"``; for an MCAP
    another tool wrote ``image_topics``, ``field_topic``, ``rig``, ``catheter``).
    """
    if not isinstance(path, (str, os.PathLike)) and isinstance(path, RecordingReader):
        return path
    if isinstance(path, RecordingSource):
        options = {**path.options, **options}
        path = path.path
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"recording not found: {path}")
    if format is not None:
        return _open(get_format(format), path, options)
    for fmt in FORMATS:
        if fmt.can_open(path) or (fmt.accepts is not None and fmt.accepts(path, options)):
            return _open(fmt, path, options)
    for fmt in FORMATS:
        reason = fmt.why_not(path) if fmt.why_not is not None else None
        if reason:
            raise ValueError(f"{path}: no registered recording format can read it: {reason}")
    raise ValueError(
        f"{path}: no registered recording format can read it; known: {sorted(format_names())}"
    )
