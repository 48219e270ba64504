"""The fitter's compiled kernels (numba), each beside nothing but the kernels it calls.

Numba's cache does not see a change of a callee in another file, so kernels that call each
other live here together, and the rest of the package calls them only from Python. The NumPy
versions they are tested against are in ``*_reference.py`` beside the modules that use them.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# --------------------------------------------------------------------------- the march
# The march is ~25 short steps; in NumPy each costs ~0.2 ms of per-call overhead on a few
# hundred points. Compiled, the step balls are brute-force distance passes over the cloud
# (a few thousand points: cheaper than a KD-tree query from Python) and the 3x3 line fits are
# the same eigh of the scatter matrix as the reference's line fit
# (:mod:`pipeline.fitting.march_reference`).


@njit(cache=True)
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


@njit(cache=True)
def _nb_perp(P, idx, c, v):
    out = np.empty(idx.size)
    for i in range(idx.size):
        r0, r1, r2 = P[idx[i], 0] - c[0], P[idx[i], 1] - c[1], P[idx[i], 2] - c[2]
        a = r0 * v[0] + r1 * v[1] + r2 * v[2]
        out[i] = np.sqrt(max(r0 * r0 + r1 * r1 + r2 * r2 - a * a, 0.0))
    return out


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
def nearest_sample_nb(P, samples):
    """Index of the nearest sample of every point (a KD-tree query), by a search pruned with
    bounds on runs of samples.

    The samples are cut into runs of 8 and those into groups of 8 runs, each run and group
    with a centre and a radius; no sample of a run (group) is nearer to a point than
    |p - centre| - radius, so a run (group) whose bound exceeds the best distance so far is
    skipped whole. The search starts from the previous point's nearest sample (carved points
    come in grid order), so most groups fall at the bound test. The nearest sample is the
    exact one (ties: the lowest index), as a KD-tree's, without its build and query (~1 ms for
    4k points).
    """
    n, m = P.shape[0], samples.shape[0]
    B = 8
    nb = (m + B - 1) // B
    ng = (nb + B - 1) // B
    cen, rad = _run_bounds(samples, B)
    gcen, grad = _run_bounds(samples, B * B)
    j_out = np.empty(n, dtype=np.int64)
    bj = 0
    for i in range(n):
        p0, p1, p2 = P[i, 0], P[i, 1], P[i, 2]
        r0, r1, r2 = p0 - samples[bj, 0], p1 - samples[bj, 1], p2 - samples[bj, 2]
        best2 = r0 * r0 + r1 * r1 + r2 * r2
        best = np.sqrt(best2) * (1.0 + 1e-12)
        for g in range(ng):
            c0, c1, c2 = p0 - gcen[g, 0], p1 - gcen[g, 1], p2 - gcen[g, 2]
            lim = best + grad[g]
            if c0 * c0 + c1 * c1 + c2 * c2 > lim * lim:
                continue
            for b in range(g * B, min(nb, g * B + B)):
                c0, c1, c2 = p0 - cen[b, 0], p1 - cen[b, 1], p2 - cen[b, 2]
                lim = best + rad[b]
                if c0 * c0 + c1 * c1 + c2 * c2 > lim * lim:
                    continue
                for k in range(b * B, min(m, b * B + B)):
                    r0, r1, r2 = p0 - samples[k, 0], p1 - samples[k, 1], p2 - samples[k, 2]
                    d2 = r0 * r0 + r1 * r1 + r2 * r2
                    if d2 < best2 or (d2 == best2 and k < bj):  # ties: the lowest index
                        best2, bj = d2, k
                        best = np.sqrt(best2) * (1.0 + 1e-12)
        j_out[i] = bj
    return j_out


@njit(cache=True)
def _run_bounds(X, B):
    """Centres and radii of the runs X[b B : (b + 1) B]; the radii padded far above sqrt's
    rounding, so that a run skipped by its bound is strictly farther than the best."""
    m = X.shape[0]
    nb = (m + B - 1) // B
    cen = np.zeros((nb, 3))
    rad = np.zeros(nb)
    for b in range(nb):
        k0, k1 = b * B, min(m, b * B + B)
        for k in range(k0, k1):
            for a in range(3):
                cen[b, a] += X[k, a]
        for a in range(3):
            cen[b, a] /= k1 - k0
        r2 = 0.0
        for k in range(k0, k1):
            e0, e1, e2 = X[k, 0] - cen[b, 0], X[k, 1] - cen[b, 1], X[k, 2] - cen[b, 2]
            r2 = max(r2, e0 * e0 + e1 * e1 + e2 * e2)
        rad[b] = np.sqrt(r2) * (1.0 + 1e-9) + 1e-15
    return cen, rad


@njit(cache=True)
def group_upper_median_nb(g, d, n):
    """:func:`~pipeline.fitting.centerline_reference.group_upper_median_reference` by a counting sort into groups and a sort of each group:
    the same values (a rank's value does not depend on how ties are ordered)."""
    counts = np.zeros(n, dtype=np.int64)
    for i in range(g.size):
        counts[g[i]] += 1
    starts = np.zeros(n + 1, dtype=np.int64)
    for k in range(n):
        starts[k + 1] = starts[k] + counts[k]
    fill = starts[:-1].copy()
    v = np.empty(g.size)
    for i in range(g.size):
        v[fill[g[i]]] = d[i]
        fill[g[i]] += 1
    med = np.full(n, np.nan)
    for k in range(n):
        if counts[k] > 0:
            part = np.sort(v[starts[k] : starts[k + 1]])
            med[k] = part[counts[k] // 2]
    return counts, med


@njit(cache=True)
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


@njit(cache=True)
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
            for j in range(n + 1):
                t = ci + sse[i, j]
                b = new[j]
                if t < b or (t != t and b == b):  # NaN is np.argmin's minimum (the first)
                    new[j] = t
                    args[k, j] = i
        cost[:] = new
        cost_n[k] = cost[n]
    return args, cost_n


@njit(cache=True)
def lq_windows_nb(s, P, knots, h):
    """The windows of the local quadratic fit (:mod:`pipeline.fitting.centerline_fit`): per
    knot, the tricube weights (1 - |u|^3)^3 of u = (s - knot) / h at every point's own arc
    length (``s`` sorted ascending, ``P`` in its order), their moments and the points'
    weighted sums, the conditioning test and the solve of the 3x3 normal equations. Returns
    beta (nk, power, axis), NaN where a window is not solvable, and ok (nk,)."""
    nk, n = knots.size, s.size
    beta = np.full((nk, 3, 3), np.nan)
    ok = np.zeros(nk, dtype=np.bool_)
    G = np.empty((3, 3))
    rhs = np.empty((3, 3))
    mu = np.empty(5)
    i0 = 0
    for k in range(nk):
        kn = knots[k]
        while i0 < n and s[i0] < kn - h:
            i0 += 1
        mu[:] = 0.0
        rhs[:] = 0.0
        i = i0
        while i < n and s[i] <= kn + h:
            u = (s[i] - kn) / h
            a = 1.0 - abs(u) * u * u
            if a > 0.0:
                w = a * a * a
                u2 = u * u
                mu[0] += w
                mu[1] += w * u
                mu[2] += w * u2
                mu[3] += w * u2 * u
                mu[4] += w * u2 * u2
                for x in range(3):
                    px = P[i, x]
                    rhs[0, x] += w * px
                    rhs[1, x] += w * u * px
                    rhs[2, x] += w * u2 * px
            i += 1
        # a window needs a few points spread on both sides for a quadratic
        if not (mu[0] >= 2.0 and mu[2] >= 0.02 * max(mu[0], 1e-300)):
            continue
        for r in range(3):
            for q in range(3):
                G[r, q] = mu[r + q]
        ev = np.abs(np.linalg.eigvalsh(G))  # condition of the symmetric normal matrix
        if not (ev.min() > 0 and ev.max() < 1e8 * ev.min()):
            continue
        ok[k] = True
        beta[k] = np.linalg.solve(G, rhs)
    return beta, ok


@njit(cache=True)
def lq_curve_nb(knots, beta, ok, step, h):
    """Centerline and unit tangents at the knots from the windows' quadratics ``beta``
    (nk, power, axis) where ``ok`` (at least one): near the ends and where a window failed,
    the nearest two-sided window's polynomial, or an interpolation farther than a bandwidth
    from one."""
    nk = knots.size
    good = np.flatnonzero(ok)
    kw = int(np.ceil(h / step - 1e-9))
    if nk - 1 - kw >= kw:
        lo_k, hi_k = kw, nk - 1 - kw
    else:
        lo_k, hi_k = nk // 2, nk // 2
    C = np.empty((nk, 3))
    D = np.empty((nk, 3))
    u = np.empty(nk)
    for k in range(nk):
        kc = min(max(k, lo_k), hi_k)
        # the nearest knot with a solvable window (on a tie the one after it)
        pos = min(np.searchsorted(good, kc), good.size - 1)
        nxt, prev = good[pos], good[max(pos - 1, 0)]
        kc = nxt if abs(nxt - kc) <= abs(prev - kc) else prev
        u[k] = (knots[k] - knots[kc]) / h
        for a in range(3):
            C[k, a] = beta[kc, 0, a] + u[k] * beta[kc, 1, a] + (u[k] * u[k]) * beta[kc, 2, a]
            D[k, a] = beta[kc, 1, a] + 2.0 * u[k] * beta[kc, 2, a]
    # farther than one bandwidth from its window's knot: interpolate instead
    far = np.abs(u) > max(1.0, kw * step / h) + 1e-9
    near = ~far
    if far.any() and near.sum() >= 2:
        kn = knots[near]
        for a in range(3):
            C[far, a] = np.interp(knots[far], kn, C[near, a])
            D[far, a] = np.interp(knots[far], kn, D[near, a])
    for k in range(nk):
        nd = max(np.sqrt(D[k, 0] ** 2 + D[k, 1] ** 2 + D[k, 2] ** 2), 1e-300)
        for a in range(3):
            D[k, a] /= nd
    return C, D


@njit(cache=True)
def end_offsets_nb(sk, Pk, knots, C, D, s0, s1, h, min_points):
    """:func:`~pipeline.fitting.centerline_reference.end_offsets_reference` compiled (the same selection; sums in another order)."""
    C = C.copy()
    for end, sgn in ((s0, 1.0), (s1, -1.0)):
        near = (sgn * (sk - end) >= 0) & (sgn * (sk - end) <= h)
        m = near.sum()
        if m < min_points:
            continue
        sn = sk[near]
        Pn = Pk[near]
        off = np.zeros(3)
        Ci = np.empty((m, 3))
        Ti = np.empty((m, 3))
        for a in range(3):
            Ci[:, a] = np.interp(sn, knots, C[:, a])
            Ti[:, a] = np.interp(sn, knots, D[:, a])
        for i in range(m):
            r0, r1, r2 = Pn[i, 0] - Ci[i, 0], Pn[i, 1] - Ci[i, 1], Pn[i, 2] - Ci[i, 2]
            a = r0 * Ti[i, 0] + r1 * Ti[i, 1] + r2 * Ti[i, 2]
            off[0] += r0 - a * Ti[i, 0]
            off[1] += r1 - a * Ti[i, 1]
            off[2] += r2 - a * Ti[i, 2]
        off /= m
        for k in range(knots.size):
            taper = min(max(1.0 - sgn * (knots[k] - end) / h, 0.0), 1.0)
            for a in range(3):
                C[k, a] = C[k, a] + taper * off[a]
    return C


@njit(cache=True)
def knot_distances_nb(P, s, knots, C):
    """Distances of the points to the centerline C at their arc length s (interpolated
    between knots) and, per knot (the points with s up to it), their count and upper median
    (:func:`group_upper_median_nb`)."""
    n = s.size
    Ck = np.empty((n, 3))
    for a in range(3):
        Ck[:, a] = np.interp(s, knots, C[:, a])
    d = np.empty(n)
    for i in range(n):
        e0, e1, e2 = P[i, 0] - Ck[i, 0], P[i, 1] - Ck[i, 1], P[i, 2] - Ck[i, 2]
        d[i] = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    g = np.minimum(np.searchsorted(knots, s), knots.size - 1)
    counts, med = group_upper_median_nb(g, d, knots.size)
    return d, counts, med
