"""Step 4b of :func:`pipeline.fitting.fit_links`: the magnet at the tip, a rigid cylinder wider
than the body, joined to the body's centerline (the local fit would smear its wide end face)."""

from __future__ import annotations

import numpy as np

from pipeline.config import FittingConfig
from pipeline.fitting.centerline_fit import Ends
from pipeline.fitting.ends import ramp_end
from pipeline.fitting.kernels_magnet import magnet_by_centroid_nb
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
    """The centerline ``C`` at ``knots`` with its last magnet length replaced by the magnet's
    axis: placed by its centroid (``cfg.magnet_fit == "centroid"``, a catheter with a magnet
    wider than the body), else fitted as a cylinder to its own points; ``C`` unchanged where
    no magnet is found. The magnet's length is the catheter's, or
    ``cfg.magnet_length_m`` when no catheter is known."""
    Lm = catheter.magnet_length_m if catheter is not None else cfg.magnet_length_m
    if (
        cfg.magnet_fit == "centroid"
        and catheter is not None
        and Lm > 2 * cfg.centerline_step_m
        and catheter.magnet_radius_m > 1.5 * catheter.body_radius_m
    ):
        joined = magnet_by_centroid(P[keep], s[keep], knots, C, catheter, cfg)
        if joined is not None:
            return joined
    if Lm > 2 * cfg.centerline_step_m and ends.s1 - ends.s0 > 2 * Lm:
        return _magnet_as_cylinder(P, s, keep, knots, C, D, ends, Lm, cfg)
    return C


def _magnet_as_cylinder(P, s, keep, knots, C, D, ends: Ends, Lm: float, cfg: FittingConfig):
    """The magnet's axis a line fit to its points and the tip where the points end along that
    axis (or one body length from the base with a known length), joined to the body's
    centerline before the magnet."""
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
        margin, window = min(cfg.end_margin_m, 0.2 * Lm), min(cfg.end_window_m, 0.4 * Lm)
        t_end = ramp_end(t, margin, window, low=False, span=min(3.0 * window, Lm - margin))
        tip = c_m + t_end * v_m
        base_m = tip - Lm * v_m
    # the body's centerline up to the magnet's proximal end, then the magnet's axis
    body = knots < m0 - 0.5 * cfg.centerline_step_m
    n_m = max(2, int(np.ceil(Lm / cfg.centerline_step_m)) + 1)
    return np.vstack([C[body], base_m + np.outer(np.linspace(0.0, Lm, n_m), v_m)])


def magnet_by_centroid(P, s, knots, C, catheter: Catheter, cfg: FittingConfig) -> np.ndarray | None:
    """Centerline whose last ``magnet_length_m`` is the magnet, placed by its centroid.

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
    h, step = cfg.bandwidth_m, cfg.centerline_step_m
    # compiled up to the magnet's pose (kernels_magnet.magnet_centre_nb: the steps below,
    # ~2 ms of NumPy calls and SciPy's scalar minimiser before; NumPy reference in
    # pipeline/fitting/magnet_reference.py): the magnet's start where the knots' mean distance
    # crosses between the body's and the magnet's (a continuous position, not a knot); its
    # points past the body's last millimetre before the widening and within its reach, both
    # weights tapered (a hard cut takes or drops whole grid slices at once); the body continued
    # by a quadratic fitted to the knots of [s_w - 7 h, s_w - h] from s_ref = s_w - h on; then
    # the centre and the face B(t*) on the continuation twice more: the centroid of the points
    # within the magnet's reach of the centre (5.5 mm holds its two-view hull) and in front of
    # the face plane. The arc lengths and distances that found the first centre follow the
    # local fit, which the magnet's width leaves loose (a march changed by one voxel moves them
    # by ~0.4 mm); the distances from the centre do not.
    # the body up to s_ref, the continuation up to the face, then the magnet's axis; only what
    # lies before the face, so the centerline never doubles back; the body resampled at equal
    # arc length up to the face (one of its samples, where the silhouette refinement ends the
    # body)
    ok, joined = magnet_by_centroid_nb(
        np.ascontiguousarray(P, dtype=np.float64),
        np.ascontiguousarray(s, dtype=np.float64),
        np.ascontiguousarray(knots, dtype=np.float64),
        np.ascontiguousarray(C, dtype=np.float64),
        float(rb),
        float(rm),
        float(Lm),
        float(h),
        float(step),
        int(cfg.min_points),
    )
    return joined if ok else None


def resample(C: np.ndarray, step: float) -> np.ndarray:
    """The polyline C at equal arc length, about ``step`` apart (both ends kept): continuous in
    its vertices, whose number and spacing a joined centerline does not keep from frame to
    frame."""
    u = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C, axis=0), axis=1))])
    keep = np.concatenate([[True], np.diff(u) > 1e-12])
    C, u = C[keep], u[keep]
    n = max(4, int(np.ceil(u[-1] / step)) + 1)
    ui = np.linspace(0.0, u[-1], n)
    return np.column_stack([np.interp(ui, u, C[:, a]) for a in range(3)])
