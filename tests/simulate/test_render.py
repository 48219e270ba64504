"""The renderer's silhouettes against analytic projections and a brute-force reference."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from calibration import Camera, Rig
from pipeline.simulate.render import (
    RenderConfig,
    Renderer,
    catheter_cylinders,
    pixel_rays_world,
    ray_hits_cylinder,
    silhouette_masks,
    undistort_to_normalized,
)
from pipeline.types import Catheter

RIG_PATH = Path(__file__).resolve().parents[2] / "calibration" / "rigs" / "bigmag_synthetic.yaml"


@pytest.fixture(scope="module")
def rig() -> Rig:
    return Rig.load(RIG_PATH)


def _catheter(magnet_length_m=0.006) -> Catheter:
    return Catheter(
        length_m=0.05,
        body_radius_m=0.001,
        magnet_length_m=magnet_length_m,
        magnet_radius_m=0.003 if magnet_length_m > 0 else 0.001,
        dipole_Am2=0.158,
        body_mass_per_m_kg=3.8e-3,
        magnet_mass_kg=1.15e-3,
        EI_Nm2=4.7e-5,
    )


def _scaled(cam: Camera, f: float) -> Camera:
    """The same camera with an image ``f`` times smaller (pixel centres stay consistent)."""
    K = cam.K.copy()
    K[0, 0] *= f
    K[1, 1] *= f
    K[0, 2] = (K[0, 2] + 0.5) * f - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * f - 0.5
    size = (round(cam.width * f), round(cam.height * f))
    return Camera(cam.name, K, cam.dist, cam.T_cam_world, size)


def _arc(kappa: float, length: float, n: int = 401, plane_angle: float = 0.3):
    """Planar constant-curvature centerline from the origin along +x, bending in a tilted plane."""
    s = np.linspace(0.0, length, n)
    x = np.sin(kappa * s) / kappa
    d = (1 - np.cos(kappa * s)) / kappa
    normal = np.array([0.0, np.cos(plane_angle), np.sin(plane_angle)])
    pts = x[:, None] * np.array([1.0, 0, 0]) + d[:, None] * normal
    return s, pts, normal


def test_undistort_inverts_the_camera_model(rig):
    cam = rig.cameras["top"]
    rng = np.random.default_rng(1)
    uv = rng.uniform([0, 0], [cam.width - 1, cam.height - 1], size=(500, 2))
    origin, d = pixel_rays_world(cam, uv)
    back = cam.project(origin + 0.3 * d)
    assert np.max(np.abs(back - uv)) < 1e-9
    xy = undistort_to_normalized(cam, uv)
    assert xy.shape == (500, 2)


def test_ray_cylinder_test_matches_dense_sampling():
    """Closed-form ray/solid-cylinder test against a sampled inside function along each ray."""
    rng = np.random.default_rng(2)
    n = 150
    start = rng.normal(0, 0.01, (n, 3))
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    length = rng.uniform(0.001, 0.02, n)
    radius = rng.uniform(0.0005, 0.004, n)
    origin = np.array([0.0, 0.0, 0.3])
    target = start + axis * length[:, None] * rng.uniform(-0.3, 1.3, (n, 1))
    target += rng.normal(0, 0.004, (n, 3))
    d = target - origin
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # mitred caps: plane normals tilted up to ~17 degrees from the axis
    n0 = axis + rng.normal(0, 0.15, (n, 3))
    n1 = axis + rng.normal(0, 0.15, (n, 3))
    n0 /= np.linalg.norm(n0, axis=1, keepdims=True)
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    hit = ray_hits_cylinder(origin[None], d, start, axis, length, radius, n0, n1)
    # reference: g(t) = max(radial - r, -(n0.(p - a)), n1.(p - b)) <= 0 somewhere on the ray
    for i in range(n):
        t_mid = (start[i] - origin) @ d[i]  # the solid lies within +-25 mm of this
        t = np.linspace(t_mid - 0.025, t_mid + 0.025, 50001)  # 1 um steps
        p = origin + t[:, None] * d[i]
        w = p - start[i]
        ax = w @ axis[i]
        rad = np.linalg.norm(w - ax[:, None] * axis[i], axis=1)
        cap0 = -(w @ n0[i])
        cap1 = (w - length[i] * axis[i]) @ n1[i]
        g = np.maximum(np.maximum(rad - radius[i], cap0), cap1).min()
        if abs(g) > 2e-6:  # sampling resolution ~1e-6 m
            assert hit[i] == (g <= 0), i
    assert 0.2 < hit.mean() < 0.8  # both outcomes exercised


def _helix_curve(n=301):
    """A non-planar centerline of length 50 mm (a helix about +x, pitch 60 mm)."""
    s = np.linspace(0, 0.05, n)
    R, c = 0.008, 0.06 / (2 * np.pi)
    k = 1 / np.hypot(R, c)
    phi = s * k
    pts = np.stack([c * phi, R * np.sin(phi), R * (1 - np.cos(phi))], axis=1)
    return s, pts


@pytest.mark.parametrize("shape, scale", [("arc", 0.25), ("hairpin", 0.25), ("helix", 0.3)])
def test_mask_equals_brute_force_ray_test(rig, shape, scale):
    """Fill + exact band equals the exact ray test of every pixel near the catheter."""
    cat = _catheter()
    if shape == "arc":
        s, pts, _ = _arc(25.0, 0.05, plane_angle=0.7)
    elif shape == "hairpin":  # 180 degrees: the magnet comes back over the body
        s, pts, _ = _arc(np.pi / 0.047, 0.05, plane_angle=0.2)
    else:
        s, pts = _helix_curve()
    cyl = catheter_cylinders(pts, cat, s_m=s)
    for cam in (_scaled(c, scale) for c in rig.cameras.values()):
        mask = silhouette_masks([cam], cyl)[cam.name]
        ys, xs = np.nonzero(mask)
        assert xs.size > 500
        x0, x1, y0, y1 = xs.min() - 6, xs.max() + 7, ys.min() - 6, ys.max() + 7
        gy, gx = np.mgrid[y0:y1, x0:x1]
        uv = np.stack([gx.ravel(), gy.ravel()], axis=1).astype(float)
        origin, d = pixel_rays_world(cam, uv)
        ref = np.zeros(uv.shape[0], bool)
        for k in range(len(cyl)):
            ref |= ray_hits_cylinder(
                origin[None],
                d,
                cyl.start_world[k : k + 1],
                cyl.axis_world[k : k + 1],
                cyl.length_m[k : k + 1],
                cyl.radius_m[k : k + 1],
                cyl.start_normal_world[k : k + 1],
                cyl.end_normal_world[k : k + 1],
            )
        np.testing.assert_array_equal(mask[y0:y1, x0:x1], ref.reshape(gx.shape))
        assert mask.sum() == ref.sum()  # nothing outside the window


def _generator_curves(cam: Camera, a, e, r, t):
    """Images of the two contour generators of the infinite cylinder (a, e, r) seen from the
    camera centre: the lines where the tangent planes through the centre touch it."""
    C = cam.center_world
    w = C - a
    w_perp = w - (w @ e) * e
    D = np.linalg.norm(w_perp)
    wh = w_perp / D
    bh = np.cross(e, wh)
    alpha = np.arccos(r / D)
    curves = []
    for sgn in (1, -1):
        foot = a + r * (np.cos(alpha) * wh + sgn * np.sin(alpha) * bh)
        curves.append(cam.project(foot + t[:, None] * e))
    return curves


@pytest.mark.parametrize("camera", ["top", "side"])
def test_straight_catheter_silhouette_matches_contour_generators(rig, camera):
    """A straight catheter along +x: every column crossing the body's middle (and the magnet's
    middle) holds exactly the pixels between the images of the cylinder's contour generators."""
    cat = _catheter()
    cam = rig.cameras[camera]
    s = np.linspace(0, cat.length_m, 11)
    pts = np.stack([s, np.zeros_like(s), np.zeros_like(s)], axis=1)
    mask = silhouette_masks([cam], catheter_cylinders(pts, cat, s_m=s))[camera]
    e = np.array([1.0, 0, 0])
    for r, (s0, s1) in (
        (cat.body_radius_m, (0.01, 0.035)),
        (cat.magnet_radius_m, (0.0455, 0.0485)),
    ):
        t = np.linspace(s0 - 0.002, s1 + 0.002, 20001)
        curves = _generator_curves(cam, np.zeros(3), e, r, t)
        u_lo = int(np.ceil(max(c[:, 0].min() for c in curves))) + 1
        u_hi = int(np.floor(min(c[:, 0].max() for c in curves))) - 1
        cols = np.arange(u_lo, u_hi + 1)
        # keep columns well inside [s0, s1]
        u_axis = cam.project(np.stack([np.array([s0, 0, 0]), np.array([s1, 0, 0])]))[:, 0]
        cols = cols[(cols > min(u_axis)) & (cols < max(u_axis))]
        assert cols.size > 20
        edges = [np.interp(cols, c[:, 0], c[:, 1]) for c in curves]  # u increases along +x
        v_lo, v_hi = np.minimum(*edges), np.maximum(*edges)
        rows = np.arange(cam.height)[:, None]
        expected = (rows > v_lo[None, :]) & (rows < v_hi[None, :])
        near = (np.abs(rows - v_lo[None, :]) < 1e-3) | (np.abs(rows - v_hi[None, :]) < 1e-3)
        got = mask[:, cols]
        assert np.array_equal(got[~near], expected[~near])
        # the silhouette width is the analytic one: ~2 r f / z px
        assert abs(got.sum(axis=0).mean() - (v_hi - v_lo).mean()) < 1.0


def _arc_point_tangent(phi, kappa, normal):
    x = np.array([1.0, 0, 0])
    p = (np.sin(phi) / kappa)[:, None] * x + ((1 - np.cos(phi)) / kappa)[:, None] * normal
    t = np.cos(phi)[:, None] * x + np.sin(phi)[:, None] * normal
    return p, t


def _disc_distance(origin, d, phi, kappa, normal):
    """Distance from arc(phi) to where the ray meets the normal plane at phi (the tube is the
    union of these discs: the ray is inside the tube at phi when the distance is below r)."""
    p, t = _arc_point_tangent(phi, kappa, normal)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = ((p - origin) * t).sum(1) / (t @ d)
    q = origin + lam[:, None] * d
    return np.linalg.norm(q - p, axis=1)


def test_arc_silhouette_matches_the_torus_tube(rig):
    """Constant curvature 100 1/m: a pixel is in the mask exactly when its ray passes through
    one of the tube's cross-section discs (the continuum tube, flat end caps included)."""
    import cv2

    cat = _catheter(magnet_length_m=0.0)
    kappa, length = 100.0, 0.03
    s, pts, normal = _arc(kappa, length, n=61, plane_angle=1.2)
    cam = rig.cameras["side"]
    mask = silhouette_masks([cam], catheter_cylinders(pts, cat, s_m=s))["side"]
    m8 = mask.astype(np.uint8)
    k5 = np.ones((5, 5), np.uint8)
    ys, xs = np.nonzero((cv2.dilate(m8, k5) - cv2.erode(m8, k5)) > 0)
    origin, d = pixel_rays_world(cam, np.stack([xs, ys], 1).astype(float))
    phi = np.linspace(0.0, kappa * length, 1201)
    checked = 0
    for i in range(xs.size):
        dist = _disc_distance(origin, d[i], phi, kappa, normal)
        j = int(np.nanargmin(dist))
        lo, hi = phi[max(j - 2, 0)], phi[min(j + 2, phi.size - 1)]
        dmin = np.nanmin(_disc_distance(origin, d[i], np.linspace(lo, hi, 1001), kappa, normal))
        # chords of 0.25 mm cut the arc by kappa*h^2/8 = 0.8 um; skip rays that close to r
        if abs(dmin - cat.body_radius_m) < 2e-6:
            continue
        assert mask[ys[i], xs[i]] == (dmin < cat.body_radius_m), (xs[i], ys[i], dmin)
        checked += 1
    assert checked > 0.97 * xs.size > 1500


def test_render_images_masks_and_determinism(rig):
    small = Rig({n: _scaled(c, 0.5) for n, c in rig.cameras.items()})
    cat = _catheter()
    s, pts, _ = _arc(20.0, 0.05)
    r = Renderer(small, cat, RenderConfig(), seed=3)
    a = r.render(pts, s_m=s, frame_seed=0)
    b = r.render(pts, s_m=s, frame_seed=0)
    c = r.render(pts, s_m=s, frame_seed=1)
    for name, cam in small.cameras.items():
        img, mask = a.images[name], a.masks[name]
        assert img.dtype == np.uint8 and img.shape == (cam.height, cam.width)
        assert mask.dtype == bool and mask.shape == img.shape
        assert np.array_equal(img, b.images[name])  # reproducible
        assert not np.array_equal(img, c.images[name])  # fresh noise per frame
        assert np.array_equal(mask, c.masks[name])
        bg = r.background(name).astype(float)
        diff = bg - img
        # the catheter is darker than the background inside the mask, noise only outside it
        assert np.median(diff[mask]) > 40
        far = ~(np.asarray(__import__("cv2").dilate(mask.astype(np.uint8), np.ones((9, 9)))) > 0)
        assert abs(diff[far].mean()) < 0.3 and diff[far].std() < 3.0
    colour = Renderer(
        small, cat, replace(RenderConfig(), color=True, phantom_tint=(0.8, 0.85, 1.0))
    )
    im = colour.render(pts, s_m=s, frame_seed=0).images["top"]
    assert im.shape == (small["top"].height, small["top"].width, 3)
    assert im[..., 0].mean() < im[..., 2].mean()  # tinted: less blue than red


def test_out_of_view_and_bad_input(rig):
    cat = _catheter()
    s = np.linspace(0, 0.05, 5)
    far = np.stack([s + 1.0, np.zeros_like(s), np.zeros_like(s)], axis=1)
    masks = silhouette_masks(rig, catheter_cylinders(far, cat, s_m=s))
    assert all(not m.any() for m in masks.values())
    with pytest.raises(ValueError, match="non-finite"):
        catheter_cylinders(np.full((5, 3), np.nan), cat)
    with pytest.raises(ValueError, match="no camera"):
        Renderer(rig, cat, cameras=["front"])
