"""What every recording format provides: the reader Protocol and the format's registry entry."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from calibration import Rig
from pipeline.types import Catheter, Frame


@runtime_checkable
class RecordingReader(Protocol):
    """A recording opened for reading. Frames are read lazily, in order."""

    name: str
    rig: Rig | None  # None for formats that deliver clouds, not images
    catheter: Catheter
    T_world_base: np.ndarray  # (4, 4)
    frame_rate_hz: float
    cameras: list[str]
    meta: dict  # recording.yaml (or its equivalent) as read

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[Frame]: ...


@dataclass(frozen=True)
class RecordingFormat:
    """One format as :mod:`pipeline.recording.registry` lists it."""

    name: str
    can_open: Callable[[Path], bool]
    open: Callable[..., RecordingReader]
    description: str = ""
    # Why ``path`` is not of this format although it looks like it (e.g. a run's MCAP given as
    # a recording): a sharper error than "no format can read it". None: no opinion.
    why_not: Callable[[Path], str | None] | None = None
    # Whether the format reads ``path`` given these reader options although ``can_open`` says
    # no (an MCAP another tool wrote, opened with its image topics). None: never.
    accepts: Callable[[Path, Mapping], bool] | None = None


@dataclass(frozen=True, eq=False)
class RecordingSource:
    """A recording path with the options its reader needs, passed as one value.

    ``open_recording(RecordingSource(path, {"image_topics": {...}, "rig": "rig.yaml"}))`` is
    ``open_recording(path, image_topics=..., rig=...)``. It is path-like (``os.fspath`` gives
    the path), so code that takes a recording path (``run_recording``, the run's fingerprint)
    takes it too and hands it on to ``open_recording`` unchanged.
    """

    path: Path
    options: Mapping[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))
        object.__setattr__(self, "options", dict(self.options))

    def __fspath__(self) -> str:
        return os.fspath(self.path)

    def __str__(self) -> str:
        return str(self.path)
