"""NumPy reference of the compiled march (:func:`pipeline.fitting.kernels.march_nb`, run by
:func:`pipeline.fitting.march.coarse_march`); tests only."""

from __future__ import annotations

import bisect

import numpy as np
from scipy.spatial import cKDTree


def _line_fit(X: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Centroid, principal direction (total least squares) and elongation of points (k, 3).

    The principal axis of the 3x3 scatter matrix is the first right singular vector of the
    centred points (the SVD line); eigh of 3x3 costs a fraction of an SVD of (k, 3).
    """
    c = X.mean(axis=0)
    Y = X - c
    w, V = np.linalg.eigh(Y.T @ Y)  # ascending eigenvalues = squared singular values
    return c, V[:, 2], float(np.sqrt(max(w[2], 0.0) / max(w[1], 1e-300)))


def _median(x: np.ndarray) -> float:
    """np.median of a 1-D array by one partition (a fraction of np.median's overhead)."""
    k = x.size
    if k % 2:
        return float(np.partition(x, k // 2)[k // 2])
    a = np.partition(x, [k // 2 - 1, k // 2])
    return float(0.5 * (a[k // 2 - 1] + a[k // 2]))


def _median_sorted(xs: list[int]) -> float:
    k = len(xs)
    return float(xs[k // 2]) if k % 2 else 0.5 * (xs[k // 2 - 1] + xs[k // 2])


def _perp_dist(r: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Distances of offsets r (k, 3) from the line through 0 along unit v."""
    a = r @ v
    return np.sqrt(np.maximum(np.einsum("ij,ij->i", r, r) - a * a, 0.0))


def _direction(X: np.ndarray, Q: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Line of the points selected around joint Q, oriented along the previous direction u.

    Inside a section wider than the step (the magnet) the selection is a squat half-ball
    whose principal axis lies across the body; then the direction from the joint to the
    centroid (the thesis' choice) is used instead.
    """
    c, v, elong = _line_fit(X)
    if v @ u < 0:
        v = -v
    if elong < 1.5 or v @ u < 0.7:
        w = c - Q
        nw = np.linalg.norm(w)
        v = w / nw if nw > 0 else u
    return c, v


def march_reference(
    P: np.ndarray,
    start: np.ndarray,
    u: np.ndarray,
    step: float,
    min_pts: int,
    trim: float,
    max_len: float = np.inf,
    tube_r_m: float = 0.0,
):
    """The thesis' iterative line fitting (.2.4 + .2.1) with an SVD line and trimming.

    The steps of the compiled march (:func:`~pipeline.fitting.kernels.march_nb`).
    """
    used = np.zeros(P.shape[0], dtype=bool)
    chain = [start]
    Q = start
    counts: list[int] = []  # kept sorted: its median in plain Python (a step costs ~0.1 ms)
    tree = cKDTree(P)
    ball_next = None  # the next joint's step ball, cut from the wider ball queried around it
    for _ in range(10_000):
        if ball_next is None:
            ball = np.asarray(tree.query_ball_point(Q, step, return_sorted=False), dtype=np.int64)
        else:
            ball = ball_next
        sel = ball[~used[ball]]
        # the end: too few points, or a sparse scatter far below the body's count per step
        if sel.size < min_pts or (len(counts) >= 2 and sel.size < 0.2 * _median_sorted(counts)):
            break
        bisect.insort(counts, sel.size)
        Ps = P[sel]
        c, v = _direction(Ps, Q, u)
        dist = _perp_dist(Ps - c, v)
        ok = dist <= max(trim * _median(dist), 1e-9)
        fitted = None  # the subset the current (c, v) was fitted to; None = all of Ps
        if ok.sum() >= min_pts and not ok.all():
            c, v = _direction(Ps[ok], Q, u)
            fitted = ok
        if tube_r_m > 0:  # known body radius: ghost volume beside the body does not steer
            rq = Ps - Q
            for _ in range(2):
                ok = _perp_dist(rq, v) <= tube_r_m
                if ok.sum() < min_pts:
                    break
                # the same subset gives the same line: no refit (exact shortcut)
                if ok.all() if fitted is None else np.array_equal(ok, fitted):
                    break
                c, v = _direction(Ps[ok], Q, u)
                fitted = ok
        used[sel] = True
        ahead = (c - Q) @ u
        if ahead <= 0.15 * step:  # only rim points left behind the joint: the end
            break
        Qn = c + ((Q + step * v - c) @ v) * v
        # a section wider than the step (the magnet) leaves a rim outside the sphere: points
        # behind the new joint's plane and near the line are used as well, so that no later
        # step fits a line to a lopsided rim
        near = np.asarray(tree.query_ball_point(Qn, 3 * step, return_sorted=False), dtype=np.int64)
        r = P[near] - Qn
        ball_next = near[np.einsum("ij,ij->i", r, r) <= step * step]
        behind = (r @ v < 0) & (_perp_dist(r, v) < 2 * step)
        used[near[behind]] = True
        chain.append(Qn)
        Q, u = Qn, v
        if (len(chain) - 1) * step > max_len:  # longer than the catheter: phantom beyond the tip
            break
    return np.array(chain)
