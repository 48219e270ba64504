"""The steering field in: samples over UDP or ZeroMQ, matched to each image pair by time.

Message format (one sample per UDP datagram or ZeroMQ message; a multipart ZeroMQ message's
last part is the sample, so a topic frame may precede it). Either JSON (UTF-8)::

    {"t_ns": 1797461227565790000, "B_world_T": [0.0, 0.012, -0.003], "F_world_N": [0, 0, 1e-3]}

or a fixed little-endian struct: ``<q3d`` (32 bytes: t_ns int64, Bx, By, Bz float64) or
``<q6d`` (56 bytes: t_ns, Bx, By, Bz, Fx, Fy, Fz). ``B`` is the commanded field at the magnet
in tesla, ``F`` the optional gradient force on the magnet in newton, both in the world frame
of the rig file. ``t_ns`` is the host clock (CLOCK_REALTIME, ns since the epoch) at which the
field was set; a sender without a synchronised clock sends ``t_ns = 0`` and the sample is
stamped with its arrival time. A malformed message is counted (``bad``) and ignored.

Matching (:meth:`FieldBuffer.match`): the latest sample at or before the pair's acquisition
time, if it is at most ``max_age_ns`` old; otherwise no field (NaN: the frame is tracked by
vision only, and the session records NaN with ``field_valid = 0``).

Endpoints: ``udp://HOST:PORT`` binds a UDP socket, ``zmq://HOST:PORT`` binds a SUB socket
(senders connect a PUB to it), ``zmq+connect://HOST:PORT`` connects a SUB to a controller's
PUB; ``none`` means vision only. Use 127.0.0.1 unless another address is meant.
"""

from __future__ import annotations

import json
import math
import socket
import struct
import threading
import time
from bisect import bisect_right
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

STRUCT_B = struct.Struct("<q3d")
STRUCT_BF = struct.Struct("<q6d")


@dataclass(frozen=True)
class FieldSample:
    """A field sample: ``t_ns`` host clock, ``B_world_T`` (3,), ``F_world_N`` (3,) or None."""

    t_ns: int
    B_world_T: np.ndarray
    F_world_N: np.ndarray | None = None


def _vector(value, what: str) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"field message: {what} must be 3 finite numbers, got {value!r}")
    return v


def decode_field_message(data: bytes, arrival_ns: int | None = None) -> FieldSample:
    """One message (JSON or the ``<q3d`` / ``<q6d`` struct) as a sample; ValueError if malformed."""
    data = bytes(data)
    if len(data) in (STRUCT_B.size, STRUCT_BF.size) and not data.lstrip().startswith(b"{"):
        vals = (STRUCT_B if len(data) == STRUCT_B.size else STRUCT_BF).unpack(data)
        t_ns, rest = int(vals[0]), vals[1:]
        B = _vector(rest[:3], "B")
        F = _vector(rest[3:], "F") if len(rest) == 6 else None
    else:
        try:
            msg = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise ValueError(
                f"field message of {len(data)} bytes is neither JSON nor a <q3d/<q6d struct"
            ) from None
        if not isinstance(msg, dict) or "B_world_T" not in msg:
            raise ValueError("field message: JSON must be an object with B_world_T (and t_ns)")
        try:
            t_ns = int(msg.get("t_ns", 0))
        except (TypeError, ValueError):
            raise ValueError(f"field message: t_ns {msg.get('t_ns')!r} is not an integer") from None
        B = _vector(msg["B_world_T"], "B_world_T")
        F = None if msg.get("F_world_N") is None else _vector(msg["F_world_N"], "F_world_N")
    if t_ns < 0:
        raise ValueError(f"field message: t_ns {t_ns} is negative")
    if t_ns == 0:
        t_ns = int(time.time_ns() if arrival_ns is None else arrival_ns)
    return FieldSample(t_ns, B, F)


def encode_field_message(sample: FieldSample, fmt: str = "json") -> bytes:
    """The message a sender writes (``fmt`` "json" or "struct"); the inverse of the decoder."""
    B = [float(v) for v in sample.B_world_T]
    F = None if sample.F_world_N is None else [float(v) for v in sample.F_world_N]
    if fmt == "struct":
        if F is None:
            return STRUCT_B.pack(int(sample.t_ns), *B)
        return STRUCT_BF.pack(int(sample.t_ns), *B, *F)
    if fmt != "json":
        raise ValueError(f"field message format must be 'json' or 'struct', got {fmt!r}")
    msg = {"t_ns": int(sample.t_ns), "B_world_T": B}
    if F is not None:
        msg["F_world_N"] = F
    return json.dumps(msg).encode()


class FieldBuffer:
    """The latest field samples (at most ``maxlen``), thread-safe, matched by time."""

    def __init__(self, maxlen: int = 4096) -> None:
        self._samples: deque[FieldSample] = deque(maxlen=maxlen)
        self._lock = threading.Lock()
        self.received = 0
        self.out_of_order = 0

    def add(self, sample: FieldSample) -> None:
        with self._lock:
            if self._samples and sample.t_ns < self._samples[-1].t_ns:
                self.out_of_order += 1  # a late datagram: keep the buffer sorted, ignore it
                return
            self._samples.append(sample)
            self.received += 1

    def match(self, t_ns: int, max_age_ns: int) -> FieldSample | None:
        """The latest sample with ``t <= t_ns`` and ``t_ns - t <= max_age_ns``, else None."""
        with self._lock:
            if not self._samples:
                return None
            times = [s.t_ns for s in self._samples]
            i = bisect_right(times, int(t_ns)) - 1
            if i < 0:
                return None
            s = self._samples[i]
        return s if int(t_ns) - s.t_ns <= max_age_ns else None


def parse_endpoint(url: str) -> tuple[str, str, int]:
    """``udp://HOST:PORT``, ``zmq://HOST:PORT`` or ``zmq+connect://HOST:PORT`` -> (kind, host, port)."""
    kind, sep, rest = str(url).partition("://")
    host, colon, port = rest.rpartition(":")
    if not sep or kind not in ("udp", "zmq", "zmq+connect") or not colon or not host:
        raise ValueError(
            f"field input {url!r}: expected udp://HOST:PORT, zmq://HOST:PORT, "
            "zmq+connect://HOST:PORT or none"
        )
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"field input {url!r}: port {port!r} is not a number") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"field input {url!r}: port {p} out of range")
    return kind, host, p


class FieldReceiver:
    """A thread receiving samples into a :class:`FieldBuffer` from one endpoint.

    ``port`` 0 binds an ephemeral port (tests); ``endpoint`` then names the real one.
    """

    def __init__(self, url: str, buffer: FieldBuffer | None = None) -> None:
        self.kind, self.host, port = parse_endpoint(url)
        self.buffer = buffer or FieldBuffer()
        self.bad = 0
        self.last_error = ""
        self._stop = threading.Event()
        self._zmq_ctx = None
        if self.kind == "udp":
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._sock.bind((self.host, port))
            self._sock.settimeout(0.05)
            self.port = self._sock.getsockname()[1]
            self._recv: Callable[[], bytes | None] = self._recv_udp
            self.endpoint = f"udp://{self.host}:{self.port}"
        else:
            import zmq

            self._zmq_ctx = zmq.Context()
            self._sock = self._zmq_ctx.socket(zmq.SUB)
            self._sock.setsockopt(zmq.SUBSCRIBE, b"")
            self._sock.setsockopt(zmq.LINGER, 0)
            addr = f"tcp://{self.host}:{port if port else '*'}"
            if self.kind == "zmq":
                self._sock.bind(addr)
                self.endpoint = self._sock.getsockopt_string(zmq.LAST_ENDPOINT)
            else:
                self._sock.connect(addr)
                self.endpoint = addr
            self.port = int(self.endpoint.rsplit(":", 1)[1])
            self._poller = zmq.Poller()
            self._poller.register(self._sock, zmq.POLLIN)
            self._recv = self._recv_zmq
        self._thread = threading.Thread(target=self._loop, daemon=True, name="cathtrack-field")
        self._thread.start()

    def _recv_udp(self) -> bytes | None:
        try:
            return self._sock.recv(65536)
        except TimeoutError:
            return None

    def _recv_zmq(self) -> bytes | None:
        if not self._poller.poll(50):
            return None
        return self._sock.recv_multipart()[-1]

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._recv()
            except OSError:
                if self._stop.is_set():
                    return
                raise
            if data is None:
                continue
            try:
                self.buffer.add(decode_field_message(data))
            except ValueError as e:
                self.bad += 1
                self.last_error = str(e)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._sock.close()
        if self._zmq_ctx is not None:
            self._zmq_ctx.term()


def open_field_input(url: str | None) -> FieldReceiver | None:
    """A receiver for ``url``, or None for ``none`` / None (vision only)."""
    if url is None or str(url).lower() == "none":
        return None
    return FieldReceiver(url)


def nan_field() -> np.ndarray:
    return np.full(3, math.nan)


__all__ = [
    "STRUCT_B",
    "STRUCT_BF",
    "FieldBuffer",
    "FieldReceiver",
    "FieldSample",
    "decode_field_message",
    "encode_field_message",
    "open_field_input",
    "parse_endpoint",
]
