"""The edge of a translucent tube (issue 13, item 2: low contrast down to a CNR of ~2 per pixel).

A translucent body attenuates the backdrop in proportion to its chord: across a tube of image
radius ``r`` its difference from the background is ``A sqrt(1 - (x / r)^2)`` (x from the axis),
blurred by the optics. Unlike an opaque body's step, whose blurred edge crosses half its
contrast at the true edge, the chord's contrast fades to 0 at the rim: half of it lies
``(1 - sqrt(3) / 2) r`` inside (13 % of the radius: ~2 px on a 29 px body, ~6 px on an 88 px
magnet), and at CNR 2 a threshold from the noise lies further in still, so the silhouette is
thin and a tip fitted to it short.

What is known: the profile's shape, and the tube's width from the prior. So the edge is placed
where the blurred chord of the local radius crosses its modelled share of the local peak
(:func:`edge_level`): the chord's level at its rim after a Gaussian blur of the optics' and the
smoothing's sigma, over its largest value within the peak's window (a tube width; the peak is
read on the difference smoothed by a further quarter tube width, which the model includes, so
that the noise does not lift it). The local radius is the silhouette's largest inscribed radius
near the pixel, from a first cut at ``translucent_edge_fraction`` of the peak. The profile's
measured shape (:func:`profile_shape`) tells a chord from an opaque body's flat step; a step is
cut at half its peak, as elsewhere.

Noise: the difference is signed (the body's polarity from the coarse foreground; the absolute
difference keeps ~0.8 sigma of noise, a third of the contrast at CNR 2) and smoothed by at
least ``translucent_edge_sigma_px`` (2 px; 1 px leaves the edge ragged enough that the tip's
outline fit is refused in most frames, 1.5 px in a few).

Measured on the simulator's low-contrast condition (validate imaging: CNR 2, magnet 3, 4.6 DN
of noise; 5 frames x 2 cameras against the truth masks): the silhouette's edge 0.1 px outside
the outline on average, 0.66 px RMS about that (clean images: 0.18 px), IoU 0.97 (the
half-contrast edge: 0.83). The vision tip over 40 frames: RMS 0.048 mm, max 0.116 mm (before:
3.67 / 13.6 mm). Cost: ~7 ms a camera pair more than the half-contrast path (16 ms vs 9.6 ms
per pair, thread time), on such images only.
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

OPTICS_SIGMA_PX = 0.9  # a typical lens' blur (the renderer's default): small beside the smoothing
BLOCK = 4  # the peak's and the radius' blocks (px)
OPAQUE_SHAPE = 0.72  # profile_shape above this: a flat (opaque) profile, not a chord


def signed_diff(g_img, g_bg, box, gain: float, offset_dn: float, applied: bool, polarity: float):
    """The grey difference from the fitted background in ``box`` (x0, y0, x1, y1) as float32,
    signed so that the catheter is positive (``polarity``: its sign in ``image - background``)."""
    x0, y0, x1, y1 = box
    i = g_img[y0:y1, x0:x1].astype(np.float32)
    b = g_bg[y0:y1, x0:x1].astype(np.float32)
    if applied:
        b = b * np.float32(gain) + np.float32(offset_dn)
    return i - b if polarity >= 0 else b - i


def _blur(prof: np.ndarray, sigma_px: float, dx: float) -> np.ndarray:
    half = max(4.0 * sigma_px, dx)
    kx = np.arange(-half, half + dx / 2, dx)
    k = np.exp(-0.5 * (kx / max(sigma_px, 1e-3)) ** 2)
    return np.convolve(prof, k / k.sum(), mode="same")


@functools.lru_cache(maxsize=32)
def _level_table(kind: str, sigma_px: float, sigma_peak_px: float, window_px: int):
    """(radii px, level) of :func:`edge_level` on a grid of radii (1-400 px)."""
    radii = np.concatenate([np.arange(1.0, 64.0, 1.0), np.geomspace(64.0, 400.0, 24)])
    dx = 0.05
    levels = np.empty_like(radii)
    pad = 4.0 * max(sigma_px, sigma_peak_px) + 1.0
    for i, r in enumerate(radii):
        x = np.arange(-r - pad, r + pad, dx)
        if kind == "chord":
            prof = np.sqrt(np.clip(1.0 - (x / r) ** 2, 0.0, 1.0))
        else:
            prof = (np.abs(x) < r).astype(np.float64)
        at_rim = np.interp(r, x, _blur(prof, sigma_px, dx))
        inner = max(r - window_px, 0.0)  # the window's largest value: at its inner end
        levels[i] = at_rim / max(np.interp(inner, x, _blur(prof, sigma_peak_px, dx)), 1e-6)
    return radii, levels


def edge_level(
    radius_px: np.ndarray, sigma_px: float, window_px: int, kind: str = "chord", sigma_peak_px=None
) -> np.ndarray:
    """The share of its largest value within ``window_px`` (inward) at which a profile of
    radius ``radius_px``, a chord ``sqrt(1 - (x / r)^2)`` (``kind`` "chord") or a step
    ("step"), blurred by a Gaussian of ``sigma_px``, crosses its rim (x = r); the largest value
    is that of the profile blurred by ``sigma_peak_px`` (default ``sigma_px``). A chord's: ~0.2
    for a 14 px radius at 2.2 px blur, ~0.13 at 44 px; a step's: ~0.5."""
    sp = sigma_px if sigma_peak_px is None else sigma_peak_px
    radii, levels = _level_table(
        kind, round(float(sigma_px), 2), round(float(sp), 2), int(window_px)
    )
    return np.interp(radius_px, radii, levels).astype(np.float32)


def _blocks(a: np.ndarray, f: int, how: str) -> np.ndarray:
    """f x f block means ("mean") or maxima ("max") of a float32 image (part blocks at its
    bottom and right edges padded by replication)."""
    h, w = a.shape
    hb, wb = -(-h // f), -(-w // f)
    if (hb * f, wb * f) != (h, w):
        a = cv2.copyMakeBorder(a, 0, hb * f - h, 0, wb * f - w, cv2.BORDER_REPLICATE)
    if how == "mean":
        return cv2.resize(a, (wb, hb), interpolation=cv2.INTER_AREA)
    # (OpenCV's max filter anchored at the block's corner, then every f-th pixel: a NumPy
    # reduction over a reshaped view cost ~4 ms an image)
    return cv2.dilate(a, np.ones((f, f), np.uint8), anchor=(0, 0))[::f, ::f].copy()


def _up(a: np.ndarray, f: int, shape: tuple[int, int]) -> np.ndarray:
    """Blocks back to pixels (each block's value over its f x f pixels), cropped to shape."""
    up = cv2.resize(a, (a.shape[1] * f, a.shape[0] * f), interpolation=cv2.INTER_NEAREST)
    return up[: shape[0], : shape[1]]


def chord_cut(raw: np.ndarray, ds: np.ndarray, tube_width_px: float, s_edge: float, first: float):
    """Clear in place the pixels of ``raw`` (uint8 0/255, the smoothed difference ``ds`` above
    its noise threshold) outside the translucent tube's edge (module docstring): below the
    modelled share of the largest ``ds`` within a tube width. ``first``: the share of a first
    cut that gives the silhouette's local radius. Returns the profile's shape
    (:func:`profile_shape`; above ``OPAQUE_SHAPE`` an opaque body's step, cut at half its
    local peak instead), NaN when there was nothing to measure.

    The peak and the radius are smooth at a tube's scale: both are found on 4 x 4 blocks (the
    largest within a window of whole blocks: 29-35 px for a 29 px window, the model's window
    its middle). Why: their max filters over a ~60 and ~95 px square at full resolution cost
    ~8 ms an image."""
    rx, ry, rw, rh = cv2.boundingRect(raw)
    if not rw:
        return float("nan")
    f = BLOCK
    kp = max(math.ceil(tube_width_px / f), 1)  # the peak's window: a body's width (blocks)
    kr = max(math.ceil(1.6 * tube_width_px / f), 1)  # the radius' window: a magnet's radius
    m = (kr + 1) * f
    ya, yb = max(ry - m, 0), min(ry + rh + m, raw.shape[0])
    xa, xb = max(rx - m, 0), min(rx + rw + m, raw.shape[1])
    dsc, rawc = ds[ya:yb, xa:xb], raw[ya:yb, xa:xb]
    # the local peak from a difference smoothed further (~a quarter of the tube's width: on
    # the blocks' means, a Gaussian of a quarter of that): the largest of ~a thousand pixels
    # of noise would lift a peak of ``ds`` itself by ~3 sigma (~15 % at CNR 2); the table
    # models that smoothing of the profile (the blocks' box adds f^2 / 12 px^2 to its variance)
    sb = max(0.25 * tube_width_px / f, 0.5)
    smooth = cv2.GaussianBlur(_blocks(dsc, f, "mean"), (0, 0), sb, borderType=cv2.BORDER_REPLICATE)
    peak = _up(cv2.dilate(smooth, np.ones((2 * kp + 1, 2 * kp + 1), np.uint8)), f, dsc.shape)
    s_total = math.hypot(OPTICS_SIGMA_PX, s_edge)
    s_total_peak = math.sqrt(s_total**2 + (sb * f) ** 2 + f * f / 12.0)
    provisional = cv2.bitwise_and(rawc, cv2.compare(dsc, peak * np.float32(first), cv2.CMP_GE))
    dist = cv2.distanceTransform(provisional, cv2.DIST_L2, 3)
    radius_b = cv2.dilate(_blocks(dist, f, "max"), np.ones((2 * kr + 1, 2 * kr + 1), np.uint8))
    # the inscribed radius of a pixel-sampled disc is ~half a pixel short of its radius
    radius = _up(radius_b, f, dsc.shape)
    # all that follows only on the pixels still in question (over the whole crop, the
    # level's interpolation alone cost ~6 ms)
    ys, xs = np.nonzero(rawc)
    r_px = radius[ys, xs] + np.float32(0.5)
    shape = profile_shape(dsc[ys, xs], dist[ys, xs], r_px, tube_width_px)
    # a flat profile: an opaque body's step (crossing half its height at its edge)
    kind = "step" if shape > OPAQUE_SHAPE else "chord"
    window = kp * f + (f - 1) / 2.0
    level = edge_level(r_px, s_total, round(window), kind, s_total_peak)
    out = dsc[ys, xs] < peak[ys, xs] * level
    rawc[ys[out], xs[out]] = 0
    raw[ya:yb, xa:xb] = rawc
    return shape


def profile_shape(
    ds: np.ndarray, dist: np.ndarray, radius: np.ndarray, tube_width_px: float
) -> float:
    """The body's cross-section, told chord from step: its mean difference between 60 and
    90 % of the way from its axis to its rim (t = 1 - dist / radius) over its mean within 30 %
    of the axis. A chord sqrt(1 - t^2) gives ~0.65, an opaque body's flat top ~0.9 (its
    blurred step falls only in the last pixel or two). Means of thousands of pixels: at CNR 2
    per pixel the ratio is measured to ~0.01, and a backdrop's blotches (an opaque body's
    contrast follows them) average out of both. The arguments are those of the same pixels
    (any shape): the difference, the distance to the silhouette's edge, the local radius."""
    inside = dist > 0
    t = np.zeros_like(dist)
    np.divide(dist, radius, out=t, where=inside)
    t = 1.0 - t
    body = inside & (radius >= 0.3 * tube_width_px) & (radius <= 0.7 * tube_width_px)
    rim = body & (t >= 0.6) & (t <= 0.9)
    core = body & (t <= 0.3)
    if np.count_nonzero(rim) < 50 or np.count_nonzero(core) < 50:
        return float("nan")  # too small to tell: the chord (the mode's premise)
    c = float(np.mean(ds[core]))
    return float(np.mean(ds[rim])) / c if c > 0 else float("nan")
