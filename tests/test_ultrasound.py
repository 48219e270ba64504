"""Ultrasound sweep: slice centres against the true centerline (thesis §2.6.5, Tab. 3.6)."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import FittingConfig, UltrasoundConfig
from pipeline.filtering import tube_distance
from pipeline.fitting import fit_circle, fit_links
from pipeline.types import Cloud
from pipeline.ultrasound import circle_fit_2d, sweep

_spec = importlib.util.spec_from_file_location("tf", Path(__file__).with_name("test_fitting.py"))
_tf = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_tf)
L_M, T_WB = 0.05, _tf.T_WB


def arc(bend_deg, plane_deg=30.0, seed=1):
    k = math.radians(bend_deg) / L_M
    s, C = _tf.planar_centerline([(L_M, k)], plane_deg)
    return k, C, _tf.tube_cloud(s, C, lambda s: np.full_like(s, 0.001), 3e-4, seed=seed)


def test_circle_fit_2d_is_exact_on_a_circle():
    a = np.linspace(0, 2 * np.pi, 13)[:-1]
    c, r = circle_fit_2d(np.column_stack([0.3 + 2 * np.cos(a), -1 + 2 * np.sin(a)]))
    assert np.allclose(c, [0.3, -1]) and r == pytest.approx(2.0)


def test_static_sweep_centres_and_radius():
    k, C, P = arc(60.0)
    cfg = UltrasoundConfig(slice_thickness_m=5e-4, speed_m_per_s=0.01, frame_rate_hz=20.0)
    sw = sweep(Cloud(P, 3e-4), cfg, t0_ns=1000)
    assert np.allclose(np.diff(sw.slice_pos_m), 0.01 / 20.0)
    assert np.all(np.diff(sw.slice_t_ns) == 50_000_000) and sw.slice_t_ns[0] == 1000
    d, _ = tube_distance(sw.centres.points_world, C)
    assert np.median(d) <= 6e-5 and np.percentile(d, 90) <= 1.5e-4
    fit = fit_links(sw.centres, FittingConfig(n_links=7, march_step_m=0.005), T_WB)
    # issue target: radius from the ultrasound centres within 5% (thesis: 22.8% high)
    assert abs(1 / fit.segment_curvature_per_m[0] - 1 / k) * k <= 0.05


def test_two_crossings_are_not_averaged():
    _, C, P = arc(120.0)
    circle = sweep(Cloud(P, 3e-4), UltrasoundConfig())
    thesis = sweep(Cloud(P, 3e-4), UltrasoundConfig(centre_fit="mean"))
    dc, _ = tube_distance(circle.centres.points_world, C)
    dm, _ = tube_distance(thesis.centres.points_world, C)
    assert np.percentile(dc, 90) < 0.3 * np.percentile(dm, 90)
    assert circle.sections_dropped.sum() > 0  # grazing cuts at the apex of the bend


def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def test_moving_catheter_is_seen_at_each_slice_time():
    spin = math.radians(90.0)  # rad/s about the insertion axis (world x)
    _, C0, P0 = arc(60.0, plane_deg=0.0)

    def at(t_ns):
        return Cloud(P0 @ rot_x(spin * t_ns * 1e-9).T, 3e-4)

    sw = sweep(at, UltrasoundConfig(frame_rate_hz=20.0), t0_ns=0)
    pts, t = sw.centres.points_world, sw.centres.t_ns
    # each centre against the shape at its own time: undo the rotation of that instant
    own = np.array([rot_x(-spin * ti * 1e-9) @ p for p, ti in zip(pts, t, strict=True)])
    d_own, _ = tube_distance(own, C0)
    d_t0, _ = tube_distance(pts, C0)
    assert np.median(d_own) <= 1e-4
    late = t > 2e9
    assert late.any() and np.median(d_t0[late]) > 1e-3  # the shape at t0 no longer fits


def test_bad_configuration():
    _, _, P = arc(30.0)
    with pytest.raises(ValueError, match="travel direction"):
        sweep(Cloud(P, 3e-4), UltrasoundConfig(normal_world=(0.0, 1.0, 0.0)))
    with pytest.raises(ValueError, match="empty"):
        sweep(Cloud(np.zeros((0, 3)), 3e-4), UltrasoundConfig())


def tipped_arc(spacing=5e-4, seed=3):
    """60 deg body (1 mm radius) ending in a straight magnet (3 mm radius, 6 mm) as in B3,
    plus a stray 1 mm blob 3 mm beside the body (a phantom remnant)."""
    k = math.radians(60.0) / 0.044
    s, C = _tf.planar_centerline([(0.044, k), (0.006, 0.0)], 30.0)
    P = _tf.tube_cloud(s, C, lambda s: np.where(s < 0.044, 0.001, 0.003), spacing, seed=seed)
    i = np.searchsorted(s, 0.02)
    side = np.cross(C[i + 1] - C[i], [1.0, 0, 0])
    blob_c = C[i] + 3e-3 * side / np.linalg.norm(side)
    rng = np.random.default_rng(seed)
    blob = blob_c + rng.uniform(-1e-3, 1e-3, (400, 3))
    blob = blob[np.linalg.norm(blob - blob_c, axis=1) <= 1e-3]
    return k, s, C, np.vstack([P, blob])


def test_magnet_and_strays_are_not_body_centres():
    k, s, C, P = tipped_arc()
    body = C[s <= 0.044]
    cfg = UltrasoundConfig()
    sw = sweep(Cloud(P, 5e-4), cfg)
    # no chain or width test: the previous behaviour
    loose = sweep(Cloud(P, 5e-4), cfg.model_copy(update=dict(max_width_factor=1e9, min_chain=1)))
    d, _ = tube_distance(sw.centres.points_world, body)
    d_loose, _ = tube_distance(loose.centres.points_world, body)
    # 0.5 mm points: a section's centre is good to about half a point spacing
    assert d.max() <= 3e-4 and np.median(d) <= 1.5e-4
    assert d_loose.max() > 1e-3  # the magnet's end-face cuts and the blob
    assert sw.sections_kept.sum() + sw.sections_dropped.sum() == (
        loose.sections_kept.sum() + loose.sections_dropped.sum()
    )
    assert np.array_equal(sw.sections_kept > 0, np.isin(sw.slice_t_ns, sw.centres.t_ns))
    # the body is covered up to the magnet (x of the body's end)
    assert sw.centres.points_world[:, 0].max() >= body[-1, 0] - 2e-3
    # B3's measure: the link fitter on the centres, radius of its centerline over the body
    fit_cfg = FittingConfig(march_step_m=0.005, magnet_length_m=0.0)
    fit = fit_links(sw.centres, fit_cfg, T_WB)
    Cf = fit.centerline_world
    sf = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(Cf, axis=0), axis=1))])
    sel = (sf >= 1.5e-3) & (sf <= sf[-1] - 1.5e-3)
    r = fit_circle(Cf[sel])[2]
    assert abs(r * k - 1) <= 0.02  # without the width and chain tests: -3.2%
