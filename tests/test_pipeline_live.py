"""End to end through real processes: ``bodycap serve`` + ``bodycap node sim`` on loopback zenoh.

One server (owning suit ``t1`` only, auto-calibrating in the N-pose) and two node processes —
14 segments in one, ``thigh_l`` alone in the other so it can be killed — serve every test of
this module, in order: frames and calibration, the status queryable, garbage input, a killed
node, and a clean shutdown.
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from pipeline_helpers import FrameCollector, client_session, free_port, query_status, spawn, stop, wait_until
from server.protocol import wire
from server.schemas import SegmentOrientation, SkeletonFrame, SuitStatus

SUIT = "t1"
KILLED = "thigh_l"
FULL_BODY = ["pelvis", "torso", "head", "upper_arm_l", "upper_arm_r", "forearm_l", "forearm_r", "hand_l",
             "hand_r", "thigh_l", "thigh_r", "shank_l", "shank_r", "foot_l", "foot_r"]


class Live:
    def __init__(self, tmp):
        self.tmp = tmp
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.server = spawn("serve", "--zenoh-listen", self.endpoint, "--http", "off", "--no-record",
                            "--suits", SUIT, "--auto-calibrate", "n-pose", log=tmp / "server.log")
        self.nodes = {
            "main": self.node([s for s in FULL_BODY if s != KILLED], "main"),
            KILLED: self.node([KILLED], KILLED),
        }
        self.session = client_session(self.endpoint)
        self.frames = FrameCollector(self.session, SUIT)

    def node(self, segments, name):
        return spawn("node", "sim", "--suit", SUIT, "--segments", ",".join(segments), "--n-pose-s", "6",
                     "--zenoh-connect", self.endpoint, log=self.tmp / f"node-{name}-{time.time():.0f}.log")

    def status(self) -> SuitStatus:
        replies = query_status(self.session, f"bodycap/{SUIT}/status")
        assert len(replies) == 1, replies
        return SuitStatus.model_validate(replies[0][1])

    def log(self) -> str:
        return "\n".join(p.read_text(errors="replace")[-3000:] for p in sorted(self.tmp.glob("*.log")))

    def close(self):
        for proc in self.nodes.values():
            stop(proc)
        self.frames.close()
        self.session.close()
        stop(self.server)


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    env = Live(tmp_path_factory.mktemp("pipeline"))
    yield env
    env.close()


def statuses(doc) -> set[str]:
    return {seg["status"] for seg in doc["segments"].values()}


def test_frames_are_uncalibrated_while_streaming_then_ok_after_n_pose_calibration(live):
    first = live.frames.wait_for(lambda d: len(d["segments"]) == 15 and statuses(d) == {"uncalibrated"}, 30.0)
    assert first is not None, "no frame with all 15 segments streaming uncalibrated:\n" + live.log()
    ok = live.frames.wait_for(lambda d: statuses(d) == {"ok"}, 15.0)
    assert ok is not None, "suit never became calibrated:\n" + live.log()
    SkeletonFrame.model_validate(ok[1])  # the published JSON is exactly the frame model
    assert ok[1]["joints"], "a full, calibrated suit has joint angles"


def test_pose_frames_arrive_at_the_frame_rate_with_every_segment_ok(live):
    t0 = time.time()
    time.sleep(3.0)
    frames = [d for t, d in live.frames.since(t0) if t <= t0 + 3.0]
    rate = len(frames) / 3.0
    # 100 Hz set; the lower bound leaves room for a machine shared with other CPU-heavy jobs
    assert 85.0 <= rate <= 110.0, f"{rate:.1f} frames/s, expected 100"
    assert all(statuses(d) == {"ok"} for d in frames)
    seqs = np.array([d["seq"] for d in frames])
    assert np.all(np.diff(seqs) > 0), "frame sequence numbers increase"
    q = np.array([d["segments"]["pelvis"]["orientation"] for d in frames])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)


def test_status_queryable_answers_with_the_suit_status(live):
    status = live.status()
    assert status.suit == SUIT and status.calibration == "n-pose"
    by_name = {s.name: s for s in status.segments}
    assert set(FULL_BODY) <= set(by_name)
    for seg in by_name.values():
        assert seg.status == "ok" and seg.calibrated
        assert 80.0 <= seg.sample_rate_hz <= 120.0, (seg.name, seg.sample_rate_hz)
        assert seg.clock_offset_s is not None and seg.latency_ms is not None
    wildcard = query_status(live.session, "bodycap/*/status")
    assert [k for k, _ in wildcard] == [f"bodycap/{SUIT}/status"]


def test_orientation_messages_carry_each_segments_calibrated_orientation(live):
    got = []
    sub = live.session.declare_subscriber(f"bodycap/{SUIT}/orientation/*", lambda smp: got.append(
        (str(smp.key_expr), smp.payload.to_bytes())))
    try:
        time.sleep(1.0)
    finally:
        sub.undeclare()
    keys_seen = {k for k, _ in got}
    assert keys_seen == {f"bodycap/{SUIT}/orientation/{s}" for s in FULL_BODY}
    assert 15 <= len(got) / 15 <= 35, "about 25 messages per segment per second by default"
    msg = SegmentOrientation.model_validate_json(got[-1][1])
    assert msg.suit == SUIT and msg.status == "ok" and abs(np.linalg.norm(msg.orientation) - 1) < 1e-5


def test_suits_outside_the_servers_keyexpr_are_ignored(live):
    from clients.node.publisher import NodePublisher

    other = NodePublisher(live.session, "other", "pelvis")
    try:
        t = np.arange(10, dtype=np.int64) * 10_000
        other.send(t, np.zeros((10, 3)), np.tile([0, 0, 9.81], (10, 1)), None)
        time.sleep(0.5)
        assert [k for k, _ in query_status(live.session, "bodycap/*/status")] == [f"bodycap/{SUIT}/status"]
        assert query_status(live.session, "bodycap/other/status") == []
    finally:
        other.close()


def _garbage() -> dict[str, list[bytes]]:
    rng = np.random.default_rng(7)
    t = np.arange(5, dtype=np.int64) * 10_000
    good = wire.encode_batch(99, 0, t, np.zeros((5, 3)), np.tile([0.0, 0.0, 9.81], (5, 1)), None)
    backwards = wire.encode_batch(99, 0, t[::-1].copy(), np.zeros((5, 3)), np.tile([0.0, 0.0, 9.81], (5, 1)), None)
    nan = wire.encode_batch(99, 0, t, np.full((5, 3), np.nan), np.full((5, 3), np.nan), None)
    return {
        "truncated": [good[:10], good[:-7]],
        "bad_magic": [b"XXXX" + good[4:], rng.bytes(1_000_000)],
        "bad_crc": [good[:-1] + bytes([good[-1] ^ 0xFF])],
        "time_backwards": [backwards],
        "non_finite": [nan],
    }


def test_garbage_on_a_node_key_changes_nothing_but_the_drop_counters(live):
    before = live.status()
    garbage = _garbage()
    pub = live.session.declare_publisher(f"bodycap/{SUIT}/imu/pelvis")
    try:
        for payloads in garbage.values():
            for p in payloads:
                pub.put(p)
    finally:
        pub.undeclare()
    expected = {reason: len(p) for reason, p in garbage.items()}

    def drops_arrived():
        s = live.status()
        pelvis = next(g for g in s.segments if g.name == "pelvis")
        return s if all(pelvis.drops.get(r, 0) >= before_drops(before, "pelvis", r) + n
                        for r, n in expected.items()) else None

    assert wait_until(drops_arrived, 5.0) is not None, f"drops not counted: {live.status().segments[0].drops}"
    # the drops can be counted within a few milliseconds, before the next 10 ms sample of every
    # node: read the status again once the real nodes had time to send more
    time.sleep(0.5)
    after = live.status()
    for seg_before, seg_after in zip(before.segments, after.segments):
        assert seg_after.status == seg_before.status == "ok"
        assert seg_after.samples > seg_before.samples, "the real node keeps being fused"
        if seg_after.name == "pelvis":
            for reason, n in expected.items():
                assert seg_after.drops.get(reason, 0) - seg_before.drops.get(reason, 0) == n, reason
        else:
            assert seg_after.drops == seg_before.drops
    assert after.calibration == before.calibration
    assert live.frames.wait_for(lambda d: statuses(d) == {"ok"}, 2.0) is not None


def before_drops(status: SuitStatus, segment: str, reason: str) -> int:
    return next(g for g in status.segments if g.name == segment).drops.get(reason, 0)


def test_a_killed_node_turns_stale_within_a_second_and_recovers_on_restart(live):
    assert live.frames.wait_for(lambda d: d["segments"][KILLED]["status"] == "ok", 2.0)
    t_kill = time.time()
    os.kill(live.nodes[KILLED].pid, signal.SIGKILL)
    live.nodes[KILLED].wait(5)
    stale = live.frames.wait_for(lambda d: d["segments"][KILLED]["status"] == "stale", 3.0)
    assert stale is not None, "the killed node's segment never went stale"
    assert stale[0] - t_kill <= 1.0, f"stale after {stale[0] - t_kill:.2f} s"
    others = {name: seg["status"] for name, seg in stale[1]["segments"].items() if name != KILLED}
    assert set(others.values()) == {"ok"}
    live.nodes[KILLED] = live.node([KILLED], KILLED + "-restarted")
    back = live.frames.wait_for(lambda d: d["segments"][KILLED]["status"] == "ok", 15.0)
    assert back is not None, "the restarted node's segment did not recover:\n" + live.log()


def test_server_exits_cleanly_and_quickly_on_sigterm(live):
    for proc in live.nodes.values():
        assert stop(proc) == 0
    t0 = time.time()
    assert stop(live.server) == 0
    assert time.time() - t0 < 8.0
