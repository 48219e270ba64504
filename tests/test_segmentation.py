"""Segmentation against the exact silhouettes of the renderer (thesis §2.4 stereo masks)."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration import Rig
from pipeline.config import SegmentationConfig
from pipeline.segmentation import BackgroundModel, segment
from pipeline.simulate.catheter import bigmag_catheter
from pipeline.simulate.render import Renderer
from pipeline.simulate.scenarios import planar_shape_world

RIG = Path(__file__).resolve().parents[1] / "calibration" / "rigs" / "bigmag_synthetic.yaml"
T_WB = np.array([[0.0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1]])


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def shape(cat, bend_deg: float, azimuth_deg: float):
    s = np.linspace(0.0, cat.length_m, 300)
    k = math.radians(bend_deg) / cat.body_length_m
    pts, tg, _ = planar_shape_world(
        T_WB, s, np.array([0.0, cat.body_length_m]), np.array([k]), math.radians(azimuth_deg)
    )
    return s, pts, tg


@pytest.fixture(scope="module")
def scene():
    rig = Rig.load(RIG)
    cat = bigmag_catheter()
    r = Renderer(rig, cat, seed=3)
    s, pts, tg = shape(cat, 70.0, 35.0)
    return r, r.render(pts, s_m=s, tangents_world=tg, frame_seed=1)


def test_rendered_silhouettes_match_exact_masks(scene):
    r, fr = scene
    bgs = {c: r.background(c) for c in r.cameras}
    sil = segment(fr.images, bgs, SegmentationConfig())
    for cam in r.cameras:
        truth = fr.masks[cam].astype(bool)
        assert truth.sum() > 5000
        assert iou(sil.masks[cam], truth) >= 0.98, cam  # issue target 0.95
        assert sil.quality[cam] > 0.8
    # a plain fixed threshold (no half-contrast edge, no hole filling) sits in the blur's tail
    plain = segment(fr.images, bgs, SegmentationConfig(half_max_px=0, fill_holes_px=0))
    assert iou(plain.masks["top"], fr.masks["top"].astype(bool)) < iou(
        sil.masks["top"], fr.masks["top"].astype(bool)
    )


def test_clutter_is_removed_and_lowers_quality(scene):
    r, fr = scene
    bgs = {c: r.background(c) for c in r.cameras}
    img = fr.images["top"].copy()
    rng = np.random.default_rng(0)
    for _ in range(40):  # dark dust specks of a few pixels
        x, y = int(rng.integers(20, 1900)), int(rng.integers(20, 1190))
        cv2.circle(img, (x, y), 2, 20, -1)
    sil = segment({"top": img}, bgs, SegmentationConfig())
    truth = fr.masks["top"].astype(bool)
    assert iou(sil.masks["top"], truth) >= 0.98
    clean = segment({"top": fr.images["top"]}, bgs, SegmentationConfig())
    assert sil.quality["top"] < clean.quality["top"]


def test_learnt_median_background_from_a_moving_catheter():
    rig = Rig.load(RIG)
    cat = bigmag_catheter()
    r = Renderer(rig, cat, seed=5, cameras=["top"])
    frames = []
    for i, az in enumerate((0.0, 72.0, 144.0, 216.0, 288.0)):
        s, pts, tg = shape(cat, 80.0, az)
        frames.append(r.render(pts, s_m=s, tangents_world=tg, frame_seed=i))
    model = BackgroundModel.learn([f.images for f in frames], n_frames=5)
    sil = segment(frames[2].images, model.backgrounds, SegmentationConfig())
    # a per-pixel median is the empty scene only where the catheter covered fewer than half
    # of the frames; the base near the inserter is covered in all of them (a known limit)
    cover = np.sum([f.masks["top"].astype(bool) for f in frames], axis=0)
    learnable = cover <= 2
    truth = frames[2].masks["top"].astype(bool)
    assert iou(sil.masks["top"] & learnable, truth & learnable) >= 0.95
    assert (truth & ~learnable).sum() > 0


def test_colour_and_16_bit_images():
    bg = np.full((200, 300), 180, np.uint8)
    img = bg.copy()
    cv2.line(img, (20, 100), (280, 110), 60, 15)
    truth = cv2.line(np.zeros_like(bg), (20, 100), (280, 110), 1, 15).astype(bool)
    cfg = SegmentationConfig(min_area_px=50)
    colour = segment(
        {"c": cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)},
        {"c": cv2.cvtColor(bg, cv2.COLOR_GRAY2BGR)},
        cfg,
    )
    deep = segment({"c": img.astype(np.uint16) * 257}, {"c": bg.astype(np.uint16) * 257}, cfg)
    assert iou(colour.masks["c"], truth) >= 0.95 and iou(deep.masks["c"], truth) >= 0.95


def test_bad_input_names_the_camera():
    img = np.zeros((50, 60), np.uint8)
    with pytest.raises(ValueError, match=r"'side'.*no background"):
        segment({"side": img}, {"side": None}, SegmentationConfig())
    with pytest.raises(ValueError, match=r"'top'.*background is 40x50"):
        segment({"top": img}, {"top": np.zeros((50, 40), np.uint8)}, SegmentationConfig())
    with pytest.raises(ValueError, match="'top'"):
        segment({"top": np.zeros((5, 5, 7))}, {"top": img}, SegmentationConfig())
    # no catheter in view: an empty mask of quality 0, not an error
    sil = segment({"top": img}, {"top": img}, SegmentationConfig())
    assert not sil.masks["top"].any() and sil.quality["top"] == 0.0


def test_dark_or_half_dark_frame_is_an_error_naming_the_camera(scene):
    # lights off / lens cap: the whole image (or half) differs from the background; it must
    # not become a silhouette of the whole image that carves the whole workspace
    r, fr = scene
    bgs = {c: r.background(c) for c in r.cameras}
    dark = np.zeros_like(fr.images["top"])
    with pytest.raises(ValueError, match=r"camera 'top': silhouette covers 100% of the image"):
        segment({"top": dark}, bgs, SegmentationConfig())
    half = fr.images["side"].copy()
    half[: half.shape[0] // 2] = 0
    with pytest.raises(ValueError, match=r"camera 'side': silhouette covers (49|50|51)%"):
        segment({"side": half}, bgs, SegmentationConfig())
    # the catheter itself (~1% of the image) is far below the default limit, not below 0.5%
    segment(fr.images, bgs, SegmentationConfig())
    with pytest.raises(ValueError, match="covers 1% of the image"):
        segment(fr.images, bgs, SegmentationConfig(max_foreground_fraction=0.005))


def test_small_holes_filled_as_the_scipy_reference():
    from scipy import ndimage

    img = np.full((300, 400), 200, np.uint8)
    cv2.line(img, (20, 150), (380, 160), 40, 31)  # the body
    cv2.circle(img, (300, 150), 60, 40, 25)  # a curled loop: a large hole (kept open)
    cv2.circle(img, (100, 152), 4, 200, -1)  # specular highlights: small holes (filled)
    cv2.rectangle(img, (160, 150), (166, 156), 200, -1)
    cfg = SegmentationConfig(
        threshold_mode="fixed",
        min_area_px=50,
        fill_holes_px=400,
        half_max_px=0,
        open_px=0,
        close_px=0,
    )
    sil = segment({"c": img}, {"c": np.full_like(img, 200)}, cfg)
    raw = img < 200 - cfg.threshold
    lab, n = ndimage.label(~raw)  # 4-connected background regions
    border = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    sizes = ndimage.sum(np.ones_like(lab), lab, index=np.arange(n + 1))
    small = [k for k in range(1, n + 1) if k not in border and sizes[k] <= cfg.fill_holes_px]
    assert len(small) == 2 and n - len(border) >= 3  # two highlights and the loop's inside
    assert np.array_equal(sil.masks["c"], raw | np.isin(lab, small))


def _write_one_camera_recording(path, shapes, rig, cat, r):
    from pipeline.recording.folder import write_recording
    from pipeline.types import Frame

    frames = []
    for i, (bend, az) in enumerate(shapes):
        s, pts, tg = shape(cat, bend, az)
        rf = r.render(pts, s_m=s, tangents_world=tg, frame_seed=i)
        frames.append(Frame(i, i * 10**8, dict(rf.images), np.zeros(3)))
    return write_recording(path, frames, rig=rig, catheter=cat, frame_rate_hz=10.0)


def test_background_learnt_from_a_still_catheter_is_refused(tmp_path):
    from pipeline.recording import open_recording

    rig = Rig.load(RIG)
    cat = bigmag_catheter()
    r = Renderer(rig, cat, seed=5)
    cfg = SegmentationConfig(background_frames=3)
    # the catheter sits still: the median of the frames is the catheter, silhouettes would be
    # empty; the error says so and what to do
    still = _write_one_camera_recording(tmp_path / "still", [(80.0, 30.0)] * 3, rig, cat, r)
    with pytest.raises(
        ValueError, match=r"camera '(top|side)'.*did not move.*background_(top|side)\.png"
    ):
        BackgroundModel.from_recording(open_recording(still), cfg)
    # the same catheter moving: a usable background (the frames differ from it)
    moving = [(80.0, 0.0), (80.0, 120.0), (80.0, 240.0)]
    path = _write_one_camera_recording(tmp_path / "moving", moving, rig, cat, r)
    rec = open_recording(path)
    model = BackgroundModel.from_recording(rec, cfg)
    fr = next(iter(rec))
    sil = segment(fr.images, model.for_frame(fr), cfg)
    assert all(sil.masks[c].sum() > 5000 for c in rec.cameras)


@pytest.mark.parametrize("seed", range(4))
def test_compiled_count_box_and_areas_match_opencv(seed):
    # segment_one's compiled count + box and component areas against the OpenCV calls they
    # replace (countNonZero, boundingRect, connectedComponentsWithStats' CC_STAT_AREA)
    from pipeline.segmentation import _count_box, _label_areas

    rng = np.random.default_rng(seed)
    for H, W in ((120, 200), (97, 64), (50, 37)):  # 37: no 64-bit rows, the OpenCV path
        img = np.zeros((H, W), np.uint8)
        for _ in range(rng.integers(0, 6)):
            x, y = int(rng.integers(0, W)), int(rng.integers(0, H))
            cv2.circle(img, (x, y), int(rng.integers(1, 15)), 255, -1)
        specks = rng.random((H, W)) < 0.002
        img[specks] = 255
        n, box = _count_box(img)
        assert n == cv2.countNonZero(img) and box == cv2.boundingRect(img)
        for conn in (4, 8):
            nl, labels, stats, _ = cv2.connectedComponentsWithStats(img, connectivity=conn)
            np.testing.assert_array_equal(_label_areas(labels, nl), stats[:, cv2.CC_STAT_AREA])
    empty = np.zeros((16, 24), np.uint8)
    assert _count_box(empty) == (0, cv2.boundingRect(empty))


def test_compiled_count_box_above_a_threshold_matches_opencv():
    # the count and box of |image - background| > threshold, a word at a time, against
    # cv2.threshold + countNonZero + boundingRect, for every threshold the word test takes
    from pipeline.segmentation import _count_box_above

    rng = np.random.default_rng(7)
    for t in range(128):
        H, W = int(rng.integers(1, 40)), 8 * int(rng.integers(1, 12))
        d = rng.integers(0, 256, (H, W)).astype(np.uint8)
        if t % 2:
            d[rng.random((H, W)) > 0.02] = 0  # sparse, as a difference image
        _, raw = cv2.threshold(d, t + 0.5, 255, cv2.THRESH_BINARY)  # d > floor(t + 0.5)
        assert _count_box_above(d, t) == (cv2.countNonZero(raw), cv2.boundingRect(raw))
    assert _count_box_above(d, 128) is None  # above 127: OpenCV's path
    assert _count_box_above(np.zeros((4, 12), np.uint8), 10) is None  # rows not whole words


# ---------------------------------------------------------------------------------------------
# issue 13 item 2: noise-based thresholds, gain and offset, shadows, low contrast, a learnt
# background that holds the catheter, and the region of interest (issue 15 item 5)


def _textured_backdrop(shape=(480, 640), seed=0) -> np.ndarray:
    """A backdrop with low-frequency blotches (+-14 DN around 170) and 1 DN grain (float)."""
    rng = np.random.default_rng(seed)
    H, W = shape
    blot = cv2.resize(rng.normal(0, 1, (H // 40, W // 40)), (W, H), interpolation=cv2.INTER_CUBIC)
    return 170.0 + 14.0 * blot / blot.std() + rng.normal(0, 1.0, shape)


def _tube(shape, p0, p1, width_px) -> np.ndarray:
    return cv2.line(np.zeros(shape, np.uint8), p0, p1, 1, width_px).astype(bool)


@pytest.mark.parametrize("sigma", [1.0, 4.0, 9.0])
def test_noise_estimate_matches_the_known_sigma(sigma):
    from pipeline.segmentation.stats import background_bands, frame_stats

    rng = np.random.default_rng(int(sigma))
    bg_f = _textured_backdrop((1216, 1936))
    bg = np.clip(np.rint(bg_f), 0, 255).astype(np.uint8)
    tube = _tube(bg.shape, (300, 600), (1500, 700), 28)
    scene = np.where(tube, 60.0, bg)  # a dark catheter: an outlier to the median
    img = np.clip(np.rint(scene + rng.normal(0, sigma, bg.shape)), 0, 255).astype(np.uint8)
    st = frame_stats(img, background_bands(bg, 4, 8), 4, 8, True, 1.5, 40.0)
    # the image is the (8-bit) background plus noise, rounded: the residual is the rounded
    # noise, of variance sigma^2 + 1/12 DN^2
    expect = math.sqrt(sigma**2 + 1 / 12)
    # the trimmed sigma's relative standard error on ~18 k samples is ~0.6 %: 3 % is 5 of it
    assert st.sigma_dn == pytest.approx(expect, rel=0.03)
    # white noise: block means of 4 x 4 pixels have a quarter of it (~18 k blocks)
    assert st.sigma_block_dn == pytest.approx(expect / 4, rel=0.06)
    assert st.gain == pytest.approx(1.0, abs=0.01)
    # and segment() reports it per camera
    sil = segment({"c": img}, {"c": bg}, SegmentationConfig())
    assert sil.quality["c_noise_dn"] == pytest.approx(expect, rel=0.03)
    assert iou(sil.masks["c"], tube) >= 0.97


@pytest.mark.parametrize("seed", range(3))
def test_hysteresis_matches_the_scipy_reference(seed):
    from scipy import ndimage

    from pipeline.segmentation import hysteresis

    rng = np.random.default_rng(seed)
    d = cv2.GaussianBlur(rng.normal(0, 1, (300, 400)).astype(np.float32), (0, 0), 2.0) * 5
    strong, weak = 2.0, 0.8
    lab, _n = ndimage.label(d > weak, structure=np.ones((3, 3)))  # 8-connected
    seeded = np.unique(lab[d > strong])
    ref = np.isin(lab, seeded[seeded > 0])
    got = hysteresis(d, strong, weak)
    assert ref.sum() > 100 and (d > weak).sum() > ref.sum()  # growth and drops both happen
    assert np.array_equal(got, ref)


def test_gain_and_offset_are_recovered_and_followed():
    from pipeline.segmentation.stats import background_bands, frame_stats

    rng = np.random.default_rng(1)
    bg_f = _textured_backdrop((600, 800))
    bg = np.clip(np.rint(bg_f), 0, 255).astype(np.uint8)
    tube = _tube(bg.shape, (100, 300), (700, 350), 28)
    a, b = 1.25, -7.0  # auto-exposure after a lamp dimmed: +36 DN on the backdrop
    scene = np.where(tube, 50.0, a * bg + b) + rng.normal(0, 2.0, bg.shape)
    img = np.clip(np.rint(scene), 0, 255).astype(np.uint8)
    st = frame_stats(img, background_bands(bg, 4, 8), 4, 8, True, 1.5, 40.0)
    assert st.applied
    assert st.gain == pytest.approx(a, abs=0.01)
    assert st.offset_dn == pytest.approx(b, abs=1.5)
    sil = segment({"c": img}, {"c": bg}, SegmentationConfig())
    assert iou(sil.masks["c"], tube) >= 0.97
    assert sil.quality["c_gain"] == pytest.approx(a, abs=0.01)
    # without following the gain the backdrop itself differs by ~36 DN: a bad frame
    with pytest.raises(ValueError, match="silhouette covers"):
        segment({"c": img}, {"c": bg}, SegmentationConfig(fit_gain_offset=False))


def _imaging(conditions, frames=12):
    from pipeline.simulate.imaging_render import ImagingRenderer, imaging_sequence

    seq = imaging_sequence(frames)
    r = ImagingRenderer(seq, conditions)
    from pipeline.segmentation import tube_prior

    return r, tube_prior(r.rig, seq.scene.catheter, seq.scene.T_world_base)


def test_the_catheters_shadow_is_not_the_catheter():
    from pipeline.simulate import imaging as im

    r, priors = _imaging([im.EmvaCamera(), im.Shadow()])
    bgs = {c: r.background(c) for c in r.cameras}
    for i in (2, 9):
        images, truth, _ = r.frame(i)
        sil = segment(images, bgs, SegmentationConfig(), priors=priors)
        # the shadow is darker than the backdrop by 25 % (~44 DN, above any fixed threshold
        # of the past) over an area like the catheter's own, beside it
        plain = segment(images, bgs, SegmentationConfig(shadow_radius_tubes=0.0))
        for cam in r.cameras:
            t = truth[cam].astype(bool)
            assert iou(sil.masks[cam], t) >= 0.99, (i, cam)
            assert (sil.masks[cam] & ~t).sum() < 0.01 * t.sum(), (i, cam)
        # without the cut the shadow beside the body is kept (the top lamp casts it across)
        t = truth["top"].astype(bool)
        assert iou(plain.masks["top"], t) < 0.9 < iou(sil.masks["top"], t)


def test_low_contrast_tube_at_cnr_2_is_recovered():
    from pipeline.simulate import imaging as im

    r, priors = _imaging([im.EmvaCamera(gain_db=24), im.LowContrast(cnr=2.0, magnet_cnr=3.0)])
    bgs = {c: r.background(c) for c in r.cameras}
    for i in (3, 8):
        images, truth, _ = r.frame(i)
        sil = segment(images, bgs, SegmentationConfig(), priors=priors)
        old = segment(images, bgs, SegmentationConfig(threshold_mode="fixed"), priors=priors)
        for cam in r.cameras:
            t = truth[cam].astype(bool)
            # A translucent tube's contrast follows its chord, sqrt(1 - t^2) across it: its
            # half-contrast edge is at t = 0.87 (IoU ~0.83 with the outline, before); the edge
            # at the blurred chord's rim level (segmentation/translucent.py) lies on the
            # outline, roughened by the noise (CNR 2 per pixel) by ~0.6 px RMS
            assert iou(sil.masks[cam], t) >= 0.95, (i, cam)
            assert sil.quality[f"{cam}_translucent"] == 1.0
            # the area within 1.5 % of the outline's (~0.2 px along all of its ~1700 px)
            assert sil.masks[cam].sum() == pytest.approx(t.sum(), rel=0.015), (i, cam)
            # nothing more than 2 px outside the outline but the noise's bumps on the edge
            # (the outline is ~1400 px long: 2 % of the area is ~0.35 px along all of it)
            near = cv2.dilate(t.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
            assert (sil.masks[cam] & ~near).sum() < 0.02 * t.sum(), (i, cam)
            assert 0.85 <= sil.quality[f"{cam}_length_fraction"] <= 1.1
            assert sil.quality[f"{cam}_base_found"] == 1.0
            assert 1.5 <= sil.quality[f"{cam}_cnr"] <= 4.0
            assert iou(old.masks[cam], t) < 0.3  # the fixed 25 DN sees nothing of it


def test_a_learnt_background_with_a_static_base_is_repaired():
    from pipeline.simulate import imaging as im

    r, priors = _imaging([im.EmvaCamera(), im.NoBackground()])
    r_bg, _ = _imaging([im.EmvaCamera()])
    frames = [r.frame(i) for i in range(12)]
    stack = {c: [f[0][c] for f in frames] for c in r.cameras}
    plain = BackgroundModel.learn([f[0] for f in frames], 12, SegmentationConfig())
    model = BackgroundModel.learn([f[0] for f in frames], 12, SegmentationConfig(), priors)
    for cam in r.cameras:
        true_bg = r_bg.background(cam).astype(np.int16)
        cover = np.sum([f[1][cam].astype(bool) for f in frames], axis=0)
        median = np.median(np.stack(stack[cam]), axis=0)
        held = cover > 6  # where the per-pixel median holds the catheter
        assert held.sum() > 2000  # the base never moves: the problem is real
        assert np.abs(median[held] - true_bg[held]).mean() > 50
        # repaired: the catheter is gone from the learnt image (inpainted along the base)
        err = np.abs(model.backgrounds[cam].astype(np.int16) - true_bg)
        assert np.percentile(err[held], 95) < 8, cam
        assert "inpainted" in model.notes[cam]
        # tested against the frames it came from: every silhouette reaches the base
        for images, truth, _ in frames[::3]:
            sil = segment(images, model.backgrounds, SegmentationConfig(), priors=priors)
            t = truth[cam].astype(bool)
            assert iou(sil.masks[cam], t) >= 0.97, cam
            assert sil.quality[f"{cam}_base_found"] == 1.0
    # without the tube prior only the time-based repair runs: the base stays in the image
    err = np.abs(plain.backgrounds["top"].astype(np.int16) - r_bg.background("top"))
    cover = np.sum([f[1]["top"].astype(bool) for f in frames], axis=0)
    assert np.percentile(err[cover == 12], 95) > 30


def test_roi_masks_equal_the_full_frame_masks(scene):
    from pipeline.segmentation import roi_around, tube_prior

    r, fr = scene
    bgs = {c: r.background(c) for c in r.cameras}
    rng = np.random.default_rng(2)
    noisy = {
        c: np.clip(im.astype(np.float64) + rng.normal(0, 6, im.shape), 0, 255).astype(np.uint8)
        for c, im in fr.images.items()
    }
    priors = tube_prior(r.rig, bigmag_catheter(), T_WB)
    for images in (fr.images, noisy):
        full = segment(images, bgs, SegmentationConfig(), priors=priors)
        roi = {c: roi_around(full.masks[c], 40) for c in r.cameras}
        part = segment(images, bgs, SegmentationConfig(), priors=priors, roi=roi)
        for cam in r.cameras:
            assert full.masks[cam].sum() > 5000
            assert np.array_equal(part.masks[cam], full.masks[cam]), cam
            assert part.quality[cam] == full.quality[cam]
        # an ROI that cuts the catheter: nothing outside it, the inside still a silhouette
        x0, y0, x1, y1 = roi["top"]
        cut = {"top": (x0, y0, (x0 + x1) // 2, y1)}
        half = segment({"top": images["top"]}, bgs, SegmentationConfig(), roi=cut)
        m = half.masks["top"]
        assert m.shape == full.masks["top"].shape
        assert not m[:, (x0 + x1) // 2 :].any()
        inside = full.masks["top"][:, : (x0 + x1) // 2]
        assert iou(m[:, : (x0 + x1) // 2], inside) >= 0.95


def test_cameras_on_threads_give_the_same_silhouettes_and_errors(scene):
    # [tracking] camera_threads: every camera but the first segmented on a pool's thread while
    # the caller does the first; the cameras are independent, so masks and figures are equal
    from concurrent.futures import ThreadPoolExecutor

    from pipeline.segmentation import roi_around, tube_prior

    r, fr = scene
    bgs = {c: r.background(c) for c in r.cameras}
    priors = tube_prior(r.rig, bigmag_catheter(), T_WB)
    one = segment(fr.images, bgs, SegmentationConfig(), priors=priors)
    roi = {c: roi_around(one.masks[c], 40) for c in r.cameras}
    with ThreadPoolExecutor(1) as pool:
        for box in (None, roi):
            ref = segment(fr.images, bgs, SegmentationConfig(), priors=priors, roi=box)
            par = segment(
                fr.images, bgs, SegmentationConfig(), priors=priors, roi=box, executor=pool
            )
            assert list(par.masks) == list(ref.masks) == list(r.cameras)
            for cam in r.cameras:
                assert ref.masks[cam].sum() > 5000
                assert np.array_equal(par.masks[cam], ref.masks[cam]), cam
            assert par.quality.keys() == ref.quality.keys()
            for k, v in ref.quality.items():  # (NaN where a figure does not apply)
                assert par.quality[k] == v or (math.isnan(v) and math.isnan(par.quality[k])), k
        # a bad camera's error still names it, whichever thread met it
        for bad in r.cameras:
            imgs = dict(fr.images)
            imgs[bad] = np.zeros((5, 5, 7))
            with pytest.raises(ValueError, match=f"'{bad}'"):
                segment(imgs, bgs, SegmentationConfig(), executor=pool)


def test_tube_prior_projects_the_base_and_scales_the_tube():
    from pipeline.segmentation import tube_prior

    rig = Rig.load(RIG)
    cat = bigmag_catheter()
    pri = tube_prior(rig, cat, T_WB)
    for name, cam in rig.cameras.items():
        p = pri[name]
        np.testing.assert_allclose(p.base_px, cam.project(T_WB[None, :3, 3])[0], atol=1e-9)
        z = cam.to_camera(T_WB[None, :3, 3])[0, 2]
        assert p.tube_width_px == pytest.approx(2 * cat.body_radius_m * cam.K[0, 0] / z, rel=1e-3)
        assert 20 < p.tube_width_px < 40 and p.base_in_view()
        # a rendered straight catheter along the insertion axis: its area is the prior's
        r = Renderer(rig, cat, seed=1, cameras=[name])
        s = np.linspace(0.0, cat.length_m, 300)
        pts = T_WB[:3, 3] + s[:, None] * T_WB[:3, 2]
        fr = r.render(pts, s_m=s, tangents_world=np.tile(T_WB[:3, 2], (300, 1)))
        assert fr.masks[name].sum() == pytest.approx(p.area_px, rel=0.08)
    with pytest.raises(ValueError, match="T_world_base"):
        tube_prior(rig, cat, np.eye(3))
