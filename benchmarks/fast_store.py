"""``cathtrack run`` end to end on the PNG folder and on the fast store (issue 14's 2x target).

Run: ``.venv/bin/python benchmarks/fast_store.py [--source DIR] [--frames N] [--reps R]
[--threads N] [--one-thread] [--config C.toml] [--json]`` (``--config``: both runs with that
config, e.g. ``[tracking] warm_start = true``)

The source is a PNG recording folder (default: the 1640-frame ``helix`` of
``runs/validate_prbm/helix``; ``cathtrack simulate helix --format png --out DIR`` makes one).
Its first ``--frames`` frames (all with ``--frames 0``) are copied once into two folders under
``--work`` (default ``runs/bench_fast_store``): PNG files as the simulator writes them, and
``recording.mcap`` (RawImage + lz4). Then the run (``pipeline.run.run_recording``, what
``cathtrack run`` calls; ``--cli``: the command itself as a child process) goes over each,
alternately (PNG, fast, PNG, fast, ... so that a load change hits both), with the same
default config, run.mcap written as usual. The vision pass runs on ``--threads`` worker
threads (default ``[run] threads``: the cores; ``threads`` in the JSON); ``--one-thread`` adds
a third alternating run, the fast store on one thread (``runs["fast_1"]``, the threads' gain).
Per run: wall time and CPU time (user + system, all threads), and whether ``results.csv`` is
byte-identical between the formats (and thread counts).

``--frames 0`` (all 1640 frames of the helix): the fast copy is made once (~7 GB under
``--work``, a few minutes), then one rep took 5 minutes with ``--one-thread`` at a load of
~3.5 (PNG 89 s, fast 73 s, fast on one thread 126 s; ~2.5 minutes without ``--one-thread``).

The decode figures (median per pair, one thread, wall and CPU) of both stores are measured on
the same folders in this process, and with the vision chain's CPU time per pair (measured here
on a few decoded frames) they give the projected ratio for a faster chain: on a loaded machine a frame
costs its CPU time, ``other + chain + decode`` (``other`` = the fast run's CPU per frame less
the chain and the decode: the sequence stage, logging, the report), and PNG adds the runs'
measured difference D per frame, so ratio(c) = (other + c + decode_fast + D) /
(other + c + decode_fast).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DEFAULT_SOURCE = ROOT / "runs" / "validate_prbm" / "helix"
DEFAULT_WORK = ROOT / "runs" / "bench_fast_store"
VISION_STAGES = ("segmentation", "carving", "filtering", "fitting", "tip", "centerline", "quality")


def make_subsets(source: Path, work: Path, frames: int, fast: Path | None = None) -> dict:
    """``{"png": folder, "fast": folder}`` holding the first ``frames`` frames of ``source``
    (made once; a folder is reused when its frame count matches). All frames: ``source``
    itself is the PNG folder, and ``fast``, if given, its fast copy (same frames.csv)."""
    from pipeline.recording import open_recording
    from pipeline.recording.folder_writer import convert_recording

    src = open_recording(source, on_bad_frame="raise")
    n = len(src) if frames <= 0 else min(frames, len(src))
    out = {}
    if n == len(src) and src.image_store is None:
        out["png"] = source
    if n == len(src) and fast is not None:
        if (fast / "frames.csv").read_bytes() != (source / "frames.csv").read_bytes():
            raise ValueError(f"{fast}: its frames.csv is not that of {source}")
        out["fast"] = fast
    for fmt, image_format in (("png", "png"), ("fast", "mcap")):
        if fmt in out:
            continue
        dst = work / f"{source.name}_{n}_{fmt}"
        out[fmt] = dst
        if (dst / "recording.yaml").is_file() and len(open_recording(dst)) == n:
            continue
        convert_recording(source, dst, image_format=image_format, overwrite=True, frames=n)
    return out


def decode_ms(folder: Path, pairs: int = 20, reps: int = 3) -> tuple[float, float]:
    """Median wall and thread-CPU ms per pair of the folder reader's image decoding."""
    import cv2

    from pipeline.recording import open_recording

    cv2.setNumThreads(1)
    rec = open_recording(folder)
    n = min(pairs, len(rec))
    wall, cpu = [], []
    for _ in range(reps):
        for k in range(n):
            t0, c0 = time.perf_counter(), time.thread_time()
            rec._read_images(k, int(rec.frame_numbers[k]))
            wall.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
    return float(np.median(wall) * 1e3), float(np.median(cpu) * 1e3)


def chain_cpu_ms(folder: Path, frames: int = 8) -> float:
    """Median thread-CPU ms of today's vision chain per decoded pair (after a warm-up), on
    ``frames`` frames spread over the recording (the helix's chain costs ~24 ms at its start,
    ~32 ms on average over its 1640 frames)."""
    from pipeline.config import Config
    from pipeline.logger import NullLogger
    from pipeline.recording import open_recording
    from pipeline.vision import VisionChain

    rec = open_recording(folder)
    chain = VisionChain.from_recording(rec, Config())
    spread = np.unique(np.linspace(0, len(rec) - 1, frames + 1).round().astype(int))
    decoded = [rec.frame(int(i)) for i in spread]
    chain.process(decoded[0], NullLogger())  # numba compiles or loads its kernels
    cpu = []
    for fr in decoded[1:]:
        c0 = time.thread_time()
        chain.process(fr, NullLogger())
        cpu.append(time.thread_time() - c0)
    return float(np.median(cpu) * 1e3)


def _summary_row(out: Path, wall: float, cpu: float) -> dict:
    summary = json.loads((out / "summary.json").read_text())
    timings = summary.get("timings", {})
    vision_ms = sum(timings[s]["mean_ms"] for s in VISION_STAGES if s in timings)
    return {"wall_s": wall, "cpu_s": cpu, "frames": int(summary.get("frames", 0)),
            "vision_mean_ms": vision_ms}  # fmt: skip


def timed_run(
    recording: Path,
    out: Path,
    cli: bool,
    threads: int | None = None,
    config_path: Path | None = None,
) -> dict:
    """One ``cathtrack run`` (the default config or ``config_path``, run.mcap written): wall s, CPU s (user + system,
    every thread), the vision stages' mean ms from its summary.json.

    In this process (``pipeline.run.run_recording``, what the command calls) unless ``cli``:
    numba's kernels are then compiled or loaded once for all runs, and a kernel recompiled
    because someone edited it does not land on one format only. ``cli``: the command as a
    child process (its CPU from ``wait4``), start-up included.
    """
    shutil.rmtree(out, ignore_errors=True)
    if not cli:
        from pipeline.config import Config
        from pipeline.run import run_recording

        r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        config = Config() if config_path is None else Config.load(config_path)
        run_recording(recording, out, config, progress=False, threads=threads)
        wall = time.perf_counter() - t0
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
        return _summary_row(out, wall, cpu)
    cmd = [
        str(ROOT / ".venv" / "bin" / "cathtrack"),
        "run",
        str(recording),
        "--out",
        str(out),
        "-q",
        *([] if threads is None else ["--threads", str(threads)]),
        *([] if config_path is None else ["--config", str(config_path)]),
    ]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
    _pid, status, ru = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(status)
    if code not in (0, 1):  # 1: some frames dropped, still a run
        raise RuntimeError(f"{' '.join(cmd)} failed ({code}): {err[-2000:]}")
    return _summary_row(out, wall, ru.ru_utime + ru.ru_stime)


def bench(
    source: Path,
    work: Path,
    frames: int,
    reps: int,
    cli: bool = False,
    fast: Path | None = None,
    threads: int | None = None,
    one_thread: bool = False,
    config_path: Path | None = None,
) -> dict:
    from pipeline.config import Config
    from pipeline.run import vision_threads

    work.mkdir(parents=True, exist_ok=True)
    folders = make_subsets(source, work, frames, fast)
    dec = {fmt: decode_ms(folder) for fmt, folder in folders.items()}
    chain_ms = chain_cpu_ms(folders["fast"])  # also compiles the kernels before the runs
    kinds = {"png": ("png", threads), "fast": ("fast", threads)}
    if one_thread:
        kinds["fast_1"] = ("fast", 1)
    runs: dict[str, list[dict]] = {k: [] for k in kinds}
    load = [os.getloadavg()]
    for _ in range(reps):
        for kind, (fmt, n_threads) in kinds.items():  # alternated: a load change hits all
            runs[kind].append(
                timed_run(folders[fmt], work / f"run_{kind}", cli, n_threads, config_path)
            )
            load.append(os.getloadavg())
    csvs = {k: (work / f"run_{k}" / "results.csv").read_bytes() for k in kinds}
    same = csvs["png"] == csvs["fast"]
    n = runs["png"][0]["frames"]
    med = {
        fmt: {
            k: float(np.median([r[k] for r in rs])) for k in ("wall_s", "cpu_s", "vision_mean_ms")
        }
        for fmt, rs in runs.items()
    }
    res = {
        "source": str(source),
        "frames": n,
        "reps": reps,
        "in_process": not cli,
        "config": None if config_path is None else str(config_path),
        "threads": vision_threads(
            Config() if config_path is None else Config.load(config_path), threads
        ),
        "load_average": list(os.getloadavg()),
        "load_average_1min_median": float(np.median([x[0] for x in load])),
        "decode_ms_pair_png": dec["png"][0],
        "decode_cpu_ms_pair_png": dec["png"][1],
        "decode_ms_pair_fast": dec["fast"][0],
        "decode_cpu_ms_pair_fast": dec["fast"][1],
        "runs": runs,
        "wall_s_png": med["png"]["wall_s"],
        "wall_s_fast": med["fast"]["wall_s"],
        "cpu_s_png": med["png"]["cpu_s"],
        "cpu_s_fast": med["fast"]["cpu_s"],
        "speedup_wall": med["png"]["wall_s"] / med["fast"]["wall_s"],
        "speedup_cpu": med["png"]["cpu_s"] / med["fast"]["cpu_s"],
        "results_identical": bool(same),
    }
    if one_thread:
        res["wall_s_fast_1thread"] = med["fast_1"]["wall_s"]
        res["cpu_s_fast_1thread"] = med["fast_1"]["cpu_s"]
        res["speedup_wall_threads"] = med["fast_1"]["wall_s"] / med["fast"]["wall_s"]
        res["results_identical_threads"] = bool(csvs["fast_1"] == csvs["fast"])
    # the projection (module docstring), in CPU ms per frame; the PNG decoding's extra cost is
    # the runs' own difference (the decode figures above are taken at another moment's load)
    cpu_fast_ms = 1e3 * med["fast"]["cpu_s"] / n
    cpu_png_ms = 1e3 * med["png"]["cpu_s"] / n
    other = cpu_fast_ms - chain_ms - dec["fast"][1]
    res["cpu_ms_frame_fast"] = cpu_fast_ms
    res["cpu_ms_frame_png"] = cpu_png_ms
    res["chain_ms_frame"] = chain_ms  # CPU, this process
    res["vision_wall_ms_frame_run"] = med["fast"]["vision_mean_ms"]  # the run's summary.json
    res["other_cpu_ms_frame"] = other
    for c in (chain_ms, 30.0, 15.0):
        key = "today" if c is chain_ms else f"{c:.0f}ms"
        fast_ms = other + c + dec["fast"][1]
        res[f"projected_speedup_chain_{key}"] = (fast_ms + cpu_png_ms - cpu_fast_ms) / fast_ms
    return res


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", type=Path, default=DEFAULT_SOURCE, help="PNG recording folder")
    ap.add_argument("--frames", type=int, default=200, help="first N frames (0: all)")
    ap.add_argument("--reps", type=int, default=1, help="runs per format")
    ap.add_argument("--work", type=Path, default=DEFAULT_WORK, help="folder for copies and runs")
    ap.add_argument("--fast", type=Path, default=None, help="with --frames 0: its fast copy")
    ap.add_argument("--cli", action="store_true", help="runs as child processes (start-up in)")
    ap.add_argument("--threads", type=int, default=None, help="vision threads (default: cores)")
    ap.add_argument("--one-thread", action="store_true", help="also the fast store on 1 thread")
    ap.add_argument("--config", type=Path, default=None, help="config TOML of both runs")
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    args = ap.parse_args(argv)
    if not (args.source / "recording.yaml").is_file():
        sys.exit(
            f"error: {args.source}: no recording (make one: cathtrack simulate helix "
            f"--format png --out {args.source})"
        )
    r = bench(args.source, args.work, args.frames, args.reps, args.cli, args.fast, args.threads,
              args.one_thread, args.config)  # fmt: skip
    print(f"{r['frames']} frames of {args.source.name}, {r['reps']} run(s) per format, "
          f"{r['threads']} vision thread(s), load average {r['load_average'][0]:.1f} (median "
          f"over the runs {r['load_average_1min_median']:.1f})")  # fmt: skip
    print(f"decode per pair (wall / CPU ms): PNG {r['decode_ms_pair_png']:.1f} / "
          f"{r['decode_cpu_ms_pair_png']:.1f}, fast {r['decode_ms_pair_fast']:.1f} / "
          f"{r['decode_cpu_ms_pair_fast']:.1f}")  # fmt: skip
    print(f"cathtrack run: PNG {r['wall_s_png']:.1f} s wall / {r['cpu_s_png']:.1f} s CPU, "
          f"fast {r['wall_s_fast']:.1f} s / {r['cpu_s_fast']:.1f} s: {r['speedup_wall']:.2f}x "
          f"wall, {r['speedup_cpu']:.2f}x CPU; results.csv "
          f"{'identical' if r['results_identical'] else 'DIFFERENT'}")  # fmt: skip
    print(f"per frame CPU ms: chain {r['chain_ms_frame']:.1f}, other {r['other_cpu_ms_frame']:.1f};"
          f" projected speedup with today's chain {r['projected_speedup_chain_today']:.2f}x, "
          f"30 ms {r['projected_speedup_chain_30ms']:.2f}x, "
          f"15 ms {r['projected_speedup_chain_15ms']:.2f}x")  # fmt: skip
    if args.one_thread:
        print(f"fast store on 1 thread: {r['wall_s_fast_1thread']:.1f} s wall / "
              f"{r['cpu_s_fast_1thread']:.1f} s CPU: {r['threads']} threads "
              f"{r['speedup_wall_threads']:.2f}x wall; results.csv "
              f"{'identical' if r['results_identical_threads'] else 'DIFFERENT'}")  # fmt: skip
    if args.json:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
