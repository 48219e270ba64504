"""Tip refinement (pipeline/tip.py) against exact renders and the helix scenario's truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calibration import Rig
from pipeline.fitting import linkfit_from_joints
from pipeline.simulate.catheter import bigmag_catheter
from pipeline.simulate.render import Renderer
from pipeline.tip import TipRefinement, refine_tip

RIG_PATH = Path(__file__).resolve().parents[1] / "calibration" / "rigs" / "bigmag_synthetic.yaml"


@pytest.fixture(scope="module")
def rig() -> Rig:
    return Rig.load(RIG_PATH)


def _arc(kappa: float, length: float, plane_angle: float, n: int = 401):
    """Constant-curvature centerline from the origin along world +x (kappa = 0: straight)."""
    s = np.linspace(0.0, length, n)
    normal = np.array([0.0, np.cos(plane_angle), np.sin(plane_angle)])
    if kappa == 0:
        x, d = s, np.zeros_like(s)
    else:
        x, d = np.sin(kappa * s) / kappa, (1 - np.cos(kappa * s)) / kappa
    return s, x[:, None] * np.array([1.0, 0, 0]) + d[:, None] * normal


def _perturbed_fit(centerline: np.ndarray, n_links: int, rng, shift_m: float, tilt_rad: float):
    """A link fit whose tip is off by ``shift_m`` and last link tilted by ``tilt_rad``."""
    idx = np.linspace(0, centerline.shape[0] - 1, n_links + 1).round().astype(int)
    J = centerline[idx].copy()
    d = J[-1] - J[-2]
    perp = np.cross(d, rng.normal(size=3))
    perp /= np.linalg.norm(perp)
    # tilt the last link about its start, then move the tip
    L = np.linalg.norm(d)
    J[-1] = J[-2] + L * (np.cos(tilt_rad) * d / L + np.sin(tilt_rad) * perp)
    off = rng.normal(size=3)
    J[-1] += shift_m * off / np.linalg.norm(off)
    return linkfit_from_joints(J)


@pytest.mark.parametrize(("shift_m", "tilt_deg"), [(0.6e-3, 3.0), (1.5e-3, 8.0)])
@pytest.mark.parametrize(
    ("kappa", "plane_angle"), [(0.0, 0.0), (20.0, 0.3), (35.0, 1.2), (25.0, -2.0), (45.0, -1.57)]
)
def test_exact_masks_recover_the_tip(rig, kappa, plane_angle, shift_m, tilt_deg):
    """Exact silhouettes of a straight or arc-shaped catheter: the tip within 0.05 mm from a
    start up to 1.5 mm off and the last link tilted 8 degrees about its start (2.9 mm at the
    tip; the carving fit's tip errors on the helix are 0.56 mm median, 2.4 mm max)."""
    cat = bigmag_catheter()
    s, pts = _arc(kappa, cat.length_m, plane_angle)
    masks = Renderer(rig, cat).masks(pts, s_m=s)
    rng = np.random.default_rng(int(kappa * 10 + 7))
    fit = _perturbed_fit(pts, 5, rng, shift_m=shift_m, tilt_rad=np.deg2rad(tilt_deg))
    res = refine_tip(fit, masks, rig.cameras, cat)
    assert isinstance(res, TipRefinement)
    err = np.linalg.norm(res.tip_world - pts[-1])
    assert err < 0.05e-3, f"tip error {err * 1e3:.4f} mm"
    # the rendered magnet is rigid: the chord over its length (render.catheter_cylinders)
    i0 = int(np.searchsorted(s, cat.length_m - cat.magnet_length_m))
    chord = pts[-1] - pts[i0]
    tangent = chord / np.linalg.norm(chord)
    assert np.degrees(np.arccos(min(1.0, res.direction_world @ tangent))) < 0.5
    assert res.converged
    assert all(v < 0.6 for v in res.rms_px.values())  # crack points: within half a pixel


def test_bad_input_raises(rig):
    cat = bigmag_catheter()
    s, pts = _arc(20.0, cat.length_m, 0.3)
    masks = Renderer(rig, cat).masks(pts, s_m=s)
    fit = _perturbed_fit(pts, 5, np.random.default_rng(0), 0.0, 0.0)
    with pytest.raises(ValueError, match="at least two cameras"):
        refine_tip(fit, {"top": masks["top"]}, rig.cameras, cat)
    empty = {n: np.zeros_like(m) for n, m in masks.items()}
    with pytest.raises(ValueError, match="outline points"):
        refine_tip(fit, empty, rig.cameras, cat)
    far = linkfit_from_joints(fit.joints_world + np.array([0.0, 0.2, 0.0]))
    with pytest.raises(ValueError, match="leaves"):
        refine_tip(far, masks, rig.cameras, cat)
    # started on the wrong part (10 mm back along the body, 20 degrees off): no magnet fits there
    _, pts0 = _arc(20.0, cat.length_m - 0.01, 0.3)
    wrong = _perturbed_fit(pts0, 5, np.random.default_rng(3), 0.0, np.deg2rad(20.0))
    with pytest.raises(ValueError, match="outline"):
        refine_tip(wrong, masks, rig.cameras, cat)


@pytest.fixture(scope="module")
def helix(tmp_path_factory):
    """The helix scenario (10 frames) through segmentation, carving, filtering and fitting."""
    from pipeline.carving import Grid, carve
    from pipeline.config import CarvingConfig, FilteringConfig, FittingConfig, SegmentationConfig
    from pipeline.filtering import filter_cloud
    from pipeline.fitting import fit_links
    from pipeline.recording import open_recording
    from pipeline.segmentation import segment
    from pipeline.simulate.scenarios import simulate

    out = tmp_path_factory.mktemp("tip") / "helix"
    simulate("helix", out, frames=40, every=4, workers=1, progress=False)
    rec = open_recording(out)
    names = list(rec.rig.names)
    cameras = rec.rig.cameras
    backgrounds = {n: rec.background(n) for n in names}
    cc = CarvingConfig()
    grid = Grid(np.asarray(cc.lo_m), np.asarray(cc.hi_m), 0.0005)
    rows = []
    for frame in rec:
        masks = segment(frame.images, backgrounds, SegmentationConfig()).masks
        cloud = carve([masks[n] for n in names], [cameras[n] for n in names], grid, rule="center")
        cloud = filter_cloud(cloud, FilteringConfig(), rec.T_world_base, rec.catheter)
        fit = fit_links(cloud, FittingConfig(), rec.T_world_base, rec.catheter)
        rows.append((fit, masks, frame.truth.tip_world))
    return rows, cameras, rec.catheter


def test_helix_refined_tip_beats_the_fit(helix):
    """Segmented silhouettes of the helix: measured RMS 0.004 mm (max 0.005) against the
    fit's 0.49 mm (max 0.90); the bound 0.02 mm leaves a factor 5."""
    rows, cameras, catheter = helix
    before, after = [], []
    for fit, masks, truth in rows:
        res = refine_tip(fit, masks, cameras, catheter)
        before.append(np.linalg.norm(fit.tip_world - truth))
        after.append(np.linalg.norm(res.tip_world - truth))
    before, after = np.array(before), np.array(after)
    rms_b, rms_a = np.sqrt(np.mean(before**2)), np.sqrt(np.mean(after**2))
    print(
        f"tip error fit: RMS {rms_b * 1e3:.3f} mm max {before.max() * 1e3:.3f}; "
        f"refined: RMS {rms_a * 1e3:.4f} mm max {after.max() * 1e3:.4f}"
    )
    assert rms_a < rms_b
    assert rms_a < 0.02e-3
    assert after.max() < 0.04e-3


def test_compiled_cracks_match_the_numpy_reference():
    """The compiled outline extraction gives the NumPy version's points in the same order,
    on random blobs, an empty ROI and a full one."""
    from pipeline.tip import _cracks, _cracks_numpy

    rng = np.random.default_rng(0)
    mask = rng.random((120, 160)) > 0.6
    for roi in [(0, 0, 160, 120), (13, 7, 90, 61), (40, 40, 41, 41), (5, 5, 5, 9)]:
        np.testing.assert_array_equal(_cracks(mask, *roi), _cracks_numpy(mask, *roi).reshape(-1, 2))
    full = np.ones((30, 30), bool)
    assert _cracks(full, 0, 0, 30, 30).shape == (0, 2)


def test_word_cracks_match_the_byte_loop():
    """The cracks read eight pixels at a time (masks whose rows are whole 8-byte words) are
    the byte loop's, point for point and in order: random blobs of every density, ROIs at
    the mask's edges and inside one word, one-word-wide masks, a view into a larger array,
    and the byte loop's own path for other widths."""
    from pipeline.tip import _cracks, _cracks_nb

    rng = np.random.default_rng(3)
    for trial in range(300):
        h, w = int(rng.integers(1, 30)), 8 * int(rng.integers(1, 7))
        mask = rng.random((h, w)) < rng.random()
        x0, x1 = np.sort(rng.integers(0, w + 1, 2))
        y0, y1 = np.sort(rng.integers(0, h + 1, 2))
        if trial % 5 == 0:  # the ROI at the mask's right and bottom edges
            x1, y1 = w, h
        ref = _cracks_nb(mask[y0:y1, x0:x1], float(x0), float(y0)) if x1 > x0 and y1 > y0 else None
        got = _cracks(mask, int(x0), int(y0), int(x1), int(y1))
        if ref is None:
            assert got.shape == (0, 2)
        else:
            np.testing.assert_array_equal(got, ref)
    big = rng.random((40, 64)) < 0.3
    view = big[5:35, 8:56]  # rows of 48 px in a 64 px wide array: not contiguous
    np.testing.assert_array_equal(_cracks(view, 3, 2, 40, 28), _cracks(view.copy(), 3, 2, 40, 28))
    odd = rng.random((20, 37)) < 0.4
    np.testing.assert_array_equal(_cracks(odd, 1, 2, 37, 20), _cracks_nb(odd[2:20, 1:37], 1.0, 2.0))


def test_compiled_edge_distance_matches_the_numpy_reference():
    """Signed distances to a convex polygon: the compiled version against the NumPy one."""
    import cv2

    from pipeline.tip import _edge_distance, _edge_distance_numpy

    rng = np.random.default_rng(3)
    ring = rng.normal(size=(40, 2)) * [60.0, 25.0] + [300.0, 200.0]
    idx = cv2.convexHull(ring.astype(np.float32), returnPoints=False)[:, 0]
    c = ring[idx].mean(axis=0)
    ang = np.arctan2(ring[idx, 1] - c[1], ring[idx, 0] - c[0])
    order = np.argsort(ang)
    hull, ang = ring[idx][order], ang[order]
    pts = rng.uniform([150, 100], [450, 300], size=(2000, 2))
    got = _edge_distance(pts, hull, c, ang)
    ref = _edge_distance_numpy(pts, hull, c, ang)
    for g, r in zip(got, ref, strict=True):
        np.testing.assert_allclose(g, r, rtol=0, atol=1e-9)
    assert (got[0] < 0).any() and (got[0] > 0).any()


# ---------------------------------------------------------------------------------------------
# gates that follow the data, the covariance, calibration error (issue 13, items 3, 5, 6)


def _noisy_masks(rig, cat, pts, masks, rng, sigma, corr_px=1.0):
    """The exact masks re-thresholded at 50 % after an optics blur (1 px) with correlated
    noise added (white noise smoothed over ``corr_px`` and scaled to ``sigma`` of the edge
    step, as a sensor's noise after demosaicing or compression), then opened and closed (3 x 3)
    as segmentation does, in a box about the magnet: an outline that wobbles by ~``sigma`` /
    gradient (~0.4 per px) over a few pixels."""
    import cv2

    out = {}
    for n, m in masks.items():
        uv = rig.cameras[n].project(pts[-120:])
        x0, y0 = np.maximum(np.floor(uv.min(axis=0)).astype(int) - 30, 0)
        x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 30
        soft = cv2.GaussianBlur(m[y0:y1, x0:x1].astype(np.float32), (0, 0), 1.0)
        w = cv2.GaussianBlur(rng.normal(size=soft.shape).astype(np.float32), (0, 0), corr_px)
        b = ((soft + sigma * w / w.std()) > 0.5).astype(np.uint8)
        k3 = np.ones((3, 3), np.uint8)
        b = cv2.morphologyEx(cv2.morphologyEx(b, cv2.MORPH_OPEN, k3), cv2.MORPH_CLOSE, k3)
        mm = m.copy()
        mm[y0:y1, x0:x1] = b > 0
        out[n] = mm
    return out


@pytest.fixture(scope="module")
def arc_frame(rig):
    cat = bigmag_catheter()
    s, pts = _arc(20.0, cat.length_m, 0.3)
    masks = Renderer(rig, cat).masks(pts, s_m=s)
    fit = _perturbed_fit(pts, 5, np.random.default_rng(1), shift_m=0.3e-3, tilt_rad=0.035)
    return cat, pts, masks, fit


def test_covariance_matches_monte_carlo(rig, arc_frame):
    """One rendered frame, its outlines perturbed 60 times with known correlated noise: the
    empirical covariance of the refined tip against the predicted one (the mean of the trials').

    Measured: eigenvalues of C_pred^-1 C_emp 0.48-0.83, mean NEES 2.36 about the truth (the
    noise term alone 0.61-0.92 and 2.71: the outline's offset and systematic misfit terms,
    pipeline/uncertainty.py, add 10-25 % where there is neither). The bounds allow a factor 2.5 in variance either way: the extreme
    eigenvalues of a 60-sample covariance scatter by ~+-40 %, and the prediction also holds the
    fixed staircase of this one frame's digitised edges, which the trials' scatter about their
    mean does not. Without the correlation time (tau = 1: the points as independent) the
    predicted variance is ~5x too small and this test fails."""
    cat, pts, masks, fit = arc_frame
    rng = np.random.default_rng(0)
    tips, covs = [], []
    for _ in range(60):
        res = refine_tip(fit, _noisy_masks(rig, cat, pts, masks, rng, 0.2), rig.cameras, cat)
        tips.append(res.tip_world)
        covs.append(res.cov_world_m2)
    tips, covs = np.array(tips), np.array(covs)
    emp = np.cov(tips.T)
    pred = covs.mean(axis=0)
    ev = np.sort(np.linalg.eigvals(np.linalg.solve(pred, emp)).real)
    print("eigenvalues of C_pred^-1 C_emp", ev)
    assert 0.4 < ev[0] and ev[-1] < 2.5
    from pipeline.uncertainty import coverage

    about_truth = coverage(list(tips - pts[-1]), list(covs))
    print(about_truth)
    assert 1.5 < about_truth["nees_mean"] < 6.0
    assert about_truth["coverage"] >= 0.85


def test_gates_follow_the_outline_noise(rig, arc_frame):
    """A clean frame's outline noise is below 0.3 px, so its gate is the fixed 0.6 px of
    before; frames with about three times that noise misfit by 0.7-0.95 px RMS, which the
    fixed gate refused, and are refined (measured: tips 8-54 um off, predicted sd 9-24 um);
    a start on the wrong outline is still refused."""
    cat, pts, masks, fit = arc_frame
    clean = refine_tip(fit, masks, rig.cameras, cat)
    assert all(v < 0.3 for v in clean.noise_px.values())
    rng = np.random.default_rng(5)
    over_fixed_gate = 0
    for _ in range(8):
        noisy = _noisy_masks(rig, cat, pts, masks, rng, 0.25)
        res = refine_tip(fit, noisy, rig.cameras, cat)  # raises if refused
        assert max(res.noise_px.values()) > 0.5
        assert np.linalg.norm(res.tip_world - pts[-1]) < 0.08e-3
        over_fixed_gate += max(res.rms_px.values()) > 0.6
    assert over_fixed_gate >= 6
    # 2 mm back along the body and 15 degrees off: converges onto the body's outline
    _, pts0 = _arc(20.0, cat.length_m - 0.002, 0.3)
    wrong = _perturbed_fit(pts0, 5, np.random.default_rng(5), 0.0, np.deg2rad(15.0))
    with pytest.raises(ValueError, match="misfits the silhouette"):
        refine_tip(wrong, masks, rig.cameras, cat)


def test_calibration_error_follows_the_perfect_method_bound(rig, arc_frame):
    """Images from the true rig, tracked with rigs drawn as a good calibration leaves them
    (pipeline/simulate/imaging.py CalibrationError): never refused, the disagreement of the
    views reported, and the tip where the perfect method would put it (the true tip's images
    triangulated with the nominal rig, pipeline/validate/imaging.py): RMS over eight draws
    within 1.5x of the bound's error, with the rig's sigmas stated or not. Measured: 1.23x
    (0.258 against 0.209 mm; 1.20x with the sigmas stated, the shifts' prior; the joint fit
    with the triangulation of the views that disagree gave 1.14x on these eight draws, which
    fit a shift per view now: on the 40 per-frame draws of ``validate imaging`` the shifts
    give 0.91x over the frames reported ok against 1.10x, tests/test_tip_views.py).

    With the calibration sigmas in the rig file the covariance covers the error: a
    calibration's 1-sigma error is ~0.1-0.2 mm here; without them the covariance holds only
    what the error leaves in the outlines' misfit (a clean frame's ~3 um becomes ~40 um)."""
    import dataclasses

    from pipeline.simulate.imaging import CalibrationError
    from pipeline.validate.imaging import perfect_method_tips

    cat, pts, masks, fit = arc_frame
    ce = CalibrationError()
    ours, ours_sig, bound, to_bound, nees_values, shifted = [], [], [], [], [], 0
    for seed in range(8):
        bad = ce.perturb(rig, np.random.default_rng(seed))  # it carries the calibration's sigmas
        b = perfect_method_tips(rig, bad, pts[-1][None])[0]
        nosig = dict.fromkeys(("sigma_f_px", "sigma_c_px", "sigma_rot_rad", "sigma_t_m"))
        bare = {n: dataclasses.replace(c, **nosig) for n, c in bad.cameras.items()}
        res = refine_tip(fit, masks, bare, cat)
        assert set(res.disagreement_px) == {"top", "side"}
        shifted += bool(res.view_shift_px)
        ours.append(np.linalg.norm(res.tip_world - pts[-1]))
        bound.append(np.linalg.norm(b - pts[-1]))
        to_bound.append(np.linalg.norm(res.tip_world - b))
        cams = bad.cameras
        for c in cams.values():
            assert c.sigma_c_px == ce.sigma_pp_px and c.sigma_t_m == ce.sigma_trans_m
            assert c.sigma_rot_rad == pytest.approx(np.radians(ce.sigma_rot_deg))
            assert c.sigma_f_px == pytest.approx(ce.sigma_focal_rel * c.K[0, 0], rel=0.01)
        with_sigma = refine_tip(fit, masks, cams, cat)
        ours_sig.append(np.linalg.norm(with_sigma.tip_world - pts[-1]))
        # without the sigmas only the misfit the error leaves in the outlines counts
        assert np.trace(with_sigma.cov_world_m2) > 3 * np.trace(res.cov_world_m2)
        d = with_sigma.tip_world - pts[-1]
        nees_values.append(float(d @ np.linalg.solve(with_sigma.cov_world_m2, d)))

    def rms(v):
        return float(np.sqrt(np.mean(np.square(v))))

    print(
        f"ours {rms(ours) * 1e3:.3f} (stated sigmas {rms(ours_sig) * 1e3:.3f}) mm, bound {rms(bound) * 1e3:.3f} mm, NEES {nees_values}"
    )
    assert rms(ours) <= 1.5 * rms(bound)
    assert rms(ours_sig) <= 1.5 * rms(bound)
    assert rms(to_bound) < 0.75 * rms(bound)
    # the views disagree significantly in most draws, and those fit a shift per view
    assert shifted >= 4
    assert np.mean(nees_values) < 12.0  # 3 for the draws' distribution; 8 draws scatter


def test_compiled_loop_matches_the_python_loop(rig, arc_frame, monkeypatch):
    """The Gauss-Newton loop compiled (pipeline/tip_kernels.py) against the Python loop kept in
    pipeline/tip.py: the same tip (to 1e-12 m), axis, iterations, points, covariance and noise
    on an exact and a noisy frame, from near and from a start 1.5 mm off, and the same error
    on a start the gates lose."""
    import pipeline.tip as tip_mod

    cat, pts, masks, fit = arc_frame
    noisy = _noisy_masks(rig, cat, pts, masks, np.random.default_rng(3), 0.25)
    far = _perturbed_fit(pts, 5, np.random.default_rng(2), shift_m=1.5e-3, tilt_rad=0.14)
    for m, f in ((masks, fit), (noisy, fit), (masks, far)):
        got = refine_tip(f, m, rig.cameras, cat)
        monkeypatch.setattr(tip_mod, "_COMPILED_LOOP", False)
        ref = refine_tip(f, m, rig.cameras, cat)
        monkeypatch.setattr(tip_mod, "_COMPILED_LOOP", True)
        np.testing.assert_allclose(got.tip_world, ref.tip_world, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got.direction_world, ref.direction_world, rtol=0, atol=1e-12)
        assert (got.iterations, got.converged, got.n_points) == (
            ref.iterations,
            ref.converged,
            ref.n_points,
        )
        np.testing.assert_allclose(got.cov_world_m2, ref.cov_world_m2, rtol=1e-9, atol=0)
        for n in got.noise_px:
            assert got.noise_px[n] == pytest.approx(ref.noise_px[n], rel=1e-9)
    # too few points: the same message either way
    lost = {n: np.zeros_like(v) for n, v in masks.items()}
    lost["top"] = masks["top"]
    msgs = []
    for compiled in (True, False):
        monkeypatch.setattr(tip_mod, "_COMPILED_LOOP", compiled)
        with pytest.raises(ValueError, match="outline points") as e:
            refine_tip(fit, lost, rig.cameras, cat)
        msgs.append(str(e.value))
    assert msgs[0] == msgs[1]


def test_compiled_hull_matches_opencv():
    """The rim's convex hull (monotone chain on float32-rounded points) has OpenCV's vertices:
    random clouds, two ellipses as a magnet's caps project, and points on a grid (collinear
    runs and duplicates)."""
    import cv2

    from pipeline.tip_kernels import convex_hull_nb

    rng = np.random.default_rng(8)
    phi = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    sets = [rng.normal(size=(96, 2)) * [80.0, 30.0] + [900.0, 600.0] for _ in range(20)]
    for k in range(20):
        a, b, ang = rng.uniform(5, 40), rng.uniform(1, 40), rng.uniform(0, np.pi)
        ring = np.column_stack([a * np.cos(phi), b * np.sin(phi)])
        R = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        shift = rng.uniform(-60, 60, 2) * (k % 4 != 0)  # every fourth: caps on one another
        sets.append(np.vstack([ring, ring + shift]) @ R.T + [1000.3, 512.7])
    sets.append(np.array([[x, y] for x in range(5) for y in range(4)] * 2, float))
    for P in sets:
        got = np.sort(convex_hull_nb(P))
        ref = cv2.convexHull(P.astype(np.float32), returnPoints=False)[:, 0]
        # the same vertices (a duplicate vertex may be either of its copies)
        P32 = P.astype(np.float32)
        assert {tuple(p) for p in P32[got]} == {tuple(p) for p in P32[ref]}
        assert len(got) == len(ref)


def test_pseudo_angle_orders_as_atan2():
    """The pseudo-angle that finds a point's hull sector orders directions as atan2 does, with
    the same cut along -x: the same sort of 2000 random directions (axes and diagonals
    included) and the same sector of each among 40 vertex directions."""
    from pipeline.refine_kernels import pseudo_angle

    rng = np.random.default_rng(4)
    v = np.vstack([rng.normal(size=(2000, 2)), [[1, 0], [0, 1], [-1, 0], [0, -1], [1, 1], [-1, -1], [-2, 1e-9]]])  # fmt: skip
    pa = np.array([pseudo_angle(dy, dx) for dx, dy in v])
    at = np.arctan2(v[:, 1], v[:, 0])
    np.testing.assert_array_equal(np.argsort(pa, kind="stable"), np.argsort(at, kind="stable"))
    o = np.argsort(at[:40])  # 40 vertex directions
    sect_pa = np.searchsorted(pa[:40][o], pa)
    sect_at = np.searchsorted(at[:40][o], at)
    np.testing.assert_array_equal(sect_pa[40:], sect_at[40:])
    assert pseudo_angle(0.0, 0.0) == 0.0


def test_compiled_similarity_part_matches_numpy():
    """The views' similarity fit compiled (pipeline/tip_kernels.py) against the NumPy version:
    points round an outline (shift and turn) and on one straight edge (shift only)."""
    from pipeline.tip import _similarity_part

    rng = np.random.default_rng(5)
    a = np.linspace(0.0, 2.0 * np.pi, 200, endpoint=False)
    ring = np.column_stack([np.cos(a), np.sin(a)])
    edge = np.tile([[0.0, 1.0]], (80, 1))
    for pts, nrm in ((300.0 + 40.0 * ring, ring), (np.column_stack([np.arange(80.0), np.zeros(80)]), edge)):  # fmt: skip
        r = rng.normal(0.0, 0.3, len(pts)) + nrm @ [0.4, -0.2]
        np.testing.assert_allclose(
            _similarity_part(pts, nrm, r), _similarity_part_numpy(pts, nrm, r), rtol=0, atol=1e-12
        )


def _similarity_part_numpy(pts: np.ndarray, nrm: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The NumPy version of pipeline/tip.py ``_similarity_part`` (before it was compiled)."""
    w = np.linalg.eigvalsh(nrm.T @ nrm / max(len(nrm), 1))
    if w[0] < 0.1:
        return nrm @ np.linalg.lstsq(nrm, r, rcond=None)[0]
    q = pts - pts.mean(axis=0)
    turn = nrm[:, 1] * q[:, 0] - nrm[:, 0] * q[:, 1]
    A = np.column_stack([nrm[:, 0], nrm[:, 1], turn])
    return A @ np.linalg.lstsq(A, r, rcond=None)[0]
