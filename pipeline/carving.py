"""Silhouette carving of a world-frame voxel grid (the visual hull).

The thesis reconstructs the catheter by voxel carving each top/side image pair (§1.4.2,
Fig. 1.5; §2.5.4 "Image Processing"), as in shape-from-silhouette tracking of continuum
robots (Camarillo et al. 2008); the resulting cloud feeds the link fitter.

``carve`` runs the C++ coarse-to-fine carver (``pipeline._carving``); ``carve_numpy`` is a
vectorised NumPy implementation of the same per-voxel rules, used as the reference in the
tests and as a peer in ``benchmarks/carving.py``. Both return the same voxel set, bit for
bit (only the order differs).

Keep rules (pixel centres at integer coordinates, OpenCV convention):

``center``
    A voxel is kept if its centre projects onto a mask pixel in every camera; the pixel is
    ``(floor(u + 0.5), floor(v + 0.5))``.
``footprint``
    A voxel is kept if, in every camera, the bounding box of its 8 projected corners, padded
    by one pixel on each side, holds the centre of a mask pixel (columns
    ``ceil(u_min - 1) .. floor(u_max + 1)``, rows likewise). Without distortion the corner box
    is the exact extent of the voxel's image, and the pad (>= half a pixel) keeps every voxel
    whose image reaches any part of a mask pixel: with superset silhouettes no voxel touching
    the object is carved. With distortion the voxel's edges bend, and the rule stays
    conservative only while that bend is under half a pixel. It is: the bend over an edge of
    L px is about L^2 / 8 times the distortion's curvature, < 1e-3 px for the BigMag rig's
    lenses and voxels of a few pixels. The rule is defined by the padded corner box, not by
    the bent outline; the octree reproduces exactly this rule.

Voxels whose projection leaves an image are carved (``outside="carve"``) or kept
(``"keep"``), per camera. For ``footprint`` a voxel "leaves" the image when its padded box
extends beyond it. A point at or behind a camera (z <= 0) never counts as inside that
camera's view: such a voxel (any corner at z <= 0 for ``footprint``) is carved whatever
``outside`` says. A projection that overflows to inf/NaN counts as outside the image.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from pipeline.types import Cloud

if TYPE_CHECKING:
    from calibration import Camera

Rule = Literal["footprint", "center"]
# The rule of a run ([carving] rule in pipeline/config.py takes its default from here): the
# centre rule's hull is tighter; ``footprint`` is the conservative superset (module docstring).
DEFAULT_RULE: Rule = "center"
Outside = Literal["carve", "keep"]

MAX_VOXELS = 2**32
MAX_CAMERAS = 64


@dataclass(frozen=True, eq=False)  # array fields: no elementwise __eq__ trap
class Grid:
    """Axis-aligned world-frame box ``[lo_m, hi_m]`` (m) cut into cubic voxels of ``voxel_m``.

    Voxel ``(i, j, k)`` spans ``lo_m + [i, i + 1) * voxel_m`` per axis; the voxel count per
    axis is ``ceil((hi_m - lo_m) / voxel_m)`` (a last voxel may reach slightly past ``hi_m``).
    At most 2^32 voxels.
    """

    lo_m: np.ndarray
    hi_m: np.ndarray
    voxel_m: float

    def __post_init__(self) -> None:
        lo = np.asarray(self.lo_m, dtype=np.float64).reshape(-1)
        hi = np.asarray(self.hi_m, dtype=np.float64).reshape(-1)
        if lo.shape != (3,) or hi.shape != (3,):
            raise ValueError(
                f"grid: lo_m and hi_m must be 3 numbers, got {lo.shape} and {hi.shape}"
            )
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(f"grid: box corners must be finite, got lo={lo}, hi={hi}")
        if np.any(hi <= lo):
            raise ValueError(
                f"grid: empty or inverted box, need lo < hi per axis, got lo={lo}, hi={hi}"
            )
        voxel = float(self.voxel_m)
        if not (math.isfinite(voxel) and voxel > 0):
            raise ValueError(f"grid: voxel size must be > 0 m, got {self.voxel_m}")
        # 1e-9 voxel of slack so that 0.064 / 0.00025 counts 256 voxels, not 257.
        shape = np.ceil((hi - lo) / voxel - 1e-9).astype(np.float64)
        total = float(np.prod(shape))
        if total > MAX_VOXELS:
            raise ValueError(
                f"grid: {int(shape[0])} x {int(shape[1])} x {int(shape[2])} = {total:.3g} voxels "
                f"exceeds the limit of 2^32; use a larger voxel or a smaller box"
            )
        lo.setflags(write=False)
        hi.setflags(write=False)
        object.__setattr__(self, "lo_m", lo)
        object.__setattr__(self, "hi_m", hi)
        object.__setattr__(self, "voxel_m", voxel)

    @property
    def shape(self) -> tuple[int, int, int]:
        """Voxels per axis (nx, ny, nz)."""
        n = np.ceil((self.hi_m - self.lo_m) / self.voxel_m - 1e-9).astype(np.int64)
        return int(n[0]), int(n[1]), int(n[2])

    @property
    def n_voxels(self) -> int:
        nx, ny, nz = self.shape
        return nx * ny * nz

    def centers_world(self, indices: np.ndarray) -> np.ndarray:
        """World-frame centres (N, 3) in m of voxel indices (N, 3)."""
        return self.lo_m + (np.asarray(indices, dtype=np.float64) + 0.5) * self.voxel_m


@dataclass(frozen=True)
class _CameraArrays:
    K: np.ndarray  # (C, 3, 3)
    dist: np.ndarray  # (C, 5)
    T_cam_world: np.ndarray  # (C, 4, 4)
    names: list[str]


def _check_camera(i: int, cam: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    name = str(getattr(cam, "name", i))
    what = f"camera {i} ({name!r})"
    K = np.asarray(cam.K, dtype=np.float64)
    dist = np.asarray(cam.dist, dtype=np.float64).reshape(-1)
    T = np.asarray(cam.T_cam_world, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"{what}: K must be a finite 3x3 matrix")
    # With K's upper-triangular form (checked next) det K = fx * fy.
    if not (K[0, 0] > 0 and K[1, 1] > 0 and K[0, 0] * K[1, 1] > 1e-12):
        raise ValueError(f"{what}: K is singular (fx={K[0, 0]}, fy={K[1, 1]})")
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise ValueError(f"{what}: K must have the form [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
    if K[0, 1] != 0:
        # cv2.projectPoints ignores K[0, 1]; rather than project differently from OpenCV we refuse.
        raise ValueError(f"{what}: K has skew {K[0, 1]}; OpenCV's camera model has none")
    if dist.size == 4:
        dist = np.append(dist, 0.0)
    if dist.shape != (5,) or not np.all(np.isfinite(dist)):
        raise ValueError(f"{what}: dist must be 5 finite numbers [k1, k2, p1, p2, k3]")
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{what}: T_cam_world must be a finite 4x4 matrix")
    R = T[:3, :3]
    if not np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{what}: T_cam_world's last row must be [0, 0, 0, 1]")
    # Elementwise products, not np.linalg / matmul: 3x3 BLAS calls wake OpenBLAS's thread
    # pool, which then spins on the cores the carver is about to use.
    gram = (R[:, None, :] * R[None, :, :]).sum(axis=2)
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    if np.abs(gram - np.eye(3)).max() > 1e-6 or det <= 0:
        raise ValueError(f"{what}: T_cam_world's rotation is singular or not orthonormal")
    return K, dist, T, name


def _prepare(
    masks: Sequence[np.ndarray],
    cameras: Sequence[Camera],
    grid: Grid,
    rule: str,
    outside: str | Sequence[str],
    check_empty: bool,
) -> tuple[list[np.ndarray], _CameraArrays, list[bool]]:
    """Validates the inputs shared by both carvers; returns uint8 masks, camera arrays, keep flags."""
    masks, cameras = list(masks), list(cameras)
    if len(cameras) == 0:
        raise ValueError("carve: need at least one camera")
    if len(masks) != len(cameras):
        raise ValueError(
            f"carve: got {len(masks)} masks for {len(cameras)} cameras; need one per camera"
        )
    if len(cameras) > MAX_CAMERAS:
        raise ValueError(f"carve: at most {MAX_CAMERAS} cameras, got {len(cameras)}")
    if not isinstance(grid, Grid):
        raise ValueError(f"carve: grid must be a pipeline.carving.Grid, got {type(grid).__name__}")
    if rule not in ("footprint", "center"):
        raise ValueError(f"carve: rule must be 'footprint' or 'center', got {rule!r}")
    outs = [outside] * len(cameras) if isinstance(outside, str) else list(outside)
    if len(outs) != len(cameras) or any(o not in ("carve", "keep") for o in outs):
        raise ValueError(
            f"carve: outside must be 'carve', 'keep' or one of them per camera ({len(cameras)}), got {outside!r}"
        )
    Ks, dists, Ts, names, out_masks = [], [], [], [], []
    for i, (mask, cam) in enumerate(zip(masks, cameras, strict=True)):
        K, dist, T, name = _check_camera(i, cam)
        w, h = (int(v) for v in cam.image_size)
        m = np.asarray(mask)
        if m.shape != (h, w):
            raise ValueError(
                f"mask {i} (camera {name!r}) has shape {m.shape}, but the camera's image is "
                f"{w}x{h} px, i.e. a mask of shape ({h}, {w})"
            )
        if w * h >= 2**32:
            raise ValueError(f"camera {name!r}: image of {w}x{h} px is too large (limit 2^32 px)")
        if m.dtype == np.bool_:
            m = np.ascontiguousarray(m).view(np.uint8)
        elif m.dtype == np.uint8:
            m = np.ascontiguousarray(m)
        else:
            m = np.ascontiguousarray(m != 0).view(np.uint8)
        if check_empty and not m.any():
            raise ValueError(f"camera {name!r}: empty silhouette (mask {i} has no pixel set)")
        Ks.append(K)
        dists.append(dist)
        Ts.append(T)
        names.append(name)
        out_masks.append(m)
    arrays = _CameraArrays(np.stack(Ks), np.stack(dists), np.stack(Ts), names)
    return out_masks, arrays, [o == "keep" for o in outs]


def default_threads() -> int:
    """All cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def carve_with_stats(
    masks: Sequence[np.ndarray],
    cameras: Sequence[Camera],
    grid: Grid,
    *,
    rule: Rule = DEFAULT_RULE,
    outside: Outside | Sequence[Outside] = "carve",
    threads: int | None = None,
    coarse: bool = True,
) -> tuple[Cloud, dict]:
    """``carve`` plus the carver's counters and timings (s).

    ``coarse=False`` turns off the octree's coarse decisions (every voxel goes through the
    per-voxel rule): same result, slower; for tests and the benchmark.
    """
    from pipeline import _carving

    u8, cams, keep = _prepare(masks, cameras, grid, rule, outside, check_empty=False)
    if threads is None:
        threads = default_threads()
    if int(threads) < 1:
        raise ValueError(f"carve: threads must be >= 1 (or None for all cores), got {threads}")
    indices, points, stats = _carving.carve(
        u8,
        cams.K,
        cams.dist,
        cams.T_cam_world,
        keep,
        grid.lo_m,
        grid.voxel_m,
        list(grid.shape),
        rule,
        int(threads),
        coarse,
    )
    if stats["empty_masks"]:
        i = stats["empty_masks"][0]
        raise ValueError(f"camera {cams.names[i]!r}: empty silhouette (mask {i} has no pixel set)")
    cloud = Cloud(points_world=points, voxel_m=grid.voxel_m, indices=indices, lo_m=grid.lo_m.copy())
    return cloud, stats


def carve(
    masks: Sequence[np.ndarray],
    cameras: Sequence[Camera],
    grid: Grid,
    *,
    rule: Rule = DEFAULT_RULE,
    outside: Outside | Sequence[Outside] = "carve",
    threads: int | None = None,
) -> Cloud:
    """Carve ``grid`` with one silhouette per camera (C++, GIL released, multithreaded).

    ``masks``: one (H, W) bool or uint8 array per camera, same order as ``cameras``
    (``calibration.Camera``), nonzero = object, (H, W) equal to the camera's image size.
    ``rule``: ``"center"`` (:data:`DEFAULT_RULE`) or ``"footprint"`` (conservative), see the
    module docstring.
    ``outside``: ``"carve"`` or ``"keep"`` voxels that project outside an image, or one of
    them per camera. ``threads``: worker threads, ``None`` = all cores.

    Returns a ``Cloud``: ``points_world`` (N, 3) float64 voxel centres (m), ``indices``
    (N, 3) int64 voxel indices, ``voxel_m``, ``lo_m``. The order is deterministic (the same
    for any thread count) but not lexicographic.

    Raises ``ValueError`` for a mask whose size differs from its camera's image, a mask with
    no pixel set, a mask count different from the camera count, non-finite or singular
    camera matrices, and (through ``Grid``) an empty or inverted box, a voxel size <= 0 or a
    grid of more than 2^32 voxels.
    """
    cloud, _ = carve_with_stats(masks, cameras, grid, rule=rule, outside=outside, threads=threads)
    return cloud


# --------------------------------------------------------------------------------------
# NumPy reference
# --------------------------------------------------------------------------------------


def _project_exact(K, dist, T, X, Y, Z):
    """Depth z and pixels (u, v) of broadcast world coordinates, NaN pixels where z <= 0.

    Each expression repeats the C++ ``Camera::project`` term by term, in the same order, so
    that both give the same doubles (elementwise NumPy ops are IEEE-exact like C++'s).
    """
    R, t = T[:3, :3], T[:3, 3]
    xc = R[0, 0] * X + R[0, 1] * Y + R[0, 2] * Z + t[0]
    yc = R[1, 0] * X + R[1, 1] * Y + R[1, 2] * Z + t[1]
    zc = R[2, 0] * X + R[2, 1] * Y + R[2, 2] * Z + t[2]
    k1, k2, p1, p2, k3 = dist
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        x = xc / zc
        y = yc / zc
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        u = K[0, 0] * xd + K[0, 2]
        v = K[1, 1] * yd + K[1, 2]
    front = zc > 0
    return zc, np.where(front, u, np.nan), np.where(front, v, np.nan)


def _keep_footprint(K, dist, T, mask_sat, w, h, keep, X, Y, Z) -> np.ndarray:
    """Per-voxel footprint rule for voxels whose corners are the lattice X x Y x Z."""
    z, u, v = _project_exact(K, dist, T, X, Y, Z)
    # The 8 corners of voxel (a, b, c) are lattice points (a + da, b + db, c + dc).
    shifts = [(da, db, dc) for da in (0, 1) for db in (0, 1) for dc in (0, 1)]

    def corners(arr):
        return [
            arr[da : arr.shape[0] - 1 + da, db : arr.shape[1] - 1 + db, dc : arr.shape[2] - 1 + dc]
            for da, db, dc in shifts
        ]

    front = np.logical_and.reduce([c > 0 for c in corners(z)])
    uc, vc = corners(u), corners(v)
    finite = np.logical_and.reduce([np.isfinite(a) for a in uc + vc])
    with np.errstate(invalid="ignore"):
        u_min, u_max = np.minimum.reduce(uc), np.maximum.reduce(uc)
        v_min, v_max = np.minimum.reduce(vc), np.maximum.reduce(vc)
        c0, c1 = np.ceil(u_min - 1.0), np.floor(u_max + 1.0)
        r0, r1 = np.ceil(v_min - 1.0), np.floor(v_max + 1.0)
        extends = (c0 < 0) | (c1 > w - 1) | (r0 < 0) | (r1 > h - 1)
        cc0, cc1 = np.maximum(c0, 0.0), np.minimum(c1, w - 1.0)
        rr0, rr1 = np.maximum(r0, 0.0), np.minimum(r1, h - 1.0)
        nonempty = finite & (cc0 <= cc1) & (rr0 <= rr1)
    count = np.zeros(u_min.shape, dtype=np.int64)
    if nonempty.any():
        a0, a1 = cc0[nonempty].astype(np.int64), cc1[nonempty].astype(np.int64)
        b0, b1 = rr0[nonempty].astype(np.int64), rr1[nonempty].astype(np.int64)
        # Full-frame summed-area table: sat[r, c] = set pixels in rows < r, cols < c.
        count[nonempty] = (
            mask_sat[b1 + 1, a1 + 1]
            - mask_sat[b0, a1 + 1]
            - mask_sat[b1 + 1, a0]
            + mask_sat[b0, a0]
        )
    in_view = (count > 0) | (keep & extends)
    return front & np.where(finite, in_view, keep)


def _keep_center(K, dist, T, mask, w, h, keep, X, Y, Z) -> np.ndarray:
    """Per-voxel centre rule for voxel centres X x Y x Z."""
    z, u, v = _project_exact(K, dist, T, X, Y, Z)
    finite = np.isfinite(u) & np.isfinite(v)
    with np.errstate(invalid="ignore"):
        col, row = np.floor(u + 0.5), np.floor(v + 0.5)
        in_image = finite & (col >= 0) & (col <= w - 1) & (row >= 0) & (row <= h - 1)
    on_mask = np.zeros(z.shape, dtype=bool)
    on_mask[in_image] = mask[row[in_image].astype(np.int64), col[in_image].astype(np.int64)] != 0
    return (z > 0) & np.where(in_image, on_mask, keep)


def carve_numpy(
    masks: Sequence[np.ndarray],
    cameras: Sequence[Camera],
    grid: Grid,
    *,
    rule: Rule = DEFAULT_RULE,
    outside: Outside | Sequence[Outside] = "carve",
    max_points: int = 1_000_000,
) -> Cloud:
    """Vectorised NumPy carver: every voxel of the grid through the per-voxel rule.

    The reference for ``carve`` (same arguments, same voxel set, lexicographic order). It
    walks the grid in slabs along x of at most ``max_points`` lattice points to bound memory.
    """
    u8, cams, keep = _prepare(masks, cameras, grid, rule, outside, check_empty=True)
    nx, ny, nz = grid.shape
    lo, vox = grid.lo_m, grid.voxel_m
    tables = []
    for m in u8:
        if rule == "footprint":
            sat = np.zeros((m.shape[0] + 1, m.shape[1] + 1), dtype=np.int64)
            sat[1:, 1:] = np.cumsum(np.cumsum(m != 0, axis=0, dtype=np.int64), axis=1)
            tables.append(sat)
        else:
            tables.append(m)
    step = max(1, max_points // ((ny + 1) * (nz + 1)))
    found = []
    offset = 0.5 if rule == "center" else 0.0
    extra = 0 if rule == "center" else 1  # the footprint rule needs the far corners too
    J = np.arange(ny + extra, dtype=np.float64)
    Kz = np.arange(nz + extra, dtype=np.float64)
    Y = (lo[1] + (J + offset) * vox)[None, :, None]
    Z = (lo[2] + (Kz + offset) * vox)[None, None, :]
    for i0 in range(0, nx, step):
        i1 = min(nx, i0 + step)
        X = (lo[0] + (np.arange(i0, i1 + extra, dtype=np.float64) + offset) * vox)[:, None, None]
        alive = np.ones((i1 - i0, ny, nz), dtype=bool)
        for c, table in enumerate(tables):
            w, h = u8[c].shape[1], u8[c].shape[0]
            fn = _keep_footprint if rule == "footprint" else _keep_center
            alive &= fn(cams.K[c], cams.dist[c], cams.T_cam_world[c], table, w, h, keep[c], X, Y, Z)
            if not alive.any():
                break
        idx = np.argwhere(alive)
        idx[:, 0] += i0
        found.append(idx)
    indices = np.concatenate(found).astype(np.int64) if found else np.zeros((0, 3), np.int64)
    points = lo + (indices.astype(np.float64) + 0.5) * vox
    return Cloud(points_world=points, voxel_m=vox, indices=indices, lo_m=lo.copy())


# --------------------------------------------------------------------------------------
# Synthetic catheter scene (tests, benchmark, demo)
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SyntheticCatheter:
    """A bent catheter and its conservative silhouettes in a set of cameras.

    ``centerline_world`` (M, 3) m samples the centerline every ``ds_m`` from the base (world
    origin) to the tip; the body (radius ``body_radius_m``) runs up to arc length
    ``length_m - magnet_length_m``, the magnet (a rigid cylinder of ``magnet_radius_m``)
    over the straight last ``magnet_length_m``. ``masks`` are supersets of the true
    projections (see ``synthetic_catheter_scene``).
    """

    centerline_world: np.ndarray
    ds_m: float
    length_m: float
    body_radius_m: float
    magnet_radius_m: float
    magnet_length_m: float
    masks: list[np.ndarray]

    @property
    def volume_m3(self) -> float:
        body = math.pi * self.body_radius_m**2 * (self.length_m - self.magnet_length_m)
        return body + math.pi * self.magnet_radius_m**2 * self.magnet_length_m

    def inside(self, points_world: np.ndarray) -> np.ndarray:
        """True for points (N, 3) m inside the catheter.

        The magnet is an exact cylinder. The body is the union of balls of its radius around
        dense centerline samples (spacing ``ds_m``): the swept tube minus a sliver of depth
        ds^2 / (8 r) at its wall (12 nm for the defaults), so "inside" here implies inside;
        the body ends flat at the base.
        """
        from scipy.spatial import cKDTree

        p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        c = self.centerline_world
        n_body = round((self.length_m - self.magnet_length_m) / self.ds_m) + 1
        d, _ = cKDTree(c[:n_body]).query(p, distance_upper_bound=self.body_radius_m)
        t0 = (c[1] - c[0]) / np.linalg.norm(c[1] - c[0])
        body = (d < self.body_radius_m) & ((p - c[0]) @ t0 >= 0)  # flat end at the base
        a0, a1 = c[n_body - 1], c[-1]
        axis = (a1 - a0) / np.linalg.norm(a1 - a0)
        s = (p - a0) @ axis
        radial = np.linalg.norm((p - a0) - s[:, None] * axis, axis=1)
        magnet = (s >= 0) & (s <= self.magnet_length_m) & (radial < self.magnet_radius_m)
        return body | magnet


def _bent_centerline(
    length_m: float, straight_m: float, ds_m: float, kappa_per_m: float, tau_per_m: float
):
    """Centerline from the base at the origin along world +x, with constant curvature and
    torsion (a helix arc, bent in 3-D) up to ``length_m - straight_m``, then straight."""
    n = round(length_m / ds_m) + 1
    n_bent = round((length_m - straight_m) / ds_m)
    p = np.zeros((n, 3))
    t, nrm = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    for i in range(1, n):
        k, tau = (kappa_per_m, tau_per_m) if i <= n_bent else (0.0, 0.0)
        # One Frenet step; small enough (ds * kappa ~ 1e-3 rad) for plain Euler integration.
        b = np.cross(t, nrm)
        t_new = t + ds_m * k * nrm
        nrm = nrm - ds_m * (k * t - tau * b)
        t = t_new / np.linalg.norm(t_new)
        nrm = nrm - (nrm @ t) * t
        nrm /= np.linalg.norm(nrm)
        p[i] = p[i - 1] + ds_m * t
    return p


def synthetic_catheter_scene(
    cameras: Sequence[Camera],
    *,
    length_m: float = 0.05,
    body_radius_m: float = 0.001,
    magnet_radius_m: float = 0.003,
    magnet_length_m: float = 0.006,
    kappa_per_m: float = 1 / 0.04,
    tau_per_m: float = 1 / 0.06,
    margin_px: int = 2,
) -> SyntheticCatheter:
    """The benchmark and test scene: a 50 mm catheter bent in 3-D with a magnet at the tip.

    Masks are rendered as supersets of the true silhouettes: the tube is cut into 0.25 mm
    slabs, each slab's two end rings are polygons circumscribing the circles (so they hold
    them), the convex hull of their projected points is filled, and the result is dilated by
    ``margin_px``. The slab hull misses the tube only by the slab's bend (sagitta < 1e-3 px
    here) and by distortion bending straight lines over a slab (< 0.01 px for the rig's
    lenses); the dilation covers both with a wide margin.
    """
    import cv2

    ds = 1e-5
    centerline = _bent_centerline(length_m, magnet_length_m, ds, kappa_per_m, tau_per_m)
    n_body = round((length_m - magnet_length_m) / ds) + 1
    step = 25  # 0.25 mm slabs
    sides = 48
    phi = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    grow = 1 / math.cos(math.pi / sides)  # polygon circumscribing the circle
    rings = []
    for i in range(0, len(centerline), step):
        lo_i, hi_i = max(i - 1, 0), min(i + 1, len(centerline) - 1)
        t = centerline[hi_i] - centerline[lo_i]
        t /= np.linalg.norm(t)
        e1 = np.cross(t, [0.0, 0.0, 1.0] if abs(t[2]) < 0.9 else [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(t, e1)
        # The magnet's first ring sits at the joint and has the magnet's radius.
        r = body_radius_m if i < n_body - 1 else magnet_radius_m
        rings.append(
            centerline[i] + grow * r * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
        )
    masks = []
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin_px + 1, 2 * margin_px + 1))
    for cam in cameras:
        mask = np.zeros((cam.height, cam.width), dtype=np.uint8)
        for a, b in itertools.pairwise(rings):
            uv = cam.project(np.vstack([a, b]))
            hull = cv2.convexHull((uv * 16).round().astype(np.int32))
            cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
        masks.append(cv2.dilate(mask, kernel) if margin_px > 0 else mask)
    return SyntheticCatheter(
        centerline_world=centerline,
        ds_m=ds,
        length_m=length_m,
        body_radius_m=body_radius_m,
        magnet_radius_m=magnet_radius_m,
        magnet_length_m=magnet_length_m,
        masks=masks,
    )
