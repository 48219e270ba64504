"""One consistent magnet for views that disagree, and its start from the images
(pipeline/tip_views.py), on exact renders tracked with a rig perturbed by a known error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calibration import Rig
from pipeline.fitting import linkfit_from_joints
from pipeline.simulate.catheter import bigmag_catheter
from pipeline.simulate.imaging import CalibrationError
from pipeline.simulate.render import Renderer
from pipeline.tip import refine_tip
from pipeline.tip_views import magnet_centre_from_images, tip_from_images
from pipeline.validate.imaging import perfect_method_tips

RIG_PATH = Path(__file__).resolve().parents[1] / "calibration" / "rigs" / "bigmag_synthetic.yaml"


def _arc(kappa: float, length: float, plane_angle: float, n: int = 401):
    s = np.linspace(0.0, length, n)
    normal = np.array([0.0, np.cos(plane_angle), np.sin(plane_angle)])
    x, d = np.sin(kappa * s) / kappa, (1 - np.cos(kappa * s)) / kappa
    return s, x[:, None] * np.array([1.0, 0, 0]) + d[:, None] * normal


@pytest.fixture(scope="module")
def scene():
    rig = Rig.load(RIG_PATH)
    cat = bigmag_catheter()
    s, pts = _arc(30.0, cat.length_m, 0.8)
    masks = Renderer(rig, cat).masks(pts, s_m=s)
    return rig, cat, pts, masks


def _start(pts, cat, offset_m=(0.0, 0.0, 0.0)):
    """A link fit of the true shape (5 links), its tip moved by ``offset_m``."""
    J = pts[np.linspace(0, len(pts) - 1, 6).round().astype(int)].copy()
    J[-1] += np.asarray(offset_m)
    return linkfit_from_joints(J)


def test_disagreeing_views_fit_one_magnet_at_the_bound(scene):
    """Images through the true rig, tracked with rigs perturbed by 3 times a good
    calibration's error (~3-5 px between the views): the joint fit shares the disagreement
    over the magnet's axis and length, the views' shifts fitted with the rig's stated prior do
    not. Over six draws the tip is within 1.5x the perfect-method bound (the true tip's images
    triangulated with the perturbed rig), none refused, and the outline misfit stays at its
    noise. Measured: 0.93x the bound (misfit <= 0.33 px; shifts fitted in 5 of 6 draws, the
    sixth agreed); the joint fit alone refused 4 of the 6 (its shape misfit over the gate)."""
    rig, cat, pts, masks = scene
    ce = CalibrationError(
        sigma_focal_rel=0.003, sigma_pp_px=1.5, sigma_rot_deg=0.06, sigma_trans_m=1.5e-4
    )
    fit = _start(pts, cat)
    ours, joint, bound, misfit, shifted, refused = [], [], [], [], 0, 0
    for seed in range(6):
        bad = ce.perturb(rig, np.random.default_rng(seed))
        b = perfect_method_tips(rig, bad, pts[-1][None])[0]
        bound.append(np.linalg.norm(b - pts[-1]))
        res = refine_tip(fit, masks, bad.cameras, cat)
        shifted += bool(res.view_shift_px)
        ours.append(np.linalg.norm(res.tip_world - pts[-1]))
        misfit.append(max(res.misfit_px.values()))
        # what the joint fit gave before (with its triangulation of disagreeing views)
        try:
            old = refine_tip(fit, masks, bad.cameras, cat, fit_view_shifts=False)
            joint.append(np.linalg.norm(old.tip_world - pts[-1]))
        except ValueError:
            refused += 1

    def rms(v):
        return float(np.sqrt(np.mean(np.square(v))))

    print(
        f"ours {rms(ours) * 1e3:.3f}, joint {rms(joint) * 1e3:.3f}, bound {rms(bound) * 1e3:.3f} mm; misfit {misfit}; shifted {shifted}, refused {refused}"
    )
    assert rms(ours) <= 1.5 * rms(bound)
    # before (the joint fit and its fixed gates) most of these draws were refused
    assert refused >= 3 and shifted >= 4
    assert max(misfit) < 0.4


def test_agreeing_views_keep_the_tip(scene):
    """The true rig, stating its calibration's sigmas: the views agree, so no shifts are
    fitted (their freedom would cost the tip precision: 9 -> 37 um here) and the tip is the
    joint fit's."""
    import dataclasses

    rig, cat, pts, masks = scene
    sig = {"sigma_f_px": 4.3, "sigma_c_px": 0.5, "sigma_rot_rad": 3.5e-4, "sigma_t_m": 5e-5}
    cams = {n: dataclasses.replace(c, **sig) for n, c in rig.cameras.items()}
    fit = _start(pts, cat)
    res = refine_tip(fit, masks, cams, cat)
    old = refine_tip(fit, masks, cams, cat, fit_view_shifts=False)
    assert res.view_shift_px == {}  # the views agree: one pose fits both
    np.testing.assert_allclose(res.tip_world, old.tip_world, rtol=0, atol=1e-12)
    assert np.linalg.norm(res.tip_world - pts[-1]) < 20e-6


def test_tip_from_the_images_where_the_fit_is_far_off(scene):
    """A link fit whose tip is 8 mm off (the carved track lost in the two views' ghost
    volume): the outline fit from it is refused, the start from the images (the magnet's
    image cores triangulated, its axis from the body's exits) is refined to the tip."""
    rig, cat, pts, masks = scene
    far = _start(pts, cat, np.array([-3e-3, 6e-3, -4e-3]))
    with pytest.raises(ValueError):
        refine_tip(far, masks, rig.cameras, cat)
    u = pts[-1] - pts[-5]
    centre = pts[-1] - 0.5 * cat.magnet_length_m * u / np.linalg.norm(u)
    c = magnet_centre_from_images(masks, rig.cameras, cat, far.tip_world)
    assert np.linalg.norm(c - centre) < 0.3e-3
    tip = tip_from_images(
        masks, rig.cameras, cat, far, lambda st: refine_tip(st, masks, rig.cameras, cat)
    )
    assert np.linalg.norm(tip.tip_world - pts[-1]) < 20e-6


def test_images_without_a_magnet_say_so(scene):
    """A mask with nothing as wide as the magnet: a ValueError naming the camera."""
    rig, cat, pts, masks = scene
    thin = {n: np.zeros_like(m) for n, m in masks.items()}
    for m in thin.values():
        m[100:110, 100:400] = True
    with pytest.raises(ValueError, match=r"camera 'top'.*as wide as the magnet"):
        magnet_centre_from_images(thin, rig.cameras, cat, pts[-1])
