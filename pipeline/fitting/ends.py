"""Where the points along a coordinate begin or end, from their count per unit length.

Along a body of constant cross-section the number of points below t is N(t) = rho (t - t0)
beyond the end's blur, whatever symmetric noise did to the points near t0 (a symmetric blur
moves as many points across any t beyond it in one direction as in the other). So t0 is found
from the points beyond the blur: rho from a weighted regression of the points' ranks on their
positions, then t0 as the weighted mean of t_i - N(t_i) / rho.

Every weight is a smooth taper of the position and the start is an interpolated quantile, so
the end moves continuously with the points: a point that moves by e moves the end by at most
~e / (rho window), and a point added or removed moves it by ~1 / rho (the points' spacing
along the body, ~0.01 mm for a carved 1 mm body). A binned count (the first full bin) would
jump by a bin when one point crosses a bin edge, and the arc lengths of a carved cloud sit on
its grid, so they sit on such edges.
"""

from __future__ import annotations

import numpy as np


def _bump(u: np.ndarray) -> np.ndarray:
    """sin^2(pi u) on [0, 1], 0 outside: a weight that starts and ends with zero slope."""
    return np.sin(np.pi * np.clip(u, 0.0, 1.0)) ** 2


def ramp_end(
    v_sorted: np.ndarray, margin: float, window: float, low: bool, span: float | None = None
) -> float:
    """Where the sorted values ``v_sorted`` begin (``low``) or end, insensitive to symmetric
    noise (module docstring). The density is measured over ``span`` (default ``3 window``:
    its error, times the distance to the end, is the end's) starting ``margin`` inside the
    0.2 % quantile, the end from the points of its first ``window``; ``span`` must stay on
    the end's constant cross-section (a magnet's length)."""
    span = 3.0 * window if span is None else max(float(span), window)
    v = v_sorted if low else -v_sorted[::-1]
    n = v.shape[0]
    if n < 2:
        return float(v_sorted[0]) if n else float("nan")
    c = float(np.quantile(v, 0.002)) + margin  # interpolated: continuous in the values
    i0 = int(np.searchsorted(v, c, side="right"))
    i1 = int(np.searchsorted(v, c + span, side="left"))
    if i1 - i0 < 4:
        t0 = float(v[0])
        return t0 if low else -t0
    t = v[i0:i1]
    r = np.arange(i0, i1) + 0.5  # N(t_i): the points below, ties split evenly
    w = _bump((t - c) / span)
    sw = w.sum()
    tm, rm = (w @ t) / sw, (w @ r) / sw
    var = w @ ((t - tm) ** 2)
    rho = (w @ ((t - tm) * (r - rm))) / var if var > 0 else (i1 - i0) / span
    if not rho > 0:
        rho = (i1 - i0) / span
    w2 = _bump((t - c) / window)
    t0 = float((w2 @ (t - r / rho)) / w2.sum()) if w2.sum() > 0 else float(tm - rm / rho)
    return t0 if low else -t0
