"""Compiled fast paths of the segmentation, each with the OpenCV call it replaces as its
reference (tests/test_segmentation.py): the count and box of a uint8 image (above a
threshold), a word at a time, and the pixel count per label of a label image."""

from __future__ import annotations

import sys

import cv2
import numpy as np
from numba import njit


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


@njit(cache=True)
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


@njit(cache=True)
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
    return _block_means(a, int(f), int(row_step))


@njit(cache=True)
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
