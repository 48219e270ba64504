"""Pairing the cameras' images by time: one image per camera within a tolerance, or dropped.

Each camera's images arrive in time order (a camera, a file), the cameras interleaved in any
order. :class:`Pairer` keeps the images not yet paired per camera; whenever every camera has
one, it compares the oldest of each (the heads):

* all heads within ``tolerance_ns`` of each other: they are one acquisition, emitted as a
  :class:`Pair` stamped with the earliest head's time (latency is measured from the first
  image of the pair);
* otherwise the oldest head cannot pair with anything: every other camera's images are later
  than it by more than the tolerance (times increase), so it is dropped and counted as
  unpaired for its camera, and the heads are compared again.

A camera that stops delivering would make the others' images wait for ever: at most
``max_pending`` images wait per camera, the oldest beyond that are dropped as unpaired.
``key="device"`` pairs by the cameras' own clocks (``device_t_ns``: hardware trigger with
synchronised camera clocks), ``"host"`` by the host's arrival times (free-running cameras).
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from pipeline.live.sources import CameraImage


@dataclass(frozen=True)
class Pair:
    """One image per camera; ``t_ns`` the earliest host time, ``spread_ns`` max - min of the key."""

    t_ns: int
    images: Mapping[str, np.ndarray]
    t_by_camera_ns: Mapping[str, int]
    spread_ns: int
    device_t_ns: Mapping[str, int | None] = field(default_factory=dict)


class Pairer:
    """Pairs :class:`CameraImage` streams of ``cameras`` (see the module docstring)."""

    def __init__(
        self,
        cameras: Iterable[str],
        tolerance_ns: int,
        *,
        key: str = "host",
        max_pending: int = 8,
    ) -> None:
        self.cameras = list(cameras)
        if len(self.cameras) < 1 or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"pairing needs distinct camera names, got {self.cameras}")
        if tolerance_ns < 0:
            raise ValueError(f"pairing tolerance must be >= 0 ns, got {tolerance_ns}")
        if key not in ("host", "device"):
            raise ValueError(f"pairing key must be 'host' or 'device', got {key!r}")
        if max_pending < 1:
            raise ValueError(f"max_pending must be >= 1, got {max_pending}")
        self.tolerance_ns = int(tolerance_ns)
        self.key = key
        self.max_pending = int(max_pending)
        self._pending: dict[str, deque[CameraImage]] = {c: deque() for c in self.cameras}
        self._last_key: dict[str, int] = {}
        self.unpaired: Counter = Counter()  # camera -> images dropped without a partner
        self.pairs = 0

    def _key(self, im: CameraImage) -> int:
        if self.key == "device":
            if im.device_t_ns is None:
                raise ValueError(f"camera {im.camera!r}: no device time stamp to pair by")
            return int(im.device_t_ns)
        return int(im.t_ns)

    def push(self, im: CameraImage) -> list[Pair]:
        """Add one image; returns the pairs it completes (none or one, more after a backlog)."""
        if im.camera not in self._pending:
            raise ValueError(f"image from camera {im.camera!r}, pairing expects {self.cameras}")
        k = self._key(im)
        last = self._last_key.get(im.camera)
        if last is not None and k < last:
            raise ValueError(f"camera {im.camera!r}: time stamp {k} ns goes back from {last} ns")
        self._last_key[im.camera] = k
        q = self._pending[im.camera]
        q.append(im)
        while len(q) > self.max_pending:
            q.popleft()
            self.unpaired[im.camera] += 1
        return self._match()

    def _match(self) -> list[Pair]:
        out = []
        while all(self._pending[c] for c in self.cameras):
            heads = {c: self._pending[c][0] for c in self.cameras}
            keys = {c: self._key(h) for c, h in heads.items()}
            lo = min(keys.values())
            if max(keys.values()) - lo <= self.tolerance_ns:
                for c in self.cameras:
                    self._pending[c].popleft()
                out.append(
                    Pair(
                        t_ns=min(h.t_ns for h in heads.values()),
                        images={c: h.image for c, h in heads.items()},
                        t_by_camera_ns={c: int(h.t_ns) for c, h in heads.items()},
                        spread_ns=max(keys.values()) - lo,
                        device_t_ns={c: h.device_t_ns for c, h in heads.items()},
                    )
                )
                self.pairs += 1
                continue
            oldest = min(self.cameras, key=lambda c: keys[c])
            self._pending[oldest].popleft()
            self.unpaired[oldest] += 1
        return out

    def flush(self) -> int:
        """End of the streams: what is still waiting is unpaired; returns how many."""
        n = 0
        for c, q in self._pending.items():
            self.unpaired[c] += len(q)
            n += len(q)
            q.clear()
        return n

    @property
    def unpaired_total(self) -> int:
        return int(sum(self.unpaired.values()))


__all__ = ["Pair", "Pairer"]
