"""Rigid-link fitter: from a catheter point cloud to joints, joint angles, curvature and tip.

The thesis' linear fitting algorithm (§2.4.1, appendices .2.1, .2.4, .2.8) walks along the
cloud: the base origin from the first points, the points within one link length of the current
joint, a least-squares line through the joint, the next joint one link length along it, each
point used once. Published that way it has three systematic errors this module removes:

1. Its line is forced through the current joint and weighted by distance (.2.1), so it points
   at the centroid of the selected points, which lies on the outside of a bend: every joint
   drifts outward and the radius from joint triples is off by up to 10% (Tab. 3.1).
2. The first origin is the plain mean of the points within 1 mm of the lowest x (.2.8): it
   sits half a slab inside the body and moves with noise.
3. Joints are spaced by chord = L/n, so on a bent body the chain overshoots the tip, and the
   tip (the magnet, with its larger radius) is never located itself.

``method="robust"`` (default) keeps the algorithm's structure as a coarse march (SVD line of
the unused points within one step of the joint, trimmed, step along it, points used once) and
then measures the centreline itself: every point gets an arc-length coordinate along the march,
the centreline is a local quadratic regression of the points against it (its bias is of fourth
order in the bandwidth, so bends stay unbiased), outliers beyond a multiple of the local
median distance are dropped, and both ends (base and tip, whatever their radius) are found by
extrapolating the point count per unit length to zero, which symmetric noise cannot shift.
Joints are placed on that centreline at equal arc length, so the rigid-link chain starts at the
base and ends at the tip. ``method="thesis"`` is the published algorithm, kept for comparison.

Curvature: circles through joint triples (thesis .2.2, computed as Menger curvature so that
straight triples give 0 rather than an infinite radius), one circle fitted through all joints
(plane by SVD, algebraic then geometric circle fit), and an automatic segmentation of the
centreline's turning angle into pieces of constant curvature (the thesis picked the joints by
hand for protocol A3). Tip parameters x, d, alpha follow the thesis' Fig. 2.10. Joint angles use
the PRBM convention of :mod:`pipeline.kinematics` (the one place it is defined).

Speed: the hot steps are compiled (numba; the NumPy/SciPy versions stay as the tests'
references). Up to the ends (march, projections, the trimming loop's local fits) they give the
references' results to the bit: the ends come from counts of arc lengths in bins, and a carved
cloud's arc lengths sit on its grid, so a last-bit change can tip a bin count and move an end
and the joints by up to millimetres (a one-ulp perturbation of carved clouds of the simulated
scenarios moved joints by up to 3 mm). After the ends the fit is continuous in its input and
the compiled steps agree to rounding.
"""

from __future__ import annotations

import bisect
import itertools
from collections import deque
from collections.abc import Sequence
from math import comb

import numpy as np
from numba import njit
from scipy.interpolate import CubicSpline
from scipy.spatial import cKDTree

from pipeline.config import FittingConfig
from pipeline.kinematics import theta_from_joints
from pipeline.types import Catheter, Cloud, LinkFit

#: DESIGN.md: base +z (insertion) is world +x, base y is world y, base x is world -z.
T_WORLD_BASE_DEFAULT = np.array(
    [[0.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


# --------------------------------------------------------------------------- geometry helpers


def _check_T(T_world_base: np.ndarray | None) -> np.ndarray:
    T = T_WORLD_BASE_DEFAULT if T_world_base is None else np.asarray(T_world_base, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_world_base must be a finite 4x4 transform, got shape {T.shape}")
    return T


def circle_through(p1: np.ndarray, p2: np.ndarray, p3: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and radius of the circle through three 3-D points (thesis appendix .2.2)."""
    t, u, v = p2 - p1, p3 - p1, p3 - p2
    w = np.cross(t, u)
    t2, u2, w2 = t @ t, u @ u, w @ w
    if w2 <= 1e-30:
        return np.full(3, np.nan), float("inf")
    c = p1 + (t2 * (u @ v) * u - u2 * (t @ v) * t) / (2.0 * w2)
    return c, 0.5 * float(np.sqrt(t2 * u2 * (v @ v) / w2))


def menger_curvature(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Curvature 1/R (1/m) of the circles through point triples (..., 3): 4 * area / product of sides.

    The same circle as :func:`circle_through`, but collinear points give 0 instead of 1/inf.
    """
    ab, bc, ca = b - a, c - b, a - c
    area2 = np.linalg.norm(np.cross(ab, -ca), axis=-1)  # twice the triangle area
    den = np.linalg.norm(ab, axis=-1) * np.linalg.norm(bc, axis=-1) * np.linalg.norm(ca, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(den > 0, 2.0 * area2 / den, np.nan)
    return k


def fit_circle(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Least-squares circle through 3-D points: (centre, plane normal, radius, rms residual).

    Plane by SVD, then the algebraic (Kasa) fit in the plane refined by Gauss-Newton on the
    geometric distances. Collinear points give an infinite radius.
    """
    P = np.asarray(points, dtype=np.float64)
    if P.shape[0] < 3:
        raise ValueError(f"a circle needs at least 3 points, got {P.shape[0]}")
    m = P.mean(axis=0)
    _, sv, Vt = np.linalg.svd(P - m, full_matrices=False)
    e1, e2, n = Vt[0], Vt[1], Vt[2]
    if sv[1] <= 1e-12 * max(sv[0], 1e-300):
        return np.full(3, np.nan), n, float("inf"), 0.0
    Q = P - m
    x, y = Q @ e1, Q @ e2
    # algebraic fit: normal equations of [x y 1] sol = x^2 + y^2 (3x3, summed directly)
    z = x * x + y * y
    sxx, sxy, syy, sx, sy, nn = x @ x, x @ y, y @ y, x.sum(), y.sum(), float(x.size)
    A = np.array([[sxx, sxy, sx], [sxy, syy, sy], [sx, sy, nn]])
    try:
        sol = np.linalg.solve(A, np.array([x @ z, y @ z, z.sum()]))
    except np.linalg.LinAlgError:
        sol, *_ = np.linalg.lstsq(np.column_stack([x, y, np.ones_like(x)]), z, rcond=None)
    cx, cy = sol[0] / 2, sol[1] / 2
    r = np.sqrt(max(sol[2] + cx * cx + cy * cy, 0.0))
    cx, cy, r = _nb_circle_gauss_newton(
        np.ascontiguousarray(x), np.ascontiguousarray(y), float(cx), float(cy), float(r)
    )
    rms = float(np.sqrt(np.mean((np.hypot(x - cx, y - cy) - r) ** 2)))
    return m + cx * e1 + cy * e2, n, float(abs(r)), rms


def _circle_radius(points: np.ndarray) -> float:
    """The radius of :func:`fit_circle`, compiled (:func:`_circle_radius_nb`: the same plane by
    SVD, algebraic fit and Gauss-Newton, ~10 us against ~0.1 ms of NumPy calls): equal to
    rounding, for the fitter's curvatures, which need only the radius."""
    P = np.ascontiguousarray(points, dtype=np.float64)
    if P.shape[0] < 3:
        raise ValueError(f"a circle needs at least 3 points, got {P.shape[0]}")
    r = float(_circle_radius_nb(P))
    return fit_circle(P)[2] if r < 0 else r


def _line_fit(X: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Centroid, principal direction (total least squares) and elongation of points (k, 3).

    The principal axis of the 3x3 scatter matrix is the first right singular vector of the
    centred points (the SVD line); eigh of 3x3 costs a fraction of an SVD of (k, 3).
    """
    c = X.mean(axis=0)
    Y = X - c
    w, V = np.linalg.eigh(Y.T @ Y)  # ascending eigenvalues = squared singular values
    return c, V[:, 2], float(np.sqrt(max(w[2], 0.0) / max(w[1], 1e-300)))


def _median(x: np.ndarray) -> float:
    """np.median of a 1-D array by one partition (a fraction of np.median's overhead)."""
    k = x.size
    if k % 2:
        return float(np.partition(x, k // 2)[k // 2])
    a = np.partition(x, [k // 2 - 1, k // 2])
    return float(0.5 * (a[k // 2 - 1] + a[k // 2]))


def _median_sorted(xs: list[int]) -> float:
    k = len(xs)
    return float(xs[k // 2]) if k % 2 else 0.5 * (xs[k // 2 - 1] + xs[k // 2])


def _perp_dist(r: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Distances of offsets r (k, 3) from the line through 0 along unit v."""
    a = r @ v
    return np.sqrt(np.maximum(np.einsum("ij,ij->i", r, r) - a * a, 0.0))


def _ramp_end(v_sorted: np.ndarray, margin: float, window: float, low: bool) -> float:
    """Where the points along a coordinate begin (``low``) or end, insensitive to symmetric noise.

    Along a body of constant cross-section the number of points below t is N(t) = rho (t - t0)
    beyond the end's blur, whatever symmetric noise did to the points near t0. rho is taken
    from a window ``margin`` inside the end, t0 = T - N(T) / rho at the first T where the local
    density has reached the plateau: as close to the end as the blur allows, so that the
    counting noise sqrt(N(T)) / rho stays small.
    """
    v = v_sorted if low else -v_sorted[::-1]
    n = v.shape[0]
    q = v[min(int(0.002 * n), n - 1)]
    i0 = int(np.searchsorted(v, q + margin))
    i1 = int(np.searchsorted(v, q + margin + window))
    if i1 - i0 < 4:
        t0 = float(v[0])
        return t0 if low else -t0
    rho = (i1 - i0) / window
    b = max(2e-4, 4.0 / rho)  # bins that hold a few points each
    edges = np.arange(v[0], q + margin + b, b)
    counts = np.diff(np.searchsorted(v, edges)) if edges.size > 1 else np.zeros(0)
    full = counts >= 0.85 * rho * b
    run = np.flatnonzero(full[:-1] & full[1:]) if full.size > 1 else np.zeros(0, int)
    T = edges[run[0]] if run.size else q + margin
    t0 = float(T - np.searchsorted(v, T) / rho)
    return t0 if low else -t0


def _densify(
    V: np.ndarray, step: float, extend: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples of a polyline every ``step`` (plus straight extensions at both ends).

    Returns samples (M, 3), their arc length (0 at V[0]) and unit tangents.
    """
    seg = np.diff(V, axis=0)
    L = np.linalg.norm(seg, axis=1)
    keep = L > 1e-12
    V = np.vstack([V[:1], V[1:][keep]])
    seg, L = seg[keep], L[keep]
    if L.size == 0:
        raise ValueError("the centreline has zero length")
    T = seg / L[:, None]
    cum = np.concatenate([[0.0], np.cumsum(L)])
    s = np.arange(-extend, cum[-1] + extend + 0.5 * step, step)
    i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, L.size - 1)
    pts = V[i] + (s - cum[i])[:, None] * T[i]
    return pts, s, T[i]


def _project(P: np.ndarray, samples: np.ndarray, s: np.ndarray, tangents: np.ndarray):
    """Arc-length coordinate, distance to the curve and nearest sample of every point.

    NumPy/SciPy reference of :func:`_project_nb`, which :func:`fit_links` runs.
    """
    _, j = cKDTree(samples).query(P)
    r = P - samples[j]
    a = np.einsum("ij,ij->i", r, tangents[j])
    d = np.linalg.norm(r - a[:, None] * tangents[j], axis=1)
    return s[j] + a, d, j


def _project_nb(P: np.ndarray, samples: np.ndarray, s: np.ndarray, tangents: np.ndarray):
    """:func:`_project` with the nearest samples from :func:`_nearest_sample_nb` (the same
    ones) and the same arithmetic after it, so the same results to the bit."""
    j = _nearest_sample_nb(np.ascontiguousarray(P), np.ascontiguousarray(samples))
    r = P - samples[j]
    tj = tangents[j]
    a = np.einsum("ij,ij->i", r, tj)
    d = np.linalg.norm(r - a[:, None] * tj, axis=1)
    return s[j] + a, d, j


def _local_quadratic(s: np.ndarray, P: np.ndarray, lo: float, hi: float, step: float, h: float):
    """Centreline samples c(s_k), s_k = lo..hi, by tricube-weighted local quadratic regression.

    A local quadratic fit of the points against their arc-length coordinate reproduces a
    curve up to its cubic term, so a bend's centre is not pulled inward as by a plain slab
    average (bias ~ kappa h^2 / 2 for a local mean or line). Points are binned (a quarter of
    the knot step) and the weights taken at bin centres, so that the cost is one pass over the
    points plus a small batched solve; the fit inside each window stays exact. Knots closer
    than ``h`` to an end use the polynomial of the nearest two-sided window (a one-sided
    quadratic is unstable).
    """
    return _local_quadratic_from(_lq_bins, s, P, lo, hi, step, h)


def _local_quadratic_nb(s: np.ndarray, P: np.ndarray, lo: float, hi: float, step: float, h: float):
    """:func:`_local_quadratic` with the binning pass compiled (:func:`_lq_bins_nb`: 14
    bincounts and their products in one pass). The sums are accumulated in the same order, so
    the fit is the same to the bit: the fitter's end detection counts points in bins, and a
    carved cloud's arc lengths sit on its grid, so a last-bit change can move a bin edge."""
    return _local_quadratic_from(_lq_bins_nb, s, P, lo, hi, step, h)


def _local_quadratic_compiled(s, P, lo: float, hi: float, step: float, h: float):
    """:func:`_local_quadratic` compiled through the windows' solves (:func:`_lq_windows_nb`,
    ~0.3 ms against ~0.7 ms): the same fit, but the window sums are added in another order
    than NumPy's matrix products, so it agrees to rounding (~1e-16 m, ~1e-13 in the tangents
    of the ill-conditioned end windows), not to the bit. :func:`fit_links` uses it only once
    the ends are fixed, where the fit is continuous in its input; before, the ends come from
    counts of grid-quantised arc lengths in bins, which a last-bit change can tip."""
    knots, step, sub, db, W, h = _lq_grid(lo, hi, step, h)
    nk = knots.size
    beta, ok = _lq_windows_nb(
        np.ascontiguousarray(s, dtype=np.float64),
        np.ascontiguousarray(P, dtype=np.float64),
        float(lo),
        float(db),
        W,
        float(h),
        nk,
        sub,
    )
    if not ok.any():
        raise ValueError("too few points along the centreline for a local fit")
    C, D = _lq_curve_nb(knots, beta, ok, float(step), float(h))
    return knots, C, D


def _lq_grid(lo: float, hi: float, step: float, h: float):
    """The local fit's grid: knots from lo to hi about ``step`` apart, ``sub`` bins per knot
    step of width ``db``, and the window's half-width ``h`` rounded up to ``W`` bins."""
    nk = max(2, int(np.ceil((hi - lo) / step)) + 1)
    knots = np.linspace(lo, hi, nk)
    step = knots[1] - knots[0]
    sub = 4
    db = step / sub
    W = max(2, int(np.ceil(h / db)))
    return knots, step, sub, db, W, W * db


def _local_quadratic_from(bins, s, P, lo, hi, step, h):
    knots, step, sub, db, W, h = _lq_grid(lo, hi, step, h)
    nk = knots.size
    last = (nk - 1) * sub
    S, T = bins(s, P, float(lo), float(db), W, last)
    o = np.arange(-W, W + 1)
    d = o * db
    w = np.clip(1.0 - np.abs(d / h) ** 3, 0.0, None) ** 3
    # sum over a bin of u^p, u = (e + d) / h, is sum_i C(p, i) d^(p-i) S_i / h^p
    A = np.zeros((o.size, 5, 5))

    for p in range(5):
        for i in range(p + 1):
            A[:, p, i] = comb(p, i) * d ** (p - i) / h**p
    idx = W + np.arange(nk)[:, None] * sub + o[None, :]  # (nk, 2W+1)
    Aw = A * w[:, None, None]  # (o, p, i)
    # S[idx].reshape(nk, -1), gathered compiled (the same values in the same C order: BLAS's
    # product packs its operands, so it is the same product)
    Mu = _lq_gather_nb(S, W, sub, nk) @ Aw.transpose(0, 2, 1).reshape(-1, 5)  # (nk, p)
    A3 = Aw[:, :3, :3].transpose(0, 2, 1).reshape(-1, 3)  # (o*i, a)
    # this operand is a strided view (no copy), whose product NumPy sums in its own loop, not
    # BLAS's: a contiguous gather would be summed otherwise, so it stays as it is
    Tw = T[idx].transpose(0, 3, 1, 2).reshape(nk, 3, -1)  # (nk, x, o*i)
    rhs = (Tw @ A3).transpose(0, 2, 1)  # (nk, a, x)
    G = np.stack([Mu[:, 0:3], Mu[:, 1:4], Mu[:, 2:5]], axis=1)  # Hankel (nk, 3, 3)
    # a window needs a few points spread on both sides for a quadratic
    ok = (Mu[:, 0] >= 4.0 * w.max() * 0.5) & (Mu[:, 2] >= 0.02 * np.maximum(Mu[:, 0], 1e-300))
    if ok.any():  # condition of the symmetric normal matrices from their eigenvalues
        ev = np.abs(np.linalg.eigvalsh(G[ok]))
        ok[ok] &= (ev.min(axis=1) > 0) & (ev.max(axis=1) < 1e8 * ev.min(axis=1))
    beta = np.full((nk, 3, 3), np.nan)
    if ok.any():
        beta[ok] = np.linalg.solve(G[ok], rhs[ok])
    return _local_quadratic_curve(knots, beta, ok, step, h)


def _lq_bins(s, P, lo, db, W, last):
    """Per-bin sums of e^j (j < 5) and of the points times e^j (j < 3), e the offset from the
    bin centre: S (nb, 5), T (nb, 3 powers, 3 axes)."""
    ib = np.rint((s - lo) / db).astype(np.int64)
    sel = (ib >= -W) & (ib <= last + W)
    e = s[sel] - (lo + ib[sel] * db)
    ib = ib[sel] + W
    nb = last + 2 * W + 1
    Ps = P[sel]
    e2 = e * e  # powers by products: float ** int goes through pow() per element
    ep = [np.ones_like(e), e, e2, e2 * e, e2 * e2]
    S = np.stack([np.bincount(ib, ep[j], nb) for j in range(5)], axis=1)  # (nb, 5)
    T = np.stack(
        [
            np.stack([np.bincount(ib, Ps[:, a] * ep[j], nb) for a in range(3)], axis=1)
            for j in range(3)
        ],
        axis=1,
    )  # (nb, 3 powers, 3 axes)
    return S, T


def _local_quadratic_curve(knots, beta, ok, step, h):
    """Centreline and unit tangents at the knots from the windows' quadratics ``beta``
    (nk, power, axis) where ``ok``: near the ends and where a window failed, the nearest
    two-sided window's polynomial, or an interpolation farther than a bandwidth from one."""
    nk = knots.size
    good = np.flatnonzero(ok)
    if good.size < 1:
        raise ValueError("too few points along the centreline for a local fit")
    kw = int(np.ceil(h / step - 1e-9))
    lo_k, hi_k = (kw, nk - 1 - kw) if nk - 1 - kw >= kw else (nk // 2, nk // 2)
    kc = np.clip(np.arange(nk), lo_k, hi_k)
    # the nearest knot with a solvable window; farther than one bandwidth: interpolate instead
    pos = np.clip(np.searchsorted(good, kc), 0, good.size - 1)
    prev = good[np.clip(pos - 1, 0, good.size - 1)]
    kc = np.where(np.abs(good[pos] - kc) <= np.abs(prev - kc), good[pos], prev)
    u = (knots - knots[kc]) / h
    C = beta[kc, 0] + u[:, None] * beta[kc, 1] + (u * u)[:, None] * beta[kc, 2]
    D = beta[kc, 1] + 2.0 * u[:, None] * beta[kc, 2]  # tangent (unnormalised) of the local fit
    far = np.abs(u) > max(1.0, kw * step / h) + 1e-9
    if far.any() and (~far).sum() >= 2:
        for ax in range(3):
            C[far, ax] = np.interp(knots[far], knots[~far], C[~far, ax])
            D[far, ax] = np.interp(knots[far], knots[~far], D[~far, ax])
    D /= np.maximum(np.linalg.norm(D, axis=1, keepdims=True), 1e-300)
    return knots, C, D


def _samples(knots: np.ndarray, C: np.ndarray, D: np.ndarray, step: float, extend: float):
    """Dense samples of a centreline with smooth tangents (from the local fits), for projection.

    Points far from the axis (the magnet's rim) take their arc-length coordinate from the
    tangent, so finite-difference tangents of a slightly wavy centreline would scatter them.
    """
    s = np.arange(knots[0] - extend, knots[-1] + extend + 0.5 * step, step)
    sc = np.clip(s, knots[0], knots[-1])
    X = np.column_stack([np.interp(sc, knots, C[:, a]) for a in range(3)])
    T = np.column_stack([np.interp(sc, knots, D[:, a]) for a in range(3)])
    T /= np.maximum(np.linalg.norm(T, axis=1, keepdims=True), 1e-300)
    X += (s - sc)[:, None] * T
    return X, s, T


# --------------------------------------------------------------------------- result assembly


def tip_parameters(tip_world: np.ndarray, base_world: np.ndarray, T_world_base: np.ndarray):
    """The thesis' x, d (m) and alpha (rad) of Fig. 2.10.

    x: distance of the tip along the insertion axis from the base origin (to P, the tip's
    projection on that axis); d: distance of the tip from P; alpha: angle of the line P->tip
    in the plane across the insertion axis, measured from base +y (world +y) towards world +z
    (a right-handed rotation about the insertion axis), in [0, 2 pi).
    """
    R = T_world_base[:3, :3]
    zb, yb = R[:, 2], R[:, 1]
    v = np.asarray(tip_world, dtype=np.float64) - np.asarray(base_world, dtype=np.float64)
    x = float(v @ zb)
    w = v - x * zb
    d = float(np.linalg.norm(w))
    alpha = float(np.mod(np.arctan2(w @ np.cross(zb, yb), w @ yb), 2 * np.pi))
    return x, d, alpha


def with_tip(fit: LinkFit, tip_world: np.ndarray, T_world_base: np.ndarray) -> LinkFit:
    """The fit with its last joint moved to a better tip estimate (e.g. from the silhouettes,
    pipeline/tip.py); link directions, angles and tip parameters follow, the centreline stays."""
    J = np.array(fit.joints_world, dtype=np.float64)
    J[-1] = np.asarray(tip_world, dtype=np.float64).reshape(3)
    return linkfit_from_joints(
        J,
        T_world_base,
        centerline_world=fit.centerline_world,
        break_s_m=fit.break_s_m,
        segment_curvature_per_m=fit.segment_curvature_per_m,
        residual_rms_m=fit.residual_rms_m,
    )


def linkfit_from_joints(
    joints_world: np.ndarray,
    T_world_base: np.ndarray | None = None,
    *,
    centerline_world: np.ndarray | None = None,
    break_s_m: np.ndarray | None = None,
    segment_curvature_per_m: np.ndarray | None = None,
    residual_rms_m: float = float("nan"),
) -> LinkFit:
    """A :class:`LinkFit` (directions, theta, curvature, tip parameters) from joints (n+1, 3)."""
    T = _check_T(T_world_base)
    J = np.asarray(joints_world, dtype=np.float64)
    if J.ndim != 2 or J.shape[1] != 3 or J.shape[0] < 2 or not np.all(np.isfinite(J)):
        raise ValueError(f"joints_world must be finite with shape (n+1, 3), n >= 1; got {J.shape}")
    seg = np.diff(J, axis=0)
    L = np.linalg.norm(seg, axis=1)
    if np.any(L <= 1e-12):
        raise ValueError("joints_world: two consecutive joints coincide")
    dirs = seg / L[:, None]
    theta = theta_from_joints(J, T)
    k_tri = menger_curvature(J[:-2], J[1:-1], J[2:]) if J.shape[0] >= 3 else np.zeros(0)
    if J.shape[0] >= 3:
        r = _circle_radius(J)
        k_glob = 0.0 if not np.isfinite(r) else 1.0 / r
    else:
        k_glob = 0.0
    # about the calibrated insertion axis (origin and +z of T_world_base), not the fitted first
    # joint as in the thesis (.2.5): the axis is fixed by the inserter, the first joint is noisy
    x, d, a = tip_parameters(J[-1], T[:3, 3], T)
    breaks = np.zeros(0) if break_s_m is None else np.asarray(break_s_m, dtype=np.float64)
    s_j = np.concatenate([[0.0], np.cumsum(L)])
    brk_idx = np.array([int(np.argmin(np.abs(s_j - b))) for b in breaks], dtype=int)
    return LinkFit(
        joints_world=J,
        directions_world=dirs,
        theta=theta,
        curvature_triple_per_m=k_tri,
        curvature_global_per_m=float(k_glob),
        tip_world=J[-1].copy(),
        tip_x_m=x,
        tip_d_m=d,
        tip_alpha_rad=a,
        residual_rms_m=float(residual_rms_m),
        curvature_breaks=brk_idx,
        centerline_world=centerline_world,
        length_m=float(
            np.linalg.norm(np.diff(centerline_world, axis=0), axis=1).sum()
            if centerline_world is not None
            else L.sum()
        ),
        break_s_m=breaks,
        segment_curvature_per_m=(
            np.zeros(0) if segment_curvature_per_m is None else np.asarray(segment_curvature_per_m)
        ),
    )


# --------------------------------------------------------------------------- curvature breaks


def _piecewise_linear_all(x: np.ndarray, y: np.ndarray, m_max: int, min_len: int):
    """:func:`_piecewise_linear_all_ref` with the programme compiled (:func:`_dp_passes_nb`):
    the same sums, differences and first-minimum choices, so the same splits and SSE."""
    args, cost_n = _dp_passes_nb(
        np.ascontiguousarray(x, dtype=np.float64),
        np.ascontiguousarray(y, dtype=np.float64),
        int(m_max),
        int(min_len),
    )
    n = x.size
    out_sse, out_bounds = [], []
    for k in range(m_max):
        bounds = [n]
        for a in args[k::-1]:
            bounds.append(int(a[bounds[-1]]))
        out_sse.append(float(cost_n[k]))
        out_bounds.append(bounds[::-1])
    return out_sse, out_bounds


def _piecewise_linear_all_ref(x: np.ndarray, y: np.ndarray, m_max: int, min_len: int):
    """Optimal splits of (x, y) into 1..``m_max`` independent line fits (DP on the SSE).

    One dynamic programme: after its k-th pass ``cost[j]`` is the least SSE of k pieces over
    points 0..j-1, so the splits for every k <= m_max come out of the same run by backtracking.
    Returns (sse list, bounds list), index k-1 for k pieces. NumPy reference of
    :func:`_piecewise_linear_all`.
    """
    n = x.size
    S = [np.concatenate([[0.0], np.cumsum(a)]) for a in (np.ones(n), x, y, x * x, x * y, y * y)]
    i, j = np.triu_indices(n + 1, 1)  # points i..j-1 (j > i); the rest can never be a piece
    c, sx, sy, sxx, sxy, syy = (s[j] - s[i] for s in S)
    with np.errstate(invalid="ignore", divide="ignore"):
        vx = sxx - sx * sx / c
        cxy = sxy - sx * sy / c
        sse_ij = syy - sy * sy / c - np.where(vx > 1e-300, cxy * cxy / vx, 0.0)
    sse = np.full((n + 1, n + 1), np.inf)
    sse[i, j] = np.where(j - i >= min_len, np.maximum(sse_ij, 0.0), np.inf)
    cost = np.full(n + 1, np.inf)
    cost[0] = 0.0
    cols = np.arange(n + 1)
    args, out_sse, out_bounds = [], [], []
    for _ in range(m_max):
        tot = cost[:, None] + sse  # (i, j)
        arg = np.argmin(tot, axis=0)
        cost = tot[arg, cols]
        args.append(arg)
        bounds = [n]
        for a in reversed(args):
            bounds.append(int(a[bounds[-1]]))
        out_sse.append(float(cost[n]))
        out_bounds.append(bounds[::-1])
    return out_sse, out_bounds


def _piecewise_linear(x: np.ndarray, y: np.ndarray, m: int, min_len: int):
    """Optimal split of (x, y) into ``m`` independent line fits (dynamic programming on SSE)."""
    sse, bounds = _piecewise_linear_all(x, y, m, min_len)
    return sse[-1], bounds[-1]


def curvature_segments(
    centerline_world: np.ndarray,
    tol_rad: float,
    max_breaks: int,
    min_len_m: float,
    margin_m: float,
    min_delta_per_m: float = 10.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Break positions (arc length, m) and the curvature (1/m) of each constant-curvature piece.

    The turning angle phi(s) of the tangent is piecewise linear for piecewise-constant
    curvature; the fewest pieces whose line fits reach ``tol_rad`` RMS are kept. The curvature
    of a piece is a circle fit to its centreline samples away from the breaks (``margin_m``,
    where the smoothing of the centreline blends the pieces), or the slope of phi for pieces
    that hardly turn.
    """
    C = np.asarray(centerline_world, dtype=np.float64)
    if C.shape[0] > 120:  # the DP is quadratic in the samples; 120 is plenty for 50 mm
        C = C[np.unique(np.linspace(0, C.shape[0] - 1, 120).round().astype(int))]
    seg = np.diff(C, axis=0)
    ds = np.linalg.norm(seg, axis=1)
    s = np.concatenate([[0.0], np.cumsum(ds)])
    if C.shape[0] < 8:
        return np.zeros(0), np.zeros(0)
    t = np.gradient(C, s, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    dphi = np.arccos(np.clip(np.einsum("ij,ij->i", t[:-1], t[1:]), -1.0, 1.0))
    phi = np.concatenate([[0.0], np.cumsum(dphi)])
    step = s[-1] / (s.size - 1)
    min_len = max(3, round(min_len_m / step))

    # every split the search below can visit, from one dynamic programme
    m_top = max(1, min(max_breaks + 1, s.size // min_len))
    all_sse, all_bounds = _piecewise_linear_all(s, phi, m_top, min_len)

    cache: dict[tuple[int, int], float] = {}  # pieces recur across the merge steps

    def curvatures(bounds: list[int]) -> np.ndarray:
        curv = []
        for i0, i1 in itertools.pairwise(bounds):
            if (i0, i1) in cache:
                curv.append(cache[i0, i1])
                continue
            lo = s[i0] + (margin_m if i0 > 0 else 0.0)
            hi = s[i1 - 1] - (margin_m if i1 < s.size else 0.0)
            sel = (s >= lo) & (s <= hi)
            if sel.sum() < 4:
                sel = np.zeros(s.size, bool)
                sel[i0:i1] = True
            turn = phi[sel][-1] - phi[sel][0]
            if turn < 0.05:
                curv.append(turn / max(s[sel][-1] - s[sel][0], 1e-12))
            else:
                r = _circle_radius(C[sel])
                curv.append(0.0 if not np.isfinite(r) else 1.0 / r)
            cache[i0, i1] = curv[-1]
        return np.array(curv)

    # the fewest pieces that reach the tolerance (the SSE alone decides: no circle fits yet)
    m = 1
    while m <= max_breaks and np.sqrt(all_sse[m - 1] / s.size) > tol_rad and m < m_top:
        m += 1
    bounds = all_bounds[m - 1]
    curv = curvatures(bounds)
    # a break must separate curvatures that differ: merge pieces that do not
    while m > 1 and np.min(np.abs(np.diff(curv))) < max(
        min_delta_per_m, 0.15 * np.max(np.abs(curv))
    ):
        m -= 1
        bounds = all_bounds[m - 1]
        curv = curvatures(bounds)
    brk = np.array([0.5 * (s[i - 1] + s[i]) for i in bounds[1:-1]])
    return brk, curv


# --------------------------------------------------------------------------- the fitters


def _points_of(cloud: Cloud | np.ndarray, min_points: int) -> tuple[np.ndarray, float]:
    if isinstance(cloud, Cloud):
        P, voxel = np.asarray(cloud.points_world, dtype=np.float64), float(cloud.voxel_m)
    else:
        P, voxel = np.asarray(cloud, dtype=np.float64), 0.0
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"cloud points must have shape (N, 3), got {P.shape}")
    P = P[np.all(np.isfinite(P), axis=1)]
    if P.shape[0] < min_points:
        raise ValueError(
            f"cloud has {P.shape[0]} finite points, the fitter needs at least {min_points}"
        )
    return P, voxel


def _direction(X: np.ndarray, Q: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Line of the points selected around joint Q, oriented along the previous direction u.

    Inside a section wider than the step (the magnet) the selection is a squat half-ball
    whose principal axis lies across the body; then the direction from the joint to the
    centroid (the thesis' choice) is used instead.
    """
    c, v, elong = _line_fit(X)
    if v @ u < 0:
        v = -v
    if elong < 1.5 or v @ u < 0.7:
        w = c - Q
        nw = np.linalg.norm(w)
        v = w / nw if nw > 0 else u
    return c, v


def _march(
    P: np.ndarray,
    start: np.ndarray,
    u: np.ndarray,
    step: float,
    min_pts: int,
    trim: float,
    max_len: float = np.inf,
    tube_r_m: float = 0.0,
):
    """The thesis' iterative line fitting (.2.4 + .2.1) with an SVD line and trimming.

    NumPy reference of :func:`_march_nb`, which :func:`fit_links` runs (same steps, compiled).
    """
    used = np.zeros(P.shape[0], dtype=bool)
    chain = [start]
    Q = start
    counts: list[int] = []  # kept sorted: its median in plain Python (a step costs ~0.1 ms)
    tree = cKDTree(P)
    ball_next = None  # the next joint's step ball, cut from the wider ball queried around it
    for _ in range(10_000):
        if ball_next is None:
            ball = np.asarray(tree.query_ball_point(Q, step, return_sorted=False), dtype=np.int64)
        else:
            ball = ball_next
        sel = ball[~used[ball]]
        # the end: too few points, or a sparse scatter far below the body's count per step
        if sel.size < min_pts or (len(counts) >= 2 and sel.size < 0.2 * _median_sorted(counts)):
            break
        bisect.insort(counts, sel.size)
        Ps = P[sel]
        c, v = _direction(Ps, Q, u)
        dist = _perp_dist(Ps - c, v)
        ok = dist <= max(trim * _median(dist), 1e-9)
        fitted = None  # the subset the current (c, v) was fitted to; None = all of Ps
        if ok.sum() >= min_pts and not ok.all():
            c, v = _direction(Ps[ok], Q, u)
            fitted = ok
        if tube_r_m > 0:  # known body radius: ghost volume beside the body does not steer
            rq = Ps - Q
            for _ in range(2):
                ok = _perp_dist(rq, v) <= tube_r_m
                if ok.sum() < min_pts:
                    break
                # the same subset gives the same line: no refit (exact shortcut)
                if ok.all() if fitted is None else np.array_equal(ok, fitted):
                    break
                c, v = _direction(Ps[ok], Q, u)
                fitted = ok
        used[sel] = True
        ahead = (c - Q) @ u
        if ahead <= 0.15 * step:  # only rim points left behind the joint: the end
            break
        Qn = c + ((Q + step * v - c) @ v) * v
        # a section wider than the step (the magnet) leaves a rim outside the sphere: points
        # behind the new joint's plane and near the line are used as well, so that no later
        # step fits a line to a lopsided rim
        near = np.asarray(tree.query_ball_point(Qn, 3 * step, return_sorted=False), dtype=np.int64)
        r = P[near] - Qn
        ball_next = near[np.einsum("ij,ij->i", r, r) <= step * step]
        behind = (r @ v < 0) & (_perp_dist(r, v) < 2 * step)
        used[near[behind]] = True
        chain.append(Qn)
        Q, u = Qn, v
        if (len(chain) - 1) * step > max_len:  # longer than the catheter: phantom beyond the tip
            break
    return np.array(chain)


def _n_links_auto(spline: CubicSpline, S: float, tol: float, n_max: int) -> int:
    u = np.linspace(0.0, S, max(200, int(S / 1e-4)))
    C = spline(u)
    for n in range(1, n_max + 1):
        J = spline(np.linspace(0.0, S, n + 1))
        i = np.minimum((u / S * n).astype(int), n - 1)
        a, b = J[i], J[i + 1]
        ab = b - a
        t = np.clip(np.einsum("ij,ij->i", C - a, ab) / np.einsum("ij,ij->i", ab, ab), 0, 1)
        dev = np.linalg.norm(C - (a + t[:, None] * ab), axis=1).max()
        if dev <= tol:
            return n
    return n_max


def _magnet_by_centroid(
    P, s, knots, C, catheter: Catheter, cfg: FittingConfig
) -> np.ndarray | None:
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
    d, counts, med = _knot_distances_nb(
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


def _hull_slice_centres(P, s, knots, C, D, axis: np.ndarray, h: float) -> np.ndarray:
    """Centreline re-measured in slices across ``axis`` where that is exact for a visual hull.

    Carving from views whose directions are all perpendicular to ``axis`` (BigMag's top and
    side cameras: world x) leaves, in every plane across ``axis``, the intersection of the
    silhouettes' strips: a rectangle centred on the body's axis, however fat the phantom.
    Slices across the centreline's own tangent cut that prism obliquely and their centroids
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


def fit_links(
    cloud: Cloud | np.ndarray,
    config: FittingConfig | None = None,
    T_world_base: np.ndarray | None = None,
    catheter: Catheter | None = None,
) -> LinkFit:
    """Fit a rigid-link chain to a catheter cloud (world frame, m). Raises ValueError on bad input.

    Example::

        fit = fit_links(cloud, FittingConfig(n_links=7))
        fit.joints_world, fit.theta, fit.curvature_global_per_m, fit.tip_x_m
    """
    cfg = config or FittingConfig()
    T = _check_T(T_world_base)
    P, voxel = _points_of(cloud, cfg.min_points)
    if cfg.method == "thesis":
        length = (
            cfg.length_m if cfg.length_m is not None else (catheter.length_m if catheter else None)
        )
        if length is None:
            raise ValueError("method='thesis' needs the catheter length (FittingConfig.length_m)")
        if cfg.n_links == "auto":
            raise ValueError("method='thesis' needs a fixed number of links")
        return fit_links_thesis(P, int(cfg.n_links), length, T)

    o, R = T[:3, 3], T[:3, :3]
    zb = R[:, 2]
    # 1. Base origin from the first points (thesis .2.8, made noise-robust).
    axial = (P - o) @ zb
    if cfg.base == "known":
        a0 = 0.0
        base = o.copy()
    else:
        # only points near the insertion axis: a bend of 90 deg or more brings the tip back
        # to small insertion coordinates (the thesis' "control on the distance", §2.5.3)
        lat_all = np.linalg.norm(P - o - np.outer(axial, zb), axis=1)
        pool = lat_all <= cfg.base_search_radius_m
        if pool.sum() < cfg.min_points:
            raise ValueError(
                f"no catheter base: {int(pool.sum())} points within "
                f"{1e3 * cfg.base_search_radius_m:.1f} mm of the insertion axis"
            )
        # the base is the first stretch of the body along the axis: cut the pool where it
        # leaves the axis for good (a gap of more than 2 mm in the insertion coordinate)
        ap = np.sort(axial[pool])
        gap = np.flatnonzero(np.diff(ap) > 2e-3)
        if gap.size:
            ap = ap[: gap[0] + 1]
        a0 = _ramp_end(ap, cfg.end_margin_m, cfg.end_window_m, low=True)
        near = pool & (axial < a0 + 1e-3)
        if near.sum() < 3:
            near = axial <= np.partition(axial, min(8, axial.size - 1))[min(8, axial.size - 1)]
        lat = P[near] - o - np.outer(axial[near], zb)
        base = o + a0 * zb + lat.mean(axis=0)
    # 2. Coarse march: the thesis' structure, with an SVD line and trimming.
    # a known catheter bounds the walk: two views leave ghost volume that can continue the body
    max_len = 1.1 * catheter.length_m if catheter is not None else np.inf
    tube_r = 1.8 * catheter.body_radius_m if catheter is not None and cfg.tube_constraint else 0.0
    chain = _march_nb(
        np.ascontiguousarray(P),
        np.asarray(base, dtype=np.float64),
        np.ascontiguousarray(zb, dtype=np.float64),
        float(cfg.march_step_m),
        max(3, cfg.min_points // 2),
        float(cfg.trim_factor),
        float(max_len),
        float(tube_r),
    )
    if chain.shape[0] < 2:
        chain = np.vstack([base, base + cfg.march_step_m * zb])
    floor = max(2.0 * voxel, 2e-4)
    # straight extensions past the ends catch the end faces; kept short so that a curled tip's
    # extension cannot reach back into the body
    ext = cfg.end_margin_m + cfg.end_window_m
    samples, s_smp, tng = _densify(chain, cfg.centreline_step_m / 4, ext)
    keep = np.ones(P.shape[0], dtype=bool)
    s, d, _ = _project_nb(P, samples, s_smp, tng)
    # 3. Centreline: arc-length coordinates, local quadratic regression, trimming; twice.
    for _ in range(2):
        sk = np.sort(s[keep])
        lo = _ramp_end(sk, cfg.end_margin_m, cfg.end_window_m, low=True) - 1e-3
        hi = _ramp_end(sk, cfg.end_margin_m, cfg.end_window_m, low=False) + 1e-3
        keep &= (s >= lo - 1e-3) & (s <= hi + 1e-3)
        if hi - lo <= 4 * cfg.centreline_step_m or keep.sum() < cfg.min_points:
            raise ValueError(
                f"the cloud is only {1e3 * (hi - lo):.2f} mm long along its centreline"
            )
        knots, C, D = _local_quadratic_nb(
            s[keep], P[keep], lo, hi, cfg.centreline_step_m, cfg.bandwidth_m
        )
        samples, s_smp, tng = _samples(knots, C, D, cfg.centreline_step_m / 2, ext)
        s, d, _j = _project_nb(P, samples, s_smp, tng)
        # trim against the local median distance (a tube's points sit within ~1.4 x median)
        g = np.clip(np.searchsorted(knots, s), 0, knots.size - 1)
        counts, med = _group_upper_median_nb(g, d, knots.size)
        has = counts > 0
        med[~has] = 0.0
        if (~has).any():
            med[~has] = np.interp(knots[~has], knots[has], med[has])
        med = np.maximum.reduce([med, np.roll(med, 1), np.roll(med, -1)])  # magnet/body steps
        lim = np.maximum(cfg.trim_factor * med[g], floor)
        if catheter is not None and cfg.tube_constraint:
            # the tube-radius constraint: nothing of the body lies farther than its radius
            # (1.8 x keeps the two-view square's corners, which are symmetric), the magnet's
            # over the last stretch
            s_tip = min(
                _ramp_end(np.sort(s[keep]), cfg.end_margin_m, cfg.end_window_m, low=False),
                float(s[keep].min()) + 1.05 * catheter.length_m,
            )
            wide = s >= s_tip - catheter.magnet_length_m - 2 * cfg.bandwidth_m
            r_exp = np.where(
                wide, max(catheter.magnet_radius_m, catheter.body_radius_m), catheter.body_radius_m
            )
            lim = np.minimum(lim, np.maximum(1.8 * r_exp, floor))
        keep = d <= lim
        if keep.sum() < cfg.min_points:
            raise ValueError(f"only {int(keep.sum())} points left after outlier trimming")
    # 4. Ends from the point count per unit arc length; final centreline between them.
    s_sorted = np.sort(s[keep])
    margin, window = cfg.end_margin_m, cfg.end_window_m
    if (
        voxel <= 0 and P.shape[0] < 400
    ):  # a sparse set of centres (e.g. ultrasound): use the extremes
        margin = 0.0
    s0 = _ramp_end(s_sorted, margin, window, low=True)
    s1 = _ramp_end(s_sorted, margin, window, low=False)
    if cfg.base == "known":
        s0 = float(_project_nb(o[None], samples, s_smp, tng)[0][0])
    if s1 - s0 <= 2 * cfg.centreline_step_m:
        raise ValueError(f"the cloud is only {1e3 * (s1 - s0):.2f} mm long along its centreline")
    if catheter is not None:
        s1 = min(s1, s0 + 1.05 * catheter.length_m)
    measured_len = s1 - s0
    # The body is inextensible and its length known (the thesis' links are L/n): when the
    # cloud covers it, the tip is the centreline point one catheter length from the base.
    # The far end of a carved cloud is the wide magnet's end face with its two-view phantom,
    # whose extent moves with noise by millimetres; the length does not.
    known_len = (
        catheter is not None and cfg.use_known_length and measured_len >= 0.8 * catheter.length_m
    )
    if known_len:
        s1 = s0 + catheter.length_m
    h = cfg.bandwidth_m
    # the ends are fixed: from here on the fit is continuous in its input, and the compiled
    # local fit (equal to rounding, not to the bit) serves
    knots, C, D = _local_quadratic_compiled(s[keep], P[keep], s0, s1, cfg.centreline_step_m, h)
    # tight bends: the fourth-order smoothing bias grows as (kappa h)^4; narrow the window
    # where the shape needs it (a radius under 2.5 bandwidths), at the price of more noise
    turn = np.arccos(np.clip(np.einsum("ij,ij->i", D[:-1], D[1:]), -1, 1))
    k_max = np.percentile(turn / np.maximum(np.diff(knots), 1e-12), 90) if turn.size else 0.0
    if k_max * h > 0.4:
        h = max(0.5 * h, 0.4 / k_max)
        knots, C, D = _local_quadratic_compiled(s[keep], P[keep], s0, s1, cfg.centreline_step_m, h)
    if cfg.hull_slice_axis_world is not None:
        C = _hull_slice_centres(
            P[keep],
            s[keep],
            knots,
            C,
            D,
            np.asarray(cfg.hull_slice_axis_world, dtype=np.float64),
            h,
        )
    # 4a. Ends: a quadratic evaluated at the edge of its window has several times the variance
    # of its centre, and the end joints weigh most in a circle fit; re-estimate the lateral
    # offset of the first and last bandwidth from the mean residual of their points (the
    # shape, i.e. slope and curvature, stays that of the local fit), tapered to zero inwards.
    sk_, Pk_ = s[keep], P[keep]
    C = _end_offsets_nb(sk_, Pk_, knots, C, D, float(s0), float(s1), float(h), cfg.min_points)
    # 4b. The magnet is a rigid cylinder, wider than the body: its axis is a line fit to its
    # points and the tip is where the points end along that axis (the local fit would smear
    # the wide end face).
    Lm = catheter.magnet_length_m if catheter is not None else cfg.magnet_length_m
    joined = None
    if (
        cfg.magnet_fit == "centroid"
        and catheter is not None
        and Lm > 2 * cfg.centreline_step_m
        and catheter.magnet_radius_m > 1.5 * catheter.body_radius_m
    ):
        joined = _magnet_by_centroid(P[keep], s[keep], knots, C, catheter, cfg)
    if joined is not None:
        C = joined
    elif Lm > 2 * cfg.centreline_step_m and s1 - s0 > 2 * Lm:
        m0 = s1 - Lm
        inm = keep & (s >= m0 + 0.15 * Lm) & (s <= s1 + cfg.end_margin_m)
        if inm.sum() >= cfg.min_points:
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
            if known_len:  # the magnet starts one body length from the base
                base_m = np.array([np.interp(m0, knots, C[:, a]) for a in range(3)])
                tip = base_m + Lm * v_m
            else:
                t = np.sort((P[inm] - c_m) @ v_m)
                t_end = _ramp_end(
                    t, min(cfg.end_margin_m, 0.2 * Lm), min(cfg.end_window_m, 0.4 * Lm), low=False
                )
                tip = c_m + t_end * v_m
                base_m = tip - Lm * v_m
            # the body's centreline up to the magnet's proximal end, then the magnet's axis
            body = knots < m0 - 0.5 * cfg.centreline_step_m
            n_m = max(2, int(np.ceil(Lm / cfg.centreline_step_m)) + 1)
            C = np.vstack([C[body], base_m + np.outer(np.linspace(0.0, Lm, n_m), v_m)])
    if cfg.base == "known":
        C[0] = o
    return linkfit_from_centreline(C, cfg, T, bandwidth_m=h)


def linkfit_from_centreline(
    centerline_world: np.ndarray,
    config: FittingConfig | None = None,
    T_world_base: np.ndarray | None = None,
    *,
    bandwidth_m: float | None = None,
) -> LinkFit:
    """The rigid-link chain of a centreline (K, 3) world m, base first: joints at equal arc
    length (``config.n_links`` or automatic), the chain's residual, curvature breaks.

    ``bandwidth_m``: the smoothing half-width the centreline was made with (sets the shortest
    piece of constant curvature the break detector accepts); default ``config.bandwidth_m``.
    Raises ValueError on a centreline that is not finite or has repeated points.
    """
    cfg = config or FittingConfig()
    T = _check_T(T_world_base)
    C = np.asarray(centerline_world, dtype=np.float64)
    if C.ndim != 2 or C.shape[1] != 3 or C.shape[0] < 4 or not np.all(np.isfinite(C)):
        raise ValueError(f"centerline_world must be finite with shape (K >= 4, 3); got {C.shape}")
    h = cfg.bandwidth_m if bandwidth_m is None else float(bandwidth_m)
    step = np.linalg.norm(np.diff(C, axis=0), axis=1)
    if np.any(step <= 1e-12):  # a spline needs increasing arc length
        C = np.vstack([C[:1], C[1:][step > 1e-12]])
        if C.shape[0] < 4:
            raise ValueError("centerline_world: fewer than 4 distinct points")
    u = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C, axis=0), axis=1))])
    spline = CubicSpline(u, C, axis=0)
    S = float(u[-1])
    # 5. Joints at equal arc length on the centreline.
    n = (
        _n_links_auto(spline, S, cfg.auto_tolerance_m, cfg.n_links_max)
        if cfg.n_links == "auto"
        else int(cfg.n_links)
    )
    J = spline(np.linspace(0.0, S, n + 1))
    # model error of the chain: centreline samples against their link
    i = np.minimum((u / S * n).astype(int), n - 1)
    a, b = J[i], J[i + 1]
    ab = b - a
    tt = np.clip(np.einsum("ij,ij->i", C - a, ab) / np.einsum("ij,ij->i", ab, ab), 0, 1)
    resid = float(np.sqrt(np.mean(np.sum((C - (a + tt[:, None] * ab)) ** 2, axis=1))))
    brk, kseg = (np.zeros(0), np.zeros(0))
    if cfg.detect_breaks:
        brk, kseg = curvature_segments(
            C, cfg.break_tol_rad, cfg.break_max, min_len_m=4 * h / 3, margin_m=h
        )
    return linkfit_from_joints(
        J,
        T,
        centerline_world=C,
        break_s_m=brk,
        segment_curvature_per_m=kseg,
        residual_rms_m=resid,
    )


def fit_links_thesis(
    points_world: np.ndarray, n_links: int, length_m: float, T_world_base: np.ndarray | None = None
) -> LinkFit:
    """The published algorithm (appendices .2.8, .2.4, .2.1), in metres, for comparison.

    First origin: mean of the points within 1 mm of the lowest insertion coordinate. Then
    ``n_links`` times: the unused points closer than L/n to the joint, the distance-weighted
    line through the joint m = sum(t (p - Q)) / sum(t^2), the next joint L/n along it.
    """
    T = _check_T(T_world_base)
    P = np.asarray(points_world, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or P.shape[0] < 3:
        raise ValueError(f"points_world must have shape (N >= 3, 3), got {P.shape}")
    zb = T[:3, 2]
    axial = (P - T[:3, 3]) @ zb
    Q = P[axial < axial.min() + 1e-3].mean(axis=0)
    seg = length_m / n_links
    joints = [Q]
    alive = np.ones(P.shape[0], dtype=bool)
    for _ in range(n_links):
        t = np.linalg.norm(P - Q, axis=1)
        sel = alive & (t < seg)
        if not sel.any():
            break
        m = (t[sel, None] * (P[sel] - Q)).sum(axis=0) / np.sum(t[sel] ** 2)
        Q = Q + seg * m / np.linalg.norm(m)
        alive &= ~sel
        joints.append(Q)
    if len(joints) < 2:
        raise ValueError("thesis fit: no points within one link length of the first origin")
    return linkfit_from_joints(np.array(joints), T)


# --------------------------------------------------------------------------- moving average


def moving_average(x: np.ndarray, window: int, mode: str = "centred") -> np.ndarray:
    """Moving average along axis 0 (thesis eq. 2.3), ends with shrunk windows.

    ``causal``: y(n) = mean of x(n-M+1..n) (real time). ``centred``: MATLAB ``movmean``: M/2
    samples before and M/2-1 after for even M, (M-1)/2 on each side for odd M.
    """
    X = np.asarray(x, dtype=np.float64)
    if window < 1:
        raise ValueError(f"moving-average window must be >= 1, got {window}")
    F = X.shape[0]
    if mode == "causal":
        before, after = window - 1, 0
    elif mode == "centred":
        before, after = window // 2, (window - 1) // 2
    else:
        raise ValueError(f"moving-average mode must be 'causal' or 'centred', got {mode!r}")
    c = np.concatenate([np.zeros((1, *X.shape[1:])), np.cumsum(X, axis=0)])
    i = np.arange(F)
    lo, hi = np.maximum(i - before, 0), np.minimum(i + after, F - 1) + 1
    shape = (F,) + (1,) * (X.ndim - 1)
    return (c[hi] - c[lo]) / (hi - lo).reshape(shape)


class JointMovingAverage:
    """Moving average of the joints of successive fits (thesis §2.6.2 and §3.2.3).

    ``update(fit)`` is the causal filter for real time (mean of the last ``window`` fits);
    ``filter(fits)`` filters a whole sequence offline (``mode="centred"`` is MATLAB's movmean).
    Derived quantities (theta, curvature, x, d, alpha) are recomputed from the averaged joints.
    A change in the number of joints restarts the window; ``None`` (a dropped frame) is skipped.
    """

    def __init__(self, window: int, mode: str = "causal", T_world_base: np.ndarray | None = None):
        if window < 1:
            raise ValueError(f"moving-average window must be >= 1, got {window}")
        if mode not in ("causal", "centred"):
            raise ValueError(f"moving-average mode must be 'causal' or 'centred', got {mode!r}")
        self.window, self.mode, self.T = window, mode, _check_T(T_world_base)
        self._hist: deque[np.ndarray] = deque(maxlen=window)

    def reset(self) -> None:
        self._hist.clear()

    def _rebuild(self, fit: LinkFit, J: np.ndarray) -> LinkFit:
        return linkfit_from_joints(
            J,
            self.T,
            centerline_world=fit.centerline_world,
            break_s_m=fit.break_s_m,
            segment_curvature_per_m=fit.segment_curvature_per_m,
            residual_rms_m=fit.residual_rms_m,
        )

    def update(self, fit: LinkFit) -> LinkFit:
        J = np.asarray(fit.joints_world)
        if self._hist and self._hist[-1].shape != J.shape:
            self._hist.clear()
        self._hist.append(J)
        if len(self._hist) == 1:
            return fit
        return self._rebuild(fit, np.mean(np.stack(self._hist), axis=0))

    def filter(self, fits: Sequence[LinkFit | None]) -> list[LinkFit | None]:
        if self.mode == "causal":
            self.reset()
            return [None if f is None else self.update(f) for f in fits]
        out: list[LinkFit | None] = list(fits)
        idx = [i for i, f in enumerate(fits) if f is not None]
        # runs of equal joint count are filtered independently
        runs: list[list[int]] = []
        for i in idx:
            if runs and fits[runs[-1][-1]].joints_world.shape == fits[i].joints_world.shape:
                runs[-1].append(i)
            else:
                runs.append([i])
        for run in runs:
            Js = np.stack([fits[i].joints_world for i in run])
            Ja = moving_average(Js, self.window, "centred")
            for k, i in enumerate(run):
                out[i] = self._rebuild(fits[i], Ja[k])
        return out


# --------------------------------------------------------------------------- the march, compiled
# The march is ~25 short steps; in NumPy each costs ~0.2 ms of per-call overhead on a few
# hundred points. Compiled, the step balls are brute-force distance passes over the cloud
# (a few thousand points: cheaper than a KD-tree query from Python) and the 3x3 line fits are
# the same eigh of the scatter matrix as :func:`_line_fit`.


@njit(cache=True)
def _nb_direction(P, idx, Q, u):
    k = idx.size
    c = np.zeros(3)
    for i in range(k):
        for a in range(3):
            c[a] += P[idx[i], a]
    c /= k
    S = np.zeros((3, 3))
    for i in range(k):
        for a in range(3):
            ya = P[idx[i], a] - c[a]
            for b in range(3):
                S[a, b] += ya * (P[idx[i], b] - c[b])
    w, V = np.linalg.eigh(S)
    v = V[:, 2].copy()
    elong = np.sqrt(max(w[2], 0.0) / max(w[1], 1e-300))
    if v @ u < 0:
        v = -v
    if elong < 1.5 or v @ u < 0.7:
        wv = c - Q
        nw = np.sqrt(wv @ wv)
        v = wv / nw if nw > 0 else u.copy()
    return c, v


@njit(cache=True)
def _nb_perp(P, idx, c, v):
    out = np.empty(idx.size)
    for i in range(idx.size):
        r0, r1, r2 = P[idx[i], 0] - c[0], P[idx[i], 1] - c[1], P[idx[i], 2] - c[2]
        a = r0 * v[0] + r1 * v[1] + r2 * v[2]
        out[i] = np.sqrt(max(r0 * r0 + r1 * r1 + r2 * r2 - a * a, 0.0))
    return out


@njit(cache=True)
def _march_nb(P, start, u0, step, min_pts, trim, max_len, tube_r_m):
    n = P.shape[0]
    used = np.zeros(n, dtype=np.bool_)
    chain = [start.copy()]
    Q = start.copy()
    u = u0.copy()
    counts = []
    step2 = step * step
    for _ in range(10_000):
        m = 0
        sel = np.empty(n, dtype=np.int64)
        q0, q1, q2 = Q[0], Q[1], Q[2]
        for i in range(n):  # scalar arithmetic: no temporary arrays per point
            if not used[i]:
                r0, r1, r2 = P[i, 0] - q0, P[i, 1] - q1, P[i, 2] - q2
                if r0 * r0 + r1 * r1 + r2 * r2 <= step2:
                    sel[m] = i
                    m += 1
        sel = sel[:m]
        if m < min_pts:
            break
        if len(counts) >= 2 and m < 0.2 * np.median(np.array(counts, dtype=np.float64)):
            break
        counts.append(m)
        c, v = _nb_direction(P, sel, Q, u)
        dist = _nb_perp(P, sel, c, v)
        ok = dist <= max(trim * np.median(dist), 1e-9)
        fitted = np.ones(m, dtype=np.bool_)
        nok = ok.sum()
        if nok >= min_pts and nok < m:
            c, v = _nb_direction(P, sel[ok], Q, u)
            fitted = ok
        if tube_r_m > 0:  # known body radius: ghost volume beside the body does not steer
            for _ in range(2):
                ok = _nb_perp(P, sel, Q, v) <= tube_r_m
                if ok.sum() < min_pts:
                    break
                if np.all(ok == fitted):  # the same subset gives the same line
                    break
                c, v = _nb_direction(P, sel[ok], Q, u)
                fitted = ok
        used[sel] = True
        if (c - Q) @ u <= 0.15 * step:  # only rim points left behind the joint: the end
            break
        Qn = c + ((Q + step * v - c) @ v) * v
        # a section wider than the step (the magnet) leaves a rim outside the sphere: points
        # behind the new joint's plane and near the line are used as well
        lim3 = 9.0 * step2
        lim2 = 4.0 * step2
        q0, q1, q2 = Qn[0], Qn[1], Qn[2]
        v0, v1, v2 = v[0], v[1], v[2]
        for i in range(n):
            r0, r1, r2 = P[i, 0] - q0, P[i, 1] - q1, P[i, 2] - q2
            rr = r0 * r0 + r1 * r1 + r2 * r2
            if rr <= lim3:
                a = r0 * v0 + r1 * v1 + r2 * v2
                if a < 0 and rr - a * a < lim2:
                    used[i] = True
        chain.append(Qn)
        Q, u = Qn, v
        if (len(chain) - 1) * step > max_len:  # longer than the catheter: phantom beyond the tip
            break
    out = np.empty((len(chain), 3))
    for i in range(len(chain)):
        out[i] = chain[i]
    return out


@njit(cache=True)
def _nb_circle_gauss_newton(x, y, cx, cy, r):
    """Geometric circle fit in the plane from a start (cx, cy, r): Gauss-Newton on the normal
    equations of the residuals rho_i - r, Jacobian rows -(ux_i, uy_i, 1) (compiled: a fit
    costs ~7 small iterations, each a few NumPy calls otherwise)."""
    for _ in range(10):
        G = np.zeros((3, 3))
        g = np.zeros(3)
        for i in range(x.size):
            ux, uy = x[i] - cx, y[i] - cy
            rho = np.sqrt(ux * ux + uy * uy)
            if rho <= 0:
                rho = 1e-300
            ux /= rho
            uy /= rho
            res = rho - r
            G[0, 0] += ux * ux
            G[0, 1] += ux * uy
            G[0, 2] += ux
            G[1, 1] += uy * uy
            G[1, 2] += uy
            G[2, 2] += 1.0
            g[0] += ux * res
            g[1] += uy * res
            g[2] += res
        G[1, 0], G[2, 0], G[2, 1] = G[0, 1], G[0, 2], G[1, 2]
        det = np.linalg.det(G)
        if not np.isfinite(det) or det == 0.0:  # singular normal equations: keep the start
            break
        step = np.linalg.solve(G, g)
        cx, cy, r = cx + step[0], cy + step[1], r + step[2]
        # Gauss-Newton converges linearly on noisy points: stop at a relative step of 1e-9
        # (1e-11 m on a 10 mm radius), far below any error this module reports
        if np.abs(step).max() < 1e-9 * max(abs(r), 1e-300):
            break
    return cx, cy, r


@njit(cache=True)
def _nearest_sample_nb(P, samples):
    """Index of the nearest sample of every point (a KD-tree query), by a search pruned with
    bounds on runs of samples.

    The samples are cut into runs of 8 and those into groups of 8 runs, each run and group
    with a centre and a radius; no sample of a run (group) is nearer to a point than
    |p - centre| - radius, so a run (group) whose bound exceeds the best distance so far is
    skipped whole. The search starts from the previous point's nearest sample (carved points
    come in grid order), so most groups fall at the bound test. The nearest sample is the
    exact one (ties: the lowest index), as a KD-tree's, without its build and query (~1 ms for
    4k points).
    """
    n, m = P.shape[0], samples.shape[0]
    B = 8
    nb = (m + B - 1) // B
    ng = (nb + B - 1) // B
    cen, rad = _run_bounds(samples, B)
    gcen, grad = _run_bounds(samples, B * B)
    j_out = np.empty(n, dtype=np.int64)
    bj = 0
    for i in range(n):
        p0, p1, p2 = P[i, 0], P[i, 1], P[i, 2]
        r0, r1, r2 = p0 - samples[bj, 0], p1 - samples[bj, 1], p2 - samples[bj, 2]
        best2 = r0 * r0 + r1 * r1 + r2 * r2
        best = np.sqrt(best2) * (1.0 + 1e-12)
        for g in range(ng):
            c0, c1, c2 = p0 - gcen[g, 0], p1 - gcen[g, 1], p2 - gcen[g, 2]
            lim = best + grad[g]
            if c0 * c0 + c1 * c1 + c2 * c2 > lim * lim:
                continue
            for b in range(g * B, min(nb, g * B + B)):
                c0, c1, c2 = p0 - cen[b, 0], p1 - cen[b, 1], p2 - cen[b, 2]
                lim = best + rad[b]
                if c0 * c0 + c1 * c1 + c2 * c2 > lim * lim:
                    continue
                for k in range(b * B, min(m, b * B + B)):
                    r0, r1, r2 = p0 - samples[k, 0], p1 - samples[k, 1], p2 - samples[k, 2]
                    d2 = r0 * r0 + r1 * r1 + r2 * r2
                    if d2 < best2 or (d2 == best2 and k < bj):  # ties: the lowest index
                        best2, bj = d2, k
                        best = np.sqrt(best2) * (1.0 + 1e-12)
        j_out[i] = bj
    return j_out


@njit(cache=True)
def _run_bounds(X, B):
    """Centres and radii of the runs X[b B : (b + 1) B]; the radii padded far above sqrt's
    rounding, so that a run skipped by its bound is strictly farther than the best."""
    m = X.shape[0]
    nb = (m + B - 1) // B
    cen = np.zeros((nb, 3))
    rad = np.zeros(nb)
    for b in range(nb):
        k0, k1 = b * B, min(m, b * B + B)
        for k in range(k0, k1):
            for a in range(3):
                cen[b, a] += X[k, a]
        for a in range(3):
            cen[b, a] /= k1 - k0
        r2 = 0.0
        for k in range(k0, k1):
            e0, e1, e2 = X[k, 0] - cen[b, 0], X[k, 1] - cen[b, 1], X[k, 2] - cen[b, 2]
            r2 = max(r2, e0 * e0 + e1 * e1 + e2 * e2)
        rad[b] = np.sqrt(r2) * (1.0 + 1e-9) + 1e-15
    return cen, rad


@njit(cache=True)
def _lq_bins_nb(s, P, lo, db, W, last):
    """:func:`_lq_bins` in one pass: the same products, summed in the same (point) order as
    np.bincount, so the sums are identical."""
    nb = last + 2 * W + 1
    S = np.zeros((nb, 5))
    T = np.zeros((nb, 3, 3))
    for i in range(s.size):
        ib = np.int64(np.rint((s[i] - lo) / db))
        if ib < -W or ib > last + W:
            continue
        e = s[i] - (lo + ib * db)
        b = ib + W
        e2 = e * e
        e3 = e2 * e
        S[b, 0] += 1.0
        S[b, 1] += e
        S[b, 2] += e2
        S[b, 3] += e3
        S[b, 4] += e2 * e2
        for a in range(3):
            x = P[i, a]
            T[b, 0, a] += x * 1.0
            T[b, 1, a] += x * e
            T[b, 2, a] += x * e2
    return S, T


def _group_upper_median(g: np.ndarray, d: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per group k < n of the values d: their count and the value of rank count // 2 (the upper
    median), NaN for an empty group. NumPy reference (a lexsort) of :func:`_group_upper_median_nb`."""
    order = np.lexsort((d, g))
    counts = np.bincount(g, minlength=n)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    med = np.full(n, np.nan)
    has = counts > 0
    med[has] = d[order[starts[has] + counts[has] // 2]]
    return counts, med


@njit(cache=True)
def _group_upper_median_nb(g, d, n):
    """:func:`_group_upper_median` by a counting sort into groups and a sort of each group:
    the same values (a rank's value does not depend on how ties are ordered)."""
    counts = np.zeros(n, dtype=np.int64)
    for i in range(g.size):
        counts[g[i]] += 1
    starts = np.zeros(n + 1, dtype=np.int64)
    for k in range(n):
        starts[k + 1] = starts[k] + counts[k]
    fill = starts[:-1].copy()
    v = np.empty(g.size)
    for i in range(g.size):
        v[fill[g[i]]] = d[i]
        fill[g[i]] += 1
    med = np.full(n, np.nan)
    for k in range(n):
        if counts[k] > 0:
            part = np.sort(v[starts[k] : starts[k + 1]])
            med[k] = part[counts[k] // 2]
    return counts, med


@njit(cache=True)
def _lq_windows_nb(s, P, lo, db, W, h, nk, sub):
    """The windows of :func:`_local_quadratic`: the bins (:func:`_lq_bins_nb`), then per knot
    the tricube-weighted moments of u = (s - knot) / h (the bin-offset expansion as there),
    the conditioning test and the solve of the 3x3 normal equations. Returns beta
    (nk, power, axis), NaN where a window is not solvable, and ok (nk,)."""
    last = (nk - 1) * sub
    no = 2 * W + 1
    binom = np.array(
        [[1, 0, 0, 0, 0], [1, 1, 0, 0, 0], [1, 2, 1, 0, 0], [1, 3, 3, 1, 0], [1, 4, 6, 4, 1]]
    )
    Aw = np.zeros((no, 5, 5))
    wmax = 0.0
    for k in range(no):
        d = (k - W) * db
        w = max(1.0 - abs(d / h) ** 3, 0.0) ** 3
        wmax = max(wmax, w)
        for p in range(5):
            for i in range(p + 1):
                Aw[k, p, i] = binom[p, i] * d ** (p - i) / h**p * w
    S, T = _lq_bins_nb(s, P, lo, db, W, last)
    beta = np.full((nk, 3, 3), np.nan)
    ok = np.zeros(nk, dtype=np.bool_)
    G = np.empty((3, 3))
    rhs = np.empty((3, 3))
    mu = np.empty(5)
    for kn in range(nk):
        mu[:] = 0.0
        rhs[:] = 0.0
        for k in range(no):
            b = kn * sub + k  # bin W + kn sub + (k - W)
            for p in range(5):
                for i in range(p + 1):
                    mu[p] += S[b, i] * Aw[k, p, i]
            for p in range(3):
                for i in range(p + 1):
                    c = Aw[k, p, i]
                    for x in range(3):
                        rhs[p, x] += T[b, i, x] * c
        # a window needs a few points spread on both sides for a quadratic
        if not (mu[0] >= 4.0 * wmax * 0.5 and mu[2] >= 0.02 * max(mu[0], 1e-300)):
            continue
        for r in range(3):
            for q in range(3):
                G[r, q] = mu[r + q]
        ev = np.abs(np.linalg.eigvalsh(G))  # condition of the symmetric normal matrix
        if not (ev.min() > 0 and ev.max() < 1e8 * ev.min()):
            continue
        ok[kn] = True
        beta[kn] = np.linalg.solve(G, rhs)
    return beta, ok


@njit(cache=True)
def _circle_radius_nb(P):
    """:func:`fit_circle`'s radius: plane by SVD (collinear points: inf), the algebraic fit
    in it, Gauss-Newton on the geometric distances (:func:`_nb_circle_gauss_newton`)."""
    k = P.shape[0]
    m = np.zeros(3)
    for i in range(k):
        m += P[i]
    m /= k
    Q = P - m
    _, sv, Vt = np.linalg.svd(Q, full_matrices=False)
    if sv[1] <= 1e-12 * max(sv[0], 1e-300):
        return np.inf
    x = Q @ Vt[0].copy()  # rows of a Fortran-ordered result: contiguous for the products
    y = Q @ Vt[1].copy()
    z = x * x + y * y
    A = np.array(
        [
            [x @ x, x @ y, x.sum()],
            [x @ y, y @ y, y.sum()],
            [x.sum(), y.sum(), float(k)],
        ]
    )
    rhs = np.array([x @ z, y @ z, z.sum()])
    det = np.linalg.det(A)
    if det == 0.0 or not np.isfinite(det):
        return -1.0  # singular: fit_circle's least-squares branch, from Python
    sol = np.linalg.solve(A, rhs)
    cx, cy = sol[0] / 2, sol[1] / 2
    r = np.sqrt(max(sol[2] + cx * cx + cy * cy, 0.0))
    cx, cy, r = _nb_circle_gauss_newton(x, y, cx, cy, r)
    return abs(r)


@njit(cache=True)
def _dp_passes_nb(x, y, m_max, min_len):
    """The passes of :func:`_piecewise_linear_all_ref`: the SSE of every piece i..j-1 from
    cumulative sums, then m_max passes of cost[j] = min_i cost[i] + sse[i, j] (the first
    minimum, as np.argmin, NaN first). Returns the argmin of each pass (m_max, n + 1) and
    each pass's cost at n."""
    n = x.size
    S = np.zeros((6, n + 1))
    for k in range(n):  # sequential running sums, as np.cumsum
        S[0, k + 1] = S[0, k] + 1.0
        S[1, k + 1] = S[1, k] + x[k]
        S[2, k + 1] = S[2, k] + y[k]
        S[3, k + 1] = S[3, k] + x[k] * x[k]
        S[4, k + 1] = S[4, k] + x[k] * y[k]
        S[5, k + 1] = S[5, k] + y[k] * y[k]
    sse = np.full((n + 1, n + 1), np.inf)
    for i in range(n + 1):
        for j in range(i + 1, n + 1):
            if j - i < min_len:
                continue
            c = S[0, j] - S[0, i]
            sx, sy = S[1, j] - S[1, i], S[2, j] - S[2, i]
            sxx, sxy, syy = S[3, j] - S[3, i], S[4, j] - S[4, i], S[5, j] - S[5, i]
            vx = sxx - sx * sx / c
            cxy = sxy - sx * sy / c
            v = syy - sy * sy / c - (cxy * cxy / vx if vx > 1e-300 else 0.0)
            sse[i, j] = 0.0 if v < 0.0 else v  # np.maximum(v, 0): NaN stays NaN
    cost = np.full(n + 1, np.inf)
    cost[0] = 0.0
    args = np.zeros((m_max, n + 1), dtype=np.int64)
    cost_n = np.empty(m_max)
    new = np.empty(n + 1)
    for k in range(m_max):
        # rows of sse in order (contiguous): new[j] is the first minimum over i so far
        for j in range(n + 1):
            new[j] = cost[0] + sse[0, j]
            args[k, j] = 0
        for i in range(1, n + 1):
            ci = cost[i]
            for j in range(n + 1):
                t = ci + sse[i, j]
                b = new[j]
                if t < b or (t != t and b == b):  # NaN is np.argmin's minimum (the first)
                    new[j] = t
                    args[k, j] = i
        cost[:] = new
        cost_n[k] = cost[n]
    return args, cost_n


@njit(cache=True)
def _lq_gather_nb(S, W, sub, nk):
    """S[idx].reshape(nk, -1) for idx = W + k sub + o (o = -W..W)."""
    no = 2 * W + 1
    Sw = np.empty((nk, no * 5))
    for k in range(nk):
        for o in range(no):
            for i in range(5):
                Sw[k, o * 5 + i] = S[k * sub + o, i]
    return Sw


@njit(cache=True)
def _lq_curve_nb(knots, beta, ok, step, h):
    """:func:`_local_quadratic_curve` compiled (``ok`` has a window)."""
    nk = knots.size
    good = np.flatnonzero(ok)
    kw = int(np.ceil(h / step - 1e-9))
    if nk - 1 - kw >= kw:
        lo_k, hi_k = kw, nk - 1 - kw
    else:
        lo_k, hi_k = nk // 2, nk // 2
    C = np.empty((nk, 3))
    D = np.empty((nk, 3))
    u = np.empty(nk)
    for k in range(nk):
        kc = min(max(k, lo_k), hi_k)
        # the nearest knot with a solvable window (on a tie the one after it)
        pos = min(np.searchsorted(good, kc), good.size - 1)
        nxt, prev = good[pos], good[max(pos - 1, 0)]
        kc = nxt if abs(nxt - kc) <= abs(prev - kc) else prev
        u[k] = (knots[k] - knots[kc]) / h
        for a in range(3):
            C[k, a] = beta[kc, 0, a] + u[k] * beta[kc, 1, a] + (u[k] * u[k]) * beta[kc, 2, a]
            D[k, a] = beta[kc, 1, a] + 2.0 * u[k] * beta[kc, 2, a]
    # farther than one bandwidth from its window's knot: interpolate instead
    far = np.abs(u) > max(1.0, kw * step / h) + 1e-9
    near = ~far
    if far.any() and near.sum() >= 2:
        kn = knots[near]
        for a in range(3):
            C[far, a] = np.interp(knots[far], kn, C[near, a])
            D[far, a] = np.interp(knots[far], kn, D[near, a])
    for k in range(nk):
        nd = max(np.sqrt(D[k, 0] ** 2 + D[k, 1] ** 2 + D[k, 2] ** 2), 1e-300)
        for a in range(3):
            D[k, a] /= nd
    return C, D


def _end_offsets(sk, Pk, knots, C, D, s0, s1, h, min_points):
    """Step 4a of :func:`fit_links`: each end's first bandwidth moved by the mean lateral
    residual of its points, tapered to zero inwards. NumPy reference of
    :func:`_end_offsets_nb`."""
    for end, sgn in ((s0, 1.0), (s1, -1.0)):
        near = (sgn * (sk - end) >= 0) & (sgn * (sk - end) <= h)
        if near.sum() < min_points:
            continue
        Ci = np.column_stack([np.interp(sk[near], knots, C[:, a]) for a in range(3)])
        Ti = np.column_stack([np.interp(sk[near], knots, D[:, a]) for a in range(3)])
        r = Pk[near] - Ci
        r -= np.einsum("ij,ij->i", r, Ti)[:, None] * Ti
        off = r.mean(axis=0)
        taper = np.clip(1.0 - sgn * (knots - end) / h, 0.0, 1.0)
        C = C + taper[:, None] * off
    return C


@njit(cache=True)
def _end_offsets_nb(sk, Pk, knots, C, D, s0, s1, h, min_points):
    """:func:`_end_offsets` compiled (the same selection; sums in another order)."""
    C = C.copy()
    for end, sgn in ((s0, 1.0), (s1, -1.0)):
        near = (sgn * (sk - end) >= 0) & (sgn * (sk - end) <= h)
        m = near.sum()
        if m < min_points:
            continue
        sn = sk[near]
        Pn = Pk[near]
        off = np.zeros(3)
        Ci = np.empty((m, 3))
        Ti = np.empty((m, 3))
        for a in range(3):
            Ci[:, a] = np.interp(sn, knots, C[:, a])
            Ti[:, a] = np.interp(sn, knots, D[:, a])
        for i in range(m):
            r0, r1, r2 = Pn[i, 0] - Ci[i, 0], Pn[i, 1] - Ci[i, 1], Pn[i, 2] - Ci[i, 2]
            a = r0 * Ti[i, 0] + r1 * Ti[i, 1] + r2 * Ti[i, 2]
            off[0] += r0 - a * Ti[i, 0]
            off[1] += r1 - a * Ti[i, 1]
            off[2] += r2 - a * Ti[i, 2]
        off /= m
        for k in range(knots.size):
            taper = min(max(1.0 - sgn * (knots[k] - end) / h, 0.0), 1.0)
            for a in range(3):
                C[k, a] = C[k, a] + taper * off[a]
    return C


@njit(cache=True)
def _knot_distances_nb(P, s, knots, C):
    """Distances of the points to the centreline C at their arc length s (interpolated
    between knots) and, per knot (the points with s up to it), their count and upper median
    (:func:`_group_upper_median_nb`)."""
    n = s.size
    Ck = np.empty((n, 3))
    for a in range(3):
        Ck[:, a] = np.interp(s, knots, C[:, a])
    d = np.empty(n)
    for i in range(n):
        e0, e1, e2 = P[i, 0] - Ck[i, 0], P[i, 1] - Ck[i, 1], P[i, 2] - Ck[i, 2]
        d[i] = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    g = np.minimum(np.searchsorted(knots, s), knots.size - 1)
    counts, med = _group_upper_median_nb(g, d, knots.size)
    return d, counts, med
