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
from collections.abc import Callable, Iterable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from pipeline.config import Config
from pipeline.estimators import build_estimators, smoothed_fits
from pipeline.logger import Logger, NullLogger
from pipeline.logger.runlog import log_estimates, log_run_start
from pipeline.recording import open_recording
from pipeline.runfolder import SequenceResult, finish_run
from pipeline.types import FrameResult, LinkFit, VisionOutput
from pipeline.vision import VisionChain

_log = logging.getLogger("cathtrack")


def run_recording(
    recording_path,
    out_dir,
    config: Config | None = None,
    *,
    logger_factory: Callable[[Path, Config], Logger] | None = None,
    progress: bool = True,
) -> dict:
    """Both passes on this machine, logging every stage; returns summary.json's content."""
    config = config or Config()
    rec = open_run_recording(recording_path)  # a bad recording fails before the folder exists
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # The logger's context closes the MCAP on errors and on SIGINT/SIGTERM (pipeline/logger).
    with (logger_factory or default_logger)(out, config) as logger:
        log_run_start(logger, rec, config, recording_path, _first_t_ns(rec))
        chain = VisionChain.from_recording(rec, config)
        frames = _progress(rec, progress, "vision", _prefetched(rec))
        vision = [chain.process(frame, logger) for frame in frames]
        seq = estimate_sequence(rec, vision, config, logger=logger)
        seq.notes[:0] = background_notes(rec, chain, logger)
        for v, r in zip(vision, seq.results, strict=True):
            log_estimates(logger, v, r)
        return finish_run(rec, recording_path, out, config, vision, seq)


def background_notes(rec, chain: VisionChain, logger: Logger) -> list[str]:
    """How a learnt background was made and repaired, per camera: never silent (console,
    the MCAP's /log, summary.json's notes)."""
    out = chain.background_notes
    for message in out:
        _log.warning("%s: %s", rec.name, message)
        logger.log(_first_t_ns(rec), "warning", message)
    return out


def open_run_recording(recording_path):
    """The recording as a run reads it: bad frames are yielded as dropped, not raised."""
    return open_recording(recording_path, on_bad_frame="drop")


def vision_frames(
    recording_path, indices: Sequence[int], config: Config, logger: Logger | None = None
) -> list[VisionOutput]:
    """Pass 1 for the frames ``indices`` of a recording (a batch chunk, a protocol)."""
    rec = open_run_recording(recording_path)
    chain = VisionChain.from_recording(rec, config)
    return [chain.process(rec.frame(i), logger) for i in indices]


def estimate_sequence(
    rec, vision: Sequence[VisionOutput], config: Config, *, logger: Logger | None = None
) -> SequenceResult:
    """Pass 2, the stateful stages in frame order: smoothing, identification, PRBM, observers.

    ``rec`` is the opened recording (its catheter, base pose and frame rate).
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
    results = [
        _estimate_frame(v, m, fit, estimators, note)
        for v, m, fit in zip(vision, model_in, fits, strict=True)
    ]
    noise = {k: learnt[k] for k in ("ekf_measurement_std_rad", "ekf_tip_std_m") if k in learnt}
    return SequenceResult(results, learnt.get("identification"), noise, notes)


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


def _estimate_frame(
    v: VisionOutput, model_in: VisionOutput, fit: LinkFit | None, estimators, note
) -> FrameResult:
    """Every estimator's tip for one frame; one estimator failing does not stop the run. A
    suspect frame's vision is withheld from the estimators (the observers reject it)."""
    tips: dict[str, np.ndarray] = {}
    joints: dict[str, np.ndarray] = {}
    covs: dict[str, np.ndarray] = {}
    if fit is not None:
        tips["vision"] = fit.tip_world
        if v.tip_cov_world_m2 is not None:
            covs["vision"] = v.tip_cov_world_m2
    if v.quality == "suspect":
        fit, model_in = None, replace(model_in, tip_refined_world=None)
    for est in estimators:
        try:
            tip = est.step(model_in, fit)
        except ValueError as e:
            note(f"frame {v.index}: {est.name}: {e}")
            continue
        if tip is not None:
            tips[est.name] = tip
            joints[est.name] = est.last.joints_world
            cov = getattr(est.last, "tip_covariance_m2", None)
            if cov is not None:
                covs[est.name] = cov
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


def _first_t_ns(rec) -> int:
    try:
        return int(rec.frame(0).t_ns) if len(rec) else 0
    except (ValueError, OSError):
        return 0


def _progress(rec, enabled: bool, what: str, items: Iterable):
    if not enabled:
        yield from items
        return
    from tqdm import tqdm

    yield from tqdm(items, total=len(rec), desc=f"{rec.name}: {what}", unit="frame")


def _prefetched(items: Iterable, ahead: int = 3):
    """``items`` read by a background thread, up to ``ahead`` in advance, in order.

    Reading a frame is mostly PNG decoding (~37 ms a 1936x1216 pair), which releases the GIL:
    on a second core it overlaps the vision stages of the frame before. An exception of the
    reader is raised here, where the frame would have been; leaving early stops the reader.
    """
    import queue
    import threading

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
