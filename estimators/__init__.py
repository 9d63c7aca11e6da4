"""Orientation estimation for bodycap: quaternion maths, the two-stage EKF family, the bank.

The contract (docs/design.md, "Estimator contract")::

    q = estimators.estimate(gyr, acc, mag, rate_hz, method="two-stage-ekf", **params)  # (N,4)

Methods: ``"two-stage-ekf"`` (the project's real-time filter, tuned defaults),
``"two-stage-ekf-offline"`` (acausal: forward filter plus backward smoothing), ``"paper"`` (the
seed paper's AKF as published) and ``"dkf"`` (the same with a fixed accelerometer covariance,
Sabatelli et al. 2013).  Online: :class:`TwoStageEKF` (scalar reference, one sample per call)
and :class:`FilterBank` (many instances stepped together; the server runs this one).

Shared pieces: ``estimators.frames`` (gravity, the earth field, frame conventions),
``estimators.common`` (what the scalar filter and the bank share).  Evaluation tools (the BROAD
loader and metric, the accuracy benchmark, synthetic recordings) are in ``estimators.evaluation``.

Nothing in this package imports the server, the API or the skeleton.
"""

from __future__ import annotations

import numpy as np

from estimators import quaternion
from estimators.bank import FilterBank
from estimators.ekf import TwoStageEKF
from estimators.paper import PaperAKF
from estimators.params import Params, PaperParams

__all__ = [
    "estimate", "estimate_many", "make_filter", "METHODS", "TwoStageEKF", "FilterBank", "PaperAKF", "Params",
    "PaperParams", "quaternion",
]

METHODS = ("two-stage-ekf", "two-stage-ekf-offline", "paper", "dkf")


def make_filter(method: str, rate_hz: float, **params):
    """An online filter object with ``update(gyr, acc, mag=None, dt=None) -> q`` for a causal method."""
    if method == "two-stage-ekf":
        return TwoStageEKF(rate_hz, **params)
    if method == "paper":
        return PaperAKF(rate_hz, **params)
    if method == "dkf":
        if params.get("acc_adapt", 0.0) != 0.0:
            raise ValueError("dkf is the fixed-covariance filter: acc_adapt must be 0 (use method='paper')")
        return PaperAKF(rate_hz, **{**params, "acc_adapt": 0.0})
    if method == "two-stage-ekf-offline":
        raise ValueError("two-stage-ekf-offline is acausal: use estimators.estimate on a whole recording")
    raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")


def _check_inputs(gyr, acc, mag):
    gyr = np.asarray(gyr, dtype=float)
    acc = np.asarray(acc, dtype=float)
    if gyr.ndim != 2 or gyr.shape[1] != 3 or acc.shape != gyr.shape:
        raise ValueError(f"gyr and acc must both be (N,3); got {gyr.shape} and {acc.shape}")
    if mag is not None:
        mag = np.asarray(mag, dtype=float)
        if mag.shape != gyr.shape:
            raise ValueError(f"mag must be (N,3) like gyr, or None; got {mag.shape}")
    return gyr, acc, mag


def estimate(gyr, acc, mag, rate_hz: float, method: str = "two-stage-ekf", **params) -> np.ndarray:
    """Orientation of every sample of a recording, ``(N,4)`` float64 ``[w,x,y,z]`` sensor-to-ENU.

    ``mag`` may be ``None`` (6D: heading is then unobserved and starts at 0).  Invalid samples
    are skipped (the previous estimate is repeated) and never produce NaN.
    """
    gyr, acc, mag = _check_inputs(gyr, acc, mag)
    if method == "two-stage-ekf":
        return _run_bank(gyr, acc, mag, rate_hz, **params)
    if method == "two-stage-ekf-offline":
        from estimators.smoother import smooth

        return smooth(gyr, acc, mag, rate_hz, **params)
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    f = make_filter(method, rate_hz, **params)
    out = np.empty((len(gyr), 4))
    for i in range(len(gyr)):
        out[i] = f.update(gyr[i], acc[i], None if mag is None else mag[i])
    return out


def estimate_many(recordings, rate_hz: float, method: str = "two-stage-ekf", **params) -> list[np.ndarray]:
    """:func:`estimate` for several recordings ``[(gyr, acc, mag|None), ...]`` at one rate.

    The two-stage methods run all recordings together in one :class:`FilterBank` (one instance
    each), which is much faster than one after the other.
    """
    checked = [_check_inputs(*r) for r in recordings]
    if method == "two-stage-ekf-offline":
        from estimators.smoother import smooth_many

        return smooth_many(checked, rate_hz, **params)
    if method == "two-stage-ekf" and checked:
        from estimators.smoother import _stack, run_bank

        G, A, Mg, lengths = _stack(checked)
        q, _ = run_bank(FilterBank(rate_hz, len(checked), **params), G, A, Mg)
        return [q[:n, j].copy() for j, n in enumerate(lengths)]
    return [estimate(g, a, m, rate_hz, method=method, **params) for g, a, m in checked]


def _run_bank(gyr, acc, mag, rate_hz, **params) -> np.ndarray:
    """One recording through the online filter: in one call of the compiled kernel when it is
    built (``FilterBank.run``, no Python per sample), else sample by sample through the Python
    reference; both give the numbers of ``TwoStageEKF.update`` per sample (tests: to 1e-9)."""
    from estimators.bank import kernel_status

    if kernel_status()[0]:
        bank = FilterBank(rate_hz, 1, backend="c", **params)
        return bank.run([0], gyr[:, None], acc[:, None], None if mag is None else mag[:, None])["q"][:, 0]
    f = TwoStageEKF(rate_hz, backend="python", **params)
    out = np.empty((len(gyr), 4))
    for i in range(len(gyr)):
        out[i] = f.update(gyr[i], acc[i], None if mag is None else mag[i])
    return out
