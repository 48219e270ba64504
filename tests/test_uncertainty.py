"""pipeline/uncertainty.py against Monte-Carlo references and closed forms."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from calibration import Camera
from pipeline.uncertainty import (
    CHI2_3_95,
    calibration_covariance,
    correlation_time,
    coverage,
    local_scatter,
    nees,
    pixel_calibration_jacobian,
)

RIG_PATH = Path(__file__).resolve().parents[1] / "calibration" / "rigs" / "bigmag_synthetic.yaml"


def _random_cov(rng) -> np.ndarray:
    A = rng.normal(size=(3, 3)) * np.array([1e-5, 3e-5, 2e-6])
    return A @ A.T + 1e-13 * np.eye(3)


def test_chi2_constant():
    assert CHI2_3_95 == pytest.approx(chi2.ppf(0.95, 3), rel=1e-12)


def test_coverage_of_errors_drawn_from_their_covariance():
    """Errors drawn from the very Gaussian each frame claims: 95 % inside, mean NEES 3, within
    the sampling error (binomial sd of 4000 frames: 0.34 %; NEES sd sqrt(6 / 4000) = 0.039)."""
    rng = np.random.default_rng(1)
    covs = [_random_cov(rng) for _ in range(4000)]
    errs = [rng.multivariate_normal(np.zeros(3), C) for C in covs]
    res = coverage(errs, covs)
    assert res["n"] == 4000 and res["skipped"] == 0
    assert abs(res["coverage"] - 0.95) < 4 * np.sqrt(0.95 * 0.05 / 4000)
    assert abs(res["nees_mean"] - 3.0) < 4 * np.sqrt(6.0 / 4000)
    assert res["nees_median"] == pytest.approx(chi2.ppf(0.5, 3), abs=0.12)
    # a covariance half the true one (std / sqrt 2): NEES doubles, coverage drops to
    # P(chi2_3 <= 7.81 / 2) = 72 %
    half = coverage(errs, [0.5 * C for C in covs])
    assert half["nees_mean"] == pytest.approx(6.0, abs=8 * np.sqrt(24.0 / 4000))
    assert abs(half["coverage"] - chi2.cdf(CHI2_3_95 / 2, 3)) < 4 * np.sqrt(0.25 / 4000)
    # another probability
    p90 = coverage(errs, covs, probability=0.9)
    assert abs(p90["coverage"] - 0.9) < 4 * np.sqrt(0.09 / 4000)


def test_nees_closed_form_and_bad_input():
    C = np.diag([1e-10, 4e-10, 9e-10])
    assert nees(np.array([1e-5, 2e-5, 3e-5]), C) == pytest.approx(3.0)
    with pytest.raises(ValueError, match="positive definite"):
        nees(np.ones(3), -np.eye(3))
    with pytest.raises(ValueError, match="finite"):
        nees(np.array([np.nan, 0, 0]), np.eye(3))
    res = coverage([np.zeros(3), None, np.ones(3)], [np.eye(3), np.eye(3), None])
    assert res["n"] == 1 and res["skipped"] == 2
    with pytest.raises(ValueError, match="2 errors but 1"):
        coverage([np.zeros(3)] * 2, [np.eye(3)])


def test_correlation_time_of_a_moving_average():
    """White noise averaged over m samples: rho_k = (m - k) / m, so tau = m (the variance of a
    long mean is m times the white estimate); white noise: tau = 1."""
    rng = np.random.default_rng(2)
    w = rng.normal(size=200_000)
    assert correlation_time(w) == pytest.approx(1.0, abs=0.03)
    m = 5
    ma = np.convolve(w, np.ones(m) / m, mode="valid")
    # truncated where rho < 0.05: exact for m = 5 (rho_4 = 0.2, rho_5 = 0)
    assert correlation_time(ma) == pytest.approx(m, rel=0.03)
    # the variance of block means of 500 samples matches tau var / 500
    blocks = ma[: len(ma) // 500 * 500].reshape(-1, 500).mean(axis=1)
    assert blocks.var() == pytest.approx(correlation_time(ma) * ma.var() / 500, rel=0.15)


def test_local_scatter_ignores_a_smooth_misfit():
    rng = np.random.default_rng(3)
    n = 4000
    noise = 0.3 * rng.normal(size=n)
    smooth = 2.0 * np.sin(np.linspace(0, 6 * np.pi, n))
    assert local_scatter(noise) == pytest.approx(0.3, rel=0.05)
    assert local_scatter(noise + smooth) == pytest.approx(0.3, rel=0.05)


def _camera(**sigmas) -> Camera:
    T = np.eye(4)
    T[:3, 3] = [0.01, -0.02, 0.3]
    K = [[4000.0, 0, 640], [0, 4010.0, 512], [0, 0, 1]]
    return Camera("c", K, np.zeros(5), T, (1280, 1024), **sigmas)


def test_pixel_calibration_jacobian_matches_finite_differences():
    from pipeline.simulate.imaging import CalibrationError

    cam = _camera()
    X = np.array([0.004, 0.003, 0.01])
    G = pixel_calibration_jacobian(cam, X)
    uv0 = cam.project(X[None])[0]
    for k in range(10):
        p = np.zeros(10)
        h = [1e-3, 1e-3, 1e-3, 1e-3, 1e-7, 1e-7, 1e-7, 1e-8, 1e-8, 1e-8][k]
        p[k] = h
        if k < 2:  # the simulator's focal parameter is relative: df = f * p
            p[k] = h / cam.K[k, k]
        du = (CalibrationError.perturb_camera(cam, p).project(X[None])[0] - uv0) / h
        np.testing.assert_allclose(G[:, k], du, rtol=1e-4, atol=1e-6)


def test_calibration_covariance_from_the_rig_fields():
    assert calibration_covariance(_camera()) is None
    C = calibration_covariance(_camera(sigma_f_px=4.0, sigma_c_px=0.5, sigma_t_m=5e-5))
    np.testing.assert_allclose(
        np.diag(C), [16.0, 16.0, 0.25, 0.25, 0.0, 0.0, 0.0, 2.5e-9, 2.5e-9, 2.5e-9]
    )
    with pytest.raises(ValueError, match="sigma_c_px must be >= 0"):
        _camera(sigma_c_px=-1.0)


def test_rig_file_round_trips_the_calibration_sigmas(tmp_path):
    from calibration import Rig

    rig = Rig({"c": _camera(sigma_f_px=4.0, sigma_rot_rad=3e-4)})
    rig.save(tmp_path / "rig.yaml")
    text = (tmp_path / "rig.yaml").read_text()
    assert "sigma_f_px" in text and "sigma_c_px" not in text
    back = Rig.load(tmp_path / "rig.yaml").cameras["c"]
    assert back.sigma_f_px == 4.0 and back.sigma_rot_rad == 3e-4 and back.sigma_c_px is None
    # a rig file without them (all older ones) loads as before
    plain = Rig({"c": _camera()})
    assert "sigma" not in plain.dumps()


def test_calibrate_writes_the_intrinsics_sigmas():
    """``cathtrack calibrate``'s cameras carry the calibration's 1-sigma (OpenCV's intrinsic
    standard deviations) into the rig file."""
    from calibration.intrinsics import IntrinsicsResult

    K = np.array([[4000.0, 0, 640], [0, 4010.0, 512], [0, 0, 1]])
    res = IntrinsicsResult(
        "c", (1280, 1024), K, np.zeros(5), 0.2,
        {"fx": 3.0, "fy": 5.0, "cx": 0.4, "cy": 0.6}, "k1k2", 0, None, [],
    )  # fmt: skip
    cam = res.to_camera()
    assert cam.sigma_f_px == pytest.approx(4.0) and cam.sigma_c_px == pytest.approx(0.5)
    assert cam.sigma_rot_rad is None


def _correlation_time_numpy(r, max_lag=30, rho_min=0.05):
    """The NumPy version of correlation_time (before it was compiled): the reference."""
    r = np.asarray(r, dtype=np.float64).ravel()
    n = r.size
    if n < 8:
        return 1.0
    r = r - r.mean()
    var = float(r @ r) / n
    if var <= 0:
        return 1.0
    tau = 1.0
    for k in range(1, min(max_lag, n // 4) + 1):
        rho = float(r[:-k] @ r[k:]) / (n * var)
        if rho < rho_min:
            break
        tau += 2.0 * rho
    return tau


def _local_scatter_numpy(r, window=9):
    """The NumPy version of local_scatter (before it was compiled): the reference."""
    r = np.asarray(r, dtype=np.float64).ravel()
    n = r.size
    if n < window + 2:
        return float(np.sqrt(np.mean(r * r))) if n else float("nan")
    c = np.concatenate([[0.0], np.cumsum(r)])
    h = window // 2
    lo = np.clip(np.arange(n) - h, 0, n)
    hi = np.clip(np.arange(n) + h + 1, 0, n)
    mean = (c[hi] - c[lo]) / (hi - lo)
    return float(np.sqrt(np.mean((r - mean) ** 2) * window / (window - 1)))


def test_compiled_outline_statistics_match_the_numpy_reference():
    """correlation_time and local_scatter (compiled) equal their NumPy versions to rounding on
    white, correlated and short residual series, a constant one and an empty one."""
    rng = np.random.default_rng(11)
    series = [rng.normal(0, 0.3, 400), np.convolve(rng.normal(size=600), np.ones(7) / 7, "same")]
    series += [rng.normal(size=n) for n in (0, 3, 7, 8, 10, 11, 12, 40)] + [np.full(50, 0.2)]
    for r in series:
        for window in (9, 25):
            a, b = local_scatter(r, window), _local_scatter_numpy(r, window)
            assert (np.isnan(a) and np.isnan(b)) or a == pytest.approx(b, rel=1e-12, abs=1e-15)
        for lag, rho in ((30, 0.05), (5, 0.2)):
            got, ref = correlation_time(r, lag, rho), _correlation_time_numpy(r, lag, rho)
            assert got == pytest.approx(ref, rel=1e-12)
    assert correlation_time(series[1]) > 3.0  # a moving average of 7 is correlated


# ---------------------------------------------------------------------------------------------
# the outline's errors that its noise does not describe: a systematic misfit and a common offset


def _half_capsule(n_side: int = 80, n_cap: int = 80, radius_px: float = 40.0):
    """A magnet's image outline ordered along it (points (N, 2), outward normals (N, 2)): one
    straight side, the semicircular cap, the other side; its pose a 2-D shift b, which moves a
    residual (signed distance, outward) by ``-n . b``."""
    th = np.linspace(-np.pi / 2, np.pi / 2, n_cap)
    nrm = np.vstack(
        [np.tile([0.0, -1.0], (n_side, 1)), np.column_stack([np.cos(th), np.sin(th)]),
         np.tile([0.0, 1.0], (n_side, 1))]
    )  # fmt: skip
    return -nrm  # d residual / d shift


def _ma_field(rng, n: int, length: int, sigma: float) -> np.ndarray:
    """A stationary error of triangular autocorrelation over ``length`` and std ``sigma``."""
    f = np.convolve(rng.normal(size=n + length - 1), np.ones(length), "valid")
    return f * sigma / np.sqrt(length)


def test_triangle_kernel_matches_the_dense_matrix():
    from pipeline.uncertainty import triangle_filter, triangle_kernel_gram

    rng = np.random.default_rng(4)
    for n, w in ((240, 25), (30, 25), (7, 5)):
        J = rng.normal(size=(n, 5))
        i = np.arange(n)
        K = np.maximum(0.0, 1.0 - np.abs(i[:, None] - i[None, :]) / w)
        np.testing.assert_allclose(triangle_filter(J, w), K @ J, atol=1e-12)
        np.testing.assert_allclose(triangle_kernel_gram(J, w), J.T @ K @ J, atol=1e-10)


def test_systematic_misfit_against_monte_carlo():
    """A shifted outline with noise (0.25 px; white, or correlated over ~3 points) plus an
    error correlated over the window (0.15 px), fitted 1000 times and weighted as
    pipeline/tip.py does (1 / (mean r^2 x tau)): the fit's empirical variance against the mean
    predicted one. Measured, predicted / empirical: the noise term alone 0.52-0.59; with the
    systematic misfit's sandwich 0.94-1.19; without that error 1.06-1.26 (the positive part of
    a zero-mean estimate); an error correlated over twice the window is underestimated
    (0.60-0.66, not asserted). Bounds: 0.8-1.35 (the Monte Carlo's own sd of a variance ~4 %,
    and the positive part's bias)."""
    from pipeline.uncertainty import misfit_information

    rng = np.random.default_rng(5)
    J = _half_capsule()
    n, W, sn = J.shape[0], 25, 0.25
    for ss, correlated in ((0.15, False), (0.15, True), (0.0, False)):
        errs, base, total = [], [], []
        for _ in range(1000):
            white = rng.normal(size=n + 2)
            noise = np.convolve(white, [0.5, 0.7, 0.5], "valid") / np.sqrt(0.99)
            e = _ma_field(rng, n, W, ss) + sn * (noise if correlated else white[:n])
            b = -np.linalg.solve(J.T @ J, J.T @ e)
            r = e + J @ b
            w = 1.0 / (max(np.mean(r**2), 1e-4) * correlation_time(r))
            Hinv = np.linalg.inv(w * J.T @ J)
            M = w**2 * misfit_information(J, r, W, hat_rows=w * J @ Hinv)
            errs.append(b)
            base.append(Hinv)
            total.append(Hinv + Hinv @ M @ Hinv)
        E = np.array(errs)
        emp = np.diag(E.T @ E / len(E))
        ratio = np.diag(np.mean(total, axis=0)) / emp
        print("misfit", ss, correlated, "noise term", np.diag(np.mean(base, axis=0)) / emp, ratio)
        assert np.all((0.8 < ratio) & (ratio < 1.35))
        if ss > 0:  # the noise term alone misses the correlated error
            assert np.all(np.diag(np.mean(base, axis=0)) / emp < 0.7)


def test_common_offset_against_monte_carlo():
    """Each trial's outline offset by an unknown common amount (std s_d; a threshold off a
    blurred edge's middle) plus white noise: the fit's empirical covariance against the mean
    predicted one, and the NEES (2 parameters). Measured: predicted / empirical variance
    0.99-1.01 for s_d 0.1 and 0.2 px, mean NEES 2.1-2.2; with no offset (s_d = 0) the
    prediction is 6-22 % high (the positive part of the offset's square). Bounds: 0.85-1.15,
    and 1.0-1.35 for no offset."""
    from pipeline.uncertainty import offset_covariance

    rng = np.random.default_rng(6)
    J = _half_capsule()
    n, sn = J.shape[0], 0.25
    w = 1.0 / sn**2
    Hinv = np.linalg.inv(w * J.T @ J)
    for sd in (0.0, 0.1, 0.2):
        errs, preds = [], []
        for _ in range(2000):
            e = sd * rng.normal() + sn * rng.normal(size=n)
            b = -np.linalg.solve(J.T @ J, J.T @ e)
            r = e + J @ b
            errs.append(b)
            preds.append(Hinv + offset_covariance([J], [w], [r], Hinv, np.ones(2)))
        E = np.array(errs)
        emp, pred = E.T @ E / len(E), np.mean(preds, axis=0)
        ratio = np.diag(pred) / np.diag(emp)
        nees_mean = np.mean([x @ np.linalg.solve(C, x) for x, C in zip(E, preds, strict=True)])
        print("offset", sd, "predicted / empirical", ratio, "NEES", nees_mean)
        lo, hi = (1.0, 1.35) if sd == 0.0 else (0.85, 1.15)
        assert np.all((lo < ratio) & (ratio < hi))
        if sd > 0:
            assert 1.7 < nees_mean < 2.4
            # without the term the offset's share along the cap's axis is missed
            assert Hinv[0, 0] / emp[0, 0] < 0.5


def test_refined_tip_covers_a_threshold_off_the_edge():
    """End to end (pipeline/tip.py): a rendered magnet, its masks blurred (1 px, as motion or
    defocus does) and each view thresholded at a level drawn per trial (0.5 +- 0.07: the
    threshold off the edge's middle moves every edge point of the view by ~0.18 px alike)
    plus correlated noise; the refined tip's errors against its covariance over 40 trials.
    Measured: coverage 0.975, mean NEES 3.1 (the covariance without the offset and misfit
    terms: 0.65 and 6.4).
    Bounds: coverage >= 0.85 and mean NEES 1.5-4.5 (40 trials: sd of the NEES mean ~0.4)."""
    import cv2

    from calibration import Rig
    from pipeline.fitting import linkfit_from_joints
    from pipeline.simulate.catheter import bigmag_catheter
    from pipeline.simulate.render import Renderer
    from pipeline.tip import refine_tip

    rig = Rig.load(RIG_PATH)
    cat = bigmag_catheter()
    s = np.linspace(0.0, cat.length_m, 401)
    kappa, normal = 20.0, np.array([0.0, np.cos(0.3), np.sin(0.3)])
    pts = (np.sin(kappa * s) / kappa)[:, None] * np.array([1.0, 0, 0]) + (
        (1 - np.cos(kappa * s)) / kappa
    )[:, None] * normal
    masks = Renderer(rig, cat).masks(pts, s_m=s)
    fit = linkfit_from_joints(pts[np.linspace(0, 400, 6).round().astype(int)])
    rng = np.random.default_rng(7)
    errs, covs = [], []
    for _ in range(40):
        trial = {}
        for n, m in masks.items():
            uv = rig.cameras[n].project(pts[-120:])
            x0, y0 = np.maximum(np.floor(uv.min(axis=0)).astype(int) - 30, 0)
            x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 30
            soft = cv2.GaussianBlur(m[y0:y1, x0:x1].astype(np.float32), (0, 0), 1.0)
            noise = cv2.GaussianBlur(rng.normal(size=soft.shape).astype(np.float32), (0, 0), 1.0)
            level = 0.5 + 0.07 * rng.normal()
            mm = m.copy()
            mm[y0:y1, x0:x1] = (soft + 0.05 * noise / noise.std()) > level
            trial[n] = mm
        res = refine_tip(fit, trial, rig.cameras, cat)
        errs.append(res.tip_world - pts[-1])
        covs.append(res.cov_world_m2)
    res = coverage(errs, covs)
    print(res)
    assert res["coverage"] >= 0.85
    assert 1.5 < res["nees_mean"] < 4.5


def _misfit_variance_numpy(r, window, J=None, Q=None):
    """The NumPy version of systematic_misfit_variance (before it was compiled): the
    reference, with the dense triangle K."""
    n, w = r.size, window
    k0 = max(3, _correlation_length_numpy(r))
    ks = np.arange(k0, w)
    if n < 2 * w or ks.size == 0:
        return 0.0
    g = np.array([r[:-k] @ r[k:] for k in ks])
    a = (n - ks) * (1.0 - ks / w)
    if J is not None:
        i = np.arange(n)
        K = np.maximum(0.0, 1.0 - np.abs(i[:, None] - i[None, :]) / w)
        R = np.eye(n) - Q @ J.T
        RKR = R @ K @ R.T
        a = np.array([np.trace(RKR, offset=-k) for k in ks])
    return max(float(g @ a / (a @ a)), 0.0)


def _correlation_length_numpy(r, max_lag=30, rho_min=0.05):
    c = r - r.mean()
    var = float(c @ c)
    if r.size < 8 or var <= 0:
        return 1
    for k in range(1, min(max_lag, r.size // 4) + 1):
        if float(c[:-k] @ c[k:]) / var < rho_min:
            return k
    return min(max_lag, r.size // 4) + 1


def test_compiled_misfit_variance_matches_the_dense_reference():
    """systematic_misfit_variance (compiled, O(N p) per lag) against the dense
    ``tr(S_k R K R^T)`` on white and correlated residuals, with and without the fit's
    absorption; correlation_length against its NumPy version."""
    from pipeline.uncertainty import correlation_length, systematic_misfit_variance

    rng = np.random.default_rng(12)
    J = _half_capsule()
    n = J.shape[0]
    Q = 16.0 * J @ np.linalg.inv(16.0 * J.T @ J)
    for r in (rng.normal(size=n), _ma_field(rng, n, 25, 0.3) + 0.2 * rng.normal(size=n)):
        assert correlation_length(r) == _correlation_length_numpy(r)
        got = systematic_misfit_variance(r, 25, J, Q)
        assert got == pytest.approx(_misfit_variance_numpy(r, 25, J, Q), rel=1e-9, abs=1e-15)
        got = systematic_misfit_variance(r, 25)
        assert got == pytest.approx(_misfit_variance_numpy(r, 25), rel=1e-9, abs=1e-15)
    assert systematic_misfit_variance(rng.normal(size=30), 25) == 0.0  # too short


def test_binomial_interval_closed_forms_and_coverage():
    """Clopper-Pearson: all k = n seen gives the lower bound (alpha / 2)^(1 / n) (40 of 40:
    91.2 %), none the mirror image; intervals mirror (k <-> n - k); exact, so over repeated
    draws they hold the true proportion at least 95 % of the time (Monte Carlo at p = 0.95,
    n = 40: the probability of every k weighted by the binomial)."""
    from scipy.stats import binom

    from pipeline.uncertainty import binomial_interval

    assert binomial_interval(40, 40)[0] == pytest.approx(0.025 ** (1 / 40), rel=1e-9)
    assert binomial_interval(40, 40) == (pytest.approx(0.9119, abs=1e-4), 1.0)
    assert binomial_interval(0, 40)[1] == pytest.approx(1 - 0.025 ** (1 / 40), rel=1e-9)
    lo, hi = binomial_interval(36, 40)
    lo2, hi2 = binomial_interval(4, 40)
    assert (lo, hi) == (pytest.approx(1 - hi2), pytest.approx(1 - lo2))
    held = sum(
        binom.pmf(k, 40, 0.95)
        for k in range(41)
        if binomial_interval(k, 40)[0] <= 0.95 <= binomial_interval(k, 40)[1]
    )
    assert held >= 0.95
    with pytest.raises(ValueError, match="k=5, n=4"):
        binomial_interval(5, 4)


def test_validate_imaging_reports_the_coverage_interval():
    from pipeline.validate import imaging as vi

    rows = []
    for i, e in enumerate([0.01, 0.01, 0.05]):  # NEES 1, 1, 25 against 0.01 mm per axis
        rows.append({"frame": str(i), "estimator": "vision", "status": "ok", "reason": "",
                     "err_x_mm": repr(e), "err_y_mm": "0.0", "err_z_mm": "0.0",
                     "err_mm": repr(e), **{f"tip_std_{a}_mm": "0.01" for a in "xyz"}})  # fmt: skip
    m = vi.frame_metrics(rows)
    assert m["coverage_95"] == pytest.approx(2 / 3)
    from pipeline.uncertainty import binomial_interval

    assert m["coverage_95_interval"] == pytest.approx(binomial_interval(2, 3))
    assert vi._coverage_cell(m) == "67 % (9-99)"


def test_length_term_against_monte_carlo():
    """pipeline/uncertainty.py length_covariance: each trial's tip error is the covariance's
    own (C) plus an unknown error d along the magnet's axis u (std k s_a, s_a^2 = u^T C u: a
    cap pulled along its axis, which no outline residual shows), and the body's length from
    the known base measures the along-axis error with the body's own error (std s_a). The
    predicted along-axis variance against the empirical one, and the coverage. Measured
    (4000 trials): predicted / empirical 1.12 and 1.01 for k = 2 and 5, coverage 0.89-0.91
    and mean NEES 3.9-4.0 (without the term 0.56 / 0.27 and 11 / 53); for k = 0 the positive
    part adds 2 phi(1) 2 s_a^2 = 0.968 s_a^2 (closed form). Across the axis nothing changes."""
    from pipeline.uncertainty import length_covariance

    rng = np.random.default_rng(11)
    u = np.array([0.3, -0.4, 0.866])
    u /= np.linalg.norm(u)
    A = rng.normal(size=(3, 3)) * 3e-6
    C = A @ A.T + 1e-12 * np.eye(3)
    s_a = np.sqrt(u @ C @ u)
    n = 4000
    for k in (0.0, 2.0, 5.0):
        e = rng.multivariate_normal(np.zeros(3), C, size=n) + k * s_a * rng.normal(size=(n, 1)) * u
        length_residual = e @ u + s_a * rng.normal(size=n)
        preds = [C + length_covariance(r, u, C) for r in length_residual]
        added = np.mean(preds, axis=0) - C
        # only along the axis
        assert np.allclose(added, (u @ added @ u) * np.outer(u, u), rtol=0, atol=1e-6 * s_a**2)
        ratio = (u @ C @ u + u @ added @ u) / np.mean((e @ u) ** 2)
        res, before = coverage(list(e), preds), coverage(list(e), [C] * n)
        print("length term", k, "ratio", ratio, res["coverage"], res["nees_mean"])
        if k == 0.0:
            # E[(l^2 - 2 s^2)_+] for l ~ N(0, 2 s^2): 2 s^2 * 2 phi(1)
            closed = 1.0 + 4.0 * np.exp(-0.5) / np.sqrt(2.0 * np.pi)
            assert ratio == pytest.approx(closed, abs=0.08)
            assert res["coverage"] >= before["coverage"]
        else:
            assert 0.9 < ratio < 1.25
            assert res["coverage"] >= 0.85 and before["coverage"] < 0.6
            assert res["nees_mean"] < 4.5 < before["nees_mean"]
    # a missing stretch: the same variance on every axis; nothing below the tip's own
    assert np.allclose(
        length_covariance(1e-3, u, C, isotropic=True), (1e-6 - 2 * s_a**2) * np.eye(3)
    )
    assert np.all(length_covariance(0.5 * s_a, u, C) == 0.0)


def _pool_trial(rng, frames, tau2, v, sudden=None, pooled=True):
    """One sequence: each frame's tip error is the covariance's own (C0) plus u alpha_i, with
    alpha_i ~ N(0, tau2) the nuisance (a persistent variance, not one value), measured in the
    frame by a ~ alpha_i + N(0, v): the raw estimate ``a^2 / v - 1`` with the unit v u u^T,
    as pipeline/tip.py gives a view's offset. ``sudden``: (first, last, alpha) frames whose
    nuisance is that large (a tool entering). Returns the NEES and the added variance along u
    per frame (units of v)."""
    from pipeline.uncertainty import Nuisance, NuisancePool, own_terms

    u = np.array([0.0, 0.6, 0.8])
    sd0 = np.array([2e-6, 3e-6, 1e-6])
    C0 = np.diag(sd0**2)
    unit = 1e-12 * v * np.outer(u, u)
    pool = NuisancePool()
    alpha = np.sqrt(tau2) * rng.normal(size=frames)
    if sudden is not None:
        alpha[sudden[0] : sudden[1] + 1] = sudden[2]
    a = alpha + np.sqrt(v) * rng.normal(size=frames)
    e = rng.normal(size=(frames, 3)) * sd0 + 1e-6 * alpha[:, None] * u  # alpha in um
    out, added = [], []
    for i in range(frames):
        t = (Nuisance("offset:top", a[i] ** 2 / v - 1.0, np.sqrt(2.0), unit),)
        C = C0 + own_terms(t)
        if pooled:
            C = pool.covariance(C, t)
        out.append(nees(e[i], C))
        added.append(float(u @ (C - C0) @ u) / (1e-12 * v))
    return np.array(out), np.array(added)


def test_nuisance_pool_against_monte_carlo():
    """pipeline/uncertainty.py NuisancePool over sequences of 40 frames (1000 sequences): the
    added variance and the NEES, pooled and per frame (``max(x, 0)``). Without a nuisance
    (tau2 = 0) one frame's positive part adds 2 phi(1) = 0.484 v (closed form), the pooled one
    0.33 v (measured: 0.19 v from the mean's positive part, the rest from frames whose own
    estimate passes 3 null sds), NEES 2.9. With a persistent nuisance that one frame cannot
    tell from noise (tau2 = 2 v; its estimate's sd ~4 v) the pooled covariance covers 95 %
    (NEES 2.95; per frame 93.5 %, NEES 3.2). A sudden nuisance (frames 20-25, 8 sqrt(v))
    keeps each frame's own estimate: 96 % of those frames covered."""
    rng = np.random.default_rng(13)
    v, F, n = 1.0, 40, 1000
    own_added, pooled_added, pooled_nees, own_nees = [], [], [], []
    for _ in range(n // 2):
        ne, ad = _pool_trial(rng, F, 0.0, v)
        pooled_nees.append(ne)
        pooled_added.append(ad)
        ne, ad = _pool_trial(rng, F, 0.0, v, pooled=False)
        own_nees.append(ne)
        own_added.append(ad)
    own_mean, pooled_mean = float(np.mean(own_added)), float(np.mean(pooled_added))
    print("null: added", own_mean, pooled_mean, "NEES", np.mean(own_nees), np.mean(pooled_nees))
    assert own_mean == pytest.approx(2.0 * np.exp(-0.5) / np.sqrt(2.0 * np.pi), abs=0.03)
    assert pooled_mean < 0.8 * own_mean
    assert np.mean(own_nees) < np.mean(pooled_nees) < 3.2
    ne = np.concatenate([_pool_trial(rng, F, 2.0 * v, v)[0] for _ in range(n // 2)])
    cover = float(np.mean(ne <= CHI2_3_95))
    print("tau2 = 2v: coverage", cover, "NEES", ne.mean())
    assert 0.93 <= cover <= 0.97 and 2.7 < ne.mean() < 3.3
    ne = np.array([_pool_trial(rng, F, 0.0, v, sudden=(20, 25, 8.0))[0] for _ in range(n // 2)])
    sudden_cover = float(np.mean(ne[:, 20:26] <= CHI2_3_95))
    print("sudden: coverage", sudden_cover)
    assert sudden_cover > 0.93


def test_nuisance_pool_first_frame_and_own_terms():
    """The first frame of a pool is its own estimate (the per-frame covariance, unchanged); a
    nuisance's running mean follows its raw values, negative ones included; a non-finite
    value is skipped; alpha outside (0, 1] is refused."""
    from pipeline.uncertainty import Nuisance, NuisancePool, own_terms

    U = np.diag([1.0, 2.0, 3.0])
    pool = NuisancePool(alpha=0.5, own_sigmas=3.0)
    t1 = (Nuisance("k", 2.0, 1.0, U), Nuisance("z", -1.0, 1.0, U))
    C = np.eye(3) + own_terms(t1)
    assert np.allclose(own_terms(t1), 2.0 * U)
    assert np.allclose(pool.covariance(C, t1), C)
    # mean 0.5 * 2 + 0.5 * (-1) = 0.5; the own -1 is not significant
    assert np.allclose(pool.update((Nuisance("k", -1.0, 1.0, U),)), 0.5 * U)
    # a significant own estimate (5 > 3 sds) takes over the mean (0.5 * 0.5 + 0.5 * 5)
    assert np.allclose(pool.update((Nuisance("k", 5.0, 1.0, U),)), 5.0 * U)
    assert np.allclose(pool.update((Nuisance("k", float("nan"), 1.0, U),)), 0.0)
    with pytest.raises(ValueError):
        NuisancePool(alpha=0.0)


def test_jitter_excess_of_a_jittered_line_and_of_an_arc():
    """pipeline/uncertainty.py jitter_excess_m (the length term's body length,
    pipeline/vision.py _length_residual): a straight 50 mm line sampled every 0.5 mm with 5 um
    of jitter across it is longer than 50 mm by ~sum (d_perp)^2 / (2 ds) (here 10 um), and
    the 3-sample mean takes most of that out (measured 8.8 of 9.9 um: the mean keeps some
    jitter); an exact arc of radius R is shortened by the mean by L ds^2 /
    (3 R^2) (closed form), the bias it trades for the jitter's."""
    from pipeline.uncertainty import jitter_excess_m

    rng = np.random.default_rng(3)
    s = np.arange(0.0, 0.05 + 1e-12, 5e-4)
    line = np.column_stack([s, np.zeros_like(s), np.zeros_like(s)])
    excess, removed = [], []
    for _ in range(200):
        P = line.copy()
        P[1:-1, 1:] += 5e-6 * rng.normal(size=(len(s) - 2, 2))
        plain = np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1))
        excess.append(plain - 0.05)
        removed.append(jitter_excess_m(P))
    excess, removed = np.mean(excess), np.mean(removed)
    print("line: plain excess", excess, "removed", removed)
    # per segment E|d_perp|^2 = 2 axes x 2 sigma^2 (two samples' jitter), over 2 ds
    assert excess == pytest.approx((len(s) - 1) * 4 * (5e-6) ** 2 / (2 * 5e-4), rel=0.15)
    assert 0.6 * excess < removed < excess
    R, ds = 0.024, 5e-4
    a = np.arange(0.0, 0.05 + 1e-12, ds) / R
    arc = R * np.column_stack([np.sin(a), 1.0 - np.cos(a), np.zeros_like(a)])
    L = np.sum(np.linalg.norm(np.diff(arc, axis=0), axis=1))
    assert jitter_excess_m(arc) == pytest.approx(L * ds**2 / (3 * R**2), rel=0.1)
    assert jitter_excess_m(arc[:2]) == 0.0
