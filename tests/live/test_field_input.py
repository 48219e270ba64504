"""Field in: the documented messages, matching by time and age, real UDP and ZeroMQ sockets."""

from __future__ import annotations

import json
import socket
import time

import numpy as np
import pytest
import zmq

from pipeline.live.field_input import (
    STRUCT_BF,
    FieldBuffer,
    FieldReceiver,
    FieldSample,
    decode_field_message,
    encode_field_message,
    parse_endpoint,
)

MS = 1_000_000


def test_json_and_struct_messages_decode_to_the_documented_values():
    js = b'{"t_ns": 123, "B_world_T": [0.01, -0.02, 0.003], "F_world_N": [0, 0, 1e-3]}'
    s = decode_field_message(js)
    assert s.t_ns == 123 and s.B_world_T.tolist() == [0.01, -0.02, 0.003]
    assert s.F_world_N.tolist() == [0.0, 0.0, 1e-3]
    raw = STRUCT_BF.pack(456, 0.01, -0.02, 0.003, 0.0, 0.0, 1e-3)
    assert len(raw) == 56
    b = decode_field_message(raw)
    assert b.t_ns == 456 and b.B_world_T.tolist() == s.B_world_T.tolist()
    assert b.F_world_N.tolist() == s.F_world_N.tolist()
    short = decode_field_message(
        encode_field_message(FieldSample(7, np.array([1.0, 2, 3])), "struct")
    )
    assert len(encode_field_message(short, "struct")) == 32 and short.F_world_N is None
    # t_ns = 0: stamped with the arrival time
    assert decode_field_message(b'{"t_ns": 0, "B_world_T": [0, 0, 0]}', arrival_ns=99).t_ns == 99


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"hello", "neither JSON"),
        (b'{"t_ns": 1}', "B_world_T"),
        (b'{"t_ns": 1, "B_world_T": [0, 0]}', "3 finite numbers"),
        (b'{"t_ns": 1, "B_world_T": [0, NaN, 0]}', "3 finite numbers"),
        (b'{"t_ns": -5, "B_world_T": [0, 0, 0]}', "negative"),
    ],
)
def test_malformed_messages_say_what_is_wrong(data, match):
    with pytest.raises(ValueError, match=match):
        decode_field_message(data)


def test_match_takes_the_latest_sample_within_the_age():
    buf = FieldBuffer()
    for t in (0, 10, 20, 30):
        buf.add(FieldSample(t * MS, np.array([t, 0.0, 0.0])))
    buf.add(FieldSample(25 * MS, np.zeros(3)))  # late: ignored, counted
    assert buf.out_of_order == 1 and buf.received == 4
    assert buf.match(24 * MS, 5 * MS).t_ns == 20 * MS  # latest at or before
    assert buf.match(26 * MS, 5 * MS) is None  # 6 ms old
    assert buf.match(30 * MS, 0).t_ns == 30 * MS
    assert buf.match(-1, 10 * MS) is None  # before every sample
    assert buf.match(100 * MS, 50 * MS) is None  # the field stopped: vision only


def test_endpoints_are_checked():
    assert parse_endpoint("udp://127.0.0.1:5557") == ("udp", "127.0.0.1", 5557)
    for bad in ("127.0.0.1:5", "tcp://127.0.0.1:5", "udp://127.0.0.1", "udp://h:x"):
        with pytest.raises(ValueError, match="field input"):
            parse_endpoint(bad)


def _wait(pred, timeout_s=5.0):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.01)
    return False


def test_udp_receiver_on_loopback():
    rx = FieldReceiver("udp://127.0.0.1:0")
    try:
        assert rx.endpoint.startswith("udp://127.0.0.1:")
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for k in range(3):
            s = FieldSample((k + 1) * MS, np.array([k * 1e-3, 0.0, -1e-3]))
            tx.sendto(encode_field_message(s, "struct"), ("127.0.0.1", rx.port))
        tx.sendto(b"garbage", ("127.0.0.1", rx.port))
        tx.close()
        assert _wait(lambda: rx.buffer.received == 3 and rx.bad == 1)
        assert rx.buffer.match(3 * MS, MS).B_world_T.tolist() == [2e-3, 0.0, -1e-3]
    finally:
        rx.close()


def test_zmq_receiver_binds_and_a_publisher_connects():
    rx = FieldReceiver("zmq://127.0.0.1:0")
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    try:
        assert rx.endpoint.startswith("tcp://127.0.0.1:")
        pub.connect(rx.endpoint)
        msg = json.dumps({"t_ns": 5 * MS, "B_world_T": [0.0, 0.015, 0.0]}).encode()

        def sent():  # PUB drops until the connection is up: resend until it arrives
            pub.send_multipart([b"field", msg])
            return rx.buffer.received > 0

        assert _wait(sent)
        assert rx.buffer.match(5 * MS, 0).B_world_T.tolist() == [0.0, 0.015, 0.0]
    finally:
        pub.close(0)
        ctx.term()
        rx.close()
