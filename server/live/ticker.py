"""The frame thread: one skeleton frame per suit and tick, handed to every consumer.

:meth:`FrameTicker.run` ticks at ``frame_rate_hz``; up to ``FRAME_BACKLOG_S`` late it catches
up (ticks at once, so a short stall costs no frame), further behind it skips and counts the
ticks (``frames_late``).  :meth:`FrameTicker.tick` takes, per segment, the orientation at the
frame time (slerp between filter outputs, held at the newest), applies the calibration and
builds the frames of all suits sharing a body model in one batched
:class:`server.live.frames.FrameAssembler` call; each frame's JSON is encoded once and handed
to the zenoh publishers (pose every frame, per-segment orientations at
``orientation_rate_hz``) and every frame listener (the API).

A suit gets frames while any segment is fresh, plus one frame showing everything stale.

**Root translation.**  Frames of a suit whose body model has both feet and whose leg chain
(pelvis down to the feet) is calibrated carry the pelvis placed from foot contacts, causally
(:class:`skeleton.translation.OnlineTranslation`, one per suit for the live frames and one for
the recorded series, fed the feet's gyroscope norm at the frame time, fresh data only); a new
one starts, at ``(0, 0, root_height)``, whenever the calibration or the body model changes.
Otherwise the root is fixed; each frame's ``translation`` says which and why.

**Recorded frames** (:meth:`FrameTicker.record`, run after each tick's live frames) are another
series made by the same assembler: one frame per suit at every time ``t_k = t_0 + k / rate`` of
the recording grid (:class:`RecordingGrid`, integer ns of the server clock), computed once and
in order as soon as every streaming segment (of every suit) has a filter output at or after
``t_k`` — so its orientation is interpolated there, not held — and at the latest
``RECORDING_MAX_DELAY_S`` after ``t_k``.  A tick that ran late computes the grid times it is due
for (``t_k``, not its own time); after a stall every grid time missed is computed from the
segment histories in one batched call, up to ``MAX_RECORDED_PER_TICK`` per tick (the next tick,
run at once, takes the rest).  A segment with no output after ``t_k`` (it stopped, or its
samples are later than the longest delay), or inside a gap of more than ``stale_after_s``
between outputs, is ``stale`` at ``t_k`` (its last value held); before its first output it is
``missing``.  A suit gets recorded frames while a segment has data at ``t_k`` or still streams
(samples within ``RECORDING_MAX_DELAY_S``, its token not gone), plus one frame showing
everything stale; a calibration applies to the grid times after the
tick that first saw it, or to all of them when it came before the suit's first recorded frame
(a replay installs the recorded calibration before its first payload).  The recording sink gets these frames as
:class:`server.live.frames.GridFrame` arrays (no JSON); the live frames are not recorded.

This module must never touch the filter bank or ``api``; listeners only hand frames on.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from fractions import Fraction
from typing import TYPE_CHECKING

import numpy as np

from server.interface import FrameListener
from server.live.config import FRAME_BACKLOG_S, RECORDING_MAX_DELAY_S, RuntimeConfig
from server.live.frames import DATA, HELD, NO_DATA_YET, SuitInput, slerp_many
from server.live.registry import Registry, Suit
from server.live.sink import NullSink
from skeleton.translation import FEET, OnlineTranslation

if TYPE_CHECKING:
    from server.interface import RecordingSink
    from server.live.publish import Publishers

log = logging.getLogger(__name__)

MAX_RECORDED_PER_TICK = 500  # grid times computed by one tick at most (catching up after a stall)
UNCALIBRATED_LEGS = "fixed until the legs are calibrated (foot contacts need calibrated leg orientations)"
_STATUS_OF_STATE = {HELD: "stale", NO_DATA_YET: "missing"}
_FRESH = ("ok", "uncalibrated")
_NAN = float("nan")
_NO_RATES = (_NAN, _NAN)


class RecordingGrid:
    """The times ``t_k = t0_ns + k / rate`` (integer ns, exact for rates dividing 10⁹ ns)."""

    def __init__(self, rate_hz: float, t0_ns: int):
        rate = Fraction(rate_hz).limit_denominator(10**6)
        self._num, self._den = rate.numerator, rate.denominator
        self.rate_hz = float(rate_hz)
        self.t0_ns = int(t0_ns)

    def time_ns(self, k: int) -> int:
        return self.t0_ns + (k * 1_000_000_000 * self._den) // self._num

    def index_at(self, t_ns: int) -> int:
        """The last ``k`` whose time is at or before ``t_ns``."""
        return ((int(t_ns) - self.t0_ns) * self._num) // (1_000_000_000 * self._den)


@dataclass
class _SuitRecording:
    """The recording state of one suit: its last frame's freshness and calibrations by time."""

    had_fresh: bool = False
    framed: bool = False  # a frame of this suit was recorded
    # (first grid time, ns, it applies to; mounts; calibrated segments), oldest first
    calibrations: list = field(default_factory=list)

    def calibration_at(self, t_ns: int):
        cal = self.calibrations[0]
        for c in self.calibrations:
            if c[0] > t_ns:
                break
            cal = c
        return cal


class FrameTicker:
    """Frame assembly and emission; ``publishers`` is set while a zenoh session is attached."""

    def __init__(self, config: RuntimeConfig, registry: Registry, sink: RecordingSink):
        self.config = config
        self.registry = registry
        self.sink = sink
        self.publishers: Publishers | None = None
        self._listeners: list[FrameListener] = []
        self._listeners_lock = threading.Lock()
        self.frames_out = 0
        self.frames_late = 0
        self.frame_time_s = 0.0
        # the recorded series (see the module doc); nothing is computed for a sink that drops it
        self.records = not isinstance(sink, NullSink)
        self.recording_max_delay_s = RECORDING_MAX_DELAY_S
        self.grid: RecordingGrid | None = None
        self.next_k = 0
        self.frames_recorded = 0
        self.recorded_late = 0  # (segment, grid time) stale only because its samples came later than the delay
        self.record_time_s = 0.0
        self._recording: dict[str, _SuitRecording] = {}
        # the live root per suit: suit → (assembler, mounts, OnlineTranslation or None, note), one
        # table for the live frames and one for the recorded series (two time series)
        self._live_translation: dict[str, tuple] = {}
        self._recorded_translation: dict[str, tuple] = {}

    def _translation(self, table: dict, suit: str, assembler, mounts, calibrated) -> tuple:
        """``(OnlineTranslation or None, note)`` of a suit's frames under ``mounts``: a fresh one
        whenever the body model or the calibration changes (another heading frame, another leg
        chain); none (a fixed root) without both feet or before the leg chain is calibrated."""
        entry = table.get(suit)
        if entry is not None and entry[0] is assembler and entry[1] is mounts:
            return entry[2], entry[3]
        model = assembler.model
        if not all(f in model for f in FEET):
            tr, note = None, OnlineTranslation(model, 1.0).note  # its reason: no feet
        else:
            legs = set()
            for foot in FEET:
                name = foot
                while name is not None:
                    legs.add(name)
                    name = assembler.parent.get(name)
            if mounts is None or not legs <= set(calibrated):
                tr, note = None, UNCALIBRATED_LEGS
            else:
                tr = OnlineTranslation(model, self.config.frame_rate_hz)
                note = tr.note
        if len(table) > len(self.registry.suits) + 16:  # forget suits that are gone
            for name in [n for n in table if n not in self.registry.suits]:
                del table[name]
        table[suit] = (assembler, mounts, tr, note)
        return tr, note

    def add_listener(self, listener: FrameListener) -> Callable[[], None]:
        """Call ``listener(frame, json)`` on every frame; returns the function removing it."""
        with self._listeners_lock:
            self._listeners = self._listeners + [listener]

        def remove() -> None:
            with self._listeners_lock:
                self._listeners = [x for x in self._listeners if x is not listener]

        return remove

    def run(self, stop: threading.Event, tick: Callable[[float], object]) -> None:
        """Call ``tick(wall time)`` at the frame rate until ``stop`` is set."""
        period = 1.0 / self.config.frame_rate_hz
        backlog = max(period, FRAME_BACKLOG_S)  # lateness made up by ticking at once
        next_tick = time.perf_counter()
        while not stop.is_set():
            next_tick += period
            wait = next_tick - time.perf_counter()
            if wait > 0:
                stop.wait(wait)
            elif -wait > backlog:  # further behind than the backlog: skip ticks, count them
                skipped = int((-wait - backlog) // period) + 1
                self.frames_late += skipped
                next_tick += skipped * period
            # else: behind by less than the backlog: tick now and catch up (frames keep the rate)
            try:
                tick(time.time())
            except Exception:
                log.exception("frame assembly failed")
        if self.records:  # the recorded series up to now (segments without data since: stale)
            try:
                self.record(time.time(), final=True)
            except Exception:
                log.exception("recording the last frames failed")

    def tick(self, now_wall: float) -> list:
        """Assemble and emit one frame for every suit with news; returns the frames made."""
        t0 = time.perf_counter()
        now = time.monotonic()
        frame_time = now_wall - self.config.frame_delay_s
        stale_before = now - self.config.stale_after_s
        groups: dict[tuple[str, float], list] = {}
        with self.registry.lock:
            for suit in self.registry.suits.values():
                status = {}
                names = []
                q0s, q1s, us = [], [], []
                any_fresh = False
                segments, calibrated = suit.segments, suit.calibrated
                for name in suit.assembler.names:  # Registry.status_of inlined: runs per segment per tick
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
                translation = self._translation(self._live_translation, suit.name, suit.assembler, suit.mounts,
                                                calibrated)
                rates = _NO_RATES
                if translation[0] is not None:  # the feet's angular rate at the frame time (fresh only)
                    rates = tuple(segments[f].history.rate_at(frame_time) if status.get(f) in _FRESH
                                  else _NAN for f in FEET)
                # copies: the worker may overwrite the rings once the lock is released
                entry = (suit, names, np.array(q0s).reshape(-1, 4), np.array(q1s).reshape(-1, 4), us, status,
                         suit.seq, suit.mounts, translation, rates)
                suit.seq += 1
                groups.setdefault(id(suit.assembler), []).append(entry)  # one per body model
        made = []
        for entries in groups.values():
            q = slerp_many(np.concatenate([e[2] for e in entries]), np.concatenate([e[3] for e in entries]),
                           np.array([u for e in entries for u in e[4]], dtype=np.float64))
            inputs, start = [], 0
            for suit, names, _q0, _q1, _u, status, seq, mounts, (translation, note), rates in entries:
                inputs.append(SuitInput(suit.name, seq, now_wall, names, q[start:start + len(names)], status,
                                        mounts, translation=translation, foot_rate=rates, translation_note=note))
                start += len(names)
            assembler = entries[0][0].assembler
            for (suit, *_rest), assembled in zip(entries, assembler.build(inputs)):
                self._emit(suit, assembled, now_wall)
                made.append(assembled)
        self.frame_time_s += time.perf_counter() - t0
        if self.records:
            self.record(now_wall)
        return made

    def record(self, now_wall: float, final: bool = False) -> list:
        """Compute the recorded frames due at ``now_wall`` (see the module doc; ``final``: every
        grid time up to ``now_wall``, waiting for nothing) and hand them to the sink; returns them."""
        t_start = time.perf_counter()
        now_ns = int(now_wall * 1e9)
        max_gap = self.config.stale_after_s
        # a segment streams while its samples came within the longest delay (a stalled worker
        # leaves them queued: the grid waits for them) and its node's token is not gone
        streaming_since = time.monotonic() - max(max_gap, self.recording_max_delay_s)
        with self.registry.lock:
            for suit in self.registry.suits.values():
                rec = self._recording.get(suit.name)
                if rec is None:
                    rec = self._recording[suit.name] = _SuitRecording(calibrations=[(-1, suit.mounts, suit.calibrated)])
                elif suit.mounts is not rec.calibrations[-1][1]:  # calibrated since the last tick
                    if rec.framed:
                        rec.calibrations.append((now_ns, suit.mounts, suit.calibrated))
                    else:  # before the suit's first recorded frame: it holds from the start
                        rec.calibrations = [(-1, suit.mounts, suit.calibrated)]
            ready_ns = now_ns
            if not final:  # the newest time every streaming segment has an output for
                for suit in self.registry.suits.values():
                    for seg in suit.segments.values():
                        h = seg.history
                        if (len(h) and seg.alive is not False and seg.last_recv is not None
                                and seg.last_recv >= streaming_since):
                            ready_ns = min(ready_ns, int(h.last_t * 1e9) - 1000)  # 1 µs: float rounding
                ready_ns = max(ready_ns, now_ns - int(self.recording_max_delay_s * 1e9))
            if self.grid is None:  # the grid starts on a whole second of the server clock
                self.grid = RecordingGrid(self.config.frame_rate_hz, (ready_ns // 1_000_000_000) * 1_000_000_000)
                self.next_k = self.grid.index_at(ready_ns)
            grid = self.grid
            last = min(grid.index_at(ready_ns), self.next_k + MAX_RECORDED_PER_TICK - 1)
            if last < self.next_k:
                return []
            per_suit = self._gather(grid, last, max_gap, streaming_since)
        return self._emit_recorded(per_suit, t_start)

    def _gather(self, grid: RecordingGrid, last: int, max_gap: float, streaming_since: float) -> list:
        """Per suit, what its segments hold at the grid times ``next_k…last`` (registry lock held)."""
        ks = range(self.next_k, last + 1)
        t_ns = [grid.time_ns(k) for k in ks]
        t_s = np.array(t_ns, dtype=np.float64) / 1e9
        n_t = len(t_ns)
        per_suit = []
        for suit in self.registry.suits.values():
            rec = self._recording[suit.name]
            names, q0s, q1s, us, states, streaming = [], [], [], [], [], []
            t_one = float(t_s[0])
            for name in suit.assembler.names:
                seg = suit.segments.get(name)
                if seg is None or len(seg.history) == 0:
                    continue
                h = seg.history
                live = seg.alive is not False and seg.last_recv is not None and seg.last_recv >= streaming_since
                if n_t == 1:  # the usual tick: one grid time, scalars (no array per segment)
                    q0, q1, u, st = h.around(t_one, max_gap)
                    if live and st == HELD and t_one > h.last_t:
                        self.recorded_late += 1
                else:
                    q0, q1, u, st = h.around_many(t_s, max_gap)
                    if live:
                        self.recorded_late += int(np.count_nonzero((st == HELD) & (t_s > h.last_t)))
                names.append(name)
                q0s.append(q0)
                q1s.append(q1)
                us.append(u)
                states.append(st)
                streaming.append(live)
            if n_t == 1 and names:
                q0s, q1s = [np.stack(q0s)], [np.stack(q1s)]
                us, states = [np.array(us)], np.array(states, dtype=np.int8)[:, None]
            # the feet's angular rate at the grid times where they have data (the live root)
            rates = np.full((len(FEET), n_t), np.nan)
            calibrated_ever = any(c[1] is not None for c in rec.calibrations)
            for r, foot in enumerate(FEET):
                if calibrated_ever and foot in names:
                    i = names.index(foot)
                    rates[r] = suit.segments[foot].history.rates_at(t_s)
                    rates[r][np.asarray(states[i]).reshape(-1) != DATA] = np.nan
            per_suit.append((suit, rec, ks, t_ns, names, q0s, q1s, us, states, streaming, rates))
        self.next_k = last + 1
        return per_suit

    def _emit_recorded(self, per_suit: list, t_start: float) -> list:
        """Assemble the gathered grid times (outside the lock) and hand the frames to the sink."""
        groups: dict[int, tuple] = {}
        for suit, rec, ks, t_ns, names, q0s, q1s, us, states, streaming, rates in per_suit:
            n_t = len(t_ns)
            assembler = suit.assembler
            if names:
                q = slerp_many(np.concatenate(q0s), np.concatenate(q1s), np.concatenate(us)).reshape(len(names), n_t, 4)
                state = np.stack(states) if isinstance(states, list) else states  # (segments, grid times)
                # a suit has a frame where a segment has data, or streams with its samples late
                live = (state == DATA) | ((state == HELD) & np.array(streaming)[:, None])
                live_any = live.any(axis=0)
            for j, k in enumerate(ks):
                any_fresh = bool(live_any[j]) if names else False
                if not (any_fresh or rec.had_fresh):
                    continue
                rec.had_fresh = any_fresh
                rec.framed = True
                col = state[:, j] if names else None
                _since, mounts, calibrated = rec.calibration_at(t_ns[j])
                status = {}
                present = []
                for i, (name, st) in enumerate(zip(names, col.tolist() if names else ())):
                    if st == DATA:
                        status[name] = "ok" if name in calibrated else "uncalibrated"
                    else:
                        status[name] = _STATUS_OF_STATE[st]
                    if st != NO_DATA_YET:
                        present.append(i)
                rows = (q[:, j] if len(present) == len(names) else q[present, j]) if present else np.zeros((0, 4))
                entry = groups.setdefault(id(assembler), (assembler, [], []))
                translation, note = self._translation(self._recorded_translation, suit.name, assembler, mounts,
                                                      calibrated)
                entry[1].append(SuitInput(suit.name, k, t_ns[j] / 1e9, [names[i] for i in present], rows, status,
                                          mounts, translation=translation,
                                          foot_rate=(float(rates[0, j]), float(rates[1, j])),
                                          translation_note=note))
                entry[2].append(t_ns[j])
            while len(rec.calibrations) > 1 and rec.calibrations[1][0] <= t_ns[-1]:
                rec.calibrations.pop(0)
        made = []
        for assembler, inputs, times in groups.values():
            made.extend(assembler.grid_frames(inputs, times))
        made.sort(key=lambda f: f.seq)  # per suit, in grid order
        for frame in made:
            self.sink.frame(frame, None)
        self.frames_recorded += len(made)
        self.record_time_s += time.perf_counter() - t_start
        return made

    def _emit(self, suit: Suit, assembled, now_wall: float) -> None:
        frame, data = assembled.frame, assembled.json
        suit.latest = frame
        self.frames_out += 1
        publishers = self.publishers
        if publishers is not None:
            publishers.pose(suit.name, data)
            rate = self.config.orientation_rate_hz
            if rate is None or now_wall - suit.last_orientation_time >= 1.0 / rate - 1e-4:
                suit.last_orientation_time = now_wall
                publishers.orientations(suit.name, frame.time, assembled.names, assembled.orientations,
                                        assembled.status)
        for listener in self._listeners:
            try:
                listener(frame, data)
            except Exception:
                log.exception("frame listener %r failed", listener)
