"""Offline smoothing (method ``"two-stage-ekf-offline"``): forward filter, backward filter, fusion.

A two-filter smoother over the project's two-stage EKF:

1. the forward filter runs over the recording and keeps, per sample, its estimate ``q_f`` and
   the attitude block ``P_f`` of its covariance (earth-frame error, 3×3);
2. a backward filter runs over the time-reversed recording (gyro negated, so the same
   kinematics integrate backwards in time), started from the forward filter's final state
   (orientation, negated bias, covariance) so both share one heading even without a
   magnetometer; it keeps ``q_b`` and ``P_b``;
3. per sample the two are fused with the usual information weighting of two independent
   estimates: ``δ = log(q_b ⊗ q_f*)`` (earth-frame rotation vector),
   ``q_s = exp(P_f (P_f + P_b)⁻¹ δ) ⊗ q_f``.

Acausal by nature: it needs the whole recording.  Never imports the server or the API.
"""

from __future__ import annotations

import numpy as np

from estimators import quaternion as quat
from estimators.bank import FilterBank

__all__ = ["smooth"]


def _run(bank: FilterBank, gyr, acc, mag) -> tuple[np.ndarray, np.ndarray]:
    n = len(gyr)
    q_out = np.empty((n, 4))
    p_out = np.empty((n, 3, 3))
    idx = np.zeros(1, dtype=np.intp)
    nan_mag = np.full((1, 3), np.nan)
    for i in range(n):
        q_out[i] = bank.step(idx, gyr[i : i + 1], acc[i : i + 1], nan_mag if mag is None else mag[i : i + 1])[0]
        p_out[i] = bank.P[0, :3, :3]
    return q_out, p_out


def smooth(gyr, acc, mag, rate_hz: float, **params) -> np.ndarray:
    """Smoothed orientations ``(N,4)`` of a whole recording (see the module docstring)."""
    gyr = np.asarray(gyr, dtype=float)
    acc = np.asarray(acc, dtype=float)
    mag = None if mag is None else np.asarray(mag, dtype=float)
    n = len(gyr)
    if n == 0:
        return np.empty((0, 4))
    forward = FilterBank(rate_hz, 1, **params)
    q_f, p_f = _run(forward, gyr, acc, mag)
    if not forward.initialized[0]:
        return q_f  # no valid sample at all: nothing to smooth

    backward = FilterBank(rate_hz, 1, **params)
    # start the backward pass from the forward filter's end state: same orientation, the bias
    # seen through negated gyro readings is −δ, the covariance carries over (bias block kept)
    for name in FilterBank._STATE:
        getattr(backward, name)[0] = getattr(forward, name)[0]
    backward.bias[0] = -forward.bias[0]
    backward.P[0, :3, 3:] *= -1.0
    backward.P[0, 3:, :3] *= -1.0
    backward.gyr_lp[0] = -forward.gyr_lp[0]
    rev = slice(None, None, -1)
    q_b, p_b = _run(backward, -gyr[rev], acc[rev], None if mag is None else mag[rev])
    q_b, p_b = q_b[rev], p_b[rev]

    delta = quat.log_map(quat.multiply(q_b, quat.conjugate(q_f)))
    total = p_f + p_b
    # W = P_f (P_f + P_b)^-1, applied to δ: solve (P_f + P_b)ᵀ y = δ, then W δ = P_f y
    # (both are symmetric, so Wδ = P_f (P_f+P_b)^-1 δ)
    y = np.linalg.solve(total + 1e-15 * np.eye(3), delta[..., None])[..., 0]
    correction = np.einsum("nij,nj->ni", p_f, y)
    q_s = quat.normalize(quat.multiply(quat.exp_map(correction), q_f))
    return q_s
