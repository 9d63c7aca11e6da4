"""What the two copies of the two-stage EKF share — the scalar reference (``estimators.ekf``)
and the compiled kernel (``estimators/_kernel.c``, run by ``estimators.bank``): the state
layout, the parameter layout of the kernel, the sensor ranges, the initial covariance, the
Butterworth coefficients and the initial orientation.

The range checks (``ACC_RANGE``, ``GYR_RANGE``, ``MIN_DT``, ``MAX_DT``) and the noise scaling
(``NOMINAL_DT``) hold for the seed paper's filters (``estimators.paper``) too.  This module is
the one definition: the kernel repeats these numbers as ``#define``s and lists the state and
parameter names in its enums and in ``bodycap_kernel_layout()``, and
``tests/estimators/test_layout.py`` parses ``_kernel.c`` and holds all of them to the values
here (and :data:`FLOAT_PARAMS` to the float fields of ``Params``, :data:`STATE_FIELDS` to the
fields of ``ekf.State``); ``estimators.bank`` also compares the names the built kernel reports
before it uses it.

This module never imports the server or the API.
"""

from __future__ import annotations

import numpy as np

from estimators import quaternion as quat
from estimators.frames import GRAVITY

__all__ = [
    "ACC_RANGE", "GYR_RANGE", "MAX_DT", "MIN_DT", "NOMINAL_DT", "INIT_TILT_SIGMA", "INIT_HEADING_SIGMA_MAG",
    "INIT_HEADING_SIGMA_NOMAG", "CALM_AT_START", "STATE_FIELDS", "FLOAT_PARAMS", "butter2", "initial_orientation",
]

ACC_RANGE = 16.0 * GRAVITY  # m/s²; samples beyond are invalid (sensor range)
GYR_RANGE = 35.0  # rad/s; samples beyond are invalid (sensor range)
MAX_DT = 1.0  # s; a gap longer than this cannot be integrated and the sample is skipped
MIN_DT = 1e-6  # s; a shorter step (a repeated or denormal time stamp) is skipped: no sensor samples at 1 MHz
NOMINAL_DT = 0.01  # s; noise parameters are given per sample at this sample time

INIT_TILT_SIGMA = 0.05  # rad: σ of the tilt taken from the first accelerometer sample
INIT_HEADING_SIGMA_MAG = 0.1  # rad: σ of the heading taken from the first magnetometer sample
INIT_HEADING_SIGMA_NOMAG = np.pi  # rad: heading unknown until a magnetometer sample arrives
CALM_AT_START = 1e9  # s: the field is trusted from the start (it defines the reference)

STATE_FIELDS = (
    "q", "bias", "P", "initialized", "gyr_lp", "acc_lp", "acc_earth_lp", "rest_t", "mag_ref",
    "mag_ref_ok", "mag_cand", "mag_cand_t", "mag_cand_ok", "mag_calm_t", "skipped", "mag_skipped", "fused", "at_rest",
    "acc_rejected", "mag_disturbed", "heading_age", "heading_seen",
)
"""Everything that evolves with the samples: the fields of ``ekf.State`` (whose defaults are the
initial state), the bank's arrays and the kernel's state pointers, in this order.

The flags ``at_rest``, ``acc_rejected``, ``mag_disturbed`` describe the last fused sample;
``heading_age`` is the filter time (s) since the magnetometer last corrected heading (since the
first sample while it never has), ``heading_seen`` whether it ever has (at the first sample or
by stage 2): together with ``bias`` and the trace of ``P`` they are the filter's health."""

FLOAT_PARAMS = (
    "gyr_noise", "bias_walk", "bias_sigma0", "acc_noise", "acc_adapt", "acc_reject",
    "mag_noise", "mag_norm_tol", "acc_tau", "mag_dip_tol", "mag_adapt", "mag_reject", "mag_ref_tau",
    "mag_new_field_s", "mag_new_min_gyr", "mag_settle_s", "rest_gyr", "rest_gyr_max", "rest_acc", "rest_time",
    "rest_lp_tau", "rest_bias_noise", "output_lead",
)
"""The float parameters of ``Params`` in the order of the kernel's parameter pointers: the ones
the bank takes per instance and hands to the kernel."""


def butter2(tau, dt):
    """Coefficients ``(b0, b1, b2, a1, a2)`` of a 2nd-order Butterworth low-pass (bilinear transform).

    Cutoff ``f_c = √2 / (2π·tau)`` (so a step settles like a first-order filter of time constant
    ``tau``); ``tau <= 0`` gives a pass-through.  Vectorised over ``tau`` and ``dt``.
    """
    tau = np.asarray(tau, dtype=float)
    dt = np.asarray(dt, dtype=float)
    through = tau <= 0.0
    fc = np.sqrt(2.0) / (2.0 * np.pi * np.where(through, 1.0, tau))
    k = np.tan(np.pi * np.minimum(fc * dt, 0.45))
    norm = 1.0 / (1.0 + np.sqrt(2.0) * k + k * k)
    b0 = np.where(through, 1.0, k * k * norm)
    a1 = np.where(through, 0.0, 2.0 * (k * k - 1.0) * norm)
    a2 = np.where(through, 0.0, (1.0 - np.sqrt(2.0) * k + k * k) * norm)
    b1 = np.where(through, 0.0, 2.0 * b0)
    b2 = np.where(through, 0.0, b0)
    return b0, b1, b2, a1, a2


def initial_orientation(acc: np.ndarray, mag: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Orientation from one accelerometer (and magnetometer) sample, vectorised over rows.

    Returns ``(q, has_heading)``: tilt from gravity, heading from the horizontal part of the
    field when a valid ``mag`` row is given (ENU: y points to magnetic north), else heading 0.
    """
    acc = np.atleast_2d(acc)
    up = acc / np.linalg.norm(acc, axis=-1, keepdims=True)
    # rotation taking the measured up direction (sensor frame) to earth z
    q_tilt = quat.from_two_vectors(up, np.broadcast_to([0.0, 0.0, 1.0], up.shape))
    has_heading = np.zeros(len(acc), dtype=bool)
    if mag is None:
        return q_tilt, has_heading
    mag = np.atleast_2d(mag)
    finite = np.all(np.isfinite(mag), axis=1)
    m_e = quat.rotate(q_tilt, np.where(finite[:, None], mag, 0.0))
    horiz = np.hypot(m_e[:, 0], m_e[:, 1])
    ok = finite & (horiz > 1e-9)
    # heading error of the tilt-only estimate, corrected by a rotation about earth z
    psi = np.where(ok, np.arctan2(m_e[:, 0], m_e[:, 1]), 0.0)
    q_yaw = quat.from_axis_angle(np.broadcast_to([0.0, 0.0, 1.0], m_e.shape), psi)
    return quat.normalize(quat.multiply(q_yaw, q_tilt)), ok
