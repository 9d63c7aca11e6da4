"""One IMU node on zenoh: a BLOCK publisher on ``bodycap/<suit>/imu/<segment>`` plus its
liveliness token ``bodycap/<suit>/node/<segment>``.

The node owns its clock: a random clock id per process start (so the server notices a restart),
a random offset and a small drift, like a microcontroller's free-running µs counter.  It
numbers samples with a sequence counter that never repeats within one clock id.

It must never drop a sample on its own (congestion control BLOCK) and never keep a session
open after :meth:`NodePublisher.close`.
"""

from __future__ import annotations

import random

import numpy as np
import zenoh

from server.protocol import keys
from server.protocol import wire


class NodeClock:
    """Maps the simulation time (s) to the node's µs counter: ``offset + t·(1 + drift)``."""

    def __init__(self, offset_s: float = 0.0, drift_ppm: float = 0.0):
        self.offset_s = float(offset_s)
        self.drift_ppm = float(drift_ppm)

    @classmethod
    def random(cls, rng: random.Random) -> NodeClock:
        """A plausible free-running clock: booted 10 s to 1 h ago, drift within ±80 ppm."""
        return cls(offset_s=rng.uniform(10.0, 3600.0), drift_ppm=rng.uniform(-80.0, 80.0))

    def to_us(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=np.float64)
        return np.round((self.offset_s + t * (1.0 + self.drift_ppm * 1e-6)) * 1e6).astype(np.int64)


class NodePublisher:
    """Publishes the batches of one segment; ``send`` encodes and puts one batch."""

    def __init__(self, session: zenoh.Session, suit: str, segment: str, *, clock_id: int | None = None,
                 liveliness: bool = True):
        self.suit = keys.check_name(suit, "suit")
        self.segment = keys.check_name(segment, "segment")
        self.clock_id = random.SystemRandom().randrange(1, 1 << 32) if clock_id is None else int(clock_id)
        self.seq = 0
        self.published = 0
        self._publisher = session.declare_publisher(
            keys.imu(suit, segment),
            congestion_control=zenoh.CongestionControl.BLOCK,
            encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM,
        )
        self._token = session.liveliness().declare_token(keys.node(suit, segment)) if liveliness else None

    def send(self, t_us: np.ndarray, gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray | None) -> bytes:
        """Encode and publish one batch (1 to ``wire.MAX_SAMPLES`` samples); returns the payload."""
        payload = wire.encode_batch(self.clock_id, self.seq, t_us, gyr, acc, mag)
        self._publisher.put(payload)
        self.seq += len(t_us)
        self.published += len(t_us)
        return payload

    def close(self) -> None:
        """Withdraw the liveliness token and the publisher (the session stays the caller's)."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        if self._publisher is not None:
            self._publisher.undeclare()
            self._publisher = None
