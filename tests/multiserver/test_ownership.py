"""Several servers on one zenoh network: suit ownership, standby failover, the directory.

Real parts on loopback: a zenoh session in router mode on a free port stands for the router,
two :class:`server.live.runtime.Runtime` with their own zenoh sessions and recorders stand for
two ``bodycap serve`` processes, a publisher thread for an IMU node (liveliness token, one
sample per message at 100 Hz) and an observer session for a client of the pose frames.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline_helpers import free_port, wait_until  # noqa: E402
from server.live.config import RuntimeConfig  # noqa: E402
from server.live.ownership import ServerIdTaken  # noqa: E402
from server.live.runtime import Runtime  # noqa: E402
from server.protocol import keys, wire  # noqa: E402
from server.protocol.zenoh_config import build_config  # noqa: E402
from server.session.recorder import Recorder  # noqa: E402

GAP_GOAL_S = 2.0  # the failover goal: at most this much frame time missing


class Node(threading.Thread):
    """A simulated IMU node: liveliness token and one still sample per message at 100 Hz."""

    def __init__(self, endpoint: str, suit: str, segment: str = "pelvis", token_only: bool = False):
        super().__init__(daemon=True, name=f"node-{suit}")
        self.session = zenoh.open(_client(endpoint))
        self.token = self.session.liveliness().declare_token(keys.node(suit, segment))
        self.key = keys.imu(suit, segment)
        self.token_only = token_only
        self.halt = threading.Event()

    def run(self) -> None:
        pub = self.session.declare_publisher(self.key)
        seq = 0
        next_t = time.monotonic()
        while not self.halt.is_set():
            t_us = np.array([time.monotonic_ns() // 1000], dtype=np.int64)
            pub.put(wire.encode_batch(7, seq, t_us, np.zeros((1, 3)), np.array([[0.0, 0.0, 9.81]]),
                                      np.array([[20.0, 0.0, -40.0]])))
            seq += 1
            next_t += 0.01
            self.halt.wait(max(0.0, next_t - time.monotonic()))

    def close(self) -> None:
        self.halt.set()
        if self.is_alive():
            self.join(2.0)
        self.session.close()


class Server:
    """A runtime with its own zenoh session and recorder (what ``bodycap serve`` wires)."""

    def __init__(self, endpoint: str, server_id: str, suits: str, sessions: Path, api_url: str | None = None):
        self.session = zenoh.open(_client(endpoint))
        self.recorder = Recorder(sessions, server_id=server_id, min_stream_s=0.3, idle_timeout_s=2.0)
        self.runtime = Runtime(self.session, RuntimeConfig(suits=suits, frame_rate_hz=50.0),
                               recorder=self.recorder, server_id=server_id, api_url=api_url)
        self.closed = False

    def start(self) -> Server:
        try:
            self.runtime.start()
        except Exception:
            self.close()
            raise
        return self

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.runtime.close()
            self.session.close()
            self.recorder.close()


class Observer:
    """A client of ``bodycap/<suit>/pose``: every frame's (seq, time)."""

    def __init__(self, endpoint: str, suit: str):
        self.session = zenoh.open(_client(endpoint))
        self.frames: list[tuple[int, float]] = []
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber(keys.pose(suit), self._on)

    def _on(self, sample) -> None:
        doc = json.loads(sample.payload.to_bytes())
        with self._lock:
            self.frames.append((doc["seq"], doc["time"]))

    def snapshot(self) -> list[tuple[int, float]]:
        with self._lock:
            return list(self.frames)

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def _client(endpoint: str) -> zenoh.Config:
    config = build_config("client", connect=[endpoint])
    config.insert_json5("mode", '"client"')  # through the router, as on a lab network
    return config


@pytest.fixture
def network():
    """``(endpoint, things)``: a zenoh router session; everything appended to ``things`` is closed."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = build_config("server", listen=[endpoint], connect=[])
    config.insert_json5("mode", '"router"')  # routes between the peers, as ``bodycap router`` does
    hub = zenoh.open(config)
    things: list = []
    yield endpoint, things
    for thing in reversed(things):
        thing.close()
    hub.close()


def _start(things, server: Server) -> Server:
    things.append(server)
    return server.start()


def _node(things, node: Node) -> Node:
    things.append(node)
    node.start()
    return node


def test_overlapping_servers_one_owns_the_other_stands_by_then_takes_over(network, tmp_path):
    endpoint, things = network
    a = _start(things, Server(endpoint, "srv-a", "*", tmp_path / "a"))
    _node(things, Node(endpoint, "s1"))
    assert wait_until(lambda: a.runtime.registry.names() == ["s1"], 10.0), "the first server did not own s1"
    b = _start(things, Server(endpoint, "srv-b", "*", tmp_path / "b"))
    observer = Observer(endpoint, "s1")
    things.append(observer)

    # exactly one server fuses, publishes and records s1; the other reports the conflict
    assert wait_until(lambda: b.runtime.ownership.standby() == {"s1": ["srv-a"]}, 10.0)
    assert wait_until(lambda: len(observer.snapshot()) >= 100, 10.0)
    seqs = [s for s, _ in observer.snapshot()]
    assert all(y == x + 1 for x, y in zip(seqs, seqs[1:])), "two sequence counters interleaved"
    assert b.runtime.suits() == [] and b.runtime.metrics()["standby_suits"] == 1.0
    # the standby's refused samples are counted as another server's, not as unknown segments
    assert wait_until(lambda: b.runtime.ingest.counters.rejected_by_reason().get("not_owner", 0) > 0, 10.0)
    assert "unknown_segment" not in b.runtime.ingest.counters.rejected_by_reason()
    assert a.runtime.suit("s1").server_id == "srv-a"
    assert {d.suit: d.owner for d in b.runtime.directory().suits} == {"s1": "srv-a"}
    assert wait_until(lambda: a.recorder.list_sessions(), 10.0)
    assert all("_srv-a_" in s.id for s in a.recorder.list_sessions())
    assert b.recorder.list_sessions() == [] and not list((tmp_path / "b").glob("*.mcap"))

    # the owner goes: the standby takes the suit over; frames resume within the goal
    n_before = len(observer.snapshot())
    a.close()
    assert wait_until(lambda: b.runtime.registry.names() == ["s1"], 10.0), "the standby did not take s1 over"
    assert wait_until(lambda: len(observer.snapshot()) >= n_before + 50, 10.0)
    frames = observer.snapshot()
    # the new owner's frames start their own sequence at 0: where the counter restarts
    restart = next(i for i in range(1, len(frames)) if frames[i][0] < frames[i - 1][0])
    assert frames[restart][0] == 0
    seqs = [s for s, _ in frames[restart:]]
    assert all(y == x + 1 for x, y in zip(seqs, seqs[1:])), "one counter after the takeover"
    gap = frames[restart][1] - frames[restart - 1][1]
    print(f"failover gap of frames: {gap:.3f} s (goal ≤ {GAP_GOAL_S} s)")
    assert gap <= GAP_GOAL_S
    assert b.runtime.ownership.standby() == {} and b.runtime.metrics()["ownership_takeovers_total"] == 1.0
    assert b.runtime.suit("s1").server_id == "srv-b"
    assert wait_until(lambda: b.recorder.list_sessions(), 10.0)
    assert all(s.id.startswith("s1_srv-b_") for s in b.recorder.list_sessions())


def test_the_directory_lists_every_servers_suits_and_unowned_nodes(network, tmp_path):
    endpoint, things = network
    a = _start(things, Server(endpoint, "srv-a", "s1", tmp_path / "a", api_url="http://127.0.0.1:8001"))
    b = _start(things, Server(endpoint, "srv-b", "s2", tmp_path / "b", api_url="http://127.0.0.1:8002"))
    for suit in ("s1", "s2", "s3"):  # s3: no server's --suits matches it
        _node(things, Node(endpoint, suit))

    def listed():
        d = a.runtime.directory()
        return {s.suit: (s.state, s.owner, s.owner_url, s.nodes) for s in d.suits}

    want = {"s1": ("owned", "srv-a", "http://127.0.0.1:8001", ["pelvis"]),
            "s2": ("owned", "srv-b", "http://127.0.0.1:8002", ["pelvis"]),
            "s3": ("unowned", None, None, ["pelvis"])}
    assert wait_until(lambda: listed() == want, 10.0), listed()
    servers = {s.server_id: (s.api_url, s.suits, s.this) for s in a.runtime.directory().servers}
    assert servers == {"srv-a": ("http://127.0.0.1:8001", ["s1"], True),
                       "srv-b": ("http://127.0.0.1:8002", ["s2"], False)}
    assert wait_until(lambda: {s.suit: s.owner for s in b.runtime.directory().suits}
                      == {"s1": "srv-a", "s2": "srv-b", "s3": None}, 10.0)


def test_a_second_server_with_the_same_id_is_refused(network, tmp_path):
    endpoint, things = network
    _start(things, Server(endpoint, "srv-a", "*", tmp_path / "a"))
    twin = Server(endpoint, "srv-a", "*", tmp_path / "twin")
    with pytest.raises(ServerIdTaken, match="srv-a"):
        twin.start()


def test_two_claims_at_once_leave_one_owner_the_lowest_id_when_both_claimed(network):
    endpoint, things = network
    from server.live.ownership import Ownership

    sessions = [zenoh.open(_client(endpoint)) for _ in range(2)]
    lost: list[str] = []
    high = Ownership("srv-z", on_lost=lost.append).start(sessions[0])
    low = Ownership("srv-a").start(sessions[1])
    for thing in (*sessions, low, high):
        things.append(thing)
    claims = (high.owns("s9"), low.owns("s9"))  # back to back: usually before either token arrives
    owners = lambda: (high.owned(), low.owned())  # noqa: E731
    assert wait_until(lambda: [] in owners() and ["s9"] in owners()
                      and (high.standby() or low.standby()), 10.0), owners()
    if claims == (True, True):  # a tie: the lower id keeps it, the other released it
        assert owners() == ([], ["s9"]) and high.yielded == 1 and lost == ["s9"]
        assert high.standby() == {"s9": ["srv-a"]}
