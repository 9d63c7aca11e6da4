"""Zenoh ingest: raw sample batches and node liveliness in, validated work items out.

The subscriber callbacks run on zenoh's threads, so they only admit, decode
(``server.protocol.wire``), validate (per-node ``StreamChecker``) and enqueue; the filter worker
(``server.live.worker``) does everything else.  A payload that fails a check is counted per node
and reason, and dropped: it never reaches the queue, and nothing here ever raises into zenoh.

Admission (before anything is decoded or any state is made): a node key is taken in only when
its suit matches the server's ``suits`` expression and the optional ``allowed_suits`` list, its
segment is a segment of the suit's body model (``expected_segments``, given by the registry),
this server owns the suit (``owns``, given by the registry: another server may hold it), and
neither ``max_suits`` nor ``max_segments_per_suit`` is reached; else it is counted under its
reason (``unknown_suit``, ``not_owner``, ``unknown_segment``, ``suit_cap``, ``segment_cap``,
``bad_key``) in a
bounded table (:class:`IngestCounters`) and dropped.  The first sample of a new matching suit
admits it, up to the cap.  The queue is bounded in items and bytes (``overload``).

One source per segment: an admitted segment is held by the stream that has it (its clock id).
A batch with another clock id while the holder is fresh (a sample within ``stale_after_s`` and
its liveliness token not gone) is a second source: counted (``duplicate_source``), logged
(rate-limited), flagged as a conflict for ``CONFLICT_HOLD_S`` and dropped, so the held stream
keeps its filter.  Once the holder's token is gone or it was silent past ``stale_after_s``, the
new clock id takes the segment over (a restart: the worker resets the filter).  A second source's
batches are held back until the holder shows it is still there (a batch of its own received
later: then they are dropped and counted) or that it is gone (its token's DELETE, or silence
past ``stale_after_s``, noticed at the latest by :meth:`Ingest.settle`): the DELETE of a holder
that just stopped may arrive after its successor's first batches (e.g. one file replayed twice),
whose held batches then come first.  What is held is bounded (``MAX_HELD`` per segment and a
quarter of ``max_queue_bytes`` in all; beyond, the oldest are dropped).

Counting units (``IngestCounters.drops``): decode failures, ``seq_repeat``, ``time_backwards``,
``overload``, ``duplicate_source`` and the admission reasons count payloads; ``non_finite``
counts samples removed from a kept batch; ``seq_gap`` counts samples missing between kept
batches (lost before they reached us).

This module must never block (no I/O, no filter work, no waiting on locks held for long) and
never import the filters, the skeleton or ``api``.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

from server.live.config import CONFLICT_HOLD_S, LEFT_GRACE_S, REJECTED_KEYS_KEPT, RuntimeConfig
from server.protocol import keys
from server.protocol import wire

log = logging.getLogger(__name__)

#: problems reported by StreamChecker that mean "the node restarted its stream"
RESTART_PROBLEMS = frozenset({"clock_change", "resync"})


@dataclass(slots=True)
class SampleItem:
    """An accepted batch on its way to the filter worker."""

    suit: str
    segment: str
    batch: wire.Batch
    payload: bytes
    recv_time: float      # server wall clock, s since the epoch
    restarted: bool       # the node's stream restarted (new clock id or resync)


@dataclass(slots=True)
class LivelinessItem:
    suit: str
    segment: str
    alive: bool
    recv_time: float


#: the pseudo-node under which the counts of keys no longer kept one by one are aggregated
ELSEWHERE = ("*", "*")
#: rough memory of one queued sample item besides its payload: objects, arrays, per sample
ITEM_OVERHEAD_BYTES = 800
SAMPLE_BYTES = 96
#: batches of a second source held back per segment at most (see the module docstring)
MAX_HELD = 512


def undeclare_all(entities: list) -> None:
    """Undeclare zenoh subscribers/queryables and empty the list (the session may be closed already)."""
    for entity in entities:
        try:
            entity.undeclare()
        except Exception:  # the session may already be closed; nothing left to release
            pass
    entities.clear()


@dataclass
class IngestCounters:
    """Thread-safe counters, keyed by ``(suit, segment)`` (``("?", "?")`` for unparsable keys).

    ``drops`` holds admitted nodes; ``rejected`` the most recent ``keep_keys`` refused keys
    (least recently refused first out); whatever leaves either (a refused key pushed out, an
    evicted node) is added to :data:`ELSEWHERE`, so the sum over :meth:`snapshot` is every drop
    ever counted while the table stays bounded.  ``rejected_total`` sums refusals per reason.
    """

    drops: dict[tuple[str, str], dict[str, int]] = field(default_factory=dict)
    rejected: collections.OrderedDict = field(default_factory=collections.OrderedDict)
    rejected_total: dict[str, int] = field(default_factory=dict)
    keep_keys: int = REJECTED_KEYS_KEPT
    accepted_batches: int = 0
    accepted_samples: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def accept(self, samples: int) -> None:
        """Count one accepted batch of ``samples`` samples."""
        with self.lock:
            self.accepted_batches += 1
            self.accepted_samples += samples

    def drop(self, node: tuple[str, str], reason: str, n: int = 1) -> None:
        with self.lock:
            per = self.drops.setdefault(node, {})
            per[reason] = per.get(reason, 0) + n

    def reject(self, node: tuple[str, str], reason: str, n: int = 1) -> None:
        """Count a payload of a key that was not admitted (bounded: see the class docstring)."""
        with self.lock:
            self.rejected_total[reason] = self.rejected_total.get(reason, 0) + n
            per = self.rejected.pop(node, None)
            if per is None:
                per = {}
                if len(self.rejected) >= self.keep_keys:
                    _, oldest = self.rejected.popitem(last=False)
                    self._fold(oldest)
            per[reason] = per.get(reason, 0) + n
            self.rejected[node] = per

    def forget(self, node: tuple[str, str]) -> None:
        """A node was evicted: its counts move to :data:`ELSEWHERE`."""
        with self.lock:
            per = self.drops.pop(node, None)
            if per:
                self._fold(per)

    def _fold(self, per: dict[str, int]) -> None:  # caller holds the lock
        into = self.drops.setdefault(ELSEWHERE, {})
        for reason, n in per.items():
            into[reason] = into.get(reason, 0) + n

    def snapshot(self) -> dict[tuple[str, str], dict[str, int]]:
        with self.lock:
            out = {node: dict(per) for node, per in self.drops.items()}
            for node, per in self.rejected.items():
                into = out.setdefault(node, {})
                for reason, n in per.items():
                    into[reason] = into.get(reason, 0) + n
            return out

    def rejected_by_reason(self) -> dict[str, int]:
        with self.lock:
            return dict(self.rejected_total)


class LogLimiter:
    """At most one warning per key every ``interval_s``; the lines held back are counted in the next.

    Keys beyond ``max_keys`` push out the oldest (the memory stays bounded whatever the keys).
    """

    def __init__(self, logger: logging.Logger, interval_s: float, max_keys: int = 1024):
        self.log = logger
        self.interval_s = float(interval_s)
        self.max_keys = max_keys
        self._last: collections.OrderedDict = collections.OrderedDict()  # key → [time, held back]
        self._lock = threading.Lock()

    def warning(self, key, msg: str, *args) -> bool:
        """Log ``msg % args`` unless ``key`` was logged less than ``interval_s`` ago; returns whether it was."""
        now = time.monotonic()
        with self._lock:
            entry = self._last.get(key)
            if entry is not None and now - entry[0] < self.interval_s:
                entry[1] += 1
                return False
            held = entry[1] if entry is not None else 0
            self._last.pop(key, None)
            self._last[key] = [now, 0]
            while len(self._last) > self.max_keys:
                self._last.popitem(last=False)
        if held:
            msg += " (%d more since the last such line)"
            args = (*args, held)
        self.log.warning(msg, *args)
        return True


class WorkQueue:
    """A FIFO bounded in items and in bytes, with a wake-up event for one consumer."""

    def __init__(self, max_items: int = 200_000, max_bytes: int | None = None):
        self.max_items = max_items
        self.max_bytes = max_bytes
        self.bytes = 0  # estimated memory of the items queued
        self._items: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self.ready = threading.Event()

    def put(self, item, size: int = 0) -> bool:
        """Queue ``item`` (of about ``size`` bytes); False when the queue is full."""
        with self._lock:
            if len(self._items) >= self.max_items or (
                    self.max_bytes is not None and size and self.bytes + size > self.max_bytes):
                return False
            self._items.append(item)
            self.bytes += size
        self.ready.set()
        return True

    def drain(self, timeout: float) -> list:
        """Everything queued, waiting up to ``timeout`` s for the first item."""
        if not self._items:
            self.ready.wait(timeout)
        self.ready.clear()
        with self._lock:
            items = list(self._items)
            self._items.clear()
            self.bytes = 0
        return items

    def __len__(self) -> int:
        return len(self._items)


class _Stream:
    """An admitted node: its stream checks and who holds it (all under ``Ingest._lock``)."""

    __slots__ = ("checker", "last_recv", "gone_at", "last_duplicate", "duplicates", "challenger", "pending")

    def __init__(self):
        self.checker = wire.StreamChecker()
        self.last_recv: float | None = None     # server time of the holder's last accepted batch
        self.gone_at: float | None = None       # server time the node's token vanished (None: present)
        self.last_duplicate: float | None = None  # server time of the last second-source batch
        self.duplicates = 0
        self.challenger: int | None = None     # clock id of the second source whose batches are held
        self.pending: collections.deque = collections.deque()  # its (batch, payload, recv_time), held back


class Ingest:
    """Owns the raw-sample and liveliness subscribers of the suits matching ``suits``.

    ``config`` gives the admission rules and caps (default: ``RuntimeConfig(suits=suits)``);
    ``expected_segments(suit)`` the segment names a suit admits (set by the registry; ``None``
    admits any valid name); ``owns(suit)`` whether this server owns the suit (``None``: it owns
    every suit it admits).
    """

    def __init__(self, queue: WorkQueue, *, suits: str = "*", config: RuntimeConfig | None = None):
        self.queue = queue
        self.suits = suits
        self.config = config if config is not None else RuntimeConfig(suits=suits)
        self.counters = IngestCounters()
        self.expected_segments: Callable[[str], frozenset[str] | None] | None = None
        self.owns: Callable[[str], bool] | None = None
        self.limited = LogLimiter(log, self.config.cap_log_interval_s)
        self._suit_expr = None if suits == "*" else zenoh.KeyExpr(keys.imu_pattern(suits))
        self._allowed = None if self.config.allowed_suits is None else frozenset(self.config.allowed_suits)
        self._lock = threading.Lock()
        self._streams: dict[tuple[str, str], _Stream] = {}
        self._per_suit: dict[str, int] = {}          # admitted segments per suit
        self._nodes: dict[str, tuple[str, str]] = {}  # key → (suit, segment) of admitted nodes
        self._held_bytes = 0  # memory of the second-source batches held back, all segments
        self._max_held_bytes = self.config.max_queue_bytes // 4
        self._subscribers: list = []

    # -- zenoh wiring ---------------------------------------------------------------------------
    def declare(self, session: zenoh.Session) -> None:
        self._subscribers.append(session.declare_subscriber(keys.imu_pattern(self.suits), self.on_sample))
        self._subscribers.append(
            session.liveliness().declare_subscriber(keys.node_pattern(self.suits), self.on_liveliness,
                                                    history=True)
        )

    def undeclare(self) -> None:
        undeclare_all(self._subscribers)

    # -- callbacks (zenoh threads) --------------------------------------------------------------
    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            payload = sample.payload
            if len(payload) > wire.MAX_PAYLOAD:  # refused before it is copied out of zenoh's buffers
                self.handle_oversize(str(sample.key_expr), len(payload))
                return
            self.handle_payload(str(sample.key_expr), payload.to_bytes(), time.time())
        except Exception:  # never raise into zenoh; a bug here must be visible, not fatal
            log.exception("ingest failed on %s", sample.key_expr)
            self.counters.drop(("?", "?"), "internal_error")

    def on_liveliness(self, sample: zenoh.Sample) -> None:
        try:
            self.handle_liveliness(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, time.time())
        except Exception:  # never raise into zenoh
            log.exception("ingest failed on liveliness %s", sample.key_expr)
            self.counters.drop(("?", "?"), "internal_error")

    # -- admission ------------------------------------------------------------------------------
    def _refusal(self, suit: str, segment: str) -> str | None:
        """Why ``(suit, segment)`` may not be admitted, or None (caller holds ``_lock``)."""
        if suit not in self._per_suit:
            if self._allowed is not None and suit not in self._allowed:
                return "unknown_suit"
            if self._suit_expr is not None and not self._suit_expr.intersects(
                    zenoh.KeyExpr(keys.imu(suit, segment))):
                return "unknown_suit"
        if self.owns is not None and not self.owns(suit):
            return "not_owner"
        expected = self.expected_segments(suit) if self.expected_segments is not None else None
        if expected is not None and segment not in expected:
            return "unknown_segment"
        if suit not in self._per_suit and len(self._per_suit) >= self.config.max_suits:
            return "suit_cap"
        if self._per_suit.get(suit, 0) >= self.config.max_segments_per_suit:
            return "segment_cap"
        return None

    def _admit(self, node: tuple[str, str]) -> _Stream | str:
        """The stream of an admitted node, admitting it if allowed; else the refusal reason."""
        with self._lock:
            stream = self._streams.get(node)
            if stream is not None:
                return stream
            reason = self._refusal(*node)
            if reason is None:
                stream = self._streams[node] = _Stream()
                self._per_suit[node[0]] = self._per_suit.get(node[0], 0) + 1
                return stream
        self.counters.reject(node, reason)
        if reason in ("suit_cap", "segment_cap"):
            cap = self.config.max_suits if reason == "suit_cap" else self.config.max_segments_per_suit
            self.limited.warning(reason, "ingest: %s reached (%d): dropping %s/%s and any other new %s",
                                 reason, cap, node[0], node[1], "suit" if reason == "suit_cap" else "segment")
        else:
            self.limited.warning(reason, "ingest: dropping samples of %s %s/%s (not admitted by this server)",
                                 reason.replace("_", " "), node[0], node[1])
        return reason

    def forget(self, suit: str, segment: str) -> None:
        """Release an evicted node: its stream state, parse cache entry and drop counts go."""
        node = (suit, segment)
        with self._lock:
            if self._streams.pop(node, None) is not None:
                left = self._per_suit.get(suit, 0) - 1
                if left > 0:
                    self._per_suit[suit] = left
                else:
                    self._per_suit.pop(suit, None)
            self._nodes.pop(keys.imu(suit, segment), None)
        self.counters.forget(node)

    def admitted(self) -> tuple[int, int]:
        """``(suits, segments)`` admitted."""
        with self._lock:
            return len(self._per_suit), len(self._streams)

    def clock_id(self, suit: str, segment: str) -> int | None:
        """The clock id of the node holding ``suit``/``segment`` (``None``: no batch taken yet)."""
        with self._lock:
            stream = self._streams.get((suit, segment))
            return None if stream is None else stream.checker.clock_id

    def conflicts(self, suit: str, now: float | None = None) -> dict[str, int]:
        """Segments of ``suit`` with a second source within ``CONFLICT_HOLD_S`` → its batches dropped."""
        now = time.time() if now is None else now
        with self._lock:
            return {seg: st.duplicates for (s, seg), st in self._streams.items()
                    if s == suit and st.last_duplicate is not None and now - st.last_duplicate <= CONFLICT_HOLD_S}

    # -- the actual work (callable without zenoh, e.g. by tests and benchmarks) -----------------
    def _node_of(self, key: str, liveliness: bool = False) -> tuple[str, str] | None:
        node = self._nodes.get(key)
        if node is not None:
            return node
        try:
            suit, kind, segment = keys.parse(key)
        except ValueError:
            self.counters.drop(("?", "?"), "bad_key")
            return None
        if kind != ("node" if liveliness else "imu") or segment is None:
            self.counters.reject((suit, segment or "?"), "bad_key")
            return None
        return (suit, segment)

    def handle_liveliness(self, key: str, alive: bool, recv_time: float) -> bool:
        """A node's token appeared (``alive``) or vanished; returns whether it was taken in."""
        node = self._node_of(key, liveliness=True)
        if node is None:
            return False
        if alive:
            stream = self._admit(node)
            if isinstance(stream, str):
                return False
        else:
            with self._lock:
                stream = self._streams.get(node)
                if stream is None:
                    return False  # a node never admitted left: nothing to tell
                stream.gone_at = recv_time
                # the holder left: a second source held back meanwhile takes the segment over
                todo, discarded = self._release(stream, stream.challenger)
                checked = [self._check(stream, *entry) for entry in todo]
            if discarded:
                self._count_duplicates(node, discarded, stream, None)
        ok = self.queue.put(LivelinessItem(node[0], node[1], alive, recv_time), 200)
        if not alive:
            for entry in checked:
                self._enqueue(node, *entry)
        return ok

    def handle_oversize(self, key: str, size: int) -> None:
        """A payload longer than any batch (``size`` bytes): counted ``too_large`` as
        :func:`wire.decode_batch` would refuse it — a drop of an admitted node, else a bounded
        rejection — without admitting anything."""
        node = self._node_of(key)
        if node is None:
            return
        if node in self._streams:
            self.counters.drop(node, "too_large")
        else:
            self.counters.reject(node, "too_large")

    def handle_payload(self, key: str, payload: bytes, recv_time: float) -> bool:
        """Admit, decode, validate and enqueue one payload; returns whether it was accepted."""
        node = self._node_of(key)
        if node is None:
            return False
        stream = self._streams.get(node)
        if stream is None:
            stream = self._admit(node)
            if isinstance(stream, str):
                return False
            if len(self._nodes) < 4 * self.config.max_suits * self.config.max_segments_per_suit:
                self._nodes[key] = node
        try:
            batch = wire.decode_batch(payload)
        except wire.WireError as err:
            self.counters.drop(node, err.reason)
            return False
        return self._take(node, stream, batch, payload, recv_time)

    # -- source ownership -----------------------------------------------------------------------
    def _take(self, node: tuple[str, str], stream: _Stream, batch: wire.Batch, payload: bytes,
              recv_time: float) -> bool:
        """One decoded batch of an admitted node: held back, checked, enqueued; True if accepted."""
        with self._lock:
            holder = stream.checker.clock_id
            if holder is not None and batch.clock_id != holder and self._holder_fresh(stream, recv_time):
                discarded = self._hold(stream, batch, payload, recv_time)
                checked = []
            else:
                if batch.clock_id == holder:
                    todo, discarded = [], 0
                else:  # a new holder: the batches it sent while the old one still held come first
                    todo, discarded = self._release(stream, batch.clock_id)
                todo.append((batch, payload, recv_time))
                checked = [self._check(stream, *entry) for entry in todo]
                if batch.clock_id == holder:  # the holder is still there: what was held is a duplicate
                    discarded += self._expire(stream)
        if discarded:
            self._count_duplicates(node, discarded, stream, holder)
        ok = False
        for entry in checked:
            ok = self._enqueue(node, *entry)
        return ok

    def _hold(self, stream: _Stream, batch: wire.Batch, payload: bytes, recv_time: float) -> int:
        """Hold a second source's batch back (see the module docstring); returns how many held
        batches were discarded (caller holds ``_lock``)."""
        discarded = 0
        if stream.challenger != batch.clock_id:  # another second source: the one held before is a duplicate
            discarded = self._drop_held(stream, len(stream.pending))
            stream.challenger = batch.clock_id
        size = ITEM_OVERHEAD_BYTES + len(payload)
        stream.pending.append((batch, payload, recv_time, size))
        self._held_bytes += size
        stream.duplicates += 1
        stream.last_duplicate = recv_time
        if len(stream.pending) > MAX_HELD:
            discarded += self._drop_held(stream, len(stream.pending) - MAX_HELD)
        while self._held_bytes > self._max_held_bytes and stream.pending:
            discarded += self._drop_held(stream, 1)
        return discarded + self._expire(stream)

    def _drop_held(self, stream: _Stream, n: int) -> int:
        """Discard the ``n`` oldest held batches of ``stream`` (lock held)."""
        for _ in range(n):
            self._held_bytes -= stream.pending.popleft()[3]
        return n

    def _expire(self, stream: _Stream) -> int:
        """Discard the held batches older than the holder's last one: both streamed at once (lock held)."""
        pending, n = stream.pending, 0
        last = stream.last_recv
        while pending and last is not None and pending[0][2] < last:
            n += self._drop_held(stream, 1)
        return n

    def _release(self, stream: _Stream, clock_id: int | None) -> tuple[list, int]:
        """The held batches of ``clock_id``, the segment's new holder, in order; and how many others
        were discarded (lock held)."""
        pending = [p[:3] for p in stream.pending]
        self._held_bytes -= sum(p[3] for p in stream.pending)
        stream.pending.clear()
        challenger, stream.challenger = stream.challenger, None
        if challenger != clock_id:
            return [], len(pending)
        return pending, 0

    def settle(self, now: float) -> None:
        """Hand each segment whose holder went silent past ``stale_after_s`` to the second source
        held back meanwhile (the filter worker calls it every ``SWEEP_INTERVAL_S``)."""
        work = []
        with self._lock:
            for node, stream in self._streams.items():
                if stream.pending and not self._holder_fresh(stream, now):
                    todo, discarded = self._release(stream, stream.challenger)
                    work.append((node, stream, [self._check(stream, *entry) for entry in todo], discarded))
        for node, stream, checked, discarded in work:
            if discarded:
                self._count_duplicates(node, discarded, stream, None)
            for entry in checked:
                self._enqueue(node, *entry)

    def _check(self, stream: _Stream, batch: wire.Batch, payload: bytes, recv_time: float) -> tuple:
        """Stream checks of one batch of the holder (or the new holder); lock held."""
        checker = stream.checker
        holder = checker.clock_id
        gap_before = checker.gap_samples
        problems = checker.check(batch)
        dropped = checker.should_drop(problems)
        if not dropped:
            if stream.gone_at is not None and (batch.clock_id != holder
                                               or recv_time > stream.gone_at + LEFT_GRACE_S):
                stream.gone_at = None  # a new holder, or data keeps coming without a token
            stream.last_recv = recv_time
        return batch, payload, recv_time, problems, dropped, checker.gap_samples - gap_before

    def _count_duplicates(self, node: tuple[str, str], n: int, stream: _Stream, holder: int | None) -> None:
        self.counters.drop(node, "duplicate_source", n)
        self.limited.warning(("duplicate_source", node),
                             "ingest: a second source (clock id %#x) publishes on %s/%s, held by clock id %#x: "
                             "its samples are dropped", stream.challenger or 0, node[0], node[1], holder or 0)

    def _enqueue(self, node: tuple[str, str], batch: wire.Batch, payload: bytes, recv_time: float,
                 problems: list[str], dropped: bool, gap: int) -> bool:
        if dropped:
            self.counters.drop(node, next(p for p in problems if p in wire.StreamChecker.DROP))
            return False
        if batch.dropped:
            self.counters.drop(node, "non_finite", batch.dropped)
        if gap:
            self.counters.drop(node, "seq_gap", gap)
        restarted = any(p in RESTART_PROBLEMS for p in problems)
        size = ITEM_OVERHEAD_BYTES + len(payload) + SAMPLE_BYTES * len(batch)
        if not self.queue.put(SampleItem(node[0], node[1], batch, payload, recv_time, restarted), size):
            self.counters.drop(node, "overload")
            self.limited.warning("overload", "ingest: the filter worker's queue is full (%d items, %d bytes): "
                                 "dropping samples", len(self.queue), self.queue.bytes)
            return False
        self.counters.accept(len(batch))
        return True

    def _holder_fresh(self, stream: _Stream, now: float) -> bool:
        """The segment's holder still streams: a sample within ``stale_after_s``, its token not gone."""
        if stream.gone_at is not None:
            return False
        return stream.last_recv is not None and now - stream.last_recv <= self.config.stale_after_s
