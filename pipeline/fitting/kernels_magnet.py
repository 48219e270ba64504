"""The compiled (numba) kernels of the fitter's magnet step (step 4b,
:func:`pipeline.fitting.magnet.magnet_by_centroid`), beside nothing but the kernels they call.

The rest of the package calls them only from Python. (A call to another file's kernel, as
:func:`pipeline.fitting.kernels_centerline.linspace_nb` here, is safe with numba's cache since
``pipeline/_numba_cache.py`` keys the cache folder by every kernel file's content: numba alone
would keep the callee's old machine code.) Their NumPy/SciPy reference is
:mod:`pipeline.fitting.magnet_reference`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from pipeline.fitting.kernels_centerline import linspace_nb

# --------------------------------------------------------------------------- the magnet
# Step 4b (magnet_by_centroid) was ~80 NumPy calls over the cloud and three bounded scalar
# minimisations from SciPy (~0.3 ms each, a Python function per evaluation): ~2.3 ms. The same
# steps compiled; the minimisation is SciPy's bounded Brent (_minimize_scalar_bounded) ported
# statement by statement.


@njit(cache=True, nogil=True)
def _norm3(x0, x1, x2):
    return np.sqrt(x0 * x0 + x1 * x1 + x2 * x2)


@njit(cache=True, nogil=True)
def _face_miss_nb(coef, c_m, Lm, t):
    """|B(t) + Lm / 2 T(t) / |T(t)| - c_m| (magnet.py's ``_face_on.miss``)."""
    out = np.empty(3)
    Tv = np.empty(3)
    for a in range(3):
        Tv[a] = 2 * coef[0, a] * t + coef[1, a]
    nT = _norm3(Tv[0], Tv[1], Tv[2])
    for a in range(3):
        B = (coef[0, a] * t + coef[1, a]) * t + coef[2, a]
        out[a] = B + 0.5 * Lm * Tv[a] / nT - c_m[a]
    return _norm3(out[0], out[1], out[2])


@njit(cache=True, nogil=True)
def bounded_minimum_nb(coef, c_m, Lm, x1, x2, xatol):
    """SciPy's ``minimize_scalar(method="bounded")`` (Brent's golden section and parabolic
    steps, maxiter 500) of :func:`_face_miss_nb` on [x1, x2]: its x."""
    sqrt_eps = np.sqrt(2.2e-16)
    golden_mean = 0.5 * (3.0 - np.sqrt(5.0))
    a, b = x1, x2
    fulc = a + golden_mean * (b - a)
    nfc, xf = fulc, fulc
    rat = e = 0.0
    x = xf
    fx = _face_miss_nb(coef, c_m, Lm, x)
    num = 1
    ffulc = fnfc = fx
    xm = 0.5 * (a + b)
    tol1 = sqrt_eps * np.abs(xf) + xatol / 3.0
    tol2 = 2.0 * tol1
    while np.abs(xf - xm) > (tol2 - 0.5 * (b - a)):
        golden = 1
        if np.abs(e) > tol1:
            golden = 0
            r = (xf - nfc) * (fx - ffulc)
            q = (xf - fulc) * (fx - fnfc)
            p = (xf - fulc) * q - (xf - nfc) * r
            q = 2.0 * (q - r)
            if q > 0.0:
                p = -p
            q = np.abs(q)
            r = e
            e = rat
            if (np.abs(p) < np.abs(0.5 * q * r)) and (p > q * (a - xf)) and (p < q * (b - xf)):
                rat = (p + 0.0) / q
                x = xf + rat
                if ((x - a) < tol2) or ((b - x) < tol2):
                    si = np.sign(xm - xf) + ((xm - xf) == 0)
                    rat = tol1 * si
            else:
                golden = 1
        if golden:
            if xf >= xm:
                e = a - xf
            else:
                e = b - xf
            rat = golden_mean * e
        si = np.sign(rat) + (rat == 0)
        x = xf + si * max(np.abs(rat), tol1)
        fu = _face_miss_nb(coef, c_m, Lm, x)
        num += 1
        if fu <= fx:
            if x >= xf:
                a = xf
            else:
                b = xf
            fulc, ffulc = nfc, fnfc
            nfc, fnfc = xf, fx
            xf, fx = x, fu
        else:
            if x < xf:
                a = x
            else:
                b = x
            if (fu <= fnfc) or (nfc == xf):
                fulc, ffulc = nfc, fnfc
                nfc, fnfc = x, fu
            elif (fu <= ffulc) or (fulc == xf) or (fulc == nfc):
                fulc, ffulc = x, fu
        xm = 0.5 * (a + b)
        tol1 = sqrt_eps * np.abs(xf) + xatol / 3.0
        tol2 = 2.0 * tol1
        if num >= 500:
            break
    return xf


@njit(cache=True, nogil=True)
def face_on_nb(coef, c_m, Lm, h):
    """magnet.py's :func:`~pipeline.fitting.magnet._face_on`: (t*, B(t*)), the best of 200
    candidates refined between its neighbours."""
    n = 200
    ts = linspace_nb(0.0, 2 * h + Lm, n)
    best, ib = np.inf, 0
    for i in range(n):
        t = ts[i]
        B = np.empty(3)
        Tv = np.empty(3)
        for a in range(3):
            B[a] = (coef[0, a] * t + coef[1, a]) * t + coef[2, a]
            Tv[a] = 2 * coef[0, a] * t + coef[1, a]
        nT = _norm3(Tv[0], Tv[1], Tv[2])
        m = _norm3(
            B[0] + 0.5 * Lm * (Tv[0] / nT) - c_m[0],
            B[1] + 0.5 * Lm * (Tv[1] / nT) - c_m[1],
            B[2] + 0.5 * Lm * (Tv[2] / nT) - c_m[2],
        )
        if m < best:  # the first minimum, as np.argmin
            best, ib = m, i
    lo, hi = ts[max(ib - 1, 0)], ts[min(ib + 1, n - 1)]
    t_face = bounded_minimum_nb(coef, c_m, Lm, lo, hi, 1e-10)
    B = np.empty(3)
    for a in range(3):
        B[a] = (coef[0, a] * t_face + coef[1, a]) * t_face + coef[2, a]
    return t_face, B


@njit(cache=True, nogil=True)
def magnet_start_nb(f, d, knots, counts, rb, rm, Lm):
    """magnet.py's :func:`~pipeline.fitting.magnet._magnet_start` (NaN for its None), from
    the points' fractional knot index ``f`` (np.interp(s, knots, arange(nk)))."""
    nk = knots.size
    num_a, num_b = np.zeros(nk), np.zeros(nk)
    den_a, den_b = np.zeros(nk), np.zeros(nk)
    for i in range(f.size):
        fi = min(max(f[i], 0.0), nk - 1.0)
        k0 = min(int(np.floor(fi)), nk - 2)
        a = fi - k0
        num_a[k0] += (1 - a) * d[i]
        num_b[k0 + 1] += a * d[i]
        den_a[k0] += 1 - a
        den_b[k0 + 1] += a
    pop = np.empty(nk, dtype=np.int64)
    n_pop = 0
    for k in range(nk):
        if counts[k] >= 3 and den_a[k] + den_b[k] > 0:
            pop[n_pop] = k
            n_pop += 1
    if n_pop < 8:
        return np.nan
    pop = pop[:n_pop]
    prof = np.empty(n_pop)
    for q in range(n_pop):
        k = pop[q]
        prof[q] = (num_a[k] + num_b[k]) / (den_a[k] + den_b[k])
    thr = (2.0 / 3.0) * np.sqrt(rb * rm)
    last = knots[pop[-1]] - (Lm + 8e-3)
    best, start, run0 = 0, -1, -1
    for q in range(n_pop):  # the longest wide run (the end face itself may read thin)
        w = prof[q] > thr and knots[pop[q]] >= last
        if w and run0 < 0:
            run0 = q
        if ((not w) or q == n_pop - 1) and run0 >= 0:
            end = q + 1 if w else q
            if end - run0 > best:
                best, start = end - run0, run0
            run0 = -1
    if start <= 0 or best * (knots[1] - knots[0]) < 0.4 * Lm:
        return np.nan
    k_in, k_out = knots[pop[start - 1]], knots[pop[start]]
    p_in, p_out = prof[start - 1], prof[start]
    return k_in + (thr - p_in) / (p_out - p_in) * (k_out - k_in)


@njit(cache=True, nogil=True)
def _weighted_mean_nb(w, P):
    sw = 0.0
    c = np.zeros(3)
    for i in range(w.size):
        sw += w[i]
        for a in range(3):
            c[a] += w[i] * P[i, a]
    return c / sw, sw


@njit(cache=True, nogil=True)
def polyfit2_nb(x, Y, w):
    """np.polyfit(x, Y, 2, w=w) for the three columns of Y: the same scaled, weighted
    Vandermonde system and the same LAPACK least squares (gelsd): coef (power, axis)."""
    n = x.size
    lhs = np.empty((n, 3))
    rhs = np.empty((n, 3))
    for i in range(n):
        lhs[i, 0] = x[i] * x[i] * w[i]
        lhs[i, 1] = x[i] * w[i]
        lhs[i, 2] = w[i]
        for a in range(3):
            rhs[i, a] = Y[i, a] * w[i]
    scale = np.empty(3)
    for q in range(3):
        acc = 0.0
        for i in range(n):
            acc += lhs[i, q] * lhs[i, q]
        scale[q] = np.sqrt(acc)
    for i in range(n):
        for q in range(3):
            lhs[i, q] /= scale[q]
    c = np.linalg.lstsq(lhs, rhs, n * 2.220446049250313e-16)[0]
    for q in range(3):
        for a in range(3):
            c[q, a] /= scale[q]
    return c


@njit(cache=True, inline="always")  # inlined: a call with arrays costs their refcounts
def knot_interval_nb(xp, x, guess):
    """np.interp's interval of ``x`` in the ascending ``xp``: j with xp[j] <= x < xp[j + 1],
    -1 below, xp.size - 1 at or above the last; from ``guess`` (one search for the three axes
    and the knot index, which np.interp would search four times, each by bisection)."""
    n = xp.size
    if x < xp[0]:
        return -1
    if x >= xp[n - 1]:
        return n - 1
    j = min(max(guess, 0), n - 2)
    while j > 0 and xp[j] > x:
        j -= 1
    while j < n - 2 and xp[j + 1] <= x:
        j += 1
    return j


@njit(cache=True, nogil=True)
def knot_distances_counts_nb(P, s, knots, C):
    """:func:`knot_distances_nb` without the medians (the magnet needs only the counts), and
    the points' fractional knot index np.interp(s, knots, arange) (the magnet's start)."""
    n, nk = s.size, knots.size
    d = np.empty(n)
    f = np.empty(n)
    counts = np.zeros(nk, dtype=np.int64)
    # np.interp's arithmetic for finite values, its slopes per interval computed first (as
    # NumPy does for more points than knots): slope_j (x - x_j) + f_j, the ends clamped
    Fk = np.empty((nk, 4))  # the centerline's three axes and the knot index
    Fk[:, :3] = C
    Fk[:, 3] = np.arange(nk)
    Sk = np.zeros((nk, 4))
    for k in range(nk - 1):
        for a in range(4):
            Sk[k, a] = (Fk[k + 1, a] - Fk[k, a]) / (knots[k + 1] - knots[k])
    inv_step = (nk - 1) / (knots[-1] - knots[0]) if knots[-1] > knots[0] else 0.0
    v = np.empty(4)
    for i in range(n):
        x = s[i]
        j = knot_interval_nb(knots, x, int((x - knots[0]) * inv_step) if x > knots[0] else 0)
        if j < 0:
            v[:] = Fk[0]
        elif j >= nk - 1:
            v[:] = Fk[nk - 1]
        else:
            dx = x - knots[j]
            for a in range(4):
                v[a] = Sk[j, a] * dx + Fk[j, a]
        e0, e1, e2 = P[i, 0] - v[0], P[i, 1] - v[1], P[i, 2] - v[2]
        d[i] = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        f[i] = v[3]
        # np.searchsorted(knots, s) (left): the first knot >= s, clipped to the last
        g = j + 1 if j >= 0 else 0
        if j >= 0 and knots[j] == x:
            g = j
            while g > 0 and knots[g - 1] == x:
                g -= 1
        counts[min(g, nk - 1)] += 1
    return d, counts, f


@njit(cache=True, nogil=True)
def magnet_centre_nb(P, s, knots, C, rb, rm, Lm, h, step, min_points):
    """magnet.py's :func:`~pipeline.fitting.magnet.magnet_by_centroid` up to the magnet's
    pose: (ok, s_ref, coef, c_m, v, t_face); ok False where it returns None."""
    e3 = np.zeros(3)
    ec = np.zeros((3, 3))
    d, counts, f = knot_distances_counts_nb(P, s, knots, C)
    s_w = magnet_start_nb(f, d, knots, counts, rb, rm, Lm)
    if np.isnan(s_w):
        return False, 0.0, ec, e3, e3, 0.0
    n = s.size
    w = np.empty(n)
    for i in range(n):
        w1 = min(max((s[i] - (s_w - 1.5e-3)) / 1e-3, 0.0), 1.0)
        w2 = min(max((2.75 * rm - d[i]) / (0.5 * rm), 0.0), 1.0)
        w[i] = w1 * w2
    c_m, sw = _weighted_mean_nb(w, P)
    if sw < min_points:
        return False, 0.0, ec, e3, e3, 0.0
    s_ref = s_w - h
    # the quadratic continuation over 6 h (18 mm) of the body: over 4 h its extrapolation to the
    # magnet's face carried the cloud's noise into the axis (the magnet's two joints moved 0.41
    # mm under the thesis' 90 % noise, .2.5; 0.25 mm over 6 h), and 8 h reached round the
    # bends of the bend sweep (a 3 mm carved tip); the silhouette refinement ends alike
    nk = knots.size
    wk = np.empty(nk)
    nz = 0
    for k in range(nk):
        a = min(max((knots[k] - (s_ref - 6 * h)) / step, 0.0), 1.0)
        b = min(max((s_ref - knots[k]) / step, 0.0), 1.0)
        wk[k] = a * b
        if wk[k] != 0:
            nz += 1
    if nz < 4:
        return False, 0.0, ec, e3, e3, 0.0
    coef = polyfit2_nb(knots - s_ref, C, np.sqrt(wk))
    r_reach = 5.5e-3 * max(rm, Lm / 2) / 3e-3
    v = np.empty(3)
    t_face = 0.0
    for it in range(3):
        t_face, B_face = face_on_nb(coef, c_m, Lm, h)
        v = c_m - B_face
        v /= _norm3(v[0], v[1], v[2])
        if it == 2:
            break
        for i in range(n):
            r0, r1, r2 = P[i, 0] - c_m[0], P[i, 1] - c_m[1], P[i, 2] - c_m[2]
            wr = min(max((r_reach + 1e-3 - _norm3(r0, r1, r2)) / 1e-3, 0.0), 1.0)
            ra = r0 * v[0] + r1 * v[1] + r2 * v[2]
            w[i] = wr * min(max((ra + 0.5 * Lm + 0.75e-3) / 0.5e-3, 0.0), 1.0)
        c_m, sw = _weighted_mean_nb(w, P)
        if sw < min_points:
            return False, 0.0, ec, e3, e3, 0.0
    return True, s_ref, coef, c_m, v, t_face


@njit(cache=True, nogil=True)
def resample_nb(C, step):
    """magnet.py's :func:`~pipeline.fitting.magnet.resample`: the polyline at equal arc
    length, about ``step`` apart (both ends kept)."""
    m = C.shape[0]
    u = np.zeros(m)
    for i in range(1, m):
        e0, e1, e2 = C[i, 0] - C[i - 1, 0], C[i, 1] - C[i - 1, 1], C[i, 2] - C[i - 1, 2]
        u[i] = u[i - 1] + np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    keep = np.ones(m, dtype=np.bool_)
    for i in range(1, m):
        keep[i] = u[i] - u[i - 1] > 1e-12
    Ck, uk = C[keep], u[keep]
    n = max(4, int(np.ceil(uk[-1] / step)) + 1)
    ui = linspace_nb(0.0, uk[-1], n)
    out = np.empty((n, 3))
    for a in range(3):
        out[:, a] = np.interp(ui, uk, np.ascontiguousarray(Ck[:, a]))
    return out


@njit(cache=True, nogil=True)
def magnet_by_centroid_nb(P, s, knots, C, rb, rm, Lm, h, step, min_points):
    """magnet.py's :func:`~pipeline.fitting.magnet.magnet_by_centroid`: (ok, centerline)."""
    ok, s_ref, coef, c_m, v, t_face = magnet_centre_nb(
        P, s, knots, C, rb, rm, Lm, h, step, min_points
    )
    if not ok:
        return False, np.empty((0, 3))
    face = c_m - 0.5 * Lm * v
    # the body up to s_ref, the continuation up to the face
    nb = 0
    for k in range(knots.size):
        if knots[k] <= s_ref - 0.5 * step:
            nb += 1
    n_t = max(2, int(np.ceil(t_face / step)) + 1)
    tg = linspace_nb(0.0, t_face, n_t)[:-1]
    Cb = np.empty((nb + tg.size, 3))
    q = 0
    for k in range(knots.size):
        if knots[k] <= s_ref - 0.5 * step:
            Cb[q] = C[k]
            q += 1
    for i in range(tg.size):
        for a in range(3):
            Cb[q, a] = (coef[0, a] * tg[i] + coef[1, a]) * tg[i] + coef[2, a]
        q += 1
    # only what lies before the face (near the face only: a bend of 90 deg or more brings the
    # body's start beyond its plane)
    sel = np.empty(Cb.shape[0], dtype=np.bool_)
    for i in range(Cb.shape[0]):
        e0, e1, e2 = Cb[i, 0] - face[0], Cb[i, 1] - face[1], Cb[i, 2] - face[2]
        near = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2) < 2 * h + Lm
        sel[i] = (not near) or (e0 * v[0] + e1 * v[1] + e2 * v[2] < -0.25 * step)
    Cb = Cb[sel]
    if Cb.shape[0] < 2:
        return False, np.empty((0, 3))
    # the body resampled at equal arc length up to the face, then the magnet's axis
    n_m = max(2, int(np.ceil(Lm / step)) + 1)
    Cf = np.empty((Cb.shape[0] + 1, 3))
    Cf[:-1] = Cb
    Cf[-1] = face
    body = resample_nb(Cf, step)
    tm = linspace_nb(0.0, Lm, n_m)
    out = np.empty((body.shape[0] + n_m - 1, 3))
    out[: body.shape[0]] = body
    for i in range(1, n_m):
        for a in range(3):
            out[body.shape[0] + i - 1, a] = face[a] + tm[i] * v[a]
    return True, out
