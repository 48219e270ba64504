"""Per-stage and whole-frame times of the vision chain on the sample recording.

Stages: segmentation (OpenCV), carving (C++), filtering and fitting (NumPy/SciPy, numba), as
:class:`pipeline.vision.VisionChain` (the chain ``cathtrack run`` runs) composes them, then the refinement from the silhouettes (tip and
centerline, timed apart: the issue's target counts the first four), on decoded 1936x1216 image pairs held in memory and, for
the whole frame, also with PNG decoding; two untimed warm-up frames first (numba compiles or
loads its kernels on first call). Peers measured in the same run:

* segmentation vs a straightforward NumPy background difference + threshold + OpenCV
  components on the full image (no ROI, no half-contrast edges);
* filtering vs Open3D's statistical outlier removal + DBSCAN alone (no tube trimming);
* fitting vs the thesis' published algorithm (``fit_links_thesis``).

Prints medians and ratios; ``--json`` prints one flat JSON object as the last line.
Target (issue 5): segmentation + carving + filtering + fitting >= 50 frames/s on one core.

Example: .venv/bin/python benchmarks/pipeline.py --frames 20 --json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from pipeline.config import Config
from pipeline.fitting import fit_links_thesis
from pipeline.recording import open_recording
from pipeline.vision import VisionChain

ROOT = Path(__file__).resolve().parents[1]


def _median_ms(xs) -> float:
    return float(1e3 * np.median(xs))


def _numpy_segment(img: np.ndarray, bg: np.ndarray, thr: float) -> np.ndarray:
    d = np.abs(img.astype(np.int16) - bg.astype(np.int16)).astype(np.uint8)
    m = (d > thr).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return m.astype(bool)
    return lab == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", default=str(ROOT / "recordings" / "sample"))
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=3, help="timed passes over the frames")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    cv2.setNumThreads(1)
    cfg = Config()
    cfg = cfg.model_copy(update={"carving": cfg.carving.model_copy(update={"threads": 1})})
    rec = open_recording(args.recording)
    vc = VisionChain.from_recording(rec, cfg)  # the chain `cathtrack run` runs
    bg = vc.background
    frames = []
    t_decode = []
    for fr in rec:
        if fr.status != "ok":
            continue
        frames.append(fr)
        if len(frames) >= args.frames:
            break
    # PNG decoding cost, measured on the files themselves
    img_dir = Path(args.recording) / "images"
    for fr in frames:
        t0 = time.perf_counter()
        for cam in rec.cameras:
            p = img_dir / f"{fr.index:06d}_{cam}.png"
            if p.is_file():
                cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        t_decode.append(time.perf_counter() - t0)

    def chain(fr):
        """The vision chain of ``cathtrack run`` on one frame: its trace, stage times, wall."""
        t0 = time.perf_counter()
        out, trace = vc.trace(fr)
        wall = time.perf_counter() - t0
        if trace is None:
            raise SystemExit(f"frame {fr.index} dropped: {out.reason}")
        return trace, out.timings_s, wall

    # warm-up, untimed: the numba kernels compile (or load from their cache) on first call
    for fr in frames[:2]:
        chain(fr)

    T = {
        k: []
        for k in ("segmentation", "carving", "filtering", "fitting", "frame", "refinement", "full")
    }
    peers = {"seg_numpy": [], "filter_o3d_only": [], "fit_thesis": []}
    n_points = []
    for _ in range(args.repeat):
        for fr in frames:
            trace, ts, wall = chain(fr)
            cloud, filt, fit = trace.carved, trace.filtered, trace.fit
            stages = ("segmentation", "carving", "filtering", "fitting")
            for k in stages:
                T[k].append(ts.get(k, 0.0))
            T["frame"].append(sum(ts.get(k, 0.0) for k in stages))
            T["refinement"].append(ts.get("tip", 0.0) + ts.get("centerline", 0.0))
            T["full"].append(wall)
            n_points.append(len(cloud))
            # peers
            bgf = bg.for_frame(fr)
            t0 = time.perf_counter()
            for cam in rec.cameras:
                _numpy_segment(fr.images[cam], bgf[cam], cfg.segmentation.threshold)
            peers["seg_numpy"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points_world))
            pcd, _ = pcd.remove_statistical_outlier(
                cfg.filtering.outlier_neighbors, cfg.filtering.outlier_std_ratio
            )
            pcd.cluster_dbscan(cfg.filtering.cluster_eps_m, cfg.filtering.cluster_min_points)
            peers["filter_o3d_only"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            try:
                fit_links_thesis(
                    filt.points_world, fit.theta.shape[0], rec.catheter.length_m, rec.T_world_base
                )
            except ValueError:
                pass
            peers["fit_thesis"].append(time.perf_counter() - t0)

    res = {f"{k}_median_ms": _median_ms(v) for k, v in T.items()}
    res["png_decode_pair_median_ms"] = _median_ms(t_decode) if t_decode else float("nan")
    res["frame_with_png_median_ms"] = res["frame_median_ms"] + res["png_decode_pair_median_ms"]
    res["frames_per_s_decoded"] = 1e3 / res["frame_median_ms"]
    res["frames_per_s_with_png"] = 1e3 / res["frame_with_png_median_ms"]
    res["target_frames_per_s"] = 50.0
    res["target_met"] = bool(res["frames_per_s_decoded"] >= 50.0)
    res["frames_per_s_full_decoded"] = 1e3 / res["full_median_ms"]
    for k, v in peers.items():
        res[f"peer_{k}_median_ms"] = _median_ms(v)
    res["ratio_seg_ours_over_numpy"] = (
        res["segmentation_median_ms"] / res["peer_seg_numpy_median_ms"]
    )
    res["ratio_filter_ours_over_o3d_only"] = (
        res["filtering_median_ms"] / res["peer_filter_o3d_only_median_ms"]
    )
    res["ratio_fit_ours_over_thesis"] = res["fitting_median_ms"] / res["peer_fit_thesis_median_ms"]
    res["carved_points_median"] = float(np.median(n_points))
    res["frames"] = len(frames)
    res["image_size"] = (
        "x".join(map(str, frames[0].images[rec.cameras[0]].shape[1::-1])) if frames else ""
    )

    print(
        f"vision chain on {len(frames)} frames of {args.recording} ({res['image_size']}), one thread"
    )
    for k in ("segmentation", "carving", "filtering", "fitting", "frame"):
        print(f"  {k:13s} {res[f'{k}_median_ms']:8.2f} ms")
    print(
        f"  + refinement  {res['refinement_median_ms']:8.2f} ms (tip and centerline from the silhouettes)"
    )
    print(
        f"  full frame    {res['full_median_ms']:8.2f} ms ({res['frames_per_s_full_decoded']:.1f} frames/s decoded)"
    )
    print(f"  png decode    {res['png_decode_pair_median_ms']:8.2f} ms per pair")
    print(
        f"  frames/s: {res['frames_per_s_decoded']:.1f} decoded, {res['frames_per_s_with_png']:.1f} with PNG (target 50)"
    )
    print(
        f"  peers: segmentation NumPy {res['peer_seg_numpy_median_ms']:.2f} ms (ours/peer {res['ratio_seg_ours_over_numpy']:.2f}), "
        f"Open3D SOR+DBSCAN {res['peer_filter_o3d_only_median_ms']:.2f} ms ({res['ratio_filter_ours_over_o3d_only']:.2f}), "
        f"thesis fit {res['peer_fit_thesis_median_ms']:.2f} ms ({res['ratio_fit_ours_over_thesis']:.2f})"
    )
    if args.json:
        print(json.dumps(res))


if __name__ == "__main__":
    main()
