"""Realistic imaging conditions for synthetic recordings (issue 13, item 1).

Each condition is a small frozen dataclass that says what physical effect it models and where
its numbers come from. A recording is rendered under a *list* of conditions (they compose, e.g.
``[EmvaCamera(gain_db=24), Shadow()]``); every condition acts at one stage of the image
formation, in this fixed order whatever the order of the list:

1. geometry: which rig renders (:class:`OtherRig`) and which rig the recording claims
   (:class:`CalibrationError`); the catheter's motion over the exposure (:class:`MotionBlur`);
2. scene radiance (grey levels of an ideal 8-bit camera, float): the backdrop, the catheter's
   shadow on it (:class:`Shadow`), the catheter and its material (:class:`LightMaterial`,
   :class:`LowContrast`), occluders (:class:`Sheath`, :class:`Tool`, :class:`CoilEdge`), the
   illumination field and its per-frame flicker (:class:`Illumination`, :class:`Flicker`);
3. sensor: photons to stored digital numbers (:class:`EmvaCamera`, EMVA 1288 model, mono or
   Bayer); without one the sensor is ideal (rounding to 8 bit, no noise);
4. encoding: lossy compression (:class:`Jpeg`);
5. recording: :class:`NoBackground` leaves out ``images/background_<cam>.png``;
   :class:`NoisyBackground` makes them a snapshot (or a few) rather than the noise-free mean.

The renderer and the recording writer are in :mod:`pipeline.simulate.imaging_render`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import ClassVar

import cv2
import numpy as np

from calibration import Camera
from pipeline.simulate.imaging_geometry import CalibrationError, OtherRig, look_at

# ----------------------------------------------------------------------------------------------
# the camera model


# OpenCV names a Bayer code after the 2x2 block that starts at pixel (1, 1): the usual RGGB
# (red at (0, 0)) is its "BayerBG" (checked in tests/simulate/test_imaging.py).
_BAYER_TO_CV = {
    "RGGB": cv2.COLOR_BayerBG2BGR,
    "BGGR": cv2.COLOR_BayerRG2BGR,
    "GRBG": cv2.COLOR_BayerGB2BGR,
    "GBRG": cv2.COLOR_BayerGR2BGR,
}
_BGR_INDEX = {"B": 0, "G": 1, "R": 2}
POISSON_EXACT_E = 30.0


def bayer_channels(pattern: str, shape: tuple[int, int]) -> np.ndarray:
    """The BGR channel index (0, 1, 2) each pixel of a ``pattern`` mosaic samples (H x W)."""
    if pattern not in _BAYER_TO_CV:
        raise ValueError(f"unknown Bayer pattern {pattern!r}; known: {', '.join(_BAYER_TO_CV)}")
    H, W = shape
    idx = np.empty((H, W), np.uint8)
    for k, letter in enumerate(pattern):
        idx[k // 2 :: 2, k % 2 :: 2] = _BGR_INDEX[letter]
    return idx


def bayer_mosaic(bgr: np.ndarray, pattern: str = "RGGB") -> np.ndarray:
    """The single-channel raw image a ``pattern`` colour-filter array makes of a BGR image."""
    a = np.asarray(bgr)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"a Bayer mosaic needs an H x W x 3 (BGR) image, got {a.shape}")
    idx = bayer_channels(pattern, a.shape[:2])
    return np.take_along_axis(a, idx[:, :, None].astype(np.intp), axis=2)[:, :, 0]


def debayer(raw: np.ndarray, pattern: str = "RGGB") -> np.ndarray:
    """BGR image (same dtype, 8 or 16 bit) interpolated from a raw mosaic (OpenCV bilinear)."""
    return cv2.cvtColor(np.ascontiguousarray(raw), _BAYER_TO_CV[pattern])


@dataclass(frozen=True)
class EmvaCamera:
    """A camera in the EMVA 1288 sense (linear model, temporal noise only).

    Electrons ``mu_e = eta * mu_p`` from the photons of the exposure, plus dark electrons
    ``dark_current_e_per_s * exposure_s``; both Poisson (shot noise). Electrons clip at the full
    well; the read noise (``read_noise_e``, temporal dark noise) adds in electrons; the ADC maps
    ``y = black_level_dn + K e`` and rounds to ``bits`` bits, ``K = (2**bits - 1) / full_well *
    10**(gain_db / 20)`` DN/e- (unity analog gain maps the full well to full scale). Hence the
    photon transfer curve (EMVA 1288, eq. 9): ``sigma_y^2 = K^2 sigma_d^2 + sigma_q^2 + K (mu_y
    - mu_y.dark)`` with ``sigma_q^2 = 1/12`` DN^2.

    Exposure: the scene's radiance (grey levels of the ideal 8-bit render, 0..255) is taken as
    the expected output, i.e. the exposure is set (auto-exposure) so that a grey level ``v``
    gives ``mu_y - black = v / 255 * (2**bits - 1)``: a higher gain means fewer photons (a
    shorter exposure, to freeze motion) and more noise at the same output level.

    Defaults are the BigMag cameras' sensor, the Sony IMX174 (/work/shared/data/cameras/README.md):
    full well ~32,700 e-, read noise ~6.8 e-, QE ~77 % at 525 nm, 12-bit ADC. At 8 bit and 0 dB
    one DN is 128 e-, so a 170 DN backdrop carries ~1.2 DN of shot noise; at 24 dB ~4.6 DN; the
    issue-13 noise (K = 0.5 DN/e-, ~9 DN on 170 DN) is 36 dB. (That README's "4.6 DN at 12 dB,
    9 DN at 18 dB" scale the noise with the gain; at a constant output level the shot noise
    grows as the square root of the gain: 2.3 and 3.3 DN.)

    ``bits`` 8 stores uint8; 10 and 12 store uint16 with the value in the top bits (``y <<
    (16 - bits)``), the full-range convention the reader and the segmentation assume.
    ``bayer`` (e.g. ``"RGGB"``): a colour sensor; the radiance (BGR) is sampled through the
    mosaic, the noise is that of the mosaic's pixels, and the stored image is debayered with
    OpenCV (the recording reader and the segmentation take mono or BGR images, not raw Bayer:
    debayering interpolates, so neighbouring pixels' noise is correlated, as on the real
    camera's BGR output).
    """

    name: ClassVar[str] = "camera"
    gain_db: float = 0.0
    bits: int = 8
    quantum_efficiency: float = 0.77
    full_well_e: float = 32700.0
    read_noise_e: float = 6.8
    dark_current_e_per_s: float = 10.0
    exposure_s: float = 0.01
    black_level_dn: float = 0.0
    bayer: str | None = None

    def __post_init__(self) -> None:
        if self.bits not in (8, 10, 12):
            raise ValueError(f"EmvaCamera: bits must be 8, 10 or 12, got {self.bits}")
        if not 0 < self.quantum_efficiency <= 1:
            raise ValueError("EmvaCamera: quantum_efficiency must be in (0, 1]")
        if self.full_well_e <= 0 or self.read_noise_e < 0 or self.exposure_s <= 0:
            raise ValueError("EmvaCamera: full_well_e and exposure_s must be > 0, read noise >= 0")
        if self.bayer is not None and self.bayer not in _BAYER_TO_CV:
            raise ValueError(f"EmvaCamera: unknown Bayer pattern {self.bayer!r}")

    @property
    def max_dn(self) -> int:
        return 2**self.bits - 1

    @property
    def K_dn_per_e(self) -> float:
        """Overall system gain K (DN per electron) at ``bits``."""
        return self.max_dn / self.full_well_e * 10 ** (self.gain_db / 20)

    @property
    def dark_e(self) -> float:
        return self.dark_current_e_per_s * self.exposure_s

    def signal_electrons(self, radiance: np.ndarray) -> np.ndarray:
        """Expected photo-electrons of a radiance (grey levels 0..255) under the auto-exposure."""
        r = np.maximum(np.asarray(radiance, np.float64), 0.0)
        return r / 255.0 * self.max_dn / self.K_dn_per_e

    def photons(self, radiance: np.ndarray) -> np.ndarray:
        return self.signal_electrons(radiance) / self.quantum_efficiency

    def mean_dn(self, radiance: np.ndarray) -> np.ndarray:
        """Expected output (DN at ``bits``) before clipping and rounding."""
        return self.black_level_dn + self.K_dn_per_e * (
            self.signal_electrons(radiance) + self.dark_e
        )

    def sigma_dn(self, radiance: float) -> float:
        """Temporal noise (DN at ``bits``) at a radiance level: the photon transfer curve."""
        K = self.K_dn_per_e
        mu_e = float(self.signal_electrons(np.array(radiance))) + self.dark_e
        return math.sqrt(K * K * self.read_noise_e**2 + 1.0 / 12.0 + K * K * mu_e)

    def sigma_radiance(self, radiance: float) -> float:
        """The same noise in grey levels of the radiance scale (0..255)."""
        return self.sigma_dn(radiance) * 255.0 / self.max_dn

    def capture(self, radiance: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One exposure of the radiance image: the stored image (uint8 or uint16, mono or BGR)."""
        r = np.asarray(radiance)
        if self.bayer is not None:
            r = bayer_mosaic(r, self.bayer)
        elif r.ndim == 3:
            raise ValueError("EmvaCamera: a colour radiance needs a Bayer sensor (bayer='RGGB')")
        mu = (self.signal_electrons(r) + self.dark_e).astype(np.float32)
        # shot noise of signal and dark electrons: Poisson, drawn exactly below POISSON_EXACT_E
        # electrons and as its Gaussian limit (same mean and variance; skewness 1/sqrt(mu) <
        # 0.18) above, where numpy's Poisson would cost ~0.4 s per 1936 x 1216 image
        e = mu + np.sqrt(mu) * _normals(mu.shape, rng)
        low = mu < POISSON_EXACT_E
        if low.any():
            e[low] = rng.poisson(mu[low])
        np.clip(e, 0.0, self.full_well_e, out=e)  # no negative charge; the full well
        e += _normals(e.shape, rng) * np.float32(self.read_noise_e)
        return self._store(self.black_level_dn + self.K_dn_per_e * e)

    def mean_image(self, radiance: np.ndarray) -> np.ndarray:
        """The noise-free mean of many exposures, stored (what a background image holds)."""
        r = np.asarray(radiance)
        if self.bayer is not None:
            r = bayer_mosaic(r, self.bayer)
        mu = np.minimum(self.signal_electrons(r) + self.dark_e, self.full_well_e)
        return self._store(self.black_level_dn + self.K_dn_per_e * mu)

    def _store(self, y: np.ndarray) -> np.ndarray:
        dn = np.clip(np.rint(y), 0, self.max_dn)  # ADC: round, clip to the bit depth
        if self.bits == 8:
            out = dn.astype(np.uint8)
        else:
            out = (dn.astype(np.uint16) << (16 - self.bits)).astype(np.uint16)
        return debayer(out, self.bayer) if self.bayer is not None else out


_BANKS: dict[int, np.ndarray] = {}


def _normals(shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Independent standard normals (float32) for one image: a window of a bank of normals
    (twice the image's size, drawn once per size) at an offset drawn from ``rng``. Drawing 2.4 M
    normals per image costs ~0.13 s here; a window is a copy. Two windows of different frames
    share samples only shifted by their offsets' difference, as render.py's sensor noise."""
    size = int(np.prod(shape))
    if size not in _BANKS:
        _BANKS[size] = np.random.default_rng(size).standard_normal(2 * size, dtype=np.float32)
    off = int(rng.integers(size))
    return _BANKS[size][off : off + size].reshape(shape)


def ideal_capture(radiance: np.ndarray) -> np.ndarray:
    """The ideal sensor: no noise, the radiance rounded to 8 bit (the clean condition)."""
    return np.clip(np.rint(radiance), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------------
# scene and illumination


@dataclass(frozen=True)
class Shadow:
    """The catheter's shadow on the backdrop, cast by each camera's lamp.

    Each camera has a lamp beside its lens (``lamp_offset_m`` from it in the lens plane,
    ``lamp_direction_deg`` from the camera's x axis toward its y axis: 90, across the insertion
    axis in both BigMag views; a bar light next to the camera, a usual machine-vision setup) of
    radius ``lamp_radius_m`` (sampled at ``samples`` points on a disc facing the scene, so the
    shadow has a penumbra), and sees a flat backdrop normal to its optical axis,
    ``backdrop_behind_base_m`` behind the catheter's base (the gel phantom's floor for the top
    camera, its back wall for the side camera). The shadow is the exact central projection of
    the catheter's solid from each lamp point onto that plane, seen through the camera; in it
    the backdrop's radiance drops by ``strength`` (the lamp's share of the light there, 20 % as
    in issue 13; the rest is ambient). With 20 mm at 300 mm and the backdrop 20 mm behind the base, the shadow
    of the base lies ~1.3 mm (~19 px) off the body and that of a raised tip several mm: the
    issue's "offset ~20 px, 20 % darker, blurred". The shadow on the catheter itself is not
    modelled.
    """

    name: ClassVar[str] = "shadow"
    lamp_offset_m: float = 0.02
    lamp_direction_deg: float = 90.0
    lamp_radius_m: float = 0.006
    backdrop_behind_base_m: float = 0.02
    strength: float = 0.2
    samples: int = 7

    def lamp_points_world(self, camera: Camera) -> np.ndarray:
        """World positions (samples, 3) of the lamp's sample points (centre first)."""
        T = camera.T_world_cam
        R, c = T[:3, :3], T[:3, 3]
        a = math.radians(self.lamp_direction_deg)
        centre = c + self.lamp_offset_m * (math.cos(a) * R[:, 0] + math.sin(a) * R[:, 1])
        if self.samples <= 1 or self.lamp_radius_m <= 0:
            return centre[None, :]
        phi = 2 * np.pi * np.arange(self.samples - 1) / (self.samples - 1)
        ring = np.cos(phi)[:, None] * R[:, 0] + np.sin(phi)[:, None] * R[:, 1]
        return np.concatenate([centre[None], centre + self.lamp_radius_m * 0.7 * ring])

    def backdrop_plane(self, camera: Camera, base_world: np.ndarray) -> tuple[np.ndarray, float]:
        """(unit normal n, offset d) of the backdrop plane n.x = d (world)."""
        axis = camera.T_world_cam[:3, 2]  # optical axis in the world
        d = float(axis @ base_world) + self.backdrop_behind_base_m
        return axis, d


@dataclass(frozen=True)
class Illumination:
    """Non-uniform, static illumination: a stronger vignetting and a lamp's gradient.

    The field multiplies the whole image (backdrop and catheter alike, and the background
    images: it is static): ``(1 - vignetting * r^4)`` with ``r`` the distance from the image
    centre over the half-diagonal (cos^4 fall-off of a 25 mm lens on the 2/3" sensor is ~13 % at
    the corners; mechanical vignetting and a diffuser's fall-off make 30 % typical), times
    ``1 + gradient * (u - 1/2)`` with ``u`` in [0, 1] along ``gradient_deg`` across the image
    (a single lamp at the side: inverse-square over the field, ~+-15 %).
    """

    name: ClassVar[str] = "illumination"
    vignetting: float = 0.3
    gradient: float = 0.3
    gradient_deg: float = 30.0

    def field(self, width: int, height: int) -> np.ndarray:
        yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
        cx, cy = (width - 1) / 2, (height - 1) / 2
        r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (cx * cx + cy * cy)
        a = math.radians(self.gradient_deg)
        proj = (xx - cx) * math.cos(a) + (yy - cy) * math.sin(a)
        span = abs(cx * math.cos(a)) + abs(cy * math.sin(a))
        u = 0.5 + 0.5 * proj / span
        return ((1 - self.vignetting * r2 * r2) * (1 + self.gradient * (u - 0.5))).astype(
            np.float32
        )


@dataclass(frozen=True)
class Flicker:
    """Per-frame brightness flicker: every frame's image is scaled by ``1 + U(-a, a)``.

    LED lamps on PWM or mains-driven drivers beat with short exposures (an exposure of a few ms
    samples a different part of the ripple each frame); +-3 % is typical of the issue's lab.
    The background images are the mean (gain 1).
    """

    name: ClassVar[str] = "flicker"
    amplitude: float = 0.03

    def gain(self, rng: np.random.Generator) -> float:
        return 1.0 + float(rng.uniform(-self.amplitude, self.amplitude))


@dataclass(frozen=True)
class LightMaterial:
    """An opaque, light catheter: body and magnet grey levels near the backdrop's.

    Matte (ambient share ``ambient`` of the lighting, no specular stripe), with the mean
    grey level over the tube's width at ``body_dn`` and ``magnet_dn``: the issue's light
    catheter (body ~140 DN, magnet ~120 DN on a ~168 DN backdrop). Where the backdrop's
    blotches are darker, the local contrast is lower.
    """

    name: ClassVar[str] = "light-material"
    body_dn: float = 140.0
    magnet_dn: float = 120.0
    ambient: float = 0.8

    def albedos(self) -> tuple[float, float]:
        # mean over the tube of ambient + (1 - ambient) sqrt(1 - t^2), t in [0, 1]: pi/4
        m = self.ambient + (1 - self.ambient) * math.pi / 4
        return self.body_dn / m, self.magnet_dn / m


@dataclass(frozen=True)
class LowContrast:
    """A light, translucent catheter whose contrast is set by a contrast-to-noise ratio.

    The tube attenuates the backdrop behind it in proportion to its chord, ``1 - a
    sqrt(1 - t^2)`` (t: position across the tube, 0 on the axis), so its difference from the
    background is the same everywhere whatever the backdrop's blotches: its mean over the
    tube's width is ``cnr`` times the sensor's noise at the backdrop's mean level (the
    condition list's :class:`EmvaCamera`, or ``noise_dn`` if given), ``magnet_cnr`` for the
    magnet (a light-coated ring). CNR 2 per pixel is what item 2 of issue 13 must hold.
    """

    name: ClassVar[str] = "low-contrast"
    cnr: float = 2.0
    magnet_cnr: float = 3.0
    noise_dn: float | None = None

    def attenuations(self, backdrop_dn: float, noise_dn: float) -> tuple[float, float]:
        """Peak attenuations (body, magnet) on the axis for the requested mean contrasts."""
        if backdrop_dn <= 0:
            raise ValueError("LowContrast: the backdrop must be brighter than 0")
        k = 4 / math.pi  # mean of sqrt(1 - t^2) over [0, 1] is pi/4
        return (
            k * self.cnr * noise_dn / backdrop_dn,
            k * self.magnet_cnr * noise_dn / backdrop_dn,
        )


@dataclass(frozen=True)
class MotionBlur:
    """Motion blur: the catheter moves during the exposure.

    The image is the mean of ``samples`` renders at times spread evenly over ``exposure_s``,
    centred on the frame's time (a global shutter integrates irradiance over the exposure);
    the truth is the shape at mid-exposure. 20 ms is a typical exposure at the lab's light
    level without extra gain; the sequence's tip moves up to ~10 mm/s.
    """

    name: ClassVar[str] = "motion-blur"
    exposure_s: float = 0.02
    samples: int = 8

    def times(self, t_s: float) -> np.ndarray:
        k = np.arange(self.samples)
        return t_s + self.exposure_s * ((k + 0.5) / self.samples - 0.5)


@dataclass(frozen=True)
class Sheath:
    """The inserter's sheath at the base: a static tube around the base axis.

    From ``behind_m`` behind the base to ``into_view_m`` along the catheter, radius
    ``radius_m`` (a 4.4 mm introducer over the 2 mm body), dark grey (``albedo``). It is in the
    background images too (it stays when the catheter is withdrawn), and hides the first
    ``into_view_m`` of the body.
    """

    name: ClassVar[str] = "sheath"
    into_view_m: float = 0.005
    behind_m: float = 0.02
    radius_m: float = 0.0022
    albedo: float = 70.0


@dataclass(frozen=True)
class Tool:
    """A tool crossing the view: a 2 mm rod along world y, ``height_m`` above the base plane,
    from ``y_from_m`` to ``y_to_m``, moving along x from ``x_from_m`` to ``x_to_m`` over the
    sequence. It is between the catheter and the top camera (drawn in front of the catheter),
    is not in the background images (it moves) and seen end-on by the side camera."""

    name: ClassVar[str] = "tool"
    radius_m: float = 0.001
    height_m: float = 0.034
    y_from_m: float = -0.015
    y_to_m: float = 0.025
    x_from_m: float = -0.005
    x_to_m: float = 0.055
    albedo: float = 60.0


@dataclass(frozen=True)
class CoilEdge:
    """The edge of one of BigMag's coils in front of one camera: a static dark region.

    For ``camera``, the part of the image on the far side of the line through the projection
    of ``world_point_m`` (perpendicular to ``direction``: ``"up"`` hides the rows above it) is
    covered, with a soft edge (the coil is close to the lens, out of focus: ``blur_px``). It is
    in the background images too. The default hides the side camera's view above z ~ 22 mm,
    where the magnet goes in the second half of the sequence (the tip rises to 26.7 mm).
    """

    name: ClassVar[str] = "coil-edge"
    camera: str = "side"
    world_point_m: tuple[float, float, float] = (0.02, 0.0, 0.022)
    direction: str = "up"
    blur_px: float = 4.0
    albedo: float = 40.0

    def cover(self, camera: Camera) -> np.ndarray | None:
        """Coverage (float32 H x W, 0..1) in ``camera`` (None for another camera)."""
        if camera.name != self.camera:
            return None
        W, H = camera.image_size
        uv = camera.project(np.array([self.world_point_m]))[0]
        if not np.all(np.isfinite(uv)):
            raise ValueError(f"CoilEdge: {self.world_point_m} is behind camera {camera.name!r}")
        yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
        signed = {
            "up": uv[1] - yy,
            "down": yy - uv[1],
            "left": uv[0] - xx,
            "right": xx - uv[0],
        }.get(self.direction)
        if signed is None:
            raise ValueError("CoilEdge: direction must be up, down, left or right")
        s = max(self.blur_px, 1e-3)
        # the blurred step: a Gaussian-blurred half-plane is the normal CDF of the distance
        from scipy.special import ndtr

        return ndtr(signed / s).astype(np.float32)


@dataclass(frozen=True)
class Jpeg:
    """Lossy compression: every frame's image is JPEG-encoded at ``quality`` and decoded
    (OpenCV/libjpeg, 4:2:0 chroma for colour). Background images are the lossless mean."""

    name: ClassVar[str] = "jpeg"
    quality: int = 80

    def apply(self, image: np.ndarray) -> np.ndarray:
        if image.dtype != np.uint8:
            raise ValueError("Jpeg: JPEG holds 8-bit images only (use an 8-bit camera)")
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(self.quality)])
        if not ok:
            raise ValueError("Jpeg: encoding failed")
        return cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)


@dataclass(frozen=True)
class NoisyBackground:
    """Background images as a lab takes them: the mean of ``frames`` exposures of the empty
    scene (one snapshot by default), so they carry the sensor's noise over sqrt(frames);
    without this condition they are the noise-free mean of many exposures. Needs a sensor
    (:class:`EmvaCamera`)."""

    name: ClassVar[str] = "noisy-background"
    frames: int = 1

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise ValueError("NoisyBackground: frames must be >= 1")


@dataclass(frozen=True)
class NoBackground:
    """The recording holds no background images: the run must learn (or do without) them."""

    name: ClassVar[str] = "no-background"


CONDITION_TYPES = (
    EmvaCamera, Shadow, Illumination, Flicker, LightMaterial, LowContrast, MotionBlur, Sheath,
    Tool, CoilEdge, Jpeg, NoisyBackground, NoBackground, CalibrationError, OtherRig,
)  # fmt: skip


def describe(conditions) -> list[dict]:
    """Plain, JSON-ready descriptions (kind and parameters) of a condition list."""
    return [{"kind": c.name, **asdict(c)} for c in conditions]


def check_conditions(conditions) -> list:
    """The list, checked: known kinds, at most one of each (two cameras would be ambiguous)."""
    conditions = list(conditions)
    seen = set()
    for c in conditions:
        if not isinstance(c, CONDITION_TYPES):
            raise ValueError(f"not an imaging condition: {c!r}")
        if type(c) in seen:
            raise ValueError(f"imaging condition {c.name!r} given twice")
        seen.add(type(c))
    return conditions


def first(conditions, kind):
    return next((c for c in conditions if isinstance(c, kind)), None)


__all__ = [c.__name__ for c in CONDITION_TYPES] + [
    "bayer_channels",
    "bayer_mosaic",
    "debayer",
    "ideal_capture",
    "look_at",
    "describe",
    "check_conditions",
    "first",
]
