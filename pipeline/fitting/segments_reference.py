"""NumPy reference of :func:`pipeline.fitting.segments.piecewise_linear_all` (tests only)."""

from __future__ import annotations

import numpy as np


def piecewise_linear_all_reference(x: np.ndarray, y: np.ndarray, m_max: int, min_len: int):
    """Optimal splits of (x, y) into 1..``m_max`` independent line fits (DP on the SSE).

    One dynamic programme: after its k-th pass ``cost[j]`` is the least SSE of k pieces over
    points 0..j-1, so the splits for every k <= m_max come out of the same run by backtracking.
    Returns (sse list, bounds list), index k-1 for k pieces. NumPy reference of
    :func:`pipeline.fitting.segments.piecewise_linear_all`.
    """
    n = x.size
    S = [np.concatenate([[0.0], np.cumsum(a)]) for a in (np.ones(n), x, y, x * x, x * y, y * y)]
    i, j = np.triu_indices(n + 1, 1)  # points i..j-1 (j > i); the rest can never be a piece
    c, sx, sy, sxx, sxy, syy = (s[j] - s[i] for s in S)
    with np.errstate(invalid="ignore", divide="ignore"):
        vx = sxx - sx * sx / c
        cxy = sxy - sx * sy / c
        sse_ij = syy - sy * sy / c - np.where(vx > 1e-300, cxy * cxy / vx, 0.0)
    sse = np.full((n + 1, n + 1), np.inf)
    sse[i, j] = np.where(j - i >= min_len, np.maximum(sse_ij, 0.0), np.inf)
    cost = np.full(n + 1, np.inf)
    cost[0] = 0.0
    cols = np.arange(n + 1)
    args, out_sse, out_bounds = [], [], []
    for _ in range(m_max):
        tot = cost[:, None] + sse  # (i, j)
        arg = np.argmin(tot, axis=0)
        cost = tot[arg, cols]
        args.append(arg)
        bounds = [n]
        for a in reversed(args):
            bounds.append(int(a[bounds[-1]]))
        out_sse.append(float(cost[n]))
        out_bounds.append(bounds[::-1])
    return out_sse, out_bounds
