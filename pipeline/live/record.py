"""The session's raw inputs as an MCAP recording that ``cathtrack run`` reads directly.

The file follows ``cathtrack-recording-mcap/1`` (``pipeline/recording/mcap_input.py``): the
metadata record ``cathtrack-recording``, the attachments ``recording.yaml`` (rig inline,
catheter, ``T_world_base``, frame rate), ``rig.yaml``, ``background_<camera>.png`` and, at
close, ``frames.csv``; per pair, at ``log_time`` = the pair's acquisition time (host clock),
``/<camera>/image`` as ``foxglove.RawImage`` (``mono8`` / ``mono16``, lossless: the images the
chain saw, bit for bit) and ``/field`` (``B_x, B_y, B_z`` in T, ``field_valid`` 1/0,
``field_age_ns``, the gradient force ``F_x, F_y, F_z`` when the sample has one). A pair without
a field sample is recorded with B = NaN and ``field_valid = 0`` (the chain tracks it all the
same; a re-run skips only the model-based estimators there). So
``cathtrack run SESSION/session.mcap --out DIR`` re-runs the session's frames.

Writing runs on its own thread, at a lower priority (``nice``, +10: the chain comes first),
behind a bounded queue (``max_queued`` pairs): a disk or a core that cannot keep up loses
recorded pairs (counted in ``dropped``), never tracking time. A live session runs that writer
in a child process (:class:`ProcessRecorder`): foxglove-sdk holds the GIL while it compresses. Raw
1936x1216 images are 4.7 MB a pair; chunks are LZ4-compressed by default (zstd is smaller and
slower, ``none`` the cheapest in CPU). The file is written as ``<name>.part`` and renamed when
closed, so a file named ``session.mcap`` is complete.
"""

from __future__ import annotations

import os
import queue
import threading
import time
from collections.abc import Mapping
from pathlib import Path

import cv2
import foxglove
import numpy as np
import yaml
from foxglove import channels as fch
from foxglove import messages as fm
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from pipeline.logger.mcap import McapLogger, camera_frame
from pipeline.recording.catheter_yaml import catheter_to_dict
from pipeline.recording.mcap_input import MCAP_FORMAT, METADATA_NAME, RECORDING_FORMAT
from pipeline.types import Catheter, Frame

COMPRESSIONS = {"lz4": MCAPCompression.Lz4, "zstd": MCAPCompression.Zstd, "none": None}
_ENCODINGS = {np.dtype(np.uint8): ("mono8", 1), np.dtype(np.uint16): ("mono16", 2)}
_STOP = object()


def _lower_priority(nice: int) -> None:
    """Lower the calling thread's scheduling priority by ``nice`` (Linux: a thread's nice value
    is its own). The recorder then takes the cores the chain leaves: with 2 cores and a 60 fps
    camera, lz4-compressing 4.7 MB a pair competes with the chain and delays the tip."""
    if nice <= 0 or not hasattr(os, "setpriority"):
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
    except OSError:  # not permitted here: the default priority
        pass


def _stamp(t_ns: int) -> fm.Timestamp:
    return fm.Timestamp(int(t_ns) // 1_000_000_000, int(t_ns) % 1_000_000_000)


class SessionRecorder:
    """Writes the session's frames to ``path`` (see the module docstring) from a thread.

    ``submit(frame)`` never blocks: when ``max_queued`` frames wait, the new one is dropped
    and counted. ``close()`` writes what is queued, then ``frames.csv``, and renames the file.
    """

    in_process = True  # its CPU is this process's (live_summary.json)

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        name: str,
        rig,
        cameras: list[str],
        catheter: Catheter,
        T_world_base: np.ndarray,
        frame_rate_hz: float,
        backgrounds: Mapping[str, np.ndarray | None] | None = None,
        compression: str = "lz4",
        max_queued: int = 8,
        meta: Mapping | None = None,
        nice: int = 10,
    ) -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"record compression must be one of {sorted(COMPRESSIONS)}")
        self.path = Path(path)
        self.cameras = list(cameras)
        self.rig = rig
        self._context = foxglove.Context()
        self._part = self.path.with_name(self.path.name + ".part")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # lz4 frames carry their own content checksum (xxhash32, verified by the readers):
        # the chunk CRC over the same bytes would cost ~0.7 ms an image more
        options = MCAPWriteOptions(
            compression=COMPRESSIONS[compression],
            profile="",
            compression_threads=0,
            calculate_chunk_crcs=compression != "lz4",
        )
        self._writer = foxglove.open_mcap(
            self._part, allow_overwrite=True, context=self._context, writer_options=options
        )
        # McapLogger without a file of its own writes the typed topics (calibration, /tf,
        # /field) into this context, hence into this file; the raw images go on channels of
        # the same context.
        self._log = McapLogger(None, None, context=self._context)
        self._image_ch = {
            c: fch.RawImageChannel(f"/{c}/image", context=self._context) for c in self.cameras
        }
        recording_yaml = {
            **dict(meta or {}),
            "format": RECORDING_FORMAT,
            "name": name,
            "source": "cathtrack live",
            "rig": rig.to_dict(),
            "catheter": catheter_to_dict(catheter),
            "T_world_base": np.asarray(T_world_base, dtype=np.float64).tolist(),
            "frame_rate_hz": float(frame_rate_hz),
            "cameras": self.cameras,
        }
        self._attachments: dict[str, bytes] = {
            "recording.yaml": yaml.safe_dump(recording_yaml, sort_keys=False).encode(),
            "rig.yaml": rig.dumps().encode(),
        }
        for cam, img in (backgrounds or {}).items():
            if img is None:
                continue
            ok, buf = cv2.imencode(".png", np.asarray(img))
            if not ok:
                raise ValueError(f"background of camera {cam!r} cannot be encoded as PNG")
            self._attachments[f"background_{cam}.png"] = buf.tobytes()
        self._times: list[str] = ["frame,t_ns"]
        self._queue: queue.Queue = queue.Queue(maxsize=max_queued)
        self.written = 0
        self.dropped = 0
        self.cpu_s = 0.0  # the writer thread's CPU (copies, serialisation, compression)
        self._nice = int(nice)
        self._started = False
        self._closed = False
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._loop, daemon=True, name="cathtrack-record")
        self._thread.start()

    def submit(self, frame: Frame, field_valid: bool, field_age_ns: int | None) -> bool:
        """Queue a frame for writing; False (and counted) when the queue is full."""
        if self._closed:
            return False
        try:
            self._queue.put_nowait((frame, field_valid, field_age_ns))
            return True
        except queue.Full:
            self.dropped += 1
            return False

    def _loop(self) -> None:
        _lower_priority(self._nice)
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            if self._error is not None:
                continue  # keep draining, so that submit() does not block; the error is raised
            c0 = time.thread_time()
            try:
                self._write(*item)
            except BaseException as e:
                self._error = e
            self.cpu_s += time.thread_time() - c0

    def _write(self, fr: Frame, field_valid: bool, field_age_ns: int | None) -> None:
        log = self._log
        if not self._started:
            self._writer.write_metadata(
                METADATA_NAME, {"format": MCAP_FORMAT, "name": self.path.stem}
            )
            self._attach(self._attachments, fr.t_ns)
            for cam in self.cameras:
                log.camera(fr.t_ns, cam, self.rig.cameras[cam])
            self._started = True
        for cam in self.cameras:
            img = np.ascontiguousarray(fr.images[cam])
            if img.ndim != 2 or img.dtype not in _ENCODINGS:
                raise ValueError(
                    f"camera {cam!r}: the recorder stores 8/16-bit grey images, "
                    f"got {img.dtype} {img.shape}"
                )
            enc, size = _ENCODINGS[img.dtype]
            msg = fm.RawImage(
                timestamp=_stamp(fr.t_ns),
                frame_id=camera_frame(cam),
                width=int(img.shape[1]),
                height=int(img.shape[0]),
                encoding=enc,
                step=int(img.shape[1]) * size,
                data=img.astype(img.dtype.newbyteorder("<"), copy=False).tobytes(),
            )
            self._image_ch[cam].log(msg, log_time=int(fr.t_ns))
        extra = {k: v for k, v in fr.extra.items()}
        extra["field_valid"] = 1.0 if field_valid else 0.0
        extra["field_age_ns"] = float("nan") if field_age_ns is None else float(field_age_ns)
        log.field(fr.t_ns, fr.field_world_T, index=fr.index, extra=extra)
        self._times.append(f"{int(fr.index)},{int(fr.t_ns)}")
        self.written += 1

    def _attach(self, files: Mapping[str, bytes], t_ns: int) -> None:
        for name, data in files.items():
            media = "text/csv" if name.endswith(".csv") else "application/octet-stream"
            if name.endswith((".yaml", ".yml")):
                media = "application/yaml"
            elif name.endswith(".png"):
                media = "image/png"
            self._writer.attach(
                log_time=int(t_ns), create_time=int(t_ns), name=name, media_type=media, data=data
            )

    def close(self) -> None:
        """Write what is queued, then ``frames.csv``; close and rename. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(_STOP)
        self._thread.join()
        try:
            if self._started:
                csv = ("\n".join(self._times) + "\n").encode()
                self._attach({"frames.csv": csv}, self._log.last_t_ns or 0)
        finally:
            self._writer.close()
            self._log.close()
            for ch in self._image_ch.values():
                ch.close()
            if self._started:
                os.replace(self._part, self.path)
            else:  # no frame: no recording (a reader would refuse an empty one)
                self._part.unlink(missing_ok=True)
        if self._error is not None:
            raise self._error


class ProcessRecorder:
    """:class:`SessionRecorder` in a child process, with the same interface.

    Why: foxglove-sdk's ``log`` holds the GIL while it serialises and compresses a message
    (pyo3, no ``allow_threads``): an lz4 pair is ~3-7 ms of CPU under the GIL, so a recorder
    thread stalled the chain that often, and at its lower priority it could be preempted while
    holding it. In a child the recorder has its own interpreter (and the second core); this
    process writes the raw image buffers to a pipe from a feeder thread (``os.write`` releases
    the GIL; no pickling of the images). ``submit`` never blocks: at ``max_queued`` pairs
    waiting for the pipe the new one is dropped and counted. The child is a plain interpreter
    (``python -c``, not multiprocessing's spawn, which re-runs the caller's main script), in its
    own session with SIGINT / SIGTERM ignored (the session closes it); if this process dies,
    its pipe ends and the child closes the file, so that ``session.mcap`` stays readable.
    """

    in_process = False  # its CPU is the child's, not this process's (live_summary.json)

    def __init__(self, path: str | os.PathLike, *, max_queued: int = 8, **kwargs) -> None:
        import subprocess
        import sys
        from multiprocessing.connection import Connection

        self.path = Path(path)
        self.written = 0
        self.dropped = 0
        self.cpu_s = 0.0
        self._closed = False
        self._error: BaseException | None = None
        to_child, from_parent = os.pipe()[::-1]
        to_parent, from_child = os.pipe()[::-1]
        code = (
            "import signal; signal.signal(signal.SIGINT, signal.SIG_IGN); "
            "signal.signal(signal.SIGTERM, signal.SIG_IGN); "
            f"from pipeline.live.record import _record_child; _record_child({from_parent}, "
            f"{to_parent})"
        )
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", code],
                pass_fds=(from_parent, to_parent),
                start_new_session=True,
            )
        finally:
            os.close(from_parent)
            os.close(to_parent)
        self._tx = Connection(to_child, readable=False)
        self._rx = Connection(from_child, writable=False)
        self._tx.send((str(self.path), kwargs))
        kind, payload = self._reply(timeout=120.0)
        if kind != "ready":
            self._tx.close()
            self._proc.wait(10.0)
            raise payload
        self._items: queue.Queue = queue.Queue(maxsize=max_queued)
        self._feeder = threading.Thread(target=self._feed, daemon=True, name="cathtrack-record-tx")
        self._feeder.start()

    def _reply(self, timeout: float):
        """The child's next message: ("ready", None), ("done", counts) or ("error", exc)."""
        deadline = time.monotonic() + timeout
        while not self._rx.poll(0.5):
            if self._proc.poll() is not None:
                code = self._proc.returncode
                return "error", RuntimeError(f"the recorder process ended (exit code {code})")
            if time.monotonic() > deadline:
                return "error", RuntimeError("the recorder process does not answer")
        try:
            return self._rx.recv()
        except EOFError:
            return "error", RuntimeError("the recorder process ended without its counts")

    def submit(self, frame: Frame, field_valid: bool, field_age_ns: int | None) -> bool:
        """Queue a frame for the child; False (and counted) when ``max_queued`` are waiting."""
        if self._closed or self._error is not None:
            return False
        try:
            self._items.put_nowait((frame, field_valid, field_age_ns))
            return True
        except queue.Full:
            self.dropped += 1
            return False

    def _feed(self) -> None:
        """The feeder thread: a small pickled header, then each image's buffer as it is."""
        while True:
            item = self._items.get()
            if item is None:
                return
            fr, valid, age = item
            try:
                images = {c: np.ascontiguousarray(im) for c, im in fr.images.items()}
                head = {c: (im.dtype.str, im.shape) for c, im in images.items()}
                field_T = np.asarray(fr.field_world_T, dtype=np.float64)
                self._tx.send((int(fr.index), int(fr.t_ns), dict(fr.extra), field_T, valid, age, head))  # fmt: skip
                for im in images.values():
                    self._tx.send_bytes(memoryview(im).cast("B"))
            except OSError as e:  # the child is gone: its error comes with close()
                self._error = e
                return

    def close(self) -> None:
        """Let the child write what it holds, then ``frames.csv``; close and rename. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._items.put(None)
        self._feeder.join(60.0)
        try:
            if self._error is None:
                self._tx.send(None)
        except OSError as e:
            self._error = e
        kind, payload = self._reply(timeout=300.0)
        self._tx.close()
        self._rx.close()
        try:
            self._proc.wait(30.0)
        except Exception:
            self._proc.kill()
        if kind == "error":
            raise payload
        if self._error is not None:
            raise RuntimeError(f"the recorder process' pipe failed: {self._error}")
        self.written = payload["written"]
        self.dropped += payload["dropped"]
        self.cpu_s = payload["cpu_s"]


def _record_child(read_fd: int, write_fd: int) -> None:
    """The recorder process: a SessionRecorder fed from the pipe until None or the pipe ends
    (the parent died: the file is closed all the same); its counts or its error sent back."""
    import resource
    from multiprocessing.connection import Connection

    rx, tx = Connection(read_fd, writable=False), Connection(write_fd, readable=False)
    path, kwargs = rx.recv()
    # the whole child at the writer's lower priority (it shares no GIL with the chain, so
    # unlike a thread it cannot hold up the chain when preempted): on a busy machine the
    # recording loses pairs (counted), the tracking does not
    try:
        os.nice(max(0, int(kwargs.get("nice", 10))))
    except OSError:
        pass
    try:
        rec = SessionRecorder(path, **kwargs)
    except BaseException as e:
        tx.send(("error", e))
        return
    r0 = resource.getrusage(resource.RUSAGE_SELF)  # the CPU from here on: not the imports
    tx.send(("ready", None))
    error: BaseException | None = None
    try:
        while True:
            try:
                item = rx.recv()
            except EOFError:
                break  # the parent is gone: close the file, readable
            if item is None:
                break
            index, t_ns, extra, field_T, valid, age, head = item
            images = {}
            for cam, (dtype, shape) in head.items():
                images[cam] = np.frombuffer(rx.recv_bytes(), dtype=np.dtype(dtype)).reshape(shape)
            fr = Frame(index=index, t_ns=t_ns, images=images, field_world_T=field_T, extra=extra)
            # blocking: the parent's queue is the bounded one (it drops), this one only hands
            # the pair to the writer thread
            rec._queue.put((fr, valid, age))
    except BaseException as e:
        error = e
    finally:
        try:
            rec.close()
        except BaseException as e:
            error = error or e
    if error is not None:
        tx.send(("error", error))
        return
    r = resource.getrusage(resource.RUSAGE_SELF)
    cpu_s = r.ru_utime + r.ru_stime - r0.ru_utime - r0.ru_stime
    counts = {"written": rec.written, "dropped": rec.dropped, "cpu_s": cpu_s}
    try:
        tx.send(("done", counts))
    except OSError:
        pass


__all__ = ["COMPRESSIONS", "ProcessRecorder", "SessionRecorder"]
