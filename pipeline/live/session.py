"""The live loop: acquisition -> bounded queue -> vision chain -> tip out, with its accounting.

Threads: the *acquisition* thread reads the source (``pipeline/live/sources.py``), pairs the
cameras' images (``pairing.py``), matches the field (``field_input.py``), hands every pair to
the recorder (``record.py``, its own bounded queue) and puts it on the *processing queue*;
the *main* thread takes pairs off that queue, runs the vision chain
(``pipeline.vision.VisionChain.process``), publishes the tip (``publish.py``) and then updates
the Foxglove view.

Bounded under load: the processing queue holds at most ``queue_size`` pairs (default 2).
When a new pair arrives at a full queue, the oldest waiting pair is dropped and counted
(``dropped_behind``): the tracker always works on the newest acquisitions, and its latency
cannot grow without bound. Latency is ``t_published_ns - t_acquired_ns`` of every published
message (host clock, CLOCK_REALTIME), and the session ends with its p50 / p99 / max, the
drop counts and the rest in ``live_summary.json`` (atomic) and on the console.

Ctrl-C (SIGINT) and SIGTERM stop the session cleanly: the handlers raise in the main thread,
the ``finally`` stops acquisition, writes what the recorder holds and closes
``session.mcap`` (renamed from ``.part`` only when complete), then writes the summary.
"""

from __future__ import annotations

import csv
import gc
import json
import os
import signal
import threading
import time
from array import array
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from pipeline.config import Config
from pipeline.io import atomic_write_text, default_mode
from pipeline.live.field_input import FieldReceiver, nan_field
from pipeline.live.memory import keep_freed_memory
from pipeline.live.pairing import Pair, Pairer
from pipeline.live.publish import LiveView, TipPublisher, tip_message
from pipeline.live.record import COMPRESSIONS, ProcessRecorder, SessionRecorder
from pipeline.live.sources import Source
from pipeline.logger import NullLogger
from pipeline.segmentation import BackgroundModel
from pipeline.types import Catheter, Frame
from pipeline.uncertainty import NuisancePool
from pipeline.vision import pooled_tip_covariance

SUMMARY_NAME = "live_summary.json"
TIPS_NAME = "live_tips.csv"
RECORDING_NAME = "session.mcap"
TIPS_COLUMNS = ("frame", "t_acquired_ns", "t_published_ns", "status", "reason", "tip_x_m",
                "tip_y_m", "tip_z_m")  # fmt: skip


class LiveConfig(BaseModel):
    """Settings of a live session (``cathtrack live`` options)."""

    model_config = ConfigDict(extra="forbid")

    queue_size: int = Field(2, ge=1, description="pairs waiting for the chain; oldest dropped")
    pair_tolerance_ms: float = Field(
        5.0, ge=0, description="max spread of one pair's time stamps (ms)"
    )
    pair_key: str = Field("host", pattern="^(host|device)$", description="host or device clock")
    max_pending: int = Field(8, ge=1, description="images waiting for a partner, per camera")
    field_max_age_ms: float = Field(
        50.0, ge=0, description="oldest field sample matched to a pair (ms); else vision only"
    )
    tip_endpoint: str = Field("tcp://127.0.0.1:5555", description="ZeroMQ PUB of the tip stream")
    ws_host: str = Field("127.0.0.1", description="Foxglove WebSocket address")
    ws_port: int | None = Field(8765, ge=0, description="Foxglove WebSocket port; None: no view")
    ws_image_every: int = Field(5, ge=1, description="images to the view every n-th pair")
    record: bool = Field(True, description="write the raw inputs to session.mcap")
    record_compression: str = Field("lz4", description=f"one of {sorted(COMPRESSIONS)}")
    record_queue: int = Field(8, ge=1, description="pairs waiting for the recorder; new dropped")
    record_process: bool = Field(
        True,
        description="write session.mcap from a child process (foxglove holds the GIL while it "
        "compresses: a recorder thread stalled the chain ~3-7 ms a pair)",
    )
    keep_freed_memory: bool = Field(
        True,
        description="glibc: keep freed memory for reuse (fresh pages cost faults; live/memory.py)",
    )


@dataclass(frozen=True)
class SessionSetup:
    """What the chain and the recording need besides the images: rig, catheter, base pose,
    catheter-free background images by camera, nominal frame rate (Hz), session name."""

    rig: object
    cameras: list[str]
    catheter: Catheter
    T_world_base: np.ndarray
    backgrounds: Mapping[str, np.ndarray | None]
    frame_rate_hz: float
    name: str = "live"


class DropOldestQueue:
    """A FIFO of at most ``maxsize`` items: ``put`` on a full queue drops the oldest (counted)."""

    def __init__(self, maxsize: int) -> None:
        if maxsize < 1:
            raise ValueError(f"queue size must be >= 1, got {maxsize}")
        self.maxsize = int(maxsize)
        self._items: deque = deque()
        self._cond = threading.Condition()
        self._closed = False
        self.dropped = 0
        self.dropped_items: deque = deque(maxlen=1024)  # the last dropped items' keys (tests)
        self.high_water = 0

    def put(self, item, key=None) -> bool:
        """Append; returns False when an older item had to make room."""
        with self._cond:
            if self._closed:
                raise RuntimeError("put on a closed queue")
            room = True
            while len(self._items) >= self.maxsize:
                old = self._items.popleft()
                self.dropped += 1
                self.dropped_items.append(old[0] if key is None else key(old))
                room = False
            self._items.append(item)
            self.high_water = max(self.high_water, len(self._items))
            self._cond.notify()
            return room

    def get(self, timeout: float | None = None):
        """The oldest item; ``QueueClosed`` once closed and empty; ``TimeoutError`` on timeout."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._items or self._closed, timeout):
                raise TimeoutError
            if self._items:
                return self._items.popleft()
            raise QueueClosed

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


class QueueClosed(Exception):
    """The producer closed the queue and nothing is left."""


def percentiles_ms(values_ns) -> dict:
    """p50 / p99 / max / mean in ms of a list of ns (None when empty)."""
    if len(values_ns) == 0:
        return {"n": 0, "p50": None, "p99": None, "max": None, "mean": None}
    a = np.asarray(values_ns, dtype=np.float64) / 1e6
    return {
        "n": int(a.size),
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "mean": float(a.mean()),
    }


class TipsLog:
    """``live_tips.csv`` written as the session goes: a row per published tip into
    ``live_tips.csv.part``, flushed to the OS at least every ``flush_s``, synced and renamed to
    ``live_tips.csv`` by :meth:`close`. Why streamed: a killed session (SIGKILL, power loss)
    keeps the tips it published (the ``.part``, every complete line), and a long session holds
    no rows in memory."""

    def __init__(self, path: str | os.PathLike, flush_s: float = 0.5) -> None:
        self.path = Path(path)
        self.part = self.path.with_name(self.path.name + ".part")
        self._f = open(self.part, "w", newline="", encoding="utf-8")
        os.fchmod(self._f.fileno(), default_mode())
        self._w = csv.writer(self._f, lineterminator="\n")
        self._w.writerow(TIPS_COLUMNS)
        self._flush_s = float(flush_s)
        self._flushed = time.monotonic()
        self.rows = 0

    def write(self, m: Mapping) -> None:
        """One published message (pipeline/live/publish.py ``tip_message``, sent)."""
        tip = m["tip_world_m"] or ["", "", ""]
        self._w.writerow(
            [m["frame"], m["t_acquired_ns"], m["t_published_ns"], m["status"], m["reason"]]
            + [repr(float(v)) if v != "" else "" for v in tip]
        )
        self.rows += 1
        if time.monotonic() - self._flushed >= self._flush_s:
            self._f.flush()
            self._flushed = time.monotonic()

    def close(self) -> None:
        """Sync and rename to ``live_tips.csv`` (once; later calls do nothing)."""
        if self._f.closed:
            return
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        os.replace(self.part, self.path)


@dataclass
class _Counts:
    acquired: int = 0
    processed: int = 0
    tracked: int = 0
    field_matched: int = 0
    # per pair: flat arrays, not lists of objects (why: an hour at 60 fps is 216 000 pairs,
    # and every container the session keeps per pair is one more object each of Python's full
    # garbage collections walks, on the chain's thread)
    latencies_ns: array = field(default_factory=lambda: array("q"))
    chain_s: array = field(default_factory=lambda: array("d"))
    wait_ns: array = field(default_factory=lambda: array("q"))  # acquisition -> off the queue
    publish_ns: array = field(default_factory=lambda: array("q"))  # chain done -> message sent
    # CPU seconds (the thread's own, time.thread_time) per stage, summed over the session
    cpu_s: dict = field(default_factory=lambda: dict.fromkeys(CPU_STAGES, 0.0))


# Where a pair's CPU goes (live_summary.json "cpu_ms_per_pair"): on the acquisition thread the
# source's own work (decoding, copying a camera buffer), pairing and field matching, handing the
# pair to the recorder and the queue; on the main thread the chain (its camera threads
# included, VisionChain.camera_cpu_s), building and sending the
# tip message, the Foxglove view; the recorder's thread.
CPU_STAGES = ("source", "pairing_field", "queue", "chain", "publish", "view", "record")


class _Interrupted(BaseException):
    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _make_chain(config: Config, setup: SessionSetup):
    from pipeline.vision import VisionChain

    bg = BackgroundModel(dict(setup.backgrounds))
    return VisionChain.from_config(
        config, setup.rig, setup.catheter, setup.T_world_base, bg, cameras=setup.cameras
    )


def run_session(
    source: Source,
    setup: SessionSetup,
    config: Config,
    live: LiveConfig,
    out_dir: str | Path,
    *,
    field_input: FieldReceiver | None = None,
    max_frames: int | None = None,
    duration_s: float | None = None,
    warmup: Frame | None = None,
    chain=None,
    echo: Callable[[str], None] = print,
    on_ready: Callable[[dict], None] | None = None,
) -> dict:
    """Run a live session until the source ends, ``max_frames`` pairs were processed,
    ``duration_s`` passed, or SIGINT / SIGTERM; returns the summary (also written to
    ``out_dir/live_summary.json``). ``warmup``: a frame processed before acquisition starts
    (compiles the chain's kernels; not counted). ``on_ready(endpoints)`` is called once the
    sockets listen (tests)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if live.keep_freed_memory:
        keep_freed_memory()
    chain = chain or _make_chain(config, setup)
    if warmup is not None:
        chain.process(warmup, NullLogger())
    stop = threading.Event()
    queue_ = DropOldestQueue(live.queue_size)
    pairer = Pairer(
        setup.cameras,
        round(live.pair_tolerance_ms * 1e6),
        key=live.pair_key,
        max_pending=live.max_pending,
    )
    counts = _Counts()
    acq_error: list[BaseException] = []
    publisher = view = recorder = tips = None
    interrupted = None
    frozen = False
    old_handlers: dict[int, object] = {}
    wall0 = time.monotonic()

    signalled: list[int] = []

    def on_signal(signum, _frame):
        # A flag the loop checks between pairs (within 0.1 s): an exception raised here
        # inside a compiled kernel (numba) would come out as SystemError, not as the signal.
        if not signalled:
            signalled.append(signum)

    def frames_of(item) -> list[tuple[Frame, np.ndarray | None, int | None, bool]]:
        """(frame, field or None, field age, field valid) for one source item."""
        if isinstance(item, Frame):
            pairs = [(item.t_ns, dict(item.images), item)]
        else:
            pairs = [(p.t_ns, p.images, p) for p in pairer.push(item)]
        made = []
        for t_ns, images, src in pairs:
            n = counts.acquired
            counts.acquired += 1
            extra: dict = {}
            B = F = None
            age = None
            if field_input is not None:
                s = field_input.buffer.match(t_ns, round(live.field_max_age_ms * 1e6))
                if s is not None:
                    B, F, age = s.B_world_T, s.F_world_N, t_ns - s.t_ns
            elif isinstance(src, Frame):  # a replayed recording carries its own field
                B, age = np.asarray(src.field_world_T, dtype=np.float64), 0
                extra = dict(src.extra)
            if isinstance(src, Pair):
                extra["pair_spread_ns"] = float(src.spread_ns)
            valid = B is not None and bool(np.all(np.isfinite(B)))
            if F is not None:
                extra.update({"F_x": float(F[0]), "F_y": float(F[1]), "F_z": float(F[2])})
            if valid:
                counts.field_matched += 1
            # A pair without a field is tracked all the same (vision does not use it) and
            # recorded with NaN and field_valid = 0: a re-run skips only the model-based
            # estimators there; the tip message says field null.
            fr = Frame(
                index=n,
                t_ns=int(t_ns),
                images=images,
                field_world_T=B if valid else nan_field(),
                extra=extra,
            )
            made.append((fr, B if valid else None, age if valid else None, valid))
        return made

    def acquire() -> None:
        cpu = counts.cpu_s
        try:
            c0 = time.thread_time()
            for item in source.read(stop):
                # the generator's own work since the last item (its waits take no CPU)
                c1 = time.thread_time()
                made = frames_of(item)
                c2 = time.thread_time()
                for fr, B, age, valid in made:
                    if recorder is not None:
                        recorder.submit(fr, valid, age)
                    queue_.put((fr.index, fr, B, age), key=lambda x: x[0])
                c3 = time.thread_time()
                cpu["source"] += c1 - c0
                cpu["pairing_field"] += c2 - c1
                cpu["queue"] += c3 - c2
                c0 = c3
                if stop.is_set():
                    break
            pairer.flush()
        except BaseException as e:
            acq_error.append(e)
        finally:
            queue_.close()

    acq = threading.Thread(target=acquire, daemon=True, name="cathtrack-acquire")
    try:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old_handlers[sig] = signal.signal(sig, on_signal)
        publisher = TipPublisher(live.tip_endpoint)
        if live.ws_port is not None:
            view = LiveView(
                setup.rig,
                setup.cameras,
                setup.T_world_base,
                host=live.ws_host,
                port=live.ws_port,
                image_every=live.ws_image_every,
            )
        if live.record:
            recorder = (ProcessRecorder if live.record_process else SessionRecorder)(
                out / RECORDING_NAME,
                name=setup.name,
                rig=setup.rig,
                cameras=setup.cameras,
                catheter=setup.catheter,
                T_world_base=setup.T_world_base,
                frame_rate_hz=setup.frame_rate_hz,
                backgrounds=setup.backgrounds,
                compression=live.record_compression,
                max_queued=live.record_queue,
            )
        endpoints = {
            "tip": publisher.endpoint,
            "ws": None if view is None else view.url,
            "field": None if field_input is None else field_input.endpoint,
        }
        echo(
            f"live: tips on {endpoints['tip']}"
            + (f", Foxglove on {endpoints['ws']}" if view else "")
            + (
                f", field from {endpoints['field']}"
                if field_input
                else (", field from the recording" if source.paired else ", vision only")
            )
        )
        if on_ready is not None:
            on_ready(endpoints)
        tips = TipsLog(out / TIPS_NAME)
        # what exists now (the chain, its compiled kernels, the libraries: ~180 000 objects)
        # lives as long as the session; frozen, Python's full collections skip it (a full
        # collection walked it for 40-100 ms on the chain's thread, 3-6 pairs at 60 fps)
        gc.collect()
        gc.freeze()
        frozen = True
        wall0, cpu0 = time.monotonic(), _process_cpu_s()
        # the tip covariance's nuisance terms pooled over the frames, as in a run
        pool = NuisancePool()
        acq.start()
        while True:
            if signalled:
                raise _Interrupted(signalled[0])
            if max_frames is not None and counts.processed >= max_frames:
                break
            if duration_s is not None and time.monotonic() - wall0 >= duration_s:
                break
            try:
                _idx, fr, B, age = queue_.get(timeout=0.1)
            except TimeoutError:
                continue
            except QueueClosed:
                break
            counts.wait_ns.append(time.time_ns() - fr.t_ns)
            t0, c0, k0 = time.perf_counter(), time.thread_time(), chain.camera_cpu_s
            out_v = pooled_tip_covariance(pool, chain.process(fr, NullLogger()))
            c1 = time.thread_time()
            counts.cpu_s["chain"] += chain.camera_cpu_s - k0  # its camera threads' share
            counts.chain_s.append(time.perf_counter() - t0)
            t_done = time.time_ns()
            msg = tip_message(
                out_v, frame=fr.index, t_acquired_ns=fr.t_ns, field_world_T=B, field_age_ns=age
            )
            t_pub = publisher.send(msg)
            c2 = time.thread_time()
            counts.cpu_s["chain"] += c1 - c0
            counts.cpu_s["publish"] += c2 - c1
            counts.publish_ns.append(t_pub - t_done)
            counts.processed += 1
            counts.tracked += msg["status"] == "ok"
            counts.latencies_ns.append(t_pub - fr.t_ns)
            tips.write(msg)
            if view is not None:
                view.show(fr.images, out_v, msg)  # queued for the view's thread
            counts.cpu_s["view"] += time.thread_time() - c2
    except _Interrupted as e:
        interrupted = e.signum
    finally:
        stop.set()
        if acq.is_alive() or acq.ident is not None:
            acq.join(timeout=10.0)
        # a signal during the clean-up must not leave the recording open
        for sig in old_handlers:
            signal.signal(sig, signal.SIG_IGN)
        try:
            for closer in (recorder, publisher, view, field_input, tips):
                if closer is not None:
                    closer.close()
        finally:
            if frozen:
                gc.unfreeze()
            for sig, old in old_handlers.items():
                signal.signal(sig, old if old is not None else signal.SIG_DFL)
    wall_s = time.monotonic() - wall0
    process_cpu_s = _process_cpu_s() - cpu0
    if acq_error and not isinstance(acq_error[0], _Interrupted):
        raise acq_error[0]
    summary = _summary(
        counts, queue_, pairer, source, recorder, field_input, wall_s, interrupted, live
    )
    summary["cpu_ms_per_pair"] = _cpu_per_pair(counts, recorder, view, process_cpu_s)
    summary["process_cpu_cores"] = process_cpu_s / wall_s if wall_s > 0 else 0.0
    summary["endpoints"] = endpoints if publisher is not None else {}
    atomic_write_text(out / SUMMARY_NAME, json.dumps(summary, indent=2) + "\n")
    echo(format_summary(summary))
    return summary


def _process_cpu_s() -> float:
    """CPU seconds of the whole process (every thread: the chain's, the recorder's, foxglove's
    and ZeroMQ's own threads)."""
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _cpu_per_pair(counts, recorder, view, process_cpu_s: float) -> dict:
    """Mean CPU ms per pair of each stage (CPU_STAGES): the acquisition thread's per acquired
    pair, the main thread's per processed pair, the recorder's per recorded pair, the view's
    thread per pair shown; ``total`` is the process per acquired pair (a recorder process'
    CPU is in ``record`` only), ``other`` what no stage accounts for (foxglove's and ZeroMQ's
    threads, the pickling of pairs for a recorder process, the interpreter)."""

    def per(total_s: float, n: int) -> float | None:
        return 1e3 * total_s / n if n else None

    cpu = dict(counts.cpu_s)
    if recorder is not None:
        cpu["record"] = recorder.cpu_s
    # a recorder process' CPU is its own, not part of this process' total
    child_cpu = cpu["record"] if recorder is not None and not recorder.in_process else 0.0
    view_cpu = 0.0 if view is None else view.cpu_s
    out = {
        "source": per(cpu["source"], counts.acquired),
        "pairing_field": per(cpu["pairing_field"], counts.acquired),
        "queue": per(cpu["queue"], counts.acquired),
        "chain": per(cpu["chain"], counts.processed),
        "publish": per(cpu["publish"], counts.processed),
        "view": per(cpu["view"] + view_cpu, counts.processed),
        "record": per(cpu["record"], recorder.written if recorder is not None else 0),
        "total": per(process_cpu_s, counts.acquired),
    }
    accounted = sum(cpu.values()) + view_cpu - child_cpu
    out["other"] = per(max(0.0, process_cpu_s - accounted), counts.acquired)
    return out


def _summary(counts, queue_, pairer, source, recorder, field_input, wall_s, interrupted, live):
    acquired = counts.acquired
    behind = queue_.dropped
    return {
        "format": "cathtrack-live-summary/1",
        "wall_s": wall_s,
        "interrupted_by": None if interrupted is None else signal.Signals(interrupted).name,
        "pairs_acquired": acquired,
        "pairs_processed": counts.processed,
        "pairs_tracked": counts.tracked,
        "pairs_vision_dropped": counts.processed - counts.tracked,
        "dropped_behind": behind,
        "dropped_behind_fraction": behind / acquired if acquired else 0.0,
        "dropped_behind_frames": list(queue_.dropped_items),  # the last 1024
        "left_in_queue": max(0, acquired - counts.processed - behind),
        "queue_size": live.queue_size,
        "unpaired": dict(pairer.unpaired),
        "unpaired_total": pairer.unpaired_total,
        "source_overflow": int(getattr(source, "overflow", 0)),
        "bad_buffers": int(getattr(source, "bad_buffers", 0)),
        "field": {
            "input": None if field_input is None else field_input.endpoint,
            "received": 0 if field_input is None else field_input.buffer.received,
            "bad": 0 if field_input is None else field_input.bad,
            "pairs_matched": counts.field_matched,
            "max_age_ms": live.field_max_age_ms,
        },
        "recorded": 0 if recorder is None else recorder.written,
        "record_dropped": 0 if recorder is None else recorder.dropped,
        "latency_ms": percentiles_ms(counts.latencies_ns),
        "chain_ms": percentiles_ms([s * 1e9 for s in counts.chain_s]),
        # the latency's parts: waiting in the queue (and for the main thread), building and
        # sending the message
        "queue_wait_ms": percentiles_ms(counts.wait_ns),
        "publish_ms": percentiles_ms(counts.publish_ns),
        "rate_acquired_hz": acquired / wall_s if wall_s > 0 else 0.0,
    }


def format_summary(s: dict) -> str:
    lat = s["latency_ms"]

    def ms(v):
        return "-" if v is None else f"{v:.1f}"

    lines = [
        f"live session: {s['pairs_acquired']} pairs acquired in {s['wall_s']:.1f} s "
        f"({s['rate_acquired_hz']:.1f}/s), {s['pairs_processed']} processed, "
        f"{s['pairs_tracked']} tracked",
        f"  dropped: {s['dropped_behind']} behind (queue {s['queue_size']}), "
        f"{s['unpaired_total']} unpaired images, {s['record_dropped']} not recorded",
        f"  latency ms: p50 {ms(lat['p50'])}, p99 {ms(lat['p99'])}, max {ms(lat['max'])}; "
        f"chain ms p50 {ms(s['chain_ms']['p50'])}",
    ]
    if s["interrupted_by"]:
        lines.append(f"  interrupted by {s['interrupted_by']}")
    return "\n".join(lines)


def replay_setup(rec, name: str | None = None) -> SessionSetup:
    """A session's setup from an opened recording (its rig, catheter, base pose, backgrounds,
    or backgrounds learnt from its first frames as ``cathtrack run`` does)."""
    bg = BackgroundModel.from_recording(rec)
    return SessionSetup(
        rig=rec.rig,
        cameras=list(rec.cameras),
        catheter=rec.catheter,
        T_world_base=np.asarray(rec.T_world_base, dtype=np.float64),
        backgrounds={c: bg.backgrounds.get(c) for c in rec.cameras},
        frame_rate_hz=float(rec.frame_rate_hz),
        name=name or f"live-{rec.name}",
    )


def setup_from_files(
    rig_path: str | Path,
    catheter_path: str | Path,
    backgrounds: Mapping[str, str | Path],
    cameras: list[str],
    frame_rate_hz: float,
    name: str = "live",
) -> SessionSetup:
    """A camera session's setup: the rig file, a YAML holding ``catheter`` and ``T_world_base``
    (a recording's ``recording.yaml`` has both) and one background image per camera."""
    import cv2
    import yaml

    from calibration import Rig
    from pipeline.recording.catheter_yaml import catheter_from_dict

    rig = Rig.load(rig_path)
    missing = [c for c in cameras if c not in rig.cameras]
    if missing:
        raise ValueError(f"{rig_path}: the rig has no camera {missing}; it has {rig.names}")
    data = yaml.safe_load(Path(catheter_path).read_text())
    if not isinstance(data, dict) or "catheter" not in data or "T_world_base" not in data:
        raise ValueError(f"{catheter_path}: needs 'catheter' and 'T_world_base' (a recording.yaml)")
    catheter = catheter_from_dict(data["catheter"], str(catheter_path))
    T = np.asarray(data["T_world_base"], dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{catheter_path}: T_world_base must be a finite 4x4 matrix")
    no_bg = [c for c in cameras if c not in backgrounds]
    if no_bg:
        raise ValueError(f"no background image for camera {no_bg} (--background CAMERA=PNG)")
    bgs = {}
    for cam in cameras:
        img = cv2.imread(str(backgrounds[cam]), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"camera {cam!r}: cannot read background {backgrounds[cam]}")
        w, h = rig.cameras[cam].image_size
        if img.shape[:2] != (h, w):
            raise ValueError(
                f"camera {cam!r}: background is {img.shape[1]}x{img.shape[0]}, the rig says {w}x{h}"
            )
        bgs[cam] = img
    return SessionSetup(rig, list(cameras), catheter, T, bgs, float(frame_rate_hz), name)


def first_frame(rec) -> Frame | None:
    """The recording's first readable frame (the chain's warm-up), or None."""
    for fr in rec:
        if fr.status == "ok":
            return replace(fr, truth=None)
    return None


__all__ = [
    "DropOldestQueue",
    "LiveConfig",
    "QueueClosed",
    "SessionSetup",
    "first_frame",
    "format_summary",
    "nan_field",
    "percentiles_ms",
    "replay_setup",
    "run_session",
    "setup_from_files",
]
