"""`cathtrack validate imaging`: every condition through the run, and its measurements."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from calibration import Camera, Rig
from pipeline.cli import app
from pipeline.validate import imaging as vi

FRAMES = 3


@pytest.fixture(scope="module")
def protocol(tmp_path_factory):
    """Small versions of every condition, through `cathtrack validate imaging`."""
    out = tmp_path_factory.mktemp("validate_imaging")
    res = CliRunner().invoke(
        app, ["validate", "imaging", "--out", str(out), "--frames", str(FRAMES), "--quiet"]
    )
    assert res.exit_code == 0, res.output
    return out, json.loads((out / "results.json").read_text())


def test_every_condition_runs(protocol):
    out, doc = protocol
    assert list(doc["conditions"]) == list(vi.CONDITIONS)
    report = (out / "report.md").read_text()
    for name, r in doc["conditions"].items():
        assert "crashed" not in r, (name, r.get("crashed"))
        assert r["frames"] == FRAMES, name
        assert (out / "runs" / name / "results.csv").is_file()
        assert f"| {name} |" in report
        # silent errors are the tracked, unflagged frames beyond 0.5 / 1 mm
        e = np.array(r["errors_mm"], float)
        if r["flags"] == "no flags yet":
            assert r["silent_over_0.5mm"] == int(np.sum(e > 0.5))
            assert r["silent_over_1mm"] == int(np.sum(e > 1.0))
    clean = doc["conditions"]["clean"]
    # the clean chain's figure (README: ~0.006 mm RMS) against the simulator's truth
    assert clean["tracked"] == FRAMES and clean["tip_rms_mm"] < 0.05
    assert clean["targets_met"]["rms"] and clean["targets_met"]["no_silent_0.5mm"]


def test_recordings_hold_their_conditions(protocol):
    from pipeline.recording import open_recording

    out, doc = protocol
    rec = lambda name: open_recording(out / "recordings" / name)  # noqa: E731
    assert rec("no-background").background("top") is None
    assert rec("clean").background("top") is not None
    assert rec("other-rig").frame(0).images["side"].shape == (1024, 1280)
    assert rec("12bit").frame(0).images["top"].dtype == np.uint16
    assert rec("bayer").frame(0).images["top"].shape == (1216, 1936, 3)
    vis = np.load(out / "recordings" / "sheath" / "truth.npz")["visible_fraction"]
    assert vis.shape == (FRAMES, 2) and np.all(vis < 1.0)
    assert doc["conditions"]["sheath"]["frames_in_view"] == 0
    # the coil hides the side view of the raised magnet late in the sweep, never the top view
    coil = np.load(out / "recordings" / "coil-edge" / "truth.npz")["visible_fraction"]
    assert np.all(coil[:, 0] == 1.0) and coil[-1, 1] < 1.0 and coil[0, 1] == 1.0


def test_calibration_bound_is_reported(protocol):
    out, doc = protocol
    b = doc["conditions"]["calibration-error"]["calibration_bound"]
    assert b["bound_rms_mm"] > 0.01 and b["image_shift_px"] > 0.1
    assert np.isfinite(b["ours_vs_bound_rms_mm"])
    assert "calibration_bound" not in doc["conditions"]["clean"]
    # and a rig drawn for every frame: its coverage is the condition's (the one rig's, 0 or
    # 100 % by one draw's chance, stays in coverage_95)
    d = doc["conditions"]["calibration-error"]["calibration_draws"]
    assert d["draws"] == FRAMES and d["bound_rms_mm"] > 0.01 and np.isfinite(d["ours_rms_mm"])
    assert "calibration_draws" not in doc["conditions"]["clean"]
    assert "A rig drawn for every frame" in (out / "report.md").read_text()


def _cameras():
    K = [[3000.0, 0, 639.5], [0, 3000.0, 511.5], [0, 0, 1]]
    top = [[1, 0, 0, -0.02], [0, -1, 0, 0.0], [0, 0, -1, 0.3], [0, 0, 0, 1]]
    side = [[1, 0, 0, -0.02], [0, 0, -1, 0.0], [0, 1, 0, 0.3], [0, 0, 0, 1]]
    return Rig(
        {
            "top": Camera("top", K, [-0.1, 0.05, 0, 0, 0], top, (1280, 1024)),
            "side": Camera("side", K, [0.05, 0, 0, 0, 0], side, (1280, 1024)),
        }
    )


def test_perfect_method_bound_closed_form():
    """Identical rigs: the bound is zero. A nominal rig whose world is shifted by delta (every
    camera's pose composed with the same translation) triangulates every point at X + delta."""
    rig = _cameras()
    tips = np.array([[0.03, 0.004, 0.01], [0.045, -0.002, 0.02], [0.02, 0.01, 0.03]])
    assert np.allclose(vi.perfect_method_tips(rig, rig, tips), tips, atol=1e-12)
    delta = np.array([2e-4, -1e-4, 5e-5])
    S = np.eye(4)
    S[:3, 3] = -delta
    shifted = Rig(
        {n: c.with_pose(c.T_cam_world @ S) for n, c in rig.cameras.items()}
    )  # nominal.project(Y) = true.project(Y - delta)
    assert np.allclose(vi.perfect_method_tips(rig, shifted, tips), tips + delta, atol=1e-10)


def _row(frame, status="ok", err=None, std_mm=None, quality=None):
    r = {"frame": str(frame), "estimator": "vision", "status": status, "reason": ""}
    if err is not None:
        r.update({"err_x_mm": repr(err[0]), "err_y_mm": repr(err[1]), "err_z_mm": repr(err[2])})
        r["err_mm"] = repr(float(np.linalg.norm(err)))
    else:
        r.update({k: "" for k in ("err_x_mm", "err_y_mm", "err_z_mm", "err_mm")})
    if std_mm is not None:
        r.update({f"tip_std_{a}_mm": repr(std_mm) for a in "xyz"})
    if quality is not None:
        r["quality"] = quality
    return r


def test_frame_metrics_counts():
    rows = [
        _row(0, err=(0.01, 0.0, 0.0), std_mm=0.01, quality="ok"),  # NEES 1
        _row(1, err=(0.0, 0.6, 0.0), std_mm=0.1, quality="ok"),  # silent > 0.5, NEES 36
        _row(2, err=(0.0, 0.0, 2.0), std_mm=1.0, quality="suspect"),  # flagged, not silent
        _row(3, status="dropped"),
        _row(4, err=(1.2, 0.0, 0.0), std_mm=1.0, quality="ok"),  # silent > 1, NEES 1.44
    ]
    visible = np.array([[1, 1], [1, 1], [1, 1], [1, 1], [1, 0.5]])
    m = vi.frame_metrics(rows, visible)
    assert m["frames"] == 5 and m["tracked"] == 4
    assert m["dropped_fraction"] == pytest.approx(0.2)
    assert m["dropped_in_view_fraction"] == pytest.approx(0.25)
    assert m["flagged_fraction"] == pytest.approx(0.2) and m["flags"] == "quality column"
    assert m["silent_over_0.5mm"] == 2 and m["silent_over_1mm"] == 1
    e = np.array([0.01, 0.6, 2.0, 1.2])
    assert m["tip_rms_mm"] == pytest.approx(np.sqrt(np.mean(e**2)))
    assert m["tip_max_mm"] == pytest.approx(2.0)
    nees = np.array([1.0, 36.0, 4.0, 1.44])
    assert m["nees_mean"] == pytest.approx(nees.mean())
    assert m["coverage_95"] == pytest.approx(0.75)
    bare = vi.frame_metrics([_row(0, err=(0.7, 0, 0))])
    assert bare["flags"] == "no flags yet" and bare["coverage_95"] is None
    assert bare["silent_over_0.5mm"] == 1


def test_cli_refuses_an_unknown_condition(tmp_path):
    res = CliRunner().invoke(
        app, ["validate", "imaging", "--out", str(tmp_path), "--conditions", "clean,fog"]
    )
    assert res.exit_code == 2
    assert "unknown fog" in res.output
