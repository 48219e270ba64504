"""The run loop end to end on a small simulated recording: run folder, accuracy, bad frames."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal

import numpy as np
import pytest

from pipeline.config import Config, tomllib
from pipeline.logger.mcap import McapLogger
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


# --- issue 16: nothing lost (interruptions, one run per folder, checks before the first write)


def _topic_counts(mcap):
    from pipeline.logger.reader import read_summary

    s = read_summary(mcap)
    return {ch.topic: s.statistics.channel_message_counts.get(c, 0) for c, ch in s.channels.items()}


@pytest.fixture(scope="module")
def complete_run(recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("complete") / "run"
    summary = run_recording(recording, out, _config(), progress=False)
    return out, summary


def test_a_complete_run_has_its_marker_and_a_log_topic(recording, complete_run):
    from pipeline.logger.reader import iter_decoded
    from pipeline.runfolder import run_is_complete

    out, summary = complete_run
    assert (summary["status"], summary["frames_done"]) == ("complete", summary["frames"])
    assert run_is_complete(out, recording, _config())
    assert json.loads((out / "complete.json").read_text())["files"]["run.mcap"] == (out / "run.mcap").stat().st_size  # fmt: skip
    counts = _topic_counts(out / "run.mcap")
    n = summary["frames"]
    # a clean run has /log all the same (the layout's log panel has its topic)
    logs = [m.message for topic, _t, m in iter_decoded(out / "run.mcap", ["/log"])]
    assert logs[0].startswith("run started: helix, 5 frames")
    # the vision outcome as each frame finished, the estimators' in pass 2
    assert counts["/result"] == counts["/result/estimators"] == n
    assert counts["/tip"] == 2 * n


class _Abort(McapLogger):
    """The real logger; ``fail_at`` decides where the run is cut: an exception in the n-th
    frame's vision, or a real SIGINT in pass 2."""

    fail_at: tuple[str, int] = ("points", 3)

    def points(self, topic, t_ns, points_world):
        super().points(topic, t_ns, points_world)
        if topic == "/filter/points" and self.fail_at[0] == "points":
            self.n = getattr(self, "n", 0) + 1
            if self.n == self.fail_at[1]:
                raise RuntimeError("disk on fire")

    def estimates(self, t_ns, result):
        super().estimates(t_ns, result)
        if self.fail_at[0] == "estimates":
            # a real signal: the run's own handler turns it into KeyboardInterrupt
            os.kill(os.getpid(), signal.SIGINT)


def _vision_rows(run_dir, frames=None):
    rows = [r for r in _rows(run_dir) if r["estimator"] == "vision"]
    return rows if frames is None else rows[:frames]


@pytest.mark.parametrize("where", ["vision", "estimators"])
def test_an_interrupted_run_keeps_every_finished_frame(recording, complete_run, tmp_path, where):
    from pipeline.logger.reader import iter_decoded, read_metadata
    from pipeline.replay import replay

    class Cut(_Abort):
        fail_at = ("points", 3) if where == "vision" else ("estimates", 0)

    out = tmp_path / "run"
    expected = RuntimeError if where == "vision" else KeyboardInterrupt
    with pytest.raises(expected):  # two threads: frames 4 and 5 are in flight when 3 fails
        run_recording(recording, out, _config(), progress=False, threads=2,
                      logger_factory=lambda o, c: Cut(o / "run.mcap", c.logging))  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    done = 2 if where == "vision" else 5
    assert (summary["status"], summary["frames_done"], summary["frames"]) == ("partial", done, 5)
    reason = "aborted: RuntimeError: disk on fire" if where == "vision" else "interrupted by SIGINT"
    assert summary["reason"] == reason
    assert not (out / "complete.json").exists() and not (out / "run.mcap.part").exists()
    # the vision rows of the finished frames, the complete run's numbers
    assert _rows(out) == _vision_rows(complete_run[0], done)
    counts = _topic_counts(out / "run.mcap")  # closed, with its summary
    assert counts["/result"] == done
    assert read_metadata(out / "run.mcap")["cathtrack.partial"]["frames_done"] == str(done)
    last = [m.message for _topic, _t, m in iter_decoded(out / "run.mcap", ["/log"])][-1]
    assert last == f"run {reason} after {done} of 5 frames: a partial run"
    info = replay(out / "run.mcap", tmp_path / "replayed")
    assert info["partial"] and info["frames"] == done
    assert (tmp_path / "replayed" / "results.csv").read_text() == (out / "results.csv").read_text()


def test_a_whole_recording_error_leaves_no_folder(recording, tmp_path):
    import cv2

    bad = tmp_path / "bad"
    shutil.copytree(recording, bad)
    bg = bad / "images" / "background_top.png"
    img = cv2.imread(str(bg), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(bg), img[: img.shape[0] // 2])
    with pytest.raises(ValueError, match="background"):
        run_recording(bad, tmp_path / "new" / "run", _config(), progress=False)
    assert not (tmp_path / "new").exists()
    kept = tmp_path / "kept"
    kept.mkdir()
    with pytest.raises(ValueError, match="background"):
        run_recording(bad, kept, _config(), progress=False)
    assert list(kept.iterdir()) == []  # untouched: not even a lock file


def test_an_existing_run_folder_is_refused_unless_overwrite(recording, complete_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(complete_run[0], out)
    (out / "compliance.yaml").write_text("an: earlier identification\n")
    with pytest.raises(ValueError, match=rf"{out} holds a complete run; pass --overwrite"):
        run_recording(recording, out, _config(), progress=False)
    assert (out / "compliance.yaml").is_file()
    run_recording(recording, out, _config(), progress=False, overwrite=True)
    assert not (out / "compliance.yaml").exists()  # not mixed into the new run
    assert _rows(out) == _rows(complete_run[0])


def _mcap_messages(path):
    """run.mcap's messages as (topic, log time, content), stage timings left out (wall
    clock); point clouds and images by their bytes."""
    from pipeline.logger.reader import iter_decoded

    out = []
    for topic, t, m in iter_decoded(path):
        if topic == "/timing":
            continue
        if isinstance(m, dict):
            m = {k: v for k, v in m.items() if k != "timings_s"}
        elif hasattr(m, "SerializeToString"):
            m = m.SerializeToString(deterministic=True)
        out.append((topic, t, m))
    return out


def test_the_run_gives_the_same_files_with_any_thread_count(recording, tmp_path):
    """Frames on two and three threads, each with its own chain: results.csv byte for byte,
    summary.json but for the timings, run.mcap's messages in the same order (a frame's
    logging is replayed in frame order), config.toml (the thread count is not config)."""
    from pipeline.run import vision_threads

    one = tmp_path / "one"
    run_recording(recording, one, _config(), progress=False, threads=1)
    for n in (2, 3):
        out = tmp_path / f"t{n}"
        summary = run_recording(recording, out, _config(), progress=False, threads=n)
        assert (out / "results.csv").read_bytes() == (one / "results.csv").read_bytes()
        assert (out / "config.toml").read_bytes() == (one / "config.toml").read_bytes()
        s1 = json.loads((one / "summary.json").read_text())
        assert {k: v for k, v in summary.items() if k != "timings"} == {
            k: v for k, v in s1.items() if k != "timings"
        }
        assert set(summary["timings"]) == set(s1["timings"])
        assert _mcap_messages(out / "run.mcap") == _mcap_messages(one / "run.mcap")
    assert vision_threads(_config(), 3) == 3
    warm = _config()
    warm.tracking.warm_start = True  # each frame starts from the one before: one thread
    assert vision_threads(warm, 3) == 1
    with pytest.raises(ValueError, match="threads must be >= 0"):
        vision_threads(_config(), -1)
