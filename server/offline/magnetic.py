"""Magnetic disturbance of one sensor's field, per sample (the figure of ``bodycap analyze``).

:func:`magnetic_disturbance` flags the samples whose field magnitude, or — while the sensor
turns slowly — whose dip angle, is off the recording's median (docs/sessions.md, "Magnetic
disturbance").  The dip is taken against the sensor's inclination from a 6D run of the
two-stage EKF (:func:`sensor_up`), not against the raw accelerometer.  Never imports the
server's live side or the API.
"""

from __future__ import annotations

import numpy as np

MAG_NORM_TOLERANCE = 0.10      # ‖m‖ off the session median by more than 10 %
MAG_DIP_TOLERANCE_DEG = 8.0    # dip angle off the session median by more than 8° …
MAG_DIP_MAX_RATE = 1.0         # … while the sensor turns slower than this (rad/s)
MAG_MERGE_S = 0.25             # undisturbed moments this short inside a disturbance count as disturbed


def sensor_up(gyr: np.ndarray, acc: np.ndarray, rate_hz: float) -> np.ndarray:
    """The earth's up direction in sensor coordinates, ``(n, 3)``, from a 6D run (gyroscope and
    accelerometer, no magnetometer) of the two-stage EKF: its inclination, unlike the raw
    accelerometer, is not bent by the body's own accelerations, and owes nothing to the field."""
    import estimators
    from estimators import quaternion as quat

    q = estimators.estimate(gyr, acc, None, rate_hz)
    return quat.rotate(quat.conjugate(q), np.array([0.0, 0.0, 1.0]))


def magnetic_disturbance(gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray, rate_hz: float,
                         up: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample magnetic disturbance flags and ``‖m‖ / median``, for one sensor.

    A sample is disturbed when the field magnitude is off the recording's median by more than
    :data:`MAG_NORM_TOLERANCE`, or — while the sensor turns slower than :data:`MAG_DIP_MAX_RATE`
    — its dip angle (between the field and the horizontal plane, the plane taken from the
    filter's 6D inclination ``up``, computed with :func:`sensor_up` when not given) is off the
    median dip of those slow samples by more than :data:`MAG_DIP_TOLERANCE_DEG`; moments of up to
    :data:`MAG_MERGE_S` between two flagged samples are flagged too.  The median is
    the reference (a session mostly undisturbed).  The raw accelerometer is not used for the dip
    (in motion it does not point up), and fast turns are left to the norm test: there a
    magnetometer sampled a few ms off the gyroscope shows dip errors of 10° in a clean field.
    Rows without a finite field are never flagged.
    """
    mag = np.asarray(mag, dtype=float)
    n = len(mag)
    norm = np.linalg.norm(mag, axis=1)
    ok = np.isfinite(norm) & (norm > 0)
    flags = np.zeros(n, dtype=bool)
    rel = np.full(n, np.nan)
    if not ok.any():
        return flags, rel
    ref = float(np.median(norm[ok]))
    rel[ok] = norm[ok] / ref
    if up is None:
        up = sensor_up(gyr, acc, rate_hz)
    with np.errstate(invalid="ignore", divide="ignore"):
        dip = np.degrees(np.arcsin(np.clip(-np.sum(up * mag, axis=1) / norm, -1.0, 1.0)))
    slow = ok & (np.linalg.norm(np.asarray(gyr, dtype=float), axis=1) < MAG_DIP_MAX_RATE) & np.isfinite(dip)
    flags[ok] = np.abs(rel[ok] - 1.0) > MAG_NORM_TOLERANCE
    if slow.any():
        dip_ref = float(np.median(dip[slow]))
        flags[slow] |= np.abs(dip[slow] - dip_ref) > MAG_DIP_TOLERANCE_DEG
    return _close_holes(flags, ok, int(round(MAG_MERGE_S * rate_hz))), rel


def _close_holes(flags: np.ndarray, ok: np.ndarray, longest: int) -> np.ndarray:
    """``flags`` with runs of up to ``longest`` unflagged valid samples between two flagged ones
    flagged too: inside a disturbance, a moment whose field happens to pass both tests."""
    idx = np.flatnonzero(flags)
    if len(idx) < 2 or longest <= 0:
        return flags
    out = flags.copy()
    for a, b in zip(idx[:-1], idx[1:]):
        if 1 < b - a <= longest + 1:
            out[a + 1:b] = ok[a + 1:b]
    return out


def sensor_ups(segments: dict) -> tuple[dict[str, np.ndarray], float]:
    """:func:`sensor_up` of every segment with a magnetometer, in one filter bank."""
    import estimators

    from server.offline.reprocess import nominal_rate

    with_mag = {k: v for k, v in segments.items() if len(v.t_us) and np.isfinite(v.mag).all(axis=1).any()}
    rate = nominal_rate(segments) if segments else 100.0
    if not with_mag:
        return {}, rate
    from estimators import quaternion as quat

    qs = estimators.estimate_many([(v.gyr, v.acc, None) for v in with_mag.values()], rate)
    up = np.array([0.0, 0.0, 1.0])
    return {k: quat.rotate(quat.conjugate(q), up) for k, q in zip(with_mag, qs)}, rate
