"""Parameters of the two-stage EKF family: what a user tunes, with unit, meaning and default.

Three records, after the layout of VQF (Laidig & Seel 2023): :class:`Params` (what a user sets), the
coefficients derived from params and the sample time (computed in the filters), and the state
(what evolves with every sample; see ``estimators.ekf.State``).

Noise figures are *per sample at 100 Hz* and scaled with the sample time inside the filter, so
one parameter set behaves the same at 100 Hz and at BROAD's 285.7 Hz: a process variance is
multiplied by ``dt / 0.01`` and a measurement variance by ``0.01 / dt``.

This module holds values only; it never imports the server or the API.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any


class _Record:
    """What both parameter records share: checked replacement and the field names."""

    def replace(self, **changes: Any):
        unknown = set(changes) - set(self.names())
        if unknown:
            raise TypeError(f"unknown filter parameter(s): {sorted(unknown)}; known: {sorted(self.names())}")
        return replace(self, **changes)

    @classmethod
    def names(cls) -> list[str]:
        return [f.name for f in fields(cls)]


@dataclass(frozen=True)
class Params(_Record):
    """Tuning of the project's two-stage error-state EKF (method ``"two-stage-ekf"``).

    Defaults are the ones tuned on the ten shared BROAD trials (docs/accuracy.md).
    """

    # --- time update (gyroscope, eqs. 5-13 of the seed paper) ---
    gyr_noise: float = 0.0011
    """σ of the attitude process noise per 100 Hz sample, rad (gyro noise × dt plus model error)."""
    bias_walk: float = 1.5e-5
    """σ of the gyro-bias random walk per 100 Hz sample, rad/s."""
    bias_sigma0: float = 0.01
    """initial σ of the gyro bias, rad/s (≈ 0.6 °/s)."""
    estimate_bias: bool = True
    """keep the gyro bias δ of eq. 12 as EKF states (False: the bias stays at its initial value)."""

    # --- stage 1: accelerometer, tilt only (eqs. 14-20) ---
    acc_tau: float = 3.0
    """time constant (s) of the low-pass through which stage 1 sees gravity, in the earth frame:
    linear accelerations of a bounded-velocity movement average out there (0: raw samples)."""
    acc_noise: float = 0.02
    """σ of the gravity-direction measurement per 100 Hz sample, rad (≈ unit-vector components)."""
    acc_adapt: float = 0.01
    """k_a of eq. 17: variance added per m/s² of |‖a‖ − g|, rad² per (m/s²)."""
    acc_reject: float = 3.0
    """|‖a‖ − g| above this (m/s²) skips the accelerometer stage for that sample."""

    # --- stage 2: magnetometer, heading only (eq. 16) ---
    mag_noise: float = 0.8
    """σ of the heading measurement per 100 Hz sample, rad."""
    mag_norm_tol: float = 0.1
    """relative deviation of ‖m‖ from the learned reference that counts as one unit of disturbance."""
    mag_dip_tol: float = 0.17
    """deviation of the dip angle from the learned reference (rad) that counts as one unit of disturbance."""
    mag_adapt: float = 16.0
    """heading variance grows by this factor per squared unit of disturbance (adaptive R2)."""
    mag_reject: float = 3.0
    """a disturbance above this many units skips the magnetometer stage."""
    mag_settle_s: float = 1.0
    """after a disturbance the field must look undisturbed this long (s) before it is fused again:
    a disturbed field passes the norm/dip test now and then by chance."""
    mag_ref_tau: float = 20.0
    """time constant (s) with which the field reference follows undisturbed measurements."""
    mag_new_field_s: float = 20.0
    """a new field that stays consistent (norm and dip) while the sensor turns for this long (s)
    is accepted as the reference."""
    mag_new_min_gyr: float = 0.35
    """rad/s (≈ 20 °/s): only time spent turning at least this fast counts towards a new field —
    a field that stays consistent while the sensor is still proves nothing."""

    # --- rest detection and gyro-bias update at rest ---
    rest_gyr: float = 0.035
    """max deviation of the gyro from its low-pass (rad/s) for rest (≈ 2 °/s)."""
    rest_gyr_max: float = 0.1
    """max norm (rad/s, ≈ 5.7 °/s) of the low-passed gyro for rest: larger than any plausible
    gyro bias, so a steady turn (a turntable) is never taken for rest and absorbed as bias."""
    rest_acc: float = 0.5
    """max deviation of the accelerometer from its low-pass (m/s²) for rest."""
    rest_time: float = 1.5
    """time (s) the sensor must be still before it counts as at rest."""
    rest_lp_tau: float = 0.5
    """time constant (s) of the low-pass filters of the rest detector."""
    rest_bias_noise: float = 0.003
    """σ of the bias measurement at rest per 100 Hz sample, rad/s."""

    # --- output timing ---
    output_lead: float = 0.5
    """the estimate is reported carried forward by this many sample periods along the current
    rate, ``q_out = q ⊗ exp((ω − δ)·lead·Δt)`` (the state itself is not changed). Integrating
    sample i over (t_{i−1}, t_i] leaves the estimate about half a period behind the sensor's
    true orientation at t_i on BROAD's IMU (measured: 0.5 periods minimises the error; 0 and 1.5
    are equally worse). Set 0 for a sensor whose rate samples describe the period before them."""



@dataclass(frozen=True)
class PaperParams(_Record):
    """Tuning of the seed paper's quaternion-state AKF (method ``"paper"``) and DKF (``"dkf"``)."""

    gyr_noise: float = 0.01
    """σ_ω of eq. 7 per 100 Hz sample, rad/s; Q = σ_ω²·(Δt/2)²·Ξ Ξᵀ."""
    acc_noise: float = 0.02
    """σ_a: floor of R1 (normalised accelerometer units) so R1 is not singular at rest."""
    acc_adapt: float = 0.1
    """k_a of eq. 17 (per m/s² of |‖a‖ − g|); 0 gives the DKF of Sabatelli et al. 2013."""
    mag_noise: float = 0.2
    """σ_m of eq. 7 (normalised magnetometer units)."""
    static_bias: bool = True
    """static compensation: subtract the gyro mean of the first rest window (abstract of the paper)."""
    rest_gyr: float = 0.035
    rest_gyr_max: float = 0.1
    rest_acc: float = 0.5
    rest_time: float = 1.5
    rest_lp_tau: float = 0.5

