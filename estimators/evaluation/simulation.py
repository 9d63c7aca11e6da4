"""Synthetic single-sensor recordings with a known truth, for tests and the demo.

``rotation_table`` reproduces the seed paper's first experiment (section 4.1): a sensor lying
flat (z up) on a turntable at a radius, at rest, then 15 s at 50 °/s, then 15 s at 110 °/s,
then slowing to rest.  Roll and pitch are zero throughout; the centripetal (and, while the table
speeds up or slows down, tangential) acceleration is what pulls a filter without the adaptive
covariance off.

This module only makes arrays; it never imports the server or the API.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimators import quaternion as quat
from estimators.frames import EARTH_FIELD_UT, GRAVITY


@dataclass(frozen=True)
class Recording:
    rate_hz: float
    t: np.ndarray  # (N,) s
    gyr: np.ndarray  # (N,3) rad/s, sensor frame
    acc: np.ndarray  # (N,3) m/s², sensor frame
    mag: np.ndarray  # (N,3) µT, sensor frame
    q_true: np.ndarray  # (N,4) sensor-to-earth


def rotation_table_rate(t: np.ndarray, rest_s: float = 3.0, ramp_s: float = 1.0) -> np.ndarray:
    """Table rate (rad/s) over time: rest, ramp to 50 °/s held 15 s, ramp to 110 °/s held 15 s, ramp down, rest."""
    w1, w2 = np.radians(50.0), np.radians(110.0)
    knots_t = np.cumsum([0.0, rest_s, ramp_s, 15.0, ramp_s, 15.0, 3.0 * ramp_s, rest_s])
    knots_w = np.array([0.0, 0.0, w1, w1, w2, w2, 0.0, 0.0])
    return np.interp(t, knots_t, knots_w)


def rotation_table(
    rate_hz: float = 100.0,
    radius_m: float = 0.3,
    gyr_bias: tuple[float, float, float] = (0.004, -0.003, 0.002),
    gyr_noise: float = 0.003,
    acc_noise: float = 0.03,
    mag_noise: float = 0.3,
    rest_s: float = 3.0,
    seed: int = 0,
) -> Recording:
    """The paper's rotation-table experiment with white noise and a constant gyro bias.

    The sensor's x axis points radially outwards, z up.  Noise figures are standard deviations
    per sample (rad/s, m/s², µT).
    """
    rng = np.random.default_rng(seed)
    total = float(rest_s + 1.0 + 15.0 + 1.0 + 15.0 + 3.0 + rest_s)
    n = int(round(total * rate_hz)) + 1
    t = np.arange(n) / rate_hz
    w = rotation_table_rate(t, rest_s=rest_s)
    yaw = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) / rate_hz)])
    alpha = np.gradient(w, t)
    q_true = quat.from_axis_angle(np.broadcast_to([0.0, 0.0, 1.0], (n, 3)), yaw)
    # specific force in the sensor frame: centripetal (−ω²r along x), tangential (αr along y), gravity up
    acc = np.stack([-(w**2) * radius_m, alpha * radius_m, np.full(n, GRAVITY)], axis=1)
    gyr = np.stack([np.zeros(n), np.zeros(n), w], axis=1)
    mag = quat.rotate(quat.conjugate(q_true), np.broadcast_to(EARTH_FIELD_UT, (n, 3)))
    gyr = gyr + np.asarray(gyr_bias) + rng.normal(0.0, gyr_noise, (n, 3))
    acc = acc + rng.normal(0.0, acc_noise, (n, 3))
    mag = mag + rng.normal(0.0, mag_noise, (n, 3))
    return Recording(rate_hz=rate_hz, t=t, gyr=gyr, acc=acc, mag=mag, q_true=q_true)
