"""Rotation helpers the skeleton needs beyond ``estimators.quaternion``.

``estimators.quaternion`` holds the shared quaternion maths (``[w, x, y, z]``, Hamilton,
sensor → earth).  This module adds what only the skeleton uses: intrinsic Tait–Bryan sequences
about any axis order (joint angles, BVH channels), rotations about a single coordinate axis,
the heading (yaw) part of an orientation, a robust mean of a short window of quaternions and
unwrapping of angle series over time.  Pure numpy; it must never import the server or the API.
"""

from __future__ import annotations

import numpy as np

from estimators import quaternion as quat

AXES = {"x": 0, "y": 1, "z": 2}


def _sequence(seq: str) -> tuple[int, int, int]:
    seq = seq.lower()
    if len(seq) != 3 or set(seq) != {"x", "y", "z"}:
        raise ValueError(f"rotation sequence must be a permutation of 'xyz' (Tait-Bryan), got {seq!r}")
    return AXES[seq[0]], AXES[seq[1]], AXES[seq[2]]


def axis_rotation(axis: int, angle: np.ndarray) -> np.ndarray:
    """Quaternion of a rotation by ``angle`` (rad) about coordinate axis ``axis`` (0, 1, 2)."""
    angle = np.asarray(angle, dtype=float)
    q = np.zeros(angle.shape + (4,))
    q[..., 0] = np.cos(0.5 * angle)
    q[..., 1 + axis] = np.sin(0.5 * angle)
    return q


def from_sequence(seq: str, angles: np.ndarray) -> np.ndarray:
    """``q = R_seq[0](a0) ⊗ R_seq[1](a1) ⊗ R_seq[2](a2)`` — intrinsic rotations, angles in rad.

    ``angles`` has shape ``(..., 3)``.  Intrinsic means each rotation turns about the axis of the
    frame produced by the previous one (the moving frame).
    """
    i, j, k = _sequence(seq)
    a = np.asarray(angles, dtype=float)
    return quat.multiply(
        quat.multiply(axis_rotation(i, a[..., 0]), axis_rotation(j, a[..., 1])),
        axis_rotation(k, a[..., 2]),
    )


def to_sequence(seq: str, q: np.ndarray) -> np.ndarray:
    """Inverse of :func:`from_sequence`: intrinsic angles (rad) ``(..., 3)`` of unit ``q``.

    The first and third angles are in (−π, π], the middle one in [−π/2, π/2]; the middle angle
    at ±π/2 is the gimbal-lock singularity of the sequence.
    """
    i, j, k = _sequence(seq)
    r = quat.to_matrix(unit_or_nan(q))
    # parity: +1 for cyclic orders (xyz, yzx, zxy), −1 for the others
    s = 1.0 if (j - i) % 3 == 1 else -1.0
    middle = np.arcsin(np.clip(s * r[..., i, k], -1.0, 1.0))
    first = np.arctan2(-s * r[..., j, k], r[..., k, k])
    third = np.arctan2(-s * r[..., i, j], r[..., i, i])
    return np.stack([first, middle, third], axis=-1)


def unit_or_nan(q: np.ndarray) -> np.ndarray:
    """Scale quaternions to unit norm; a zero or non-finite one becomes NaN (never a silent
    identity), so bad input stays visible downstream."""
    q = np.asarray(q, dtype=float)
    n = quat.norm(q)[..., None]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where((n > 1e-12) & np.isfinite(n), q / n, np.nan)


def unwrap_time(angles: np.ndarray) -> np.ndarray:
    """Remove ±2π jumps along axis 0 (time) of an angle array ``(T, ..., k)``; 1 frame: unchanged."""
    angles = np.asarray(angles, dtype=float)
    if angles.ndim < 2 or angles.shape[0] < 2:
        return angles
    if not np.all(np.isfinite(angles)):  # unwrap each column around its gaps
        out = angles.copy()
        flat = out.reshape(out.shape[0], -1)
        for c in range(flat.shape[1]):
            ok = np.isfinite(flat[:, c])
            if ok.sum() > 1:
                flat[ok, c] = np.unwrap(flat[ok, c])
        return out
    flat = angles.reshape(angles.shape[0], -1)
    jumps = np.flatnonzero((np.abs(np.diff(flat, axis=0)) >= np.pi).any(axis=0))
    if len(jumps) == flat.shape[1]:
        return np.unwrap(angles, axis=0)
    out = angles.copy()  # np.unwrap leaves a column without a step of π or more as it is
    if len(jumps):
        out.reshape(flat.shape)[:, jumps] = np.unwrap(flat[:, jumps], axis=0)
    return out


def yaw_of_direction(v: np.ndarray) -> np.ndarray:
    """Heading angle (rad, about +z from +x) of the horizontal part of earth vector(s) ``v``."""
    v = np.asarray(v, dtype=float)
    return np.arctan2(v[..., 1], v[..., 0])


def yaw_quaternion(yaw: np.ndarray) -> np.ndarray:
    """Rotation about the earth vertical (+z) by ``yaw`` (rad)."""
    return axis_rotation(2, yaw)


def mean_quaternion(q: np.ndarray) -> np.ndarray:
    """Mean orientation of a window ``(N, 4)`` of nearby unit quaternions.

    Signs are aligned on the first sample (``q`` and ``−q`` are the same rotation), then the
    chordal mean is normalised — accurate for the small spread of a held pose.
    """
    q = np.asarray(q, dtype=float)
    ref = q[0]
    aligned = np.where((q @ ref)[:, None] < 0.0, -q, q)
    return quat.normalize(aligned.mean(axis=0))


def tilt_angle(q_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    """Angle (rad) between the earth-up directions seen in the sensor frames of ``q_a`` and ``q_b``.

    A pure heading difference gives zero; only the inclination part counts.
    """
    up = np.array([0.0, 0.0, 1.0])
    ua = quat.rotate(quat.conjugate(q_a), up)
    ub = quat.rotate(quat.conjugate(q_b), up)
    c = np.clip(np.sum(ua * ub, axis=-1), -1.0, 1.0)
    return np.arccos(c)
