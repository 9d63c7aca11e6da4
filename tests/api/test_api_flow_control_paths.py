"""Both ways the streams see a client that stopped reading, over a real uvicorn server.

With uvicorn, :func:`api.streaming.find_transport` finds the connection's asyncio transport and
the sender goes by its write buffer; behind an ASGI layer that hides the transport it finds
nothing and the sender goes by its blocked sends.  Either way a client that never reads gets
only the newest frame, is cut by the watchdog, and never slows a healthy client.
"""

from __future__ import annotations

import asyncio
import json
import time

import pytest
import websockets
from api_synthetic import SyntheticView
from ws_raw import raw_ws_socket

from api import HttpServer, create_app

#: without a transport the socket keeps the kernel's own send buffer (up to a few MiB on Linux),
#: so the fallback test streams large frames (~25 KB: 150 segments) to fill it within seconds
MANY_SEGMENTS = tuple(f"seg{i}" for i in range(150))


class HiddenTransport:
    """An ASGI wrapper whose ``send`` is an object, not a closure over uvicorn's: no transport
    can be found behind it (as under an ASGI server other than uvicorn)."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        await self.app(scope, receive, _Send(send))


class _Send:
    __slots__ = ("_target",)

    def __init__(self, target):
        self._target = target

    async def __call__(self, message):
        await self._target(message)


def _wait_until(predicate, timeout_s: float):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())


async def _healthy_client(url: str, done, timeout_s: float) -> list[int]:
    """Sequence numbers read until ``done()`` (checked after each frame) or ``timeout_s``."""
    seqs = []
    async with websockets.connect(url, open_timeout=5, max_size=None) as ws:
        deadline = time.monotonic() + timeout_s
        while not done() and (left := deadline - time.monotonic()) > 0:
            try:
                seqs.append(json.loads(await asyncio.wait_for(ws.recv(), left))["seq"])
            except TimeoutError:
                break
    return seqs


def _stuck_client_is_cut_without_slowing_a_healthy_one(server: HttpServer, hub) -> list:
    """Returns the transports the hub found for the stuck client."""
    stuck = raw_ws_socket(server.port, rcvbuf=4096)
    try:
        assert _wait_until(lambda: hub.client_counts()["ws"] == 1, 5.0)
        transports = [sub.transport for subs in hub.subscribers.values() for sub in subs]
        url = server.url.replace("http://", "ws://") + "/api/v1/suits/s1/stream"
        # the healthy client reads on while the stuck one is held to the newest frame and cut
        seqs = asyncio.run(_healthy_client(url, lambda: hub.stats.disconnects.get("stalled", 0) >= 1, 20.0))
        assert hub.stats.disconnects.get("stalled", 0) == 1, "the stuck client was not cut"
        assert hub.stats.frames_dropped["write_buffer"] > 0  # before that, it got the newest only
        assert len(seqs) >= 100 and seqs == sorted(seqs)
        assert len(seqs) >= 0.98 * (seqs[-1] - seqs[0] + 1)  # the healthy client missed nothing
        assert _wait_until(lambda: hub.client_counts()["ws"] == 0, 2.0)
        return transports
    finally:
        stuck.close()


def test_with_uvicorns_transport_the_write_buffer_shows_a_client_that_stopped_reading(view):
    app = create_app(view, demo=True, stall_timeout_s=1.5)
    with HttpServer(app, "127.0.0.1", 0) as server:
        transports = _stuck_client_is_cut_without_slowing_a_healthy_one(server, app.state.hub)
    assert len(transports) == 1 and transports[0] is not None  # found: the write-buffer path ran


@pytest.fixture
def big_frames():
    view = SyntheticView(segments=MANY_SEGMENTS).start()
    yield view
    view.stop()


def test_without_a_transport_blocked_sends_show_a_client_that_stopped_reading(big_frames):
    app = create_app(big_frames, demo=True, stall_timeout_s=1.5)
    with HttpServer(HiddenTransport(app), "127.0.0.1", 0) as server:
        transports = _stuck_client_is_cut_without_slowing_a_healthy_one(server, app.state.hub)
    assert transports == [None]
