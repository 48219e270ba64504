"""Uncertainty of the silhouette refinements and how to check it (issue 13, item 5).

* :func:`nees` and :func:`coverage`: the normalised estimation error squared
  ``e^T C^-1 e`` of an error ``e`` (3,) against its covariance ``C`` (3, 3) and, over frames, the
  share whose error lies in the ``probability`` ellipsoid (NEES <= chi2_3 quantile) with the mean
  NEES (3 for an honest covariance). ``cathtrack validate imaging`` reports both per condition.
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
  misfit*: the residuals' smooth part (their running mean along the outline), less what the
  noise alone puts into a running mean, is an error correlated over the window (a shadow
  pulling a stretch of the edge, a background snapshot's frozen noise); as a stationary error
  of triangular autocorrelation over the window it enters the pose by the sandwich
  ``H^-1 (sum_c w_c^2 J_c^T Gamma_c J_c) H^-1`` (the covariance of a least-squares fit whose
  errors are correlated, e.g. Newey & West 1987). A *common offset* of each view's outline (a
  threshold that meets a widened, blurred or low-contrast edge off its middle moves every
  edge point of the view alike, outward or inward: motion blur, a snapshot background's
  higher threshold): its least-squares estimate beside the pose, and, as the variance of the
  unknown offset, its square less its own estimation variance (the positive part: unbiased
  for the offset's square, zero for a clean outline), propagated by the fit's sensitivity to
  it. Neither changes the fit; they add to its covariance.
* :func:`calibration_covariance` and :func:`pixel_calibration_jacobian`: the rig file's
  optional 1-sigma calibration uncertainties of a camera (``Camera.sigma_*``) as a covariance of
  the ten parameters ``[dfx, dfy, dcx, dcy (px), w (3, rad), dt (3, m)]`` (camera frame:
  ``X' = R(w) X + dt``) and the pixel's derivative with respect to them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit

from calibration import Camera

CHI2_3_95 = 7.814727903251178  # 95 % quantile of chi-square with 3 degrees of freedom


def chi2_3_quantile(probability: float) -> float:
    """The ``probability`` quantile of chi-square with 3 degrees of freedom."""
    from scipy.stats import chi2

    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability}")
    return float(chi2.ppf(probability, 3))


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
def _correlation_time_nb(r, max_lag, rho_min):
    n = r.size
    if n < 8:
        return 1.0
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
        return 1.0
    tau = 1.0
    for k in range(1, min(max_lag, n // 4) + 1):
        acc = 0.0
        for i in range(n - k):
            acc += c[i] * c[i + k]
        rho = acc / (n * var)
        if rho < rho_min:
            break
        tau += 2.0 * rho
    return tau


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


def running_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Mean of ``values`` (N,) over ``window`` samples centred on each (shorter at the ends),
    as :func:`local_scatter` takes it."""
    v = np.asarray(values, dtype=np.float64).ravel()
    n = v.size
    c = np.concatenate([[0.0], np.cumsum(v)])
    h = int(window) // 2
    i = np.arange(n)
    lo, hi = np.maximum(i - h, 0), np.minimum(i + h + 1, n)
    return (c[hi] - c[lo]) / (hi - lo)


def systematic_misfit_variance(residuals: np.ndarray, window: int) -> float:
    """Variance (px^2) of the smooth, systematic part of residuals (N,) ordered along the
    outline: the power of their running mean over ``window`` less the part the noise puts
    there (``sigma_n^2 tau_n / window``, the variance of a mean of ``window`` correlated
    samples, with ``sigma_n`` and ``tau_n`` of the scatter about the running mean); >= 0."""
    r = np.asarray(residuals, dtype=np.float64).ravel()
    if r.size < window + 2:
        return 0.0
    smooth = running_mean(r, window)
    scatter = r - smooth
    noise2 = float(np.mean(scatter**2)) * window / (window - 1)
    return max(float(np.mean(smooth**2)) - noise2 * correlation_time(scatter) / window, 0.0)


def triangle_kernel_gram(J: np.ndarray, window: int) -> np.ndarray:
    """``J^T K J`` (p, p) for rows J (N, p) ordered along the outline and the triangular
    autocorrelation ``K_ij = max(0, 1 - |i - j| / window)`` (that of a running mean over
    ``window`` samples): ``K = B B^T / window`` with B the window's box over every placement,
    so ``J^T K J = sum_k s_k s_k^T / window``, s_k the rows' sum over placement k."""
    J = np.asarray(J, dtype=np.float64)
    n, w = J.shape[0], int(window)
    c = np.concatenate([np.zeros((1, J.shape[1])), np.cumsum(J, axis=0)])
    k = np.arange(n + w - 1)
    s = c[np.minimum(k + 1, n)] - c[np.maximum(k + 1 - w, 0)]
    return s.T @ s / w


def misfit_information(J_ordered: np.ndarray, residuals_ordered: np.ndarray, window: int):
    """The middle of the sandwich for one view's systematic misfit: ``sigma_s^2 J^T K J``
    (p, p, px^2 times the rows' units squared; weights not applied), with ``sigma_s^2`` from
    :func:`systematic_misfit_variance` and K from :func:`triangle_kernel_gram`, rows J (N, p)
    and residuals (N,) in the same order along the outline."""
    s2 = systematic_misfit_variance(residuals_ordered, window)
    if s2 <= 0.0:
        return np.zeros((J_ordered.shape[1], J_ordered.shape[1]))
    return s2 * triangle_kernel_gram(J_ordered, window)


def offset_covariance(
    J_by_view: Sequence[np.ndarray],
    weights: Sequence[float],
    residuals_by_view: Sequence[np.ndarray],
    H_inv: np.ndarray,
    scale: np.ndarray,
    prior_px: float = 1.0,
) -> np.ndarray:
    """Covariance (p, p) that each view's unknown common outline offset (px) adds to a
    weighted least-squares pose with rows J_c (N_c, p) (``d residual / d pose``), weights
    w_c (1 / px^2), final residuals r_c (N_c,) px and covariance ``H_inv`` (p, p).

    The offsets are estimated beside the pose on the final linear system (a weak
    ``prior_px`` keeps a view whose offset the pose can mimic, e.g. seen end-on, at none);
    each offset's variance is its estimate squared less the estimate's own variance (>= 0);
    the pose moves by ``S_c = -H^-1 w_c J_c^T 1`` per pixel of view c's offset. ``scale``
    (p,): the columns' scale in the joint solve (for its conditioning)."""
    k = len(J_by_view)
    p = H_inv.shape[0]
    rows, rhs, S = [], [], np.zeros((p, k))
    for c, (J, w, r) in enumerate(zip(J_by_view, weights, residuals_by_view, strict=True)):
        E = np.zeros((J.shape[0], k))
        E[:, c] = 1.0
        sw = np.sqrt(w)
        rows.append(np.hstack([sw * J * scale, sw * E]))
        rhs.append(sw * np.asarray(r, dtype=np.float64))
        S[:, c] = -H_inv @ (w * J.sum(axis=0))
    A, b = np.vstack(rows), np.concatenate(rhs)
    M = A.T @ A
    M[p:, p:] += np.eye(k) / prior_px**2
    try:
        Minv = np.linalg.inv(M)
    except np.linalg.LinAlgError:
        return np.zeros((p, p))
    a = (Minv @ (A.T @ b))[p:]
    var = np.maximum(a * a - np.diag(Minv)[p:], 0.0)
    return (S * var) @ S.T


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


__all__ = [
    "CHI2_3_95",
    "calibration_covariance",
    "chi2_3_quantile",
    "correlation_time",
    "coverage",
    "local_scatter",
    "misfit_information",
    "nees",
    "offset_covariance",
    "pixel_calibration_jacobian",
    "running_mean",
    "systematic_misfit_variance",
    "triangle_kernel_gram",
]
