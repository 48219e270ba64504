"""Calibration error drawn for every frame (pipeline/validate/imaging_draws.py): the draws
follow the covariance the rig file states, and the tracker's model of that covariance
(pipeline/uncertainty.py) predicts what the draws do to a triangulated point."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from calibration import Camera, Rig
from pipeline.simulate.imaging import CalibrationError
from pipeline.uncertainty import (
    CHI2_3_95,
    calibration_covariance,
    nees,
    pixel_calibration_jacobian,
)
from pipeline.validate.imaging import perfect_method_tips
from pipeline.validate.imaging_draws import draw_rig

SIGMAS = {"sigma_f_px": 3.0, "sigma_c_px": 0.5, "sigma_rot_rad": 3.5e-4, "sigma_t_m": 5e-5}


def _rig(sigmas: dict | None = SIGMAS) -> Rig:
    K = [[3000.0, 0, 639.5], [0, 3000.0, 511.5], [0, 0, 1]]
    top = [[1, 0, 0, -0.02], [0, -1, 0, 0.0], [0, 0, -1, 0.3], [0, 0, 0, 1]]
    side = [[1, 0, 0, -0.02], [0, 0, -1, 0.0], [0, 1, 0, 0.3], [0, 0, 0, 1]]
    cams = {
        "top": Camera("top", K, [-0.1, 0.05, 0, 0, 0], top, (1280, 1024)),
        "side": Camera("side", K, [0.05, 0, 0, 0, 0], side, (1280, 1024)),
    }
    if sigmas:
        cams = {n: replace(c, **sigmas) for n, c in cams.items()}
    return Rig(cams)


def test_draws_have_the_stated_covariance():
    """Each camera's ten parameters over 400 draws: the stated sigmas (each sample standard
    deviation within 15 %: 4 standard errors of 1 / sqrt(2 * 400)), no correlation between
    parameters (|r| < 0.2, 4 standard errors of 1 / sqrt(400)), the sigmas carried on."""
    true, stated = _rig(None), _rig()
    rng = np.random.default_rng(7)
    p = {n: [] for n in true.names}
    for _ in range(400):
        drawn = draw_rig(true, stated, rng)
        for n in true.names:
            assert drawn.cameras[n].sigma_f_px == SIGMAS["sigma_f_px"]
            q = CalibrationError.parameters(true.cameras[n], drawn.cameras[n])
            q[:2] *= np.diag(true.cameras[n].K)[:2]  # relative focal errors -> px
            p[n].append(q)
    want = np.sqrt(np.diag(calibration_covariance(stated.cameras["top"])))
    for n in true.names:
        P = np.asarray(p[n])
        assert np.all(np.abs(P.std(axis=0) / want - 1.0) < 0.15), (n, P.std(axis=0) / want)
        r = np.corrcoef(P.T)
        assert np.all(np.abs(r[~np.eye(10, dtype=bool)]) < 0.2), n


def test_draws_need_stated_sigmas():
    with pytest.raises(ValueError, match="states no calibration sigmas"):
        draw_rig(_rig(None), _rig(None), np.random.default_rng(0))


def _predicted_cov(rig: Rig, X: np.ndarray) -> np.ndarray:
    """The tracker's calibration model (pipeline/uncertainty.py) for a point triangulated from
    two views: each view's pixel moves by G_c dp_c with dp_c ~ N(0, Sigma_c), and the point by
    -A^+ G dp (A: the stacked pixel Jacobians d pixel / d X)."""
    h = 1e-7
    A, GSG = [], []
    for cam in rig.cameras.values():
        pr = cam.project(np.vstack([X, X + h * np.eye(3)]))
        A.append(((pr[1:] - pr[0]) / h).T)
        G = pixel_calibration_jacobian(cam, X)
        GSG.append(G @ calibration_covariance(cam) @ G.T)
    A = np.vstack(A)
    S = np.zeros((4, 4))
    S[:2, :2], S[2:, 2:] = GSG
    Ap = np.linalg.pinv(A)
    return Ap @ S @ Ap.T


def test_stated_covariance_predicts_the_draws_error():
    """Monte Carlo against the tracker's model: a true point's images triangulated with 300
    rigs drawn from the stated covariance (the perfect method of issue 13 item 6) scatter as
    the linearised calibration covariance predicts: mean NEES 3 within 0.5 (3.5 standard
    errors of sqrt(6 / 300)) and 95 % coverage within 0.91-0.99 (binomial, 3 standard
    errors)."""
    true, stated = _rig(None), _rig()
    X = np.array([0.03, 0.004, 0.012])
    C = _predicted_cov(stated, X)
    rng = np.random.default_rng(11)
    v = []
    for _ in range(300):
        drawn = draw_rig(true, stated, rng)
        e = perfect_method_tips(true, drawn, X[None])[0] - X
        v.append(nees(e, C))
    v = np.asarray(v)
    assert abs(v.mean() - 3.0) < 0.5, v.mean()
    assert 0.91 <= np.mean(v <= CHI2_3_95) <= 0.99, np.mean(v <= CHI2_3_95)


def test_coverage_target_chance_is_binomial():
    """36-39 of 40 frames inside: sum of C(40, k) 0.95^k 0.05^(40-k), by hand; no count of 3
    frames lies in 90-98 %."""
    from math import comb

    from pipeline.validate.imaging import coverage_target_chance

    want = sum(comb(40, k) * 0.95**k * 0.05 ** (40 - k) for k in range(36, 40))
    assert coverage_target_chance(40) == pytest.approx(want, rel=1e-9)
    assert coverage_target_chance(3) == 0.0


def test_same_errors_groups_conditions_frame_by_frame():
    from pipeline.validate.imaging import same_errors

    conds = {
        "a": {"errors_mm": [0.0050, 0.0060, float("nan")]},
        "b": {"errors_mm": [0.0055, 0.0052, float("nan")]},
        "c": {"errors_mm": [0.0050, 0.0080, float("nan")]},  # 2 um off in frame 1
        "d": {"errors_mm": [0.0050, 0.0060, 0.1]},  # tracked where a was not
        "e": {"crashed": "x"},
    }
    assert same_errors(conds) == [["a", "b"]]
