"""Zenoh ingest: raw sample batches and node liveliness in, validated work items out.

The subscriber callbacks run on zenoh's threads, so they only decode (``server.protocol.wire``),
validate (per-node ``StreamChecker``) and enqueue; the filter worker (``server.live.worker``) does
everything else.  A payload that fails a check is counted per node and reason, and dropped: it
never reaches the queue, and nothing here ever raises into zenoh.

Counting units (``IngestCounters.drops``): decode failures, ``seq_repeat``, ``time_backwards``
and ``overload`` count payloads; ``non_finite`` counts samples removed from a kept batch;
``seq_gap`` counts samples missing between kept batches (lost before they reached us).

This module must never block (no I/O, no filter work, no waiting on locks held for long) and
never import the filters, the skeleton or ``api``.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, field

import zenoh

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


@dataclass
class IngestCounters:
    """Thread-safe counters, keyed by ``(suit, segment)`` (``("?", "?")`` for unparsable keys)."""

    drops: dict[tuple[str, str], dict[str, int]] = field(default_factory=dict)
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

    def snapshot(self) -> dict[tuple[str, str], dict[str, int]]:
        with self.lock:
            return {node: dict(per) for node, per in self.drops.items()}


class WorkQueue:
    """An unbounded-by-design, bounded-by-check FIFO with a wake-up event for one consumer."""

    def __init__(self, max_items: int = 200_000):
        self.max_items = max_items
        self._items: collections.deque = collections.deque()
        self.ready = threading.Event()

    def put(self, item) -> bool:
        if len(self._items) >= self.max_items:
            return False
        self._items.append(item)
        self.ready.set()
        return True

    def drain(self, timeout: float) -> list:
        """Everything queued, waiting up to ``timeout`` s for the first item."""
        if not self._items:
            self.ready.wait(timeout)
        self.ready.clear()
        items = []
        pop = self._items.popleft
        try:
            while True:
                items.append(pop())
        except IndexError:
            pass
        return items

    def __len__(self) -> int:
        return len(self._items)


class Ingest:
    """Owns the raw-sample and liveliness subscribers of the suits matching ``suits``."""

    def __init__(self, queue: WorkQueue, *, suits: str = "*"):
        self.queue = queue
        self.suits = suits
        self.counters = IngestCounters()
        self._checkers: dict[tuple[str, str], wire.StreamChecker] = {}
        self._nodes: dict[str, tuple[str, str]] = {}  # key → (suit, segment), parsed once
        self._subscribers: list = []

    # -- zenoh wiring ---------------------------------------------------------------------------
    def declare(self, session: zenoh.Session) -> None:
        self._subscribers.append(session.declare_subscriber(keys.imu_pattern(self.suits), self.on_sample))
        self._subscribers.append(
            session.liveliness().declare_subscriber(keys.node_pattern(self.suits), self.on_liveliness,
                                                    history=True)
        )

    def undeclare(self) -> None:
        for sub in self._subscribers:
            try:
                sub.undeclare()
            except Exception:  # the session may already be closed; nothing left to release
                pass
        self._subscribers.clear()

    # -- callbacks (zenoh threads) --------------------------------------------------------------
    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self.handle_payload(str(sample.key_expr), sample.payload.to_bytes(), time.time())
        except Exception:  # never raise into zenoh; a bug here must be visible, not fatal
            log.exception("ingest failed on %s", sample.key_expr)
            self.counters.drop(("?", "?"), "internal_error")

    def on_liveliness(self, sample: zenoh.Sample) -> None:
        try:
            suit, kind, segment = keys.parse(str(sample.key_expr))
            if kind != "node" or segment is None:
                return
        except ValueError:
            self.counters.drop(("?", "?"), "bad_key")
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        self.queue.put(LivelinessItem(suit, segment, alive, time.time()))

    # -- the actual work (callable without zenoh, e.g. by tests and benchmarks) -----------------
    def handle_payload(self, key: str, payload: bytes, recv_time: float) -> bool:
        """Decode, validate and enqueue one payload; returns whether it was accepted."""
        node = self._nodes.get(key)
        if node is None:
            try:
                suit, kind, segment = keys.parse(key)
            except ValueError:
                self.counters.drop(("?", "?"), "bad_key")
                return False
            if kind != "imu" or segment is None:
                self.counters.drop((suit, segment or "?"), "bad_key")
                return False
            node = (suit, segment)
            if len(self._nodes) < 100_000:  # bounded: garbage keys cannot grow it forever
                self._nodes[key] = node
        suit, segment = node
        try:
            batch = wire.decode_batch(payload)
        except wire.WireError as err:
            self.counters.drop(node, err.reason)
            return False
        checker = self._checkers.get(node)
        if checker is None:
            checker = self._checkers[node] = wire.StreamChecker()
        gap_before = checker.gap_samples
        problems = checker.check(batch)
        if checker.should_drop(problems):
            self.counters.drop(node, next(p for p in problems if p in checker.DROP))
            return False
        if batch.dropped:
            self.counters.drop(node, "non_finite", batch.dropped)
        if checker.gap_samples != gap_before:
            self.counters.drop(node, "seq_gap", checker.gap_samples - gap_before)
        restarted = any(p in RESTART_PROBLEMS for p in problems)
        if not self.queue.put(SampleItem(suit, segment, batch, payload, recv_time, restarted)):
            self.counters.drop(node, "overload")
            return False
        self.counters.accept(len(batch))
        return True
