"""Compiled inner loops of the tip refinement (pipeline/tip.py, pipeline/tip_kernels.py) and
the frame checks (pipeline/quality.py); the centerline's are in pipeline/centerline_kernels.py.

Why: each refinement iteration handles a few hundred outline points per camera, where NumPy's
per-call overhead (tens of small temporaries an iteration) cost more than the arithmetic
(issues 13/15: the chain's speed). Each kernel does the arithmetic of the NumPy code it
replaced, term by term in the same order, so the results agree to rounding (tests compare
them with the NumPy references kept beside them).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from calibration.camera import _project_nb


@njit(cache=True, nogil=True)
def pseudo_angle(dy, dx):
    """A number that increases with ``atan2(dy, dx)`` over (-pi, pi] (the same order, the
    same cut along -x) without its cost: dy / (|dx| + |dy|) on the right half, continued
    to -2..-1 and 1..2 on the left; 0 at the origin."""
    s = abs(dx) + abs(dy)
    if s == 0:
        return 0.0
    p = dy / s
    if dx >= 0:
        return p
    return 2.0 - p if dy >= 0 else -2.0 - p


@njit(cache=True, nogil=True)
def edge_distance_nb(pts, hull, cx0, cy0, ang, pseudo=False):
    """Signed distance (px, positive outside) of points (N, 2) to the convex polygon ``hull``
    (H, 2) ordered by increasing angle ``ang`` about (cx0, cy0): the nearest of the three edges
    about the point's angular sector, its index, the position on it (0..1) and its vector.
    ``pseudo``: ``ang`` holds :func:`pseudo_angle` values (the sectors are the same)."""
    n, H = pts.shape[0], hull.shape[0]
    dist = np.empty(n)
    edge = np.empty(n, np.int64)
    tt = np.empty(n)
    e_best = np.empty((n, 2))
    for i in range(n):
        px, py = pts[i, 0], pts[i, 1]
        if pseudo:
            k = np.searchsorted(ang, pseudo_angle(py - cy0, px - cx0)) - 1
        else:
            k = np.searchsorted(ang, np.arctan2(py - cy0, px - cx0)) - 1
        best, bj, bt, bwx, bwy = np.inf, 0, 0.0, 0.0, 0.0
        for o in (-1, 0, 1):
            c = (k + o) % H
            c1 = (c + 1) % H
            ex, ey = hull[c1, 0] - hull[c, 0], hull[c1, 1] - hull[c, 1]
            ee = max(ex * ex + ey * ey, 1e-300)
            wx, wy = px - hull[c, 0], py - hull[c, 1]
            t = min(max((wx * ex + wy * ey) / ee, 0.0), 1.0)
            dx, dy = wx - t * ex, wy - t * ey
            d2 = dx * dx + dy * dy
            if d2 < best:
                best, bj, bt, bwx, bwy = d2, c, t, wx, wy
        ex, ey = hull[(bj + 1) % H, 0] - hull[bj, 0], hull[(bj + 1) % H, 1] - hull[bj, 1]
        d = np.sqrt(best)
        # vertices by increasing angle (image y down): the inside is where cross(e, w) > 0
        dist[i] = -d if ex * bwy - ey * bwx > 0 else d
        edge[i], tt[i] = bj, bt
        e_best[i, 0], e_best[i, 1] = ex, ey
    return dist, edge, tt, e_best


@njit(cache=True, nogil=True)
def rim_image_nb(rim, Jw, axis_ends, T, K, dist, h):
    """The rim samples' pixels (m, 2), their Jacobian with respect to the pose (m, 2, 5) and
    the pixels of the magnet's axis ends (2, 2), from one projection of the rim, the rim moved
    by ``h`` m along each world axis (forward differences) and the axis ends. ``Jw`` (m, 3, 5)
    is the rim's world Jacobian."""
    m = rim.shape[0]
    P3 = np.empty((4 * m + 2, 3))
    for i in range(m):
        for a in range(3):
            P3[i, a] = rim[i, a]
            for j in range(3):
                P3[(j + 1) * m + i, a] = rim[i, a] + h if a == j else rim[i, a] + 0.0
    for a in range(3):
        P3[4 * m, a] = axis_ends[0, a]
        P3[4 * m + 1, a] = axis_ends[1, a]
    uv_all = _project_nb(P3, T, K, dist)
    uv = uv_all[:m].copy()
    Juv = np.empty((m, 2, 5))
    Jp = np.empty(3)
    for i in range(m):
        for a in range(2):
            for j in range(3):
                Jp[j] = (uv_all[(j + 1) * m + i, a] - uv[i, a]) / h
            for k in range(5):
                Juv[i, a, k] = Jp[0] * Jw[i, 0, k] + Jp[1] * Jw[i, 1, k] + Jp[2] * Jw[i, 2, k]
    return uv, Juv, uv_all[4 * m :].copy()


@njit(cache=True, nogil=True)
def _unit_basis(u):
    """pipeline/tip.py ``_basis``: two unit vectors completing unit u to a right-handed frame."""
    x, y, z = u[0], u[1], u[2]
    if abs(x) < 0.9:
        e1 = np.array([0.0, z, -y])
    else:
        e1 = np.array([-z, 0.0, x])
    e1 /= np.sqrt(e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2])
    a, b, c = e1[0], e1[1], e1[2]
    return e1, np.array([y * c - z * b, z * a - x * c, x * b - y * a])


@njit(cache=True, nogil=True)
def _rim(tip, u, r_scaled, length, cos_phi, sin_phi, out):
    """pipeline/tip.py ``_rim_world`` into ``out`` (2 n, 3): distal cap rim, then proximal."""
    e1, e2 = _unit_basis(u)
    n = cos_phi.shape[0]
    for i in range(n):
        for a in range(3):
            ring = r_scaled * (cos_phi[i] * e1[a] + sin_phi[i] * e2[a])
            out[i, a] = tip[a] + ring
            out[n + i, a] = (tip[a] - length * u[a]) + ring


@njit(cache=True, nogil=True)
def _pose(x, u0, e1, e2):
    u = u0 + x[3] * e1 + x[4] * e2
    return x[:3].copy(), u / np.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])


@njit(cache=True, nogil=True)
def rim_world_nb(x, u0, e1, e2, r_scaled, length, cos_phi, sin_phi, steps):
    """The rim samples (2 n, 3) of the pose ``x`` = [tip (3), tilts (2)] (tilts about the
    start axis u0 along e1, e2), their world Jacobian (2 n, 3, 5) (tip: identity; tilts:
    forward differences of ``steps``) and the axis ends (2, 3) (proximal, distal)."""
    m = 2 * cos_phi.shape[0]
    t, u = _pose(x, u0, e1, e2)
    rim = np.empty((m, 3))
    _rim(t, u, r_scaled, length, cos_phi, sin_phi, rim)
    Jw = np.zeros((m, 3, 5))
    for i in range(m):
        Jw[i, 0, 0] = Jw[i, 1, 1] = Jw[i, 2, 2] = 1.0
    rim_j = np.empty((m, 3))
    for j in (3, 4):
        xj = x.copy()
        xj[j] += steps[j]
        tj, uj = _pose(xj, u0, e1, e2)
        _rim(tj, uj, r_scaled, length, cos_phi, sin_phi, rim_j)
        for i in range(m):
            for a in range(3):
                Jw[i, a, j] = (rim_j[i, a] - rim[i, a]) / steps[j]
    ends = np.empty((2, 3))
    for a in range(3):
        ends[0, a] = t[a] - length * u[a]
        ends[1, a] = t[a]
    return rim, Jw, ends, t, u


@njit(cache=True, nogil=True)
def camera_rows_nb(P, uv, hull_idx, Juv, a_img, gate, n_rim):
    """:func:`camera_rows_pos_nb` with the kept points' order along the outline (their
    positions' stable argsort) in place of the positions."""
    d, nrm, Jn, pos, pk, keep_gate = camera_rows_pos_nb(P, uv, hull_idx, Juv, a_img, gate, n_rim)
    return d, nrm, Jn, np.argsort(pos, kind="mergesort"), pk, keep_gate


@njit(cache=True, nogil=True)
def camera_rows_pos_nb(P, uv, hull_idx, Juv, a_img, gate, n_rim):
    """One camera's Gauss-Newton rows of the tip refinement (pipeline/tip.py).

    ``uv`` (2 n_rim, 2): the rim's pixels, ``hull_idx``: their convex hull's vertices (any
    order), ``Juv`` (2 n_rim, 2, 5) their Jacobian, ``a_img`` (2, 2) the axis ends' pixels.
    The hull is ordered by angle about its vertices' mean; the outline points ``P`` (N, 2)
    within ``gate`` px of it are ``keep_gate``, and of those the magnet's (``keep``) lie
    beyond 0.35 of the image axis from its proximal end (unless the view is nearly end-on:
    axis shorter than half the cap's image), where the body's outline joins. Returns, for the
    kept points: residuals d, nearest hull edge, position on it s, outward unit normals,
    Jacobian rows ``-n . ((1 - s) da/dx + s db/dx)`` (N, 5) of the edge's ends a, b, their
    positions along the outline (edge + s), the kept points, then ``keep_gate``."""
    H = hull_idx.shape[0]
    cx0, cy0 = 0.0, 0.0
    for k in range(H):
        cx0 += uv[hull_idx[k], 0]
        cy0 += uv[hull_idx[k], 1]
    cx0, cy0 = cx0 / H, cy0 / H
    ang_raw = np.empty(H)
    for k in range(H):
        # why a pseudo-angle: it orders the vertices and finds a point's sector as atan2
        # does, at a tenth of its cost (the loop calls it for every outline point)
        ang_raw[k] = pseudo_angle(uv[hull_idx[k], 1] - cy0, uv[hull_idx[k], 0] - cx0)
    order = np.argsort(ang_raw)
    hidx = np.empty(H, np.int64)
    ang = np.empty(H)
    hull = np.empty((H, 2))
    for k in range(H):
        hidx[k] = hull_idx[order[k]]
        ang[k] = ang_raw[order[k]]
        hull[k, 0], hull[k, 1] = uv[hidx[k], 0], uv[hidx[k], 1]
    axx, axy = a_img[1, 0] - a_img[0, 0], a_img[1, 1] - a_img[0, 1]
    ax_len = np.sqrt(axx * axx + axy * axy)
    cpx, cpy = uv[0, 0] - uv[n_rim // 2, 0], uv[0, 1] - uv[n_rim // 2, 1]
    cap_px = 0.5 * np.sqrt(cpx * cpx + cpy * cpy)
    cut = ax_len > cap_px
    dx_ax, dy_ax = (axx / ax_len, axy / ax_len) if cut else (0.0, 0.0)
    d_all, edge_all, s_all, e_all = edge_distance_nb(P, hull, cx0, cy0, ang, True)
    n = P.shape[0]
    keep_gate = np.empty(n, np.bool_)
    keep = np.empty(n, np.bool_)
    nk = 0
    for i in range(n):
        keep_gate[i] = abs(d_all[i]) <= gate
        keep[i] = keep_gate[i]
        if cut and keep[i]:
            along = (P[i, 0] - a_img[0, 0]) * dx_ax + (P[i, 1] - a_img[0, 1]) * dy_ax
            keep[i] = along > 0.35 * ax_len
        if keep[i]:
            nk += 1
    d = np.empty(nk)
    pos = np.empty(nk)
    nrm = np.empty((nk, 2))
    Jn = np.empty((nk, 5))
    pk = np.empty((nk, 2))
    q = 0
    for i in range(n):
        if not keep[i]:
            continue
        d[q] = d_all[i]
        pos[q] = edge_all[i] + s_all[i]
        pk[q, 0], pk[q, 1] = P[i, 0], P[i, 1]
        nx, ny = e_all[i, 1], -e_all[i, 0]
        ln = max(np.sqrt(nx * nx + ny * ny), 1e-300)
        nx, ny = nx / ln, ny / ln
        nrm[q, 0], nrm[q, 1] = nx, ny
        ia, ib = hidx[edge_all[i]], hidx[(edge_all[i] + 1) % H]
        w0, w1 = 1.0 - s_all[i], s_all[i]
        for k in range(5):
            dq0 = w0 * Juv[ia, 0, k] + w1 * Juv[ib, 0, k]
            dq1 = w0 * Juv[ia, 1, k] + w1 * Juv[ib, 1, k]
            Jn[q, k] = -(nx * dq0 + ny * dq1)
        q += 1
    return d, nrm, Jn, pos, pk, keep_gate


@njit(cache=True, nogil=True)
def mask_box_nb(m64):
    """``cv2.boundingRect`` (x, y, w, h) of a bool mask's True pixels, the mask given as its
    rows' bytes read eight at a time (H, W / 8) uint64 (little-endian: byte b of word k is
    pixel 8 k + b); (0, 0, 0, 0) when empty. Why: boundingRect scans the 2.4 Mpx mask pixel
    by pixel (~0.3 ms); words of eight empty pixels are skipped at once (~8x less)."""
    H, n = m64.shape
    y0, y1 = -1, -1
    cols = np.zeros(n, np.uint64)
    for y in range(H):
        r = np.uint64(0)
        for k in range(n):
            r |= m64[y, k]
        if r != np.uint64(0):
            if y0 < 0:
                y0 = y
            y1 = y
            for k in range(n):
                cols[k] |= m64[y, k]
    if y0 < 0:
        return 0, 0, 0, 0
    k0, k1 = 0, n - 1
    while cols[k0] == np.uint64(0):
        k0 += 1
    while cols[k1] == np.uint64(0):
        k1 -= 1
    b0, b1 = 0, 7
    while (cols[k0] >> np.uint64(8 * b0)) & np.uint64(0xFF) == np.uint64(0):
        b0 += 1
    while (cols[k1] >> np.uint64(8 * b1)) & np.uint64(0xFF) == np.uint64(0):
        b1 -= 1
    x0, x1 = 8 * k0 + b0, 8 * k1 + b1
    return x0, y0, x1 - x0 + 1, y1 - y0 + 1


@njit(cache=True, nogil=True)
def unexplained_nb(m8, tube, x0, y0):
    """(mask pixels, of those the ones off the drawn tube) in the tube's box at (x0, y0) of a
    mask given as its bytes ``m8``: the counts of pipeline/quality.py ``reprojection``, in
    one pass without the box's temporaries."""
    h, w = tube.shape
    n_mask, n_off = 0, 0
    for y in range(h):
        row, t = m8[y0 + y, x0 : x0 + w], tube[y]
        # why branch-free, row sums: the compiler vectorises them (a branch a pixel did not,
        # ~1 ns a pixel of a ~700 x 150 px box)
        a, b = 0, 0
        for x in range(w):
            m = np.int64(row[x] != 0)
            a += m
            b += m & np.int64(t[x] == 0)
        n_mask += a
        n_off += b
    return n_mask, n_off


@njit(cache=True, nogil=True)
def reproject_nb(C, T_cam, K, dist, m8, magnet_length):
    """The centerline samples C (n, 3) projected (pixels (n, 2), NaN behind the camera),
    how many of them land on the mask ``m8`` (H, W) (nearest pixel), the first magnet
    sample k (the magnet is the last ``magnet_length`` m of arc) and the nearest depths (m,
    inf when none is in front) of the body's samples 0..k and the magnet's k-1..n-1: the
    figures of pipeline/quality.py ``reprojection`` before it draws the tube."""
    n = C.shape[0]
    uv = _project_nb(C, T_cam, K, dist)
    H, W = m8.shape
    on = 0
    for i in range(n):
        if np.isfinite(uv[i, 0]) and np.isfinite(uv[i, 1]):
            iu, iv = np.int64(np.rint(uv[i, 0])), np.int64(np.rint(uv[i, 1]))
            if iu >= 0 and iu < W and iv >= 0 and iv < H and m8[iv, iu] != 0:
                on += 1
    s = np.zeros(n)
    for i in range(1, n):
        dx, dy, dz = C[i, 0] - C[i - 1, 0], C[i, 1] - C[i - 1, 1], C[i, 2] - C[i - 1, 2]
        s[i] = s[i - 1] + np.sqrt(dx * dx + dy * dy + dz * dz)
    k = np.searchsorted(s, s[n - 1] - magnet_length)
    z_body, z_mag = np.inf, np.inf
    for i in range(n):
        z = C[i, 0] * T_cam[2, 0] + C[i, 1] * T_cam[2, 1] + C[i, 2] * T_cam[2, 2] + T_cam[2, 3]
        if z > 0:
            if i < k + 1:
                z_body = min(z_body, z)
            if i >= max(k - 1, 0):
                z_mag = min(z_mag, z)
    return uv, on, k, z_body, z_mag


@njit(cache=True, nogil=True)
def polyline_points_nb(uv, lo, hi, x0, y0):
    """The finite pixels of ``uv[lo:hi]`` (n, 2) moved to a box's corner (x0, y0) and scaled
    by 16, rounded (half to even), as int32 (m, 1, 2): a part of the centerline for
    ``cv2.polylines(..., shift=4)`` (pipeline/quality.py), its arithmetic as NumPy's
    ``np.rint((uv[sel] - [x0, y0]) * 16).astype(np.int32)``."""
    m = 0
    for i in range(lo, hi):
        if np.isfinite(uv[i, 0]) and np.isfinite(uv[i, 1]):
            m += 1
    out = np.empty((m, 1, 2), np.int32)
    q = 0
    for i in range(lo, hi):
        if np.isfinite(uv[i, 0]) and np.isfinite(uv[i, 1]):
            out[q, 0, 0] = np.int32(np.rint((uv[i, 0] - x0) * 16))
            out[q, 0, 1] = np.int32(np.rint((uv[i, 1] - y0) * 16))
            q += 1
    return out
