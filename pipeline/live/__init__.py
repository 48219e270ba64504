"""Live tracking: cameras (or a replayed recording) and the field in, the tip out.

One module per concern: :mod:`~pipeline.live.sources` (the Source protocol and its registry:
aravis, opencv, replay), :mod:`~pipeline.live.pairing` (cameras paired by time),
:mod:`~pipeline.live.field_input` (the field over UDP / ZeroMQ), :mod:`~pipeline.live.publish`
(the tip stream and the Foxglove view), :mod:`~pipeline.live.record` (the session's raw inputs
as an MCAP recording) and :mod:`~pipeline.live.session` (the loop: bounded queue, drops,
latency). ``cathtrack live`` (pipeline/cli.py) wires them.
"""
