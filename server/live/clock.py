"""Clock alignment: maps one node's microsecond clock to server time (``time.time()`` seconds).

Every batch gives one observation: a node timestamp and the server time it arrived.  Arrival
time = sampling time + transport delay, and the delay is never negative, so the *earliest*
arrivals trace the true mapping (a lower envelope).  :class:`ClockAligner` keeps, per
``bucket_s`` of node time, the observation with the smallest ``server - node`` difference, over a
sliding ``window_s``; it fits a line through those minima with the Theil–Sen estimator (median of
pairwise slopes, median intercept), so late arrivals, jitter bursts and a few bad buckets do not
move it.  ``to_server(t)`` = server time of node time ``t`` (offset + drift).

Clock steps (either clock jumping by tens or hundreds of milliseconds: NTP, a node's time set)
would hold the fit wrong until half the window had passed, so each observation is compared with
the fit first.  Arrivals *earlier* than the fit by over ``step_below_s`` are impossible without a
step (a delay is never negative): ``step_count`` such in a row, spanning ``step_below_span_s``,
re-anchor the aligner on them.  Arrivals *later* by over ``step_above_s`` are a step only when
they persist: all of them over ``step_above_span_s`` of node time (a network stall shorter than
that leaves the fit alone; a longer one is taken as a step, and when it ends the then-early
arrivals re-anchor it back), or at once (``step_count`` in a row) when the run began with the
node time going backwards (a node clock stepped back by less than ``reset_backwards_s``).  Re-anchoring keeps
the drift and starts the envelope over from the observations of the step (``steps`` counts it).
A fitted drift beyond ``max_drift_ppm`` (5 000 ppm: ten times a poor crystal's) is not a clock's
but a backlog sent in one burst (a node that buffered before its server was there): the fit then
keeps the earlier drift and takes the offset from the lowest observation alone.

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

    Step detection (see the module docstring): ``step_below_s``/``step_below_span_s`` for
    arrivals earlier than the fit, ``step_above_s``/``step_above_span_s`` for later ones,
    ``step_count`` observations at least; ``steps`` counts re-anchorings.  ``max_drift_ppm`` bounds
    what counts as drift: a fitted slope beyond it (a node that sends seconds of buffered samples
    at once when it connects) is not a clock's, and the fit keeps the drift it had (0 at first)
    with the offset from the lowest observation, until those observations leave the window.
    """

    def __init__(self, window_s: float = 30.0, bucket_s: float = 0.5, min_drift_buckets: int = 3,
                 reset_backwards_s: float = 1.0, *, step_below_s: float = 0.01, step_below_span_s: float = 0.04,
                 step_above_s: float = 0.02, step_above_span_s: float = 1.0, step_count: int = 5,
                 max_drift_ppm: float = 5000.0):
        if not (bucket_s > 0 and window_s >= 2 * bucket_s):
            raise ValueError("need bucket_s > 0 and window_s >= 2 * bucket_s")
        self.window_s = float(window_s)
        self.bucket_s = float(bucket_s)
        self.min_drift_buckets = int(min_drift_buckets)
        self.reset_backwards_us = int(reset_backwards_s * 1e6)
        self.step_below_s = float(step_below_s)
        self.step_below_span_us = int(step_below_span_s * 1e6)
        self.step_above_s = float(step_above_s)
        self.step_above_span_us = int(step_above_span_s * 1e6)
        self.step_count = int(step_count)
        self.max_drift = float(max_drift_ppm) * 1e-6
        self.resets = 0
        self.steps = 0
        self._prior_b = 0.0  # drift kept over a re-anchoring
        self._warm_buckets = self.min_drift_buckets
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
        self._run: list[tuple[int, float]] = []  # observations off the fit in one direction, in a row
        self._run_sign = 0  # +1 later than the fit, -1 earlier
        self._run_behind = False  # the run began with a node time before the newest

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

    def _observe(self, node_t_us: int, server_t: float, detect: bool = True) -> None:
        if self._newest_us is not None and node_t_us < self._newest_us - self.reset_backwards_us:
            self.resets += 1  # the node clock restarted
            self._clear()
            self._prior_b, self._warm_buckets = 0.0, self.min_drift_buckets
        if self._node0_us is None:
            self._node0_us, self._server0 = node_t_us, server_t
        x = (node_t_us - self._node0_us) * 1e-6
        y = (server_t - self._server0) - x
        if detect and self._buckets and self._step(node_t_us, server_t, x, y):
            return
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

    def _step(self, node_t_us: int, server_t: float, x: float, y: float) -> bool:
        """Track arrivals off the fit; on a step, re-anchor on them (True: the observation is taken)."""
        self._fit()
        r = y - (self._a + self._b * x)
        warm_up = len(self._buckets) - 1 < self._warm_buckets
        sign = 1 if r > self.step_above_s else -1 if (r < -self.step_below_s and not warm_up) else 0
        if sign == 0:
            if self._run:
                self._run.clear()
            self._run_sign = 0
            return False
        if sign != self._run_sign or not self._run:
            self._run.clear()
            self._run_sign = sign
            self._run_behind = node_t_us < self._newest_us  # the run began with node time going back
        self._run.append((node_t_us, server_t))
        if len(self._run) < self.step_count:
            return False
        span = self._run[-1][0] - self._run[0][0]
        need = self.step_below_span_us if sign < 0 or self._run_behind else self.step_above_span_us
        if span < need:
            if len(self._run) > 4096:  # far more than a span needs: keep the memory bounded
                del self._run[:2048]
            return False
        run = self._run
        prior = self._b
        self._clear()
        self.steps += 1
        self._prior_b = prior
        self._warm_buckets = max(self.min_drift_buckets, 10)
        for n, t in run:
            self._observe(n, t, detect=False)
        return True

    def _fit(self) -> None:
        closed = len(self._buckets) - 1
        warm_up = closed < self._warm_buckets
        if not self._dirty or (self._opened == self._fitted_at and not warm_up):
            return  # refit when a bucket closes; during warm-up on every change
        self._dirty = False
        self._fitted_at = self._opened
        if warm_up:
            b = self._prior_b
            self._a, self._b = min(bk[2] - b * bk[1] for bk in self._buckets), b
            return
        pts = np.array([b[1:] for b in list(self._buckets)[:-1]])  # closed buckets only
        x, y = pts[:, 0], pts[:, 1]
        i, j = np.triu_indices(len(x), 1)
        dx = x[j] - x[i]
        keep = dx > 0.5 * self.bucket_s  # pairs too close in time give noisy slopes
        slope = float(np.median((y[j] - y[i])[keep] / dx[keep])) if keep.any() else 0.0
        if abs(slope) > self.max_drift:  # no clock drifts so: a backlog burst or a stall in the window
            slope = self._prior_b
            self._b, self._a = slope, float(np.min(y - slope * x))  # the lower envelope alone
            return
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
