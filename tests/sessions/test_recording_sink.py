"""The recorder is the live runtime's recording sink: the calls of the protocol, and none raises."""

from __future__ import annotations

import inspect

import numpy as np

from server.interface import RecordingSink
from server.protocol import wire
from server.session.recorder import Recorder

METHODS = ("raw", "orientations", "frame", "event", "set_config")


def test_the_recorder_takes_every_call_of_the_protocol_with_its_parameters(tmp_path):
    with Recorder(tmp_path, min_stream_s=0) as rec:
        for name in METHODS:
            want = inspect.signature(getattr(RecordingSink, name))
            got = inspect.signature(getattr(rec.__class__, name))
            assert list(got.parameters) == list(want.parameters), name
            assert [p.default for p in got.parameters.values()] == [p.default for p in want.parameters.values()], name


def test_bad_input_is_counted_never_raised_into_the_caller(tmp_path):
    rec = Recorder(tmp_path, min_stream_s=0, idle_timeout_s=60)
    payload = wire.encode_batch(1, 0, np.arange(5), np.zeros((5, 3)), np.ones((5, 3)))
    rec.raw("s", "pelvis", payload, wire.decode_batch(payload), 1_000_000_000)
    rec.orientations("s", 1.0, 42)            # not a mapping
    rec.event("s", "note", data=[1, 2, 3])     # not a mapping
    rec.set_config("s", None)                  # not a mapping
    rec.frame(object(), b"{}")                 # not a frame (no suit): not recorded
    rec.raw("s", "pelvis", b"garbage", None, 2_000_000_000)  # not a batch: dropped there too
    rec.close()
    status = rec.status()
    assert status["bad_input"] == 4 and status["dropped"] == {}
    rec.raw("s", "pelvis", payload, wire.decode_batch(payload), 3_000_000_000)  # after close: counted
    assert rec.status()["dropped"] == {"raw": 1}
    (info,) = rec.list_sessions()
    assert info.raw_samples == 5 and info.state == "finished"
