"""Compiled inner loops of the centerline refinement (pipeline/centerline.py).

Why: each of its iterations handles ~1500 outline points and ~100 samples per camera, where
NumPy's per-call overhead (tens of small temporaries an iteration) cost more than the
arithmetic (issues 13/15: the chain's speed). Each kernel does the arithmetic of the NumPy
code it replaced, term by term in the same order, so the results agree to rounding
(tests/test_centerline.py compares them with the NumPy references kept there).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from calibration.camera import _project_nb


@njit(cache=True, nogil=True)
def band_sums_nb(cr, uv, tau, half_px, ok, gate, slab, reach):
    """Per sample: counts, sums and sums of squares of the signed offsets (px) of the crack
    points on either side of its band. A crack point belongs to its nearest sample (among
    ``ok``, within ``reach`` px), is measured across that sample's image tangent ``tau``
    (unit), and is kept within ``slab`` px along it and ``gate`` px of the expected edge
    (``half_px``). The base sample (0) takes none: its slab reaches past the body's end face."""
    n_s = uv.shape[0]
    cnt_p = np.zeros(n_s, np.int64)
    cnt_m = np.zeros(n_s, np.int64)
    sum_p = np.zeros(n_s)
    sum_m = np.zeros(n_s)
    sq_p = np.zeros(n_s)
    sq_m = np.zeros(n_s)
    r2 = reach * reach
    # why a grid: each crack point's nearest sample was searched among all samples (~1500
    # points x ~100 samples a camera and iteration); binned in cells of ``reach`` px only the
    # 3 x 3 cells about the point can hold a sample within reach. The cells list their samples
    # in increasing index and a tie keeps the lower one, as the scan of all did.
    n_ok = 0
    x_lo, y_lo = np.inf, np.inf
    for j in range(n_s):
        if ok[j]:
            n_ok += 1
            x_lo, y_lo = min(x_lo, uv[j, 0]), min(y_lo, uv[j, 1])
    if n_ok == 0 or not (reach > 0 and np.isfinite(reach)):
        return cnt_p, cnt_m, sum_p, sum_m, sq_p, sq_m
    nx, ny = 1, 1
    for j in range(n_s):
        if ok[j]:
            nx = max(nx, int((uv[j, 0] - x_lo) / reach) + 1)
            ny = max(ny, int((uv[j, 1] - y_lo) / reach) + 1)
    start = np.zeros(nx * ny + 1, np.int64)
    cell = np.full(n_s, -1, np.int64)
    for j in range(n_s):
        if ok[j]:
            cell[j] = int((uv[j, 1] - y_lo) / reach) * nx + int((uv[j, 0] - x_lo) / reach)
            start[cell[j] + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    # the samples in cell order, with their pixels beside them (no indirection in the search)
    items = np.empty(n_ok, np.int64)
    ux = np.empty(n_ok)
    uy = np.empty(n_ok)
    for j in range(n_s):  # in increasing j within each cell
        if cell[j] >= 0:
            q = fill[cell[j]]
            items[q], ux[q], uy[q] = j, uv[j, 0], uv[j, 1]
            fill[cell[j]] += 1
    for k in range(cr.shape[0]):
        x, y = cr[k, 0], cr[k, 1]
        best, jb = r2, -1
        fx, fy = (x - x_lo) / reach, (y - y_lo) / reach
        if not (fx > -1.0 and fy > -1.0 and fx < nx + 1.0 and fy < ny + 1.0):
            continue
        gx, gy = int(np.floor(fx)), int(np.floor(fy))
        c0, c1 = max(gx - 1, 0), min(gx + 2, nx)
        for cy in range(max(gy - 1, 0), min(gy + 2, ny)):
            # a row's three cells are consecutive in cell order: one run of samples (the
            # nearest, ties to the lower index, does not depend on the order they are seen)
            for q in range(start[cy * nx + c0], start[cy * nx + max(c1, c0)]):
                dx, dy = x - ux[q], y - uy[q]
                d2 = dx * dx + dy * dy
                j = items[q]
                if d2 < best or (d2 == best and jb >= 0 and j < jb):
                    best, jb = d2, j
        if jb <= 0:  # none within reach, or the base
            continue
        dx, dy = x - uv[jb, 0], y - uv[jb, 1]
        along = dx * tau[jb, 0] + dy * tau[jb, 1]
        off = -dx * tau[jb, 1] + dy * tau[jb, 0]
        if abs(along) > slab or abs(abs(off) - half_px[jb]) > gate:
            continue
        if off > 0:
            cnt_p[jb] += 1
            sum_p[jb] += off
            sq_p[jb] += off * off
        else:
            cnt_m[jb] += 1
            sum_m[jb] += off
            sq_m[jb] += off * off
    return cnt_p, cnt_m, sum_p, sum_m, sq_p, sq_m


@njit(cache=True, nogil=True)
def midlines_nb(T_cam, K, dist, shape_hw, cr, P, T, r, gate, h_m):
    """pipeline/centerline.py ``_midlines`` (its NumPy version is kept in
    tests/test_centerline.py): per sample the image normal's back-projection a (n, 3) (px per
    m), the midline offset d (n,) px, its weight w (n,) (0 where this camera does not measure
    it) and the edges' pooled scatter (px; NaN when the camera measures nothing)."""
    n_s = P.shape[0]
    P5 = np.empty((5 * n_s, 3))
    for i in range(n_s):
        for c in range(3):
            P5[i, c] = P[i, c]
            P5[n_s + i, c] = P[i, c] + h_m * T[i, c]
            for j in range(3):
                P5[(2 + j) * n_s + i, c] = P[i, c] + h_m if c == j else P[i, c] + 0.0
    uv_all = _project_nb(P5, T_cam, K, dist)
    a = np.zeros((n_s, 3))
    d = np.zeros(n_s)
    w = np.zeros(n_s)
    H, W = shape_hw[0], shape_hw[1]
    f = 0.5 * (K[0, 0] + K[1, 1])
    uv = np.empty((n_s, 2))
    uv_ok = np.zeros((n_s, 2))
    tau = np.empty((n_s, 2))
    half_px = np.empty(n_s)
    ok = np.empty(n_s, np.bool_)
    n_ok = 0
    for i in range(n_s):
        u, v = uv_all[i, 0], uv_all[i, 1]
        uv[i, 0], uv[i, 1] = u, v
        z = P[i, 0] * T_cam[2, 0] + P[i, 1] * T_cam[2, 1] + P[i, 2] * T_cam[2, 2] + T_cam[2, 3]
        zc = max(z, 1e-9)
        half_px[i] = f * r / zc  # the tube's half-width in the image
        t0 = (uv_all[n_s + i, 0] - u) / h_m  # px per m of arc
        t1 = (uv_all[n_s + i, 1] - v) / h_m
        tl = np.sqrt(t0 * t0 + t1 * t1)
        # a tube seen within ~17 deg of end-on has no band to take a midline across
        ok[i] = (
            np.isfinite(u)
            and np.isfinite(v)
            and tl > 0.3 * f / zc
            and u > 2
            and v > 2
            and u < W - 3
            and v < H - 3
        )
        tl = max(tl, 1e-300)
        tau[i, 0], tau[i, 1] = t0 / tl, t1 / tl
        if ok[i]:
            n_ok += 1
            uv_ok[i, 0], uv_ok[i, 1] = u, v
    if n_ok < 2 or cr.shape[0] == 0:
        return a, d, w, np.nan
    reach = -np.inf
    for i in range(n_s):
        if ok[i]:
            reach = max(reach, half_px[i])
    reach = reach + gate + 2.0
    # the sample's slab across the band
    spacing = np.empty(max(n_s - 1, 0))
    n_fin = 0
    for i in range(n_s - 1):
        du, dv = uv[i + 1, 0] - uv[i, 0], uv[i + 1, 1] - uv[i, 1]
        sp = np.sqrt(du * du + dv * dv)
        if np.isfinite(sp):
            spacing[n_fin] = sp
            n_fin += 1
    if n_s <= 1:
        slab = 1.0
    elif n_fin == 0:
        slab = np.nan
    else:
        slab = 0.75 * np.median(spacing[:n_fin])
    cnt_p, cnt_m, sum_p, sum_m, sq_p, sq_m = band_sums_nb(
        cr, uv_ok, tau, half_px, ok, gate, slab, reach
    )
    mean_p = np.zeros(n_s)
    mean_m = np.zeros(n_s)
    both = np.zeros(n_s, np.bool_)
    dev_sum, dof_sum = 0.0, 0
    for i in range(n_s):
        if not (ok[i] and cnt_p[i] >= 2 and cnt_m[i] >= 2):
            continue
        mean_p[i] = sum_p[i] / cnt_p[i]
        mean_m[i] = sum_m[i] / cnt_m[i]
        width = mean_p[i] - mean_m[i]
        # a crossing or touching branch widens the band: that sample is not a midline
        if abs(width - 2 * half_px[i]) <= max(2.0, 0.15 * 2 * half_px[i]):
            both[i] = True
            d[i] = 0.5 * (mean_p[i] + mean_m[i])
            # the outline's scatter about each side's mean, pooled
            dev_sum += (sq_p[i] - cnt_p[i] * mean_p[i] ** 2) + (sq_m[i] - cnt_m[i] * mean_m[i] ** 2)
            dof_sum += (cnt_p[i] - 1) + (cnt_m[i] - 1)
    edge_px = np.sqrt(dev_sum / dof_sum) if dof_sum > 0 else 0.3
    for i in range(n_s):
        if not both[i]:
            continue
        # the midline's variance from the two sides' means; floor: ~0.1 px of model error
        var = edge_px**2 / 4 * (1 / max(cnt_p[i], 1) + 1 / max(cnt_m[i], 1))
        w[i] = 1.0 / (var + 0.01)
        # d(offset)/d(point): the image normal (-tau1, tau0) through the projection's
        # Jacobian (forward differences of h_m)
        n0, n1 = -tau[i, 1], tau[i, 0]
        for j in range(3):
            J0 = (uv_all[(2 + j) * n_s + i, 0] - uv[i, 0]) / h_m
            J1 = (uv_all[(2 + j) * n_s + i, 1] - uv[i, 1]) / h_m
            a[i, j] = n0 * J0 + n1 * J1
    return a, d, w, edge_px


@njit(cache=True, nogil=True)
def banded_normal_nb(A, Q, has_q, lam, diag_add, bandwidth):
    """The centerline refinement's normal matrix (3 n, 3 n) (pipeline/centerline.py) in
    scipy's upper banded form (``ab[bandwidth + i - j, j] = M[i, j]``), built from its parts in
    the order the dense matrix was: the samples' 3 x 3 blocks ``A`` (n, 3, 3), the joint's
    penalty ``Q`` (3, 3) on the last difference (``has_q``), ``lam`` times the second
    differences' D2^T D2 on each coordinate, and ``diag_add`` on the diagonal. Why: the dense
    matrix (~300 x 300) cost more to fill and to read back as bands than the solve."""
    n = A.shape[0]
    N = 3 * n
    ab = np.zeros((bandwidth + 1, N))
    for i in range(n):
        for a in range(3):
            for b in range(a, 3):
                ab[bandwidth + a - b, 3 * i + b] = A[i, a, b]
    if has_q:
        i1, i2 = 3 * n - 3, 3 * n - 6
        for a in range(3):
            for b in range(a, 3):
                ab[bandwidth + a - b, i1 + b] += Q[a, b]
        for a in range(3):
            for b in range(a, 3):
                ab[bandwidth + a - b, i2 + b] += Q[a, b]
        for a in range(3):  # M[i2, i1] -= Q (M[i1, i2], below the diagonal, is its mirror)
            for b in range(3):
                ab[bandwidth + (i2 + a) - (i1 + b), i1 + b] -= Q[a, b]
    # D2^T D2 (integers, exact in any order): entry (p, p + k), k = 0, 1, 2
    band = np.zeros((n, 3))
    coef = (1.0, -2.0, 1.0)
    for k in range(3):
        for m in range(3):
            if m < k:
                continue
            for i in range(n - 2):
                band[i + k, m - k] += coef[k] * coef[m]
    # ... and its symmetric half (k > m gives the same entries of the lower triangle)
    for p in range(n):
        for k in range(3):
            q = p + k
            if q >= n:
                continue
            v = band[p, k]
            if v == 0.0:
                continue
            for c in range(3):
                ab[bandwidth + (3 * p + c) - (3 * q + c), 3 * q + c] += lam * v
    for j in range(N):
        ab[bandwidth, j] += diag_add
    return ab


@njit(cache=True, nogil=True)
def unit_tangents_nb(P):
    """``np.gradient(P, axis=0)`` (central differences inside, one-sided at the ends) of
    points (n >= 2, 3), normalised (norms floored at 1e-300)."""
    n = P.shape[0]
    T = np.empty((n, 3))
    for i in range(n):
        for a in range(3):
            if i == 0:
                T[i, a] = (P[1, a] - P[0, a]) / 1.0
            elif i == n - 1:
                T[i, a] = (P[n - 1, a] - P[n - 2, a]) / 1.0
            else:
                T[i, a] = (P[i + 1, a] - P[i - 1, a]) / 2.0
        ln = max(np.sqrt(T[i, 0] * T[i, 0] + T[i, 1] * T[i, 1] + T[i, 2] * T[i, 2]), 1e-300)
        for a in range(3):
            T[i, a] = T[i, a] / ln
    return T


@njit(cache=True, nogil=True)
def distance_to_polyline_nb(X, C):
    """Distance (m) of points X (N, 3) to the polyline C (M, 3): to the nearest point of its
    nearest segment."""
    out = np.empty(X.shape[0])
    for i in range(X.shape[0]):
        best = np.inf
        for m in range(C.shape[0] - 1):
            w0, w1, w2 = X[i, 0] - C[m, 0], X[i, 1] - C[m, 1], X[i, 2] - C[m, 2]
            a0, a1, a2 = C[m + 1, 0] - C[m, 0], C[m + 1, 1] - C[m, 1], C[m + 1, 2] - C[m, 2]
            t = (w0 * a0 + w1 * a1 + w2 * a2) / max(a0 * a0 + a1 * a1 + a2 * a2, 1e-300)
            t = min(max(t, 0.0), 1.0)
            d0, d1, d2 = w0 - t * a0, w1 - t * a1, w2 - t * a2
            best = min(best, d0 * d0 + d1 * d1 + d2 * d2)
        out[i] = np.sqrt(best)
    return out


@njit(cache=True, nogil=True)
def end_face_nb(cr, Pk, inward, T_cam, K, dist, center_world, r, h):
    """One camera's estimate of how far (m, outward) the body's end face lies beyond the end
    sample ``Pk`` (pipeline/centerline.py ``_end_moved``) and its weight; (nan, 0) where the
    camera does not show the end face (behind it, seen nearly end-on, < 3 outline points)."""
    P2 = np.empty((2, 3))
    for a in range(3):
        P2[0, a] = Pk[a]
        P2[1, a] = Pk[a] - h * inward[a]
    uv = _project_nb(P2, T_cam, K, dist)
    if not (np.isfinite(uv[0, 0]) and np.isfinite(uv[0, 1])):
        return np.nan, 0.0
    if not (np.isfinite(uv[1, 0]) and np.isfinite(uv[1, 1])):
        return np.nan, 0.0
    ox, oy = (uv[1, 0] - uv[0, 0]) / h, (uv[1, 1] - uv[0, 1]) / h  # px per m outward
    rate = np.sqrt(ox * ox + oy * oy)
    f = 0.5 * (K[0, 0] + K[1, 1])
    z = Pk[0] * T_cam[2, 0] + Pk[1] * T_cam[2, 1] + Pk[2] * T_cam[2, 2] + T_cam[2, 3]
    w = f * r / z
    if rate < 0.3 * f / z:  # seen nearly end-on: no end face to measure along the body
        return np.nan, 0.0
    tx, ty = ox / rate, oy / rate
    # the end face's outline: near the axis, within ~1.5 mm of the start's end
    lim_across, lim_along = 0.6 * w, 1.5e-3 * rate + w
    s, n = 0.0, 0
    for i in range(cr.shape[0]):
        rx, ry = cr[i, 0] - uv[0, 0], cr[i, 1] - uv[0, 1]
        along = rx * tx + ry * ty  # px, outward
        across = rx * -ty + ry * tx
        if abs(across) < lim_across and abs(along) < lim_along:
            s += along
            n += 1
    if n < 3:
        return np.nan, 0.0
    ray = Pk - center_world
    ray = ray / np.sqrt(ray[0] * ray[0] + ray[1] * ray[1] + ray[2] * ray[2])
    b = w * abs(inward[0] * ray[0] + inward[1] * ray[1] + inward[2] * ray[2])
    return (s / n - 0.93 * b) / rate, rate * n**0.5


@njit(cache=True, nogil=True)
def _top_eigenvalue_sym3(a):
    """The largest eigenvalue of a symmetric 3 x 3 matrix (its upper triangle), in closed
    form (the trigonometric solution of the characteristic cubic); 0 for the zero matrix."""
    a00, a11, a22 = a[0, 0], a[1, 1], a[2, 2]
    a01, a02, a12 = a[0, 1], a[0, 2], a[1, 2]
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    q = (a00 + a11 + a22) / 3.0
    if p1 == 0.0:  # diagonal
        return max(a00, max(a11, a22))
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1) / 6.0)
    det = (
        b00 * (b11 * b22 - a12 * a12)
        - a01 * (a01 * b22 - a12 * a02)
        + a02 * (a01 * a12 - b11 * a02)
    )
    r = min(max(det / (2.0 * p * p * p), -1.0), 1.0)
    return q + 2.0 * p * np.cos(np.arccos(r) / 3.0)


@njit(cache=True, nogil=True)
def centerline_system_nb(P, T, A, b, i_chord, has_magnet, m_prox, u_m, ratio4, bandwidth):
    """The rest of a centerline iteration's normal equations (pipeline/centerline.py
    ``refine_centerline``), from the cameras' blocks ``A`` (n, 3, 3) and right-hand side ``b``
    (n, 3) (both changed in place): the scale wt (median of the blocks' largest eigenvalues),
    the weak hold along the tangents ``T``, the base's chord to sample ``i_chord``, the joint
    to the magnet's proximal cap ``m_prox`` along its axis ``u_m``, and the second
    differences' penalty lam = wt ``ratio4`` on the shape. Returns (ab in scipy's upper banded
    form, b, wt). Why compiled: ~40 small NumPy calls an iteration."""
    n = P.shape[0]
    top = np.empty(n)
    which = np.empty(n, np.int64)
    n_pos = 0
    for i in range(n):
        ev = _top_eigenvalue_sym3(A[i])
        if ev > 0:
            top[n_pos], which[n_pos] = ev, i
            n_pos += 1
    if n_pos > 0:
        # why: LAPACK's eigvalsh for every block was a third of this kernel (~1 us each, a
        # hundred blocks, three iterations). The closed form (within ~2e-15 of it) orders the
        # blocks; the median and its two neighbours on each side get LAPACK's value, so the
        # median is LAPACK's as before (the others are ranks away from it)
        order = np.argsort(top[:n_pos])
        for q in range(max((n_pos - 1) // 2 - 2, 0), min(n_pos // 2 + 3, n_pos)):
            j = order[q]
            top[j] = np.linalg.eigvalsh(A[which[j]].copy())[2]
    wt = np.median(top[:n_pos]) if n_pos > 0 else 1.0
    # hold the tangential component (the band does not observe it), weakly
    c = 1e-3 * wt
    for i in range(n):
        for j in range(3):
            for k in range(3):
                A[i, j, k] += (c * T[i, j]) * T[i, k]
    # the base stays where it is along the body (a 3 mm chord)
    t0 = P[i_chord] - P[0]
    t0 = t0 / np.sqrt(t0[0] * t0[0] + t0[1] * t0[1] + t0[2] * t0[2])
    c = 1e2 * wt
    for j in range(3):
        for k in range(3):
            A[0, j, k] += c * (t0[j] * t0[k])
    Q = np.zeros((3, 3))
    if has_magnet:  # the body ends at the magnet's proximal cap centre, along its axis
        for j in range(3):
            A[n - 1, j, j] += c * 1.0
            b[n - 1, j] += c * (m_prox[j] - P[n - 1, j])
        for j in range(3):
            for k in range(3):
                Q[j, k] = c * ((1.0 if j == k else 0.0) - u_m[j] * u_m[k])
        e = P[n - 1] - P[n - 2]
        for j in range(3):
            qe = Q[j, 0] * e[0] + Q[j, 1] * e[1] + Q[j, 2] * e[2]
            b[n - 1, j] -= qe
            b[n - 2, j] += qe
    lam = wt * ratio4
    ab = banded_normal_nb(A, Q, has_magnet, lam, 1e-9 * wt, bandwidth)
    # the penalty is on the shape's second differences: b -= lam D2^T (D2 P)
    dd = np.empty((max(n - 2, 0), 3))
    for i in range(n - 2):
        for j in range(3):
            dd[i, j] = P[i, j] - 2.0 * P[i + 1, j] + P[i + 2, j]
    g = np.zeros((n, 3))  # D2^T dd, its three terms added in NumPy's order
    for i in range(n - 2):
        for j in range(3):
            g[i, j] += dd[i, j]
    for i in range(n - 2):
        for j in range(3):
            g[i + 1, j] -= 2.0 * dd[i, j]
    for i in range(n - 2):
        for j in range(3):
            g[i + 2, j] += dd[i, j]
    for i in range(n):
        for j in range(3):
            b[i, j] -= lam * g[i, j]
    return ab, b, wt


@njit(cache=True, nogil=True)
def accumulate_camera_nb(A, b, a, d, w):
    """One camera's midlines into the centerline's normal equations (in place): the blocks
    ``A[i] += w_i a_i a_i^T`` (n, 3, 3) and ``b[i] += w_i d_i a_i`` (the axis' image is d px
    along the normal: a . dx = d). Returns (the share of samples measured, their RMS offset
    in px; NaN when none)."""
    n = a.shape[0]
    used, s = 0, 0.0
    for i in range(n):
        for j in range(3):
            wa = w[i] * a[i, j]
            for k in range(3):
                A[i, j, k] += wa * a[i, k]
            b[i, j] += (w[i] * d[i]) * a[i, j]
        if w[i] > 0:
            used += 1
            s += d[i] * d[i]
    return used / n, (np.sqrt(s / used) if used else np.nan)


@njit(cache=True, nogil=True)
def off_box_nb(cr, box, b0x, b0y):
    """The points (N, 2) px whose pixel (floor) is not set in ``box`` (h, w) uint8 placed
    with its corner at pixel (b0x, b0y), in their order."""
    h, w = box.shape
    keep = np.ones(cr.shape[0], np.bool_)
    n = 0
    for i in range(cr.shape[0]):
        ix = np.int64(np.floor(cr[i, 0] - b0x))
        iy = np.int64(np.floor(cr[i, 1] - b0y))
        if ix >= 0 and iy >= 0 and ix < w and iy < h and box[iy, ix] > 0:
            keep[i] = False
        else:
            n += 1
    out = np.empty((n, 2))
    q = 0
    for i in range(cr.shape[0]):
        if keep[i]:
            out[q, 0], out[q, 1] = cr[i, 0], cr[i, 1]
            q += 1
    return out


@njit(cache=True, nogil=True)
def arc_nb(C):
    """Arc length (n,) m at each point of a polyline (n, 3), 0 at the first."""
    n = C.shape[0]
    s = np.zeros(n)
    for i in range(1, n):
        dx, dy, dz = C[i, 0] - C[i - 1, 0], C[i, 1] - C[i - 1, 1], C[i, 2] - C[i - 1, 2]
        s[i] = s[i - 1] + np.sqrt(dx * dx + dy * dy + dz * dz)
    return s


@njit(cache=True, nogil=True)
def outline_roi_nb(P, T_cam, K, dist, reach, H, W):
    """pipeline/centerline.py ``_outline``'s ROI: the samples P (n, 3) projected, the box of
    their finite pixels grown by ``reach`` px (floor / ceil) and clipped to the W x H image:
    (finite samples, x0, y0, x1, y1)."""
    uv = _project_nb(P, T_cam, K, dist)
    n_fin = 0
    u_lo, v_lo, u_hi, v_hi = np.inf, np.inf, -np.inf, -np.inf
    for i in range(uv.shape[0]):
        u, v = uv[i, 0], uv[i, 1]
        if np.isfinite(u) and np.isfinite(v):
            n_fin += 1
            u_lo, v_lo = min(u_lo, u), min(v_lo, v)
            u_hi, v_hi = max(u_hi, u), max(v_hi, v)
    if n_fin == 0:
        return 0, 0, 0, 0, 0
    x0 = max(int(np.floor(u_lo - reach)), 0)
    y0 = max(int(np.floor(v_lo - reach)), 0)
    x1 = min(int(np.ceil(u_hi + reach)), W)
    y1 = min(int(np.ceil(v_hi + reach)), H)
    return n_fin, x0, y0, x1, y1


@njit(cache=True, nogil=True)
def rim_pixels_f32_nb(rim_world, T_cam, K, dist):
    """The magnet's rim samples (m, 3) projected and rounded to float32 (for
    ``cv2.convexHull``), and whether all are finite (in front of the camera)."""
    uv = _project_nb(rim_world, T_cam, K, dist)
    out = np.empty(uv.shape, np.float32)
    ok = True
    for i in range(uv.shape[0]):
        for a in range(2):
            ok = ok and np.isfinite(uv[i, a])
            out[i, a] = np.float32(uv[i, a])
    return out, ok


@njit(cache=True, nogil=True)
def hull_box_nb(hull, margin):
    """The box corner b0 and size (w, h) px about a float32 polygon (k, 2) with ``margin``
    px (floor of its minimum - margin, ceil of its maximum + margin + 1) and its vertices in
    the box's frame at 1/16 px (rounded half to even, int32 (k, 2)): pipeline/centerline.py
    ``_outline``'s arithmetic of NumPy's, float32 corners to float64 pixels."""
    lo0, lo1 = hull[0, 0], hull[0, 1]
    hi0, hi1 = hull[0, 0], hull[0, 1]
    for i in range(hull.shape[0]):
        lo0, lo1 = min(lo0, hull[i, 0]), min(lo1, hull[i, 1])
        hi0, hi1 = max(hi0, hull[i, 0]), max(hi1, hull[i, 1])
    b00 = int(np.floor(lo0)) - margin
    b01 = int(np.floor(lo1)) - margin
    b10 = int(np.ceil(hi0)) + margin + 1
    b11 = int(np.ceil(hi1)) + margin + 1
    pts = np.empty((hull.shape[0], 2), np.int32)
    for i in range(hull.shape[0]):
        pts[i, 0] = np.int32(np.rint((np.float64(hull[i, 0]) - b00) * 16))
        pts[i, 1] = np.int32(np.rint((np.float64(hull[i, 1]) - b01) * 16))
    return b00, b01, b10 - b00, b11 - b01, pts


@njit(cache=True, nogil=True)
def cameras_system_nb(Ts, Ks, dists, shapes, cr_all, cr_off, P, T, r, gate, h_m):
    """One centerline iteration's camera part (pipeline/centerline.py ``refine_centerline``)
    for cameras c = 0..C-1 (poses ``Ts`` (C, 4, 4), intrinsics ``Ks``, distortions
    ``dists``, image shapes (C, 2) as (H, W), outline points ``cr_all[cr_off[c]:cr_off[c +
    1]]``): each camera's midlines (:func:`midlines_nb`) into the normal equations' blocks A
    (n, 3, 3) and right-hand side b (n, 3) (:func:`accumulate_camera_nb`), in camera order.
    Returns (A, b, per camera: share of samples measured, RMS offset px, edge scatter px).
    Why one call: two wrapped calls a camera and iteration, each with its conversions."""
    n = P.shape[0]
    C = Ts.shape[0]
    A = np.zeros((n, 3, 3))
    b = np.zeros((n, 3))
    share = np.empty(C)
    rms = np.empty(C)
    edge = np.empty(C)
    for c in range(C):
        a, d, w, edge_px = midlines_nb(
            Ts[c], Ks[c], dists[c], shapes[c], cr_all[cr_off[c] : cr_off[c + 1]], P, T, r, gate,
            h_m,
        )  # fmt: skip
        share[c], rms[c] = accumulate_camera_nb(A, b, a, d, w)
        edge[c] = edge_px
    return A, b, share, rms, edge
