"""NumPy/SciPy references of the compiled steps of :mod:`pipeline.fitting.centreline_fit`
(tests only): the projection by a KD-tree, the local fit's bins by bincounts, the per-knot
upper median by a lexsort, and the ends' lateral offsets."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from pipeline.fitting.centreline_fit import lq_curve, lq_grid, lq_windows


def project_reference(P: np.ndarray, samples: np.ndarray, s: np.ndarray, tangents: np.ndarray):
    """Arc-length coordinate, distance to the curve and nearest sample of every point, by a
    KD-tree: the reference of :func:`pipeline.fitting.centreline_fit.project`."""
    _, j = cKDTree(samples).query(P)
    r = P - samples[j]
    a = np.einsum("ij,ij->i", r, tangents[j])
    d = np.linalg.norm(r - a[:, None] * tangents[j], axis=1)
    return s[j] + a, d, j


def local_quadratic_reference(s, P, lo: float, hi: float, step: float, h: float):
    """:func:`pipeline.fitting.centreline_fit.local_quadratic` with the bins from bincounts
    (:func:`lq_bins_reference`); the windows solved as its ``solve="numpy"``."""
    knots, step, sub, db, W, h = lq_grid(lo, hi, step, h)
    nk = knots.size
    S, T = lq_bins_reference(s, P, float(lo), float(db), W, (nk - 1) * sub)
    beta, ok = lq_windows(S, T, nk, sub, db, W, h)
    return lq_curve(knots, beta, ok, step, h)


def lq_bins_reference(s, P, lo, db, W, last):
    """Per-bin sums of e^j (j < 5) and of the points times e^j (j < 3), e the offset from the
    bin centre: S (nb, 5), T (nb, 3 powers, 3 axes)."""
    ib = np.rint((s - lo) / db).astype(np.int64)
    sel = (ib >= -W) & (ib <= last + W)
    e = s[sel] - (lo + ib[sel] * db)
    ib = ib[sel] + W
    nb = last + 2 * W + 1
    Ps = P[sel]
    e2 = e * e  # powers by products: float ** int goes through pow() per element
    ep = [np.ones_like(e), e, e2, e2 * e, e2 * e2]
    S = np.stack([np.bincount(ib, ep[j], nb) for j in range(5)], axis=1)  # (nb, 5)
    T = np.stack(
        [
            np.stack([np.bincount(ib, Ps[:, a] * ep[j], nb) for a in range(3)], axis=1)
            for j in range(3)
        ],
        axis=1,
    )  # (nb, 3 powers, 3 axes)
    return S, T


def group_upper_median_reference(
    g: np.ndarray, d: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per group k < n of the values d: their count and the value of rank count // 2 (the upper
    median), NaN for an empty group. NumPy reference (a lexsort) of
    :func:`pipeline.fitting.kernels.group_upper_median_nb`."""
    order = np.lexsort((d, g))
    counts = np.bincount(g, minlength=n)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    med = np.full(n, np.nan)
    has = counts > 0
    med[has] = d[order[starts[has] + counts[has] // 2]]
    return counts, med


def end_offsets_reference(sk, Pk, knots, C, D, s0, s1, h, min_points):
    """Step 4a of :func:`pipeline.fitting.fit_links`: each end's first bandwidth moved by the mean lateral
    residual of its points, tapered to zero inwards. NumPy reference of
    :func:`pipeline.fitting.kernels.end_offsets_nb`."""
    for end, sgn in ((s0, 1.0), (s1, -1.0)):
        near = (sgn * (sk - end) >= 0) & (sgn * (sk - end) <= h)
        if near.sum() < min_points:
            continue
        Ci = np.column_stack([np.interp(sk[near], knots, C[:, a]) for a in range(3)])
        Ti = np.column_stack([np.interp(sk[near], knots, D[:, a]) for a in range(3)])
        r = Pk[near] - Ci
        r -= np.einsum("ij,ij->i", r, Ti)[:, None] * Ti
        off = r.mean(axis=0)
        taper = np.clip(1.0 - sgn * (knots - end) / h, 0.0, 1.0)
        C = C + taper[:, None] * off
    return C
