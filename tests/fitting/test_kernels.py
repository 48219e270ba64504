"""The fitter's compiled steps against their NumPy references (pipeline/fitting/*_reference.py):
the ends from point densities, the arc-length order without a sort, and a whole trimming pass."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import FittingConfig
from pipeline.fitting.centerline_fit import _trim_params, _trim_pass, project
from pipeline.fitting.centerline_reference import trim_pass_reference
from pipeline.fitting.ends import ramp_end
from pipeline.fitting.ends_reference import ramp_end_reference
from pipeline.fitting.kernels_centerline import order_by_sample_nb
from pipeline.fitting.march import densify
from pipeline.types import Catheter


def _bent_tube(rng, n=3000, radius=1e-3, wide_from=0.045, wide_r=3e-3):
    """Points in a tube around a planar arc of 50 mm (s, points), wider over its last 5 mm
    (a magnet), a few points thrown off it."""
    s = rng.uniform(0.0, 0.05, n)
    k = 20.0  # 1/m
    C = np.column_stack([np.sin(k * s) / k, (1 - np.cos(k * s)) / k, np.zeros(n)])
    r = np.where(s > wide_from, wide_r, radius) * np.sqrt(rng.uniform(0, 1, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    N = np.column_stack([-np.sin(k * s), np.cos(k * s), np.zeros(n)])
    B = np.array([0.0, 0.0, 1.0])
    P = C + r[:, None] * (np.cos(phi)[:, None] * N + np.sin(phi)[:, None] * B)
    out = rng.choice(n, n // 100, replace=False)
    P[out] += rng.normal(0.0, 3e-3, (out.size, 3))
    return s, P


@pytest.mark.parametrize("seed", range(3))
def test_compiled_ramp_end_matches_numpy_reference(seed):
    rng = np.random.default_rng(seed)
    for n in (0, 1, 3, 40, 5000):
        v = np.sort(rng.normal(0.0, 0.01, n) + rng.uniform(0.0, 0.05, n))
        for margin, window, span in ((1.5e-3, 2e-3, None), (0.0, 2e-3, 3e-3), (1e-3, 1e-3, 1e-4)):
            for low in (True, False):
                got = ramp_end(v, margin, window, low, span)
                ref = ramp_end_reference(v, margin, window, low, span)
                if n == 0:
                    assert np.isnan(got) and np.isnan(ref)
                else:  # the same steps, the sums in another order
                    assert got == pytest.approx(ref, rel=0, abs=1e-14)


def test_order_by_sample_is_the_stable_argsort():
    rng = np.random.default_rng(3)
    m = 200
    j = rng.integers(0, m, 4000)
    s = j * 2.5e-4 + rng.uniform(-2e-4, 2e-4, j.size)  # overlapping neighbours: inversions
    np.testing.assert_array_equal(order_by_sample_nb(s, j, m), np.argsort(s, kind="stable"))
    # far from sorted by sample (the fallback)
    j = rng.integers(0, m, 4000)
    s = rng.uniform(0.0, 1.0, j.size)
    np.testing.assert_array_equal(order_by_sample_nb(s, j, m), np.argsort(s, kind="stable"))


@pytest.mark.parametrize(
    "catheter", [None, Catheter(0.05, 1e-3, 0.005, 3e-3, 0.1, 4e-3, 1e-3, 5e-5)]
)
def test_compiled_trim_pass_matches_numpy_reference(catheter):
    rng = np.random.default_rng(5)
    _s_true, P = _bent_tube(rng)
    cfg = FittingConfig()
    k = 20.0
    t = np.linspace(-0.002, 0.052, 23)  # a coarse chain along the arc, as the march leaves it
    chain = np.column_stack([np.sin(k * t) / k, (1 - np.cos(k * t)) / k, np.zeros_like(t)])
    samples = densify(chain, cfg.centerline_step_m / 4, cfg.end_margin_m + cfg.end_window_m)
    s, d, j = project(P, *samples)
    keep = np.ones(P.shape[0], dtype=bool)
    s_ref, keep_ref = s, keep
    params = _trim_params(5e-4, cfg, catheter)
    for _ in range(2):
        s, d, j, keep, smp = _trim_pass(P, s, j, samples[0].shape[0], keep, params)
        s_ref, d_ref, keep_ref, smp_ref = trim_pass_reference(
            P, s_ref, keep_ref, 5e-4, cfg, catheter
        )
        samples = smp
        # the same windows and steps; the sums in another order (rounding only)
        np.testing.assert_allclose(s, s_ref, rtol=0, atol=1e-13)
        np.testing.assert_allclose(d, d_ref, rtol=0, atol=1e-13)
        np.testing.assert_array_equal(keep, keep_ref)
        for a, b in zip(smp, smp_ref, strict=True):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-13)
    assert 0.9 * P.shape[0] < keep.sum() < P.shape[0]  # the thrown points trimmed, not the tube


def test_compiled_magnet_by_centroid_matches_numpy_reference():
    # step 4b compiled (its bounded minimisation SciPy's, ported) against the NumPy/SciPy one,
    # on a bent tube whose last 5 mm are a magnet three times wider
    from pipeline.fitting.centerline_fit import (
        centerline_ends,
        final_centerline,
        trimmed_arc_lengths,
    )
    from pipeline.fitting.magnet import magnet_by_centroid
    from pipeline.fitting.magnet_reference import magnet_by_centroid_reference
    from pipeline.fitting.march import base_origin, coarse_march

    cat = Catheter(0.05, 1e-3, 0.005, 3e-3, 0.1, 4e-3, 1e-3, 5e-5)
    cfg = FittingConfig()
    T = np.array([[0.0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1]])  # base z: world x
    for seed in range(3):
        _s, P = _bent_tube(np.random.default_rng(10 + seed), n=6000)
        base = base_origin(P, T, cfg)
        chain = coarse_march(P, base, T, cfg, cat)
        arc = trimmed_arc_lengths(P, chain, 0.0, cfg, cat)
        ends = centerline_ends(arc, P.shape[0], 0.0, None, cfg, cat)
        sk, Pk = arc.s[arc.keep], P[arc.keep]
        knots, C, _D, _h = final_centerline(sk, Pk, ends, cfg, cat)
        got = magnet_by_centroid(Pk, sk, knots, C, cat, cfg)
        ref = magnet_by_centroid_reference(Pk, sk, knots, C, cat, cfg)
        assert got is not None and ref is not None and got.shape == ref.shape
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)


def test_compiled_curvature_segments_match_numpy_path():
    # the breaks and piece curvatures, compiled, against the NumPy path: the same splits and
    # curvatures to rounding on centerlines of one to three constant-curvature pieces
    from pipeline.fitting.segments import _curvature_segments_numpy, curvature_segments

    rng = np.random.default_rng(7)
    for pieces in (
        [(0.05, 20.0)],
        [(0.02, 0.0), (0.03, 60.0)],
        [(0.015, 0), (0.015, 100), (0.02, 200)],
    ):
        th, pts = 0.0, [np.zeros(3)]
        for length, k in pieces:
            for _ in range(int(length / 5e-4)):
                pts.append(pts[-1] + 5e-4 * np.array([np.cos(th), np.sin(th), 0.0]))
                th += k * 5e-4
        C = np.array(pts) + rng.normal(0.0, 2e-6, (len(pts), 3))
        Cd = C[np.unique(np.linspace(0, C.shape[0] - 1, 120).round().astype(int))]
        brk, curv = curvature_segments(C, 0.02, 4, 4e-3, 3e-3)
        brk_ref, curv_ref = _curvature_segments_numpy(Cd, 0.02, 4, 4e-3, 3e-3, 10.0)
        assert brk.shape == brk_ref.shape and curv.shape == curv_ref.shape
        np.testing.assert_allclose(brk, brk_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(curv, curv_ref, rtol=1e-9, atol=1e-9)
        assert curv.size == len(pieces)


def test_compiled_chain_terms_match_numpy():
    """kernels_linkfit against the NumPy expressions linkfit used before: link lengths,
    directions, Menger curvatures and the residual's terms bit for bit (plain IEEE arithmetic in
    the same order); the joint angles against kinematics.theta_from_joints to 1e-15 rad (NumPy's
    3x3 products go to BLAS, whose summation order is the machine's: the kernel reproduces
    OpenBLAS' fused multiply-adds, bit for bit here, but another BLAS may round otherwise)."""
    from pipeline.fitting.geometry import T_WORLD_BASE_DEFAULT, menger_curvature
    from pipeline.fitting.kernels_linkfit import link_terms_nb, residual_terms_nb, theta_nb
    from pipeline.kinematics import theta_from_joints

    rng = np.random.default_rng(7)
    for n in (1, 2, 5, 9):
        for _ in range(20):
            J = np.cumsum(rng.normal(0.0, 0.01, (n + 1, 3)), axis=0)
            if n >= 2 and rng.uniform() < 0.2:  # collinear joints: curvature 0
                J[2] = J[1] + 0.5 * (J[1] - J[0])
            L, dirs, k_tri = link_terms_nb(J)
            seg = np.diff(J, axis=0)
            L_ref = np.linalg.norm(seg, axis=1)
            np.testing.assert_array_equal(L, L_ref)
            np.testing.assert_array_equal(dirs, seg / L_ref[:, None])
            k_ref = menger_curvature(J[:-2], J[1:-1], J[2:]) if n >= 2 else np.zeros(0)
            np.testing.assert_array_equal(k_tri, k_ref)
            q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
            R0 = q * np.sign(np.linalg.det(q))
            for R in (T_WORLD_BASE_DEFAULT[:3, :3], R0):
                T = np.eye(4)
                T[:3, :3] = R
                theta = theta_nb(dirs, np.ascontiguousarray(R))
                np.testing.assert_allclose(theta, theta_from_joints(J, T), rtol=0, atol=1e-15)
            # the residual's squared distances of centerline samples from their link
            C = J[0] + np.cumsum(rng.uniform(1e-4, 1e-3, (60, 3)), axis=0)
            u = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C, axis=0), axis=1))])
            i = np.minimum((u / u[-1] * n).astype(int), n - 1)
            a, b = J[i], J[i + 1]
            ab = b - a
            t = np.clip(np.einsum("ij,ij->i", C - a, ab) / np.einsum("ij,ij->i", ab, ab), 0, 1)
            ref = np.sum((C - (a + t[:, None] * ab)) ** 2, axis=1)
            np.testing.assert_array_equal(residual_terms_nb(J, C, u), ref)


def test_compiled_tip_terms_match_tip_parameters():
    """kernels_linkfit.tip_terms_nb against geometry.tip_parameters bit for bit, on tips all
    round the insertion axis (alpha over [0, 2 pi), on the axis: d = 0, alpha = +0)."""
    from pipeline.fitting.geometry import T_WORLD_BASE_DEFAULT, tip_parameters
    from pipeline.fitting.kernels_linkfit import tip_terms_nb

    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    T_rot = np.eye(4)
    T_rot[:3, :3] = q * np.sign(np.linalg.det(q))
    T_rot[:3, 3] = rng.normal(0.0, 0.01, 3)
    for T in (T_WORLD_BASE_DEFAULT, T_rot):
        R, o = np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3])
        tips = [*(o + rng.normal(0.0, 0.02, (200, 3))), o + 0.03 * R[:, 2], o.copy()]
        for tip in tips:
            assert tip_terms_nb(tip, o, R) == tip_parameters(tip, o, T)


def test_linkfit_from_joints_still_rejects_bad_chains():
    """The compiled path keeps linkfit_from_joints' errors: coinciding joints, and a base pose
    whose rotation block is not a rotation (kinematics' check, also after a good pose)."""
    from pipeline.fitting import linkfit_from_joints

    J = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.02, 0.001, 0.0]])
    linkfit_from_joints(J)
    with pytest.raises(ValueError, match="coincide"):
        linkfit_from_joints(np.vstack([J, J[-1:]]))
    T = np.eye(4)
    T[0, 0] = 2.0
    with pytest.raises(ValueError, match="not a proper rotation"):
        linkfit_from_joints(J, T)
