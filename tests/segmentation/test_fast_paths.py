"""The compiled fast paths of the segmentation against the NumPy/OpenCV code they replace
(the references are written out here as they were): each must give the same bits, except the
trimmed noise sigma, whose float32 BLAS dot became a float64 sum (relative 1e-6 at most)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

import pipeline.segmentation.core as core
from pipeline.config import SegmentationConfig
from pipeline.segmentation import segment_one
from pipeline.segmentation.kernels import (
    _block_means,
    block_means,
    box_diff,
    grow_seeds,
    half_covered,
    half_max_cut,
    labels_in_disc,
    median_f32,
    nearest_map,
    robust_gain_kernel,
    robust_sigma_kernel,
)
from pipeline.segmentation.stats import (
    MAD_TO_SIGMA,
    QUANT,
    TRUNC_3SIGMA,
    hysteresis,
    robust_location_sigma,
)


def _np_location_sigma(x, trimmed=True):
    """stats.robust_location_sigma as it was in NumPy (the reference)."""
    xf = np.asarray(x, np.float32).ravel()
    q = np.rint(xf * QUANT).astype(np.int32)
    lo = int(q.min())
    half = (q.size + 1) // 2
    med = (lo + int(np.searchsorted(np.cumsum(np.bincount(q - lo)), half))) / QUANT
    dev = np.bincount(np.abs(q - round(med * QUANT)))
    s = max(MAD_TO_SIGMA * int(np.searchsorted(np.cumsum(dev), half)) / QUANT, 0.5)
    if not trimmed:
        return med, s
    r = xf - np.float32(med)
    r2 = r * r
    for _ in range(3):
        keep = (r2 <= np.float32(9.0 * s * s)).astype(np.float32)
        n = float(keep.sum())
        if n < 8:
            break
        s = math.sqrt(float(np.dot(r2, keep)) / n) / TRUNC_3SIGMA
    return med, s


def _np_robust_gain(y, x):
    """stats._robust_gain as it was in NumPy (the reference)."""
    a, b = 1.0, 0.0
    for _ in range(4):
        r = y - (a * x + b)
        med, s = _np_location_sigma(r, trimmed=False)
        inl = np.abs(r - med) <= 3.0 * s + 0.5
        if inl.sum() < 16:
            break
        xi, yi = x[inl], y[inl]
        sx = float(xi.std())
        if sx < 2.0:
            a, b = 1.0, float(np.mean(yi - xi))
            continue
        mx, my = float(xi.mean()), float(yi.mean())
        a = float(np.mean((xi - mx) * (yi - my)) / (sx * sx))
        b = my - a * mx
    return a, b


def test_gain_offset_and_noise_match_the_numpy_reference():
    rng = np.random.default_rng(5)
    for trial in range(60):
        n = int(rng.integers(40, 5000))
        x = np.clip(rng.normal(150, 30, n), 0, 255).astype(np.uint8).astype(np.float32)
        if trial % 7 == 0:
            x[:] = 170  # a flat backdrop: the offset alone
        g, o, sd = rng.uniform(0.8, 1.2), rng.uniform(-10, 10), rng.uniform(0.3, 9)
        y = np.clip(np.rint(g * x + o + rng.normal(0, sd, n)), 0, 255).astype(np.float32)
        y[: n // 10] -= 90 * (trial % 3 == 0)  # a catheter: outliers
        a, b = robust_gain_kernel(y, x, QUANT, MAD_TO_SIGMA)
        assert (a, b) == _np_robust_gain(y, x), trial  # the same bits
        r = y - (a * x + b)
        m0, s0 = _np_location_sigma(r)
        m1, s1 = robust_location_sigma(r)
        assert m1 == m0 and s1 == pytest.approx(s0, rel=1e-6)
        assert robust_location_sigma(r, trimmed=False) == _np_location_sigma(r, trimmed=False)


def test_block_means_by_words_and_seed_growth_match_their_references():
    rng = np.random.default_rng(6)
    for H, W in ((96, 136), (97, 140), (33, 4)):
        img = rng.integers(0, 256, (H, W), dtype=np.uint8)
        for step in (1, 3, 8):  # the words' path (f = 4) against the generic compiled one
            assert np.array_equal(block_means(img, 4, step), _block_means(img, 4, step))
        area = cv2.resize(
            img[: H // 4 * 4].astype(np.float32), (W // 4, H // 4), interpolation=cv2.INTER_AREA
        )
        assert np.allclose(block_means(img, 4), area, atol=1e-4)
    for trial in range(40):
        d = (np.abs(rng.normal(0, 1, (60, 70))) * rng.uniform(0.5, 3)).astype(np.float32)
        strong, weak = rng.uniform(0.5, 4, 2)  # also weak > strong (no seed outside low)
        m, seeds = grow_seeds(d, strong, weak)
        ref = hysteresis(d, strong, weak)
        assert np.array_equal(m, ref), trial
        assert np.array_equal(seeds, d[ref & (d > strong)])


def test_box_difference_threshold_and_half_max_cut_match_the_opencv_chain():
    rng = np.random.default_rng(7)
    hk = 13
    for colour in (False, True):
        shp = (64, 88, 3) if colour else (64, 88)
        img = rng.integers(0, 256, shp, dtype=np.uint8)
        bg = rng.integers(0, 256, shp, dtype=np.uint8)
        near = (rng.random((16, 22)) < 0.6).astype(np.uint8)
        ymap, xmap = nearest_map(16, 64), nearest_map(22, 88)
        gain, off, weak = 0.97, 3.25, 40.0
        pred = bg.astype(np.float32) * np.float32(gain) + np.float32(off)
        ref_d = cv2.absdiff(img.astype(np.float32), pred)
        ref_d = ref_d.max(axis=2) if colour else ref_d
        allowed = cv2.resize(near, (88, 64), interpolation=cv2.INTER_NEAREST)
        ref_raw = cv2.bitwise_and(cv2.compare(ref_d, weak, cv2.CMP_GT), allowed * np.uint8(255))
        d, raw = box_diff(img, bg, gain, off, True, weak, near, ymap, xmap, True)
        assert np.array_equal(d, ref_d) and np.array_equal(raw, ref_raw)
        # the half-maximum and shadow cuts (core.py's OpenCV chain before it was fused)
        zone_c = (rng.random((16, 22)) < 0.5).astype(np.uint8) * np.uint8(255)
        pc_c = (rng.random((16, 22)) * 300).astype(np.float32)
        zone = cv2.resize(zone_c, (88, 64), interpolation=cv2.INTER_NEAREST)
        pc = cv2.resize(pc_c, (88, 64), interpolation=cv2.INTER_NEAREST)
        peak = cv2.dilate(d, np.ones((hk, hk), np.uint8))
        floor = cv2.erode(d, np.ones((hk, hk), np.uint8))
        ref = cv2.bitwise_and(ref_raw, cv2.compare(cv2.multiply(d, 2.0), peak, cv2.CMP_GE))
        plain = ref.copy()
        cut = cv2.bitwise_and(zone, cv2.compare(cv2.multiply(d, 2.0), pc, cv2.CMP_LT))
        low = cv2.compare(cv2.multiply(floor, 2.0), peak, cv2.CMP_LE)
        fl = cv2.bitwise_and(floor, floor, mask=low)
        off_ = cv2.compare(cv2.multiply(d, 2.0), cv2.add(peak, fl), cv2.CMP_LT)
        cv2.bitwise_and(
            ref, cv2.bitwise_not(cv2.bitwise_or(cut, cv2.bitwise_and(zone, off_))), dst=ref
        )
        got = raw.copy()
        half_max_cut(got, d, peak, floor, zone_c, pc_c, ymap, xmap, True, 0, 0)
        assert np.array_equal(got, ref)
        got = raw.copy()
        half_max_cut(got, d, peak, peak, zone_c, pc_c, ymap, xmap, False, 0, 0)
        assert np.array_equal(got, plain)
        assert 0 < np.count_nonzero(ref) < np.count_nonzero(plain)  # both cuts acted


@pytest.mark.parametrize("f", [2, 4, 8])
def test_half_covered_blocks_match_opencvs_area_resize(f):
    rng = np.random.default_rng(12)
    for _ in range(10):
        H, W = f * int(rng.integers(1, 40)), f * int(rng.integers(1, 40))
        m = (rng.random((H, W)) < rng.uniform(0.2, 0.8)).astype(np.uint8) * np.uint8(255)
        small = cv2.resize(m, (W // f, H // f), interpolation=cv2.INTER_AREA)
        assert np.array_equal(half_covered(m, f), cv2.compare(small, 127, cv2.CMP_GT))


def test_labels_in_disc_match_the_index_grid_test():
    rng = np.random.default_rng(8)
    labels = rng.integers(0, 9, (50, 60)).astype(np.int32)
    cx, cy, r = 23.4, 17.8, 6.3
    x0, y0 = max(int(cx - r), 0), max(int(cy - r), 0)
    x1, y1 = min(int(cx + r) + 1, 60), min(int(cy + r) + 1, 50)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    disc = (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r
    ref = set(np.unique(labels[y0:y1, x0:x1][disc]).tolist()) - {0}
    got = labels_in_disc(labels, x0, y0, x1, y1, cx, cy, r, 9)
    assert set(np.flatnonzero(got).tolist()) == ref


def _scene():
    """A dark tube with a magnet, a notch, a highlight and a soft shadow beside it, on a
    textured noisy backdrop (1 DN), with its prior."""
    from pipeline.segmentation.prior import TubePrior

    rng = np.random.default_rng(9)
    H, W = 640, 900  # the catheter in the middle: the work box is a part of the box
    bg = cv2.GaussianBlur(rng.normal(170, 6, (H, W)), (0, 0), 3).astype(np.float32)
    img = bg.copy()
    cat = np.zeros((H, W), np.uint8)
    pts = np.array([[210, 320], [350, 290], [480, 350], [570, 420]], np.int32)
    cv2.polylines(cat, [pts], False, 255, 28)
    cv2.line(cat, (570, 420), (620, 455), 255, 40)  # the magnet, wider
    shadow = np.roll(cv2.GaussianBlur(cat.astype(np.float32) / 255, (0, 0), 4), 22, axis=0)
    img *= 1 - 0.22 * shadow
    soft = cv2.GaussianBlur(cat.astype(np.float32) / 255, (0, 0), 0.9)
    img = img * (1 - soft) + 40 * soft
    cv2.circle(img, (620, 455), 6, 170.0, -1)  # a highlight on the magnet
    notch = (slice(291, 309), slice(280, 304))  # a faint stretch at the body's upper edge
    img[notch] = bg[notch] - 8
    noisy = np.clip(np.rint(img + rng.normal(0, 1, (H, W))), 0, 255).astype(np.uint8)
    prior = TubePrior((210.0, 320.0), (1.0, 0.0), 28.0, 600.0, 18000.0, (W, H))
    return noisy, np.clip(np.rint(bg), 0, 255).astype(np.uint8), prior


@pytest.mark.parametrize(("noise_dn", "factor"), [(1.0, 4), (9.0, 4), (1.0, 1)])
def test_work_box_masks_equal_the_whole_box(monkeypatch, noise_dn, factor):
    """The full-resolution steps in the work box give the masks of the whole box (the box
    itself as the work box: what segment_one did before the work box); also for an odd image
    and blocks of one pixel (no work box then: the tube closing's half-resolution grid)."""
    img, bg, prior = _scene()
    if noise_dn > 1:
        rng = np.random.default_rng(10)
        img = np.clip(img + rng.normal(0, noise_dn, img.shape), 0, 255).astype(np.uint8)
    if factor == 1:
        img, bg = img[:-3, :-1], bg[:-3, :-1]
    cfg = SegmentationConfig(coarse_factor=factor)
    for roi in (None, (190, 230, 660, 500)):
        fast, qf = segment_one(img, bg, cfg, "top", prior=prior, roi=roi)
        with monkeypatch.context() as m:
            m.setattr(core, "_work_box", lambda near, f, box, *a: (box, (0, 0)))
            whole, qw = segment_one(img, bg, cfg, "top", prior=prior, roi=roi)
        assert fast.sum() > 12000  # the tube and magnet (~15 k px) found
        assert np.array_equal(fast, whole)
        assert qf == pytest.approx(qw, rel=1e-12, nan_ok=True)


@pytest.mark.parametrize("shape", [(300, 400), (301, 399)])
def test_tube_closing_on_the_silhouettes_box_equals_the_whole_box(shape):
    """_close_tube on the silhouette's box and its reach (even offsets) fills the notches
    that the closing of the whole array fills; an odd array is closed whole."""
    H, W = shape
    sub8 = np.zeros((H, W), np.uint8)
    cv2.line(sub8, (80, 150), (330, 170), 255, 28)
    sub8[146:164, 180:204] = 0  # a notch over half the tube deep (filled)
    sub8[166:178, 250:262] = 0  # a smaller one on the other side (too small a notch)
    d = np.full((H, W), 20.0, np.float32)  # the image differs from the background there

    def fillable():
        return np.full((H, W), 255, np.uint8)

    whole = sub8.copy()
    assert core._close_tube_box(whole, fillable, 14.0)
    got = sub8.copy()
    assert core._close_tube(got, fillable, 14.0)
    assert np.array_equal(got, whole)
    assert d.shape == got.shape and np.count_nonzero(got) > np.count_nonzero(sub8)


def _sigma_all_rounds(xf):
    """robust_sigma_kernel as it was before its early stop (every round run until sigma
    repeats; the MAD from a histogram of the deviations), in plain Python: the reference."""
    q = np.rint(xf * np.float32(QUANT)).astype(np.int64)
    half = (q.size + 1) // 2
    vals = np.sort(q)
    mq = int(vals[half - 1])  # the least bin whose cumulative count reaches half
    madq = int(np.sort(np.abs(q - mq))[half - 1])
    med = mq / QUANT
    s = max(MAD_TO_SIGMA * (madq / QUANT), 0.5)
    m32 = np.float32(med)
    for _ in range(3):
        lim = np.float32(9.0 * s * s)
        n, acc = 0, 0.0
        for v in xf:
            r = np.float32(v - m32)
            r2 = np.float32(r * r)
            if r2 <= lim:
                n += 1
                acc += float(r2)
        if n < 8:
            break
        s_new = math.sqrt(acc / n) / TRUNC_3SIGMA
        if s_new <= 0:
            return med, 0.0
        if s_new == s:
            break
        s = s_new
    return med, s


def test_trimmed_sigma_stops_early_with_the_same_bits():
    """The trimmed sigma stops when the next round would keep the same samples: the same
    (median, sigma) bits as running every round (residuals with and without a gain applied,
    outliers, ties, a sample that settles at once)."""
    rng = np.random.default_rng(21)
    for trial in range(40):
        n = int(rng.integers(20, 1500))
        x = rng.normal(0, rng.uniform(0.3, 9), n)
        if trial % 2:
            x = np.rint(x)  # integer residuals (no gain): many ties at the limits
        x[: n // 8] += 80 * (trial % 3 == 0)  # a catheter's pixels
        xf = (x * (1.0 if trial % 4 else 0.9993) + 0.05 * (trial % 5)).astype(np.float32)
        got = robust_sigma_kernel(xf, QUANT, MAD_TO_SIGMA, TRUNC_3SIGMA, True)
        assert got == _sigma_all_rounds(xf), trial


def test_compiled_median_matches_numpys():
    rng = np.random.default_rng(22)
    for n in (1, 2, 7, 100, 1501):
        x = (rng.uniform(0, 300, n) * (1 if n % 2 else 8)).astype(np.float32)
        x0 = x.copy()
        assert float(median_f32(x)) == float(np.median(x))
        assert np.array_equal(x, x0)  # its input kept
