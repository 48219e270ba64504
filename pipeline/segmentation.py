"""Silhouettes of the catheter in each camera (thesis §2.4: the stereo system's masks for carving).

Background difference: ``|image - background|`` (the largest channel difference for colour
images), an optional Gaussian blur, a threshold (fixed, or Otsu on the difference image but
never below the fixed one) for detection, the edge placed at half the local contrast (the
50% crossing of the optics' blurred step, which is where the true edge lies), morphological opening (sensor specks) and closing (gaps along the
body), then connected components: a catheter is one body, so the largest component is kept
with the others that are at least ``min_fraction_of_largest`` of it (a magnet separated from
the body by a specular highlight), never more than ``max_components``, and nothing smaller
than ``min_area_px``. Over the full image only the difference is taken, and the foreground
counted and boxed (compiled, eight pixels at a time); the threshold, morphology and components
run in the box (plus a margin) alone, which keeps a 1936x1216 pair in about 4 ms on one core.

The background comes from ``images/background_<cam>.png`` or, when a recording has none, from
:class:`BackgroundModel`: the per-pixel median of the first frames, which is the empty scene as
long as the catheter moves over those frames (a pixel is covered in fewer than half of them).

Quality figure per camera in [0, 1]: the share of foreground pixels that ended in the kept
components (noise and clutter lower it) times the contrast margin of the kept pixels, i.e.
how far their median difference lies above the threshold (1 at twice the threshold or more).
An empty mask has quality 0.

Bad frames are errors naming the camera: a silhouette over more than
``max_foreground_fraction`` of the image (lights off, lens cap, a background that does not
match), and a learnt median background that the frames it came from match almost everywhere
(a catheter that did not move: the recording needs its background images).
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Mapping

import cv2
import numpy as np
from numba import njit

from pipeline.config import SegmentationConfig
from pipeline.types import Frame, Silhouettes


def _grey_u8(image: np.ndarray, what: str) -> tuple[np.ndarray, float]:
    """The image as uint8 (16-bit scaled by 1/257) and the grey-level scale that was applied."""
    a = np.asarray(image)
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3, 4)):
        raise ValueError(f"{what}: expected an H x W (x 1/3/4) image, got shape {a.shape}")
    if a.dtype == np.uint16:
        a = (a // 257).astype(np.uint8)
    elif a.dtype != np.uint8:
        if not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
            raise ValueError(f"{what}: image of dtype {a.dtype} is not a finite numeric image")
        a = np.clip(a, 0, 255).astype(np.uint8)
    if a.ndim == 3 and a.shape[2] == 4:
        a = a[:, :, :3]
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    return np.ascontiguousarray(a), 1.0


def _absdiff(img: np.ndarray, bg: np.ndarray) -> np.ndarray:
    d = cv2.absdiff(img, bg)
    if d.ndim == 3:
        c = cv2.split(d)
        d = cv2.max(cv2.max(c[0], c[1]), c[2])
    return d


class BackgroundModel:
    """Catheter-free images by camera; ``for_frame(frame)`` gives what :func:`segment` takes."""

    def __init__(self, backgrounds: Mapping[str, np.ndarray | None]):
        self.backgrounds = dict(backgrounds)

    @classmethod
    def learn(
        cls,
        frames: Iterable[Mapping[str, np.ndarray]],
        n_frames: int = 15,
        config: SegmentationConfig | None = None,
    ) -> BackgroundModel:
        """Per-pixel median of the first ``n_frames`` image sets (camera -> image).

        Raises ValueError when there are no frames, and when the catheter did not move over
        them (see :func:`_check_learnt`): the median then holds the catheter itself.
        """
        learnt = _learn(frames, n_frames, config or SegmentationConfig())
        if not learnt:
            raise ValueError("cannot learn a background from zero frames")
        return cls(learnt)

    @classmethod
    def from_recording(cls, rec, config: SegmentationConfig | None = None) -> BackgroundModel:
        """Backgrounds of a recording: its background images, else the median of its first frames.

        Raises ValueError naming the camera when the learnt median is not the empty scene
        (the catheter did not move over the first frames): such a recording needs its
        background images (``images/background_<camera>.png``).
        """
        cfg = config or SegmentationConfig()
        cams = list(getattr(rec, "cameras", []) or [])
        reader_bg = getattr(rec, "background", None)
        bgs: dict[str, np.ndarray | None] = {}
        for cam in cams:
            bgs[cam] = reader_bg(cam) if callable(reader_bg) else None
        missing = [c for c in cams if bgs[c] is None]
        if missing:
            first = (
                {c: f.images[c] for c in missing if c in f.images}
                for f in rec
                if f.status == "ok" and f.images
            )
            learnt = _learn(first, cfg.background_frames, cfg)  # {} without frames
            for c in missing:
                bgs[c] = learnt.get(c)
        return cls(bgs)

    def for_frame(self, frame: Frame) -> Mapping[str, np.ndarray | None]:
        return {cam: self.backgrounds.get(cam) for cam in frame.images}


def _learn(
    frames: Iterable[Mapping[str, np.ndarray]], n_frames: int, cfg: SegmentationConfig
) -> dict[str, np.ndarray]:
    stacks: dict[str, list[np.ndarray]] = {}
    for i, images in enumerate(frames):
        if i >= n_frames:
            break
        for cam, img in images.items():
            stacks.setdefault(cam, []).append(_grey_u8(img, f"camera {cam!r}")[0])
    out = {}
    for cam, imgs in stacks.items():
        shapes = {im.shape for im in imgs}
        if len(shapes) != 1:
            raise ValueError(f"camera {cam!r}: frames of different sizes {sorted(shapes)}")
        out[cam] = np.median(np.stack(imgs), axis=0).astype(np.uint8)
        _check_learnt(cam, imgs, out[cam], cfg)
    return out


def _check_learnt(
    cam: str, imgs: list[np.ndarray], bg: np.ndarray, cfg: SegmentationConfig
) -> None:
    """A learnt median that the frames it came from match almost everywhere holds the catheter.

    The per-pixel median is the empty scene only where the catheter covered a pixel in fewer
    than half of the frames. A catheter that sits still over them is in the median, and every
    silhouette against it would be empty (or only what moved): that is detected as most
    frames differing from the median by more than the threshold in fewer than
    ``min_area_px`` pixels (one frame alone is its own median, so it always fails).
    """
    thr = float(cfg.threshold)
    still = 0
    for im in imgs:
        _, m = cv2.threshold(_absdiff(im, bg), thr, 255, cv2.THRESH_BINARY)
        still += cv2.countNonZero(m) < cfg.min_area_px
    if 2 * still > len(imgs):
        raise ValueError(
            f"camera {cam!r}: the background learnt as the per-pixel median of the first "
            f"{len(imgs)} frames matches {still} of them (fewer than {cfg.min_area_px} px differ "
            f"by more than {thr:g}): the catheter did not move over those frames, so it is part "
            "of the learnt background and its silhouettes would be empty; ship catheter-free "
            f"background images with the recording (images/background_{cam}.png)"
        )


def _otsu_fallback(img: np.ndarray, mode: str) -> np.ndarray:
    g = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    kind = cv2.THRESH_BINARY_INV if mode == "otsu_dark" else cv2.THRESH_BINARY
    _, m = cv2.threshold(g, 0, 255, kind | cv2.THRESH_OTSU)
    return m


def _kernel(px: int) -> np.ndarray | None:
    return (
        None if px <= 0 else cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    )


def _check_fraction(camera: str, n_px: int, total_px: int, cfg: SegmentationConfig) -> None:
    """A catheter is a thin body: a silhouette over a large share of the image is a bad frame.

    An all-dark frame (lights off, lens cap) or a background that does not match the scene
    differs from the background everywhere; its "silhouette" would carve the whole workspace.
    """
    frac = n_px / max(total_px, 1)
    if frac > cfg.max_foreground_fraction:
        raise ValueError(
            f"camera {camera!r}: silhouette covers {100 * frac:.0f}% of the image (more than "
            f"max_foreground_fraction = {100 * cfg.max_foreground_fraction:.0f}%): lights off, "
            "lens cap, or a background that does not match the scene"
        )


def segment_one(
    image: np.ndarray, background: np.ndarray | None, config: SegmentationConfig, camera: str = "?"
) -> tuple[np.ndarray, float]:
    """The silhouette (bool H x W) and quality of one camera image."""
    cfg = config
    img, _ = _grey_u8(image, f"camera {camera!r}")
    thr = float(cfg.threshold)
    if background is None:
        if cfg.fallback == "error":
            raise ValueError(f"camera {camera!r}: no background image and no learnt background")
        raw = _otsu_fallback(img, cfg.fallback)
        diff = None
    else:
        bg, _ = _grey_u8(background, f"background of camera {camera!r}")
        if bg.ndim != img.ndim and bg.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        elif bg.ndim != img.ndim:
            bg = cv2.cvtColor(bg, cv2.COLOR_BGR2GRAY)
        if bg.shape != img.shape:
            raise ValueError(
                f"camera {camera!r}: background is {bg.shape[1]}x{bg.shape[0]}, "
                f"image is {img.shape[1]}x{img.shape[0]}"
            )
        raw = None
        diff = _absdiff(img, bg)
        if cfg.blur_px > 0:
            k = cfg.blur_px | 1
            diff = cv2.GaussianBlur(diff, (k, k), 0)
        if cfg.threshold_mode == "otsu":
            t_otsu, _ = cv2.threshold(diff, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
            thr = max(thr, float(t_otsu))
        # cv2.threshold's test on uint8 is d > floor(thr): counted and boxed on the difference
        # itself where that can be done a word at a time; the thresholded image is then made
        # in the box alone (outside it nothing exceeds the threshold)
        counted = _count_box_above(diff, int(np.floor(thr)))
        if counted is None:
            _, raw = cv2.threshold(diff, thr, 255, cv2.THRESH_BINARY)
    if raw is None:
        n_raw, (x, y, w, h) = counted
    else:
        n_raw, (x, y, w, h) = _count_box(raw)
    H, W = img.shape[:2]
    _check_fraction(camera, n_raw, H * W, cfg)
    mask = np.zeros((H, W), dtype=bool)
    if w == 0 or h == 0:
        return mask, 0.0
    m = cfg.roi_margin_px + max(cfg.open_px, cfg.close_px)
    x0, y0, x1, y1 = max(x - m, 0), max(y - m, 0), min(x + w + m, W), min(y + h + m, H)
    if raw is None:
        _, roi = cv2.threshold(diff[y0:y1, x0:x1], thr, 255, cv2.THRESH_BINARY)
    else:
        roi = raw[y0:y1, x0:x1]
    if diff is not None and cfg.half_max_px > 0:
        # Edge at half the local contrast: a blurred step crosses 50% at the true edge, a fixed
        # low threshold lies in the blur's tail and fattens the silhouette by ~1 px per side.
        d = diff[y0:y1, x0:x1]
        peak = cv2.dilate(d, _kernel(cfg.half_max_px))
        half = cv2.compare(cv2.multiply(d, 2), peak, cv2.CMP_GE)
        roi = cv2.bitwise_and(roi, half)
    n_fg = int(cv2.countNonZero(roi))
    k_open, k_close = _kernel(cfg.open_px), _kernel(cfg.close_px)
    if k_open is not None:
        roi = cv2.morphologyEx(roi, cv2.MORPH_OPEN, k_open)
    if k_close is not None:
        roi = cv2.morphologyEx(roi, cv2.MORPH_CLOSE, k_close)
    # BBDT (block-based decision tree) labels 8-connected components in about half the time
    # of OpenCV's default; the components are the same. Their areas are counted from the
    # labels (compiled): OpenCV's statistics cost five times the labelling itself
    n, labels = cv2.connectedComponentsWithAlgorithm(roi, 8, cv2.CV_32S, cv2.CCL_BBDT)
    if n <= 1:
        return mask, 0.0
    areas = _label_areas(labels, n)[1:]
    order = np.argsort(areas)[::-1]
    largest = areas[order[0]]
    keep = [
        int(i) + 1
        for i in order[: cfg.max_components]
        if areas[i] >= cfg.min_area_px and areas[i] >= cfg.min_fraction_of_largest * largest
    ]
    if not keep:
        return mask, 0.0
    sub8 = cv2.inRange(labels, keep[0], keep[0])
    for k in keep[1:]:
        sub8 = cv2.bitwise_or(sub8, cv2.inRange(labels, k, k))
    if cfg.fill_holes_px > 0:
        # a specular highlight on the body can match the background: fill small holes (a
        # catheter's silhouette has none, except a loop of a curled body, which is large).
        # Holes are the background regions that do not reach the box's border: a flood fill
        # from a one-pixel frame around the box removes every region that does.
        inv = cv2.copyMakeBorder(cv2.bitwise_not(sub8), 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=255)
        cv2.floodFill(inv, None, (0, 0), 0, flags=4)
        holes = inv[1:-1, 1:-1]
        if cv2.countNonZero(holes):
            hx, hy, hw, hh = cv2.boundingRect(holes)
            hbox = holes[hy : hy + hh, hx : hx + hw]
            nh, hl = cv2.connectedComponents(hbox, connectivity=4)
            small = np.flatnonzero(_label_areas(hl, nh)[1:] <= cfg.fill_holes_px) + 1
            if small.size:
                lut = np.zeros(nh, dtype=np.uint8)
                lut[small] = 255
                fill = lut[hl]
                box = sub8[hy : hy + hh, hx : hx + hw]
                cv2.bitwise_or(box, fill, dst=box)
    sub = sub8 > 0
    mask[y0:y1, x0:x1] = sub
    kept = int(cv2.countNonZero(sub8))
    _check_fraction(camera, kept, H * W, cfg)
    share = min(1.0, kept / max(n_fg, 1))
    if diff is None:
        contrast = 1.0
    else:
        # median of the kept pixels' difference from their histogram (uint8: exact)
        hist = cv2.calcHist([diff[y0:y1, x0:x1]], [0], sub8, [256], [0, 256]).ravel()
        cum = np.cumsum(hist)
        lo_v = int(np.searchsorted(cum, (kept - 1) // 2 + 1))
        hi_v = int(np.searchsorted(cum, kept // 2 + 1))
        med = 0.5 * (lo_v + hi_v)
        contrast = float(np.clip((med - thr) / max(thr, 1.0), 0.0, 1.0))
    return mask, float(share * contrast)


def segment(
    images: Mapping[str, np.ndarray],
    backgrounds: Mapping[str, np.ndarray | None],
    config: SegmentationConfig | None = None,
) -> Silhouettes:
    """Silhouettes of every camera's image. Raises ValueError naming the camera on bad input.

    Example::

        sil = segment({"top": img_top, "side": img_side}, {"top": bg_top, "side": bg_side})
        sil.masks["top"]  # bool H x W; sil.quality["top"] in [0, 1]
    """
    cfg = config or SegmentationConfig()
    if not images:
        raise ValueError("segment: no images")
    masks, quality = {}, {}
    for cam, img in images.items():
        masks[cam], quality[cam] = segment_one(img, backgrounds.get(cam), cfg, cam)
    return Silhouettes(masks=masks, quality=quality)


# --------------------------------------------------------------------------- compiled kernels


def _words_ok(a: np.ndarray) -> bool:
    """A uint8 image whose rows can be read as 64-bit words (little-endian byte order)."""
    return (
        a.dtype == np.uint8
        and a.ndim == 2
        and a.flags.c_contiguous
        and a.shape[1] % 8 == 0
        and sys.byteorder == "little"
    )


def _count_box(raw: np.ndarray) -> tuple[int, tuple[int, int, int, int]]:
    """cv2.countNonZero and cv2.boundingRect of a uint8 image, in one compiled pass over it as
    64-bit words where its rows allow (a third of the two OpenCV calls' time)."""
    if _words_ok(raw):
        n, x, y, w, h = _count_box_words(raw.view(np.uint64), 0)
        return int(n), (int(x), int(y), int(w), int(h))
    return int(cv2.countNonZero(raw)), cv2.boundingRect(raw)


def _count_box_above(diff: np.ndarray, t: int) -> tuple[int, tuple[int, int, int, int]] | None:
    """Count and box of the pixels of a uint8 image above t (0 <= t <= 127), in one pass over
    it as 64-bit words; None where that does not apply."""
    if not (0 <= t <= 127 and _words_ok(diff)):
        return None
    n, x, y, w, h = _count_box_words(diff.view(np.uint64), t)
    return int(n), (int(x), int(y), int(w), int(h))


@njit(cache=True)
def _count_box_words(words, t):
    """Count and box (x, y, w, h) of the bytes above t (0 <= t <= 127) of an image viewed as
    (H, W / 8) uint64. The eight bytes of a word are compared at once: x > t exactly where x
    has its high bit set or (x & 0x7f) + (0x7f - t) carries into it, which stays inside the
    byte; a word with a byte above t has that byte's high bit in the mask. Rows are tested a
    word at a time, the bytes only of the words that hold one (little-endian: byte b of word q
    is column 8 q + b)."""
    H, n = words.shape
    hi = np.uint64(0x8080808080808080)
    lo = np.uint64(0x7F7F7F7F7F7F7F7F)
    c = np.uint64(0x0101010101010101) * np.uint64(0x7F - t)
    ones = np.uint64(0x0101010101010101)
    s7, s56 = np.uint64(7), np.uint64(56)
    cnt = 0
    x0, y0, x1, y1 = 8 * n, -1, -1, -1
    for r in range(H):
        acc = np.uint64(0)
        for q in range(n):
            x = words[r, q]
            acc |= (x | ((x & lo) + c)) & hi
        if acc == 0:
            continue
        if y0 < 0:
            y0 = r
        y1 = r
        for q in range(n):
            x = words[r, q]
            mk = (x | ((x & lo) + c)) & hi
            if mk:
                cnt += int(((mk >> s7) * ones) >> s56)  # bytes above t: one bit each
                for b in range(8):
                    if (mk >> np.uint64(8 * b + 7)) & np.uint64(1):
                        x0 = min(x0, 8 * q + b)
                        break
                for b in range(7, -1, -1):
                    if (mk >> np.uint64(8 * b + 7)) & np.uint64(1):
                        x1 = max(x1, 8 * q + b)
                        break
    if cnt == 0:
        return 0, 0, 0, 0, 0
    return cnt, x0, y0, x1 - x0 + 1, y1 - y0 + 1


@njit(cache=True)
def _label_areas(labels, n):
    """Pixels per label (0..n-1) of a label image: the CC_STAT_AREA column of OpenCV's stats.

    The background (label 0, most pixels) is what is left: one increment per pixel into the
    same counter would serialise on it."""
    out = np.zeros(n, dtype=np.int32)  # OpenCV's dtype: argsort's order of equal areas
    H, W = labels.shape
    fg = 0
    for r in range(H):
        for q in range(W):
            k = labels[r, q]
            if k != 0:
                out[k] += 1
                fg += 1
    out[0] = H * W - fg
    return out
