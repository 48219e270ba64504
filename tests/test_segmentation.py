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
        min_area_px=50, fill_holes_px=400, half_max_px=0, open_px=0, close_px=0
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
