"""Centerline refinement (pipeline/centerline.py) against exact renders of known shapes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from calibration import Rig
from pipeline.centerline import CenterlineRefinement, refine_centerline
from pipeline.fitting import fit_circle
from pipeline.simulate.catheter import bigmag_catheter
from pipeline.simulate.render import Renderer

RIG_PATH = Path(__file__).resolve().parents[1] / "calibration" / "rigs" / "bigmag_synthetic.yaml"


@pytest.fixture(scope="module")
def rig() -> Rig:
    return Rig.load(RIG_PATH)


def _arc(kappa: float, cat, plane_angle: float, n: int = 1001):
    """A constant-curvature body from the origin along world +x (kappa = 0: straight) and the
    rigid magnet straight on along its end tangent, as the simulator's rod has it."""
    Lb = cat.body_length_m
    s = np.linspace(0.0, cat.length_m, n)
    normal = np.array([0.0, np.cos(plane_angle), np.sin(plane_angle)])
    sb = np.minimum(s, Lb)
    if kappa == 0:
        x, d = sb, np.zeros_like(s)
        tx, td = 1.0, 0.0
    else:
        x, d = np.sin(kappa * sb) / kappa, (1 - np.cos(kappa * sb)) / kappa
        tx, td = np.cos(kappa * Lb), np.sin(kappa * Lb)
    pts = x[:, None] * np.array([1.0, 0, 0]) + d[:, None] * normal
    beyond = np.maximum(s - Lb, 0.0)[:, None]
    return s, pts + beyond * (tx * np.array([1.0, 0, 0]) + td * normal)


def _distance(truth: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Distance (m) of points to the truth polyline (densely resampled)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(truth, axis=0), axis=1))])
    u = np.linspace(0.0, s[-1], 50001)
    dense = np.column_stack([np.interp(u, s, truth[:, a]) for a in range(3)])
    return cKDTree(dense).query(points)[0]


def _carved_like(pts: np.ndarray, s: np.ndarray, rng, amplitude_m: float) -> np.ndarray:
    """The truth with a carved fit's kind of error: a slowly varying wander across the body
    (periods of 3-9 mm, as voxel aliasing leaves) of ``amplitude_m``, sampled every 0.5 mm."""
    keep = np.round(np.linspace(0, s.size - 1, int(s[-1] / 0.5e-3) + 1)).astype(int)
    P, sk = pts[keep].copy(), s[keep]
    wander = np.zeros_like(P)
    for period in (3e-3, 5e-3, 9e-3):
        phase = rng.uniform(0, 2 * np.pi, 3)
        wander += np.sin(2 * np.pi * sk[:, None] / period + phase) / 3
    # across the body only: the silhouettes do not observe a shift along it (the fitter's
    # arc-length placement of the base is kept)
    T = np.gradient(P, axis=0)
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    wander -= np.einsum("ij,ij->i", wander, T)[:, None] * T
    return P + amplitude_m * wander


def _magnet_pose(pts: np.ndarray, s: np.ndarray, cat):
    i0 = int(np.searchsorted(s, cat.length_m - cat.magnet_length_m))
    u = pts[-1] - pts[i0]
    return pts[-1], u / np.linalg.norm(u)


@pytest.mark.parametrize(
    ("kappa", "plane_angle"),
    [(0.0, 0.0), (20.0, 0.3), (23.8, 1.57), (35.0, 1.2), (25.0, -2.0), (45.0, -0.7)],
)
def test_exact_masks_recover_the_body(rig, kappa, plane_angle):
    """Exact silhouettes: from a start wandering 0.2 mm about the truth, the refined body is
    within 10 um on average and 60 um everywhere (measured: 3.5-8.4 um mean, 18-43 um max,
    the largest where the magnet hides the body's last millimetres in one view), and the
    radius of a circle through it within 0.1 %."""
    cat = bigmag_catheter()
    s, pts = _arc(kappa, cat, plane_angle)
    masks = Renderer(rig, cat).masks(pts, s_m=s)
    start = _carved_like(pts, s, np.random.default_rng(int(10 * kappa) + 3), 0.2e-3)
    res = refine_centerline(start, masks, rig.cameras, cat, magnet=_magnet_pose(pts, s, cat))
    assert isinstance(res, CenterlineRefinement)
    C = res.centerline_world
    sc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C, axis=0), axis=1))])
    body = C[sc <= sc[-1] - cat.magnet_length_m]
    err_before = _distance(pts, start[:-12])
    err = _distance(pts, body)
    print(
        f"kappa {kappa}: body error {1e6 * err.mean():.1f} um mean, {1e6 * err.max():.1f} max "
        f"(start {1e6 * err_before.mean():.0f} um)"
    )
    assert err.mean() < 10e-6
    assert err.max() < 60e-6
    # the output ends at the magnet's tip and its length is the catheter's within 0.1 mm
    assert np.linalg.norm(C[-1] - pts[-1]) < 1e-9
    assert abs(sc[-1] - cat.length_m) < 0.1e-3
    if kappa > 0:
        r = fit_circle(body[2:-2])[2]
        assert abs(r * kappa - 1.0) < 1e-3, f"radius off by {100 * (r * kappa - 1):.3f} %"
    for name in rig.names:
        assert res.coverage[name] > 0.5
        assert res.rms_px[name] < 0.3


def test_without_the_magnet_pose_the_input_tail_is_kept(rig):
    cat = bigmag_catheter()
    s, pts = _arc(20.0, cat, 0.3)
    masks = Renderer(rig, cat).masks(pts, s_m=s)
    start = _carved_like(pts, s, np.random.default_rng(1), 0.1e-3)
    res = refine_centerline(start, masks, rig.cameras, cat)
    C = res.centerline_world
    s_in = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(start, axis=0), axis=1))])
    tail = start[s_in > s_in[-1] - cat.magnet_length_m + 1e-12]
    np.testing.assert_array_equal(C[-tail.shape[0] :], tail)
    sc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C, axis=0), axis=1))])
    body = C[sc <= sc[-1] - cat.magnet_length_m - 2e-3]  # the unjoined end is left alone
    assert _distance(pts, body).mean() < 10e-6


@pytest.mark.parametrize("angle_deg", [90.0, 35.0])
def test_a_crossing_wire_does_not_pull_the_body(rig, angle_deg):
    """Another body (a 2 mm wire) crosses the catheter's image in the top view, as a helix's
    branch crosses itself: where the band is interrupted or widened the samples are not
    measured, so the body stays on the truth (measured: 4-6 um mean, 25-35 um max, against
    >= 0.2 mm if the crossing's outline were taken for the band's)."""
    import cv2

    cat = bigmag_catheter()
    s, pts = _arc(20.0, cat, 0.3)
    masks = dict(Renderer(rig, cat).masks(pts, s_m=s))
    cam = rig.cameras["top"]
    mid = cam.project(pts[s.size // 2][None])[0]
    width_px = (
        2
        * 0.5
        * (cam.K[0, 0] + cam.K[1, 1])
        * cat.body_radius_m
        / cam.to_camera(pts[s.size // 2][None])[0, 2]
    )
    t = cam.project(pts[s.size // 2 + 5][None])[0] - mid
    a = np.radians(angle_deg)
    d = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) @ (t / np.linalg.norm(t))
    top = masks["top"].astype(np.uint8)
    p0, p1 = (mid - 200 * d).round().astype(int), (mid + 200 * d).round().astype(int)
    cv2.line(top, tuple(map(int, p0)), tuple(map(int, p1)), 1, round(float(width_px)))
    masks["top"] = top.astype(bool)
    start = _carved_like(pts, s, np.random.default_rng(5), 0.15e-3)
    res = refine_centerline(start, masks, rig.cameras, cat, magnet=_magnet_pose(pts, s, cat))
    C = res.centerline_world
    sc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C, axis=0), axis=1))])
    body = C[sc <= sc[-1] - cat.magnet_length_m]
    err = _distance(pts, body)
    print(f"crossing at {angle_deg} deg: {1e6 * err.mean():.1f} um mean, {1e6 * err.max():.1f} max")
    assert err.mean() < 10e-6
    assert err.max() < 60e-6


def test_bad_input_raises(rig):
    cat = bigmag_catheter()
    s, pts = _arc(20.0, cat, 0.3)
    masks = Renderer(rig, cat).masks(pts, s_m=s)
    start = _carved_like(pts, s, np.random.default_rng(0), 0.1e-3)
    with pytest.raises(ValueError, match="two cameras"):
        refine_centerline(start, {"top": masks["top"]}, rig.cameras, cat)
    empty = {n: np.zeros_like(m) for n, m in masks.items()}
    with pytest.raises(ValueError, match="too little of the body"):
        refine_centerline(start, empty, rig.cameras, cat)
    bad = start.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        refine_centerline(bad, masks, rig.cameras, cat)
    # a centerline 20 mm to the side: no band where the body is supposed to be
    with pytest.raises(ValueError, match="too little of the body"):
        refine_centerline(start + np.array([0.0, 0.02, 0.0]), masks, rig.cameras, cat)


def test_band_sums_kernel_matches_the_numpy_reference():
    """The compiled crack-to-sample accumulation against the cKDTree/NumPy reference on a
    random band: the same counts and sums."""
    from pipeline.centerline import _band_sums, _band_sums_numpy

    rng = np.random.default_rng(4)
    n = 60
    t = np.linspace(0, 1.2, n)
    uv = np.column_stack([600 + 400 * np.cos(t), 500 + 400 * np.sin(t)])
    tau = np.column_stack([-np.sin(t), np.cos(t)])
    half = np.full(n, 14.0)
    ok = rng.random(n) > 0.1
    # points scattered about both edges and further out
    j = rng.integers(0, n, 4000)
    off = rng.choice([-1.0, 1.0], 4000) * (14.0 + rng.normal(0, 3.0, 4000))
    along = rng.uniform(-5, 5, 4000)
    nrm = np.column_stack([-tau[:, 1], tau[:, 0]])
    cr = uv[j] + along[:, None] * tau[j] + off[:, None] * nrm[j]
    args = (cr, uv, tau, half, ok, 2.5, 3.5, 30.0)
    got = _band_sums(*args)
    ref = _band_sums_numpy(*args)
    for g, r in zip(got, ref, strict=True):
        np.testing.assert_allclose(g, r, rtol=0, atol=1e-9)
    assert got[0].sum() > 500 and got[1].sum() > 500  # both sides kept, some dropped


@pytest.mark.parametrize("base_shift_m", [-0.3e-3, 0.3e-3])
def test_the_ends_move_to_their_end_faces(rig, base_shift_m):
    """A start whose base is 0.3 mm off along the body (the carved cloud's end is that
    uncertain) and a catheter without a magnet, whose distal end is 0.3 mm short: both ends
    come back to their end faces within 60 um (a pixel is ~70 um; an end face aligned with the
    pixel grid is quantised to half of one)."""
    from dataclasses import replace

    cat = replace(bigmag_catheter(), magnet_length_m=0.0, magnet_radius_m=0.0)
    s, pts = _arc(20.0, cat, 0.3)
    masks = Renderer(rig, cat).masks(pts, s_m=s)
    start = _carved_like(pts, s, np.random.default_rng(2), 0.1e-3)
    u0 = (start[4] - start[0]) / np.linalg.norm(start[4] - start[0])
    u1 = (start[-1] - start[-5]) / np.linalg.norm(start[-1] - start[-5])
    start[0] += base_shift_m * u0  # > 0: inside the body
    start[-1] -= 0.3e-3 * u1  # short of the tip
    for ends, bound in ((False, 0.2e-3), (True, 60e-6)):
        C = refine_centerline(start, masks, rig.cameras, cat, refine_ends=ends).centerline_world
        e0, e1 = np.linalg.norm(C[0] - pts[0]), np.linalg.norm(C[-1] - pts[-1])
        print(f"ends {ends}: base {1e6 * e0:.1f} um, tip {1e6 * e1:.1f} um")
        if ends:
            assert e0 < bound and e1 < bound
        else:  # without the end faces the ends stay where the start put them
            assert e0 > bound and e1 > bound


def test_a_start_on_another_outline_is_refused(rig):
    """A start 1.5 mm beside the body (beside its band in both views, but near enough for some
    outline points to pass the gates) must not be "refined" onto the wrong edge."""
    cat = bigmag_catheter()
    s, pts = _arc(20.0, cat, 0.3)
    masks = Renderer(rig, cat).masks(pts, s_m=s)
    start = _carved_like(pts, s, np.random.default_rng(0), 0.0) + np.array([0.0, 1.5e-3, 1.5e-3])
    with pytest.raises(ValueError, match="refine_centerline"):
        refine_centerline(start, masks, rig.cameras, cat)


def test_capture_range(rig):
    """A start 0.7 mm beside the body all along (twice the carved fit's usual error) still
    converges onto it: the first gate is 10 px (~0.7 mm)."""
    cat = bigmag_catheter()
    s, pts = _arc(20.0, cat, 0.3)
    masks = Renderer(rig, cat).masks(pts, s_m=s)
    start = _carved_like(pts, s, np.random.default_rng(0), 0.0)
    T = np.gradient(start, axis=0)
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    side = np.cross(T, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    side = (side + np.cross(T, side)) / np.sqrt(2.0)  # across the body, in both views
    res = refine_centerline(start + 0.7e-3 * side, masks, rig.cameras, cat)
    C = res.centerline_world
    sc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C, axis=0), axis=1))])
    assert _distance(pts, C[sc <= sc[-1] - cat.magnet_length_m - 2e-3]).mean() < 10e-6


def test_a_body_that_continues_into_a_sheath_keeps_its_base(rig):
    """Where the silhouette goes on past the base (a sheath segmented with the catheter), there
    is no end face: the base stays where the start put it along the body (0.2 mm in), and
    across the body it is still measured."""
    cat = bigmag_catheter()
    s, pts = _arc(20.0, cat, 0.3)
    # the same body rendered 5 mm longer at the base: a straight stretch along -x before it
    ext = np.linspace(-5e-3, 0.0, 51)[:-1]
    s_long = np.concatenate([ext, s]) - ext[0]
    pts_long = np.vstack([np.outer(ext, [1.0, 0.0, 0.0]), pts])
    from dataclasses import replace

    long_cat = replace(cat, length_m=cat.length_m + 5e-3)
    masks = Renderer(rig, long_cat).masks(pts_long, s_m=s_long)
    start = _carved_like(pts, s, np.random.default_rng(1), 0.1e-3)
    u0 = (start[4] - start[0]) / np.linalg.norm(start[4] - start[0])
    start[0] += 0.2e-3 * u0
    C = refine_centerline(start, masks, rig.cameras, cat).centerline_world
    along = (C[0] - pts[0]) @ np.array([1.0, 0.0, 0.0])
    across = np.linalg.norm((C[0] - pts[0]) - along * np.array([1.0, 0.0, 0.0]))
    print(f"sheath: base {1e6 * along:.1f} um along, {1e6 * across:.1f} um across")
    assert abs(along - 0.2e-3) < 30e-6
    assert across < 30e-6


def _noisy(masks: dict, sigma: float, rng, corr_px: float = 1.0) -> dict:
    """Masks re-thresholded at 50 % after an optics blur (1 px) with correlated noise of
    ``sigma`` of the edge step added (as tests/test_tip.py), opened and closed (3 x 3)."""
    import cv2

    k3 = np.ones((3, 3), np.uint8)
    out = {}
    for n, m in masks.items():
        soft = cv2.GaussianBlur(m.astype(np.float32), (0, 0), 1.0)
        w = cv2.GaussianBlur(rng.normal(size=soft.shape).astype(np.float32), (0, 0), corr_px)
        b = ((soft + sigma * w / w.std()) > 0.5).astype(np.uint8)
        b = cv2.morphologyEx(cv2.morphologyEx(b, cv2.MORPH_OPEN, k3), cv2.MORPH_CLOSE, k3)
        out[n] = b > 0
    return out


def test_gates_follow_the_outline_noise(rig):
    """The misfit and shift gates are for a clean mask's outline noise (edge_noise_px <=
    0.3 px: the gates are as given) and grow with the noise measured in the frame. A gate set
    just below what a start wandering 0.2 mm moves refuses the clean frame and passes the same
    start on masks whose outline is ~2x noisier (the gate grows with edge_noise_px / 0.3), and
    the noisy frame's body is still within 40 um of the truth on average."""
    cat = bigmag_catheter()
    s, pts = _arc(20.0, cat, 0.3)
    masks = Renderer(rig, cat).masks(pts, s_m=s)
    start = _carved_like(pts, s, np.random.default_rng(4), 0.2e-3)
    magnet = _magnet_pose(pts, s, cat)
    clean = refine_centerline(start, masks, rig.cameras, cat, magnet=magnet)
    assert all(v <= 0.3 for v in clean.edge_noise_px.values())
    gate = 0.9 * clean.shift_rms_m
    with pytest.raises(ValueError, match="moved"):
        refine_centerline(start, masks, rig.cameras, cat, magnet=magnet, max_shift_m=gate)
    noisy = _noisy(masks, 0.25, np.random.default_rng(1))
    res = refine_centerline(start, noisy, rig.cameras, cat, magnet=magnet, max_shift_m=gate)
    assert min(res.edge_noise_px.values()) > 0.45
    sc = np.concatenate(
        [[0.0], np.cumsum(np.linalg.norm(np.diff(res.centerline_world, axis=0), axis=1))]
    )
    body = res.centerline_world[sc <= sc[-1] - cat.magnet_length_m]
    assert _distance(pts, body).mean() < 40e-6  # measured 29 um (clean: ~5 um)
    # the misfit gate: the clean frame's midline RMS as the gate refuses it, not the noisy one's
    rms_gate = 0.9 * max(clean.rms_px.values())
    with pytest.raises(ValueError, match="misfit"):
        refine_centerline(start, masks, rig.cameras, cat, magnet=magnet, max_rms_px=rms_gate)


def _midlines_numpy(cam, cr, shape, P, T, r, gate):
    """The NumPy version of pipeline/centerline.py ``_midlines`` (before it was compiled),
    kept as the reference of the kernel."""
    from pipeline.centerline import _band_sums_numpy

    n_s = P.shape[0]
    h_m = 1e-6
    uv_all = cam.project(np.concatenate([P, P + h_m * T, *(P + e for e in h_m * np.eye(3))]))
    uv, uv_t = uv_all[:n_s], uv_all[n_s : 2 * n_s]
    Jp = (uv_all[2 * n_s :].reshape(3, n_s, 2) - uv).transpose(1, 2, 0) / h_m
    a, d, w = np.zeros((n_s, 3)), np.zeros(n_s), np.zeros(n_s)
    ok = np.all(np.isfinite(uv), axis=1)
    H, W = shape[:2]
    z = cam.to_camera(P)[:, 2]
    f = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
    half_px = f * r / np.maximum(z, 1e-9)
    tau = (uv_t - uv) / h_m
    tau_len = np.linalg.norm(tau, axis=1)
    ok &= tau_len > 0.3 * f / np.maximum(z, 1e-9)
    ok &= (uv[:, 0] > 2) & (uv[:, 1] > 2) & (uv[:, 0] < W - 3) & (uv[:, 1] < H - 3)
    if ok.sum() < 2 or cr.shape[0] == 0:
        return a, d, w, float("nan")
    tau = tau / np.maximum(tau_len[:, None], 1e-300)
    nrm = np.column_stack([-tau[:, 1], tau[:, 0]])
    reach = float(half_px[ok].max()) + gate + 2.0
    spacing = np.linalg.norm(np.diff(uv, axis=0), axis=1)
    slab = 0.75 * np.median(spacing[np.isfinite(spacing)]) if spacing.size else 1.0
    cnt_p, cnt_m, sum_p, sum_m, sq_p, sq_m = _band_sums_numpy(
        cr, np.where(ok[:, None], uv, 0.0), tau, half_px, ok, gate, slab, reach
    )
    both = ok & (cnt_p >= 2) & (cnt_m >= 2)
    mean_p = np.where(both, sum_p / np.maximum(cnt_p, 1), 0.0)
    mean_m = np.where(both, sum_m / np.maximum(cnt_m, 1), 0.0)
    width = mean_p - mean_m
    both &= np.abs(width - 2 * half_px) <= np.maximum(2.0, 0.15 * 2 * half_px)
    d[both] = 0.5 * (mean_p[both] + mean_m[both])
    dev = (sq_p - cnt_p * mean_p**2) + (sq_m - cnt_m * mean_m**2)
    dof = (cnt_p - 1) + (cnt_m - 1)
    edge_px = float(np.sqrt(dev[both].sum() / dof[both].sum())) if both.any() else 0.3
    var = edge_px**2 / 4 * (1 / np.maximum(cnt_p, 1) + 1 / np.maximum(cnt_m, 1))
    w[both] = 1.0 / (var[both] + 0.01)
    a[both] = np.einsum("ni,nij->nj", nrm[both], Jp[both])
    return a, d, w, edge_px


@pytest.mark.parametrize("kappa", [0.0, 30.0])
def test_compiled_midlines_match_the_numpy_reference(rig, kappa):
    """Per sample and camera: the compiled midlines (offsets, weights, normals' back-
    projections, the edges' scatter) equal the NumPy version's to rounding, on exact masks of
    a straight and a bent body, from a wandering start, at the gates the refinement uses."""
    from pipeline.centerline import _midlines, _outline, _resample, _tangents

    cat = bigmag_catheter()
    s, pts = _arc(kappa, cat, 0.4)
    masks = Renderer(rig, cat).masks(pts, s_m=s)
    start = _carved_like(pts, s, np.random.default_rng(5), 0.2e-3)
    P = _resample(start[: -int(cat.magnet_length_m / 0.5e-3) - 1], 0.5e-3)
    T = _tangents(P)
    for name, cam in rig.cameras.items():
        cr = _outline(cam, np.asarray(masks[name], bool), P, 40.0)
        for gate in (10.0, 2.0):
            got = _midlines(cam, cr, masks[name].shape, P, T, cat.body_radius_m, gate)
            ref = _midlines_numpy(cam, cr, masks[name].shape, P, T, cat.body_radius_m, gate)
            assert (got[2] > 0).sum() > 0.5 * len(P)
            np.testing.assert_array_equal(got[2] > 0, ref[2] > 0)
            for g, r in zip(got[:3], ref[:3], strict=True):
                np.testing.assert_allclose(g, r, rtol=1e-9, atol=1e-9)
            assert abs(got[3] - ref[3]) < 1e-12
    # a camera that sees none of the body: nothing measured, no scatter
    got = _midlines(cam, np.zeros((0, 2)), masks[name].shape, P, T, cat.body_radius_m, 2.0)
    assert np.all(got[2] == 0) and np.isnan(got[3])


def test_banded_normal_matrix_equals_the_dense_one():
    """The centerline's normal matrix built in banded form equals the dense assembly it
    replaced (blocks, the joint's penalty, D2^T D2 on each coordinate, the diagonal), and
    scipy's banded solve of it the dense solve."""
    from scipy.linalg import solveh_banded

    from pipeline.centerline_kernels import banded_normal_nb

    rng = np.random.default_rng(1)
    n, bw = 23, 8
    B = rng.normal(size=(n, 3, 3))
    A = np.einsum("nij,nkj->nik", B, B) + 0.1 * np.eye(3)
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    Q = 3.0 * (np.eye(3) - np.outer(u, u))
    lam, diag = 0.7, 1e-6
    M = np.zeros((3 * n, 3 * n))
    blk = 3 * np.arange(n)[:, None, None] + np.arange(3)
    M[blk, blk.transpose(0, 2, 1)] = A
    i1, i2 = slice(3 * n - 3, 3 * n), slice(3 * n - 6, 3 * n - 3)
    M[i1, i1] += Q
    M[i2, i2] += Q
    M[i1, i2] -= Q
    M[i2, i1] -= Q
    D2 = np.zeros((n - 2, n))
    for i in range(n - 2):
        D2[i, i : i + 3] = (1.0, -2.0, 1.0)
    for c in range(3):
        M[c::3, c::3] += lam * (D2.T @ D2)
    M[np.diag_indices(3 * n)] += diag
    ab = banded_normal_nb(A, Q, True, lam, diag, bw)
    for k in range(bw + 1):
        np.testing.assert_array_equal(ab[bw - k, k:], np.diagonal(M, k))
    assert np.all(np.abs(np.triu(M, bw + 1)) == 0)
    b = rng.normal(size=3 * n)
    np.testing.assert_allclose(solveh_banded(ab, b), np.linalg.solve(M, b), rtol=1e-9, atol=1e-12)
    # without the joint's penalty
    M2 = M.copy()
    M2[i1, i1] -= Q
    M2[i2, i2] -= Q
    M2[i1, i2] += Q
    M2[i2, i1] += Q
    ab2 = banded_normal_nb(A, Q, False, lam, diag, bw)
    for k in range(bw + 1):
        np.testing.assert_allclose(ab2[bw - k, k:], np.diagonal(M2, k), rtol=0, atol=1e-12)


def test_largest_eigenvalue_closed_form_matches_lapack():
    """The centerline system's scale: the closed-form largest eigenvalue of the samples'
    3 x 3 blocks (sums of one to three cameras' w a a^T) against LAPACK's, and 0 for none."""
    from pipeline.centerline_kernels import _top_eigenvalue_sym3

    rng = np.random.default_rng(6)
    for _ in range(500):
        A = np.zeros((3, 3))
        for _ in range(int(rng.integers(1, 4))):
            v = rng.normal(size=3) * 10 ** rng.uniform(2, 6)
            A += rng.uniform(0.1, 100.0) * np.outer(v, v)
        ref = np.linalg.eigvalsh(A)[2]
        assert abs(_top_eigenvalue_sym3(A) - ref) <= 1e-13 * ref
    assert _top_eigenvalue_sym3(np.zeros((3, 3))) == 0.0
    assert _top_eigenvalue_sym3(np.diag([1.0, 5.0, 2.0])) == 5.0
