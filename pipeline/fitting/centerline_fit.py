"""Steps 3 and 4 of :func:`pipeline.fitting.fit_links`: the centerline measured from the cloud.

Every point gets an arc-length coordinate along the march (its projection on a polyline), the
centerline is a local quadratic regression of the points against it (its bias is of fourth
order in the bandwidth, so bends stay unbiased), outliers beyond a multiple of the local median
distance are dropped, and both ends are found by extrapolating the point count per unit length
to zero (:mod:`pipeline.fitting.ends`), which symmetric noise cannot shift.

The local fit exists once (:func:`local_quadratic`), compiled, with every point weighted at
its own arc length; from the ends (:mod:`pipeline.fitting.ends`) to the magnet every step is
continuous in the points, so the joints move continuously with the cloud.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.config import FittingConfig
from pipeline.fitting.ends import ramp_end
from pipeline.fitting.kernels_centerline import (
    end_offsets_nb,
    lq_curve_nb,
    lq_windows_nb,
    project_nb,
    trim_pass_nb,
)
from pipeline.fitting.march import densify
from pipeline.types import Catheter


def project(P: np.ndarray, samples: np.ndarray, s: np.ndarray, tangents: np.ndarray):
    """Arc-length coordinate, distance to the curve and nearest sample of every point.

    The nearest samples from :func:`~pipeline.fitting.kernels_centerline.nearest_sample_nb` (the same ones
    as a KD-tree's) and the same arithmetic after it as the reference
    (:func:`~pipeline.fitting.centerline_reference.project_reference`), so the same results to
    the bit; one compiled pass (:func:`~pipeline.fitting.kernels_centerline.project_nb`: the NumPy
    arithmetic's temporaries cost ~0.1 ms a call).
    """
    return project_nb(
        np.ascontiguousarray(P, dtype=np.float64),
        np.ascontiguousarray(samples, dtype=np.float64),
        np.ascontiguousarray(s, dtype=np.float64),
        np.ascontiguousarray(tangents, dtype=np.float64),
    )


# --------------------------------------------------------------------------- the local fit


def lq_knots(lo: float, hi: float, step: float) -> np.ndarray:
    """The local fit's knots from lo to hi, about ``step`` apart (at least two)."""
    return np.linspace(lo, hi, max(2, int(np.ceil((hi - lo) / step)) + 1))


def local_quadratic(s: np.ndarray, P: np.ndarray, lo: float, hi: float, step: float, h: float):
    """Centerline samples c(s_k), s_k = lo..hi, by tricube-weighted local quadratic regression.

    A local quadratic fit of the points against their arc-length coordinate reproduces a
    curve up to its cubic term, so a bend's centre is not pulled inward as by a plain slab
    average (bias ~ kappa h^2 / 2 for a local mean or line). Every point is weighted at its own
    arc length, so the fit moves continuously with the points (weights taken at the centres of
    bins would jump as a point crosses a bin edge, and a carved cloud's arc lengths sit on its
    grid). Knots closer than ``h`` to an end use the polynomial of the nearest two-sided window
    (a one-sided quadratic is unstable). Compiled (:func:`~pipeline.fitting.kernels_centerline.lq_windows_nb`;
    NumPy reference in :mod:`pipeline.fitting.centerline_reference`). Returns (knots, C, D):
    centerline and unit tangents at the knots.
    """
    knots = lq_knots(lo, hi, step)
    order = np.argsort(s, kind="stable")
    s_sorted = np.ascontiguousarray(np.asarray(s, dtype=np.float64)[order])
    P_sorted = np.ascontiguousarray(np.asarray(P, dtype=np.float64)[order])
    beta, ok = lq_windows_nb(s_sorted, P_sorted, knots, float(h))
    return lq_curve(knots, beta, ok, knots[1] - knots[0], h)


def lq_curve(knots: np.ndarray, beta: np.ndarray, ok: np.ndarray, step: float, h: float):
    """(knots, C, D) from the windows' quadratics (:func:`~pipeline.fitting.kernels_centerline.lq_curve_nb`);
    ValueError where no window is solvable."""
    if not ok.any():
        raise ValueError("too few points along the centerline for a local fit")
    C, D = lq_curve_nb(knots, beta, ok, float(step), float(h))
    return knots, C, D


def samples_along(knots: np.ndarray, C: np.ndarray, D: np.ndarray, step: float, extend: float):
    """Dense samples of a centerline with smooth tangents (from the local fits), for projection.

    Points far from the axis (the magnet's rim) take their arc-length coordinate from the
    tangent, so finite-difference tangents of a slightly wavy centerline would scatter them.
    """
    s = np.arange(knots[0] - extend, knots[-1] + extend + 0.5 * step, step)
    sc = np.clip(s, knots[0], knots[-1])
    X = np.column_stack([np.interp(sc, knots, C[:, a]) for a in range(3)])
    T = np.column_stack([np.interp(sc, knots, D[:, a]) for a in range(3)])
    T /= np.maximum(np.linalg.norm(T, axis=1, keepdims=True), 1e-300)
    X += (s - sc)[:, None] * T
    return X, s, T


# --------------------------------------------------------------------------- step 3: trimming


@dataclass(frozen=True)
class ArcLengths:
    """The points' arc-length coordinates ``s`` and distances ``d`` from the last centerline
    of step 3, the points kept (``keep``), and that centerline's samples (for projecting)."""

    s: np.ndarray
    d: np.ndarray
    keep: np.ndarray
    samples: tuple[np.ndarray, np.ndarray, np.ndarray]


def trimmed_arc_lengths(
    P: np.ndarray, chain: np.ndarray, voxel: float, cfg: FittingConfig, catheter: Catheter | None
) -> ArcLengths:
    """Step 3: arc-length coordinates along the march ``chain``, then twice a local quadratic
    centerline between the ends, the points projected on it and the outliers trimmed."""
    # straight extensions past the ends catch the end faces; kept short so that a curled tip's
    # extension cannot reach back into the body
    ext = cfg.end_margin_m + cfg.end_window_m
    samples = densify(chain, cfg.centerline_step_m / 4, ext)
    keep = np.ones(P.shape[0], dtype=bool)
    P = np.ascontiguousarray(P, dtype=np.float64)
    s, d, j = project(P, *samples)
    params = _trim_params(voxel, cfg, catheter)
    for _ in range(2):
        s, d, j, keep, samples = _trim_pass(P, s, j, samples[0].shape[0], keep, params)
    return ArcLengths(s, d, keep, samples)


def _trim_params(voxel: float, cfg: FittingConfig, catheter: Catheter | None) -> np.ndarray:
    """The parameters of :func:`~pipeline.fitting.kernels_centerline.trim_pass_nb` as one array
    (see :func:`~pipeline.fitting.centerline_reference.trim_limits_reference`)."""
    tube = catheter is not None and cfg.tube_constraint
    w, m = cfg.end_window_m, cfg.end_margin_m
    Lm = catheter.magnet_length_m if tube else 0.0
    span_tip = max(min(3.0 * w, Lm - m), w)  # ramp_end's span as its wrapper resolves it
    return np.array(
        [
            voxel,
            m,
            w,
            cfg.centerline_step_m,
            cfg.bandwidth_m,
            cfg.min_points,
            cfg.trim_factor,
            1.0 if tube else 0.0,
            span_tip,
            catheter.length_m if tube else 0.0,
            max(catheter.magnet_radius_m, catheter.body_radius_m) if tube else 0.0,
            catheter.body_radius_m if tube else 0.0,
            Lm + 2 * cfg.bandwidth_m,
        ],
        dtype=np.float64,
    )


def _trim_pass(P, s, j, m: int, keep, params: np.ndarray):
    """One pass of step 3: the local fit of the kept points between their ends, every point
    projected on it, and the points beyond the trimming limit (:func:`_trim_limits`) dropped.
    (The trimming is the step that stays discrete: a point crosses its limit whole; the limits
    as :func:`~pipeline.fitting.centerline_reference.trim_limits_reference` says.) Compiled
    as one kernel (:func:`~pipeline.fitting.kernels_centerline.trim_pass_nb`: ~40 NumPy calls
    a pass before, ~1.5 ms; the points' nearest samples ``j`` of ``m`` order them by arc
    length without a sort); :func:`~pipeline.fitting.centerline_reference.trim_pass_reference` is the same in NumPy."""
    status, value, s_new, d, j_new, keep_new, X, s_smp, T = trim_pass_nb(P, s, j, m, keep, params)
    if status == 1:
        raise ValueError(f"the cloud is only {1e3 * value:.2f} mm long along its centerline")
    if status == 2:
        raise ValueError("too few points along the centerline for a local fit")
    if status == 3:
        raise ValueError(f"only {int(value)} points left after outlier trimming")
    return s_new, d, j_new, keep_new, (X, s_smp, T)


# --------------------------------------------------------------------------- step 4: the ends


@dataclass(frozen=True)
class Ends:
    """Arc lengths of the base (``s0``) and the tip (``s1``); ``known_length``: the tip was put
    one catheter length from the base."""

    s0: float
    s1: float
    known_length: bool


def centerline_ends(
    arc: ArcLengths,
    n_points: int,
    voxel: float,
    base_world: np.ndarray | None,
    cfg: FittingConfig,
    catheter: Catheter | None,
) -> Ends:
    """Step 4: the ends from the point count per unit arc length (:func:`ramp_end`); the base
    at ``base_world``'s arc length if given (a known base); the tip at most 1.05 catheter
    lengths on, or exactly one with ``cfg.use_known_length`` when the cloud covers it."""
    s_sorted = np.sort(arc.s[arc.keep])
    margin, window = cfg.end_margin_m, cfg.end_window_m
    if voxel <= 0 and n_points < 400:  # a sparse set of centres (e.g. ultrasound): the extremes
        margin = 0.0
    s0 = ramp_end(s_sorted, margin, window, low=True)
    # a magnet's end: its density measured on the magnet alone
    span_tip = None
    if catheter is not None and catheter.magnet_length_m > 0:
        span_tip = min(3.0 * window, catheter.magnet_length_m - margin)
    s1 = ramp_end(s_sorted, margin, window, low=False, span=span_tip)
    if base_world is not None:
        s0 = float(project(base_world[None], *arc.samples)[0][0])
    if s1 - s0 <= 2 * cfg.centerline_step_m:
        raise ValueError(f"the cloud is only {1e3 * (s1 - s0):.2f} mm long along its centerline")
    if catheter is not None:
        s1 = min(s1, s0 + 1.05 * catheter.length_m)
    measured_len = s1 - s0
    # The body is inextensible and its length known (the thesis' links are L/n): when the
    # cloud covers it, the tip is the centerline point one catheter length from the base.
    # The far end of a carved cloud is the wide magnet's end face with its two-view phantom,
    # whose extent moves with noise by millimetres; the length does not.
    known_len = (
        catheter is not None and cfg.use_known_length and measured_len >= 0.8 * catheter.length_m
    )
    if known_len:
        s1 = s0 + catheter.length_m
    return Ends(s0, s1, bool(known_len))


def final_centerline(
    sk: np.ndarray, Pk: np.ndarray, ends: Ends, cfg: FittingConfig, catheter: Catheter | None
):
    """Step 4, the centerline between the ends from the kept points (arc lengths ``sk``,
    points ``Pk``): (knots, C, D, bandwidth used). The ends are fixed, so from here on the fit
    is continuous in its input and the compiled local fit serves."""
    h = cfg.bandwidth_m
    s0, s1 = ends.s0, ends.s1
    knots, C, D = local_quadratic(sk, Pk, s0, s1, cfg.centerline_step_m, h)
    # tight bends: the fourth-order smoothing bias grows as (kappa h)^4; narrow the window
    # where the shape needs it (a radius under 2.5 bandwidths), at the price of more noise
    # (the curvature from tangents one bandwidth apart: between neighbouring knots the
    # tangents' own noise reads as a bend; the first and last bandwidth left out, where the
    # ends' windows are one-sided, and a known magnet's stretch, whose two-view phantom bends
    # the centerline's end: its turns would decide the bandwidth, and one voxel would change it)
    m = max(1, int(np.rint(h / (knots[1] - knots[0]))))
    tip_skip = h + (catheter.magnet_length_m + 2 * h if catheter is not None else 0.0)
    inner = (knots[:-m] >= s0 + h) & (knots[m:] <= s1 - tip_skip)
    turn = np.arccos(np.clip(np.einsum("ij,ij->i", D[:-m], D[m:]), -1, 1))[inner]
    k_max = np.percentile(turn / (knots[m] - knots[0]), 90) if turn.size else 0.0
    if k_max * h > 0.4:
        h = max(0.5 * h, 0.4 / k_max)
        knots, C, D = local_quadratic(sk, Pk, s0, s1, cfg.centerline_step_m, h)
    if cfg.hull_slice_axis_world is not None:
        axis = np.asarray(cfg.hull_slice_axis_world, dtype=np.float64)
        C = hull_slice_centres(Pk, sk, knots, C, D, axis, h)
    return knots, C, D, h


def end_offsets(sk, Pk, knots, C, D, ends: Ends, h: float, min_points: int) -> np.ndarray:
    """Step 4a: a quadratic evaluated at the edge of its window has several times the variance
    of its centre, and the end joints weigh most in a circle fit; the lateral offset of the
    first and last bandwidth is re-estimated from the mean residual of their points (the shape,
    i.e. slope and curvature, stays that of the local fit), tapered to zero inwards. Compiled
    (:func:`~pipeline.fitting.kernels_centerline.end_offsets_nb`; reference in
    :mod:`pipeline.fitting.centerline_reference`)."""
    return end_offsets_nb(sk, Pk, knots, C, D, float(ends.s0), float(ends.s1), float(h), min_points)


def onto_base(knots: np.ndarray, C: np.ndarray, base_world: np.ndarray, h: float) -> np.ndarray:
    """Step 4a': the centerline ``C`` (at ``knots``) with its start moved onto the base origin of
    step 1 (:func:`~pipeline.fitting.march.base_origin`: the known base, or the mean of the first
    millimetre's points about the insertion axis), the shift tapered linearly to zero over one
    bandwidth ``h`` (m).

    Why: the local quadratic's value at the edge of its window carries several times the
    variance of its centre, and the ends' offsets (4a) correct its lateral offset, not its slope.
    Under the thesis' 90 % noise (.2.5) on a carved cloud the centerline's start moved by 0.5 mm
    on average, the base origin by 0.12 mm; the base joint's shift fell from 0.48 to 0.13 mm and
    the next joints' with it (``cathtrack validate vision``, A2). Continuous in the points, as
    both estimates are; a hard replacement of the first sample (the known base, before) put a
    kink into the chain's first link."""
    w = np.clip(1.0 - (knots - knots[0]) / h, 0.0, 1.0)
    return C + np.outer(w, np.asarray(base_world, dtype=np.float64) - C[0])


def hull_slice_centres(P, s, knots, C, D, axis: np.ndarray, h: float) -> np.ndarray:
    """Centerline re-measured in slices across ``axis`` where that is exact for a visual hull.

    Carving from views whose directions are all perpendicular to ``axis`` (BigMag's top and
    side cameras: world x) leaves, in every plane across ``axis``, the intersection of the
    silhouettes' strips: a rectangle centred on the body's axis, however fat the phantom.
    Slices across the centerline's own tangent cut that prism obliquely and their centroids
    drift off the axis in bends. So where the tangent is within ~50 deg of ``axis`` the centre
    is a local quadratic regression of the points' cross-axis coordinates on their
    ``axis`` coordinate (points within two bandwidths of the knot along the body only, so that
    another branch crossing the same slice does not count), blended in by |tangent . axis|.
    """
    a = axis / np.linalg.norm(axis)
    C = C.copy()
    # points sorted by arc length: a knot's points are one slice (no pass over all points)
    order = np.argsort(s, kind="stable")
    s_sorted = s[order]
    pa = P[order] @ a
    Pp = P[order] - np.outer(pa, a)
    cos_k = np.abs(D @ a)
    i0s = np.searchsorted(s_sorted, knots - 2.0 * h, side="left")
    i1s = np.searchsorted(s_sorted, knots + 2.0 * h, side="right")
    for k in np.flatnonzero(cos_k >= 0.6):
        c = cos_k[k]
        i0, i1 = i0s[k], i1s[k]
        if i1 - i0 < 12:
            continue
        near = slice(i0, i1)
        ak = C[k] @ a
        u = (pa[near] - ak) / (h * c)
        au = np.abs(u)
        w = np.clip(1.0 - au * au * au, 0.0, None)  # tricube by products (float ** is slow)
        w = w * w * w
        if np.count_nonzero(w) < 12:
            continue
        X = np.column_stack([np.ones_like(u), u, u * u])
        Xw = X * w[:, None]
        G = X.T @ Xw
        ev = np.abs(np.linalg.eigvalsh(G))  # G is symmetric: its condition from eigenvalues
        if ev.min() <= 0 or ev.max() > 1e8 * ev.min():
            continue
        beta = np.linalg.solve(G, Xw.T @ Pp[near])
        blend = min(1.0, (c - 0.6) / 0.2)
        C[k] = (1.0 - blend) * C[k] + blend * (beta[0] + ak * a)
    return C
