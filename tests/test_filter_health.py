"""Filter health per segment: in the status (and so the API), and recorded as ``filter_health``
events when its flags change.

A real :class:`server.live.runtime.Runtime` is fed through its ingest with a simulated sensor
standing still, first with its magnetometer, then without; the status is read through the
runtime and through the HTTP API on loopback, the events through a recording sink that keeps them.
"""

from __future__ import annotations

import json
import time

import httpx
import numpy as np
import pytest

import skeleton
from api import HttpServer, create_app
from server.live.config import HEADING_UNOBSERVED_S, RuntimeConfig
from server.live.runtime import Runtime
from server.live.sink import NullSink
from server.protocol import wire
from server.schemas import FilterHealth, SegmentStats
from server.session.layout import EVENT_KINDS, EVENT_SCHEMA
from skeleton.simulate import simulate_suit

SEGMENT = "torso"


class _KeepingSink(NullSink):
    """A recording sink that keeps the events it is handed (the rest dropped, like the null sink)."""

    def __init__(self):
        super().__init__()
        self.events: list[tuple[str, str, dict]] = []

    def event(self, suit, kind, data=None, time_ns=None):
        self.events.append((suit, kind, dict(data or {})))


@pytest.fixture(scope="module")
def chunk():
    return simulate_suit(skeleton.load_preset("arm"), "still", 12.0, seed=5)[SEGMENT]


def _feed(rt, chunk, rows, with_mag=True):
    t_us = np.round(chunk.t * 1e6).astype(np.int64) + 1_000_000
    t0 = time.time() - chunk.t[rows[-1]]
    for k in rows:
        payload = wire.encode_batch(1, int(k), t_us[k:k + 1], chunk.gyr[k:k + 1], chunk.acc[k:k + 1],
                                    chunk.mag[k:k + 1] if with_mag else None)
        assert rt.ingest.handle_payload(f"bodycap/s1/imu/{SEGMENT}", payload, t0 + chunk.t[k])
    rt.process(rt.queue.drain(0.0))


def _health(rt) -> FilterHealth:
    return next(s for s in rt.suit("s1").segments if s.name == SEGMENT).health


def test_health_shows_rest_bias_and_heading_and_flags_heading_unobserved_without_magnetometer(chunk):
    sink = _KeepingSink()
    rt = Runtime(None, RuntimeConfig(preset="arm"), recorder=sink)
    _feed(rt, chunk, range(0, 300))
    h = _health(rt)
    assert h.at_rest and not h.acc_rejected and not h.mag_disturbed and h.mag_skipped == 0
    assert h.heading_observed and h.heading_age_s < 0.1 and not h.heading_unobserved
    assert len(h.gyro_bias) == 3 and np.linalg.norm(h.gyro_bias) > 1e-3  # the simulated bias, learnt at rest
    assert 0.0 < h.cov_trace < 1.0
    # segments never heard of have no health
    assert next(s for s in rt.suit("s1").segments if s.name == "hand_r").health is None
    # the first check records the state, a second one without a change records nothing
    assert rt.worker.check_health() == 1 and rt.worker.check_health() == 0
    (suit, kind, data), = sink.events
    assert (suit, kind, data["segment"]) == ("s1", "filter_health", SEGMENT)
    assert data["at_rest"] and not data["heading_unobserved"] and len(data["gyro_bias"]) == 3
    # the magnetometer goes: heading is not corrected any more, and after the limit is unobserved
    n_without = int((HEADING_UNOBSERVED_S + 1.0) * 100)
    _feed(rt, chunk, range(300, 300 + n_without), with_mag=False)
    h = _health(rt)
    assert h.heading_observed and h.heading_age_s == pytest.approx(n_without / 100.0, abs=0.05)
    assert h.heading_unobserved and h.at_rest
    assert np.linalg.norm(h.gyro_bias) > 1e-3  # bias kept
    assert rt.worker.check_health() == 1
    assert sink.events[-1][1] == "filter_health" and sink.events[-1][2]["heading_unobserved"]
    # the magnetometer is back: heading is corrected again
    _feed(rt, chunk, range(300 + n_without, 300 + n_without + 50))
    assert not _health(rt).heading_unobserved
    assert rt.worker.check_health() == 1 and not sink.events[-1][2]["heading_unobserved"]


def test_the_api_status_carries_the_health(chunk):
    rt = Runtime(None, RuntimeConfig(preset="arm"))
    _feed(rt, chunk, range(0, 200))
    server = HttpServer(create_app(rt), "127.0.0.1", 0).start()
    try:
        doc = httpx.get(server.url + "/api/v1/suits/s1", timeout=10).json()
    finally:
        server.stop()
    seg = next(s for s in doc["segments"] if s["name"] == SEGMENT)
    assert set(seg["health"]) == set(FilterHealth.model_fields)
    assert seg["health"]["heading_observed"] and not seg["health"]["heading_unobserved"]
    assert next(s for s in doc["segments"] if s["name"] == "hand_r")["health"] is None


def test_health_is_optional_in_the_status_and_a_recordable_event_kind():
    old = SegmentStats.model_validate({"name": "torso", "status": "ok", "sample_rate_hz": 100.0, "samples": 5})
    assert old.health is None
    assert "filter_health" in EVENT_KINDS and "filter_health" in EVENT_SCHEMA["properties"]["kind"]["enum"]


def test_a_recording_holds_the_filter_health_events(chunk, tmp_path):
    from server.session import reader
    from server.session.recorder import Recorder

    with Recorder(tmp_path, min_stream_s=0) as rec:
        rt = Runtime(None, RuntimeConfig(preset="arm"), recorder=rec)
        _feed(rt, chunk, range(0, 300))
        assert rt.worker.check_health() == 1
        _feed(rt, chunk, range(300, 300 + int((HEADING_UNOBSERVED_S + 0.5) * 100)), with_mag=False)
        assert rt.worker.check_health() == 1
    path = next(tmp_path.glob("*.mcap"))
    health = [json.loads(m.data) for _, m in reader.iter_messages(path, {"/events"})]
    health = [e["data"] for e in health if e["kind"] == "filter_health"]
    assert [(e["segment"], e["heading_unobserved"]) for e in health] == [(SEGMENT, False), (SEGMENT, True)]
    assert set(health[0]) == {"segment", *FilterHealth.model_fields}
