"""Jumps (countermovement and drop jumps) from the pelvis accelerometer.

Method.  In flight the body is in free fall, so every accelerometer reads ≈ 0; on the ground the
pelvis sensor reads ≈ g or more.  A flight is a run of at least ``min_flight_s`` where the
pelvis acceleration norm, smoothed over ``window_s``, is below ``free_fall_m_s2``; take-off is
its first sample, landing the first sample after it.  Jump height:

- from flight time, ``h = g·t²/8`` (take-off and landing at the same height, e.g. Bosco et al.,
  Eur J Appl Physiol 1983);
- from take-off velocity, ``h = v²/(2g)``, ``v`` the vertical velocity at take-off from
  integrating the pelvis's vertical acceleration (sensor acceleration turned to the earth frame
  by the fused sensor orientation, minus g) from the last still moment (|a| within
  ``still_m_s2`` of g for ``still_s``) before the jump.

Drop jumps: a flight that follows a landing within ``max_contact_s`` gets the ground contact
time (landing → take-off) and the reactive strength index ``RSI = height from flight time /
contact time``.  Nothing is invented: without a pelvis accelerometer, or without a flight, the
result is empty with the reason in ``notes``; the take-off velocity is None when no still
moment precedes the jump or the orientation is missing.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

GRAVITY = 9.81


@dataclass
class Jump:
    takeoff_s: float
    landing_s: float
    flight_s: float
    height_flight_m: float
    height_velocity_m: float | None
    contact_s: float | None = None  # drop jump: the ground contact before this take-off
    rsi: float | None = None


@dataclass
class JumpResult:
    jumps: list[Jump] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return list(zip(edges[::2], edges[1::2]))


def detect_jumps(t: np.ndarray, acc: np.ndarray | None, q_sensor: np.ndarray | None = None, *,
                 free_fall_m_s2: float = 3.0, window_s: float = 0.02, min_flight_s: float = 0.08,
                 still_m_s2: float = 0.5, still_s: float = 0.3, max_contact_s: float = 1.0) -> JumpResult:
    """Jumps from the pelvis sensor's accelerometer ``acc`` (T, 3) m/s² (sensor frame) and its
    orientation ``q_sensor`` (T, 4, sensor → earth; needed for the take-off velocity)."""
    from estimators import quaternion as quat

    res = JumpResult()
    t = np.asarray(t, dtype=float)
    if acc is None or len(t) < 3:
        res.notes.append("no pelvis accelerometer: no jump analysis")
        return res
    acc = np.asarray(acc, dtype=float)
    rate = (len(t) - 1) / max(t[-1] - t[0], 1e-9)
    n = max(1, int(round(window_s * rate)))
    norm = np.linalg.norm(np.nan_to_num(acc, nan=GRAVITY), axis=1)
    smooth = np.convolve(norm, np.ones(n) / n, mode="same")
    flights = [(a, b) for a, b in _runs(smooth < free_fall_m_s2) if b < len(t) and a > 0 and t[b] - t[a] >= min_flight_s]
    if not flights:
        res.notes.append("no flight phase (free fall) found: no jumps")
        return res
    vertical = None
    if q_sensor is not None and np.all(np.isfinite(q_sensor)):
        vertical = quat.rotate(np.asarray(q_sensor, dtype=float), acc)[:, 2] - GRAVITY
    still = np.abs(norm - GRAVITY) < still_m_s2
    prev_landing = None
    for a, b in flights:
        flight = float(t[b] - t[a])
        h_t = GRAVITY * flight ** 2 / 8.0
        h_v = None
        if vertical is not None:
            quiet = [(s, e) for s, e in _runs(still[:a]) if t[min(e, len(t) - 1)] - t[s] >= still_s]
            if quiet:
                s, e = quiet[-1]
                k0 = e - 1
                # each sample's acceleration held until the next: the push ends abruptly at take-off
                v = float(np.sum(vertical[k0:a] * np.diff(t[k0:a + 1])))
                h_v = v * v / (2.0 * GRAVITY) if v > 0 else None
        jump = Jump(float(t[a]), float(t[b]), flight, h_t, h_v)
        if prev_landing is not None and 0.0 < t[a] - prev_landing <= max_contact_s:
            jump.contact_s = float(t[a] - prev_landing)
            jump.rsi = h_t / jump.contact_s
        res.jumps.append(jump)
        prev_landing = float(t[b])
    if vertical is None:
        res.notes.append("no pelvis orientation: no take-off velocity, heights from flight time only")
    return res
