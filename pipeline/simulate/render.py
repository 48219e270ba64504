"""Camera renderer: the catheter's surface seen by each camera of a rig, and its exact silhouette.

The catheter is a tube of radius ``body_radius_m`` along its centerline from the base (s = 0) to
the magnet, and a rigid cylinder of radius ``magnet_radius_m`` (the ring magnet, thesis §2.1:
6 mm wide) over the last ``magnet_length_m``. The tube is a chain of short straight cylinders
with mitred joints (neighbours share the bisecting plane, so the chain is watertight) and end
faces normal to the true tangent; with chords of at most 0.25 mm it departs from the continuum
tube by the chord sagitta kappa*h^2/8 (1.6 um at 200 1/m, 0.02 px here).

Silhouette (the truth masks): a pixel belongs to the mask when the viewing ray through its centre
(OpenCV: pixel centres at integer coordinates) meets the solid. Two steps keep that exact and fast:

1. Each (mitred) cylinder is the convex hull of its two end faces, so its image (pinhole) is the
   convex hull of the images of the two faces. Polygons circumscribing the faces are projected
   with the full camera model (``Camera.project``, distortion included) and filled with
   ``cv2.fillConvexPoly`` at 1/256 px. That fill is a superset of the silhouette by < 0.6 px.
2. Only pixels in a band around the filled outline (dilation minus erosion, 3x3) are decided
   exactly: each is undistorted to its viewing ray (Newton on the distortion model) and
   intersected in closed form with the cylinders whose image can reach it.

Appearance: a textured, vignetted background (a gel phantom with blotches and specks, optionally
tinted), a cylinder-shaded dark body and a brighter metallic magnet with a specular stripe, an
optical blur (Gaussian PSF, which also anti-aliases the edges) and sensor noise (read noise plus
shot noise, in grey levels). Output is 8-bit grey (or BGR with ``color=True``).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from calibration import Camera, Rig
from pipeline.types import Catheter


@dataclass(frozen=True)
class RenderConfig:
    """Appearance of rendered images (grey levels are 0..255).

    ``noise_read_dn`` and ``noise_shot_gain`` make the sensor noise standard deviation
    ``sqrt(read^2 + gain * I)`` at intensity ``I``. ``phantom_tint`` (B, G, R multipliers in 0..1)
    tints everything seen through a gel phantom; ``None`` means no phantom.
    """

    color: bool = False
    max_segment_m: float = 0.25e-3
    n_circle: int = 48
    background_level: float = 175.0
    background_blotch: float = 14.0  # grey levels, low-frequency phantom inhomogeneity
    background_grain: float = 1.0  # grey levels, fine texture
    background_specks: int = 60  # small bubbles/dust in the phantom
    vignetting: float = 0.25  # relative darkening at the image corners
    body_albedo: float = 55.0
    magnet_albedo: float = 95.0
    ambient: float = 0.35
    specular: float = 45.0
    specular_power: float = 30.0
    phantom_tint: tuple[float, float, float] | None = None
    blur_sigma_px: float = 0.9
    noise_read_dn: float = 0.8
    noise_shot_gain: float = 0.01
    png_compression: int = 6


@dataclass(frozen=True)
class Cylinders:
    """Straight solid cylinders (K of them) making up the catheter, world frame, m."""

    start_world: np.ndarray  # (K, 3)
    axis_world: np.ndarray  # (K, 3) unit
    length_m: np.ndarray  # (K,)
    radius_m: np.ndarray  # (K,)
    is_magnet: np.ndarray  # (K,) bool
    start_normal_world: np.ndarray | None = None  # (K, 3) unit cap-plane normals (default: axis)
    end_normal_world: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.start_normal_world is None:
            object.__setattr__(self, "start_normal_world", self.axis_world)
        if self.end_normal_world is None:
            object.__setattr__(self, "end_normal_world", self.axis_world)

    def __len__(self) -> int:
        return int(self.length_m.shape[0])

    @property
    def end_world(self) -> np.ndarray:
        return self.start_world + self.axis_world * self.length_m[:, None]


@dataclass(frozen=True)
class RenderedFrame:
    """Images (uint8, H×W or H×W×3) and exact silhouettes (bool H×W) by camera."""

    images: dict[str, np.ndarray]
    masks: dict[str, np.ndarray]
    timings_s: dict[str, float] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------
# geometry


def _resample(centerline_world, s_m, tangents_world, s_new) -> tuple[np.ndarray, np.ndarray]:
    """Positions and unit tangents at arc lengths ``s_new`` along a centerline given at ``s_m``.

    Cubic Hermite with the rod's tangents when known (the solver's frames), else a cubic spline;
    either is exact to far below a pixel for a smooth rod sampled at ~1 mm.
    """
    from scipy.interpolate import CubicHermiteSpline, CubicSpline

    if len(s_m) < 3:
        p = np.stack([np.interp(s_new, s_m, centerline_world[:, i]) for i in range(3)], axis=1)
        d = np.broadcast_to(centerline_world[-1] - centerline_world[0], p.shape).copy()
    else:
        if tangents_world is not None:
            f = CubicHermiteSpline(s_m, centerline_world, tangents_world, axis=0)
        else:
            f = CubicSpline(s_m, centerline_world, axis=0)
        p, d = f(s_new), f(s_new, 1)
    return p, d / np.linalg.norm(d, axis=1, keepdims=True)


def catheter_cylinders(
    centerline_world: np.ndarray,
    catheter: Catheter,
    *,
    s_m: np.ndarray | None = None,
    tangents_world: np.ndarray | None = None,
    max_segment_m: float = 0.25e-3,
) -> Cylinders:
    """The catheter's solid as cylinders: body chords of at most ``max_segment_m``, then the magnet.

    ``centerline_world`` (M, 3) runs base to tip over the catheter's full length; ``s_m`` (M,)
    are its arc lengths (default: cumulative chord length). The magnet is rigid: one cylinder
    from s = L - magnet_length to the tip. ``magnet_length_m = 0`` draws no magnet.
    """
    c = np.asarray(centerline_world, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 3 or c.shape[0] < 2:
        raise ValueError(f"centerline_world must be (M>=2, 3), got {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError("centerline_world holds non-finite values")
    if s_m is None:
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    else:
        s = np.asarray(s_m, dtype=np.float64)
        if s.shape != (c.shape[0],) or np.any(np.diff(s) <= 0):
            raise ValueError("s_m must be (M,) and strictly increasing")
    t = None if tangents_world is None else np.asarray(tangents_world, dtype=np.float64)
    L = float(s[-1])
    lm = min(max(float(catheter.magnet_length_m), 0.0), L)
    s_body = L - lm
    parts = []
    if s_body > 1e-9:
        n = max(1, math.ceil(s_body / max_segment_m))
        nodes, tang = _resample(c, s, t, np.linspace(s[0], s_body, n + 1))
        axis = np.diff(nodes, axis=0)
        # mitred joints: neighbouring chords share the bisecting plane, so the chain is a
        # watertight polyline tube; the two end faces are normal to the true tangent
        mitre = axis[:-1] / np.linalg.norm(axis[:-1], axis=1, keepdims=True)
        mitre += axis[1:] / np.linalg.norm(axis[1:], axis=1, keepdims=True)
        n_start = np.concatenate([tang[:1], mitre])
        n_end = np.concatenate([mitre, tang[-1:]])
        radius = np.full(n, float(catheter.body_radius_m))
        parts.append((nodes[:-1], nodes[1:], radius, np.zeros(n, bool), n_start, n_end))
    if lm > 1e-9:
        p, _ = _resample(c, s, t, np.array([s_body, L]))
        ax = p[1:] - p[:1]
        r = np.array([float(catheter.magnet_radius_m)])
        parts.append((p[:1], p[1:], r, np.ones(1, bool), ax, ax))
    a, b, radius, magnet, n0, n1 = (np.concatenate(x) for x in zip(*parts, strict=True))
    d = b - a
    length = np.linalg.norm(d, axis=1)
    if np.any(length <= 0):
        raise ValueError("centerline has coincident points")
    e = d / length[:, None]
    n0 = n0 / np.linalg.norm(n0, axis=1, keepdims=True)
    n1 = n1 / np.linalg.norm(n1, axis=1, keepdims=True)
    return Cylinders(a, e, length, radius, magnet, n0, n1)


def undistort_to_normalized(camera: Camera, uv: np.ndarray, iterations: int = 4) -> np.ndarray:
    """Normalised image coordinates (x, y) (z = 1) of pixels ``uv`` (N, 2): the inverse of the
    distortion model of ``Camera.project``, solved by Newton's method (converges to ~1e-15 for
    mild distortion in a few steps)."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    K = camera.K
    yd = (uv[:, 1] - K[1, 2]) / K[1, 1]
    xd = (uv[:, 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]
    k1, k2, p1, p2, k3 = camera.dist
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        dR = k1 + 2 * k2 * r2 + 3 * k3 * r2 * r2
        fx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
        fy = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
        j11 = radial + 2 * x * x * dR + 2 * p1 * y + 6 * p2 * x
        j12 = 2 * x * y * dR + 2 * p1 * x + 2 * p2 * y
        j22 = radial + 2 * y * y * dR + 6 * p1 * y + 2 * p2 * x
        det = j11 * j22 - j12 * j12
        x = x - (j22 * fx - j12 * fy) / det
        y = y - (j11 * fy - j12 * fx) / det
    return np.stack([x, y], axis=1)


def pixel_rays_world(camera: Camera, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Viewing rays of pixels ``uv`` (N, 2): origin (3,) (the optical centre) and unit
    directions (N, 3), world frame."""
    xy = undistort_to_normalized(camera, uv)
    d_cam = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
    d = d_cam @ camera.T_cam_world[:3, :3]  # R^T d for each row
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return camera.center_world, d


def ray_hits_cylinder(
    origin: np.ndarray,
    direction: np.ndarray,
    start: np.ndarray,
    axis: np.ndarray,
    length: np.ndarray,
    radius: np.ndarray,
    start_normal: np.ndarray | None = None,
    end_normal: np.ndarray | None = None,
) -> np.ndarray:
    """Whether rays ``origin + t*direction`` (t >= 0, ``direction`` unit) meet solid cylinders.

    A solid is the infinite cylinder of ``radius`` about the axis through ``start`` along
    ``axis``, cut by the cap plane through ``start`` (normal ``start_normal``, default the axis)
    and the one through ``start + length*axis`` (``end_normal``). The ray is inside the infinite
    cylinder for t in a closed interval (a quadratic in t) and on the inner side of each plane
    on a half-line; the solid is hit when all overlap at some t >= 0. Vectorised over rows.
    """
    direction, start, axis = np.broadcast_arrays(
        np.asarray(direction, np.float64),
        np.asarray(start, np.float64),
        np.asarray(axis, np.float64),
    )
    n0 = axis if start_normal is None else np.broadcast_to(start_normal, axis.shape)
    n1 = axis if end_normal is None else np.broadcast_to(end_normal, axis.shape)
    w = np.asarray(origin, dtype=np.float64) - start
    w_par = np.einsum("ij,ij->i", w, axis)
    w_perp = w - w_par[:, None] * axis
    w1 = w - axis * np.asarray(length, np.float64).reshape(-1, 1)
    return _hits(
        np.einsum("ij,ij->i", direction, axis),
        np.einsum("ij,ij->i", w_perp, direction),
        np.einsum("ij,ij->i", w_perp, w_perp),
        np.asarray(radius, np.float64),
        np.einsum("ij,ij->i", n0, w),
        np.einsum("ij,ij->i", n0, direction),
        np.einsum("ij,ij->i", n1, w1),
        np.einsum("ij,ij->i", n1, direction),
    )


def _hits(u_par, B, wp2, radius, c0, g0, c1, g1) -> np.ndarray:
    """Core of :func:`ray_hits_cylinder`, for a unit ray direction u and w = origin - start:
    u_par = u.e, B = w_perp.u, wp2 = |w_perp|^2 (w_perp = w - (w.e) e); the caps are
    c0 + t g0 >= 0 (c0 = n0.w, g0 = n0.u) and c1 + t g1 <= 0 (c1 = n1.(w - L e), g1 = n1.u)."""
    A = 1.0 - u_par * u_par  # |u_perp|^2 for unit u
    C = wp2 - radius * radius
    disc = B * B - A * C
    parallel = A < 1e-14
    with np.errstate(divide="ignore", invalid="ignore"):
        sq = np.sqrt(np.maximum(disc, 0.0))
        lo = np.where(parallel, 0.0, (-B - sq) / A)
        hi = np.where(parallel, np.inf, (-B + sq) / A)
        ok = np.where(parallel, C <= 0, disc >= 0)
        for c, g, sign in ((c0, g0, 1.0), (c1, g1, -1.0)):
            # sign * (c + t g) >= 0
            gs, cs = sign * g, sign * c
            root = -cs / gs
            flat = np.abs(gs) < 1e-14
            lo = np.where(~flat & (gs > 0), np.maximum(lo, root), lo)
            hi = np.where(~flat & (gs < 0), np.minimum(hi, root), hi)
            ok &= ~flat | (cs >= 0)
    return ok & (np.maximum(lo, 0.0) <= hi)


def _disc_polygons(cyl: Cylinders, n: int) -> np.ndarray:
    """World points (K, 2n, 3): polygons circumscribing both end discs of every cylinder."""
    e = cyl.axis_world
    helper = np.where(np.abs(e[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    n1 = np.cross(e, helper)
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    n2 = np.cross(e, n1)
    phi = np.arange(n) * (2 * np.pi / n)
    R = cyl.radius_m / math.cos(math.pi / n)  # circumscribed: the polygon contains the disc
    ring = (
        np.cos(phi)[None, :, None] * n1[:, None, :] + np.sin(phi)[None, :, None] * n2[:, None, :]
    ) * R[:, None, None]
    # slide the ring along the axis onto each (possibly mitred) cap plane
    n0, n1 = cyl.start_normal_world, cyl.end_normal_world
    lam0 = -np.einsum("kjc,kc->kj", ring, n0) / np.einsum("kc,kc->k", e, n0)[:, None]
    lam1 = -np.einsum("kjc,kc->kj", ring, n1) / np.einsum("kc,kc->k", e, n1)[:, None]
    a = cyl.start_world[:, None, :] + ring + lam0[:, :, None] * e[:, None, :]
    b = cyl.end_world[:, None, :] + ring + lam1[:, :, None] * e[:, None, :]
    return np.concatenate([a, b], axis=1)


@dataclass
class _Silhouette:
    mask: np.ndarray  # bool (H, W) full image
    roi: tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive) holding everything drawn
    magnet: np.ndarray | None  # bool ROI-sized: pixels of the magnet (approximate outline)
    axis_px: list[np.ndarray]  # projected axis polylines (body, magnet) in ROI coordinates


_K3 = np.ones((3, 3), np.uint8)


def _silhouette(camera: Camera, cyl: Cylinders, n_circle: int, margin_px: int = 6) -> _Silhouette:
    W, H = camera.image_size
    pts_world = _disc_polygons(cyl, n_circle)
    K = len(cyl)
    uv = camera.project(pts_world.reshape(-1, 3)).reshape(K, 2 * n_circle, 2)
    if not np.all(np.isfinite(uv)):
        raise ValueError(f"camera {camera.name!r}: part of the catheter is at or behind the camera")
    full = np.zeros((H, W), bool)
    lo = np.floor(uv.reshape(-1, 2).min(axis=0)).astype(int) - margin_px
    hi = np.ceil(uv.reshape(-1, 2).max(axis=0)).astype(int) + margin_px + 1
    x0, y0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
    x1, y1 = min(int(hi[0]), W), min(int(hi[1]), H)
    if x1 <= x0 or y1 <= y0:
        return _Silhouette(full, (0, 0, 0, 0), None, [])
    label = np.zeros((y1 - y0, x1 - x0), np.uint8)
    local = (uv - np.array([x0, y0])) * 256.0
    # the fixed-point fill needs coordinates inside int32; clamp far-off points (out of view)
    local = np.clip(np.round(local), -(2**28), 2**28).astype(np.int32)
    for k in range(K):
        hull = cv2.convexHull(local[k])
        cv2.fillConvexPoly(label, hull, 2 if cyl.is_magnet[k] else 1, cv2.LINE_8, 8)
    filled = (label > 0).astype(np.uint8)
    # the fill overshoots the silhouette by < 0.6 px (OpenCV rounds span ends to the nearest
    # pixel, plus the circumscribed polygons), less than the 0.707 px by which a pixel outside
    # has an outward neighbour outside too: the 3x3 erosion is surely inside
    sure = cv2.erode(filled, _K3)
    band = cv2.dilate(filled, _K3) & (1 - sure)
    inside = sure.astype(bool)
    ys, xs = np.nonzero(band)
    if xs.size:
        inside[ys, xs] = _exact_test(camera, cyl, uv, xs + x0, ys + y0)
    full[y0:y1, x0:x1] = inside
    # projected axes for shading
    axis_world = np.concatenate([cyl.start_world, cyl.end_world[-1:]], axis=0)
    axis_px = camera.project(axis_world) - np.array([x0, y0])
    body = ~cyl.is_magnet
    polylines = []
    if body.any():
        nb = int(body.sum())
        polylines.append(axis_px[: nb + 1])
    if cyl.is_magnet.any():
        polylines.append(axis_px[-2:])
    magnet = (label == 2) & inside if cyl.is_magnet.any() else None
    return _Silhouette(full, (x0, y0, x1, y1), magnet, polylines)


def _exact_test(camera: Camera, cyl: Cylinders, uv: np.ndarray, xs: np.ndarray, ys: np.ndarray):
    """Exact inside test of pixels (xs, ys) against the cylinders that can reach them."""
    K = len(cyl)
    centre = uv.mean(axis=1)  # (K, 2)
    reach = np.linalg.norm(uv - centre[:, None, :], axis=2).max(axis=1) + 1.5
    # pair pixels with cylinders by a window search along the longer image axis
    spread = np.ptp(xs) >= np.ptp(ys)
    a_pix, b_pix = (xs, ys) if spread else (ys, xs)
    a_cyl, b_cyl = (centre[:, 0], centre[:, 1]) if spread else (centre[:, 1], centre[:, 0])
    order = np.argsort(a_pix, kind="stable")
    a_sorted = a_pix[order]
    lo = np.searchsorted(a_sorted, a_cyl - reach, "left")
    hi = np.searchsorted(a_sorted, a_cyl + reach, "right")
    counts = hi - lo
    total = int(counts.sum())
    result = np.zeros(xs.shape[0], bool)
    if total == 0:
        return result
    seg = np.repeat(np.arange(K), counts)
    offs = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    pix = order[np.repeat(lo, counts) + offs]
    keep = (a_pix[pix] - a_cyl[seg]) ** 2 + (b_pix[pix] - b_cyl[seg]) ** 2 <= reach[seg] ** 2
    seg, pix = seg[keep], pix[keep]
    # one ray per candidate pixel; per-cylinder terms of the ray test computed once
    origin, dirs = pixel_rays_world(camera, np.stack([xs, ys], axis=1).astype(np.float64))
    w = origin[None, :] - cyl.start_world  # (K, 3)
    e = cyl.axis_world
    w_par = np.einsum("ij,ij->i", w, e)
    w_perp = w - w_par[:, None] * e
    wp2 = np.einsum("ij,ij->i", w_perp, w_perp)
    n0, n1 = cyl.start_normal_world, cyl.end_normal_world
    c0 = np.einsum("ij,ij->i", n0, w)
    c1 = np.einsum("ij,ij->i", n1, w - e * cyl.length_m[:, None])
    # ray directions against the per-cylinder vectors, pair by pair
    V = np.stack([e, w_perp, n0, n1], axis=1)  # (K, 4, 3)
    dots = np.einsum("pc,pjc->pj", dirs[pix], V[seg])
    hit = _hits(
        dots[:, 0],
        dots[:, 1],
        wp2[seg],
        cyl.radius_m[seg],
        c0[seg],
        dots[:, 2],
        c1[seg],
        dots[:, 3],
    )
    result[pix[hit]] = True
    return result


def silhouette_masks(
    rig: Rig | Sequence[Camera], cyl: Cylinders, n_circle: int = 48
) -> dict[str, np.ndarray]:
    """Exact silhouettes (bool H×W) of the cylinders in every camera."""
    cams = rig.cameras.values() if isinstance(rig, Rig) else rig
    return {c.name: _silhouette(c, cyl, n_circle).mask for c in cams}


# ----------------------------------------------------------------------------------------------
# appearance


def _stable_seed(*parts) -> int:
    h = hashlib.blake2b(repr(parts).encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") & 0x7FFFFFFF


def _tint_factor(config: RenderConfig) -> np.ndarray:
    if config.phantom_tint is None:
        return np.ones(3 if config.color else 1, np.float32)
    t = np.asarray(config.phantom_tint, np.float32)
    if config.color:
        return t
    return np.array([0.114 * t[0] + 0.587 * t[1] + 0.299 * t[2]], np.float32)  # BGR luma


def render_background(camera: Camera, config: RenderConfig, seed: int) -> np.ndarray:
    """The noise-free background (float32 H×W, or H×W×3 with ``color``) of one camera.

    A vignetted, gently lit phantom: low-frequency blotches, a fine grain, a few specks (bubbles
    or dust), all reproducible from ``seed`` and the camera's name.
    """
    W, H = camera.image_size
    rng = np.random.default_rng(_stable_seed("background", seed, camera.name))
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    rx, ry = (xx - W / 2) / (W / 2), (yy - H / 2) / (H / 2)
    light = 1.0 - config.vignetting * 0.5 * (rx * rx + ry * ry)
    light *= 1.0 + 0.05 * (rng.uniform(-1, 1) * rx + rng.uniform(-1, 1) * ry)
    coarse = rng.standard_normal((H // 48 + 3, W // 48 + 3)).astype(np.float32)
    coarse = cv2.GaussianBlur(coarse, (0, 0), 1.2)
    coarse = cv2.resize(coarse, (W, H), interpolation=cv2.INTER_CUBIC)
    coarse *= config.background_blotch / max(float(coarse.std()), 1e-6)
    bg = config.background_level * light + coarse
    if config.background_grain > 0:
        grain = cv2.GaussianBlur(rng.standard_normal((H, W)).astype(np.float32), (0, 0), 1.5)
        bg += grain * (config.background_grain / max(float(grain.std()), 1e-6))
    for _ in range(config.background_specks):
        cx, cy = rng.uniform(0, W), rng.uniform(0, H)
        r = rng.uniform(1.5, 6.0)
        depth = rng.uniform(-35, 20)
        x0, x1 = int(max(cx - 3 * r, 0)), int(min(cx + 3 * r + 1, W))
        y0, y1 = int(max(cy - 3 * r, 0)), int(min(cy + 3 * r + 1, H))
        d2 = (xx[y0:y1, x0:x1] - cx) ** 2 + (yy[y0:y1, x0:x1] - cy) ** 2
        bg[y0:y1, x0:x1] += depth * np.exp(-d2 / (2 * r * r))
    bg = cv2.GaussianBlur(bg, (0, 0), config.blur_sigma_px) if config.blur_sigma_px > 0 else bg
    if config.color:
        # a faint warm cast of the lamp; the phantom tint is applied on top
        bg = np.stack([bg * 0.96, bg * 1.0, bg * 1.03], axis=2)
    tint = _tint_factor(config)
    bg = bg * (tint if config.color else tint[0])
    return np.clip(bg, 0, 255).astype(np.float32)


def _shade(sil: _Silhouette, config: RenderConfig) -> tuple[np.ndarray, np.ndarray]:
    """Catheter intensity times coverage (float32 ROI) and the coverage (float32 ROI, 0/1)."""
    x0, y0, x1, y1 = sil.roi
    m8 = sil.mask[y0:y1, x0:x1].astype(np.uint8)
    axis_img = np.full(m8.shape, 255, np.uint8)
    for line in sil.axis_px:
        pts = np.round(line * 16).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(axis_img, [pts], False, 0, 1, cv2.LINE_8, 4)
    d_axis = cv2.distanceTransform(axis_img, cv2.DIST_L2, 3)
    d_edge = cv2.distanceTransform(m8, cv2.DIST_L2, 3)
    ys, xs = np.nonzero(m8)
    da, de = d_axis[ys, xs], d_edge[ys, xs]
    # normalised position across the tube: 0 on the axis, 1 at the outline; a cylinder lit from
    # the camera is Lambertian with cos = sqrt(1 - t^2), plus a Phong stripe cos^p
    t = da / np.maximum(da + de - 0.5, 0.5)
    c2 = np.clip(1.0 - t * t, 0.0, 1.0)
    albedo = np.full(xs.shape, config.body_albedo, np.float32)
    spec = np.full(xs.shape, config.specular * 0.4, np.float32)
    if sil.magnet is not None:
        mag = sil.magnet[ys, xs]
        albedo[mag] = config.magnet_albedo
        spec[mag] = config.specular
    value = albedo * (config.ambient + (1 - config.ambient) * np.sqrt(c2))
    value += spec * np.exp(0.5 * config.specular_power * np.log(np.maximum(c2, 1e-12)))
    shade = np.zeros(m8.shape, np.float32)
    shade[ys, xs] = value
    return shade, m8.astype(np.float32)


class Renderer:
    """Renders catheter shapes into the cameras of a rig (one instance per process).

    ``render(centerline_world, frame_seed=i)`` returns 8-bit images and exact masks by camera;
    ``background(name)`` is the catheter-free view (what ``images/background_<cam>.png`` holds:
    the noise-free mean, as if averaged over many frames).
    """

    def __init__(
        self,
        rig: Rig,
        catheter: Catheter,
        config: RenderConfig | None = None,
        *,
        seed: int = 0,
        cameras: Sequence[str] | None = None,
    ):
        self.rig = rig
        self.catheter = catheter
        self.config = config or RenderConfig()
        self.seed = int(seed)
        names = list(cameras) if cameras is not None else rig.names
        missing = [n for n in names if n not in rig.cameras]
        if missing:
            raise ValueError(f"rig has no camera(s) {missing}; it has {rig.names}")
        self.cameras = names
        self._bg: dict[str, np.ndarray] = {}
        self._bank: dict[str, np.ndarray] = {}
        self._tint = _tint_factor(self.config)

    def _background_f32(self, name: str) -> np.ndarray:
        if name not in self._bg:
            self._bg[name] = render_background(self.rig.cameras[name], self.config, self.seed)
        return self._bg[name]

    def background(self, name: str) -> np.ndarray:
        """The catheter-free background of camera ``name`` as 8-bit."""
        return cv2.convertScaleAbs(self._background_f32(name))

    def cylinders(self, centerline_world, *, s_m=None, tangents_world=None) -> Cylinders:
        return catheter_cylinders(
            centerline_world,
            self.catheter,
            s_m=s_m,
            tangents_world=tangents_world,
            max_segment_m=self.config.max_segment_m,
        )

    def masks(self, centerline_world, *, s_m=None, tangents_world=None) -> dict[str, np.ndarray]:
        cyl = self.cylinders(centerline_world, s_m=s_m, tangents_world=tangents_world)
        return {
            n: _silhouette(self.rig.cameras[n], cyl, self.config.n_circle).mask
            for n in self.cameras
        }

    def render(
        self, centerline_world, *, s_m=None, tangents_world=None, frame_seed: int = 0
    ) -> RenderedFrame:
        import time

        cfg = self.config
        t_start = time.perf_counter()
        cyl = self.cylinders(centerline_world, s_m=s_m, tangents_world=tangents_world)
        images, masks = {}, {}
        t_mask = 0.0
        for name in self.cameras:
            cam = self.rig.cameras[name]
            t0 = time.perf_counter()
            sil = _silhouette(cam, cyl, cfg.n_circle)
            t_mask += time.perf_counter() - t0
            masks[name] = sil.mask
            images[name] = self._compose(name, sil, frame_seed)
        total = time.perf_counter() - t_start
        return RenderedFrame(images, masks, {"mask": t_mask, "render": total})

    def _noise_window(self, name: str, shape: tuple[int, ...], frame_seed: int) -> np.ndarray:
        """Standard-normal sensor noise for one image: a window of a per-camera bank of
        independent Gaussian samples (two image sizes long) at an offset drawn from the frame's
        seed. Each pixel's noise is a fresh bank sample in every frame unless two offsets
        coincide; drawing 2.4 M normals per image instead would cost ~10 ms."""
        size = int(np.prod(shape))
        if name not in self._bank:
            rng = np.random.default_rng(_stable_seed("noise-bank", self.seed, name))
            self._bank[name] = rng.standard_normal(2 * size, dtype=np.float32)
        off = int(
            np.random.default_rng(_stable_seed("noise", self.seed, frame_seed, name)).integers(size)
        )
        return self._bank[name][off : off + size].reshape(shape)

    def _compose(self, name: str, sil: _Silhouette, frame_seed: int) -> np.ndarray:
        cfg = self.config
        bg = self._background_f32(name)
        noisy = cfg.noise_read_dn > 0 or cfg.noise_shot_gain > 0
        if noisy:
            noise = self._noise_window(name, bg.shape, frame_seed)
            # background: one noise level at the mean background intensity (shot noise varies by
            # a few per cent across it); the catheter region below gets its exact level
            sigma_bg = math.sqrt(cfg.noise_read_dn**2 + cfg.noise_shot_gain * float(bg.mean()))
            img = cv2.scaleAdd(noise, sigma_bg, bg)
        else:
            img = bg.copy()
        x0, y0, x1, y1 = sil.roi
        if x1 > x0:
            shade, cover = _shade(sil, cfg)
            if cfg.blur_sigma_px > 0:
                # blur of the composite, with the (already smooth) background factored out
                cover = cv2.GaussianBlur(cover, (0, 0), cfg.blur_sigma_px)
                shade = cv2.GaussianBlur(shade, (0, 0), cfg.blur_sigma_px)
            bg_roi = bg[y0:y1, x0:x1]
            if cfg.color:
                clean = (
                    bg_roi * (1 - cover[:, :, None]) + shade[:, :, None] * self._tint[None, None, :]
                )
            else:
                clean = bg_roi * (1 - cover) + shade * self._tint[0]
            if noisy:
                sig = np.sqrt(cfg.noise_read_dn**2 + cfg.noise_shot_gain * np.maximum(clean, 0))
                clean += noise[y0:y1, x0:x1] * sig
            img[y0:y1, x0:x1] = np.maximum(clean, 0)
        # saturating conversion to 8 bit (rounds; the background never comes near 0)
        return cv2.convertScaleAbs(img)
