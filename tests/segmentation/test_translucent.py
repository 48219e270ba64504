"""A translucent tube's edge (pipeline/segmentation/translucent.py, issue 13 item 2): against
the exact outline of analytic tubes, against a direct convolution of the chord, and, through
the vision chain, the tip against the simulator's truth at CNR 2 (and a frame it cannot
resolve at CNR 0.5 is flagged, never ``ok``)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.ndimage import gaussian_filter1d

from pipeline.config import Config, SegmentationConfig
from pipeline.segmentation import TubePrior, segment_one
from pipeline.segmentation.translucent import OPAQUE_SHAPE, edge_level

R_PX = 14.5  # the tube's image radius (BigMag's 2 mm body at ~300 mm: ~29 px wide)
P0, P1 = np.array([60.0, 230.0]), np.array([580.0, 262.0])  # its axis, base to end (px)
SHAPE = (480, 640)


def _distance_to_axis() -> np.ndarray:
    yy, xx = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]].astype(np.float64)
    q = np.stack([xx, yy], axis=-1) - P0
    u = P1 - P0
    s = np.clip((q @ u) / (u @ u), 0.0, 1.0)
    return np.linalg.norm(q - s[..., None] * u, axis=-1)


def _scene(profile: str, cnr: float, seed: int = 0):
    """A dark tube on a 170 DN backdrop with 4.6 DN noise (the low-contrast condition's
    sensor), its mean difference over its width ``cnr`` times the noise; ``profile`` chord
    (translucent: sqrt(1 - (d / r)^2)) or step (opaque). Blurred by 0.9 px optics, 8-bit."""
    d = _distance_to_axis()
    noise = 4.6
    if profile == "chord":
        shape = np.sqrt(np.clip(1.0 - (d / R_PX) ** 2, 0.0, 1.0))
        peak = cnr * noise * 4.0 / np.pi  # the chord's mean over its width is pi/4 of its peak
    else:
        shape = (d < R_PX).astype(np.float64)
        peak = cnr * noise
    diff = cv2.GaussianBlur(peak * shape, (0, 0), 0.9)
    rng = np.random.default_rng(seed)
    bg = np.full(SHAPE, 170.0)
    img = np.clip(np.rint(bg - diff + rng.normal(0, noise, SHAPE)), 0, 255).astype(np.uint8)
    truth = d < R_PX
    axis = (P1 - P0) / np.linalg.norm(P1 - P0)
    length = float(np.linalg.norm(P1 - P0))
    prior = TubePrior(
        base_px=(float(P0[0]), float(P0[1])),
        axis_px=(float(axis[0]), float(axis[1])),
        tube_width_px=2 * R_PX,
        length_px=length,
        area_px=2 * R_PX * length,
        image_size=(SHAPE[1], SHAPE[0]),
    )
    return img, bg.astype(np.uint8), truth, prior


def _mean_radius_px(mask: np.ndarray) -> float:
    """A tube mask's mean half-width: its area over twice its axis' length, less the round
    end caps (area pi r^2 for both together)."""
    length = float(np.linalg.norm(P1 - P0))
    a = float(mask.sum())
    # a = 2 r L + pi r^2: solve for r
    return (-2 * length + np.sqrt(4 * length**2 + 4 * np.pi * a)) / (2 * np.pi)


@pytest.mark.parametrize("r,sigma,window", [(14.5, 2.2, 29), (44.0, 2.2, 29), (30.0, 1.0, 60)])
def test_chord_edge_level_is_the_blurred_chords_rim(r, sigma, window):
    """Against scipy's Gaussian filter of the chord, sampled finely: its value at the rim over
    its largest value within the window inward."""
    dx = 0.01
    x = np.arange(-r - 40, r + 40, dx)
    blurred = gaussian_filter1d(np.sqrt(np.clip(1 - (x / r) ** 2, 0, 1)), sigma / dx)
    ref = np.interp(r, x, blurred) / np.interp(max(r - window, 0.0), x, blurred)
    assert float(edge_level(np.array([r]), sigma, window)[0]) == pytest.approx(ref, abs=3e-3)


def test_a_translucent_tube_at_cnr_2_is_cut_at_its_outline():
    """The chord's half-contrast edge lies 13 % of the radius inside its outline; the
    modelled rim level puts it on the outline: the mean half-width within 0.3 px (the
    target's 0.05 mm tip at ~13 px/mm is ~0.7 px)."""
    for seed in range(2):
        img, bg, truth, prior = _scene("chord", 2.0, seed)
        mask, q = segment_one(img, bg, SegmentationConfig(), "c", prior=prior)
        assert q["translucent"] == 1.0
        assert q["profile_shape"] == pytest.approx(0.62, abs=0.06)  # sqrt(1 - t^2), blurred
        assert _mean_radius_px(mask) == pytest.approx(R_PX, abs=0.3), seed
        assert (mask & truth).sum() / (mask | truth).sum() >= 0.95


def test_an_unsmoothed_translucent_tube_is_still_cut():
    """translucent_edge_sigma_px = 0 (and edge_snr's own smoothing < 0.5 px) on a CNR 15
    tube taken as translucent: the unsmoothed signed difference, thresholded, then the
    chord's edge (at low CNR the smoothing is what makes the edge: IoU 0.77 at CNR 4.5)."""
    img, bg, truth, prior = _scene("chord", 15.0)
    cfg = SegmentationConfig(translucent_edge_sigma_px=0.0, translucent_cnr=30.0, edge_snr=1.0)
    mask, q = segment_one(img, bg, cfg, "c", prior=prior)
    assert q["translucent"] == 1.0 and q["edge_sigma_px"] == 0.0
    assert (mask & truth).sum() / (mask | truth).sum() >= 0.97
    assert _mean_radius_px(mask) == pytest.approx(R_PX, abs=0.3)


def test_an_opaque_tube_at_cnr_2_is_cut_at_half_its_contrast():
    """The chord's rim level (~0.2 of the peak) would put a step's edge ~1.5 px outside: the
    profile's measured shape (flat: ~0.83, a chord ~0.62) tells the step, cut at half its peak."""
    img, bg, _truth, prior = _scene("step", 2.0)
    mask, q = segment_one(img, bg, SegmentationConfig(), "c", prior=prior)
    assert q["translucent"] == 1.0 and q["profile_shape"] > OPAQUE_SHAPE + 0.05
    assert _mean_radius_px(mask) == pytest.approx(R_PX, abs=0.3)


def test_normal_contrast_takes_the_half_contrast_path():
    """Above translucent_cnr nothing changes: the same mask as with the mode off."""
    img, bg, _truth, prior = _scene("step", 20.0)
    on, q = segment_one(img, bg, SegmentationConfig(), "c", prior=prior)
    off, _ = segment_one(img, bg, SegmentationConfig(translucent_cnr=0), "c", prior=prior)
    assert q["translucent"] == 0.0 and np.array_equal(on, off)
    assert _mean_radius_px(on) == pytest.approx(R_PX, abs=0.3)


@pytest.fixture(scope="module")
def chain_frames(tmp_path_factory):
    """The vision chain on the simulator's low-contrast condition (a translucent catheter at
    CNR 2, magnet 3, 4.6 DN of noise), 3 frames of the moving sequence, and 2 at CNR 0.5."""
    from pipeline.recording import open_recording
    from pipeline.simulate import imaging as im
    from pipeline.simulate.imaging_render import imaging_sequence, write_imaging_recording
    from pipeline.vision import VisionChain

    out = {}
    for name, cnr, n in (("cnr2", (2.0, 3.0), 3), ("cnr05", (0.5, 0.5), 2)):
        seq = imaging_sequence(n)
        path = tmp_path_factory.mktemp(name) / "rec"
        conds = [im.EmvaCamera(gain_db=24), im.LowContrast(cnr=cnr[0], magnet_cnr=cnr[1])]
        write_imaging_recording(path, seq, conds)
        rec = open_recording(path)
        chain = VisionChain.from_recording(rec, Config())
        out[name] = [(chain.process(rec.frame(i)), rec.frame(i).truth) for i in range(len(rec))]
    return out


def _tip_error_mm(v, truth) -> float:
    tip = v.tip_refined_world if v.tip_refined_world is not None else v.fit.tip_world
    return 1e3 * float(np.linalg.norm(np.asarray(tip) - truth.tip_world))


def test_the_tip_at_cnr_2_against_the_simulators_truth(chain_frames):
    """Issue 13's target at CNR >= 2: max 0.25 mm (RMS 0.05 mm over 40 frames, validate
    imaging). Before: 0.2-1.4 mm, the refined tip short by the thin magnet."""
    for v, truth in chain_frames["cnr2"]:
        assert v.status == "ok" and v.tip_refined_world is not None, v.reason
        assert _tip_error_mm(v, truth) < 0.25
        # the frame says that its contrast is low (quality.py: cnr below min_cnr)
        assert v.quality == "degraded" and "contrast-to-noise" in v.quality_reason


def test_a_frame_it_cannot_resolve_is_flagged(chain_frames):
    """At CNR 0.5 (the tube's mean difference half the noise) the silhouette is noise's: the
    frame is dropped or flagged, never a confident tip."""
    for v, _truth in chain_frames["cnr05"]:
        assert v.status != "ok" or v.quality in ("degraded", "suspect"), v.quality_reason
