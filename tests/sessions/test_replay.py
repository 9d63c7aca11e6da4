"""Replay republishes every recorded raw payload byte for byte over real zenoh, with its timing.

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


def _check_same_payloads_and_timing(got, sent, started, speed=1.0):
    """Same payloads per segment, in order; none before its slot (``started``: monotonic time
    taken before the replay began)."""
    assert len(got) == len(sent)
    for seg in SEGMENTS:
        assert [p for s, p, _ in got if s == seg] == [p for s, p, _ in sent if s == seg]
    t_sent0 = sent[0][2]
    early = [(ts - t_sent0) / 1e9 / speed - (tg - started) for (_, _, tg), (_, _, ts) in zip(got, sent)]
    assert max(early) <= 1e-3, f"a payload arrived {max(early) * 1000:.0f} ms before its time"


def test_replay_republishes_every_payload_byte_identical_with_original_timing(tmp_path):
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
    _check_same_payloads_and_timing(col.got, sent, started)
    joined = [seg for kind, seg in col.nodes if "PUT" in kind]
    left = [seg for kind, seg in col.nodes if "DELETE" in kind]
    assert sorted(joined) == sorted(SEGMENTS) and sorted(left) == sorted(SEGMENTS)


def test_replay_command_in_its_own_process_with_speed_and_suit_override(tmp_path):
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
                               "--zenoh-connect", f"tcp/127.0.0.1:{port}"],
                              cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        assert wait_for(lambda: len(col.got) >= len(sent)), f"{len(col.got)} of {len(sent)} payloads"
    assert f"{len(sent)} payloads" in done.stderr
    _check_same_payloads_and_timing(col.got, sent, started, speed=2.0)
