"""The live runtime: every suit's segments, their filters, calibration and frames.

:class:`Runtime` implements :class:`server.interface.RuntimeView`.  Threads:

- zenoh callback threads run :class:`server.live.ingest.Ingest` (decode, validate, enqueue only);
- one **filter worker** drains the queue and steps one ``estimators.FilterBank`` holding every
  segment of every suit: samples of many segments go into one ``bank.step`` call (each
  instance at most once per call), node timestamps are mapped to server time by a
  ``server.live.clock.ClockAligner`` per node, and the outputs land in a
  :class:`server.live.frames.SegmentHistory` per segment;
- one **frame thread** ticks at ``frame_rate_hz``: per segment the orientation at the frame time
  (slerp between filter outputs), calibration applied, kinematics and joint angles batched over
  suits sharing a body model, one JSON encoding per frame shared by zenoh, the recorder and
  every frame listener (the API).

Segment life: a segment appears on its node's liveliness PUT or first valid sample; it is
``missing`` until its first sample, ``uncalibrated`` or ``ok`` while fresh, ``stale`` when the
token vanishes or no sample came for ``stale_after_s``; it recovers when data returns (a node
restart — new clock id — resets its filter and clock estimate).

Every public method is safe from any thread and returns quickly.  This module must never
import ``api``, never block a zenoh callback, and never do per-sample Python work where numpy
can do it.
"""

from __future__ import annotations

import bisect
import collections
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

import estimators
import skeleton
from server.live.clock import ClockAligner
from server.live.frames import FrameAssembler, LazySkeletonFrame, MountMap, SegmentHistory, SuitInput, slerp_many
from server.live.ingest import Ingest, LivelinessItem, SampleItem, WorkQueue
from server.interface import CalibrationRefused, FrameListener, UnknownSuit
from server.schemas import (
    CalibrationPose,
    CalibrationReport,
    SegmentCalibrationQuality,
    SegmentStats,
    SkeletonFrame,
    SuitStatus,
)

log = logging.getLogger(__name__)

NOMINAL_RATE_HZ = 100.0
RESET_GAP_S = 0.5          # a node-time gap longer than this restarts the segment's filter
RATE_WINDOW_S = 2.0        # sample rate is measured over this window
FRAME_BACKLOG_S = 0.05     # a frame thread this far behind catches up (ticks at once); further: skips
LEFT_GRACE_S = 0.2         # samples arriving this long after a node's token vanished revive it
LATENCY_BUCKETS_MS = (0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 5.0, 7.5, 10.0, 20.0, 50.0, 100.0, 250.0, 1000.0)


@dataclass
class RuntimeConfig:
    """What a user tunes (``bodycap serve`` options map onto these)."""

    suits: str = "*"                       # zenoh chunk expression of the suits this server owns
    frame_rate_hz: float = 100.0           # skeleton frames per second per suit
    frame_delay_s: float = 0.0             # frames show the pose this long ago (0: newest data)
    orientation_rate_hz: float | None = 25.0  # orientation/<segment> messages per s; None: every frame
    stale_after_s: float = 0.5             # no sample for this long → stale
    calibration_window_s: float = 2.0      # live window used by calibrate()
    history_capacity: int = 1024           # filter outputs kept per segment
    coalesce_gap_s: float = 0.0002         # the worker gathers a burst until no message came for this long
    coalesce_max_s: float = 0.001          # … or this long at most (0: fuse every wake-up at once)
    coalesce_above_hz: float = 2000.0      # coalesce only above this many messages per second
    preset: str = "full_body"              # body model of a new suit
    height_m: float = 1.75
    suit_presets: dict[str, str] = field(default_factory=dict)  # body model of named suits
    auto_calibrate: str | None = None      # "n-pose" / "t-pose": calibrate each suit once, when still
    filter_params: dict = field(default_factory=dict)


class _Segment:
    __slots__ = ("name", "index", "history", "aligner", "last_t_us", "last_recv", "first_recv", "alive",
                 "left_at", "samples", "rate_log", "latency_ms")

    def __init__(self, name: str, index: int, capacity: int):
        self.name = name
        self.index = index
        self.history = SegmentHistory(capacity)
        self.aligner = None
        self.last_t_us: int | None = None
        self.last_recv: float | None = None    # monotonic time of the last valid batch
        self.first_recv: float | None = None   # monotonic time the current stream started
        self.alive: bool | None = None         # liveliness token state (None: never heard of)
        self.left_at = 0.0                     # server time its token vanished
        self.samples = 0
        self.rate_log: collections.deque = collections.deque()  # (monotonic, n)
        self.latency_ms: collections.deque = collections.deque(maxlen=512)


class _Suit:
    def __init__(self, name: str, preset: str, height_m: float, model, assembler: FrameAssembler):
        self.name = name
        self.preset = preset
        self.height_m = height_m
        self.model = model
        self.assembler = assembler
        self.order = [s.name for s in model.segments]
        self.segments: dict[str, _Segment] = {}
        self.calibration = None
        self.calibrated: frozenset[str] = frozenset()  # segments of the calibration
        self.calibration_pose: str | None = None
        self.mounts: MountMap | None = None
        self.seq = 0
        self.latest: SkeletonFrame | None = None
        self.last_had_fresh = False
        self.next_auto_calibration = 0.0
        self.auto_refusal: str | None = None
        self.last_orientation_time = 0.0


class Runtime:
    """The running server core (see the module docstring); start with :meth:`start`."""

    def __init__(self, session=None, config: RuntimeConfig | None = None, *, recorder=None):
        self.config = config or RuntimeConfig()
        if self.config.frame_rate_hz <= 0:
            raise ValueError(f"frame rate must be positive, got {self.config.frame_rate_hz}")
        self.session = session
        self.recorder = recorder
        self.queue = WorkQueue()
        self.ingest = Ingest(self.queue, suits=self.config.suits)
        self.bank = estimators.FilterBank(NOMINAL_RATE_HZ, 0, **self.config.filter_params)
        self.publishers = None
        self._lock = threading.RLock()
        self._suits: dict[str, _Suit] = {}
        self._models: dict[tuple[str, float], tuple[object, FrameAssembler]] = {}
        self._listeners: list[FrameListener] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        # metrics (written by worker/frame threads, read by anyone)
        self.frames_out = 0
        self.frames_late = 0
        self.samples_fused = 0
        self.step_calls = 0
        self.step_time_s = 0.0
        self.frame_time_s = 0.0
        self._latency_hist = [0] * (len(LATENCY_BUCKETS_MS) + 1)
        self._latency_sum_ms = 0.0
        self._latency_count = 0

    # ==========================================================================================
    # life cycle
    # ==========================================================================================
    def start(self) -> Runtime:
        """Declare the zenoh entities (when a session was given) and start both threads."""
        if self.session is not None:
            from server.live.publish import Publishers

            self.publishers = Publishers(self.session, self, suits=self.config.suits)
            self.ingest.declare(self.session)
        for target, name in ((self._worker_loop, "bodycap-filter"), (self._frame_loop, "bodycap-frames")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def close(self) -> None:
        """Stop the threads and undeclare zenoh entities (the session itself is the caller's)."""
        self.ingest.undeclare()
        self._stop.set()
        self.queue.ready.set()
        for t in self._threads:
            t.join(timeout=5.0)
        self._threads.clear()
        if self.publishers is not None:
            self.publishers.close()
            self.publishers = None

    def __enter__(self) -> Runtime:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ==========================================================================================
    # suits and segments (callers hold self._lock)
    # ==========================================================================================
    def _model(self, preset: str, height_m: float):
        key = (preset, float(height_m))
        found = self._models.get(key)
        if found is None:
            model = skeleton.load_preset(preset, height_m=height_m)
            found = (model, FrameAssembler(model))
            self._models[key] = found
        return found

    def _suit_state(self, name: str) -> _Suit:
        suit = self._suits.get(name)
        if suit is None:
            preset = self.config.suit_presets.get(name, self.config.preset)
            model, assembler = self._model(preset, self.config.height_m)
            suit = _Suit(name, preset, self.config.height_m, model, assembler)
            self._suits[name] = suit
            if self.recorder is not None:
                self.recorder.set_config(name, self._suit_config(suit))
        return suit

    def _segment_state(self, suit: _Suit, name: str) -> _Segment:
        seg = suit.segments.get(name)
        if seg is None:
            index = int(self.bank.add(1)[0])
            seg = _Segment(name, index, self.config.history_capacity)
            suit.segments[name] = seg
        return seg

    def _suit_config(self, suit: _Suit) -> dict:
        return {
            "body_model": suit.preset,
            "height_m": suit.height_m,
            "body": suit.model.to_dict() if hasattr(suit.model, "to_dict") else None,
            "estimator": {"method": "two-stage-ekf", "params": dict(self.config.filter_params)},
            "frame_rate_hz": self.config.frame_rate_hz,
        }

    def _status_of(self, suit: _Suit, seg: _Segment | None, now: float) -> str:
        if seg is None or seg.last_recv is None:
            return "missing"
        if seg.alive is False or now - seg.last_recv > self.config.stale_after_s:
            return "stale"
        if seg.name in suit.calibrated:
            return "ok"
        return "uncalibrated"

    # ==========================================================================================
    # filter worker
    # ==========================================================================================
    def _worker_loop(self) -> None:
        gap, cap = self.config.coalesce_gap_s, self.config.coalesce_max_s
        window_start, window_batches, busy = time.monotonic(), self.ingest.counters.accepted_batches, False
        while not self._stop.is_set():
            now = time.monotonic()
            if now - window_start >= 1.0:  # re-decide once a second from the message rate
                batches = self.ingest.counters.accepted_batches
                busy = (batches - window_batches) / (now - window_start) > self.config.coalesce_above_hz
                window_start, window_batches = now, batches
            if busy and cap > 0 and self.queue.ready.wait(0.1):
                # every bank.step call has a fixed cost (~1 ms) and a node process publishes all
                # its segments at once: under load, wait until the burst stops growing (a quiet
                # gap, at most `cap`) and fuse it in one call; at low rates fuse at once
                deadline = now + cap
                seen = len(self.queue)
                while time.monotonic() < deadline:
                    time.sleep(gap)
                    if len(self.queue) == seen:
                        break
                    seen = len(self.queue)
            items = self.queue.drain(timeout=0.1)
            if items:
                try:
                    self.process(items)
                except Exception:  # a bug must not stop the pipeline silently: log and go on
                    log.exception("filter worker failed on %d items", len(items))

    def process(self, items: list) -> None:
        """Fuse a list of queued items (liveliness events and sample batches), in order."""
        # per batch: (item, suit, segment, dt, server times, rank of its first sample, n); a
        # one-sample batch — the usual live message — carries dt and time as floats
        pending: list[tuple] = []
        ranks: dict[int, int] = {}
        for item in items:
            if isinstance(item, LivelinessItem):
                self._on_liveliness(item)
                continue
            with self._lock:
                suit = self._suit_state(item.suit)
                seg = self._segment_state(suit, item.segment)
            t_us = item.batch.t_us
            n = len(t_us)
            first = int(t_us[0])
            reset = item.restarted or seg.aligner is None
            if not reset and seg.last_t_us is not None and (first - seg.last_t_us) * 1e-6 > RESET_GAP_S:
                reset = True
            if reset:
                if seg.index in ranks:  # samples of the old stream still pending: fuse them first
                    self._step(pending, ranks)
                    pending, ranks = [], {}
                self.bank.reset([seg.index])
                seg.aligner = ClockAligner()
                seg.last_t_us = None
            prev = seg.last_t_us
            last = int(t_us[-1]) if n > 1 else first
            seg.last_t_us = last
            seg.aligner.observe(last, item.recv_time)
            s0 = seg.aligner.to_server(first)
            # no sample was taken after it arrived: a clock estimate still settling (e.g. after a
            # stall at start-up) must not push samples into the future, where frames would show
            # older data as "now"
            if n == 1:
                dt = 1.0 / NOMINAL_RATE_HZ if prev is None else (first - prev) * 1e-6
                times = min(s0, item.recv_time)
            else:
                dt = np.empty(n)
                dt[0] = 1.0 / NOMINAL_RATE_HZ if prev is None else (first - prev) * 1e-6
                dt[1:] = (t_us[1:] - t_us[:-1]) * 1e-6
                # within one batch the node clock's drift (ppm) is far below a microsecond
                times = s0 + (t_us - first) * 1e-6
                np.minimum(times, item.recv_time, out=times)
            base = ranks.get(seg.index, 0)
            ranks[seg.index] = base + n
            pending.append((item, suit, seg, dt, times, base, n))
        if pending:
            self._step(pending, ranks)

    def _step(self, pending: list, ranks: dict[int, int]) -> None:
        if len(pending) == sum(p[6] for p in pending):  # one sample per batch: arrays straight from floats
            inst = np.array([p[2].index for p in pending], dtype=np.intp)
            rank = np.array([p[5] for p in pending], dtype=np.intp)
            dt = np.array([p[3] for p in pending], dtype=np.float64)
        else:
            inst = np.concatenate([np.full(p[6], p[2].index, dtype=np.intp) for p in pending])
            rank = np.concatenate([p[5] + np.arange(p[6]) for p in pending])
            dt = np.concatenate([np.atleast_1d(p[3]) for p in pending])
        gyr = np.concatenate([p[0].batch.gyr for p in pending])
        acc = np.concatenate([p[0].batch.acc for p in pending])
        mag = np.concatenate([p[0].batch.mag if p[0].batch.mag is not None
                              else np.full((p[6], 3), np.nan) for p in pending])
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
        with self._lock:
            for item, suit, seg, _dt, times, _base, n in pending:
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
        if self.recorder is not None:
            start = 0
            for item, suit, seg, _dt, times, _base, n in pending:
                self.recorder.raw(item.suit, item.segment, item.payload, item.batch, int(item.recv_time * 1e9))
                newest = times if n == 1 else float(times[-1])
                self.recorder.orientations(item.suit, newest, {item.segment: out[start + n - 1].copy()})
                start += n

    def _count_latency(self, ms: float) -> None:
        self._latency_hist[bisect.bisect_left(LATENCY_BUCKETS_MS, ms)] += 1
        self._latency_sum_ms += ms
        self._latency_count += 1

    def _on_liveliness(self, item: LivelinessItem) -> None:
        with self._lock:
            suit = self._suit_state(item.suit)
            seg = self._segment_state(suit, item.segment)
            changed = seg.alive is not item.alive
            seg.alive = item.alive
            if not item.alive:
                seg.left_at = item.recv_time
        if changed and self.recorder is not None:
            kind = "node_join" if item.alive else "node_leave"
            self.recorder.event(item.suit, kind, {"segment": item.segment}, time_ns=int(item.recv_time * 1e9))

    # ==========================================================================================
    # frame thread
    # ==========================================================================================
    def _frame_loop(self) -> None:
        period = 1.0 / self.config.frame_rate_hz
        backlog = max(period, FRAME_BACKLOG_S)  # lateness made up by ticking at once
        next_tick = time.perf_counter()
        while not self._stop.is_set():
            next_tick += period
            wait = next_tick - time.perf_counter()
            if wait > 0:
                self._stop.wait(wait)
            elif -wait > backlog:  # further behind than the backlog: skip ticks, count them
                skipped = int((-wait - backlog) // period) + 1
                self.frames_late += skipped
                next_tick += skipped * period
            # else: behind by less than the backlog: tick now and catch up (frames keep the rate)
            try:
                self.tick(time.time())
            except Exception:
                log.exception("frame assembly failed")

    def tick(self, now_wall: float) -> list:
        """Assemble and publish one frame for every suit with news; returns the frames made."""
        t0 = time.perf_counter()
        now = time.monotonic()
        frame_time = now_wall - self.config.frame_delay_s
        stale_before = now - self.config.stale_after_s
        groups: dict[tuple[str, float], list] = {}
        with self._lock:
            for suit in self._suits.values():
                status = {}
                names = []
                q0s, q1s, us = [], [], []
                any_fresh = False
                segments, calibrated = suit.segments, suit.calibrated
                for name in suit.assembler.names:  # inlined _status_of: this loop runs per segment per tick
                    seg = segments.get(name)
                    if seg is None or seg.last_recv is None:
                        status[name] = "missing"
                        continue
                    if seg.alive is False or seg.last_recv < stale_before:
                        status[name] = "stale"
                    else:
                        status[name] = "ok" if name in calibrated else "uncalibrated"
                        any_fresh = True
                    names.append(name)
                    h = seg.history
                    if frame_time >= h.last_t:  # newest output held: bracket's fast path, inlined
                        q0s.append(h.last_q)
                        q1s.append(h.last_q)
                        us.append(0.0)
                    else:
                        q0, q1, u = h.bracket(frame_time)
                        q0s.append(q0)
                        q1s.append(q1)
                        us.append(u)
                if not (any_fresh or suit.last_had_fresh):
                    continue
                suit.last_had_fresh = any_fresh
                # copies: the worker may overwrite the rings once the lock is released
                entry = (suit, names, np.array(q0s).reshape(-1, 4), np.array(q1s).reshape(-1, 4), us, status,
                         suit.seq, suit.mounts)
                suit.seq += 1
                groups.setdefault((suit.preset, suit.height_m), []).append(entry)
        made = []
        for entries in groups.values():
            q = slerp_many(np.concatenate([e[2] for e in entries]), np.concatenate([e[3] for e in entries]),
                           np.array([u for e in entries for u in e[4]], dtype=np.float64))
            inputs, start = [], 0
            for suit, names, _q0, _q1, _u, status, seq, mounts in entries:
                inputs.append(SuitInput(suit.name, seq, now_wall, names, q[start:start + len(names)], status,
                                        mounts))
                start += len(names)
            assembler = entries[0][0].assembler
            for (suit, *_rest), assembled in zip(entries, assembler.build(inputs)):
                self._emit(suit, assembled, now_wall)
                made.append(assembled)
        self.frame_time_s += time.perf_counter() - t0
        self._maybe_auto_calibrate(now)
        return made

    def _emit(self, suit: _Suit, assembled, now_wall: float) -> None:
        frame, data = assembled.frame, assembled.json
        suit.latest = frame
        self.frames_out += 1
        if self.publishers is not None:
            self.publishers.pose(suit.name, data)
            rate = self.config.orientation_rate_hz
            if rate is None or now_wall - suit.last_orientation_time >= 1.0 / rate - 1e-4:
                suit.last_orientation_time = now_wall
                self.publishers.orientations(suit.name, frame.time, assembled.names, assembled.orientations,
                                             assembled.status)
        if self.recorder is not None:
            self.recorder.frame(frame, data)
        for listener in list(self._listeners):
            try:
                listener(frame, data)
            except Exception:
                log.exception("frame listener %r failed", listener)

    def _maybe_auto_calibrate(self, now: float) -> None:
        pose = self.config.auto_calibrate
        if not pose:
            return
        with self._lock:
            due = []
            for suit in self._suits.values():
                if suit.calibration is not None or now < suit.next_auto_calibration:
                    continue
                live = [s for s in suit.segments.values() if self._status_of(suit, s, now) != "missing"
                        and self._status_of(suit, s, now) != "stale"]
                if live and all(now - s.first_recv >= self.config.calibration_window_s + 0.2 for s in live):
                    suit.next_auto_calibration = now + 1.0
                    due.append(suit.name)
        for name in due:
            try:
                self.calibrate(name, pose)
                log.info("suit %s calibrated automatically (%s)", name, pose)
            except CalibrationRefused as err:
                suit = self._suits[name]
                if suit.auto_refusal != str(err):
                    suit.auto_refusal = str(err)
                    log.warning("automatic %s calibration of suit %s refused: %s (retrying every second)",
                                pose, name, err)

    # ==========================================================================================
    # RuntimeView
    # ==========================================================================================
    def suits(self) -> list[SuitStatus]:
        with self._lock:
            names = sorted(self._suits)
        return [self.suit(n) for n in names]

    def suit(self, suit: str) -> SuitStatus:
        drops = self.ingest.counters.snapshot()
        skipped = self.bank.skipped
        now = time.monotonic()
        with self._lock:
            s = self._require(suit)
            names = list(s.order) + sorted(n for n in s.segments if n not in s.order)
            stats = []
            for name in names:
                seg = s.segments.get(name)
                seg_drops = dict(drops.get((suit, name), {}))
                if seg is None:
                    stats.append(SegmentStats(name=name, status="missing", sample_rate_hz=0.0, samples=0,
                                              drops=seg_drops))
                    continue
                if seg.index < len(skipped) and skipped[seg.index]:
                    seg_drops["filter_skipped"] = int(skipped[seg.index])
                recent = [(t, n) for t, n in seg.rate_log if now - t <= RATE_WINDOW_S]
                rate = 0.0
                if len(recent) > 1:
                    span = recent[-1][0] - recent[0][0]
                    rate = sum(n for _, n in recent[1:]) / span if span > 0 else 0.0
                aligner = seg.aligner
                stats.append(SegmentStats(
                    name=name,
                    status=self._status_of(s, seg, now),
                    sample_rate_hz=round(rate, 2),
                    samples=seg.samples,
                    drops=seg_drops,
                    latency_ms=round(float(np.median(seg.latency_ms)), 3) if seg.latency_ms else None,
                    clock_offset_s=_finite_or_none(getattr(aligner, "offset_s", None)),
                    clock_drift_ppm=_finite_or_none(getattr(aligner, "drift_ppm", None)),
                    calibrated=name in s.calibrated,
                ))
            return SuitStatus(suit=suit, body_model=s.preset, height_m=s.height_m,
                              frame_rate_hz=self.config.frame_rate_hz, frames=s.seq,
                              calibration=s.calibration_pose, segments=stats)

    def latest_frame(self, suit: str) -> SkeletonFrame | None:
        with self._lock:
            s = self._require(suit)
            if isinstance(s.latest, LazySkeletonFrame):  # a plain, validated model for the API
                s.latest = s.latest.full()
            return s.latest

    def add_frame_listener(self, listener: FrameListener) -> Callable[[], None]:
        with self._lock:
            self._listeners = self._listeners + [listener]

        def remove() -> None:
            with self._lock:
                self._listeners = [x for x in self._listeners if x is not listener]

        return remove

    def calibrate(self, suit: str, pose: CalibrationPose) -> CalibrationReport:
        if pose not in ("n-pose", "t-pose", "heading-reset"):
            raise CalibrationRefused(f"unknown calibration pose {pose!r}: use n-pose, t-pose or heading-reset")
        window = self.config.calibration_window_s
        now = time.monotonic()
        with self._lock:
            s = self._require(suit)
            live = {name: seg for name, seg in s.segments.items()
                    if self._status_of(s, seg, now) in ("ok", "uncalibrated")}
            if not live:
                raise CalibrationRefused(f"suit {suit} has no live segment: start its nodes first")
            short = sorted(name for name, seg in live.items() if now - seg.first_recv < window)
            if short:
                raise CalibrationRefused(
                    f"segments {', '.join(short)} have streamed for less than {window:g} s: "
                    f"hold the pose and retry in a moment")
            t_end = min(seg.history.latest_time for seg in live.values())
            grid = np.linspace(t_end - window, t_end, int(round(window * NOMINAL_RATE_HZ)) + 1)
            quats, gyrs = {}, {}
            for name, seg in live.items():
                quats[name], gyrs[name] = seg.history.resample(grid)
            model, previous = s.model, s.calibration
        try:
            if pose == "heading-reset":
                if previous is None:
                    raise CalibrationRefused(f"suit {suit} is not calibrated yet: calibrate in n-pose or "
                                             f"t-pose first, then reset the heading")
                calibration = previous.heading_reset(quats)
            else:
                calibration = skeleton.calibrate(model, pose, quats, gyrs)
        except skeleton.CalibrationError as err:
            raise CalibrationRefused(str(err)) from err
        mounts = MountMap(calibration, [seg.name for seg in model.segments])
        with self._lock:
            if s.model is not model:
                raise CalibrationRefused(f"the body model of suit {suit} changed during calibration: retry")
            s.calibration = calibration
            s.calibrated = frozenset(calibration.segments)
            s.calibration_pose = calibration.pose if pose != "heading-reset" else s.calibration_pose
            s.mounts = mounts
        if self.recorder is not None:
            data = calibration.to_dict()
            self.recorder.event(suit, "calibration", {"pose": pose, "calibration": data})
            self.recorder.set_config(suit, {"calibration": data})
        quality = [
            SegmentCalibrationQuality(segment=name, residual_tilt_deg=float(r), stillness_dps=float(g))
            for name, (r, g) in calibration.quality.items()
        ]
        return CalibrationReport(suit=suit, pose=pose, time=time.time(), segments=quality)

    def body(self, suit: str) -> tuple[str, float]:
        with self._lock:
            s = self._require(suit)
            return s.preset, s.height_m

    def set_body(self, suit: str, preset: str, height_m: float) -> None:
        try:
            height = float(height_m)
        except (TypeError, ValueError):
            raise ValueError(f"height must be a number of metres, got {height_m!r}") from None
        if not (0.5 <= height <= 2.5):
            raise ValueError(f"height {height} m is outside 0.5–2.5 m")
        with self._lock:
            s = self._require(suit)
            try:
                model, assembler = self._model(preset, height)
            except (KeyError, FileNotFoundError, ValueError) as err:
                raise ValueError(f"unknown body model preset {preset!r}: {err}") from err
            if preset != s.preset:
                s.calibration = None  # a different segment tree: the old calibration does not apply
                s.calibrated = frozenset()
                s.calibration_pose = None
                s.mounts = None
            s.preset, s.height_m, s.model, s.assembler = preset, height, model, assembler
            s.order = [seg.name for seg in model.segments]
            config = self._suit_config(s)
        if self.recorder is not None:
            self.recorder.set_config(suit, config)

    def metrics(self) -> dict[str, float | dict[str, float]]:
        drops = self.ingest.counters.snapshot()
        flat: dict[str, float] = {}
        for (suit, seg), per in drops.items():
            for reason, n in per.items():
                flat[f"node={suit}/{seg},reason={reason}"] = float(n)
        with self._lock:
            n_segments = sum(len(s.segments) for s in self._suits.values())
            n_suits = len(self._suits)
        hist = {}
        cumulative = 0
        for bound, count in zip(LATENCY_BUCKETS_MS, self._latency_hist):
            cumulative += count
            hist[f"le={bound:g}"] = float(cumulative)
        hist["le=+Inf"] = float(self._latency_count)
        return {
            "samples_in_total": float(self.ingest.counters.accepted_samples),
            "batches_in_total": float(self.ingest.counters.accepted_batches),
            "samples_fused_total": float(self.samples_fused),
            "drops_total": flat,
            "filter_step_calls_total": float(self.step_calls),
            "filter_step_seconds_total": float(self.step_time_s),
            "frame_assembly_seconds_total": float(self.frame_time_s),
            "frames_out_total": float(self.frames_out),
            "frames_late_total": float(self.frames_late),
            "queue_length": float(len(self.queue)),
            "suits": float(n_suits),
            "segments": float(n_segments),
            "fuse_latency_ms_bucket": hist,
            "fuse_latency_ms_sum": float(self._latency_sum_ms),
            "fuse_latency_ms_count": float(self._latency_count),
        }

    def _require(self, suit: str) -> _Suit:
        s = self._suits.get(suit)
        if s is None:
            raise UnknownSuit(suit)
        return s


def _finite_or_none(value) -> float | None:
    if value is None:
        return None
    value = float(value)
    return value if np.isfinite(value) else None

