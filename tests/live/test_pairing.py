"""Pairing by time against hand-made time stamp lists: jitter, a lost frame, a stray image."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.live.pairing import Pairer
from pipeline.live.sources import CameraImage

MS = 1_000_000


def _im(cam: str, t_ms: float, device_ms: float | None = None) -> CameraImage:
    img = np.full((2, 2), int(t_ms) % 256, np.uint8)
    dev = None if device_ms is None else round(device_ms * MS)
    return CameraImage(cam, round(t_ms * MS), img, device_t_ns=dev)


def _run(pairer: Pairer, images: list[CameraImage]) -> list:
    out = []
    for im in images:
        out += pairer.push(im)
    return out


def test_pairs_with_jitter_and_a_lost_frame():
    # 100 Hz; the side camera arrives up to 1.5 ms late, loses its 4th frame (30 ms) and
    # delivers one stray image (46 ms) that is 6 ms from the nearest top image
    top = [0.0, 10.2, 19.9, 30.1, 40.0, 50.3]
    side = [1.1, 11.5, 20.6, 41.4, 46.0, 51.0]
    order = sorted(
        [_im("top", t) for t in top] + [_im("side", t) for t in side], key=lambda i: i.t_ns
    )
    p = Pairer(["top", "side"], tolerance_ns=3 * MS)
    pairs = _run(p, order)
    got = [(pr.t_by_camera_ns["top"] / MS, pr.t_by_camera_ns["side"] / MS) for pr in pairs]
    assert got == [(0.0, 1.1), (10.2, 11.5), (19.9, 20.6), (40.0, 41.4), (50.3, 51.0)]
    # top's 30.1 ms frame lost its partner, and side's stray 46 ms image has none
    assert p.unpaired == {"top": 1, "side": 1}
    # a pair is stamped with its earliest image; the spread is the tolerance's measure
    assert [pr.t_ns / MS for pr in pairs] == [0.0, 10.2, 19.9, 40.0, 50.3]
    assert pairs[1].spread_ns == round(11.5 * MS) - round(10.2 * MS)
    assert p.flush() == 0


def test_interleaving_order_does_not_matter():
    # all of one camera first, then the other (a backlog): the same pairs come out
    top = [_im("top", t) for t in (0.0, 10.0, 20.0)]
    side = [_im("side", t) for t in (0.5, 20.4)]
    p = Pairer(["top", "side"], tolerance_ns=2 * MS)
    pairs = _run(p, top + side)
    assert [pr.t_by_camera_ns["side"] / MS for pr in pairs] == [0.5, 20.4]
    assert p.unpaired == {"top": 1}


def test_device_clock_pairs_what_host_jitter_would_split():
    # the host saw the side image 8 ms late (network), the cameras' clocks agree (trigger)
    images = [_im("top", 0.0, device_ms=100.0), _im("side", 8.0, device_ms=100.0)]
    assert _run(Pairer(["top", "side"], 2 * MS, key="host"), images) == []
    pairs = _run(Pairer(["top", "side"], 0, key="device"), images)
    assert len(pairs) == 1 and pairs[0].spread_ns == 0 and pairs[0].t_ns == 0


def test_a_silent_camera_does_not_grow_the_backlog():
    p = Pairer(["top", "side"], 1 * MS, max_pending=3)
    _run(p, [_im("top", 10.0 * k) for k in range(10)])
    assert p.unpaired["top"] == 7 and p.flush() == 3 and p.unpaired["top"] == 10


def test_bad_input_is_refused_with_its_reason():
    p = Pairer(["top", "side"], MS)
    with pytest.raises(ValueError, match="camera 'front'"):
        p.push(_im("front", 0.0))
    p.push(_im("top", 5.0))
    with pytest.raises(ValueError, match="goes back"):
        p.push(_im("top", 4.0))
    with pytest.raises(ValueError, match="no device time stamp"):
        Pairer(["top"], 0, key="device").push(_im("top", 0.0))
    with pytest.raises(ValueError, match="distinct"):
        Pairer(["top", "top"], 0)
