"""Where the points along a coordinate begin or end, from their count per unit length."""

from __future__ import annotations

import numpy as np


def ramp_end(v_sorted: np.ndarray, margin: float, window: float, low: bool) -> float:
    """Where the points along a coordinate begin (``low``) or end, insensitive to symmetric noise.

    Along a body of constant cross-section the number of points below t is N(t) = rho (t - t0)
    beyond the end's blur, whatever symmetric noise did to the points near t0. rho is taken
    from a window ``margin`` inside the end, t0 = T - N(T) / rho at the first T where the local
    density has reached the plateau: as close to the end as the blur allows, so that the
    counting noise sqrt(N(T)) / rho stays small.
    """
    v = v_sorted if low else -v_sorted[::-1]
    n = v.shape[0]
    q = v[min(int(0.002 * n), n - 1)]
    i0 = int(np.searchsorted(v, q + margin))
    i1 = int(np.searchsorted(v, q + margin + window))
    if i1 - i0 < 4:
        t0 = float(v[0])
        return t0 if low else -t0
    rho = (i1 - i0) / window
    b = max(2e-4, 4.0 / rho)  # bins that hold a few points each
    edges = np.arange(v[0], q + margin + b, b)
    counts = np.diff(np.searchsorted(v, edges)) if edges.size > 1 else np.zeros(0)
    full = counts >= 0.85 * rho * b
    run = np.flatnonzero(full[:-1] & full[1:]) if full.size > 1 else np.zeros(0, int)
    T = edges[run[0]] if run.size else q + margin
    t0 = float(T - np.searchsorted(v, T) / rho)
    return t0 if low else -t0
