"""The per-frame consistency checks (pipeline/quality.py) on the sample's exact silhouettes."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import QualityConfig
from pipeline.fitting import linkfit_from_centerline
from pipeline.quality import assess, reprojection
from pipeline.recording import open_recording

SAMPLE = Path(__file__).resolve().parents[1] / "recordings" / "sample"


@pytest.fixture(scope="module")
def scene():
    rec = open_recording(SAMPLE)
    fr = rec.frame(5)
    assert fr.truth is not None and fr.truth.masks
    masks = {c: np.asarray(m, bool) for c, m in fr.truth.masks.items()}
    return rec, fr.truth.centerline_world, masks


def _fit(rec, C):
    return linkfit_from_centerline(np.asarray(C, float), None, rec.T_world_base)


def _judge(rec, C, masks, reasons=()):
    return assess(
        _fit(rec, C),
        rec.catheter,
        rec.T_world_base,
        QualityConfig(),
        masks=masks,
        cameras=rec.rig.cameras,
        refinement_reasons=reasons,
    )


def test_the_true_shape_on_its_exact_masks_is_ok(scene):
    rec, C, masks = scene
    a = _judge(rec, C, masks)
    assert a.quality == "ok" and a.reason == ""
    for cam in masks:
        assert a.metrics[f"{cam}_on_mask"] > 0.99
        assert a.metrics[f"{cam}_unexplained"] < 0.01
    assert abs(a.metrics["length_err_mm"]) < 0.2 and a.metrics["base_err_mm"] < 0.05


def test_a_stub_fitted_to_part_of_the_catheter_is_suspect(scene):
    """Issue 13's low-contrast failure: a ~10 mm stub at the base, every frame 'ok'."""
    rec, C, masks = scene
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C, axis=0), axis=1))])
    a = _judge(rec, C[s <= 0.010], masks)
    assert a.quality == "suspect"
    assert "fitted length" in a.reason and "unexplained" in a.reason


def test_a_shape_beside_the_catheter_is_suspect(scene):
    rec, C, masks = scene
    a = _judge(rec, np.asarray(C) + np.array([0.0, 0.0, 0.003]), masks)  # 3 mm up: off both masks
    assert a.quality == "suspect"
    assert "from the known base" in a.reason and "off the mask" in a.reason


def test_a_mask_with_more_than_the_catheter_is_degraded(scene):
    """A shadow or a tool segmented with the catheter: the shape lies on the mask but does not
    explain all of it; the shape itself is consistent, so the frame is degraded, not suspect."""
    rec, C, masks = scene
    cam = next(iter(masks))
    m = masks[cam].copy()
    ys, xs = np.nonzero(m)
    dy = int(0.4 * (ys.max() - ys.min())) + 40
    m[np.clip(ys + dy, 0, m.shape[0] - 1), xs] = True  # a copy of the silhouette, shifted
    a = _judge(rec, C, {**masks, cam: m})
    assert a.quality == "degraded" and f"{cam}:" in a.reason and "unexplained" in a.reason


def test_a_base_hidden_in_a_sheath_is_degraded_not_suspect(scene):
    """The visible body starts 5 mm along the insertion axis (a sheath over the base): the
    base is off and the fitted length short by what is hidden, consistently."""
    rec, C, masks = scene
    C = np.asarray(C)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C, axis=0), axis=1))])
    seen = C[s >= 0.005]
    hidden_masks = dict(masks)  # the sheath hides the first 5 mm in both views
    a = _judge(rec, seen, hidden_masks)
    assert a.quality == "degraded", a.reason
    assert "hidden along the insertion axis" in a.reason
    # hidden: the arc length to the first seen sample (straight there: the base is clamped)
    assert a.metrics["base_hidden_mm"] == pytest.approx(1e3 * s[s >= 0.005][0], abs=0.05)
    # the same offset across the insertion axis is no sheath: suspect
    off = C + 0.005 * np.asarray(rec.T_world_base)[:3, 0]
    assert _judge(rec, off, masks).quality == "suspect"


def test_a_refused_refinement_degrades_an_otherwise_consistent_frame(scene):
    rec, C, masks = scene
    a = _judge(rec, C, masks, reasons=("tip not refined: misfit 0.9 px",))
    assert a.quality == "degraded" and a.reason == "tip not refined: misfit 0.9 px"


def test_clouds_without_masks_check_length_and_base_only(scene):
    rec, C, _ = scene
    a = assess(_fit(rec, C), rec.catheter, rec.T_world_base, QualityConfig())
    assert a.quality == "ok" and not any("on_mask" in k for k in a.metrics)
    short = replace(rec.catheter, length_m=rec.catheter.length_m * 1.2)
    assert assess(_fit(rec, C), short, rec.T_world_base, QualityConfig()).quality == "suspect"


def test_reprojection_of_a_shape_outside_the_image_is_off_the_mask(scene):
    rec, C, masks = scene
    cam = next(iter(masks))
    on, _ = reprojection(
        np.asarray(C) + np.array([1.0, 0, 0]), rec.catheter, rec.rig.cameras[cam], masks[cam], 3.0
    )
    assert on == 0.0


def test_a_low_contrast_silhouette_degrades_the_frame(scene):
    """At CNR ~3 the outline found lies inside the true one (validate imaging: the tip 0.7-1 mm
    short with a refinement that looks fine): the frame says so. At 9 DN noise (CNR ~12) it
    does not."""
    rec, C, masks = scene
    low = {f"{c}_cnr": 2.8 for c in masks}
    a = assess(_fit(rec, C), rec.catheter, rec.T_world_base, QualityConfig(),
               masks=masks, cameras=rec.rig.cameras, image_quality=low)  # fmt: skip
    assert a.quality == "degraded" and "contrast-to-noise 2.8" in a.reason
    assert "the outline is biased" in a.reason
    # the segmentation's translucent-tube edge (segmentation/translucent.py): still degraded,
    # and the reason names the model the outline rests on instead of a bias
    model = {**low, **{f"{c}_translucent": 1.0 for c in masks}}
    m = assess(_fit(rec, C), rec.catheter, rec.T_world_base, QualityConfig(),
               masks=masks, cameras=rec.rig.cameras, image_quality=model)  # fmt: skip
    assert m.quality == "degraded" and "translucent-tube model" in m.reason
    assert "biased" not in m.reason
    fine = {f"{c}_cnr": 12.0 for c in masks}
    b = assess(_fit(rec, C), rec.catheter, rec.T_world_base, QualityConfig(),
               masks=masks, cameras=rec.rig.cameras, image_quality=fine)  # fmt: skip
    assert b.quality == "ok"


def test_mask_box_equals_opencv():
    """The mask's bounding box read eight pixels at a time equals cv2.boundingRect: blobs at
    the image's corners and edges, a single pixel in each byte of a word, an empty mask, and
    widths that are not whole words (OpenCV's own)."""
    import cv2

    from pipeline.quality import mask_box

    rng = np.random.default_rng(2)
    for shape in [(1216, 1936), (64, 40), (37, 53)]:
        H, W = shape
        assert mask_box(np.zeros(shape, bool)) == (0, 0, 0, 0)
        boxes = [(0, 0, 3, 2), (H - 1, W - 1, H, W), (5, 0, 9, 1), (0, W - 2, H, W)]
        boxes += [(y, x, y + 1, x + 1) for y, x in zip(range(8), range(16, 24), strict=True)]
        for _ in range(20):
            (y0, y1), (x0, x1) = np.sort(rng.integers(0, H, 2)), np.sort(rng.integers(0, W, 2))
            boxes.append((y0, x0, y1, x1))
        for y0, x0, y1, x1 in boxes:
            m = np.zeros(shape, bool)
            m[y0 : max(y1, y0 + 1), x0 : max(x1, x0 + 1)] = True
            m[rng.integers(0, H), rng.integers(0, W)] |= rng.random() < 0.5
            assert mask_box(m) == tuple(cv2.boundingRect(m.view(np.uint8))), (shape, y0, x0)


def test_mask_box_kept_for_its_array_and_taken_once():
    """A box kept (``keep``) is given back to the same array (``reuse``) once, without
    reading it: the mask changed in between shows the kept box, and the next reuse reads
    the changed mask. Another array of the same contents is read afresh."""
    from pipeline.quality import mask_box

    m = np.zeros((64, 80), bool)
    m[10:20, 30:41] = True
    assert mask_box(m, keep=True) == (30, 10, 11, 10)
    other = m.copy()
    other[0, 0] = True
    assert mask_box(other, reuse=True) == (0, 0, 41, 20)  # not m's box
    m[50, 70] = True  # changed after keep: the kept box is what reuse is for
    assert mask_box(m, reuse=True) == (30, 10, 11, 10)
    assert mask_box(m, reuse=True) == (30, 10, 41, 41)  # taken once: read again
    assert mask_box(m) == (30, 10, 41, 41)


def test_unexplained_counts_match_numpy():
    """The compiled counts of the re-projection (mask pixels in the tube's box, those off the
    tube) equal NumPy's on random masks and tubes, boxes at the mask's corners."""
    from pipeline.refine_kernels import unexplained_nb

    rng = np.random.default_rng(4)
    for _ in range(50):
        H, W = int(rng.integers(5, 60)), int(rng.integers(5, 90))
        m8 = (rng.random((H, W)) < rng.random()).view(np.uint8)
        h, w = int(rng.integers(1, H + 1)), int(rng.integers(1, W + 1))
        y0, x0 = int(rng.integers(0, H - h + 1)), int(rng.integers(0, W - w + 1))
        tube = (rng.random((h, w)) < rng.random()).astype(np.uint8)
        box = m8[y0 : y0 + h, x0 : x0 + w] != 0
        assert unexplained_nb(m8, tube, x0, y0) == (int(box.sum()), int((box & (tube == 0)).sum()))


def test_mask_box_within_a_box_the_mask_is_empty_outside():
    """``within``: the box of a mask that is empty outside a given box (its segmentation
    ROI), read in that box only, equals the whole mask's; boxes at the image's edges, not on
    whole words, and an empty ROI."""
    from pipeline.quality import mask_box

    rng = np.random.default_rng(7)
    H, W = 120, 160
    for _ in range(60):
        x0, x1 = np.sort(rng.integers(0, W + 1, 2))
        y0, y1 = np.sort(rng.integers(0, H + 1, 2))
        m = np.zeros((H, W), bool)
        m[y0:y1, x0:x1] = rng.random((y1 - y0, x1 - x0)) < rng.random() * 0.1
        box = (int(x0), int(y0), int(x1), int(y1))
        assert mask_box(m, within=box) == mask_box(m), box


def test_tip_reach_is_the_95_percent_ellipsoids_longest_semi_axis():
    from scipy.stats import chi2

    from pipeline.quality import tip_reach_m

    rng = np.random.default_rng(3)
    R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    sd_m = np.array([0.02e-3, 0.05e-3, 0.3e-3])
    C = R @ np.diag(sd_m**2) @ R.T
    assert tip_reach_m(C) == pytest.approx(np.sqrt(chi2.ppf(0.95, 3)) * 0.3e-3, rel=1e-9)
    # the reach bounds 95 % of the errors the covariance describes (more: it is the longest axis)
    e = rng.multivariate_normal(np.zeros(3), C, size=20000)
    assert np.mean(np.linalg.norm(e, axis=1) <= tip_reach_m(C)) >= 0.95
    assert np.isnan(tip_reach_m(None))


def test_an_uncertain_tip_degrades_an_ok_frame_and_is_named_on_any_other(scene):
    from pipeline.quality import Assessment, with_uncertainty

    rec, C, masks = scene
    cfg = QualityConfig()
    judged = _judge(rec, C, masks)
    assert judged.quality == "ok"
    small = np.diag([1e-5, 1e-5, 0.1e-3]) ** 2  # reach 0.28 mm
    large = np.diag([1e-5, 1e-5, 0.2e-3]) ** 2  # reach 0.56 mm > 0.5 mm
    kept = with_uncertainty(judged, small, cfg)
    assert kept.quality == "ok" and kept.reasons == ()
    assert kept.metrics["tip_reach_mm"] == pytest.approx(0.2795, abs=1e-4)
    worse = with_uncertainty(judged, large, cfg)
    assert worse.quality == "degraded"
    assert worse.reason == "tip uncertain: its 95 % ellipsoid reaches 0.56 mm (> 0.5 mm)"
    bad = Assessment("suspect", ("fitted length 40.0 mm",), {})
    both = with_uncertainty(bad, large, cfg)
    assert both.quality == "suspect" and both.reasons[0] == "fitted length 40.0 mm"
    assert len(both.reasons) == 2
    assert with_uncertainty(judged, None, cfg).quality == "ok"
    assert with_uncertainty(judged, large, QualityConfig(tip_reach_m=1e-3)).quality == "ok"
