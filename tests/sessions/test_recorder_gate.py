"""A suit's file opens only once it has streamed for ``min_stream_s``; every real session is
still kept from its first sample; the suits recorded at once are capped, loudly."""

from __future__ import annotations

import logging
import time

from server.protocol import wire
from server.schemas import SegmentPose, SkeletonFrame
from server.session.recorder import Recorder

from tests.sessions.helpers import SEGMENTS15, decoded, make_payload, messages, wait_for


def _stream(rec, suit: str, t0_ns: int, start: int, stop: int, segments=SEGMENTS15, frames: bool = False):
    """One-sample batches of a 100 Hz suit, samples ``start``..``stop`` (synthetic receive times)."""
    sent = []
    for k in range(start, stop):
        recv = t0_ns + k * 10_000_000
        for i, seg in enumerate(segments):
            p = make_payload(i, k, 1)
            rec.raw(suit, seg, p, wire.decode_batch(p), recv + i * 1000)
            sent.append((seg, p))
        if frames:
            f = SkeletonFrame(suit=suit, seq=k, time=recv / 1e9,
                              segments={"pelvis": SegmentPose(orientation=[1, 0, 0, 0], position=[0, 0, 1], status="ok")})
            rec.frame(f, f.model_dump_json().encode())
    return sent


def _settled(rec) -> bool:
    return rec.status()["queue_depth"] == 0


def test_a_stray_message_opens_nothing_and_is_counted(tmp_path):
    with Recorder(tmp_path, idle_timeout_s=0.3, flush_interval_s=0.05) as rec:
        for n in range(20):
            p = make_payload(0, 0, 1)
            rec.raw(f"stray{n}", "pelvis", p, wire.decode_batch(p), time.time_ns())
        assert wait_for(lambda: rec.status()["not_recorded_by_reason"].get("too_short") == 20)
        assert rec.status()["pending_suits"] == 0
        assert rec.list_sessions() == []
    assert list(tmp_path.iterdir()) == []


def test_the_file_opens_after_min_stream_s_and_holds_the_session_from_its_first_sample(tmp_path):
    t0 = time.time_ns()
    with Recorder(tmp_path, min_stream_s=1.0, flush_interval_s=0.05) as rec:
        rec.event("g", "node_join", {"segment": "pelvis"})
        sent = _stream(rec, "g", t0, 0, 60, frames=True)  # 0.6 s: held, no file yet
        assert wait_for(lambda: _settled(rec) and rec.status()["pending_suits"] == 1)
        assert list(tmp_path.iterdir()) == [] and rec.list_sessions() == []
        sent += _stream(rec, "g", t0, 60, 250, frames=True)  # past 1 s: the file opens
        assert wait_for(lambda: [i.state for i in rec.list_sessions()] == ["recording"])
        assert rec.status()["pending_suits"] == 0
    (path,) = tmp_path.glob("g_*.mcap")
    msgs = messages(path)
    for seg in SEGMENTS15:
        raw = [m.data for _, m in msgs[f"/raw/{seg}"]]
        assert raw == [p for s, p in sent if s == seg]
        assert [wire.decode_batch(p).seq for p in raw] == list(range(250))
    assert [d["seq"] for d in decoded(path, "/pose")] == list(range(250))  # frames of the first second too
    assert [e["kind"] for e in decoded(path, "/events")] == ["session_start", "node_join", "session_stop"]
    assert rec.status()["not_recorded"] == 0


def test_a_slow_trickle_is_not_a_session(tmp_path):
    t0 = time.time_ns()
    with Recorder(tmp_path, min_stream_s=1.0, min_stream_rate_hz=20, idle_timeout_s=60) as rec:
        for k in range(5):  # 5 samples over 2 s: 2.5 Hz, not a plausible suit
            p = make_payload(0, k, 1)
            rec.raw("slow", "pelvis", p, wire.decode_batch(p), t0 + k * 500_000_000)
        assert wait_for(lambda: _settled(rec) and rec.status()["pending_suits"] == 1)
        assert rec.list_sessions() == []


def test_the_suits_recorded_at_once_are_capped_with_one_log_line_and_a_counter(tmp_path, caplog):
    t0 = time.time_ns()
    caplog.set_level(logging.WARNING, logger="bodycap.recorder")
    with Recorder(tmp_path, max_recording_suits=2, idle_timeout_s=60, log_interval_s=60) as rec:
        for suit in ("a", "b", "c"):
            _stream(rec, suit, t0, 0, 120, segments=["pelvis"])
        assert wait_for(lambda: _settled(rec) and len(rec.status()["active"]) == 2)
        _stream(rec, "c", t0, 120, 500, segments=["pelvis"])  # passes the gate three more times
        assert wait_for(lambda: _settled(rec) and rec.status()["not_recorded_by_reason"].get("capacity", 0) >= 300)
        assert sorted(rec.status()["active"]) == ["a", "b"]
        metrics = rec.recording_status()
        assert metrics["not_recorded_by_reason_total"]["capacity"] == rec.status()["not_recorded_by_reason"]["capacity"]
    lines = [r for r in caplog.records if "max_recording_suits" in r.getMessage()]
    assert len(lines) == 1, [r.getMessage() for r in lines]
    assert sorted(p.name.split("_")[0] for p in tmp_path.glob("*.mcap")) == ["a", "b"]


def test_the_buffer_before_a_file_opens_is_bounded(tmp_path):
    t0 = time.time_ns()
    with Recorder(tmp_path, min_stream_s=1.0, max_pending_bytes_per_suit=20_000, idle_timeout_s=60) as rec:
        _stream(rec, "big", t0, 0, 99)  # 0.99 s of 15 segments: far more than 20 kB
        assert wait_for(lambda: _settled(rec) and rec.status()["not_recorded_by_reason"].get("pending_full", 0) > 0)
        st = rec.status()
        assert st["pending_suits"] == 1 and st["not_recorded_by_reason"]["pending_full"] < 99 * 15
