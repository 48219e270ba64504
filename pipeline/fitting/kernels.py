"""The fitter's compiled kernels (numba) of the base origin, the march, the circles, the chain's
spline and the curvature breaks,
each beside nothing but the kernels it calls; the centerline's (projection, local fit,
trimming, ends) are in :mod:`pipeline.fitting.kernels_centerline`, the magnet's in
:mod:`pipeline.fitting.kernels_magnet`.

Kernels that call each other live in one file (numba's cache alone would miss a callee's change
in another; ``pipeline/_numba_cache.py`` now keys the cache by every kernel file's content),
and the rest of the package calls them only from Python. The NumPy
versions they are tested against are in ``*_reference.py`` beside the modules that use them.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# the centerline kernels by their former place (callers in Python only: no compiled callee)
from pipeline.fitting.kernels_centerline import (  # noqa: F401
    end_offsets_nb,
    group_upper_median_nb,
    knot_distances_nb,
    lq_curve_nb,
    lq_windows_nb,
    nearest_sample_nb,
    project_nb,
    ramp_end_nb,
)

# --------------------------------------------------------------------------- the march
# The march is ~25 short steps; in NumPy each costs ~0.2 ms of per-call overhead on a few
# hundred points. Compiled, the step balls are brute-force distance passes over the cloud
# (a few thousand points: cheaper than a KD-tree query from Python) and the 3x3 line fits are
# the same eigh of the scatter matrix as the reference's line fit
# (:mod:`pipeline.fitting.march_reference`).


@njit(cache=True, nogil=True)
def _nb_direction(P, idx, Q, u):
    k = idx.size
    c = np.zeros(3)
    for i in range(k):
        for a in range(3):
            c[a] += P[idx[i], a]
    c /= k
    S = np.zeros((3, 3))
    for i in range(k):
        for a in range(3):
            ya = P[idx[i], a] - c[a]
            for b in range(3):
                S[a, b] += ya * (P[idx[i], b] - c[b])
    w, V = np.linalg.eigh(S)
    v = V[:, 2].copy()
    elong = np.sqrt(max(w[2], 0.0) / max(w[1], 1e-300))
    if v @ u < 0:
        v = -v
    if elong < 1.5 or v @ u < 0.7:
        wv = c - Q
        nw = np.sqrt(wv @ wv)
        v = wv / nw if nw > 0 else u.copy()
    return c, v


@njit(cache=True, nogil=True)
def _nb_perp(P, idx, c, v):
    out = np.empty(idx.size)
    for i in range(idx.size):
        r0, r1, r2 = P[idx[i], 0] - c[0], P[idx[i], 1] - c[1], P[idx[i], 2] - c[2]
        a = r0 * v[0] + r1 * v[1] + r2 * v[2]
        out[i] = np.sqrt(max(r0 * r0 + r1 * r1 + r2 * r2 - a * a, 0.0))
    return out


@njit(cache=True, nogil=True)
def march_nb(P, start, u0, step, min_pts, trim, max_len, tube_r_m):
    n = P.shape[0]
    used = np.zeros(n, dtype=np.bool_)
    chain = [start.copy()]
    Q = start.copy()
    u = u0.copy()
    counts = []
    step2 = step * step
    for _ in range(10_000):
        m = 0
        sel = np.empty(n, dtype=np.int64)
        q0, q1, q2 = Q[0], Q[1], Q[2]
        for i in range(n):  # scalar arithmetic: no temporary arrays per point
            if not used[i]:
                r0, r1, r2 = P[i, 0] - q0, P[i, 1] - q1, P[i, 2] - q2
                if r0 * r0 + r1 * r1 + r2 * r2 <= step2:
                    sel[m] = i
                    m += 1
        sel = sel[:m]
        if m < min_pts:
            break
        if len(counts) >= 2 and m < 0.2 * np.median(np.array(counts, dtype=np.float64)):
            break
        counts.append(m)
        c, v = _nb_direction(P, sel, Q, u)
        dist = _nb_perp(P, sel, c, v)
        ok = dist <= max(trim * np.median(dist), 1e-9)
        fitted = np.ones(m, dtype=np.bool_)
        nok = ok.sum()
        if nok >= min_pts and nok < m:
            c, v = _nb_direction(P, sel[ok], Q, u)
            fitted = ok
        if tube_r_m > 0:  # known body radius: ghost volume beside the body does not steer
            for _ in range(2):
                ok = _nb_perp(P, sel, Q, v) <= tube_r_m
                if ok.sum() < min_pts:
                    break
                if np.all(ok == fitted):  # the same subset gives the same line
                    break
                c, v = _nb_direction(P, sel[ok], Q, u)
                fitted = ok
        used[sel] = True
        if (c - Q) @ u <= 0.15 * step:  # only rim points left behind the joint: the end
            break
        Qn = c + ((Q + step * v - c) @ v) * v
        # a section wider than the step (the magnet) leaves a rim outside the sphere: points
        # behind the new joint's plane and near the line are used as well
        lim3 = 9.0 * step2
        lim2 = 4.0 * step2
        q0, q1, q2 = Qn[0], Qn[1], Qn[2]
        v0, v1, v2 = v[0], v[1], v[2]
        for i in range(n):
            r0, r1, r2 = P[i, 0] - q0, P[i, 1] - q1, P[i, 2] - q2
            rr = r0 * r0 + r1 * r1 + r2 * r2
            if rr <= lim3:
                a = r0 * v0 + r1 * v1 + r2 * v2
                if a < 0 and rr - a * a < lim2:
                    used[i] = True
        chain.append(Qn)
        Q, u = Qn, v
        if (len(chain) - 1) * step > max_len:  # longer than the catheter: phantom beyond the tip
            break
    out = np.empty((len(chain), 3))
    for i in range(len(chain)):
        out[i] = chain[i]
    return out


@njit(cache=True, nogil=True)
def circle_gauss_newton_nb(x, y, cx, cy, r):
    """Geometric circle fit in the plane from a start (cx, cy, r): Gauss-Newton on the normal
    equations of the residuals rho_i - r, Jacobian rows -(ux_i, uy_i, 1) (compiled: a fit
    costs ~7 small iterations, each a few NumPy calls otherwise)."""
    for _ in range(10):
        G = np.zeros((3, 3))
        g = np.zeros(3)
        for i in range(x.size):
            ux, uy = x[i] - cx, y[i] - cy
            rho = np.sqrt(ux * ux + uy * uy)
            if rho <= 0:
                rho = 1e-300
            ux /= rho
            uy /= rho
            res = rho - r
            G[0, 0] += ux * ux
            G[0, 1] += ux * uy
            G[0, 2] += ux
            G[1, 1] += uy * uy
            G[1, 2] += uy
            G[2, 2] += 1.0
            g[0] += ux * res
            g[1] += uy * res
            g[2] += res
        G[1, 0], G[2, 0], G[2, 1] = G[0, 1], G[0, 2], G[1, 2]
        det = np.linalg.det(G)
        if not np.isfinite(det) or det == 0.0:  # singular normal equations: keep the start
            break
        step = np.linalg.solve(G, g)
        cx, cy, r = cx + step[0], cy + step[1], r + step[2]
        # Gauss-Newton converges linearly on noisy points: stop at a relative step of 1e-9
        # (1e-11 m on a 10 mm radius), far below any error this module reports
        if np.abs(step).max() < 1e-9 * max(abs(r), 1e-300):
            break
    return cx, cy, r


@njit(cache=True, nogil=True)
def circle_radius_nb(P):
    """:func:`~pipeline.fitting.geometry.fit_circle`'s radius: plane by SVD (collinear points: inf), the algebraic fit
    in it, Gauss-Newton on the geometric distances (:func:`circle_gauss_newton_nb`)."""
    k = P.shape[0]
    m = np.zeros(3)
    for i in range(k):
        m += P[i]
    m /= k
    Q = P - m
    _, sv, Vt = np.linalg.svd(Q, full_matrices=False)
    if sv[1] <= 1e-12 * max(sv[0], 1e-300):
        return np.inf
    x = Q @ Vt[0].copy()  # rows of a Fortran-ordered result: contiguous for the products
    y = Q @ Vt[1].copy()
    z = x * x + y * y
    A = np.array(
        [
            [x @ x, x @ y, x.sum()],
            [x @ y, y @ y, y.sum()],
            [x.sum(), y.sum(), float(k)],
        ]
    )
    rhs = np.array([x @ z, y @ z, z.sum()])
    det = np.linalg.det(A)
    if det == 0.0 or not np.isfinite(det):
        return -1.0  # singular: fit_circle's least-squares branch, from Python
    sol = np.linalg.solve(A, rhs)
    cx, cy = sol[0] / 2, sol[1] / 2
    r = np.sqrt(max(sol[2] + cx * cx + cy * cy, 0.0))
    cx, cy, r = circle_gauss_newton_nb(x, y, cx, cy, r)
    return abs(r)


@njit(cache=True, nogil=True)
def dp_passes_nb(x, y, m_max, min_len):
    """The passes of
    :func:`~pipeline.fitting.segments_reference.piecewise_linear_all_reference`: the SSE of every piece i..j-1 from
    cumulative sums, then m_max passes of cost[j] = min_i cost[i] + sse[i, j] (the first
    minimum, as np.argmin, NaN first). Returns the argmin of each pass (m_max, n + 1) and
    each pass's cost at n."""
    n = x.size
    S = np.zeros((6, n + 1))
    for k in range(n):  # sequential running sums, as np.cumsum
        S[0, k + 1] = S[0, k] + 1.0
        S[1, k + 1] = S[1, k] + x[k]
        S[2, k + 1] = S[2, k] + y[k]
        S[3, k + 1] = S[3, k] + x[k] * x[k]
        S[4, k + 1] = S[4, k] + x[k] * y[k]
        S[5, k + 1] = S[5, k] + y[k] * y[k]
    sse = np.full((n + 1, n + 1), np.inf)
    has_nan = False
    for i in range(n + 1):
        for j in range(i + 1, n + 1):
            if j - i < min_len:
                continue
            c = S[0, j] - S[0, i]
            sx, sy = S[1, j] - S[1, i], S[2, j] - S[2, i]
            sxx, sxy, syy = S[3, j] - S[3, i], S[4, j] - S[4, i], S[5, j] - S[5, i]
            vx = sxx - sx * sx / c
            cxy = sxy - sx * sy / c
            v = syy - sy * sy / c - (cxy * cxy / vx if vx > 1e-300 else 0.0)
            sse[i, j] = 0.0 if v < 0.0 else v  # np.maximum(v, 0): NaN stays NaN
            if v != v:
                has_nan = True
    cost = np.full(n + 1, np.inf)
    cost[0] = 0.0
    args = np.zeros((m_max, n + 1), dtype=np.int64)
    cost_n = np.empty(m_max)
    new = np.empty(n + 1)
    for k in range(m_max):
        # rows of sse in order (contiguous): new[j] is the first minimum over i so far
        for j in range(n + 1):
            new[j] = cost[0] + sse[0, j]
            args[k, j] = 0
        for i in range(1, n + 1):
            ci = cost[i]
            # without NaN, an infinite cost or piece (j < i + min_len) can never be chosen:
            # skip them (the same choices, ~half the work)
            if not has_nan and ci == np.inf:
                continue
            j0 = 0 if has_nan else min(i + max(min_len, 1), n + 1)
            for j in range(j0, n + 1):
                t = ci + sse[i, j]
                b = new[j]
                if t < b or (t != t and b == b):  # NaN is np.argmin's minimum (the first)
                    new[j] = t
                    args[k, j] = i
        cost[:] = new
        cost_n[k] = cost[n]
    return args, cost_n


# --------------------------------------------------------------------------- the chain's spline
# The joints are a cubic spline of the centerline at equal arc length; SciPy's CubicSpline costs
# ~0.4 ms to build (a banded solve and checks from Python) for ~6 evaluations.


@njit(cache=True, nogil=True)
def not_a_knot_spline_nb(u, Y, t):
    """SciPy's ``CubicSpline(u, Y, axis=0)`` (not-a-knot ends, u increasing, >= 4 points)
    evaluated at ``t``: the same tridiagonal system for the slopes (solved without pivoting,
    SciPy's banded solve pivots: the same to rounding), the same Hermite coefficients and
    PPoly's sum c3 + c2 s + c1 s^2 + c0 s^3."""
    n = u.size
    dx = np.empty(n - 1)
    slope = np.empty((n - 1, 3))
    for i in range(n - 1):
        dx[i] = u[i + 1] - u[i]
        for a in range(3):
            slope[i, a] = (Y[i + 1, a] - Y[i, a]) / dx[i]
    lower = np.zeros(n)
    diag = np.zeros(n)
    upper = np.zeros(n)
    b = np.empty((n, 3))
    for i in range(1, n - 1):
        lower[i] = dx[i]
        diag[i] = 2 * (dx[i - 1] + dx[i])
        upper[i] = dx[i - 1]
        for a in range(3):
            b[i, a] = 3 * (dx[i] * slope[i - 1, a] + dx[i - 1] * slope[i, a])
    d0 = u[2] - u[0]
    diag[0], upper[0] = dx[1], d0
    d1 = u[n - 1] - u[n - 3]
    diag[n - 1], lower[n - 1] = dx[n - 3], d1
    for a in range(3):
        b[0, a] = ((dx[0] + 2 * d0) * dx[1] * slope[0, a] + dx[0] ** 2 * slope[1, a]) / d0
        b[n - 1, a] = (
            dx[n - 2] ** 2 * slope[n - 3, a] + (2 * d1 + dx[n - 2]) * dx[n - 3] * slope[n - 2, a]
        ) / d1
    # Thomas' algorithm
    cp = np.empty(n)
    dp = np.empty((n, 3))
    cp[0] = upper[0] / diag[0]
    for a in range(3):
        dp[0, a] = b[0, a] / diag[0]
    for i in range(1, n):
        m = diag[i] - lower[i] * cp[i - 1]
        cp[i] = upper[i] / m if i < n - 1 else 0.0
        for a in range(3):
            dp[i, a] = (b[i, a] - lower[i] * dp[i - 1, a]) / m
    sl = np.empty((n, 3))
    sl[n - 1] = dp[n - 1]
    for i in range(n - 2, -1, -1):
        for a in range(3):
            sl[i, a] = dp[i, a] - cp[i] * sl[i + 1, a]
    out = np.empty((t.size, 3))
    for q in range(t.size):
        x = t[q]
        i = np.searchsorted(u, x, side="right") - 1  # u[i] <= x < u[i + 1]; the last at the end
        i = min(max(i, 0), n - 2)
        s = x - u[i]
        for a in range(3):
            tt = (sl[i, a] + sl[i + 1, a] - 2 * slope[i, a]) / dx[i]
            c0 = tt / dx[i]
            c1 = (slope[i, a] - sl[i, a]) / dx[i] - tt
            c2 = sl[i, a]
            c3 = Y[i, a]
            out[q, a] = ((c3 + c2 * s) + c1 * (s * s)) + c0 * (s * s * s)
    return out


# --------------------------------------------------------------------------- curvature breaks
# curvature_segments was ~60 NumPy calls and a Python loop over candidate pieces (~0.6 ms a
# call, twice a frame); the same steps compiled, with the DP and the circle fits above.


@njit(cache=True, nogil=True)
def _piece_curvature_nb(C, s, phi, i0, i1, margin_m):
    """segments.py's ``curvatures`` for the piece i0..i1-1; NaN where the circle's algebraic
    system is singular (the caller's NumPy path then decides)."""
    K = s.size
    lo = s[i0] + (margin_m if i0 > 0 else 0.0)
    hi = s[i1 - 1] - (margin_m if i1 < K else 0.0)
    sel = (s >= lo) & (s <= hi)
    if sel.sum() < 4:
        sel[:] = False
        sel[i0:i1] = True
    idx = np.flatnonzero(sel)
    turn = phi[idx[-1]] - phi[idx[0]]
    if turn < 0.05:
        return turn / max(s[idx[-1]] - s[idx[0]], 1e-12)
    r = circle_radius_nb(np.ascontiguousarray(C[idx]))
    if r < 0:
        return np.nan
    return 0.0 if not np.isfinite(r) else 1.0 / r


@njit(cache=True, nogil=True)
def _bounds_nb(args, k, n):
    """The splits of k + 1 pieces from the DP's argmins (segments.py's backtracking)."""
    b = np.empty(k + 2, dtype=np.int64)
    b[k + 1] = n
    q = k + 1
    for p in range(k, -1, -1):
        b[q - 1] = args[p, b[q]]
        q -= 1
    return b


@njit(cache=True, nogil=True)
def curvature_segments_nb(C, tol_rad, max_breaks, min_len_m, margin_m, min_delta_per_m):
    """segments.py's :func:`~pipeline.fitting.segments.curvature_segments` after its
    downsampling (C: 8..120 samples): (ok, breaks, curvatures); ok False where a circle fit
    needs NumPy's least squares (the caller then runs the NumPy path)."""
    K = C.shape[0]
    s = np.zeros(K)
    for i in range(1, K):
        e0, e1, e2 = C[i, 0] - C[i - 1, 0], C[i, 1] - C[i - 1, 1], C[i, 2] - C[i - 1, 2]
        s[i] = s[i - 1] + np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    # np.gradient(C, s, axis=0): second order inside, first order at the ends
    t = np.empty((K, 3))
    for a in range(3):
        t[0, a] = (C[1, a] - C[0, a]) / (s[1] - s[0])
        t[K - 1, a] = (C[K - 1, a] - C[K - 2, a]) / (s[K - 1] - s[K - 2])
    for i in range(1, K - 1):
        dx1, dx2 = s[i] - s[i - 1], s[i + 1] - s[i]
        ca = -dx2 / (dx1 * (dx1 + dx2))
        cb = (dx2 - dx1) / (dx1 * dx2)
        cc = dx1 / (dx2 * (dx1 + dx2))
        for a in range(3):
            t[i, a] = ca * C[i - 1, a] + cb * C[i, a] + cc * C[i + 1, a]
    for i in range(K):
        nt = np.sqrt(t[i, 0] * t[i, 0] + t[i, 1] * t[i, 1] + t[i, 2] * t[i, 2])
        for a in range(3):
            t[i, a] /= nt
    phi = np.zeros(K)
    for i in range(K - 1):
        c = (t[i, 0] * t[i + 1, 0] + t[i, 2] * t[i + 1, 2]) + t[i, 1] * t[i + 1, 1]
        phi[i + 1] = phi[i] + np.arccos(min(max(c, -1.0), 1.0))
    step = s[K - 1] / (K - 1)
    min_len = max(3, int(np.rint(min_len_m / step)))
    m_top = max(1, min(max_breaks + 1, K // min_len))
    args, cost_n = dp_passes_nb(s, phi, m_top, min_len)
    # the fewest pieces that reach the tolerance (the SSE alone decides: no circle fits yet)
    m = 1
    while m <= max_breaks and np.sqrt(cost_n[m - 1] / K) > tol_rad and m < m_top:
        m += 1
    # pieces recur across the merge steps (~15 evaluations a call, ~9 distinct, most a circle
    # fit with an SVD): each (i0, i1) once, as the NumPy path's cache
    known = np.zeros((K + 1, K + 1), dtype=np.bool_)
    memo = np.empty((K + 1, K + 1))
    while True:
        b = _bounds_nb(args, m - 1, K)
        curv = np.empty(m)
        for p in range(m):
            i0, i1 = b[p], b[p + 1]
            if not known[i0, i1]:
                memo[i0, i1] = _piece_curvature_nb(C, s, phi, i0, i1, margin_m)
                known[i0, i1] = True
            curv[p] = memo[i0, i1]
            if np.isnan(curv[p]):
                return False, np.zeros(0), np.zeros(0)
        if m <= 1:
            break
        # a break must separate curvatures that differ: merge pieces that do not
        dmin, cmax = np.inf, 0.0
        for p in range(m - 1):
            dmin = min(dmin, abs(curv[p + 1] - curv[p]))
        for p in range(m):
            cmax = max(cmax, abs(curv[p]))
        if not dmin < max(min_delta_per_m, 0.15 * cmax):
            break
        m -= 1
    brk = np.empty(m - 1)
    for p in range(1, m):
        brk[p - 1] = 0.5 * (s[b[p] - 1] + s[b[p]])
    return True, brk, curv


# --------------------------------------------------------------------------- the base origin
# Step 1 (base_origin) was ~15 NumPy passes over the cloud (~0.5 ms); its two passes compiled.


@njit(cache=True, nogil=True)
def axial_lateral_nb(P, o, zb):
    """Per point the insertion coordinate (P - o) . zb and the lateral offset
    P - o - axial zb (march.py's :func:`~pipeline.fitting.march.base_origin`)."""
    n = P.shape[0]
    axial = np.empty(n)
    lat = np.empty((n, 3))
    lat_d = np.empty(n)
    for i in range(n):
        r0, r1, r2 = P[i, 0] - o[0], P[i, 1] - o[1], P[i, 2] - o[2]
        a = r0 * zb[0] + r1 * zb[1] + r2 * zb[2]
        axial[i] = a
        l0, l1, l2 = r0 - a * zb[0], r1 - a * zb[1], r2 - a * zb[2]
        lat[i, 0], lat[i, 1], lat[i, 2] = l0, l1, l2
        lat_d[i] = np.sqrt(l0 * l0 + l1 * l1 + l2 * l2)
    return axial, lat, lat_d


@njit(cache=True, nogil=True)
def base_lateral_nb(axial, lat, pool, a0):
    """The lateral position of the base from the first millimetre past ``a0``, its weight
    tapered off over the next one; (mean lateral offset, sum of weights)."""
    sw = 0.0
    c = np.zeros(3)
    for i in range(axial.size):
        if pool[i]:
            w = min(max((a0 + 2e-3 - axial[i]) / 1e-3, 0.0), 1.0)
            sw += w
            for a in range(3):
                c[a] += w * lat[i, a]
    return c, sw
