"""Replay republishes every recorded raw payload over real zenoh, with its timing, under fresh
clock ids (or byte for byte), and the recorded calibration; a real server keeps both replays of
a file twice and installs the calibration.

Timing is checked as a schedule: no payload arrives before its recorded offset (divided by the
speed) from the start of the replay; how late a loaded machine delivers them is not a property
of replay (figures of speed belong in ``tests/bench/``).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from server.protocol import keys
from server.offline import replay
from server.protocol import wire
from server.protocol import zenoh_config
from server.session.recorder import Recorder

from tests.sessions.helpers import make_payload, wait_for

REPO = Path(__file__).resolve().parents[2]
SEGMENTS = ["pelvis", "thigh_l", "shank_l"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def record(tmp_path: Path, suit: str = "rp", batches: int = 30, spacing_s: float = 0.04) -> tuple[Path, list]:
    """A session whose payloads were 'received' ``spacing_s`` apart (synthetic receive times)."""
    sent = []
    t0 = time.time_ns()
    with Recorder(tmp_path) as rec:
        for k in range(batches):
            for i, seg in enumerate(SEGMENTS):
                p = make_payload(i, 4 * k, 4)
                recv = t0 + int(k * spacing_s * 1e9) + i * 1000
                rec.raw(suit, seg, p, wire.decode_batch(p), recv)
                sent.append((seg, p, recv))
    return next(tmp_path.glob(f"{suit}_*.mcap")), sent


class Collector:
    def __init__(self, session, suit):
        self.got: list[tuple[str, bytes, float]] = []
        self.nodes: list[tuple[str, str]] = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(keys.imu_pattern(suit), self.on_sample)
        self.live = session.liveliness().declare_subscriber(keys.node_pattern(suit), self.on_node)

    def on_sample(self, sample):
        with self.lock:
            self.got.append((keys.parse(str(sample.key_expr))[2], bytes(sample.payload.to_bytes()), time.monotonic()))

    def on_node(self, sample):
        with self.lock:
            self.nodes.append((str(sample.kind), keys.parse(str(sample.key_expr))[2]))


def wait_routed(session, suit: str, segment: str = "pelvis", timeout: float = 10.0) -> None:
    """Until ``session`` sees a subscriber of ``suit``'s raw samples (the route is declared)."""
    pub = session.declare_publisher(keys.imu(suit, segment))
    try:
        assert wait_for(lambda: pub.matching_status.matching, timeout), f"no subscriber of {suit} seen"
    finally:
        pub.undeclare()


def clock_id(payload: bytes) -> int:
    return wire.HEADER.unpack_from(payload, 0)[4]


def _check_same_payloads_and_timing(got, sent, started, speed=1.0, clock_ids=None):
    """Same payloads per segment, in order (``clock_ids``: (segment, recorded) → published clock
    id, the payloads being the recorded ones under those ids); none before its slot (``started``:
    monotonic time taken before the replay began)."""
    assert len(got) == len(sent)
    for seg in SEGMENTS:
        expected = [p for s, p, _ in sent if s == seg]
        if clock_ids is not None:
            expected = [replay.with_clock_id(p, clock_ids[(seg, clock_id(p))]) for p in expected]
        assert [p for s, p, _ in got if s == seg] == expected
    t_sent0 = sent[0][2]
    early = [(ts - t_sent0) / 1e9 / speed - (tg - started) for (_, _, tg), (_, _, ts) in zip(got, sent)]
    assert max(early) <= 1e-3, f"a payload arrived {max(early) * 1000:.0f} ms before its time"


def test_replay_republishes_every_payload_under_a_fresh_clock_id_with_original_timing(tmp_path):
    path, sent = record(tmp_path)
    port = free_port()
    listen = zenoh_config.build_config("server", listen=[f"tcp/127.0.0.1:{port}"])
    connect = zenoh_config.build_config("node", connect=[f"tcp/127.0.0.1:{port}"])
    with zenoh.open(listen) as server_side, zenoh.open(connect) as player:
        col = Collector(server_side, "rp")
        wait_routed(player, "rp")
        started = time.monotonic()
        report = replay.replay(path, player, speed=1.0)
        assert wait_for(lambda: len(col.got) >= len(sent) and
                        sum("DELETE" in kind for kind, _ in col.nodes) >= len(SEGMENTS)), \
            f"{len(col.got)} of {len(sent)} payloads, liveliness {col.nodes}"
    assert report.suit == "rp" and report.total == len(sent)
    assert report.duration_s == pytest.approx(29 * 0.04, abs=0.01)
    assert set(report.clock_ids) == {(seg, 100 + i) for i, seg in enumerate(SEGMENTS)}
    assert all(new != old for (_, old), new in report.clock_ids.items())
    _check_same_payloads_and_timing(col.got, sent, started, clock_ids=report.clock_ids)
    for _, payload, _ in col.got:  # the samples themselves are the recorded ones
        batch = wire.decode_batch(payload)
        assert batch.clock_id in report.clock_ids.values()
    joined = [seg for kind, seg in col.nodes if "PUT" in kind]
    left = [seg for kind, seg in col.nodes if "DELETE" in kind]
    assert sorted(joined) == sorted(SEGMENTS) and sorted(left) == sorted(SEGMENTS)


def test_replay_command_in_its_own_process_with_speed_suit_override_and_recorded_bytes(tmp_path):
    path, sent = record(tmp_path)
    port = free_port()
    listen = zenoh_config.build_config("server", listen=[f"tcp/127.0.0.1:{port}"])
    with zenoh.open(listen) as server_side:
        col = Collector(server_side, "other")
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        started = time.monotonic()  # (CLOCK_MONOTONIC: the same clock in the child process)
        code = ("import argparse, sys\n"
                "from server.commands import replay\n"
                "p = argparse.ArgumentParser(); replay.register(p.add_subparsers())\n"
                "a = p.parse_args(sys.argv[1:]); sys.exit(a.func(a))\n")
        done = subprocess.run([sys.executable, "-c", code, "replay", str(path), "--speed", "2", "--suit", "other",
                               "--same-clock-ids", "--zenoh-connect", f"tcp/127.0.0.1:{port}"],
                              cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        assert wait_for(lambda: len(col.got) >= len(sent)), f"{len(col.got)} of {len(sent)} payloads"
    assert f"{len(sent)} payloads" in done.stderr
    _check_same_payloads_and_timing(col.got, sent, started, speed=2.0)


# -- through a real server ----------------------------------------------------------------------

def identity_calibration() -> dict:
    import numpy as np
    import skeleton

    return skeleton.Calibration(pose="n-pose", model="full_body", heading_segment="pelvis", heading_deg=0.0,
                                mounts={s: np.array([1.0, 0.0, 0.0, 0.0]) for s in SEGMENTS}).to_dict()


def record_calibrated(directory: Path, suit: str, *, at_start: bool, batches: int = 60,
                      spacing_s: float = 0.04) -> Path:
    """A session calibrated before it started (``at_start``: the calibration is in its first
    configuration record) or by a calibration event half-way."""
    t0 = time.time_ns()
    with Recorder(directory, idle_timeout_s=600) as rec:
        if at_start:
            rec.set_config(suit, {"body_model": "full_body", "calibration": identity_calibration()})
        for k in range(batches):
            for i, seg in enumerate(SEGMENTS):
                p = make_payload(i, 4 * k, 4)
                rec.raw(suit, seg, p, wire.decode_batch(p), t0 + int(k * spacing_s * 1e9) + i * 1000)
            if not at_start and k == batches // 2:
                rec.event(suit, "calibration", {"pose": "n-pose", "calibration": identity_calibration()},
                          time_ns=t0 + int(k * spacing_s * 1e9) + 5000)
    return next(Path(directory).glob(f"{suit}_*.mcap"))


class Server:
    """A real runtime on a zenoh session listening on a free port, recording into ``directory``."""

    def __init__(self, directory: Path):
        from server.live.config import RuntimeConfig
        from server.live.runtime import Runtime

        port = free_port()
        self.zenoh = zenoh.open(zenoh_config.build_config("server", listen=[f"tcp/127.0.0.1:{port}"]))
        self.recorder = Recorder(directory, idle_timeout_s=600, min_stream_s=0.2)
        self.runtime = Runtime(self.zenoh, RuntimeConfig(), recorder=self.recorder).start()
        self.player = zenoh.open(zenoh_config.build_config("node", connect=[f"tcp/127.0.0.1:{port}"]))

    def wait_ready(self, suit: str) -> None:
        wait_routed(self.player, suit)

    def fused(self, suit: str) -> dict[str, int]:
        try:
            return {s.name: s.samples for s in self.runtime.suit(suit).segments if s.name in SEGMENTS}
        except Exception:  # noqa: BLE001 — UnknownSuit until the first batch is fused
            return {}

    def close(self) -> None:
        self.runtime.close()
        self.recorder.close()
        self.player.close()
        self.zenoh.close()


def test_replaying_a_file_twice_keeps_every_sample_and_a_real_repeat_is_still_caught(tmp_path):
    path, sent = record(tmp_path / "rec")
    per_segment = sum(1 for s, _, _ in sent if s == "pelvis") * 4
    server = Server(tmp_path / "srv")
    try:
        server.wait_ready("rp")
        counters = server.runtime.ingest.counters
        first = replay.replay(path, server.player, speed=4)
        assert wait_for(lambda: counters.accepted_samples == len(sent) * 4), counters.accepted_samples
        second = replay.replay(path, server.player, speed=4)
        assert wait_for(lambda: all(n >= 2 * per_segment for n in server.fused("rp").values())
                        and len(server.fused("rp")) == len(SEGMENTS)), \
            (server.fused("rp"), server.runtime.ingest.counters.snapshot(), server.runtime.ingest.counters.accepted_samples)
        assert set(first.clock_ids.values()).isdisjoint(second.clock_ids.values())
        assert counters.accepted_samples == 2 * len(sent) * 4
        assert not any(per for per in counters.snapshot().values()), counters.snapshot()
        # a node that really sends a batch again (same clock id, sequence going back) is a repeat
        seg, payload, _ = sent[-1]
        repeated = replay.with_clock_id(payload, second.clock_ids[(seg, clock_id(payload))])
        pub = server.player.declare_publisher(keys.imu("rp", seg))
        pub.put(repeated)
        assert wait_for(lambda: counters.snapshot().get(("rp", seg), {}).get("seq_repeat") == 1), counters.snapshot()
        pub.undeclare()
    finally:
        server.close()


@pytest.mark.parametrize("at_start", [True, False], ids=["calibrated-before-start", "calibrated-half-way"])
def test_a_replayed_session_keeps_its_calibration(tmp_path, at_start):
    path = record_calibrated(tmp_path / "rec", "cal", at_start=at_start)
    server = Server(tmp_path / "srv")
    try:
        server.wait_ready("cal")
        report = replay.replay(path, server.player, speed=2)
        assert report.calibrations == 1 and report.calibration_errors == []
        assert server.runtime.suit("cal").calibration == "n-pose"  # answered once installed
        status = server.runtime.suit("cal")
        assert all(s.calibrated for s in status.segments if s.name in SEGMENTS)
        assert wait_for(lambda: min(server.fused("cal").values() or [0]) >= 60 * 4)
    finally:
        server.close()
    from server.session import load

    again = load.load_session(next((tmp_path / "srv").glob("cal_*.mcap")), frames=True, orientations=False)
    assert [e["data"]["calibration"] for e in again.events if e["kind"] == "calibration"] == [identity_calibration()]
    statuses = [f["segments"]["pelvis"]["status"] for f in again.frames if "pelvis" in f["segments"]]
    assert "ok" in statuses
    if at_start:  # calibrated from the first frame on
        assert "uncalibrated" not in statuses
    else:         # uncalibrated, then calibrated half-way
        first_ok = statuses.index("ok")
        assert 0 < first_ok and "ok" not in statuses[:first_ok] and "uncalibrated" not in statuses[first_ok:]
