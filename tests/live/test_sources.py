"""Live sources for real: Aravis' simulated GigE Vision camera on loopback, OpenCV reading a
video file it wrote, and a recording replayed at a rate."""

from __future__ import annotations

import shutil
import subprocess
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.live.pairing import Pairer
from pipeline.live.sources import (
    SOURCES,
    CameraImage,
    OpenCVSource,
    ReplaySource,
    Source,
    open_source,
    parse_device_spec,
)

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "recordings" / "sample"
FAKE_GV = "arv-fake-gv-camera-0.8"
SERIAL = "CATHTRACK01"


def test_registry_and_protocol():
    assert sorted(SOURCES) == ["aravis", "opencv", "replay"]
    with pytest.raises(ValueError, match="unknown live source 'gige'"):
        open_source("gige")
    assert parse_device_spec("Aravis-Fake-X@256,0,256,512") == ("Aravis-Fake-X", (256, 0, 256, 512))
    assert parse_device_spec("Teledyne DALSA-Nano-1") == ("Teledyne DALSA-Nano-1", None)
    with pytest.raises(ValueError, match="x,y,w,h"):
        parse_device_spec("cam@1,2")


@pytest.fixture
def fake_gige_camera():
    """Aravis' simulated GigE Vision camera on 127.0.0.1, started and stopped here, bounded."""
    if shutil.which(FAKE_GV) is None:
        pytest.skip(f"{FAKE_GV} is missing (Debian aravis-tools; make test installs it)")
    from pipeline.live.sources import _aravis

    arv = _aravis()  # make test installs PyGObject (the live extra): a ValueError says so
    proc = subprocess.Popen(
        [FAKE_GV, "-i", "127.0.0.1", "-s", SERIAL],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    device = f"Aravis-Fake-{SERIAL}"
    try:
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline:
            arv.update_device_list()
            ids = [arv.get_device_id(i) for i in range(arv.get_n_devices())]
            if device in ids:
                break
            assert proc.poll() is None, "the fake camera exited at start"
            time.sleep(0.2)
        else:
            pytest.fail(f"the fake camera {device} was not discovered within 15 s")
        addr = [arv.get_device_address(i) for i in range(arv.get_n_devices())]
        assert "127.0.0.1" in addr  # loopback only
        yield device
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def test_aravis_fake_gige_camera_split_into_a_pair(fake_gige_camera):
    # one camera split: its left half is "top", its right half "side" (a side-by-side head);
    # both come from one buffer, so they pair exactly on the device clock
    src = open_source(
        "aravis",
        {"top": f"{fake_gige_camera}@0,0,256,512", "side": f"{fake_gige_camera}@256,0,256,512"},
        frame_rate_hz=20.0,
    )
    assert isinstance(src, Source) and not src.paired
    pairer = Pairer(["top", "side"], 0, key="device")
    stop = threading.Event()
    timer = threading.Timer(20.0, stop.set)  # bounded whatever happens
    timer.start()
    pairs, images = [], []
    try:
        for im in src.read(stop):
            assert isinstance(im, CameraImage)
            images.append(im)
            pairs += pairer.push(im)
            if len(pairs) >= 4:
                stop.set()
    finally:
        timer.cancel()
        src.close()
    assert len(pairs) >= 4, "fewer than 4 pairs from the fake camera within 20 s"
    assert pairer.unpaired_total == 0
    y, x = np.mgrid[0:512, 0:512]
    dev = []
    for pr in pairs:
        full = np.hstack([pr.images["top"], pr.images["side"]])
        assert full.dtype == np.uint8 and full.shape == (512, 512)
        # Aravis' fake camera draws the diagonal ramp (x + y + frame count) mod 255 (gain 0,
        # default exposure): the halves stitch back into it
        np.testing.assert_array_equal(full, (x + y + int(full[0, 0])) % 255)
        assert pr.spread_ns == 0
        dev.append(pr.device_t_ns["top"])
    assert np.all(np.diff(np.array(dev, dtype=np.int64)) > 0)
    # host time stamps are the host's clock (the tip stream's): within a minute of now
    assert all(abs(im.t_ns - time.time_ns()) < 60e9 for im in images)


def test_aravis_unknown_device_is_named(fake_gige_camera):
    with pytest.raises(ValueError, match="no device \\['Nano-404'\\]"):
        open_source("aravis", {"top": "Nano-404"})


def test_opencv_source_reads_a_video_file_pair(tmp_path):
    # two 8-frame MJPG files whose frames carry their number as brightness
    paths = {}
    for cam, offset in (("top", 0), ("side", 100)):
        p = tmp_path / f"{cam}.avi"
        w = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48), isColor=True)
        assert w.isOpened()
        for k in range(8):
            w.write(np.full((48, 64, 3), offset + 10 * k, np.uint8))
        w.release()
        paths[cam] = str(p)
    src = OpenCVSource(paths)
    pairer = Pairer(["top", "side"], tolerance_ns=int(1e9))
    pairs = []
    for im in src.read(threading.Event()):
        pairs += pairer.push(im)
    src.close()
    assert len(pairs) == 8 and pairer.unpaired_total == 0
    for k, pr in enumerate(pairs):
        assert pr.images["top"].ndim == 2  # grey, the chain's input
        assert abs(float(pr.images["top"].mean()) - 10 * k) < 2  # MJPG is lossy
        assert abs(float(pr.images["side"].mean()) - (100 + 10 * k)) < 2
    with pytest.raises(ValueError, match="no such video file"):
        OpenCVSource({"top": str(tmp_path / "missing.avi")})


def test_replay_at_a_fixed_rate_renumbers_and_stamps_host_time():
    src = ReplaySource(SAMPLE, rate_hz=20.0, loop=2, max_frames=24, preload=True)
    assert src.paired and src.cameras == ["top", "side"]
    t0 = time.monotonic()
    frames = list(src.read(threading.Event()))
    wall = time.monotonic() - t0
    assert [f.index for f in frames] == list(range(24))
    # looped: frame 18 is the recording's first again
    assert frames[18].extra["source_frame"] == frames[0].extra["source_frame"]
    np.testing.assert_array_equal(frames[18].images["top"], frames[0].images["top"])
    t = np.array([f.t_ns for f in frames], dtype=np.int64)
    assert np.all(np.diff(t) > 0)
    # released on schedule: the last one 23 periods after the first, never before
    assert (t[-1] - t[0]) / 1e9 >= 23 / 20.0 - 0.005 and wall >= 23 / 20.0 - 0.005
    assert frames[0].truth is None
    with pytest.raises(ValueError, match="speed"):
        ReplaySource(SAMPLE, speed=0)


def test_replay_bounce_plays_every_second_pass_backwards():
    """A bounced loop is one continuous motion: forwards, then backwards, then forwards."""
    src = ReplaySource(SAMPLE, speed=50.0, loop=3, preload=True, bounce=True)
    n = len(src.preloaded)
    frames = list(src.read(threading.Event()))
    order = [int(f.extra["source_frame"]) for f in frames]
    first = [int(f.index) for f in src.preloaded]
    assert order == first + first[::-1] + first
    np.testing.assert_array_equal(frames[2 * n - 1].images["top"], src.preloaded[0].images["top"])
    t = np.array([f.t_ns for f in frames], dtype=np.int64)
    assert [f.index for f in frames] == list(range(3 * n)) and np.all(np.diff(t) > 0)
    with pytest.raises(ValueError, match="bounce needs preload"):
        ReplaySource(SAMPLE, bounce=True)


def test_aravis_camera_through_a_live_session_and_its_recording(fake_gige_camera, tmp_path):
    """The fake camera through the whole session: pairing on the device clock, the chain (which
    drops the ramp: it is no catheter against an empty background), the tip stream, and the
    recording, read back as a recording with the camera's images bit for bit."""
    from calibration import Camera, Rig
    from pipeline.config import Config
    from pipeline.live.session import RECORDING_NAME, LiveConfig, SessionSetup, run_session
    from pipeline.recording import open_recording

    big = Rig.load(ROOT / "calibration" / "rigs" / "bigmag_synthetic.yaml")
    cams = {}
    for name, c in big.cameras.items():
        K = c.K.copy()
        K[:2] /= 8
        cams[name] = Camera(name, K, c.dist, c.T_cam_world, (256, 512))
    sample = open_source("replay", SAMPLE).rec
    setup = SessionSetup(
        rig=Rig(cams), cameras=["top", "side"], catheter=sample.catheter,
        T_world_base=sample.T_world_base,
        backgrounds={c: np.zeros((512, 256), np.uint8) for c in ("top", "side")},
        frame_rate_hz=20.0, name="fake-gige",
    )  # fmt: skip
    src = open_source(
        "aravis",
        {"top": f"{fake_gige_camera}@0,0,256,512", "side": f"{fake_gige_camera}@256,0,256,512"},
        frame_rate_hz=20.0,
    )
    live = LiveConfig(
        tip_endpoint="tcp://127.0.0.1:0", ws_port=None, pair_key="device", pair_tolerance_ms=0
    )
    timer = threading.Timer(30.0, lambda: pytest.fail("the session did not end in 30 s"))
    timer.start()
    try:
        s = run_session(src, setup, Config(), live, tmp_path, max_frames=4, echo=lambda _m: None)
    finally:
        timer.cancel()
        src.close()
    assert s["pairs_processed"] == 4 and s["pairs_tracked"] == 0
    # the session may stop between the two halves of the last buffer: one image unpaired
    assert s["unpaired_total"] <= 1 and s["field"]["pairs_matched"] == 0
    assert s["recorded"] >= 4 and s["record_dropped"] == 0
    rec = open_recording(tmp_path / RECORDING_NAME)
    y, x = np.mgrid[0:512, 0:512]
    n = 0
    for fr in rec:
        full = np.hstack([fr.images["top"], fr.images["side"]])
        np.testing.assert_array_equal(full, (x + y + int(full[0, 0])) % 255)
        # no field input: tracked by vision, recorded without a field
        assert np.all(np.isnan(fr.field_world_T)) and fr.extra["field_valid"] == 0.0
        n += 1
    assert n == s["recorded"]
