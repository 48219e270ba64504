"""Recording folder: round trip, lazy reading, validation errors, dropped frames, atomic writes."""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from calibration import Camera, Rig
from pipeline.recording import RecordingReader, open_recording
from pipeline.recording.folder import (
    FORMAT,
    RecordingWriter,
    SampledEI,
    catheter_from_dict,
    catheter_to_dict,
    write_recording,
)
from pipeline.types import Catheter, Frame, FrameTruth

W, H = 80, 60


def _camera(name: str, z: float) -> Camera:
    K = np.array([[100.0, 0, (W - 1) / 2], [0, 100.0, (H - 1) / 2], [0, 0, 1]])
    T = np.eye(4)
    T[2, 3] = z
    return Camera(name, K, np.zeros(5), T, (W, H))


@pytest.fixture()
def rig() -> Rig:
    return Rig({"top": _camera("top", 0.3), "side": _camera("side", 0.31)})


def _ei(s):
    return 1e-4 * (1.0 + np.exp(-np.asarray(s) / 0.01))


CATHETER = Catheter(0.05, 0.001, 0.006, 0.003, 0.158, 3.8e-3, 1.15e-3, _ei, stiffening_m2=1e-4)


def _frames(n=4, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        masks = {c: rng.random((H, W)) > 0.7 for c in ("top", "side")}
        truth = FrameTruth(
            centerline_world=rng.normal(size=(7, 3)),
            tip_world=rng.normal(size=3),
            field_acting_world=rng.normal(size=3) * 0.01,
            masks=masks,
        )
        images = {
            "top": rng.integers(0, 255, (H, W), dtype=np.uint8),
            "side": rng.integers(0, 65535, (H, W, 3), dtype=np.uint16),  # 16-bit BGR
        }
        out.append(
            Frame(
                index=10 + 2 * i,
                t_ns=1_000_000_000 + i * 100_000_000,
                images=images,
                field_world_T=rng.normal(size=3) * 0.02,
                extra={"I_coil1_A": float(i)},
                truth=truth,
            )
        )
    return out


def _write(tmp_path, rig, frames=None, **kw) -> Path:
    frames = frames if frames is not None else _frames()
    bg = {"top": np.full((H, W), 200, np.uint8)}
    return write_recording(
        tmp_path / "rec",
        frames,
        rig=rig,
        catheter=CATHETER,
        frame_rate_hz=10.0,
        backgrounds=bg,
        **kw,
    )


def test_round_trip_through_the_registry(tmp_path, rig):
    frames = _frames()
    path = _write(tmp_path, rig, frames, gravity_world=(0, 0, -9.81))
    rec = open_recording(path)
    assert isinstance(rec, RecordingReader)
    assert len(rec) == 4 and rec.cameras == ["top", "side"] and rec.frame_rate_hz == 10.0
    np.testing.assert_array_equal(
        rec.rig.cameras["side"].T_cam_world, rig.cameras["side"].T_cam_world
    )
    np.testing.assert_array_equal(rec.gravity_world, [0, 0, -9.81])
    got = list(rec)
    for a, b in zip(frames, got, strict=True):
        assert (b.index, b.t_ns, b.status) == (a.index, a.t_ns, "ok")
        np.testing.assert_array_equal(b.field_world_T, a.field_world_T)  # repr: exact
        assert b.extra == a.extra
        for cam in ("top", "side"):
            assert b.images[cam].dtype == a.images[cam].dtype
            np.testing.assert_array_equal(b.images[cam], a.images[cam])
            np.testing.assert_array_equal(b.truth.masks[cam], a.truth.masks[cam])
        np.testing.assert_array_equal(b.truth.centerline_world, a.truth.centerline_world)
        np.testing.assert_array_equal(b.truth.tip_world, a.truth.tip_world)
        np.testing.assert_array_equal(b.truth.field_acting_world, a.truth.field_acting_world)
    # random access, negative positions, backgrounds
    assert rec.frame(2).index == frames[2].index and rec.frame(-1).index == frames[-1].index
    with pytest.raises(IndexError):
        rec.frame(4)
    assert rec.background("top").shape == (H, W) and rec.background("side") is None
    np.testing.assert_array_equal(rec.t_ns, [f.t_ns for f in frames])
    # the catheter's EI(s) comes back as a table that reproduces the function
    assert isinstance(rec.catheter.EI_Nm2, SampledEI)
    s = np.linspace(0, 0.05, 37)
    np.testing.assert_allclose(rec.catheter.EI_at(s), _ei(s), rtol=2e-3)
    assert rec.catheter.stiffening_m2 == 1e-4 and rec.catheter.magnet_radius_m == 0.003
    # readers travel to worker processes
    again = pickle.loads(pickle.dumps(rec))
    np.testing.assert_array_equal(again.frame(1).images["top"], frames[1].images["top"])
    assert FORMAT.can_open(path) and FORMAT.can_open(path / "recording.yaml")


def test_catheter_yaml_forms():
    d = catheter_to_dict(Catheter(0.05, 0.001, 0.0, 0.001, 0.1, 0.004, 0.0, 5e-5))
    assert d["EI_Nm2"] == 5e-5
    assert catheter_from_dict(yaml.safe_load(yaml.safe_dump(d))).EI_Nm2 == 5e-5
    d["EI_Nm2"] = None
    assert np.isnan(catheter_from_dict(d).EI_Nm2)
    del d["dipole_Am2"]
    with pytest.raises(ValueError, match="dipole_Am2"):
        catheter_from_dict(d)
    with pytest.raises(ValueError, match="increase"):
        SampledEI((0.0, 0.0), (1.0, 2.0))


def _edit_yaml(path: Path, **changes):
    doc = yaml.safe_load((path / "recording.yaml").read_text())
    doc.update(changes)
    (path / "recording.yaml").write_text(yaml.safe_dump(doc))


def test_bad_images_raise_or_drop(tmp_path, rig):
    path = _write(tmp_path, rig)
    (path / "images" / "000012_side.png").unlink()  # missing
    (path / "images" / "000014_top.png").write_bytes(b"not a png")  # unreadable
    with pytest.raises(ValueError, match=r"frame 12 camera 'side'.*missing.*000012_side\.png"):
        list(open_recording(path))
    with pytest.raises(ValueError, match=r"frame 14 camera 'top'.*unreadable"):
        open_recording(path).frame(2)
    frames = list(open_recording(path, on_bad_frame="drop"))
    assert [f.status for f in frames] == ["ok", "dropped", "dropped", "ok"]
    assert "000012_side.png" in frames[1].reason and "unreadable" in frames[2].reason
    assert frames[3].images["top"].shape == (H, W)


def test_image_size_must_match_the_rig(tmp_path, rig):
    path = _write(tmp_path, rig)
    import cv2

    cv2.imwrite(str(path / "images" / "000010_top.png"), np.zeros((H, W + 1), np.uint8))
    with pytest.raises(ValueError, match=r"frame 10 camera 'top'.*81x60.*80x60"):
        open_recording(path).frame(0)


def test_unknown_field_round_trips_as_empty_columns(tmp_path, rig):
    """A frame without a field (NaN: before the field log starts, a vision-only lab) is
    written with empty B columns and read back as NaN, the frame kept."""
    from dataclasses import replace

    frames = _frames()
    frames[1] = replace(frames[1], field_world_T=np.full(3, np.nan))
    path = _write(tmp_path, rig, frames)
    row = (path / "frames.csv").read_text().splitlines()[2].split(",")
    assert row[2:5] == ["", "", ""]
    got = list(open_recording(path))
    assert [f.status for f in got] == ["ok"] * 4
    assert np.all(np.isnan(got[1].field_world_T))
    np.testing.assert_array_equal(got[2].field_world_T, frames[2].field_world_T)


def test_csv_problems(tmp_path, rig):
    path = _write(tmp_path, rig)
    csv_path = path / "frames.csv"
    good = csv_path.read_text()
    lines = good.splitlines()
    # an empty or non-finite field is no error: the frame is tracked by vision alone
    parts = lines[2].split(",")
    parts[2:5] = ["", "nan", ""]
    csv_path.write_text("\n".join([lines[0], lines[1], ",".join(parts), *lines[3:]]) + "\n")
    frames = list(open_recording(path))
    assert frames[1].status == "ok" and np.all(np.isnan(frames[1].field_world_T))
    assert np.all(np.isfinite(frames[0].field_world_T)) and frames[0].images
    # non-increasing timestamps
    parts = lines[3].split(",")
    parts[1] = lines[2].split(",")[1]
    csv_path.write_text("\n".join([lines[0], lines[1], lines[2], ",".join(parts), lines[4]]) + "\n")
    with pytest.raises(ValueError, match=r"frame 14: timestamp .* does not increase"):
        open_recording(path)
    # header and values
    csv_path.write_text(good.replace("B_z", "Bz", 1))
    with pytest.raises(ValueError, match="header must start with"):
        open_recording(path)
    csv_path.write_text(good.replace(lines[1].split(",")[2], "abc", 1))
    with pytest.raises(ValueError, match="B_x is not a number"):
        open_recording(path)


def test_yaml_problems(tmp_path, rig):
    path = _write(tmp_path, rig)
    _edit_yaml(path, format="cathtrack-recording/2")
    with pytest.raises(ValueError, match="unknown format version"):
        open_recording(path)
    _edit_yaml(path, format="cathtrack-recording/1", cameras=["top", "front"])
    with pytest.raises(ValueError, match=r"rig has no camera\(s\) \['front'\]"):
        open_recording(path)
    # the rig as a path relative to the recording
    rig.save(tmp_path / "rigs" / "lab.yaml")
    _edit_yaml(path, cameras=["top", "side"], rig="../rigs/lab.yaml")
    assert open_recording(path).rig.names == ["top", "side"]
    _edit_yaml(path, rig="../rigs/nope.yaml")
    with pytest.raises(FileNotFoundError, match=r"nope\.yaml"):
        open_recording(path)


def test_writer_is_atomic_and_validates(tmp_path, rig):
    frames = _frames(2)
    with pytest.raises(RuntimeError):
        with RecordingWriter(tmp_path / "rec", rig=rig, catheter=CATHETER, frame_rate_hz=10) as w:
            w.add_frame(0, 0, [0, 0, 0], images=frames[0].images)
            raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []  # nothing half-written is left
    path = _write(tmp_path, rig, frames)
    with pytest.raises(FileExistsError):
        _write(tmp_path, rig, frames)
    _write(tmp_path, rig, frames[:1], overwrite=True)
    assert len(open_recording(path)) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec"]
    w = RecordingWriter(tmp_path / "x", rig=rig, catheter=CATHETER, frame_rate_hz=10)
    with pytest.raises(ValueError, match="all finite or all NaN"):
        w.add_frame(0, 0, [np.nan, 0, 0])
    with pytest.raises(ValueError, match="all finite or all NaN"):
        w.add_frame(0, 0, [np.inf, np.inf, np.inf])
    with pytest.raises(ValueError, match="camera 'top' is 80x60"):
        w.add_frame(0, 0, [0, 0, 0], images={"top": np.zeros((10, 10), np.uint8)})
    w.add_frame(1, 5, [0, 0, 0], images={"top": frames[0].images["top"]})
    with pytest.raises(ValueError, match="does not increase"):
        w.add_frame(2, 5, [0, 0, 0])
    with pytest.raises(ValueError, match="frame 1 camera 'side': no image"):
        w.close()
    assert not (tmp_path / "x").exists()
    shutil.rmtree(path)


SAMPLE = Path(__file__).resolve().parents[2] / "recordings" / "sample"


@pytest.mark.skipif(not SAMPLE.is_dir(), reason="recordings/sample not generated")
def test_shipped_sample_is_complete_small_and_consistent():
    from pipeline.simulate.render import Renderer

    size = sum(p.stat().st_size for p in SAMPLE.rglob("*") if p.is_file())
    assert size <= 20e6
    rec = open_recording(SAMPLE)
    assert 15 <= len(rec) <= 25 and rec.meta["simulation"]["scenario"] == "helix"
    assert all(rec.background(c) is not None for c in rec.cameras)
    truth = rec.truth_arrays()
    assert np.all(np.diff(rec.t_ns) > 0) and np.all(truth["converged"])
    # the commanded field leads the acting one (delay + lag), so they differ
    assert np.abs(truth["field_commanded"] - truth["field_acting"]).max() > 1e-3
    fr = rec.frame(len(rec) // 2)
    masks = Renderer(rec.rig, rec.catheter).masks(
        fr.truth.centerline_world, s_m=truth["s_m"], tangents_world=truth["tangents"][len(rec) // 2]
    )
    for cam in rec.cameras:
        np.testing.assert_array_equal(fr.truth.masks[cam], masks[cam])
        assert fr.images[cam].dtype == np.uint8
