"""Backgrounds: a recording's images, or learnt from its first frames, repaired or refused.

A learnt background is the per-pixel median of the first ``background_frames`` frames: the
empty scene only where the catheter covered a pixel in fewer than half of them. Where it
covered a pixel in more (the body near the base moves little), the median holds the
catheter, and a silhouette against it misses that part (issue 13: 15 frames 0.5-33 mm off,
silently). So the median is repaired, in two steps, and then tested:

1. *In time* (pixels the catheter uncovered at least once): the catheter's polarity (darker
   or lighter than the backdrop) is measured from the frames' differences to the median; for
   a dark catheter, a pixel shows the backdrop in the frames within ``4 sigma`` (at least
   ``min_strong_dn``) of its brightest value over the frames, and the background is the median
   of those frames alone (mirrored for a light catheter).
2. *In space* (pixels it never uncovered: a base that never moves): with the tube prior, the
   learnt image is searched for the tube itself: a dark (light) band of the tube's width that
   a morphological closing (opening) of twice that width removes, above the noise, connected
   to the base's projection and on the insertion side of it. That band is filled from the
   backdrop around it (OpenCV's Telea inpainting: the backdrop is smooth at a tube's scale).
3. *Tested* against the frames it came from: every frame is segmented against the repaired
   background; when most frames differ from it in fewer than ``min_area_px`` pixels (the
   catheter did not move), or, with the base in view, most silhouettes do not reach the base
   (the catheter is still in the background there), it is refused with a ValueError that says
   what the recording needs (its background images). A learnt background is never used
   without these steps; what was repaired is in ``BackgroundModel.notes``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import cv2
import numpy as np

from pipeline.config import SegmentationConfig
from pipeline.segmentation.core import segment_one
from pipeline.segmentation.prior import TubePrior, tube_prior
from pipeline.segmentation.stats import grey_u8, hysteresis, mono, robust_location_sigma
from pipeline.types import Frame


class BackgroundModel:
    """Catheter-free images by camera; ``for_frame(frame)`` gives what :func:`segment` takes.

    ``notes`` (camera -> text) says how a learnt background was made and repaired (empty
    for a recording's own background images); ``priors`` are the tube priors it was tested
    with (camera -> TubePrior), if any.
    """

    def __init__(
        self,
        backgrounds: Mapping[str, np.ndarray | None],
        notes: Mapping[str, str] | None = None,
        priors: Mapping[str, TubePrior] | None = None,
    ):
        self.backgrounds = dict(backgrounds)
        self.notes = dict(notes or {})
        self.priors = dict(priors or {})

    @classmethod
    def learn(
        cls,
        frames: Iterable[Mapping[str, np.ndarray]],
        n_frames: int = 15,
        config: SegmentationConfig | None = None,
        priors: Mapping[str, TubePrior] | None = None,
    ) -> BackgroundModel:
        """The repaired per-pixel median of the first ``n_frames`` image sets (camera ->
        image), tested against them (module docstring).

        Raises ValueError when there are no frames, and when the learnt background still
        holds the catheter: the recording then needs its background images.
        """
        notes: dict[str, str] = {}
        learnt = learn_backgrounds(frames, n_frames, config or SegmentationConfig(), priors, notes)
        if not learnt:
            raise ValueError("cannot learn a background from zero frames")
        return cls(learnt, notes, priors)

    @classmethod
    def from_recording(cls, rec, config: SegmentationConfig | None = None) -> BackgroundModel:
        """Backgrounds of a recording: its background images, else learnt from its first
        frames (repaired and tested with the tube prior of its rig, catheter and base pose).

        Raises ValueError naming the camera when the learnt background still holds the
        catheter: such a recording needs its background images
        (``images/background_<camera>.png``).
        """
        cfg = config or SegmentationConfig()
        cams = list(getattr(rec, "cameras", []) or [])
        reader_bg = getattr(rec, "background", None)
        bgs: dict[str, np.ndarray | None] = {}
        for cam in cams:
            bgs[cam] = reader_bg(cam) if callable(reader_bg) else None
        missing = [c for c in cams if bgs[c] is None]
        notes: dict[str, str] = {}
        priors = recording_priors(rec)
        if missing:
            first = (
                {c: f.images[c] for c in missing if c in f.images}
                for f in rec
                if f.status == "ok" and f.images
            )
            learnt = learn_backgrounds(first, cfg.background_frames, cfg, priors, notes)
            for c in missing:
                bgs[c] = learnt.get(c)
        return cls(bgs, notes, priors)

    def for_frame(self, frame: Frame) -> Mapping[str, np.ndarray | None]:
        """The frame's backgrounds by camera, carrying the model's tube priors (``priors``):
        :func:`segment` uses them when it is not given its own."""
        return FrameBackgrounds(
            {cam: self.backgrounds.get(cam) for cam in frame.images}, self.priors
        )


class FrameBackgrounds(dict):
    """camera -> background image, with the tube priors (camera -> TubePrior) they go with."""

    def __init__(self, backgrounds: Mapping, priors: Mapping[str, TubePrior] | None = None):
        super().__init__(backgrounds)
        self.priors = dict(priors or {})


def recording_priors(rec) -> dict[str, TubePrior] | None:
    """The tube priors of a recording's rig, catheter and base pose (None if it lacks one)."""
    rig, cat = getattr(rec, "rig", None), getattr(rec, "catheter", None)
    T = getattr(rec, "T_world_base", None)
    if rig is None or cat is None or T is None:
        return None
    try:
        return tube_prior(rig, cat, np.asarray(T, dtype=np.float64))
    except ValueError:
        return None


def learn_backgrounds(
    frames: Iterable[Mapping[str, np.ndarray]],
    n_frames: int,
    cfg: SegmentationConfig,
    priors: Mapping[str, TubePrior] | None = None,
    notes: dict[str, str] | None = None,
) -> dict[str, np.ndarray]:
    """camera -> repaired, tested background (module docstring); {} without frames."""
    stacks: dict[str, list[np.ndarray]] = {}
    for i, images in enumerate(frames):
        if i >= n_frames:
            break
        for cam, img in images.items():
            stacks.setdefault(cam, []).append(mono(grey_u8(img, f"camera {cam!r}")))
    out = {}
    for cam, imgs in stacks.items():
        shapes = {im.shape for im in imgs}
        if len(shapes) != 1:
            raise ValueError(f"camera {cam!r}: frames of different sizes {sorted(shapes)}")
        prior = None if priors is None else priors.get(cam)
        bg, note, static = repair_background(np.stack(imgs), cfg, prior)
        if static > cfg.max_static_fraction:
            raise ValueError(
                f"camera {cam!r}: over the first {len(imgs)} frames the catheter did not move "
                f"along {100 * static:.0f}% of its length (more than max_static_fraction = "
                f"{100 * cfg.max_static_fraction:.0f}%): a background learnt from them would "
                "hold it, and filling that much from the backdrop around it is a guess; ship "
                f"catheter-free background images with the recording (images/background_{cam}.png)"
            )
        check_learnt(cam, imgs, bg, cfg, prior)
        out[cam] = bg
        if notes is not None:
            notes[cam] = note
    return out


def repair_background(
    stack: np.ndarray, cfg: SegmentationConfig, prior: TubePrior | None = None
) -> tuple[np.ndarray, str, float]:
    """(background uint8 H x W, what was done, the share of the catheter's length that never
    moved and was inpainted) from a stack (N, H, W) uint8 of frames."""
    N = stack.shape[0]
    med = np.median(stack, axis=0).astype(np.uint8)
    note = f"per-pixel median of {N} frames"
    if N < 3:
        return med, note, 0.0
    # noise from two frames' difference (the catheter moved between them: outliers to a MAD)
    _, s2 = robust_location_sigma(
        stack[0, ::4, ::2].astype(np.float32) - stack[-1, ::4, ::2].astype(np.float32)
    )
    sigma = max(s2 / np.sqrt(2.0), 0.29)
    win = max(4.0 * sigma, cfg.min_strong_dn)
    dark = _polarity_dark(stack, med, win)
    # 1. in time: per pixel, the median of the frames that show the backdrop
    hi = stack.max(axis=0) if dark else stack.min(axis=0)
    lo = stack.min(axis=0) if dark else stack.max(axis=0)
    spread = cv2.absdiff(hi, lo)
    idx = np.flatnonzero(spread.ravel() > win)
    bg = med.copy()
    if idx.size:
        v = np.sort(stack.reshape(N, -1)[:, idx].astype(np.int16), axis=0)  # (N, P) ascending
        ext = v[-1] if dark else v[0]
        show = (v >= ext - win) if dark else (v <= ext + win)
        c = show.sum(axis=0)  # frames showing the backdrop: the top (bottom) c of the sorted
        first = (N - c) if dark else np.zeros_like(c)
        lo_i, hi_i = first + (c - 1) // 2, first + c // 2
        cols = np.arange(idx.size)
        vals = 0.5 * (v[lo_i, cols] + v[hi_i, cols])
        bg.ravel()[idx] = np.clip(np.rint(vals), 0, 255).astype(np.uint8)
    changed = int(np.count_nonzero(bg != med))
    note += (
        f"; {changed} px re-learnt from the frames that show the backdrop there "
        f"({'dark' if dark else 'light'} catheter, noise {sigma:.1f} DN)"
    )
    # 2. in space: the tube that never moved, at the base
    static = 0.0
    if prior is not None and prior.base_in_view() and prior.tube_width_px > 0:
        band = _tube_at_base(bg, dark, sigma / np.sqrt(N) * 1.25 + 0.29, cfg, prior)
        n_band = int(cv2.countNonZero(band))
        if n_band:
            # grown by 2 px: the tube's blurred edge is darker than the backdrop too
            grown = cv2.dilate(band, np.ones((5, 5), np.uint8))
            bg = cv2.inpaint(bg, grown, 3, cv2.INPAINT_TELEA)
            static = n_band / max(prior.area_px, 1.0)
            note += (
                f"; {n_band} px of a catheter that never moved at its base inpainted "
                f"(~{100 * static:.0f}% of its length)"
            )
    return bg, note, static


def _polarity_dark(stack: np.ndarray, med: np.ndarray, win: float) -> bool:
    """Whether the catheter is darker than the backdrop: the frames' differences from the
    median beyond ``win`` are mostly negative (where the median is the backdrop, most of
    the image, the catheter shows with its own sign; the opposite sign appears only where
    the median holds the catheter)."""
    d = stack[:, ::4, ::4].astype(np.int16) - med[::4, ::4].astype(np.int16)
    return int(np.count_nonzero(d < -win)) >= int(np.count_nonzero(d > win))


def _tube_at_base(bg, dark, sigma_bg, cfg, prior: TubePrior) -> np.ndarray:
    """uint8 mask (255) of a tube-wide dark (light) band in ``bg`` that reaches the base and
    lies on the insertion side of it."""
    w = prior.tube_width_px
    k = 2 * int(np.ceil(w)) + 1  # twice the width: closing removes a band up to ~2 w wide
    ker = np.ones((k, k), np.uint8)
    if dark:
        feat = cv2.subtract(cv2.morphologyEx(bg, cv2.MORPH_CLOSE, ker), bg)
    else:
        feat = cv2.subtract(bg, cv2.morphologyEx(bg, cv2.MORPH_OPEN, ker))
    featf = cv2.blur(feat.astype(np.float32), (3, 3))
    # the backdrop's own valleys (blotches, grain) leave a residual too: thresholds above its
    # median by k times its robust spread (and the noise's)
    loc, spread = robust_location_sigma(featf[::4, ::4])
    spread = max(spread, sigma_bg)
    strong = loc + max(cfg.k_strong * spread, cfg.min_strong_dn)
    weak = loc + max(cfg.k_weak * spread, cfg.min_weak_dn)
    m = hysteresis(featf, strong, weak).astype(np.uint8)
    H, W = bg.shape
    bx, by = prior.base_px
    ax, ay = prior.axis_px
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    ahead = (xx - bx) * ax + (yy - by) * ay >= -w  # not behind the base (an inserter there)
    m &= ahead.astype(np.uint8)
    n, labels = cv2.connectedComponents(m, connectivity=8)
    if n <= 1:
        return np.zeros((H, W), np.uint8)
    r = prior.base_radius_px
    near = ((xx - bx) ** 2 + (yy - by) ** 2 <= r * r) & (labels > 0)
    keep = np.unique(labels[near])
    if keep.size == 0:
        return np.zeros((H, W), np.uint8)
    return np.isin(labels, keep).astype(np.uint8) * 255


def check_learnt(
    cam: str,
    imgs: list[np.ndarray],
    bg: np.ndarray,
    cfg: SegmentationConfig,
    prior: TubePrior | None = None,
) -> None:
    """Test a learnt background against the frames it came from (module docstring, step 3).

    One frame alone is its own median, so it always fails the first test.
    """
    still = 0
    off_base = 0
    with_mask = 0
    for im in imgs:
        try:
            mask, q = segment_one(im, bg, cfg, cam, prior=prior)
        except ValueError:  # a bad frame is the run's to report, not the background's
            continue
        n = int(np.count_nonzero(mask))
        still += n < cfg.min_area_px
        if n >= cfg.min_area_px:
            with_mask += 1
            off_base += q.get("base_found") == 0.0
    if 2 * still > len(imgs):
        raise ValueError(
            f"camera {cam!r}: the background learnt from the first {len(imgs)} frames matches "
            f"{still} of them (fewer than {cfg.min_area_px} px differ from it): the catheter "
            "did not move over those frames, so it is part of the learnt background and its "
            "silhouettes would be empty; ship catheter-free background images with the "
            f"recording (images/background_{cam}.png)"
        )
    if prior is not None and prior.base_in_view() and with_mask and 2 * off_base > with_mask:
        x, y = prior.base_px
        raise ValueError(
            f"camera {cam!r}: against the background learnt from the first {len(imgs)} frames, "
            f"{off_base} of {with_mask} silhouettes do not reach the catheter's base at "
            f"({x:.0f}, {y:.0f}) px: the catheter is still in the learnt background there; "
            "ship catheter-free background images with the recording "
            f"(images/background_{cam}.png)"
        )
