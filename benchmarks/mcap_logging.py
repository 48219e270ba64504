"""Logging overhead: MCAP logging per frame at default settings vs the pipeline's time per frame.

Scene: the synthetic BigMag catheter (``pipeline.carving.synthetic_catheter_scene``) in the
default rig, 1936x1216 images made from its silhouettes with a textured background and sensor
noise (JPEG sizes depend on noise), the real carver at the default voxel size, Open3D filtering
and the link fitter when those stages are importable. Per frame the logger gets what the run
loop gives it: two images and two masks (kept every ``image_every``-th frame at
``image_scale``), the carved and filtered clouds, four shapes, three scalar topics, the field
and the frame result.

Peers measured in the same run:

* ``mcap-python``: the same images and clouds (encoded by the SDK's ``encode()``) written by
  the pure-Python ``mcap`` writer with zstd chunks, with leaner shapes (line only) and scalar
  messages, so it is a lower bound for the same content: the SDK's Rust writer against it;
* ``npz``: ``numpy.savez_compressed`` of the frame's clouds and shapes (a size reference).

With ``--recording PATH`` it also times ``pipeline.run.run_recording`` end to end with the
NullLogger and with the MCAP logger on that recording.

Usage: python benchmarks/mcap_logging.py [--frames 100] [--json]
"""

from __future__ import annotations

import argparse
import io
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from calibration import Rig  # noqa: E402
from pipeline.config import Config  # noqa: E402
from pipeline.logger import topics  # noqa: E402
from pipeline.logger.mcap import McapLogger  # noqa: E402
from pipeline.types import FrameResult  # noqa: E402


def _images(masks, rng) -> list[np.ndarray]:
    out = []
    for m in masks:
        h, w = m.shape
        yy, xx = np.mgrid[0:h, 0:w]
        bg = 90 + 25 * np.sin(xx / 37.0) * np.cos(yy / 53.0)  # a textured background
        img = np.where(m, 35.0, bg) + rng.normal(0, 2.5, (h, w))  # a dark catheter, sensor noise
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return out


def _pipeline_stages(cameras, masks, cfg: Config, catheter, T_world_base):
    """Run the available stages once; return (timings_s, carved, filtered, fit)."""
    from pipeline.carving import Grid, carve

    t = {}
    c = cfg.carving
    t0 = time.perf_counter()
    cloud = carve(
        masks,
        cameras,
        Grid(np.array(c.lo_m), np.array(c.hi_m), c.voxel_m),
        rule=c.rule,
        outside=c.outside,
    )
    t["carving"] = time.perf_counter() - t0
    filtered = cloud
    try:
        from pipeline.filtering import filter_cloud

        t0 = time.perf_counter()
        filtered = filter_cloud(cloud, cfg.filtering, T_world_base=T_world_base)
        t["filtering"] = time.perf_counter() - t0
    except ImportError:
        pass
    fit = None
    try:
        from pipeline.fitting import fit_links

        t0 = time.perf_counter()
        fit = fit_links(filtered, cfg.fitting, T_world_base, catheter)
        t["fitting"] = time.perf_counter() - t0
    except (ImportError, ValueError) as e:  # a stage still being built: time the others
        print(f"fitting not timed: {type(e).__name__}: {e}", file=sys.stderr)
    return t, cloud, filtered, fit


def _log_frame(log, i, t_ns, images, masks, names, carved, filtered, joints, theta, B, truth):
    for name, img, m in zip(names, images, masks, strict=True):
        log.image(t_ns, name, img, frame_index=i)
        log.image(t_ns, name, m, kind="mask", frame_index=i)
    log.points(topics.CARVING_POINTS, t_ns, carved)
    log.points(topics.FILTER_POINTS, t_ns, filtered)
    for k, topic in enumerate(topics.SHAPE_TOPICS):
        pts = truth if topic == topics.TRUTH_SHAPE else joints + 1e-4 * k
        log.shape(topic, t_ns, pts, color=topics.SHAPE_COLORS[topic])
    tips = {"vision": joints[-1], "prbm": joints[-1] + 1e-4, "luenberger": joints[-1] - 1e-4}
    log.scalars(topics.TIP, t_ns, topics.tip_scalars(tips, joints[-1]))
    log.scalars(topics.FIT_METRICS, t_ns, topics.joint_angle_scalars(theta))
    log.scalars(topics.TIMING, t_ns, topics.timing_scalars({"carving": 0.02, "fitting": 0.002}))
    log.field(t_ns, B, index=i)
    log.result(
        t_ns,
        FrameResult(index=i, t_ns=t_ns, status="ok", tips_world=tips, truth_tip_world=joints[-1]),
    )


def _peer_mcap_python(path: Path, frames, cfg: Config, names, images, masks) -> float:
    """The same payloads through the pure-Python mcap writer (zstd): seconds in total."""
    from foxglove import messages as fm
    from mcap.writer import CompressionType, Writer

    from pipeline.logger.mcap import _identity_pose, _stamp

    t0 = time.perf_counter()
    with path.open("wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start()
        ids = {}

        def chan(topic, schema_name, encoding="protobuf", data=b""):
            if topic not in ids:
                sid = w.register_schema(
                    schema_name, "protobuf" if encoding == "protobuf" else "jsonschema", data
                )
                ids[topic] = w.register_channel(topic, encoding, sid)
            return ids[topic]

        fields = [fm.PackedElementField(name=n, offset=4 * k, type=fm.PackedElementFieldNumericType.Float32) for k, n in enumerate("xyz")]  # fmt: skip
        for i, (t_ns, carved, filtered, joints) in enumerate(frames):
            if i % cfg.logging.image_every == 0:
                s = cfg.logging.image_scale
                for name, img, m in zip(names, images, masks, strict=True):
                    h, wd = img.shape
                    small = cv2.resize(
                        img, (round(wd * s), round(h * s)), interpolation=cv2.INTER_AREA
                    )
                    _ok, buf = cv2.imencode(
                        ".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, cfg.logging.jpeg_quality]
                    )
                    msg = fm.CompressedImage(
                        timestamp=_stamp(t_ns), frame_id=name, data=buf.tobytes(), format="jpeg"
                    )
                    w.add_message(
                        chan(f"/{name}/image", "foxglove.CompressedImage"), t_ns, msg.encode(), t_ns
                    )
                    mm = cv2.resize(
                        m.astype(np.uint8) * 255,
                        (round(wd * s), round(h * s)),
                        interpolation=cv2.INTER_AREA,
                    )
                    _ok, buf = cv2.imencode(".png", mm, [cv2.IMWRITE_PNG_COMPRESSION, 1])
                    msg = fm.CompressedImage(
                        timestamp=_stamp(t_ns), frame_id=name, data=buf.tobytes(), format="png"
                    )
                    w.add_message(
                        chan(f"/{name}/mask", "foxglove.CompressedImage"), t_ns, msg.encode(), t_ns
                    )
            for topic, pts in ((topics.CARVING_POINTS, carved), (topics.FILTER_POINTS, filtered)):
                msg = fm.PointCloud(timestamp=_stamp(t_ns), frame_id="world", pose=_identity_pose(), point_stride=12,
                                    fields=fields, data=np.ascontiguousarray(pts, "<f4").tobytes())  # fmt: skip
                w.add_message(chan(topic, "foxglove.PointCloud"), t_ns, msg.encode(), t_ns)
            for topic in topics.SHAPE_TOPICS:
                line = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, pose=_identity_pose(), thickness=0.0006,
                                        points=[fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in joints])  # fmt: skip
                msg = fm.SceneUpdate(
                    entities=[
                        fm.SceneEntity(
                            timestamp=_stamp(t_ns), frame_id="world", id=topic, lines=[line]
                        )
                    ]
                )
                w.add_message(chan(topic, "foxglove.SceneUpdate"), t_ns, msg.encode(), t_ns)
            for topic in (topics.TIP, topics.FIT_METRICS, topics.TIMING, topics.FIELD):
                w.add_message(
                    chan(topic, topic, "json"),
                    t_ns,
                    json.dumps({"a": 1.0, "b": 2.0}).encode(),
                    t_ns,
                )
        w.finish()
    return time.perf_counter() - t0


def _end_to_end(recording: str, frames_cfg: Config) -> dict:
    from pipeline.logger import NullLogger
    from pipeline.run import run_recording

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, factory in (("null", lambda o, c: NullLogger()), ("mcap", None)):
            t0 = time.perf_counter()
            summary = run_recording(
                recording, Path(tmp) / name, frames_cfg, logger_factory=factory, progress=False
            )
            out[f"e2e_{name}_s"] = time.perf_counter() - t0
        n = max(1, summary["frames"])
        out["e2e_frames"] = n
        out["e2e_overhead_ratio"] = (out["e2e_mcap_s"] - out["e2e_null_s"]) / out["e2e_null_s"]
        mcap = Path(tmp) / "mcap" / "run.mcap"
        if mcap.exists():
            out["e2e_mcap_bytes_per_frame"] = mcap.stat().st_size / n
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--pipeline-frames", type=int, default=7, help="frames to time the stages on")
    ap.add_argument("--recording", default=None, help="also time run_recording end to end on it")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    from pipeline.carving import synthetic_catheter_scene
    from pipeline.simulate.catheter import bigmag_catheter

    cfg = Config()
    rig = Rig.load(ROOT / "calibration" / "rigs" / "bigmag_synthetic.yaml")
    names = list(rig.cameras)
    cameras = [rig.cameras[n] for n in names]
    scene = synthetic_catheter_scene(cameras)
    masks = [np.asarray(m, bool) for m in scene.masks]
    rng = np.random.default_rng(0)
    images = _images(masks, rng)
    T_world_base = np.array([[0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1.0]])
    catheter = bigmag_catheter()

    stage_runs = [
        _pipeline_stages(cameras, masks, cfg, catheter, T_world_base)
        for _ in range(args.pipeline_frames)
    ]
    stages = sorted(stage_runs[0][0])
    per_stage_ms = {s: 1e3 * statistics.median(r[0][s] for r in stage_runs) for s in stages}
    pipeline_ms = sum(per_stage_ms.values())
    _, carved, filtered, fit = stage_runs[-1]
    joints = (
        fit.joints_world
        if fit is not None
        else scene.centerline_world[:: max(1, len(scene.centerline_world) // 6)]
    )
    theta = fit.theta if fit is not None else np.zeros((5, 2))
    carved_pts, filt_pts = carved.points_world, filtered.points_world
    # the truth centerline as a recording gives it: 201 samples (1/4 mm)
    truth = scene.centerline_world[np.linspace(0, len(scene.centerline_world) - 1, 201).astype(int)]

    frames = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "run.mcap"
        per_frame = []
        with McapLogger(path, cfg.logging) as log:
            log.begin({"recording": "benchmark", "config": cfg.to_toml()}, {})
            for n, c in rig.cameras.items():
                log.camera(0, n, c)
            voxel = cfg.carving.voxel_m
            for i in range(args.frames):
                t_ns = 10**9 + i * 10**8
                # A moving catheter: every frame's clouds differ (a sub-voxel drift and another
                # 90 % subset), so zstd cannot fold repeated frames into nothing.
                drift = np.array([0.0, 0.0, 0.37 * voxel * i])
                c_i = carved_pts + drift
                f_i = filt_pts[rng.random(len(filt_pts)) < 0.9] + drift
                j_i = joints + drift
                before = log.overhead_s
                _log_frame(
                    log,
                    i,
                    t_ns,
                    images,
                    masks,
                    names,
                    c_i,
                    f_i,
                    j_i,
                    theta,
                    np.array([0.0, 0.01, 0.02]),
                    truth + drift,
                )
                per_frame.append(log.overhead_s - before)
                frames.append((t_ns, c_i, f_i, j_i))
            t0 = time.perf_counter()
        close_s = time.perf_counter() - t0
        size = path.stat().st_size
        peer_s = _peer_mcap_python(Path(tmp) / "peer.mcap", frames, cfg, names, images, masks)
        peer_size = (Path(tmp) / "peer.mcap").stat().st_size
        buf = io.BytesIO()
        np.savez_compressed(buf, carved=carved_pts.astype(np.float32), filtered=filt_pts.astype(np.float32),
                            joints=np.stack([joints] * 4))  # fmt: skip
        npz_bytes = buf.getbuffer().nbytes

    k = cfg.logging.image_every
    img_frames = [t for i, t in enumerate(per_frame) if i % k == 0]
    other = [t for i, t in enumerate(per_frame) if i % k != 0]
    logging_ms = 1e3 * (sum(per_frame) + close_s) / args.frames  # mean: image frames included
    res = {
        "frames": args.frames,
        "image_every": k,
        "image_scale": cfg.logging.image_scale,
        "pipeline_stages": ",".join(stages),
        **{f"pipeline_{s}_median_ms": round(v, 3) for s, v in per_stage_ms.items()},
        "pipeline_ms_per_frame": round(pipeline_ms, 3),
        "carved_points": len(carved_pts),
        "filtered_points": len(filt_pts),
        "logging_ms_per_frame": round(logging_ms, 3),
        "logging_image_frame_median_ms": round(1e3 * statistics.median(img_frames), 3),
        "logging_other_frame_median_ms": round(1e3 * statistics.median(other), 3)
        if other
        else None,
        "overhead_ratio": round(logging_ms / pipeline_ms, 4),
        "target_ratio": 0.25,
        "bytes_per_frame": round(size / args.frames),
        "peer_mcap_python_ms_per_frame": round(1e3 * peer_s / args.frames, 3),
        "sdk_vs_mcap_python_time_ratio": round(logging_ms / (1e3 * peer_s / args.frames), 3),
        "peer_mcap_python_bytes_per_frame": round(peer_size / args.frames),
        "peer_npz_clouds_bytes_per_frame": int(npz_bytes),
        "bytes_1640_frames_MB": round(size / args.frames * 1640 / 1e6, 1),
    }
    if args.recording:
        res.update(_end_to_end(args.recording, cfg))
    if not args.json:
        print(f"pipeline per frame ({res['pipeline_stages']}): {pipeline_ms:.1f} ms "
              f"({len(carved_pts)} carved, {len(filt_pts)} filtered points)")  # fmt: skip
        print(f"logging per frame: {logging_ms:.2f} ms (image frames {res['logging_image_frame_median_ms']:.2f} ms, "
              f"others {res['logging_other_frame_median_ms']:.2f} ms) = {100 * res['overhead_ratio']:.1f}% of the pipeline "
              f"(target <= 25%)")  # fmt: skip
        print(
            f"file size per frame: {res['bytes_per_frame'] / 1e3:.1f} kB ({res['bytes_1640_frames_MB']} MB for 1640 frames)"
        )
        print(f"peer mcap-python writer: {res['peer_mcap_python_ms_per_frame']:.2f} ms/frame; "
              f"SDK/peer time ratio {res['sdk_vs_mcap_python_time_ratio']:.2f}")  # fmt: skip
    print(json.dumps(res) if args.json else "")


if __name__ == "__main__":
    main()
