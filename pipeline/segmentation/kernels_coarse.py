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

from pipeline.segmentation.kernels import _lane_sums4


def coarse_fast_ok(region: np.ndarray, f: int) -> bool:
    """Whether :func:`coarse_pass` applies: f = 4, a grey uint8 region whose rows are whole
    32-bit words (contiguous along x, a multiple of 4 wide, 4-byte aligned), little-endian."""
    return (
        f == 4
        and region.dtype == np.uint8
        and region.ndim == 2
        and region.shape[1] % 4 == 0
        and region.shape[0] >= 4
        and region.strides[1] == 1
        and region.strides[0] % 4 == 0
        and region.ctypes.data % 4 == 0
        and sys.byteorder == "little"
    )


def coarse_pass(region, bc, gain: float, offset: float, applied: bool, strong, weak):
    """(dc float32, coarse bool, the seeds' values in raster order, the coarse count, its box
    (x, y, w, h)) of a grey uint8 region (whole 4 x 4 blocks, :func:`coarse_fast_ok`) against
    the background's block means ``bc`` of it: dc = |means - (bc gain + offset)| (``bc`` as
    is when not ``applied``), coarse = the blocks above ``weak`` 8-connected to one above
    ``strong`` (kernels.grow_seeds)."""
    Hc, Wc = region.shape[0] // 4, region.shape[1] // 4
    words = region[: 4 * Hc].view(np.uint32)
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
            v = abs(np.float32((t & lo16) + (t >> s16)) * inv - (brow[j] * g32 + o32))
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
    H, W = d.shape
    w32 = np.float32(weak)
    top, n = 0, 0
    x0, y0, x1, y1 = W, H, -1, -1
    for s in range(n_seed):
        p0 = idx[s]
        if out[p0 // W, p0 % W]:
            continue
        out[p0 // W, p0 % W] = True
        stack[top] = p0
        top += 1
        while top:
            top -= 1
            p = stack[top]
            py, px = p // W, p % W
            n += 1
            x0, x1 = min(x0, px), max(x1, px)
            y0, y1 = min(y0, py), max(y1, py)
            for yy in range(max(py - 1, 0), min(py + 2, H)):
                for xx in range(max(px - 1, 0), min(px + 2, W)):
                    if not out[yy, xx] and d[yy, xx] > w32:
                        out[yy, xx] = True
                        stack[top] = yy * W + xx
                        top += 1
    return n, x0, y0, x1, y1
