"""The live session end to end on recordings/sample: a real ZeroMQ SUB receives the tips, the
field comes over UDP, and ``cathtrack run`` of the session's recording gives the same vision
tips; the bounded queue; SIGINT / SIGTERM of a real ``cathtrack live`` leave a readable MCAP."""

from __future__ import annotations

import csv
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zmq

from pipeline.config import Config
from pipeline.live.field_input import FieldReceiver, FieldSample, encode_field_message
from pipeline.live.publish import TIP_KEYS, TIP_SCHEMA, TIP_TOPIC
from pipeline.live.session import (
    CPU_STAGES,
    RECORDING_NAME,
    SUMMARY_NAME,
    TIPS_COLUMNS,
    TIPS_NAME,
    DropOldestQueue,
    LiveConfig,
    QueueClosed,
    first_frame,
    percentiles_ms,
    replay_setup,
    run_session,
)
from pipeline.live.sources import ReplaySource

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "recordings" / "sample"
B_SENT = [0.0, 0.012, -0.004]


def test_queue_drops_the_oldest_and_counts():
    q = DropOldestQueue(2)
    assert q.put((1,)) and q.put((2,))
    assert not q.put((3,)) and not q.put((4,))  # 1, then 2 made room
    assert q.dropped == 2 and list(q.dropped_items) == [1, 2] and len(q) == 2
    assert q.get(0) == (3,) and q.get(0) == (4,)
    with pytest.raises(TimeoutError):
        q.get(0.01)
    q.put((5,))
    q.close()
    assert q.get(0) == (5,)  # what is left is still handed out
    with pytest.raises(QueueClosed):
        q.get(0)
    with pytest.raises(ValueError, match="queue size"):
        DropOldestQueue(0)


def test_percentiles_against_numpy():
    ns = [5e6, 1e6, 3e6, 2e6, 4e6]
    p = percentiles_ms(ns)
    assert p["n"] == 5 and p["p50"] == 3.0 and p["max"] == 5.0
    assert p["p99"] == pytest.approx(np.percentile([5, 1, 3, 2, 4], 99))
    assert percentiles_ms([])["p50"] is None


def _subscriber(endpoint: str, got: list, done: threading.Event, ready: threading.Event):
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, TIP_TOPIC)
    sub.connect(endpoint)
    ready.set()
    try:
        while not done.is_set() or sub.poll(200):
            if sub.poll(50):
                topic, data = sub.recv_multipart()
                got.append((topic, json.loads(data)))
    finally:
        sub.close(0)
        ctx.term()


def _field_sender(port: int, stop: threading.Event):
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    while not stop.is_set():  # 200 Hz, t_ns = 0: stamped on arrival
        s = FieldSample(0, np.array(B_SENT))
        tx.sendto(encode_field_message(s, "json"), ("127.0.0.1", port))
        time.sleep(0.005)
    tx.close()


def test_replay_session_end_to_end_and_cathtrack_run_reproduces_it(tmp_path):
    src = ReplaySource(SAMPLE, rate_hz=5.0, max_frames=6)
    setup = replay_setup(src.rec)
    field_in = FieldReceiver("udp://127.0.0.1:0")
    stop_field = threading.Event()
    sender = threading.Thread(target=_field_sender, args=(field_in.port, stop_field))
    sender.start()
    got: list = []
    done, ready = threading.Event(), threading.Event()
    subs: list[threading.Thread] = []

    def on_ready(endpoints):
        assert endpoints["tip"].startswith("tcp://127.0.0.1:")
        assert endpoints["ws"].startswith("ws://127.0.0.1:")
        t = threading.Thread(target=_subscriber, args=(endpoints["tip"], got, done, ready))
        t.start()
        subs.append(t)
        assert ready.wait(5)
        time.sleep(0.3)  # the SUB's connection is up before the first tip goes out

    # the sender runs in this process and shares the GIL with the chain, which can starve it
    # for tens of ms on a loaded machine: a generous age keeps this test about the path (the
    # age rule itself is tested in test_field_input.py)
    live = LiveConfig(
        tip_endpoint="tcp://127.0.0.1:0", ws_port=0, queue_size=2, field_max_age_ms=500.0
    )
    try:
        summary = run_session(
            src, setup, Config(), live, tmp_path / "s", field_input=field_in,
            warmup=first_frame(src.rec), on_ready=on_ready, echo=lambda _m: None,
        )  # fmt: skip
    finally:
        stop_field.set()
        sender.join()
        done.set()
        for t in subs:
            t.join(10)
    out = tmp_path / "s"
    assert json.loads((out / SUMMARY_NAME).read_text()) == summary
    # accounting: every pair was processed, dropped behind, or (none here) left
    assert summary["pairs_acquired"] == 6 and summary["left_in_queue"] == 0
    assert summary["pairs_processed"] + summary["dropped_behind"] == 6
    assert summary["recorded"] == 6 and summary["record_dropped"] == 0
    assert summary["unpaired_total"] == 0 and summary["interrupted_by"] is None
    assert summary["field"]["pairs_matched"] == 6 and summary["field"]["received"] > 0
    assert summary["latency_ms"]["n"] == summary["pairs_processed"]
    # where the CPU went: every stage accounted, the chain most of it, the process at least that
    cpu = summary["cpu_ms_per_pair"]
    assert set(cpu) == set(CPU_STAGES) | {"total", "other"}
    assert cpu["chain"] > 0 and cpu["record"] > 0 and cpu["view"] >= 0 and cpu["source"] >= 0
    chain_s = cpu["chain"] * summary["pairs_processed"]
    assert cpu["total"] * summary["pairs_acquired"] >= 0.99 * chain_s
    # the tip stream: one message per processed pair, in order, in the documented schema
    assert [t for t, _ in got] == [TIP_TOPIC] * summary["pairs_processed"]
    msgs = [m for _, m in got]
    processed = [m["frame"] for m in msgs]
    assert processed == sorted(processed)
    assert sorted(processed + summary["dropped_behind_frames"]) == list(range(6))
    for m in msgs:
        assert tuple(m) == TIP_KEYS and m["schema"] == TIP_SCHEMA
        assert m["status"] == "ok" and m["reason"] == ""
        # clean synthetic frames: the chain grades them ok
        assert m["quality"] == "ok" and m["quality_reason"] == ""
        assert m["t_published_ns"] > m["t_acquired_ns"]
        assert len(m["tip_world_m"]) == 3
        if m["tip_cov_m2"] is not None:  # where the chain gives one: symmetric, PSD, 3x3
            cov = np.asarray(m["tip_cov_m2"])
            assert cov.shape == (3, 3) and np.allclose(cov, cov.T)
            assert np.all(np.linalg.eigvalsh(cov) >= -1e-18)
        assert np.linalg.norm(m["direction_world"]) == pytest.approx(1.0, abs=1e-12)
        assert np.asarray(m["theta_rad"]).shape[1] == 2
        assert len(m["joints_world_m"]) == len(m["theta_rad"]) + 1
        assert m["joints_world_m"][-1] == m["tip_world_m"]
        assert m["field_world_T"] == B_SENT and 0 <= m["field_age_ns"] <= 500e6
    # live_tips.csv (streamed, then renamed): a row per published message, the same numbers
    assert not (out / (TIPS_NAME + ".part")).exists()
    with open(out / TIPS_NAME, newline="") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == TIPS_COLUMNS and len(rows) == 1 + len(msgs)
    for r, m in zip(rows[1:], msgs, strict=True):
        assert [int(r[0]), int(r[1]), int(r[2]), r[3]] == [
            m["frame"], m["t_acquired_ns"], m["t_published_ns"], m["status"]
        ]  # fmt: skip
        assert [float(v) for v in r[5:8]] == m["tip_world_m"]
    lat = sorted((m["t_published_ns"] - m["t_acquired_ns"]) / 1e6 for m in msgs)
    assert summary["latency_ms"]["max"] == pytest.approx(lat[-1])
    # the session recording re-runs: same vision tips, bit for bit, for every processed frame
    from pipeline.run import run_recording

    run_recording(out / RECORDING_NAME, tmp_path / "run", Config(), progress=False)
    with open(tmp_path / "run" / "results.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["estimator"] == "vision"]
    assert len(rows) == 6  # the recording holds the dropped-behind pairs too
    tips = {int(r["frame"]): [float(r[f"tip_{a}_m"]) for a in "xyz"] for r in rows}
    for m in msgs:
        assert tips[m["frame"]] == m["tip_world_m"]
    # and the field the session matched is what the recording holds
    from pipeline.recording import open_recording

    rec = open_recording(out / RECORDING_NAME)
    fr = next(iter(rec))
    assert fr.field_world_T.tolist() == B_SENT and fr.extra["field_valid"] == 1.0
    assert fr.images["top"].shape == (1216, 1936)


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_leaves_the_session_mcap_closed_and_readable(tmp_path, sig, code):
    from mcap.reader import make_reader

    out = tmp_path / "s"
    cmd = [sys.executable, "-m", "pipeline.cli", "live", "--source", "replay", "-r", str(SAMPLE),
           "--rate-hz", "4", "--no-view", "--tip", "tcp://127.0.0.1:0", "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    try:
        line = proc.stdout.readline()  # printed once the sockets listen
        assert line.startswith("live: tips on"), line
        deadline = time.monotonic() + 30
        part = out / (RECORDING_NAME + ".part")
        while time.monotonic() < deadline and not (part.exists() and part.stat().st_size > 1e7):
            time.sleep(0.1)  # a few pairs recorded
        assert part.exists()
        proc.send_signal(sig)
        rest, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == code, rest
    assert not (out / (RECORDING_NAME + ".part")).exists()
    summary = json.loads((out / SUMMARY_NAME).read_text())
    assert summary["interrupted_by"] == signal.Signals(sig).name
    assert 0 < summary["recorded"] < 18
    with open(out / RECORDING_NAME, "rb") as f:
        reader = make_reader(f)
        stats = reader.get_summary().statistics
        counts = {
            ch.topic: stats.channel_message_counts.get(cid, 0)
            for cid, ch in reader.get_summary().channels.items()
        }
        n_messages = sum(1 for _ in reader.iter_messages())
    assert counts["/top/image"] == counts["/side/image"] == counts["/field"]
    assert counts["/field"] == summary["recorded"]
    assert n_messages == stats.message_count
    with open(out / TIPS_NAME, newline="") as f:
        assert len(list(csv.reader(f))) == 1 + summary["pairs_processed"]


def test_sigkill_keeps_the_published_tips(tmp_path):
    """A killed session (no handler runs) leaves ``live_tips.csv.part`` holding the tips it
    published, flushed at least every 0.5 s: every complete line parses, in frame order."""
    out = tmp_path / "s"
    cmd = [sys.executable, "-m", "pipeline.cli", "live", "--source", "replay", "-r", str(SAMPLE),
           "--rate-hz", "4", "--no-view", "--no-record", "--tip", "tcp://127.0.0.1:0",
           "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    part = out / (TIPS_NAME + ".part")
    try:
        line = proc.stdout.readline()
        assert line.startswith("live: tips on"), line
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if part.exists() and part.read_text().count("\n") >= 4:  # header + 3 tips
                break
            time.sleep(0.05)
        proc.kill()
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    assert not (out / TIPS_NAME).exists() and not (out / SUMMARY_NAME).exists()
    text = part.read_text()
    lines = text.split("\n")[:-1]  # the complete ones
    rows = list(csv.reader(lines))
    assert tuple(rows[0]) == TIPS_COLUMNS and len(rows) >= 4
    frames = [int(r[0]) for r in rows[1:]]
    assert frames == sorted(set(frames))
    for r in rows[1:]:
        assert len(r) == len(TIPS_COLUMNS) and r[3] == "ok"
        assert np.all(np.isfinite([float(v) for v in r[5:8]]))
