"""One camera image to its silhouette (see the package docstring for the method)."""

from __future__ import annotations

import functools
import math
import weakref
from collections.abc import Mapping
from concurrent.futures import Executor, wait

import cv2
import numpy as np

from pipeline.config import SegmentationConfig
from pipeline.segmentation.closing import _close_tube, _close_tube_box, _fill_holes  # noqa: F401
from pipeline.segmentation.kernels import (
    _count_box,
    _label_areas,
    block_means,
    box_diff,
    count_box_sum,
    grow_seeds,
    half_covered,
    labels_in_disc,
    median_f32,
    nearest_map,
    threshold_near,
)
from pipeline.segmentation.kernels_bits import open_close_bits, symmetric_half_widths
from pipeline.segmentation.kernels_coarse import coarse_fast_ok, coarse_pass
from pipeline.segmentation.kernels_edge import half_max_cut_rows
from pipeline.segmentation.prior import TubePrior
from pipeline.segmentation.stats import (
    FrameStats,
    background_bands,
    frame_stats,
    gaussian_noise_gain,
    grey_u8,
    mono,
)
from pipeline.segmentation.translucent import chord_cut, signed_diff
from pipeline.types import Silhouettes

Box = tuple[int, int, int, int]  # x0, y0, x1, y1 (pixels, x1 and y1 exclusive)
SIGMA_FLOOR_DN = 0.29  # 1/sqrt(12): the 8-bit quantisation of a noise-free image


@functools.lru_cache(maxsize=16)
def _kernel(px: int) -> np.ndarray | None:
    return (
        None if px <= 0 else cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    )


@functools.lru_cache(maxsize=16)
def _kernel_half_widths(px: int) -> np.ndarray | None:
    """The rows' half widths of :func:`_kernel` (kernels_bits), None without one."""
    k = _kernel(px)
    hw = None if k is None else symmetric_half_widths(k)
    if hw is not None:
        hw.flags.writeable = False  # (shared by the threads' chains)
    return hw


def check_fraction(camera: str, n_px: int, total_px: int, cfg: SegmentationConfig) -> None:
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


def _otsu(img: np.ndarray, mode: str) -> np.ndarray:
    kind = cv2.THRESH_BINARY_INV if mode == "otsu_dark" else cv2.THRESH_BINARY
    _, m = cv2.threshold(mono(img), 0, 255, kind | cv2.THRESH_OTSU)
    return m


def _half_max_radius(cfg: SegmentationConfig, prior: TubePrior | None) -> int:
    """The radius of the contrast that an edge is half of (module docstring): a tube width
    and a bit with a prior (so that a shadow beside the body, at half the body's contrast or
    less, falls below it), else ``half_max_px``."""
    if prior is None or cfg.half_max_px == 0:
        return cfg.half_max_px
    return max(cfg.half_max_px, math.ceil(cfg.shadow_radius_tubes * prior.tube_width_px))


def segment_one(
    image: np.ndarray,
    background: np.ndarray | None,
    config: SegmentationConfig,
    camera: str = "?",
    *,
    prior: TubePrior | None = None,
    roi: Box | None = None,
    out: np.ndarray | None = None,
) -> tuple[np.ndarray, dict[str, float]]:
    """The silhouette (bool H x W) of one camera image and its quality figures (keys without
    the camera: ``quality``, ``noise_dn``, ``cnr``, ``touches_border``, ``length_fraction``,
    ``base_found``, ``gain``, ``offset_dn``; see :func:`segment`). ``out``: with ``roi``, an
    all-False bool H x W array the mask may be written into (only inside the ROI) instead of a
    new one (see :func:`segment`)."""
    cfg = config
    img = grey_u8(image, f"camera {camera!r}")
    H, W = img.shape[:2]
    if background is None:
        if cfg.fallback == "error":
            raise ValueError(f"camera {camera!r}: no background image and no learnt background")
        raw = _otsu(img, cfg.fallback)
        n, _box = _count_box(raw)
        check_fraction(camera, n, H * W, cfg)
        x0, y0, x1, y1 = 0, 0, W, H
        if roi is not None:
            x0, y0, x1, y1 = _clip_box(roi, W, H)
        sub = raw[y0:y1, x0:x1]
        mask = np.zeros((H, W), bool)
        q = _empty_quality(float("nan"), None)
        if cv2.countNonZero(sub):
            k, q = _select(sub, None, (x0, y0), (W, H), cfg, prior, 0.0, None)
            mask[y0:y1, x0:x1] = k > 0
        return mask, q
    f = cfg.coarse_factor if min(H, W) >= 4 * cfg.coarse_factor else 1
    prep = _prepared(background, img.ndim, f, cfg.stats_band_step, camera)
    bg = prep["bg"]
    if bg.ndim == 2 and img.ndim == 3:
        img = mono(img)
    if bg.shape != img.shape:
        raise ValueError(
            f"camera {camera!r}: background is {bg.shape[1]}x{bg.shape[0]}, "
            f"image is {img.shape[1]}x{img.shape[0]}"
        )
    g_img = mono(img)
    st = frame_stats(
        g_img,
        prep["bands"],
        f,
        cfg.stats_band_step,
        cfg.fit_gain_offset,
        cfg.max_gain_change,
        cfg.max_offset_dn,
    )
    f = st.factor
    # a frame that differs from its background over half of it (lights off in part of it)
    # has a MAD that is not noise: capped, so that it is found (and refused) below
    sigma = min(max(st.sigma_dn, SIGMA_FLOOR_DN), cfg.max_noise_dn)
    sigma_c = min(max(st.sigma_block_dn, SIGMA_FLOOR_DN / f), cfg.max_noise_dn)
    if cfg.threshold_mode == "noise":
        strong_c = max(cfg.k_strong * sigma_c, cfg.min_strong_dn)
        weak_c = max(cfg.k_weak * sigma_c, cfg.min_weak_dn)
    else:  # fixed (or otsu, below): one threshold, seeds and growth alike
        strong_c = weak_c = float(cfg.threshold)

    # ---- the coarse pass: f x f block means of the region (the image, or the ROI aligned to
    # the blocks), their difference from the background's, hysteresis
    Hc, Wc = H // f, W // f
    cx0, cy0, cx1, cy1 = 0, 0, Wc, Hc
    if roi is not None:
        x0, y0, x1, y1 = _clip_box(roi, W, H)
        cx0, cy0 = x0 // f, y0 // f
        cx1, cy1 = min(-(-x1 // f), Wc), min(-(-y1 // f), Hc)
    if cx1 <= cx0 or cy1 <= cy0:
        return np.zeros((H, W), bool), _empty_quality(sigma, st)
    region = g_img[cy0 * f : cy1 * f, cx0 * f : cx1 * f]
    bc0 = prep["coarse"][cy0:cy1, cx0:cx1]
    if cfg.threshold_mode != "otsu" and coarse_fast_ok(region, f):
        # block means, difference, seeds and their growth in one compiled pass and a flood
        # fill from the seeds it listed (kernels_coarse: the chain below, bit for bit)
        dc, coarse, seeds_c, n_coarse, cbox = coarse_pass(
            region, bc0, st.gain, st.offset_dn, st.applied, strong_c, weak_c
        )
    else:
        ic = block_means(region, f)
        bc = bc0 * np.float32(st.gain) + np.float32(st.offset_dn) if st.applied else bc0
        dc = cv2.absdiff(ic, bc)
        if cfg.threshold_mode == "otsu":
            t_otsu, _ = cv2.threshold(cv2.convertScaleAbs(dc), 0, 255, cv2.THRESH_OTSU)
            strong_c = weak_c = max(float(cfg.threshold), float(t_otsu))
        # hysteresis by flood fill from the seeds (kernels.grow_seeds: stats.hysteresis' mask,
        # the seeds' values with it): only the seeded components are visited
        coarse, seeds_c = grow_seeds(dc, strong_c, weak_c)
        n_coarse = int(np.count_nonzero(coarse))
        cbox = None
    check_fraction(camera, n_coarse * f * f, H * W, cfg)
    if n_coarse == 0:
        return np.zeros((H, W), bool), _empty_quality(sigma, st)

    # ---- the box: the coarse foreground's, grown by what the full-resolution steps reach
    R = _half_max_radius(cfg, prior)
    margin = cfg.roi_margin_px + max(cfg.open_px, cfg.close_px) + R
    g = -(-margin // f)
    c8 = coarse.view(np.uint8)  # (bool is one byte: 0/1, as astype gives)
    bx, by, bw, bh = cv2.boundingRect(c8) if cbox is None else cbox
    bx0, by0 = max(bx - g, 0), max(by - g, 0)
    bx1, by1 = min(bx + bw + g, cx1 - cx0), min(by + bh + g, cy1 - cy0)
    x0, y0 = (cx0 + bx0) * f, (cy0 + by0) * f
    x1 = W if cx0 + bx1 == Wc else (cx0 + bx1) * f
    y1 = H if cy0 + by1 == Hc else (cy0 + by1) * f
    # full resolution looks only next to the coarse foreground: its blocks and their
    # neighbours within two blocks (a block's edge is that far from the pixel edge at most)
    near = cv2.dilate(c8[by0:by1, bx0:bx1], np.ones((5, 5), np.uint8))
    contrast = float(median_f32(seeds_c)) if seeds_c.size else float(strong_c)
    s_edge = cfg.edge_snr * sigma / (2.0 * math.sqrt(math.pi) * max(contrast, 1e-3))
    s_max = cfg.max_edge_sigma_px
    if prior is not None:
        s_max = min(s_max, prior.tube_width_px / 6.0)
    # a translucent tube (module docstring): its contrast is its chord, ~a sqrt(1 - t^2)
    # across it, so half the peak lies 13 % of the radius inside the rim (2 px on the body, 6
    # on the magnet at BigMag's scale); its edge is at a lower share of the peak of a wider
    # window, on a difference smoothed enough for that share to clear the noise
    hp = cfg.half_max_px
    translucent = (
        prior is not None
        and cfg.threshold_mode == "noise"
        and hp > 0
        and contrast < cfg.translucent_cnr * sigma
    )
    if translucent:
        s_edge = max(s_edge, cfg.translucent_edge_sigma_px)
        hp = max(hp, math.ceil(prior.tube_width_px))
    s_edge = min(s_edge, s_max)
    if s_edge < 0.5:
        s_edge = 0.0
    # ---- the work box: full resolution only where a pixel can be kept (``near``) and what its
    # steps read around it (_work_margin); the box's margin is for the shadow's block steps.
    # Why: the box is ~2-3x the area of the pixels that matter, and every full-resolution pass
    # over it cost ~0.1-0.3 ms. The results inside are those of the whole box (module notes)
    (wx0, wy0, wx1, wy1), (ox, oy) = _work_box(near, f, (x0, y0, x1, y1), prior, cfg, s_edge, hp)
    # each work-box pixel's block of the box (OpenCV's nearest-neighbour map: a block's
    # figures are looked up, not resized to pixels)
    ymap = nearest_map(near.shape[0], y1 - y0)[wy0 - y0 : wy1 - y0]
    xmap = nearest_map(near.shape[1], x1 - x0)[wx0 - x0 : wx1 - x0]

    # ---- full resolution in the box: the difference, smoothed across the tube only as much
    # as the measured contrast-to-noise needs (a sharp edge where it can be)
    if cfg.threshold_mode == "noise":
        sigma_s = sigma
        if s_edge > 0:
            sigma_s *= min(1.0, gaussian_noise_gain(s_edge) * max(st.correlation, 1.0))
        k_px = cfg.translucent_k_pixel if translucent else cfg.k_pixel
        weak = max(k_px * sigma_s, cfg.min_weak_dn)
    else:
        weak = weak_c
    # each row's first and last + 1 set column of the threshold (kernels._threshold_runs
    # records them as it writes it): the half-maximum cut visits only those spans
    ext = (np.empty(wy1 - wy0, np.int32), np.empty(wy1 - wy0, np.int32))
    if translucent:
        # the signed difference (the tube's polarity from the coarse foreground): smoothed,
        # |difference| keeps ~0.8 sigma of noise everywhere, ~a third of the contrast
        ic = block_means(region, f)  # (the fast coarse pass keeps only their difference)
        bc = bc0 * np.float32(st.gain) + np.float32(st.offset_dn) if st.applied else bc0
        polarity = float(np.median((ic - bc)[coarse]))
        box = (wx0, wy0, wx1, wy1)
        d = signed_diff(g_img, prep["grey"], box, st.gain, st.offset_dn, st.applied, polarity)
        raw = None
    else:
        ic, bgc = img[wy0:wy1, wx0:wx1], bg[wy0:wy1, wx0:wx1]
        d, raw = box_diff(
            ic, bgc, st.gain, st.offset_dn, st.applied, weak, near, ymap, xmap, s_edge == 0, ext
        )
    if s_edge > 0:
        k = 2 * math.ceil(3 * s_edge) + 1
        ds = cv2.GaussianBlur(d, (k, k), s_edge, borderType=cv2.BORDER_REPLICATE)
        raw = threshold_near(ds, weak, near, ymap, xmap, ext)
    else:
        ds = d
        if raw is None:  # a translucent tube not smoothed (translucent_edge_sigma_px = 0)
            raw = threshold_near(ds, weak, near, ymap, xmap, ext)
    shape = float("nan")
    if translucent:  # the edge of the chord (translucent.py)
        shape = chord_cut(raw, ds, prior.tube_width_px, s_edge, cfg.translucent_edge_fraction)
    elif cfg.half_max_px > 0:
        shadow = None
        if R > cfg.half_max_px and prior is not None:
            shadow = _shadow_cut(raw, dc[by0:by1, bx0:bx1], f, R, prior.tube_width_px, (ox, oy))
        # Edge at half the local contrast: a blurred step crosses 50% at the true edge, a low
        # threshold lies in the blur's tail (square window: OpenCV's separable max filter,
        # 4x faster than a disc). And where a shadow lies beside the body, the edge between
        # the two levels: the blurred step from the body to the shadow crosses half way
        # between them, not at half the body's contrast (which lies ~0.7 sigma into the
        # shadow). The level outside is the least difference within half_max_px, if below
        # half the peak (else it is the body itself, or the magnet beside it). Both in one
        # compiled pass (kernels.half_max_cut)
        hk = 2 * hp + 1
        # the filters only over the foreground's box grown by their reach (a window there
        # holds what it holds in the work box; a numpy view is its own image to OpenCV)
        rx, ry, rw, rh = cv2.boundingRect(raw)
        if rw:
            ya, yb = max(ry - hp, 0), min(ry + rh + hp, raw.shape[0])
            xa, xb = max(rx - hp, 0), min(rx + rw + hp, raw.shape[1])
            dsc, ym, xm = ds[ya:yb, xa:xb], ymap[ya:yb], xmap[xa:xb]
            peak = cv2.dilate(dsc, np.ones((hk, hk), np.uint8))
            if shadow is not None:
                zone, pc = shadow
                floor = _floor_in_zone(dsc, zone, ym, xm, hp)
                half_max_cut_rows(raw, ds, peak, floor, zone, pc, ymap, xmap, True, ya, xa, *ext)
            else:
                half_max_cut_rows(raw, ds, peak, peak, near, dc, ymap, xmap, False, ya, xa, *ext)
    x0, y0, x1, y1 = wx0, wy0, wx1, wy1
    fillable = None
    if prior is not None and cfg.tube_close_fraction > 0:

        def fillable() -> np.ndarray:
            """What a concavity of the silhouette may be filled with (_close_tube): pixels
            that differ from the background in a difference smoothed over ~2 px, above k_weak
            of its noise (made only for a silhouette with a notch)."""
            s2 = 2.0
            k2 = 2 * math.ceil(3 * s2) + 1
            d2 = cv2.GaussianBlur(d, (k2, k2), s2, borderType=cv2.BORDER_REPLICATE)
            s2n = sigma * min(1.0, gaussian_noise_gain(s2) * max(st.correlation, 1.0))
            return cv2.compare(d2, float(max(cfg.k_weak * s2n, cfg.min_weak_dn)), cv2.CMP_GT)

    kept, q = _select(raw, ds, (x0, y0), (W, H), cfg, prior, weak, d, fillable)
    # the full-size mask made only now: clearing its 2.4 MB before _select evicted the work
    # box's arrays from the cache just before _select read them
    use_out = roi is not None and out is not None and out.shape == (H, W) and out.dtype == bool
    mask = out if use_out else np.zeros((H, W), dtype=bool)
    if roi is not None:  # the block-aligned box can reach a few pixels past the ROI: only
        # the box's part inside the ROI is written (clearing the mask outside it touched
        # whole rows and columns of the image)
        rx0, ry0, rx1, ry1 = _clip_box(roi, W, H)
        ix0, iy0, ix1, iy1 = max(x0, rx0), max(y0, ry0), min(x1, rx1), min(y1, ry1)
        if ix1 > ix0 and iy1 > iy0:
            sub = kept[iy0 - y0 : iy1 - y0, ix0 - x0 : ix1 - x0]
            np.greater(sub, 0, out=mask[iy0:iy1, ix0:ix1])  # (no temporary of the box)
    else:
        np.greater(kept, 0, out=mask[y0:y1, x0:x1])
    check_fraction(camera, int(q.pop("_kept_px", 0)), H * W, cfg)
    q.update(
        {
            "noise_dn": float(st.sigma_dn),
            "gain": float(st.gain),
            "offset_dn": float(st.offset_dn),
            "edge_sigma_px": float(s_edge),
            "translucent": 1.0 if translucent else 0.0,
            "profile_shape": shape,
        }
    )
    q["cnr"] = q.pop("_mean_contrast_dn", float("nan")) / sigma
    return mask, q


_PREPARED: dict[int, tuple[weakref.ref, dict]] = {}


def _prepared(background: np.ndarray, img_ndim: int, f: int, step: int, camera: str) -> dict:
    """A background as segmentation uses it (uint8, its grey, its sample bands, its block
    means), made once per background array: backgrounds are read-only (a recording's, or a
    BackgroundModel's), and these cost ~3 ms a 1936 x 1216 image."""
    key = id(background)
    hit = _PREPARED.get(key)
    sub = (img_ndim, f, step)
    if hit is not None and hit[0]() is background and sub in hit[1]:
        return hit[1][sub]
    bg = grey_u8(background, f"background of camera {camera!r}")
    if bg.ndim == 3 and img_ndim == 2:
        bg = mono(bg)
    g = mono(bg)
    out = {"bg": bg, "grey": g, "bands": background_bands(g, f, step), "coarse": block_means(g, f)}
    try:
        ref = weakref.ref(background)
    except TypeError:  # not weak-referenceable (a list): not cached
        return out
    if hit is None or hit[0]() is not background:
        if len(_PREPARED) >= 16:
            _PREPARED.pop(next(iter(_PREPARED)))
        hit = (ref, {})
        _PREPARED[key] = hit
    hit[1][sub] = out
    return out


def _shadow_cut(raw, dc_box, f: int, R: int, tube_width_px: float, offset=(0, 0)):
    """Where to look for a shadow and the contrast it must reach there, on the blocks of the
    box (uint8 zone, float32 peak of the block means), or None: where the foreground is
    wider than the tube (the largest inscribed disc above 0.65 tube widths across: the body
    and a shadow beside it; also the magnet, and the body crossing itself), what has less
    than half the contrast of the block means within R (a tube width and a bit) is cut
    (kernels.half_max_cut). The shadow darkens the backdrop by a ratio (~25 %, ~44 DN on
    175), the dark catheter by ~130 DN: the shadow falls below half of the body next to it;
    two stretches of catheter (body on body, body and magnet) do not. Elsewhere (a tube
    alone) the contrast may vary along the body as the backdrop behind a light catheter
    does: only the local half-contrast edge applies there.

    ``raw`` may be a work box inside the box of ``dc_box``, at ``offset`` blocks (x, y) in
    it: the block steps run on the whole box (raw is empty outside the work box)."""
    # all on the blocks (a sixteenth of the pixels): the foreground's inscribed radius, the
    # zone within R of where it is wide, and the block means' peak within R
    ox, oy = offset
    wc, hc = raw.shape[1] // f, raw.shape[0] // f
    if raw.shape[1] % f or raw.shape[0] % f:  # a box of part blocks (at the image's edge)
        ox, oy, wc, hc = 0, 0, dc_box.shape[1], dc_box.shape[0]
    raw_c = np.zeros(dc_box.shape, np.uint8)
    if f == 4 and (raw.shape[1], raw.shape[0]) == (4 * wc, 4 * hc):  # compiled, the same
        raw_c[oy : oy + hc, ox : ox + wc] = half_covered(raw, 4)  # blocks (kernels.py)
    else:
        raw_c[oy : oy + hc, ox : ox + wc] = cv2.compare(
            cv2.resize(raw, (wc, hc), interpolation=cv2.INTER_AREA), 127, cv2.CMP_GT
        )
    dist = cv2.distanceTransform(raw_c, cv2.DIST_L2, 3)
    wide_c = cv2.compare(dist, 0.65 * tube_width_px / f, cv2.CMP_GT)
    x, y, w, h = cv2.boundingRect(wide_c)
    if not w:
        return None
    rc = -(-R // f)
    ker = np.ones((2 * rc + 1, 2 * rc + 1), np.uint8)
    # both dilations only on the zone's box (the wide blocks' box grown by rc) and the blur on
    # that grown by one more block (what the dilation reads there, each 3 x 3 window whole):
    # the zone is empty outside it, and the peak is read only inside the zone (half_max_cut).
    # Why: the wide blocks are the magnet's few (~0.05 ms an image on the whole box)
    Hb, Wb = wide_c.shape
    zx0, zy0, zx1, zy1 = max(x - rc, 0), max(y - rc, 0), min(x + w + rc, Wb), min(y + h + rc, Hb)
    zone = np.zeros_like(wide_c)
    zone[zy0:zy1, zx0:zx1] = cv2.dilate(wide_c[zy0:zy1, zx0:zx1], ker)
    bx0, by0, bx1, by1 = (
        max(zx0 - rc - 1, 0),
        max(zy0 - rc - 1, 0),
        min(zx1 + rc + 1, Wb),
        min(zy1 + rc + 1, Hb),
    )
    pc = np.empty(dc_box.shape, np.float32)  # (undefined outside the zone)
    pk = cv2.dilate(cv2.blur(dc_box[by0:by1, bx0:bx1], (3, 3)), ker)
    pc[zy0:zy1, zx0:zx1] = pk[zy0 - by0 : zy1 - by0, zx0 - bx0 : zx1 - bx0]
    return zone, pc


def _floor_in_zone(ds, zone, ymap, xmap, hp: int) -> np.ndarray:
    """cv2.erode of ``ds`` by a (2 hp + 1)^2 square where it is read: inside the box of the
    shadow's zone (blocks, mapped to pixels by ymap/xmap), from that box grown by hp (the same
    windows); elsewhere undefined. Why: the zone is where the foreground is wide (the magnet,
    a shadow beside the body), a small part of the foreground's box."""
    floor = np.empty_like(ds)
    rows = np.flatnonzero(zone.any(axis=1)[ymap])
    cols = np.flatnonzero(zone.any(axis=0)[xmap])
    if not rows.size or not cols.size:
        return floor
    y0, y1, x0, x1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    ya, yb = max(y0 - hp, 0), min(y1 + hp, ds.shape[0])
    xa, xb = max(x0 - hp, 0), min(x1 + hp, ds.shape[1])
    er = cv2.erode(ds[ya:yb, xa:xb], np.ones((2 * hp + 1, 2 * hp + 1), np.uint8))
    floor[y0:y1, x0:x1] = er[y0 - ya : y1 - ya, x0 - xa : x1 - xa]
    return floor


def _work_margin(
    f: int, prior: TubePrior | None, cfg: SegmentationConfig, s_edge: float, hp: int | None = None
) -> int:
    """How far (px, a multiple of f) from the pixels that can be kept (the blocks ``near`` the
    coarse foreground) the full-resolution steps read: the half-maximum window and the
    smoothing's kernel under it; the tube closing's reach and its ~2 px smoothing
    (_close_tube, with a ring of background outside it); the morphology."""
    kr = math.ceil(3 * s_edge) if s_edge > 0 else 0
    hp = cfg.half_max_px if hp is None else hp
    m = max(hp + kr, 2 * (cfg.open_px + cfg.close_px) + 2)
    if prior is not None and cfg.tube_close_fraction > 0:
        m = max(m, math.ceil(cfg.tube_close_fraction * prior.tube_width_px) + 6 + 4)
    return -(-(m + 2) // f) * f


def _work_box(near, f, box, prior, cfg, s_edge, hp=None):
    """The work box (x0, y0, x1, y1 px) inside ``box`` and its offset (x, y) in blocks: the
    bounding box of ``near`` (blocks of the box) grown by _work_margin, when the box is whole
    blocks of an even f (else the box itself: its block-to-pixel maps are not a plain
    replication there, or the tube closing's 2 x 2 half-resolution pixels would not align)."""
    x0, y0, x1, y1 = box
    hb, wb = near.shape
    if (x1 - x0) != wb * f or (y1 - y0) != hb * f or f % 2:
        return box, (0, 0)  # (an odd f: the tube closing's half-resolution grid would move)
    ax, ay, aw, ah = cv2.boundingRect(near)
    g = _work_margin(f, prior, cfg, s_edge, hp) // f
    bx0, by0 = max(ax - g, 0), max(ay - g, 0)
    bx1, by1 = min(ax + aw + g, wb), min(ay + ah + g, hb)
    return (x0 + bx0 * f, y0 + by0 * f, x0 + bx1 * f, y0 + by1 * f), (bx0, by0)


def _clip_box(roi: Box, W: int, H: int) -> Box:
    x0, y0, x1, y1 = (round(v) for v in roi)
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    if x1 <= x0 or y1 <= y0:
        raise ValueError(f"roi {roi} is empty inside the {W}x{H} image")
    return x0, y0, x1, y1


def _empty_quality(sigma: float, st: FrameStats | None) -> dict[str, float]:
    nan = float("nan")
    return {
        "quality": 0.0,
        "noise_dn": float(sigma) if st is None else float(st.sigma_dn),
        "cnr": 0.0,
        "touches_border": 0.0,
        "length_fraction": 0.0,
        "base_found": nan,
        "gain": nan if st is None else float(st.gain),
        "offset_dn": nan if st is None else float(st.offset_dn),
        "edge_sigma_px": 0.0,
        "translucent": 0.0,
        "profile_shape": nan,
    }


def _select(raw, ds, origin, image_wh, cfg, prior, thr, d, fillable=None):
    """Morphology, components, holes on ``raw`` (uint8 box at ``origin``): the kept mask
    (uint8) and the quality figures (``_kept_px``, ``_mean_contrast_dn`` for the caller)."""
    x0, y0 = origin
    W, H = image_wh
    q = _empty_quality(float("nan"), None)
    empty = np.zeros_like(raw)
    n_fg = int(cv2.countNonZero(raw))
    if n_fg == 0:
        return empty, q
    # morphology and components only on the foreground's box grown by what the morphology
    # reaches and a ring of background (at even offsets: the same 2 x 2 blocks for BBDT, so
    # the same labels): outside it all stays background. Why: the work box is 1.2-2x that
    rx, ry, rw, rh = cv2.boundingRect(raw)
    m = 2 * (max(cfg.open_px, 0) + max(cfg.close_px, 0)) + 2
    cx0, cy0 = max(rx - m, 0) & ~1, max(ry - m, 0) & ~1
    cx1, cy1 = min(rx + rw + m, raw.shape[1]), min(ry + rh + m, raw.shape[0])
    rawc = raw[cy0:cy1, cx0:cx1]
    k_open, k_close = _kernel(cfg.open_px), _kernel(cfg.close_px)
    hw_open, hw_close = _kernel_half_widths(cfg.open_px), _kernel_half_widths(cfg.close_px)
    if (k_open is None) == (hw_open is None) and (k_close is None) == (hw_close is None):
        if k_open is not None or k_close is not None:  # both on bit-packed rows (0/1 out):
            rawc = open_close_bits(rawc, hw_open, hw_close)  # OpenCV's bits, ~1/3 the time
    else:
        if k_open is not None:
            rawc = cv2.morphologyEx(rawc, cv2.MORPH_OPEN, k_open)
        if k_close is not None:
            rawc = cv2.morphologyEx(rawc, cv2.MORPH_CLOSE, k_close)
    # BBDT (block-based decision tree) labels 8-connected components in about half the time
    # of OpenCV's default; the components are the same. Their areas are counted from the
    # labels (compiled): OpenCV's statistics cost five times the labelling itself
    n, labels = cv2.connectedComponentsWithAlgorithm(rawc, 8, cv2.CV_32S, cv2.CCL_BBDT)
    if n <= 1:
        return empty, q
    areas = _label_areas(labels, n)
    idx = np.argsort(areas[1:])[::-1] + 1  # (the same order; the test vectorised: a speck's
    order = idx[areas[idx] >= cfg.min_area_px].tolist()  # label is one of dozens)
    if not order:
        return empty, q
    main, base_found = order[0], float("nan")
    if prior is not None and prior.base_in_view():
        # the catheter starts at its base: the largest component that reaches it is the body
        r = prior.base_radius_px
        bx, by = prior.base_px[0] - (x0 + cx0), prior.base_px[1] - (y0 + cy0)
        wx0, wy0 = max(int(bx - r), 0), max(int(by - r), 0)
        wx1, wy1 = min(int(bx + r) + 1, rawc.shape[1]), min(int(by + r) + 1, rawc.shape[0])
        near = np.zeros(n, np.bool_)
        if wx1 > wx0 and wy1 > wy0:  # the labels in the disc (compiled: no index grids)
            near = labels_in_disc(labels, wx0, wy0, wx1, wy1, bx, by, r, n)
        at_base = [k for k in order if near[k]]
        base_found = 1.0 if at_base else 0.0
        if at_base:
            main = at_base[0]
    means = None
    if ds is not None and len(order) > 1:
        sums = np.bincount(labels.ravel(), weights=ds[cy0:cy1, cx0:cx1].ravel(), minlength=n)
        means = sums / np.maximum(areas, 1)
    keep = [main]
    for k in order:
        if len(keep) >= cfg.max_components:
            break
        if k == main or areas[k] < cfg.min_fraction_of_largest * areas[main]:
            continue
        # a shadow cut off from the body (or clutter) is fainter than the body by a ratio
        if means is not None and means[k] < cfg.min_contrast_of_main * means[main]:
            continue
        keep.append(k)
    subc = cv2.compare(labels, keep[0], cv2.CMP_EQ)  # a compare each: cheaper than a LUT
    for k in keep[1:]:
        cv2.bitwise_or(subc, cv2.compare(labels, k, cv2.CMP_EQ), dst=subc)
    sub8 = empty  # the work box's: the holes and the tube closing reach past the crop
    sub8[cy0:cy1, cx0:cx1] = subc
    # the kept components' box, from the crop: filling holes keeps it (a hole lies inside),
    # so the steps below read it instead of each finding it on the work box again (and the
    # last count reads only it); a filled notch can reach past it, then it is found anew
    kx, ky, kw, kh = cv2.boundingRect(subc)
    kbox = (kx + cx0, ky + cy0, kw, kh) if kw else None
    if cfg.fill_holes_px > 0:
        tw = None if prior is None else prior.tube_width_px
        _fill_holes(sub8, cfg.fill_holes_px, tw, box=kbox)
    if fillable is not None:  # after the holes: a highlight's hole is no notch
        r_close = cfg.tube_close_fraction * prior.tube_width_px
        if _close_tube(sub8, fillable, r_close, box=kbox):
            kbox = None
            if cfg.fill_holes_px > 0:  # what the notch enclosed
                _fill_holes(sub8, cfg.fill_holes_px, prior.tube_width_px)
    ox = oy = 0
    cnt, dd = sub8, d
    if kbox is not None:  # the box's pixels in raster order: the same count, box and sum
        ox, oy, kw, kh = kbox
        cnt = sub8[oy : oy + kh, ox : ox + kw]
        dd = None if d is None else d[oy : oy + kh, ox : ox + kw]
    if d is not None:  # count, box and mean contrast in one compiled pass
        kept, (bx, by, bw, bh), sum_c = count_box_sum(cnt, dd)
    else:
        kept, (bx, by, bw, bh) = _count_box(cnt)
    if kept:
        bx, by = bx + ox, by + oy
    q["_kept_px"] = kept
    share = min(1.0, kept / max(n_fg, 1))
    if d is not None and kept:
        mean_c = sum_c / kept
        q["_mean_contrast_dn"] = mean_c
        contrast = float(np.clip((mean_c - thr) / max(thr, 1.0), 0.0, 1.0))
    else:
        contrast = 1.0
    q["quality"] = float(share * contrast)
    touches = (x0 + bx == 0 or y0 + by == 0 or x0 + bx + bw == W or y0 + by + bh == H) and kept > 0
    q["touches_border"] = 1.0 if touches else 0.0
    q["base_found"] = base_found
    if prior is not None and prior.area_px > 0:
        q["length_fraction"] = kept / prior.area_px
    else:
        q["length_fraction"] = float("nan")
    return sub8, q


def segment(
    images: Mapping[str, np.ndarray],
    backgrounds: Mapping[str, np.ndarray | None],
    config: SegmentationConfig | None = None,
    *,
    priors: Mapping[str, TubePrior] | None = None,
    roi: Mapping[str, Box | None] | None = None,
    out: Mapping[str, np.ndarray] | None = None,
    executor: Executor | None = None,
) -> Silhouettes:
    """Silhouettes of every camera's image. Raises ValueError naming the camera on bad input.

    ``priors`` (camera -> :class:`TubePrior`, from :func:`tube_prior`): the base and tube width
    in each view; by default those that ``backgrounds`` carries (``BackgroundModel.for_frame``
    of a model built from a recording). ``roi`` (camera -> (x0, y0, x1, y1) px or None): segment only in that box
    (the mask is full-size, False outside). ``quality`` holds, per camera ``cam``: ``cam`` (the
    figure in [0, 1]), ``cam_noise_dn``, ``cam_cnr``, ``cam_touches_border`` (0/1),
    ``cam_length_fraction``, ``cam_base_found`` (0/1, NaN without a prior or with the base out
    of view), ``cam_gain``, ``cam_offset_dn``, ``cam_edge_sigma_px``, ``cam_translucent``
    (0/1: the translucent tube's edge, segmentation/translucent.py), ``cam_profile_shape``
    (its measured cross-section: ~0.6 a chord, ~0.8 a step; NaN off that path).
    ``out`` (camera -> bool H x W, all False): with ``roi``, masks are written into these
    (inside the ROI only) instead of new arrays. Why: a tracked frame's mask is a few % of the
    image, and a new 2.4 MB mask cost ~0.15 ms a camera to clear; the caller keeps the buffers
    and clears only the box it last lent (pipeline/vision.py). ``executor``: a thread pool
    that segments every camera but the first while this thread does the first (the cameras are
    independent, so the result is the same; the kernels release the GIL); a live chain's
    latency, whose second core is otherwise idle (pipeline/vision.py, ``[tracking]
    camera_threads``).

    Example::

        sil = segment({"top": img_top, "side": img_side}, {"top": bg_top, "side": bg_side})
        sil.masks["top"]  # bool H x W; sil.quality["top"] in [0, 1]
    """
    cfg = config or SegmentationConfig()
    if not images:
        raise ValueError("segment: no images")
    if priors is None:  # BackgroundModel.for_frame's backgrounds carry the recording's priors
        priors = getattr(backgrounds, "priors", None) or None

    def one(cam: str):
        prior = None if priors is None else priors.get(cam)
        box = None if roi is None else roi.get(cam)
        buf = None if out is None else out.get(cam)
        return segment_one(
            images[cam], backgrounds.get(cam), cfg, cam, prior=prior, roi=box, out=buf
        )

    cams = list(images)
    if executor is None or len(cams) < 2:
        results = [one(cam) for cam in cams]
    else:
        futures = [executor.submit(one, cam) for cam in cams[1:]]
        try:
            first = one(cams[0])
        finally:  # an error in the first camera still waits for the others (their buffers)
            wait(futures)
        results = [first, *(f.result() for f in futures)]  # the first error, in camera order
    masks, quality = {}, {}
    for cam, (mask, q) in zip(cams, results, strict=True):
        masks[cam] = mask
        quality[cam] = q.pop("quality")
        quality.update({f"{cam}_{k}": float(v) for k, v in q.items()})
    return Silhouettes(masks=masks, quality=quality)


def roi_around(mask: np.ndarray, margin_px: int) -> Box | None:
    """The box (x0, y0, x1, y1) of a silhouette grown by ``margin_px`` and clipped to the
    image, for the next frame's ``roi``; None for an empty mask (search the full frame)."""
    m = np.asarray(mask)
    if m.dtype != np.uint8:
        m = m.astype(np.uint8)
    x, y, w, h = cv2.boundingRect(m)
    if w == 0 or h == 0:
        return None
    H, W = m.shape[:2]
    return (
        max(x - margin_px, 0),
        max(y - margin_px, 0),
        min(x + w + margin_px, W),
        min(y + h + margin_px, H),
    )
