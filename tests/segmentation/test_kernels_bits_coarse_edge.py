"""The bit-packed morphology (kernels_bits), the one-pass coarse search (kernels_coarse), the
half-maximum cut over row spans (kernels_edge) and the chamfer-ball closing against the
OpenCV/NumPy chains they replace (written out here as they were): the same bits."""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.segmentation.closing import CHAMFER_DIAG, CHAMFER_HV, _chamfer_ball
from pipeline.segmentation.kernels import block_means, grow_seeds
from pipeline.segmentation.kernels_coarse import coarse_fast_ok, coarse_pass


def _closing_by_transforms(mh: np.ndarray, rh: float) -> np.ndarray:
    """closing._close_tube_box's closing as it was: two distance transforms thresholded."""
    dil = cv2.compare(cv2.distanceTransform(cv2.bitwise_not(mh), cv2.DIST_L2, 3), rh, cv2.CMP_LE)
    return cv2.compare(cv2.distanceTransform(dil, cv2.DIST_L2, 3), rh, cv2.CMP_GT)


def test_closing_by_the_chamfer_ball_is_the_two_distance_transforms():
    rng = np.random.default_rng(11)
    n = 0
    for trial in range(150):
        H, W = (int(v) for v in rng.integers(3, 120, 2))
        p = rng.choice([0.003, 0.02, 0.1, 0.4, 0.8])
        m = ((rng.random((H, W)) < p) * 255).astype(np.uint8)
        if trial % 2:  # blobs and gaps of a few pixels (notches), reaching the border
            m = cv2.dilate(m, np.ones((3, 3), np.uint8))
        rh = float(rng.uniform(0.5, 12.0))
        ball = _chamfer_ball(rh)
        if ball is None:
            continue
        n += 1
        closed = cv2.morphologyEx(m, cv2.MORPH_CLOSE, ball)
        assert np.array_equal(closed, _closing_by_transforms(m, rh)), (trial, rh)
    assert n > 100
    # a tube's closing at the chain's scale: a curved band with a notch, 14 half-res px wide
    m = np.zeros((120, 400), np.uint8)
    cv2.ellipse(m, (200, 300), (180, 240), 0, 200, 340, 255, 14)
    m[40:48, 150:170] = 0
    rh = 0.25 * 28.5
    assert np.array_equal(
        cv2.morphologyEx(m, cv2.MORPH_CLOSE, _chamfer_ball(rh)), _closing_by_transforms(m, rh)
    )
    assert np.count_nonzero(_closing_by_transforms(m, rh) & ~m)  # the notch was closed


def test_chamfer_ball_refuses_a_radius_on_a_chamfer_distance():
    # a radius equal to an offset's chamfer distance (float32 sums could fall either side)
    assert _chamfer_ball(2 * CHAMFER_HV) is None
    assert _chamfer_ball(CHAMFER_DIAG + 3 * CHAMFER_HV) is None
    ball = _chamfer_ball(2.5)
    assert ball.shape == (5, 5) and ball[2].all() and not ball[0, 0]  # (2, 2): 2.74 > 2.5


def _coarse_reference(region, bc, gain, offset, applied, strong, weak):
    """core.segment_one's coarse pass as it was (block means, gain/offset, absdiff, growth)."""
    ic = block_means(np.ascontiguousarray(region), 4)
    b = bc * np.float32(gain) + np.float32(offset) if applied else bc
    dc = cv2.absdiff(ic, b)
    coarse, seeds = grow_seeds(dc, strong, weak)
    return dc, coarse, seeds


def test_coarse_pass_matches_block_means_absdiff_and_growth():
    rng = np.random.default_rng(12)
    for trial in range(30):
        H, W = 4 * int(rng.integers(2, 40)), 4 * int(rng.integers(2, 50))
        # at any byte offset, as the fast store's frames (views into the decoded buffer)
        buf = rng.integers(0, 256, (H + 8) * (W + 16) + 3, dtype=np.uint8)
        img = buf[trial % 4 :][: (H + 8) * (W + 16)].reshape(H + 8, W + 16)
        y0, x0 = 4 * int(rng.integers(0, 3)), 4 * int(rng.integers(0, 5))
        region = img[y0 : y0 + H, x0 : x0 + W]  # an ROI's view, as the tracking chain's
        bgc = rng.uniform(0, 255, ((H + 8) // 4, (W + 16) // 4)).astype(np.float32)
        bc = bgc[y0 // 4 : (y0 + H) // 4, x0 // 4 : (x0 + W) // 4]
        gain, offset = float(rng.uniform(0.8, 1.2)), float(rng.uniform(-9, 9))
        applied = bool(trial % 3)
        strong, weak = (float(v) for v in rng.uniform(20, 140, 2))
        assert coarse_fast_ok(region, 4)
        dc, coarse, seeds, n, box = coarse_pass(region, bc, gain, offset, applied, strong, weak)
        r_dc, r_coarse, r_seeds = _coarse_reference(region, bc, gain, offset, applied, strong, weak)
        assert np.array_equal(dc, r_dc) and np.array_equal(coarse, r_coarse), trial
        assert np.array_equal(seeds, r_seeds)
        assert n == np.count_nonzero(r_coarse)
        assert box == (cv2.boundingRect(r_coarse.astype(np.uint8)) if n else (0, 0, 0, 0))
    assert not coarse_fast_ok(np.zeros((8, 10), np.uint8), 4)  # rows not whole words
    assert not coarse_fast_ok(np.zeros((8, 16), np.uint8)[:, ::2], 4)  # not contiguous in x


def _frame_stats_reference(img, bands, f, step, fit_gain, max_gain, max_offset):
    """stats.frame_stats as it was (NumPy residuals)."""
    from pipeline.segmentation.stats import _pixel_rows, _robust_gain, robust_location_sigma

    bb, cb = bands
    ci = block_means(img, f, step)
    a, b = 1.0, 0.0
    if fit_gain:
        a, b = _robust_gain(ci[:, ::4].ravel(), cb[:, ::4].ravel())
        if not (1 / max_gain <= a <= max_gain and abs(b) <= max_offset):
            a, b, fit_gain = 1.0, 0.0, False
    _, s_block = robust_location_sigma(ci - (a * cb + b))
    bi = img[_pixel_rows(img.shape[0], f, step), ::8].astype(np.float32)
    _, s_px = robust_location_sigma(bi - (a * bb + b))
    return a, b, fit_gain, s_px, s_block


def test_frame_stats_residuals_match_the_numpy_expressions():
    from pipeline.segmentation.stats import background_bands, frame_stats

    rng = np.random.default_rng(13)
    for trial in range(12):
        H, W = 8 * int(rng.integers(12, 40)), 8 * int(rng.integers(8, 30)) + 4 * (trial % 2)
        bg = cv2.GaussianBlur(rng.integers(40, 220, (H, W), dtype=np.uint8), (0, 0), 3)
        gain, off = rng.uniform(0.9, 1.1), rng.uniform(-6, 6)
        img = np.clip(bg * gain + off + rng.normal(0, rng.uniform(0.5, 5), (H, W)), 0, 255)
        img = img.astype(np.uint8)
        img[H // 3 : H // 3 + 12, :] = 30  # a dark band (the catheter): outliers
        step = int(rng.integers(1, 9))
        bands = background_bands(bg, 4, step)
        fit = bool(trial % 3)
        st = frame_stats(img, bands, 4, step, fit, 1.5, 40.0)
        ref = _frame_stats_reference(img, bands, 4, step, fit, 1.5, 40.0)
        assert (st.gain, st.offset_dn, st.applied, st.sigma_dn, st.sigma_block_dn) == ref


def test_closing_on_packed_rows_is_opencvs_closing_by_the_ball():
    from pipeline.segmentation.closing import _half_widths
    from pipeline.segmentation.kernels_bits import close_bits

    rng = np.random.default_rng(14)
    n_gaps = 0
    for trial in range(120):
        H, W = int(rng.integers(1, 90)), int(rng.integers(1, 300))  # across word boundaries
        p = rng.choice([0.003, 0.02, 0.1, 0.4, 0.8, 1.0])
        m = ((rng.random((H, W)) < p) * 255).astype(np.uint8)
        if trial % 2:
            m = cv2.dilate(m, np.ones((3, 3), np.uint8))
        ball = _chamfer_ball(float(rng.uniform(0.6, 20.0)))
        if ball is None:
            continue
        gap, n = close_bits(m, _half_widths(ball))
        ref = cv2.bitwise_and(cv2.morphologyEx(m, cv2.MORPH_CLOSE, ball), cv2.bitwise_not(m))
        assert np.array_equal(gap > 0, ref > 0), (trial, H, W)
        assert n == cv2.countNonZero(ref)
        n_gaps += n > 0
    assert n_gaps > 50


def test_opening_and_closing_on_packed_rows_are_opencvs():
    from pipeline.segmentation.kernels_bits import open_close_bits, symmetric_half_widths

    rng = np.random.default_rng(15)
    ell = [cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)) for k in (3, 5, 7, 9)]
    for trial in range(60):
        H, W = int(rng.integers(1, 70)), int(rng.integers(1, 260))
        m = ((rng.random((H, W)) < rng.choice([0.05, 0.3, 0.6, 0.9])) * 255).astype(np.uint8)
        ko, kc = ell[trial % 4], ell[(trial // 4) % 4]
        ref = cv2.morphologyEx(cv2.morphologyEx(m, cv2.MORPH_OPEN, ko), cv2.MORPH_CLOSE, kc)
        got = open_close_bits(m, symmetric_half_widths(ko), symmetric_half_widths(kc))
        assert np.array_equal(got > 0, ref > 0), trial
        only_close = open_close_bits(m, None, symmetric_half_widths(kc))
        assert np.array_equal(only_close > 0, cv2.morphologyEx(m, cv2.MORPH_CLOSE, kc) > 0)
    assert symmetric_half_widths(np.ones((3, 4), np.uint8)) is None  # no centre column
    assert symmetric_half_widths(np.array([[1, 1, 0], [1, 1, 1], [0, 1, 1]])) is None


def test_threshold_extents_and_the_cut_over_them_match_the_whole_box():
    from pipeline.segmentation.kernels import box_diff, half_max_cut, nearest_map, threshold_near
    from pipeline.segmentation.kernels_edge import half_max_cut_rows

    rng = np.random.default_rng(16)
    for trial in range(20):
        H, W, hb, wb = 64, 88, 16, 22
        img = rng.integers(0, 256, (H, W), dtype=np.uint8)
        bg = rng.integers(0, 256, (H, W), dtype=np.uint8)
        near = (rng.random((hb, wb)) < rng.choice([0.1, 0.4, 0.8])).astype(np.uint8)
        ymap, xmap = nearest_map(hb, H), nearest_map(wb, W)
        lo, hi = np.empty(H, np.int32), np.empty(H, np.int32)
        weak = float(rng.uniform(20, 120))
        if trial % 2:
            d, raw = box_diff(img, bg, 0.97, 3.25, True, weak, near, ymap, xmap, True, (lo, hi))
        else:
            d, _ = box_diff(img, bg, 0.97, 3.25, True, weak, near, ymap, xmap, False)
            raw = threshold_near(d, weak, near, ymap, xmap, (lo, hi))
        for y in range(H):  # the extents: first and last + 1 set column, 0, 0 if none
            nz = np.flatnonzero(raw[y])
            assert (lo[y], hi[y]) == ((nz[0], nz[-1] + 1) if nz.size else (0, 0))
        ya, xa = int(rng.integers(0, 9)), int(rng.integers(0, 9))  # a part of the box
        peak = cv2.dilate(d[ya:, xa:], np.ones((13, 13), np.uint8))
        floor = cv2.erode(d[ya:, xa:], np.ones((13, 13), np.uint8))
        zone = (rng.random((hb, wb)) < 0.5).astype(np.uint8)
        pc = (rng.random((hb, wb)) * 300).astype(np.float32)
        for shadow in (True, False):
            ref, got = raw.copy(), raw.copy()
            half_max_cut(ref, d, peak, floor, zone, pc, ymap, xmap, shadow, ya, xa)
            half_max_cut_rows(got, d, peak, floor, zone, pc, ymap, xmap, shadow, ya, xa, lo, hi)
            assert np.array_equal(got, ref), (trial, shadow)
            assert trial % 4 or np.count_nonzero(ref) < np.count_nonzero(raw)  # it cut


def test_shadow_zone_and_its_peak_on_the_zones_box_match_the_whole_box():
    from pipeline.segmentation.core import _shadow_cut

    rng = np.random.default_rng(17)
    n_zone = 0
    for _ in range(30):
        hb, wb = int(rng.integers(12, 60)), int(rng.integers(12, 80))
        raw = np.zeros((4 * hb, 4 * wb), np.uint8)
        for _k in range(int(rng.integers(1, 4))):  # tubes and a wide blob (the magnet)
            p0 = (int(rng.integers(0, 4 * wb)), int(rng.integers(0, 4 * hb)))
            p1 = (int(rng.integers(0, 4 * wb)), int(rng.integers(0, 4 * hb)))
            cv2.line(raw, p0, p1, 255, int(rng.integers(8, 30)))
        dc = (rng.random((hb, wb)) * 200).astype(np.float32)
        tw, R = float(rng.uniform(10, 30)), int(rng.integers(8, 40))
        got = _shadow_cut(raw, dc, 4, R, tw)
        # the reference: core._shadow_cut's zone and peak on the whole box, as they were
        raw_c = cv2.compare(cv2.resize(raw, (wb, hb), interpolation=cv2.INTER_AREA), 127, 2)
        wide = cv2.compare(cv2.distanceTransform(raw_c, cv2.DIST_L2, 3), 0.65 * tw / 4, 2)
        if not cv2.countNonZero(wide):
            assert got is None
            continue
        ker = np.ones((2 * (-(-R // 4)) + 1,) * 2, np.uint8)
        zone, pc = cv2.dilate(wide, ker), cv2.dilate(cv2.blur(dc, (3, 3)), ker)
        assert np.array_equal(got[0], zone)
        assert np.array_equal(got[1][zone > 0], pc[zone > 0])
        n_zone += 1
    assert n_zone > 10
