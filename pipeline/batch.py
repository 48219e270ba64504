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
the same input and config (:func:`pipeline.runfolder.run_is_complete`: its completion marker,
written last, with a matching fingerprint and file sizes) is ``skipped``; anything else there
(an interrupted or killed run: ``summary.json``, ``results.csv``, ``run.mcap.part`` without the
marker) is cleared and re-run from scratch by the task that writes the folder, which holds the
folder's lock (:func:`pipeline.runfolder.claim_run_folder`) while it writes, closes the MCAP and
writes the marker last (:func:`pipeline.runfolder.finish_run`). So a killed worker (Dask re-runs
its tasks elsewhere), a killed client (its embedded workers exit with it) or SIGINT/SIGTERM at
any moment never leaves a folder that looks complete, and the next batch into the same folder
gives the same run folders as an uninterrupted one (tests/test_batch_interrupt.py). The batch
tables ``batch_summary.csv`` and ``batch_summary.md`` are rewritten atomically after every
finished recording, so an interrupted batch leaves a table of what is done (``interrupted``
rows say how far each got; a killed batch leaves them ``pending``), and a re-run's table says
which recordings it re-ran after an interruption (``previous_run``). On an external cluster,
tasks that were already running when the client went away finish on their own (Dask cannot
stop a running function): a re-run meanwhile finds their folders locked and reports them
``failed`` with the holder, instead of writing beside them.

Start-up (the embedded cluster, Linux): the worker processes are forked from one server
process that has imported the pipeline and loaded its compiled kernels from numba's cache
(:mod:`pipeline.batch_preload`), started before the client opens the recordings so the two
overlap; spawned workers would each import the pipeline (~2 s of CPU) and load the kernels
(~0.5 s) themselves.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import os
import signal
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from pathlib import Path

from pipeline.batch_tables import (  # noqa: F401  (the batch's public names)
    MAIN_ESTIMATORS,
    STAT_KEYS,
    STATUS_FAILED,
    STATUS_INTERRUPTED,
    STATUS_OK,
    STATUS_SKIPPED,
    RecordingOutcome,
    fill_from_summary,
    outcome_from_run_dir,
    print_table,
    write_summary,
)
from pipeline.config import Config
from pipeline.interrupts import Interrupts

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
) -> tuple[list, float, float, list[str], float]:
    """Task: the vision chain on the frames ``indices``; returns (outputs, seconds, start,
    notes on how the background was learnt, CPU seconds).

    The worker reads the frames itself from the recording's path (shared file system): only
    the path and the indices travel to it. The opened recording and its chain are kept across
    chunks. Frames whose images the run's MCAP shows (every ``[logging] image_every``-th)
    keep their images and masks in the output, so that the sequence task logs them without
    reading or segmenting a frame again. ``start`` is the wall-clock start (Unix s), so that
    the finishing task can tell how long the recording took from its first chunk on.
    """
    start = time.time()
    t0, c0 = time.perf_counter(), time.process_time()
    cfg = _worker_config(config)
    rec, chain = _cached_chain(recording_path, cfg)
    every = int(config.logging.image_every) if config.logging.mcap else 0
    out = [chain.process(rec.frame(i), keep_images=every > 0 and i % every == 0) for i in indices]
    if len(out) != len(indices):
        raise RuntimeError(
            f"vision returned {len(out)} outputs for {len(indices)} frames "
            f"({indices[0]}..{indices[-1]})"
        )
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return list(out), wall, start, chain.background_notes, cpu


def sequence_and_finish(recording_path: str, run_dir: str, config: Config, *chunks: tuple) -> dict:
    """Task: the stateful stages in frame order, then the run folder; returns a report dict.

    The folder is locked for this task and cleared of an earlier run's files first (an
    interrupted batch's ``summary.json``/``results.csv``/``run.mcap.part``, or this task's own
    attempt on a worker that was killed: Dask runs it again elsewhere), so what it holds is
    this run's only. :func:`pipeline.runfolder.finish_run` closes the MCAP (``run.mcap.part``
    becomes ``run.mcap``) and writes the completion marker last: a worker killed at any
    moment before leaves a folder the next batch re-runs.

    ``run.mcap`` gets what ``run_recording`` logs (run start, fits, estimator shapes, tips,
    truth, timings) plus the filtered clouds, and the images and masks the vision tasks kept
    (every ``image_every``-th frame). It has no raw carved clouds.
    """
    from pipeline.logger.runlog import log_estimates, log_preview, log_run_start
    from pipeline.run import default_logger, estimate_sequence, open_run_recording
    from pipeline.runfolder import claim_run_folder, finish_run

    c0 = time.process_time()
    _size_thread_pools()
    vision = [v for outputs, *_ in chunks for v in outputs]
    # the tip covariance's nuisance terms pooled in frame order, as run_recording does
    # (pipeline/vision.py pooled_tip_covariance): the chunks' frames are independent
    from pipeline.uncertainty import NuisancePool
    from pipeline.vision import pooled_tip_covariance

    pool = NuisancePool()
    vision = [pooled_tip_covariance(pool, v) for v in vision]
    vision_s = float(sum(c[1] for c in chunks))
    vision_cpu_s = float(sum(c[4] for c in chunks))
    first_start = min(c[2] for c in chunks)
    # how the workers' learnt backgrounds were repaired (the same for every chunk)
    bg_notes = list(dict.fromkeys(n for c in chunks for n in c[3]))
    t0 = time.perf_counter()
    out = Path(run_dir)
    with claim_run_folder(out, overwrite=True):  # refused while another run writes there
        _clear_leftovers(out)
        # The logger's context closes the MCAP on errors (pipeline/logger); finish_run
        # closes it before the marker.
        with default_logger(out, config) as logger:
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
            summary = finish_run(rec, recording_path, out, config, vision, seq, logger=logger)
    t2 = time.perf_counter()
    return {
        "summary": summary,
        "timings_s": {
            "vision_s": vision_s,
            "vision_cpu_s": vision_cpu_s,
            "sequence_s": t1 - t0,
            "finish_s": t2 - t1,
            "finish_cpu_s": time.process_time() - c0,
            # first vision chunk start to run folder written (clocks of one cluster)
            "wall_s": max(time.time() - first_start, 0.0),
        },
    }


def _clear_leftovers(out: Path) -> None:
    """What a writer killed mid-file leaves beside the run files that ``claim_run_folder``
    clears: the temporary files of :mod:`pipeline.io`'s atomic writes (``.<name>.<random>``)."""
    from pipeline.runfolder import RUN_FILES

    for p in out.iterdir():
        if p.is_file() and any(p.name.startswith(f".{name}.") for name in RUN_FILES):
            p.unlink(missing_ok=True)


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
    """``n`` frames in ``ceil(n / k)`` chunks of at most ``k``, sizes within one frame of each
    other: 18 frames at ``k = 16`` are 9 + 9, not 16 + 2 (a lone 2-frame task left one worker
    idle while the other ran 16 frames)."""
    if n <= 0:
        return []
    m = -(-n // k)
    bounds = [round(i * n / m) for i in range(m + 1)]
    return [list(range(a, b)) for a, b in itertools.pairwise(bounds)]


def _reason(exc: BaseException) -> str:
    msg = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {msg[0] if msg else ''}".strip()


def default_workers() -> int:
    """One worker per core this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


class _Progress:
    """A rich progress bar over frames and recordings (nothing when disabled)."""

    def __init__(self, enabled: bool, n_frames: int, n_recordings: int) -> None:
        self.enabled = enabled
        if not enabled:
            return
        from pipeline.progress import progress_bar

        self.bar = progress_bar(None, transient=False, label_width=11)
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


PRELOAD_MODULE = "pipeline.batch_preload"


def _forkserver_context():
    """The multiprocessing context of the embedded cluster's workers: ``forkserver`` with the
    pipeline preloaded (module docstring), or None where there is no forkserver (not POSIX).

    The server is started here, at once, so that its imports run while the client opens the
    recordings. It gets the environment Dask's nanny gives spawned workers (one OpenMP/BLAS
    thread, ``MALLOC_TRIM_THRESHOLD_``, a fixed ``PYTHONHASHSEED``) before it imports NumPy:
    forked workers inherit the server's environment, not the nanny's. Once started it serves
    every later cluster of this process (its preload list cannot change then).
    """
    import multiprocessing
    import multiprocessing.forkserver

    if "forkserver" not in multiprocessing.get_all_start_methods():
        return None
    import dask
    from distributed.utils import get_mp_context

    with dask.config.set({"distributed.worker.multiprocessing-method": "forkserver"}):
        ctx = get_mp_context()  # distributed's own preload list, set once per process
    ctx.set_forkserver_preload(["distributed", PRELOAD_MODULE])
    env = {k: str(v) for k, v in dask.config.get("distributed.nanny.pre-spawn-environ").items()}
    env.setdefault("PYTHONHASHSEED", "6640")  # as the nanny does for spawned workers
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update({k: v for k, v in env.items() if k not in os.environ})
    try:
        multiprocessing.forkserver.ensure_running()
    finally:
        for k, v in saved.items():  # the nanny sets its own copy when it starts a worker
            if v is None:
                os.environ.pop(k, None)
    return ctx


def _open_client(scheduler: str | None, workers: int | None):
    """(client, cluster or None): an existing scheduler, or an embedded LocalCluster (its
    workers forked from the preloaded server while :func:`run_batch` keeps
    ``distributed.worker.multiprocessing-method`` at ``forkserver``)."""
    from distributed import Client, LocalCluster

    if scheduler:
        # An address (tcp://host:port) or a scheduler file written by `dask scheduler
        # --scheduler-file` (the usual hand-over on shared-file-system clusters).
        if Path(scheduler).is_file():
            return Client(scheduler_file=scheduler), None
        return Client(scheduler), None
    for attempt in range(CLUSTER_START_ATTEMPTS):
        try:
            cluster = LocalCluster(
                n_workers=workers or default_workers(),
                threads_per_worker=1,
                processes=True,
                dashboard_address=":0",  # a free port: never clash with another cluster's 8787
                # A task that raises is reported in the batch table with its reason; the
                # workers' own tracebacks on stderr would only repeat it between the bars.
                silence_logs=logging.CRITICAL,
            )
            break
        except RuntimeError:
            # "Nanny failed to start": a worker process died while the cluster started
            # (killed, out of memory); the cluster closed itself. Once running, the nanny
            # restarts a dead worker and Dask re-runs its tasks: only start-up needs this.
            if attempt + 1 == CLUSTER_START_ATTEMPTS:
                raise
    return Client(cluster), cluster


CLUSTER_START_ATTEMPTS = 3


def _interruption(exc: BaseException, signals: Interrupts) -> str:
    if signals.signum is not None:
        return f"interrupted by {signal.Signals(signals.signum).name}"
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted by SIGINT"
    return f"interrupted: {_reason(exc)}"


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
    single-threaded worker processes (default: one per core). A recording's frames make
    ``ceil(frames / chunk)`` vision tasks of equal size (at most ``chunk`` frames each).
    ``on_recording_done`` is called on the client after each recording settles. Writes
    ``out_dir/batch_summary.csv`` and ``out_dir/batch_summary.md``. Interrupted (SIGINT,
    SIGTERM in the main thread, an exception of a callback), it cancels its tasks, marks the
    unfinished recordings ``interrupted`` in the tables, stops an embedded cluster and
    re-raises (``KeyboardInterrupt``, ``SystemExit(143)`` for SIGTERM).
    """
    t_batch = time.perf_counter()
    if chunk < 1:
        raise ValueError(f"chunk must be at least 1 frame, got {chunk}")
    sources = list(recordings)
    if not sources:
        raise ValueError("no recordings given")
    own_cluster = client is None and not scheduler
    with contextlib.ExitStack() as stack:
        signals = stack.enter_context(Interrupts())
        if own_cluster and _forkserver_context() is not None:
            # while this batch's cluster lives, so that a restarted worker is forked too
            import dask

            stack.enter_context(
                dask.config.set({"distributed.worker.multiprocessing-method": "forkserver"})
            )
        return _run_batch(
            sources, Path(out_dir), config or Config(), signals, t_batch,
            scheduler=scheduler, workers=workers, chunk=chunk, client=client,
            progress=progress, on_recording_done=on_recording_done,
        )  # fmt: skip


def _close(client, cluster) -> None:
    """Close our client and embedded cluster (its workers stop); never raises."""
    if client is not None:
        with contextlib.suppress(Exception):
            client.close()
    if cluster is not None:
        with contextlib.suppress(Exception):
            cluster.close()


def _previous_run(o: RecordingOutcome) -> str:
    """What a run folder that is not a complete run of these inputs holds (RecordingOutcome's
    ``previous_run``)."""
    from pipeline.runfolder import folder_state

    state = folder_state(o.run_dir)
    # "complete": the marker is there but not for these inputs and config (or a file it
    # lists was changed since)
    return {"partial": "interrupted", "complete": "outdated", "foreign": "other files"}.get(
        state, ""
    )


def _run_batch(
    sources: list,
    out_dir: Path,
    config: Config,
    signals: Interrupts,
    t_batch: float,
    *,
    scheduler,
    workers,
    chunk: int,
    client,
    progress: bool,
    on_recording_done,
) -> list[RecordingOutcome]:
    from distributed import as_completed

    from pipeline.recording import open_recording
    from pipeline.runfolder import lock_run_folder, run_is_complete

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [str(Path(r)) for r in sources]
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
                outcome_from_run_dir(o)
                continue
            o.previous_run = _previous_run(o)
            # A folder another run is writing is refused now, before any work for it (the
            # task that writes the folder takes the same lock; this one is released at once).
            lock_run_folder(o.run_dir).release()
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
    futures_of: dict[str, list] = {}
    chunks_done_of: dict[str, int] = {}
    chunks_of: dict[str, int] = {}
    try:
        if own_client:
            client, cluster = _open_client(scheduler, workers)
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
            chunks_of[o.name], chunks_done_of[o.name] = len(vision), 0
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
                chunks_done_of[o.name] += 1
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
    except BaseException as exc:
        # Interrupted (Ctrl-C, SIGTERM, a callback): stop our tasks and say how far each
        # recording got; a folder its task was writing has no completion marker (re-run).
        signals.hold()
        why = _interruption(exc, signals)
        with contextlib.suppress(Exception):
            for fs in futures_of.values():
                client.cancel([f for f in fs if not f.done()])
        if own_client:  # stop the workers first: then the folders are what they will stay
            _close(client, cluster)
            client = cluster = None
        for o in outcomes:
            if o.status != "pending":
                continue
            if own_client and run_is_complete(o.run_dir, o.opens, config):
                # its task wrote the marker while the batch was stopping
                o.status, o.reason = STATUS_OK, f"finished while the batch stopped ({why})"
                outcome_from_run_dir(o)
                continue
            k, m = chunks_done_of.get(o.name, 0), chunks_of.get(o.name, 0)
            where = f"{k} of {m} vision chunks done" if k else "before it started"
            o.status, o.reason = STATUS_INTERRUPTED, f"{why} ({where}); re-run to finish it"
        write_summary(outcomes, out_dir, time.perf_counter() - t_batch)
        raise
    finally:
        bar.close()
        if own_client:
            _close(client, cluster)
    write_summary(outcomes, out_dir, time.perf_counter() - t_batch)
    return outcomes
