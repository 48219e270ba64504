"""Batch runs of many recordings on Dask (``cathtrack batch``).

How the work is split (and why)
-------------------------------
* The frame-independent vision stages (segmentation, carving, filtering, fitting) of a
  recording run in chunks of ``chunk`` frames as separate Dask tasks
  (:class:`pipeline.vision.VisionChain`), so one long recording spreads over every worker.
* The stateful stages (moving average, PRBM warm start, observers) need the frames in order:
  one task per recording takes the chunk results as Dask dependencies, runs
  :func:`pipeline.run.estimate_sequence` and writes the run folder with
  :func:`pipeline.runfolder.finish_run`. The task graph is Dask's; there is no scheduler of ours.
* Many recordings are submitted at once and run side by side; earlier recordings get higher
  priority so that finished run folders appear early (and survive an interruption).
* The run folder is written by the worker that finishes the recording, so on a cluster the
  output directory must be on a file system the workers share (as Slurm clusters have).

Robustness: a recording whose tasks raise is reported as ``failed`` with the reason and its
remaining tasks are cancelled; the others go on. A recording whose run folder is complete for
the same input and config (:func:`pipeline.runfolder.run_is_complete`) is ``skipped``. The batch
tables ``batch_summary.csv`` and ``batch_summary.md`` are rewritten atomically after every
finished recording, so an interrupted batch leaves a table of what is done. An interrupted
batch on the embedded cluster stops its workers; on an external cluster, tasks that were
already running finish on their own (Dask cannot stop a running function), so let the
cluster go idle before re-running into the same folder.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.config import Config
from pipeline.io import atomic_write_text

STATUS_OK = "ok"
STATUS_FAILED = "failed"
STATUS_SKIPPED = "skipped"
STATUS_INTERRUPTED = "interrupted"
STAT_KEYS = ("rms_mm", "mean_mm", "std_mm", "max_mm")


@dataclass
class RecordingOutcome:
    """What the batch reports of one recording."""

    recording: str  # path as given
    name: str  # run folder name under the batch output directory
    run_dir: str
    status: str = "pending"  # ok | failed | skipped | interrupted
    reason: str = ""
    frames: int = 0
    processed: int = 0
    dropped: int = 0
    errors: dict[str, dict[str, float]] = field(default_factory=dict)  # estimator -> stats (mm)
    timings_s: dict[str, float] = field(default_factory=dict)
    # what the tasks open: the path, or a RecordingSource with its reader's options (MCAP
    # files other tools wrote: image topics, rig)
    source: object = field(default=None, repr=False, compare=False)

    @property
    def opens(self):
        return self.recording if self.source is None else self.source

    @property
    def frames_per_s(self) -> float:
        wall = self.timings_s.get("wall_s", float("nan"))
        return (
            self.frames / wall if wall and wall > 0 and self.status == STATUS_OK else float("nan")
        )


# --------------------------------------------------------------------------------------------
# Worker-side tasks (module level, so that worker processes can unpickle them)
# --------------------------------------------------------------------------------------------


def _worker_threads() -> int | None:
    """The thread count of the Dask worker running this task (None outside a worker)."""
    try:
        from distributed import get_worker

        return int(get_worker().state.nthreads)
    except (ImportError, ValueError, AttributeError):
        return None


def _size_thread_pools() -> int | None:
    """OpenCV's thread pool sized to this worker's threads; returns them (None off-worker)."""
    n = _worker_threads()
    if n is not None:
        import cv2

        if cv2.getNumThreads() != n:
            cv2.setNumThreads(n)
    return n


def _worker_config(config: Config) -> Config:
    """The config a worker runs vision with, and native thread pools sized to the worker.

    One single-threaded worker per core only pays off if the libraries underneath stay on
    that thread: the nanny sets OMP_NUM_THREADS (Open3D) to 1; OpenCV's own pool is set here;
    ``carving.threads = 0`` (all cores) becomes the worker's thread count. The carver's result
    does not depend on its thread count, and the run folder and its fingerprint keep the
    config as given.
    """
    n = _size_thread_pools()
    if n is None or config.carving.threads != 0:
        return config
    return config.model_copy(update={"carving": config.carving.model_copy(update={"threads": n})})


_CHAINS = threading.local()  # per worker thread: recently opened recordings and their chains


def _cached_chain(recording_path: str, config: Config):
    """(reader, vision chain) of a recording, reused by the chunks one worker runs of it.

    Opening the recording and building its background model takes about 0.25 s on the sample
    recording (30 ms per frame at 8-frame chunks); a worker that runs several chunks of one
    recording builds them once. The key is the run fingerprint (the recording's files and the
    config), so a changed recording is opened afresh.
    """
    from pipeline.run import open_run_recording
    from pipeline.runfolder import fingerprint
    from pipeline.vision import VisionChain

    key = fingerprint(recording_path, config)
    cache = getattr(_CHAINS, "entries", None)
    if cache is None:
        cache = _CHAINS.entries = OrderedDict()
    if key in cache:
        cache.move_to_end(key)
        return cache[key]
    rec = open_run_recording(recording_path)
    entry = (rec, VisionChain.from_recording(rec, config))
    cache[key] = entry
    while len(cache) > 2:
        cache.popitem(last=False)
    return entry


def vision_chunk(
    recording_path: str, indices: list[int], config: Config
) -> tuple[list, float, float, list[str]]:
    """Task: the vision chain on the frames ``indices``; returns (outputs, seconds, start,
    notes on how the background was learnt).

    The opened recording and its chain are kept across chunks. Frames whose images the run's
    MCAP shows (every ``[logging] image_every``-th) keep their images and masks in the output,
    so that the sequence task logs them without reading or segmenting a frame again.
    ``start`` is the wall-clock start (Unix s), so that the finishing task can tell how long
    the recording took from its first chunk on.
    """
    start = time.time()
    t0 = time.perf_counter()
    cfg = _worker_config(config)
    rec, chain = _cached_chain(recording_path, cfg)
    every = int(config.logging.image_every) if config.logging.mcap else 0
    out = [chain.process(rec.frame(i), keep_images=every > 0 and i % every == 0) for i in indices]
    if len(out) != len(indices):
        raise RuntimeError(
            f"vision returned {len(out)} outputs for {len(indices)} frames "
            f"({indices[0]}..{indices[-1]})"
        )
    return list(out), time.perf_counter() - t0, start, chain.background_notes


def sequence_and_finish(
    recording_path: str, run_dir: str, config: Config, *chunks: tuple[list, float, float, list[str]]
) -> dict:
    """Task: the stateful stages in frame order, then the run folder; returns a report dict.

    ``run.mcap`` gets what ``run_recording`` logs in its second pass (run start, fits,
    estimator shapes, tips, truth, timings) plus the filtered clouds, and the images and masks
    the vision tasks kept (every ``image_every``-th frame). It has no raw carved clouds.
    """
    from pipeline.logger.runlog import log_estimates, log_preview, log_run_start
    from pipeline.run import default_logger, estimate_sequence, open_run_recording
    from pipeline.runfolder import finish_run

    _size_thread_pools()
    vision = [v for outputs, *_ in chunks for v in outputs]
    vision_s = float(sum(c[1] for c in chunks))
    first_start = min(c[2] for c in chunks)
    # how the workers' learnt backgrounds were repaired (the same for every chunk)
    bg_notes = list(dict.fromkeys(n for c in chunks for n in c[3]))
    t0 = time.perf_counter()
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    # The logger's context closes the MCAP on errors and on SIGINT/SIGTERM (pipeline/logger).
    with default_logger(Path(run_dir), config) as logger:
        rec = open_run_recording(recording_path)
        first_t_ns = min((int(v.t_ns) for v in vision), default=0)
        log_run_start(logger, rec, config, recording_path, first_t_ns)
        seq = estimate_sequence(rec, vision, config, logger=logger)
        seq.notes[:0] = bg_notes
        for message in bg_notes:
            logger.log(first_t_ns, "warning", message)
        t1 = time.perf_counter()
        for v, r in zip(vision, seq.results, strict=True):
            log_preview(logger, v)
            log_estimates(logger, v, r, cloud=True)
        summary = finish_run(rec, recording_path, run_dir, config, vision, seq)
    t2 = time.perf_counter()
    return {
        "summary": summary,
        "timings_s": {
            "vision_s": vision_s,
            "sequence_s": t1 - t0,
            "finish_s": t2 - t1,
            # first vision chunk start to run folder written (clocks of one cluster)
            "wall_s": max(time.time() - first_start, 0.0),
        },
    }


# --------------------------------------------------------------------------------------------
# Client side
# --------------------------------------------------------------------------------------------


def _run_names(recordings: Sequence[str]) -> list[str]:
    """Run folder names: the recording's folder or file name, made unique in argument order."""
    names: list[str] = []
    for r in recordings:
        p = Path(r)
        name = (p.stem if p.is_file() else p.name) or "recording"
        if name in names and p.is_file() and p.suffix:  # helix/ and helix.csv side by side
            name = f"{name}_{p.suffix.lstrip('.').lower()}"
        base, k = name, 1
        while name in names:
            k += 1
            name = f"{base}_{k}"
        names.append(name)
    return names


def _chunks(n: int, k: int) -> list[list[int]]:
    return [list(range(i, min(i + k, n))) for i in range(0, n, k)]


def _reason(exc: BaseException) -> str:
    msg = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {msg[0] if msg else ''}".strip()


def default_workers() -> int:
    """One worker per core this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def _outcome_from_run_dir(o: RecordingOutcome) -> None:
    """Fill a skipped recording's numbers from its complete run folder (summary.json)."""
    try:
        summary = json.loads((Path(o.run_dir) / "summary.json").read_text())
    except (OSError, ValueError):
        return
    fill_from_summary(o, summary)


def fill_from_summary(o: RecordingOutcome, summary: dict) -> None:
    """Frames, drops (with reasons), tip error statistics from a run's summary.json."""
    frames = summary.get("frames")
    if isinstance(frames, int):
        o.frames = frames
    dropped = summary.get("dropped", [])
    if isinstance(dropped, list):
        o.dropped = len(dropped)
        if dropped and o.status == STATUS_OK:
            o.reason = _dropped_reason(dropped)
    elif isinstance(dropped, int):
        o.dropped = dropped
    o.processed = int(summary.get("processed", o.frames - o.dropped))
    errors = summary.get("tip_error") or {}
    if isinstance(errors, dict):
        for est, stats in errors.items():
            if isinstance(stats, dict) and any(k in stats for k in STAT_KEYS):
                o.errors[est] = {k: float(stats.get(k, math.nan)) for k in STAT_KEYS}


def _dropped_reason(dropped: list) -> str:
    """'3 frame(s) dropped: frame 4: <reason>; ...' (the first three)."""
    parts = []
    for d in dropped[:3]:
        if isinstance(d, dict):
            reason = str(d.get("reason", "")).strip().splitlines() or [""]
            parts.append(f"frame {d.get('frame')}: {reason[0]}")
        else:
            parts.append(str(d))
    more = "; ..." if len(dropped) > 3 else ""
    return f"{len(dropped)} frame(s) dropped: " + "; ".join(parts) + more


class _Progress:
    """A rich progress bar over frames and recordings (nothing when disabled)."""

    def __init__(self, enabled: bool, n_frames: int, n_recordings: int) -> None:
        self.enabled = enabled
        if not enabled:
            return
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.bar = Progress(
            TextColumn("{task.description:<11}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
        )
        self.bar.start()
        self.frames = self.bar.add_task("frames", total=n_frames)
        self.recs = self.bar.add_task("recordings", total=n_recordings)

    def frames_done(self, n: int) -> None:
        if self.enabled:
            self.bar.advance(self.frames, n)

    def recording_done(self) -> None:
        if self.enabled:
            self.bar.advance(self.recs, 1)

    def close(self) -> None:
        if self.enabled:
            self.bar.stop()


def _open_client(scheduler: str | None, workers: int | None):
    """(client, cluster or None): an existing scheduler, or an embedded LocalCluster."""
    from distributed import Client, LocalCluster

    if scheduler:
        # An address (tcp://host:port) or a scheduler file written by `dask scheduler
        # --scheduler-file` (the usual hand-over on shared-file-system clusters).
        if Path(scheduler).is_file():
            return Client(scheduler_file=scheduler), None
        return Client(scheduler), None
    cluster = LocalCluster(
        n_workers=workers or default_workers(),
        threads_per_worker=1,
        processes=True,
        dashboard_address=":0",  # a free port: never clash with another cluster's 8787
        # A task that raises is reported in the batch table with its reason; the workers'
        # own tracebacks on stderr would only repeat it between the progress bars.
        silence_logs=logging.CRITICAL,
    )
    return Client(cluster), cluster


def run_batch(
    recordings: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    config: Config | None = None,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    chunk: int = 16,
    client=None,
    progress: bool = True,
    on_recording_done: Callable[[RecordingOutcome], None] | None = None,
) -> list[RecordingOutcome]:
    """Run ``recordings`` into ``out_dir/<name>/`` on Dask; returns one outcome per recording.

    ``client`` (a ``distributed.Client``) wins over ``scheduler`` (an address such as
    ``tcp://10.0.0.5:8786``), which wins over the embedded ``LocalCluster`` of ``workers``
    single-threaded worker processes (default: one per core). ``chunk`` frames make one vision
    task. ``on_recording_done`` is called on the client after each recording settles.
    Writes ``out_dir/batch_summary.csv`` and ``out_dir/batch_summary.md``.
    """
    from distributed import as_completed

    t_batch = time.perf_counter()

    from pipeline.recording import open_recording
    from pipeline.runfolder import run_is_complete

    if chunk < 1:
        raise ValueError(f"chunk must be at least 1 frame, got {chunk}")
    config = config or Config()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sources = list(recordings)
    paths = [str(Path(r)) for r in sources]
    if not paths:
        raise ValueError("no recordings given")
    outcomes = [
        RecordingOutcome(recording=p, name=n, run_dir=str(out_dir / n), source=src)
        for p, n, src in zip(paths, _run_names(paths), sources, strict=True)
    ]

    # What needs running: open each recording here (cheap: metadata and frame count only).
    todo: list[tuple[RecordingOutcome, int]] = []
    for o in outcomes:
        try:
            n = len(open_recording(o.opens))
            if n == 0:
                raise ValueError(f"{o.recording}: the recording has no frames")
            o.frames = n
            if run_is_complete(o.run_dir, o.opens, config):
                o.status, o.reason = STATUS_SKIPPED, "complete: same input and config"
                _outcome_from_run_dir(o)
            else:
                todo.append((o, n))
        except Exception as e:  # a recording that cannot even be opened fails alone
            o.status, o.reason = STATUS_FAILED, _reason(e)

    settled = [o for o in outcomes if o.status != "pending"]
    write_summary(outcomes, out_dir)
    bar = _Progress(progress, sum(n for _, n in todo), len(outcomes))
    for o in settled:
        bar.recording_done()
        if on_recording_done:
            on_recording_done(o)
    if not todo:
        bar.close()
        return outcomes

    own_client = client is None
    cluster = None
    if own_client:
        client, cluster = _open_client(scheduler, workers)
    futures_of: dict[str, list] = {}
    try:
        role: dict = {}  # future key -> (outcome, kind, n_frames)
        n_frames_of = {o.name: n for o, n in todo}
        frames_done_of = dict.fromkeys(n_frames_of, 0)
        all_futures = []
        for rank, (o, n) in enumerate(todo):
            vision = []
            for idx in _chunks(n, chunk):
                f = client.submit(
                    vision_chunk,
                    o.opens,
                    idx,
                    config,
                    pure=False,
                    priority=-rank,
                    key=f"vision-{o.name}-{idx[0]}-{os.urandom(4).hex()}",
                )
                role[f.key] = (o, "vision", len(idx))
                vision.append(f)
            fin = client.submit(
                sequence_and_finish,
                o.opens,
                o.run_dir,
                config,
                *vision,
                pure=False,
                priority=len(todo) - rank,  # finish a recording before starting new chunks
                key=f"finish-{o.name}-{os.urandom(4).hex()}",
            )
            role[fin.key] = (o, "finish", n)
            futures_of[o.name] = [*vision, fin]
            all_futures += futures_of[o.name]

        for fut in as_completed(all_futures):
            o, kind, n = role[fut.key]
            if o.status != "pending":  # already failed: ignore its leftovers
                continue
            if fut.status == "error":
                o.status, o.reason = STATUS_FAILED, _reason(fut.exception())
                bar.frames_done(n_frames_of[o.name] - frames_done_of[o.name])
                client.cancel([f for f in futures_of[o.name] if not f.done()])
            elif fut.status == "cancelled":
                o.status, o.reason = STATUS_FAILED, "cancelled"
            elif kind == "vision":
                bar.frames_done(n)
                frames_done_of[o.name] += n
                continue
            else:
                report = fut.result()
                o.status = STATUS_OK
                fill_from_summary(o, report["summary"])
                o.timings_s.update(report["timings_s"])
            bar.recording_done()
            write_summary(outcomes, out_dir, time.perf_counter() - t_batch)
            if on_recording_done:
                on_recording_done(o)
    except BaseException:
        # Interrupted (Ctrl-C, a callback): stop our tasks; finished run folders are complete.
        for fs in futures_of.values():
            client.cancel([f for f in fs if not f.done()])
        for o in outcomes:
            if o.status == "pending":
                o.status, o.reason = STATUS_INTERRUPTED, "the batch stopped before it finished"
        write_summary(outcomes, out_dir, time.perf_counter() - t_batch)
        raise
    finally:
        bar.close()
        if own_client:
            client.close()
            if cluster is not None:
                cluster.close()
    write_summary(outcomes, out_dir, time.perf_counter() - t_batch)
    return outcomes


# --------------------------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------------------------


def _table(outcomes: Sequence[RecordingOutcome]) -> tuple[list[str], list[list[str]]]:
    estimators = sorted({e for o in outcomes for e in o.errors})
    header = ["recording", "status", "reason", "frames", "processed", "dropped"]
    for e in estimators:
        header += [f"{e}_{k}" for k in STAT_KEYS]
    header += ["vision_s", "sequence_s", "finish_s", "wall_s", "frames_per_s", "path"]

    def num(v, fmt="{:.4g}") -> str:
        return "" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v)

    rows = []
    for o in outcomes:
        row = [o.name, o.status, o.reason, str(o.frames), str(o.processed), str(o.dropped)]
        for e in estimators:
            stats = o.errors.get(e, {})
            row += [num(stats.get(k)) for k in STAT_KEYS]
        row += [num(o.timings_s.get(k)) for k in ("vision_s", "sequence_s", "finish_s", "wall_s")]
        row += [num(o.frames_per_s), o.recording]
        rows.append(row)
    return header, rows


def write_summary(
    outcomes: Sequence[RecordingOutcome],
    out_dir: str | os.PathLike,
    batch_wall_s: float | None = None,
) -> None:
    """``batch_summary.csv`` and ``batch_summary.md`` in ``out_dir`` (atomic writes)."""
    out_dir = Path(out_dir)
    header, rows = _table(outcomes)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    atomic_write_text(out_dir / "batch_summary.csv", buf.getvalue())

    counts = {
        s: sum(o.status == s for o in outcomes)
        for s in (STATUS_OK, STATUS_SKIPPED, STATUS_FAILED, STATUS_INTERRUPTED)
    }
    md = [
        "# Batch summary",
        "",
        f"{len(outcomes)} recordings: {counts[STATUS_OK]} ok, {counts[STATUS_SKIPPED]} skipped "
        f"(already complete), {counts[STATUS_FAILED]} failed, {counts[STATUS_INTERRUPTED]} "
        "interrupted. Errors are tip errors against "
        "truth in mm; times in s (vision_s: summed worker time of the vision chunks; wall_s: "
        "first chunk start to run folder written).",
        "",
        "| " + " | ".join(header[:-1]) + " |",
        "|" + "---|" * (len(header) - 1),
    ]
    for row in rows:
        md.append("| " + " | ".join(c.replace("|", "\\|") for c in row[:-1]) + " |")
    ran = [o for o in outcomes if o.status == STATUS_OK]
    if batch_wall_s and ran:
        n = sum(o.frames for o in ran)
        md += [
            "",
            f"This batch ran {n} frames of {len(ran)} recordings in {batch_wall_s:.1f} s "
            f"({n / batch_wall_s:.2f} frames/s).",
        ]
    atomic_write_text(out_dir / "batch_summary.md", "\n".join(md) + "\n")


def print_table(outcomes: Sequence[RecordingOutcome]) -> None:
    """The final status table on the terminal (rich): one line per recording."""
    from rich.console import Console
    from rich.table import Table

    t = Table(title="cathtrack batch", expand=False)
    t.add_column("recording", no_wrap=True)
    t.add_column("status", no_wrap=True)
    t.add_column("frames", no_wrap=True)
    t.add_column("wall s", justify="right")
    t.add_column("tip RMS mm", no_wrap=True)
    t.add_column("reason", overflow="fold")
    style = {
        STATUS_OK: "green",
        STATUS_SKIPPED: "cyan",
        STATUS_FAILED: "red",
        STATUS_INTERRUPTED: "yellow",
    }
    for o in outcomes:
        rms = "\n".join(f"{e} {st['rms_mm']:.2f}" for e, st in o.errors.items())
        t.add_row(
            o.name,
            f"[{style.get(o.status, '')}]{o.status}[/]",
            f"{o.frames}" + (f" ({o.dropped} dropped)" if o.dropped else ""),
            f"{o.timings_s['wall_s']:.1f}" if "wall_s" in o.timings_s else "",
            rms,
            o.reason,
        )
    Console(stderr=True).print(t)
