"""``bodycap node sim --motion rotation-table``: sensors on a turntable, the classic bench test.

Every segment's sensor sits on one table with its own random fixed tilt.  The table holds still
for ``still_s``, then turns about the vertical at ``rate_dps`` and reverses every
``half_period_s`` (a constant rate between reversals: the case that tells a gyro bias estimator
"moving" from "at rest").  Readings are exact rigid-body values plus, with ``noise``, white noise
and a constant gyroscope bias per sensor.  The body simulator (``skeleton.simulate``) has no
such motion; this one needs no body model.

This module is arithmetic only: it must never import zenoh, the server runtime or ``api``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimators import frames, quaternion as qt

GRAVITY = np.array([0.0, 0.0, frames.GRAVITY])  # accelerometer reading of an upright sensor at rest
MAG_EARTH = np.array(frames.EARTH_FIELD_UT)     # µT, ENU: north and down (dip ~63°)


@dataclass
class TableChunk:
    t: np.ndarray    # (n,) s
    gyr: np.ndarray  # (n,3) rad/s, sensor frame
    acc: np.ndarray  # (n,3) m/s²
    mag: np.ndarray  # (n,3) µT
    q_sensor: np.ndarray  # (n,4) true sensor-to-earth


class RotationTable:
    def __init__(self, segments: list[str], rate_hz: float = 100.0, seed: int = 0, *, still_s: float = 3.0,
                 rate_dps: float = 90.0, half_period_s: float = 8.0, tilt_deg: float = 30.0, noise: bool = True):
        rng = np.random.default_rng(seed)
        self.segments = list(segments)
        self.rate_hz = float(rate_hz)
        self.still_s = float(still_s)
        self.omega = np.radians(rate_dps)
        self.half_period_s = float(half_period_s)
        self.noise = noise
        self._rng = rng
        axes = rng.normal(size=(len(segments), 3))
        angles = np.radians(rng.uniform(0.0, tilt_deg, len(segments)))
        self.tilt = {s: qt.from_axis_angle(a, ang) for s, a, ang in zip(segments, axes, angles)}
        self.bias = {s: rng.normal(0.0, 0.01, 3) if noise else np.zeros(3) for s in segments}
        self._k = 0

    def _yaw_and_rate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tau = np.maximum(t - self.still_s, 0.0)
        p = self.half_period_s
        yaw = self.omega * (p - np.abs(np.mod(tau, 2 * p) - p))
        rate = np.where(t < self.still_s, 0.0, np.where(np.mod(tau, 2 * p) < p, self.omega, -self.omega))
        return yaw, rate

    def read(self, n: int) -> dict[str, TableChunk]:
        t = (self._k + np.arange(n)) / self.rate_hz
        self._k += n
        yaw, rate = self._yaw_and_rate(t)
        table = qt.from_axis_angle(np.tile([0.0, 0.0, 1.0], (n, 1)), yaw)
        out = {}
        for s in self.segments:
            q = qt.multiply(table, self.tilt[s])
            inv = qt.conjugate(q)
            gyr = qt.rotate(qt.conjugate(self.tilt[s]), np.stack([0 * rate, 0 * rate, rate], axis=1))
            acc = qt.rotate(inv, np.broadcast_to(GRAVITY, (n, 3)))
            mag = qt.rotate(inv, np.broadcast_to(MAG_EARTH, (n, 3)))
            if self.noise:
                gyr = gyr + self.bias[s] + self._rng.normal(0.0, 0.005, (n, 3))
                acc = acc + self._rng.normal(0.0, 0.05, (n, 3))
                mag = mag + self._rng.normal(0.0, 0.5, (n, 3))
            out[s] = TableChunk(t, gyr, acc, mag, q)
        return out
