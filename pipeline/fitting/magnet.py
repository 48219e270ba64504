"""Step 4b of :func:`pipeline.fitting.fit_links`: the magnet at the tip, a rigid cylinder wider
than the body, joined to the body's centreline (the local fit would smear its wide end face)."""

from __future__ import annotations

import numpy as np

from pipeline.config import FittingConfig
from pipeline.fitting.centreline_fit import Ends
from pipeline.fitting.ends import ramp_end
from pipeline.fitting.kernels import knot_distances_nb
from pipeline.types import Catheter


def join_magnet(
    P: np.ndarray,
    s: np.ndarray,
    keep: np.ndarray,
    knots: np.ndarray,
    C: np.ndarray,
    D: np.ndarray,
    ends: Ends,
    cfg: FittingConfig,
    catheter: Catheter | None,
) -> np.ndarray:
    """The centreline ``C`` at ``knots`` with its last magnet length replaced by the magnet's
    axis: placed by its centroid (``cfg.magnet_fit == "centroid"``, a catheter with a magnet
    wider than the body), else fitted as a cylinder to its own points; ``C`` unchanged where
    no magnet is found. The magnet's length is the catheter's, or
    ``cfg.magnet_length_m`` when no catheter is known."""
    Lm = catheter.magnet_length_m if catheter is not None else cfg.magnet_length_m
    if (
        cfg.magnet_fit == "centroid"
        and catheter is not None
        and Lm > 2 * cfg.centreline_step_m
        and catheter.magnet_radius_m > 1.5 * catheter.body_radius_m
    ):
        joined = magnet_by_centroid(P[keep], s[keep], knots, C, catheter, cfg)
        if joined is not None:
            return joined
    if Lm > 2 * cfg.centreline_step_m and ends.s1 - ends.s0 > 2 * Lm:
        return _magnet_as_cylinder(P, s, keep, knots, C, D, ends, Lm, cfg)
    return C


def _magnet_as_cylinder(P, s, keep, knots, C, D, ends: Ends, Lm: float, cfg: FittingConfig):
    """The magnet's axis a line fit to its points and the tip where the points end along that
    axis (or one body length from the base with a known length), joined to the body's
    centreline before the magnet."""
    s1 = ends.s1
    m0 = s1 - Lm
    inm = keep & (s >= m0 + 0.15 * Lm) & (s <= s1 + cfg.end_margin_m)
    if inm.sum() < cfg.min_points:
        return C
    # axis: an eigenvector of the points' covariance (a squat magnet has its largest
    # variance across, so not simply the first)
    c_m = P[inm].mean(axis=0)
    # (the one closest to the local fit's tangent there; the other two are equal)
    _, V = np.linalg.eigh(np.cov((P[inm] - c_m).T))
    d_m = D[knots >= m0].mean(axis=0)
    v_m = V[:, int(np.argmax(np.abs(V.T @ d_m)))]
    if v_m @ d_m < 0:
        v_m = -v_m
    # stray points around the magnet would move its end: keep the cylinder
    r = P[inm] - c_m
    dist = np.linalg.norm(r - np.outer(r @ v_m, v_m), axis=1)
    cyl = dist <= 1.15 * np.percentile(dist, 90) / 0.95  # disc: 90% within 0.95 r
    if cyl.sum() >= cfg.min_points:
        inm[np.flatnonzero(inm)[~cyl]] = False
        c_m = P[inm].mean(axis=0)
    if ends.known_length:  # the magnet starts one body length from the base
        base_m = np.array([np.interp(m0, knots, C[:, a]) for a in range(3)])
    else:
        t = np.sort((P[inm] - c_m) @ v_m)
        t_end = ramp_end(
            t, min(cfg.end_margin_m, 0.2 * Lm), min(cfg.end_window_m, 0.4 * Lm), low=False
        )
        tip = c_m + t_end * v_m
        base_m = tip - Lm * v_m
    # the body's centreline up to the magnet's proximal end, then the magnet's axis
    body = knots < m0 - 0.5 * cfg.centreline_step_m
    n_m = max(2, int(np.ceil(Lm / cfg.centreline_step_m)) + 1)
    return np.vstack([C[body], base_m + np.outer(np.linspace(0.0, Lm, n_m), v_m)])


def magnet_by_centroid(P, s, knots, C, catheter: Catheter, cfg: FittingConfig) -> np.ndarray | None:
    """Centreline whose last ``magnet_length_m`` is the magnet, placed by its centroid.

    Seen by two views, a cylinder wider than the body carves into a hull with a large phantom,
    but the hull of a centrally symmetric object seen along any directions is centrally
    symmetric about the same centre: the centroid of the magnet's points is the magnet's
    centre even when slices across it are lopsided. The magnet is rigid and coaxial with the
    body's end, so its axis is where the body's end, continued, meets that centre: the body
    (away from the junction, whose slices the magnet's phantom reaches) is continued by a
    quadratic, and the point B on it with |c - B| = L_m / 2 along the tangent gives the axis.
    Returns None where the magnet is not found (no wide end).
    """
    rb, rm, Lm = catheter.body_radius_m, catheter.magnet_radius_m, catheter.magnet_length_m
    d, counts, med = knot_distances_nb(
        np.ascontiguousarray(P), np.ascontiguousarray(s), knots, np.ascontiguousarray(C)
    )
    has = counts >= 3
    med[~has] = 0.0
    pop = np.flatnonzero(has)  # knots with points (the ends may run past the cloud)
    if pop.size < 8:
        return None
    wide = med[pop] > 0.71 * np.sqrt(rb * rm)
    # the magnet: the longest wide run near the end (the end face itself may read thin)
    near_end = knots[pop] >= knots[pop[-1]] - (Lm + 8e-3)
    wide &= near_end
    best, start, run0 = 0, -1, -1
    for j, w in enumerate(wide):
        if w and run0 < 0:
            run0 = j
        if (not w or j == wide.size - 1) and run0 >= 0:
            end = j + 1 if w else j
            if end - run0 > best:
                best, start = end - run0, run0
            run0 = -1
    if start <= 0 or best * (knots[1] - knots[0]) < 0.4 * Lm:
        return None
    s_w = knots[pop[start - 1]]  # the body's last thin knot
    mag = (s >= s_w - 1e-3) & (d <= 2.5 * rm)
    if mag.sum() < cfg.min_points:
        return None
    c_m = P[mag].mean(axis=0)
    h = cfg.bandwidth_m
    sel = (knots >= s_w - 2 * h - 4 * h) & (knots <= s_w - 2 * h)
    if sel.sum() < 4:
        return None
    s_ref = knots[sel][-1]
    coef = np.polyfit(knots[sel] - s_ref, C[sel], 2)  # (power, axis): the three axes at once
    ts = np.linspace(0.0, 2 * h + Lm, 200)[:, None]  # candidate face positions past s_ref
    B = (coef[0] * ts + coef[1]) * ts + coef[2]  # np.polyval's Horner steps, and its derivative
    T = (2 * coef[0]) * ts + coef[1]
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    miss = np.linalg.norm(B + 0.5 * Lm * T - c_m, axis=1)
    i = int(np.argmin(miss))
    v = c_m - B[i]
    v /= np.linalg.norm(v)
    face = c_m - 0.5 * Lm * v
    # keep only what lies before the face, so the centreline never doubles back
    Cb = C[knots <= s_ref]
    Cb = Cb[(Cb - face) @ v < -0.25 * cfg.centreline_step_m]
    gap = B[1 : i + 1 : max(1, (i + 1) // 8)]
    gap = gap[(gap - face) @ v < -0.25 * cfg.centreline_step_m]
    if Cb.shape[0] < 2:
        return None
    n_m = max(2, int(np.ceil(Lm / cfg.centreline_step_m)) + 1)
    return np.vstack([Cb, gap, face, face + np.outer(np.linspace(0.0, Lm, n_m)[1:], v)])
