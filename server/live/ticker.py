"""The frame thread: one skeleton frame per suit and tick, handed to every consumer.

:meth:`FrameTicker.run` ticks at ``frame_rate_hz``; up to ``FRAME_BACKLOG_S`` late it catches
up (ticks at once, so a short stall costs no frame), further behind it skips and counts the
ticks (``frames_late``).  :meth:`FrameTicker.tick` takes, per segment, the orientation at the
frame time (slerp between filter outputs, held at the newest), applies the calibration and
builds the frames of all suits sharing a body model in one batched
:class:`server.live.frames.FrameAssembler` call; each frame's JSON is encoded once and handed
to the zenoh publishers (pose every frame, per-segment orientations at
``orientation_rate_hz``), the recording sink and every frame listener (the API).

A suit gets frames while any segment is fresh, plus one frame showing everything stale.
This module must never touch the filter bank or ``api``; listeners only hand frames on.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from server.interface import FrameListener
from server.live.config import FRAME_BACKLOG_S, RuntimeConfig
from server.live.frames import SuitInput, slerp_many
from server.live.registry import Registry, Suit

if TYPE_CHECKING:
    from server.interface import RecordingSink
    from server.live.publish import Publishers

log = logging.getLogger(__name__)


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
        self.sink.frame(frame, data)
        for listener in self._listeners:
            try:
                listener(frame, data)
            except Exception:
                log.exception("frame listener %r failed", listener)
