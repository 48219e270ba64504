"""Link fitter against analytic references: tubes sampled around known arcs (thesis §2.5, §2.6)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.config import FittingConfig
from pipeline.fitting import (
    JointMovingAverage,
    circle_through,
    fit_circle,
    fit_links,
    fit_links_thesis,
    linkfit_from_joints,
    menger_curvature,
    moving_average,
    tip_parameters,
)
from pipeline.kinematics import joints_from_theta
from pipeline.types import Cloud

L_M = 0.05
R_BODY = 0.001
T_WB = np.array([[0.0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1]])


def planar_centerline(segments, plane_deg=0.0, ds=2e-5):
    """Base at the origin, tangent +x; pieces (length m, curvature 1/m) bending in one plane."""
    n = np.array([0.0, np.cos(np.radians(plane_deg)), np.sin(np.radians(plane_deg))])
    e = np.array([1.0, 0.0, 0.0])
    th, p, pts, s = 0.0, np.zeros(3), [np.zeros(3)], [0.0]
    for length, k in segments:
        for _ in range(round(length / ds)):
            tm = np.cos(th + 0.5 * k * ds) * e + np.sin(th + 0.5 * k * ds) * n
            p = p + ds * tm
            th += k * ds
            pts.append(p.copy())
            s.append(s[-1] + ds)
    return np.array(s), np.array(pts)


def tube_cloud(s, C, radius_fn, spacing, seed=0):
    """Jittered grid points inside a tube around centerline C (flat end caps): a carved-like cloud."""
    rng = np.random.default_rng(seed)
    lo, hi = C.min(0) - 4e-3, C.max(0) + 4e-3
    G = np.stack(
        np.meshgrid(*[np.arange(lo[i], hi[i], spacing) for i in range(3)], indexing="ij"), -1
    )
    G = G.reshape(-1, 3) + rng.uniform(-spacing / 2, spacing / 2, (G.size // 3, 3))
    d, j = cKDTree(C).query(G, distance_upper_bound=4e-3)
    ok = np.isfinite(d)
    G, d, j = G[ok], d[ok], j[ok]
    t0 = (C[1] - C[0]) / np.linalg.norm(C[1] - C[0])
    t1 = (C[-1] - C[-2]) / np.linalg.norm(C[-1] - C[-2])
    cap0 = (j == 0) & ((G - C[0]) @ t0 < 0)
    cap1 = (j == len(C) - 1) & ((G - C[-1]) @ t1 > 0)
    return G[(d <= radius_fn(s[j])) & ~cap0 & ~cap1]


def arc_cloud(bend_deg, plane_deg=30.0, spacing=3e-4, seed=0):
    k = np.radians(bend_deg) / L_M
    s, C = planar_centerline([(L_M, k)], plane_deg)
    return s, C, tube_cloud(s, C, lambda s: np.full_like(s, R_BODY), spacing, seed)


def rel_err_pct(est, ref):
    return 100.0 * abs(est - ref) / ref


# ------------------------------------------------------------------------------------- helpers


def test_circle_helpers_match_analytic_circle():
    R, c0 = 0.0476, np.array([0.01, -0.02, 0.03])
    e1, e2 = np.array([1.0, 0, 0]), np.array([0, 0.6, 0.8])
    a = np.linspace(0.1, 1.2, 9)
    P = c0 + R * (np.outer(np.cos(a), e1) + np.outer(np.sin(a), e2))
    c, r = circle_through(P[0], P[4], P[8])
    assert r == pytest.approx(R, rel=1e-10) and np.allclose(c, c0, atol=1e-12)
    assert menger_curvature(P[0], P[4], P[8]) == pytest.approx(1 / R, rel=1e-10)
    assert menger_curvature(np.zeros(3), np.array([1.0, 0, 0]), np.array([2.0, 0, 0])) == 0.0
    noisy = P + np.random.default_rng(1).normal(0, 1e-6, P.shape)
    _cf, n, rf, _rms = fit_circle(noisy)
    assert rf == pytest.approx(R, rel=2e-3) and abs(n @ np.cross(e1, e2)) == pytest.approx(
        1, abs=1e-3
    )


def test_tip_parameters_follow_fig_2_10():
    # tip 30 mm along the insertion axis, 10 mm off it towards world +z: alpha = 90 deg
    x, d, a = tip_parameters(np.array([0.03, 0.0, 0.01]), np.zeros(3), T_WB)
    assert (x, d, a) == pytest.approx((0.03, 0.01, np.pi / 2))
    x, d, a = tip_parameters(np.array([0.02, -0.005, 0.0]), np.zeros(3), T_WB)
    assert (x, d, a) == pytest.approx((0.02, 0.005, np.pi))


def test_theta_uses_the_prbm_convention():
    theta = np.array([[0.1, -0.2], [0.05, 0.3], [-0.2, 0.1]])
    J = joints_from_theta(theta, np.full(3, 0.01), T_WB)
    fit = linkfit_from_joints(J, T_WB)
    assert np.allclose(fit.theta, theta, atol=1e-12)


# ------------------------------------------------------------------------- protocol A (arcs)


def test_a1_sixty_degree_arc_radius_from_all_joints():
    _s, C, P = arc_cloud(60.0)
    fit = fit_links(Cloud(P, 3e-4), FittingConfig(n_links=7), T_WB)
    R = L_M / np.radians(60.0)
    assert rel_err_pct(1 / fit.curvature_global_per_m, R) <= 0.5
    # thesis Tab. 3.1: triples up to 10% off
    assert np.max(np.abs(1 / fit.curvature_triple_per_m - R)) / R <= 0.10
    # joints lie on the true centerline, base and tip at its ends, and the chain has the body's length
    d, _ = cKDTree(C).query(fit.joints_world)
    assert d.max() <= 1.5e-4
    assert np.linalg.norm(fit.joints_world[0] - C[0]) <= 2e-4
    assert np.linalg.norm(fit.tip_world - C[-1]) <= 2e-4
    assert fit.length_m == pytest.approx(L_M, abs=5e-4)
    # the published algorithm, same cloud: a worse radius (its line is pulled outward)
    th = fit_links_thesis(P, 7, L_M, T_WB)
    assert rel_err_pct(1 / th.curvature_global_per_m, R) > rel_err_pct(
        1 / fit.curvature_global_per_m, R
    )


def test_a2_radius_over_bends():
    errs_joints, errs_centerline = [], []
    for i, bend_deg in enumerate((20.0, 90.0, 180.0)):
        _s, _C, P = arc_cloud(bend_deg, plane_deg=70.0, seed=2 + i)
        fit = fit_links(P, FittingConfig(n_links=7), T_WB)
        R = L_M / np.radians(bend_deg)
        errs_joints.append(rel_err_pct(1 / fit.curvature_global_per_m, R))
        # the dense centerline is found to be a single arc
        assert fit.segment_curvature_per_m.size == 1
        errs_centerline.append(rel_err_pct(fit.segment_curvature_per_m[0], 1 / R))
    # issue target: mean radius error <= 0.5% (thesis 1.2 +/- 0.86% over 10..60 deg)
    assert np.mean(errs_centerline) <= 0.5, errs_centerline
    assert np.max(errs_joints) <= 1.0, errs_joints


def test_a2_noise_shifts_joints_less_than_half_the_thesis():
    _s, _C, P = arc_cloud(60.0, plane_deg=50.0, seed=3)
    cfg = FittingConfig(n_links=7)
    f0 = fit_links(P, cfg, T_WB)
    rng = np.random.default_rng(4)
    for frac, thesis_mm in ((0.1, 0.07), (0.5, 0.2), (0.9, 0.38)):
        a = frac * R_BODY
        Pn = P.copy()
        Pn[:, :2] += rng.uniform(-a, a, (len(P), 2))  # thesis .2.5: uniform noise on x and y
        f = fit_links(Pn, cfg, T_WB)
        shift_mm = 1e3 * np.linalg.norm(f.joints_world - f0.joints_world, axis=1).mean()
        assert shift_mm <= 0.5 * thesis_mm, (frac, shift_mm)


def test_a3_two_curvatures_found_without_a_person():
    s, C = planar_centerline([(0.015, 0.0), (0.015, 100.0), (0.015, 200.0)], plane_deg=20.0)
    P = tube_cloud(s, C, lambda s: np.full_like(s, R_BODY), 3e-4, seed=5)
    fit = fit_links(P, FittingConfig(n_links=19), T_WB)
    assert fit.break_s_m.size == 2
    # located to within the centerline's smoothing half-width (3 mm)
    assert np.allclose(fit.break_s_m, [0.015, 0.030], atol=3e-3)
    assert abs(fit.segment_curvature_per_m[0]) <= 3.0
    assert abs(fit.segment_curvature_per_m[1] - 100.0) <= 3.0
    assert abs(fit.segment_curvature_per_m[2] - 200.0) <= 3.0
    assert fit.curvature_breaks.size == 2


def test_magnet_tip_and_outliers():
    # body arc then a straight 5 mm magnet of 3 mm radius; 2% of the body's points thrown 3-6 mm
    # off (what filtering leaves is far less; the fitter trims them against the tube)
    s, C = planar_centerline([(0.045, np.radians(80) / 0.045), (0.005, 0.0)], plane_deg=-40.0)
    P = tube_cloud(s, C, lambda s: np.where(s > 0.045, 0.003, R_BODY), 3e-4, seed=6)
    rng = np.random.default_rng(7)
    j = cKDTree(C).query(P)[1]
    idx = rng.choice(np.flatnonzero(s[j] < 0.04), len(P) // 50, replace=False)
    tang = np.gradient(C, axis=0)[j[idx]]
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    off = rng.normal(size=(idx.size, 3))
    off -= np.einsum("ij,ij->i", off, tang)[:, None] * tang  # across the body
    off *= rng.uniform(3e-3, 6e-3, (idx.size, 1)) / np.linalg.norm(off, axis=1, keepdims=True)
    out = P[idx] + off
    cfg = FittingConfig(n_links=6, magnet_length_m=0.005)
    clean = fit_links(P, cfg, T_WB)
    # thesis protocol B2 targets: x and d within 0.5%, alpha within 0.3 deg
    x, d, a = tip_parameters(C[-1], C[0], T_WB)
    assert rel_err_pct(clean.tip_x_m, x) <= 0.5 and rel_err_pct(clean.tip_d_m, d) <= 0.5
    assert abs(np.degrees(clean.tip_alpha_rad - a)) <= 0.3
    assert np.linalg.norm(clean.tip_world - C[-1]) <= 2e-4
    fit = fit_links(np.vstack([P, out]), cfg, T_WB)
    assert np.linalg.norm(fit.tip_world - C[-1]) <= 2.5e-4
    assert np.abs(fit.joints_world - clean.joints_world).max() <= 2e-4


def test_magnet_placed_by_centroid_with_a_catheter():
    # the same catheter passed in: the magnet is found where the cloud widens and placed on
    # the body's end through its centroid (magnet_fit="centroid", the default)
    from pipeline.types import Catheter

    cat = Catheter(0.05, R_BODY, 0.005, 0.003, 0.1, 0.004, 0.001, 5e-5)
    s, C = planar_centerline([(0.045, np.radians(70) / 0.045), (0.005, 0.0)], plane_deg=60.0)
    P = tube_cloud(s, C, lambda s: np.where(s > 0.045, 0.003, R_BODY), 3e-4, seed=9)
    fit = fit_links(P, FittingConfig(n_links=6), T_WB, cat)
    assert np.linalg.norm(fit.tip_world - C[-1]) <= 2e-4
    assert fit.length_m == pytest.approx(0.05, abs=5e-4)
    cyl = fit_links(P, FittingConfig(n_links=6, magnet_fit="cylinder"), T_WB, cat)
    assert np.linalg.norm(fit.tip_world - C[-1]) < np.linalg.norm(cyl.tip_world - C[-1])


def test_automatic_number_of_links_meets_its_tolerance():
    _s, _C, P = arc_cloud(120.0, seed=8)
    cfg = FittingConfig(n_links="auto", auto_tolerance_m=2e-4)
    fit = fit_links(P, cfg, T_WB)
    n = fit.theta.shape[0]
    # a chord of an arc of radius R and length l departs from it by R (1 - cos(l / 2R))
    R = L_M / np.radians(120.0)
    sag = lambda n: R * (1 - np.cos(L_M / n / (2 * R)))  # noqa: E731
    assert sag(n) <= 2.5e-4 and sag(n - 1) > 1.5e-4


def test_bad_input_raises_clear_errors():
    with pytest.raises(ValueError, match="at least"):
        fit_links(np.zeros((3, 3)), FittingConfig(), T_WB)
    with pytest.raises(ValueError, match="base"):
        fit_links(np.random.default_rng(0).uniform(0.02, 0.03, (500, 3)), FittingConfig(), T_WB)
    with pytest.raises(ValueError, match="shape"):
        fit_links(np.zeros((10, 2)), FittingConfig(), T_WB)


# ----------------------------------------------------------------------------- moving average


def test_moving_average_causal_and_centred_match_numpy_references():
    x = np.random.default_rng(0).normal(size=(11, 2))
    c = moving_average(x, 4, "causal")
    assert np.allclose(c[5], x[2:6].mean(0)) and np.allclose(c[1], x[:2].mean(0))
    m = moving_average(x, 4, "centred")  # MATLAB movmean(x, 4): 2 before, 1 after
    assert np.allclose(m[5], x[3:7].mean(0)) and np.allclose(m[0], x[:2].mean(0))
    m3 = moving_average(x, 3, "centred")
    assert np.allclose(m3[5], x[4:7].mean(0)) and np.allclose(m3[10], x[9:].mean(0))


def test_joint_moving_average_reduces_jitter_of_fits():
    theta = np.array([[0.0, 0.1], [0.05, 0.1], [0.0, 0.1]])
    J = joints_from_theta(theta, np.full(3, 0.015), T_WB)
    rng = np.random.default_rng(1)
    fits = [linkfit_from_joints(J + rng.normal(0, 1e-4, J.shape), T_WB) for _ in range(40)]
    for mode in ("causal", "centred"):
        out = JointMovingAverage(4, mode, T_WB).filter(fits)
        raw = np.mean([np.linalg.norm(f.tip_world - J[-1]) for f in fits])
        avg = np.mean([np.linalg.norm(f.tip_world - J[-1]) for f in out[4:-4]])
        assert avg < 0.7 * raw
    ma = JointMovingAverage(2, "causal", T_WB)
    ma.update(fits[0])
    assert np.allclose(
        ma.update(fits[1]).joints_world, 0.5 * (fits[0].joints_world + fits[1].joints_world)
    )


def test_compiled_march_matches_numpy_reference():
    # fit_links runs the numba march; the NumPy one (march_reference) is its reference: same joints on
    # a bent tube with a wide magnet and stray points, with and without the tube constraint
    from pipeline.fitting.kernels import march_nb
    from pipeline.fitting.march_reference import march_reference

    s, C = planar_centerline([(0.045, np.radians(80) / 0.045), (0.005, 0.0)], plane_deg=-40.0)
    P = tube_cloud(s, C, lambda s: np.where(s > 0.045, 0.003, R_BODY), 3e-4, seed=6)
    rng = np.random.default_rng(8)
    P = np.vstack([P, C[rng.integers(0, len(C), 40)] + rng.normal(0, 2e-3, (40, 3))])
    u = np.array([1.0, 0.0, 0.0])
    for tube_r in (0.0, 1.8 * R_BODY):
        ref = march_reference(P, C[0], u, 0.0025, 4, 2.5, 0.055, tube_r)
        got = march_nb(P, C[0].copy(), u, 0.0025, 4, 2.5, 0.055, tube_r)
        assert ref.shape[0] >= 15 and got.shape == ref.shape
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)


@pytest.mark.parametrize("seed", range(6))
def test_compiled_projection_matches_kdtree_reference(seed):
    # fit_links projects with the pruned compiled search; the cKDTree one (project_reference) is its
    # reference: the same nearest sample for every point, the same arc length and distance,
    # on helices whose turns come back near each other (the bound must not skip a turn)
    from pipeline.fitting.centerline_fit import project
    from pipeline.fitting.centerline_reference import project_reference
    from pipeline.fitting.march import densify

    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, rng.uniform(1.0, 8.0), rng.integers(5, 40))
    V = 0.02 * np.column_stack([np.cos(t), np.sin(t), 0.05 * t])
    samples, s_smp, tng = densify(V, rng.uniform(1e-4, 5e-4), 1e-3)
    P = V[rng.integers(0, len(V), 2000)] + rng.normal(0.0, 3e-3, (2000, 3))
    P = np.vstack([P, rng.uniform(-0.03, 0.03, (200, 3))])  # far from the curve, any order
    s_ref, d_ref, j_ref = project_reference(P, samples, s_smp, tng)
    s_nb, d_nb, j_nb = project(P, samples, s_smp, tng)
    # the same nearest samples and the same arithmetic after them: equal to the bit (the
    # fitter's end detection counts grid-quantised arc lengths in bins, so a last-bit change
    # can move a bin edge)
    np.testing.assert_array_equal(j_nb, j_ref)
    np.testing.assert_array_equal(s_nb, s_ref)
    np.testing.assert_array_equal(d_nb, d_ref)


@pytest.mark.parametrize("seed", range(4))
def test_compiled_local_quadratic_matches_numpy_reference(seed):
    # fit_links' local quadratic fit, compiled, against the NumPy one (one weight matrix):
    # the same fit to rounding on a noisy bent tube whose arc lengths run past both ends of
    # the knot range
    from pipeline.fitting.centerline_fit import local_quadratic
    from pipeline.fitting.centerline_reference import local_quadratic_reference

    s, C = planar_centerline([(0.02, 0.0), (0.03, 40.0)], plane_deg=30.0)
    P = tube_cloud(s, C, lambda s: np.full_like(s, R_BODY), 3e-4, seed=seed)
    rng = np.random.default_rng(seed)
    s_pts = P[:, 0] + rng.normal(0, 2e-4, len(P))  # a rough arc-length coordinate
    lo, hi = 0.002 + 1e-3 * seed, 0.045
    for h in (0.003, 0.0015):
        ref = local_quadratic_reference(s_pts, P, lo, hi, 5e-4, h)
        knots, C, D = local_quadratic(s_pts, P, lo, hi, 5e-4, h)
        np.testing.assert_array_equal(knots, ref[0])
        np.testing.assert_allclose(C, ref[1], rtol=0, atol=1e-14)
        np.testing.assert_allclose(D, ref[2], rtol=0, atol=1e-10)
    # continuous in the points: moving one point by 1e-9 m moves the fit by far less
    knots, C0, _ = local_quadratic(s_pts, P, lo, hi, 5e-4, 0.003)
    s_pts[len(P) // 2] += 1e-9
    _, C1, _ = local_quadratic(s_pts, P, lo, hi, 5e-4, 0.003)
    assert np.abs(C1 - C0).max() < 1e-11


def test_compiled_group_median_equals_lexsort_reference():
    # the per-knot upper median of the fitter's trimming, compiled, against the lexsort one:
    # equal values with ties (grid-quantised distances) and empty groups
    from pipeline.fitting.centerline_reference import group_upper_median_reference
    from pipeline.fitting.kernels import group_upper_median_nb

    rng = np.random.default_rng(4)
    for n in (1, 7, 120):
        g = rng.integers(0, n, 3000)
        g = g[g % 5 != 3] if n > 5 else g  # some groups empty
        d = np.round(rng.uniform(0, 2e-3, g.size), 4)  # many ties
        c_ref, m_ref = group_upper_median_reference(g, d, n)
        c_nb, m_nb = group_upper_median_nb(g, d, n)
        np.testing.assert_array_equal(c_nb, c_ref)
        np.testing.assert_array_equal(m_nb, m_ref)


def test_compiled_circle_radius_matches_fit_circle():
    # the fitter's curvatures take the radius from the compiled fit; fit_circle (NumPy) is its
    # reference: the same radius to rounding on arcs in random planes, inf for collinear points
    from pipeline.fitting.geometry import circle_radius

    rng = np.random.default_rng(9)
    for _ in range(100):
        k, R = int(rng.integers(3, 120)), rng.uniform(0.005, 0.5)
        th = rng.uniform(0.0, rng.uniform(0.5, 6.0), k)
        P = np.column_stack([R * np.cos(th), R * np.sin(th), np.zeros(k)])
        P += rng.normal(0.0, 1e-3 * R, P.shape)
        P = P @ np.linalg.qr(rng.normal(size=(3, 3)))[0].T + rng.normal(size=3)
        r_ref = fit_circle(P)[2]
        assert circle_radius(P) == pytest.approx(r_ref, rel=1e-9)
    line = np.outer(np.linspace(0.0, 0.05, 12), [1.0, 2.0, 3.0])
    assert np.isinf(fit_circle(line)[2]) and np.isinf(circle_radius(line))


def test_compiled_piecewise_linear_equals_numpy_reference():
    # the curvature breaks' dynamic programme, compiled, against the NumPy one: the same splits
    # and SSE (to the bit) for every number of pieces, with ties (rounded data)
    from pipeline.fitting.segments import piecewise_linear_all
    from pipeline.fitting.segments_reference import piecewise_linear_all_reference

    rng = np.random.default_rng(2)
    for t in range(60):
        n = int(rng.integers(5, 121))
        x = np.sort(rng.uniform(0.0, 0.05, n))
        y = np.cumsum(rng.normal(0.0, 0.05, n))
        if t % 3 == 0:
            y = np.round(y, 2)
        m, min_len = int(rng.integers(1, 6)), int(rng.integers(1, 8))
        sse, bounds = piecewise_linear_all(x, y, m, min_len)
        sse_ref, bounds_ref = piecewise_linear_all_reference(x, y, m, min_len)
        assert bounds == bounds_ref
        np.testing.assert_array_equal(sse, sse_ref)


def test_compiled_end_offsets_match_numpy_reference():
    # step 4a of fit_links (the ends' lateral offsets), compiled, against the NumPy one
    from pipeline.fitting.centerline_reference import end_offsets_reference
    from pipeline.fitting.kernels import end_offsets_nb

    rng = np.random.default_rng(5)
    knots = np.linspace(0.0, 0.05, 101)
    C = np.column_stack([knots, 0.002 * np.sin(40 * knots), np.zeros_like(knots)])
    D = np.gradient(C, knots, axis=0)
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    sk = rng.uniform(-0.001, 0.051, 3000)
    Pk = np.column_stack([np.interp(sk, knots, C[:, a]) for a in range(3)])
    Pk += rng.normal(0.0, 3e-4, Pk.shape) + np.array([0.0, 2e-4, -1e-4])  # an offset to find
    for s0, s1, min_points in ((0.0, 0.05, 8), (0.001, 0.049, 8), (0.0, 0.05, 10_000)):
        ref = end_offsets_reference(sk, Pk, knots, C, D, s0, s1, 0.003, min_points)
        got = end_offsets_nb(sk, Pk, knots, C, D, s0, s1, 0.003, min_points)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-15)
