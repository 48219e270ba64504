"""A binary closing by a symmetric structuring element on bit-packed rows (64 pixels a word),
for closing._close_tube_box: cv2.morphologyEx(mask, MORPH_CLOSE, ball) bit for bit (the
reference in tests/segmentation/test_fast_paths_s6.py).

The element is given by its rows' half widths ``w[dy]`` (dy = -n..n, symmetric): a dilation
is, per output row, the OR over dy of row ``y + dy`` dilated along x by ``w[dy]``; an erosion
the AND of the rows eroded alike. Along x a row is dilated (eroded) by OR-ing (AND-ing) it with
itself shifted by s, doubling the reach each step (reach c -> c + s with s <= 2 c + 1). Borders
as OpenCV's defaults: outside the image is background to the dilation and foreground to the
erosion. A word of padding on each side of a row carries what the shifts move past its ends
(the reach is < 64), so no shift loses a pixel that a later one would bring back.

Why: OpenCV's closing with a 15 x 15 disc cost ~0.2 ms on a tracked silhouette's
half-resolution box (~45 k pixels); a packed row is 7 words.
"""

from __future__ import annotations

import numpy as np
from numba import njit

MAX_REACH = 63  # the padding word's bits: the element's half width must stay below


def close_bits(mask: np.ndarray, half_widths: np.ndarray):
    """(closed AND NOT mask as uint8 0/1, its count) of a uint8 0/255 mask closed by the
    symmetric element of row half widths ``half_widths`` (int64, length 2 n + 1)."""
    h, w = mask.shape
    nw = -(-w // 64) + 2  # a padding word each side
    packed = np.zeros((h, nw * 8), np.uint8)
    packed[:, 8 : 8 + -(-w // 8)] = np.packbits(mask, axis=1, bitorder="little")
    bits = packed.view(np.uint64)
    gap = np.zeros((h, nw), np.uint64)
    n = _close_gap(bits, w, half_widths, gap)
    out = np.unpackbits(gap.view(np.uint8)[:, 8:], axis=1, count=w, bitorder="little")
    return out, int(n)


@njit(cache=True, nogil=True, inline="always")
def _shift_or(src, dst, s, tmp, use_and):
    """dst = src | (src << s) | (src >> s) (bit shifts across the row's words), or with &."""
    nw = src.shape[0]
    r = np.uint64(64 - s)
    su = np.uint64(s)
    for q in range(nw):
        lo = src[q] << su
        if q > 0:
            lo |= src[q - 1] >> r
        hi = src[q] >> su
        if q + 1 < nw:
            hi |= src[q + 1] << r
        tmp[q] = (src[q] & lo & hi) if use_and else (src[q] | lo | hi)
    for q in range(nw):
        dst[q] = tmp[q]


@njit(cache=True, nogil=True)
def _along_x(row, widths, hx, y, cur, tmp, use_and):
    """hx[i, y] = row dilated (eroded) along x by half width widths[i] (ascending), each from
    the last (the reach grows from one width to the next, not from 0 each time)."""
    for q in range(row.shape[0]):
        cur[q] = row[q]
    c = 0
    for i in range(widths.shape[0]):
        w = widths[i]
        while c < w:
            s = min(2 * c + 1, w - c)
            _shift_or(cur, cur, s, tmp, use_and)
            c += s
        out = hx[i, y]
        for q in range(cur.shape[0]):
            out[q] = cur[q]


@njit(cache=True, nogil=True)
def _close_gap(bits, w, hw, gap):
    H, nw = bits.shape
    n = hw.shape[0] // 2
    widths = np.unique(hw)
    # each row along x by every distinct half width: (widths, H, nw)
    hx = np.empty((widths.shape[0], H, nw), np.uint64)
    which = np.empty(hw.shape[0], np.int64)
    for k in range(hw.shape[0]):
        which[k] = np.searchsorted(widths, hw[k])
    tmp = np.empty(nw, np.uint64)
    cur = np.empty(nw, np.uint64)
    for y in range(H):
        _along_x(bits[y], widths, hx, y, cur, tmp, False)
    dil = np.zeros((H, nw), np.uint64)
    for y in range(H):
        for k in range(-n, n + 1):
            yy = y + k
            if 0 <= yy < H:
                src = hx[which[k + n], yy]
                for q in range(nw):
                    dil[y, q] |= src[q]
    # the erosion's border: outside the image is foreground (the padding words and the bits
    # past the last pixel set)
    ones = ~np.uint64(0)
    inside = np.zeros(nw, np.uint64)
    for q in range(1, nw - 1):
        lo_bit, hi_bit = (q - 1) * 64, q * 64
        if hi_bit <= w:
            inside[q] = ones
        elif lo_bit < w:
            inside[q] = (np.uint64(1) << np.uint64(w - lo_bit)) - np.uint64(1)
    for y in range(H):
        for q in range(nw):
            dil[y, q] |= ~inside[q]
    for y in range(H):
        _along_x(dil[y], widths, hx, y, cur, tmp, True)
    count = 0
    for y in range(H):
        for q in range(nw):
            gap[y, q] = inside[q] & ~bits[y, q]
        for k in range(-n, n + 1):
            yy = y + k
            if 0 <= yy < H:
                src = hx[which[k + n], yy]
                for q in range(nw):
                    gap[y, q] &= src[q]
        for q in range(nw):
            count += _popcount(gap[y, q])
    return count


@njit(cache=True, nogil=True, inline="always")
def _popcount(x):
    x = x - ((x >> np.uint64(1)) & np.uint64(0x5555555555555555))
    x = (x & np.uint64(0x3333333333333333)) + ((x >> np.uint64(2)) & np.uint64(0x3333333333333333))
    x = (x + (x >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return int((x * np.uint64(0x0101010101010101)) >> np.uint64(56))
