"""The edge of a translucent tube (issue 13, item 2: low contrast down to a CNR of ~2 per pixel).

A translucent body attenuates the backdrop in proportion to its chord: across a tube of image
radius ``r`` its difference from the background is ``A sqrt(1 - (x / r)^2)`` (x from the axis),
blurred by the optics. Unlike an opaque body's step, whose blurred edge crosses half its
contrast at the true edge, the chord's contrast fades to 0 at the rim: half of it lies
``(1 - sqrt(3) / 2) r`` inside (13 % of the radius: ~2 px on a 29 px body, ~6 px on an 88 px
magnet), and at CNR 2 a threshold from the noise lies further in still, so the silhouette is
thin and a tip fitted to it short.

What is known: the profile's shape, and the tube's width from the prior. So the edge is placed
where the blurred chord of the local radius crosses a share of the local peak, that share taken
from the model (:func:`chord_edge_level`): the level of the chord at its rim after a Gaussian
blur of ``sigma_px`` (the optics' and the smoothing's), over its largest value within the
peak's window. The local radius is the silhouette's largest inscribed radius near the pixel (a
first cut at a fixed share gives it: ``translucent_edge_fraction``). On the simulator's
low-contrast condition (CNR 2, magnet 3) this puts the edges of body and magnet within ~0.3 px
of the truth on average (the half-contrast edge: 2-3 px and 6-8 px inside).

Noise: the difference is signed (the body's polarity from the coarse foreground; the absolute
difference keeps ~0.8 sigma of noise, a third of the contrast at CNR 2) and smoothed by at
least ``translucent_edge_sigma_px``.
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

OPTICS_SIGMA_PX = 0.9  # a typical lens' blur (the renderer's default): small beside the smoothing


def signed_diff(g_img, g_bg, box, gain: float, offset_dn: float, applied: bool, polarity: float):
    """The grey difference from the fitted background in ``box`` (x0, y0, x1, y1) as float32,
    signed so that the catheter is positive (``polarity``: its sign in ``image - background``)."""
    x0, y0, x1, y1 = box
    i = g_img[y0:y1, x0:x1].astype(np.float32)
    b = g_bg[y0:y1, x0:x1].astype(np.float32)
    if applied:
        b = b * np.float32(gain) + np.float32(offset_dn)
    return i - b if polarity >= 0 else b - i


@functools.lru_cache(maxsize=32)
def _level_table(sigma_px: float, window_px: int) -> tuple[np.ndarray, np.ndarray]:
    """(radii px, level) of :func:`chord_edge_level` on a grid of radii (1-400 px)."""
    radii = np.concatenate([np.arange(1.0, 64.0, 1.0), np.geomspace(64.0, 400.0, 24)])
    dx = 0.05
    levels = np.empty_like(radii)
    half = max(4.0 * sigma_px, 1.0)
    kx = np.arange(-half, half + dx / 2, dx)
    k = np.exp(-0.5 * (kx / max(sigma_px, 1e-3)) ** 2)
    k /= k.sum()
    for i, r in enumerate(radii):
        x = np.arange(-half - dx, r + half + dx, dx)  # from the axis outward (the profile's
        prof = np.sqrt(np.clip(1.0 - (x / r) ** 2, 0.0, 1.0))  # half, mirrored by symmetry)
        full = np.concatenate([prof[::-1], prof])
        xs = np.concatenate([-x[::-1], x])
        conv = np.convolve(full, k, mode="same")
        at_rim = np.interp(r, xs, conv)
        inner = max(r - window_px, 0.0)  # the window's largest value: at its inner end
        levels[i] = at_rim / max(np.interp(inner, xs, conv), 1e-6)
    return radii, levels


def chord_edge_level(radius_px: np.ndarray, sigma_px: float, window_px: int) -> np.ndarray:
    """The share of its largest value within ``window_px`` (inward) at which a chord profile
    ``sqrt(1 - (x / r)^2)`` of radius ``radius_px``, blurred by a Gaussian of ``sigma_px``,
    crosses its rim (x = r). ~0.2 for a 14 px radius at 2.2 px blur, ~0.13 at 44 px."""
    radii, levels = _level_table(round(float(sigma_px), 2), int(window_px))
    return np.interp(radius_px, radii, levels).astype(np.float32)


def chord_cut(raw: np.ndarray, ds: np.ndarray, tube_width_px: float, s_edge: float, first: float):
    """Clear in place the pixels of ``raw`` (uint8 0/255, the smoothed difference ``ds`` above
    its noise threshold) outside the translucent tube's edge (module docstring): below the
    modelled share of the largest ``ds`` within a tube width. ``first``: the share of a first
    cut that gives the silhouette's local radius."""
    rx, ry, rw, rh = cv2.boundingRect(raw)
    if not rw:
        return
    hp = max(math.ceil(tube_width_px), 1)  # the peak's window: a body's width (px)
    hr = max(math.ceil(1.6 * tube_width_px), 1)  # the radius' window: a magnet's radius
    ya, yb = max(ry - hr, 0), min(ry + rh + hr, raw.shape[0])
    xa, xb = max(rx - hr, 0), min(rx + rw + hr, raw.shape[1])
    dsc, rawc = ds[ya:yb, xa:xb], raw[ya:yb, xa:xb]
    peak = cv2.dilate(dsc, np.ones((2 * hp + 1, 2 * hp + 1), np.uint8))
    provisional = cv2.bitwise_and(rawc, cv2.compare(dsc, peak * np.float32(first), cv2.CMP_GE))
    dist = cv2.distanceTransform(provisional, cv2.DIST_L2, 3)
    radius = cv2.dilate(dist, np.ones((2 * hr + 1, 2 * hr + 1), np.uint8))
    # the inscribed radius of a pixel-sampled disc is ~half a pixel short of its radius
    sigma_total = math.hypot(OPTICS_SIGMA_PX, s_edge)
    level = chord_edge_level(radius + np.float32(0.5), sigma_total, hp)
    keep = cv2.compare(dsc, peak * level, cv2.CMP_GE)
    raw[ya:yb, xa:xb] = cv2.bitwise_and(rawc, keep)
