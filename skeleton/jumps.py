"""Jumps (countermovement and drop jumps) from the pelvis accelerometer.

Method.  In flight the body is in free fall, so every accelerometer reads ≈ 0; on the ground the
pelvis sensor reads ≈ g or more.  A flight is a run of at least ``min_flight_s`` where the
pelvis acceleration norm, smoothed over ``window_s``, is below ``free_fall_m_s2``; its edges
are then taken back to the raw samples (the smoothing delays them): take-off is the first raw
sample below the threshold, landing the first sample after the flight.  Jump height:

- from flight time, ``h = g·t²/8`` (take-off and landing at the same height, e.g. Bosco et al.,
  Eur J Appl Physiol 1983);
- from take-off velocity, ``h = v²/(2g)``, ``v`` the vertical velocity at take-off from
  integrating the pelvis's vertical acceleration (sensor acceleration turned to the earth frame
  by the fused sensor orientation, minus g) from the last still moment (|a| within
  ``still_m_s2`` of g for ``still_s``) before the jump.

Drop jumps: a flight that starts from quiet standing — the acceleration norm within
``still_m_s2`` of g for the ``drop_quiet_s`` before it, no push — is a drop (stepping off a
box), listed in :attr:`JumpResult.drops` with its fall time and the fall height ``g·t²/2``
(from rest), not among the jumps; the rebound's take-off velocity is integrated from the quiet
stance on the box, through the fall and the contact (less accurate than after a still stand:
the step-off and landing are abrupt).  A flight that follows a landing within ``max_contact_s``
gets the ground contact time (landing → take-off) and the reactive strength index
``RSI = height from flight time / contact time``; ``after_drop`` says the contact was the
landing of a drop (a drop jump proper) rather than of an earlier jump (repeated hops).  Nothing is invented: without a pelvis accelerometer, or without a flight, the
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
    after_drop: bool = False  # the contact before this take-off was the landing of a drop


@dataclass
class Drop:
    """A step off a box: free fall from rest to the ground contact."""

    takeoff_s: float
    landing_s: float
    fall_s: float
    drop_height_m: float  # g·t²/2


@dataclass
class JumpResult:
    jumps: list[Jump] = field(default_factory=list)
    drops: list[Drop] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return list(zip(edges[::2], edges[1::2]))


def detect_jumps(t: np.ndarray, acc: np.ndarray | None, q_sensor: np.ndarray | None = None, *,
                 free_fall_m_s2: float = 3.0, window_s: float = 0.02, min_flight_s: float = 0.08,
                 still_m_s2: float = 0.5, still_s: float = 0.3, max_contact_s: float = 1.0,
                 drop_quiet_s: float = 0.1) -> JumpResult:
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
    prev_landing, prev_drop = None, False
    m = max(1, int(round(drop_quiet_s * rate)))
    for a, b in flights:
        # the smoothing delays the edges by up to a window: back to the raw samples' edges
        while a - 1 > 0 and norm[a - 1] < free_fall_m_s2:
            a -= 1
        while b - 1 > a and norm[b - 1] >= free_fall_m_s2:
            b -= 1
        flight = float(t[b] - t[a])
        if a - n - m >= 0 and np.all(still[a - n - m:a - n]):  # no push before it: a drop
            res.drops.append(Drop(float(t[a]), float(t[b]), flight, GRAVITY * flight ** 2 / 2.0))
            prev_landing, prev_drop = float(t[b]), True
            continue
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
            jump.after_drop = prev_drop
        res.jumps.append(jump)
        prev_landing, prev_drop = float(t[b]), False
    if vertical is None:
        res.notes.append("no pelvis orientation: no take-off velocity, heights from flight time only")
    return res
