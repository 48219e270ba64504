"""The session recorder in a child process (pipeline/live/record.py ProcessRecorder): the same
recording as the in-process writer, and a readable one when the session process dies."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.live.record import ProcessRecorder, SessionRecorder
from pipeline.live.session import replay_setup
from pipeline.recording import open_recording

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "recordings" / "sample"


def _kwargs(rec):
    setup = replay_setup(rec)
    return dict(
        name="t", rig=setup.rig, cameras=setup.cameras, catheter=setup.catheter,
        T_world_base=setup.T_world_base, frame_rate_hz=setup.frame_rate_hz,
        backgrounds=setup.backgrounds,
    )  # fmt: skip


def _read(path: Path):
    rec = open_recording(path)
    return [(fr.index, fr.t_ns, {c: im.copy() for c, im in fr.images.items()}) for fr in rec]


def test_the_recorder_process_writes_what_the_thread_writes(tmp_path):
    rec = open_recording(SAMPLE)
    frames = [fr for _, fr in zip(range(3), rec, strict=False)]
    out = {}
    for kind in (SessionRecorder, ProcessRecorder):
        path = tmp_path / kind.__name__ / "session.mcap"
        r = kind(path, **_kwargs(rec))
        for fr in frames:
            assert r.submit(fr, True, 0)
        r.close()
        assert r.written == 3 and r.dropped == 0 and r.cpu_s > 0
        out[kind] = _read(path)
    a, b = out[SessionRecorder], out[ProcessRecorder]
    assert [x[:2] for x in a] == [x[:2] for x in b] == [(f.index, f.t_ns) for f in frames]
    for (_, _, ia), (_, _, ib), fr in zip(a, b, frames, strict=True):
        for cam in fr.images:
            np.testing.assert_array_equal(ib[cam], ia[cam])
            np.testing.assert_array_equal(ib[cam], fr.images[cam])
    with pytest.raises(ValueError, match="compression"):
        ProcessRecorder(tmp_path / "bad" / "session.mcap", compression="gzip", **_kwargs(rec))


CHILD = """
import sys, time
from pipeline.live.record import ProcessRecorder
from pipeline.recording import open_recording
from tests.live.test_record import _kwargs
rec = open_recording(sys.argv[1])
r = ProcessRecorder(sys.argv[2], **_kwargs(rec))
for _, fr in zip(range(2), rec):
    r.submit(fr, True, 0)
print("submitted", flush=True)
time.sleep(60)
"""


def test_a_killed_session_leaves_its_recording_readable(tmp_path):
    """SIGKILL of the session process ends the pipe: the child closes the file itself."""
    path = tmp_path / "session.mcap"
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(SAMPLE), str(path)],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert proc.stdout.readline().strip() == "submitted"
        time.sleep(1.0)  # the pairs reach the child
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 30
        while not path.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
    finally:
        if proc.poll() is None:
            proc.kill()
    got = _read(path)
    first = [fr.index for _, fr in zip(range(2), open_recording(SAMPLE), strict=False)]
    assert [i for i, _, _ in got] == first
