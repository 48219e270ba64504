"""NumPy/SciPy references of the compiled steps of :mod:`pipeline.fitting.centerline_fit`
(tests only): the projection by a KD-tree, the local fit by one weight matrix, the per-knot
upper median by a lexsort, and the ends' lateral offsets."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from pipeline.fitting.centerline_fit import lq_curve, lq_knots


def project_reference(P: np.ndarray, samples: np.ndarray, s: np.ndarray, tangents: np.ndarray):
    """Arc-length coordinate, distance to the curve and nearest sample of every point, by a
    KD-tree: the reference of :func:`pipeline.fitting.centerline_fit.project`."""
    _, j = cKDTree(samples).query(P)
    r = P - samples[j]
    a = np.einsum("ij,ij->i", r, tangents[j])
    d = np.linalg.norm(r - a[:, None] * tangents[j], axis=1)
    return s[j] + a, d, j


def local_quadratic_reference(s, P, lo: float, hi: float, step: float, h: float):
    """:func:`pipeline.fitting.centerline_fit.local_quadratic` by NumPy: the tricube weights of
    all points for all knots as one matrix, the windows' moments and sums by products, and
    batched solves."""
    knots = lq_knots(lo, hi, step)
    u = (np.asarray(s, dtype=np.float64)[None, :] - knots[:, None]) / h  # (nk, n)
    w = np.clip(1.0 - np.abs(u) ** 3, 0.0, None) ** 3
    mu = np.stack([(w * u**p).sum(axis=1) for p in range(5)], axis=1)  # (nk, 5)
    rhs = np.stack([(w * u**p) @ P for p in range(3)], axis=1)  # (nk, power, axis)
    G = np.stack([mu[:, 0:3], mu[:, 1:4], mu[:, 2:5]], axis=1)  # Hankel (nk, 3, 3)
    ok = (mu[:, 0] >= 2.0) & (mu[:, 2] >= 0.02 * np.maximum(mu[:, 0], 1e-300))
    if ok.any():
        ev = np.abs(np.linalg.eigvalsh(G[ok]))
        ok[ok] &= (ev.min(axis=1) > 0) & (ev.max(axis=1) < 1e8 * ev.min(axis=1))
    beta = np.full((knots.size, 3, 3), np.nan)
    if ok.any():
        beta[ok] = np.linalg.solve(G[ok], rhs[ok])
    return lq_curve(knots, beta, ok, knots[1] - knots[0], h)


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
