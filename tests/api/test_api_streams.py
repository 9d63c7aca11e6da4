"""WebSocket and SSE streams over a real uvicorn server: rate, selection, credit flow control,
protection against clients that stop reading, wake-up on disconnect and bounded shutdown.

Streams are read by frame count, never for a wall-clock window, and checked by sequence
numbers and frame times (figures of speed and latency are in ``tests/bench/bench_api.py``).
"""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import time

import httpx
import websockets
from ws_raw import raw_ws_socket


def ws_url(server, query=""):
    return server.url.replace("http://", "ws://") + "/api/v1/suits/s1/stream" + query


async def collect(url, count, *, timeout=30.0):
    """The first ``count`` frames of the stream at ``url``; fails after ``timeout`` s."""
    frames = []
    async with websockets.connect(url, open_timeout=5) as ws:
        deadline = time.monotonic() + timeout
        while len(frames) < count:
            left = deadline - time.monotonic()
            assert left > 0, f"only {len(frames)} of {count} frames within {timeout} s"
            frames.append(json.loads(await asyncio.wait_for(ws.recv(), left)))
    return frames


class Produced:
    """Every frame the view produced while attached: seq -> time."""

    def __init__(self, view):
        self.times: dict[int, float] = {}
        self.remove = view.add_frame_listener(lambda frame, data: self.times.__setitem__(frame.seq, frame.time))


def wait_until(predicate, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def test_client_that_never_acks_gets_every_frame_in_order(view, serve):
    server = serve(view, demo=True)
    frames = asyncio.run(collect(ws_url(server), 150))
    seqs = [f["seq"] for f in frames]
    assert seqs == sorted(set(seqs)), "in order, none duplicated"
    assert seqs[-1] - seqs[0] + 1 - len(seqs) <= 2  # nothing skipped (an edge frame at most)


def test_rate_parameter_downsamples_and_segments_parameter_selects(view, serve):
    server = serve(view, demo=True)
    produced = Produced(view)
    try:
        frames = asyncio.run(collect(ws_url(server, "?rate=20&segments=pelvis,head"), 20))
    finally:
        produced.remove()
    assert all(set(f["segments"]) == {"pelvis", "head"} for f in frames)
    interval = 1 / 20
    for a, b in zip(frames, frames[1:]):
        # at most 20 frames per second of frame time (a 10 % tolerance)...
        assert b["time"] - a["time"] >= 0.9 * interval, (a["seq"], b["seq"])
        # ...and each one the first frame produced after the interval, none held back longer
        before = produced.times.get(b["seq"] - 1)
        assert before is not None and before - a["time"] < 0.9 * interval, (a["seq"], b["seq"])


def test_bad_stream_requests_are_refused_with_json_before_upgrade(view, serve):
    server = serve(view, demo=True)

    async def status_of(url):
        try:
            async with websockets.connect(url, open_timeout=5):
                return 101, None
        except websockets.InvalidStatus as exc:
            return exc.response.status_code, json.loads(exc.response.body)

    base = server.url.replace("http://", "ws://") + "/api/v1/suits/"
    status, body = asyncio.run(status_of(base + "nosuch/stream"))
    assert status == 404 and body["error"] == "unknown_suit"
    status, body = asyncio.run(status_of(base + "s1/stream?rate=-3"))
    assert status == 422 and "rate" in body["message"]
    status, body = asyncio.run(status_of(base + "s1/stream?segments=wing"))
    assert status == 404 and "wing" in body["message"]
    status, body = asyncio.run(status_of(base + "s1/stream?window=0"))
    assert status == 422


def test_credit_window_holds_frames_until_acknowledged_then_sends_the_newest(view, serve):
    server = serve(view, demo=True)

    async def scenario():
        async with websockets.connect(ws_url(server, "?window=2"), open_timeout=5) as ws:
            got = [json.loads(await asyncio.wait_for(ws.recv(), 10)) for _ in range(2)]
            try:
                extra = await asyncio.wait_for(ws.recv(), 0.5)  # the silence under test
            except TimeoutError:
                extra = None
            newest = view.latest_frame("s1").seq
            await ws.send(json.dumps({"ack": got[-1]["seq"]}))
            after = json.loads(await asyncio.wait_for(ws.recv(), 10))
            return got, extra, after, newest

    got, extra, after, newest = asyncio.run(scenario())
    assert extra is None, "a third frame was sent with two unacknowledged"
    assert newest > got[-1]["seq"] + 1, "the view went on producing frames meanwhile"
    # the frame sent on the ack is the newest one (the view's latest may not have reached the hub
    # yet: one frame of slack), not the oldest held back
    assert after["seq"] >= newest - 1, (after["seq"], newest)


def test_slow_acknowledging_client_stays_within_250_ms_of_the_newest_frame(view, serve):
    server = serve(view, demo=True)

    async def slow():
        pairs = []  # (the view's newest seq when acking, the seq of the next frame received)
        newest = None
        async with websockets.connect(ws_url(server, "?window=1"), open_timeout=5) as ws:
            for _ in range(12):
                frame = json.loads(await asyncio.wait_for(ws.recv(), 10))
                if newest is not None:
                    pairs.append((newest, frame["seq"]))
                await asyncio.sleep(0.2)  # 5 frames/s of "work": the slowness under test
                newest = view.latest_frame("s1").seq
                await ws.send(json.dumps({"ack": frame["seq"]}))
        return pairs

    pairs = asyncio.run(slow())
    # each frame after an ack is the newest (one frame of slack: the view's latest may not have
    # reached the hub yet), never one held back during the 200 ms of work
    assert all(seq >= newest - 1 for newest, seq in pairs), pairs


def test_client_that_stops_reading_is_cut_to_newest_then_dropped_without_slowing_others(view, serve):
    server = serve(view, demo=True, stall_timeout_s=1.5)
    hub = server.app.state.hub
    stuck = raw_ws_socket(server.port, rcvbuf=4096)  # never reads, never acks
    try:
        frames = asyncio.run(collect(ws_url(server), 300))
        seqs = [f["seq"] for f in frames]
        assert seqs == sorted(set(seqs))
        assert len(seqs) >= 0.98 * (seqs[-1] - seqs[0] + 1)  # the healthy client misses nothing
        assert wait_until(lambda: hub.stats.frames_dropped["write_buffer"] > 0, 10.0), hub.stats.frames_dropped
        assert wait_until(lambda: hub.stats.disconnects.get("stalled", 0) == 1, 15.0), hub.stats.disconnects
        assert wait_until(lambda: hub.client_counts()["ws"] == 0, 10.0)
    finally:
        stuck.close()


def test_handler_wakes_up_when_a_client_vanishes(view, serve):
    server = serve(view, demo=True)
    hub = server.app.state.hub
    sock = raw_ws_socket(server.port)
    assert wait_until(lambda: hub.client_counts()["ws"] == 1, 10.0)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    sock.close()  # RST: no close frame
    assert wait_until(lambda: hub.client_counts()["ws"] == 0, 10.0)


def test_shutdown_does_not_wait_on_a_client_that_stopped_reading(view, serve):
    server = serve(view, demo=True, stall_timeout_s=60)
    hub = server.app.state.hub
    stuck = raw_ws_socket(server.port, rcvbuf=4096)
    sse = httpx.Client().send(httpx.Client().build_request("GET", server.url + "/api/v1/suits/s1/events"),
                              stream=True)
    try:
        assert wait_until(lambda: (hub.client_counts()["ws"], hub.client_counts()["sse"]) == (1, 1), 10.0)
        assert wait_until(lambda: hub.stats.frames_dropped["write_buffer"] > 0, 10.0), "the stuck client never backed up"
        thread = server._thread
        server.stop()
        # the server thread ended: shutdown cut the stuck client instead of waiting for it (its
        # stall timeout is 60 s, far beyond stop()'s bounded wait)
        assert not thread.is_alive()
    finally:
        stuck.close()
        sse.close()


def test_sse_stream_sends_frame_events_with_seq_ids(view, serve):
    server = serve(view, demo=True)
    events = []
    with httpx.stream("GET", server.url + "/api/v1/suits/s1/events?limit=5&segments=torso", timeout=5) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        event = {}
        for line in r.iter_lines():
            if not line:
                if event:
                    events.append(event)
                event = {}
                continue
            key, _, value = line.partition(": ")
            event[key] = value
    assert len(events) == 5 and all(e["event"] == "frame" for e in events)
    frames = [json.loads(e["data"]) for e in events]
    assert [str(f["seq"]) for f in frames] == [e["id"] for e in events]
    assert all(set(f["segments"]) == {"torso"} for f in frames)
    r = httpx.get(server.url + "/api/v1/suits/nosuch/events")
    assert r.status_code == 404 and r.json()["error"] == "unknown_suit"


def test_frames_are_not_compressed_per_client(view, serve):
    server = serve(view, demo=True)

    async def extensions():
        async with websockets.connect(ws_url(server), open_timeout=5) as ws:  # offers permessage-deflate
            return ws.response.headers.get("Sec-WebSocket-Extensions")

    assert asyncio.run(extensions()) is None


def test_sse_reader_that_stops_reading_is_dropped(view, serve):
    server = serve(view, demo=True, stall_timeout_s=1.5)
    hub = server.app.state.hub
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", server.port))
    sock.sendall(f"GET /api/v1/suits/s1/events HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n\r\n".encode())
    try:
        assert wait_until(lambda: hub.client_counts()["sse"] == 1, 10.0)
        assert wait_until(lambda: hub.stats.disconnects.get("stalled", 0) == 1, 20.0), hub.stats.disconnects
        assert wait_until(lambda: hub.client_counts()["sse"] == 0, 10.0)
    finally:
        sock.close()
