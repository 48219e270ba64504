"""The half-maximum cut (kernels.half_max_cut) over each row's extent of set pixels only (the
extents that kernels._threshold_runs records as it writes the threshold): the same pixels
cleared, bit for bit (tests/segmentation/test_kernels_bits_coarse_edge.py checks it against
half_max_cut over whole rows, and tests/segmentation/test_fast_paths.py that against OpenCV).
Why: the cut visited every pixel of the foreground's box (grown by the half-maximum window) to
skip the unset ones; a catheter crossing that box diagonally sets ~30 % of the box's row spans
(~0.1 ms an image on a tracked box)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def half_max_cut_rows(raw, ds, peak, floor, zone, pc, ymap, xmap, shadow, y0, x0, lo, hi):
    """half_max_cut (its docstring) with ``lo[y]``, ``hi[y]``: the first and last + 1 set
    column of row y of ``raw`` (the whole work box's rows; 0, 0: none)."""
    h, w = peak.shape
    zero = np.float32(0.0)
    for i in range(h):
        y = y0 + i
        ja, jb = max(lo[y] - x0, 0), min(hi[y] - x0, w)
        if ja >= jb:
            continue
        by = ymap[y]
        for j in range(ja, jb):
            x = x0 + j
            if raw[y, x] == 0:
                continue
            v2 = ds[y, x] + ds[y, x]
            pk = peak[i, j]
            if not (v2 >= pk):
                raw[y, x] = 0
                continue
            if shadow:
                bx = xmap[x]
                if zone[by, bx]:
                    if v2 < pc[by, bx]:
                        raw[y, x] = 0
                        continue
                    fl = floor[i, j]
                    if not (fl + fl <= pk):
                        fl = zero
                    if v2 < pk + fl:
                        raw[y, x] = 0
