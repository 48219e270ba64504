"""NumPy/SciPy reference of :func:`pipeline.fitting.magnet.magnet_by_centroid` (tests only):
the magnet placed by its centroid as it was before it was compiled."""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize_scalar

from pipeline.config import FittingConfig
from pipeline.fitting.kernels_centerline import knot_distances_nb
from pipeline.fitting.magnet import resample
from pipeline.types import Catheter


def magnet_by_centroid_reference(
    P, s, knots, C, catheter: Catheter, cfg: FittingConfig
) -> np.ndarray | None:
    """:func:`pipeline.fitting.magnet.magnet_by_centroid` in NumPy and SciPy."""
    rb, rm, Lm = catheter.body_radius_m, catheter.magnet_radius_m, catheter.magnet_length_m
    h, step = cfg.bandwidth_m, cfg.centerline_step_m
    d, counts, _ = knot_distances_nb(
        np.ascontiguousarray(P), np.ascontiguousarray(s), knots, np.ascontiguousarray(C)
    )
    s_w = _magnet_start(s, d, knots, counts, rb, rm, Lm)
    if s_w is None:
        return None
    # the magnet's points: past the body's last millimetre before the widening and within its
    # reach, both weights tapered (a hard cut takes or drops whole grid slices at once)
    w = np.clip((s - (s_w - 1.5e-3)) / 1e-3, 0.0, 1.0) * np.clip((2.75 * rm - d) / (0.5 * rm), 0, 1)
    if w.sum() < cfg.min_points:
        return None
    c_m = (w @ P) / w.sum()
    # the body continued by a quadratic fitted to the knots of [s_w - 7 h, s_w - h] (tapered
    # over a knot step at both ends), from s_ref = s_w - h on
    s_ref = s_w - h
    wk = np.clip((knots - (s_ref - 6 * h)) / step, 0, 1) * np.clip((s_ref - knots) / step, 0, 1)
    if np.count_nonzero(wk) < 4:
        return None
    coef = np.polyfit(knots - s_ref, C, 2, w=np.sqrt(wk))  # (power, axis): the three axes at once
    # The centre, then the face B(t*) on the continuation, twice more: the centroid of the
    # points within the magnet's reach of the centre (5.5 mm holds its two-view hull) and in
    # front of the face plane, both weights tapered off where the hull has no points. The
    # arc lengths and distances that found the first centre follow the local fit, which the
    # magnet's width leaves loose (a march changed by one voxel moves them by ~0.4 mm); the
    # distances from the centre do not.
    r_reach = 5.5e-3 * max(rm, Lm / 2) / 3e-3
    for it in range(3):
        t_face, B_face = _face_on(coef, c_m, Lm, h)
        v = c_m - B_face
        v /= np.linalg.norm(v)
        if it == 2:
            break
        r = P - c_m
        w = np.clip((r_reach + 1e-3 - np.linalg.norm(r, axis=1)) / 1e-3, 0.0, 1.0)
        w *= np.clip((r @ v + 0.5 * Lm + 0.75e-3) / 0.5e-3, 0.0, 1.0)
        if w.sum() < cfg.min_points:
            return None
        c_m = (w @ P) / w.sum()
    face = c_m - 0.5 * Lm * v
    # the body up to s_ref, the continuation up to the face, then the magnet's axis; only what
    # lies before the face, so the centerline never doubles back
    Cb = C[knots <= s_ref - 0.5 * step]
    tg = np.linspace(0.0, t_face, max(2, int(np.ceil(t_face / step)) + 1))[:-1, None]
    gap = (coef[0] * tg + coef[1]) * tg + coef[2]
    Cb = np.vstack([Cb, gap])
    # (near the face only: a bend of 90 deg or more brings the body's start beyond its plane)
    near = np.linalg.norm(Cb - face, axis=1) < 2 * h + Lm
    Cb = Cb[~near | ((Cb - face) @ v < -0.25 * step)]
    if Cb.shape[0] < 2:
        return None
    # the body resampled at equal arc length up to the face (one of its samples, where the
    # silhouette refinement ends the body), then the magnet's axis
    n_m = max(2, int(np.ceil(Lm / step)) + 1)
    body = resample(np.vstack([Cb, face]), step)
    return np.vstack([body, face + np.outer(np.linspace(0.0, Lm, n_m)[1:], v)])


def _magnet_start(s, d, knots, counts, rb: float, rm: float, Lm: float) -> float | None:
    """Arc length where the body widens into the magnet: the start of the longest run of wide
    knots near the end, interpolated where the knots' mean distance crosses the threshold
    (between the body's and the magnet's: a continuous position, not a knot). None without a
    wide run of at least 0.4 magnet lengths."""
    # mean distance per knot, each point shared by its two knots (linear weights): continuous
    f = np.clip(np.interp(s, knots, np.arange(knots.size, dtype=np.float64)), 0, knots.size - 1)
    k0 = np.minimum(np.floor(f).astype(np.int64), knots.size - 2)
    a = f - k0
    num = np.bincount(k0, (1 - a) * d, knots.size) + np.bincount(k0 + 1, a * d, knots.size)
    den = np.bincount(k0, 1 - a, knots.size) + np.bincount(k0 + 1, a, knots.size)
    pop = np.flatnonzero((counts >= 3) & (den > 0))  # knots with points
    if pop.size < 8:
        return None
    prof = num[pop] / den[pop]
    thr = (2.0 / 3.0) * np.sqrt(rb * rm)  # a filled disc's mean distance is 2/3 of its radius
    wide = (prof > thr) & (knots[pop] >= knots[pop[-1]] - (Lm + 8e-3))
    best, start, run0 = 0, -1, -1
    for j, w in enumerate(wide):  # the longest wide run (the end face itself may read thin)
        if w and run0 < 0:
            run0 = j
        if (not w or j == wide.size - 1) and run0 >= 0:
            end = j + 1 if w else j
            if end - run0 > best:
                best, start = end - run0, run0
            run0 = -1
    if start <= 0 or best * (knots[1] - knots[0]) < 0.4 * Lm:
        return None
    k_in, k_out = knots[pop[start - 1]], knots[pop[start]]
    p_in, p_out = prof[start - 1], prof[start]
    return float(k_in + (thr - p_in) / (p_out - p_in) * (k_out - k_in))


def _face_on(coef: np.ndarray, c_m: np.ndarray, Lm: float, h: float):
    """(t*, B(t*)): the point on the body's quadratic continuation B(t) = coef (t^2, t, 1) from
    which a magnet along the tangent T(t) has its centre nearest ``c_m``: the best of 200
    candidates over 2 h + Lm, refined between its neighbours (a continuous minimum, not the
    grid's)."""

    def miss(t: float) -> float:
        B, T = (coef[0] * t + coef[1]) * t + coef[2], 2 * coef[0] * t + coef[1]
        return float(np.linalg.norm(B + 0.5 * Lm * T / np.linalg.norm(T) - c_m))

    ts = np.linspace(0.0, 2 * h + Lm, 200)[:, None]  # the candidates at once (as miss)
    B, T = (coef[0] * ts + coef[1]) * ts + coef[2], 2 * coef[0] * ts + coef[1]
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    i = int(np.argmin(np.linalg.norm(B + 0.5 * Lm * T - c_m, axis=1)))
    ts = ts[:, 0]
    lo, hi = ts[max(i - 1, 0)], ts[min(i + 1, ts.size - 1)]
    t_face = minimize_scalar(miss, bounds=(lo, hi), method="bounded", options={"xatol": 1e-10}).x
    return t_face, (coef[0] * t_face + coef[1]) * t_face + coef[2]
