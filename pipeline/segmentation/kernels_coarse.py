"""The coarse pass of core.segment_one in one compiled pass, then the hysteresis grown from the
seeds it found: the block means of the image (kernels.block_means' words), their difference
from the background's block means mapped by the frame's gain and offset, and the seeds, with
the same float32 arithmetic as the NumPy/OpenCV chain it replaces (block_means, ``bc * gain +
offset``, cv2.absdiff, kernels.grow_seeds; tests/segmentation/test_fast_paths.py holds it as
the reference). Why: that chain made five passes over the coarse image (a full frame's is
484 x 304 blocks) and three arrays of it, and the growth scanned every block again for the
seeds (~0.3 ms an image in the full chain)."""

from __future__ import annotations

import sys

import numpy as np
from numba import njit

from pipeline.segmentation.kernels import _lane_sums4, flood_from


def coarse_fast_ok(region: np.ndarray, f: int) -> bool:
    """Whether :func:`coarse_pass` applies: f = 4, a grey uint8 region whose rows are whole
    32-bit words (contiguous along x, a multiple of 4 wide), little-endian. Alignment is not
    needed (x86 loads words anywhere; the fast store's frames are views at any offset)."""
    return (
        f == 4
        and region.dtype == np.uint8
        and region.ndim == 2
        and region.shape[1] % 4 == 0
        and region.shape[0] >= 4
        and region.strides[1] == 1
        and sys.byteorder == "little"
    )


def coarse_pass(region, bc, gain: float, offset: float, applied: bool, strong, weak):
    """(dc float32, coarse bool, the seeds' values in raster order, the coarse count, its box
    (x, y, w, h)) of a grey uint8 region (whole 4 x 4 blocks, :func:`coarse_fast_ok`) against
    the background's block means ``bc`` of it: dc = |means - (bc gain + offset)| (``bc`` as
    is when not ``applied``), coarse = the blocks above ``weak`` 8-connected to one above
    ``strong`` (kernels.grow_seeds)."""
    Hc, Wc = region.shape[0] // 4, region.shape[1] // 4
    # an ROI's view copied (as block_means does): the kernel's loops vectorise only over
    # C-ordered rows (~2x faster on a tracked box than on the strided view)
    region = np.ascontiguousarray(region[: 4 * Hc])
    bc = np.ascontiguousarray(bc)
    words = region.view(np.uint32)
    dc = np.empty((Hc, Wc), np.float32)
    idx = np.empty(max(Hc * Wc, 1), np.int32)  # NumPy's: see kernels._grow_seeds
    g, o = (gain, offset) if applied else (1.0, 0.0)  # x 1 + 0 is x in float32
    n_seed = _coarse_diff4(words, bc, g, o, strong, weak, dc, idx, np.empty(Wc, np.uint32))
    out = np.zeros((Hc, Wc), np.bool_)
    stack = np.empty(max(Hc * Wc, 1), np.int32)
    n, x0, y0, x1, y1 = _grow_from(dc, weak, idx, n_seed, out, stack)
    seeds = dc.ravel()[idx[:n_seed]]
    box = (0, 0, 0, 0) if n == 0 else (int(x0), int(y0), int(x1 - x0 + 1), int(y1 - y0 + 1))
    return dc, out, seeds, int(n), box


@njit(cache=True, nogil=True)
def _coarse_diff4(words, bc, gain, offset, strong, weak, dc, idx, acc):
    Hc, Wc = dc.shape
    s16, lo16 = np.uint32(16), np.uint32(0xFFFF)
    inv = np.float32(1.0 / 16)
    g32, o32 = np.float32(gain), np.float32(offset)
    s32, w32 = np.float32(strong), np.float32(weak)
    k = 0
    for i in range(Hc):
        _lane_sums4(words, 4 * i, acc)
        brow, drow = bc[i], dc[i]
        for j in range(Wc):
            t = acc[j]
            # (via int32: the sum is below 2^16, and AVX2 converts only signed words)
            v = abs(np.float32(np.int32((t & lo16) + (t >> s16))) * inv - (brow[j] * g32 + o32))
            drow[j] = v
        for j in range(Wc):  # the seeds (few): a loop of their own, the one above vectorises
            v = drow[j]
            if v > s32 and v > w32:
                idx[k] = i * Wc + j
                k += 1
    return k


@njit(cache=True, nogil=True)
def _grow_from(d, weak, idx, n_seed, out, stack):
    """kernels._grow_seeds' flood fill from the listed seeds (flat indices): the count and the
    box of what it reaches as well."""
    W = d.shape[1]
    w32 = np.float32(weak)
    n = 0
    x0, y0, x1, y1 = W, d.shape[0], -1, -1
    for s in range(n_seed):
        p0 = idx[s]
        if out[p0 // W, p0 % W]:
            continue
        m, a0, b0, a1, b1 = flood_from(d, w32, out, stack, p0)
        n += m
        x0, y0, x1, y1 = min(x0, a0), min(y0, b0), max(x1, a1), max(y1, b1)
    return n, x0, y0, x1, y1


# ---------------------------------------------------------------------------------------------
# the frame statistics' residuals (stats.frame_stats), compiled: ``ci - (a cb + b)`` of the
# block means and ``img[rows, ::8] - (a bb + b)`` of the pixel sample in float32 (a and b cast
# to float32, as NumPy 2 casts a Python float against a float32 array), written into NumPy's
# arrays. Why: the gather, the two expressions and their copies were ~8 NumPy calls an image
# (~40 us), in both modes (the bands span the image whatever the ROI).


def band_residuals(img, rows, ci, cb, bb, a: float, b: float):
    """(block-mean residuals, pixel residuals), float32, flat in raster order."""
    rc = np.empty(ci.size, np.float32)
    rp = np.empty(bb.size, np.float32)
    _band_residuals(img, rows, ci, cb, bb, a, b, rc, rp)
    return rc, rp


@njit(cache=True, nogil=True)
def _band_residuals(img, rows, ci, cb, bb, a, b, rc, rp):
    a32, b32 = np.float32(a), np.float32(b)
    k = 0
    for i in range(ci.shape[0]):
        for j in range(ci.shape[1]):
            rc[k] = ci[i, j] - (a32 * cb[i, j] + b32)
            k += 1
    k = 0
    for i in range(rows.shape[0]):
        row = img[rows[i]]
        for j in range(bb.shape[1]):
            rp[k] = np.float32(row[8 * j]) - (a32 * bb[i, j] + b32)
            k += 1
