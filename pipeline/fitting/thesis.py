"""The thesis' fitter as published (appendices .2.8, .2.4, .2.1), kept for comparison."""

from __future__ import annotations

import numpy as np

from pipeline.fitting.geometry import check_T
from pipeline.fitting.linkfit import linkfit_from_joints
from pipeline.types import LinkFit


def fit_links_thesis(
    points_world: np.ndarray, n_links: int, length_m: float, T_world_base: np.ndarray | None = None
) -> LinkFit:
    """The published algorithm (appendices .2.8, .2.4, .2.1), in metres, for comparison.

    First origin: mean of the points within 1 mm of the lowest insertion coordinate. Then
    ``n_links`` times: the unused points closer than L/n to the joint, the distance-weighted
    line through the joint m = sum(t (p - Q)) / sum(t^2), the next joint L/n along it.
    """
    T = check_T(T_world_base)
    P = np.asarray(points_world, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or P.shape[0] < 3:
        raise ValueError(f"points_world must have shape (N >= 3, 3), got {P.shape}")
    zb = T[:3, 2]
    axial = (P - T[:3, 3]) @ zb
    Q = P[axial < axial.min() + 1e-3].mean(axis=0)
    seg = length_m / n_links
    joints = [Q]
    alive = np.ones(P.shape[0], dtype=bool)
    for _ in range(n_links):
        t = np.linalg.norm(P - Q, axis=1)
        sel = alive & (t < seg)
        if not sel.any():
            break
        m = (t[sel, None] * (P[sel] - Q)).sum(axis=0) / np.sum(t[sel] ** 2)
        Q = Q + seg * m / np.linalg.norm(m)
        alive &= ~sel
        joints.append(Q)
    if len(joints) < 2:
        raise ValueError("thesis fit: no points within one link length of the first origin")
    return linkfit_from_joints(np.array(joints), T)
