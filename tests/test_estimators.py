"""Noise figures the estimators take from the data (pipeline/estimators.py)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from pipeline.estimators import tip_noise_m, vision_noise_rad
from pipeline.fitting import T_WORLD_BASE_DEFAULT
from pipeline.prbm import Prbm
from pipeline.simulate.catheter import bigmag_catheter


def _recording(n_frames: int = 300):
    """A model driven by a slowly rotating field: its own tips and chain are the "vision"."""
    cat = bigmag_catheter()
    model = Prbm.from_catheter(cat, 4, placement="start")
    t = np.arange(n_frames) / 10.0
    B = 0.012 * np.column_stack([np.ones_like(t) * 0.3, np.cos(0.4 * t), np.sin(0.4 * t)])
    rec = SimpleNamespace(
        catheter=cat, T_world_base=T_WORLD_BASE_DEFAULT, gravity_world=np.zeros(3)
    )
    theta, tips, _ = model.solve_sequence(B, rec.gravity_world, rec.T_world_base)
    return rec, model, B, theta, tips


def test_tip_noise_and_chain_mismatch_from_the_data():
    """Tips with 5 um of white noise per axis on the model's own: the frame-to-frame estimate
    recovers the noise within 10 %; the chain's angles are exact (the fits are the model's own
    chains), so the kinematic mismatch is the tip noise itself."""
    rec, model, B, theta, tips = _recording()
    rng = np.random.default_rng(1)
    sigma = 5e-6
    noisy = tips + rng.normal(0.0, sigma, tips.shape)
    vision = [
        SimpleNamespace(field_world_T=b, tip_refined_world=p) for b, p in zip(B, noisy, strict=True)
    ]
    fits = [
        SimpleNamespace(centerline_world=model.centerline(th, rec.T_world_base), theta=th)
        for th in theta
    ]
    noise, kin = tip_noise_m(rec, vision, fits, model, delay=0)
    assert abs(noise / sigma - 1.0) < 0.1, noise
    assert abs(kin / sigma - 1.0) < 0.1, kin
    # and the angles of those exact chains have no noise (the estimate's floor)
    assert vision_noise_rad(rec, vision, fits, model, 0) < 1e-3


def test_without_refined_tips_there_is_no_tip_noise():
    rec, model, B, theta, _ = _recording(20)
    vision = [SimpleNamespace(field_world_T=b, tip_refined_world=None) for b in B]
    fits = [SimpleNamespace(centerline_world=None, theta=th) for th in theta]
    noise, kin = tip_noise_m(rec, vision, fits, model, delay=0)
    assert np.isnan(noise) and np.isnan(kin)
