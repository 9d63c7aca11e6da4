"""``bodycap node sim``: a simulated suit, one zenoh publisher and liveliness token per segment.

The motion comes from ``skeleton.simulate.SuitSimulator`` (N-pose first, then the motion, with
sensor noise, bias and random mounting rotations), or for ``rotation-table`` from
:mod:`clients.node.rotation_table` (sensors on a turntable); each segment gets its own node clock (random
offset and drift) and clock id, so the server has to align clocks exactly as with hardware.
Samples are published in real time at ``rate_hz``, ``batch`` samples per message; after a stall
the node catches up by publishing everything that fell due (it never skips samples).

This module must never import the server runtime or ``api``.
"""

from __future__ import annotations

import random
import threading
import time
from collections.abc import Callable, Sequence

import zenoh

from clients.node.publisher import NodeClock, NodePublisher

class SimulatedSuit:
    """The simulator plus one :class:`NodePublisher` and :class:`NodeClock` per segment."""

    def __init__(self, session: zenoh.Session, suit: str, *, preset: str = "full_body",
                 segments: Sequence[str] | None = None, motion: str = "walk", rate_hz: float = 100.0,
                 seed: int = 0, n_pose_s: float = 3.0, noise: bool = True, height_m: float = 1.75):
        import skeleton
        from skeleton.simulate import SuitSimulator

        if rate_hz <= 0:
            raise ValueError(f"rate must be positive, got {rate_hz}")
        self.model = skeleton.load_preset(preset, height_m=height_m)
        known = [s.name for s in self.model.segments]
        chosen = list(segments) if segments else known
        unknown = [s for s in chosen if s not in known]
        if unknown:
            raise ValueError(f"segments {unknown} are not in body model {preset!r} (it has {known})")
        self.rate_hz = float(rate_hz)
        if motion == "rotation-table":
            from clients.node.rotation_table import RotationTable

            self.simulator = RotationTable(chosen, rate_hz, seed, still_s=n_pose_s, noise=noise)
        else:
            self.simulator = SuitSimulator(self.model, motion=motion, rate_hz=rate_hz, seed=seed,
                                           n_pose_s=n_pose_s, noise=noise)
        self.segments = chosen
        self.clocks = {s: NodeClock.random(random.Random(f"{seed}:{suit}:{s}")) for s in chosen}
        self.publishers: dict[str, NodePublisher] = {}
        try:
            for s in chosen:
                self.publishers[s] = NodePublisher(session, suit, s)
        except BaseException:
            self.close()
            raise

    def publish(self, n: int) -> int:
        """Simulate and publish the next ``n`` samples of every segment; returns ``n``."""
        chunks = self.simulator.read(n)
        for name in self.segments:
            chunk = chunks[name]
            self.publishers[name].send(self.clocks[name].to_us(chunk.t), chunk.gyr, chunk.acc, chunk.mag)
        return n

    def close(self) -> None:
        for pub in self.publishers.values():
            pub.close()
        self.publishers.clear()


def run_paced(publish: Callable[[int], int], rate_hz: float, batch: int, stop: threading.Event,
              duration_s: float | None = None) -> int:
    """Call ``publish(batch)`` so that samples go out in real time at ``rate_hz``; returns samples sent.

    Runs until ``stop`` is set or ``duration_s`` of samples were sent.  A late wake-up sends every
    batch that fell due (catching up, never skipping).
    """
    if batch < 1:
        raise ValueError(f"batch must be at least 1, got {batch}")
    limit = None if duration_s is None else int(round(duration_s * rate_hz))
    sent = 0
    start = time.perf_counter()
    while not stop.is_set():
        due = int((time.perf_counter() - start) * rate_hz)
        while sent + batch <= due and (limit is None or sent < limit):
            sent += publish(batch)
        if limit is not None and sent >= limit:
            break
        wait = start + (sent + batch) / rate_hz - time.perf_counter()
        if wait > 0:
            stop.wait(wait)
    return sent


def run_sim(session: zenoh.Session, suit: str, *, stop: threading.Event, batch: int = 1,
            duration_s: float | None = None, **options) -> int:
    """Run a simulated suit until ``stop`` (or ``duration_s``); returns samples sent per segment."""
    suit_sim = SimulatedSuit(session, suit, **options)
    try:
        return run_paced(suit_sim.publish, suit_sim.rate_hz, batch, stop, duration_s)
    finally:
        suit_sim.close()

