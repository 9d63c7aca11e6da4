"""A whole recording in one call of the compiled kernel (``FilterBank.run``, ``estimate``) gives
the numbers of the scalar Python reference fed sample by sample; a kernel that does not fit
falls back knowingly to the scalar reference (the layout checks are in test_layout.py).

The kernel tests are skipped only when the kernel is not available (not built, or stale).
"""

import logging

import numpy as np
import pytest

import estimators
from estimators import FilterBank, TwoStageEKF, bank as bank_module, common
from estimators.evaluation.simulation import rotation_table
from tests.estimators.test_kernel import _moving

AVAILABLE, REASON = bank_module.kernel_status()
needs_kernel = pytest.mark.skipif(not AVAILABLE, reason=f"compiled kernel unavailable: {REASON}")
TOL = 1e-9


def _with_gaps(n=1500, seed=3):
    """The garbage of test_kernel's recording plus gaps: runs of dropped (all-NaN) samples."""
    gyr, acc, mag = _moving(n, seed=seed)
    for start, length in ((520, 40), (1100, 7)):
        for arr in (gyr, acc, mag):
            arr[start:start + length] = np.nan
    return gyr, acc, mag


def _reference(gyr, acc, mag, rate, dt=None, **params):
    f = TwoStageEKF(rate, backend="python", **params)
    out = np.array([f.update(gyr[i], acc[i], None if mag is None else mag[i], None if dt is None else dt[i])
                    for i in range(len(gyr))])
    return out, f.state


@needs_kernel
@pytest.mark.parametrize("with_mag", [True, False])
def test_estimate_equals_the_scalar_reference_sample_by_sample(with_mag):
    gyr, acc, mag = _with_gaps()
    mag = mag if with_mag else None
    want, _ = _reference(gyr, acc, mag, 100.0)
    got = estimators.estimate(gyr, acc, mag, 100.0)
    assert got.shape == (len(gyr), 4) and np.all(np.isfinite(got))
    np.testing.assert_allclose(got, want, rtol=0, atol=TOL)


@needs_kernel
def test_run_with_own_time_steps_and_tuning_equals_the_scalar_reference_and_keeps_the_state():
    gyr, acc, mag = _with_gaps(900, seed=5)
    dt = np.full(len(gyr), 0.01)
    dt[[40, 80]] = (0.0, -1.0)  # invalid steps: skipped
    dt[300] = 0.35  # a gap in time that is still integrated
    dt[600] = 5.0  # a gap too long to integrate: skipped
    params = {"acc_tau": 1.0, "output_lead": 0.0, "mag_settle_s": 0.5}
    want, state = _reference(gyr, acc, mag, 100.0, dt, **params)
    bank = FilterBank(100.0, 2, backend="c", **params)
    out = bank.run([1], gyr[:, None], acc[:, None], mag[:, None], dt[:, None], keep=("q_state", "P_att", "bias"))
    np.testing.assert_allclose(out["q"][:, 0], want, rtol=0, atol=TOL)
    np.testing.assert_allclose(bank.q[1], state.q, rtol=0, atol=TOL)
    np.testing.assert_allclose(bank.P[1], state.P, rtol=0, atol=TOL)
    assert (bank.skipped[1], bank.mag_skipped[1], bank.fused[1]) == (state.skipped, state.mag_skipped, state.fused)
    assert bank.fused[0] == 0  # the instance not named is untouched
    np.testing.assert_array_equal(out["q_state"][-1, 0], bank.q[1])
    np.testing.assert_array_equal(out["P_att"][-1, 0], bank.P[1, :3, :3])
    np.testing.assert_array_equal(out["bias"][-1, 0], bank.bias[1])


@needs_kernel
def test_run_records_what_row_by_row_steps_of_the_scalar_fallback_see():
    gyr, acc, mag = _with_gaps(600)
    G = np.stack([gyr, gyr[::-1]], axis=1)
    A = np.stack([acc, acc[::-1]], axis=1)
    M = np.stack([mag, mag[::-1]], axis=1)
    keep = ("q_state", "P_att", "bias")
    got = FilterBank(100.0, 2, backend="c").run([0, 1], G, A, M, keep=keep)
    want = FilterBank(100.0, 2, backend="python").run([0, 1], G, A, M, keep=keep)
    assert set(got) == set(want) == {"q", *keep}
    for name in got:
        np.testing.assert_allclose(got[name], want[name], rtol=0, atol=TOL, err_msg=name)
    with pytest.raises(ValueError, match="unknown outputs"):
        FilterBank(100.0, 1).run([0], G[:, :1], A[:, :1], keep=("P",))


def test_the_offline_method_and_many_recordings_keep_their_numbers_on_both_paths():
    rec = rotation_table(rate_hz=100.0, rest_s=2.0)
    recs = [(rec.gyr, rec.acc, rec.mag), (rec.gyr[:2000], rec.acc[:2000], None)]
    for method in ("two-stage-ekf", "two-stage-ekf-offline"):
        got = estimators.estimate_many(recs, 100.0, method=method)
        one = [estimators.estimate(g, a, m, 100.0, method=method) for g, a, m in recs]
        for q, r in zip(got, one):
            np.testing.assert_allclose(q, r, rtol=0, atol=TOL)


@pytest.fixture
def misfit_kernel(monkeypatch):
    """A fresh kernel loader while the Python side expects a parameter the kernel does not know."""
    monkeypatch.setattr(bank_module, "_kernel", bank_module._Kernel())
    monkeypatch.setattr(bank_module, "_FLOAT_PARAMS", common.FLOAT_PARAMS + ("not_in_the_kernel",))


def test_a_kernel_whose_layout_does_not_match_is_refused_with_its_reason(misfit_kernel, caplog):
    available, reason = bank_module.kernel_status()
    assert not available
    if AVAILABLE:  # a built kernel is refused for its layout (not built: the reason says so instead)
        assert "does not know this bank's layout" in reason and "not_in_the_kernel" in reason
    with caplog.at_level(logging.WARNING, logger="estimators.bank"):
        banks = [FilterBank(100.0, 1), FilterBank(100.0, 1)]
    assert [b.backend for b in banks] == ["python", "python"]
    warnings = [r for r in caplog.records if r.name == "estimators.bank"]
    assert len(warnings) == 1 and reason in warnings[0].getMessage()  # once, with the reason
    with pytest.raises(RuntimeError, match="not_in_the_kernel" if AVAILABLE else "kernel"):
        FilterBank(100.0, 1, backend="c")
    assert TwoStageEKF(100.0).backend == "python"


def test_estimate_without_a_usable_kernel_gives_the_same_numbers(misfit_kernel):
    gyr, acc, mag = _with_gaps(400)
    got = estimators.estimate(gyr, acc, mag, 100.0)
    want, _ = _reference(gyr, acc, mag, 100.0)
    np.testing.assert_array_equal(got, want)  # the fallback is the reference itself
    series = FilterBank(100.0, 1).run([0], gyr[:, None], acc[:, None], mag[:, None])["q"][:, 0]
    np.testing.assert_allclose(series, want, rtol=0, atol=TOL)  # the bank's scalar fallback, row by row


@needs_kernel
def test_the_smoother_on_the_scalar_fallback_gives_the_numbers_of_the_kernel(monkeypatch):
    """The smoother's records (``run(keep=...)``: states, biases, whole covariances) come from the
    rows the scalar fallback writes: the same smoothed orientations as on the kernel."""
    gyr, acc, mag = _with_gaps(500)
    want = estimators.estimate(gyr, acc, mag, 100.0, method="two-stage-ekf-offline")
    monkeypatch.setattr(bank_module, "_kernel", bank_module._Kernel())
    monkeypatch.setattr(bank_module, "_FLOAT_PARAMS", common.FLOAT_PARAMS + ("not_in_the_kernel",))
    assert not bank_module.kernel_status()[0]
    got = estimators.estimate(gyr, acc, mag, 100.0, method="two-stage-ekf-offline")
    np.testing.assert_allclose(got, want, rtol=0, atol=TOL)
