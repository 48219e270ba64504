"""Compiled fast paths of the segmentation, each with the OpenCV call it replaces as its
reference (tests/test_segmentation.py): the count and box of a uint8 image (above a
threshold), a word at a time, and the pixel count per label of a label image."""

from __future__ import annotations

import functools
import sys

import cv2
import numpy as np
from numba import njit

from pipeline.segmentation.kernels_edge import half_max_cut_rows


def _words_ok(a: np.ndarray) -> bool:
    """A uint8 image whose rows can be read as 64-bit words (little-endian byte order)."""
    return (
        a.dtype == np.uint8
        and a.ndim == 2
        and a.flags.c_contiguous
        and a.shape[1] % 8 == 0
        and sys.byteorder == "little"
    )


def _count_box(raw: np.ndarray) -> tuple[int, tuple[int, int, int, int]]:
    """cv2.countNonZero and cv2.boundingRect of a uint8 image, in one compiled pass over it as
    64-bit words where its rows allow (a third of the two OpenCV calls' time)."""
    if _words_ok(raw):
        n, x, y, w, h = _count_box_words(raw.view(np.uint64), 0)
        return int(n), (int(x), int(y), int(w), int(h))
    return int(cv2.countNonZero(raw)), cv2.boundingRect(raw)


def _count_box_above(diff: np.ndarray, t: int) -> tuple[int, tuple[int, int, int, int]] | None:
    """Count and box of the pixels of a uint8 image above t (0 <= t <= 127), in one pass over
    it as 64-bit words; None where that does not apply."""
    if not (0 <= t <= 127 and _words_ok(diff)):
        return None
    n, x, y, w, h = _count_box_words(diff.view(np.uint64), t)
    return int(n), (int(x), int(y), int(w), int(h))


@njit(cache=True, nogil=True)
def _count_box_words(words, t):
    """Count and box (x, y, w, h) of the bytes above t (0 <= t <= 127) of an image viewed as
    (H, W / 8) uint64. The eight bytes of a word are compared at once: x > t exactly where x
    has its high bit set or (x & 0x7f) + (0x7f - t) carries into it, which stays inside the
    byte; a word with a byte above t has that byte's high bit in the mask. Rows are tested a
    word at a time, the bytes only of the words that hold one (little-endian: byte b of word q
    is column 8 q + b)."""
    H, n = words.shape
    hi = np.uint64(0x8080808080808080)
    lo = np.uint64(0x7F7F7F7F7F7F7F7F)
    c = np.uint64(0x0101010101010101) * np.uint64(0x7F - t)
    ones = np.uint64(0x0101010101010101)
    s7, s56 = np.uint64(7), np.uint64(56)
    cnt = 0
    x0, y0, x1, y1 = 8 * n, -1, -1, -1
    for r in range(H):
        acc = np.uint64(0)
        for q in range(n):
            x = words[r, q]
            acc |= (x | ((x & lo) + c)) & hi
        if acc == 0:
            continue
        if y0 < 0:
            y0 = r
        y1 = r
        for q in range(n):
            x = words[r, q]
            mk = (x | ((x & lo) + c)) & hi
            if mk:
                cnt += int(((mk >> s7) * ones) >> s56)  # bytes above t: one bit each
                for b in range(8):
                    if (mk >> np.uint64(8 * b + 7)) & np.uint64(1):
                        x0 = min(x0, 8 * q + b)
                        break
                for b in range(7, -1, -1):
                    if (mk >> np.uint64(8 * b + 7)) & np.uint64(1):
                        x1 = max(x1, 8 * q + b)
                        break
    if cnt == 0:
        return 0, 0, 0, 0, 0
    return cnt, x0, y0, x1 - x0 + 1, y1 - y0 + 1


@njit(cache=True, nogil=True)
def _label_areas(labels, n):
    """Pixels per label (0..n-1) of a label image: the CC_STAT_AREA column of OpenCV's stats.

    The background (label 0, most pixels) is what is left: one increment per pixel into the
    same counter would serialise on it."""
    out = np.zeros(n, dtype=np.int32)  # OpenCV's dtype: argsort's order of equal areas
    H, W = labels.shape
    fg = 0
    for r in range(H):
        for q in range(W):
            k = labels[r, q]
            if k != 0:
                out[k] += 1
                fg += 1
    out[0] = H * W - fg
    return out


def block_means(img: np.ndarray, f: int, row_step: int = 1) -> np.ndarray:
    """Means (float32) of the f x f blocks of a uint8 image, for every ``row_step``-th row of
    blocks: ``cv2.resize(img[rows], ..., INTER_AREA)`` of those rows without its rounding
    (the reference in the tests), a third of its time."""
    a = np.ascontiguousarray(img)
    if a.dtype != np.uint8 or a.ndim != 2:
        raise ValueError(f"block_means: a uint8 H x W image, got {a.dtype} {a.shape}")
    f, step = int(f), int(row_step)
    if f == 4 and a.shape[1] % 4 == 0 and sys.byteorder == "little":
        # a block's row of 4 pixels is one 32-bit word, summed as two 16-bit lanes (bytes 0 + 1
        # and 2 + 3 of each of the 4 rows: at most 2040 a lane), then the lanes added: a tenth
        # of _block_means' time (~0.09 ms a 1936 x 1216 image)
        Hc, Wc = a.shape[0] // 4, a.shape[1] // 4
        out = np.empty(((Hc + step - 1) // step, Wc), np.float32)
        _block_means4(a.view(np.uint32), step, out, np.empty(Wc, np.uint32))
        return out
    return _block_means(a, f, step)


@njit(cache=True, nogil=True, inline="always")
def _lane_sums4(words, r0, acc):
    """``acc[j]``: rows r0..r0+3 of 32-bit word column j summed as two 16-bit lanes (bytes
    0 + 1 and 2 + 3 of each row: at most 2040 a lane); the lanes' sum is the block's sum."""
    m = np.uint32(0x00FF00FF)
    s8 = np.uint32(8)
    Wc = acc.shape[0]
    row = words[r0]
    for j in range(Wc):
        w = row[j]
        acc[j] = (w & m) + ((w >> s8) & m)
    for r in range(r0 + 1, r0 + 4):
        row = words[r]
        for j in range(Wc):
            w = row[j]
            acc[j] += (w & m) + ((w >> s8) & m)


@njit(cache=True, nogil=True)
def _block_means4(words, step, out, acc):
    n, Wc = out.shape
    s16, lo16 = np.uint32(16), np.uint32(0xFFFF)
    inv = np.float32(1.0 / 16)
    for i in range(n):
        r0 = 4 * i * step
        _lane_sums4(words, r0, acc)
        for j in range(Wc):
            t = acc[j]
            out[i, j] = np.float32((t & lo16) + (t >> s16)) * inv


@njit(cache=True, nogil=True)
def _block_means(img, f, step):
    """Sum each block row's f rows into a row of column sums (uint32), then the columns in
    groups of f: two passes over the bytes that are read, none over the others."""
    H, W = img.shape
    Hc, Wc = H // f, W // f
    n = (Hc + step - 1) // step
    out = np.empty((n, Wc), np.float32)
    acc = np.empty(Wc * f, np.uint32)
    inv = np.float32(1.0 / (f * f))
    for i in range(n):
        r0 = i * step * f
        for x in range(Wc * f):
            acc[x] = 0
        for r in range(r0, r0 + f):
            for x in range(Wc * f):
                acc[x] += img[r, x]
        for j in range(Wc):
            s = np.uint32(0)
            for k in range(j * f, j * f + f):
                s += acc[k]
            out[i, j] = np.float32(s) * inv
    return out


# ---------------------------------------------------------------------------------------------
# frame statistics (pipeline/segmentation/stats.py), compiled: the same float32 arithmetic as
# the NumPy they replace (NumPy's pairwise float32 sums, float32 casts of the Python floats a
# NumPy 2 expression casts), so that gain, offset and thresholds keep their bits; only the
# trimmed sigma's sums of squares are accumulated in float64 (NumPy's was a BLAS sdot, whose
# order is the library's). Why: the NumPy version was ~90 small-array calls, ~1.3 ms an image.


@njit(cache=True, nogil=True)
def _psum_block(a, lo, n):
    """NumPy's float32 sum of a block of at most 128: 8 accumulators (a plain loop below 8)."""
    if n < 8:
        res = np.float32(0.0)
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    m = n - n % 8
    while i < m:
        j = lo + i
        r0 += a[j]
        r1 += a[j + 1]
        r2 += a[j + 2]
        r3 += a[j + 3]
        r4 += a[j + 4]
        r5 += a[j + 5]
        r6 += a[j + 6]
        r7 += a[j + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@njit(cache=True, nogil=True)
def _psum32(a, lo, n):
    """NumPy's pairwise float32 sum of a[lo:lo + n] (numpy/_core/src/umath/loops_utils.h.src:
    blocks of up to 128, halves split at multiples of 8 above that), without recursion (a
    cached recursive kernel called from another does not link): a stack of halves to sum and
    of the sums made, each pair added as left + right."""
    if n <= 128:
        return _psum_block(a, lo, n)
    st_lo = np.empty(128, np.int64)
    st_n = np.empty(128, np.int64)
    st_join = np.empty(128, np.bool_)
    vals = np.empty(64, np.float32)
    top, nv = 0, 0
    st_lo[0], st_n[0], st_join[0] = lo, n, False
    top = 1
    while top:
        top -= 1
        lo_, n_, join = st_lo[top], st_n[top], st_join[top]
        if join:
            left = vals[nv - 1]
            right = vals[nv - 2]
            nv -= 2
            vals[nv] = left + right
            nv += 1
        elif n_ <= 128:
            vals[nv] = _psum_block(a, lo_, n_)
            nv += 1
        else:
            n2 = n_ // 2
            n2 -= n2 % 8
            st_lo[top], st_n[top], st_join[top] = lo_, n_, True
            st_lo[top + 1], st_n[top + 1], st_join[top + 1] = lo_ + n2, n_ - n2, False
            st_lo[top + 2], st_n[top + 2], st_join[top + 2] = lo_, n2, False
            top += 3
    return vals[0]


@njit(cache=True, nogil=True)
def _med_mad_bins(xf, quant):
    """Median and MAD of a float32 sample in 1/quant bins, as integers (bins), by histogram:
    stats.robust_location_sigma's NumPy (rint, bincount, cumsum, searchsorted)."""
    n = xf.size
    q = np.empty(n, np.int32)
    lo, hi = 2**31 - 1, -(2**31)
    for i in range(n):
        v = np.int32(np.rint(xf[i] * np.float32(quant)))
        q[i] = v
        lo, hi = min(lo, v), max(hi, v)
    h = np.zeros(hi - lo + 1, np.int64)
    for i in range(n):
        h[q[i] - lo] += 1
    half = (n + 1) // 2
    c, k = 0, 0
    while True:
        c += h[k]
        if c >= half:
            break
        k += 1
    med = lo + k
    # the MAD from the same histogram: |q - med| = d counts h[med + d] + h[med - d] (d > 0),
    # the histogram of the deviations without a third pass over the sample (~13 us a call)
    nb = h.size
    c, d = h[k], 0
    while c < half:
        d += 1
        if k + d < nb:
            c += h[k + d]
        if k - d >= 0:
            c += h[k - d]
    return med, d


@njit(cache=True, nogil=True)
def robust_sigma_kernel(xf, quant, mad_to_sigma, trunc, trimmed):
    """(median, sigma) of a float32 sample: stats.robust_location_sigma (its docstring)."""
    if xf.size == 0:
        return 0.0, 0.0
    mq, madq = _med_mad_bins(xf, quant)
    med = mq / quant
    s = max(mad_to_sigma * (madq / quant), 0.5)
    if not trimmed:
        return med, s
    m32 = np.float32(med)
    inf = np.float32(np.inf)
    for _ in range(3):
        lim = np.float32(9.0 * s * s)
        n, acc = 0, 0.0
        # the largest r^2 kept and the least left out: whether the next round's limit keeps
        # the same pixels, known without its pass (then it gives this round's sigma again).
        # Why: that pass was most of a round's time, and the rounds mostly settle in two
        kept_hi, out_lo = -inf, inf
        for i in range(xf.size):
            r = xf[i] - m32
            r2 = r * r
            if r2 <= lim:
                n += 1
                acc += np.float64(r2)
                kept_hi = max(kept_hi, r2)
            else:
                out_lo = min(out_lo, r2)
        if n < 8:
            break
        s_new = np.sqrt(acc / n) / trunc
        if s_new <= 0:
            return med, 0.0
        if s_new == s:  # converged: the next rounds would keep the same pixels
            break
        s = s_new
        lim_next = np.float32(9.0 * s * s)
        if kept_hi <= lim_next < out_lo:  # the same pixels again: the same sigma
            break
    return med, s


@njit(cache=True, nogil=True)
def robust_gain_kernel(y, x, quant, mad_to_sigma):
    """``y ~ a x + b`` on the inliers, four rounds from a = 1, b = 0: stats._robust_gain's
    NumPy arithmetic (float32 residuals with a and b cast to float32, pairwise float32 means
    and standard deviation, Python-float a and b)."""
    a, b = 1.0, 0.0
    n = y.size
    r = np.empty(n, np.float32)
    xi = np.empty(n, np.float32)
    yi = np.empty(n, np.float32)
    t = np.empty(n, np.float32)
    a_prev, b_prev = a, b
    for it in range(4):
        if it > 0 and a == a_prev and b == b_prev:
            break  # a round is a function of (a, b) alone: the rest would repeat this fit
        a_prev, b_prev = a, b
        a32, b32 = np.float32(a), np.float32(b)
        for i in range(n):
            r[i] = y[i] - (a32 * x[i] + b32)
        mq, madq = _med_mad_bins(r, quant)
        med = mq / quant
        s = max(mad_to_sigma * (madq / quant), 0.5)
        med32, lim = np.float32(med), np.float32(3.0 * s + 0.5)
        m = 0
        for i in range(n):
            if abs(r[i] - med32) <= lim:
                xi[m] = x[i]
                yi[m] = y[i]
                m += 1
        if m < 16:
            break
        fm = np.float32(m)
        mx32 = _psum32(xi, 0, m) / fm
        for i in range(m):
            d = xi[i] - mx32
            t[i] = d * d
        sx = np.float64(np.sqrt(_psum32(t, 0, m) / fm))
        if sx < 2.0:
            for i in range(m):
                t[i] = yi[i] - xi[i]
            a, b = 1.0, np.float64(_psum32(t, 0, m) / fm)
            continue
        mx = np.float64(mx32)
        my = np.float64(_psum32(yi, 0, m) / fm)
        mx32, my32 = np.float32(mx), np.float32(my)
        for i in range(m):
            t[i] = (xi[i] - mx32) * (yi[i] - my32)
        a = np.float64((_psum32(t, 0, m) / fm) / np.float32(sx * sx))
        b = my - a * mx
    return a, b


# ---------------------------------------------------------------------------------------------
# the coarse pass's hysteresis (pipeline/segmentation/core.py), compiled. Why: labelling every
# weak block of the image cost ~0.5 ms an image; this grows only the seeded components.


def grow_seeds(d: np.ndarray, strong: float, weak: float) -> tuple[np.ndarray, np.ndarray]:
    """stats.hysteresis (8-connected) by flood fill from the seeds: (bool mask, the seeds'
    values in raster order). Thresholds compared in float32, as NumPy compares a float32 array
    with a Python float. A seed is one of the weak pixels (as in hysteresis)."""
    d = np.ascontiguousarray(d, np.float32)
    n_seed = _count_seeds(d, strong, weak)
    out = np.zeros(d.shape, np.bool_)
    seeds = np.empty(n_seed, np.float32)
    stack = np.empty(max(d.size, 1), np.int32)  # each pixel is pushed once at most
    _grow_seeds(d, strong, weak, out, seeds, stack)
    return out, seeds


@njit(cache=True, nogil=True)
def _count_seeds(d, strong, weak):
    s32, w32 = np.float32(strong), np.float32(weak)
    n = 0
    for y in range(d.shape[0]):
        for x in range(d.shape[1]):
            v = d[y, x]
            if v > s32 and v > w32:
                n += 1
    return n


@njit(cache=True, nogil=True)
def _grow_seeds(d, strong, weak, out, seeds, stack):
    """grow_seeds' flood fill into NumPy's arrays: an array made inside a kernel costs ~0.2 ms
    a megabyte here (NumPy's allocator reuses its memory)."""
    H, W = d.shape
    s32, w32 = np.float32(strong), np.float32(weak)
    k = 0
    for y in range(H):
        for x in range(W):
            v = d[y, x]
            if not (v > s32 and v > w32):
                continue
            seeds[k] = v
            k += 1
            if not out[y, x]:
                flood_from(d, w32, out, stack, y * W + x)


@njit(cache=True, nogil=True, inline="always")
def flood_from(d, w32, out, stack, p0):
    """The 8-connected flood fill of ``out`` from flat index ``p0`` (set here) over pixels
    with d > w32, depth-first on ``stack``: (count, x0, y0, x1, y1) of what it set (the box
    inclusive)."""
    H, W = d.shape
    out[p0 // W, p0 % W] = True
    stack[0] = p0
    top, n = 1, 0
    x0, y0, x1, y1 = W, H, -1, -1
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


# ---------------------------------------------------------------------------------------------
# full resolution in the work box (pipeline/segmentation/core.py), compiled: each kernel is a
# chain of OpenCV calls fused into one pass, with the same float32 arithmetic (|a - b| of
# float32s, 2 x by addition, comparisons in float32). Why: the chains made ~20 passes over the
# box (~2.5 ms an image); block-level figures are looked up through OpenCV's own
# nearest-neighbour maps (``ymap``, ``xmap``: pixel -> block), never resized to pixels.


@functools.lru_cache(maxsize=256)
def nearest_map(n_src: int, n_dst: int) -> np.ndarray:
    """The source index of each of ``n_dst`` pixels in cv2.resize(..., INTER_NEAREST) from
    ``n_src`` (int32, read-only): OpenCV's own map, read off a resized ramp. Kept per size:
    a tracked box keeps its size over many frames (two maps an image were ~10 us each)."""
    ramp = np.arange(n_src, dtype=np.float32)[None, :]
    out = cv2.resize(ramp, (n_dst, 1), interpolation=cv2.INTER_NEAREST)[0].astype(np.int32)
    out.flags.writeable = False
    return out


@njit(cache=True, nogil=True)
def median_f32(x):
    """np.median of a float32 array (numba's: a selection on a copy; the two middle values'
    float32 sum halved, as NumPy's mean of them), without NumPy's ~20 us of dispatch."""
    return np.median(x)


def box_diff(img, bg, gain, offset, applied, weak, near, ymap, xmap, threshold, extents=None):
    """core's |img - (gain bg + offset)| of a grey (H x W) or colour (H x W x 3) crop in
    float32 (the channels' largest), and, when ``threshold`` (no smoothing follows), the
    pixels above ``weak`` where ``near`` (blocks) allows them (uint8 0/255; else None), with
    each row's first and last + 1 set column in ``extents`` (two int32 (H,) arrays; 0, 0: an
    empty row). Outputs made by NumPy (see _grow_seeds)."""
    H, W = img.shape[0], img.shape[1]
    d = np.empty((H, W), np.float32)
    raw = np.zeros((H, W), np.uint8) if threshold else None  # (else threshold_near's)
    g, o = (gain, offset) if applied else (1.0, 0.0)  # x 1 + 0 is x in float32
    if img.ndim == 3:
        _box_diff_colour(img, bg, g, o, d)
    else:
        _box_diff_grey(img, bg, g, o, d)
    if threshold:
        _threshold_near(d, weak, near, ymap, xmap, raw, extents)
    return d, raw


@njit(cache=True, nogil=True)
def _box_diff_grey(img, bg, gain, offset, d):
    """Row by row, no branch inside: each row's loop vectorises (a branch per pixel made the
    first version 2.5x slower than OpenCV's five passes)."""
    g32, o32 = np.float32(gain), np.float32(offset)
    for y in range(img.shape[0]):
        a, b, out = img[y], bg[y], d[y]
        for x in range(img.shape[1]):
            out[x] = abs(np.float32(a[x]) - (np.float32(b[x]) * g32 + o32))


@njit(cache=True, nogil=True)
def _box_diff_colour(img, bg, gain, offset, d):
    g32, o32 = np.float32(gain), np.float32(offset)
    for y in range(img.shape[0]):
        out = d[y]
        for x in range(img.shape[1]):
            out[x] = abs(np.float32(img[y, x, 0]) - (np.float32(bg[y, x, 0]) * g32 + o32))
        for c in range(1, img.shape[2]):
            for x in range(img.shape[1]):
                v = abs(np.float32(img[y, x, c]) - (np.float32(bg[y, x, c]) * g32 + o32))
                out[x] = max(out[x], v)


def threshold_near(ds, weak, near, ymap, xmap, extents=None):
    """uint8 0/255: ``ds`` above ``weak`` (float32) where ``near`` (blocks) allows it (and the
    rows' extents, as box_diff)."""
    raw = np.zeros(ds.shape, np.uint8)
    _threshold_near(ds, weak, near, ymap, xmap, raw, extents)
    return raw


def _threshold_near(ds, weak, near, ymap, xmap, raw, extents=None):
    """Into ``raw``, block run by block run: the pixels of block j are a run of columns (the
    nearest-neighbour map is monotone), and only the ``near`` blocks' runs are visited. Why:
    a lookup and a branch per pixel cost ~0.7 ms a work box."""
    nb = near.shape[1]
    starts = np.searchsorted(xmap, np.arange(nb + 1)).astype(np.int64)
    if extents is None:
        extents = (np.empty(ds.shape[0], np.int32), np.empty(ds.shape[0], np.int32))
    _threshold_runs(ds, np.float32(weak), near, ymap, starts, raw, extents[0], extents[1])


@njit(cache=True, nogil=True)
def _threshold_runs(ds, w32, near, ymap, starts, raw, lo, hi):
    H = ds.shape[0]
    nb = near.shape[1]
    for y in range(H):
        row, src, out = near[ymap[y]], ds[y], raw[y]
        first, last = -1, -1
        j = 0
        while j < nb:
            if not row[j]:
                j += 1
                continue
            k = j + 1  # a run of near blocks is one run of columns (one loop: it vectorises)
            while k < nb and row[k]:
                k += 1
            x0 = starts[j]
            seg, dst = src[x0 : starts[k]], out[x0 : starts[k]]
            for x in range(seg.shape[0]):
                dst[x] = 255 if seg[x] > w32 else 0
            for x in range(seg.shape[0]):  # the row's extent: from the run's ends (few steps)
                if dst[x]:
                    first = x0 + x if first < 0 else first
                    break
            for x in range(seg.shape[0] - 1, -1, -1):
                if dst[x]:
                    last = x0 + x
                    break
            j = k
        lo[y], hi[y] = (first, last + 1) if first >= 0 else (0, 0)


@njit(cache=True, nogil=True)
def half_max_cut(raw, ds, peak, floor, zone, pc, ymap, xmap, shadow, y0, x0):
    """Clear in place the pixels of ``raw`` below half the local peak (2 ds < peak), and with
    ``shadow``, where the block is in the shadow's zone (``zone``, blocks): those fainter than
    half the block means' peak (2 ds < pc, blocks) and those below half way between the peak
    and the floor (2 ds < peak + floor, floor counted only where 2 floor <= peak). core.py's
    OpenCV chain, one pass. ``peak`` and ``floor`` cover raw[y0:, x0:] (their shape); ``raw``,
    ``ds``, ``ymap`` and ``xmap`` are the whole work box's. (A branch-free select per pixel
    was 6x slower here than skipping the unset pixels.) The loop is kernels_edge's, over whole
    rows (the chain runs it over each row's span of set pixels)."""
    n = raw.shape[0]
    lo = np.full(n, x0, np.int32)
    hi = np.full(n, x0 + peak.shape[1], np.int32)
    half_max_cut_rows(raw, ds, peak, floor, zone, pc, ymap, xmap, shadow, y0, x0, lo, hi)


@njit(cache=True, nogil=True)
def labels_in_disc(labels, x0, y0, x1, y1, cx, cy, r, n):
    """Which of the labels 0..n-1 occur in the disc of radius r about (cx, cy) within the
    window [x0, x1) x [y0, y1) (bool per label): core._select's np.mgrid/np.unique test."""
    out = np.zeros(n, np.bool_)
    r2 = r * r
    for y in range(y0, y1):
        dy = y - cy
        for x in range(x0, x1):
            dx = x - cx
            if dx * dx + dy * dy <= r2:
                out[labels[y, x]] = True
    out[0] = False
    return out


def count_box_sum(mask: np.ndarray, d: np.ndarray):
    """(count, (x, y, w, h), sum of ``d`` over them) of the set pixels of a uint8 mask:
    _count_box and cv2.mean(d, mask) in one pass (the sum in float64, in raster order)."""
    n, x0, y0, x1, y1, s = _count_box_sum(mask, d)
    if n == 0:
        return 0, (0, 0, 0, 0), 0.0
    return int(n), (int(x0), int(y0), int(x1 - x0 + 1), int(y1 - y0 + 1)), float(s)


@njit(cache=True, nogil=True)
def _count_box_sum(mask, d):
    H, W = mask.shape
    n, s = 0, 0.0
    x0, y0, x1, y1 = W, -1, -1, -1
    for y in range(H):
        c = 0
        for x in range(W):
            if mask[y, x]:
                c += 1
                s += np.float64(d[y, x])
                x0 = min(x0, x)
                x1 = max(x1, x)
        if c:
            n += c
            if y0 < 0:
                y0 = y
            y1 = y
    return n, x0, y0, x1, y1, s


def half_covered(mask: np.ndarray, f: int) -> np.ndarray:
    """cv2.compare(cv2.resize(mask, (W / f, H / f), INTER_AREA), 127, CMP_GT) of a 0/255 uint8
    mask whose sides are multiples of f (f even): the f x f blocks with at least half their
    pixels set (INTER_AREA's mean of 255 k / f^2, rounded, is above 127 exactly from k = f^2
    / 2). Why: OpenCV's area resize cost ~0.15 ms on a work box, this a third of it."""
    H, W = mask.shape
    out = np.empty((H // f, W // f), np.uint8)
    if f == 4 and mask.flags.c_contiguous and sys.byteorder == "little":
        _half_covered4(mask.view(np.uint32), out, np.empty(W // 4, np.uint32))
    else:
        _half_covered(mask, f, out, np.empty(W, np.uint32))
    return out


@njit(cache=True, nogil=True)
def _half_covered4(words, out, acc):
    """half_covered for 4 x 4 blocks, a block's row one 32-bit word (as block_means)."""
    Hc, Wc = out.shape
    s16, lo16 = np.uint32(16), np.uint32(0xFFFF)
    least = np.uint32(255 * 8)
    for i in range(Hc):
        r0 = 4 * i
        _lane_sums4(words, r0, acc)
        for j in range(Wc):
            t = acc[j]
            out[i, j] = 255 if (t & lo16) + (t >> s16) >= least else 0


@njit(cache=True, nogil=True)
def _half_covered(mask, f, out, acc):
    Hc, Wc = out.shape
    least = np.uint32(255 * (f * f // 2))
    for i in range(Hc):
        r0 = i * f
        for x in range(Wc * f):
            acc[x] = mask[r0, x]
        for r in range(r0 + 1, r0 + f):
            for x in range(Wc * f):
                acc[x] += mask[r, x]
        for j in range(Wc):
            s = np.uint32(0)
            for k in range(j * f, j * f + f):
                s += acc[k]
            out[i, j] = 255 if s >= least else 0
