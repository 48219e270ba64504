"""The run loop end to end on a small simulated recording: run folder, accuracy, bad frames."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest

from pipeline.config import Config, tomllib
from pipeline.run import run_recording
from pipeline.simulate.scenarios import simulate


def _config() -> Config:
    cfg = Config()
    # Few frames: the identified estimators need more than this recording has.
    cfg.prbm.estimators = ["prbm_initial", "prbm_physics"]
    cfg.logging.image_every = 2
    return cfg


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "helix"
    simulate("helix", out, frames=60, every=12, seed=3, workers=1, progress=False)
    return out


def _rows(run_dir):
    with open(run_dir / "results.csv") as f:
        return list(csv.DictReader(f))


def test_run_folder_holds_results_summary_config_and_mcap(recording, tmp_path):
    cfg = _config()
    summary = run_recording(recording, tmp_path / "run", cfg, progress=False)
    run = tmp_path / "run"
    for name in ("run.mcap", "results.csv", "summary.json", "config.toml"):
        assert (run / name).is_file(), name
    assert Config.model_validate(tomllib.loads((run / "config.toml").read_text())) == cfg
    assert json.loads((run / "summary.json").read_text()) == json.loads(json.dumps(summary))
    rows = _rows(run)
    n = summary["frames"]
    assert n == 5
    assert {r["estimator"] for r in rows} == {"vision", "prbm_initial", "prbm_physics"}
    assert len(rows) == 3 * n
    assert summary["processed"] == n and summary["dropped"] == []
    # the silhouette refinements, which replay reads back (it has no images to redo them)
    from pipeline.logger.reader import read_summary

    s = read_summary(run / "run.mcap")
    counts = {
        ch.topic: s.statistics.channel_message_counts.get(cid, 0) for cid, ch in s.channels.items()
    }
    assert counts.get("/fit/tip_refined") == n
    assert counts.get("/fit/centerline_refined") == n
    refined = summary["refined"]
    assert refined["frames_ok"] == refined["tip"] == refined["centerline"] == n
    # segmented masks of a synthetic helix: the midlines fit to ~0.03 px, crack points to the
    # magnet's outline to ~0.3 px (the refusal bounds are 1 px and 0.6 px)
    assert 0 < refined["centerline_rms_px_median"] < 0.2
    assert 0 < refined["tip_rms_px_median"] < 0.45


def test_vision_tip_matches_truth(recording, tmp_path):
    summary = run_recording(recording, tmp_path / "run", _config(), progress=False)
    e = summary["tip_error"]["vision"]
    # Issue 5 target: vision tip RMS <= 0.3 mm on the helix.
    assert e["n"] == 5
    assert e["rms_mm"] <= 0.3, e
    # Errors in results.csv are the same numbers: Euclidean norm of the per-axis errors.
    for r in _rows(tmp_path / "run"):
        if r["estimator"] == "vision":
            d = np.array([float(r[k]) for k in ("err_x_mm", "err_y_mm", "err_z_mm")])
            assert float(r["err_mm"]) == pytest.approx(np.linalg.norm(d), rel=1e-12)


def test_corrupt_image_drops_that_frame_and_the_run_goes_on(recording, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(recording, bad)
    with open(bad / "frames.csv") as f:
        numbers = [int(r["frame"]) for r in csv.DictReader(f)]
    victim = numbers[2]
    (bad / "images" / f"{victim:06d}_top.png").write_bytes(b"not a png")
    summary = run_recording(bad, tmp_path / "run", _config(), progress=False)
    assert [d["frame"] for d in summary["dropped"]] == [victim]
    reason = summary["dropped"][0]["reason"]
    assert "top" in reason and str(victim) in reason
    assert summary["processed"] == len(numbers) - 1
    rows = {r["estimator"]: r for r in _rows(tmp_path / "run") if r["frame"] == str(victim)}
    assert rows["vision"]["status"] == "dropped" and "top" in rows["vision"]["reason"]
    # The model-based estimators need only the field: they go on through a vision drop-out.
    assert rows["prbm_physics"]["status"] == "ok" and rows["prbm_initial"]["status"] == "ok"
    assert all(r["status"] == "ok" for r in _rows(tmp_path / "run") if r["frame"] != str(victim))


def _blank_field(src, dst, rows=None):
    """A copy of recording ``src`` with the field columns of ``rows`` (data row positions;
    None: all) left empty, as a lab's recording without a field has them."""
    shutil.copytree(src, dst)
    lines = (dst / "frames.csv").read_text().splitlines()
    header = lines[0].split(",")
    cols = [header.index(k) for k in ("B_x", "B_y", "B_z")]
    for k in range(1, len(lines)) if rows is None else [r + 1 for r in rows]:
        row = lines[k].split(",")
        for c in cols:
            row[c] = ""
        lines[k] = ",".join(row)
    (dst / "frames.csv").write_text("\n".join(lines) + "\n")
    return [int(lines[r + 1].split(",")[0]) for r in (rows or [])]


def _tips(run_dir, estimator):
    return {r["frame"]: r for r in _rows(run_dir) if r["estimator"] == estimator}


def test_recording_without_a_field_is_tracked_by_vision_alone(recording, tmp_path):
    """Issue 14: vision runs on every frame whatever the field holds; a recording without a
    field gives the vision tips it gives with one, and the model-based estimators are left
    out with one stated reason."""
    from pipeline.run import NO_FIELD_NOTE

    _blank_field(recording, tmp_path / "nofield")
    cfg = _config()
    with_field = run_recording(recording, tmp_path / "a", cfg, progress=False)
    without = run_recording(tmp_path / "nofield", tmp_path / "b", cfg, progress=False)
    assert without["estimators"] == ["vision"]
    assert without["processed"] == with_field["processed"] == without["frames"]
    assert without["notes"] == [NO_FIELD_NOTE]
    a, b = _tips(tmp_path / "a", "vision"), _tips(tmp_path / "b", "vision")
    assert a.keys() == b.keys()
    for frame, row in a.items():
        assert b[frame]["status"] == "ok"
        for k in ("tip_x_m", "tip_y_m", "tip_z_m"):
            assert b[frame][k] == row[k], frame  # bit for bit: the field plays no part
    assert NO_FIELD_NOTE in (tmp_path / "b" / "report.html").read_text()


def test_frame_without_a_field_keeps_vision_and_drops_only_the_model(recording, tmp_path):
    (victim,) = _blank_field(recording, tmp_path / "bad", rows=[3])
    summary = run_recording(tmp_path / "bad", tmp_path / "run", _config(), progress=False)
    assert summary["dropped"] == [] and summary["processed"] == summary["frames"]
    rows = {r["estimator"]: r for r in _rows(tmp_path / "run") if r["frame"] == str(victim)}
    assert rows["vision"]["status"] == "ok"
    assert rows["prbm_physics"]["status"] == "dropped"
    assert rows["prbm_initial"]["status"] == "dropped"
    others = [r for r in _rows(tmp_path / "run") if r["frame"] != str(victim)]
    assert others and all(r["status"] == "ok" for r in others)


def test_identified_estimators_and_compliance_file(tmp_path):
    """On enough consecutive frames the run identifies stiffness and delay from its own vision,
    writes compliance.yaml, and a second run reusing that file gives the same estimates."""
    rec = tmp_path / "helix"
    # 100 frames at 10 Hz: the field must sweep enough (and for longer than its ~2 s delay)
    # for every joint axis to be identifiable.
    simulate("helix", rec, frames=100, seed=5, workers=1, progress=False)
    cfg = Config()
    cfg.prbm.identify_min_frames = 20
    cfg.prbm.bootstrap = 0
    cfg.logging.mcap = False
    cfg.report = False
    s1 = run_recording(rec, tmp_path / "run1", cfg, progress=False)
    assert {"prbm_identified", "prbm_cubic", "luenberger", "ekf"} <= set(s1["estimators"]), s1[
        "notes"
    ]
    ident = s1["identification"]
    assert ident["frames_used"] > 0 and np.all(np.asarray(ident["linear_Nm_per_rad"]) > 0)
    assert (tmp_path / "run1" / "compliance.yaml").is_file()
    cfg2 = cfg.model_copy(deep=True)
    cfg2.prbm.compliance_file = str(tmp_path / "run1" / "compliance.yaml")
    cfg2.prbm.estimators = ["prbm_identified", "ekf"]
    run_recording(rec, tmp_path / "run2", cfg2, progress=False)
    a = {(r["frame"], r["estimator"]): r for r in _rows(tmp_path / "run1")}
    b = {(r["frame"], r["estimator"]): r for r in _rows(tmp_path / "run2")}
    ok = 0
    for key, row in b.items():
        assert row["status"] == a[key]["status"], key
        if row["status"] != "ok":  # before the field history spans the delay: no estimate
            continue
        ok += 1
        for k in ("tip_x_m", "tip_y_m", "tip_z_m"):
            assert float(row[k]) == pytest.approx(float(a[key][k]), abs=1e-12), key
    assert ok > len(b) // 2


def test_prefetched_frames_keep_order_errors_and_stop():
    """The run loop's reader thread: items in order; a reader error is raised where the item
    would have been (after the ones before it); leaving early stops the reader."""
    import threading

    from pipeline.run import _prefetched

    assert list(_prefetched(iter(range(50)), ahead=3)) == list(range(50))

    def failing():
        yield from range(5)
        raise OSError("frame 5: unreadable")

    got = []
    with pytest.raises(OSError, match="frame 5"):
        for x in _prefetched(failing()):
            got.append(x)
    assert got == list(range(5))

    pulled = []

    def endless():
        i = 0
        while True:
            pulled.append(i)
            yield i
            i += 1

    it = _prefetched(endless(), ahead=2)
    assert [next(it) for _ in range(3)] == [0, 1, 2]
    it.close()
    assert not any(t.name == "cathtrack-reader" and t.is_alive() for t in threading.enumerate())
    assert len(pulled) <= 3 + 2 + 1  # read ahead by at most the queue and one in hand


def test_the_chain_sits_on_the_silhouette_refined_centerline(recording):
    """The run's link fit is placed on the centerline refined from the silhouettes: on the
    helix frames its joints are within 0.03 mm of the true centerline (measured 0.007 mm), and
    at least three times closer than the carved cloud's own fit ([fitting] refine_centerline =
    false; measured 0.11 mm)."""
    from scipy.spatial import cKDTree

    from pipeline.run import vision_frames

    def joint_errors(cfg):
        out = vision_frames(recording, list(range(5)), cfg)
        errs = []
        for v in out:
            assert v.status == "ok", v.reason
            C = v.truth_centerline_world
            s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C, axis=0), axis=1))])
            u = np.linspace(0.0, s[-1], 20001)
            dense = np.column_stack([np.interp(u, s, C[:, a]) for a in range(3)])
            errs.append(cKDTree(dense).query(v.fit.joints_world)[0])
        return out, np.concatenate(errs)

    refined, e_ref = joint_errors(_config())
    assert all(v.centerline_refined_world is not None for v in refined)
    cfg = _config()
    cfg.fitting.refine_centerline = False
    carved, e_carved = joint_errors(cfg)
    assert all(v.centerline_refined_world is None for v in carved)
    print(
        f"joints vs truth: refined {1e3 * e_ref.mean():.4f} mm, carved {1e3 * e_carved.mean():.4f}"
    )
    assert e_ref.mean() < 0.03e-3
    assert e_ref.mean() < e_carved.mean() / 3


def test_a_learnt_background_is_never_used_silently(tmp_path):
    """Without background images the run learns one from the frames (the catheter's base
    never moves: it is repaired); what was learnt and repaired is in summary.json's notes,
    and the vision tips stay within 0.05 mm of the truth."""
    from pathlib import Path

    sample = Path(__file__).resolve().parents[1] / "recordings" / "sample"
    rec = tmp_path / "nobg"
    shutil.copytree(sample, rec)
    for p in (rec / "images").glob("background_*.png"):
        p.unlink()
    cfg = Config.load(sample / "demo.toml")
    cfg.logging.mcap = False
    cfg.report = False
    summary = run_recording(rec, tmp_path / "run", cfg, progress=False)
    notes = [n for n in summary["notes"] if n.startswith("background of camera")]
    assert {n.split("'")[1] for n in notes} == {"top", "side"}, summary["notes"]
    assert summary["processed"] == summary["frames"]
    assert summary["tip_error"]["vision"]["max_mm"] < 0.05
