"""The silhouette's last steps (core._select): holes filled and a tube's notches closed.
Moved out of core.py (its size); the method is core's (see the package docstring)."""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from pipeline.segmentation.kernels import _label_areas
from pipeline.segmentation.kernels_bits import MAX_REACH, close_bits

XYWH = tuple[int, int, int, int]  # x, y, width, height (pixels: cv2.boundingRect's)


def _close_tube(sub8: np.ndarray, fillable, r: float, box: XYWH | None = None) -> bool:
    """_close_tube_box on the silhouette's bounding box grown by what the closing reaches
    and a ring of background (at even offsets: the same half-resolution pixels): distances
    inside it are those of the whole box. Why: the two distance transforms and the labelling
    cost ~0.5 ms an image on the box. ``box``: the silhouette's (x, y, w, h), if known."""
    if sub8.shape[0] % 2 or sub8.shape[1] % 2:  # an odd box: its half resolution is not 2 x 2
        return _close_tube_box(sub8, fillable, r)  # pixels (INTER_AREA's fractional weights)
    bx, by, bw, bh = cv2.boundingRect(sub8) if box is None else box
    if bw == 0:
        return False
    m = 2 * math.ceil(r) + 8
    cx0, cy0 = max(bx - m, 0) & ~1, max(by - m, 0) & ~1
    cx1, cy1 = bx + bw + m, by + bh + m
    cx1 = sub8.shape[1] if cx1 >= sub8.shape[1] else cx0 + (-(-(cx1 - cx0) // 2)) * 2
    cy1 = sub8.shape[0] if cy1 >= sub8.shape[0] else cy0 + (-(-(cy1 - cy0) // 2)) * 2
    cx1, cy1 = min(cx1, sub8.shape[1]), min(cy1, sub8.shape[0])
    if (cx0, cy0, cx1, cy1) == (0, 0, sub8.shape[1], sub8.shape[0]):
        return _close_tube_box(sub8, fillable, r)
    return _close_tube_box(sub8[cy0:cy1, cx0:cx1], lambda: fillable()[cy0:cy1, cx0:cx1], r)


# OpenCV's weights of the 3 x 3 chamfer distance (cv2.DIST_L2, mask 3), as float32
CHAMFER_HV, CHAMFER_DIAG = float(np.float32(0.955)), float(np.float32(1.3693))


@functools.lru_cache(maxsize=64)
def _chamfer_ball(radius: float) -> np.ndarray | None:
    """The pixels within ``radius`` of the centre in OpenCV's 3 x 3 chamfer distance (uint8
    kernel), or None where an offset's distance lies within 1e-4 of the radius.

    Why: _close_tube_box's closing thresholds two distance transforms at the radius (the
    pixels within it of the mask, then those farther than it from the rest); the 3 x 3
    chamfer transform is exactly the least chamfer distance ``b min(|dx|, |dy|) + a (max -
    min)`` to a source pixel (Borgefors 1986: two raster passes are exact for 3 x 3 masks), so
    those thresholds are a dilation and then an erosion by this ball (outside the image: no
    source, and not a zero pixel, as cv2.dilate's and cv2.erode's default borders). One
    morphological closing costs ~half the two transforms (~0.2 ms an image). The transform
    sums the weights in float32 (a relative error ~1e-6 along a path of ~20 steps): a
    distance that close to the radius could fall on either side, so such radii keep the
    transforms."""
    n = math.ceil(radius / CHAMFER_HV) + 1
    dy, dx = np.mgrid[-n : n + 1, -n : n + 1]
    hi, lo = np.maximum(abs(dx), abs(dy)), np.minimum(abs(dx), abs(dy))
    dist = CHAMFER_DIAG * lo + CHAMFER_HV * (hi - lo)
    if np.min(np.abs(dist - radius)) < 1e-4:
        return None
    ker = (dist <= radius).astype(np.uint8)
    m = int(np.flatnonzero(ker.any(axis=0))[0])  # the ball is symmetric: crop it evenly
    ker = np.ascontiguousarray(ker[m : ker.shape[0] - m, m : ker.shape[1] - m])
    ker.flags.writeable = False
    return ker


def _half_widths(ball: np.ndarray) -> np.ndarray:
    """The half width of each row of a symmetric ball (int64, top to bottom)."""
    return (ball.sum(axis=1).astype(np.int64) - 1) // 2


def _close_tube_box(sub8: np.ndarray, fillable, r: float) -> bool:
    """Fill the silhouette's notches of a tube's size, in place: its concavities narrower
    than ``2 r`` (a Euclidean closing by a disc of radius r, from two distance transforms, on
    the mask at half resolution: a quarter of the pixels) where the image differs from the
    background at all (``fillable()``, full resolution), if at least half a tube width
    squared in area. The body is a tube: a stretch of a light catheter in front of a backdrop
    nearly as bright cuts a notch into its outline, below the sharp threshold but still above
    the noise of a smoothed difference. The closing also rounds every concave corner (where
    the body meets the wider magnet: ~20 px each), which the area keeps out: the outline fits
    of the tip need those corners sharp. Returns whether a notch was filled."""
    size_h = (-(-sub8.shape[1] // 2), -(-sub8.shape[0] // 2))
    mh = cv2.compare(cv2.resize(sub8, size_h, interpolation=cv2.INTER_AREA), 127, cv2.CMP_GT)
    rh = 0.5 * r
    ball = _chamfer_ball(rh)
    if ball is not None and (ball.shape[0] // 2) <= MAX_REACH:
        # the same closing by the ball (_chamfer_ball: why), on bit-packed rows
        # (kernels_bits: cv2.morphologyEx's bits at a fraction of its time), and the gap
        gap_h, n_gap = close_bits(mh, _half_widths(ball))
    else:
        not_mh = cv2.bitwise_not(mh)
        dil = cv2.compare(cv2.distanceTransform(not_mh, cv2.DIST_L2, 3), rh, cv2.CMP_LE)
        closed = cv2.compare(cv2.distanceTransform(dil, cv2.DIST_L2, 3), rh, cv2.CMP_GT)
        gap_h = cv2.bitwise_and(closed, not_mh)
        n_gap = cv2.countNonZero(gap_h)
    least_h = 0.125 * (2 * r) ** 2  # the least area, in half-resolution pixels
    if n_gap < least_h:
        return False
    nh, lh = cv2.connectedComponentsWithAlgorithm(gap_h, 8, cv2.CV_32S, cv2.CCL_BBDT)
    big = np.flatnonzero(_label_areas(lh, nh)[1:] >= least_h) + 1
    if not big.size:
        return False
    gap_h = cv2.compare(lh, int(big[0]), cv2.CMP_EQ)
    for k in big[1:]:
        cv2.bitwise_or(gap_h, cv2.compare(lh, int(k), cv2.CMP_EQ), dst=gap_h)
    gap = cv2.resize(gap_h, (sub8.shape[1], sub8.shape[0]), interpolation=cv2.INTER_NEAREST)
    gap = cv2.bitwise_and(cv2.bitwise_and(gap, fillable()), cv2.bitwise_not(sub8))
    n, labels = cv2.connectedComponentsWithAlgorithm(gap, 8, cv2.CV_32S, cv2.CCL_BBDT)
    areas = _label_areas(labels, n)
    notches = np.flatnonzero(areas[1:] >= 0.5 * (2 * r) ** 2) + 1
    for k in notches:
        cv2.bitwise_or(sub8, cv2.compare(labels, int(k), cv2.CMP_EQ), dst=sub8)
    return bool(notches.size)


def _fill_holes(
    sub8: np.ndarray, max_px: int, tube_width_px: float | None = None, box: XYWH | None = None
) -> None:
    """Fill holes up to ``max_px`` in place: a specular highlight on the body can match the
    background (a catheter's silhouette has none, except a loop of a curled body, which is
    large). Holes are the background regions that do not reach the box's border: a flood fill
    from a one-pixel frame around the box removes every region that does. With the tube's
    width, a longer hole no wider than the tube (its largest inscribed disc at most half a
    tube width across, area up to 4 ``max_px``) is filled too: a stretch of a light body in
    front of a backdrop as dark as itself, inside the tube's outline (a loop's inside is as
    wide as the loop). ``box``: the silhouette's (x, y, w, h), if known."""
    # only the silhouette's bounding box and a pixel around it: every background region
    # that reaches the box's border reaches that ring (background all round), so the holes
    # are those of the whole box. Why: the box is several times the silhouette's box
    bx, by, bw, bh = cv2.boundingRect(sub8) if box is None else box
    if bw == 0:
        return
    cx0, cy0 = max(bx - 1, 0), max(by - 1, 0)
    cx1, cy1 = min(bx + bw + 1, sub8.shape[1]), min(by + bh + 1, sub8.shape[0])
    sub8 = sub8[cy0:cy1, cx0:cx1]
    inv = cv2.copyMakeBorder(cv2.bitwise_not(sub8), 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=255)
    cv2.floodFill(inv, None, (0, 0), 0, flags=4)
    holes = inv[1:-1, 1:-1]
    if cv2.countNonZero(holes):
        hx, hy, hw, hh = cv2.boundingRect(holes)
        hbox = holes[hy : hy + hh, hx : hx + hw]
        nh, hl = cv2.connectedComponents(hbox, connectivity=4)
        areas = _label_areas(hl, nh)
        fill = areas <= max_px
        if tube_width_px is not None and np.any((areas > max_px) & (areas <= 4 * max_px)):
            from scipy import ndimage

            dist = cv2.distanceTransform(hbox, cv2.DIST_L2, 3)
            widest = ndimage.maximum(dist, hl, np.arange(nh))
            fill |= (areas <= 4 * max_px) & (np.asarray(widest) <= 0.5 * tube_width_px)
        fill[0] = False
        small = np.flatnonzero(fill)
        if small.size:
            lut = np.zeros(nh, dtype=np.uint8)
            lut[small] = 255
            box = sub8[hy : hy + hh, hx : hx + hw]
            cv2.bitwise_or(box, lut[hl], dst=box)
