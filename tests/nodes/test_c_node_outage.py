"""Link loss: the C node's link to the server is cut for 2 s through a TCP proxy (the server
keeps running, so its sequence checker sees the whole stream).  The node keeps sampling into its
ring, reconnects with backoff and resends: no sample is lost when the ring covers the outage
(the server drops the resent duplicates as ``seq_repeat``); beyond it the node counts what it
dropped, and the server's ``seq_gap`` is that count plus at most what was in flight at the cut.
"""

from __future__ import annotations


from pipeline_helpers import query_status
from c_node_helpers import (FrameCollector, Proxy, all_live, client_session, counters, free_port, start_c_node,
                            start_server, stop, suit_status, time, wait_until)

SUIT = "ol"
SEGMENTS = ["pelvis", "thigh_l", "thigh_r"]


def run_outage(c_node, tmp_path, outage_s: float, *extra: str) -> tuple[dict, dict]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    server = start_server(tmp_path, SUIT, endpoint)
    session = client_session(endpoint)
    frames = FrameCollector(session, SUIT)
    proxy = Proxy(port)
    # the server answers (an error for a suit it has not seen yet) before the node starts, so
    # the node's buffer is not filled by the server's start-up
    assert wait_until(lambda: query_status(session, f"bodycap/{SUIT}/status", timeout=1.0), 30.0)
    log = tmp_path / "node.log"
    node = start_c_node(c_node, log, "--suit", SUIT, "--segments", ",".join(SEGMENTS), "--connect", proxy.endpoint,
                        "--rate", "100", "--batch", "10", *extra)
    try:
        assert frames.wait_for(all_live(SEGMENTS), 20.0) is not None, log.read_text()
        proxy.cut()
        t_cut = time.monotonic()
        assert wait_until(lambda: "closed" in log.read_text(), 10.0), log.read_text()
        wait_until(lambda: time.monotonic() - t_cut >= outage_s, outage_s + 1.0)
        proxy.restore()
        n_connected = log.read_text().count("connected to")
        assert wait_until(lambda: log.read_text().count("connected to") > n_connected, 15.0), log.read_text()
        t_back = time.time()
        assert frames.wait_for(all_live(SEGMENTS), 10.0) is not None, log.read_text()
        # the backlog (at most 16 batches per segment and poll) is drained within a second
        wait_until(lambda: time.time() - t_back >= 1.5, 3.0)
        status = suit_status(session, SUIT)
    finally:
        assert stop(node) == 0
        frames.close()
        session.close()
        proxy.close()
        stop(server)
    drops = {s["name"]: s["drops"] for s in status["segments"] if s["name"] in SEGMENTS}
    return drops, counters(log)


def test_after_an_outage_the_node_reconnects_resends_and_its_segments_are_live_again(c_node, tmp_path):
    drops, c = run_outage(c_node, tmp_path, 2.0)
    assert c["link_losses"] >= 1 and c["connects"] >= 2 and c["resent_samples"] > 0, c
    assert set(drops) == set(SEGMENTS)


def test_an_outage_the_buffer_covers_loses_no_sample(c_node, tmp_path):
    drops, c = run_outage(c_node, tmp_path, 2.0)
    assert c["overflow_dropped"] == 0, c
    for name, d in drops.items():
        assert d.get("seq_gap", 0) == 0, (name, d)


def test_beyond_the_buffer_the_node_counts_the_dropped_samples(c_node, tmp_path):
    drops, c = run_outage(c_node, tmp_path, 3.0, "--buffer-s", "3")
    assert c["overflow_dropped"] > 0 and c["connects"] >= 2, c
    gap = sum(d.get("seq_gap", 0) for d in drops.values())
    # what the node counts, plus at most what was in flight at the cut (resend candidates the
    # full ring gave up: two batches per segment here)
    assert c["overflow_dropped"] <= gap <= c["overflow_dropped"] + 2 * 10 * len(SEGMENTS), (drops, c)
