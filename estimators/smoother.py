"""Offline smoothing (method ``"two-stage-ekf-offline"``): forward filter, backward filter, fusion.

A two-filter smoother over the project's two-stage EKF:

1. the forward filter runs over the recording and keeps, per sample, its estimate ``q_f`` and
   the attitude block ``P_f`` of its covariance (earth-frame error, 3×3);
2. a backward filter runs over the time-reversed recording (gyro negated and shifted by one
   sample, so the same kinematics integrate backwards in time), started from the forward filter's final state
   (orientation, negated bias, covariance) so both share one heading even without a
   magnetometer; it keeps ``q_b`` and ``P_b``;
3. per sample the two are fused with the usual information weighting of two independent
   estimates: ``δ = log(q_b ⊗ q_f*)`` (earth-frame rotation vector),
   ``q_s = exp(P_f (P_f + P_b)⁻¹ δ) ⊗ q_f``;
4. the fused state is reported with the same output timing as the causal filter (parameter
   ``output_lead``): carried forward ``output_lead`` sample periods along the bias-corrected rate,
   ``q_s ⊗ exp((ω − b_f)·lead·Δt)`` (b_f: the forward pass's bias).  The passes lag in opposite
   directions, so their fusion is centred on the sample; the lead is the timing of what a
   sample describes, not a lag correction (docs/accuracy.md: on BROAD, total 1.89° → 1.73°).

Many recordings are smoothed together, one bank instance each (recordings of different lengths
are padded with invalid samples, which the filter skips).  Acausal by nature: it needs the
whole recording.  Never imports the server or the API.
"""

from __future__ import annotations

import numpy as np

from estimators import quaternion as quat
from estimators.bank import FilterBank

__all__ = ["smooth", "smooth_many", "run_bank"]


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
    filter states themselves — the smoother fuses states and applies the lead once, after fusion.
    """
    out = bank.run(np.arange(G.shape[1]), G, A, Mg,
                   keep=("q_state",) * states + ("P_att",) * keep_cov + ("bias",) * keep_bias)
    q_out = out["q_state"] if states else out["q"]
    p_out = out.get("P_att")
    return (q_out, p_out, out["bias"]) if keep_bias else (q_out, p_out)


def smooth_many(recordings, rate_hz: float, **params) -> list[np.ndarray]:
    """Smooth several recordings ``[(gyr, acc, mag|None), ...]`` together; one (N,4) array each."""
    if not recordings:
        return []
    G, A, Mg, lengths = _stack(recordings)
    M = len(recordings)
    forward = FilterBank(rate_hz, M, **params)
    q_f, p_f, b_f = run_bank(forward, G, A, Mg, keep_cov=True, states=True, keep_bias=True)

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
    q_b, p_b = run_bank(backward, Gr, Ar, Mr, keep_cov=True, states=True)

    out = []
    for j, n in enumerate(lengths):
        qf, pf = q_f[:n, j], p_f[:n, j]
        qb, pb = q_b[:n, j][::-1], p_b[:n, j][::-1]
        if not forward.initialized[j]:
            out.append(qf.copy())  # no valid sample at all: nothing to smooth
            continue
        delta = quat.log_map(quat.multiply(qb, quat.conjugate(qf)))
        # W δ = P_f (P_f + P_b)⁻¹ δ
        y = np.linalg.solve(pf + pb + 1e-15 * np.eye(3), delta[..., None])[..., 0]
        correction = np.einsum("nij,nj->ni", pf, y)
        fused = quat.normalize(quat.multiply(quat.exp_map(correction), qf))
        # output timing as the causal filter's (module docstring, step 4); skipped samples: none
        lead = float(np.asarray(forward._param("output_lead", np.array([j])), dtype=float).reshape(-1)[0]) / rate_hz
        rate = G[:n, j] - b_f[:n, j]
        rate = np.where(np.isfinite(rate).all(axis=1, keepdims=True), rate, 0.0)
        out.append(quat.normalize(quat.multiply(fused, quat.exp_map(rate * lead))))
    return out


def smooth(gyr, acc, mag, rate_hz: float, **params) -> np.ndarray:
    """Smoothed orientations ``(N,4)`` of one whole recording (see the module docstring)."""
    gyr = np.asarray(gyr, dtype=float)
    if len(gyr) == 0:
        return np.empty((0, 4))
    return smooth_many([(gyr, acc, mag)], rate_hz, **params)[0]
