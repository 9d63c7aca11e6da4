"""Quaternion maths, vectorised over leading axes.

Conventions (docs/design.md, "Frames and units"; ``estimators.frames``): quaternions are ``[w, x, y, z]``, Hamilton
product, unit norm, and a quaternion ``q`` rotates sensor-frame vectors into the earth frame:
``v_earth = q ⊗ v_sensor ⊗ q*``.  Every function accepts arrays of shape ``(..., 4)`` (and
``(..., 3)`` for vectors) and broadcasts over the leading axes — except :func:`multiply_scalar`,
the one plain-float twin of :func:`multiply`, for the scalar reference filters (``estimators.ekf``)
that multiply single quaternions per sample: there numpy's per-call overhead (array creation,
``np.stack``) costs several times the arithmetic.

This module is pure numpy: it must never import anything of the server, the API or the
skeleton.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "identity",
    "multiply",
    "multiply_scalar",
    "conjugate",
    "norm",
    "normalize",
    "rotate",
    "to_matrix",
    "from_matrix",
    "to_euler",
    "from_euler",
    "from_axis_angle",
    "exp_map",
    "log_map",
    "slerp",
    "angle_between",
    "canonical",
    "from_two_vectors",
]


def identity(shape: tuple[int, ...] = ()) -> np.ndarray:
    """The identity rotation ``[1, 0, 0, 0]`` broadcast to ``shape + (4,)``."""
    q = np.zeros(tuple(shape) + (4,))
    q[..., 0] = 1.0
    return q


def multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p ⊗ q``."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def multiply_scalar(p, q) -> list[float]:
    """:func:`multiply` of two single quaternions given as 4 plain floats (list or tuple): the
    same expressions, so the same rounding, without numpy's per-call cost (module docstring)."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return [
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    ]


def conjugate(q: np.ndarray) -> np.ndarray:
    """``q*``: the inverse rotation of a unit quaternion."""
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def norm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis (``np.linalg.norm(v, axis=-1)``, faster for short rows)."""
    v = np.asarray(v, dtype=float)
    return np.sqrt(np.einsum("...i,...i->...", v, v))


def normalize(q: np.ndarray) -> np.ndarray:
    """Scale to unit norm; a zero (or non-finite) quaternion becomes the identity."""
    q = np.asarray(q, dtype=float)
    n = norm(q)[..., None]
    bad = ~np.isfinite(n) | (n < 1e-12)
    out = q / np.where(bad, 1.0, n)
    if np.any(bad):
        out = np.where(bad, identity(q.shape[:-1]), out)
    return out


def canonical(q: np.ndarray) -> np.ndarray:
    """The representative with ``w >= 0`` (``q`` and ``-q`` are the same rotation)."""
    q = np.asarray(q, dtype=float)
    return np.where(q[..., :1] < 0.0, -q, q)


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``q ⊗ v ⊗ q*`` for 3-vectors ``v`` (sensor → earth when ``q`` is an orientation)."""
    q = np.asarray(q, dtype=float)
    v = np.asarray(v, dtype=float)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix ``R`` with ``R @ v == rotate(q, v)``; shape ``(..., 3, 3)``.

    The seed paper's ``T_n^s(q)`` (eq. 4) is the transpose of this matrix: it maps earth
    (navigation) vectors into the sensor frame.
    """
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = w * w + x * x - y * y - z * z
    r[..., 0, 1] = 2.0 * (x * y - w * z)
    r[..., 0, 2] = 2.0 * (x * z + w * y)
    r[..., 1, 0] = 2.0 * (x * y + w * z)
    r[..., 1, 1] = w * w - x * x + y * y - z * z
    r[..., 1, 2] = 2.0 * (y * z - w * x)
    r[..., 2, 0] = 2.0 * (x * z - w * y)
    r[..., 2, 1] = 2.0 * (y * z + w * x)
    r[..., 2, 2] = w * w - x * x - y * y + z * z
    return r


def from_matrix(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (``w >= 0``) of a rotation matrix, shape ``(..., 3, 3)`` → ``(..., 4)``.

    Uses the numerically stable branch on the largest diagonal term (Shepperd's method).
    """
    r = np.asarray(r, dtype=float)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    trace = m00 + m11 + m22
    # four candidate magnitudes: 4w², 4x², 4y², 4z²
    cand = np.stack(
        [1.0 + trace, 1.0 + m00 - m11 - m22, 1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22],
        axis=-1,
    )
    k = np.argmax(cand, axis=-1)
    s = np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], axis=-1)[..., 0], 1e-300))
    q = np.empty(r.shape[:-2] + (4,))
    d21 = r[..., 2, 1] - r[..., 1, 2]
    d02 = r[..., 0, 2] - r[..., 2, 0]
    d10 = r[..., 1, 0] - r[..., 0, 1]
    s01 = r[..., 0, 1] + r[..., 1, 0]
    s02 = r[..., 0, 2] + r[..., 2, 0]
    s12 = r[..., 1, 2] + r[..., 2, 1]
    half = 0.5 * s
    inv = 0.5 / s
    q0 = np.stack([half, d21 * inv, d02 * inv, d10 * inv], axis=-1)
    q1 = np.stack([d21 * inv, half, s01 * inv, s02 * inv], axis=-1)
    q2 = np.stack([d02 * inv, s01 * inv, half, s12 * inv], axis=-1)
    q3 = np.stack([d10 * inv, s02 * inv, s12 * inv, half], axis=-1)
    kk = k[..., None]
    q = np.where(kk == 0, q0, np.where(kk == 1, q1, np.where(kk == 2, q2, q3)))
    return canonical(normalize(q))


def to_euler(q: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (rad) per the seed paper's eq. (3): z-y'-x'' intrinsic angles.

    ``roll = atan2(2(q0q1 + q2q3), 1 − 2(q1² + q2²))``, ``pitch = asin(2(q0q2 − q3q1))``,
    ``yaw = atan2(2(q0q3 + q1q2), 1 − 2(q2² + q3²))``.  Returns shape ``(..., 3)``.
    """
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def from_euler(euler: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_euler`: ``q = q_z(yaw) ⊗ q_y(pitch) ⊗ q_x(roll)``."""
    e = np.asarray(euler, dtype=float)
    hr, hp, hy = 0.5 * e[..., 0], 0.5 * e[..., 1], 0.5 * e[..., 2]
    cr, sr = np.cos(hr), np.sin(hr)
    cp, sp = np.cos(hp), np.sin(hp)
    cy, sy = np.cos(hy), np.sin(hy)
    return np.stack(
        [
            cy * cp * cr + sy * sp * sr,
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr,
        ],
        axis=-1,
    )


def from_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation by ``angle`` (rad) about ``axis`` (normalised here; zero axis → identity)."""
    axis = np.asarray(axis, dtype=float)
    angle = np.asarray(angle, dtype=float)
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    unit = axis / np.where(n < 1e-15, 1.0, n)
    half = 0.5 * angle[..., None]
    q = np.concatenate([np.cos(half), np.sin(half) * unit], axis=-1)
    return np.where(n < 1e-15, identity(q.shape[:-1]), q)


def exp_map(rotvec: np.ndarray) -> np.ndarray:
    """Quaternion of a rotation vector (axis × angle, rad): ``exp(θ/2 · u)``."""
    v = np.asarray(rotvec, dtype=float)
    theta = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * theta
    # sin(θ/2)/θ, with its Taylor series near zero
    small = theta < 1e-6
    k = np.where(small, 0.5 - theta * theta / 48.0, np.sin(half) / np.where(small, 1.0, theta))
    return np.concatenate([np.cos(half), k * v], axis=-1)


def log_map(q: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of a unit quaternion, the shortest one (angle ≤ π)."""
    q = canonical(np.asarray(q, dtype=float))
    w = np.clip(q[..., :1], -1.0, 1.0)
    u = q[..., 1:]
    s = np.linalg.norm(u, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-9
    k = np.where(small, 2.0 / np.where(small, w, 1.0), angle / np.where(small, 1.0, s))
    return k * u


def slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation along the shorter arc; ``t`` in [0, 1] broadcasts.

    ``(sin((1−t)θ) q0 + sin(tθ) q1) / sin θ``, normalised, with ``q1`` negated when ``q0·q1 < 0``
    and the angle between the two taken as ``θ = 2 atan2(|q1 − q0|, |q1 + q0|)`` (accurate for
    small angles too, unlike ``acos(q0·q1)``); below θ = 1e-8 the weights are ``1 − t`` and ``t``.
    """
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    t = np.asarray(t, dtype=float)
    dot = np.einsum("...i,...i->...", q0, q1)
    q1 = np.where((dot < 0.0)[..., None], -q1, q1)
    theta = 2.0 * np.arctan2(norm(q1 - q0), norm(q1 + q0))
    small = theta < 1e-8
    if small.any():
        sin_theta = np.where(small, 1.0, np.sin(theta))
        w0 = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / sin_theta)
        w1 = np.where(small, t, np.sin(t * theta) / sin_theta)
    else:
        sin_theta = np.sin(theta)
        w0 = np.sin((1.0 - t) * theta) / sin_theta
        w1 = np.sin(t * theta) / sin_theta
    return normalize(w0[..., None] * q0 + w1[..., None] * q1)


def angle_between(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Rotation angle (rad, in [0, π]) of ``p* ⊗ q``."""
    d = np.abs(np.sum(np.asarray(p, float) * np.asarray(q, float), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def from_two_vectors(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Shortest rotation taking direction ``a`` onto direction ``b`` (``rotate(q, a) ∥ b``)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    c = np.cross(a, b)
    d = np.sum(a * b, axis=-1, keepdims=True)
    q = np.concatenate([1.0 + d, c], axis=-1)
    # (nearly) antiparallel: turn a onto −a by π about an axis orthogonal to a, then −a onto b
    # along the (now well-conditioned) short arc
    anti = (1.0 + d)[..., 0] < 1e-6
    if np.any(anti):
        ortho = np.cross(a, np.array([1.0, 0.0, 0.0]))
        weak = np.linalg.norm(ortho, axis=-1) < 1e-3
        ortho = np.where(weak[..., None], np.cross(a, np.array([0.0, 1.0, 0.0])), ortho)
        flip = normalize(np.concatenate([np.zeros_like(d), ortho], axis=-1))
        rest = normalize(np.concatenate([1.0 - d, np.cross(-a, b)], axis=-1))
        q = np.where(anti[..., None], multiply(rest, flip), q)
    return normalize(q)
