"""The run loop: a recording in, a run folder out (DESIGN.md, "Run folder").

A run has two passes, so that it splits cleanly over a Dask cluster (pipeline/batch.py):

1. :func:`vision_frames`: the frame-independent stages (segmentation, carving, filtering,
   fitting, then the tip and centreline refined from the silhouettes), one frame at a time;
   any chunk of frames can run on any worker.
2. :func:`estimate_sequence`: the stateful stages in frame order (moving average across frames,
   compliance identification, the warm-started PRBM, the observers).

:func:`finish_run` writes the run folder (run.mcap, results.csv, summary.json, config.toml).
:func:`run_recording` is both passes on one machine. A frame that cannot be processed is
kept as ``status="dropped"`` with its reason; the run goes on.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import time
from collections.abc import Callable, Iterable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from calibration.rig import atomic_write_text
from pipeline.carving import Grid, carve
from pipeline.centreline import CentrelineRefinement, refine_centreline
from pipeline.config import Config
from pipeline.estimators import build_estimators
from pipeline.filtering import filter_cloud
from pipeline.fitting import (
    JointMovingAverage,
    fit_links,
    linkfit_from_centreline,
    linkfit_from_joints,
    with_tip,
)
from pipeline.logger import Logger, NullLogger
from pipeline.logger.mcap import as_logged_points
from pipeline.logger.runlog import log_frame_outcome, log_run_start, versions
from pipeline.logger.topics import CENTRELINE_REFINED_TOPIC, SHAPE_COLORS, TIP_REFINED_TOPIC
from pipeline.metrics import axis_stats_mm, error_stats_mm
from pipeline.recording import open_recording
from pipeline.report import write_run_report
from pipeline.segmentation import BackgroundModel, segment
from pipeline.tip import TipRefinement, refine_tip
from pipeline.types import Cloud, Frame, FrameResult, LinkFit

RUN_FORMAT = "cathtrack-run/1"
_log = logging.getLogger("cathtrack")
# DESIGN.md's shape topics: the first estimator of each list that the run has is drawn.
SHAPE_TOPICS = (
    (
        "/prbm/shape",
        ("prbm_identified", "prbm_cubic", "prbm_physics", "prbm_initial"),
        (1.0, 0.5, 0.1, 1.0),
    ),
    ("/observer/shape", ("ekf", "luenberger"), (0.9, 0.2, 0.9, 1.0)),
)


@dataclass(frozen=True)
class VisionOutput:
    """What the frame-independent stages keep of one frame (small and picklable)."""

    index: int
    t_ns: int
    status: str
    reason: str
    field_world_T: np.ndarray
    gradient_force_world_N: np.ndarray | None = None
    fit: LinkFit | None = None
    cloud_world: np.ndarray | None = None  # filtered cloud, float32 (N, 3) m
    tip_refined_world: np.ndarray | None = None  # the silhouettes' tip (pipeline/tip.py), if any
    # the centreline refined against the silhouettes (pipeline/centreline.py), if any
    centerline_refined_world: np.ndarray | None = None
    truth_tip_world: np.ndarray | None = None
    truth_centerline_world: np.ndarray | None = None
    references: dict = field(default_factory=dict)
    timings_s: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)


class _Timer:
    """Per-stage wall time of one frame (benchmarks and summary.json; never asserted)."""

    def __init__(self) -> None:
        self.s: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.s[stage] = self.s.get(stage, 0.0) + time.perf_counter() - t0


@dataclass
class Stages:
    """Everything the per-frame steps need, built once per recording."""

    config: Config
    rec: object
    grid: Grid
    background: BackgroundModel
    logger: Logger


def open_run_recording(recording_path, config: Config):
    """The recording as a run reads it: bad frames are yielded as dropped, not raised."""
    return open_recording(recording_path, on_bad_frame="drop")


def make_stages(rec, config: Config, logger: Logger) -> Stages:
    """What the per-frame steps need, built once per recording (grid, background model)."""
    c = config.carving
    return Stages(
        config=config,
        rec=rec,
        grid=Grid(np.array(c.lo_m), np.array(c.hi_m), c.voxel_m),
        background=BackgroundModel.from_recording(rec, config.segmentation),
        logger=logger,
    )


# ----------------------------------------------------------------------------- pass 1: vision


def _gradient_force(frame: Frame) -> np.ndarray | None:
    keys = ("F_x", "F_y", "F_z")
    if all(k in frame.extra for k in keys):
        return np.array([frame.extra[k] for k in keys], dtype=np.float64)
    return None


def _dropped(frame: Frame, reason: str, timer: _Timer | None = None) -> VisionOutput:
    return VisionOutput(
        index=frame.index,
        t_ns=frame.t_ns,
        status="dropped",
        reason=reason,
        field_world_T=np.asarray(frame.field_world_T, dtype=np.float64),
        truth_tip_world=None if frame.truth is None else frame.truth.tip_world,
        timings_s={} if timer is None else dict(timer.s),
    )


def _step_segment(frame: Frame, st: Stages, timer: _Timer):
    with timer("segmentation"):
        sil = segment(frame.images, st.background.for_frame(frame), st.config.segmentation)
    log = st.logger
    if log.wants_image(frame.t_ns, frame.index):  # images are heavy: every k-th frame only
        for cam, image in frame.images.items():
            log.image(frame.t_ns, cam, image, kind="image", frame_index=frame.index)
            log.image(frame.t_ns, cam, sil.masks[cam], kind="mask", frame_index=frame.index)
    return sil


def log_frame_images(frame: Frame, st: Stages) -> None:
    """Segment a frame again and log its images and masks, as :func:`_step_segment` does, for
    a pass that did not log them: batch runs, whose vision stages ran on workers without a
    logger. Only frames the logger wants images of (every ``image_every``-th); a frame that
    cannot be read or segmented is skipped (the run already recorded why)."""
    if frame.status != "ok" or not frame.images:
        return
    if not st.logger.wants_image(frame.t_ns, frame.index):
        return
    try:
        _step_segment(frame, st, _Timer())
    except ValueError:
        pass


def _step_carve(frame: Frame, sil, st: Stages, timer: _Timer) -> Cloud:
    c = st.config.carving
    cameras = [st.rec.rig.cameras[name] for name in st.rec.cameras]
    masks = [sil.masks[name] for name in st.rec.cameras]
    with timer("carving"):
        cloud = carve(
            masks, cameras, st.grid, rule=c.rule, outside=c.outside, threads=c.threads or None
        )
    st.logger.points("/carving/points", frame.t_ns, cloud.points_world)
    return cloud


def _step_filter(frame: Frame, cloud: Cloud, st: Stages, timer: _Timer) -> Cloud:
    with timer("filtering"):
        filtered = filter_cloud(cloud, st.config.filtering, st.rec.T_world_base, st.rec.catheter)
    # The fitter sees the cloud as the MCAP stores it (float32), so replay gives the same numbers.
    filtered = replace(filtered, points_world=as_logged_points(filtered.points_world))
    st.logger.points("/filter/points", frame.t_ns, filtered.points_world)
    return filtered


def _step_fit(frame: Frame, cloud: Cloud, st: Stages, timer: _Timer) -> LinkFit:
    with timer("fitting"):
        return fit_links(cloud, st.config.fitting, st.rec.T_world_base, st.rec.catheter)


def _step_refine(frame: Frame, fit: LinkFit, sil, st: Stages, timer: _Timer):
    """The magnet's pose and the body's centreline from the silhouettes: the carved cloud is
    limited by its voxels and the two-view phantom, the silhouettes by a pixel (~0.07 mm).
    Returns (fit, tip or None, centreline or None); what the silhouettes do not support keeps
    the carved fit (logged, frame kept)."""
    if sil is None:
        return fit, None, None
    fit, tip, cl, reasons = refine_fit(
        fit, sil.masks, st.rec.rig.cameras, st.rec, st.config.fitting, timer=timer
    )
    for why in reasons:
        st.logger.log(frame.t_ns, "warning", f"frame {frame.index}: {why}")
    return fit, tip, cl


def refine_fit(
    fit: LinkFit, masks, cameras, rec, fitting, timer: _Timer | None = None
) -> tuple[LinkFit, TipRefinement | None, CentrelineRefinement | None, list[str]]:
    """The fit refined from the silhouettes as ``[fitting] refine_tip`` and
    ``refine_centreline`` ask: the magnet's pose (pipeline/tip.py), then the body's centreline
    joined to it (pipeline/centreline.py), then the chain placed on that centreline.
    Returns (fit, TipRefinement or None, CentrelineRefinement or None, reasons for what was
    not refined); never raises on what the silhouettes do not support."""
    timer = timer or _Timer()
    tip = cl = None
    tip_error = cl_error = None
    cat = rec.catheter
    has_magnet = cat.magnet_length_m > 0 and cat.magnet_radius_m > 0
    if fitting.refine_tip and has_magnet:
        try:
            with timer("tip"):
                tip = refine_tip(fit, masks, cameras, cat)
        except ValueError as e:
            tip_error = f"tip not refined: {e}"
    refined = fit
    if fitting.refine_centreline and fit.centerline_world is not None:
        try:
            with timer("centreline"):
                if tip_error is not None:
                    # the carved fit's magnet can start the outline fit too far off (its axis
                    # is the body's end tangent, which the phantom bends), and another part of
                    # the body may cross the magnet's outline: refine the body first, restart
                    # the magnet from its end, off the body's image, then join the two
                    cl = refine_centreline(fit.centerline_world, masks, cameras, cat)
                    try:
                        tip, tip_error = _tip_off_the_body(masks, cameras, cat, cl), None
                    except ValueError as e:
                        tip_error += f"; nor off the body: {e}"
                start = fit.centerline_world if cl is None else cl.centerline_world
                magnet = None if tip is None else (tip.tip_world, tip.direction_world)
                cl = refine_centreline(start, masks, cameras, cat, magnet=magnet)
                refined = linkfit_from_centreline(cl.centerline_world, fitting, rec.T_world_base)
        except ValueError as e:
            cl, cl_error = None, f"centreline not refined: {e}"
    if cl is None and tip is not None:
        refined = with_tip(fit, tip.tip_world, rec.T_world_base)
    return refined, tip, cl, [r for r in (tip_error, cl_error) if r is not None]


def _tip_off_the_body(masks, cameras, cat, cl: CentrelineRefinement) -> TipRefinement:
    """The magnet's pose fitted from the refined body's end (the magnet continues its
    tangent), without the outline points on the body's image (all but its last stretch, which
    joins the magnet and is handled by pipeline/tip.py). Raises ValueError as refine_tip."""
    C = cl.centerline_world
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C, axis=0), axis=1))])
    body = C[s <= s[-1] - cat.magnet_length_m - 2.0 * cat.magnet_radius_m]
    # start from the refined body's end: the magnet continues its tangent
    end = C[s <= s[-1] - cat.magnet_length_m]
    u = end[-1] - end[-3]
    start = linkfit_from_joints(
        np.stack([end[-1], end[-1] + cat.magnet_length_m * u / np.linalg.norm(u)])
    )
    # the misfit that marks a pose stuck on the wrong outline (0.6 px for clean masks) scales
    # with the outline's own scatter, which the body's band measures
    edge = max((v for v in cl.edge_noise_px.values() if np.isfinite(v)), default=0.3)
    return refine_tip(
        start, masks, cameras, cat, occluders_world=body, max_rms_px=max(0.6, 2.0 * edge)
    )


def vision_step(frame: Frame, st: Stages) -> VisionOutput:
    """Segmentation -> carving -> filtering -> fitting -> refinement from the silhouettes for
    one frame; never raises on bad data."""
    timer = _Timer()
    if frame.status != "ok":
        return _dropped(frame, frame.reason)
    if not np.all(np.isfinite(frame.field_world_T)):
        return _dropped(frame, f"frame {frame.index}: non-finite field {frame.field_world_T}")
    force = _gradient_force(frame)
    if force is not None and not np.all(np.isfinite(force)):
        return _dropped(frame, f"frame {frame.index}: non-finite gradient force {force}")
    try:
        sil = None
        if frame.cloud_world is not None:  # readers that deliver clouds (BigMag tracker CSV)
            cloud = Cloud(np.asarray(frame.cloud_world, dtype=np.float64), voxel_m=st.grid.voxel_m)
            st.logger.points("/carving/points", frame.t_ns, cloud.points_world)
            n_carved = len(cloud)
        else:
            sil = _step_segment(frame, st, timer)
            cloud = _step_carve(frame, sil, st, timer)
            n_carved = len(cloud)
        cloud = _step_filter(frame, cloud, st, timer)
        fit = _step_fit(frame, cloud, st, timer)
        fit, ref, cl = _step_refine(frame, fit, sil, st, timer)
    except ValueError as e:  # stages raise ValueError on data they cannot use
        st.logger.log(frame.t_ns, "warning", f"frame {frame.index} dropped: {e}")
        return _dropped(frame, f"frame {frame.index}: {e}", timer)
    metrics = {
        "n_carved": float(n_carved),
        "n_filtered": float(len(cloud)),
        "fit_residual_rms_m": fit.residual_rms_m,
    }
    if frame.cloud_world is None:
        metrics.update({f"quality_{k}": float(v) for k, v in sil.quality.items()})
    if ref is not None:
        metrics["tip_refine_rms_px"] = float(max(ref.rms_px.values()))
        metrics["tip_refine_shift_mm"] = float(ref.shift_m * 1e3)
    if cl is not None:
        metrics["centreline_refine_rms_px"] = float(max(cl.rms_px.values()))
        metrics["centreline_refine_shift_mm"] = float(cl.shift_rms_m * 1e3)
    return VisionOutput(
        index=frame.index,
        t_ns=frame.t_ns,
        status="ok",
        reason="",
        field_world_T=np.asarray(frame.field_world_T, dtype=np.float64),
        gradient_force_world_N=_gradient_force(frame),
        fit=fit,
        cloud_world=cloud.points_world.astype(np.float32),
        tip_refined_world=None if ref is None else np.asarray(ref.tip_world, dtype=np.float64),
        centerline_refined_world=None if cl is None else cl.centerline_world,
        truth_tip_world=None if frame.truth is None else frame.truth.tip_world,
        truth_centerline_world=None if frame.truth is None else frame.truth.centerline_world,
        references=dict(frame.references),
        timings_s=dict(timer.s),
        metrics=metrics,
    )


def vision_frames(
    recording_path, indices: Sequence[int], config: Config, logger: Logger | None = None
) -> list[VisionOutput]:
    """The frame-independent stages for the frames ``indices`` of a recording (a batch chunk)."""
    rec = open_run_recording(recording_path, config)
    st = make_stages(rec, config, logger or NullLogger())
    return [vision_step(rec.frame(i), st) for i in indices]


# ----------------------------------------------------------------------------- pass 2: estimators


def estimate_sequence(
    recording_path,
    vision: Sequence[VisionOutput],
    config: Config,
    *,
    logger: Logger | None = None,
    info: dict | None = None,
) -> list[FrameResult]:
    """The stateful stages in frame order: smoothing, identification, PRBM, observers.

    ``info``, if given, receives what the run learnt besides the frames: the identified
    compliance (``"identification"``) and notes such as a skipped identification
    (``"notes"``); :func:`finish_run` writes them into the run folder.
    """
    rec = open_run_recording(recording_path, config)
    fits = _smooth(vision, config, rec.T_world_base)
    log = logger or NullLogger()
    t0 = vision[0].t_ns if vision else 0
    info = {} if info is None else info
    info.setdefault("notes", [])

    def note(message: str) -> None:  # e.g. identification impossible on a short recording
        _log.warning("%s: %s", rec.name, message)
        log.log(t0, "warning", message)
        info["notes"].append(message)

    estimators = build_estimators(rec, vision, fits, config, log=note, info=info)
    results = []
    for v, fit in zip(vision, fits, strict=True):
        tips: dict[str, np.ndarray] = {}
        if fit is not None:
            tips["vision"] = fit.tip_world
        joints: dict[str, np.ndarray] = {}
        for est in estimators:
            try:
                tip = est.step(v, fit)
            except ValueError as e:  # one estimator failing on a frame does not stop the run
                note(f"frame {v.index}: {est.name}: {e}")
                continue
            if tip is not None:
                tips[est.name] = tip
                joints[est.name] = est.last.joints_world
        if "bigmag_tracker" in v.references:
            tips["bigmag_tracker"] = np.asarray(v.references["bigmag_tracker"])[-1]
        results.append(
            FrameResult(
                index=v.index,
                t_ns=v.t_ns,
                status=v.status,
                reason=v.reason,
                tips_world=tips,
                truth_tip_world=v.truth_tip_world,
                timings_s=v.timings_s,
                metrics=v.metrics,
                joints_world=joints,
            )
        )
    return results


def _smooth(vision: Sequence[VisionOutput], config: Config, T_world_base) -> list[LinkFit | None]:
    """Moving average of the fitted joints across frames (causal or centred, FittingConfig)."""
    fits = [v.fit if v.status == "ok" else None for v in vision]
    f = config.fitting
    if f.moving_average <= 1:
        return fits
    return JointMovingAverage(f.moving_average, f.moving_average_mode, T_world_base).filter(fits)


# ----------------------------------------------------------------------------- run folder


def fingerprint(recording_path, config: Config) -> str:
    """Identity of a run's inputs: the recording's files (names, sizes, mtimes) and the config."""
    h = hashlib.sha256(config.to_toml().encode())
    root = Path(recording_path)
    if root.is_file():  # a single-file recording and its sidecars (x.csv, x.bigmag.yaml, x.npz)
        files = sorted(p for p in root.parent.glob(f"{root.stem}.*") if p.is_file())
        root = root.parent
    else:
        files = sorted(p for p in root.rglob("*") if p.is_file())
    for p in files:
        s = p.stat()
        h.update(f"{p.relative_to(root)}:{s.st_size}:{s.st_mtime_ns}\n".encode())
    return h.hexdigest()


def run_is_complete(out_dir, recording_path, config: Config) -> bool:
    """True when ``out_dir`` holds a finished run of the same recording and config."""
    try:
        summary = json.loads((Path(out_dir) / "summary.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return False
    return summary.get("fingerprint") == fingerprint(recording_path, config) and all(
        (Path(out_dir) / name).exists() for name in ("results.csv", "config.toml")
    )


RESULT_COLUMNS = [
    "frame", "t_ns", "estimator", "status", "reason",
    "tip_x_m", "tip_y_m", "tip_z_m", "err_x_mm", "err_y_mm", "err_z_mm", "err_mm",
]  # fmt: skip


def results_csv(results: Iterable[FrameResult], estimators: Sequence[str]) -> str:
    """One row per frame and estimator; errors where truth exists (mm)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(RESULT_COLUMNS)
    for r in results:
        truth = r.truth_tip_world
        for name in estimators:
            tip = r.tips_world.get(name)
            if tip is None:
                status = "dropped"
                reason = r.reason or f"{name}: no estimate"
                w.writerow([r.index, r.t_ns, name, status, reason] + [""] * 7)
                continue
            tip = np.asarray(tip, dtype=np.float64)
            row = [r.index, r.t_ns, name, "ok", ""] + [repr(float(x)) for x in tip]
            if truth is not None:
                d = (tip - np.asarray(truth)) * 1e3
                row += [repr(float(x)) for x in d] + [repr(float(np.linalg.norm(d)))]
            else:
                row += [""] * 4
            w.writerow(row)
    return buf.getvalue()


def estimator_names(results: Sequence[FrameResult]) -> list[str]:
    """Estimators in order of first appearance: the column order of results.csv."""
    names: list[str] = []
    for r in results:
        for k in r.tips_world:
            if k not in names:
                names.append(k)
    return names


def summarize(recording_name: str, results: Sequence[FrameResult], fp: str) -> dict:
    """summary.json: frames, drops with reasons, tip error statistics per estimator, timings."""
    names = estimator_names(results)
    errors = {}
    for name in names:
        diffs = [
            np.asarray(r.tips_world[name]) - np.asarray(r.truth_tip_world)
            for r in results
            if name in r.tips_world and r.truth_tip_world is not None
        ]
        if diffs:
            d = np.asarray(diffs)
            errors[name] = error_stats_mm(np.linalg.norm(d, axis=1)) | axis_stats_mm(d)
    stages = sorted({k for r in results for k in r.timings_s})
    timings = {}
    for s in stages:
        t = np.array([r.timings_s[s] for r in results if s in r.timings_s])
        timings[s] = {
            "median_ms": float(np.median(t) * 1e3),
            "mean_ms": float(t.mean() * 1e3),
            "n": int(t.size),
        }
    ok = [r for r in results if r.status == "ok"]
    return {
        "format": RUN_FORMAT,
        "recording": recording_name,
        "fingerprint": fp,
        "frames": len(results),
        "processed": len(ok),
        "dropped": [{"frame": r.index, "reason": r.reason} for r in results if r.status != "ok"],
        "estimators": names,
        "tip_error": errors,
        "timings": timings,
        "versions": versions(),
    }


def log_estimates(logger: Logger, v: VisionOutput, r: FrameResult, *, cloud: bool = False) -> None:
    """Per-frame outputs of pass 2: field and result (what replay needs), fitted links,
    estimator shapes, tips and errors, truth, timings. ``cloud``: also the filtered cloud
    (batch runs, whose pass 1 ran on workers without a logger)."""
    t = v.t_ns
    log_frame_outcome(logger, v, r, cloud=cloud)
    if v.tip_refined_world is not None:  # an image-stage output replay cannot recompute
        x, y, z = (float(c) for c in v.tip_refined_world)
        logger.scalars(TIP_REFINED_TOPIC, t, {"tip_x_m": x, "tip_y_m": y, "tip_z_m": z})
    if v.centerline_refined_world is not None:  # likewise (stored as float64: exact)
        logger.shape(
            CENTRELINE_REFINED_TOPIC,
            t,
            v.centerline_refined_world,
            color=SHAPE_COLORS[CENTRELINE_REFINED_TOPIC],
        )
    if v.fit is not None:
        logger.shape("/fit/links", t, v.fit.joints_world, color=(0.1, 0.8, 0.2, 1.0))
        logger.scalars("/fit/metrics", t, _fit_metrics(v.fit))
    for topic, names, color in SHAPE_TOPICS:
        name = next((n for n in names if n in r.joints_world), None)
        if name is not None:
            logger.shape(topic, t, r.joints_world[name], color=color)
    if v.truth_centerline_world is not None:
        logger.shape("/truth/shape", t, v.truth_centerline_world, color=(1.0, 1.0, 1.0, 0.8))
    tip = {}
    for name, p in r.tips_world.items():
        tip.update(
            {f"{name}_x_m": float(p[0]), f"{name}_y_m": float(p[1]), f"{name}_z_m": float(p[2])}
        )
        if r.truth_tip_world is not None:
            tip[f"{name}_err_mm"] = float(np.linalg.norm(np.asarray(p) - r.truth_tip_world) * 1e3)
    logger.scalars("/tip", t, tip)
    logger.scalars("/timing", t, {f"{k}_ms": 1e3 * s for k, s in r.timings_s.items()})
    if r.status != "ok":
        logger.log(t, "warning", f"frame {r.index} dropped: {r.reason}")


def _fit_metrics(fit: LinkFit) -> dict[str, float]:
    m = {
        "curvature_global_per_m": fit.curvature_global_per_m,
        "tip_x_m": fit.tip_x_m,
        "tip_d_m": fit.tip_d_m,
        "tip_alpha_deg": float(np.degrees(fit.tip_alpha_rad)),
        "residual_rms_mm": fit.residual_rms_m * 1e3,
    }
    for i, (a, b) in enumerate(np.degrees(fit.theta)):
        m[f"theta{i}_x_deg"], m[f"theta{i}_y_deg"] = float(a), float(b)
    return m


def _refinement_summary(vision: Sequence[VisionOutput]) -> dict:
    """How many tracked frames the silhouettes refined (tip, centreline), and the medians of
    their misfits (px): a run whose frames fall back to the carved fit shows it here."""
    ok = [v for v in vision if v.status == "ok"]
    out: dict = {"frames_ok": len(ok)}
    for what in ("tip", "centreline"):
        rms = [
            v.metrics[f"{what}_refine_rms_px"] for v in ok if f"{what}_refine_rms_px" in v.metrics
        ]
        out[what] = len(rms)
        out[f"{what}_rms_px_median"] = float(np.median(rms)) if rms else None
    return out


def finish_run(
    recording_path,
    out_dir,
    config: Config,
    vision: Sequence[VisionOutput],
    results: Sequence[FrameResult],
    *,
    logger: Logger | None = None,
    info: dict | None = None,
) -> dict:
    """Write results.csv, summary.json, config.toml (and the identified compliance.yaml)
    atomically; returns the summary. ``info`` comes from :func:`estimate_sequence`."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rec = open_run_recording(recording_path, config)
    summary = summarize(rec.name, results, fingerprint(recording_path, config))
    info = info or {}
    summary["notes"] = list(info.get("notes", []))
    summary["refined"] = _refinement_summary(vision)
    if "identification" in info:
        ident = info["identification"]
        summary["identification"] = {
            "model": ident.model,
            "delay_frames": int(ident.delay_frames),
            "cond": float(ident.cond),
            "frames_used": int(ident.frames_used),
            "linear_Nm_per_rad": np.asarray(ident.linear_Nm_per_rad).tolist(),
        }
        for key in ("ekf_measurement_std_rad", "ekf_tip_std_m"):
            if key in info:
                summary["identification"][key] = info[key]
        # Reusable in later runs: [prbm] compliance_file = "<run>/compliance.yaml".
        ident.save(out / "compliance.yaml")
    atomic_write_text(out / "config.toml", config.to_toml())
    atomic_write_text(out / "results.csv", results_csv(results, summary["estimators"]))
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, allow_nan=True) + "\n")
    if config.report:
        write_run_report(out)  # report.html + plots, from the files just written
    return summary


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
    out = Path(out_dir)
    rec = open_run_recording(
        recording_path, config
    )  # a bad recording fails before the run folder exists
    out.mkdir(parents=True, exist_ok=True)
    # The logger's context closes the MCAP on errors and on SIGINT/SIGTERM (pipeline/logger).
    with (logger_factory or default_logger)(out, config) as logger:
        log_run_start(logger, rec, config, recording_path, _first_t_ns(rec))
        st = make_stages(rec, config, logger)
        frames = _prefetched(rec)
        vision = [vision_step(frame, st) for frame in _progress(rec, progress, "vision", frames)]
        info: dict = {}
        results = estimate_sequence(recording_path, vision, config, logger=logger, info=info)
        for v, r in zip(vision, results, strict=True):
            log_estimates(logger, v, r)
        summary = finish_run(recording_path, out, config, vision, results, logger=logger, info=info)
    return summary


def _first_t_ns(rec) -> int:
    try:
        return int(rec.frame(0).t_ns) if len(rec) else 0
    except (ValueError, OSError):
        return 0


def default_logger(out: Path, config: Config) -> Logger:
    """The MCAP logger of a run folder (``run.mcap``), or the do-nothing one if disabled."""
    if not config.logging.mcap:
        return NullLogger()
    from pipeline.logger.mcap import McapLogger

    return McapLogger(out / "run.mcap", config.logging)


def _progress(rec, enabled: bool, what: str, items=None):
    items = rec if items is None else items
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
