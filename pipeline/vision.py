"""The vision chain, once: segmentation -> carving -> filtering -> fitting -> refinement.

Every caller that turns a frame into a vision measurement goes through :class:`VisionChain`:
``cathtrack run`` and ``batch`` (pipeline/run.py, pipeline/batch.py), ``serve``, the
``validate`` protocols, ``replay`` where it re-runs the fit, and ``benchmarks/pipeline.py``.
So what the benchmark times and what the validation measures is the chain that runs.

The chain is built once per recording (or camera set) from the config; ``process(frame)``
never raises on bad data: a frame it cannot use comes back ``status="dropped"`` with a reason.
Its steps are public too (``segment``, ``carve``, ``filter``, ``fit``, ``refine``) for the
protocols that perturb what flows between them (noise on the cloud, on the outline).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import Executor, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from pipeline.carving import Grid, carve
from pipeline.centerline import CenterlineRefinement, refine_centerline
from pipeline.config import Config, FittingConfig, QualityConfig
from pipeline.filtering import filter_cloud
from pipeline.fitting import fit_links, linkfit_from_centerline, linkfit_from_joints, with_tip
from pipeline.logger import Logger, NullLogger
from pipeline.logger.mcap import as_logged_points
from pipeline.quality import Assessment, assess, mask_box, tip_reach_m, with_uncertainty
from pipeline.segmentation import BackgroundModel, segment, segment_one, tube_prior
from pipeline.segmentation.core import SIGMA_FLOOR_DN
from pipeline.segmentation.stats import grey_u8, mono
from pipeline.tip import TipRefinement, outline_misfit_ratio, refine_tip
from pipeline.tip_views import tip_from_images
from pipeline.types import Catheter, Cloud, Frame, LinkFit, Silhouettes, VisionOutput
from pipeline.uncertainty import NuisancePool, jitter_excess_m, length_nuisance


class StageTimer:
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


@dataclass(frozen=True)
class Refinement:
    """The fit after the silhouettes refined it, and what they gave (None: not refined)."""

    fit: LinkFit
    tip: TipRefinement | None = None
    centerline: CenterlineRefinement | None = None
    reasons: tuple[str, ...] = ()  # why a refinement was not made


@dataclass(frozen=True)
class VisionTrace:
    """What flowed between the stages of one frame (the validation protocols read it)."""

    silhouettes: Silhouettes | None
    carved: Cloud | None  # None on a warm-started frame (no cloud: refined from the last)
    filtered: Cloud | None
    fit: LinkFit  # the cloud's fit (or the previous frame's shape), before refinement
    refinement: Refinement | None


class _Dropped(ValueError):
    """A frame the chain cannot use, with the reason that goes into results.csv."""


@dataclass
class VisionChain:
    """The frame-independent stages of one camera set, built once from the config."""

    config: Config
    rig: object | None  # calibration.Rig; None for recordings that deliver clouds
    cameras: Sequence[str]
    catheter: Catheter
    T_world_base: np.ndarray
    background: BackgroundModel | None = None
    grid: Grid = field(init=False)

    def __post_init__(self) -> None:
        c = self.config.carving
        self.grid = Grid(np.array(c.lo_m), np.array(c.hi_m), c.voxel_m)
        self.cameras = list(self.cameras)
        self._track: _Track | None = None  # the last good frame ([tracking] warm_start)
        self._coarse_bg: dict = {}  # (camera, id, f) -> (background, its block means)
        # tracked frames' masks: two buffers a camera, lent in turn, each with the box it was
        # last written in (:meth:`_lend_masks`)
        self._mask_pool: dict[str, list] = {}
        self._mask_turn = 0
        self._camera_pool = None  # [tracking] camera_threads' threads, made on first use

    @classmethod
    def from_config(
        cls,
        config: Config,
        rig,
        catheter: Catheter,
        T_world_base: np.ndarray,
        background: BackgroundModel | None = None,
        cameras: Sequence[str] | None = None,
    ) -> VisionChain:
        """A chain for a rig and catheter; ``background`` is required to segment images."""
        names = list(cameras) if cameras is not None else list(getattr(rig, "cameras", {}) or [])
        if background is not None and rig is not None and not background.priors:
            # the tube's image width and base in each view, which segmentation uses to keep
            # the catheter (a model learnt from a recording carries them already)
            priors = tube_prior(rig, catheter, T_world_base)
            background = BackgroundModel(background.backgrounds, background.notes, priors)
        return cls(config, rig, names, catheter, np.asarray(T_world_base, float), background)

    @classmethod
    def from_recording(cls, rec, config: Config, *, background: bool = True) -> VisionChain:
        """A chain for an opened recording: its rig, catheter, base pose and background model
        (its background images, else learnt from its first frames; ``background=False`` for
        callers that only fit clouds, such as replay)."""
        bg = None
        if background and getattr(rec, "rig", None) is not None:
            bg = BackgroundModel.from_recording(rec, config.segmentation)
        return cls(config, rec.rig, list(rec.cameras), rec.catheter, rec.T_world_base, bg)

    @property
    def background_notes(self) -> list[str]:
        """How a learnt background was made and repaired, per camera (empty for a
        recording's own background images): a run says it, never uses it silently."""
        notes = {} if self.background is None else self.background.notes
        return [f"background of camera {c!r} learnt from the frames: {t}" for c, t in notes.items()]

    # ------------------------------------------------------------------------- the steps

    def segment(self, frame: Frame) -> Silhouettes:
        """Silhouettes of the frame's images against the background (ValueError if empty)."""
        if self.background is None:
            raise ValueError("the chain has no background model: build it from a recording")
        return segment(
            frame.images,
            self.background.for_frame(frame),
            self.config.segmentation,
            executor=self._camera_executor(),
        )

    def _camera_executor(self):
        """The threads that segment a tracking chain's cameras beside this one (``[tracking]
        camera_threads``), or None: without warm_start, a run puts its cores on frames
        (``[run] threads``), and a second level of threads would only contend with them."""
        cfg = self.config.tracking
        if not cfg.warm_start or cfg.camera_threads < 2 or len(self.cameras) < 2:
            return None
        if self._camera_pool is None:
            self._camera_pool = _CameraThreads(cfg.camera_threads - 1)
        return self._camera_pool

    @property
    def camera_cpu_s(self) -> float:
        """CPU seconds the camera threads have spent so far (a live session counts them in the
        chain's CPU); 0 without camera threads."""
        return 0.0 if self._camera_pool is None else self._camera_pool.cpu_s

    def carve(self, masks: Mapping[str, np.ndarray]) -> Cloud:
        """The visual hull of the masks by camera name on the config's grid."""
        c = self.config.carving
        return carve(
            [masks[name] for name in self.cameras],
            [self.rig.cameras[name] for name in self.cameras],
            self.grid,
            rule=c.rule,
            outside=c.outside,
            threads=c.threads or None,
        )

    def filter(self, cloud: Cloud) -> Cloud:
        """Crop, components, ghosts and tube trimming; the result rounded to float32."""
        filtered = filter_cloud(cloud, self.config.filtering, self.T_world_base, self.catheter)
        # The fitter sees the cloud as the MCAP stores it (float32), so replay gives the same
        # numbers: the fitter is sensitive to the last bit of its input.
        return replace(filtered, points_world=as_logged_points(filtered.points_world))

    def fit(self, cloud: Cloud, fitting: FittingConfig | None = None) -> LinkFit:
        """The rigid-link fit of a (filtered) cloud (thesis §2.4)."""
        return fit_links(cloud, fitting or self.config.fitting, self.T_world_base, self.catheter)

    def fit_sections(self, centres: Cloud, fitting: FittingConfig | None = None) -> LinkFit:
        """The link fit of section centres (the ultrasound sweep, pipeline/ultrasound.py): the
        catheter's magnet is not seen by the probe, so its dimensions do not apply."""
        return fit_links(centres, fitting or self.config.fitting, self.T_world_base)

    def fit_centerline(
        self, centerline_world: np.ndarray, fitting: FittingConfig | None = None
    ) -> LinkFit:
        """The chain placed on a centerline (N, 3) m, as after a centerline refinement."""
        return linkfit_from_centerline(
            centerline_world, fitting or self.config.fitting, self.T_world_base
        )

    def assess(
        self,
        fit: LinkFit,
        sil: Silhouettes | None,
        refinement_reasons: Sequence[str] = (),
        rois: Mapping[str, tuple[int, int, int, int]] | None = None,
    ) -> Assessment:
        """The frame's quality: its final fit checked against the catheter's length, the known
        base and, with silhouettes, every camera's mask (pipeline/quality.py). ``rois``: the
        boxes the masks were segmented in (they are empty outside them)."""
        return assess(
            fit,
            self.catheter,
            self.T_world_base,
            self.config.quality,
            masks=None if sil is None else sil.masks,
            cameras=None if self.rig is None else self.rig.cameras,
            refinement_reasons=refinement_reasons,
            image_quality=None if sil is None else sil.quality,
            empty_outside=rois,
        )

    def _length_ref(self) -> tuple[np.ndarray, float]:
        """What the tip's covariance measures the fitted length against (:func:`_tip_cov`): the
        known base pose (4, 4) and the length check's tolerance (m)."""
        return self.T_world_base, self.config.quality.length_tol * self.catheter.length_m

    def with_tip(self, fit: LinkFit, tip_world: np.ndarray) -> LinkFit:
        """The fit with its tip replaced by a refined one (3,) m (the silhouettes' magnet)."""
        return with_tip(fit, tip_world, self.T_world_base)

    def refine(
        self,
        fit: LinkFit,
        masks: Mapping[str, np.ndarray],
        fitting: FittingConfig | None = None,
        timer: StageTimer | None = None,
    ) -> Refinement:
        """The fit refined from the silhouettes as ``[fitting] refine_tip`` and
        ``refine_centerline`` ask: the magnet's pose (pipeline/tip.py), then the body's
        centerline joined to it (pipeline/centerline.py), then the chain placed on it.

        The carved cloud is limited by its voxels and the two-view phantom, the silhouettes by
        a pixel (~0.07 mm). What the silhouettes do not support keeps the carved fit and says
        why in ``reasons``; never raises on it.
        """
        fc = fitting or self.config.fitting
        timer = timer or StageTimer()
        cameras, cat = self.rig.cameras, self.catheter
        tip = cl = None
        tip_error = cl_error = None
        if fc.refine_tip and cat.magnet_length_m > 0 and cat.magnet_radius_m > 0:
            try:
                with timer("tip"):
                    tip = refine_tip(fit, masks, cameras, cat)
            except ValueError as e:
                tip_error = f"tip not refined: {e}"
            if tip is not None and fc.refine_centerline and fit.centerline_world is not None:
                with timer("tip"):
                    tip, cl = _second_start(tip, fit, masks, cameras, cat)
            if tip is None and not (fc.refine_centerline and fit.centerline_world is not None):
                tip, tip_error = _tip_from_images(masks, cameras, cat, fit, tip_error)
        refined = fit
        if fc.refine_centerline and fit.centerline_world is not None:
            try:
                with timer("centerline"):
                    if tip_error is not None:
                        # the carved fit's magnet can start the outline fit too far off (its
                        # axis is the body's end tangent, which the phantom bends), and another
                        # part of the body may cross the magnet's outline: refine the body
                        # first, restart the magnet from its end, off the body's image
                        body_error = None
                        try:
                            cl = refine_centerline(fit.centerline_world, masks, cameras, cat)
                            tip, tip_error = _tip_off_the_body(masks, cameras, cat, cl), None
                        except ValueError as e:
                            body_error = e
                            tip_error += f"; nor off the body: {e}"
                        if tip is None:
                            tip, tip_error = _tip_from_images(masks, cameras, cat, fit, tip_error)
                        if tip is None and body_error is not None:
                            raise body_error
                    start = fit.centerline_world if cl is None else cl.centerline_world
                    magnet = None if tip is None else (tip.tip_world, tip.direction_world)
                    cl = refine_centerline(start, masks, cameras, cat, magnet=magnet)
                    refined = self.fit_centerline(cl.centerline_world, fc)
            except ValueError as e:
                cl, cl_error = None, f"centerline not refined: {e}"
        if cl is None and tip is not None:
            refined = self.with_tip(fit, tip.tip_world)
        reasons = tuple(r for r in (tip_error, cl_error) if r is not None)
        return Refinement(refined, tip, cl, reasons)

    # ------------------------------------------------------------------------- one frame

    def process(
        self, frame: Frame, logger: Logger | None = None, *, keep_images: bool = False
    ) -> VisionOutput:
        """One frame through every step; a frame the chain cannot use comes back dropped
        with its reason (never raises on bad data). ``keep_images``: the output carries the
        frame's images and masks (``previews``) for a logger elsewhere."""
        # the masks may live in lent buffers (a tracked frame's, :meth:`_lend_masks`) only
        # when nothing outlives the call: no previews, and a logger that keeps nothing
        lend = not keep_images and (logger is None or isinstance(logger, NullLogger))
        return self.trace(frame, logger, keep_images=keep_images, _lend=lend)[0]

    def trace(
        self,
        frame: Frame,
        logger: Logger | None = None,
        *,
        keep_images: bool = False,
        _lend: bool = False,
    ) -> tuple[VisionOutput, VisionTrace | None]:
        """:meth:`process` and what flowed between the steps (None for a dropped frame)."""
        log = logger or NullLogger()
        timer = StageTimer()
        warm = self._warm_start(frame, log, timer, keep_images, _lend)
        if warm is not None:
            return warm
        try:
            _check_inputs(frame)
            sil, carved = self._step_cloud(frame, log, timer)
            with timer("filtering"):
                filtered = self.filter(carved)
            log.points("/filter/points", frame.t_ns, filtered.points_world)
            with timer("fitting"):
                fit = self.fit(filtered)
            ref = None if sil is None else self.refine(fit, sil.masks, timer=timer)
        except ValueError as e:  # stages raise ValueError on data they cannot use
            reason = str(e) if isinstance(e, _Dropped) else f"frame {frame.index}: {e}"
            if not isinstance(e, _Dropped):
                log.log(frame.t_ns, "warning", f"frame {frame.index} dropped: {e}")
            return dropped_output(frame, reason, timer.s), None
        for why in () if ref is None else ref.reasons:
            log.log(frame.t_ns, "warning", f"frame {frame.index}: {why}")
        final = fit if ref is None else ref.fit
        with timer("quality"):
            judged = self.assess(final, sil, () if ref is None else ref.reasons)
        out = self._output(frame, sil, carved, filtered, final, ref, timer, judged)
        if keep_images and sil is not None:
            previews = {cam: (img, sil.masks[cam]) for cam, img in frame.images.items()}
            out = replace(out, previews=previews)
        self._remember(out, sil, ref, judged, full=True)
        return out, VisionTrace(sil, carved, filtered, fit, ref)

    # ------------------------------------------------------------------------- tracking

    def _warm_start(
        self, frame: Frame, log: Logger, timer: StageTimer, keep_images: bool, lend: bool = False
    ):
        """The frame refined from the previous frame's shape inside the previous silhouettes'
        boxes ([tracking] warm_start), or None when the full chain must run: no good previous
        frame, the catheter at a box's edge (it moved out), silhouette found outside the
        boxes (this frame's stripe, :meth:`_search_stripe`), a refused refinement, or a frame
        that is not ``ok``. What is kept from a full-chain frame is only its final shape and
        boxes, so a warm frame is as good as its refinement."""
        tr, cfg = self._track, self.config.tracking
        if not cfg.warm_start or tr is None or frame.status != "ok" or not frame.images:
            return None
        if self.background is None:
            return None
        backgrounds = self.background.for_frame(frame)
        try:
            with timer("segmentation"):
                out = self._lend_masks(frame, tr.boxes) if lend else None
                sil = segment(
                    frame.images,
                    backgrounds,
                    self.config.segmentation,
                    roi=tr.boxes,
                    out=out,
                    executor=self._camera_executor(),
                )
        except ValueError:
            return None
        if any(_touches_box(sil.masks[c], tr.boxes[c]) for c in self.cameras):
            return None  # the catheter reaches the box's edge: search the whole image
        with timer("search"):
            # Why a stripe and not the whole image every N-th frame: that frame cost the full
            # chain (~2x a tracked frame), which alone put ~3 % of a 60 fps stream past its
            # latency budget; a stripe costs ~0.1 ms a frame and covers the image as often
            found = self._search_stripe(frame, sil, backgrounds, tr)
        if found:
            return None  # silhouette outside the boxes: the full chain looks at it
        ref = self.refine(tr.fit, sil.masks, timer=timer)
        if ref.reasons or ref.centerline is None:
            return None
        with timer("quality"):
            # the masks are empty outside the boxes they were segmented in: quality reads
            # their bounding boxes there only
            judged = self.assess(ref.fit, sil, (), rois=tr.boxes)
        if judged.quality != "ok":
            return None  # the full chain judges this frame
        self.log_images(frame, sil, log)
        out = self._output(frame, sil, None, None, ref.fit, ref, timer, judged)
        out = replace(out, metrics={**out.metrics, "warm_start": 1.0})
        if keep_images:
            previews = {cam: (img, sil.masks[cam]) for cam, img in frame.images.items()}
            out = replace(out, previews=previews)
        self._remember(out, sil, ref, judged, full=False)
        return out, VisionTrace(sil, None, None, tr.fit, ref)

    def _lend_masks(self, frame: Frame, boxes) -> dict[str, np.ndarray]:
        """All-False masks for a tracked frame's segmentation, written only inside ``boxes``:
        each camera's two buffers in turn (so the previous frame's masks stay intact while
        this one runs), cleared only in the box each was last lent for. A few hundred
        microseconds a pair less than new full-size masks."""
        self._mask_turn ^= 1
        lent = {}
        for cam in self.cameras:
            img, box = frame.images.get(cam), boxes.get(cam)
            if img is None or box is None:
                continue
            pool = self._mask_pool.setdefault(cam, [None, None])
            shape = tuple(np.shape(img)[:2])
            held = pool[self._mask_turn]
            if held is None or held[0].shape != shape:
                buf = np.zeros(shape, dtype=bool)
            else:
                buf, (x0, y0, x1, y1) = held
                buf[max(y0, 0) : max(y1, 0), max(x0, 0) : max(x1, 0)] = False
            pool[self._mask_turn] = (buf, tuple(int(v) for v in box))
            lent[cam] = buf
        return lent

    def _search_stripe(self, frame: Frame, sil: Silhouettes, backgrounds, tr: _Track) -> bool:
        """Whether this frame's stripe of each image, outside the tracking boxes, holds
        silhouette the full frame's segmentation would find ([tracking] full_every = N: the
        k-th tracked frame searches rows k mod N of N stripes, so the whole image is searched
        every N frames). The ROI misses what is not connected to the tracked silhouette (a
        magnet cut off by a highlight, the catheter re-entering the view elsewhere).

        A cheap screen first: f x f block means of the stripe against the background's, with
        this frame's gain and offset (the ROI segmentation measured them on the whole image),
        at the lowest seed threshold the segmentation can have used (:meth:`_screen_threshold`),
        so that it never misses what segmentation would seed. Only a block above it runs the
        segmentation itself on that part of the stripe (the thresholds are the full frame's,
        pipeline/segmentation: ``roi``). What it keeps there may still be dropped by the full
        frame's choice of components (a speck beside the body): then the full chain runs for
        nothing, as it did every N-th frame before."""
        n = self.config.tracking.full_every
        seg = self.config.segmentation
        k = tr.since_full % n
        for cam in self.cameras:
            img, bg = frame.images[cam], backgrounds.get(cam)
            if bg is None:
                return True  # no background to compare with: let the full chain decide
            H, W = img.shape[:2]
            f = seg.coarse_factor if min(H, W) >= 4 * seg.coarse_factor else 1
            y0, y1 = (k * H // n) // f * f, ((k + 1) * H // n) // f * f
            if k == n - 1:
                y1 = H // f * f
            if y1 - y0 < f:
                continue
            bx0, by0, bx1, by1 = tr.boxes[cam]
            if y1 <= by0 or y0 >= by1:
                spans = [(0, W // f * f)]
            else:  # the box is the ROI's: only what lies left and right of it
                spans = [(0, bx0 // f * f), (-(-bx1 // f) * f, W // f * f)]
            thr = self._screen_threshold(sil.quality, cam, f)
            gain = sil.quality.get(f"{cam}_gain", float("nan"))
            offset = sil.quality.get(f"{cam}_offset_dn", float("nan"))
            if not (np.isfinite(gain) and np.isfinite(offset)):
                gain, offset = 1.0, 0.0
            for x0, x1 in spans:
                if x1 - x0 < f:
                    continue
                box = (x0, y0, x1, y1)
                ic = _block_means(img, box, f)
                bc = self._coarse_background(cam, bg, f)[y0 // f : y1 // f, x0 // f : x1 // f]
                if not np.any(np.abs(ic - (np.float32(gain) * bc + np.float32(offset))) > thr):
                    continue
                prior = (backgrounds.priors or {}).get(cam)
                try:
                    mask, _q = segment_one(img, bg, seg, cam, prior=prior, roi=box)
                except ValueError:
                    return True  # the full chain says what is wrong with the frame
                if mask.any():
                    return True
        return False

    def _coarse_background(self, cam: str, bg: np.ndarray, f: int) -> np.ndarray:
        """The background's f x f block means (float32), made once per background image."""
        key = (cam, id(bg), f)
        cached = self._coarse_bg.get(key)
        if cached is None or cached[0] is not bg:
            H, W = bg.shape[:2]
            cached = (bg, _block_means(bg, (0, 0, W // f * f, H // f * f), f))
            self._coarse_bg[key] = cached
        return cached[1]

    def _screen_threshold(self, quality: Mapping[str, float], cam: str, f: int) -> float:
        """The lowest block-mean seed threshold the segmentation can have used on this frame,
        less 5 % (DN): its block noise is at least the pixel noise / f (white noise; more
        when correlated), and its floors are the same (pipeline/segmentation/core.py). Not
        lower: at half of it, the ~10^4 blocks of a stripe held a 2.5-sigma block of noise
        on every frame at 9 DN, and its segmentation cost ~6 ms a frame for nothing."""
        seg = self.config.segmentation
        if seg.threshold_mode != "noise":
            return 0.95 * seg.threshold  # fixed, and otsu's is never below it
        sigma = quality.get(f"{cam}_noise_dn", float("nan"))
        if not np.isfinite(sigma):
            return 0.95 * seg.min_strong_dn
        sigma = min(max(sigma, SIGMA_FLOOR_DN), seg.max_noise_dn)
        return 0.95 * max(seg.k_strong * sigma / f, seg.min_strong_dn)

    def _output(self, frame, sil, carved, filtered, fit, ref, timer, judged) -> VisionOutput:
        return _output(
            frame, sil, carved, filtered, fit, ref, timer, judged,
            self._length_ref(), self.config.quality,
        )  # fmt: skip

    def _remember(self, out: VisionOutput, sil, ref, judged: Assessment, *, full: bool) -> None:
        """Keep a good frame's shape and boxes for the next frame's warm start. Good: the
        images' evidence (``judged``) is ``ok``; a tip that is only uncertain (a rig's stated
        calibration uncertainty: every frame alike) still tracks, as the full chain would
        give it no better."""
        if not self.config.tracking.warm_start:
            return
        if judged.quality != "ok" or sil is None or ref is None or ref.centerline is None:
            self._track = None
            return
        m = self.config.tracking.roi_margin_px
        boxes = {c: _grown_box(sil.masks[c], m) for c in self.cameras}
        if any(b is None for b in boxes.values()):
            self._track = None
            return
        since = 0 if full else self._track.since_full + 1
        self._track = _Track(out.fit, boxes, since)

    def _step_cloud(self, frame: Frame, log: Logger, timer: StageTimer):
        """(silhouettes or None, carved cloud): carved from the images, or the cloud a
        recording delivers (the BigMag tracker CSV)."""
        if frame.cloud_world is not None:
            cloud = Cloud(np.asarray(frame.cloud_world, dtype=np.float64), self.grid.voxel_m)
            log.points("/carving/points", frame.t_ns, cloud.points_world)
            return None, cloud
        with timer("segmentation"):
            sil = self.segment(frame)
        self.log_images(frame, sil, log)
        with timer("carving"):
            cloud = self.carve(sil.masks)
        log.points("/carving/points", frame.t_ns, cloud.points_world)
        return sil, cloud

    def log_images(self, frame: Frame, sil: Silhouettes | None, logger: Logger) -> None:
        """The frame's images and masks, if the logger wants this frame's (every
        ``image_every``-th: images are heavy). ``sil`` None segments the frame here (a pass
        that did not keep its masks); a frame that cannot be segmented is skipped."""
        if frame.status != "ok" or not frame.images:
            return
        if not logger.wants_image(frame.t_ns, frame.index):
            return
        if sil is None:
            try:
                sil = self.segment(frame)
            except ValueError:
                return
        for cam, image in frame.images.items():
            logger.image(frame.t_ns, cam, image, kind="image", frame_index=frame.index)
            logger.image(frame.t_ns, cam, sil.masks[cam], kind="mask", frame_index=frame.index)


@dataclass(frozen=True)
class _Track:
    """What a warm start takes from the last good frame."""

    fit: LinkFit  # its final (refined) shape
    boxes: dict[str, tuple[int, int, int, int]]  # per camera (x0, y0, x1, y1) px
    since_full: int  # frames tracked since the last full-chain frame (the search's stripe)


class _CameraThreads(Executor):
    """The worker threads of ``[tracking] camera_threads`` and the CPU seconds their tasks took
    (``time.thread_time`` in the worker: the caller's own clock does not see them)."""

    def __init__(self, workers: int) -> None:
        self._pool = ThreadPoolExecutor(workers, thread_name_prefix="cathtrack-camera")
        self._lock = threading.Lock()
        self.cpu_s = 0.0

    def submit(self, fn, /, *args, **kwargs):
        def timed():
            c0 = time.thread_time()
            try:
                return fn(*args, **kwargs)
            finally:
                with self._lock:
                    self.cpu_s += time.thread_time() - c0

        return self._pool.submit(timed)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        self._pool.shutdown(wait=wait, cancel_futures=cancel_futures)


def _grown_box(mask: np.ndarray, margin_px: int) -> tuple[int, int, int, int] | None:
    """The mask's bounding box grown by ``margin_px``, clipped to the image; None if empty."""
    # cv2.boundingRect's box, read 8 pixels at a time; the one quality read of this mask
    x, y, w, h = mask_box(mask, reuse=True)
    if w == 0 or h == 0:
        return None
    H, W = mask.shape
    return (max(x - margin_px, 0), max(y - margin_px, 0), min(x + w + margin_px, W), min(y + h + margin_px, H))  # fmt: skip


def _block_means(image: np.ndarray, box: tuple[int, int, int, int], f: int) -> np.ndarray:
    """The f x f block means (float32) of an image's box, aligned to f (grey, as segmented)."""
    x0, y0, x1, y1 = box
    a = mono(grey_u8(image[y0:y1, x0:x1], "image")).astype(np.float32)
    if f == 1:
        return a
    # INTER_AREA at an integer factor is the exact block mean
    return cv2.resize(a, ((x1 - x0) // f, (y1 - y0) // f), interpolation=cv2.INTER_AREA)


def _touches_box(mask: np.ndarray, box: tuple[int, int, int, int]) -> bool:
    """Whether the mask reaches an edge of the box that is not the image's edge."""
    x0, y0, x1, y1 = box
    H, W = mask.shape
    edges = []
    if x0 > 0:
        edges.append(mask[y0:y1, x0])
    if x1 < W:
        edges.append(mask[y0:y1, x1 - 1])
    if y0 > 0:
        edges.append(mask[y0, x0:x1])
    if y1 < H:
        edges.append(mask[y1 - 1, x0:x1])
    return any(bool(e.any()) for e in edges)


def _check_inputs(frame: Frame) -> None:
    """Raise _Dropped for a frame the reader could not load. The field plays no part in
    vision: a frame without one (NaN) is tracked, and only the model-based estimators skip
    it (pipeline/run.py)."""
    if frame.status != "ok":
        raise _Dropped(frame.reason)


def gradient_force(frame: Frame) -> np.ndarray | None:
    """The frame's gradient force (3,) N from its extra columns F_x, F_y, F_z, if it has them."""
    keys = ("F_x", "F_y", "F_z")
    if all(k in frame.extra for k in keys):
        return np.array([frame.extra[k] for k in keys], dtype=np.float64)
    return None


def dropped_output(frame: Frame, reason: str, timings_s: dict | None = None) -> VisionOutput:
    """The VisionOutput of a frame the chain could not use."""
    return VisionOutput(
        index=frame.index,
        t_ns=frame.t_ns,
        status="dropped",
        reason=reason,
        field_world_T=np.asarray(frame.field_world_T, dtype=np.float64),
        truth_tip_world=None if frame.truth is None else frame.truth.tip_world,
        timings_s=dict(timings_s or {}),
    )


def _output(
    frame, sil, carved, filtered, fit, ref, timer, judged: Assessment, length_ref,
    quality_cfg: QualityConfig,
) -> VisionOutput:  # fmt: skip
    """The frame's output, its quality checked against the tip's own uncertainty as well
    (pipeline/quality.py ``with_uncertainty``)."""
    tip = None if ref is None else ref.tip
    cov, nuisance = _tip_cov_terms(tip, fit, judged, length_ref)
    cal = None if tip is None else tip.cov_calibration_world_m2
    if cov is not None:
        # judged on the frame's own doubt: the rig's stated calibration uncertainty is the
        # same in every frame (a bias of the whole run, reported beside it), not this frame's
        judged = with_uncertainty(judged, cov if cal is None else cov - cal, quality_cfg)
    metrics = {"fit_residual_rms_m": fit.residual_rms_m}
    if carved is not None:  # a warm-started frame has no cloud
        metrics |= {"n_carved": float(len(carved)), "n_filtered": float(len(filtered))}
    metrics.update({f"check_{k}": float(v) for k, v in judged.metrics.items()})
    if cov is not None and cal is not None:
        metrics["check_tip_reach_rig_mm"] = 1e3 * tip_reach_m(cal)
    if sil is not None:
        metrics.update({f"quality_{k}": float(v) for k, v in sil.quality.items()})
    cl = None if ref is None else ref.centerline
    if tip is not None:
        metrics["tip_refine_rms_px"] = float(max(tip.rms_px.values()))
        metrics["tip_refine_shift_mm"] = float(tip.shift_m * 1e3)
    if cl is not None:
        metrics["centerline_refine_rms_px"] = float(max(cl.rms_px.values()))
        metrics["centerline_refine_shift_mm"] = float(cl.shift_rms_m * 1e3)
    return VisionOutput(
        index=frame.index,
        t_ns=frame.t_ns,
        status="ok",
        reason="",
        field_world_T=np.asarray(frame.field_world_T, dtype=np.float64),
        gradient_force_world_N=gradient_force(frame),
        fit=fit,
        cloud_world=None if filtered is None else filtered.points_world.astype(np.float32),
        tip_refined_world=None if tip is None else np.asarray(tip.tip_world, dtype=np.float64),
        centerline_refined_world=None if cl is None else cl.centerline_world,
        truth_tip_world=None if frame.truth is None else frame.truth.tip_world,
        truth_centerline_world=None if frame.truth is None else frame.truth.centerline_world,
        references=dict(frame.references),
        timings_s=dict(timer.s),
        metrics=metrics,
        quality=judged.quality,
        quality_reason=judged.reason,
        tip_cov_world_m2=cov,
        tip_nuisance=nuisance,
    )


def _tip_cov(
    tip: TipRefinement | None,
    fit: LinkFit,
    judged: Assessment | None = None,
    length_ref: tuple[np.ndarray, float] | None = None,
) -> np.ndarray | None:
    """The vision tip's covariance (3, 3) m^2: the silhouette refinement's, when the final
    tip is the refined one and the refinement gives one (pipeline/tip.py); else None.

    With the frame's quality figures (``judged``: its ``length_err_mm``) and ``length_ref``
    (the known base pose T_world_base (4, 4), the length check's tolerance in m), the error
    along the magnet's axis that the catheter's known length shows and the outline does not
    (a cap pulled along its axis by a shadow) is added (pipeline/uncertainty.py
    ``length_covariance``): the fitted length's error, measured from the known base (the
    fitted base's offset along the insertion axis added back: a base placed a few um short,
    or hidden in a sheath, is not the tip's error), beyond what the tip's and the body's own
    along-axis variances explain. Where the body is short by more than the length check's
    tolerance a stretch of it is missing (hidden by an occluder or a coil's edge) and the tip
    may be off by as much in a direction nothing measures: the same variance on every axis
    (a body too long holds something that is not the catheter, e.g. a sheath's image; its
    tip is the magnet's outline's). ~0.1 ms a frame with the raw terms of
    :func:`_tip_cov_terms` (measured on a loaded 2-core machine, where it was 0.09 ms before
    them)."""
    return _tip_cov_terms(tip, fit, judged, length_ref)[0]


def _tip_cov_terms(tip, fit: LinkFit, judged=None, length_ref=None) -> tuple:
    """(:func:`_tip_cov`, the raw estimates behind its positive-part terms): the outline's
    misfit and offsets from pipeline/tip.py and the length term here, for a sequence's
    :class:`pipeline.uncertainty.NuisancePool` (:func:`pooled_tip_covariance`); (None, ())
    without a covariance."""
    cov = None if tip is None else getattr(tip, "cov_world_m2", None)
    if cov is None or not np.allclose(fit.tip_world, tip.tip_world, rtol=0, atol=1e-9):
        return None, ()
    cov = np.asarray(cov, dtype=np.float64)
    terms = tuple(getattr(tip, "nuisance", ()) or ())
    length = _length_residual(fit, judged, length_ref)
    if length is None:
        return cov, terms
    residual_m, iso = length
    n = length_nuisance(residual_m, tip.direction_world, cov, isotropic=iso)
    # its positive part is length_covariance's term
    return (cov + n.value * n.unit_m2 if n.value > 0.0 else cov), (*terms, n)


def _length_residual(fit: LinkFit, judged, length_ref) -> tuple[float, bool] | None:
    """(the fitted length's error from the known base (m), whether a stretch is missing) for
    :func:`_tip_cov`, or None without the frame's length check.

    The length is that of the fitted centerline with each interior sample replaced by the
    mean of itself and its two neighbours: a polyline whose samples jitter across it is
    longer than the curve (by ``sum (d_perp)^2 / (2 ds)``), which on the clean renders of
    ``cathtrack validate imaging`` made the refined body 7-15 um long (every frame; mean
    residual +4 um against the tip's along-axis sd of 3 um), so the length term fired on half
    the clean frames and its pooled mean stayed positive. Smoothed: -0.9 um (sd 3.2), while
    under a shadow it still follows the tip's along-axis error (correlation 0.96, unsmoothed
    0.98). The 3-sample mean moves a bend's samples in by ds^2 / (3 R) and so shortens it by
    L ds^2 / (3 R^2): up to ~7 um with the whole 50 mm bent 120 deg (R ~ 24 mm; ds 0.49 mm,
    the refined centerline's spacing), a smaller bias than the jitter's and of the other
    sign, which the sweep's mean (-0.9 um) shows. The quality's length check keeps the plain
    polyline's length (``length_err_mm``)."""
    length_err_mm = None if judged is None else judged.metrics.get("length_err_mm")
    if length_ref is None or length_err_mm is None or not math.isfinite(length_err_mm):
        return None
    T, tol_m = length_ref
    C = np.asarray(fit.joints_world if fit.centerline_world is None else fit.centerline_world)
    b, t, z = C[0].tolist(), T[:3, 3].tolist(), T[:3, 2].tolist()
    hidden_m = sum((b[i] - t[i]) * z[i] for i in range(3))
    # the check's length error less the jitter's share
    residual_m = 1e-3 * float(length_err_mm) - jitter_excess_m(C) + hidden_m
    return residual_m, residual_m < -tol_m


def pooled_tip_covariance(pool: NuisancePool, out: VisionOutput) -> VisionOutput:
    """``out`` with its tip covariance's positive-part terms pooled over the sequence's
    frames so far (pipeline/uncertainty.py :class:`NuisancePool`). Call it on every frame's
    output in frame order (``cathtrack run``, ``batch``, ``live`` and the validation
    protocols do), one pool per recording: the result depends on the frames' order, never
    on how many threads tracked them. The frame's quality stays the one judged on its own
    covariance (``[quality] tip_reach_m``: a frame's doubt is its own); the pooled one is
    what the frame reports and the observers use."""
    if out.status != "ok" or out.tip_cov_world_m2 is None or not out.tip_nuisance:
        return out
    return replace(out, tip_cov_world_m2=pool.covariance(out.tip_cov_world_m2, out.tip_nuisance))


def _tip_from_images(masks, cameras, cat, fit, tip_error: str):
    """(tip, None) from a start found in the images alone (pipeline/tip_views.py: the
    magnet's image cores triangulated, its axis from where the body leaves them), for a link
    fit whose track left the body (the two views' ghost volume where the body runs along the
    epipolar planes); else (None, ``tip_error`` with why not)."""
    try:
        tip = tip_from_images(
            masks, cameras, cat, fit, lambda start: refine_tip(start, masks, cameras, cat)
        )
    except ValueError as e:
        return None, f"{tip_error}; nor from the images: {e}"
    return tip, None


def _second_start(tip: TipRefinement, fit: LinkFit, masks, cameras, cat):
    """The magnet's pose as refined from the carved fit or, when that pose passed its gate
    only by a view shift taking up its misfit (:func:`~pipeline.tip.outline_misfit_ratio`
    above 1), the better of it and a second start off the refined body's end (judged by the
    same ratio): (tip, the body's refinement behind the second start or None). A wrong
    outline's pose and a calibration error leave the same shifted views; two starts that
    agree on the lower misfit tell them apart. Costs a body and a magnet refinement on those
    frames only."""
    if outline_misfit_ratio(tip) <= 1.0:
        return tip, None
    try:
        cl = refine_centerline(fit.centerline_world, masks, cameras, cat)
        alt = _tip_off_the_body(masks, cameras, cat, cl)
    except ValueError:
        return tip, None
    if outline_misfit_ratio(alt) < outline_misfit_ratio(tip):
        return alt, cl
    return tip, None


def _tip_off_the_body(masks, cameras, cat, cl: CenterlineRefinement) -> TipRefinement:
    """The magnet's pose fitted from the refined body's end (the magnet continues its
    tangent), without the outline points on the body's image (all but its last stretch, which
    joins the magnet and is handled by pipeline/tip.py). Raises ValueError as refine_tip."""
    C = cl.centerline_world
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C, axis=0), axis=1))])
    body = C[s <= s[-1] - cat.magnet_length_m - 2.0 * cat.magnet_radius_m]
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


__all__ = [
    "Refinement",
    "StageTimer",
    "VisionChain",
    "VisionTrace",
    "dropped_output",
    "gradient_force",
    "pooled_tip_covariance",
]
