"""Markers: labelled instants of a suit, recorded as ``marker`` events for aligning other data.

Two inputs record them through the recording sink (event kind ``marker``, data ``label`` and
``source``):

- the API (``POST /api/v1/suits/{suit}/events``, through :meth:`Markers.mark`): at the time
  given (server wall-clock seconds, at most :data:`MAX_TIME_OFFSET_S` from now) or now;
- a trigger device publishing on ``bodycap/<suit>/sync`` (:class:`SyncInput`, message in
  docs/wire-format.md, "Sync markers").  A message carrying a node-clock time (``t_us``) of a
  segment is placed with that segment's clock aligner — the mapping the segment's samples get —
  when the segment is streaming (and, with ``clock_id``, on that clock); otherwise it is placed
  at its receive time and the event says so (``clock`` ``receive`` and a ``note``).

Further outputs (:attr:`Markers.outputs`, e.g. ``server.live.lsl.LslMarkers``) get every marker
recorded.

Bounds: labels 1–:data:`LABEL_MAX_LEN` characters without control characters; at most
:data:`MAX_PER_SECOND` markers per suit in any second, both inputs together (the API answers
429, the sync input counts the drop); sync payloads of at most :data:`MAX_SYNC_BYTES`; only
suits this runtime holds.  Every sync message dropped is counted by reason
(:attr:`SyncInput.dropped`, in ``/metrics``); the zenoh callback never raises.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from server.interface import TooManyMarkers, UnknownSuit
from server.protocol import keys

if TYPE_CHECKING:
    import zenoh

    from server.interface import RecordingSink
    from server.live.registry import Registry

log = logging.getLogger(__name__)

LABEL_MAX_LEN = 64
MAX_PER_SECOND = 20          # markers per suit in any one second (API and sync together)
MAX_TIME_OFFSET_S = 300.0    # an API marker time at most this far from now
MAX_SYNC_BYTES = 1024
MAX_CLOCK_SKEW_S = 60.0      # a node-clock time mapped further than this from the receive time is not used
_MAX_SUITS_TRACKED = 1024
DROP_REASONS = ("too_large", "bad_key", "bad_message", "bad_label", "unknown_suit", "rate_limited")


def check_label(label: object) -> str:
    """``label`` if it is a valid marker label, else ValueError saying why."""
    if not isinstance(label, str):
        raise ValueError(f"a marker label is a string, got {type(label).__name__}")
    if not 1 <= len(label) <= LABEL_MAX_LEN:
        raise ValueError(f"a marker label has 1–{LABEL_MAX_LEN} characters, got {len(label)}")
    if any(ord(c) < 32 or 127 <= ord(c) < 160 for c in label):
        raise ValueError("a marker label must not contain control characters")
    return label


def check_time(time_s: object, now: float) -> float:
    """An API marker time (s since the Unix epoch; ``None``: ``now``), else ValueError saying why."""
    if time_s is None:
        return now
    if isinstance(time_s, bool) or not isinstance(time_s, (int, float)) or not math.isfinite(time_s):
        raise ValueError("the marker time must be a finite number of seconds since the Unix epoch")
    if abs(time_s - now) > MAX_TIME_OFFSET_S:
        raise ValueError(f"the marker time is {time_s - now:+.1f} s from the server's time; give a time within "
                         f"{MAX_TIME_OFFSET_S:g} s of now (server wall clock, s since the Unix epoch) or none")
    return float(time_s)


class RateLimit:
    """At most ``per_second`` accepted calls per key in any one-second window (thread-safe)."""

    def __init__(self, per_second: int):
        self.per_second = per_second
        self._lock = threading.Lock()
        self._times: collections.OrderedDict[str, collections.deque] = collections.OrderedDict()

    def take(self, key: str, now: float) -> float:
        """0 when the call is allowed (and counted), else the seconds until it would be."""
        with self._lock:
            times = self._times.get(key)
            if times is None:
                times = self._times[key] = collections.deque()
                while len(self._times) > _MAX_SUITS_TRACKED:
                    self._times.popitem(last=False)
            self._times.move_to_end(key)
            while times and now - times[0] >= 1.0:
                times.popleft()
            if len(times) >= self.per_second:
                return max(0.0, 1.0 - (now - times[0]))
            times.append(now)
            return 0.0


def too_many(suit: str, per_second: int) -> TooManyMarkers:
    return TooManyMarkers(f"suit {suit!r} had {per_second} markers in the last second; retry in a second")


class Markers:
    """Records markers of the suits of a registry on a recording sink (see the module docstring)."""

    def __init__(self, registry: Registry, sink: RecordingSink, per_second: int = MAX_PER_SECOND):
        self.registry = registry
        self.sink = sink
        self._limit = RateLimit(per_second)
        self._count_lock = threading.Lock()
        self.recorded = 0
        self.refused = 0
        # further outputs, ``output(suit, label, time_s)`` per marker recorded (server.live.lsl)
        self.outputs: list[Callable[[str, str, float], None]] = []
        self.output_errors = 0

    def known(self, suit: str) -> bool:
        with self.registry.lock:
            try:
                self.registry.require(suit)
            except UnknownSuit:
                return False
        return True

    def record(self, suit: str, label: str, time_s: float, data: dict[str, Any]) -> dict[str, Any] | None:
        """Record a checked marker; ``None`` when the suit's rate is used up."""
        if self._limit.take(suit, time.monotonic()) > 0:
            with self._count_lock:
                self.refused += 1
            return None
        event = {"label": label, **data}
        self.sink.event(suit, "marker", event, time_ns=int(round(time_s * 1e9)))
        with self._count_lock:
            self.recorded += 1
        for output in self.outputs:
            try:
                output(suit, label, time_s)
            except Exception as err:  # an output never fails the marker
                with self._count_lock:
                    self.output_errors += 1
                log.warning("marker output %r failed: %s", output, err)
        return {"suit": suit, "kind": "marker", "time": time_s, "data": event}

    def mark(self, suit: str, label: str, time_s: float | None = None) -> dict[str, Any]:
        """An API marker; raises UnknownSuit, ValueError or :class:`TooManyMarkers`."""
        if not self.known(suit):
            raise UnknownSuit(suit)
        check_label(label)
        time_s = check_time(time_s, time.time())
        event = self.record(suit, label, time_s, {"source": "api"})
        if event is None:
            raise too_many(suit, self._limit.per_second)
        return event


class SyncInput:
    """The subscriber of ``bodycap/<suits>/sync``: trigger messages → ``marker`` events.

    ``clock_of(suit, segment)`` gives ``(clock id of the segment's node or None, its clock aligner
    or None)``.
    """

    def __init__(self, markers: Markers, clock_of: Callable[[str, str], tuple[int | None, Any]], suits: str = "*"):
        self.markers = markers
        self.clock_of = clock_of
        self.suits = suits
        self.received = 0
        self.dropped: dict[str, int] = dict.fromkeys(DROP_REASONS, 0)
        self._lock = threading.Lock()
        self._subscriber = None
        self._last_log = 0.0

    def declare(self, session: zenoh.Session) -> None:
        self._subscriber = session.declare_subscriber(keys.sync_pattern(self.suits), self.on_sample)

    def undeclare(self) -> None:
        sub, self._subscriber = self._subscriber, None
        if sub is not None:
            try:
                sub.undeclare()
            except Exception:  # the session is already closed
                pass

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            recv_time = time.time()
            size = len(sample.payload)
            if size > MAX_SYNC_BYTES:  # not copied
                with self._lock:
                    self.received += 1
                self._drop("too_large", f"{size} bytes (at most {MAX_SYNC_BYTES})")
                return
            self.handle(str(sample.key_expr), sample.payload.to_bytes(), recv_time)
        except Exception:  # never raise into zenoh
            log.exception("sync input failed on %s", sample.key_expr)
            self._drop("bad_message", "internal error")

    def _drop(self, reason: str, why: str) -> None:
        with self._lock:
            self.dropped[reason] += 1
            now = time.monotonic()
            if now - self._last_log < 5.0:
                return
            self._last_log = now
        log.warning("sync message dropped (%s): %s", reason, why)

    def handle(self, key: str, payload: bytes, recv_time: float) -> dict[str, Any] | None:
        """Check one sync message and record its marker; returns the event, or ``None`` (dropped)."""
        with self._lock:
            self.received += 1
        if len(payload) > MAX_SYNC_BYTES:
            self._drop("too_large", f"{len(payload)} bytes (at most {MAX_SYNC_BYTES})")
            return None
        try:
            suit, kind, segment = keys.parse(key)
        except ValueError as err:
            self._drop("bad_key", str(err))
            return None
        if kind != "sync" or segment is not None:
            self._drop("bad_key", f"not a sync key: {key[:100]!r}")
            return None
        try:
            msg = json.loads(payload.decode("utf-8")) if payload.strip() else {}
        except (UnicodeDecodeError, ValueError) as err:
            self._drop("bad_message", f"not UTF-8 JSON: {err}")
            return None
        if not isinstance(msg, dict):
            self._drop("bad_message", "the message is not a JSON object")
            return None
        try:
            label = check_label(msg.get("label", "sync"))
        except ValueError as err:
            self._drop("bad_label", str(err))
            return None
        try:
            time_s, data = self._time_of(suit, msg, recv_time)
        except ValueError as err:
            self._drop("bad_message", str(err))
            return None
        if not self.markers.known(suit):
            self._drop("unknown_suit", f"suit {suit!r} is not on this server")
            return None
        event = self.markers.record(suit, label, time_s, data)
        if event is None:
            self._drop("rate_limited", f"suit {suit!r}: more than {MAX_PER_SECOND} markers in a second")
        return event

    def _time_of(self, suit: str, msg: dict, recv_time: float) -> tuple[float, dict[str, Any]]:
        """``(server time, event data)`` of a message; ValueError for malformed fields."""
        data: dict[str, Any] = {"source": "sync"}
        t_us, segment, clock_id = msg.get("t_us"), msg.get("segment"), msg.get("clock_id")
        if t_us is None:
            if segment is not None or clock_id is not None:
                raise ValueError("'segment' and 'clock_id' go with a 't_us' node-clock time")
            data.update(clock="receive", note="no node-clock time in the message")
            return recv_time, data
        if isinstance(t_us, bool) or not isinstance(t_us, int) or not 0 <= t_us < 2**63:
            raise ValueError("'t_us' is a node-clock time in whole microseconds (0 ≤ t_us < 2^63)")
        if not isinstance(segment, str):
            raise ValueError("a 't_us' time needs the 'segment' whose node clock it is on")
        keys.check_name(segment, "segment")
        if clock_id is not None and (isinstance(clock_id, bool) or not isinstance(clock_id, int)
                                     or not 0 <= clock_id < 2**32):
            raise ValueError("'clock_id' is an unsigned 32-bit integer")
        data.update(segment=segment, t_us=t_us)
        if clock_id is not None:
            data["clock_id"] = clock_id
        current, aligner = self.clock_of(suit, segment)
        note = None
        if aligner is None or current is None:
            note = f"segment {segment!r} has no clock estimate (not streaming)"
        elif clock_id is not None and clock_id != current:
            note = f"clock id {clock_id} is not the clock of segment {segment!r} ({current})"
        else:
            try:
                mapped = float(aligner.to_server(t_us))
            except RuntimeError:
                mapped = math.nan
            if not math.isfinite(mapped):
                note = f"segment {segment!r} has no clock estimate yet"
            elif abs(mapped - recv_time) > MAX_CLOCK_SKEW_S:
                note = f"the node-clock time maps {mapped - recv_time:+.1f} s from the receive time"
            else:
                data["clock"] = "node"
                return mapped, data
        data.update(clock="receive", note=note + ": placed at the receive time")
        return recv_time, data

    def metrics(self) -> dict[str, float | dict[str, float]]:
        with self._lock:
            dropped = {f"reason={r}": float(n) for r, n in self.dropped.items()}
            received = float(self.received)
        return {"sync_messages_total": received, "sync_dropped_total": dropped,
                "markers_total": float(self.markers.recorded),
                "markers_refused_total": float(self.markers.refused),
                "marker_output_errors_total": float(self.markers.output_errors)}
