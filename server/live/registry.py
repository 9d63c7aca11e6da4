"""Suit and segment state of the live runtime: who exists, with which body model, in which state.

A :class:`Registry` holds every :class:`Suit` (body model, frame assembler, calibration, frame
counter, newest frame) and their :class:`Segment` (filter instance in the shared
``estimators.FilterBank``, clock aligner, output history, freshness and rate bookkeeping),
behind one ``RLock`` that the filter worker, the frame thread and the API threads take briefly.
It also reports a suit's state as :class:`server.schemas.SuitStatus` and changes body models.

Segment states: ``missing`` until its first sample, ``uncalibrated`` or ``ok`` while fresh,
``stale`` when its liveliness token vanished or no sample came for ``stale_after_s``.

Bounds (:meth:`Registry.sweep`, run by the filter worker every ``SWEEP_INTERVAL_S``): a suit
with no fresh segment whose last frame was sent is *parked* (kept for the status, no longer
walked by the frame thread) until its next sample; a segment silent for ``evict_after_s`` (one
with fewer than ``PROBATION_SAMPLES`` samples — a stray message — after ``PROBATION_EVICT_S``)
is evicted: its filter instance returns to a free list for the next segment, its history goes,
the ingest forgets its stream and the recording sink gets a ``node_leave`` event (reason
``evicted``); a parked suit without segments is evicted with its body model and calibration.
``max_suits`` and ``max_segments_per_suit`` bound what exists (:class:`CapacityError`).  The
sweep also lets the ingest hand segments whose holder went silent to a second source it held
back (``Ingest.settle``).

This module must never touch zenoh or ``api``, and never hold the lock over I/O.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

import estimators
import skeleton
from skeleton.model import check_height, check_lengths
from server.interface import UnknownSuit
from server.live.clock import ClockAligner
from server.live.config import HEADING_UNOBSERVED_S, PROBATION_EVICT_S, PROBATION_SAMPLES, RATE_WINDOW_S, \
    RuntimeConfig
from server.live.frames import FrameAssembler, MountMap, SegmentHistory
from server.schemas import FilterHealth, SegmentStats, SkeletonFrame, SuitStatus

if TYPE_CHECKING:
    from server.interface import RecordingSink
    from server.live.ingest import Ingest
    from server.live.ownership import Ownership


MODEL_CACHE = 64  # body models (preset, height, measured lengths) kept for reuse besides those in use


class CapacityError(ValueError):
    """A new suit or segment beyond ``max_suits`` / ``max_segments_per_suit``; ``reason`` names the cap."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


class Segment:
    """One sensor's state; written by the filter worker under the registry lock."""

    __slots__ = ("name", "index", "history", "aligner", "last_t_us", "last_recv", "first_recv", "alive",
                 "left_at", "samples", "rate_log", "latency_ms", "created", "skipped0", "mag_skipped0",
                 "health_sent")

    def __init__(self, name: str, index: int, capacity: int, created: float = 0.0, skipped0: int = 0):
        self.name = name
        self.index = index                     # instance in the filter bank
        self.created = created                 # monotonic time the segment appeared
        self.skipped0 = skipped0               # the bank's skipped count of the instance when it was given
        self.history = SegmentHistory(capacity)
        self.aligner: ClockAligner | None = None
        self.last_t_us: int | None = None
        self.last_recv: float | None = None    # monotonic time of the last valid batch
        self.first_recv: float | None = None   # monotonic time the current stream started
        self.alive: bool | None = None         # liveliness token state (None: never heard of)
        self.left_at = 0.0                     # server time its token vanished
        self.samples = 0
        self.rate_log: collections.deque = collections.deque()  # (monotonic, n)
        self.latency_ms: collections.deque = collections.deque(maxlen=512)
        self.mag_skipped0 = 0                  # the bank's mag_skipped count of the instance when it was given
        self.health_sent: tuple | None = None  # the health flags last recorded (``health_flags``)


class Suit:
    """One suit: body model, segments, calibration and frame state."""

    def __init__(self, name: str, preset: str, height_m: float, model, assembler: FrameAssembler):
        self.name = name
        self.preset = preset
        self.height_m = height_m
        self.model = model
        self.assembler = assembler
        self.order = [s.name for s in model.segments]
        self.lengths: dict[str, float] = {}     # measured segment lengths (m) in the model
        self.segments: dict[str, Segment] = {}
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
        self.created = 0.0                      # monotonic time the suit appeared


class Registry:
    """Every suit of the runtime; ``lock`` guards the suits, their segments, ``suits`` and ``parked``.

    ``suits`` are the suits the frame thread walks; ``parked`` the quiet ones (see the module
    docstring); every reading method sees both.
    """

    def __init__(self, config: RuntimeConfig, bank: estimators.FilterBank, sink: RecordingSink):
        self.config = config
        self.bank = bank
        self.sink = sink
        self.lock = threading.RLock()
        self.suits: dict[str, Suit] = {}
        self.parked: dict[str, Suit] = {}
        self.ingest: Ingest | None = None
        self.ownership: Ownership | None = None  # None: every suit is this server's
        self.evicted_suits = 0
        self.evicted_segments = 0
        self._free: list[int] = []  # filter instances of evicted segments, given to new ones
        self._models: dict[tuple, tuple[object, FrameAssembler]] = {}  # (preset, height, lengths) → …
        self._names: dict[str, frozenset[str]] = {}  # segment names per preset

    def attach(self, ingest: Ingest) -> None:
        """Admit at ``ingest`` the segments of each suit's body model; eviction releases its nodes."""
        self.ingest = ingest
        ingest.expected_segments = self.expected_segments
        ingest.owns = self.owns

    def owns(self, suit: str) -> bool:
        """Whether this server owns ``suit`` (always, without ownership on zenoh)."""
        return self.ownership is None or self.ownership.owns(suit)

    def expected_segments(self, suit: str) -> frozenset[str]:
        """The segment names ``suit`` admits: those of its body model (any thread, lock-free reads);
        none while another server owns the suit (``server.live.ownership``)."""
        if self.ownership is not None and not self.ownership.owns(suit):
            return frozenset()
        s = self.suits.get(suit) or self.parked.get(suit)
        preset = s.preset if s is not None else self._configured_body(suit)[0]
        names = self._names.get(preset)
        if names is None:  # once per preset (a file read: not under the lock)
            names = frozenset(seg.name for seg in skeleton.load_preset(preset).segments)
            self._names[preset] = names
        return names

    # -- creation (callers hold the lock) -------------------------------------------------------
    def _model(self, preset: str, height_m: float, lengths: dict[str, float] | None = None):
        """The body model and its assembler (shared by every suit with the same body); the
        cache keeps at most ``MODEL_CACHE`` bodies besides those in use."""
        key = (preset, float(height_m), tuple(sorted((lengths or {}).items())))
        found = self._models.get(key)
        if found is None:
            model = skeleton.load_preset(preset, height_m=height_m).with_lengths(lengths or {})
            found = (model, FrameAssembler(model))
            if len(self._models) >= MODEL_CACHE:
                used = {id(s.model) for s in (*self.suits.values(), *self.parked.values())}
                for old in [k for k, (m, _a) in self._models.items() if id(m) not in used]:
                    del self._models[old]
            self._models[key] = found
        return found

    def _configured_body(self, name: str) -> tuple[str, float, dict[str, float]]:
        """``(preset, height_m, measured lengths)`` a new suit ``name`` starts with."""
        given = self.config.suit_bodies.get(name)
        if given is not None:
            return given[0], given[1], dict(given[2])
        preset = self.config.suit_presets.get(name, self.config.preset)
        return preset, self.config.height_m, dict(self.config.lengths) if preset == self.config.preset else {}

    def suit_state(self, name: str) -> Suit:
        """The suit called ``name`` (a parked one back to the frame thread), created (default or
        configured body model) on first use; :class:`CapacityError` beyond ``max_suits``."""
        suit = self.suits.get(name)
        if suit is None:
            suit = self.parked.pop(name, None)
            if suit is not None:
                self.suits[name] = suit
                return suit
            if len(self.suits) + len(self.parked) >= self.config.max_suits:
                raise CapacityError("suit_cap", f"suit {name!r} refused: {self.config.max_suits} suits already")
            preset, height, lengths = self._configured_body(name)
            model, assembler = self._model(preset, height, lengths)
            suit = Suit(name, preset, height, model, assembler)
            suit.lengths = lengths
            suit.created = time.monotonic()
            self.suits[name] = suit
            self.sink.set_config(name, self.suit_config(suit))
        return suit

    def segment_state(self, suit: Suit, name: str) -> Segment:
        """The segment ``name`` of ``suit``, with a filter instance (a freed one, reset, or a new
        one) on first use; :class:`CapacityError` beyond ``max_segments_per_suit``."""
        seg = suit.segments.get(name)
        if seg is None:
            if len(suit.segments) >= self.config.max_segments_per_suit:
                raise CapacityError("segment_cap", f"segment {suit.name}/{name} refused: "
                                    f"{self.config.max_segments_per_suit} segments already")
            if self._free:
                index = self._free.pop()
                self.bank.reset([index])
            else:
                index = int(self.bank.add(1)[0])
            skipped = self.bank.skipped
            seg = Segment(name, index, self.config.history_capacity, time.monotonic(),
                          int(skipped[index]) if index < len(skipped) else 0)
            seg.mag_skipped0 = int(self.bank.mag_skipped[index])
            suit.segments[name] = seg
        return seg

    # -- bounds (the filter worker) -------------------------------------------------------------
    def sweep(self, now: float) -> None:
        """Park quiet suits, evict silent segments and empty parked suits (monotonic ``now``)."""
        evict_after = self.config.evict_after_s
        gone: list[tuple[str, str, bool]] = []  # (suit, segment, tell the sink)
        with self.lock:
            if evict_after is not None:
                for table in (self.suits, self.parked):
                    for suit in table.values():
                        for seg in list(suit.segments.values()):
                            quiet = now - (seg.last_recv if seg.last_recv is not None else seg.created)
                            limit = evict_after if seg.samples >= PROBATION_SAMPLES else \
                                min(evict_after, PROBATION_EVICT_S)
                            if quiet > limit:
                                del suit.segments[seg.name]
                                self._free.append(seg.index)
                                self.evicted_segments += 1
                                gone.append((suit.name, seg.name, seg.alive is not False))
            stale_before = now - self.config.stale_after_s
            for name in [n for n, s in self.suits.items() if not s.last_had_fresh and not any(
                    g.alive is not False and g.last_recv is not None and g.last_recv >= stale_before
                    for g in s.segments.values())]:
                self.parked[name] = self.suits.pop(name)
            if evict_after is not None:
                for name in [n for n, s in self.parked.items()
                             if not s.segments and now - s.created > min(evict_after, PROBATION_EVICT_S)]:
                    del self.parked[name]
                    self.evicted_suits += 1
        ingest = self.ingest
        if ingest is not None:
            ingest.settle(time.time())  # segments whose holder went silent: to the source held back
        for suit, segment, tell in gone:
            if ingest is not None:
                ingest.forget(suit, segment)
            if tell:
                self.sink.event(suit, "node_leave", {"segment": segment, "reason": "evicted"})

    def release(self, name: str) -> None:
        """Drop a suit another server took (ownership tie-break): its segments, filters and frames."""
        with self.lock:
            suit = self.suits.pop(name, None) or self.parked.pop(name, None)
            if suit is None:
                return
            for seg in suit.segments.values():
                self._free.append(seg.index)
        if self.ingest is not None:
            for segment in suit.segments:
                self.ingest.forget(name, segment)
        self.sink.event(name, "ownership_lost", {"reason": "claimed by a lower server id"})

    def suit_config(self, suit: Suit) -> dict:
        """The recorded configuration of a suit (body model, estimator, frame rate)."""
        config = {
            "suit": suit.name,
            "body_model": suit.preset,
            "height_m": suit.height_m,
            "body": suit.model.to_dict() if hasattr(suit.model, "to_dict") else None,
            "body_lengths": dict(suit.lengths),
            "estimator": {"method": "two-stage-ekf", "params": dict(self.config.filter_params)},
            "frame_rate_hz": self.config.frame_rate_hz,
        }
        if self.ownership is not None:
            config["server_id"] = self.ownership.server_id  # the recording server
        return config

    def require(self, name: str) -> Suit:
        """The existing suit ``name`` (walked or parked); raises :class:`UnknownSuit`."""
        s = self.suits.get(name) or self.parked.get(name)
        if s is None:
            raise UnknownSuit(name)
        return s

    def status_of(self, suit: Suit, seg: Segment | None, now: float) -> str:
        """``missing`` / ``stale`` / ``ok`` / ``uncalibrated`` of a segment at monotonic ``now``."""
        if seg is None or seg.last_recv is None:
            return "missing"
        if seg.alive is False or now - seg.last_recv > self.config.stale_after_s:
            return "stale"
        if seg.name in suit.calibrated:
            return "ok"
        return "uncalibrated"

    # -- reading and steering (any thread) ------------------------------------------------------
    def names(self) -> list[str]:
        with self.lock:
            return sorted([*self.suits, *self.parked])

    def status(self, suit: str, drops: dict[tuple[str, str], dict[str, int]], now: float) -> SuitStatus:
        """A suit's status with per-segment statistics; ``drops`` are the ingest's counters."""
        skipped = self.bank.skipped
        conflicts = self.ingest.conflicts(suit) if self.ingest is not None else {}
        with self.lock:
            s = self.require(suit)
            names = list(s.order) + sorted(n for n in s.segments if n not in s.order)
            shown = set(names)
            rejected: dict[str, int] = {}
            for (key_suit, key_seg), per in drops.items():
                if key_suit == suit and key_seg not in shown:
                    for reason, n in per.items():
                        rejected[reason] = rejected.get(reason, 0) + n
            stats = []
            for name in names:
                seg = s.segments.get(name)
                seg_drops = dict(drops.get((suit, name), {}))
                if seg is None:
                    stats.append(SegmentStats(name=name, status="missing", sample_rate_hz=0.0, samples=0,
                                              drops=seg_drops, conflict=name in conflicts))
                    continue
                if seg.index < len(skipped) and skipped[seg.index] > seg.skipped0:
                    seg_drops["filter_skipped"] = int(skipped[seg.index]) - seg.skipped0
                recent = [(t, n) for t, n in seg.rate_log if now - t <= RATE_WINDOW_S]
                rate = 0.0
                if len(recent) > 1:
                    span = recent[-1][0] - recent[0][0]
                    rate = sum(n for _, n in recent[1:]) / span if span > 0 else 0.0
                aligner = seg.aligner
                stats.append(SegmentStats(
                    name=name,
                    status=self.status_of(s, seg, now),
                    sample_rate_hz=round(rate, 2),
                    samples=seg.samples,
                    drops=seg_drops,
                    latency_ms=round(float(np.median(seg.latency_ms)), 3) if seg.latency_ms else None,
                    clock_offset_s=_finite_or_none(getattr(aligner, "offset_s", None)),
                    clock_drift_ppm=_finite_or_none(getattr(aligner, "drift_ppm", None)),
                    calibrated=name in s.calibrated,
                    conflict=name in conflicts,
                    health=filter_health(self.bank, seg.index, seg.mag_skipped0),
                ))
            return SuitStatus(suit=suit, body_model=s.preset, height_m=s.height_m,
                              frame_rate_hz=self.config.frame_rate_hz, frames=s.seq,
                              calibration=s.calibration_pose, segments=stats, rejected=rejected)

    def body(self, suit: str) -> tuple[str, float]:
        with self.lock:
            s = self.require(suit)
            return s.preset, s.height_m

    def body_lengths(self, suit: str) -> tuple[dict[str, float], list[str]]:
        """``(every segment's length in m, the measured segments)`` of a suit's body model."""
        with self.lock:
            s = self.require(suit)
            return dict(s.model.lengths), list(s.model.measured or ())

    def set_body(self, suit: str, preset: str, height_m: float, lengths: dict[str, float] | None = None) -> None:
        """Change a suit's body model; a different preset drops its calibration.  ``lengths``
        (segment → m) are the measured lengths; ``None`` keeps the measured ones while the
        preset stays (a different preset has none), ``{}`` forgets them."""
        height = check_height(height_m)
        with self.lock:
            s = self.require(suit)
            if preset not in skeleton.PRESETS:
                raise ValueError(f"unknown body model preset {preset!r}; choose one of {', '.join(skeleton.PRESETS)}")
            if lengths is None:
                lengths = dict(s.lengths) if preset == s.preset else {}
            measured = check_lengths(self._model(preset, height)[0], lengths)
            model, assembler = self._model(preset, height, measured)
            if preset != s.preset:
                s.calibration = None  # a different segment tree: the old calibration does not apply
                s.calibrated = frozenset()
                s.calibration_pose = None
                s.mounts = None
            s.preset, s.height_m, s.model, s.assembler = preset, height, model, assembler
            s.lengths = measured
            s.order = [seg.name for seg in model.segments]
            config = self.suit_config(s)
        self.sink.set_config(suit, config)

    def counts(self) -> tuple[int, int]:
        """``(suits, segments)`` known."""
        with self.lock:
            every = [*self.suits.values(), *self.parked.values()]
            return len(every), sum(len(s.segments) for s in every)

    def bounds_metrics(self) -> dict[str, float | dict[str, float]]:
        """Admission and eviction figures for ``Runtime.metrics``."""
        with self.lock:
            parked, free = len(self.parked), len(self._free)
            suits_evicted, segments_evicted = self.evicted_suits, self.evicted_segments
        out: dict[str, float | dict[str, float]] = {
            "suits_parked": float(parked),
            "filter_instances_free": float(free),
            "suits_evicted_total": float(suits_evicted),
            "segments_evicted_total": float(segments_evicted),
        }
        if self.ingest is not None:
            out["rejected_total"] = {f"reason={r}": float(n)
                                     for r, n in sorted(self.ingest.counters.rejected_by_reason().items())}
            out["queue_bytes"] = float(self.ingest.queue.bytes)
        return out


def filter_health(bank: estimators.FilterBank, index: int, mag_skipped0: int = 0) -> FilterHealth | None:
    """The health of filter instance ``index`` (None before its first fused sample).

    Read from the bank's arrays without a lock: the filter worker is their only writer, so a
    reading taken during a step may mix two consecutive samples, which a status can afford.
    """
    if index >= bank.n or not bool(bank.initialized[index]):
        return None
    seen = bool(bank.heading_seen[index])
    age = float(bank.heading_age[index])
    P = bank.P[index]
    return FilterHealth(
        at_rest=bool(bank.at_rest[index]), acc_rejected=bool(bank.acc_rejected[index]),
        mag_disturbed=bool(bank.mag_disturbed[index]),
        mag_skipped=max(0, int(bank.mag_skipped[index]) - mag_skipped0),
        heading_observed=seen, heading_age_s=round(age, 3) if seen and np.isfinite(age) else None,
        heading_unobserved=not seen or not age <= HEADING_UNOBSERVED_S,
        gyro_bias=[_finite_or_none(v) or 0.0 for v in bank.bias[index]],
        cov_trace=_finite_or_none(np.trace(P)) or 0.0,
    )


def health_flags(health: FilterHealth | None) -> tuple | None:
    """The discrete part of a health reading: a change of it is recorded (``filter_health`` event)."""
    if health is None:
        return None
    return health.at_rest, health.acc_rejected, health.mag_disturbed, health.heading_unobserved


def _finite_or_none(value) -> float | None:
    if value is None:
        return None
    value = float(value)
    return value if np.isfinite(value) else None
