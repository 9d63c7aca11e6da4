"""End to end through real processes: ``bodycap serve`` + ``bodycap node sim`` on loopback zenoh.

One server (owning suit ``t1`` only, auto-calibrating in the N-pose) and two node processes —
14 segments in one, ``thigh_l`` alone in the other so it can be killed — serve the tests of this
module, in any order: the fixture hands them over once the suit is calibrated (every frame since
the server started is kept, for the calibration test), and each test starts from "all 15
segments ok" and leaves it so (the killed node is restarted).  The clean shutdown has a server of
its own.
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

    def ready(self) -> None:
        """Until a frame shows all 15 segments ok (a test before may have restarted a node)."""
        ok = self.frames.wait_for(lambda d: len(d["segments"]) == 15 and statuses(d) == {"ok"}, 60.0)
        assert ok is not None, "the suit is not fully ok:\n" + self.log()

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
    try:
        env.ready()  # streaming, then calibrated during the nodes' 6 s N-pose
        yield env
    finally:
        env.close()


@pytest.fixture
def ready(live):
    live.ready()
    return live


def statuses(doc) -> set[str]:
    return {seg["status"] for seg in doc["segments"].values()}


def test_frames_are_uncalibrated_while_streaming_then_ok_after_n_pose_calibration(live):
    history = [d for _, d in live.frames.since(0.0)]  # every frame since the server started
    first = next((i for i, d in enumerate(history)
                  if len(d["segments"]) == 15 and statuses(d) == {"uncalibrated"}), None)
    assert first is not None, "no frame with all 15 segments streaming uncalibrated:\n" + live.log()
    ok = next((d for d in history[first:] if statuses(d) == {"ok"}), None)
    assert ok is not None, "suit never became calibrated:\n" + live.log()
    SkeletonFrame.model_validate(ok)  # the published JSON is exactly the frame model
    assert ok["joints"], "a full, calibrated suit has joint angles"


def test_pose_frames_follow_the_frame_rate_in_sequence_with_every_segment_calibrated(ready):
    from server.live.config import FRAME_BACKLOG_S

    period = 1 / 100.0  # the server's default frame rate
    start = len(ready.frames.since(0.0))
    assert wait_until(lambda: len(ready.frames.since(0.0)) >= start + 300, 30.0), "fewer than 300 frames in 30 s"
    frames = [d for _, d in ready.frames.since(0.0)[start:start + 300]]
    # a calibrated suit never goes back to uncalibrated or missing (a node that a loaded machine
    # holds up for 0.5 s is shown stale meanwhile, as it should)
    wrong = [(d["seq"], name, seg["status"]) for d in frames for name, seg in d["segments"].items()
             if seg["status"] not in ("ok", "stale")]
    assert all(len(d["segments"]) == 15 for d in frames) and not wrong, wrong[:10]
    seqs = np.array([d["seq"] for d in frames])
    assert np.all(np.diff(seqs) == 1), "every frame arrives, in order, none twice"
    times = np.array([d["time"] for d in frames])
    steps = np.diff(times)
    assert np.all(steps >= 0), "frame times never go back"
    # ticks are never ahead of their schedule: 299 steps span at least 299 periods, less the
    # lateness the first frame may have had (the frame thread's catch-up backlog)
    assert times[-1] - times[0] >= 299 * period - FRAME_BACKLOG_S, times[-1] - times[0]
    assert 0.5 * period <= np.median(steps) <= 1.5 * period, f"median step {np.median(steps) * 1e3:.1f} ms"
    q = np.array([d["segments"]["pelvis"]["orientation"] for d in frames])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)


def test_status_queryable_answers_with_the_suit_status(ready):
    live = ready
    status = live.status()
    assert status.suit == SUIT and status.calibration == "n-pose"
    by_name = {s.name: s for s in status.segments}
    assert set(FULL_BODY) <= set(by_name)
    for seg in by_name.values():
        assert seg.status == "ok" and seg.calibrated
        # the rate over the server's 2 s window counts what the worker fused in it: its value
        # depends on how the worker was scheduled (a busy machine fuses in bursts), so only
        # that it is there and that the counts go on growing is judged
        assert seg.sample_rate_hz > 0.0, seg.name
        assert seg.clock_offset_s is not None and seg.latency_ms is not None

    def grew():
        later = {s.name: s.samples for s in live.status().segments}
        return all(later[name] > by_name[name].samples for name in FULL_BODY)

    assert wait_until(grew, 20.0), "a segment's sample count stopped growing"
    wildcard = query_status(live.session, "bodycap/*/status")
    assert [k for k, _ in wildcard] == [f"bodycap/{SUIT}/status"]


def test_orientation_messages_carry_each_segments_calibrated_orientation(ready):
    live = ready
    got: dict[str, list[SegmentOrientation]] = {}

    def on_sample(smp):
        got.setdefault(str(smp.key_expr), []).append(SegmentOrientation.model_validate_json(smp.payload.to_bytes()))

    expected = {f"bodycap/{SUIT}/orientation/{s}" for s in FULL_BODY}
    sub = live.session.declare_subscriber(f"bodycap/{SUIT}/orientation/*", on_sample)
    try:
        assert wait_until(lambda: set(got) == expected and all(len(got[k]) >= 20 for k in expected), 30.0), \
            {k: len(v) for k, v in got.items()}
    finally:
        sub.undeclare()
    assert set(got) == expected
    for key, msgs in got.items():
        times = np.array([m.time for m in msgs])
        steps = np.diff(times)
        # 25 messages per segment per second by default: consecutive frame times 40 ms apart at
        # least, and each message the first frame after that (one 10 ms frame later at most)
        assert np.all(steps >= 1 / 25 - 1e-3), (key, steps.min())
        assert 1 / 25 - 1e-3 <= np.median(steps) <= 1 / 25 + 0.011, (key, np.median(steps))
    msg = got[f"bodycap/{SUIT}/orientation/pelvis"][-1]
    assert msg.suit == SUIT and msg.status == "ok" and abs(np.linalg.norm(msg.orientation) - 1) < 1e-5


def test_suits_outside_the_servers_keyexpr_are_ignored(ready):
    from clients.node.publisher import NodePublisher

    live = ready
    other = NodePublisher(live.session, "other", "pelvis")
    probe = live.session.declare_publisher(f"bodycap/other/imu/pelvis")
    own = live.session.declare_publisher(f"bodycap/{SUIT}/imu/probe")
    try:
        t = np.arange(10, dtype=np.int64) * 10_000
        other.send(t, np.zeros((10, 3)), np.tile([0, 0, 9.81], (10, 1)), None)
        # the server's subscriptions are known here once its suit's key matches: it has none for
        # another suit, so what was sent for it never reaches the server
        assert wait_until(lambda: own.matching_status.matching, 10.0), "the server's subscriber is not seen"
        assert not probe.matching_status.matching, "the server subscribes to a suit it does not own"
        assert [k for k, _ in query_status(live.session, "bodycap/*/status")] == [f"bodycap/{SUIT}/status"]
        assert query_status(live.session, "bodycap/other/status") == []
    finally:
        own.undeclare()
        probe.undeclare()
        other.close()


def _garbage() -> dict[str, list[bytes]]:
    rng = np.random.default_rng(7)
    t = np.arange(5, dtype=np.int64) * 10_000
    good = wire.encode_batch(99, 0, t, np.zeros((5, 3)), np.tile([0.0, 0.0, 9.81], (5, 1)), None)
    backwards = wire.encode_batch(99, 0, t[::-1].copy(), np.zeros((5, 3)), np.tile([0.0, 0.0, 9.81], (5, 1)), None)
    nan = wire.encode_batch(99, 0, t, np.full((5, 3), np.nan), np.full((5, 3), np.nan), None)
    return {
        "truncated": [good[:10], good[:-7]],
        "bad_magic": [b"XXXX" + good[4:], rng.bytes(1_000)],
        "too_large": [rng.bytes(1_000_000)],
        "bad_crc": [good[:-1] + bytes([good[-1] ^ 0xFF])],
        "time_backwards": [backwards],
        "non_finite": [nan],
    }


def test_garbage_on_a_node_key_changes_nothing_but_the_drop_counters(ready):
    live = ready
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
    # the drops can be counted before the next sample of every node: read the status again once
    # every segment was fused further
    def fused_further():
        s = live.status()
        now = {g.name: g.samples for g in s.segments}
        return s if all(now[g.name] > g.samples for g in before.segments) else None

    after = wait_until(fused_further, 10.0)
    assert after is not None, "the real nodes' samples stopped being fused"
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


def test_a_killed_node_turns_stale_within_a_second_and_recovers_on_restart(ready):
    live = ready
    t_kill = time.time()
    os.kill(live.nodes[KILLED].pid, signal.SIGKILL)
    live.nodes[KILLED].wait(5)
    stale = live.frames.wait_for(lambda d: d["segments"][KILLED]["status"] == "stale", 10.0)
    assert stale is not None, "the killed node's segment never went stale"
    # judged by the frame's own time: the first frame computed a second after the kill is stale
    assert stale[1]["time"] - t_kill <= 1.0, f"stale in the frame of {stale[1]['time'] - t_kill:.2f} s after"
    others = {name: seg["status"] for name, seg in stale[1]["segments"].items() if name != KILLED}
    assert set(others.values()) == {"ok"}
    live.nodes[KILLED] = live.node([KILLED], KILLED + "-restarted")
    back = live.frames.wait_for(lambda d: d["segments"][KILLED]["status"] == "ok", 15.0)
    assert back is not None, "the restarted node's segment did not recover:\n" + live.log()


def test_server_exits_cleanly_on_sigterm(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = spawn("serve", "--zenoh-listen", endpoint, "--http", "off", "--no-record", "--suits", "t2",
                   log=tmp_path / "server.log")
    node = spawn("node", "sim", "--suit", "t2", "--segments", "pelvis", "--zenoh-connect", endpoint,
                 log=tmp_path / "node.log")
    session = client_session(endpoint)
    frames = FrameCollector(session, "t2")
    try:
        assert frames.wait_for(lambda d: "pelvis" in d["segments"], 30.0) is not None, \
            (tmp_path / "server.log").read_text(errors="replace")
        assert stop(node) == 0
        # stop() waits 10 s, then kills (a return code of -9): a clean exit within that bound
        assert stop(server) == 0, (tmp_path / "server.log").read_text(errors="replace")
    finally:
        frames.close()
        session.close()
        stop(node)
        stop(server)
