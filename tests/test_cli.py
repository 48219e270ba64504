"""Bad input through the real CLI: a clear error or a dropped frame, never a traceback or a
half-written run folder (the CEO's robustness standard).

Whole-recording problems (no such path, not a recording, unknown format version, a rig that
does not match the recording, a bad config) end with exit code 2, one ``error: ...`` line on
stderr naming the file/camera/key, and no run folder. Per-frame problems (a missing or corrupt
image, an empty silhouette, a NaN field, a timestamp that does not increase) drop that frame
with its reason in summary.json, results.csv and the MCAP log; the other frames are tracked and
run.mcap is closed and readable.

Recordings are tiny: one 5-frame constant-curvature simulation, copied and damaged per test.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.logger.reader import iter_decoded
from pipeline.simulate.scenarios import simulate

N_FRAMES = 5
CONFIG_TOML = """\
[prbm]
estimators = ["prbm_initial", "prbm_physics"]
[logging]
image_every = 2
"""


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "cc"
    simulate("constant-curvature", out, frames=N_FRAMES, workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def config_file(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("cfg") / "small.toml"
    p.write_text(CONFIG_TOML)
    return p


@pytest.fixture(scope="module")
def good_run(recording, config_file, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("good") / "run"
    res = _cli("run", str(recording), "--out", str(out), "-c", str(config_file), "-q")
    assert res.exit_code == 0, res.output
    return out


def _cli(*args: str):
    return CliRunner().invoke(app, list(args))


def _copy(recording: Path, tmp_path: Path, name: str = "bad") -> Path:
    dst = tmp_path / name
    shutil.copytree(recording, dst)
    return dst


def _frames_csv(rec: Path) -> list[list[str]]:
    with open(rec / "frames.csv", newline="") as f:
        return list(csv.reader(f))


def _write_frames_csv(rec: Path, rows: list[list[str]]) -> None:
    with open(rec / "frames.csv", "w", newline="") as f:
        csv.writer(f, lineterminator="\n").writerows(rows)


def _edit_yaml(rec: Path, edit) -> None:
    meta = yaml.safe_load((rec / "recording.yaml").read_text())
    edit(meta)
    (rec / "recording.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))


def _assert_clean_error(res, *needles: str) -> str:
    """Exit code 2, ``error: ...`` on stderr with every needle, no traceback anywhere."""
    assert res.exit_code == 2, (res.exit_code, res.output)
    # Only typer.Exit/SystemExit may end the command, no library exception.
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    err = res.stderr
    assert "Traceback" not in res.output and "Traceback" not in err
    for needle in needles:
        assert needle in err, (needle, err)
    return err


def _assert_no_run_folder(out: Path) -> None:
    for name in ("results.csv", "summary.json", "config.toml", "run.mcap", "run.mcap.part"):
        assert not (out / name).exists(), name
    assert not out.exists(), f"{out} was created for a run that never started"


def _run_bad(rec: Path, out: Path, *extra: str):
    return _cli("run", str(rec), "--out", str(out), "-q", *extra)


# ------------------------------------------------------------------ whole-recording errors


def test_run_on_a_path_that_does_not_exist(tmp_path):
    out = tmp_path / "run"
    res = _run_bad(tmp_path / "nowhere", out)
    _assert_clean_error(res, "error:", "recording not found", str(tmp_path / "nowhere"))
    _assert_no_run_folder(out)


def test_run_on_a_folder_that_is_not_a_recording(tmp_path):
    folder = tmp_path / "holiday_photos"
    folder.mkdir()
    (folder / "img.png").write_bytes(b"x")
    out = tmp_path / "run"
    _assert_clean_error(_run_bad(folder, out), "holiday_photos", "no registered recording format")
    _assert_no_run_folder(out)


def test_run_on_an_unknown_format_version(recording, tmp_path):
    rec = _copy(recording, tmp_path)
    _edit_yaml(rec, lambda m: m.update(format="cathtrack-recording/99"))
    out = tmp_path / "run"
    _assert_clean_error(
        _run_bad(rec, out), "recording.yaml", "unknown format version", "cathtrack-recording/99"
    )
    _assert_no_run_folder(out)


def test_run_when_the_rig_lacks_a_camera_the_recording_names(recording, tmp_path):
    rec = _copy(recording, tmp_path)
    _edit_yaml(rec, lambda m: m.update(cameras=["top", "side", "front"]))
    out = tmp_path / "run"
    _assert_clean_error(_run_bad(rec, out), "recording.yaml", "'front'", "rig")
    _assert_no_run_folder(out)


@pytest.mark.parametrize("with_background", [True, False])
def test_run_when_the_rig_image_size_does_not_match_the_images(
    recording, tmp_path, with_background
):
    """Found at open, not by dropping every frame one by one (without a background image the
    first frames' PNG headers are what is compared)."""
    rec = _copy(recording, tmp_path)
    if not with_background:
        for p in rec.glob("images/background_*.png"):
            p.unlink()

    def shrink_top(meta):
        meta["rig"]["cameras"]["top"]["image_size"] = [1920, 1200]

    _edit_yaml(rec, shrink_top)
    h, w = cv2.imread(str(rec / "images" / "000000_top.png"), cv2.IMREAD_UNCHANGED).shape[:2]
    out = tmp_path / "run"
    _assert_clean_error(_run_bad(rec, out), "camera 'top'", f"{w}x{h}", "1920x1200")
    _assert_no_run_folder(out)


def test_run_when_no_image_of_a_camera_is_there(recording, tmp_path):
    """Images named for another camera: an error at open, not every frame dropped."""
    rec = _copy(recording, tmp_path)
    for p in rec.glob("images/*_side.png"):
        p.rename(p.with_name(p.name.replace("_side", "_lateral")))
    out = tmp_path / "run"
    _assert_clean_error(_run_bad(rec, out), "no image of camera 'side'", "000000_side.png")
    _assert_no_run_folder(out)


@pytest.mark.parametrize("victim", ["recording.yaml", "frames.csv", "rig.yaml", "config.toml"])
def test_run_on_a_binary_file_where_text_belongs_names_the_file(recording, tmp_path, victim):
    rec = _copy(recording, tmp_path)
    if victim == "rig.yaml":  # the rig as a file beside the recording, not inline
        _edit_yaml(rec, lambda m: m.update(rig="rig.yaml"))
    binary = (rec / "images" / "000000_top.png").read_bytes()[:4096]
    (tmp_path / "config.toml" if victim == "config.toml" else rec / victim).write_bytes(binary)
    extra = ["-c", str(tmp_path / "config.toml")] if victim == "config.toml" else []
    out = tmp_path / "run"
    _assert_clean_error(_run_bad(rec, out, *extra), victim, "not UTF-8 text")
    _assert_no_run_folder(out)


def test_run_on_a_truncated_copy_whose_truth_no_longer_matches(recording, tmp_path):
    """Deleting frames from frames.csv but keeping truth.npz is a recording error, not five
    dropped frames."""
    rec = _copy(recording, tmp_path)
    _write_frames_csv(rec, _frames_csv(rec)[:-2])
    out = tmp_path / "run"
    _assert_clean_error(
        _run_bad(rec, out), "truth.npz", f"{N_FRAMES} rows, frames.csv {N_FRAMES - 2}"
    )
    _assert_no_run_folder(out)


def test_run_on_a_recording_without_frames(recording, tmp_path):
    rec = _copy(recording, tmp_path)
    (rec / "truth.npz").unlink()
    _write_frames_csv(rec, _frames_csv(rec)[:1])
    out = tmp_path / "run"
    _assert_clean_error(_run_bad(rec, out), "frames.csv", "no frames")
    _assert_no_run_folder(out)


def test_run_with_a_rig_file_that_is_not_there(recording, tmp_path):
    rec = _copy(recording, tmp_path)
    _edit_yaml(rec, lambda m: m.update(rig="calib/lab_rig.yaml"))
    out = tmp_path / "run"
    _assert_clean_error(_run_bad(rec, out), "rig file not found", "lab_rig.yaml")
    _assert_no_run_folder(out)


def test_run_with_a_malformed_rig_names_file_and_camera(recording, tmp_path):
    rec = _copy(recording, tmp_path)

    def bad_k(meta):
        meta["rig"]["cameras"]["side"]["K"] = [[1.0, 0.0], [0.0, 1.0]]

    _edit_yaml(rec, bad_k)
    out = tmp_path / "run"
    _assert_clean_error(_run_bad(rec, out), "recording.yaml", "camera 'side'", "K")
    _assert_no_run_folder(out)


@pytest.mark.parametrize(
    ("toml", "needles"),
    [
        ("[carving]\nvoxl_m = 0.001\n", ["[carving] voxl_m", "unknown key", "'voxel_m'"]),
        ("[carving]\nvoxel_m = -0.001\n", ["[carving] voxel_m", "greater than 0", "-0.001"]),
        ('[segmentation]\nthreshold_mode = "otsuu"\n', ["[segmentation] threshold_mode"]),
        ("[carvng]\nvoxel_m = 0.001\n", ["carvng", "unknown key", "'carving'"]),
        ("[carving\nvoxel_m = 0.001\n", ["not valid TOML"]),
    ],
)
def test_run_with_a_bad_config_is_one_short_line(recording, tmp_path, toml, needles):
    cfg = tmp_path / "my.toml"
    cfg.write_text(toml)
    out = tmp_path / "run"
    err = _assert_clean_error(_run_bad(recording, out, "-c", str(cfg)), "my.toml", *needles)
    # A short message, not pydantic's multi-line report with its documentation links.
    assert len(err.strip().splitlines()) == 1 and "errors.pydantic.dev" not in err, err
    _assert_no_run_folder(out)


def test_run_with_a_config_file_that_is_not_there(recording, tmp_path):
    out = tmp_path / "run"
    res = _run_bad(recording, out, "-c", str(tmp_path / "mine.toml"))
    _assert_clean_error(res, "config file not found", "mine.toml")
    _assert_no_run_folder(out)


def test_installed_command_prints_no_traceback_unless_debugging(tmp_path):
    """The console script (pyproject: pipeline.cli:app) goes through the same handler; with
    CATHTRACK_DEBUG=1 the traceback is there for developers."""
    exe = Path(sys.executable).with_name("cathtrack")
    if not exe.exists():
        pytest.skip("console script not installed")
    args = [str(exe), "run", str(tmp_path / "nowhere"), "--out", str(tmp_path / "run")]
    env = {k: v for k, v in os.environ.items() if k != "CATHTRACK_DEBUG"}
    p = subprocess.run(args, capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().startswith("error: recording not found"), p.stderr
    assert "Traceback" not in p.stderr + p.stdout
    p = subprocess.run(
        args, capture_output=True, text=True, env=env | {"CATHTRACK_DEBUG": "1"}, timeout=120
    )
    assert p.returncode != 0 and "FileNotFoundError" in p.stderr and "Traceback" in p.stderr


# ------------------------------------------------------------------ per-frame drops


def _frame_numbers(rec: Path) -> list[int]:
    return [int(r[0]) for r in _frames_csv(rec)[1:]]


def _break_missing_image(rec: Path, victim: int) -> str:
    (rec / "images" / f"{victim:06d}_top.png").unlink()
    return "top"


def _break_corrupt_png(rec: Path, victim: int) -> str:
    p = rec / "images" / f"{victim:06d}_side.png"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 3])  # a PNG cut short: header fine, data missing
    return "side"


def _break_empty_silhouette(rec: Path, victim: int) -> str:
    # The side camera sees only the background: nothing differs, the silhouette is empty.
    shutil.copyfile(
        rec / "images" / "background_side.png", rec / "images" / f"{victim:06d}_side.png"
    )
    return "side"


def _break_nan_field(rec: Path, victim: int) -> str | None:
    rows = _frames_csv(rec)
    row = next(r for r in rows[1:] if int(r[0]) == victim)
    row[3] = "nan"
    _write_frames_csv(rec, rows)
    return None


def _break_nan_gradient_force(rec: Path, victim: int) -> str | None:
    # F_x, F_y, F_z: the gradient force the PRBM adds (run loop); NaN on one frame only.
    rows = _frames_csv(rec)
    rows[0] += ["F_x", "F_y", "F_z"]
    for r in rows[1:]:
        r += ["0.0", "0.0", "nan" if int(r[0]) == victim else "0.0"]
    _write_frames_csv(rec, rows)
    return None


def _break_timestamp(rec: Path, victim: int) -> str | None:
    rows = _frames_csv(rec)
    i = next(k for k, r in enumerate(rows) if k and int(r[0]) == victim)
    rows[i][1] = rows[i - 1][1]  # same time as the frame before: does not increase
    _write_frames_csv(rec, rows)
    return None


@pytest.mark.parametrize("breaker", [_break_nan_field, _break_nan_gradient_force], ids=["nan-field", "nan-force"])  # fmt: skip
def test_a_frame_without_a_finite_field_keeps_vision_and_drops_only_the_model(
    recording, config_file, tmp_path, breaker
):
    """Issue 14: the field is optional. A NaN field (or gradient force) on one frame keeps
    its vision tip; only the model-based estimators have no estimate there."""
    rec = _copy(recording, tmp_path)
    victim = _frame_numbers(rec)[2]
    breaker(rec, victim)
    out = tmp_path / "run"
    res = _cli("run", str(rec), "--out", str(out), "-c", str(config_file), "-q")
    assert res.exit_code == 0, (res.output, res.exception)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["dropped"] == [] and summary["processed"] == N_FRAMES
    with open(out / "results.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["frame"]) == victim]
    by = {r["estimator"]: r for r in rows}
    assert by["vision"]["status"] == "ok" and by["vision"]["tip_x_m"] != ""
    model = [r for name, r in by.items() if name != "vision"]
    assert model and all(r["status"] == "dropped" for r in model)


@pytest.mark.parametrize(
    ("breaker", "reason_words"),
    [
        (_break_missing_image, ["missing"]),
        (_break_corrupt_png, ["unreadable"]),
        (_break_empty_silhouette, ["empty silhouette"]),
        (_break_timestamp, ["timestamp", "does not increase"]),
    ],
    ids=["missing-image", "corrupt-png", "empty-silhouette", "timestamp"],
)
def test_a_bad_frame_is_dropped_with_its_reason_and_the_run_goes_on(
    recording, config_file, tmp_path, breaker, reason_words
):
    rec = _copy(recording, tmp_path)
    numbers = _frame_numbers(rec)
    victim = numbers[2]
    camera = breaker(rec, victim)
    out = tmp_path / "run"
    res = _cli("run", str(rec), "--out", str(out), "-c", str(config_file), "-q")
    assert res.exit_code == 0, (res.output, res.exception)
    assert f"dropped frame {victim}" in res.stdout

    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == N_FRAMES and summary["processed"] == N_FRAMES - 1
    assert [d["frame"] for d in summary["dropped"]] == [victim]
    reason = summary["dropped"][0]["reason"]
    assert f"frame {victim}" in reason, reason
    if camera is not None:
        assert f"'{camera}'" in reason, reason
    for word in reason_words:
        assert word in reason, reason
    # The other frames were tracked: vision tips within a few mm of the truth.
    assert summary["tip_error"]["vision"]["n"] == N_FRAMES - 1
    assert summary["tip_error"]["vision"]["max_mm"] < 5.0

    with open(out / "results.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["estimator"] == "vision"]
    assert [int(r["frame"]) for r in rows] == numbers
    for r in rows:
        if int(r["frame"]) == victim:
            assert r["status"] == "dropped" and r["reason"] == reason and r["tip_x_m"] == ""
        else:
            assert r["status"] == "ok" and np.isfinite(float(r["err_mm"]))

    _assert_mcap_closed_and_readable(out / "run.mcap")
    logs = [m.message for _, _, m in iter_decoded(out / "run.mcap", topics=["/log"])]
    assert any(f"frame {victim} dropped" in m and reason in m for m in logs), logs


class _Damaged:
    """A recording whose frames pass through ``edit(frame)`` (to write bad MCAP recordings)."""

    def __init__(self, rec, edit):
        self._rec, self._edit = rec, edit

    def __getattr__(self, name):
        return getattr(self._rec, name)

    def __iter__(self):
        return (self._edit(f) for f in self._rec)


def test_an_mcap_recording_drops_its_bad_frames_too(recording, config_file, tmp_path):
    """The MCAP recording reader: a wrong-size image drops its frame with a reason naming
    frame and camera; a NaN gradient force keeps the frame for vision (only the model-based
    estimators skip it); the run goes on."""
    from dataclasses import replace

    from pipeline.recording import open_recording
    from pipeline.recording.mcap_input import write_recording_mcap

    numbers = _frame_numbers(recording)
    nan_force, small = numbers[1], numbers[3]

    def edit(f):
        force = {"F_x": 0.0, "F_y": 0.0, "F_z": float("nan") if f.index == nan_force else 0.0}
        images = dict(f.images)
        if f.index == small:
            images["side"] = np.ascontiguousarray(images["side"][:600, :900])
        return replace(f, extra={**f.extra, **force}, images=images)

    src = _Damaged(open_recording(recording), edit)
    rec = write_recording_mcap(src, tmp_path / "rec.mcap")
    out = tmp_path / "run"
    res = _cli("run", str(rec), "--out", str(out), "-c", str(config_file), "-q")
    assert res.exit_code == 0, (res.output, res.exception)
    summary = json.loads((out / "summary.json").read_text())
    dropped = {d["frame"]: d["reason"] for d in summary["dropped"]}
    assert sorted(dropped) == [small], dropped
    assert f"frame {small}" in dropped[small] and "'side'" in dropped[small]
    assert "900x600" in dropped[small]
    assert summary["processed"] == N_FRAMES - 1
    with open(out / "results.csv", newline="") as f:
        at = {
            r["estimator"]: r["status"] for r in csv.DictReader(f) if int(r["frame"]) == nan_force
        }
    assert at.pop("vision") == "ok" and set(at.values()) == {"dropped"}
    _assert_mcap_closed_and_readable(out / "run.mcap")


def _assert_mcap_closed_and_readable(path: Path) -> None:
    assert path.is_file() and not path.with_name(path.name + ".part").exists()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None, "no summary: the MCAP was not closed"
    assert summary.statistics.message_count > 0
    topics = {c.topic for c in summary.channels.values()}
    assert {"/field", "/filter/points", "/tip"} <= topics, topics


def test_a_clean_recording_drops_nothing(good_run):
    summary = json.loads((good_run / "summary.json").read_text())
    assert summary["processed"] == N_FRAMES and summary["dropped"] == []
    _assert_mcap_closed_and_readable(good_run / "run.mcap")


def test_atomically_written_files_get_the_usual_mode(recording, good_run):
    """Temporary files are 0600 and temporary folders 0700; renamed into place they would hide
    run folders and recordings from a lab's other users. They get what open()/mkdir() give."""
    umask = os.umask(0o022)
    os.umask(umask)
    for p in ("results.csv", "summary.json", "config.toml", "run.mcap"):
        assert (good_run / p).stat().st_mode & 0o777 == 0o666 & ~umask, p
    for p in ("frames.csv", "recording.yaml", "truth.npz"):
        assert (recording / p).stat().st_mode & 0o777 == 0o666 & ~umask, p
    assert recording.stat().st_mode & 0o777 == 0o777 & ~umask


def test_a_bad_background_leaves_no_run_folder(recording, tmp_path):
    """Issue 16: a background image of the wrong size is a whole-recording error, found before
    the first write: a clean error and no run folder (nor a pre-existing one touched)."""
    rec = _copy(recording, tmp_path)
    bg = rec / "images" / "background_side.png"
    cv2.imwrite(str(bg), cv2.imread(str(bg), cv2.IMREAD_UNCHANGED)[:600, :900].copy())
    out = tmp_path / "run"
    _assert_clean_error(_run_bad(rec, out), "background", "camera 'side'", "900x600")
    _assert_no_run_folder(out)
    out.mkdir()
    _assert_clean_error(_run_bad(rec, out), "background")
    assert list(out.iterdir()) == []


def test_an_inverted_carving_box_leaves_no_run_folder(recording, tmp_path):
    cfg = tmp_path / "box.toml"
    cfg.write_text("[carving]\nlo_m = [0.05, 0.05, 0.05]\nhi_m = [-0.05, -0.05, -0.05]\n")
    out = tmp_path / "run"
    _assert_clean_error(_run_bad(recording, out, "-c", str(cfg)), "lo_m", "inverted")
    _assert_no_run_folder(out)


def test_an_out_folder_that_cannot_be_written_is_named(recording):
    if not Path("/sys").is_dir():
        pytest.skip("no /sys: no folder even root cannot create")
    out = "/sys/cathtrack-run"  # EPERM for every user, root included
    _assert_clean_error(
        _run_bad(recording, Path(out)), f"error: cannot write the run folder {out}: "
    )


def test_an_existing_run_folder_is_refused_unless_overwrite(recording, config_file, good_run, tmp_path):  # fmt: skip
    out = tmp_path / "run"
    shutil.copytree(good_run, out)
    (out / "compliance.yaml").write_text("earlier: identification\n")
    _assert_clean_error(
        _run_bad(recording, out, "-c", str(config_file)),
        f"{out} holds a complete run",
        "--overwrite",
    )
    res = _run_bad(recording, out, "-c", str(config_file), "--overwrite")
    assert res.exit_code == 0, res.output
    assert not (out / "compliance.yaml").exists()  # issue 16: it was mixed into the new run
    assert (out / "results.csv").read_text() == (good_run / "results.csv").read_text()
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.pdf").write_bytes(b"%PDF")
    _assert_clean_error(_run_bad(recording, foreign), "is not empty and not a run folder")


def _start_run(recording, out, config_file):
    root = Path(__file__).resolve().parents[1]
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", "run", str(recording), "--out", str(out),
         "-c", str(config_file), "-q"],
        cwd=root, env=dict(os.environ, PYTHONPATH=str(root)),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def _wait_for(path: Path, size: int, proc) -> None:
    import time

    while not (path.exists() and path.stat().st_size >= size):
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.01)


def test_two_ctrl_c_50_ms_apart_leave_a_partial_run_and_no_traceback(recording, config_file, tmp_path):  # fmt: skip
    import signal
    import time

    out = tmp_path / "run"
    p = _start_run(recording, out, config_file)
    _wait_for(out / "run.mcap.part", 40_000, p)  # a frame or two into the vision pass
    p.send_signal(signal.SIGINT)
    time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    _stdout, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "Traceback" not in err and "terminate called" not in err, err
    assert "interrupted (SIGINT): partial run" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "partial" and summary["frames"] == N_FRAMES, summary
    assert summary["reason"] == "interrupted by SIGINT"
    assert not (out / "run.mcap.part").exists() and not (out / "complete.json").exists()
    with open(out / "run.mcap", "rb") as f:
        r = make_reader(f)
        assert r.get_summary() is not None
        results = [m for _s, c, m in r.iter_messages() if c.topic == "/result"]
    assert len(results) == summary["frames_done"]
    rows = (out / "results.csv").read_text().splitlines()[1:]
    assert len({row.split(",")[0] for row in rows}) == summary["frames_done"]


def test_two_runs_into_one_folder_at_once_one_runs_the_other_is_refused(recording, config_file, tmp_path):  # fmt: skip
    import signal

    from pipeline.config import Config
    from pipeline.logger.reader import iter_decoded as decoded
    from pipeline.runfolder import run_is_complete

    out = tmp_path / "run"
    first = _start_run(recording, out, config_file)
    _wait_for(out / "run.mcap.part", 1, first)  # the first holds the folder's lock
    # stopped while the second starts: a 5-frame run can end before the second is up
    first.send_signal(signal.SIGSTOP)
    try:
        second = _start_run(recording, out, config_file)
        _o, err2 = second.communicate(timeout=300)
    finally:
        first.send_signal(signal.SIGCONT)
    _o, err1 = first.communicate(timeout=300)
    assert second.returncode == 2, err2
    assert f"in use by another cathtrack run (pid {first.pid} on" in " ".join(err2.split())
    assert first.returncode == 0, err1
    # the first run's MCAP is whole: every message decodes
    n = sum(1 for _ in decoded(out / "run.mcap"))
    assert n > 0
    cfg = Config.load(config_file)
    assert run_is_complete(out, recording, cfg)


# ------------------------------------------------------------------ other commands


@pytest.mark.parametrize(
    "args",
    [
        ["identify", "{missing}", "--out", "{tmp}/c.yaml"],
        ["replay", "{missing}", "--out", "{tmp}/replay"],
        ["serve", "{missing}", "--wait", "0", "--port", "0"],
        ["validate", "prbm", "--out", "{tmp}/vp", "--recording", "{missing}", "-q"],
        ["validate", "vision", "--out", "{tmp}/vv", "--config", "{missing}", "-q"],
        ["batch", "{missing}", "--out", "{tmp}/batch"],
        ["calibrate", "board", "{tmp}/board", "--from", "{missing}"],
        "calibrate intrinsics {missing} --board {missing} --camera top --out {tmp}/t.yaml".split(),
        "calibrate rig -i top={missing} --board {missing} --views top={missing} --out {tmp}/r.yaml".split(),
        ["calibrate", "report", "{missing}"],
        ["calibrate", "check", "{missing}", "top={missing}", "--board", "{missing}"],
    ],
    ids=lambda a: " ".join(w for w in a[:2] if not w.startswith("{")),
)
def test_missing_input_is_a_clean_error(tmp_path, args):
    missing = tmp_path / "not_there"
    res = _cli(*(a.format(missing=missing, tmp=tmp_path) for a in args))
    assert res.exit_code == 2, (res.exit_code, res.output, res.exception)
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    assert "Traceback" not in res.output
    # Either our "error: ..." line or click's usage error; both name the path.
    assert "not_there" in res.stderr.replace("\n", "").replace("│", "").replace(" ", ""), res.stderr
    assert not (tmp_path / "vp" / "results.json").exists()


def test_run_given_a_run_mcap_says_it_is_a_run_not_a_recording(good_run, tmp_path):
    out = tmp_path / "run"
    res = _run_bad(good_run / "run.mcap", out)
    _assert_clean_error(res, "run.mcap", "a run's output", "cathtrack replay")
    _assert_no_run_folder(out)


def test_run_given_a_damaged_mcap_says_so(good_run, tmp_path):
    cut = tmp_path / "recording.mcap"
    data = (good_run / "run.mcap").read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "run"
    _assert_clean_error(_run_bad(cut, out), "recording.mcap", "not a readable MCAP file")
    _assert_no_run_folder(out)


def test_replay_of_a_file_that_is_not_an_mcap(recording, tmp_path):
    res = _cli("replay", str(recording / "frames.csv"), "--out", str(tmp_path / "r"))
    _assert_clean_error(res, "frames.csv", "not an MCAP file")
    assert not (tmp_path / "r" / "results.csv").exists()


@pytest.mark.parametrize("command", ["replay", "serve"])
def test_a_truncated_run_mcap_is_a_clean_error(good_run, tmp_path, command):
    """A run killed mid-write (the bytes of a run.mcap cut short): replay and serve say so."""
    cut = tmp_path / "cut.mcap"
    data = (good_run / "run.mcap").read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    extra = (
        ["--out", str(tmp_path / "r")] if command == "replay" else ["--wait", "0", "--port", "0"]
    )
    res = _cli(command, str(cut), *extra)
    _assert_clean_error(res, "cut.mcap", "not a readable MCAP file", "cathtrack recover")
    assert not (tmp_path / "r" / "results.csv").exists()


def test_replay_of_a_good_run_still_works(good_run, tmp_path):
    res = _cli("replay", str(good_run / "run.mcap"), "--out", str(tmp_path / "r"))
    assert res.exit_code == 0, (res.output, res.exception)
    assert (tmp_path / "r" / "results.csv").is_file()


# ------------------------------------------------------------------ one error convention

# Bad input to every command: exit code 2 and one line "error: ..." on stderr (the same
# handler for library errors and for click's own parameter checks), nothing on stdout.
# {missing}: a path that does not exist; {taken}: a folder that already holds a file.
BAD_INPUT = [
    ["nonsense"],
    ["config", "{missing}"],
    ["version", "extra"],
    ["run", "{missing}", "--out", "{tmp}/run"],
    ["identify", "{missing}", "--out", "{tmp}/c.yaml"],
    ["identify", "{missing}", "--out", "{tmp}/c.yaml", "--source", "sideways"],
    ["identify", "{missing}", "--out", "{tmp}/c.yaml", "--delay", "soon"],
    ["identify", "{missing}", "--out", "{tmp}/c.yaml", "--links", "0"],
    ["report", "{missing}"],
    ["batch", "{missing}", "--out", "{tmp}/batch"],
    ["replay", "{missing}", "--out", "{tmp}/replay"],
    ["recover", "{missing}"],
    ["recover", "{taken}/mine.txt", "--out", "{tmp}/r.mcap"],
    ["serve", "{missing}", "--wait", "0", "--port", "0"],
    ["simulate", "spiral", "--out", "{tmp}/sim"],
    ["simulate", "constant-curvature", "--out", "{taken}", "-q"],
    ["simulate", "constant-curvature", "--out", "{tmp}/sim", "--frames", "0"],
    ["import", "--out", "{tmp}/imp", "--rig", "{missing}", "--catheter", "{missing}"],
    ["live", "--out", "{tmp}/live", "--loop", "0"],
    ["validate", "prbm", "--out", "{tmp}/vp", "--recording", "{missing}", "-q"],
    ["validate", "vision", "--out", "{tmp}/vv", "--config", "{missing}", "-q"],
    ["validate", "imaging", "--out", "{tmp}/vi", "--frames", "0"],
    ["calibrate", "board", "{tmp}/board", "--from", "{missing}"],
    ["calibrate", "board", "{tmp}/board", "--squares", "22by15"],
    ["calibrate", "intrinsics", "{missing}", "--board", "{missing}", "--camera", "top",
     "--out", "{tmp}/t.yaml"],
    ["calibrate", "rig", "-i", "top={missing}", "--board", "{missing}", "--out", "{tmp}/r.yaml"],
    ["calibrate", "rig", "-i", "top={missing}", "--board", "{missing}", "--views",
     "top={missing}", "--out", "{tmp}/r.yaml"],
    ["calibrate", "report", "{missing}"],
    ["calibrate", "check", "{missing}", "top={missing}", "--board", "{missing}"],
]  # fmt: skip


def _command_paths(group, prefix=()):
    """Every leaf command of the CLI as its words, e.g. ("calibrate", "rig")."""
    for name, cmd in group.commands.items():
        if hasattr(cmd, "commands"):  # a group (typer carries its own click)
            yield from _command_paths(cmd, (*prefix, name))
        else:
            yield (*prefix, name)


def test_every_command_has_a_bad_input_case():
    import typer

    commands = set(_command_paths(typer.main.get_command(app)))
    covered = {tuple(a[:2]) if a[0] in ("calibrate", "validate") else (a[0],) for a in BAD_INPUT}
    assert commands - covered == set(), "add their bad input to BAD_INPUT"


@pytest.mark.parametrize("args", BAD_INPUT, ids=lambda a: " ".join(a[:3]))
def test_bad_input_is_exit_code_2_and_one_line(tmp_path, args):
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "mine.txt").write_text("keep me\n")
    words = [a.format(missing=tmp_path / "not_there", tmp=tmp_path, taken=tmp_path / "taken")
             for a in args]  # fmt: skip
    res = _cli(*words)
    assert res.exit_code == 2, (res.exit_code, res.output, res.exception)
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert res.stdout.strip() == "", res.stdout
    assert (tmp_path / "taken" / "mine.txt").read_text() == "keep me\n"


def test_console_prints_text_in_square_brackets(tmp_path, capsys):
    """Rich markup would eat "[nan, nan, nan]": every message printed through Rich is escaped."""
    from pipeline.cli.run import _print_summary

    reason = "frame 3: tip [nan, nan, nan] not finite"
    summary = {
        "recording": "rec[1]",
        "processed": 1,
        "frames": 2,
        "dropped": [{"frame": 3, "reason": reason}],
        "quality": {
            "ok": 1, "degraded": 0, "suspect": 1,
            "flagged": [{"frame": 4, "quality": "suspect", "reason": "length [bold]off[/]"}],
        },
        "tip_error": {"[est]": {"n": 1, "mean_mm": 1.0, "std_mm": 0.0, "rms_mm": 1.0, "max_mm": 1.0}},
        "timings": {"[stage]": {"median_ms": 2.0}},
    }  # fmt: skip
    _print_summary(summary, tmp_path / "[out]")
    out = capsys.readouterr().out
    for text in (reason, "rec[1]", "length [bold]off[/]", "[est]", "[stage] 2.0 ms", "[out]"):
        assert text in out, (text, out)
    # the one-line error too
    r = CliRunner().invoke(app, ["report", str(tmp_path / "[nothing]")])
    assert r.exit_code == 2 and "[nothing]" in r.output, r.output


def test_simulate_into_a_taken_folder_fails_before_the_work(tmp_path, monkeypatch):
    """Refused at once (exit 2, one line), not after the rod statics."""
    import pipeline.simulate.scenarios as scenarios

    def no_work(*a, **k):
        raise AssertionError("the scene was built before the output was checked")

    monkeypatch.setattr(scenarios, "build_scene", no_work)
    taken = tmp_path / "taken"
    taken.mkdir()
    r = CliRunner().invoke(app, ["simulate", "helix", "--out", str(taken), "-q"])
    assert r.exit_code == 2, r.output
    (line,) = [ln for ln in r.output.splitlines() if ln.strip()]
    assert line.startswith("error:") and "exists (replace it with --overwrite" in line


def test_output_to_a_reader_that_left_is_not_an_error():
    """`cathtrack config | head` when head has gone: exit 0 and no 'error: Broken pipe'."""
    r, w = os.pipe()
    os.close(r)  # the reader is gone before the command writes
    try:
        p = subprocess.run(
            [sys.executable, "-m", "pipeline.cli", "config"],
            stdout=w, stderr=subprocess.PIPE, text=True, timeout=120,
        )  # fmt: skip
    finally:
        os.close(w)
    assert p.returncode == 0, p.stderr
    assert "Broken pipe" not in p.stderr
