"""Noise figures the estimators take from the data (pipeline/estimators.py)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.estimators import tip_noise_m, vision_noise_rad
from pipeline.fitting import T_WORLD_BASE_DEFAULT
from pipeline.prbm import Prbm
from pipeline.simulate.catheter import bigmag_catheter
from pipeline.simulate.scenarios import simulate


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


# ------------------------------------------------- identify and run: one identification


@pytest.fixture(scope="module")
def helix(tmp_path_factory):
    """50 frames at 5 Hz (every 2nd of a 10 Hz helix): the field sweeps enough, for longer
    than its ~2 s delay, for every joint axis to be identifiable; the rate is not the
    simulator's 10 Hz, so a delay converted at the wrong rate shows."""
    rec = tmp_path_factory.mktemp("helix") / "helix"
    simulate("helix", rec, frames=100, every=2, seed=5, workers=1, progress=False)
    return rec


def test_identify_writes_the_compliance_a_run_writes(helix, tmp_path):
    """`cathtrack identify` and `cathtrack run` identify through one function: the same
    stiffness, delay and frame rate (which turns the delay into seconds) in both files;
    identify adds only provenance (recording, source, truth) to the meta."""
    cfg = tmp_path / "c.toml"
    cfg.write_text('report = false\n[prbm]\nestimators = ["prbm_identified"]\n')
    run = CliRunner().invoke(
        app, ["run", str(helix), "--out", str(tmp_path / "run"), "-c", str(cfg), "--no-mcap", "-q"]
    )
    assert run.exit_code == 0, run.output
    out = tmp_path / "identified.yaml"
    ident = CliRunner().invoke(
        app, ["identify", str(helix), "--out", str(out), "-c", str(cfg), "--linear"]
    )
    assert ident.exit_code == 0, ident.output
    from_run = yaml.safe_load((tmp_path / "run" / "compliance.yaml").read_text())
    from_identify = yaml.safe_load(out.read_text())
    assert from_run["meta"]["frame_rate_hz"] == pytest.approx(5.0)
    for key, value in from_run.items():
        if key != "meta":
            assert from_identify[key] == value, key
    for key, value in from_run["meta"].items():
        if key != "created":
            assert from_identify["meta"][key] == value, key


def test_identify_from_the_true_centerline_keeps_the_frame_rate(helix, tmp_path):
    """--source truth goes through the same identification: the recording's rate is kept."""
    out = tmp_path / "truth.yaml"
    res = CliRunner().invoke(
        app, ["identify", str(helix), "--out", str(out), "--source", "truth", "--links", "3"]
    )
    assert res.exit_code == 0, res.output
    meta = yaml.safe_load(out.read_text())["meta"]
    assert meta["frame_rate_hz"] == pytest.approx(5.0) and meta["source"] == "truth"


def test_a_run_notes_why_it_cannot_identify():
    """A field along the tip's axis (m x B = 0): the run leaves the identified estimators out
    with the reason as its note, and no warning on the way."""
    import warnings

    from pipeline.config import Config
    from pipeline.estimators import build_estimators

    cat = bigmag_catheter()
    model = Prbm.from_catheter(cat, 5, placement="start")  # [fitting] n_links = 5
    T = T_WORLD_BASE_DEFAULT
    rec = SimpleNamespace(
        catheter=cat, T_world_base=T, gravity_world=np.zeros(3), frame_rate_hz=10.0
    )
    B = (0.012 + 0.006 * np.sin(np.arange(120) / 5.0))[:, None] * T[:3, 2][None, :]
    theta, _, _ = model.solve_sequence(B, rec.gravity_world, T)
    theta = theta + 1e-3 * np.random.default_rng(3).standard_normal(theta.shape)
    vision = [
        SimpleNamespace(
            field_world_T=b, gradient_force_world_N=None, t_ns=f * 100_000_000, quality="ok"
        )
        for f, b in enumerate(B)
    ]
    fits = [SimpleNamespace(centerline_world=None, theta=th) for th in theta]
    notes: list[str] = []
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        estimators = build_estimators(rec, vision, fits, Config(), log=notes.append)
    assert [e.name for e in estimators] == ["prbm_initial", "prbm_physics"]
    assert len(notes) == 1 and notes[0].startswith(
        "identified estimators skipped: no magnetic torque: the field lies along the tip's axis"
    ), notes


# ------------------------------------------------- a bad field is a bad frame (issue 16)


@pytest.mark.parametrize("gravity", [(0.0, 0.0, 0.0), (0.0, 0.0, -9.81)], ids=["no-g", "g"])
def test_a_frame_without_a_finite_field_loses_only_its_model_estimates(gravity, tmp_path):
    """Default config (every estimator, identification from vision by the output-error fit):
    one frame's field is NaN, another's inf, a third's gradient force NaN. Those three frames
    keep vision and lose the model-based estimates; identification leaves them out, and every
    estimator (prbm_identified, prbm_cubic, luenberger, ekf included) gives a tip on all the
    other frames. Frames are numbered 100, 102, ... so that a position is not taken for a
    frame number. The same with the compliance file that identification wrote (the demo's
    `-c demo.toml`), where no identification runs."""
    from pipeline.config import Config
    from pipeline.run import estimate_sequence
    from pipeline.types import VisionOutput

    cat = bigmag_catheter()
    model = Prbm.from_catheter(cat, 5, placement="start")  # [fitting] n_links = 5
    T = T_WORLD_BASE_DEFAULT
    g = np.asarray(gravity)
    n = 60
    t = np.arange(n) / 10.0
    B = 0.012 * np.column_stack([np.full(n, 0.3), np.cos(0.6 * t), np.sin(0.6 * t)])
    theta, tips, _ = model.solve_sequence(B, g, T)
    rec = SimpleNamespace(
        name="model", catheter=cat, T_world_base=T, gravity_world=g, frame_rate_hz=10.0
    )
    bad_field = {25: np.nan, 40: np.inf}
    bad_force = 33
    vision = []
    for k in range(n):
        field = B[k].copy()
        if k in bad_field:
            field[0] = bad_field[k]
        force = np.array([np.nan, 0.0, 0.0]) if k == bad_force else np.zeros(3)
        fit = SimpleNamespace(theta=theta[k], centerline_world=None, tip_world=tips[k])
        vision.append(VisionOutput(100 + 2 * k, int(k * 1e8), "ok", "", field, force, fit=fit))
    seq = estimate_sequence(rec, vision, Config())
    assert seq.identification is not None, seq.notes
    assert not any("skipped" in note for note in seq.notes), seq.notes
    lost = {100 + 2 * k for k in (*bad_field, bad_force)}

    def check(seq, estimators):
        for r in seq.results:
            if r.index in lost:
                assert set(r.tips_world) == {"vision"}, r.index
            else:  # the identified delay of the model's own angles is 0 frames: none waits
                assert set(r.tips_world) == {"vision", *estimators}, (r.index, set(r.tips_world))

    check(seq, Config().prbm.estimators)
    seq.identification.save(tmp_path / "compliance.yaml")
    cfg = Config()
    cfg.prbm.compliance_file = str(tmp_path / "compliance.yaml")
    from_file = estimate_sequence(rec, vision, cfg)
    assert from_file.notes == [], from_file.notes
    check(from_file, [e for e in cfg.prbm.estimators if e != "prbm_cubic"])  # a linear file
    # identified from the model's own angles: the identified PRBM gives the model's tips
    err = [np.linalg.norm(r.tips_world["prbm_identified"] - tips[k]) for k, r in
           enumerate(seq.results) if r.index not in lost]  # fmt: skip
    assert max(err) < 1e-4, max(err)


def test_suspect_frames_take_no_part_in_identification(helix):
    """A suspect frame (quality.py: its shape contradicts what we know) is left out of the
    identification, as the EKF rejects it: its wrong angles change nothing, and the result is
    that of the same frames without it."""
    from dataclasses import replace

    from pipeline.config import Config
    from pipeline.estimators import identify_from_vision, smoothed_fits
    from pipeline.recording import open_recording
    from pipeline.run import vision_frames

    cfg = Config()
    rec = open_recording(helix)
    vision = vision_frames(helix, range(len(rec)), cfg)
    fits = smoothed_fits(vision, cfg, rec.T_world_base)
    bad = [7, 19, 31]
    wrong = list(fits)
    for i in bad:  # another frame's shape: the angles of a fitter's failure
        wrong[i] = fits[(i + 11) % len(fits)]
    flagged = [replace(v, quality="suspect") if i in bad else v for i, v in enumerate(vision)]
    dropped = [None if i in bad else f for i, f in enumerate(fits)]
    kw = dict(cubic=False, bootstrap=0)
    got = identify_from_vision(rec, flagged, wrong, cfg, **kw)
    ref = identify_from_vision(rec, vision, dropped, cfg, **kw)
    np.testing.assert_array_equal(got.linear_Nm_per_rad, ref.linear_Nm_per_rad)
    unflagged = identify_from_vision(rec, vision, wrong, cfg, **kw)
    assert not np.array_equal(unflagged.linear_Nm_per_rad, ref.linear_Nm_per_rad)


def test_axes_left_on_the_box_are_said():
    """The output-error fit's axes that ended on the stiffness box are named (a stiffness the
    data did not identify); none, no line."""
    from pipeline.estimators import box_edge_note

    pinned = SimpleNamespace(meta={"output_error_at_box_edge": ["joint 5 axis y"]})
    assert "joint 5 axis y not identified" in box_edge_note(pinned)
    assert box_edge_note(SimpleNamespace(meta={"output_error_at_box_edge": []})) is None
    assert box_edge_note(SimpleNamespace(meta={})) is None
