"""`cathtrack import`: real encoded videos, image sequences of each kind and odd field logs,
imported and compared frame by frame with their sources (images, times, field)."""

from __future__ import annotations

import csv
import json
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from calibration import Rig
from pipeline.cli import app
from pipeline.importing import ImportOptions, describe_plan, plan_import, run_import
from pipeline.importing.fieldlog import read_field_log
from pipeline.importing.pairing import pair_frames
from pipeline.importing.sources import VideoCamera
from pipeline.recording import open_recording

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "recordings" / "sample"
W, H = 96, 64  # the small rig of the synthetic-image tests


# ---------------------------------------------------------------------------------------------
# helpers


@pytest.fixture(scope="module")
def sample_frames():
    """Four frames (top, side) of recordings/sample: 1936x1216 renders of the catheter."""
    rec = open_recording(SAMPLE)
    return [rec.frame(i).images for i in range(4)]


@pytest.fixture
def small_rig(tmp_path) -> Path:
    """The sample's rig with W x H cameras (the intrinsics do not matter to the import)."""
    data = yaml.safe_load((SAMPLE / "rig.yaml").read_text())
    for cam in data["cameras"].values():
        cam["image_size"] = [W, H]
    p = tmp_path / "rig_small.yaml"
    Rig.from_dict(data).save(p)
    return p


def _cli(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def _encode(path: Path, images, codec: str, pix_fmt: str, options=None, fps=10, full_range=False):
    """A real video file of ``images`` (grey uint8 or uint16) written with PyAV."""
    h, w = images[0].shape
    with av.open(str(path), "w") as c:
        s = c.add_stream(codec, rate=fps)
        s.width, s.height, s.pix_fmt = w, h, pix_fmt
        s.options = dict(options or {})
        if full_range:
            s.codec_context.color_range = 2  # JPEG / full range: no 16..235 luma scaling
        for img in images:
            fr = av.VideoFrame.from_ndarray(
                img, format="gray16le" if img.dtype == np.uint16 else "gray"
            )
            if full_range:
                fr.color_range = 2
            for p in s.encode(fr.reformat(format=pix_fmt)):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def _field_csv(path: Path, t_s, B_T, header=("t", "bx", "by", "bz"), scale=1.0, t_scale=1.0):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        if header:
            w.writerow(header)
        for t, b in zip(t_s, B_T, strict=True):
            w.writerow([repr(float(t * t_scale)), *(repr(float(x * scale)) for x in b)])


def _imported(path: Path):
    """The imported recording as the run reads it, and its images by (frame, camera)."""
    rec = open_recording(path)
    images = {}
    for i in range(len(rec)):
        fr = rec.frame(i)
        assert fr.status == "ok", fr.reason  # a frame without a field keeps its images
        for cam in rec.cameras:
            images[fr.index, cam] = fr.images[cam]
    return rec, images


def _noise_images(n, seed, dtype=np.uint8):
    rng = np.random.default_rng(seed)
    top = np.iinfo(dtype).max
    return [rng.integers(0, top, (H, W), dtype=dtype, endpoint=True) for _ in range(n)]


def _write_seq(folder: Path, prefix: str, images, ext: str, times_s=None):
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    for k, img in enumerate(images):
        p = folder / f"{prefix}_{k:04d}.{ext}"
        assert cv2.imwrite(str(p), img)
        files.append(p)
    if times_s is not None:
        with open(folder / f"{prefix}_times.csv", "w") as f:
            f.write("file,t\n")
            for p, t in zip(files, times_s, strict=True):
                f.write(f"{p.name},{t!r}\n")
    return files


# ---------------------------------------------------------------------------------------------
# videos


def test_h264_mp4_lossless_and_mjpg_avi_frame_by_frame(sample_frames, tmp_path):
    """Top: H.264 in MP4 with qp=0 in full-range 4:4:4, which is lossless, so the import must
    give the renders bit for bit. Side: MJPG in AVI (lossy): exactly what OpenCV's own FFmpeg
    decodes from the same file, and within the codec's quantisation of the renders."""
    top = [f["top"] for f in sample_frames]
    side = [f["side"] for f in sample_frames]
    _encode(
        tmp_path / "top.mp4",
        top,
        "libx264",
        "yuvj444p",
        {"qp": "0", "preset": "ultrafast"},
        full_range=True,
    )
    _encode(tmp_path / "side.avi", side, "mjpeg", "yuvj420p", {"qmin": "1", "qmax": "3"})
    t_log = np.arange(0.0, 0.5, 0.02)
    B_log = np.stack([0.01 + 0.02 * t_log, np.sin(t_log), 0.03 - 0.01 * t_log], axis=1) * 1e-2
    _field_csv(tmp_path / "field.csv", t_log, B_log)
    out = tmp_path / "rec"
    res = _cli(
        "import",
        "--out",
        out,
        "--rig",
        SAMPLE / "rig.yaml",
        "--catheter",
        SAMPLE / "recording.yaml",
        "--video",
        f"top={tmp_path / 'top.mp4'}",
        "--video",
        f"side={tmp_path / 'side.avi'}",
        "--field",
        tmp_path / "field.csv",
        "--field-columns",
        "t,bx,by,bz",
        "--format",
        "png",
        "-q",
    )
    assert res.exit_code == 0, res.output
    assert "paired: 4 frames" in res.output
    assert (out / "images" / "000003_side.png").is_file() and not (out / "recording.mcap").exists()
    rec, images = _imported(out)
    assert rec.cameras == ["top", "side"]
    assert rec.frame_numbers.tolist() == [0, 1, 2, 3]
    np.testing.assert_array_equal(rec.t_ns, [0, 100_000_000, 200_000_000, 300_000_000])
    cap = cv2.VideoCapture(str(tmp_path / "side.avi"))
    for k in range(4):
        np.testing.assert_array_equal(images[k, "top"], top[k])
        ok, bgr = cap.read()
        assert ok
        np.testing.assert_array_equal(images[k, "side"], bgr[:, :, 0])  # grey: B = G = R = Y
        err = images[k, "side"].astype(float) - side[k]
        # qscale <= 3 on 8x8 DCT blocks: sub-grey-level RMS; the neighbouring render differs more
        assert np.sqrt(np.mean(err**2)) < 1.0
        other = side[(k + 1) % 4].astype(float) - side[k]
        assert np.sqrt(np.mean(err**2)) < 0.5 * np.sqrt(np.mean(other**2))
    # the field: linear interpolation of the log at each frame's time
    for k in range(4):
        want = [np.interp(k * 0.1, t_log, B_log[:, a]) for a in range(3)]
        np.testing.assert_allclose(rec.fields_world_T[k], want, rtol=0, atol=1e-15)
    meta = yaml.safe_load((out / "recording.yaml").read_text())["import"]
    assert meta["sources"]["top"]["codec"] == "h264" and meta["sources"]["side"]["codec"] == "mjpeg"
    assert meta["counts"] == {
        "frames_per_camera": {"top": 4, "side": 4},
        "paired": 4,
        "unpaired": {"top": 0, "side": 0},
        "with_field": 4,
        "nan_field": 0,
    }
    assert meta["cathtrack_version"]
    assert (out / "rig.yaml").is_file() and rec.catheter.length_m == pytest.approx(0.05)


def test_ffv1_16bit_video_kept_16bit(small_rig, tmp_path):
    """FFV1 gray16le in Matroska: lossless 16-bit, so the recording stores the same uint16."""
    top, side = _noise_images(3, 1, np.uint16), _noise_images(3, 2, np.uint16)
    _encode(tmp_path / "top.mkv", top, "ffv1", "gray16le")
    _encode(tmp_path / "side.mkv", side, "ffv1", "gray16le")
    path, plan = run_import(
        ImportOptions(
            out=tmp_path / "rec",
            rig=small_rig,
            catheter=SAMPLE,
            videos={"top": str(tmp_path / "top.mkv"), "side": str(tmp_path / "side.mkv")},
        )
    )
    _, images = _imported(path)
    for k in range(3):
        assert images[k, "top"].dtype == np.uint16
        np.testing.assert_array_equal(images[k, "top"], top[k])
        np.testing.assert_array_equal(images[k, "side"], side[k])
    assert plan.field_log is None and all(r is not None for r in plan.field_reasons)


def test_h264_with_b_frames_in_presentation_order(small_rig, tmp_path):
    """B-frames store frames out of order (pts != dts): each imported frame must be the one
    shown at its time, as OpenCV's own FFmpeg shows it (within its BGR-to-grey rounding)."""
    base = np.random.default_rng(14).integers(0, 200, (H, W)).astype(np.uint8)
    frames = [np.roll(base, 3 * k, axis=1) for k in range(12)]  # each frame distinct
    opts = {"crf": "18", "preset": "medium", "bf": "3"}
    _encode(tmp_path / "top.mp4", frames, "libx264", "yuv420p", opts)
    with av.open(str(tmp_path / "top.mp4")) as c:
        assert any(p.pts != p.dts for p in c.demux(video=0) if p.size)  # there are B-frames
    _encode(tmp_path / "side.mkv", frames, "ffv1", "gray")
    path, _ = run_import(
        ImportOptions(
            out=tmp_path / "rec",
            rig=small_rig,
            catheter=SAMPLE,
            videos={"top": str(tmp_path / "top.mp4"), "side": str(tmp_path / "side.mkv")},
        )
    )
    _, images = _imported(path)
    cap = cv2.VideoCapture(str(tmp_path / "top.mp4"))
    for k in range(12):
        ok, bgr = cap.read()
        assert ok
        grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(int)
        assert np.max(np.abs(images[k, "top"].astype(int) - grey)) <= 1
        errs = [np.mean(np.abs(images[k, "top"].astype(float) - f)) for f in frames]
        assert int(np.argmin(errs)) == k
        np.testing.assert_array_equal(images[k, "side"], frames[k])


def test_video_clocks_container_and_creation_time(small_rig, tmp_path):
    """--video-clock container keeps a stream's own start (pts from 2.5 s); creation-time
    puts two cameras started 1 s apart on one clock, so frame k of the later camera pairs
    with frame k + 10 of the earlier one (at 10 frames/s)."""
    frames = _noise_images(20, 15)
    with av.open(str(tmp_path / "late.mkv"), "w") as c:
        s = c.add_stream("ffv1", rate=10)
        s.width, s.height, s.pix_fmt = W, H, "gray"
        for k, img in enumerate(frames[:3]):
            fr = av.VideoFrame.from_ndarray(img, format="gray")
            fr.pts, fr.time_base = 25 + k, Fraction(1, 10)
            for p in s.encode(fr):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    v = VideoCamera("top", tmp_path / "late.mkv", "container")
    np.testing.assert_array_equal(v.times_ns, [2_500_000_000, 2_600_000_000, 2_700_000_000])
    v = VideoCamera("top", tmp_path / "late.mkv")
    np.testing.assert_array_equal(v.times_ns, [0, 100_000_000, 200_000_000])
    for cam, start, created in (("top", 0, "10:00:00"), ("side", 10, "10:00:01")):
        # top films frames 0-19 from 10:00:00, side frames 10-19 from 10:00:01
        with av.open(str(tmp_path / f"{cam}.mp4"), "w") as c:
            c.metadata["creation_time"] = f"2024-05-01T{created}.000000Z"
            s = c.add_stream("libx264", rate=10)
            s.width, s.height, s.pix_fmt = W, H, "yuvj444p"
            s.options = {"qp": "0", "preset": "ultrafast"}
            s.codec_context.color_range = 2
            for img in frames[start:]:
                fr = av.VideoFrame.from_ndarray(img, format="gray")
                fr.color_range = 2
                for p in s.encode(fr.reformat(format="yuvj444p")):
                    c.mux(p)
            for p in s.encode():
                c.mux(p)
    videos = {c: str(tmp_path / f"{c}.mp4") for c in ("top", "side")}
    opts = ImportOptions(out=tmp_path / "rec", rig=small_rig, catheter=SAMPLE, videos=videos)
    plan = plan_import(opts)  # 0 s at each first frame: top k with side k, 1 s apart
    assert plan.pairing.indices["top"].tolist() == list(range(10))
    opts.video_clock = "creation-time"
    path, plan = run_import(opts)
    assert plan.cameras["top"].times_ns[0] == 1_714_557_600 * 10**9  # 2024-05-01 10:00 UTC
    assert plan.pairing.indices["top"].tolist() == list(range(10, 20))
    assert plan.pairing.indices["side"].tolist() == list(range(10))
    assert [u.index for u in plan.pairing.unpaired] == list(range(10))
    rec, images = _imported(path)
    assert rec.frame_numbers.tolist() == list(range(10, 20))
    for k in range(10, 20):
        np.testing.assert_array_equal(images[k, "top"], frames[k])
        np.testing.assert_array_equal(images[k, "side"], frames[k])


def test_format_mcap_by_default(small_rig, tmp_path):
    """The import writes the fast format by default (as the simulator does): the images go
    to the writer's recording.mcap and read back unchanged."""
    top, side = _noise_images(3, 16), _noise_images(3, 17)
    _encode(tmp_path / "top.mkv", top, "ffv1", "gray")
    _encode(tmp_path / "side.mkv", side, "ffv1", "gray")
    videos = {c: str(tmp_path / f"{c}.mkv") for c in ("top", "side")}
    path, _ = run_import(
        ImportOptions(out=tmp_path / "rec", rig=small_rig, catheter=SAMPLE, videos=videos)
    )
    assert (path / "recording.mcap").is_file() and not list((path / "images").glob("0*.png"))
    _, images = _imported(path)
    for k in range(3):
        np.testing.assert_array_equal(images[k, "top"], top[k])
        np.testing.assert_array_equal(images[k, "side"], side[k])


# ---------------------------------------------------------------------------------------------
# image sequences


def test_16bit_tiff_sequence_with_times_csv_in_ms(small_rig, tmp_path):
    top, side = _noise_images(4, 3, np.uint16), _noise_images(4, 4, np.uint16)
    t_ms = [0.0, 33.3, 66.7, 100.0]
    _write_seq(tmp_path / "seq", "top", top, "tiff", t_ms)
    _write_seq(tmp_path / "seq", "side", side, "tif", [t + 0.4 for t in t_ms])
    path, _ = run_import(
        ImportOptions(
            out=tmp_path / "rec",
            rig=small_rig,
            catheter=SAMPLE / "recording.yaml",
            images={
                "top": str(tmp_path / "seq" / "top_*.tiff"),
                "side": str(tmp_path / "seq" / "side_*.tif"),
            },
            times={
                "top": str(tmp_path / "seq" / "top_times.csv"),
                "side": str(tmp_path / "seq" / "side_times.csv"),
            },
            image_time_unit="ms",
        )
    )
    rec, images = _imported(path)
    for k in range(4):
        assert images[k, "top"].dtype == np.uint16
        np.testing.assert_array_equal(images[k, "top"], top[k])
        np.testing.assert_array_equal(images[k, "side"], side[k])
    # the pair's time is the mean of the cameras' (exact ns from the decimal ms)
    want = [round((t * 1e6 + (t + 0.4) * 1e6) / 2) for t in t_ms]
    np.testing.assert_array_equal(rec.t_ns, want)


def test_times_csv_without_header_either_column_order(small_rig, tmp_path):
    """A times CSV without a header (file names are text too), time first or second."""
    top, side = _noise_images(3, 18), _noise_images(3, 19)
    ft = _write_seq(tmp_path / "s", "top", top, "png")
    fs = _write_seq(tmp_path / "s", "side", side, "png")
    (tmp_path / "top.csv").write_text("".join(f"{p.name},{0.5 * k}\n" for k, p in enumerate(ft)))
    (tmp_path / "side.csv").write_text("".join(f"{0.5 * k};{p.name}\n" for k, p in enumerate(fs)))
    path, _ = run_import(
        ImportOptions(
            out=tmp_path / "rec",
            rig=small_rig,
            catheter=SAMPLE,
            images={c: str(tmp_path / "s" / f"{c}_*.png") for c in ("top", "side")},
            times={c: str(tmp_path / f"{c}.csv") for c in ("top", "side")},
        )
    )
    rec, images = _imported(path)
    np.testing.assert_array_equal(rec.t_ns, [0, 500_000_000, 1_000_000_000])
    for k in range(3):
        np.testing.assert_array_equal(images[k, "top"], top[k])
        np.testing.assert_array_equal(images[k, "side"], side[k])


def test_colour_jpeg_converted_to_grey_as_opencv_does(small_rig, tmp_path):
    rng = np.random.default_rng(5)
    colour = [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(3)]
    files = _write_seq(tmp_path / "jpg", "top", colour, "jpg")
    side = _write_seq(tmp_path / "jpg", "side", colour[::-1], "jpeg")
    path, _ = run_import(
        ImportOptions(
            out=tmp_path / "rec",
            rig=small_rig,
            catheter=SAMPLE,
            images={
                "top": str(tmp_path / "jpg" / "top_*.jpg"),
                "side": str(tmp_path / "jpg" / "side_*.jpeg"),
            },
            fps=25.0,
        )
    )
    rec, images = _imported(path)
    np.testing.assert_array_equal(rec.t_ns, [0, 40_000_000, 80_000_000])
    for k in range(3):
        assert images[k, "top"].ndim == 2
        want = cv2.cvtColor(cv2.imread(str(files[k])), cv2.COLOR_BGR2GRAY)
        np.testing.assert_array_equal(images[k, "top"], want)
        want = cv2.cvtColor(cv2.imread(str(side[k])), cv2.COLOR_BGR2GRAY)
        np.testing.assert_array_equal(images[k, "side"], want)


def _mosaic(bgr: np.ndarray, pattern: str) -> np.ndarray:
    """The raw sensor image of a colour scene under a Bayer filter whose first row starts
    with pattern[0], pattern[1] (RG = RGGB)."""
    tile = {"RG": "RGGB", "BG": "BGGR", "GR": "GRBG", "GB": "GBRG"}[pattern]
    ch = {"B": 0, "G": 1, "R": 2}
    m = np.zeros(bgr.shape[:2], bgr.dtype)
    for dy in range(2):
        for dx in range(2):
            m[dy::2, dx::2] = bgr[dy::2, dx::2, ch[tile[2 * dy + dx]]]
    return m


@pytest.mark.parametrize("pattern", ["RG", "BG", "GR", "GB"])
def test_bayer_png_demosaiced(small_rig, tmp_path, pattern):
    """A smooth colour scene with distinct channels, mosaicked with a known pattern: the import
    equals OpenCV's demosaicing of the mosaic, and its grey is the scene's grey (a wrong
    pattern swaps red and blue, whose luma weights differ, 0.299 vs 0.114)."""
    yy, xx = np.mgrid[0:H, 0:W].astype(float)
    scenes = []
    for k in range(3):
        b = 20 + 30 * xx / W + k
        g = 90 + 20 * yy / H
        r = 220 - 40 * xx / W
        scenes.append(np.stack([b, g, r], axis=2).round().astype(np.uint16) * 250)  # 16-bit
    raw = [_mosaic(s, pattern) for s in scenes]
    _write_seq(tmp_path / "raw", "top", raw, "png")
    _write_seq(tmp_path / "raw", "side", raw, "png")
    path, _ = run_import(
        ImportOptions(
            out=tmp_path / "rec",
            rig=small_rig,
            catheter=SAMPLE,
            images={c: str(tmp_path / "raw" / f"{c}_*.png") for c in ("top", "side")},
            bayer={"top": pattern, "side": pattern},
            fps=10,
        )
    )
    _, images = _imported(path)
    opencv_code = {"RG": "BG", "BG": "RG", "GR": "GB", "GB": "GR"}[pattern]  # OpenCV's names
    for k in range(3):
        want = cv2.cvtColor(raw[k], getattr(cv2, f"COLOR_Bayer{opencv_code}2GRAY"))
        assert images[k, "top"].dtype == np.uint16
        np.testing.assert_array_equal(images[k, "top"], want)
        grey = cv2.cvtColor(scenes[k], cv2.COLOR_BGR2GRAY).astype(float)
        inner = np.s_[2:-2, 2:-2]  # demosaicing borders are approximations
        assert np.max(np.abs(images[k, "top"][inner] - grey[inner])) < 0.01 * grey.max()
        swapped = cv2.cvtColor(scenes[k][:, :, ::-1], cv2.COLOR_BGR2GRAY).astype(float)
        assert np.max(np.abs(swapped[inner] - grey[inner])) > 0.05 * grey.max()


def test_times_from_names_and_natural_order(small_rig, tmp_path):
    """Times in µs in the names; frame 10 sorts after frame 9 (not as text)."""
    top, side = _noise_images(11, 6), _noise_images(11, 7)
    d = tmp_path / "named"
    d.mkdir()
    for k in range(11):
        cv2.imwrite(str(d / f"top_{k}_{k * 50000 + 7}.bmp"), top[k])
        cv2.imwrite(str(d / f"side_{k}_{k * 50000 + 1000}.bmp"), side[k])
    path, plan = run_import(
        ImportOptions(
            out=tmp_path / "rec",
            rig=small_rig,
            catheter=SAMPLE,
            images={"top": str(d / "top_*.bmp"), "side": str(d / "side_*.bmp")},
            name_pattern=r"_(?P<t>\d+)\.bmp$",
            image_time_unit="us",
        )
    )
    rec, images = _imported(path)
    assert len(rec) == 11
    for k in range(11):
        np.testing.assert_array_equal(images[k, "top"], top[k])
        np.testing.assert_array_equal(images[k, "side"], side[k])
    np.testing.assert_array_equal(
        plan.cameras["top"].times_ns, [(k * 50000 + 7) * 1000 for k in range(11)]
    )


def test_real_stereo_jpegs_times_from_frame_numbers(tmp_path):
    """OpenCV's stereo sample (../shared/data: left01..14.jpg, right01..14.jpg, no 10), times
    from the numbers in the names at 2 frames/s: 13 pairs, left01 with right01 and so on."""
    data = ROOT.parent / "shared" / "data" / "calibration" / "opencv_stereo"
    rig = yaml.safe_load((SAMPLE / "rig.yaml").read_text())
    for cam in rig["cameras"].values():
        cam["image_size"] = [640, 480]
    Rig.from_dict(rig).save(tmp_path / "rig.yaml")
    path, plan = run_import(
        ImportOptions(
            out=tmp_path / "rec",
            rig=tmp_path / "rig.yaml",
            catheter=SAMPLE,
            images={"top": str(data / "left*.jpg"), "side": str(data / "right*.jpg")},
            name_pattern=r"(?P<frame>\d+)\.jpg$",
            fps=2.0,
        )
    )
    numbers = [1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14]
    np.testing.assert_array_equal(plan.pairing.t_ns, [n * 500_000_000 for n in numbers])
    assert plan.pairing.unpaired == []
    rec, images = _imported(path)
    assert rec.frame_numbers.tolist() == list(range(13))
    for k, n in enumerate(numbers):
        for cam, side in (("top", "left"), ("side", "right")):
            want = cv2.imread(str(data / f"{side}{n:02d}.jpg"), cv2.IMREAD_GRAYSCALE)
            np.testing.assert_array_equal(images[k, cam], want)


# ---------------------------------------------------------------------------------------------
# pairing


def test_pairing_mutual_nearest_with_jitter_and_a_drop():
    rng = np.random.default_rng(8)
    period = 33_333_333
    t_top = np.arange(10) * period + rng.integers(-2_000_000, 2_000_000, 10)
    t_side = np.arange(10) * period + 5_000_000 + rng.integers(-2_000_000, 2_000_000, 10)
    t_side = np.delete(t_side, 4)  # side drops its 5th frame
    p = pair_frames({"top": t_top, "side": t_side})
    assert p.tolerance_ns == pytest.approx(period / 2, rel=0.1)
    assert p.indices["top"].tolist() == [0, 1, 2, 3, 5, 6, 7, 8, 9]
    assert p.indices["side"].tolist() == [0, 1, 2, 3, 4, 5, 6, 7, 8]
    assert [(u.camera, u.index) for u in p.unpaired] == [("top", 4)]
    assert "no frame of 'side' within" in p.unpaired[0].reason
    dt = t_top[p.indices["top"]] - t_side[p.indices["side"]]
    assert np.all(np.abs(dt) <= p.tolerance_ns)
    # a wide tolerance must not pair top 4 with a neighbour of side: its nearest (side 3) is
    # nearer to top 3, and side 4 is nearer to top 5
    p = pair_frames({"top": t_top, "side": t_side}, tolerance_ns=3 * period)
    assert p.indices["top"].tolist() == [0, 1, 2, 3, 5, 6, 7, 8, 9]
    assert p.indices["side"].tolist() == [0, 1, 2, 3, 4, 5, 6, 7, 8]
    assert [(u.camera, u.index) for u in p.unpaired] == [("top", 4)]
    assert p.unpaired[0].reason == "its nearest frame of 'side' (3) is nearer to frame 3 of 'top'"


def test_pairing_three_cameras_one_drops():
    """A third camera without the frame at 0.2 s: that instant is no frame set, and the two
    cameras that did see it report why."""
    t = np.arange(5) * 100_000_000
    p = pair_frames({"top": t, "side": t + 1_000_000, "front": np.delete(t, 2) - 1_000_000})
    assert p.indices["top"].tolist() == [0, 1, 3, 4]
    assert p.indices["side"].tolist() == [0, 1, 3, 4]
    assert p.indices["front"].tolist() == [0, 1, 2, 3]
    assert [(u.camera, u.index) for u in p.unpaired] == [("top", 2), ("side", 2)]
    assert "no frame of 'front' within" in p.unpaired[0].reason
    assert p.unpaired[1].reason == "its partner 2 of 'top' has no partner in another camera"
    np.testing.assert_array_equal(p.t_ns, t[[0, 1, 3, 4]])  # the mean of +1 ms, 0, -1 ms


def test_camera_drops_a_frame_partner_reported_unpaired(small_rig, tmp_path):
    """Side drops the frame at 0.3 s: top's frame 3 is unpaired (console, dry run, meta) and
    every frame of the recording holds the images taken together."""
    top, side = _noise_images(6, 9), _noise_images(6, 10)
    t = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    _write_seq(tmp_path / "s", "top", top, "png", t)
    keep = [0, 1, 2, 4, 5]
    _write_seq(tmp_path / "s", "side", [side[k] for k in keep], "png", [t[k] + 0.003 for k in keep])
    args = [
        "import",
        "--out",
        tmp_path / "rec",
        "--rig",
        small_rig,
        "--catheter",
        SAMPLE,
        "--images",
        f"top={tmp_path / 's' / 'top_*.png'}",
        "--images",
        f"side={tmp_path / 's' / 'side_*.png'}",
        "--times",
        f"top={tmp_path / 's' / 'top_times.csv'}",
        "--times",
        f"side={tmp_path / 's' / 'side_times.csv'}",
    ]
    res = _cli(*args, "--dry-run")
    assert res.exit_code == 0, res.output
    assert "paired: 5 frames" in res.output and "unpaired: 1 (top 1, side 0)" in res.output
    assert "top frame 3 at 0.300000 s: no frame of 'side' within" in res.output
    assert not (tmp_path / "rec").exists() and not list(tmp_path.glob(".rec*"))
    res = _cli(*args, "-q")
    assert res.exit_code == 0, res.output
    rec, images = _imported(tmp_path / "rec")
    assert rec.frame_numbers.tolist() == [0, 1, 2, 4, 5]
    for j, k in enumerate([0, 1, 2, 4, 5]):
        np.testing.assert_array_equal(images[k, "top"], top[k])
        np.testing.assert_array_equal(images[k, "side"], side[k])
        assert rec.t_ns[j] == round((t[k] + t[k] + 0.003) / 2 * 1e9)
    meta = yaml.safe_load((tmp_path / "rec" / "recording.yaml").read_text())["import"]
    assert meta["counts"]["unpaired"] == {"top": 1, "side": 0}
    assert meta["unpaired"][0]["camera"] == "top" and meta["unpaired"][0]["index"] == 3
    assert meta["unpaired"][0]["t_s"] == pytest.approx(0.3)


# ---------------------------------------------------------------------------------------------
# field logs


def test_odd_field_csv_columns_units_offset(tmp_path):
    """Semicolons, a header with names in another order, mT and ms, a comment, an offset."""
    p = tmp_path / "coils.csv"
    p.write_text(
        "# coil log v2\n"
        "Bz_mT;time_ms;Bx_mT;I1;By_mT\n"
        "30;1000;10;0.5;-5\n"
        "32;1020;12;0.5;-4\n"
        "34;1040;;0.5;-3\n"  # an empty value: the row is a gap
        "36;1060;16;0.5;-2\n"
    )
    log = read_field_log(
        p,
        "time_ms,Bx_mT,By_mT,Bz_mT",
        field_unit="mT",
        time_unit="ms",
        time_offset_ns=-1_000_000_000,
    )
    np.testing.assert_array_equal(log.t_ns, [0, 20_000_000, 60_000_000])
    np.testing.assert_allclose(
        log.B_T, [[0.010, -0.005, 0.030], [0.012, -0.004, 0.032], [0.016, -0.002, 0.036]]
    )
    assert log.skipped_rows == [5]
    B, _, why = log.at(
        np.array([10_000_000, 30_000_000, 60_000_000, -1, 61_000_000]), max_gap_ns=30_000_000
    )
    np.testing.assert_allclose(B[0], [0.011, -0.0045, 0.031])
    assert np.all(np.isnan(B[1])) and "gap" in why[1]  # 20 -> 60 ms is 40 ms > 30 ms
    np.testing.assert_allclose(B[2], [0.016, -0.002, 0.036])
    assert why[3] == "before the field log starts" and why[4] == "after the field log ends"
    # the same file by 0-based indices, in gauss and s (10 G = 1 mT)
    log = read_field_log(p, "1,2,4,0", field_unit="G", time_unit="s")
    assert log.t_ns[0] == 1000 * 10**9 and log.B_T[0, 0] == pytest.approx(1e-3)
    with pytest.raises(ValueError, match="no column 'Bx'"):
        read_field_log(p, "time_ms,Bx,By_mT,Bz_mT")
    q = tmp_path / "bad.csv"
    q.write_text("0,1,2,3\n0.1,1,x,3\n")
    with pytest.raises(ValueError, match=r"bad.csv:2: column 2 \(by\) is not a number"):
        read_field_log(q, "0,1,2,3")
    q.write_text("0,1,2,3\n0,1,2,3\n")
    with pytest.raises(ValueError, match=r"bad\.csv:2: the time does not increase"):
        read_field_log(q, "0,1,2,3")


def test_field_log_with_iso_times_on_the_creation_time_clock(tmp_path):
    """ISO 8601 times (a zone, or none = UTC) are Unix time in exact ns: the clock of
    --video-clock creation-time."""
    p = tmp_path / "iso.csv"
    p.write_text(
        "when\tbx\tby\tbz\n"
        "2024-05-01T10:00:00.000000001Z\t1\t2\t3\n"
        "2024-05-01T12:00:00.5+02:00\t1\t2\t5\n"
        "2024-05-01 10:00:01\t1\t2\t7\n"
    )
    log = read_field_log(p, "when,bx,by,bz", field_unit="mT", time_unit="ms")
    t0 = 1_714_557_600 * 10**9  # 2024-05-01T10:00:00Z
    np.testing.assert_array_equal(log.t_ns, [t0 + 1, t0 + 500_000_000, t0 + 10**9])
    B, _, _ = log.at(np.array([t0 + 750_000_000]), max_gap_ns=10**9)
    np.testing.assert_allclose(B[0], [1e-3, 2e-3, 6e-3])


def test_field_log_starts_late_and_has_a_gap(small_rig, tmp_path):
    """Frames at 0..0.9 s; the log (mT, ns, with force columns) starts at 0.25 s and stops
    between 0.55 and 0.75 s: frames 0-2 and 6-7 keep their images and get NaN fields."""
    top, side = _noise_images(10, 11), _noise_images(10, 12)
    _write_seq(tmp_path / "s", "top", top, "png")
    _write_seq(tmp_path / "s", "side", side, "png")
    t_log = np.array([0.25, 0.35, 0.45, 0.55, 0.75, 0.85, 0.95])
    p = tmp_path / "field.csv"
    with open(p, "w") as f:
        f.write("t_ns,bx,by,bz,fx,fy,fz\n")
        for t in t_log:
            f.write(f"{round(t * 1e9)},{t * 10},{-t},{20.0},{t * 1e-3},0,0\n")
    path, plan = run_import(
        ImportOptions(
            out=tmp_path / "rec",
            rig=small_rig,
            catheter=SAMPLE,
            images={c: str(tmp_path / "s" / f"{c}_*.png") for c in ("top", "side")},
            fps=10,
            field=p,
            field_columns="t_ns,bx,by,bz,fx,fy,fz",
            field_unit="mT",
            time_unit="ns",
            max_gap_s=0.15,
        )
    )
    rec, images = _imported(path)
    assert len(rec) == 10  # every frame kept
    for k in range(10):
        np.testing.assert_array_equal(images[k, "top"], top[k])
        np.testing.assert_array_equal(images[k, "side"], side[k])
    nan = np.isnan(rec.fields_world_T).any(axis=1)
    assert nan.tolist() == [True, True, True, False, False, False, True, True, False, False]
    for k in np.flatnonzero(~nan):
        t = k / 10
        want = np.array([np.interp(t, t_log, t_log * 10), np.interp(t, t_log, -t_log), 20.0]) * 1e-3
        np.testing.assert_allclose(rec.fields_world_T[k], want, rtol=1e-12)
        assert rec.frame(int(k)).extra["F_x"] == pytest.approx(np.interp(t, t_log, t_log * 1e-3))
    meta = yaml.safe_load((path / "recording.yaml").read_text())["import"]
    assert meta["counts"]["nan_field"] == 5 and meta["counts"]["with_field"] == 5
    assert meta["nan_field_frames"] == [
        {"frames": [0, 2], "count": 3, "reason": "before the field log starts"},
        {"frames": [6, 7], "count": 2, "reason": "in a 0.2 s gap of the field log (> --max-gap)"},
    ]
    assert "NaN" in meta["nan_field"]
    text = describe_plan(plan)
    assert "5 frames with a field, 5 without" in text and "frames 0..2 (3): before" in text


# ---------------------------------------------------------------------------------------------
# errors


def test_bad_input_exit_2_and_no_half_recording(small_rig, tmp_path):
    imgs = _noise_images(3, 13)
    _write_seq(tmp_path / "s", "top", imgs, "png")
    _write_seq(tmp_path / "s", "side", imgs, "png")
    base = ["import", "--out", tmp_path / "rec", "--catheter", SAMPLE, "--fps", "10"]
    cams = [
        "--images",
        f"top={tmp_path / 's' / 'top_*.png'}",
        "--images",
        f"side={tmp_path / 's' / 'side_*.png'}",
    ]
    res = _cli(
        *base,
        "--rig",
        small_rig,
        "--images",
        f"top={tmp_path / 's' / 'top_*.png'}",
        "--images",
        f"front={tmp_path / 's' / 'side_*.png'}",
    )
    assert res.exit_code == 2 and "the rig has no camera(s) ['front']" in res.output
    res = _cli(*base, "--rig", SAMPLE / "rig.yaml", *cams)
    assert (
        res.exit_code == 2 and "the images are 96x64" in res.output and "is 1936x1216" in res.output
    )
    res = _cli(*base, "--rig", small_rig, *cams, "--video", "top")
    assert res.exit_code == 2 and "--video takes CAM=VALUE" in res.output
    res = _cli(*base, "--rig", small_rig, *cams, "--bayer", "top=RGGB")
    assert res.exit_code == 2 and "must be one of RG, BG, GR, GB" in res.output
    # a frame that cannot be read half way: an error, and nothing at OUT nor beside it
    (tmp_path / "s" / "side_0001.png").write_bytes(b"not a png")
    res = _cli(*base, "--rig", small_rig, *cams, "-q")
    assert res.exit_code == 2 and "image unreadable" in res.output and "side_0001.png" in res.output
    assert not (tmp_path / "rec").exists() and not list(tmp_path.glob(".rec*"))


# ---------------------------------------------------------------------------------------------
# end to end: import, then run


def _vision_tips(run: Path) -> dict[int, np.ndarray]:
    rows = list(csv.DictReader(open(run / "results.csv")))
    return {
        int(r["frame"]): np.array([float(r[f"tip_{a}_m"]) for a in "xyz"])
        for r in rows
        if r["estimator"] == "vision" and r["status"] == "ok"
    }


def test_import_then_run_tracks_the_frames(sample_frames, tmp_path):
    """The sample's renders as two lossless videos, its field as a lab CSV (mT, other column
    order) that starts only at the third frame: `cathtrack run` on the import tracks every
    frame by vision (at the renders' truth), the model only where the field is known; a
    vision-only import (no --field) tracks the same tips."""
    opts = {"qp": "0", "preset": "ultrafast"}
    for cam in ("top", "side"):
        imgs = [f[cam] for f in sample_frames]
        _encode(tmp_path / f"{cam}.mp4", imgs, "libx264", "yuvj444p", opts, full_range=True)
    B = open_recording(SAMPLE).fields_world_T[:4]
    with open(tmp_path / "coils.csv", "w") as f:
        f.write("Bz,By,Bx,time\n")
        for k in (2, 3):
            b = [float(x) * 1e3 for x in B[k]]
            f.write(f"{b[2]!r},{b[1]!r},{b[0]!r},{k * 0.1!r}\n")
    common = [
        "--rig",
        SAMPLE / "rig.yaml",
        "--catheter",
        SAMPLE,
        "--video",
        f"top={tmp_path / 'top.mp4'}",
        "--video",
        f"side={tmp_path / 'side.mp4'}",
        "--background",
        f"top={SAMPLE / 'images' / 'background_top.png'}",
        "--background",
        f"side={SAMPLE / 'images' / 'background_side.png'}",
        "-q",
    ]
    field = [
        "--field",
        tmp_path / "coils.csv",
        "--field-columns",
        "time,Bx,By,Bz",
        "--field-unit",
        "mT",
    ]
    res = _cli("import", "--out", tmp_path / "rec", *common, *field)
    assert res.exit_code == 0, res.output
    assert "2 frames with a field, 2 without" in res.output
    rec, images = _imported(tmp_path / "rec")
    assert np.isnan(rec.fields_world_T[:2]).all()
    np.testing.assert_allclose(rec.fields_world_T[2:], B[2:], rtol=1e-12)
    for k in range(4):
        for cam in ("top", "side"):
            np.testing.assert_array_equal(images[k, cam], sample_frames[k][cam])
    res = _cli("import", "--out", tmp_path / "vision_only", *common)
    assert res.exit_code == 0, res.output
    truth = np.load(SAMPLE / "truth.npz")["tip"][:4]
    tips = {}
    for name in ("rec", "vision_only"):
        run = tmp_path / f"run_{name}"
        res = _cli("run", tmp_path / name, "--out", run, "--no-mcap", "-q")
        assert res.exit_code == 0, res.output
        summary = json.loads((run / "summary.json").read_text())
        assert summary["frames"] == 4 and summary["processed"] == 4
        tips[name] = _vision_tips(run)
        assert sorted(tips[name]) == [0, 1, 2, 3]
        err_mm = [1e3 * np.linalg.norm(tips[name][k] - truth[k]) for k in range(4)]
        assert max(err_mm) < 0.1  # the vision chain's tip error on these renders
        model = {
            int(r["frame"])
            for r in csv.DictReader(open(run / "results.csv"))
            if r["estimator"].startswith("prbm") and r["status"] == "ok"
        }
        assert model == ({2, 3} if name == "rec" else set())
    for k in range(4):
        np.testing.assert_array_equal(tips["rec"][k], tips["vision_only"][k])
