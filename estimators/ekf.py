"""TwoStageEKF: the scalar reference of the project's two-stage extended Kalman filter.

The model is the seed paper's (Wang Jun et al. 2015, eqs. 5-20) written as an error-state
(multiplicative) EKF and completed with what the paper leaves out:

- Nominal state: orientation q (sensor-to-earth, [w,x,y,z]) and gyro bias δ (eq. 12).
  Error state x = [δθ (3, earth frame: q_true = exp(δθ) ⊗ q), δb (3, sensor frame)], covariance P.
- Time update (eqs. 5, 6, 9-13): ``q ← q ⊗ exp((ω − δ)·Δt)``;
  ``P ← F P Fᵀ + Q`` with ``F = [[I, −R(q)Δt], [0, I]]``, ``Q = diag(σ_θ² I, σ_b² I)``.
- Stage 1, accelerometer (eqs. 14, 17-20): the measured up direction rotated into the earth frame,
  ``u = R(q)·a/‖a‖``; its horizontal components are the innovation (``u_x ≈ −δθ_y``,
  ``u_y ≈ δθ_x``), H = [[0,−1,0,0,0,0],[1,0,0,0,0,0]].  The adaptive covariance is the paper's
  eq. (17) with a floor: ``R1 = σ_a² + k_a·|‖a‖ − g|``.  As in the paper, stage 1 corrects tilt
  only: the heading row of its gain is set to zero (eq. 20: "q3 set to 0").
- Stage 2, magnetometer (eq. 16): the heading of the measured field in the earth frame,
  ``ψ = atan2(m_e,x, m_e,y)`` (ENU, y = magnetic north) is the innovation of δθ_z; stage 2 corrects
  heading only (tilt rows of its gain zero).  Its covariance adapts to magnetic disturbance
  (the paper's future work): ``R2 = σ_m²·(1 + k_m·d²)`` with d the deviation of field norm and
  dip from a learned reference, in units of their tolerances; beyond ``mag_reject`` the stage is
  skipped, and a new field that stays consistent for ``mag_new_field_s`` becomes the reference.
- At rest (gyro and accelerometer steady for ``rest_time``) the gyro measures its bias:
  ``z = ω − δ``, H = [0, I].
- A gap without samples (a link dropout) is crossed by :meth:`TwoStageEKF.bridge`: the time
  update of a sensor that did not turn plus the process noise of the whole gap; orientation,
  bias and magnetic reference are kept.
- Health: ``State.at_rest``, ``acc_rejected``, ``mag_disturbed`` describe the last sample;
  ``heading_age`` counts the time since stage 2 (or the first sample) last set heading,
  ``heading_seen`` whether it ever did.
- Gains with zeroed rows are not optimal, so P is updated in Joseph form, which is valid for any
  gain: ``P ← (I − K hᵀ) P (I − K hᵀ)ᵀ + r K Kᵀ``; measurements are processed one scalar at a time.

Noise figures are per sample at 100 Hz and scaled with Δt (estimators.params).  This scalar
reference is written in plain Python floats for clarity and is one of the filter's two copies:
the other is the compiled kernel ``estimators/_kernel.c`` that ``estimators.bank.FilterBank``
runs, and tests hold the two to 1e-9.  Where the kernel is not available the bank runs one of
these per instance, on a :class:`State` loaded from and stored back into its arrays.  Never
imports the server or the API.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from estimators.common import (
    ACC_RANGE,
    CALM_AT_START,
    GYR_RANGE,
    INIT_HEADING_SIGMA_MAG,
    INIT_HEADING_SIGMA_NOMAG,
    INIT_TILT_SIGMA,
    MAX_DT,
    MIN_DT,
    NOMINAL_DT,
    butter2,
    initial_orientation,
)
from estimators.frames import GRAVITY
from estimators.params import Params
from estimators.quaternion import multiply_scalar as _qmul

__all__ = ["TwoStageEKF", "State"]


@dataclass
class State:
    """Everything that evolves with the samples; copy it to checkpoint, assign it to restore.

    Its fields are ``estimators.common.STATE_FIELDS``, in that order, and its defaults are the
    initial state: ``FilterBank`` builds its arrays (one row per instance) from them (tested)."""

    q: list = field(default_factory=lambda: [1.0, 0.0, 0.0, 0.0])
    bias: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    P: list = field(default_factory=lambda: [[0.0] * 6 for _ in range(6)])
    initialized: bool = False
    gyr_lp: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    acc_lp: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    acc_earth_lp: list = field(default_factory=lambda: [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    rest_t: float = 0.0
    mag_ref: list = field(default_factory=lambda: [0.0, 0.0])
    mag_ref_ok: bool = False
    mag_cand: list = field(default_factory=lambda: [0.0, 0.0])
    mag_cand_t: float = 0.0
    mag_cand_ok: bool = False
    mag_calm_t: float = 0.0
    skipped: int = 0
    mag_skipped: int = 0
    fused: int = 0
    at_rest: bool = False
    acc_rejected: bool = False
    mag_disturbed: bool = False
    heading_age: float = 0.0
    heading_seen: bool = False

    def copy(self) -> "State":
        return State(
            q=list(self.q), bias=list(self.bias), P=[list(r) for r in self.P],
            initialized=self.initialized, gyr_lp=list(self.gyr_lp), acc_lp=list(self.acc_lp),
            acc_earth_lp=[list(z) for z in self.acc_earth_lp],
            rest_t=self.rest_t, mag_ref=list(self.mag_ref), mag_ref_ok=self.mag_ref_ok,
            mag_cand=list(self.mag_cand), mag_cand_t=self.mag_cand_t, mag_cand_ok=self.mag_cand_ok,
            mag_calm_t=self.mag_calm_t, skipped=self.skipped,
            mag_skipped=self.mag_skipped, fused=self.fused, at_rest=self.at_rest,
            acc_rejected=self.acc_rejected, mag_disturbed=self.mag_disturbed,
            heading_age=self.heading_age, heading_seen=self.heading_seen,
        )


def _plain(value):
    """A bank array row as the plain Python value a :class:`State` field holds."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value.item() if isinstance(value, np.generic) else value


def _qexp(vx, vy, vz):
    theta = math.sqrt(vx * vx + vy * vy + vz * vz)
    if theta < 1e-6:
        k = 0.5 - theta * theta / 48.0
    else:
        k = math.sin(0.5 * theta) / theta
    return [math.cos(0.5 * theta), k * vx, k * vy, k * vz]


def _qnorm(q):
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not (n > 1e-12) or not math.isfinite(n):
        return [1.0, 0.0, 0.0, 0.0]
    return [q[0] / n, q[1] / n, q[2] / n, q[3] / n]


def _rotmat(q):
    w, x, y, z = q
    return [
        [w * w + x * x - y * y - z * z, 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), w * w - x * x + y * y - z * z, 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), w * w - x * x - y * y + z * z],
    ]


def _rotate(q, v):
    w, ux, uy, uz = q
    vx, vy, vz = v
    tx = 2.0 * (uy * vz - uz * vy)
    ty = 2.0 * (uz * vx - ux * vz)
    tz = 2.0 * (ux * vy - uy * vx)
    return [
        vx + w * tx + (uy * tz - uz * ty),
        vy + w * ty + (uz * tx - ux * tz),
        vz + w * tz + (ux * ty - uy * tx),
    ]


def _scalar_update(P, delta, i, sign, innovation, r, keep):
    """One scalar update with h = sign·e_i and the gain's rows masked by ``keep`` (entries 0 or 1).

    The Joseph form ``P' = (I − K h) P (I − K h)ᵀ + K r Kᵀ`` with ``K = keep ∘ P hᵀ / S`` and
    ``S = h P hᵀ + r`` expands, for such masks, to ``P'_ac = P_ac − P_ai P_ci / S``, except where
    ``keep_a = keep_c = 0`` (that entry stays): the same matrix in a third of the arithmetic.
    """
    Pi = [P[a][i] for a in range(6)]
    S = P[i][i] + r
    inv = 1.0 / S
    g = sign * inv
    nu = innovation - sign * delta[i]
    for a in range(6):
        delta[a] += ((g * Pi[a]) * keep[a]) * nu
    for a in range(6):
        va = Pi[a] * inv
        row = P[a]
        for c in range(6):
            if keep[a] or keep[c]:
                row[c] = row[c] - va * Pi[c]


def _propagate(P, G, qa, qb):
    """``F P Fᵀ + Q`` with ``F = [[I, G], [0, I]]`` and ``Q = diag(qa·I, qb·I)`` (a new matrix)."""
    A = [[P[i][j] for j in range(3)] for i in range(3)]
    B = [[P[i][3 + j] for j in range(3)] for i in range(3)]
    C = [[P[3 + i][3 + j] for j in range(3)] for i in range(3)]
    GC = [[sum(G[i][l] * C[l][j] for l in range(3)) for j in range(3)] for i in range(3)]
    GBt = [[sum(G[i][l] * B[j][l] for l in range(3)) for j in range(3)] for i in range(3)]
    GCGt = [[sum(GC[i][l] * G[j][l] for l in range(3)) for j in range(3)] for i in range(3)]
    Pn = [[0.0] * 6 for _ in range(6)]
    for i in range(3):
        for j in range(3):
            Pn[i][j] = A[i][j] + GBt[i][j] + GBt[j][i] + GCGt[i][j] + (qa if i == j else 0.0)
            bn = B[i][j] + GC[i][j]
            Pn[i][3 + j] = bn
            Pn[3 + j][i] = bn
            Pn[3 + i][3 + j] = C[i][j] + (qb if i == j else 0.0)
    return Pn


_KEEP_ALL = (1.0,) * 6

_COMPILED: dict = {}
"""The compiled backend of :class:`TwoStageEKF`: ``"bank"`` → ``(FilterBank, kernel_status)``,
handed over by :func:`use_compiled_bank` when ``estimators.bank`` is imported (``import
estimators`` imports it first).  This module never imports the bank: the bank falls back to this
reference, so the import points from the bank to here only (no import cycle)."""


def use_compiled_bank(bank_class, kernel_status) -> None:
    """Let ``TwoStageEKF(backend="auto"|"c")`` run as one ``bank_class`` instance on the kernel."""
    _COMPILED["bank"] = (bank_class, kernel_status)


class TwoStageEKF:
    """Online two-stage EKF: ``update(gyr, acc, mag=None, dt=None) -> q`` (see module docstring).

    ``backend="python"`` runs the plain-Python reference arithmetic of this module;
    ``"auto"`` (default) runs the same filter through the compiled kernel (one
    ``estimators.bank.FilterBank`` instance, ~20× faster; held to the reference to 1e-9 by the
    tests) when it is built, else the reference; ``"c"`` refuses to run without the kernel.
    ``state`` is the same :class:`State` record either way (a snapshot to read, or a value to
    assign to restore).
    """

    def __init__(self, rate_hz: float, params: Params | None = None, backend: str = "auto", **overrides):
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
        if backend not in ("auto", "python", "c"):
            raise ValueError(f"backend must be 'auto', 'python' or 'c', not {backend!r}")
        self.params = (params or Params()).replace(**overrides)
        self.rate_hz = float(rate_hz)
        self._bank = None
        if backend != "python":
            bank_class, kernel_status = _COMPILED.get("bank", (None, None))
            available, reason = kernel_status() if kernel_status else (False, "estimators.bank is not imported")
            if available:
                self._bank = bank_class(rate_hz, 1, params=self.params, backend="c")
                self._idx = np.zeros(1, dtype=np.intp)
                self._nan_mag = np.full((1, 3), np.nan)
            elif backend == "c":
                raise RuntimeError(f"compiled kernel unavailable: {reason}")
        self.backend = "python" if self._bank is None else "c"
        self._state = State()

    @property
    def state(self) -> State:
        if self._bank is None:
            return self._state
        b = self._bank
        return State(**{f: _plain(getattr(b, f)[0]) for f in State.__dataclass_fields__})

    @state.setter
    def state(self, value: State) -> None:
        if self._bank is None:
            self._state = value
            return
        for f in State.__dataclass_fields__:
            getattr(self._bank, f)[0] = getattr(value, f)

    def reset(self) -> None:
        if self._bank is None:
            self._state = State()
        else:
            self._bank.reset([0])

    @property
    def q(self) -> np.ndarray:
        return np.array(self._bank.q[0] if self._bank is not None else self._state.q)

    @property
    def bias(self) -> np.ndarray:
        return np.array(self._bank.bias[0] if self._bank is not None else self._state.bias)

    def update(self, gyr, acc, mag=None, dt: float | None = None) -> np.ndarray:
        """Fuse one sample; invalid samples are skipped and counted (``state.skipped``)."""
        if self._bank is not None:
            m = self._nan_mag if mag is None else np.asarray(mag, dtype=float).reshape(1, 3)
            return self._bank.step(self._idx, np.asarray(gyr, dtype=float).reshape(1, 3),
                                   np.asarray(acc, dtype=float).reshape(1, 3), m,
                                   None if dt is None else np.full(1, float(dt)))[0]
        return self._update_python(gyr, acc, mag, dt)

    def _update_python(self, gyr, acc, mag=None, dt: float | None = None) -> np.ndarray:
        s = self._state
        gx, gy, gz = (float(v) for v in gyr)
        ax, ay, az = (float(v) for v in acc)
        dt = 1.0 / self.rate_hz if dt is None else float(dt)
        gn = math.sqrt(gx * gx + gy * gy + gz * gz) if all(map(math.isfinite, (gx, gy, gz))) else math.inf
        an = math.sqrt(ax * ax + ay * ay + az * az) if all(map(math.isfinite, (ax, ay, az))) else math.inf
        if not (gn <= GYR_RANGE and 1e-6 < an <= ACC_RANGE and math.isfinite(dt) and MIN_DT <= dt <= MAX_DT):
            s.skipped += 1
            return np.array(s.q)
        m = None
        if mag is not None:
            mx, my, mz = (float(v) for v in mag)
            given = not (math.isnan(mx) and math.isnan(my) and math.isnan(mz))
            finite = all(map(math.isfinite, (mx, my, mz)))
            mn = math.sqrt(mx * mx + my * my + mz * mz) if finite else math.nan
            if finite and 1e-6 < mn < math.inf:
                m = (mx, my, mz)
            elif given:
                s.mag_skipped += 1
        s.fused += 1
        if not s.initialized:
            self._initialize((ax, ay, az), m)
        else:
            self._update((gx, gy, gz), (ax, ay, az), an, m, dt)
        return self._output((gx, gy, gz), dt)

    def _output(self, gyr, dt) -> np.ndarray:
        """The state carried forward by ``output_lead`` sample periods along the current rate."""
        s = self._state
        h = self.params.output_lead * dt
        rot = _qexp((gyr[0] - s.bias[0]) * h, (gyr[1] - s.bias[1]) * h, (gyr[2] - s.bias[2]) * h)
        return np.array(_qnorm(_qmul(s.q, rot)))

    def _initialize(self, acc, mag) -> None:
        s = self._state
        q0, has_heading = initial_orientation(np.array([acc]), None if mag is None else np.array([mag]))
        s.q = [float(v) for v in q0[0]]
        s.bias = [0.0, 0.0, 0.0]
        P = [[0.0] * 6 for _ in range(6)]
        P[0][0] = P[1][1] = INIT_TILT_SIGMA**2
        P[2][2] = (INIT_HEADING_SIGMA_MAG if has_heading[0] else INIT_HEADING_SIGMA_NOMAG) ** 2
        for i in (3, 4, 5):
            P[i][i] = self.params.bias_sigma0**2
        s.P = P
        s.initialized = True
        s.gyr_lp = [0.0, 0.0, 0.0]
        s.acc_lp = list(acc)
        b0, _, b2, _, a2 = (float(c) for c in butter2(self.params.acc_tau, 1.0 / self.rate_hz))
        x0 = _rotate(s.q, acc)  # the low-pass starts at steady state on the first sample
        s.acc_earth_lp = [[(1.0 - b0) * v for v in x0], [(b2 - a2) * v for v in x0]]
        s.mag_calm_t = CALM_AT_START
        s.heading_age = 0.0
        s.heading_seen = bool(has_heading[0])

    def bridge(self, gap_s: float) -> None:
        """Carry the state across ``gap_s`` seconds without samples (a link dropout).

        Orientation, bias, magnetic reference and low-pass states are kept; the covariance takes
        the time update of a sensor that did not turn (``F`` with ``ω − δ = 0``) and the process
        noise of the whole gap, so the next measurements weigh more.  The rest detector starts
        again and ``heading_age`` grows by the gap.  A gap up to ``MAX_DT`` needs no bridge (the
        next sample's ``dt`` covers it); an uninitialised filter or a gap that is not a positive
        finite number is left alone.
        """
        if self._bank is not None:
            self._bank.bridge([0], gap_s)
            return
        s = self._state
        gap = float(gap_s)
        if not (s.initialized and math.isfinite(gap) and gap > 0.0):
            return
        p = self.params
        R = _rotmat(s.q)
        G = [[-R[i][j] * gap for j in range(3)] for i in range(3)]
        scale = gap / NOMINAL_DT
        s.P = _propagate(s.P, G, p.gyr_noise**2 * scale, p.bias_walk**2 * scale if p.estimate_bias else 0.0)
        s.rest_t = 0.0
        s.at_rest = False
        s.heading_age += gap

    def _update(self, gyr, acc, an, mag, dt) -> None:
        s = self._state
        p = self.params
        scale_proc = dt / NOMINAL_DT
        scale_meas = NOMINAL_DT / dt
        bias_keep = 1.0 if p.estimate_bias else 0.0

        # rest detector
        alpha = dt / (p.rest_lp_tau + dt)
        gyr_lp = [s.gyr_lp[j] + alpha * (gyr[j] - s.gyr_lp[j]) for j in range(3)]
        acc_lp = [s.acc_lp[j] + alpha * (acc[j] - s.acc_lp[j]) for j in range(3)]
        dg = math.sqrt(sum((gyr[j] - gyr_lp[j]) ** 2 for j in range(3)))
        da = math.sqrt(sum((acc[j] - acc_lp[j]) ** 2 for j in range(3)))
        glp = math.sqrt(gyr_lp[0] * gyr_lp[0] + gyr_lp[1] * gyr_lp[1] + gyr_lp[2] * gyr_lp[2])
        still = dg < p.rest_gyr and glp < p.rest_gyr_max and da < p.rest_acc
        rest_t = s.rest_t + dt if still else 0.0
        at_rest = rest_t >= p.rest_time

        # time update, eqs. (10)-(13)
        q = s.q
        b = s.bias
        R = _rotmat(q)
        q = _qmul(q, _qexp((gyr[0] - b[0]) * dt, (gyr[1] - b[1]) * dt, (gyr[2] - b[2]) * dt))
        G = [[-R[i][j] * dt for j in range(3)] for i in range(3)]
        P = _propagate(s.P, G, p.gyr_noise**2 * scale_proc, p.bias_walk**2 * scale_proc if p.estimate_bias else 0.0)

        # stage 1: accelerometer, tilt only, on the earth-frame low-pass of the specific force
        # (2nd-order Butterworth, direct form II transposed; its states z1, z2 follow corrections)
        b0, b1, b2, a1, a2 = (float(c) for c in butter2(p.acc_tau, dt))
        x = _rotate(q, acc)
        z1, z2 = s.acc_earth_lp
        y = [b0 * x[j] + z1[j] for j in range(3)]
        acc_e = [[b1 * x[j] - a1 * y[j] + z2[j] for j in range(3)], [b2 * x[j] - a2 * y[j] for j in range(3)]]
        ny = math.sqrt(y[0] ** 2 + y[1] ** 2 + y[2] ** 2)
        up_e = [y[0] / ny, y[1] / ny, y[2] / ny]
        dev = abs(ny - GRAVITY)  # eq. (17) on the low-passed specific force
        use_acc = dev <= p.acc_reject
        if use_acc:
            r1 = (p.acc_noise**2 + p.acc_adapt * dev) * scale_meas
            keep1 = (1.0, 1.0, 0.0, bias_keep, bias_keep, bias_keep)
            delta = [0.0] * 6
            _scalar_update(P, delta, 1, -1.0, up_e[0], r1, keep1)
            _scalar_update(P, delta, 0, 1.0, up_e[1], r1, keep1)
            rot = _qexp(delta[0], delta[1], delta[2])
            q = _qnorm(_qmul(rot, q))
            acc_e = [_rotate(rot, z) for z in acc_e]
            b = [b[j] + delta[3 + j] for j in range(3)]

        # stage 2: magnetometer, heading only, adaptive R2
        disturbed = False
        accept = False
        use_mag = False
        ref = list(s.mag_ref)
        ref_ok = s.mag_ref_ok
        cand = list(s.mag_cand)
        cand_t = s.mag_cand_t
        cand_ok = False
        calm_t = s.mag_calm_t
        mag_ok = mag is not None
        if mag_ok:
            mn = math.sqrt(mag[0] ** 2 + mag[1] ** 2 + mag[2] ** 2)
            m_e = _rotate(q, mag)
            horiz = math.hypot(m_e[0], m_e[1])
            mag_ok = horiz > 1e-6 * max(mn, 1e-12)
        if mag_ok:
            dip = math.asin(min(1.0, max(-1.0, m_e[2] / mn)))
            meas = (mn, dip)
            if not ref_ok:
                ref = [mn, dip]
                ref_ok = True
            ref_norm = max(ref[0], 1e-9)
            d2 = ((mn - ref[0]) / (ref_norm * p.mag_norm_tol)) ** 2 + ((dip - ref[1]) / p.mag_dip_tol) ** 2
            calm = d2 <= p.mag_reject**2
            disturbed = not calm
            calm_t = calm_t + dt if calm else 0.0
            use_mag = calm and calm_t >= p.mag_settle_s
            beta = dt / (p.mag_ref_tau + dt)
            if use_mag:
                ref = [ref[j] + beta * (meas[j] - ref[j]) for j in range(2)]
            if disturbed:
                cand_norm = max(cand[0], 1e-9)
                cand_d2 = ((mn - cand[0]) / (cand_norm * p.mag_norm_tol)) ** 2 + ((dip - cand[1]) / p.mag_dip_tol) ** 2
                if s.mag_cand_ok and cand_d2 <= p.mag_reject**2:
                    cand = [cand[j] + beta * (meas[j] - cand[j]) for j in range(2)]
                    wn = math.sqrt(sum((gyr[j] - b[j]) ** 2 for j in range(3)))
                    if wn >= p.mag_new_min_gyr:
                        cand_t = cand_t + dt
                else:
                    cand = [mn, dip]
                    cand_t = 0.0
                cand_ok = True
                if cand_t >= p.mag_new_field_s:
                    cand_ok = False
                    accept = True
                    ref = list(cand)
                    use_mag = True
                    cand_t = 0.0
            else:
                cand_t = 0.0
            if use_mag:
                r2 = p.mag_noise**2 * (1.0 + p.mag_adapt * (0.0 if accept else d2)) * scale_meas
                keep2 = (0.0, 0.0, 1.0, bias_keep, bias_keep, bias_keep)
                delta = [0.0] * 6
                _scalar_update(P, delta, 2, 1.0, math.atan2(m_e[0], m_e[1]), r2, keep2)
                rot = _qexp(delta[0], delta[1], delta[2])
                q = _qnorm(_qmul(rot, q))
                acc_e = [_rotate(rot, z) for z in acc_e]
                b = [b[j] + delta[3 + j] for j in range(3)]
        else:
            cand_t = 0.0

        # bias measurement at rest
        if p.estimate_bias and at_rest:
            rr = p.rest_bias_noise**2 * scale_meas
            delta = [0.0] * 6
            innov = [gyr[j] - b[j] for j in range(3)]
            for j in range(3):
                _scalar_update(P, delta, 3 + j, 1.0, innov[j], rr, _KEEP_ALL)
            rot = _qexp(delta[0], delta[1], delta[2])
            q = _qnorm(_qmul(rot, q))
            acc_e = [_rotate(rot, z) for z in acc_e]
            b = [b[j] + delta[3 + j] for j in range(3)]

        for i in range(6):
            for j in range(i + 1, 6):
                v = 0.5 * (P[i][j] + P[j][i])
                P[i][j] = v
                P[j][i] = v
        s.q = q
        s.bias = b
        s.P = P
        s.gyr_lp = gyr_lp
        s.acc_lp = acc_lp
        s.acc_earth_lp = acc_e
        s.rest_t = rest_t
        s.at_rest = at_rest
        s.acc_rejected = not use_acc
        s.mag_disturbed = disturbed and not accept
        s.mag_ref = ref
        s.mag_ref_ok = ref_ok
        s.mag_cand = cand
        s.mag_cand_t = cand_t
        s.mag_cand_ok = cand_ok
        s.mag_calm_t = p.mag_settle_s if accept else calm_t
        s.heading_age = 0.0 if use_mag else s.heading_age + dt
        s.heading_seen = s.heading_seen or use_mag
