"""A binary closing by a symmetric structuring element on bit-packed rows (64 pixels a word),
for closing._close_tube_box: cv2.morphologyEx(mask, MORPH_CLOSE, ball) bit for bit (the
reference in tests/segmentation/test_kernels_bits_coarse_edge.py).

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


def symmetric_half_widths(ker: np.ndarray) -> np.ndarray | None:
    """The rows' half widths (int64) of a structuring element whose rows are runs centred on
    its centre column (an ellipse, a chamfer ball, a rectangle), or None."""
    k = np.asarray(ker) != 0
    h, w = k.shape
    if h % 2 == 0 or w % 2 == 0 or not k[h // 2, w // 2]:
        return None
    c = w // 2
    hw = np.empty(h, np.int64)
    for i in range(h):
        nz = np.flatnonzero(k[i])
        if nz.size == 0:
            return None  # an empty row: no such element here
        a, b = int(nz[0]), int(nz[-1])
        if b - a + 1 != nz.size or a + b != 2 * c or c - a > MAX_REACH:
            return None
        hw[i] = c - a
    return hw if np.array_equal(hw, hw[::-1]) else None


def _pack(mask: np.ndarray) -> np.ndarray:
    """(H, W / 64 + 2) uint64 of a uint8 mask (nonzero: set), pixel x at bit x % 64 of word
    x // 64 + 1 (a word of padding each side)."""
    h, w = mask.shape
    nw = -(-w // 64) + 2
    packed = np.zeros((h, nw * 8), np.uint8)
    packed[:, 8 : 8 + -(-w // 8)] = np.packbits(mask, axis=1, bitorder="little")
    return packed.view(np.uint64)


def _unpack(bits: np.ndarray, w: int) -> np.ndarray:
    """uint8 0/1 (H, w) of :func:`_pack`'s layout."""
    return np.unpackbits(bits.view(np.uint8)[:, 8:], axis=1, count=w, bitorder="little")


def close_bits(mask: np.ndarray, half_widths: np.ndarray):
    """(closed AND NOT mask as uint8 0/1, its count) of a uint8 0/255 mask closed by the
    symmetric element of row half widths ``half_widths`` (int64, length 2 n + 1)."""
    w = mask.shape[1]
    bits = _pack(mask)
    gap = np.zeros(bits.shape, np.uint64)
    n = _close_gap(bits, w, half_widths, gap)
    return _unpack(gap, w), int(n)


def open_close_bits(mask: np.ndarray, hw_open: np.ndarray | None, hw_close: np.ndarray | None):
    """uint8 0/1: cv2.morphologyEx(MORPH_OPEN) by the element of half widths ``hw_open`` and
    then (MORPH_CLOSE) by ``hw_close`` (either None: skipped) of a uint8 mask."""
    w = mask.shape[1]
    bits = _pack(mask)
    out = np.empty(bits.shape, np.uint64)
    none = np.zeros(0, np.int64)
    _open_close(
        bits,
        w,
        none if hw_open is None else hw_open,
        none if hw_close is None else hw_close,
        out,
    )
    return _unpack(out, w)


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
def _inside(nw, w):
    """Per word, the bits of the image's pixels (0 on the padding words)."""
    ones = ~np.uint64(0)
    inside = np.zeros(nw, np.uint64)
    for q in range(1, nw - 1):
        lo_bit, hi_bit = (q - 1) * 64, q * 64
        if hi_bit <= w:
            inside[q] = ones
        elif lo_bit < w:
            inside[q] = (np.uint64(1) << np.uint64(w - lo_bit)) - np.uint64(1)
    return inside


@njit(cache=True, nogil=True)
def _morph(src, dst, hw, inside, erode):
    """dst = src dilated (eroded) by the element of row half widths hw; the border as
    OpenCV's default: src's bits outside the image are taken as background to a dilation,
    foreground to an erosion (src is not changed)."""
    H, nw = src.shape
    n = hw.shape[0] // 2
    widths = np.unique(hw)
    which = np.empty(hw.shape[0], np.int64)
    for k in range(hw.shape[0]):
        which[k] = np.searchsorted(widths, hw[k])
    hx = np.empty((widths.shape[0], H, nw), np.uint64)
    tmp = np.empty(nw, np.uint64)
    cur = np.empty(nw, np.uint64)
    row = np.empty(nw, np.uint64)
    for y in range(H):
        for q in range(nw):
            row[q] = (src[y, q] | ~inside[q]) if erode else (src[y, q] & inside[q])
        _along_x(row, widths, hx, y, cur, tmp, erode)
    ones = ~np.uint64(0)
    for y in range(H):
        for q in range(nw):
            dst[y, q] = ones if erode else np.uint64(0)
        for k in range(-n, n + 1):
            yy = y + k
            if 0 <= yy < H:  # rows outside: background to OR, foreground to AND (skipped)
                r = hx[which[k + n], yy]
                if erode:
                    for q in range(nw):
                        dst[y, q] &= r[q]
                else:
                    for q in range(nw):
                        dst[y, q] |= r[q]


@njit(cache=True, nogil=True)
def _close_gap(bits, w, hw, gap):
    H, nw = bits.shape
    inside = _inside(nw, w)
    dil = np.empty((H, nw), np.uint64)
    _morph(bits, dil, hw, inside, False)
    _morph(dil, gap, hw, inside, True)
    count = 0
    for y in range(H):
        for q in range(nw):
            g = gap[y, q] & inside[q] & ~bits[y, q]
            gap[y, q] = g
            count += _popcount(g)
    return count


@njit(cache=True, nogil=True, inline="always")
def _morph_twice(a, hw, inside, first):
    """``_morph`` with ``first``, then with ``not first`` (an opening or a closing by ``hw``)."""
    t = np.empty(a.shape, np.uint64)
    _morph(a, t, hw, inside, first)
    a2 = np.empty(a.shape, np.uint64)
    _morph(t, a2, hw, inside, not first)
    return a2


@njit(cache=True, nogil=True)
def _open_close(bits, w, hw_open, hw_close, out):
    H, nw = bits.shape
    inside = _inside(nw, w)
    a = bits
    if hw_open.shape[0]:
        a = _morph_twice(a, hw_open, inside, True)
    if hw_close.shape[0]:
        a = _morph_twice(a, hw_close, inside, False)
    for y in range(H):
        for q in range(nw):
            out[y, q] = a[y, q] & inside[q]


@njit(cache=True, nogil=True, inline="always")
def _popcount(x):
    x = x - ((x >> np.uint64(1)) & np.uint64(0x5555555555555555))
    x = (x & np.uint64(0x3333333333333333)) + ((x >> np.uint64(2)) & np.uint64(0x3333333333333333))
    x = (x + (x >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return int((x * np.uint64(0x0101010101010101)) >> np.uint64(56))
