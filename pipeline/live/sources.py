"""Live image sources behind one small Protocol, and their registry.

A :class:`Source` is iterated once by the session's acquisition thread through
``source.read(stop)``. It yields either :class:`CameraImage` (one camera's image with its
acquisition time: cameras, video files; ``paired = False``, the session pairs them by time,
``pipeline/live/pairing.py``) or ready :class:`pipeline.types.Frame` pairs (a replayed
recording, which also carries its field; ``paired = True``).

Times: ``t_ns`` is the host clock (``time.time_ns()``, CLOCK_REALTIME, ns) when the image
reached this process (Aravis: the buffer's system time stamp, taken when its last packet
arrived), the same clock as the tip stream's ``t_published_ns``, so that their difference is
the latency. ``device_t_ns`` is the camera's own time stamp (GigE Vision: the camera clock,
common to cameras on one hardware trigger after a PTP sync), used for pairing when asked.

Registered sources (``SOURCES``):

* ``aravis``: GigE Vision / GenICam cameras through Aravis 0.8 (Debian ``gir1.2-aravis-0.8``,
  PyGObject from the ``live`` extra). ``inputs`` maps a camera name to an Aravis device id
  (``arv-tool-0.8`` lists them, e.g. ``Teledyne DALSA-Nano-S1234`` or the fake camera's
  ``Aravis-Fake-GV01``), optionally with a region ``DEVICE@x,y,w,h``; one device named for
  two cameras is opened once and its every buffer is split into the cameras' regions (a
  side-by-side stereo head, and the test's single fake camera).
* ``opencv``: ``cv2.VideoCapture`` devices (an integer index: USB/UVC) or video files; all
  cameras are grabbed first, then decoded, so that their grabs lie close in time.
* ``replay``: a recording (any format ``pipeline.recording.open_recording`` reads) played at
  its own rate, ``speed`` times faster, or at a fixed ``rate_hz``, ``loop`` times, stamped
  with the host clock when each frame is released.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from pipeline.types import Frame


@dataclass(frozen=True)
class CameraImage:
    """One camera's image: ``t_ns`` host clock (ns), ``device_t_ns`` the camera's clock or None."""

    camera: str
    t_ns: int
    image: np.ndarray
    device_t_ns: int | None = None
    frame_id: int | None = None


@runtime_checkable
class Source(Protocol):
    """A live source. ``read(stop)`` yields until exhausted or ``stop`` is set; ``close()`` frees
    the devices (idempotent)."""

    cameras: list[str]
    paired: bool  # True: yields Frame (already paired); False: CameraImage

    def read(self, stop: threading.Event) -> Iterator[CameraImage | Frame]: ...

    def close(self) -> None: ...


# ----------------------------------------------------------------------------------- replay
class ReplaySource:
    """A recording played like a camera pair: each frame is released when it is due and stamped
    with the host clock at release; its field comes along (``Frame.field_world_T``).

    ``speed`` scales the recording's own times; ``rate_hz`` replaces them with a fixed rate
    (benchmarks: 30 / 60 frames/s). ``preload`` decodes every frame first (a camera delivers
    raw buffers; PNG decoding, ~37 ms a 1936x1216 pair, would otherwise bound the rate).
    ``loop`` plays the recording that many times; ``max_frames`` stops after that many;
    ``bounce`` (with ``preload``) plays every second pass backwards, so that a loop is one
    continuous motion, as a camera sees it: a jump from the last frame to the first would
    lose the tracked catheter at every pass (benchmarks/live.py). Frames are renumbered
    0, 1, ... in release order; the recording's own number is kept in
    ``extra["source_frame"]``.
    """

    paired = True

    def __init__(
        self,
        path: str | Path,
        *,
        speed: float = 1.0,
        rate_hz: float | None = None,
        loop: int = 1,
        max_frames: int | None = None,
        preload: bool = False,
        bounce: bool = False,
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        from pipeline.recording import open_recording

        if not speed > 0:
            raise ValueError(f"replay speed must be > 0, got {speed}")
        if rate_hz is not None and not rate_hz > 0:
            raise ValueError(f"replay rate_hz must be > 0, got {rate_hz}")
        if loop < 1:
            raise ValueError(f"replay loop must be >= 1, got {loop}")
        if max_frames is not None and max_frames < 1:
            raise ValueError(f"replay max_frames must be >= 1, got {max_frames}")
        if bounce and not preload:
            raise ValueError("replay bounce needs preload (the frames played backwards)")
        self.path = Path(path)
        self.rec = open_recording(self.path, on_bad_frame="drop")
        if self.rec.rig is None:
            raise ValueError(f"{self.path}: the recording has no images (a cloud recording)")
        self.cameras = list(self.rec.cameras)
        self.speed, self.rate_hz, self.loop = float(speed), rate_hz, int(loop)
        self.max_frames = max_frames
        self.bounce = bool(bounce)
        self.clock = clock
        self._frames: list[Frame] | None = None
        if preload:
            n = len(self.rec) if max_frames is None else min(len(self.rec), max_frames)
            self._frames = []
            for k, fr in enumerate(self.rec):
                if k >= n:
                    break
                self._frames.append(fr)

    @property
    def preloaded(self) -> list[Frame]:
        """The decoded frames (``preload=True``), in recording order; [] otherwise."""
        return list(self._frames or [])

    def _iter_recording(self, backwards: bool = False) -> Iterator[Frame]:
        if self._frames is None:
            return iter(self.rec)
        return reversed(self._frames) if backwards else iter(self._frames)

    def read(self, stop: threading.Event) -> Iterator[Frame]:
        released = 0
        wall0 = time.monotonic()
        offset_s = 0.0  # recording time of the passes before this one
        for n_pass in range(self.loop):
            backwards = self.bounce and n_pass % 2 == 1
            t_first = t_last = None
            for fr in self._iter_recording(backwards):
                if stop.is_set() or (self.max_frames is not None and released >= self.max_frames):
                    return
                t_first = fr.t_ns if t_first is None else t_first
                t_last = fr.t_ns
                if self.rate_hz is not None:
                    due = wall0 + released / self.rate_hz
                else:  # a backward pass' times count from its first (the recording's last)
                    due = wall0 + (offset_s + abs(fr.t_ns - t_first) / 1e9) / self.speed
                delay = due - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    return
                if fr.status != "ok":
                    released += 1
                    continue
                extra = {**dict(fr.extra), "source_frame": float(fr.index)}
                yield replace(fr, index=released, t_ns=int(self.clock()), extra=extra, truth=None)
                released += 1
            if t_first is None:
                return
            # the next pass starts one frame period after this one's last frame
            period_s = 1.0 / float(self.rec.frame_rate_hz)
            offset_s += abs(t_last - t_first) / 1e9 + period_s

    def close(self) -> None:
        self._frames = None


# ----------------------------------------------------------------------------------- threads
class _ThreadedSource:
    """Per-device reader threads feeding one bounded queue, read by ``read(stop)``."""

    paired = False
    cameras: list[str]

    def __init__(self, max_queued: int = 64) -> None:
        self._queue: queue.Queue = queue.Queue(maxsize=max_queued)
        self._threads: list[threading.Thread] = []
        self._errors: list[BaseException] = []
        self.overflow = 0  # images lost because nobody read them in time (counted, not queued)

    def _put(self, item: CameraImage) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.overflow += 1

    def _start(self, target, *args) -> None:
        def run():
            try:
                target(*args)
            except BaseException as e:  # surfaced by read()
                self._errors.append(e)

        t = threading.Thread(target=run, daemon=True, name=f"cathtrack-live-{target.__name__}")
        t.start()
        self._threads.append(t)

    def _alive(self) -> bool:
        return any(t.is_alive() for t in self._threads)

    def read(self, stop: threading.Event) -> Iterator[CameraImage]:
        # the device threads stop on their own event: the caller's ``stop`` means "interrupted"
        inner = threading.Event()
        self._begin(inner)
        try:
            while not stop.is_set():
                try:
                    yield self._queue.get(timeout=0.05)
                except queue.Empty:
                    if self._errors:
                        raise self._errors[0] from None
                    if not self._alive():
                        while not self._queue.empty():
                            yield self._queue.get_nowait()
                        return
        finally:
            inner.set()
            for t in self._threads:
                t.join(timeout=5.0)
            self._threads = []

    def _begin(self, stop: threading.Event) -> None:  # pragma: no cover - abstract
        raise NotImplementedError


# ----------------------------------------------------------------------------------- opencv
def _as_grey(image: np.ndarray, grey: bool) -> np.ndarray:
    if grey and image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return image


class OpenCVSource(_ThreadedSource):
    """``cv2.VideoCapture`` devices (int index) or files, one camera name each.

    One thread grabs every camera, then decodes (``retrieve``) each: grabbing is fast, so the
    images of one round lie close in time (OpenCV's advice for several cameras). A file ends
    the source at its end (``loop`` files replay from the start); ``realtime`` paces files at
    their own frame rate. ``grey`` converts colour images to 8-bit grey (the chain's input).
    """

    def __init__(
        self,
        inputs: Mapping[str, int | str],
        *,
        grey: bool = True,
        realtime: bool = False,
        max_frames: int | None = None,
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        super().__init__()
        if not inputs:
            raise ValueError("opencv source: no inputs (give CAMERA=INDEX or CAMERA=FILE)")
        self.cameras = list(inputs)
        self.grey, self.realtime, self.max_frames, self.clock = grey, realtime, max_frames, clock
        self._caps: dict[str, cv2.VideoCapture] = {}
        for cam, spec in inputs.items():
            target = int(spec) if isinstance(spec, int) or str(spec).isdigit() else str(spec)
            if isinstance(target, str) and not Path(target).exists():
                raise ValueError(f"opencv source, camera {cam!r}: no such video file {target}")
            cap = cv2.VideoCapture(target)
            if not cap.isOpened():
                self.close()
                raise ValueError(f"opencv source, camera {cam!r}: cannot open {spec!r}")
            self._caps[cam] = cap

    def _begin(self, stop: threading.Event) -> None:
        self._start(self._grab_loop, stop)

    def _grab_loop(self, stop: threading.Event) -> None:
        fps = self._caps[self.cameras[0]].get(cv2.CAP_PROP_FPS) or 0.0
        period = 1.0 / fps if self.realtime and fps > 0 else 0.0
        n = 0
        wall0 = time.monotonic()
        while not stop.is_set() and (self.max_frames is None or n < self.max_frames):
            if period and stop.wait(max(0.0, wall0 + n * period - time.monotonic())):
                return
            stamps = {}
            for cam, cap in self._caps.items():
                if not cap.grab():
                    return  # end of a file, or a device gone
                stamps[cam] = int(self.clock())
            for cam, cap in self._caps.items():
                ok, img = cap.retrieve()
                if not ok:
                    return
                self._put(CameraImage(cam, stamps[cam], _as_grey(img, self.grey), frame_id=n))
            n += 1

    def close(self) -> None:
        for cap in self._caps.values():
            cap.release()
        self._caps = {}


# ----------------------------------------------------------------------------------- aravis
def _aravis():
    """The Aravis 0.8 GObject bindings, or a ValueError saying what to install."""
    try:
        import gi

        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis
    except (ImportError, ValueError) as e:
        raise ValueError(
            "the aravis source needs Aravis 0.8 and PyGObject: apt-get install "
            "gir1.2-aravis-0.8 libaravis-0.8-0, and pip install 'cathtrack[live]' "
            f"(PyGObject<3.51) ({e})"
        ) from None
    return Aravis


def parse_device_spec(spec: str) -> tuple[str, tuple[int, int, int, int] | None]:
    """``DEVICE`` or ``DEVICE@x,y,w,h`` (a region of the device's image, px)."""
    device, at, region = str(spec).rpartition("@") if "@" in str(spec) else (str(spec), "", "")
    if not at:
        return device, None
    try:
        x, y, w, h = (int(v) for v in region.split(","))
    except ValueError:
        raise ValueError(f"aravis input {spec!r}: the region must be x,y,w,h in pixels") from None
    if w <= 0 or h <= 0 or x < 0 or y < 0:
        raise ValueError(f"aravis input {spec!r}: region {x},{y},{w},{h} is empty or negative")
    return device, (x, y, w, h)


class AravisSource(_ThreadedSource):
    """GigE Vision / GenICam cameras through Aravis: one stream and thread per device.

    ``inputs`` maps camera names to ``DEVICE[@x,y,w,h]``; a device named by several cameras is
    opened once and each of its buffers yields one image per camera (its region, or all).
    ``frame_rate_hz``, ``width``/``height`` and ``pixel_format`` (``Mono8``, ``Mono16``) are
    set on every device when given. ``t_ns`` is the buffer's system time stamp (host clock),
    ``device_t_ns`` its camera time stamp. Incomplete buffers are counted (``bad_buffers``),
    not yielded.
    """

    def __init__(
        self,
        inputs: Mapping[str, str],
        *,
        frame_rate_hz: float | None = None,
        width: int | None = None,
        height: int | None = None,
        pixel_format: str | None = None,
        n_buffers: int = 8,
        max_frames: int | None = None,
    ) -> None:
        super().__init__()
        if not inputs:
            raise ValueError("aravis source: no inputs (give CAMERA=DEVICE_ID)")
        arv = _aravis()
        self.cameras = list(inputs)
        self.max_frames = max_frames
        self.bad_buffers = 0
        self._by_device: dict[str, list[tuple[str, tuple | None]]] = {}
        for cam, spec in inputs.items():
            device, region = parse_device_spec(spec)
            self._by_device.setdefault(device, []).append((cam, region))
        arv.update_device_list()
        known = [arv.get_device_id(i) for i in range(arv.get_n_devices())]
        missing = [d for d in self._by_device if d not in known]
        if missing:
            raise ValueError(f"aravis source: no device {missing}; found {known or 'none'}")
        self._devices: dict[str, tuple] = {}
        for device in self._by_device:
            try:
                cam = arv.Camera.new(device)
                if width is not None or height is not None:
                    x, y, w, h = cam.get_region()
                    cam.set_region(x, y, width or w, height or h)
                if pixel_format is not None:
                    cam.set_pixel_format_from_string(pixel_format)
                if frame_rate_hz is not None:
                    cam.set_frame_rate(float(frame_rate_hz))
                stream = cam.create_stream(None, None)
                size = cam.get_payload()
                for _ in range(n_buffers):
                    stream.push_buffer(arv.Buffer.new_allocate(size))
            except Exception as e:  # GLib.GError: say which device
                self.close()
                raise ValueError(f"aravis source, device {device!r}: {e}") from None
            self._devices[device] = (cam, stream)
        self._arv = arv

    def _begin(self, stop: threading.Event) -> None:
        for device in self._devices:
            self._start(self._stream_loop, device, stop)

    def _image(self, buf) -> np.ndarray:
        arv = self._arv
        w, h = buf.get_image_width(), buf.get_image_height()
        fmt = buf.get_image_pixel_format()
        data = buf.get_data()
        if fmt == arv.PIXEL_FORMAT_MONO_8:
            return np.frombuffer(data, np.uint8, count=w * h).reshape(h, w).copy()
        if fmt in (arv.PIXEL_FORMAT_MONO_16, arv.PIXEL_FORMAT_MONO_12, arv.PIXEL_FORMAT_MONO_10):
            return np.frombuffer(data, "<u2", count=w * h).reshape(h, w).astype(np.uint16)
        raise ValueError(f"aravis source: pixel format 0x{fmt:08x} not supported (Mono8/10/12/16)")

    def _stream_loop(self, device: str, stop: threading.Event) -> None:
        arv = self._arv
        cam, stream = self._devices[device]
        cam.start_acquisition()
        n = 0
        try:
            while not stop.is_set() and (self.max_frames is None or n < self.max_frames):
                buf = stream.timeout_pop_buffer(100_000)  # us: wake up for stop
                if buf is None:
                    continue
                try:
                    if buf.get_status() != arv.BufferStatus.SUCCESS:
                        self.bad_buffers += 1
                        continue
                    image = self._image(buf)
                    t_ns, dev_t = int(buf.get_system_timestamp()), int(buf.get_timestamp())
                    fid = int(buf.get_frame_id())
                finally:
                    stream.push_buffer(buf)
                for name, region in self._by_device[device]:
                    img = image
                    if region is not None:
                        x, y, w, h = region
                        if y + h > image.shape[0] or x + w > image.shape[1]:
                            raise ValueError(
                                f"aravis camera {name!r}: region {region} outside the "
                                f"{image.shape[1]}x{image.shape[0]} image of {device!r}"
                            )
                        img = image[y : y + h, x : x + w].copy()
                    self._put(CameraImage(name, t_ns, img, device_t_ns=dev_t, frame_id=fid))
                n += 1
        finally:
            cam.stop_acquisition()

    def close(self) -> None:
        self._devices = {}  # GObject references dropped: Aravis closes the streams


# ----------------------------------------------------------------------------------- registry
SOURCES: dict[str, Callable[..., Source]] = {
    "aravis": AravisSource,
    "opencv": OpenCVSource,
    "replay": ReplaySource,
}


def open_source(kind: str, *args, **options) -> Source:
    """A source by registered name: ``open_source("replay", path, speed=4)``,
    ``open_source("opencv", {"top": 0, "side": 1})``, ``open_source("aravis", {...})``."""
    if kind not in SOURCES:
        raise ValueError(f"unknown live source {kind!r}; known: {sorted(SOURCES)}")
    return SOURCES[kind](*args, **options)


__all__ = [
    "SOURCES",
    "AravisSource",
    "CameraImage",
    "OpenCVSource",
    "ReplaySource",
    "Source",
    "open_source",
    "parse_device_spec",
]
