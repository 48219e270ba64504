"""The imaging conditions' physics against references (pipeline/simulate/imaging.py)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from calibration import Camera, Rig
from pipeline.simulate import imaging as im
from pipeline.simulate.imaging_render import (
    ImagingRenderer,
    imaging_sequence,
    write_imaging_recording,
)
from pipeline.simulate.scenarios import check_in_view


@pytest.fixture(scope="module")
def seq():
    return imaging_sequence(8)


# ----------------------------------------------------------------------------- EMVA 1288 camera


def _native_dn(cam: im.EmvaCamera, stored: np.ndarray) -> np.ndarray:
    return stored.astype(np.float64) / (1 if cam.bits == 8 else 2 ** (16 - cam.bits))


@pytest.mark.parametrize("bits,gain_db", [(12, 24.0), (10, 12.0)])
def test_photon_transfer_curve(bits, gain_db):
    """Mean and variance of flat fields follow the PTC, sigma_y^2 = K^2 sigma_d^2 + 1/12 +
    K (mu_y - mu_dark), and the mean is linear in the radiance with the dark offset."""
    cam = im.EmvaCamera(gain_db=gain_db, bits=bits, black_level_dn=32.0)
    K = cam.K_dn_per_e
    rng = np.random.default_rng(1)
    dark = _native_dn(cam, cam.capture(np.zeros((256, 256)), rng))
    mu_dark = dark.mean()
    assert mu_dark == pytest.approx(32.0 + K * cam.dark_e, abs=0.05)
    means, variances = [], []
    for level in (5.0, 30.0, 80.0, 140.0, 200.0):
        y = _native_dn(cam, cam.capture(np.full((256, 256), level), rng))
        mu, var = y.mean(), y.var(ddof=1)
        expected_mu = 32.0 + level / 255 * cam.max_dn + K * cam.dark_e
        assert mu == pytest.approx(expected_mu, rel=2e-3)
        ptc = K * K * cam.read_noise_e**2 + 1 / 12 + K * (mu - mu_dark)
        # 65536 pixels: the variance's relative standard error is sqrt(2/N) = 0.55 %
        assert var == pytest.approx(ptc, rel=0.03)
        assert cam.sigma_dn(level) ** 2 == pytest.approx(ptc, rel=0.01)
        means.append(mu)
        variances.append(var)
    slope = np.polyfit(np.array(means) - mu_dark, variances, 1)[0]
    assert slope == pytest.approx(K, rel=0.02)


def test_saturation_and_storage():
    """The output clips at full scale; 12 bit is stored in the top bits of uint16."""
    cam = im.EmvaCamera(bits=12)
    y = cam.capture(np.full((64, 64), 300.0), np.random.default_rng(0))
    assert y.dtype == np.uint16 and np.all(y % 16 == 0)
    # at 0 dB the full well is full scale: a brighter scene fills the well, and only the read
    # noise (0.85 DN here) dithers the output below full scale
    assert cam.K_dn_per_e * cam.full_well_e == pytest.approx(cam.max_dn)
    assert np.all(y >> 4 >= 4095 - 5) and (y >> 4).mean() > 4094
    # with gain the ADC clips before the well is full: exactly full scale
    y6 = im.EmvaCamera(bits=12, gain_db=6).capture(
        np.full((64, 64), 300.0), np.random.default_rng(0)
    )
    assert np.all(y6 == 4095 << 4)
    y8 = im.EmvaCamera().capture(np.full((8, 8), 100.0), np.random.default_rng(0))
    assert y8.dtype == np.uint8


def test_imx174_figures():
    """The README's sensor figures: 8 bit at 0 dB, one DN is ~128 e- and a 170 DN backdrop
    has ~1.2 DN of shot noise; issue 13's K = 0.5 DN/e- (~9 DN) is 36 dB."""
    assert 1 / im.EmvaCamera().K_dn_per_e == pytest.approx(128.2, abs=0.1)
    assert im.EmvaCamera().sigma_dn(170.0) == pytest.approx(1.2, abs=0.05)
    assert im.EmvaCamera(gain_db=24).sigma_dn(170.0) == pytest.approx(4.6, abs=0.1)
    hi = im.EmvaCamera(gain_db=36)
    assert hi.K_dn_per_e == pytest.approx(0.49, abs=0.01)
    assert hi.sigma_dn(170.0) == pytest.approx(9.7, abs=0.2)  # read noise 3.3 DN too


@pytest.mark.parametrize("pattern", ["RGGB", "BGGR", "GRBG", "GBRG"])
def test_bayer_pattern_and_debayer(pattern):
    """The mosaic samples the channel the pattern names; OpenCV's code for it restores a
    flat colour exactly."""
    idx = im.bayer_channels(pattern, (4, 4))
    letters = {0: "B", 1: "G", 2: "R"}
    assert "".join(letters[int(idx[r, c])] for r, c in ((0, 0), (0, 1), (1, 0), (1, 1))) == pattern
    bgr = np.empty((16, 16, 3), np.uint8)
    bgr[:] = (30, 120, 200)
    raw = im.bayer_mosaic(bgr, pattern)
    assert raw[0, 0] == bgr[0, 0, idx[0, 0]] and raw[1, 1] == bgr[0, 0, idx[1, 1]]
    assert np.array_equal(im.debayer(raw, pattern)[4:-4, 4:-4], bgr[4:-4, 4:-4])


def test_bayer_camera_noise_per_channel():
    """A Bayer sensor's noise is that of its mosaic pixels: each photosite's variance follows
    the PTC at its own channel's level (measured on the raw mosaic of a flat colour)."""
    cam = im.EmvaCamera(gain_db=18, bits=12, bayer="RGGB")
    rng = np.random.default_rng(2)
    bgr = np.empty((256, 256, 3))
    bgr[:] = (60.0, 150.0, 100.0)
    mosaic = im.bayer_mosaic(bgr, "RGGB")
    mono = im.EmvaCamera(gain_db=18, bits=12)
    raw = _native_dn(mono, mono.capture(mosaic, rng))
    for r, c, level in ((0, 0, 100.0), (0, 1, 150.0), (1, 1, 60.0)):
        v = raw[r::2, c::2].var(ddof=1)
        assert v == pytest.approx(mono.sigma_dn(level) ** 2, rel=0.05)
    out = cam.capture(bgr, rng)
    assert out.shape == (256, 256, 3) and out.dtype == np.uint16
    assert out[8:-8, 8:-8, 1].mean() / 16 == pytest.approx(150 / 255 * 4095, rel=0.01)


def test_noisy_background_is_a_mean_of_snapshots(seq):
    """A background of n snapshots carries the sensor noise over sqrt(n)."""
    sensor = im.EmvaCamera(gain_db=30)
    mean = ImagingRenderer(seq, [sensor]).background("top").astype(float)
    for n in (1, 4):
        bg = ImagingRenderer(seq, [sensor, im.NoisyBackground(n)]).background("top")
        d = (bg.astype(float) - mean)[200:-200, 300:-300]
        level = float(mean[200:-200, 300:-300].mean())
        expected = sensor.sigma_dn(level) ** 2 / n + (1 / 12 if n > 1 else 0.0)
        assert d.var() == pytest.approx(expected, rel=0.1)
    with pytest.raises(ValueError, match="EmvaCamera"):
        ImagingRenderer(seq, [im.NoisyBackground()])


def test_colour_radiance_needs_a_bayer_sensor():
    with pytest.raises(ValueError, match="Bayer"):
        im.EmvaCamera().capture(np.zeros((4, 4, 3)), np.random.default_rng(0))


# ----------------------------------------------------------------------------- scene conditions


def test_shadow_lies_where_the_lamp_projects_it(seq):
    """A point lamp: the backdrop is darker by ``strength`` where the lamp's central projection
    of the body's axis onto the backdrop plane lands, and untouched a few mm beside it."""
    sh = im.Shadow(samples=1, lamp_radius_m=0.0, strength=0.25, lamp_offset_m=0.08)
    lit = ImagingRenderer(seq, [])
    shaded = ImagingRenderer(seq, [sh])
    t = float(seq.times_s[4])
    cl, _ = seq.shape_at(t)
    base = seq.scene.T_world_base[:3, 3]
    for name in lit.cameras:
        cam = lit.rig.cameras[name]
        a, mask, _ = lit.radiance(name, t)
        b, _, _ = shaded.radiance(name, t)
        (L,) = sh.lamp_points_world(cam)
        n, d = sh.backdrop_plane(cam, base)
        body = cl[5:70]  # the body, away from the magnet and the base
        v = body - L
        on_plane = L + ((d - n @ L) / (v @ n))[:, None] * v
        assert np.allclose(on_plane @ n, d)
        uv = np.round(cam.project(on_plane)).astype(int)
        inside = [(u, w) for u, w in uv if not mask[w - 3 : w + 4, u - 3 : u + 4].any()]
        assert len(inside) > 20
        ratio = np.array([b[w, u] / a[w, u] for u, w in inside])
        assert np.allclose(ratio, 0.75, atol=2e-3)
        # 4 mm beyond the shadow's axis (away from the body: the lamp is off along the
        # camera's +y, so the shadow falls toward -y), the backdrop is lit
        side = cam.T_world_cam[:3, :3] @ np.array([0.0, 1.0, 0.0])
        far = np.round(cam.project(on_plane - 0.004 * side)).astype(int)
        far = [(u, w) for u, w in far if not mask[w - 3 : w + 4, u - 3 : u + 4].any()]
        far_ratio = np.array([b[w, u] / a[w, u] for u, w in far])
        assert np.mean(np.isclose(far_ratio, 1.0, atol=1e-4)) > 0.8


def test_motion_blur_is_the_mean_of_sub_frame_renders(seq):
    blur = im.MotionBlur(exposure_s=0.03, samples=4)
    blurred = ImagingRenderer(seq, [blur])
    sharp = ImagingRenderer(seq, [])
    t = float(seq.times_s[3])
    for name in ("top", "side"):
        img, mask, _ = blurred.radiance(name, t)
        subs = [sharp.radiance(name, float(tk))[0] for tk in blur.times(t)]
        assert np.allclose(img, np.mean(subs, axis=0), atol=1e-3)
        # the truth is the mid-exposure shape
        assert np.array_equal(mask, sharp.radiance(name, t)[1])
        assert np.abs(img - subs[0]).max() > 20  # the catheter moved over the exposure


def test_illumination_and_flicker_scale_the_image(seq):
    ill = im.Illumination(vignetting=0.3, gradient=0.3)
    plain = ImagingRenderer(seq, [])
    lit = ImagingRenderer(seq, [ill, im.Flicker(0.03)])
    W, H = plain.rig.cameras["top"].image_size
    f = ill.field(W, H)
    assert f[H // 2, W // 2] == pytest.approx(1.0, abs=2e-3)
    assert f[0, 0] == pytest.approx(0.7 * (1 - 0.3 * 0.5), rel=0.01)  # corner, dark end
    a, _, _ = plain.radiance("top", 0.5)
    b, _, _ = lit.radiance("top", 0.5, frame_gain=1.02)
    assert np.allclose(b, a * f * 1.02, rtol=1e-5, atol=1e-3)
    # the static field is in the background image, the flicker is not
    assert np.array_equal(lit.background("top"), im.ideal_capture(plain._cam["top"]["bg"] * f))
    g = [im.Flicker(0.03).gain(np.random.default_rng(i)) for i in range(200)]
    assert 0.97 <= min(g) and max(g) <= 1.03 and np.std(g) == pytest.approx(0.03 / 3**0.5, rel=0.2)


def test_low_contrast_meets_its_cnr(seq):
    """The translucent catheter's mean difference from the background over its silhouette is
    the requested CNR times the sensor's noise at the backdrop level."""
    sensor = im.EmvaCamera(gain_db=24)
    lc = im.LowContrast(cnr=2.0, magnet_cnr=2.0)
    r = ImagingRenderer(seq, [sensor, lc])
    for name in r.cameras:
        img, mask, _ = r.radiance(name, 1.0)
        bg = r._cam[name]["bg"]
        level = float(bg.mean())
        inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        diff = ((bg - img) / bg * level)[inner]  # contrast referred to the mean backdrop
        assert diff.mean() == pytest.approx(2.0 * sensor.sigma_radiance(level), rel=0.08)


def test_low_contrast_needs_a_noise_level(seq):
    with pytest.raises(ValueError, match="EmvaCamera"):
        ImagingRenderer(seq, [im.LowContrast()])


def test_light_material_grey_levels(seq):
    r = ImagingRenderer(seq, [im.LightMaterial(body_dn=140.0, magnet_dn=120.0)])
    img, mask, _ = r.radiance("top", 0.0)
    inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    vals = img[inner]
    assert 110 < np.median(vals) < 150 and vals.max() < 160


def test_occluders(seq):
    """The sheath hides the base in both views and is in the background; the coil edge covers
    the side view above the projected point; the tool is not in the background."""
    r = ImagingRenderer(seq, [im.Sheath(), im.CoilEdge(), im.Tool()])
    images, masks, visible = r.frame(0)
    top = r.rig.cameras["top"]
    u, v = np.round(top.project(np.array([[-0.005, 0.005, 0.034]]))[0]).astype(int)
    assert images["top"][v, u] < 100 < r.background("top")[v, u]  # the tool, not in background
    assert 0.8 < visible["top"] < 1.0 and 0.8 < visible["side"] < 1.0
    for name in r.cameras:
        bg = r.background(name)
        sheath = r._cam[name]["sheath"]
        x0, y0, x1, y1 = sheath.roi
        full = np.zeros(masks[name].shape, bool)
        full[y0:y1, x0:x1] = sheath.cover > 0.99
        assert full.sum() > 500 and np.mean(bg[full] < 110) > 0.9  # dark sheath in background
    side = r.rig.cameras["side"]
    cover = im.CoilEdge().cover(side)
    _, v = side.project(np.array([im.CoilEdge().world_point_m]))[0]
    assert cover[int(v) - 20, 100] > 0.99 and cover[int(v) + 20, 100] < 0.01
    assert im.CoilEdge().cover(r.rig.cameras["top"]) is None
    tool_t = r._tool_cylinders(2.0)
    assert tool_t.start_world[0, 0] == pytest.approx(0.025)  # mid-sequence: mid-travel


def test_jpeg():
    rng = np.random.default_rng(0)
    img = np.clip(150 + 5 * rng.standard_normal((64, 64)), 0, 255).astype(np.uint8)
    out = im.Jpeg(80).apply(img)
    assert out.shape == img.shape and out.dtype == np.uint8
    err80 = np.abs(out.astype(int) - img).mean()
    err100 = np.abs(im.Jpeg(100).apply(img).astype(int) - img).mean()
    assert 0 < err100 < err80
    with pytest.raises(ValueError, match="8-bit"):
        im.Jpeg(80).apply(img.astype(np.uint16))


# ----------------------------------------------------------------------------- geometry


def test_calibration_error_has_the_drawn_covariance():
    """Perturbed cameras' parameters, recovered from the cameras themselves, have the
    covariance the condition states (4000 draws: variances within ~4.5 standard errors)."""
    ce = im.CalibrationError()
    cam = Camera(
        "c",
        [[4266.0, 0, 967.5], [0, 4266.0, 607.5], [0, 0, 1]],
        [0, 0, 0, 0, 0],
        [[1, 0, 0, 0.01], [0, -1, 0, 0.002], [0, 0, -1, 0.3], [0, 0, 0, 1]],
        (1936, 1216),
    )
    rng = np.random.default_rng(5)
    P = []
    for _ in range(4000):
        p = ce.draw(rng)
        q = ce.parameters(cam, ce.perturb_camera(cam, p))
        assert np.allclose(q, p, rtol=1e-6, atol=1e-12)
        P.append(q)
    P = np.array(P)
    C = ce.covariance()
    S = np.cov(P.T)
    sd = np.sqrt(np.diag(C))
    assert np.allclose(np.diag(S) / np.diag(C), 1.0, atol=0.1)
    R = S / np.outer(sd, sd)
    assert R[0, 1] == pytest.approx(0.9, abs=0.02)
    off = R - np.diag(np.diag(R))
    off[0, 1] = off[1, 0] = 0.0
    assert np.abs(off).max() < 0.07  # independent otherwise
    assert sd[4] == pytest.approx(math.radians(0.02))


def test_other_rig():
    rig = im.OtherRig().rig()
    rig = Rig.from_dict(rig.to_dict())  # in the rig file's format
    for cam in rig.cameras.values():
        assert cam.image_size == (1280, 1024) and cam.K[0, 0] == 3000.0
    axis_top = rig.cameras["top"].T_world_cam[:3, 2]
    axis_side = rig.cameras["side"].T_world_cam[:3, 2]
    assert math.degrees(math.acos(-axis_top[2])) == pytest.approx(10.0)
    assert math.degrees(math.asin(-axis_side[2])) == pytest.approx(25.0)
    check_in_view(imaging_sequence(8).scene, rig)


def test_condition_list_is_checked():
    with pytest.raises(ValueError, match="twice"):
        im.check_conditions([im.EmvaCamera(), im.EmvaCamera(gain_db=6)])
    with pytest.raises(ValueError, match="not an imaging condition"):
        im.check_conditions(["noise"])
    with pytest.raises(ValueError, match="bits"):
        im.EmvaCamera(bits=9)


def test_recording_under_conditions(tmp_path, seq):
    """Written with the project's writer: the recording's rig is the perturbed one and the
    true rig sits in truth/; 12-bit images are 16-bit PNGs; no background images."""
    from pipeline.recording import open_recording

    short = imaging_sequence(2)
    conds = [im.EmvaCamera(bits=12), im.CalibrationError(seed=3), im.NoBackground()]
    info = write_imaging_recording(tmp_path / "rec", short, conds)
    rec = open_recording(tmp_path / "rec")
    assert len(rec) == 2 and rec.background("top") is None
    fr = rec.frame(1)
    assert fr.images["top"].dtype == np.uint16
    assert fr.truth is not None and fr.truth.masks["side"].any()
    true_rig = Rig.load(tmp_path / "rec" / "truth" / "rig_true.yaml")
    assert not np.allclose(true_rig.cameras["top"].K, rec.rig.cameras["top"].K)
    p = im.CalibrationError.parameters(true_rig.cameras["top"], rec.rig.cameras["top"])
    assert np.all(np.abs(p) < 5 * np.sqrt(np.diag(im.CalibrationError().covariance())))
    assert info["conditions"][0]["kind"] == "camera"
    assert np.array_equal(info["visible_fraction"], np.ones((2, 2)))
