"""The compiled (numba) kernels of the fitter's centerline steps (projection, local fit,
trimming, ends, the magnet's distances), each beside nothing but the kernels it calls.

Kernels that call each other live here together (numba's cache alone would miss a callee's
change in another file: ``pipeline/_numba_cache.py``; the march, circle and break kernels are in
:mod:`pipeline.fitting.kernels`), and the rest of the package calls them only from Python. The
NumPy versions they are tested against are in ``*_reference.py`` beside the modules that use
them.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# --------------------------------------------------------------------------- projection


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
def _solve3_nb(G, R):
    """G^-1 R for a 3x3 G and three right-hand sides, by Gaussian elimination with partial
    pivoting (what LAPACK's gesv does; inline: its call cost ~1 us a window)."""
    A = G.copy()
    B = R.copy()
    for c in range(3):
        p = c
        for r in range(c + 1, 3):
            if abs(A[r, c]) > abs(A[p, c]):
                p = r
        if p != c:
            for q in range(3):
                A[c, q], A[p, q] = A[p, q], A[c, q]
                B[c, q], B[p, q] = B[p, q], B[c, q]
        for r in range(c + 1, 3):
            f = A[r, c] / A[c, c]
            for q in range(c, 3):
                A[r, q] -= f * A[c, q]
            for q in range(3):
                B[r, q] -= f * B[c, q]
    X = np.empty((3, 3))
    for r in range(2, -1, -1):
        for q in range(3):
            acc = B[r, q]
            for k in range(r + 1, 3):
                acc -= A[r, k] * X[k, q]
            X[r, q] = acc / A[r, r]
    return X


@njit(cache=True, nogil=True)
def lq_windows_nb(s, P, knots, h):
    """The windows of the local quadratic fit (:mod:`pipeline.fitting.centerline_fit`): per
    knot, the tricube weights (1 - |u|^3)^3 of u = (s - knot) / h at every point's own arc
    length (``s`` sorted ascending, ``P`` in its order), their moments and the points'
    weighted sums, the conditioning test and the solve of the 3x3 normal equations. Returns
    beta (nk, power, axis), NaN where a window is not solvable, and ok (nk,).

    Speed (every point is in ~12 windows; this is the fitter's inner loop): the sums in
    scalars (registers, not an array), and the conditioning test by eigenvalues only where a
    bound cannot decide it: for the positive semi-definite moment matrix,
    lambda_max / lambda_min <= trace^3 / det, so trace^3 < 5e7 det passes the test
    (lambda_max < 1e8 lambda_min) whatever the rounding; the solve inline (:func:`_solve3_nb`).
    """
    nk, n = knots.size, s.size
    beta = np.full((nk, 3, 3), np.nan)
    ok = np.zeros(nk, dtype=np.bool_)
    G = np.empty((3, 3))
    rhs = np.empty((3, 3))
    i0 = 0
    ih = 1.0 / h  # a product per point, not a division
    for k in range(nk):
        kn = knots[k]
        while i0 < n and s[i0] < kn - h:
            i0 += 1
        m0 = m1 = m2 = m3 = m4 = 0.0
        r00 = r01 = r02 = r10 = r11 = r12 = r20 = r21 = r22 = 0.0
        top = kn + h
        i = i0
        while i < n and s[i] <= top:
            u = (s[i] - kn) * ih
            a = 1.0 - abs(u) * u * u
            if a > 0.0:
                w = a * a * a
                u2 = u * u
                wu = w * u
                wu2 = w * u2
                m0 += w
                m1 += wu
                m2 += wu2
                m3 += wu2 * u
                m4 += wu2 * u2
                p0, p1, p2 = P[i, 0], P[i, 1], P[i, 2]
                r00 += w * p0
                r01 += w * p1
                r02 += w * p2
                r10 += wu * p0
                r11 += wu * p1
                r12 += wu * p2
                r20 += wu2 * p0
                r21 += wu2 * p1
                r22 += wu2 * p2
            i += 1
        # a window needs a few points spread on both sides for a quadratic
        if not (m0 >= 2.0 and m2 >= 0.02 * max(m0, 1e-300)):
            continue
        G[0, 0], G[0, 1], G[0, 2] = m0, m1, m2
        G[1, 0], G[1, 1], G[1, 2] = m1, m2, m3
        G[2, 0], G[2, 1], G[2, 2] = m2, m3, m4
        tr = m0 + m2 + m4
        det = m0 * (m2 * m4 - m3 * m3) - m1 * (m1 * m4 - m3 * m2) + m2 * (m1 * m3 - m2 * m2)
        if not (det > 0.0 and tr * tr * tr < 5e7 * det):
            ev = np.abs(np.linalg.eigvalsh(G))  # condition of the symmetric normal matrix
            if not (ev.min() > 0 and ev.max() < 1e8 * ev.min()):
                continue
        ok[k] = True
        rhs[0, 0], rhs[0, 1], rhs[0, 2] = r00, r01, r02
        rhs[1, 0], rhs[1, 1], rhs[1, 2] = r10, r11, r12
        rhs[2, 0], rhs[2, 1], rhs[2, 2] = r20, r21, r22
        beta[k] = _solve3_nb(G, rhs)
    return beta, ok


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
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


# --------------------------------------------------------------------------- ends, projection
# Called ~10 times a fit: in NumPy each ramp_end cost ~60 us (np.quantile alone ~40 us) and a
# projection's arithmetic after the nearest samples ~0.1 ms of temporaries.


@njit(cache=True, nogil=True)
def _bump_nb(u):
    """sin^2(pi u) on [0, 1], 0 outside (:func:`pipeline.fitting.ends._bump`)."""
    x = np.sin(np.pi * min(max(u, 0.0), 1.0))
    return x * x


@njit(cache=True, nogil=True)
def ramp_end_nb(v_sorted, margin, window, low, span):
    """:func:`pipeline.fitting.ends.ramp_end` compiled (``span`` resolved by the caller): the
    same quantile (NumPy's linear interpolation, its two-sided lerp) and the same weighted
    regression, sums in sequence."""
    n = v_sorted.shape[0]
    if n < 2:
        return v_sorted[0] if n else np.nan
    v = v_sorted if low else -v_sorted[::-1]
    # np.quantile(v, 0.002), v sorted: (n - 1) q, floor, lerp from both sides at gamma >= 0.5
    vi = (n - 1) * 0.002
    k = int(np.floor(vi))
    if vi >= n - 1:
        q = v[n - 1]
    else:
        g = vi - k
        a, b = v[k], v[k + 1]
        q = b - (b - a) * (1.0 - g) if g >= 0.5 else a + (b - a) * g
    c = q + margin
    i0 = np.searchsorted(v, c, side="right")
    i1 = np.searchsorted(v, c + span, side="left")
    if i1 - i0 < 4:
        return v[0] if low else -v[0]
    sw = swt = swr = 0.0
    for i in range(i0, i1):
        w = _bump_nb((v[i] - c) / span)
        sw += w
        swt += w * v[i]
        swr += w * (i + 0.5)
    tm, rm = swt / sw, swr / sw
    var = cov = 0.0
    for i in range(i0, i1):
        w = _bump_nb((v[i] - c) / span)
        dt = v[i] - tm
        var += w * (dt * dt)
        cov += w * (dt * ((i + 0.5) - rm))
    rho = cov / var if var > 0 else (i1 - i0) / span
    if not rho > 0:
        rho = (i1 - i0) / span
    sw2 = swx = 0.0
    for i in range(i0, i1):
        w2 = _bump_nb((v[i] - c) / window)
        sw2 += w2
        swx += w2 * (v[i] - (i + 0.5) / rho)
    t0 = swx / sw2 if sw2 > 0 else tm - rm / rho
    return t0 if low else -t0


@njit(cache=True, nogil=True)
def project_nb(P, samples, s, tangents):
    """:func:`pipeline.fitting.centerline_fit.project` in one pass: the nearest sample
    (:func:`nearest_sample_nb`), then per point the same products in the same order as the
    NumPy expression (einsum's and norm's three-term sums, each in its order), so the same
    values."""
    j = nearest_sample_nb(P, samples)
    n = P.shape[0]
    s_out = np.empty(n)
    d_out = np.empty(n)
    for i in range(n):
        k = j[i]
        r0, r1, r2 = P[i, 0] - samples[k, 0], P[i, 1] - samples[k, 1], P[i, 2] - samples[k, 2]
        t0, t1, t2 = tangents[k, 0], tangents[k, 1], tangents[k, 2]
        a = (r0 * t0 + r2 * t2) + r1 * t1  # einsum's order of the three products
        e0, e1, e2 = r0 - a * t0, r1 - a * t1, r2 - a * t2
        s_out[i] = s[k] + a
        d_out[i] = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    return s_out, d_out, j


# --------------------------------------------------------------------------- the trimming pass
# Step 3 of the fit (two passes) was ~40 NumPy calls and a sort, an argsort and three
# ramp_end per pass: ~3 ms. One compiled pass does the same steps in the same order.


@njit(cache=True, nogil=True)
def linspace_nb(lo, hi, num):
    """np.linspace(lo, hi, num) as NumPy computes it: i * ((hi - lo) / (num - 1)) + lo, the
    last value ``hi`` itself."""
    out = np.empty(num)
    step = (hi - lo) / (num - 1) if num > 1 else 0.0
    for i in range(num):
        out[i] = i * step + lo
    if num > 1:
        out[num - 1] = hi
    return out


@njit(cache=True, nogil=True)
def arange_nb(start, stop, step):
    """np.arange(start, stop, step) for floats as NumPy fills it: ceil((stop - start) / step)
    values start + i * delta, delta = (start + step) - start."""
    n = max(int(np.ceil((stop - start) / step)), 0)
    out = np.empty(n)
    if n > 0:
        out[0] = start
    if n > 1:
        out[1] = start + step
        delta = out[1] - out[0]
        for i in range(2, n):
            out[i] = start + i * delta
    return out


@njit(cache=True, nogil=True)
def lq_knots_nb(lo, hi, step):
    """:func:`pipeline.fitting.centerline_fit.lq_knots`: lo to hi about ``step`` apart."""
    return linspace_nb(lo, hi, max(2, int(np.ceil((hi - lo) / step)) + 1))


@njit(cache=True, nogil=True)
def order_by_sample_nb(s, j, m):
    """The stable argsort of the arc lengths ``s`` (n,) of points whose nearest samples (of
    ``m``) are ``j``: a counting sort by sample, then an insertion sort, which costs the
    inversions the counting sort leaves (few: s = s_j + a, |a| about half a sample spacing
    near the centerline). Falls back to a merge sort if they are many. A sort of ~4k values
    costs ~0.1 ms compiled and three were needed a pass; this ~20 us.
    (Equal arc lengths of points with different nearest samples stay in sample order, not
    index order; only sums over them change, by rounding.)"""
    n = s.size
    pos = np.zeros(m + 1, dtype=np.int64)
    for i in range(n):
        pos[j[i] + 1] += 1
    for k in range(m):
        pos[k + 1] += pos[k]
    order = np.empty(n, dtype=np.int64)
    for i in range(n):
        order[pos[j[i]]] = i
        pos[j[i]] += 1
    moves, budget = 0, 32 * n + 1000
    for a in range(1, n):
        x = order[a]
        v = s[x]
        b = a - 1
        while b >= 0 and s[order[b]] > v:
            order[b + 1] = order[b]
            b -= 1
        moves += a - 1 - b
        order[b + 1] = x
        if moves > budget:
            return np.argsort(s, kind="mergesort")
    return order


@njit(cache=True, nogil=True)
def lq_fit_nb(s, P, idx, lo, hi, step, h):
    """:func:`pipeline.fitting.centerline_fit.local_quadratic` of the points ``idx`` (their
    order by arc length): (knots, C, D, ok); ``ok`` False where no window is solvable (C and
    D then empty)."""
    knots = lq_knots_nb(lo, hi, step)
    ss = np.empty(idx.size)
    Ps = np.empty((idx.size, 3))
    for i in range(idx.size):
        ss[i] = s[idx[i]]
        for a in range(3):
            Ps[i, a] = P[idx[i], a]
    beta, okw = lq_windows_nb(ss, Ps, knots, h)
    if not okw.any():
        return knots, np.empty((0, 3)), np.empty((0, 3)), False
    C, D = lq_curve_nb(knots, beta, okw, knots[1] - knots[0], h)
    return knots, C, D, True


@njit(cache=True, nogil=True)
def samples_along_nb(knots, C, D, step, extend):
    """:func:`pipeline.fitting.centerline_fit.samples_along`: dense samples (X, s, T) of the
    centerline with the local fits' tangents, extended straight past both ends."""
    s = arange_nb(knots[0] - extend, knots[-1] + extend + 0.5 * step, step)
    m = s.size
    sc = np.minimum(np.maximum(s, knots[0]), knots[-1])
    X = np.empty((m, 3))
    T = np.empty((m, 3))
    for a in range(3):
        X[:, a] = np.interp(sc, knots, C[:, a])
        T[:, a] = np.interp(sc, knots, D[:, a])
    for i in range(m):
        nt = max(np.sqrt(T[i, 0] * T[i, 0] + T[i, 1] * T[i, 1] + T[i, 2] * T[i, 2]), 1e-300)
        e = s[i] - sc[i]
        for a in range(3):
            T[i, a] /= nt
            X[i, a] += e * T[i, a]
    return X, s, T


@njit(cache=True, nogil=True)
def trim_limits_nb(
    s,
    d,
    s_kept_sorted,
    knots,
    floor,
    trim_factor,
    tube,
    margin,
    window,
    span_tip,
    length,
    r_wide,
    r_body,
    wide_back,
):
    """:func:`pipeline.fitting.centerline_fit._trim_limits`: per point the farthest it may lie
    from the centerline (``tube``: the catheter's radius constraint, the magnet's radius
    ``r_wide`` from ``wide_back`` before the tip of the kept points on)."""
    nk = knots.size
    g = np.minimum(np.maximum(np.searchsorted(knots, s), 0), nk - 1)
    counts, med = group_upper_median_nb(g, d, nk)
    nh = 0
    for k in range(nk):
        if counts[k] > 0:
            nh += 1
        else:
            med[k] = 0.0
    if nh < nk:
        kh, mh = np.empty(nh), np.empty(nh)
        kf = np.empty(nk - nh)
        j = f = 0
        for k in range(nk):
            if counts[k] > 0:
                kh[j], mh[j] = knots[k], med[k]
                j += 1
            else:
                kf[f] = knots[k]
                f += 1
        fill = np.interp(kf, kh, mh)
        f = 0
        for k in range(nk):
            if counts[k] == 0:
                med[k] = fill[f]
                f += 1
    # the maximum over each knot and its neighbours, wrapping round as np.roll does
    mx = np.empty(nk)
    for k in range(nk):
        mx[k] = max(max(med[k], med[(k - 1) % nk]), med[(k + 1) % nk])
    lim = np.empty(s.size)
    for i in range(s.size):
        lim[i] = max(trim_factor * mx[g[i]], floor)
    if tube:
        tip = ramp_end_nb(s_kept_sorted, margin, window, False, span_tip)
        s_tip = min(tip, s_kept_sorted[0] + 1.05 * length)
        for i in range(s.size):
            r_exp = r_wide if s[i] >= s_tip - wide_back else r_body
            lim[i] = min(lim[i], max(1.8 * r_exp, floor))
    return lim


@njit(cache=True, nogil=True)
def trim_pass_nb(P, s, j, m, keep, p):
    """One pass of step 3 (:func:`pipeline.fitting.centerline_fit._trim_pass`) on arc lengths
    ``s`` from nearest samples ``j`` (of ``m``), ``p`` its parameters
    (:func:`pipeline.fitting.centerline_fit._trim_params`). Returns (status, value, s, d, j,
    keep, X, s_smp, T): status 0 done, 1 the cloud too short (value: its length), 2 no
    solvable window, 3 too few points left (value: how many)."""
    voxel, margin, window, step, h, min_points = p[0], p[1], p[2], p[3], p[4], int(p[5])
    trim_factor, tube, span_tip, length = p[6], p[7] > 0, p[8], p[9]
    r_wide, r_body, wide_back = p[10], p[11], p[12]
    e3 = np.empty((0, 3))
    e1 = np.empty(0)
    ej = np.empty(0, dtype=np.int64)
    ek = np.empty(0, dtype=np.bool_)
    order = order_by_sample_nb(s, j, m)
    ok_sorted = order[keep[order]]
    sk = s[ok_sorted]
    lo = ramp_end_nb(sk, margin, window, True, 3.0 * window) - 1e-3
    hi = ramp_end_nb(sk, margin, window, False, 3.0 * window) + 1e-3
    keep = keep & (s >= lo - 1e-3) & (s <= hi + 1e-3)
    if hi - lo <= 4 * step or keep.sum() < min_points:
        return 1, hi - lo, e1, e1, ej, ek, e3, e1, e3
    idx = order[keep[order]]  # the kept points by arc length (a subset of a stable order)
    knots, C, D, ok = lq_fit_nb(s, P, idx, lo, hi, step, h)
    if not ok:
        return 2, 0.0, e1, e1, ej, ek, e3, e1, e3
    X, s_smp, T = samples_along_nb(knots, C, D, step / 2, margin + window)
    s_new, d, j_new = project_nb(P, X, s_smp, T)
    order_new = order_by_sample_nb(s_new, j_new, s_smp.size)
    lim = trim_limits_nb(
        s_new,
        d,
        s_new[order_new[keep[order_new]]],
        knots,
        max(2.0 * voxel, 2e-4),
        trim_factor,
        tube,
        margin,
        window,
        span_tip,
        length,
        r_wide,
        r_body,
        wide_back,
    )
    keep_new = d <= lim
    n_kept = keep_new.sum()
    if n_kept < min_points:
        return 3, float(n_kept), e1, e1, ej, ek, e3, e1, e3
    return 0, 0.0, s_new, d, j_new, keep_new, X, s_smp, T
