"""bodycap-c-node against a real ``bodycap serve``: directly (the server is a zenoh peer on its
listening endpoint, the node a zenoh-pico client) and through a zenoh router (both clients of it).

15 segments from one C process at 100 Hz: frames at the server's rate with every segment live;
the node killed: every segment stale within 1 s; restarted: they recover.  An unreachable
endpoint at start: the node retries with a clear message and connects once the server is up.
"""

from __future__ import annotations

import signal

import numpy as np
import pytest

from c_node_helpers import (FULL_BODY, LIVE, FrameCollector, all_live, client_session, counters, free_port,
                            start_c_node, start_router, start_server, stop, suit_status, time, wait_until)

SUIT = "cn"


def node_args(endpoint: str, *extra: str) -> list[str]:
    return ["--suit", SUIT, "--segments", ",".join(FULL_BODY), "--connect", endpoint, "--rate", "100",
            "--batch", "10", *extra]


def check_streaming(frames: FrameCollector, session, seconds: float = 2.0) -> None:
    """Every frame of a window shows all 15 segments live, the frames step at the server's frame
    period (from their own sequence numbers and times, not from a wall-clock count), and no
    sample went missing between the node's batches."""
    first = frames.wait_for(all_live(FULL_BODY), 20.0)
    assert first is not None, f"no frame with every segment live; last: {frames.latest()}"
    before = {s["name"]: s["samples"] for s in suit_status(session, SUIT)["segments"]}
    t0 = time.time()
    wait_until(lambda: len(frames.since(t0)) >= 50 and time.time() - t0 >= seconds, seconds + 20.0)
    got = [d for _, d in frames.since(t0)]
    assert len(got) >= 50, f"only {len(got)} frames"
    assert all(all_live(FULL_BODY)(d) for d in got)
    seqs = np.array([d["seq"] for d in got], dtype=float)
    times = np.array([d["time"] for d in got], dtype=float)
    assert np.all(np.diff(seqs) > 0), "frames out of order"
    period = np.median(np.diff(times) / np.diff(seqs))
    assert abs(period - 0.01) <= 0.001, f"frame period {period * 1e3:.2f} ms at a 100 Hz server rate"
    status = suit_status(session, SUIT)
    by_name = {s["name"]: s for s in status["segments"]}
    for name in FULL_BODY:
        assert by_name[name]["samples"] > before[name], (name, "no new samples")
        assert "seq_gap" not in by_name[name]["drops"], (name, by_name[name]["drops"])


@pytest.fixture
def direct(c_node, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = start_server(tmp_path, SUIT, endpoint)
    session = client_session(endpoint)
    frames = FrameCollector(session, SUIT)
    procs = []
    yield endpoint, session, frames, procs
    for p in procs:
        stop(p)
    frames.close()
    session.close()
    stop(server)


def test_fifteen_segments_from_one_c_process_then_killed_stale_then_restarted(c_node, direct, tmp_path):
    endpoint, session, frames, procs = direct
    procs.append(start_c_node(c_node, tmp_path / "node1.log", *node_args(endpoint)))
    check_streaming(frames, session)
    t_kill = time.time()
    procs[0].send_signal(signal.SIGKILL)
    procs[0].wait(5)
    stale = frames.wait_for(lambda d: all(d["segments"][s]["status"] == "stale" for s in FULL_BODY), 3.0)
    assert stale is not None, "the killed node's segments never all went stale"
    # the frame's own server time says when the server saw them stale (not when it reached us)
    assert stale[1]["time"] - t_kill <= 1.0, f"stale after {stale[1]['time'] - t_kill:.2f} s"
    procs.append(start_c_node(c_node, tmp_path / "node2.log", *node_args(endpoint)))
    back = frames.wait_for(all_live(FULL_BODY), 15.0)
    assert back is not None, (tmp_path / "node2.log").read_text()
    assert stop(procs[1]) == 0
    assert counters(tmp_path / "node2.log")["samples"] > 0


def test_a_stopped_c_node_withdraws_its_liveliness_tokens(c_node, direct, tmp_path):
    endpoint, session, frames, procs = direct
    tokens = []
    sub = session.liveliness().declare_subscriber(f"bodycap/{SUIT}/node/*",
                                                  lambda s: tokens.append((str(s.key_expr), str(s.kind))),
                                                  history=True)
    try:
        procs.append(start_c_node(c_node, tmp_path / "node.log", "--suit", SUIT, "--segments", "pelvis,hand_r",
                                  "--connect", endpoint))
        want = {(f"bodycap/{SUIT}/node/{s}", "SampleKind.PUT") for s in ("pelvis", "hand_r")}
        assert wait_until(lambda: want <= set(tokens), 10.0), tokens
        assert stop(procs[0]) == 0
        gone = {(f"bodycap/{SUIT}/node/{s}", "SampleKind.DELETE") for s in ("pelvis", "hand_r")}
        assert wait_until(lambda: gone <= set(tokens), 5.0), tokens
    finally:
        sub.undeclare()


def test_c_node_to_router_to_server_in_client_mode(c_node, tmp_path):
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(router_ep)
    server = start_server(tmp_path, SUIT, via_router=router_ep)
    session = client_session(router_ep)
    frames = FrameCollector(session, SUIT)
    node = start_c_node(c_node, tmp_path / "node.log", *node_args(router_ep))
    try:
        check_streaming(frames, session)
    finally:
        stop(node)
        frames.close()
        session.close()
        stop(server)
        stop(router)


def test_unreachable_endpoint_at_start_retries_with_a_clear_message(c_node, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "node.log"
    node = start_c_node(c_node, log, "--suit", SUIT, "--segments", "pelvis", "--connect", endpoint)
    server = session = frames = None
    try:
        assert wait_until(lambda: log.read_text().count("cannot reach") >= 2, 10.0), log.read_text()
        assert f"cannot reach {endpoint}" in log.read_text() and "retrying" in log.read_text()
        assert node.poll() is None, "the node keeps trying"
        server = start_server(tmp_path, SUIT, endpoint)
        session = client_session(endpoint)
        frames = FrameCollector(session, SUIT)
        assert frames.wait_for(all_live(["pelvis"]), 20.0) is not None, log.read_text()
    finally:
        stop(node)
        if frames:
            frames.close()
            session.close()
        if server:
            stop(server)
    c = counters(log)
    assert c["connect_failures"] >= 2 and c["connects"] == 1
    assert c["overflow_dropped"] >= 0


def test_the_first_batches_of_a_session_reach_the_peer(c_node, tmp_path):
    """A node that has just connected holds its batches until its peer answers (at most 2 s):
    a subscriber that was there first sees every segment from sequence 0 and every message."""
    from server.protocol import wire, zenoh_config
    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    peer = zenoh.open(zenoh_config.build_config("server", listen=[endpoint]))
    seqs: dict[str, list[int]] = {}
    segments = FULL_BODY[:5]

    def on_sample(sample):
        batch = wire.decode_batch(bytes(sample.payload.to_bytes()))
        seqs.setdefault(str(sample.key_expr).rsplit("/", 1)[1], []).append(batch.seq)

    sub = peer.declare_subscriber(f"bodycap/{SUIT}/imu/*", on_sample)
    try:
        node = start_c_node(c_node, tmp_path / "node.log", "--suit", SUIT, "--segments", ",".join(segments),
                            "--connect", endpoint, "--rate", "100", "--batch", "1", "--samples", "200")
        assert node.wait(60) == 0, (tmp_path / "node.log").read_text()
        assert wait_until(lambda: all(len(seqs.get(s, [])) >= 200 for s in segments), 10.0), \
            {s: len(v) for s, v in seqs.items()}
        for name in segments:
            assert sorted(seqs[name]) == list(range(200)), (name, seqs[name][:5])
    finally:
        sub.undeclare()
        peer.close()
