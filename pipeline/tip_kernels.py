"""The tip refinement's Gauss-Newton loop compiled (pipeline/tip.py ``refine_tip``).

Why: the loop ran ~10 iterations a frame, each ~30 NumPy calls and two OpenCV hulls per
camera in Python, which cost more than its arithmetic (issues 13/15: the chain's speed). This
is the same loop (gates, their narrowing, the per-camera reweighting at the last gate, the
normal equations of the five pose parameters) as the Python one kept in pipeline/tip.py
(which still runs the optional per-view dilation, ``fit_dilation``), with the rim's convex
hull computed here (Andrew's monotone chain on the rim pixels rounded to float32, as
``cv2.convexHull`` is given them: the same vertices). tests/test_tip.py compares the two.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from calibration.camera import _project_nb
from pipeline.refine_kernels import camera_rows_pos_nb, rim_world_nb
from pipeline.uncertainty import _correlation_time_nb


@njit(cache=True, nogil=True)
def _cross(o, a, b, P):
    return (P[a, 0] - P[o, 0]) * (P[b, 1] - P[o, 1]) - (P[a, 1] - P[o, 1]) * (P[b, 0] - P[o, 0])


@njit(cache=True, nogil=True)
def convex_hull_nb(uv):
    """Indices of the convex hull's vertices (counter-clockwise in x right, y up) of points
    (m, 2), rounded to float32 first (as cv2.convexHull is given them); points on an edge
    are not vertices. Differences and products of float32 values are exact in float64, so
    the orientation tests are exact."""
    m = uv.shape[0]
    P = np.empty((m, 2))
    for i in range(m):
        P[i, 0] = np.float64(np.float32(uv[i, 0]))
        P[i, 1] = np.float64(np.float32(uv[i, 1]))
    # by x, then y (a stable sort by x of the points sorted by y)
    by_y = np.argsort(P[:, 1], kind="mergesort")
    order = by_y[np.argsort(P[by_y, 0], kind="mergesort")]
    hull = np.empty(2 * m + 1, np.int64)
    k = 0
    for i in range(m):  # lower chain
        p = order[i]
        while k >= 2 and _cross(hull[k - 2], hull[k - 1], p, P) <= 0:
            k -= 1
        hull[k] = p
        k += 1
    lo = k + 1
    for i in range(m - 2, -1, -1):  # upper chain
        p = order[i]
        while k >= lo and _cross(hull[k - 2], hull[k - 1], p, P) <= 0:
            k -= 1
        hull[k] = p
        k += 1
    return hull[: max(k - 1, 1)].copy()


@njit(cache=True, nogil=True)
def _rim_image_hull_nb(rim, Jw, axis_ends, T, K, dist, h):
    """pipeline/refine_kernels.py ``rim_image_nb`` and the hull of the rim's pixels, with
    the Jacobian rows of the hull's vertices only (the rows are used there alone): the rim
    and the axis ends projected, the hull, then the hull vertices moved by ``h`` m along each
    world axis (forward differences). Why: ~60 % of the rim samples are not hull vertices,
    and their three moved projections a camera and iteration were spent for nothing; each
    point is projected on its own, so the values are rim_image_nb's."""
    m = rim.shape[0]
    P = np.empty((m + 2, 3))
    for i in range(m):
        for a in range(3):
            P[i, a] = rim[i, a]
    for a in range(3):
        P[m, a] = axis_ends[0, a]
        P[m + 1, a] = axis_ends[1, a]
    uv_all = _project_nb(P, T, K, dist)
    uv = uv_all[:m].copy()
    hidx = convex_hull_nb(uv)
    nh = hidx.shape[0]
    P3 = np.empty((3 * nh, 3))
    for q in range(nh):
        i = hidx[q]
        for j in range(3):
            for a in range(3):
                P3[j * nh + q, a] = rim[i, a] + h if a == j else rim[i, a] + 0.0
    uv3 = _project_nb(P3, T, K, dist)
    Juv = np.zeros((m, 2, 5))
    Jp = np.empty(3)
    for q in range(nh):
        i = hidx[q]
        for a in range(2):
            for j in range(3):
                Jp[j] = (uv3[j * nh + q, a] - uv[i, a]) / h
            for k in range(5):
                Juv[i, a, k] = Jp[0] * Jw[i, 0, k] + Jp[1] * Jw[i, 1, k] + Jp[2] * Jw[i, 2, k]
    return uv, Juv, uv_all[m:].copy(), hidx


@njit(cache=True, nogil=True)
def _point_variance_nb(r):
    """pipeline/tip.py ``_point_variance``: the residuals' mean square (floored at 1e-4 px^2)
    times their correlation time along the outline."""
    s = 0.0
    for i in range(r.size):
        s += r[i] * r[i]
    return max(s / r.size, 1e-4) * _correlation_time_nb(r, 30, 0.05)


@njit(cache=True, nogil=True)
def tip_gauss_newton_nb(
    x,
    u0,
    e1,
    e2,
    r_scaled,
    length,
    cos_phi,
    sin_phi,
    steps,
    h_world,
    Ts,
    Ks,
    dists,
    pts_all,
    pts_off,
    gate_px,
    iterations,
    min_points,
    gate_settle_m,
    reweight,
):
    """The loop of pipeline/tip.py ``refine_tip`` (without the per-view dilation).

    Cameras c = 0..C-1: poses ``Ts`` (C, 4, 4), intrinsics ``Ks`` (C, 3, 3), distortions
    ``dists`` (C, 5); their outline points are ``pts_all[pts_off[c]:pts_off[c + 1]]``.
    Returns (status, x, it, converged, cnt, d, Jn, nrm, along, P_kept, (bad_cam, bad_count,
    bad_gate)): ``status`` 0, or 1 (camera ``bad_cam`` had ``bad_count`` points within
    ``bad_gate`` px), or 2 (singular normal equations); per camera c the last iteration's
    ``cnt[c]`` kept points occupy rows ``pts_off[c]:pts_off[c] + cnt[c]`` of d, Jn (.., 5),
    nrm (.., 2), along (their order along the outline, local indices) and P_kept (.., 2).
    """
    C = Ts.shape[0]
    N = pts_all.shape[0]
    n_rim = cos_phi.shape[0]
    active = np.ones(N, np.bool_)
    d_buf = np.empty(N)
    Jn_buf = np.empty((N, 5))
    nrm_buf = np.empty((N, 2))
    along_buf = np.empty(N, np.int64)
    pos_buf = np.empty(N)
    Pk_buf = np.empty((N, 2))
    cnt = np.zeros(C, np.int64)
    weight = np.ones(C)
    D = np.array([1.0, 1.0, 1.0, 1.0 / length, 1.0 / length])
    n_gates = gate_px.shape[0]
    g, at_gate = 0, 0
    converged = False
    it = 0
    for it in range(1, iterations + 1):
        gate = gate_px[g]
        rim, Jw, axis_ends, _, _ = rim_world_nb(
            x, u0, e1, e2, r_scaled, length, cos_phi, sin_phi, steps
        )
        A = np.zeros((5, 5))
        rhs = np.zeros(5)
        for c in range(C):
            uv, Juv, a_img, hidx = _rim_image_hull_nb(
                rim, Jw, axis_ends, Ts[c], Ks[c], dists[c], h_world
            )
            o0, o1 = pts_off[c], pts_off[c + 1]
            n_act = 0
            for i in range(o0, o1):
                if active[i]:
                    n_act += 1
            P = np.empty((n_act, 2))
            idx = np.empty(n_act, np.int64)
            q = 0
            for i in range(o0, o1):
                if active[i]:
                    P[q, 0], P[q, 1] = pts_all[i, 0], pts_all[i, 1]
                    idx[q] = i
                    q += 1
            # the points' positions along the outline; their order (an argsort) only where
            # it is used: the reweighting below and the last iteration's output (why: it was
            # sorted every camera and iteration)
            d, nrm, Jn, pos, P_kept, keep_gate = camera_rows_pos_nb(
                P, uv, hidx, Juv, a_img, gate, n_rim
            )
            if d.size < min_points:
                bad = (c, d.size, gate)
                return 1, x, it, converged, cnt, d_buf, Jn_buf, nrm_buf, along_buf, Pk_buf, bad
            # gates shrink: points outside this one are not looked at again
            for q in range(n_act):
                active[idx[q]] = keep_gate[q]
            m = d.size
            cnt[c] = m
            d_buf[o0 : o0 + m] = d
            Jn_buf[o0 : o0 + m] = Jn
            nrm_buf[o0 : o0 + m] = nrm
            pos_buf[o0 : o0 + m] = pos
            Pk_buf[o0 : o0 + m] = P_kept
            if reweight and g == n_gates - 1 and at_gate < 2:
                # at the last gate the points are the magnet's: each camera weighed by its own
                # misfit (iteratively reweighted least squares)
                weight[c] = 1.0 / _point_variance_nb(d[np.argsort(pos, kind="mergesort")])
            sw = np.sqrt(weight[c])
            # normal equations of the rows sw J D (tilt columns scaled to metres at the
            # magnet's length) and residuals sw d
            jd = np.empty(5)
            for r in range(m):
                f = sw * d[r]
                for i in range(5):
                    jd[i] = (sw * Jn[r, i]) * D[i]
                for i in range(5):
                    rhs[i] -= jd[i] * f
                    for j in range(i, 5):  # the lower half mirrored below (the same products)
                        A[i, j] += jd[i] * jd[j]
        for i in range(5):
            for j in range(i):
                A[i, j] = A[j, i]
        try:
            sol = np.linalg.solve(A, rhs)
        except Exception:  # numba: a singular system
            bad = (-1, 0, gate)
            return 2, x, it, converged, cnt, d_buf, Jn_buf, nrm_buf, along_buf, Pk_buf, bad
        delta = D * sol
        x = x + delta
        s3 = np.sqrt(delta[0] * delta[0] + delta[1] * delta[1] + delta[2] * delta[2])
        s2 = np.sqrt(delta[3] * delta[3] + delta[4] * delta[4]) * length
        step_m = max(s3, s2)
        at_gate += 1
        if g == n_gates - 1:
            if step_m < 2e-6:
                converged = True
                break
        # a wide gate holds until the pose has settled (the start may be millimetres off):
        # then the next, narrower one rejects the body's and the phantom's outline
        elif step_m < gate_settle_m or at_gate >= 4:
            g, at_gate = g + 1, 0
    for c in range(C):  # the last iteration's points in their order along the outline
        o0 = pts_off[c]
        along_buf[o0 : o0 + cnt[c]] = np.argsort(pos_buf[o0 : o0 + cnt[c]], kind="mergesort")
    bad = (-1, 0, 0.0)
    return 0, x, it, converged, cnt, d_buf, Jn_buf, nrm_buf, along_buf, Pk_buf, bad


@njit(cache=True, nogil=True)
def cracks_words_nb(m64, m64_next, x0, y0, x1, y1):
    """pipeline/tip.py ``_cracks`` of a 0/1 mask (H, W) given as its rows' bytes read eight
    at a time: ``m64`` (H, W / 8) uint64 (little-endian: byte b of word k is pixel 8 k + b)
    and ``m64_next`` (H, W / 8 - 1) the same rows one pixel on (byte b of word k is pixel
    8 k + b + 1); ROI [x0, x1) x [y0, y1) (non-empty, inside the mask). The crack midpoints
    between horizontal neighbours row by row, then those between vertical ones: the same
    points in the same order as the byte loop (``_cracks_nb``).

    Why: the byte loop compared every pixel pair of the ROI four times (~1.8 ns a pixel, 0.35
    ms a frame for the tip's and the body's ROIs of two cameras). The XOR of a word and its
    right-hand (or lower) neighbour's is zero where no crack is, which is almost everywhere
    in a thin tube's box: one pass keeps the few nonzero words, a second reads their bytes
    (~4.5x less)."""
    n_w = m64.shape[1]
    k_lo, k_hi = x0 // 8, (x1 - 1) // 8 + 1
    k_next = min(k_hi, n_w - 1)  # words with a one-pixel-on twin (not a row's last)
    cap = 2 * (y1 - y0) * (k_hi - k_lo)
    pos = np.empty(cap, np.int64)
    tw = np.empty(cap, np.uint64)
    q = 0
    for y in range(y0, y1):  # horizontal neighbours
        for k in range(k_lo, k_next):
            t = m64[y, k] ^ m64_next[y, k]
            if t != np.uint64(0):
                pos[q], tw[q] = y * n_w + k, t
                q += 1
        if k_next < k_hi:  # the row's last word: its last pixel has no right neighbour
            w = m64[y, n_w - 1]
            t = w ^ (w >> np.uint64(8))
            if t != np.uint64(0):
                pos[q], tw[q] = y * n_w + n_w - 1, t
                q += 1
    q_h = q
    for y in range(y0, y1 - 1):  # vertical neighbours
        for k in range(k_lo, k_hi):
            t = m64[y, k] ^ m64[y + 1, k]
            if t != np.uint64(0):
                pos[q], tw[q] = y * n_w + k, t
                q += 1
    out = np.empty((8 * q, 2))
    i = 0
    x0f, y0f = float(x0), float(y0)
    for j in range(q):
        t = tw[j]
        y, k = pos[j] // n_w, pos[j] % n_w
        horizontal = j < q_h
        # a horizontal crack needs both pixels x, x + 1 in the ROI
        hi = x1 - 1 if horizontal else x1
        dx, dy = (0.5, 0.0) if horizontal else (0.0, 0.5)
        for b in range(8):
            if (t >> np.uint64(8 * b)) & np.uint64(0xFF) != np.uint64(0):
                x = 8 * k + b
                if x >= x0 and x < hi:
                    # the byte loop's arithmetic: (local x + 0.5) + x0, (local y + 0) + y0
                    out[i, 0] = (x - x0) + dx + x0f
                    out[i, 1] = (y - y0) + dy + y0f
                    i += 1
    return out[:i]


@njit(cache=True, nogil=True)
def similarity_part_nb(pts, nrm, r):
    """pipeline/tip.py ``_similarity_part`` compiled (the same least squares by LAPACK's
    gelsd, NumPy's default cut-off of small singular values): the part of the residuals r
    (N,) px that a small shift and turn of the image about the points' centroid explain,
    only a shift where the normals do not turn round the outline. Why: ~12 NumPy calls a
    camera (~70 us) for a 3-parameter fit."""
    n = nrm.shape[0]
    g00, g01, g11 = 0.0, 0.0, 0.0
    for i in range(n):
        g00 += nrm[i, 0] * nrm[i, 0]
        g01 += nrm[i, 0] * nrm[i, 1]
        g11 += nrm[i, 1] * nrm[i, 1]
    s = max(n, 1)
    G = np.array([[g00 / s, g01 / s], [g01 / s, g11 / s]])
    if np.linalg.eigvalsh(G)[0] < 0.1:
        A = np.ascontiguousarray(nrm)
    else:
        cx, cy = 0.0, 0.0
        for i in range(n):
            cx += pts[i, 0]
            cy += pts[i, 1]
        cx, cy = cx / n, cy / n
        A = np.empty((n, 3))
        for i in range(n):
            A[i, 0], A[i, 1] = nrm[i, 0], nrm[i, 1]
            A[i, 2] = nrm[i, 1] * (pts[i, 0] - cx) - nrm[i, 0] * (pts[i, 1] - cy)
    coef = np.linalg.lstsq(A, r, rcond=np.finfo(np.float64).eps * max(A.shape[0], A.shape[1]))[0]
    return A @ coef
