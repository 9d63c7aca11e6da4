"""Suit and segment state of the live runtime: who exists, with which body model, in which state.

A :class:`Registry` holds every :class:`Suit` (body model, frame assembler, calibration, frame
counter, newest frame) and their :class:`Segment` (filter instance in the shared
``estimators.FilterBank``, clock aligner, output history, freshness and rate bookkeeping),
behind one ``RLock`` that the filter worker, the frame thread and the API threads take briefly.
It also reports a suit's state as :class:`server.schemas.SuitStatus` and changes body models.

Segment states: ``missing`` until its first sample, ``uncalibrated`` or ``ok`` while fresh,
``stale`` when its liveliness token vanished or no sample came for ``stale_after_s``.

This module must never touch zenoh or ``api``, and never hold the lock over I/O.
"""

from __future__ import annotations

import collections
import threading
from typing import TYPE_CHECKING

import numpy as np

import estimators
import skeleton
from skeleton.model import MAX_HEIGHT_M, MIN_HEIGHT_M
from server.interface import UnknownSuit
from server.live.clock import ClockAligner
from server.live.config import RATE_WINDOW_S, RuntimeConfig
from server.live.frames import FrameAssembler, MountMap, SegmentHistory
from server.schemas import SegmentStats, SkeletonFrame, SuitStatus

if TYPE_CHECKING:
    from server.interface import RecordingSink


class Segment:
    """One sensor's state; written by the filter worker under the registry lock."""

    __slots__ = ("name", "index", "history", "aligner", "last_t_us", "last_recv", "first_recv", "alive",
                 "left_at", "samples", "rate_log", "latency_ms")

    def __init__(self, name: str, index: int, capacity: int):
        self.name = name
        self.index = index                     # instance in the filter bank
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


class Suit:
    """One suit: body model, segments, calibration and frame state."""

    def __init__(self, name: str, preset: str, height_m: float, model, assembler: FrameAssembler):
        self.name = name
        self.preset = preset
        self.height_m = height_m
        self.model = model
        self.assembler = assembler
        self.order = [s.name for s in model.segments]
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


class Registry:
    """Every suit of the runtime; ``lock`` guards the suits, their segments and ``suits``."""

    def __init__(self, config: RuntimeConfig, bank: estimators.FilterBank, sink: RecordingSink):
        self.config = config
        self.bank = bank
        self.sink = sink
        self.lock = threading.RLock()
        self.suits: dict[str, Suit] = {}
        self._models: dict[tuple[str, float], tuple[object, FrameAssembler]] = {}

    # -- creation (callers hold the lock) -------------------------------------------------------
    def _model(self, preset: str, height_m: float):
        key = (preset, float(height_m))
        found = self._models.get(key)
        if found is None:
            model = skeleton.load_preset(preset, height_m=height_m)
            found = (model, FrameAssembler(model))
            self._models[key] = found
        return found

    def suit_state(self, name: str) -> Suit:
        """The suit called ``name``, created (default or configured body model) on first use."""
        suit = self.suits.get(name)
        if suit is None:
            preset = self.config.suit_presets.get(name, self.config.preset)
            model, assembler = self._model(preset, self.config.height_m)
            suit = Suit(name, preset, self.config.height_m, model, assembler)
            self.suits[name] = suit
            self.sink.set_config(name, self.suit_config(suit))
        return suit

    def segment_state(self, suit: Suit, name: str) -> Segment:
        """The segment ``name`` of ``suit``, with a new filter instance on first use."""
        seg = suit.segments.get(name)
        if seg is None:
            index = int(self.bank.add(1)[0])
            seg = Segment(name, index, self.config.history_capacity)
            suit.segments[name] = seg
        return seg

    def suit_config(self, suit: Suit) -> dict:
        """The recorded configuration of a suit (body model, estimator, frame rate)."""
        return {
            "body_model": suit.preset,
            "height_m": suit.height_m,
            "body": suit.model.to_dict() if hasattr(suit.model, "to_dict") else None,
            "estimator": {"method": "two-stage-ekf", "params": dict(self.config.filter_params)},
            "frame_rate_hz": self.config.frame_rate_hz,
        }

    def require(self, name: str) -> Suit:
        """The existing suit ``name``; raises :class:`UnknownSuit`."""
        s = self.suits.get(name)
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
            return sorted(self.suits)

    def status(self, suit: str, drops: dict[tuple[str, str], dict[str, int]], now: float) -> SuitStatus:
        """A suit's status with per-segment statistics; ``drops`` are the ingest's counters."""
        skipped = self.bank.skipped
        with self.lock:
            s = self.require(suit)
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
                    status=self.status_of(s, seg, now),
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

    def body(self, suit: str) -> tuple[str, float]:
        with self.lock:
            s = self.require(suit)
            return s.preset, s.height_m

    def set_body(self, suit: str, preset: str, height_m: float) -> None:
        """Change a suit's body model; a different preset drops its calibration."""
        try:
            height = float(height_m)
        except (TypeError, ValueError):
            raise ValueError(f"height must be a number of metres, got {height_m!r}") from None
        if not (MIN_HEIGHT_M <= height <= MAX_HEIGHT_M):
            raise ValueError(f"height {height} m is outside {MIN_HEIGHT_M:g}–{MAX_HEIGHT_M:g} m")
        with self.lock:
            s = self.require(suit)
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
            config = self.suit_config(s)
        self.sink.set_config(suit, config)

    def counts(self) -> tuple[int, int]:
        """``(suits, segments)`` known."""
        with self.lock:
            return len(self.suits), sum(len(s.segments) for s in self.suits.values())


def _finite_or_none(value) -> float | None:
    if value is None:
        return None
    value = float(value)
    return value if np.isfinite(value) else None
