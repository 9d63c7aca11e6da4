"""The filter's health fields and its gap bridge, equal in the scalar reference, the bank's scalar
fallback and the compiled kernel (held to 1e-9), and what they mean."""

from __future__ import annotations

import numpy as np
import pytest

from estimators import FilterBank, TwoStageEKF, common
from estimators.bank import kernel_status
from estimators.evaluation.simulation import EARTH_FIELD_UT

AVAILABLE, REASON = kernel_status()
BACKENDS = ["python", pytest.param("c", marks=pytest.mark.skipif(not AVAILABLE, reason=f"kernel: {REASON}"))]
ACC = np.array([0.0, 0.0, 9.81])
GYR = np.array([0.004, -0.003, 0.002])  # a still sensor with a gyro bias


def _script(n=900):
    """Still with the magnetometer (3 s), without it (3 s), in a disturbed field (3 s)."""
    rng = np.random.default_rng(7)
    gyr = GYR + rng.normal(0, 0.002, (n, 3))
    acc = ACC + rng.normal(0, 0.02, (n, 3))
    mag = np.broadcast_to(EARTH_FIELD_UT, (n, 3)) + rng.normal(0, 0.2, (n, 3))
    mag[300:600] = np.nan
    mag[600:] += [40.0, 0.0, 0.0]
    return gyr, acc, mag


def test_the_health_fields_are_state_fields_of_both_copies():
    for name in ("at_rest", "acc_rejected", "mag_disturbed", "heading_age", "heading_seen"):
        assert name in common.STATE_FIELDS
    if AVAILABLE:
        from estimators.bank import _kernel

        assert _kernel.get().c_state == common.STATE_FIELDS


@pytest.mark.parametrize("backend", BACKENDS)
def test_heading_age_counts_from_the_last_magnetometer_correction_and_equals_the_reference(backend):
    gyr, acc, mag = _script()
    bank = FilterBank(100.0, 1, backend=backend)
    ref = TwoStageEKF(100.0, backend="python")
    ages, seen, disturbed = [], [], []
    for k in range(len(gyr)):
        bank.step([0], gyr[k:k + 1], acc[k:k + 1], mag[k:k + 1])
        ref.update(gyr[k], acc[k], mag[k])
        s = ref.state
        for name in common.STATE_FIELDS:
            np.testing.assert_allclose(np.asarray(getattr(bank, name)[0], dtype=float),
                                       np.asarray(getattr(s, name), dtype=float), rtol=0, atol=1e-9, err_msg=name)
        ages.append(float(bank.heading_age[0]))
        seen.append(bool(bank.heading_seen[0]))
        disturbed.append(bool(bank.mag_disturbed[0]))
    ages = np.array(ages)
    assert all(seen)  # the first sample had a field: heading set from it
    assert np.max(ages[50:300]) < 0.05  # corrected at (nearly) every sample
    assert ages[599] == pytest.approx(3.0, abs=0.05)  # three seconds without a magnetometer
    assert any(disturbed[600:]) and ages[620] > ages[599]  # a disturbed field does not correct heading
    assert bank.at_rest[0] and ref.state.at_rest


def test_heading_is_never_seen_without_a_magnetometer():
    f = TwoStageEKF(100.0, backend="python")
    for _ in range(200):
        f.update(GYR, ACC, None)
    assert not f.state.heading_seen and f.state.heading_age == pytest.approx(1.99, abs=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_long_time_update_adds_the_process_noise_of_the_whole_dt(backend):
    # no bias states (their covariance zero): the heading variance after one sample without a
    # magnetometer is the one before plus gyr_noise² · dt / NOMINAL_DT, exactly
    over = dict(estimate_bias=False, bias_sigma0=0.0)
    bank = FilterBank(100.0, 1, backend=backend, **over)
    ref = TwoStageEKF(100.0, backend="python", **over)
    bank.step([0], GYR[None], ACC[None], None)
    ref.update(GYR, ACC, None)
    before = bank.P[0, 2, 2]
    bank.step([0], GYR[None], ACC[None], None, [0.9])
    ref.update(GYR, ACC, None, dt=0.9)
    want = before + bank.params.gyr_noise**2 * 0.9 / common.NOMINAL_DT
    assert bank.P[0, 2, 2] == pytest.approx(want, rel=1e-12)
    assert ref.state.P[2][2] == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_bridge_keeps_orientation_bias_and_field_and_grows_the_covariance_like_the_reference(backend):
    gyr, acc, mag = _script(400)
    bank = FilterBank(100.0, 2, backend=backend)
    refs = [TwoStageEKF(100.0, backend="python") for _ in range(2)]
    for k in range(300):
        bank.step([0, 1], np.repeat(gyr[k:k + 1], 2, 0), np.repeat(acc[k:k + 1], 2, 0), np.repeat(mag[k:k + 1], 2, 0))
        for f in refs:
            f.update(gyr[k], acc[k], mag[k])
    kept = {name: getattr(bank, name)[0].copy() for name in ("q", "bias", "mag_ref", "acc_earth_lp")}
    P0 = bank.P[0].copy()
    age0 = float(bank.heading_age[0])
    bank.bridge([0], 1.5)
    refs[0].bridge(1.5)
    for name, value in kept.items():
        np.testing.assert_array_equal(getattr(bank, name)[0], value, err_msg=name)
    np.testing.assert_allclose(bank.P[1], refs[1].state.P, rtol=0, atol=1e-12)  # the other one untouched
    np.testing.assert_allclose(bank.P[0], refs[0].state.P, rtol=0, atol=1e-12)
    qa = bank.params.gyr_noise**2 * 1.5 / common.NOMINAL_DT
    assert np.trace(bank.P[0, :3, :3]) >= np.trace(P0[:3, :3]) + 3 * qa * (1 - 1e-9)
    assert np.all(np.linalg.eigvalsh(bank.P[0]) > 0)
    assert bank.heading_age[0] == pytest.approx(age0 + 1.5) and not bank.at_rest[0]
    # then both go on identically, and equal to their reference
    for k in range(300, 400):
        bank.step([0, 1], np.repeat(gyr[k:k + 1], 2, 0), np.repeat(acc[k:k + 1], 2, 0), np.repeat(mag[k:k + 1], 2, 0))
        for f in refs:
            f.update(gyr[k], acc[k], mag[k])
    for i, f in enumerate(refs):
        s = f.state
        for name in common.STATE_FIELDS:
            np.testing.assert_allclose(np.asarray(getattr(bank, name)[i], dtype=float),
                                       np.asarray(getattr(s, name), dtype=float), rtol=0, atol=1e-9, err_msg=name)


def test_bridge_leaves_uninitialised_instances_and_bad_gaps_alone():
    bank = FilterBank(100.0, 2, backend="python")
    bank.step([1], GYR[None], ACC[None], None)
    P = bank.P.copy()
    bank.bridge([0, 1], [1.0, np.nan])
    np.testing.assert_array_equal(bank.P, P)
    bank.bridge([1], -1.0)
    np.testing.assert_array_equal(bank.P, P)
    with pytest.raises(ValueError):
        bank.bridge([1, 1], 1.0)
