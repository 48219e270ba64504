"""What every recording format provides: the reader Protocol and the format's registry entry."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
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
