"""The seed paper's AKF exactly as published, and the DKF it is compared against.

Wang Jun et al., "Orientation Estimation Algorithm for Motion Based on Multi-Sensor", 2015 (the
two-stage EKF paper this project started from).  State: the quaternion q = [q0, q1, q2, q3] (eq. 2) itself — a 4-state EKF.

- Time update (eqs. 9-13): ``q⁻ = (I + ½·Ω(ω̂)·Δt)·q`` with Ω of eq. (11), ω̂ = ω − δ (eq. 12) and
  A = I + ½·Ω·Δt (eq. 13); ``P⁻ = A P Aᵀ + Q`` with Q = σ_ω²·(Δt/2)²·Ξ(q)Ξ(q)ᵀ, Ξ(q) the 4×3
  matrix with ``q ⊗ [0, ω] = Ξ(q)·ω``.
- Stage 1, accelerometer (eqs. 14, 15, 17-20): ``h1(q) = T_n^s(q)·[0, 0, 1]`` on the normalised
  accelerometer, Jacobian H1 exactly as printed in eq. (15); the adaptive covariance of eq. (17),
  with the floor the paper needs at rest: ``R1 = (σ_a² + k_a·|‖a‖ − g|)·I``; gain eq. (19); the
  correction of eq. (20) with its q3 component set to 0 (stage 1 corrects roll and pitch only).
- Stage 2, magnetometer (eq. 16): ``h2(q) = T_n^s(q)·[0, 1, 0]`` (ENU: y is magnetic north) on the
  tilt-compensated field direction (the measured field's horizontal part, expressed back in the
  sensor frame with the stage-1 estimate), so the stage measures heading only; the correction's
  q1 and q2 components are set to 0.  The printed H2 has a sign typo in its second row (the
  derivative of ``q0² − q1² + q2² − q3²`` by q2 is ``+2q2``); we use the derived Jacobian,
  ``tests/estimators/test_paper.py`` checks both Jacobians against finite differences.
- Gyro bias δ: the paper uses the usual static compensation (abstract: 实践中一般采用静态补偿);
  here the mean gyro reading over the first rest window (sensor still for ``rest_time``) is taken
  causally and subtracted from then on.

``k_a = 0`` gives the DKF of Sabatelli et al. (IEEE TIM 62(3), 2013): the same two-stage
structure with a fixed accelerometer covariance.  Noise figures are per sample at 100 Hz and
scaled with Δt (see ``estimators.params``).  This module never imports the server or the API.
"""

from __future__ import annotations

import math

import numpy as np

from estimators import quaternion as quat
from estimators.common import ACC_RANGE, GYR_RANGE, MAX_DT, MIN_DT, NOMINAL_DT, initial_orientation
from estimators.frames import GRAVITY
from estimators.params import PaperParams

__all__ = ["PaperAKF", "h1", "H1", "h2", "H2", "omega_matrix"]


def omega_matrix(w: np.ndarray) -> np.ndarray:
    """Ω(ω) of eq. (11): ``q ⊗ [0, ω] = Ω(ω)·q``."""
    wx, wy, wz = w
    return np.array(
        [
            [0.0, -wx, -wy, -wz],
            [wx, 0.0, wz, -wy],
            [wy, -wz, 0.0, wx],
            [wz, wy, -wx, 0.0],
        ]
    )


def xi_matrix(q: np.ndarray) -> np.ndarray:
    """Ξ(q), 4×3, with ``q ⊗ [0, ω] = Ξ(q)·ω`` (maps gyro noise into quaternion space)."""
    w, x, y, z = q
    return np.array([[-x, -y, -z], [w, -z, y], [z, w, -x], [-y, x, w]])


def h1(q: np.ndarray) -> np.ndarray:
    """Eq. (14) with g normalised: gravity direction in the sensor frame, ``T_n^s(q)·[0, 0, 1]``."""
    q0, q1, q2, q3 = q
    return np.array([2 * (q1 * q3 - q0 * q2), 2 * (q2 * q3 + q0 * q1), q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3])


def H1(q: np.ndarray) -> np.ndarray:
    """Eq. (15), as printed."""
    q0, q1, q2, q3 = q
    return 2.0 * np.array([[-q2, q3, -q0, q1], [q1, q0, q3, q2], [q0, -q1, -q2, q3]])


def h2(q: np.ndarray) -> np.ndarray:
    """Magnetic north direction in the sensor frame, ``T_n^s(q)·[0, 1, 0]``."""
    q0, q1, q2, q3 = q
    return np.array([2 * (q1 * q2 + q0 * q3), q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3, 2 * (q2 * q3 - q0 * q1)])


def H2(q: np.ndarray) -> np.ndarray:
    """Jacobian of :func:`h2`, derived (eq. 16 with the sign of its second row's q2 entry fixed)."""
    q0, q1, q2, q3 = q
    return 2.0 * np.array([[q3, q2, q1, q0], [q0, -q1, q2, -q3], [-q1, -q0, q3, q2]])


class PaperAKF:
    """The published two-stage AKF (``k_a > 0``) or the DKF (``acc_adapt=0``); one sample per update."""

    def __init__(self, rate_hz: float, params: PaperParams | None = None, **overrides):
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
        self.params = (params or PaperParams()).replace(**overrides)
        self.rate_hz = float(rate_hz)
        self.reset()

    def reset(self) -> None:
        self.q = quat.identity()
        self.P = np.eye(4) * 0.01
        self.bias = np.zeros(3)
        self.initialized = False
        self.skipped = 0
        # static compensation: rest detector and the gyro mean over the first rest window
        self._gyr_lp = np.zeros(3)
        self._acc_lp = np.zeros(3)
        self._rest_t = 0.0
        self._bias_sum = np.zeros(3)
        self._bias_n = 0
        self.bias_fixed = not self.params.static_bias

    def _static_compensation(self, gyr: np.ndarray, acc: np.ndarray, dt: float) -> None:
        p = self.params
        a = dt / (p.rest_lp_tau + dt)
        self._gyr_lp += a * (gyr - self._gyr_lp)
        self._acc_lp += a * (acc - self._acc_lp)
        still = (
            np.linalg.norm(gyr - self._gyr_lp) < p.rest_gyr
            and np.linalg.norm(self._gyr_lp) < p.rest_gyr_max
            and np.linalg.norm(acc - self._acc_lp) < p.rest_acc
        )
        self._rest_t = self._rest_t + dt if still else 0.0
        if self._rest_t >= p.rest_time:
            self._bias_sum += gyr
            self._bias_n += 1
        if self._bias_n and (not still or self._bias_n * dt >= 5.0):
            self.bias = self._bias_sum / self._bias_n
            self.bias_fixed = True

    def update(self, gyr, acc, mag=None, dt: float | None = None) -> np.ndarray:
        gyr = np.asarray(gyr, dtype=float)
        acc = np.asarray(acc, dtype=float)
        dt = 1.0 / self.rate_hz if dt is None else float(dt)
        an = float(np.linalg.norm(acc))
        gn = float(np.linalg.norm(gyr))
        if not (math.isfinite(an) and math.isfinite(gn) and 1e-6 < an <= ACC_RANGE and gn <= GYR_RANGE
                and math.isfinite(dt) and MIN_DT <= dt <= MAX_DT):
            self.skipped += 1
            return self.q.copy()
        m = None
        if mag is not None:
            m = np.asarray(mag, dtype=float)
            if not (np.all(np.isfinite(m)) and np.linalg.norm(m) > 1e-6):
                m = None
        if not self.initialized:
            q0, _ = initial_orientation(acc[None], None if m is None else m[None])
            self.q = q0[0]
            self.initialized = True
            self._acc_lp = acc.copy()
            return self.q.copy()
        p = self.params
        if not self.bias_fixed:
            self._static_compensation(gyr, acc, dt)
        scale_meas = NOMINAL_DT / dt

        # time update, eqs. (10)-(13)
        A = np.eye(4) + 0.5 * omega_matrix(gyr - self.bias) * dt
        q = A @ self.q
        q /= np.linalg.norm(q)
        Xi = xi_matrix(q)
        # σ_ω is per 100 Hz sample: density² = σ_ω²·Δt_nom, so Q = σ_ω²·Δt_nom·Δt/4·ΞΞᵀ
        Q = (p.gyr_noise**2 * NOMINAL_DT * dt / 4.0) * (Xi @ Xi.T)
        P = A @ self.P @ A.T + Q

        # stage 1: accelerometer, eqs. (14), (15), (17), (19), (20)
        a = acc / an
        H = H1(q)
        R1 = (p.acc_noise**2 + p.acc_adapt * abs(an - GRAVITY)) * scale_meas * np.eye(3)
        K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R1)
        K[3, :] = 0.0  # stage 1 corrects q0..q2 only
        q = q + K @ (a - h1(q))
        P = (np.eye(4) - K @ H) @ P
        q /= np.linalg.norm(q)

        # stage 2: magnetometer, eq. (16), heading only
        if m is not None:
            m_e = quat.rotate(q, m)
            horiz = math.hypot(m_e[0], m_e[1])
            if horiz > 1e-9:
                north_s = quat.rotate(quat.conjugate(q), np.array([m_e[0], m_e[1], 0.0]) / horiz)
                H = H2(q)
                R2 = p.mag_noise**2 * scale_meas * np.eye(3)
                K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R2)
                K[1:3, :] = 0.0  # stage 2 corrects q0 and q3 only
                q = q + K @ (north_s - h2(q))
                P = (np.eye(4) - K @ H) @ P
                q /= np.linalg.norm(q)
        self.P = 0.5 * (P + P.T)
        self.q = q
        return q.copy()
