"""Gait events and temporal gait parameters from foot-worn gyroscopes.

Method: zero-velocity (foot-flat) detection on the foot sensor's angular rate, the stance-phase
detector used for foot-mounted inertial navigation (Skog et al., "Zero-velocity detection — an
algorithm evaluation", IEEE TBME 2010): a foot is in stance while the norm of its gyroscope
signal, smoothed over ``window_s``, stays below ``threshold_rad_s`` for at least ``min_stance_s``.
Initial contact (IC) is the first sample of a stance interval, toe-off (TO) the first sample
after it.  With a flat-foot contact this coincides with IC/TO; with a heel-first contact the
detected IC is the foot-flat instant (later than heel strike by the loading response), which is
a documented limitation of the method; the shank-based method of Salarian et al. (IEEE TBME
2004) is not implemented.

Nothing is invented: a foot without a sensor, or a recording without at least two strides of a
foot, gives ``None`` values with the reason in :attr:`GaitResult.notes`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MIN_STRIDES = 2


@dataclass
class FootEvents:
    """Initial contacts and toe-offs of one foot (s), in time order."""

    ic: np.ndarray
    to: np.ndarray


@dataclass
class GaitResult:
    """Per-foot events and parameters; ``None`` where they could not be computed (see ``notes``)."""

    events: dict[str, FootEvents] = field(default_factory=dict)
    stride_time_s: dict[str, float | None] = field(default_factory=dict)
    stance_pct: dict[str, float | None] = field(default_factory=dict)
    swing_pct: dict[str, float | None] = field(default_factory=dict)
    cadence_spm: float | None = None
    symmetry_index_pct: dict[str, float | None] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def _smooth(x: np.ndarray, n: int) -> np.ndarray:
    if n <= 1:
        return x
    return np.convolve(x, np.ones(n) / n, mode="same")


def stance_mask(t: np.ndarray, gyr: np.ndarray, *, threshold_rad_s: float = 0.06, window_s: float = 0.02,
                min_stance_s: float = 0.15) -> np.ndarray:
    """(T,) True where the foot is in stance: its smoothed gyroscope norm below the threshold
    for at least ``min_stance_s``.  Missing samples (NaN) are never stance."""
    t = np.asarray(t, dtype=float)
    gyr = np.asarray(gyr, dtype=float)
    if t.size < 3 or gyr.shape != (t.size, 3):
        return np.zeros(t.size, dtype=bool)
    rate = (t.size - 1) / max(t[-1] - t[0], 1e-9)
    norm = np.linalg.norm(np.nan_to_num(gyr, nan=1e9), axis=1)
    still = _smooth(norm, max(1, int(round(window_s * rate)))) < threshold_rad_s
    edges = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(np.int8), [0]])))
    for s, e in zip(edges[::2], edges[1::2]):
        if t[e - 1] - t[s] < min_stance_s:
            still[s:e] = False
    return still


def detect_events(t: np.ndarray, gyr: np.ndarray, **detector) -> FootEvents:
    """IC and TO times of one foot from its gyroscope samples ``gyr`` (T, 3) rad/s at times ``t``
    (``detector``: the :func:`stance_mask` settings).

    Only complete stance intervals (their start and end both inside the recording) are used."""
    t = np.asarray(t, dtype=float)
    still = stance_mask(t, gyr, **detector)
    change = np.diff(still.astype(np.int8))
    starts = np.flatnonzero(change == 1) + 1
    ends = np.flatnonzero(change == -1) + 1
    ics, tos = [], []
    for s in starts:
        after = ends[ends > s]
        if after.size == 0:
            break
        ics.append(t[s])
        tos.append(t[after[0]])
    return FootEvents(np.array(ics), np.array(tos))


def gait_parameters(t: np.ndarray, gyr_by_foot: dict[str, np.ndarray | None], **detector) -> GaitResult:
    """Events and temporal parameters of every foot in ``gyr_by_foot`` (name → (T, 3) rad/s or
    ``None`` for a foot without a sensor)."""
    result = GaitResult()
    steps = []
    for foot, gyr in gyr_by_foot.items():
        if gyr is None:
            result.notes.append(f"{foot}: no sensor — no events")
            result.stride_time_s[foot] = result.stance_pct[foot] = result.swing_pct[foot] = None
            continue
        ev = detect_events(t, gyr, **detector)
        result.events[foot] = ev
        if ev.ic.size < MIN_STRIDES + 1:
            result.notes.append(f"{foot}: {ev.ic.size} foot contacts — fewer than {MIN_STRIDES} strides, no walking detected")
            result.stride_time_s[foot] = result.stance_pct[foot] = result.swing_pct[foot] = None
            continue
        stride = np.diff(ev.ic)
        stance = (ev.to[:-1] - ev.ic[:-1]) / stride
        result.stride_time_s[foot] = float(np.median(stride))
        result.stance_pct[foot] = float(100.0 * np.median(stance))
        result.swing_pct[foot] = 100.0 - result.stance_pct[foot]
        steps.append(ev.ic)
    if len(steps) == 2:
        all_ic = np.sort(np.concatenate(steps))
        result.cadence_spm = float(60.0 / np.median(np.diff(all_ic)))
    elif len(steps) == 1:
        result.cadence_spm = float(120.0 / result.stride_time_s[next(f for f in result.events if result.stride_time_s.get(f))])
        result.notes.append("cadence from one foot's strides only")
    else:
        result.notes.append("no foot with enough strides: no cadence")
    feet = [f for f in gyr_by_foot if result.stride_time_s.get(f) is not None]
    if len(feet) == 2:
        for key, values in (("stride_time", result.stride_time_s), ("stance", result.stance_pct)):
            a, b = values[feet[0]], values[feet[1]]
            result.symmetry_index_pct[key] = float(200.0 * abs(a - b) / (a + b)) if a + b else None
    else:
        result.notes.append("symmetry needs both feet")
    return result


def normalised_cycles(t: np.ndarray, values: np.ndarray, ic: np.ndarray, points: int = 101,
                      max_stride_s: float = 2.5) -> tuple[np.ndarray, np.ndarray, int]:
    """Gait-cycle-normalised curves of ``values`` (T,) between consecutive initial contacts
    ``ic`` of one foot: ``(mean, sd, strides)`` over 0–100 % of the cycle (``points`` values).
    Strides longer than ``max_stride_s`` (a pause) or touching NaN values are left out."""
    t = np.asarray(t, dtype=float)
    values = np.asarray(values, dtype=float)
    grid = np.linspace(0.0, 1.0, points)
    curves = []
    for a, b in zip(ic[:-1], ic[1:]):
        if b - a > max_stride_s:
            continue
        sel = (t >= a) & (t <= b)
        if sel.sum() < 5 or not np.all(np.isfinite(values[sel])):
            continue
        curves.append(np.interp(a + grid * (b - a), t[sel], values[sel]))
    if not curves:
        return np.full(points, np.nan), np.full(points, np.nan), 0
    c = np.stack(curves)
    return c.mean(axis=0), c.std(axis=0), len(curves)


def stride_lengths(root: np.ndarray, t: np.ndarray, ic: np.ndarray) -> np.ndarray:
    """Horizontal pelvis displacement (m) between consecutive initial contacts of one foot."""
    if ic.size < 2 or not np.any(np.isfinite(root)):
        return np.empty(0)
    xy = np.stack([np.interp(ic, t, root[:, i]) for i in range(2)], axis=1)
    return np.linalg.norm(np.diff(xy, axis=0), axis=1)
