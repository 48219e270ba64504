"""Uncertainty of the silhouette refinements and how to check it (issue 13, item 5).

* :func:`nees` and :func:`coverage`: the normalised estimation error squared
  ``e^T C^-1 e`` of an error ``e`` (3,) against its covariance ``C`` (3, 3) and, over frames, the
  share whose error lies in the ``probability`` ellipsoid (NEES <= chi2_3 quantile) with the mean
  NEES (3 for an honest covariance). ``cathtrack validate imaging`` reports both per condition.
* :func:`binomial_interval`: the exact (Clopper-Pearson) interval of a coverage over F frames.
* :func:`correlation_time`: residuals of neighbouring outline points are not independent (a
  pixel's noise, or the staircase of a digitised edge, moves the edge over several crack points),
  so ``n`` points carry the information of ``n / tau`` independent ones, with ``tau = 1 + 2
  sum_k rho_k`` the integrated autocorrelation of the residuals along the outline (the variance
  of a mean of correlated samples; the sum is truncated at the first lag whose correlation falls
  below ``rho_min``, the "initial positive sequence").
* :func:`local_scatter`: the outline's noise in this frame, as the residuals' scatter about their
  own running mean along the outline (the smooth part is misfit, not noise).
* :func:`misfit_information` and :func:`offset_covariance`: the two errors of an outline that
  its noise does not describe (issue 13, item 5), both measured in the frame. A *systematic
  misfit* (a shadow pulling a stretch of the edge, a background snapshot's frozen noise): an
  error correlated along the outline over the noise window (triangular autocorrelation), its
  variance from the residuals' lag products beyond the noise's own correlation, with the part
  the fitted pose absorbs accounted for (method of moments); it enters the pose by the
  sandwich ``H^-1 (sum_c w_c^2 J_c^T Gamma_c J_c) H^-1``, the covariance of a least-squares
  fit whose errors are correlated (as in heteroscedasticity-and-autocorrelation-consistent
  covariances, Newey & West 1987). A *common offset* of each view's outline (a threshold that
  meets a blurred, widened or low-contrast edge off its middle moves every edge point of the
  view alike, outward or inward: motion blur, a snapshot background's higher threshold): its
  least-squares estimate beside the pose and, as the variance of the unknown offset, its
  square less its own estimation variance (the positive part: unbiased for the offset's
  square where it is resolved, about zero for a clean outline), propagated by the fit's
  sensitivity to it (a nuisance parameter left out of the fit). Neither changes the fit;
  they add to its covariance.
* :func:`length_covariance`: the error along the magnet's axis that the outline cannot see (a
  cap pulled along its axis, e.g. by a shadow, looks like a moved tip) but the catheter's
  known length does: the body is joined to the magnet and does not stretch, so its fitted
  length from the known base measures the tip's along-axis error; its square less the
  variance the covariance already gives it and the body's own (the positive part) is added
  along the axis, and along every axis where a stretch of the body is missing.
* :class:`Nuisance` and :class:`NuisancePool`: those three terms are each the positive part
  of one frame's unbiased estimate of a variance, ``(x)_+``, which is biased where the effect
  is absent (``E[(x)_+] = 2 phi(1) s = 0.48 s`` for ``x = s (Z^2 - 1)``): on clean frames
  they added about the noise's own variance again (mean NEES 1.3-1.6 on ``cathtrack validate
  imaging``). The effects they model persist from frame to frame (a shadow, a snapshot
  background, a blur), so a run pools each one's raw estimate over the frames in frame order
  (a running mean; its positive part; a frame's own estimate where it is significant), which
  cuts that bias by a third where nothing is there (0.48 s -> 0.32 s, Monte Carlo) and keeps
  the small real effects one frame cannot tell from noise (pipeline/vision.py
  ``pooled_tip_covariance``).
* :func:`calibration_covariance` and :func:`pixel_calibration_jacobian`: the rig file's
  optional 1-sigma calibration uncertainties of a camera (``Camera.sigma_*``) as a covariance of
  the ten parameters ``[dfx, dfy, dcx, dcy (px), w (3, rad), dt (3, m)]`` (camera frame:
  ``X' = R(w) X + dt``) and the pixel's derivative with respect to them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

from calibration import Camera

CHI2_3_95 = 7.814727903251178  # 95 % quantile of chi-square with 3 degrees of freedom
# the sd of chi2_1 - 1: a normalised variance estimate (a^2 / v - 1) where there is no effect
CHI2_1_NULL_SD = math.sqrt(2.0)


def chi2_3_quantile(probability: float) -> float:
    """The ``probability`` quantile of chi-square with 3 degrees of freedom."""
    from scipy.stats import chi2

    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability}")
    return float(chi2.ppf(probability, 3))


def binomial_interval(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Clopper-Pearson interval (exact, two-sided ``level``) of a proportion seen ``k`` times
    in ``n`` trials (Clopper & Pearson 1934): the quantiles of Beta(k, n - k + 1) and Beta(k + 1,
    n - k). Frames of one smooth sequence are not independent, so for a coverage it is the
    least the sampling error can be."""
    from scipy.stats import beta

    k, n = int(k), int(n)
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"binomial_interval: need 0 <= k <= n and n >= 1, got k={k}, n={n}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    a = 1.0 - level
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def nees(error: np.ndarray, cov: np.ndarray) -> float:
    """``e^T C^-1 e`` of an error (3,) against its covariance (3, 3) (same units squared)."""
    e = np.asarray(error, dtype=np.float64).reshape(3)
    C = np.asarray(cov, dtype=np.float64).reshape(3, 3)
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(C))):
        raise ValueError("nees: the error and the covariance must be finite")
    try:
        L = np.linalg.cholesky(0.5 * (C + C.T))
    except np.linalg.LinAlgError:
        raise ValueError("nees: the covariance is not positive definite") from None
    z = np.linalg.solve(L, e)
    return float(z @ z)


def coverage(
    errors: np.ndarray | Sequence[np.ndarray],
    covs: np.ndarray | Sequence[np.ndarray],
    probability: float = 0.95,
) -> dict:
    """Share of the errors (F, 3) inside their covariances' (F, 3, 3) ``probability``
    ellipsoids, with the mean NEES. Frames whose error or covariance is missing (None or not
    finite) are left out and counted in ``skipped``.

    Returns ``{"coverage": float, "nees_mean": float, "nees_median": float, "n": int,
    "skipped": int}`` (NaN figures when no frame has both)."""
    if len(errors) != len(covs):
        raise ValueError(f"coverage: {len(errors)} errors but {len(covs)} covariances")
    q = CHI2_3_95 if probability == 0.95 else chi2_3_quantile(probability)
    values, skipped = [], 0
    for e, C in zip(errors, covs, strict=True):
        if e is None or C is None:
            skipped += 1
            continue
        e, C = np.asarray(e, np.float64), np.asarray(C, np.float64)
        if not (np.all(np.isfinite(e)) and np.all(np.isfinite(C))):
            skipped += 1
            continue
        try:
            values.append(nees(e, C))
        except ValueError:
            skipped += 1
    if not values:
        nan = float("nan")
        return {"coverage": nan, "nees_mean": nan, "nees_median": nan, "n": 0, "skipped": skipped}
    v = np.asarray(values)
    return {
        "coverage": float(np.mean(v <= q)),
        "nees_mean": float(v.mean()),
        "nees_median": float(np.median(v)),
        "n": int(v.size),
        "skipped": skipped,
    }


def correlation_time(residuals: np.ndarray, max_lag: int = 30, rho_min: float = 0.05) -> float:
    """Integrated autocorrelation ``tau = 1 + 2 sum_k rho_k`` (>= 1) of residuals ordered along
    the outline; the sum stops before the first lag whose correlation is below ``rho_min``."""
    r = np.ascontiguousarray(residuals, dtype=np.float64).ravel()
    # compiled (why: called for every camera several times a frame, its lags' dot products
    # were ~30 small NumPy calls)
    return float(_correlation_time_nb(r, int(max_lag), float(rho_min)))


@njit(cache=True, nogil=True)
def _correlation_nb(r, max_lag, rho_min):
    """``(tau, length)``: :func:`correlation_time` and :func:`correlation_length` from one pass
    over the lags (the lag where the sum stops is the length)."""
    n = r.size
    if n < 8:
        return 1.0, 1
    m = 0.0
    for i in range(n):
        m += r[i]
    m /= n
    c = r - m
    var = 0.0
    for i in range(n):
        var += c[i] * c[i]
    var /= n
    if var <= 0:
        return 1.0, 1
    tau = 1.0
    last = min(max_lag, n // 4)
    for k in range(1, last + 1):
        acc = 0.0
        for i in range(n - k):
            acc += c[i] * c[i + k]
        rho = acc / (n * var)
        if rho < rho_min:
            return tau, k
        tau += 2.0 * rho
    return tau, last + 1


@njit(cache=True, nogil=True)
def _correlation_time_nb(r, max_lag, rho_min):
    return _correlation_nb(r, max_lag, rho_min)[0]


def correlation_length(residuals: np.ndarray, max_lag: int = 30, rho_min: float = 0.05) -> int:
    """The first lag (>= 1) whose autocorrelation of the residuals is below ``rho_min``: where
    :func:`correlation_time` stops its sum (``min(max_lag, n // 4) + 1`` if none is)."""
    r = np.ascontiguousarray(residuals, dtype=np.float64).ravel()
    return int(_correlation_nb(r, int(max_lag), float(rho_min))[1])


def local_scatter(residuals: np.ndarray, window: int = 9) -> float:
    """RMS (same unit) of residuals ordered along the outline about their running mean over
    ``window`` samples, scaled by ``sqrt(w / (w - 1))`` so that white noise gives its std."""
    r = np.ascontiguousarray(residuals, dtype=np.float64).ravel()
    return float(_local_scatter_nb(r, int(window)))


@njit(cache=True, nogil=True)
def _local_scatter_nb(r, window):
    n = r.size
    if n < window + 2:
        if n == 0:
            return np.nan
        s = 0.0
        for i in range(n):
            s += r[i] * r[i]
        return np.sqrt(s / n)
    c = np.zeros(n + 1)  # running sums: the window's mean from two of them
    for i in range(n):
        c[i + 1] = c[i] + r[i]
    h = window // 2
    s = 0.0
    for i in range(n):
        lo, hi = max(i - h, 0), min(i + h + 1, n)
        e = r[i] - (c[hi] - c[lo]) / (hi - lo)
        s += e * e
    return np.sqrt(s / n * window / (window - 1))


def triangle_filter(J: np.ndarray, window: int) -> np.ndarray:
    """``K J`` (N, p) for rows J (N, p) and ``K_ij = max(0, 1 - |i - j| / window)``: the box
    sums over every placement of the window, summed again over the placements that hold
    each row (``K = B B^T / window``, B the box), in O(N p)."""
    J = np.asarray(J, dtype=np.float64)
    if J.ndim == 1:
        return triangle_filter(J[:, None], window)[:, 0]
    # compiled (why: its cumulative sums and gathers were ~0.07 ms a view in NumPy)
    return _triangle_filter_nb(np.ascontiguousarray(J), int(window))


@njit(cache=True, nogil=True)
def _triangle_filter_nb(J, w):
    n, p = J.shape
    c = np.zeros((n + 1, p))  # running sums of the rows
    for i in range(n):
        for j in range(p):
            c[i + 1, j] = c[i, j] + J[i, j]
    m = n + w - 1
    cs = np.zeros((m + 1, p))  # running sums of the placements' box sums
    for k in range(m):
        hi, lo = min(k + 1, n), max(k + 1 - w, 0)  # placement k: rows k-w+1..k
        for j in range(p):
            cs[k + 1, j] = cs[k, j] + c[hi, j] - c[lo, j]
    out = np.empty((n, p))
    for i in range(n):  # placements i..i+w-1 hold row i
        for j in range(p):
            out[i, j] = (cs[i + w, j] - cs[i, j]) / w
    return out


def triangle_kernel_gram(J: np.ndarray, window: int) -> np.ndarray:
    """``J^T K J`` (p, p) for rows J (N, p) ordered along the outline and the triangular
    autocorrelation ``K_ij = max(0, 1 - |i - j| / window)`` (that of a running mean over
    ``window`` samples of white noise)."""
    J = np.asarray(J, dtype=np.float64)
    return J.T @ triangle_filter(J, window)


def systematic_misfit_variance(
    residuals: np.ndarray,
    window: int,
    rows: np.ndarray | None = None,
    hat_rows: np.ndarray | None = None,
    first_lag: int | None = None,
) -> float:
    """Variance (px^2, >= 0) of a systematic error of triangular autocorrelation over
    ``window`` points (``sigma_s^2 max(0, 1 - |k| / window)``) in residuals (N,) ordered
    along the outline, by the method of moments on their lag products ``g_k = sum_i r_i
    r_i+k`` for lags ``first_lag..window - 1``. By default ``first_lag`` is the lag where
    :func:`correlation_time` stops summing (:func:`correlation_length`), at least 3: the
    correlation up to there is the noise's, which the correlation time already counts (a
    point or two on a mask's outline, ``tau`` 1.5-2; a few more on a smoothed noise).

    The fit removes the part of the error its pose can mimic, so the residuals are ``R e``
    with ``R = I - P``, P the view's block of the fit's hat matrix ``P = hat_rows rows^T``
    (``hat_rows = w J H^-1``, ``rows = J`` (N, p), same order); the expected lag products
    are then ``sigma_s^2 a_k``, ``a_k = tr(S_k R K R^T)`` (S_k the lag-k shift), and
    ``sigma_s^2 = sum g_k a_k / sum a_k^2``. Without rows, ``R = I``. Monte Carlo
    (tests/test_uncertainty.py): within a few per cent for such an error; an error
    correlated over longer stretches than ``window`` is underestimated."""
    r = np.ascontiguousarray(residuals, dtype=np.float64).ravel()
    w = int(window)
    KJ = None
    if rows is not None and hat_rows is not None:
        KJ = triangle_filter(rows, w)
    return _misfit_variance(r, w, rows, hat_rows, KJ, first_lag)


def _misfit_variance(r, w, rows, hat_rows, KJ, first_lag) -> float:
    """:func:`systematic_misfit_variance` with ``KJ = K rows`` given (or None: no rows)."""
    return max(_misfit_variance_raw(r, w, rows, hat_rows, KJ, first_lag), 0.0)


def _misfit_variance_raw(r, w, rows, hat_rows, KJ, first_lag) -> float:
    """The method-of-moments estimate of :func:`_misfit_variance` before its positive part
    (unbiased; negative where the lag products fall below what the noise gives)."""
    n = r.size
    if first_lag is None:
        first_lag = max(3, correlation_length(r))
    if n < 2 * w or first_lag >= w:
        return 0.0
    if KJ is None:
        e = np.zeros((n, 1))
        return float(_misfit_moments_nb(r, e, e, e, int(first_lag), w, False))
    J = np.ascontiguousarray(rows, dtype=np.float64)
    Q = np.ascontiguousarray(hat_rows, dtype=np.float64)  # P = Q J^T
    # P K = Q (K J)^T and P K P^T = Q (J^T K J) Q^T
    QJKJ = np.ascontiguousarray(Q @ (J.T @ KJ))
    return float(_misfit_moments_nb(r, Q, np.ascontiguousarray(KJ), QJKJ, int(first_lag), w, True))


@njit(cache=True, nogil=True)
def _misfit_moments_nb(r, Q, KJ, QJKJ, k0, w, absorbed):
    """sum_k g_k a_k / sum_k a_k^2 (raw: not clamped at 0) over lags k0..w-1 (compiled: why,
    ~20 lags of a few small NumPy reductions each were ~1 ms a frame)."""
    n, p = r.size, Q.shape[1]
    num, den = 0.0, 0.0
    for k in range(k0, w):
        g = 0.0
        for i in range(n - k):
            g += r[i] * r[i + k]
        a = (n - k) * (1.0 - k / w)  # tr(S_k K)
        if absorbed:
            # tr(S_k P K) + tr(S_k K P^T) and tr(S_k P K P^T): their (i + k, i) entries
            pk, pkp = 0.0, 0.0
            for i in range(n - k):
                for j in range(p):
                    pk += Q[i + k, j] * KJ[i, j] + KJ[i + k, j] * Q[i, j]
                    pkp += QJKJ[i + k, j] * Q[i, j]
            a += pkp - pk
        num += g * a
        den += a * a
    if den <= 0.0:
        return 0.0
    return num / den  # raw (may be negative: no systematic misfit); callers take the part > 0


def misfit_information(
    J_ordered: np.ndarray,
    residuals_ordered: np.ndarray,
    window: int,
    hat_rows: np.ndarray | None = None,
) -> np.ndarray:
    """The middle of the sandwich for one view's systematic misfit: ``sigma_s^2 J^T K J``
    (p, p; weights not applied), with ``sigma_s^2`` from :func:`systematic_misfit_variance`
    (``hat_rows``: the view's ``w J H^-1`` in the same order, for the fit's absorption) and K
    the triangle over ``window``; rows J (N, p) and residuals (N,) ordered along the
    outline."""
    s2, gram = misfit_terms(J_ordered, residuals_ordered, window, hat_rows)
    return max(s2, 0.0) * gram


def misfit_terms(
    J_ordered: np.ndarray,
    residuals_ordered: np.ndarray,
    window: int,
    hat_rows: np.ndarray | None = None,
) -> tuple[float, np.ndarray]:
    """``(s2, J^T K J)``: :func:`misfit_information` before its positive part, i.e. the raw
    (unbiased, possibly negative) estimate ``s2`` of the systematic misfit's variance (px^2)
    and the matrix it multiplies; ``max(s2, 0) J^T K J`` is :func:`misfit_information`.
    The raw value is what :class:`NuisancePool` averages over frames."""
    J = np.ascontiguousarray(J_ordered, dtype=np.float64)
    r = np.ascontiguousarray(residuals_ordered, dtype=np.float64).ravel()
    KJ = triangle_filter(J, int(window))  # once, for the estimate and the sandwich
    s2 = _misfit_variance_raw(
        r, int(window), J, hat_rows, KJ if hat_rows is not None else None, None
    )
    return float(s2), J.T @ KJ


def offset_covariance(
    J_by_view: Sequence[np.ndarray],
    weights: Sequence[float],
    residuals_by_view: Sequence[np.ndarray],
    H_inv: np.ndarray,
    scale: np.ndarray,
    prior_px: float = 1.0,
    *,
    raw: bool = False,
):
    """Covariance (p, p) that each view's unknown common outline offset (px) adds to a
    weighted least-squares pose with rows J_c (N_c, p) (``d residual / d pose``), weights
    w_c (1 / px^2), final residuals r_c (N_c,) px and covariance ``H_inv`` (p, p).

    The offsets are estimated beside the pose on the final linear system (a weak
    ``prior_px`` keeps a view whose offset the pose can mimic, e.g. seen end-on, at none);
    each offset's variance is its estimate squared less the estimate's own variance (>= 0);
    the pose moves by ``S_c = -H^-1 w_c J_c^T 1`` per pixel of view c's offset. ``scale``
    (p,): the columns' scale in the joint solve (for its conditioning). ``raw``: instead,
    ``(a2, v, S)`` per view: the offset's estimate squared, its estimation variance and the
    pose's sensitivity S (p, k), so that the covariance is ``sum_c (a2_c - v_c)_+ S_c S_c^T``
    (what :class:`NuisancePool` averages over frames)."""
    k = len(J_by_view)
    p = H_inv.shape[0]
    # the joint system's normal equations in blocks (pose scaled by ``scale``, then the
    # offsets): [[D H D, D w_c J_c^T 1], [., w_c N_c + 1 / prior^2]] x = [D w J^T r, w_c sum r_c]
    M = np.zeros((p + k, p + k))
    rhs = np.zeros(p + k)
    S = np.zeros((p, k))
    D = np.asarray(scale, dtype=np.float64)
    for c, (J, w, r) in enumerate(zip(J_by_view, weights, residuals_by_view, strict=True)):
        J = np.asarray(J, dtype=np.float64)
        r = np.asarray(r, dtype=np.float64)
        col = J.sum(axis=0)
        JD = J * D
        M[:p, :p] += w * (JD.T @ JD)
        M[:p, p + c] = M[p + c, :p] = w * D * col
        M[p + c, p + c] = w * J.shape[0] + 1.0 / prior_px**2
        rhs[:p] += w * (JD.T @ r)
        rhs[p + c] = w * r.sum()
        S[:, c] = -H_inv @ (w * col)
    try:
        Minv = np.linalg.inv(M)
    except np.linalg.LinAlgError:
        return np.zeros((p, p)) if not raw else (np.zeros(k), np.zeros(k), S)
    a = (Minv @ rhs)[p:]
    v = np.diag(Minv)[p:].copy()
    if raw:
        return a * a, v, S
    var = np.maximum(a * a - v, 0.0)
    return (S * var) @ S.T


def length_covariance(
    length_residual_m: float,
    axis_world: np.ndarray,
    cov_world_m2: np.ndarray,
    *,
    isotropic: bool = False,
) -> np.ndarray:
    """Covariance (3, 3) m^2 that the tip's error along the magnet's axis adds where the
    catheter's known length says more than the outline does (issue 13, item 5).

    Moving the distal cap alone along the axis looks, to the magnet's outline, like moving the
    tip (a shadow lengthening the cap's image), so no outline residual shows it; but the body
    is joined to the magnet and the catheter does not stretch, so the body's fitted length,
    measured from the known base (``length_residual_m``: fitted minus known length, the
    fitted base's offset along the insertion axis added back), is a second measurement of the
    tip's along-axis error ``e_a``: ``l = e_a + b`` with ``b`` the body's own length error.
    With ``E[l^2] = s_a^2 + d^2 + s_b^2`` (``s_a^2 = u^T C u`` the along-axis variance the
    covariance already holds, ``d`` the unknown error it misses), the variance added is
    ``(l^2 - s_a^2 - s_b^2)_+`` along ``u``: the positive part, as for a view's common offset
    (:func:`offset_covariance`). ``s_b = s_a``: the body's outline carries the magnet's noise
    (measured on the clean renders of ``cathtrack validate imaging``: RMS of ``l - e_a``
    3.1 um with the base's offset removed, ``s_a`` 3.1 um RMS).

    ``isotropic``: the body is short because a stretch of it is missing or hidden (the
    frame's length check failed): the tip can then be off by up to ``|l|`` in a direction
    nothing measures, so the same variance is added along every axis. A covariance without
    variance along the axis cannot scale the estimate: nothing is added. The positive part of
    :func:`length_nuisance`."""
    n = length_nuisance(length_residual_m, axis_world, cov_world_m2, isotropic=isotropic)
    return n.value * n.unit_m2 if n.value > 0.0 else np.zeros((3, 3))


def jitter_excess_m(centerline_world: np.ndarray) -> float:
    """How much longer (m) the polyline (K, 3) is than the same with each interior sample
    replaced by the mean of itself and its two neighbours (its samples' jitter lengthens a
    polyline: pipeline/vision.py ``_length_residual``); 0 for fewer than 3 samples."""
    C = np.ascontiguousarray(centerline_world, dtype=np.float64)
    return float(_jitter_excess_nb(C)) if C.shape[0] >= 3 else 0.0


@njit(cache=True, nogil=True)
def _jitter_excess_nb(C):
    """Compiled (why: the two lengths' NumPy passes were ~70 us a frame)."""
    n = C.shape[0]
    plain, smooth = 0.0, 0.0
    px, py, pz = C[0, 0], C[0, 1], C[0, 2]  # the previous smoothed sample (the first: kept)
    for i in range(1, n):
        dx, dy, dz = C[i, 0] - C[i - 1, 0], C[i, 1] - C[i - 1, 1], C[i, 2] - C[i - 1, 2]
        plain += np.sqrt(dx * dx + dy * dy + dz * dz)
        if i < n - 1:
            qx = (C[i - 1, 0] + C[i, 0] + C[i + 1, 0]) / 3.0
            qy = (C[i - 1, 1] + C[i, 1] + C[i + 1, 1]) / 3.0
            qz = (C[i - 1, 2] + C[i, 2] + C[i + 1, 2]) / 3.0
        else:
            qx, qy, qz = C[i, 0], C[i, 1], C[i, 2]
        dx, dy, dz = qx - px, qy - py, qz - pz
        smooth += np.sqrt(dx * dx + dy * dy + dz * dz)
        px, py, pz = qx, qy, qz
    return plain - smooth


def length_nuisance(
    length_residual_m: float,
    axis_world: np.ndarray,
    cov_world_m2: np.ndarray,
    *,
    isotropic: bool = False,
) -> Nuisance:
    """:func:`length_covariance` before its positive part, for :class:`NuisancePool`: the
    value ``l^2 / V - 1`` (``V = 2 s_a^2``, the variance ``l`` has without a missed error:
    chi2_1 - 1, null sd sqrt 2) and the unit ``V u u^T`` (``V I`` where ``isotropic``), so
    that ``max(value, 0) unit_m2`` is :func:`length_covariance`."""
    # on Python floats: a frame's call is a few scalar operations, which NumPy's per-call
    # overhead on 3-vectors would make ~10x dearer
    u = np.asarray(axis_world, dtype=np.float64).tolist()
    C = np.asarray(cov_world_m2, dtype=np.float64).tolist()
    uu = u[0] * u[0] + u[1] * u[1] + u[2] * u[2]
    V = 2.0 * sum(u[i] * C[i][j] * u[j] for i in range(3) for j in range(3)) / uu
    if not V > 0.0:
        return Nuisance("length", float("nan"), CHI2_1_NULL_SD, np.zeros((3, 3)))
    x = float(length_residual_m) ** 2 / V - 1.0
    if isotropic:
        return Nuisance("length", x, CHI2_1_NULL_SD, V * np.eye(3))
    k = V / uu
    return Nuisance(
        "length",
        x,
        CHI2_1_NULL_SD,
        np.array([[k * u[i] * u[j] for j in range(3)] for i in range(3)]),
    )


def calibration_covariance(camera: Camera) -> np.ndarray | None:
    """The 10 x 10 covariance of ``[dfx, dfy, dcx, dcy, w, dt]`` from the camera's calibration
    sigmas (diagonal; an unknown sigma counts as zero), or None if the rig gave none."""
    if not camera.has_calibration_sigma:
        return None

    def s(v):
        return 0.0 if v is None else float(v)

    sig = np.array(
        [s(camera.sigma_f_px)] * 2
        + [s(camera.sigma_c_px)] * 2
        + [s(camera.sigma_rot_rad)] * 3
        + [s(camera.sigma_t_m)] * 3
    )
    return np.diag(sig * sig)


def pixel_calibration_jacobian(camera: Camera, point_world: np.ndarray) -> np.ndarray:
    """d pixel / d ``[dfx, dfy, dcx, dcy, w, dt]`` (2, 10) at a world point (3,), with the
    perturbation ``X_cam' = R(w) X_cam + dt`` (small w: ``X_cam + w x X_cam``), distortion
    neglected in the derivative (it changes it by the distortion's few per cent)."""
    X = camera.to_camera(np.asarray(point_world, np.float64).reshape(1, 3))[0]
    x, y, z = X
    if not z > 0:
        raise ValueError(f"camera {camera.name!r}: the point is behind the camera")
    fx, fy = camera.K[0, 0], camera.K[1, 1]
    G = np.zeros((2, 10))
    G[0, 0] = x / z  # u = fx x / z + cx
    G[1, 1] = y / z
    G[0, 2] = G[1, 3] = 1.0
    # d pixel / d X_cam
    P = np.array([[fx / z, 0.0, -fx * x / z**2], [0.0, fy / z, -fy * y / z**2]])
    # d (w x X) / d w = -[X]x
    Xx = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    G[:, 4:7] = P @ (-Xx)
    G[:, 7:10] = P
    return G


# -- pooling the nuisance estimates over a sequence's frames ------------------------------------

# the clean renders' spread of a view's raw misfit estimate (px^2; sd 0.0063-0.0082 px^2 over
# the 40 frames of each clean condition of `cathtrack validate imaging`); the raw offset and
# length estimates are normalised (x = a^2 / v - 1, chi2_1 - 1 without an effect: sd sqrt 2)
MISFIT_NULL_SD_PX2 = 0.007
POOL_ALPHA = 0.2  # weight of the newest frame in the running mean (~10 frames' memory)
POOL_OWN_SIGMAS = 3.0  # a frame's own estimate beyond this many null sds takes over


@dataclass(frozen=True)
class Nuisance:
    """One positive-part term of the tip's covariance, before its positive part: the frame's
    raw (unbiased, possibly negative) estimate ``value`` of the nuisance's variance, its
    standard deviation ``null_sd`` where the nuisance is absent, and ``unit_m2`` (3, 3), the
    tip covariance per unit of ``value``. The frame's own term is ``max(value, 0) unit_m2``.
    ``key`` names the nuisance (``"misfit:top"``, ``"offset:side"``, ``"length"``) so that a
    sequence's frames can pool it (:class:`NuisancePool`)."""

    key: str
    value: float
    null_sd: float
    unit_m2: np.ndarray


def own_terms(terms: Sequence[Nuisance]) -> np.ndarray:
    """``sum max(value, 0) unit_m2`` (3, 3): what the frame's own estimates add."""
    out = np.zeros((3, 3))
    for t in terms:
        if t.value > 0.0:
            out = out + t.value * t.unit_m2
    return out


class NuisancePool:
    """Each nuisance's estimate pooled over the frames of a sequence, in frame order.

    Why: the positive part ``(x)_+`` of one frame's unbiased estimate ``x`` of a variance is
    biased where the effect is absent (for ``x = s (Z^2 - 1)``, ``E[(x)_+] = 2 phi(1) s =
    0.48 s``), so on clean frames the misfit, offset and length terms add about the noise's
    own variance again (mean NEES 1.3-1.6 instead of 3 on ``cathtrack validate imaging``);
    dropping or thresholding them per frame loses the small, real effects of a shadow or a
    snapshot background, which one frame cannot tell from noise (coverage 90 -> 70-82 %).
    Those effects persist from frame to frame, so their variance is estimated from the
    sequence: the running mean ``m`` of the raw estimates (an exponentially weighted mean,
    the newest frame weighing ``alpha``: ~10 frames' memory; an empirical-Bayes estimate of
    the variance the frames share), whose positive part has a null bias of 0.19 s (its sd is
    sqrt(alpha / (2 - alpha)) = 0.33 times one frame's). A frame whose own estimate is beyond
    ``own_sigmas`` null standard deviations (a sudden occluder, a tool entering) keeps it:
    ``max((m)_+, x)``, which adds 0.13 s where nothing is there (chi2_1 beyond 5.2: 2 % of the
    frames); in all 0.32 s against one frame's 0.48 s (tests/test_uncertainty.py). The first
    frame of a nuisance has only its own estimate.

    Measured on ``cathtrack validate imaging`` (40 frames, the default config; coverage /
    mean NEES, per frame -> pooled, with the length term's de-jittered body length of
    pipeline/vision.py ``_length_residual``): shadow 90 % / 3.7 -> 95 % / 3.1, the snapshot
    background 92 % / 4.5 -> 100 % / 2.9, low contrast 85 % / 3.8 -> 88 % / 3.9, the other
    rig 100 % / 1.27 -> 98 % / 1.9, clean 100 % / 1.58 -> 100 % / 2.2, noise ~4.6 DN and
    12-bit 100 -> 98 %; motion blur 1.45 -> 1.36 (its offset is large in every frame, so
    ``max((m)_+, x)`` exceeds both). Tips, qualities and flags unchanged (the verdict is the
    frame's own). The result depends on the frames' order only, never on how many threads
    tracked them: callers apply it to the outputs in frame order (pipeline/vision.py
    ``pooled_tip_covariance``)."""

    def __init__(self, alpha: float = POOL_ALPHA, own_sigmas: float = POOL_OWN_SIGMAS) -> None:
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f"NuisancePool: alpha must be in (0, 1], got {alpha}")
        self.alpha = float(alpha)
        self.own_sigmas = float(own_sigmas)
        self._mean: dict[str, float] = {}

    def _weights(self, terms: Sequence[Nuisance]) -> list[float]:
        """Each term's pooled value (>= 0), the pool updated with the frame."""
        a, out = self.alpha, []
        for t in terms:
            x = float(t.value)
            if not math.isfinite(x):
                out.append(0.0)
                continue
            m = self._mean.get(t.key)
            m = x if m is None else (1.0 - a) * m + a * x
            self._mean[t.key] = m
            v = m if m > 0.0 else 0.0
            if x > self.own_sigmas * t.null_sd and x > v:
                v = x
            out.append(v)
        return out

    def update(self, terms: Sequence[Nuisance]) -> np.ndarray:
        """The pooled terms' covariance (3, 3) m^2 for this frame, the pool updated with it."""
        return _weighted_sum(np.zeros((3, 3)), self._weights(terms), terms)

    def covariance(self, cov_m2: np.ndarray, terms: Sequence[Nuisance]) -> np.ndarray:
        """The frame's covariance (3, 3) with its own terms replaced by the pooled ones (one
        weighted sum: the pooled value less the frame's own positive part, per term)."""
        pooled = self._weights(terms)
        w = [p - (t.value if t.value > 0.0 else 0.0) for p, t in zip(pooled, terms, strict=True)]
        return _weighted_sum(np.asarray(cov_m2, dtype=np.float64), w, terms)


def _weighted_sum(base: np.ndarray, weights: Sequence[float], terms: Sequence[Nuisance]):
    """``base + sum w_k unit_k`` (3, 3), symmetrised; on Python floats (why: a handful of 3 x
    3 NumPy operations a term were ~50 us a frame)."""
    C = base.tolist()
    for w, t in zip(weights, terms, strict=True):
        if w != 0.0:
            U = t.unit_m2.tolist()
            for i in range(3):
                Ci, Ui = C[i], U[i]
                for j in range(3):
                    Ci[j] += w * Ui[j]
    return np.array([[0.5 * (C[i][j] + C[j][i]) for j in range(3)] for i in range(3)])


__all__ = [
    "CHI2_1_NULL_SD",
    "CHI2_3_95",
    "MISFIT_NULL_SD_PX2",
    "Nuisance",
    "NuisancePool",
    "binomial_interval",
    "calibration_covariance",
    "chi2_3_quantile",
    "correlation_length",
    "correlation_time",
    "coverage",
    "jitter_excess_m",
    "length_covariance",
    "length_nuisance",
    "local_scatter",
    "misfit_information",
    "misfit_terms",
    "nees",
    "offset_covariance",
    "own_terms",
    "pixel_calibration_jacobian",
    "systematic_misfit_variance",
    "triangle_filter",
    "triangle_kernel_gram",
]
