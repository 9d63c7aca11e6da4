"""Offline smoothing (method ``"two-stage-ekf-offline"``): a fixed-interval Rauch–Tung–Striebel
smoother over the error state of the two-stage EKF, run in both directions of time.

1. **Forward pass.**  The causal filter (``FilterBank.run``, one kernel call) runs over the
   recording and records per sample its a-posteriori nominal state ``x̂_k|k`` (orientation
   ``q_k``, gyro bias ``b_k``) and its whole error covariance ``P_k|k`` (6×6: earth-frame attitude
   error ``δθ`` and bias error ``δb``).
2. **Linearisation, per sample** (numpy, no Python per sample), exactly as the filter's time
   update (``estimators.ekf``): the transition of the error state from k−1 to k,
   ``F_k = [[I, −R(q_{k−1})Δt], [0, I]]``; the a-priori covariance
   ``P_k|k−1 = F_k P_k−1|k−1 F_kᵀ + Q``; the a-priori nominal state
   ``q_k|k−1 = q_{k−1} ⊗ exp((ω_k − b_{k−1})Δt)``; and the correction the measurements made at k,
   ``Δ_k = [log(q_k ⊗ q_k|k−1*), b_k − b_{k−1}]`` (tilt, heading, bias at rest — whatever the
   filter decided to fuse).  A sample the filter skipped is the identity transition.
3. **Backward recursion (RTS)**, from the last sample (where the smoothed error is 0):
   ``C_k−1 = P_k−1|k−1 F_kᵀ P_k|k−1⁻¹`` and ``e_k−1 = C_k−1 (e_k + Δ_k)``: the smoothed error of
   sample k−1 relative to the filter's own estimate (``e_k + Δ_k`` is the smoothed state at k
   minus the a-priori one).  The smoothed state is ``q_s = exp(e_θ) ⊗ q_k``, ``b_s = b_k + e_b``.
4. **Both directions.**  The same forward pass and RTS recursion run again over the
   time-reversed recording (gyro negated and shifted by one sample, so the same kinematics
   integrate backwards), started from the forward pass's final state (orientation, negated bias,
   covariance) so both share one heading even without a magnetometer.  Each direction gives a
   smoothed trajectory that uses the whole recording; the output is their midpoint
   ``exp(½·log(q_s,b ⊗ q_s,f*)) ⊗ q_s,f`` (bias: the mean of the two).  The construction is
   symmetric in time: reversing the recording gives the same estimate reversed (up to where each
   pass starts), every disturbance is met once from each side, and the integration errors of
   the two directions (opposite in sign) cancel.
5. **Output timing** as the causal filter's (parameter ``output_lead``): the estimate is carried
   forward ``output_lead`` sample periods along the smoothed bias-corrected rate,
   ``q ⊗ exp((ω − b_s)·lead·Δt)`` — the timing of what a sample describes, one convention for
   both methods.

Why this is robust rather than tuned (docs/accuracy.md, "Offline smoother"): it adds no
parameter and no threshold; it uses the filter's own measurement decisions (accelerometer
rejection, magnetic-disturbance skips, rest) and the filter's own covariances as weights, so a
sample whose measurement the filter refused contributes nothing in either direction, and the
weight of the future at every sample is the filter's own ``C_k`` (where the filter was sure, the
future changes little).

Many recordings are smoothed together (one bank instance each; shorter recordings are padded
with invalid samples, which the filter skips).  Acausal by nature: it needs the whole
recording.  Never imports the server or the API.
"""

from __future__ import annotations

import numpy as np

from estimators import quaternion as quat
from estimators.bank import FilterBank
from estimators.common import ACC_RANGE, GYR_RANGE, NOMINAL_DT

__all__ = ["smooth", "smooth_many", "run_bank", "rts"]

_CHUNK = 8192  # rows of the linearisation per numpy batch (bounds the temporaries)


def _stack(recordings, reverse: bool = False):
    """Pad recordings [(gyr, acc, mag|None)] into (L, M, 3) arrays; NaN marks padding/absent mag."""
    lengths = [len(g) for g, _, _ in recordings]
    L, M = max(lengths), len(recordings)
    G = np.full((L, M, 3), np.nan)
    A = np.full((L, M, 3), np.nan)
    Mg = np.full((L, M, 3), np.nan)
    for j, (g, a, m) in enumerate(recordings):
        n = lengths[j]
        sl = slice(None, None, -1) if reverse else slice(None)
        if reverse:
            # the forward filter turns sample i−1 into i with ω_i, so stepping backwards from
            # i+1 to i must use −ω_{i+1}: the reversed gyro is shifted by one sample
            back = -np.asarray(g, dtype=float)[::-1]
            G[:n, j] = np.concatenate([back[:1], back[:-1]])
        else:
            G[:n, j] = g
        A[:n, j] = np.asarray(a)[sl]
        if m is not None:
            Mg[:n, j] = np.asarray(m)[sl]
    return G, A, Mg, lengths


def run_bank(bank: FilterBank, G, A, Mg, keep_cov: bool = False, states: bool = False, keep_bias: bool = False):
    """Step every instance through (L, M, 3) arrays; returns q (L,M,4), P_θθ (L,M,3,3) if
    ``keep_cov`` (else None) and, with ``keep_bias``, the gyro bias (L,M,3) as a third value.

    ``q`` is what ``step`` reports (carried forward by ``output_lead``), or with ``states`` the
    filter states themselves.
    """
    out = bank.run(np.arange(G.shape[1]), G, A, Mg,
                   keep=("q_state",) * states + ("P_att",) * keep_cov + ("bias",) * keep_bias)
    q_out = out["q_state"] if states else out["q"]
    p_out = out.get("P_att")
    return (q_out, p_out, out["bias"]) if keep_bias else (q_out, p_out)


def _valid(G, A) -> np.ndarray:
    """(L, M) bool: the samples the filter fuses (its range checks; dt is the nominal one)."""
    with np.errstate(invalid="ignore", over="ignore"):  # absurd values: an infinite norm, refused
        gn = np.linalg.norm(G, axis=-1)
        an = np.linalg.norm(A, axis=-1)
        return np.isfinite(gn) & np.isfinite(an) & (gn <= GYR_RANGE) & (an <= ACC_RANGE) & (an > 1e-6)


def rts(bank: FilterBank, G, A, Mg) -> tuple[np.ndarray, np.ndarray]:
    """Forward pass through ``bank`` (all its instances, from their present state) and the RTS
    recursion of the module docstring; returns the smoothed states ``q`` (L,M,4) and biases
    ``b`` (L,M,3).  Skipped samples (and those before an instance's first fused one) are identity
    transitions: they carry the smoothed correction of the next fused sample."""
    L, M = G.shape[:2]
    was_initialized = bank.initialized.copy()
    out = bank.run(np.arange(M), G, A, Mg, keep=("q_state", "bias", "P_full"))
    q, b, P = out["q_state"], out["bias"], out["P_full"]
    if L < 2:
        return q, b
    dt = 1.0 / bank.rate_hz
    qa = np.asarray(bank._param("gyr_noise", np.arange(M)), dtype=float) ** 2 * (dt / NOMINAL_DT)
    qb = (np.asarray(bank._param("bias_walk", np.arange(M)), dtype=float) ** 2 * (dt / NOMINAL_DT)
          if bank.params.estimate_bias else np.zeros(M))
    qa, qb = np.broadcast_to(qa, (M,)), np.broadcast_to(qb, (M,))
    valid = _valid(G, A)
    # a transition k−1 → k exists where sample k was fused by an initialised filter: not for the
    # first fused sample of an instance that started uninitialised (it initialises instead)
    first = np.where(was_initialized, -1, np.argmax(valid, axis=0))
    step = valid[1:] & (np.arange(1, L)[:, None] > first[None, :])

    C = np.empty((L - 1, M, 6, 6))
    D = np.zeros((L - 1, M, 6))
    eye = np.eye(6)
    d3 = np.arange(3)
    for s in range(0, L - 1, _CHUNK):
        sl = slice(s, min(s + _CHUNK, L - 1))
        nxt = slice(sl.start + 1, sl.stop + 1)
        v = step[sl]
        F = np.broadcast_to(eye, v.shape + (6, 6)).copy()
        F[..., :3, 3:] = np.where(v[..., None, None], -quat.to_matrix(q[sl]) * dt, 0.0)
        FP = F @ P[sl]
        Pp = FP @ np.swapaxes(F, -1, -2)
        Pp[..., d3, d3] += np.where(v, qa, 0.0)[..., None]
        Pp[..., d3 + 3, d3 + 3] += np.where(v, qb, 0.0)[..., None]
        Pp[~v] = eye  # no transition: C = I below
        FP[~v] = eye
        # C = P F ᵀ Pp⁻¹ = (Pp⁻¹ F P)ᵀ (P, Pp symmetric)
        C[sl] = np.swapaxes(np.linalg.solve(Pp, FP), -1, -2)
        w = np.where(v[..., None], G[nxt] - b[sl], 0.0)
        q_prior = quat.multiply(q[sl], quat.exp_map(w * dt))
        corr = np.concatenate([quat.log_map(quat.multiply(q[nxt], quat.conjugate(q_prior))), b[nxt] - b[sl]], axis=-1)
        D[sl] = np.where(v[..., None], corr, 0.0)

    e = np.zeros((L, M, 6))
    ek = np.zeros((M, 6, 1))
    for k in range(L - 1, 0, -1):
        ek = np.matmul(C[k - 1], ek + D[k - 1][..., None])
        e[k - 1] = ek[..., 0]
    q_s = quat.normalize(quat.multiply(quat.exp_map(e[..., :3]), q))
    return q_s, b + e[..., 3:]


def smooth_many(recordings, rate_hz: float, **params) -> list[np.ndarray]:
    """Smooth several recordings ``[(gyr, acc, mag|None), ...]`` together; one (N,4) array each."""
    if not recordings:
        return []
    G, A, Mg, lengths = _stack(recordings)
    M = len(recordings)
    forward = FilterBank(rate_hz, M, **params)
    q_f, b_f = rts(forward, G, A, Mg)

    backward = FilterBank(rate_hz, M, **params)
    # start the backward pass from the forward filter's end state: same orientation; the bias
    # seen through negated gyro readings is −δ, so its cross-covariance with attitude flips
    for name in FilterBank._STATE:
        getattr(backward, name)[:] = getattr(forward, name)
    backward.bias *= -1.0
    backward.P[:, :3, 3:] *= -1.0
    backward.P[:, 3:, :3] *= -1.0
    backward.gyr_lp *= -1.0
    Gr, Ar, Mr, _ = _stack(recordings, reverse=True)
    q_b, b_b = rts(backward, Gr, Ar, Mr)

    lead = np.broadcast_to(np.asarray(forward._param("output_lead", np.arange(M)), dtype=float), (M,)) / rate_hz
    out = []
    for j, n in enumerate(lengths):
        if not forward.initialized[j]:
            out.append(quat.identity((n,)))  # no valid sample at all: what the filter reports
            continue
        qf, qb = q_f[:n, j], q_b[:n, j][::-1]
        half = 0.5 * quat.log_map(quat.multiply(qb, quat.conjugate(qf)))
        fused = quat.normalize(quat.multiply(quat.exp_map(half), qf))
        bias = 0.5 * (b_f[:n, j] - b_b[:n, j][::-1])
        # output timing as the causal filter's (module docstring, step 5); skipped samples: none
        rate = G[:n, j] - bias
        rate = np.where(_valid(G[:n, j], A[:n, j])[:, None], rate, 0.0)
        out.append(quat.normalize(quat.multiply(fused, quat.exp_map(rate * lead[j]))))
    return out


def smooth(gyr, acc, mag, rate_hz: float, **params) -> np.ndarray:
    """Smoothed orientations ``(N,4)`` of one whole recording (see the module docstring)."""
    gyr = np.asarray(gyr, dtype=float)
    if len(gyr) == 0:
        return np.empty((0, 4))
    return smooth_many([(gyr, acc, mag)], rate_hz, **params)[0]
