"""Live replay of a 1936x1216 recording at 30 and 60 frames/s: latency and drops, and the chain
per decoded frame.

A simulated helix of consecutive 1936x1216 pairs (``cathtrack simulate helix``, 10 Hz, cached
in ``runs/bench_live_helix``; or ``--recording``) is decoded into memory first (a camera
delivers raw buffers; PNG decoding is not part of the live path) and replayed in a loop at a
fixed rate, forwards then backwards (one continuous motion, as a camera sees it), through
:func:`pipeline.live.session.run_session` with its default queue of 2 pairs: the acquisition
thread stamps each pair with the host clock when it is released, the main thread runs the
vision chain (``pipeline.vision.VisionChain``) and publishes the tip on a real ZeroMQ PUB
socket; latency is publication minus acquisition. The Foxglove view and the session recording
are off in those (``--record`` turns the recording on); a third session at 60 fps runs with
both on, as ``cathtrack live`` does by default (``--no-full-io`` skips it). Every session
reports its CPU per pair by stage (``cpu_ms_per_pair`` of live_summary.json: source, pairing
and field, queueing, chain, publishing, view, recorder, the process in total): what a frame
costs outside the chain.

``chain_ms_full``: the chain (segmentation, carving, filtering, fitting, refinement) per decoded
pair, median over the recording, one thread, measured in the same run. ``chain_ms_roi``: the
same with frame-to-frame tracking (``[tracking] warm_start``: segmentation in the last
silhouettes' boxes, refinement from the last shape, no carving or cloud fit), or with the config
``--roi-config C.toml``, on one thread (``camera_threads = 1``). The sessions run the tracking
chain as ``cathtrack live`` does, its second camera on a thread of its own
(``chain_ms_roi_camera_threads``: that chain's wall time, measured the same way).

``model_*_latency_ms_<rate>fps`` / ``model_drop_fraction_<rate>fps``: the replay modelled on the
tracking chain's per-pair CPU times (each pair on a core of its own, the session's queue of 2):
what an idle machine would give, next to the sessions' wall-clock figures, which on a shared
machine include waiting for a core (the load average is printed with them).

Each session is 12 s (``--seconds``): its first pair has no track and runs the full chain, so
the max latency is the session's start, and a much shorter session's p99 is that start too.

Targets (issue 15): no drops at 30 fps; at 60 fps p99 latency <= 20 ms and drops <= 1 %.

Example: .venv/bin/python benchmarks/live.py --seconds 12 --json
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from collections import deque
from pathlib import Path

import numpy as np

from pipeline.config import Config
from pipeline.live.session import LiveConfig, first_frame, replay_setup, run_session
from pipeline.live.sources import ReplaySource
from pipeline.logger import NullLogger
from pipeline.vision import VisionChain

ROOT = Path(__file__).resolve().parents[1]


def chain_ms(
    chain, frames, repeats: int, per_frame: list | None = None, full: list | None = None
) -> tuple[float, float]:
    """Median wall and CPU (this thread) ms of ``chain.process`` over the decoded frames, after
    two untimed warm-up frames, the passes forwards and backwards as the sessions replay them.
    On a shared machine the wall time includes waiting for a core. ``per_frame`` receives
    every frame's CPU ms, ``full`` whether it ran the full chain (not tracked). On one core, as
    issue 15's target and benchmarks/pipeline.py measure it: OpenCV's own thread pool off."""
    import cv2

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        return _chain_ms(chain, frames, repeats, per_frame, full)
    finally:
        cv2.setNumThreads(threads)  # the sessions run as `cathtrack live` does


def _chain_ms(chain, frames, repeats, per_frame, full):
    for fr in frames[:2]:  # the first frame runs the full chain, the second fills the caches
        chain.process(fr, NullLogger())
    wall, cpu = [], []
    for k in range(repeats):
        for fr in frames if k % 2 == 0 else frames[::-1]:
            t0, c0 = time.perf_counter(), time.thread_time()
            v = chain.process(fr, NullLogger())
            wall.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
            if full is not None:
                full.append("warm_start" not in v.metrics)
    if per_frame is not None:
        per_frame.extend(1e3 * c for c in cpu)
    return float(1e3 * np.median(wall)), float(1e3 * np.median(cpu))


def modelled_latency_ms(cpu_ms, rate_hz: float, queue_size: int = 2) -> tuple[float, float, float]:
    """(p50, p99, drop fraction) of a replay at ``rate_hz`` if every pair took its measured CPU
    time on a core of its own: pairs every 1/rate, one chain, the session's drop-oldest queue.
    What an idle machine would give (wall latency on a shared one includes waiting for a
    core); the sessions below measure the real thing."""
    period, n = 1e3 / rate_hz, len(cpu_ms)
    arrivals = np.arange(n) * period
    t_free, waiting, lat, dropped, i = 0.0, deque(), [], 0, 0
    while i < n or waiting:
        if not waiting and arrivals[i] > t_free:
            t_free = arrivals[i]  # idle until the next pair
        while i < n and arrivals[i] <= t_free:
            waiting.append(i)
            i += 1
            if len(waiting) > queue_size:
                waiting.popleft()
                dropped += 1
        m = waiting.popleft()
        t_free = max(t_free, arrivals[m]) + cpu_ms[m]
        lat.append(t_free - arrivals[m])
    return float(np.percentile(lat, 50)), float(np.percentile(lat, 99)), dropped / n


def session_at(
    recording: Path,
    rate_hz: float,
    seconds: float,
    chain,
    setup,
    record: bool,
    view=False,
    compression: str = "lz4",
):
    n = max(1, round(rate_hz * seconds))
    # bounce: forwards, then backwards, ... one continuous motion (a jump back to the first
    # frame at each pass would lose the track, which a camera's stream does not do)
    src = ReplaySource(
        recording, rate_hz=rate_hz, loop=10_000, max_frames=n, preload=True, bounce=True
    )
    live = LiveConfig(
        tip_endpoint="tcp://127.0.0.1:0",
        ws_port=0 if view else None,
        record=record,
        record_compression=compression,
    )
    with tempfile.TemporaryDirectory(prefix="cathtrack-bench-live-") as tmp:
        s = run_session(src, setup, Config(), live, tmp, chain=chain, echo=lambda _m: None)
    src.close()
    return s


def _cpu_keys(res: dict, s: dict, tag: str) -> None:
    """A session's CPU per pair by stage (live_summary.json ``cpu_ms_per_pair``): printed, and
    kept as ``cpu_ms_pair_<stage>_<tag>``."""
    cpu = s["cpu_ms_per_pair"]
    parts = ", ".join(f"{k} {v:.2f}" for k, v in cpu.items() if v is not None)
    print(f"  CPU ms per pair: {parts}; the process used {s['process_cpu_cores']:.2f} cores")
    for k, v in cpu.items():
        res[f"cpu_ms_pair_{k}_{tag}"] = v
    res[f"process_cpu_cores_{tag}"] = s["process_cpu_cores"]


def _helix(path: Path, frames: int = 60) -> Path:
    """A short helix of consecutive frames (simulated once, then reused)."""
    if not (path / "recording.yaml").is_file():
        from pipeline.simulate.scenarios import simulate

        simulate("helix", path, frames=frames, every=1, seed=1, workers=1, overwrite=True)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--recording", type=Path, default=None, help="default: a simulated helix")
    # 12 s: a session's first pair has no track yet and runs the full chain (~22 ms), and the
    # pairs behind it wait; over 4 s (240 pairs at 60 fps) those few are the p99 itself
    ap.add_argument("--seconds", type=float, default=12.0, help="replay length per rate")
    ap.add_argument("--repeats", type=int, default=2, help="passes over the recording (chain)")
    ap.add_argument("--roi-config", type=Path, default=None, help="a config enabling the ROI")
    ap.add_argument("--record", action="store_true", help="write session.mcap as well")
    ap.add_argument(
        "--no-full-io",
        action="store_true",
        help="skip the 60 fps session with the recording and the Foxglove view on",
    )
    ap.add_argument(
        "--record-compression",
        default="lz4",
        help="the recording's chunk compression in the recording + view session (lz4, zstd, none)",
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object last")
    args = ap.parse_args()
    if args.recording is None:
        args.recording = _helix(ROOT / "runs" / "bench_live_helix")

    src = ReplaySource(args.recording, preload=True)
    frames = src.preloaded
    w, h = frames[0].images[src.cameras[0]].shape[::-1]
    setup = replay_setup(src.rec)
    config = Config()
    chain = VisionChain.from_recording(src.rec, config)
    chain.process(first_frame(src.rec), NullLogger())  # numba compiles or loads its kernels
    full_ms, full_cpu = chain_ms(chain, frames, args.repeats)
    roi_config = Config.load(args.roi_config) if args.roi_config is not None else Config()
    if args.roi_config is None:
        roi_config.tracking.warm_start = True
    # one core, as issue 15's target: the second camera on the calling thread too
    one_core = roi_config.model_copy(deep=True)
    one_core.tracking.camera_threads = 1
    roi_chain = VisionChain.from_recording(src.rec, one_core)
    roi_per_frame: list[float] = []
    roi_full: list[bool] = []
    roi_ms, roi_cpu = chain_ms(roi_chain, frames, args.repeats, roi_per_frame, roi_full)
    # the sessions run the live chain: its cameras on [tracking] camera_threads threads
    chain = VisionChain.from_recording(src.rec, roi_config)
    chain.process(first_frame(src.rec), NullLogger())
    threads_ms, _ = chain_ms(chain, frames, args.repeats)
    print(f"{args.recording.name}: {len(frames)} decoded {w}x{h} pairs")
    print(
        f"chain per decoded pair: full {full_ms:.1f} ms (CPU {full_cpu:.1f}), "
        f"tracking {roi_ms:.1f} ms (CPU {roi_cpu:.1f}), ratio {full_ms / roi_ms:.2f}"
    )
    load = Path("/proc/loadavg").read_text().split()[0] if Path("/proc/loadavg").exists() else "?"
    print(f"load average {load} on {os.cpu_count()} cores")

    res: dict = {"image_w": int(w), "image_h": int(h), "chain_ms_full": full_ms}
    res.update({"chain_ms_roi": roi_ms, "chain_cpu_ms_full": full_cpu, "chain_cpu_ms_roi": roi_cpu})
    res["load_average"] = float(load) if load != "?" else None
    res["chain_cpu_ms_roi_p99"] = float(np.percentile(roi_per_frame, 99))
    res["chain_roi_full_frames"] = int(sum(roi_full))  # of len(roi_full) tracked-chain calls
    res["chain_ms_roi_camera_threads"] = threads_ms
    print(
        f"tracking chain with its cameras on {roi_config.tracking.camera_threads} threads "
        f"(as the sessions run it): {threads_ms:.1f} ms wall"
    )
    for rate in (30, 60):
        p50, p99, drop = modelled_latency_ms(roi_per_frame, rate)
        res[f"model_p50_latency_ms_{rate}fps"], res[f"model_p99_latency_ms_{rate}fps"] = p50, p99
        res[f"model_drop_fraction_{rate}fps"] = drop
    print(
        f"tracking chain CPU p99 {res['chain_cpu_ms_roi_p99']:.1f} ms, "
        f"{res['chain_roi_full_frames']} of {len(roi_full)} pairs ran the full chain; modelled on its CPU "
        f"(a core of its own): 60 fps latency p50 {res['model_p50_latency_ms_60fps']:.1f} / "
        f"p99 {res['model_p99_latency_ms_60fps']:.1f} ms, "
        f"{100 * res['model_drop_fraction_60fps']:.1f} % dropped"
    )
    for rate in (30, 60):
        s = session_at(args.recording, rate, args.seconds, chain, setup, args.record)
        lat = s["latency_ms"]
        print(
            f"{rate} fps: {s['pairs_acquired']} pairs, {s['pairs_processed']} processed, "
            f"{s['dropped_behind']} dropped behind ({100 * s['dropped_behind_fraction']:.1f} %), "
            f"latency p50 {lat['p50']:.1f} / p99 {lat['p99']:.1f} / max {lat['max']:.1f} ms, "
            f"chain p50 {s['chain_ms']['p50']:.1f} ms, queue wait p50 "
            f"{s['queue_wait_ms']['p50']:.1f} ms, publish p50 {s['publish_ms']['p50']:.3f} ms"
            + (f", {s['record_dropped']} not recorded" if args.record else "")
        )
        res[f"pairs_{rate}fps"] = s["pairs_acquired"]
        res[f"drops_{rate}fps"] = s["dropped_behind"] + s["unpaired_total"]
        res[f"drop_fraction_{rate}fps"] = s["dropped_behind_fraction"]
        res[f"p50_latency_ms_{rate}fps"] = lat["p50"]
        res[f"p99_latency_ms_{rate}fps"] = lat["p99"]
        res[f"max_latency_ms_{rate}fps"] = lat["max"]
        res[f"chain_ms_{rate}fps"] = s["chain_ms"]["p50"]
        res[f"queue_wait_ms_{rate}fps"] = s["queue_wait_ms"]["p50"]
        res[f"publish_ms_{rate}fps"] = s["publish_ms"]["p50"]
        _cpu_keys(res, s, f"{rate}fps")
    if not args.no_full_io:
        # as `cathtrack live` runs by default: session.mcap (lz4) and the Foxglove view on
        s = session_at(
            args.recording, 60, args.seconds, chain, setup, True, True, args.record_compression
        )
        lat = s["latency_ms"]
        print(
            f"60 fps, recording ({args.record_compression}) + view: {s['pairs_acquired']} pairs, {s['dropped_behind']} "
            f"dropped behind ({100 * s['dropped_behind_fraction']:.1f} %), latency p50 "
            f"{lat['p50']:.1f} / p99 {lat['p99']:.1f} ms, {s['recorded']} recorded, "
            f"{s['record_dropped']} not recorded"
        )
        tag = "60fps_record_view"
        res[f"drop_fraction_{tag}"] = s["dropped_behind_fraction"]
        res[f"p50_latency_ms_{tag}"] = lat["p50"]
        res[f"p99_latency_ms_{tag}"] = lat["p99"]
        res[f"record_dropped_{tag}"] = s["record_dropped"]
        res[f"recorded_{tag}"] = s["recorded"]
        _cpu_keys(res, s, tag)
    met = {
        "no_drops_30fps": res["drops_30fps"] == 0,
        "p99_20ms_60fps": res["p99_latency_ms_60fps"] <= 20.0,
        "drops_1pct_60fps": res["drop_fraction_60fps"] <= 0.01,
    }
    print("targets: " + ", ".join(f"{k} {'met' if v else 'missed'}" for k, v in met.items()))
    if args.json:
        print(json.dumps({**res, **{f"target_{k}": v for k, v in met.items()}}))


if __name__ == "__main__":
    main()
