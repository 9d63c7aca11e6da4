"""Fan-out of skeleton frames to WebSocket and SSE clients, with flow control.

The runtime calls :meth:`FrameHub.listener` on its frame thread; the hub hands each frame to the
event loop once (``call_soon_threadsafe``) and offers it to every subscriber of that suit.  A
:class:`Subscriber` holds at most a few frames, never a backlog:

* **credit mode** (a client that acknowledges, see docs/api.md): at most ``window`` frames are
  sent and not yet acknowledged; while the window is full only the newest frame is kept;
* **without the client's cooperation**: a client that does not take what it is sent is seen
  through :func:`client_backed_up` — the asyncio transport holds bytes the kernel would not
  take (``transport.get_write_buffer_size()``, every platform); the kernel send buffer of each
  stream socket is kept small (``SO_SNDBUF``) so that happens early.  Where the transport
  cannot be found (:func:`find_transport` gives ``None``: another ASGI server) a send that
  does not complete stands for the same thing.  Either way only the newest frame is kept, and
  a client that stays blocked for ``stall_timeout_s`` is disconnected by the watchdog.

This module must never block the event loop, never wait on a client without a bound, and never
let one client's slowness delay another's frames.
"""

from __future__ import annotations

import asyncio
import json
import logging
import socket
import time
from bisect import bisect_left
from collections import deque
from typing import Callable

from server.interface import RuntimeView
from server.schemas import SkeletonFrame

log = logging.getLogger("bodycap.api.streams")

#: bucket upper bounds (seconds) of the frame-age-at-send histogram
LATENCY_BUCKETS = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)

MAX_WINDOW = 64
#: ``SO_SNDBUF`` asked for on each stream socket: once a client stops reading, this much (Linux
#: doubles the figure for its bookkeeping: about 50 KiB of frames on loopback) waits in the
#: kernel before the transport starts buffering and the client counts as backed up
STREAM_SNDBUF_BYTES = 32 * 1024


class Outgoing:
    """One frame on its way out: encoded once, re-encoded once per distinct segment selection."""

    __slots__ = ("frame", "seq", "time", "text", "_selected")

    def __init__(self, frame: SkeletonFrame, data: bytes):
        self.frame = frame
        self.seq = frame.seq
        self.time = frame.time
        self.text = data.decode("utf-8")
        self._selected: dict[frozenset, str] | None = None

    def text_for(self, segments: frozenset | None) -> str:
        if segments is None:
            return self.text
        if self._selected is None:
            self._selected = {}
        text = self._selected.get(segments)
        if text is None:
            chosen = {k: v for k, v in self.frame.segments.items() if k in segments}
            text = self.frame.model_copy(update={"segments": chosen}).model_dump_json()
            self._selected[segments] = text
        return text


class StreamStats:
    """Counters of the streams (shown at /metrics)."""

    def __init__(self):
        self.frames_sent = {"ws": 0, "sse": 0}
        self.frames_dropped = {"credit": 0, "write_buffer": 0, "queue": 0}
        self.disconnects = {"client": 0, "stalled": 0, "shutdown": 0, "error": 0}
        self.bad_client_messages = 0
        self.connections_total = {"ws": 0, "sse": 0}
        self.latency_counts = [0] * (len(LATENCY_BUCKETS) + 1)
        self.latency_sum = 0.0
        self.latency_n = 0

    def observe_latency(self, seconds: float) -> None:
        self.latency_sum += seconds
        self.latency_n += 1
        self.latency_counts[bisect_left(LATENCY_BUCKETS, seconds)] += 1


def find_transport(send: Callable) -> asyncio.Transport | None:
    """The asyncio transport behind an ASGI ``send`` callable, when it can be found.

    ASGI gives an application no handle on its connection; this is the one place that looks
    for it, and only uvicorn's layout is known: its protocol's bound ``send``, possibly wrapped
    in closures by Starlette's middleware.  ``None`` elsewhere — the streams then detect a
    client that stopped reading by its blocked sends (see the module docstring).
    """
    seen = 0
    todo = [send]
    while todo and seen < 16:
        obj = todo.pop()
        seen += 1
        owner = getattr(obj, "__self__", None)
        transport = getattr(owner, "transport", None)
        if transport is not None and hasattr(transport, "get_write_buffer_size"):  # asyncio or uvloop
            return transport
        for cell in getattr(obj, "__closure__", None) or ():
            try:
                todo.append(cell.cell_contents)
            except ValueError:
                pass
    return None


def client_backed_up(transport: asyncio.Transport | None) -> bool:
    """Whether a client is not taking what it is sent: its transport holds bytes the kernel's
    send buffer had no room for.  ``False`` without a transport (the sender then goes by its
    blocked sends alone)."""
    if transport is None:
        return False
    try:
        return transport.get_write_buffer_size() > 0
    except (AttributeError, RuntimeError, OSError):  # a transport closing under us
        return False


def shrink_send_buffer(transport: asyncio.Transport | None, size: int = STREAM_SNDBUF_BYTES) -> None:
    """Keep the kernel send buffer of a stream socket small so a stalled reader shows up early."""
    if transport is None:
        return
    sock = transport.get_extra_info("socket")
    if sock is None:
        return
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, size)
    except OSError:
        pass


class Subscriber:
    """One client of one suit's frames (WebSocket or SSE)."""

    def __init__(self, hub: "FrameHub", suit: str, kind: str, *, segments: frozenset | None = None,
                 rate_hz: float | None = None, window: int | None = None, queue_len: int = 16,
                 transport: asyncio.Transport | None = None):
        self.hub = hub
        self.suit = suit
        self.kind = kind
        self.segments = segments
        self.interval = 1.0 / rate_hz if rate_hz else 0.0
        self.window = window or 4
        self.credit_mode = window is not None
        self.pending: deque[Outgoing] = deque()
        self.queue_len = queue_len
        self.inflight: deque[int] = deque()
        self.event = asyncio.Event()
        self.closed = False
        self.close_reason = "client"
        self.transport = transport
        self.last_time = float("-inf")
        self.last_seq = -1
        self.send_started: float | None = None
        self.sending = False  # a WebSocket send is in progress (it returns at once unless blocked)
        self.blocked_since: float | None = None
        self.sent = 0

    # --- called by the hub (event loop) -------------------------------------------------
    def offer(self, item: Outgoing) -> None:
        if item.seq <= self.last_seq:  # already offered (the latest frame given at subscribe)
            return
        self.last_seq = item.seq
        if self.interval and item.time - self.last_time < self.interval * 0.9:
            return
        self.last_time = item.time
        self.pending.append(item)
        if self.credit_mode and len(self.inflight) >= self.window:
            self._keep_newest("credit")  # the window is full: only the newest frame waits
        elif self.sending:
            self._keep_newest("write_buffer")  # the last send has not completed: the client is behind
        elif len(self.pending) > self.queue_len:
            self.pending.popleft()
            self.hub.stats.frames_dropped["queue"] += 1
        self.event.set()

    def close(self, reason: str) -> None:
        if not self.closed:
            self.closed = True
            self.close_reason = reason
        self.event.set()

    # --- called by the client's receive loop --------------------------------------------
    def on_client_message(self, text: str | None) -> None:
        """Apply an ack/window message; anything else is counted and ignored."""
        try:
            message = json.loads(text) if text else None
        except ValueError:
            message = None
        if not isinstance(message, dict):
            self.hub.stats.bad_client_messages += 1
            return
        understood = False
        window = message.get("window")
        if isinstance(window, int) and not isinstance(window, bool) and 1 <= window <= MAX_WINDOW:
            self.window = window
            self.credit_mode = True
            understood = True
        ack = message.get("ack")
        if isinstance(ack, int) and not isinstance(ack, bool):
            self.credit_mode = True
            inflight = self.inflight
            while inflight and inflight[0] <= ack:
                inflight.popleft()
            understood = True
        if not understood:
            self.hub.stats.bad_client_messages += 1
            return
        if self.pending:
            self.event.set()

    # --- the sender ---------------------------------------------------------------------
    def _keep_newest(self, reason: str) -> None:
        pending = self.pending
        while len(pending) > 1:
            pending.popleft()
            self.hub.stats.frames_dropped[reason] += 1

    def next_sendable(self) -> Outgoing | None:
        """The next frame to send now, or ``None`` when flow control holds it back."""
        if not self.pending:
            return None
        if self.credit_mode and len(self.inflight) >= self.window:
            self._keep_newest("credit")
            return None
        if client_backed_up(self.transport):
            self._keep_newest("write_buffer")
            if self.blocked_since is None:
                self.blocked_since = time.monotonic()
            return None
        self.blocked_since = None
        return self.pending.popleft()

    async def run_sender(self, send_text: Callable[[str], "asyncio.Future"]) -> None:
        """Send frames until closed.  ``send_text`` is the transport's send coroutine."""
        stats = self.hub.stats
        loop = asyncio.get_running_loop()
        while not self.closed:
            if not self.pending or self.credit_mode and len(self.inflight) >= self.window:
                self.event.clear()
                await self.event.wait()
                continue
            item = self.next_sendable()
            if item is None:
                # held back by the write buffer: look again soon even if no new frame comes
                self.event.clear()
                try:
                    await asyncio.wait_for(self.event.wait(), 0.02)
                except TimeoutError:
                    pass
                continue
            if self.credit_mode:
                self.inflight.append(item.seq)  # before the send: its ack may come right after
            self.send_started = loop.time()
            self.sending = True
            try:
                await send_text(item.text_for(self.segments))
            finally:
                self.sending = False
            self.send_started = None
            self.sent += 1
            stats.frames_sent[self.kind] += 1
            stats.observe_latency(time.time() - item.time)

    async def next_item(self) -> Outgoing | None:
        """For pull-style streams (SSE): the next frame, or ``None`` once closed.

        Between handing out a frame and being asked for the next one the frame is being sent;
        ``send_started`` marks that time so the watchdog can drop a client whose sends block.
        """
        self.send_started = None
        while not self.closed:
            if self.pending:
                item = self.pending.popleft()
                self.sent += 1
                self.hub.stats.frames_sent[self.kind] += 1
                self.hub.stats.observe_latency(time.time() - item.time)
                self.send_started = asyncio.get_running_loop().time()
                return item
            self.event.clear()
            await self.event.wait()
        return None


class FrameHub:
    """Receives every frame from the runtime and offers it to the subscribers of its suit."""

    def __init__(self, view: RuntimeView, *, stall_timeout_s: float = 5.0):
        self.view = view
        self.stall_timeout_s = stall_timeout_s
        self.stats = StreamStats()
        self.subscribers: dict[str, set[Subscriber]] = {}
        self.loop: asyncio.AbstractEventLoop | None = None
        self._remove_listener: Callable[[], None] | None = None
        self._watchdog: asyncio.Task | None = None
        self.frames_in = 0
        self.frames_lost_loop_closed = 0

    # --- lifecycle (called from the app's lifespan) -------------------------------------
    def start(self) -> None:
        self.loop = asyncio.get_running_loop()
        self._remove_listener = self.view.add_frame_listener(self.listener)
        self._watchdog = self.loop.create_task(self._watch())

    async def stop(self) -> None:
        if self._remove_listener is not None:
            self._remove_listener()
            self._remove_listener = None
        for subs in self.subscribers.values():
            for sub in subs:
                sub.close("shutdown")
        if self._watchdog is not None:
            self._watchdog.cancel()
            self._watchdog = None

    # --- runtime thread -------------------------------------------------------------------
    def listener(self, frame: SkeletonFrame, data: bytes) -> None:
        loop = self.loop
        if loop is None:
            return
        try:
            loop.call_soon_threadsafe(self._dispatch, frame, data)
        except RuntimeError:  # loop closed: the server is shutting down
            self.frames_lost_loop_closed += 1

    # --- event loop -----------------------------------------------------------------------
    def _dispatch(self, frame: SkeletonFrame, data: bytes) -> None:
        self.frames_in += 1
        subs = self.subscribers.get(frame.suit)
        if not subs:
            return
        item = Outgoing(frame, data)
        for sub in subs:
            sub.offer(item)

    def subscribe(self, suit: str, kind: str, **options) -> Subscriber:
        sub = Subscriber(self, suit, kind, **options)
        self.subscribers.setdefault(suit, set()).add(sub)
        self.stats.connections_total[kind] += 1
        latest = self.view.latest_frame(suit)
        if latest is not None:
            sub.offer(Outgoing(latest, latest.model_dump_json().encode()))
        return sub

    def unsubscribe(self, sub: Subscriber) -> None:
        subs = self.subscribers.get(sub.suit)
        if subs is not None and sub in subs:
            subs.discard(sub)
            if not subs:
                del self.subscribers[sub.suit]
            reason = sub.close_reason if sub.closed else "client"
            self.stats.disconnects[reason] = self.stats.disconnects.get(reason, 0) + 1
        sub.close(sub.close_reason)

    def client_counts(self) -> dict[str, int]:
        counts = {"ws": 0, "sse": 0}
        for subs in self.subscribers.values():
            for sub in subs:
                counts[sub.kind] += 1
        return counts

    async def _watch(self) -> None:
        """Disconnect clients whose sends stay blocked (the client stopped reading)."""
        while True:
            await asyncio.sleep(min(0.5, self.stall_timeout_s / 4))
            now_loop = self.loop.time()
            now = time.monotonic()
            for subs in list(self.subscribers.values()):
                for sub in list(subs):
                    stuck_send = sub.send_started is not None and now_loop - sub.send_started > self.stall_timeout_s
                    stuck_buffer = sub.blocked_since is not None and now - sub.blocked_since > self.stall_timeout_s
                    if stuck_send or stuck_buffer:
                        log.warning("disconnecting a %s client of suit %s: not reading for %.1f s",
                                    sub.kind, sub.suit, self.stall_timeout_s)
                        sub.close("stalled")
                        self.unsubscribe(sub)
                        if sub.transport is not None:
                            sub.transport.abort()
                        waker = getattr(sub, "wake_handler", None)
                        if waker is not None:
                            waker()
