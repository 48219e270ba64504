"""Filtering of a carved cloud: crop, outliers, the catheter's cluster, phantom trimming.

1. Crop to the workspace box (a NumPy box test on the points).
2. Outliers. A cloud carved on a voxel grid has no isolated outliers, only small blobs of
   voxels whose projections fall in both masks' noise: the 26-connected components of the
   voxel indices (``Cloud.indices``; a compiled union-find over the occupied voxels, ~0.1 ms
   for 4k voxels, labelled as scipy.ndimage.label labels the dense sub-box holding the cloud)
   smaller than ``min_component_voxels`` are dropped. Open3D's
   statistical outlier removal (~12 ms for 4k points: a KD-tree and k neighbours per point)
   stays available (``outlier_method="statistical"``) for clouds that do not come from a grid.
3. Clusters: components of blocks ``cluster_eps_m / 2`` wide (pieces closer than about
   ``cluster_eps_m`` join, as radius neighbours would join them) or Open3D's DBSCAN; the
   catheter is the cluster that reaches the base (the inserter at the origin of
   ``T_world_base``), else the largest.
4. Phantom volume. Two views leave every voxel whose projections fall in both silhouettes:
   around a tube seen from above and from the side that is a square prism round the disc
   (4/pi - 1 = 27% more volume), and where two parts of a strongly bent body cross in the two
   views, ghost blocks as thick as the body and attached to it. The catheter is a tube of
   known radius round a centerline, and the centerline is found by following the body from
   the base by continuity (:func:`_track_centerline`): each step's centre is the mean of the
   cross-section one step ahead; a section wider than the two-view square round the tube
   holds a ghost block, and there the centre is the local mode of a kernel of the body's
   radius started from the prediction, with the turn per step bounded. Every point farther
   from the track than the body radius plus ``trim_margin_voxels`` voxels is dropped; the
   magnet (rigid, straight) continues the body's end tangent and keeps a cylinder of its
   radius plus ``magnet_margin_voxels``. ``centerline_method="geodesic"`` keeps the earlier
   centerline (medians of slabs of geodesic distance from the base), which ghost blocks pull
   off the body, and keeps the magnet as carved.
   :func:`phantom_fraction` measures what is left against a true centerline.
5. Optional voxel downsampling (Open3D).

Open3D remains where it is the right tool: voxel downsampling, DBSCAN and statistical
outlier removal of general (non-grid) clouds. On a carved grid the connectivity of voxel
indices answers the same questions exactly and an order of magnitude faster. The track, its
distances and the components run compiled (numba); their NumPy/SciPy versions stay as the
references the tests compare them with.
"""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d
from numba import njit
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from pipeline.config import FilteringConfig
from pipeline.fitting.kernels_centerline import nearest_sample_nb
from pipeline.types import Catheter, Cloud

_T_DEFAULT = np.array([[0.0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1]])


def _pcd(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def tube_distance(
    points_world: np.ndarray, centerline_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Distance (m) of every point to a polyline centerline and the arc length of its foot point."""
    C = np.asarray(centerline_world, dtype=np.float64)
    seg = np.diff(C, axis=0)
    L = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(L)])
    # dense samples, then the exact foot on the two segments around the nearest sample
    step = max(L.mean() / 4, 1e-6) if L.size else 1e-6
    s = np.arange(0.0, cum[-1] + step, step)
    i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, max(L.size - 1, 0))
    S = C[i] + (s - cum[i])[:, None] * (seg[i] / np.maximum(L[i], 1e-300)[:, None])
    _, j = cKDTree(S).query(points_world)
    k = i[j]
    best_d = np.full(len(points_world), np.inf)
    best_s = np.zeros(len(points_world))
    for off in (-1, 0, 1):
        kk = np.clip(k + off, 0, L.size - 1)
        a, ab = C[kk], seg[kk]
        t = np.clip(
            np.einsum("ij,ij->i", points_world - a, ab) / np.maximum(L[kk] ** 2, 1e-300), 0, 1
        )
        d = np.linalg.norm(points_world - (a + t[:, None] * ab), axis=1)
        better = d < best_d
        best_d[better] = d[better]
        best_s[better] = cum[kk][better] + t[better] * L[kk][better]
    return best_d, best_s


def _track_distance(P: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`tube_distance` for a track of evenly spaced centres (spacing ~ one step): the
    foot point lies on one of the two segments at the nearest centre, so no dense samples."""
    seg = np.diff(C, axis=0)
    L2 = np.maximum(np.einsum("ij,ij->i", seg, seg), 1e-300)
    cum = np.concatenate([[0.0], np.cumsum(np.sqrt(L2))])
    j = cKDTree(C).query(P)[1]
    best_d = np.full(len(P), np.inf)
    best_s = np.zeros(len(P))
    for k in (np.maximum(j - 1, 0), np.minimum(j, len(seg) - 1)):
        t = np.clip(np.einsum("ij,ij->i", P - C[k], seg[k]) / L2[k], 0.0, 1.0)
        r = P - C[k] - t[:, None] * seg[k]
        d = np.sqrt(np.einsum("ij,ij->i", r, r))
        better = d < best_d
        best_d[better] = d[better]
        best_s[better] = (cum[k] + t * (cum[k + 1] - cum[k]))[better]
    return best_d, best_s


def phantom_fraction(
    points_world: np.ndarray,
    centerline_world: np.ndarray,
    body_radius_m: float,
    magnet_radius_m: float = 0.0,
    magnet_length_m: float = 0.0,
    tol_m: float = 0.0,
) -> float:
    """Share of points farther from the true centerline than the true radius plus ``tol_m``."""
    P = np.asarray(points_world, dtype=np.float64)
    if P.shape[0] == 0:
        return float("nan")
    d, s = tube_distance(P, centerline_world)
    total = np.linalg.norm(np.diff(centerline_world, axis=0), axis=1).sum()
    r = np.where(s >= total - magnet_length_m, max(magnet_radius_m, body_radius_m), body_radius_m)
    return float(np.mean(d > r + tol_m))


_N26 = np.ones((3, 3, 3), dtype=bool)  # 26-neighbourhood of a voxel


def _grid_indices(P: np.ndarray, cloud: Cloud, idx: np.ndarray, voxel: float) -> np.ndarray:
    """Integer voxel coordinates (N, 3) of the points ``idx``: the carver's, else rounded."""
    if cloud.indices is not None and len(cloud.indices) == len(P):
        return np.asarray(cloud.indices, dtype=np.int64)[idx]
    # points are voxel centres: round (a floor would split cells at float noise)
    if cloud.lo_m is None:
        return np.rint((P[idx] - P[idx].min(axis=0)) / voxel).astype(np.int64)
    lo = np.asarray(cloud.lo_m, dtype=np.float64)
    return np.rint((P[idx] - lo) / voxel - 0.5).astype(np.int64)


def _components(ijk: np.ndarray, block: int = 1) -> np.ndarray:
    """Labels (0..n-1) of the 26-connected components of voxels ``ijk`` (N, 3).

    ``block`` > 1 labels blocks of block^3 voxels instead, which joins pieces separated by gaps
    of up to ``block`` voxels. Union-find over the occupied cells (:func:`_components_nb`,
    ~0.1 ms for 4k voxels); labels numbered as scipy.ndimage.label numbers them on the dense
    sub-box that holds the cloud (:func:`_components_dense`, the reference, ~0.6 ms).
    """
    q = (ijk - ijk.min(axis=0)) // block
    return _components_nb(np.ascontiguousarray(q, dtype=np.int64))


def _components_dense(ijk: np.ndarray, block: int = 1) -> np.ndarray:
    """:func:`_components` by scipy.ndimage.label on the dense sub-box (the reference)."""
    q = (ijk - ijk.min(axis=0)) // block
    occ = np.zeros(tuple(q.max(axis=0) + 1), dtype=bool)
    occ[q[:, 0], q[:, 1], q[:, 2]] = True
    lab, _ = ndimage.label(occ, structure=_N26)
    return lab[q[:, 0], q[:, 1], q[:, 2]] - 1


def _track_centerline(
    P: np.ndarray,
    start: np.ndarray,
    direction: np.ndarray,
    step: float,
    kernel_m: float,
    max_turn_rad: float,
    body_length_m: float = np.inf,
    length_m: float = np.inf,
    section_m: float = 0.0,
    magnet_section_m: float = 0.0,
) -> np.ndarray | None:
    """Centerline of a tube-shaped cloud followed from the base by continuity.

    Each step predicts the next centre one ``step`` ahead along the current direction and moves
    it to the mean of the points within ``kernel_m`` of it (a few mean-shift iterations). A tube's
    cross-section, and the two-view hull's square prism round it, are symmetric about the
    axis, so the mean sits on the axis; a ghost block (where the strips of two body parts
    cross in the two views) that is attached to the body lies outside the kernel once the
    kernel is centred, and the prediction keeps the track on the body through it rather than
    sliding into the block, as the slab medians of a geodesic distance did. The turn per step
    is bounded by ``max_turn_rad`` (the tightest bend the catheter can take over a step).
    Past ``body_length_m`` of track the magnet, rigid and straight, is followed without turning
    (inside its wide cross-section the kernel has no walls to centre on), and the track stops
    at ``length_m`` or where the points end.
    """
    tree = cKDTree(P)
    c = np.asarray(start, dtype=np.float64)
    u = np.asarray(direction, dtype=np.float64)
    u = u / np.linalg.norm(u)
    # the first centre is the base itself: T_world_base's origin is the centre of the
    # catheter's base section (DESIGN.md), exact where a slab mean could hold ghost volume
    if len(tree.query_ball_point(c, 2 * kernel_m)) < 2:
        return None
    out = [c]
    cos_max, sin_max = math.cos(max_turn_rad), math.sin(max_turn_rad)
    tol2 = (0.02 * kernel_m) ** 2  # mean shift converged
    half = step / 2
    section2 = section_m**2
    reach = math.hypot(section_m + step, half)  # holds the section of a centre a step off
    s = 0.0
    straight = False
    for _ in range(4096):
        if s + step > length_m:
            break
        if s >= body_length_m - step and not straight:
            # the magnet continues the body's end tangent: a quadratic through the last few
            # centres (one step's direction carries the mean shift's noise, ~0.1 voxel/step)
            straight = True
            k = min(len(out), 6)
            if k >= 3:
                t = np.arange(-k + 1, 1, dtype=np.float64) * step
                coef = np.polyfit(t, np.array(out[-k:]), 2)
                u = coef[1] / max(np.linalg.norm(coef[1]), 1e-12)
        p = c + step * u
        if straight:  # the magnet: straight on while there are points
            if len(tree.query_ball_point(p, kernel_m, return_sorted=False)) < 3:
                break
            if magnet_section_m > 0:
                # centred on the magnet's own section (its hull is symmetric about its axis
                # to first order), turning little: the magnet is straight
                nb = tree.query_ball_point(p, math.hypot(magnet_section_m, half))
                Q = P[nb] - p
                a = Q @ u
                Q -= a[:, None] * u
                r2 = np.einsum("ij,ij->i", Q, Q)
                sel = (np.abs(a) <= half) & (r2 <= magnet_section_m**2)
                if sel.sum() >= 3:
                    p = p + Q[sel].mean(axis=0)
            c = p
            s += step
            out.append(c)
            continue
        n_nb = 0
        ghost = section_m <= 0
        if not ghost:
            # the cross-section one step ahead: a slab across the track. A clean two-view
            # section (the square prism round the tube) lies within section_m of its centre,
            # and its mean is the centre; points beyond it are a ghost block attached to the
            # body, and the section's centre is then found by the small kernel below. The
            # slab's mean does not depend on where across the track the prediction was, so
            # one query within reach of the prediction finds it.
            nb = tree.query_ball_point(p, reach, return_sorted=False)
            Q = P[nb] - p
            a = Q @ u
            slab = np.abs(a) <= half
            n_nb = int(slab.sum())
            if n_nb >= 3:
                Q = Q[slab] - a[slab, None] * u
                m = Q.sum(axis=0) / n_nb
                # wider than the clean section round the prediction or round the mean: ghost
                ghost = np.einsum("ij,ij->i", Q, Q).max() > section2
                if not ghost and m @ m >= tol2:
                    Q -= m
                    ghost = np.einsum("ij,ij->i", Q, Q).max() > section2
                if not ghost:
                    p = p + m
        if n_nb < 3 and not ghost:
            break
        for _it in range(8 if ghost else 0):
            nb = tree.query_ball_point(p, kernel_m, return_sorted=False)
            n_nb = len(nb)
            if n_nb < 3:
                break
            # keep the new centre one step ahead: only the part of the shift across the track
            dv = P[nb].sum(axis=0) / n_nb - p
            dv -= (dv @ u) * u
            p = p + dv
            if dv @ dv < tol2:
                break
        if n_nb < 3:
            break
        v = p - c
        n = math.sqrt(v @ v)
        if n < 1e-9:
            break
        v = v / n
        if v @ u < cos_max:  # turn bounded: rotate u toward v by at most max_turn_rad
            w = v - (v @ u) * u
            w = w / max(math.sqrt(w @ w), 1e-12)
            v = cos_max * u + sin_max * w
            p = c + step * v
        c, u = p, v
        s += step
        out.append(c)
    if len(out) < 2:
        return None
    C = np.array(out)
    # the last centre sits up to a step before the tip: end at the farthest point ahead
    ahead = (P - C[-1]) @ u
    near = np.linalg.norm(P - C[-1] - ahead[:, None] * u, axis=1) <= kernel_m
    sel = near & (ahead > 0)
    if sel.any():
        # not past the catheter's length: the two views' phantom reaches on beyond the tip
        C = np.vstack([C, C[-1] + min(ahead[sel].max(), max(length_m - s, 0.0)) * u])
    return C


def _track_centerline_fast(
    P,
    start,
    direction,
    step,
    kernel_m,
    max_turn_rad,
    body_length_m,
    length_m,
    section_m,
    magnet_section_m,
) -> np.ndarray | None:
    """:func:`_track_centerline` compiled (:func:`_track_centerline_nb`), the same arguments."""
    C = _track_centerline_nb(
        np.ascontiguousarray(P, dtype=np.float64),
        _SLOPE_WEIGHTS,
        np.ascontiguousarray(start, dtype=np.float64),
        np.ascontiguousarray(direction, dtype=np.float64),
        float(step),
        float(kernel_m),
        float(max_turn_rad),
        float(body_length_m),
        float(length_m),
        float(section_m),
        float(magnet_section_m),
    )
    return None if C.shape[0] == 0 else C


def _geodesic_centerline(
    P: np.ndarray, base: np.ndarray, voxel: float, step: float
) -> np.ndarray | None:
    """Centerline of a tube-shaped cloud: medians of slabs of geodesic distance from the base."""
    Q = np.asarray(_pcd(P).voxel_down_sample(max(voxel, step / 2)).points)
    if Q.shape[0] < 4:
        return None
    tree = cKDTree(Q)
    r = 2.0 * max(voxel, step / 2)
    pairs = tree.query_pairs(r, output_type="ndarray")
    if pairs.size == 0:
        return None
    w = np.linalg.norm(Q[pairs[:, 0]] - Q[pairs[:, 1]], axis=1)
    n = Q.shape[0]
    G = csr_matrix(
        (np.concatenate([w, w]), (np.concatenate(pairs.T[::-1]), np.concatenate(pairs.T))),
        shape=(n, n),
    )
    start = int(tree.query(base)[1])
    g = dijkstra(G, directed=False, indices=start)
    ok = np.isfinite(g)
    if ok.sum() < 4:
        return None
    Q, g = Q[ok], g[ok]
    b = np.floor(g / step).astype(int)
    nb = b.max() + 1
    C = np.full((nb, 3), np.nan)
    for k in range(nb):
        m = b == k
        if m.sum() >= 2:
            C[k] = np.median(Q[m], axis=0)
    C = C[np.all(np.isfinite(C), axis=1)]
    if C.shape[0] < 2:
        return None
    if C.shape[0] >= 3:  # light smoothing of the slab medians (moving average of 3)
        Cs = C.copy()
        Cs[1:-1] = (C[:-2] + C[1:-1] + C[2:]) / 3.0
        C = Cs
    # the first slab's median sits half a slab inside: start the centerline at the base point
    return np.vstack([Q[np.argmin(g)], C])


def filter_cloud(
    cloud: Cloud,
    config: FilteringConfig | None = None,
    T_world_base: np.ndarray | None = None,
    catheter: Catheter | None = None,
) -> Cloud:
    """Crop, remove outliers, keep the catheter's cluster, trim phantom volume, downsample.

    Raises ValueError when nothing of the catheter is left. Example::

        clean = filter_cloud(carved, FilteringConfig(), T_world_base=rec.T_world_base)
    """
    cfg = config or FilteringConfig()
    T = _T_DEFAULT if T_world_base is None else np.asarray(T_world_base, dtype=np.float64)
    P = np.asarray(cloud.points_world, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"cloud points must have shape (N, 3), got {P.shape}")
    fin = np.all(np.isfinite(P), axis=1)
    voxel = float(cloud.voxel_m) if cloud.voxel_m and cloud.voxel_m > 0 else 5e-4
    if cfg.workspace_lo_m is not None and cfg.workspace_hi_m is not None:
        # a NumPy box test: Open3D's crop costs a copy into a PointCloud for the same test
        lo, hi = np.array(cfg.workspace_lo_m), np.array(cfg.workspace_hi_m)
        fin &= np.all((P >= lo) & (P <= hi), axis=1)
    idx = np.flatnonzero(fin)
    if idx.size < cfg.cluster_min_points:
        raise ValueError(f"filtering: {idx.size} points inside the workspace")
    ijk = None
    if cfg.outlier_method == "statistical":
        if cfg.outlier_neighbors > 0 and idx.size > cfg.outlier_neighbors:
            _, keep = _pcd(P[idx]).remove_statistical_outlier(
                cfg.outlier_neighbors, cfg.outlier_std_ratio
            )
            idx = idx[np.asarray(keep, dtype=np.int64)]
    elif cfg.min_component_voxels > 1:
        # a carved cloud has no isolated outliers, only small blobs of voxels whose projections
        # fall in both masks' noise: its 26-connected components smaller than a few voxels
        ijk = _grid_indices(P, cloud, idx, voxel)
        lab = _components(ijk)
        big = np.bincount(lab)[lab] >= cfg.min_component_voxels
        idx, ijk = idx[big], ijk[big]
        if idx.size == 0:
            raise ValueError(
                f"filtering: no component of {cfg.min_component_voxels} or more voxels"
            )
    base = T[:3, 3]
    if cfg.keep != "all":
        if cfg.cluster_method == "dbscan":
            labels = np.asarray(
                _pcd(P[idx]).cluster_dbscan(cfg.cluster_eps_m, cfg.cluster_min_points)
            )
        else:
            # components of blocks cluster_eps_m / 2 wide (26-neighbours): pieces closer than
            # about cluster_eps_m join, as radius neighbours of that reach would join them
            if ijk is None:
                ijk = _grid_indices(P, cloud, idx, voxel)
            block = max(1, round(cfg.cluster_eps_m / (2 * voxel)))
            labels = _components(ijk, block)
            sizes = np.bincount(labels)
            labels = np.where(sizes[labels] >= cfg.cluster_min_points, labels, -1)
        valid = labels >= 0
        if not valid.any():
            raise ValueError("filtering: no cluster found (cluster_eps_m too small?)")
        if cfg.keep == "base":
            d = np.linalg.norm(P[idx] - base, axis=1)
            d[~valid] = np.inf
            label = labels[int(np.argmin(d))]
        else:
            label = np.bincount(labels[valid]).argmax()
        idx = idx[labels == label]
    if cfg.tube_trim and idx.size >= 8:
        known = catheter is not None  # the config's dimensions are only a fallback
        r_body = catheter.body_radius_m if known else cfg.fallback_body_radius_m
        r_mag = catheter.magnet_radius_m if known else cfg.fallback_magnet_radius_m
        l_mag = catheter.magnet_length_m if known else cfg.fallback_magnet_length_m
        Pk = P[idx]
        start = Pk[np.argmin(np.linalg.norm(Pk - base, axis=1))]
        if cfg.centerline_method == "track":
            section_m = (
                # the two-view hull's square round the body: half-diagonal, plus slack
                (r_body + voxel / 2) * math.sqrt(2) + cfg.section_slack_voxels * voxel
                if cfg.section_slack_voxels >= 0
                else 0.0
            )
            magnet_section_m = (
                (max(r_mag, r_body) + voxel / 2) * math.sqrt(2) + 2 * voxel
                if cfg.magnet_sections
                else 0.0
            )
            C = _track_centerline_fast(
                Pk,
                base,
                T[:3, 2],
                cfg.centerline_step_m,
                r_body + cfg.track_kernel_voxels * voxel,
                cfg.track_max_turn_rad,
                np.inf if catheter is None else catheter.body_length_m,
                np.inf if catheter is None else catheter.length_m,
                section_m,
                magnet_section_m,
            )
        else:
            C = _geodesic_centerline(Pk, start, voxel, cfg.centerline_step_m)
        if C is not None:
            d, s = _track_distance_fast(Pk, C) if len(C) > 2 else tube_distance(Pk, C)
            total = np.linalg.norm(np.diff(C, axis=0), axis=1).sum()
            # only the thin body is trimmed: across the magnet (as wide as the slabs are long)
            # the centerline is a poor axis, so the magnet and a few slabs before it are kept
            # as carved
            margin = cfg.trim_margin_voxels * voxel
            if cfg.centerline_method == "track" and cfg.trim_magnet:
                # the track follows the magnet straight on from the body's last direction:
                # a cylinder of the magnet's radius round it
                mag = s >= total - l_mag - cfg.magnet_trim_lead_m
                r_cyl = max(r_mag, r_body) + cfg.magnet_margin_voxels * voxel
                ok = d <= np.where(mag, r_cyl, r_body + margin)
            else:
                near_tip = s >= total - l_mag - 3 * cfg.centerline_step_m - 2 * r_mag
                cap_tip = 2 * max(r_mag, r_body) + 3 * cfg.centerline_step_m  # only strays
                ok = np.where(near_tip, d <= cap_tip, d <= r_body + margin)
            if ok.sum() >= 8:
                idx = idx[ok]
    pts = P[idx]
    out_voxel = voxel
    ind = None if cloud.indices is None else np.asarray(cloud.indices)[idx]
    t_ns = None if cloud.t_ns is None else np.asarray(cloud.t_ns)[idx]
    if cfg.downsample_m > 0:
        pts = np.asarray(_pcd(pts).voxel_down_sample(cfg.downsample_m).points)
        out_voxel, ind, t_ns = cfg.downsample_m, None, None
    if pts.shape[0] == 0:
        raise ValueError("filtering: no points left")
    return Cloud(points_world=pts, voxel_m=out_voxel, indices=ind, lo_m=cloud.lo_m, t_ns=t_ns)


# --------------------------------------------------------------------------- compiled kernels
# The track is ~60 short steps, each a ball query and a few NumPy calls on a few hundred
# points: ~70 us of per-call overhead a step. Compiled, a ball is a brute-force distance pass
# over the cloud (a few thousand points: cheaper than a KD-tree query from Python).


def _slope_weights(k_max: int = 6) -> np.ndarray:
    """Row k (3 <= k <= k_max): the weights of the slope at t = 0 of the least-squares
    quadratic through k values at t = -k + 1, ..., 0 (the linear row of the Vandermonde's
    pseudo-inverse), as np.polyfit(t, y, 2)[1] = weights @ y."""
    W = np.zeros((k_max + 1, k_max))
    for k in range(3, k_max + 1):
        t = np.arange(-k + 1, 1, dtype=np.float64)
        W[k, :k] = np.linalg.pinv(np.vander(t, 3))[1]
    return W


_SLOPE_WEIGHTS = _slope_weights()


@njit(cache=True, nogil=True)
def _nb_ball(P, x_sorted, p0, p1, p2, r, out):
    """Indices of the points within r of p (as cKDTree.query_ball_point) into out; count.

    ``P`` is sorted by its x coordinate (``x_sorted``): only the slab |x - p0| <= r is scanned.
    """
    r2 = r * r
    m = 0
    i0 = np.searchsorted(x_sorted, p0 - r)
    i1 = np.searchsorted(x_sorted, p0 + r, side="right")
    for i in range(i0, i1):
        e0, e1, e2 = P[i, 0] - p0, P[i, 1] - p1, P[i, 2] - p2
        if e0 * e0 + e1 * e1 + e2 * e2 <= r2:
            out[m] = i
            m += 1
    return m


@njit(cache=True, nogil=True)
def _track_centerline_nb(
    P_in,
    slope_weights,
    start,
    direction,
    step,
    kernel_m,
    max_turn_rad,
    body_length_m,
    length_m,
    section_m,
    magnet_section_m,
):
    """:func:`_track_centerline` compiled (the same steps); an empty (0, 3) array for None.

    Vectors are three scalars in the loops: a small array per point would be a heap allocation.
    """
    n = P_in.shape[0]
    P = P_in[np.argsort(P_in[:, 0], kind="mergesort")]
    xs = P[:, 0].copy()
    buf = np.empty(n, dtype=np.int64)
    Q = np.empty((n, 3))
    c0, c1, c2 = start[0], start[1], start[2]
    nu = math.sqrt(direction[0] ** 2 + direction[1] ** 2 + direction[2] ** 2)
    u0, u1, u2 = direction[0] / nu, direction[1] / nu, direction[2] / nu
    if _nb_ball(P, xs, c0, c1, c2, 2 * kernel_m, buf) < 2:
        return np.zeros((0, 3))
    out = np.empty((4098, 3))
    out[0, 0], out[0, 1], out[0, 2] = c0, c1, c2
    n_out = 1
    cos_max, sin_max = math.cos(max_turn_rad), math.sin(max_turn_rad)
    tol2 = (0.02 * kernel_m) ** 2
    half = step / 2
    section2 = section_m**2
    reach = math.hypot(section_m + step, half)
    s = 0.0
    straight = False
    for _ in range(4096):
        if s + step > length_m:
            break
        if s >= body_length_m - step and not straight:
            straight = True
            k = min(n_out, 6)
            if k >= 3:
                # np.polyfit(t, out[-k:], 2)[1] (t = (i - k + 1) step): the least-squares slope
                # at t = 0 is a fixed combination of the k centres (_SLOPE_WEIGHTS), over step
                d0 = d1 = d2 = 0.0
                for i in range(k):
                    wi = slope_weights[k, i] / step
                    d0 += wi * out[n_out - k + i, 0]
                    d1 += wi * out[n_out - k + i, 1]
                    d2 += wi * out[n_out - k + i, 2]
                nd = max(math.sqrt(d0 * d0 + d1 * d1 + d2 * d2), 1e-12)
                u0, u1, u2 = d0 / nd, d1 / nd, d2 / nd
        p0, p1, p2 = c0 + step * u0, c1 + step * u1, c2 + step * u2
        if straight:  # the magnet: straight on while there are points
            if _nb_ball(P, xs, p0, p1, p2, kernel_m, buf) < 3:
                break
            if magnet_section_m > 0:
                m_nb = _nb_ball(P, xs, p0, p1, p2, math.hypot(magnet_section_m, half), buf)
                a0 = a1 = a2 = 0.0
                n_sel = 0
                ms2 = magnet_section_m**2
                for i in range(m_nb):
                    j = buf[i]
                    q0, q1, q2 = P[j, 0] - p0, P[j, 1] - p1, P[j, 2] - p2
                    a = q0 * u0 + q1 * u1 + q2 * u2
                    q0, q1, q2 = q0 - a * u0, q1 - a * u1, q2 - a * u2
                    if abs(a) <= half and q0 * q0 + q1 * q1 + q2 * q2 <= ms2:
                        a0 += q0
                        a1 += q1
                        a2 += q2
                        n_sel += 1
                if n_sel >= 3:
                    p0, p1, p2 = p0 + a0 / n_sel, p1 + a1 / n_sel, p2 + a2 / n_sel
            c0, c1, c2 = p0, p1, p2
            s += step
            out[n_out, 0], out[n_out, 1], out[n_out, 2] = c0, c1, c2
            n_out += 1
            continue
        n_nb = 0
        ghost = section_m <= 0
        if not ghost:
            m_nb = _nb_ball(P, xs, p0, p1, p2, reach, buf)
            s0 = s1 = s2 = 0.0
            for i in range(m_nb):
                j = buf[i]
                q0, q1, q2 = P[j, 0] - p0, P[j, 1] - p1, P[j, 2] - p2
                a = q0 * u0 + q1 * u1 + q2 * u2
                if abs(a) <= half:
                    q0, q1, q2 = q0 - a * u0, q1 - a * u1, q2 - a * u2
                    Q[n_nb, 0], Q[n_nb, 1], Q[n_nb, 2] = q0, q1, q2
                    s0 += q0
                    s1 += q1
                    s2 += q2
                    n_nb += 1
            if n_nb >= 3:
                m0, m1, m2 = s0 / n_nb, s1 / n_nb, s2 / n_nb
                # wider than the clean section round the prediction or round the mean: ghost
                far2 = 0.0
                for i in range(n_nb):
                    far2 = max(far2, Q[i, 0] ** 2 + Q[i, 1] ** 2 + Q[i, 2] ** 2)
                ghost = far2 > section2
                if not ghost and m0 * m0 + m1 * m1 + m2 * m2 >= tol2:
                    far2 = 0.0
                    for i in range(n_nb):
                        q0, q1, q2 = Q[i, 0] - m0, Q[i, 1] - m1, Q[i, 2] - m2
                        far2 = max(far2, q0 * q0 + q1 * q1 + q2 * q2)
                    ghost = far2 > section2
                if not ghost:
                    p0, p1, p2 = p0 + m0, p1 + m1, p2 + m2
        if n_nb < 3 and not ghost:
            break
        for _it in range(8 if ghost else 0):
            n_nb = _nb_ball(P, xs, p0, p1, p2, kernel_m, buf)
            if n_nb < 3:
                break
            # keep the new centre one step ahead: only the part of the shift across the track
            s0 = s1 = s2 = 0.0
            for i in range(n_nb):
                j = buf[i]
                s0 += P[j, 0]
                s1 += P[j, 1]
                s2 += P[j, 2]
            d0, d1, d2 = s0 / n_nb - p0, s1 / n_nb - p1, s2 / n_nb - p2
            a = d0 * u0 + d1 * u1 + d2 * u2
            d0, d1, d2 = d0 - a * u0, d1 - a * u1, d2 - a * u2
            p0, p1, p2 = p0 + d0, p1 + d1, p2 + d2
            if d0 * d0 + d1 * d1 + d2 * d2 < tol2:
                break
        if n_nb < 3:
            break
        v0, v1, v2 = p0 - c0, p1 - c1, p2 - c2
        nv = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        if nv < 1e-9:
            break
        v0, v1, v2 = v0 / nv, v1 / nv, v2 / nv
        vu = v0 * u0 + v1 * u1 + v2 * u2
        if vu < cos_max:  # turn bounded: rotate u toward v by at most max_turn_rad
            w0, w1, w2 = v0 - vu * u0, v1 - vu * u1, v2 - vu * u2
            nw = max(math.sqrt(w0 * w0 + w1 * w1 + w2 * w2), 1e-12)
            w0, w1, w2 = w0 / nw, w1 / nw, w2 / nw
            v0, v1, v2 = (
                cos_max * u0 + sin_max * w0,
                cos_max * u1 + sin_max * w1,
                cos_max * u2 + sin_max * w2,
            )
            p0, p1, p2 = c0 + step * v0, c1 + step * v1, c2 + step * v2
        c0, c1, c2 = p0, p1, p2
        u0, u1, u2 = v0, v1, v2
        s += step
        out[n_out, 0], out[n_out, 1], out[n_out, 2] = c0, c1, c2
        n_out += 1
    if n_out < 2:
        return np.zeros((0, 3))
    # the last centre sits up to a step before the tip: end at the farthest point ahead
    far = -np.inf
    for i in range(n):
        q0, q1, q2 = P[i, 0] - c0, P[i, 1] - c1, P[i, 2] - c2
        a = q0 * u0 + q1 * u1 + q2 * u2
        q0, q1, q2 = q0 - a * u0, q1 - a * u1, q2 - a * u2
        if a > 0 and math.sqrt(q0 * q0 + q1 * q1 + q2 * q2) <= kernel_m:
            far = max(far, a)
    if far > -np.inf:
        # not past the catheter's length: the two views' phantom reaches on beyond the tip
        e = min(far, max(length_m - s, 0.0))
        out[n_out, 0], out[n_out, 1], out[n_out, 2] = c0 + e * u0, c1 + e * u1, c2 + e * u2
        n_out += 1
    return out[:n_out].copy()


def _track_distance_fast(P: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_track_distance` compiled: the nearest centres by the fitter's pruned search,
    then :func:`_track_distance_nb`. (Called from here, not from inside the kernel: numba's
    cache of a kernel does not notice a change of a kernel it calls from another module.)"""
    P = np.ascontiguousarray(P, dtype=np.float64)
    C = np.ascontiguousarray(C, dtype=np.float64)
    return _track_distance_nb(P, C, nearest_sample_nb(P, C))


@njit(cache=True, nogil=True)
def _track_distance_nb(P, C, nearest):
    """The foot points of :func:`_track_distance` on the two segments at each point's nearest
    centre ``nearest``."""
    n, m = P.shape[0], C.shape[0]
    ns = m - 1
    seg = np.empty((ns, 3))
    L2 = np.empty(ns)
    cum = np.zeros(m)
    for k in range(ns):
        e0, e1, e2 = C[k + 1, 0] - C[k, 0], C[k + 1, 1] - C[k, 1], C[k + 1, 2] - C[k, 2]
        seg[k, 0], seg[k, 1], seg[k, 2] = e0, e1, e2
        L2[k] = max(e0 * e0 + e1 * e1 + e2 * e2, 1e-300)
        cum[k + 1] = cum[k] + math.sqrt(L2[k])
    best_d = np.empty(n)
    best_s = np.empty(n)
    for i in range(n):
        p0, p1, p2 = P[i, 0], P[i, 1], P[i, 2]
        j = nearest[i]
        bd, bs = np.inf, 0.0
        for k in (max(j - 1, 0), min(j, ns - 1)):
            r0, r1, r2 = p0 - C[k, 0], p1 - C[k, 1], p2 - C[k, 2]
            t = (r0 * seg[k, 0] + r1 * seg[k, 1] + r2 * seg[k, 2]) / L2[k]
            t = min(max(t, 0.0), 1.0)
            r0, r1, r2 = r0 - t * seg[k, 0], r1 - t * seg[k, 1], r2 - t * seg[k, 2]
            d = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
            if d < bd:
                bd, bs = d, cum[k] + t * (cum[k + 1] - cum[k])
        best_d[i] = bd
        best_s[i] = bs
    return best_d, best_s


@njit(cache=True, nogil=True)
def _uf_root(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]  # path halving
        i = parent[i]
    return i


@njit(cache=True, nogil=True)
def _components_nb(q):
    """26-connected components of the cells ``q`` (N, 3), non-negative: labels 0..n-1 of the
    points, numbered in raster (C) order of each component's first cell in the dense box, as
    scipy.ndimage.label numbers them. Union-find over the occupied cells: a dense int32 index
    of the box, the 13 neighbours ahead in raster order."""
    n = q.shape[0]
    d0 = d1 = d2 = 0
    for i in range(n):
        d0, d1, d2 = max(d0, q[i, 0] + 1), max(d1, q[i, 1] + 1), max(d2, q[i, 2] + 1)
    index = np.full(d0 * d1 * d2, -1, dtype=np.int32)
    cell_of = np.empty(n, dtype=np.int64)
    flat_of = np.empty(n, dtype=np.int64)  # flat index of each occupied cell
    n_cells = 0
    for i in range(n):
        f = (q[i, 0] * d1 + q[i, 1]) * d2 + q[i, 2]
        if index[f] < 0:
            index[f] = n_cells
            flat_of[n_cells] = f
            n_cells += 1
        cell_of[i] = index[f]
    parent = np.arange(n_cells)
    for c in range(n_cells):
        f = flat_of[c]
        a, r = divmod(f, d1 * d2)
        b, z = divmod(r, d2)
        for da in range(0, 2):
            if a + da >= d0:
                continue
            for db in range(-1, 2):
                if b + db < 0 or b + db >= d1:
                    continue
                for dz in range(-1, 2):
                    if da == 0 and (db < 0 or (db == 0 and dz <= 0)):
                        continue  # behind in raster order (or itself): seen from the other side
                    if z + dz < 0 or z + dz >= d2:
                        continue
                    o = index[((a + da) * d1 + b + db) * d2 + z + dz]
                    if o >= 0:
                        ra, rb = _uf_root(parent, c), _uf_root(parent, o)
                        if ra != rb:
                            parent[max(ra, rb)] = min(ra, rb)
    # number the components by their first cell in raster order
    first = np.full(n_cells, np.iinfo(np.int64).max, dtype=np.int64)
    for c in range(n_cells):
        rc = _uf_root(parent, c)
        first[rc] = min(first[rc], flat_of[c])
    roots = np.flatnonzero(first < np.iinfo(np.int64).max)
    order = np.argsort(first[roots])
    label_of_root = np.empty(n_cells, dtype=np.int64)
    for k in range(order.size):
        label_of_root[roots[order[k]]] = k
    out = np.empty(n, dtype=np.int64)
    for i in range(n):
        out[i] = label_of_root[_uf_root(parent, cell_of[i])]
    return out
