"""The filter worker: queued samples → server-time alignment → one filter-bank step → histories.

One thread runs :meth:`FilterWorker.run`; it is the only thread that steps the shared
``estimators.FilterBank`` and the per-segment clock aligners.  Each drain of the
:class:`server.live.ingest.WorkQueue` is fused in as few ``bank.step`` calls as possible: the
samples are grouped by their rank within their segment (each instance at most once per call).
Node timestamps become server time through a ``server.live.clock.ClockAligner`` per segment;
a new clock id (node restart) or a node-time gap over ``BRIDGE_GAP_S`` resets the segment's
filter and clock estimate.  A shorter gap keeps both — orientation, gyro bias and magnetic
reference survive a link dropout: beyond ``BRIDGE_FROM_S`` ``FilterBank.bridge`` first carries
the covariance across the gap (the process noise of the whole gap, orientation held) and the
next sample is fused as one of the nominal rate.  Stepping that sample with the gap as its
``dt`` instead would integrate its rate over the whole gap and weigh its measurements (noise
scaled with ``dt``) as if they averaged the gap.  Shorter gaps are one ``dt`` of the next
sample.  Before each ``bank.step`` the magnetometer rows go through the runtime's
``server.live.magcal.MagCalStore``: kept (raw) in its ring and corrected with each segment's
calibration where the batch's clock id is the calibration's (installing or removing one restarts
that segment's filter before its next step; the calibration's hard-iron offset follows the rows,
given their rank and ``dt``).  Outputs land in the segment's
history (under the registry lock), then raw batches and the newest orientation of each go to the
recording sink.

Every ``HEALTH_EVENT_INTERVAL_S`` it reads each walked segment's filter health
(``server.live.registry.filter_health``); a segment whose flags (at rest, accelerometer
rejected, magnetometer disturbed, heading unobserved) differ from the last ones sent gets a
``filter_health`` event on the recording sink — at most one per second per segment.

Every ``SWEEP_INTERVAL_S`` it also runs ``Registry.sweep`` (parks quiet suits, evicts silent
segments); an item for a suit or segment beyond the registry's caps is dropped and logged
(rate-limited).

The worker fuses whatever is queued as soon as it wakes: it never waits for more.  Under load
the queue gathers messages by itself while a drain is being fused, so drains grow with the
message rate.

This module must never touch zenoh or ``api`` and never do per-sample Python work where numpy
can do it.
"""

from __future__ import annotations

import bisect
import logging
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

import estimators
from server.live.clock import ClockAligner
from server.live.config import BRIDGE_FROM_S, BRIDGE_GAP_S, HEALTH_EVENT_INTERVAL_S, LATENCY_BUCKETS_MS, \
    LEFT_GRACE_S, NOMINAL_RATE_HZ, RATE_WINDOW_S, SWEEP_INTERVAL_S, RuntimeConfig
from server.live.ingest import LivelinessItem, LogLimiter, WorkQueue
from server.live.registry import CapacityError, Registry, filter_health, health_flags

if TYPE_CHECKING:
    from server.live.magcal import MagCalStore
    from server.interface import RecordingSink

log = logging.getLogger(__name__)


class FilterWorker:
    """Fuses queued items into the registry's segments; counters are read by any thread."""

    def __init__(self, config: RuntimeConfig, queue: WorkQueue, bank: estimators.FilterBank,
                 registry: Registry, sink: RecordingSink, magcal: MagCalStore | None = None):
        self.config = config
        self.magcal = magcal
        self.queue = queue
        self.bank = bank
        self.registry = registry
        self.sink = sink
        self.samples_fused = 0
        self.step_calls = 0
        self.step_time_s = 0.0
        self.latency_hist = [0] * (len(LATENCY_BUCKETS_MS) + 1)
        self.latency_sum_ms = 0.0
        self.latency_count = 0
        self.refused = 0  # items beyond the registry's caps
        self.filter_resets = 0  # segment filters restarted (node restart, gap beyond BRIDGE_GAP_S)
        self.gaps_bridged = 0  # gaps beyond BRIDGE_FROM_S carried across by FilterBank.bridge
        self._limited = LogLimiter(log, config.cap_log_interval_s)

    def run(self, stop: threading.Event) -> None:
        """Drain and fuse until ``stop`` is set (wake the queue to stop promptly)."""
        next_sweep = time.monotonic() + SWEEP_INTERVAL_S
        next_health = time.monotonic() + HEALTH_EVENT_INTERVAL_S
        while not stop.is_set():
            items = self.queue.drain(timeout=0.1)
            if items:
                try:
                    self.process(items)
                except Exception:  # a bug must not stop the pipeline silently: log and go on
                    log.exception("filter worker failed on %d items", len(items))
            now = time.monotonic()
            if now >= next_sweep:
                next_sweep = now + SWEEP_INTERVAL_S
                try:
                    self.registry.sweep(now)
                    if self.magcal is not None:
                        self.magcal.rebind(self._instances())
                except Exception:
                    log.exception("registry sweep failed")
            if now >= next_health:
                next_health = now + HEALTH_EVENT_INTERVAL_S
                try:
                    self.check_health()
                except Exception:
                    log.exception("filter health check failed")

    def _refuse(self, item, err: CapacityError) -> None:
        self.refused += 1
        self._limited.warning(err.reason, "filter worker: %s", err)

    def process(self, items: list) -> None:
        """Fuse a list of queued items (liveliness events and sample batches), in order."""
        # per batch: (item, segment, dt, server times, rank of its first sample, n); a
        # one-sample batch — the usual live message — carries dt and time as floats
        pending: list[tuple] = []
        ranks: dict[int, int] = {}
        registry = self.registry
        for item in items:
            if isinstance(item, LivelinessItem):
                self._on_liveliness(item)
                continue
            try:
                with registry.lock:
                    suit = registry.suit_state(item.suit)
                    seg = registry.segment_state(suit, item.segment)
            except CapacityError as err:
                self._refuse(item, err)
                continue
            t_us = item.batch.t_us
            n = len(t_us)
            first = int(t_us[0])
            reset = item.restarted or seg.aligner is None
            gap = 0.0 if seg.last_t_us is None else (first - seg.last_t_us) * 1e-6
            if not reset and gap > BRIDGE_GAP_S:
                reset = True
            if (reset or gap > BRIDGE_FROM_S) and seg.index in ranks:  # its earlier samples pending: fuse them first
                self._step(pending, ranks)
                pending, ranks = [], {}
            if reset:
                if seg.aligner is not None:
                    self.filter_resets += 1
                self.bank.reset([seg.index])
                seg.aligner = ClockAligner()
                seg.last_t_us = None
            elif gap > BRIDGE_FROM_S:  # a dropout: carry the covariance across, keep the state
                self.bank.bridge([seg.index], gap - 1.0 / NOMINAL_RATE_HZ)
                self.gaps_bridged += 1
            prev = seg.last_t_us
            last = int(t_us[-1]) if n > 1 else first
            seg.last_t_us = last
            seg.aligner.observe(last, item.recv_time)
            s0 = seg.aligner.to_server(first)
            # no sample was taken after it arrived: a clock estimate still settling (e.g. after a
            # stall at start-up) must not push samples into the future, where frames would show
            # older data as "now"
            dt0 = 1.0 / NOMINAL_RATE_HZ if prev is None or gap > BRIDGE_FROM_S else gap
            if n == 1:
                dt = dt0
                times = min(s0, item.recv_time)
            else:
                dt = np.empty(n)
                dt[0] = dt0
                dt[1:] = (t_us[1:] - t_us[:-1]) * 1e-6
                # within one batch the node clock's drift (ppm) is far below a microsecond
                times = s0 + (t_us - first) * 1e-6
                np.minimum(times, item.recv_time, out=times)
            base = ranks.get(seg.index, 0)
            ranks[seg.index] = base + n
            pending.append((item, seg, dt, times, base, n))
        if pending:
            self._step(pending, ranks)

    def _step(self, pending: list, ranks: dict[int, int]) -> None:
        if len(pending) == sum(p[5] for p in pending):  # one sample per batch: arrays straight from floats
            inst = np.array([p[1].index for p in pending], dtype=np.intp)
            rank = np.array([p[4] for p in pending], dtype=np.intp)
            dt = np.array([p[2] for p in pending], dtype=np.float64)
        else:
            inst = np.concatenate([np.full(p[5], p[1].index, dtype=np.intp) for p in pending])
            rank = np.concatenate([p[4] + np.arange(p[5]) for p in pending])
            dt = np.concatenate([np.atleast_1d(p[2]) for p in pending])
        one = len(pending) == len(inst)
        gyr = np.concatenate([p[0].batch.gyr for p in pending])
        acc = np.concatenate([p[0].batch.acc for p in pending])
        mag = np.concatenate([p[0].batch.mag if p[0].batch.mag is not None
                              else np.full((p[5], 3), np.nan) for p in pending])
        mc = self.magcal
        if mc is not None:
            clock = None
            active = mc.active  # read once: an API thread may install meanwhile
            if active or not one:  # clock id (and node time) of every row
                if one:
                    clock = np.array([p[0].batch.clock_id for p in pending], dtype=np.int64)
                else:
                    clock = np.concatenate([np.full(p[5], p[0].batch.clock_id, dtype=np.int64) for p in pending])
            rows, counts = mc.ring_rows(inst, rank)
            if len(rows):
                if one:  # row j is batch j
                    kept = [pending[j][0].batch for j in rows.tolist()]
                    t_rows = np.array([b.t_us[0] for b in kept], dtype=np.int64)
                    c_rows = clock[rows] if clock is not None else \
                        np.array([b.clock_id for b in kept], dtype=np.int64)
                else:
                    t_rows = np.concatenate([p[0].batch.t_us for p in pending])[rows]
                    c_rows = clock[rows]
                mc.record(inst[rows], counts, t_rows, c_rows, mag[rows])
            if mc.waiting:
                mc.bind_pending([(p[0].suit, p[0].segment, p[1].index) for p in pending])
            resets = mc.take_resets()
            if resets:  # a calibration was installed or removed: the filter starts again
                self.bank.reset(resets)
            if active:
                mag = mc.correct(inst, clock, mag, rank, dt)
        t0 = time.perf_counter()
        out = np.empty((len(inst), 4))
        if max(ranks.values()) <= 1:
            out[:] = self.bank.step(inst, gyr, acc, mag, dt)
            calls = 1
        else:
            order = np.argsort(rank, kind="stable")
            cuts = np.flatnonzero(np.diff(rank[order])) + 1
            groups = np.split(order, cuts)
            for g in groups:
                out[g] = self.bank.step(inst[g], gyr[g], acc[g], mag[g], dt[g])
            calls = len(groups)
        fused_at = time.time()
        self.step_time_s += time.perf_counter() - t0
        self.step_calls += calls
        self.samples_fused += len(inst)
        now = time.monotonic()
        start = 0
        stale_after = self.config.stale_after_s
        with self.registry.lock:
            for item, seg, _dt, times, _base, n in pending:
                if n == 1:
                    seg.history.append_one(times, out[start], item.batch.gyr[0])
                else:
                    seg.history.append(times, out[start:start + n], item.batch.gyr)
                start += n
                if seg.last_recv is None or seg.first_recv is None or now - seg.last_recv > stale_after:
                    seg.first_recv = now
                seg.last_recv = now
                if seg.alive is False and item.recv_time > seg.left_at + LEFT_GRACE_S:
                    seg.alive = None  # data keeps coming without a token: the node is there
                seg.samples += n
                seg.rate_log.append((now, n))
                while seg.rate_log and now - seg.rate_log[0][0] > RATE_WINDOW_S:
                    seg.rate_log.popleft()
                lat = (fused_at - item.recv_time) * 1e3
                seg.latency_ms.append(lat)
                self._count_latency(lat)
        raw, orientations = self.sink.raw, self.sink.orientations
        start = 0
        for item, _seg, _dt, times, _base, n in pending:
            raw(item.suit, item.segment, item.payload, item.batch, int(item.recv_time * 1e9))
            newest = times if n == 1 else float(times[-1])
            orientations(item.suit, newest, {item.segment: out[start + n - 1].copy()})
            start += n

    def _instances(self) -> dict[int, tuple[str, str]]:
        """Each filter instance in use → its ``(suit, segment)`` (walked and parked suits)."""
        with self.registry.lock:
            return {seg.index: (suit.name, seg.name)
                    for table in (self.registry.suits, self.registry.parked)
                    for suit in table.values() for seg in suit.segments.values()}

    def check_health(self) -> int:
        """Send a ``filter_health`` event for each segment of a walked suit whose health flags
        changed since the last one sent (the first reading counts as a change); returns how many.

        :meth:`run` calls it every ``HEALTH_EVENT_INTERVAL_S``; it reads the bank, so only the
        thread that steps the bank may call it."""
        changed = []
        with self.registry.lock:
            for suit in self.registry.suits.values():
                for seg in suit.segments.values():
                    health = filter_health(self.bank, seg.index, seg.mag_skipped0)
                    flags = health_flags(health)
                    if health is not None and flags != seg.health_sent:
                        seg.health_sent = flags
                        changed.append((suit.name, seg.name, health))
        for suit, segment, health in changed:
            self.sink.event(suit, "filter_health", {"segment": segment, **health.model_dump()})
        return len(changed)

    def _count_latency(self, ms: float) -> None:
        self.latency_hist[bisect.bisect_left(LATENCY_BUCKETS_MS, ms)] += 1
        self.latency_sum_ms += ms
        self.latency_count += 1

    def _on_liveliness(self, item: LivelinessItem) -> None:
        registry = self.registry
        with registry.lock:
            try:
                suit = registry.suit_state(item.suit)
                seg = registry.segment_state(suit, item.segment)
            except CapacityError as err:
                self._refuse(item, err)
                return
            changed = seg.alive is not item.alive
            seg.alive = item.alive
            if not item.alive:
                seg.left_at = item.recv_time
        if changed:
            kind = "node_join" if item.alive else "node_leave"
            self.sink.event(item.suit, kind, {"segment": item.segment}, time_ns=int(item.recv_time * 1e9))
