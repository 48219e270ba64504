"""Scenarios: exact known-curvature shapes, physics wiring, and whole recordings read back."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from calibration import Camera, Rig
from pipeline.recording import open_recording
from pipeline.simulate.field import acting_field
from pipeline.simulate.render import Renderer
from pipeline.simulate.scenarios import (
    DEFAULT_RIG,
    build_scene,
    check_in_view,
    planar_curve,
    simulate,
)


def _circle_curvature(p0, p1, p2):
    """Curvature of the circle through three points (thesis appendix .2.2)."""
    a, b, c = np.linalg.norm(p1 - p0), np.linalg.norm(p2 - p1), np.linalg.norm(p2 - p0)
    area2 = np.linalg.norm(np.cross(p1 - p0, p2 - p0))
    return 2 * area2 / (a * b * c)


def _small_rig(f=0.25) -> Rig:
    cams = {}
    for name, cam in Rig.load(DEFAULT_RIG).cameras.items():
        K = cam.K.copy()
        K[:2, :2] *= f
        K[:2, 2] = (K[:2, 2] + 0.5) * f - 0.5
        cams[name] = Camera(
            name, K, cam.dist, cam.T_cam_world, (round(cam.width * f), round(cam.height * f))
        )
    return Rig(cams)


def test_planar_curve_matches_numerical_integration():
    breaks = np.array([0.0, 0.01, 0.025, 0.04])
    kappas = np.array([0.0, 100.0, -50.0])
    s = np.linspace(0, 0.05, 200001)
    theta = np.interp(s, breaks, np.concatenate([[0], np.cumsum(np.diff(breaks) * kappas)]))
    ds = s[1] - s[0]
    t = np.stack([np.cos(theta), np.sin(theta)], 1)
    ref = np.concatenate([[[0, 0]], np.cumsum((t[1:] + t[:-1]) / 2 * ds, axis=0)])
    pts, tang, k = planar_curve(s[::1000], breaks, kappas)
    np.testing.assert_allclose(pts, ref[::1000], atol=1e-9)
    np.testing.assert_allclose(tang, t[::1000], atol=1e-12)
    assert k[s[::1000] > 0.04].max() == 0.0


def test_constant_curvature_is_a_60_degree_arc_with_a_straight_magnet():
    sc = build_scene("constant-curvature")
    cat = sc.catheter
    assert len(sc) == 1 and sc.protocol == "A1"
    lb = cat.body_length_m
    kappa = math.radians(60) / lb
    c, t = sc.centerline_world[0], sc.tangents_world[0]
    body = sc.s_m <= lb + 1e-12
    # the body lies on a circle of radius 1/kappa in a plane containing the insertion axis (+x)
    d = sc.truth_extra["bend_azimuth_rad"][0]
    n = np.array([0.0, math.sin(d), math.cos(d)])
    centre = n / kappa
    np.testing.assert_allclose(np.linalg.norm(c[body] - centre, axis=1), 1 / kappa, rtol=1e-12)
    np.testing.assert_allclose(c @ np.cross([1.0, 0, 0], n), 0, atol=1e-15)  # planar
    assert abs(math.degrees(math.acos(np.clip(t[-1] @ [1, 0, 0], -1, 1))) - 60) < 1e-9
    # the magnet continues the tip tangent, 6 mm long
    np.testing.assert_allclose(np.linalg.norm(c[-1] - c[body][-1]), cat.magnet_length_m, rtol=1e-12)
    np.testing.assert_allclose(np.cross(c[-1] - c[body][-1], t[-1]), 0, atol=1e-15)
    assert abs(_circle_curvature(c[10], c[40], c[80]) - kappa) < 1e-9
    np.testing.assert_allclose(sc.truth_extra["curvature_per_m"][0][body][:-1], kappa)


def test_two_curvature_segments_and_bend_sweep_angles():
    sc = build_scene("two-curvature", frames=3)
    assert sc.catheter.magnet_length_m == 0 and len(sc) == 3
    c = sc.centerline_world[0]
    s = sc.s_m
    for (a, b), k in (((0.002, 0.018), 0.0), ((0.022, 0.033), 100.0), ((0.037, 0.048), 200.0)):
        i0, i1 = np.searchsorted(s, [a, b])
        im = (i0 + i1) // 2
        assert abs(_circle_curvature(c[i0], c[im], c[i1]) - k) < 1e-6
    assert np.array_equal(sc.centerline_world[0], sc.centerline_world[2])  # the same pose
    sweep = build_scene("bend-sweep")
    np.testing.assert_allclose(np.degrees(sweep.truth_extra["bend_angle_rad"]), np.arange(1, 181))
    rot = build_scene("rotation", frames=8)
    np.testing.assert_allclose(
        rot.truth_extra["tip_d_m"], rot.truth_extra["tip_d_m"][0], rtol=1e-12
    )
    np.testing.assert_allclose(
        rot.truth_extra["tip_x_m"], rot.truth_extra["tip_x_m"][0], rtol=1e-12
    )
    alpha = np.unwrap(rot.truth_extra["tip_alpha_rad"])
    np.testing.assert_allclose(np.diff(alpha), -2 * np.pi / 8, atol=1e-12)


def test_holding_field_reproduces_the_arc_with_the_rod_model():
    """For a uniform, linear rod without gravity the logged field of a geometric scenario is
    exact: the Kirchhoff-rod solution under it is the same constant-curvature arc."""
    from pipeline.simulate import bigmag_catheter, solve_rod

    cat = bigmag_catheter(EI_Nm2=5e-5, stiffening_m2=0.0)
    sc = build_scene("constant-curvature", catheter=cat)
    shape = solve_rod(cat, sc.field_cmd_world_T[0], np.zeros(3), sc.T_world_base)
    assert shape.converged
    err = np.linalg.norm(shape.tip_world - sc.centerline_world[0, -1])
    assert err < 1e-4 * cat.length_m


def test_helix_physics_wiring():
    sc = build_scene("helix", frames=40)
    assert sc.params["delay_s"] == 1.9 and np.all(sc.truth_extra["converged"])
    ref = acting_field(sc.t_ns * 1e-9, sc.field_cmd_world_T, lag_s=0.3, delay_s=1.9)
    np.testing.assert_allclose(sc.field_acting_world_T, ref)
    # the acting field holds the first command until the delay has passed
    assert np.array_equal(sc.field_acting_world_T[:20], np.tile(sc.field_cmd_world_T[0], (20, 1)))
    assert not np.allclose(sc.field_acting_world_T[30], sc.field_cmd_world_T[30], atol=1e-4)
    # inextensible: the polyline through the nodes is the catheter's length (minus chord sag)
    length = np.linalg.norm(np.diff(sc.centerline_world, axis=1), axis=2).sum(axis=1)
    assert np.all(length <= sc.catheter.length_m) and np.all(length > 0.9995 * sc.catheter.length_m)
    np.testing.assert_allclose(sc.tangents_world[:, 0], np.tile([1.0, 0, 0], (40, 1)), atol=1e-12)
    check_in_view(sc, Rig.load(DEFAULT_RIG))
    sub = sc.select(start=5, every=10)
    assert list(sub.frame) == [5, 15, 25, 35] and sub.frame_rate_hz == 1.0


def test_simulate_writes_a_readable_recording(tmp_path):
    rig = _small_rig()
    rep = simulate(
        "rotation", tmp_path / "rot", frames=3, seed=4, rig=rig, workers=1, progress=False
    )
    assert rep.frames == 3
    rec = open_recording(tmp_path / "rot")
    assert len(rec) == 3 and rec.meta["simulation"]["protocol"] == "B2"
    assert rec.meta["simulation"]["seed"] == 4
    truth = rec.truth_arrays()
    renderer = Renderer(rig, rec.catheter)
    inside, found = [], []
    for i, fr in enumerate(rec):
        assert fr.status == "ok" and fr.truth is not None
        np.testing.assert_allclose(fr.field_world_T, truth["field_commanded"][i])
        np.testing.assert_allclose(fr.truth.tip_world, fr.truth.centerline_world[-1])
        # the stored masks are the silhouettes of the stored truth centerline
        masks = renderer.masks(
            fr.truth.centerline_world, s_m=truth["s_m"], tangents_world=truth["tangents"][i]
        )
        for cam in rec.cameras:
            np.testing.assert_array_equal(fr.truth.masks[cam], masks[cam])
            # and the image shows them: background difference finds the mask up to the
            # one-pixel blur halo
            diff = np.abs(rec.background(cam).astype(int) - fr.images[cam].astype(int))
            seg = diff > 20
            m8 = masks[cam].astype(np.uint8)
            grown = cv2.dilate(m8, np.ones((3, 3), np.uint8)) > 0
            core = cv2.erode(m8, np.ones((3, 3), np.uint8)) > 0
            inside.append(np.mean(grown[seg]))
            found.append(np.mean(seg[core]))
    assert min(inside) > 0.99 and min(found) > 0.99


def test_simulate_is_reproducible_and_parallel(tmp_path):
    rig = _small_rig(0.2)
    kw = dict(frames=2, rig=rig, progress=False)
    simulate("two-curvature", tmp_path / "a", seed=7, workers=2, **kw)
    simulate("two-curvature", tmp_path / "b", seed=7, workers=1, **kw)
    simulate("two-curvature", tmp_path / "c", seed=8, workers=1, **kw)
    for cam in ("top", "side"):
        a = cv2.imread(str(tmp_path / "a" / "images" / f"000001_{cam}.png"), cv2.IMREAD_UNCHANGED)
        b = cv2.imread(str(tmp_path / "b" / "images" / f"000001_{cam}.png"), cv2.IMREAD_UNCHANGED)
        c = cv2.imread(str(tmp_path / "c" / "images" / f"000001_{cam}.png"), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(a, b) and not np.array_equal(a, c)
    with pytest.raises(FileExistsError):
        simulate("two-curvature", tmp_path / "a", seed=7, workers=1, **kw)
    with pytest.raises(ValueError, match="unknown scenario"):
        build_scene("spiral")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "c"]  # no temp folders left


def test_cli_simulate(tmp_path):
    from typer.testing import CliRunner

    from pipeline.cli import app

    out = tmp_path / "a1"
    res = CliRunner().invoke(
        app, ["simulate", "constant-curvature", "--out", str(out), "--workers", "1", "-q"]
    )
    assert res.exit_code == 0, res.output
    rec = open_recording(out)
    assert len(rec) == 1 and rec.frame(0).images["top"].shape == (1216, 1936)
    res = CliRunner().invoke(app, ["simulate", "spiral", "--out", str(tmp_path / "x")])
    assert res.exit_code != 0
    res = CliRunner().invoke(app, ["simulate", "constant-curvature", "--out", str(out), "-q"])
    assert res.exit_code == 2 and "exists" in res.output and "--overwrite" in res.output


def test_scenes_must_stay_in_view():
    rig = _small_rig()
    sc = build_scene("bend-sweep", frames=3)
    check_in_view(sc, rig)
    cam = rig.cameras["side"]
    T = cam.T_cam_world.copy()
    T[0, 3] += 0.07  # the image moves 70 mm sideways: the catheter is cut off
    moved = Rig({"top": rig.cameras["top"], "side": cam.with_pose(T)})
    with pytest.raises(ValueError, match="frame 0 leaves the view of camera 'side'"):
        check_in_view(sc, moved)
