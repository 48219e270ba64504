"""The run loop: a recording in, a run folder out (README "The run folder").

A run has two passes, so that it splits cleanly over a Dask cluster (pipeline/batch.py):

1. vision: :class:`pipeline.vision.VisionChain` on every frame (segmentation, carving,
   filtering, fitting, refinement from the silhouettes); frames are independent, so any
   chunk of them can run on any worker (:func:`vision_frames`).
2. :func:`estimate_sequence`: the stateful stages in frame order (moving average across
   frames, compliance identification, the warm-started PRBM, the observers).

Then :func:`pipeline.runfolder.finish_run` writes the run folder. :func:`run_recording` is
both passes on one machine. A frame that cannot be processed is kept as
``status="dropped"`` with its reason; the run goes on.
"""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Callable, Iterable, Sequence
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np

from pipeline.carving import default_threads
from pipeline.config import Config
from pipeline.estimators import build_estimators, smoothed_fits
from pipeline.interrupts import Interrupts
from pipeline.logger import Logger, NullLogger
from pipeline.logger.runlog import log_model, log_run_start, log_vision
from pipeline.progress import progress_bar
from pipeline.recording import open_recording
from pipeline.runfolder import (
    COMPLETE_MARKER,
    SequenceResult,
    claim_run_folder,
    finish_partial,
    finish_run,
)
from pipeline.types import FrameResult, LinkFit, VisionOutput
from pipeline.uncertainty import NuisancePool
from pipeline.vision import VisionChain, pooled_tip_covariance

_log = logging.getLogger("cathtrack")


def run_recording(
    recording_path,
    out_dir,
    config: Config | None = None,
    *,
    logger_factory: Callable[[Path, Config], Logger] | None = None,
    progress: bool = True,
    overwrite: bool = False,
    threads: int | None = None,
) -> dict:
    """Both passes on this machine, logging every stage; returns summary.json's content.

    Every whole-recording check (the recording, its backgrounds, the carving box, the rig)
    runs before the folder is touched. The folder is then locked for this run
    (:func:`pipeline.runfolder.claim_run_folder`: a second run into it is refused) and must
    be empty or new unless ``overwrite``, which clears its run files first. A caller's own
    ``logger_factory`` owns what is already in the folder (``cathtrack serve`` opens its MCAP
    there first): the contents are not checked then.

    Each frame's vision outcome is logged as the frame finishes (:func:`log_vision`, then the
    logger's ``end_frame``: its chunk is closed), the estimators' after the sequence pass. A
    run interrupted (SIGINT, SIGTERM, a second signal, an exception) closes its MCAP and
    writes results.csv and summary.json of the finished frames (``"status": "partial"``,
    vision rows only: the estimators need every frame), then re-raises
    (``KeyboardInterrupt``, ``SystemExit(128 + signum)``, the exception).

    ``threads`` (default ``[run] threads``; 0 = the cores): the vision pass on that many
    frames at once (:func:`_vision_pass`), the same files whatever the number; it does not
    enter the config (config.toml, the fingerprint), as the results do not depend on it.
    """
    config = config or Config()
    n_threads = vision_threads(config, threads)
    rec = open_run_recording(recording_path)  # a bad recording fails before the folder exists
    chain = VisionChain.from_recording(rec, config)  # backgrounds, carving box, rig: likewise
    out = Path(out_dir)
    t0 = _first_t_ns(rec)
    with claim_run_folder(out, overwrite=overwrite, check=logger_factory is None):
        # The logger's context closes the MCAP on errors and on SIGINT/SIGTERM (pipeline/logger).
        with (logger_factory or default_logger)(out, config) as logger, Interrupts() as stop:
            end_frame = getattr(logger, "end_frame", None)
            vision: list[VisionOutput] = []
            notes: list[str] = []
            try:
                log_run_start(logger, rec, config, recording_path, t0)  # /log's first line too
                notes = background_notes(rec, chain, logger)
                _preload(PASS2_MODULES)
                with _progress(rec, progress, "vision") as advance:
                    frames = _prefetched(rec)
                    outputs = _vision_pass(chain, frames, logger, n_threads)
                    # the tip covariance's nuisance terms pooled in frame order (the same
                    # whatever the threads; pipeline/vision.py pooled_tip_covariance)
                    pool = NuisancePool()
                    try:
                        for item, calls in outputs:
                            # A signal waits for the frame's end: a frame is logged whole or not
                            # at all, and an exception raised by the handler inside a compiled
                            # kernel would come out as numba's SystemError instead.
                            with stop.deferred():
                                if calls is None:  # one thread: the chain runs right here
                                    v = chain.process(item, logger)
                                else:  # a worker's output, its logging in the frame's order
                                    v = item
                                    calls.replay(logger)
                                v = pooled_tip_covariance(pool, v)
                                log_vision(logger, v)
                                vision.append(v)
                                if end_frame is not None:
                                    end_frame(v.t_ns)
                            advance()
                    finally:
                        outputs.close()  # waits for the frames in the workers (see there)
                        frames.close()  # stops and joins the reader thread (orderly exit)
                seq = estimate_sequence(rec, vision, config, logger=logger)
                seq.notes[:0] = notes
                for v, r in zip(vision, seq.results, strict=True):
                    log_model(logger, v, r)
                return finish_run(rec, recording_path, out, config, vision, seq, logger=logger)
            except BaseException as e:
                stop.hold()  # a second Ctrl-C waits until the folder is written
                if (out / COMPLETE_MARKER).exists():
                    raise  # the run had finished when the signal came
                _finish_interrupted(
                    rec, recording_path, out, config, vision, notes, logger, e, stop
                )
                if stop.signum is not None and not isinstance(e, KeyboardInterrupt | SystemExit):
                    # the signal came inside compiled code (pass 2), which turned it into
                    # another exception: the caller is told of the signal, as on any other path
                    stop.raise_signal_exception(e)
                raise


def _finish_interrupted(rec, recording_path, out, config, vision, notes, logger, exc, stop):
    """The partial run folder: the MCAP closed (with a metadata record saying so), then
    results.csv, summary.json and config.toml of the finished frames."""
    if stop.signum is not None:
        reason = f"interrupted by {signal.Signals(stop.signum).name}"
    else:
        reason = f"aborted: {type(exc).__name__}: {exc}"
    k, n = len(vision), len(rec)
    message = f"run {reason} after {k} of {n} frames: a partial run"
    _log.warning("%s: %s", rec.name, message)
    try:
        t = vision[-1].t_ns if vision else _first_t_ns(rec)
        logger.log(t, "error", message)
        meta = getattr(logger, "metadata", None)
        if meta is not None:  # replay reads it: a partial run's results.csv has vision rows only
            meta(PARTIAL_METADATA, {"frames_done": str(k), "frames": str(n), "reason": reason})
    except Exception:
        pass  # closing the file matters more than the last lines
    logger.close()
    seq = vision_sequence(rec, vision, config)
    seq.notes[:0] = [*notes, PARTIAL_NOTE]
    finish_partial(rec, recording_path, out, config, vision, seq, n, reason)


PARTIAL_METADATA = "cathtrack.partial"  # MCAP metadata record of an interrupted run
PARTIAL_NOTE = (
    "partial run: the model-based estimators (prbm_*, luenberger, ekf) are left out, they need "
    "every frame; results.csv holds the vision rows of the finished frames"
)


def background_notes(rec, chain: VisionChain, logger: Logger) -> list[str]:
    """How a learnt background was made and repaired, per camera: never silent (console,
    the MCAP's /log, summary.json's notes)."""
    out = chain.background_notes
    for message in out:
        _log.warning("%s: %s", rec.name, message)
        logger.log(_first_t_ns(rec), "warning", message)
    return out


def open_run_recording(recording_path):
    """The recording as a run reads it: bad frames are yielded as dropped, not raised, and
    without the simulator's truth masks (truth/masks/, or the fast store's mask messages),
    which no stage of a run reads: two more images a frame to decode (~10 ms a PNG pair,
    ~7 ms CPU in the fast store)."""
    rec = open_recording(recording_path, on_bad_frame="drop")
    if getattr(rec, "load_masks", False):
        rec.load_masks = False
    return rec


def vision_frames(
    recording_path, indices: Sequence[int], config: Config, logger: Logger | None = None
) -> list[VisionOutput]:
    """Pass 1 for the frames ``indices`` of a recording (a batch chunk, a protocol)."""
    rec = open_run_recording(recording_path)
    chain = VisionChain.from_recording(rec, config)
    return [chain.process(rec.frame(i), logger) for i in indices]


def estimate_sequence(
    rec,
    vision: Sequence[VisionOutput],
    config: Config,
    *,
    logger: Logger | None = None,
    threads: int | None = None,
) -> SequenceResult:
    """Pass 2, the stateful stages in frame order: smoothing, identification, PRBM, observers.

    ``rec`` is the opened recording (its catheter, base pose and frame rate). ``threads``
    (default ``[run] threads``, 0 = the cores): the estimators side by side, each over every
    frame in order on one thread (:func:`_step_estimators`); the same results.
    """
    log = logger or NullLogger()
    t0 = vision[0].t_ns if vision else 0
    notes: list[str] = []

    def note(message: str) -> None:  # e.g. identification impossible on a short recording
        _log.warning("%s: %s", rec.name, message)
        log.log(t0, "warning", message)
        notes.append(message)

    fits = smoothed_fits(vision, config, rec.T_world_base)
    model_in = [_model_input(v) for v in vision]
    has_field = [bool(np.all(np.isfinite(m.field_world_T))) for m in model_in]
    learnt: dict = {}
    estimators = []
    if not any(has_field):
        note(NO_FIELD_NOTE)
    else:  # frames without a field take no part in identification
        known = [f if ok else None for f, ok in zip(fits, has_field, strict=True)]
        estimators = build_estimators(rec, model_in, known, config, log=note, info=learnt)
    inputs = [_estimator_input(v, m, fit) for v, m, fit in zip(vision, model_in, fits, strict=True)]
    n = config.run.threads if threads is None else int(threads)
    steps = _step_estimators(estimators, inputs, n or default_threads())
    results = [
        _estimate_frame(
            v, fit, [(e.name, s[f]) for e, s in zip(estimators, steps, strict=True)], note
        )
        for f, (v, fit) in enumerate(zip(vision, fits, strict=True))
    ]
    noise = {k: learnt[k] for k in ("ekf_measurement_std_rad", "ekf_tip_std_m") if k in learnt}
    return SequenceResult(results, learnt.get("identification"), noise, notes)


def vision_sequence(rec, vision: Sequence[VisionOutput], config: Config) -> SequenceResult:
    """Pass 2 without the model-based estimators: the vision rows (after ``[fitting]
    moving_average``) of a partial run, and of its replay."""
    fits = smoothed_fits(vision, config, rec.T_world_base)
    results = [
        _estimate_frame(v, fit, [], lambda _m: None) for v, fit in zip(vision, fits, strict=True)
    ]
    return SequenceResult(results)


NO_FIELD_NOTE = (
    "the recording has no magnetic field: the model-based estimators (prbm_*, luenberger, "
    "ekf) are left out, vision only"
)


def _model_input(v: VisionOutput) -> VisionOutput:
    """What the model-based estimators see of a frame: its field, made unknown (NaN) when the
    field or the gradient force is not finite, so that they give no estimate there (their
    warm starts and observer states carry over to the next frame with a field) while vision
    keeps it."""
    F = v.gradient_force_world_N
    if np.all(np.isfinite(v.field_world_T)) and (F is None or np.all(np.isfinite(F))):
        return v
    return replace(v, field_world_T=np.full(3, np.nan), gradient_force_world_N=None)


def _estimator_input(v: VisionOutput, model_in: VisionOutput, fit: LinkFit | None):
    """What the estimators step on for a frame: (its model input, its fit). A suspect frame's
    vision is withheld from them (the observers reject it)."""
    if v.quality == "suspect":
        return replace(model_in, tip_refined_world=None), None
    return model_in, fit


def _step_estimators(estimators: Sequence, inputs: Sequence[tuple], threads: int) -> list:
    """Per estimator, per frame: ``(tip, joints, covariance or None)``, None (no estimate) or
    the ValueError it raised (one estimator failing does not stop the run).

    Each estimator steps through the frames in order, as it must (warm starts, observer
    states); they share nothing (each has its own model, pipeline/estimators.py), so
    ``threads`` run them side by side: the PRBMs' solves are nogil kernels. The EKF, the
    longest, goes first. An interrupt stops every estimator at its next frame.
    """

    stop = threading.Event()

    def run(est) -> list:
        out: list = []
        for model_in, fit in inputs:
            if stop.is_set():
                break
            try:
                tip = est.step(model_in, fit)
            except ValueError as e:
                out.append(e)
                continue
            if tip is None:
                out.append(None)
                continue
            out.append((tip, est.last.joints_world, getattr(est.last, "tip_covariance_m2", None)))
        return out

    if threads <= 1 or len(estimators) <= 1:
        return [run(e) for e in estimators]
    from concurrent.futures import ThreadPoolExecutor

    order = sorted(
        range(len(estimators)), key=lambda i: estimators[i].name not in ("ekf", "luenberger")
    )
    pool = ThreadPoolExecutor(
        min(threads, len(estimators)), thread_name_prefix="cathtrack-estimators"
    )
    try:
        futures = {i: pool.submit(run, estimators[i]) for i in order}
        return [futures[i].result() for i in range(len(estimators))]
    finally:
        stop.set()  # a no-op once they are done
        pool.shutdown(wait=True, cancel_futures=True)


def _estimate_frame(v: VisionOutput, fit: LinkFit | None, steps, note) -> FrameResult:
    """A frame's tips: vision's, and each estimator's step ``(name, outcome)`` of
    :func:`_step_estimators` (its error a note)."""
    tips: dict[str, np.ndarray] = {}
    joints: dict[str, np.ndarray] = {}
    covs: dict[str, np.ndarray] = {}
    if fit is not None:
        tips["vision"] = fit.tip_world
        if v.tip_cov_world_m2 is not None:
            covs["vision"] = v.tip_cov_world_m2
    for name, outcome in steps:
        if isinstance(outcome, ValueError):
            note(f"frame {v.index}: {name}: {outcome}")
        elif outcome is not None:
            tips[name], joints[name], cov = outcome
            if cov is not None:
                covs[name] = cov
    if "bigmag_tracker" in v.references:
        tips["bigmag_tracker"] = np.asarray(v.references["bigmag_tracker"])[-1]
    return FrameResult(
        index=v.index,
        t_ns=v.t_ns,
        status=v.status,
        reason=v.reason,
        tips_world=tips,
        truth_tip_world=v.truth_tip_world,
        timings_s=v.timings_s,
        metrics=v.metrics,
        joints_world=joints,
        quality=v.quality,
        quality_reason=v.quality_reason,
        tips_cov_world_m2=covs,
    )


def default_logger(out: Path, config: Config) -> Logger:
    """The MCAP logger of a run folder (``run.mcap``), or the do-nothing one if disabled."""
    if not config.logging.mcap:
        return NullLogger()
    from pipeline.logger.mcap import McapLogger

    return McapLogger(out / "run.mcap", config.logging)


def vision_threads(config: Config, threads: int | None = None) -> int:
    """The vision pass's thread count: ``threads``, else ``[run] threads``; 0 = the cores
    this process may run on. One with ``[tracking] warm_start``: a frame then starts from the
    one before, so frames cannot run side by side."""
    n = config.run.threads if threads is None else int(threads)
    if n < 0:
        raise ValueError(f"threads must be >= 0 (0 = all cores), got {n}")
    if n == 0:
        n = default_threads()
    return 1 if config.tracking.warm_start else max(1, n)


def _vision_pass(chain: VisionChain, frames: Iterable, logger: Logger, threads: int):
    """``(frame, None)`` per frame for one thread (the caller runs the chain), else
    ``(VisionOutput, FrameLog)`` in frame order from ``threads`` worker threads.

    Why threads: the fast store decodes a pair in a few ms, so a one-thread run leaves the
    second core idle; the chain's kernels (numba ``nogil``, OpenCV, the C++ carver) release
    the GIL. Each worker has its own chain (:meth:`_chain_copy`): nothing a frame leaves in a
    chain reaches another frame. A worker logs into a :class:`FrameLog`, which the caller
    replays on the run's logger in frame order, so run.mcap gets the same messages in the
    same order as from one thread. At most ``2 * threads`` frames are in flight. Leaving early
    (an interrupt, an error) cancels the frames not started and waits for those running.
    """
    if threads <= 1:
        for frame in frames:
            yield frame, None
        return
    import queue
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    idle: queue.SimpleQueue = queue.SimpleQueue()
    for c in [chain, *(_chain_copy(chain) for _ in range(threads - 1))]:
        idle.put(c)

    def work(frame):
        c = idle.get()  # never waits: as many chains as workers
        try:
            calls = FrameLog(logger)
            return c.process(frame, calls), calls
        finally:
            idle.put(c)

    pool = ThreadPoolExecutor(threads, thread_name_prefix="cathtrack-vision")
    pending: deque = deque()
    try:
        for frame in frames:
            pending.append(pool.submit(work, frame))
            if len(pending) >= 2 * threads:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    finally:
        for f in pending:
            f.cancel()
        pool.shutdown(wait=True, cancel_futures=True)


def _chain_copy(chain: VisionChain) -> VisionChain:
    """A second chain of the same config, rig, catheter and background (shared, read only:
    the background model is not rebuilt), with its own per-frame state."""
    return VisionChain.from_config(
        chain.config,
        chain.rig,
        chain.catheter,
        chain.T_world_base,
        chain.background,
        chain.cameras,
    )


class FrameLog:
    """A frame's logging calls, kept while a worker thread runs its chain and replayed later
    on the run's logger (:meth:`replay`) by the thread that owns it. ``wants_image`` is asked
    of that logger: with the frame's index, as the chain asks it, the answer depends on the
    index alone. Masks and points are copied: a later frame must not change what is logged."""

    def __init__(self, logger: Logger) -> None:
        self._logger = logger
        self.calls: list[tuple[str, tuple, dict]] = []

    def wants_image(self, t_ns: int, frame_index: int | None = None) -> bool:
        return self._logger.wants_image(t_ns, frame_index)

    def image(self, t_ns, camera, image, kind="image", frame_index=None) -> None:
        if kind == "mask":
            image = np.array(image, copy=True)
        self.calls.append(("image", (t_ns, camera, image, kind, frame_index), {}))

    def points(self, topic, t_ns, points_world) -> None:
        self.calls.append(("points", (topic, t_ns, np.array(points_world, copy=True)), {}))

    def __getattr__(self, name: str):
        if name.startswith("_"):
            raise AttributeError(name)

        def record(*args, **kwargs) -> None:
            self.calls.append((name, args, kwargs))

        return record

    def replay(self, logger: Logger) -> None:
        for name, args, kwargs in self.calls:
            getattr(logger, name)(*args, **kwargs)


# What pass 2 and the report import on first use (~1 s CPU in a new process: scipy.stats for
# the EKF's gate, scipy.optimize for the identification, matplotlib for the plots).
PASS2_MODULES = (
    "scipy.optimize",
    "scipy.stats",
    "matplotlib.figure",
    "matplotlib.backends.backend_agg",
)


def _preload(modules: Sequence[str]) -> None:
    """Import ``modules`` on a daemon thread while the vision pass runs, instead of on the
    serial path after it (an import is a module's code run once; a later import waits for it
    on the import lock, then finds it done). A failure is left for the real import to raise."""
    import importlib
    import sys

    todo = [m for m in modules if m not in sys.modules]
    if not todo:
        return

    def load() -> None:
        for m in todo:
            try:
                importlib.import_module(m)
            except Exception:
                pass

    threading.Thread(target=load, name="cathtrack-preload", daemon=True).start()


def _first_t_ns(rec) -> int:
    try:
        return int(rec.frame(0).t_ns) if len(rec) else 0
    except (ValueError, OSError):
        return 0


@contextmanager
def _progress(rec, enabled: bool, what: str):
    """A rich progress bar over the recording's frames on stderr (as batch's); yields the
    function that advances it. Nothing when disabled or when stderr is not a terminal."""
    from rich.console import Console

    console = Console(stderr=True)
    if not enabled or not console.is_terminal:
        yield lambda: None
        return
    from rich.markup import escape

    bar = progress_bar(console=console, transient=False)
    with bar:  # stopped on every exit, an interrupt included
        task = bar.add_task(escape(f"{rec.name}: {what}"), total=len(rec))
        yield lambda: bar.advance(task)


def _prefetched(items: Iterable, ahead: int = 3):
    """``items`` read by a background thread, up to ``ahead`` in advance, in order.

    Reading a frame is mostly PNG decoding (~37 ms a 1936x1216 pair), which releases the GIL:
    on a second core it overlaps the vision stages of the frame before. An exception of the
    reader is raised here, where the frame would have been; leaving early stops the reader.
    """
    import queue

    q: queue.Queue = queue.Queue(maxsize=ahead)
    stop = threading.Event()
    done = object()

    def put(x) -> bool:
        while not stop.is_set():
            try:
                q.put(x, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def read():
        try:
            for x in items:
                if not put((True, x)):
                    return
        except BaseException as e:  # handed to the consumer
            put((False, e))
            return
        put((True, done))

    t = threading.Thread(target=read, name="cathtrack-reader", daemon=True)
    t.start()
    try:
        while True:
            ok, x = q.get()
            if not ok:
                raise x
            if x is done:
                return
            yield x
    finally:
        stop.set()
        t.join(timeout=5.0)
