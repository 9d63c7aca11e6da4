"""Clock alignment: maps one node's microsecond clock to server time (``time.time()`` seconds).

Every batch gives one observation: a node timestamp and the server time it arrived.  Arrival
time = sampling time + transport delay, and the delay is never negative, so the *earliest*
arrivals trace the true mapping (a lower envelope).  :class:`ClockAligner` keeps, per
``bucket_s`` of node time, the observation with the smallest ``server - node`` difference, over a
sliding ``window_s``; it fits a line through those minima with the Theil–Sen estimator (median of
pairwise slopes, median intercept), so late arrivals, jitter bursts and a few bad buckets do not
move it.  ``to_server(t)`` = server time of node time ``t`` (offset + drift).

What it cannot know: the minimum one-way transport delay is folded into the offset (without a
round trip nobody can separate them); on loopback that is tens of microseconds.

It must never block for long, allocate per observation beyond O(1), or raise from ``observe``;
it holds no thread of its own.  One aligner per node; its methods and properties may be called
from any thread (a lock guards the state, e.g. the filter worker observes while a status query
reads ``offset_s``).
"""

from __future__ import annotations

import math
import threading
from collections import deque

import numpy as np


class ClockAligner:
    """Offset and drift of one node clock relative to the server clock.

    Parameters: ``window_s`` — node-time span of observations kept (drift is fitted over it);
    ``bucket_s`` — node-time span of one lower-envelope bucket (keep several observations per
    bucket: ≥ 10 Hz of batches for the default 0.5 s); ``min_drift_buckets`` — closed buckets
    needed before drift is estimated (until then drift is 0 and the offset is the lowest
    observation); ``reset_backwards_s`` — a node time this far before the newest one means the
    node clock restarted: the aligner starts over (``resets`` counts it).

    ``drift_ppm`` = (server seconds per node second − 1) × 10⁶: positive when the node clock is
    slow.  ``offset_s`` = server time − node time (seconds) at the newest observation.
    """

    def __init__(self, window_s: float = 30.0, bucket_s: float = 0.5, min_drift_buckets: int = 3,
                 reset_backwards_s: float = 1.0):
        if not (bucket_s > 0 and window_s >= 2 * bucket_s):
            raise ValueError("need bucket_s > 0 and window_s >= 2 * bucket_s")
        self.window_s = float(window_s)
        self.bucket_s = float(bucket_s)
        self.min_drift_buckets = int(min_drift_buckets)
        self.reset_backwards_us = int(reset_backwards_s * 1e6)
        self.resets = 0
        self._lock = threading.Lock()
        self._clear()

    def _clear(self) -> None:
        self._node0_us: int | None = None  # reference node time (first observation)
        self._server0 = 0.0  # reference server time (first observation)
        self._buckets: deque[list] = deque()  # [index, x_s, y_s] with the lowest y per bucket
        self._newest_us: int | None = None
        self._a = 0.0  # fit: y = a + b·x, with x = node s since node0, y = server s since server0 − x
        self._b = 0.0
        self._dirty = False
        self._opened = 0  # buckets opened since the start (monotonic)
        self._fitted_at = -1  # value of _opened at the last fit

    @property
    def ready(self) -> bool:
        """True once at least one observation has been made."""
        return self._node0_us is not None

    def observe(self, node_t_us: int, server_t: float) -> None:
        """One arrival: node timestamp (µs) of a sample and the server time it arrived (s)."""
        node_t_us = int(node_t_us)
        server_t = float(server_t)
        if not math.isfinite(server_t):
            return
        with self._lock:
            self._observe(node_t_us, server_t)

    def _observe(self, node_t_us: int, server_t: float) -> None:
        if self._newest_us is not None and node_t_us < self._newest_us - self.reset_backwards_us:
            self.resets += 1  # the node clock restarted
            self._clear()
        if self._node0_us is None:
            self._node0_us, self._server0 = node_t_us, server_t
        x = (node_t_us - self._node0_us) * 1e-6
        y = (server_t - self._server0) - x
        k = math.floor(x / self.bucket_s)
        buckets = self._buckets
        if not buckets or k > buckets[-1][0]:
            buckets.append([k, x, y])
            self._opened += 1
            oldest = k - int(self.window_s / self.bucket_s)
            while buckets[0][0] < oldest:
                buckets.popleft()
            self._dirty = True
        else:
            for bucket in reversed(buckets):  # the newest, or an older one for a late arrival
                if bucket[0] == k:
                    if y < bucket[2]:
                        bucket[1], bucket[2] = x, y
                        self._dirty = True
                    break
                if bucket[0] < k:
                    break  # a late arrival for a bucket that saw nothing else: not a minimum worth keeping
        if self._newest_us is None or node_t_us > self._newest_us:
            self._newest_us = node_t_us

    def _fit(self) -> None:
        closed = len(self._buckets) - 1
        warm_up = closed < self.min_drift_buckets
        if not self._dirty or (self._opened == self._fitted_at and not warm_up):
            return  # refit when a bucket closes; during warm-up on every change
        self._dirty = False
        self._fitted_at = self._opened
        if warm_up:
            self._a, self._b = min(b[2] for b in self._buckets), 0.0
            return
        pts = np.array([b[1:] for b in list(self._buckets)[:-1]])  # closed buckets only
        x, y = pts[:, 0], pts[:, 1]
        i, j = np.triu_indices(len(x), 1)
        dx = x[j] - x[i]
        keep = dx > 0.5 * self.bucket_s  # pairs too close in time give noisy slopes
        slope = float(np.median((y[j] - y[i])[keep] / dx[keep])) if keep.any() else 0.0
        self._b = slope
        self._a = float(np.median(y - slope * x))

    def to_server(self, node_t_us):
        """Server time (s) of node time(s) ``node_t_us`` (int or array); RuntimeError before any observation."""
        with self._lock:
            if self._node0_us is None:
                raise RuntimeError("ClockAligner.to_server before any observe(): no arrival seen yet")
            self._fit()
            node0, server0, a, b = self._node0_us, self._server0, self._a, self._b
        if np.ndim(node_t_us) == 0:
            x = (int(node_t_us) - node0) * 1e-6
        else:
            x = (np.asarray(node_t_us, dtype=np.int64) - node0) * 1e-6
        return server0 + x + a + b * x

    @property
    def offset_s(self) -> float:
        """Server time minus node time (s) at the newest observation (nan before any)."""
        with self._lock:
            if self._newest_us is None:
                return math.nan
            self._fit()
            x = (self._newest_us - self._node0_us) * 1e-6
            return (self._server0 + x + self._a + self._b * x) - self._newest_us * 1e-6

    @property
    def drift_ppm(self) -> float:
        """(server s per node s − 1)·10⁶; 0 until ``min_drift_buckets`` buckets have closed."""
        with self._lock:
            if self._node0_us is None:
                return 0.0
            self._fit()
            return self._b * 1e6
