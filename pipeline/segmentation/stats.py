"""What each image says about itself before it is segmented: its grey levels as uint8, the
gain and offset that map the background onto it, its noise, and hysteresis thresholding.

Per-frame gain and offset (flicker, auto-exposure): ``image ~ a * background + b``, fitted
robustly (least squares on the pixels within 3 sigma of the fit, sigma from the MAD, four
rounds) on block means of the background-difference's sample bands, where the catheter (a few
per cent of the image) is an outlier. A gain outside [1 / max_gain_change, max_gain_change]
or an offset beyond ``max_offset_dn`` is not a lamp's flicker but a different scene (lights
off, lens cap): the fit is then not applied, so that such a frame still differs from its
background everywhere and is refused (pipeline/segmentation/core.py).

Noise: the per-pixel sigma (DN) is 1.4826 times the median absolute deviation of the residual
``image - (a background + b)`` over the sample bands (the catheter's pixels are outliers to a
median); the block-mean sigma is measured alike on the bands' f x f block means, so that
correlated noise (JPEG blocks, debayering) is measured, not assumed white.

The sample bands: every ``stats_band_step``-th row of f x f blocks, across the full image
(~1/8 of its rows at the defaults), and for the per-pixel noise two rows of each, every eighth
column (~18 k pixels: the trimmed sigma's relative standard error is ~0.6 %). They do not depend on the
region of interest, so a frame segmented in an ROI sees exactly the thresholds that the full
frame would.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.segmentation.kernels import block_means, robust_gain_kernel, robust_sigma_kernel
from pipeline.segmentation.kernels_coarse import band_residuals

MAD_TO_SIGMA = 1.482602218505602  # 1 / Phi^-1(3/4): a Gaussian's sigma from its MAD
QUANT = 8.0  # residuals are histogrammed in 1/8 DN bins for their median and MAD
TRUNC_3SIGMA = 0.9865784  # std of a unit Gaussian truncated at +-3, over 1


def grey_u8(image: np.ndarray, what: str) -> np.ndarray:
    """The image as uint8 (16-bit scaled by 1/257), H x W or H x W x 3."""
    a = np.asarray(image)
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3, 4)):
        raise ValueError(f"{what}: expected an H x W (x 1/3/4) image, got shape {a.shape}")
    if a.dtype == np.uint16:
        a = (a // 257).astype(np.uint8)
    elif a.dtype != np.uint8:
        if not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
            raise ValueError(f"{what}: image of dtype {a.dtype} is not a finite numeric image")
        a = np.clip(a, 0, 255).astype(np.uint8)
    if a.ndim == 3 and a.shape[2] == 4:
        a = a[:, :, :3]
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    return np.ascontiguousarray(a)


def mono(a: np.ndarray) -> np.ndarray:
    """One grey channel (OpenCV's BGR weights) of a uint8 image."""
    return a if a.ndim == 2 else cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)


def robust_location_sigma(x: np.ndarray, trimmed: bool = True) -> tuple[float, float]:
    """(median, sigma) of a sample with outliers (the catheter, a shadow).

    The median from a histogram in 1/8 DN bins (one pass instead of a sort). Sigma: the MAD
    is a poor estimator for integer-valued residuals (image minus background, both 8-bit: at
    1 DN of noise the MAD jumps between 0 and 1), so it only starts a trimmed standard
    deviation: three rounds of the RMS of the residuals within 3 sigma of the median,
    divided by 0.98657 (a Gaussian truncated at +-3 sigma keeps 98.657 % of its standard
    deviation). Quantisation then counts as the noise it is (1/12 DN^2 per rounding).
    """
    xf = np.ascontiguousarray(np.asarray(x, np.float32).ravel())
    # compiled (kernels.robust_sigma_kernel): one pass per round instead of ~15 NumPy calls
    med, s = robust_sigma_kernel(xf, QUANT, MAD_TO_SIGMA, TRUNC_3SIGMA, bool(trimmed))
    return float(med), float(s)


@dataclass(frozen=True)
class FrameStats:
    """Gain ``a`` and offset ``b`` (DN) of ``image ~ a background + b``, whether they are
    applied, and the noise (DN) per pixel and per f x f block mean."""

    gain: float
    offset_dn: float
    applied: bool
    sigma_dn: float
    sigma_block_dn: float
    factor: int

    @property
    def correlation(self) -> float:
        """Block-mean noise over white noise's (1: white; > 1: correlated, e.g. JPEG)."""
        return self.sigma_block_dn * self.factor / max(self.sigma_dn, 1e-6)


@functools.lru_cache(maxsize=32)  # (read-only: a pure function of the image's height)
def _pixel_rows(H: int, f: int, step: int) -> np.ndarray:
    """The rows of the per-pixel noise sample: two rows (0 and 2) of each sampled block row."""
    r0 = np.arange(0, H // f, step) * f
    rows = (r0[:, None] + np.array([0, min(2, f - 1)])).ravel()
    rows.flags.writeable = False
    return rows


def frame_stats(
    img: np.ndarray,
    bg_bands: tuple[np.ndarray, np.ndarray],
    factor: int,
    step: int,
    fit_gain: bool,
    max_gain_change: float,
    max_offset_dn: float,
) -> FrameStats:
    """Gain, offset and noise of a grey uint8 image against its background, given as the
    background's samples (:func:`background_bands`: pixels and block means)."""
    f = int(factor)
    bb, cb = bg_bands
    ci = block_means(img, f, step)
    a, b = 1.0, 0.0
    if fit_gain:
        # every fourth block (~4.6 k) is plenty for two parameters
        a, b = _robust_gain(ci[:, ::4].ravel(), cb[:, ::4].ravel())
        if not (1 / max_gain_change <= a <= max_gain_change and abs(b) <= max_offset_dn):
            a, b, fit_gain = 1.0, 0.0, False
    # per pixel: two rows of each sampled block row, every eighth column (~18 k pixels); the
    # residuals of both samples in one compiled pass (kernels_coarse.band_residuals: the
    # NumPy expressions' float32 bits)
    rc, rp = band_residuals(img, _pixel_rows(img.shape[0], f, step), ci, cb, bb, a, b)
    _, s_block = robust_location_sigma(rc)
    _, s_px = robust_location_sigma(rp)
    return FrameStats(a, b, fit_gain, s_px, s_block, f)


def background_bands(bg: np.ndarray, factor: int, step: int) -> tuple[np.ndarray, np.ndarray]:
    """The samples of a grey background that :func:`frame_stats` compares (float32 pixels,
    block means), made once per background."""
    bb = bg[_pixel_rows(bg.shape[0], factor, step), ::8].astype(np.float32)
    return bb, block_means(bg, factor, step)


def _robust_gain(y: np.ndarray, x: np.ndarray) -> tuple[float, float]:
    """``y ~ a x + b`` on the inliers (within 3 MAD-sigma + 1/2 DN of the last fit), four rounds
    from a = 1, b = 0. A backdrop with no spread in x (a flat test image) fits b alone.
    Compiled (kernels.robust_gain_kernel, the same float32 arithmetic as its NumPy original)."""
    y = np.ascontiguousarray(y, np.float32).ravel()
    x = np.ascontiguousarray(x, np.float32).ravel()
    a, b = robust_gain_kernel(y, x, QUANT, MAD_TO_SIGMA)
    return float(a), float(b)


def hysteresis(d: np.ndarray, strong: float, weak: float) -> np.ndarray:
    """Pixels above ``weak`` 8-connected to a pixel above ``strong`` (bool), as
    skimage.filters.apply_hysteresis_threshold with 8-connectivity (reference in the tests)."""
    low = (d > weak).astype(np.uint8)
    n, labels = cv2.connectedComponentsWithAlgorithm(low, 8, cv2.CV_32S, cv2.CCL_BBDT)
    if n <= 1:
        return np.zeros(d.shape, bool)
    seeded = np.zeros(n, bool)
    seeded[labels[d > strong]] = True
    seeded[0] = False
    return seeded[labels]


@functools.lru_cache(maxsize=256)  # a pure function of sigma, called twice an image
def gaussian_noise_gain(sigma_px: float) -> float:
    """Standard deviation of white unit noise after OpenCV's Gaussian blur of ``sigma_px``
    (its separable kernel: sqrt(sum k^2) per axis, squared for two axes)."""
    if sigma_px <= 0:
        return 1.0
    ksize = 2 * math.ceil(3 * sigma_px) + 1
    k = cv2.getGaussianKernel(ksize, sigma_px, cv2.CV_64F).ravel()
    return float(np.sum(k * k))
