"""Geometry the fitter and its users share: the default base pose, circles through points
(thesis appendix .2.2) and the tip parameters x, d, alpha of the thesis' Fig. 2.10."""

from __future__ import annotations

import numpy as np

from pipeline.fitting.kernels import circle_gauss_newton_nb, circle_radius_nb

#: DESIGN.md: base +z (insertion) is world +x, base y is world y, base x is world -z.
T_WORLD_BASE_DEFAULT = np.array(
    [[0.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


def check_T(T_world_base: np.ndarray | None) -> np.ndarray:
    """The base pose as float64 (None: :data:`T_WORLD_BASE_DEFAULT`); ValueError unless a
    finite 4x4 transform."""
    T = T_WORLD_BASE_DEFAULT if T_world_base is None else np.asarray(T_world_base, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_world_base must be a finite 4x4 transform, got shape {T.shape}")
    return T


def circle_through(p1: np.ndarray, p2: np.ndarray, p3: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and radius of the circle through three 3-D points (thesis appendix .2.2)."""
    t, u, v = p2 - p1, p3 - p1, p3 - p2
    w = np.cross(t, u)
    t2, u2, w2 = t @ t, u @ u, w @ w
    if w2 <= 1e-30:
        return np.full(3, np.nan), float("inf")
    c = p1 + (t2 * (u @ v) * u - u2 * (t @ v) * t) / (2.0 * w2)
    return c, 0.5 * float(np.sqrt(t2 * u2 * (v @ v) / w2))


def menger_curvature(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Curvature 1/R (1/m) of the circles through point triples (..., 3): 4 * area / product of sides.

    The same circle as :func:`circle_through`, but collinear points give 0 instead of 1/inf.
    """
    ab, bc, ca = b - a, c - b, a - c
    area2 = np.linalg.norm(np.cross(ab, -ca), axis=-1)  # twice the triangle area
    den = np.linalg.norm(ab, axis=-1) * np.linalg.norm(bc, axis=-1) * np.linalg.norm(ca, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(den > 0, 2.0 * area2 / den, np.nan)
    return k


def fit_circle(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Least-squares circle through 3-D points: (centre, plane normal, radius, rms residual).

    Plane by SVD, then the algebraic (Kasa) fit in the plane refined by Gauss-Newton on the
    geometric distances. Collinear points give an infinite radius.
    """
    P = np.asarray(points, dtype=np.float64)
    if P.shape[0] < 3:
        raise ValueError(f"a circle needs at least 3 points, got {P.shape[0]}")
    m = P.mean(axis=0)
    _, sv, Vt = np.linalg.svd(P - m, full_matrices=False)
    e1, e2, n = Vt[0], Vt[1], Vt[2]
    if sv[1] <= 1e-12 * max(sv[0], 1e-300):
        return np.full(3, np.nan), n, float("inf"), 0.0
    Q = P - m
    x, y = Q @ e1, Q @ e2
    # algebraic fit: normal equations of [x y 1] sol = x^2 + y^2 (3x3, summed directly)
    z = x * x + y * y
    sxx, sxy, syy, sx, sy, nn = x @ x, x @ y, y @ y, x.sum(), y.sum(), float(x.size)
    A = np.array([[sxx, sxy, sx], [sxy, syy, sy], [sx, sy, nn]])
    try:
        sol = np.linalg.solve(A, np.array([x @ z, y @ z, z.sum()]))
    except np.linalg.LinAlgError:
        sol, *_ = np.linalg.lstsq(np.column_stack([x, y, np.ones_like(x)]), z, rcond=None)
    cx, cy = sol[0] / 2, sol[1] / 2
    r = np.sqrt(max(sol[2] + cx * cx + cy * cy, 0.0))
    cx, cy, r = circle_gauss_newton_nb(
        np.ascontiguousarray(x), np.ascontiguousarray(y), float(cx), float(cy), float(r)
    )
    rms = float(np.sqrt(np.mean((np.hypot(x - cx, y - cy) - r) ** 2)))
    return m + cx * e1 + cy * e2, n, float(abs(r)), rms


def circle_radius(points: np.ndarray) -> float:
    """The radius of :func:`fit_circle`, compiled (``kernels.circle_radius_nb``:
    the same plane by SVD, algebraic fit and Gauss-Newton, ~10 us against ~0.1 ms of NumPy
    calls): equal to rounding, for the fitter's curvatures, which need only the radius."""
    P = np.ascontiguousarray(points, dtype=np.float64)
    if P.shape[0] < 3:
        raise ValueError(f"a circle needs at least 3 points, got {P.shape[0]}")
    r = float(circle_radius_nb(P))
    return fit_circle(P)[2] if r < 0 else r


def tip_parameters(tip_world: np.ndarray, base_world: np.ndarray, T_world_base: np.ndarray):
    """The thesis' x, d (m) and alpha (rad) of Fig. 2.10.

    x: distance of the tip along the insertion axis from the base origin (to P, the tip's
    projection on that axis); d: distance of the tip from P; alpha: angle of the line P->tip
    in the plane across the insertion axis, measured from base +y (world +y) towards world +z
    (a right-handed rotation about the insertion axis), in [0, 2 pi).
    """
    R = T_world_base[:3, :3]
    zb, yb = R[:, 2], R[:, 1]
    v = np.asarray(tip_world, dtype=np.float64) - np.asarray(base_world, dtype=np.float64)
    x = float(v @ zb)
    w = v - x * zb
    d = float(np.linalg.norm(w))
    alpha = float(np.mod(np.arctan2(w @ np.cross(zb, yb), w @ yb), 2 * np.pi))
    return x, d, alpha
