"""The compiled FilterBank kernel: same results as the scalar reference.

Every test steps a ``backend="c"`` bank beside a ``backend="python"`` bank (the fallback: one
scalar reference ``TwoStageEKF`` per instance on the bank's arrays) and, where it says so, one
stand-alone ``TwoStageEKF`` per instance, on identical input, and holds them to 1e-9.  They are
skipped only when the kernel is not available (not built, or built from another ``_kernel.c``).
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from estimators import FilterBank, TwoStageEKF
from estimators import quaternion as quat
from estimators.bank import kernel_status
from estimators.evaluation.simulation import EARTH_FIELD_UT

AVAILABLE, REASON = kernel_status()
needs_kernel = pytest.mark.skipif(not AVAILABLE, reason=f"compiled kernel unavailable: {REASON}")
TOL = 1e-9
COUNTERS = ("skipped", "mag_skipped", "fused")


def _moving(n=1500, rate=100.0, seed=3):
    """A sensor still for 3 s (rest detector, bias update), then turning about all axes with a jiggle."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    ramp = np.clip(t - 3.0, 0.0, 1.0)[:, None]
    w = np.stack([1.5 * np.sin(0.7 * t), np.sin(1.1 * t + 1), 2.0 * np.sin(0.3 * t + 2)], axis=1) * ramp
    q = np.empty((n, 4))
    q[0] = quat.identity()
    for i in range(1, n):
        q[i] = quat.normalize(quat.multiply(q[i - 1], quat.exp_map(w[i - 1] / rate)))
    lin = np.stack([np.sin(3 * t), np.sin(2 * t), 0.5 * np.sin(5 * t)], axis=1) * ramp
    acc = quat.rotate(quat.conjugate(q), lin + [0.0, 0.0, 9.81]) + rng.normal(0, 0.03, (n, 3))
    field = np.broadcast_to(EARTH_FIELD_UT, (n, 3)).copy()
    field[900:1000] += [30.0, 0.0, 0.0]  # a magnetic disturbance (rejected, then the old field again)
    mag = quat.rotate(quat.conjugate(q), field) + rng.normal(0, 0.3, (n, 3))
    gyr = w + [0.01, -0.02, 0.005] + rng.normal(0, 0.003, (n, 3))
    # garbage of every kind the validity checks know (rows beyond a short recording are left out)
    garbage = [
        (gyr, 100, np.nan),
        (acc, 150, np.inf),
        (acc, 200, [200.0, 0.0, 0.0]),  # beyond 16 g
        (gyr, 250, [40.0, 0.0, 0.0]),  # beyond 35 rad/s
        (gyr, 260, [1e200, 0.0, 0.0]),  # finite, but its norm overflows
        (acc, 270, 0.0),  # no gravity direction
        (mag, 300, 0.0),  # all-zero magnetometer
        (mag, 350, [np.nan, 1.0, 2.0]),  # partly NaN
        (mag, 360, [np.inf, 0.0, 0.0]),
        (mag, 370, [1e300, 1e300, 0.0]),  # finite, norm overflows
        (mag, slice(400, 500), np.nan),  # magnetometer absent for a second
    ]
    for arr, rows, value in garbage:
        if (rows.start if isinstance(rows, slice) else rows) < n:
            arr[rows] = value
    return gyr, acc, mag


def _dt_for(inst, i):
    """Each instance's own sample time, with invalid ones (zero, negative, too long, NaN) now and then."""
    bad = {40: 0.0, 80: -1.0, 120: 5.0, 160: np.nan}
    if inst == 1 and i in bad:
        return bad[i]
    return (0.01, 0.0125, 0.03, 0.008, 0.02)[inst % 5]


def _assert_banks_equal(bc, bn, tol=TOL):
    for name in FilterBank._STATE:
        a, b = getattr(bc, name), getattr(bn, name)
        assert a.shape == b.shape and a.dtype == b.dtype, name
        if name in COUNTERS or a.dtype == bool:
            np.testing.assert_array_equal(a, b, err_msg=name)
        else:
            np.testing.assert_allclose(a, b, rtol=0, atol=tol * max(1.0, np.max(np.abs(b), initial=0.0)), err_msg=name)


def _assert_matches_scalar(bank, i, f, tol=TOL):
    s = f.state
    assert np.max(np.abs(bank.q[i] - s.q)) < tol
    assert np.max(np.abs(bank.bias[i] - s.bias)) < tol
    assert np.max(np.abs(bank.P[i] - np.array(s.P))) < tol
    assert bool(bank.at_rest[i]) == s.at_rest and bool(bank.mag_disturbed[i]) == s.mag_disturbed
    assert bool(bank.acc_rejected[i]) == s.acc_rejected


@needs_kernel
def test_c_equals_the_scalar_fallback_and_reference_on_garbage_with_own_dt_subsets_reset_and_add():
    gyr, acc, mag = _moving()
    bc = FilterBank(100.0, 3, backend="c")
    bn = FilterBank(100.0, 3, backend="python")
    assert bc.backend == "c" and bn.backend == "python"
    ref = [TwoStageEKF(100.0, backend="python") for _ in range(3)]
    seen = set()
    for i in range(len(gyr)):
        if i == 600:  # reset one instance, grow the bank by two (state arrays are concatenated)
            for b in (bc, bn):
                b.reset([1])
                np.testing.assert_array_equal(b.add(2), [3, 4])
            ref[1].reset()
            ref += [TwoStageEKF(100.0, backend="python"), TwoStageEKF(100.0, backend="python")]
        n = bc.n
        # instance 2 steps every 3rd sample only; the order of the indices changes
        idx = [j for j in range(n) if j != 2 or i % 3 == 0]
        if i % 2:
            idx = idx[::-1]
        k = len(idx)
        g, a, m = np.repeat(gyr[i][None], k, 0), np.repeat(acc[i][None], k, 0), np.repeat(mag[i][None], k, 0)
        dts = np.array([_dt_for(j, i) for j in idx])
        if i % 97 == 5:  # no magnetometer at all, and the default dt
            oc, on = bc.step(idx, g, a, None, None), bn.step(idx, g, a, None, None)
            outs = [ref[j].update(gyr[i], acc[i], None) for j in idx]
        else:
            oc, on = bc.step(idx, g, a, m, dts), bn.step(idx, g, a, m, dts)
            outs = [ref[j].update(gyr[i], acc[i], mag[i], dt=dts[r]) for r, j in enumerate(idx)]
        assert oc.shape == (k, 4)
        assert np.max(np.abs(oc - on)) < TOL, i
        assert np.max(np.abs(oc - np.array(outs))) < TOL, i
        seen |= {name for name in ("at_rest", "mag_disturbed", "mag_cand_ok") if getattr(bc, name).any()}
    assert seen == {"at_rest", "mag_disturbed", "mag_cand_ok"}  # rest update and stage-2 logic both ran
    _assert_banks_equal(bc, bn)
    for j in range(bc.n):
        _assert_matches_scalar(bc, j, ref[j])
    # counters: every kind of garbage was counted (instance 0 never reset)
    assert bc.skipped[0] == ref[0].state.skipped == 6
    assert bc.mag_skipped[0] == ref[0].state.mag_skipped == 4
    assert bc.fused[0] == ref[0].state.fused


@needs_kernel
def test_per_instance_parameter_arrays_match_scalar_filters_tuned_alike():
    gyr, acc, mag = _moving(1200)
    tuning = {
        "acc_noise": np.array([0.02, 0.5, 0.05]),
        "acc_tau": np.array([3.0, 0.0, 0.5]),  # 0: no low-pass (pass-through)
        "mag_reject": np.array([1.0, 0.5, 3.0]),
        "rest_time": np.array([1.5, 0.5, 100.0]),
        "bias_sigma0": np.array([0.01, 0.05, 0.001]),
        "mag_new_field_s": np.array([20.0, 0.5, 1.0]),
        "mag_new_min_gyr": np.array([0.35, 0.0, 0.1]),
    }
    for extra in ({}, {"estimate_bias": False}):
        bc = FilterBank(100.0, 3, backend="c", **tuning, **extra)
        bn = FilterBank(100.0, 3, backend="python", **tuning, **extra)
        ref = [TwoStageEKF(100.0, backend="python", **{k: float(v[j]) for k, v in tuning.items()}, **extra) for j in range(3)]
        for i in range(len(gyr)):
            g, a, m = np.repeat(gyr[i][None], 3, 0), np.repeat(acc[i][None], 3, 0), np.repeat(mag[i][None], 3, 0)
            oc, on = bc.step([0, 1, 2], g, a, m), bn.step([0, 1, 2], g, a, m)
            outs = np.array([f.update(gyr[i], acc[i], mag[i]) for f in ref])
            assert np.max(np.abs(oc - on)) < TOL and np.max(np.abs(oc - outs)) < TOL, (extra, i)
        _assert_banks_equal(bc, bn)
        for j in range(3):
            _assert_matches_scalar(bc, j, ref[j])


finite_or_not = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.sampled_from([0.0, 1e308, -1e308, 1e-320, 9.81, -9.81, 200.0, 40.0, 0.01, 1.0]),
)


@needs_kernel
@settings(max_examples=60, deadline=None)
@given(arrays(float, (40, 10), elements=finite_or_not), st.booleans())
def test_random_garbage_gives_the_same_finite_unit_quaternions_on_both_backends(data, with_default_dt):
    bc = FilterBank(100.0, 2, backend="c")
    bn = FilterBank(100.0, 2, backend="python")
    for row in data:
        gyr, acc, mag, dt = row[0:3], row[3:6], row[6:9], row[9]
        # instance 1 sees a plausible sample, so both the skip and the fusion paths run
        g = np.stack([gyr, np.nan_to_num(gyr, posinf=1.0, neginf=-1.0) % 3.0])
        a = np.stack([acc, [0.1, 0.2, 9.8]])
        m = np.stack([mag, [0.0, 20.0, -40.0]])
        dts = None if with_default_dt else np.array([dt, 0.01])
        oc, on = bc.step([0, 1], g, a, m, dts), bn.step([0, 1], g, a, m, dts)
        assert np.all(np.isfinite(oc))
        np.testing.assert_allclose(np.linalg.norm(oc, axis=1), 1.0, atol=1e-9)
        assert np.max(np.abs(oc - on)) < TOL
    _assert_banks_equal(bc, bn)


@needs_kernel
def test_negative_indices_count_from_the_end_and_bad_index_lists_are_refused_on_both_backends():
    gyr, acc, mag = _moving(30)
    bc = FilterBank(100.0, 3, backend="c")
    bn = FilterBank(100.0, 3, backend="python")
    ref = [TwoStageEKF(100.0, backend="python") for _ in range(3)]
    for i in range(20):
        idx = [0, -1] if i % 2 else [-2, 2]  # a negative index: counted from the end
        k = len(idx)
        args = (np.repeat(gyr[i][None], k, 0), np.repeat(acc[i][None], k, 0), np.repeat(mag[i][None], k, 0))
        want = np.array([ref[j].update(gyr[i], acc[i], mag[i]) for j in idx])
        np.testing.assert_allclose(bc.step(idx, *args), want, rtol=0, atol=TOL)
        np.testing.assert_allclose(bn.step(idx, *args), want, rtol=0, atol=TOL)
    _assert_banks_equal(bc, bn)
    for j in range(3):
        _assert_matches_scalar(bc, j, ref[j])
    before = {name: getattr(bc, name).copy() for name in FilterBank._STATE}
    for b in (bc, bn):
        with pytest.raises(IndexError):
            b.step([0, 3], np.zeros((2, 3)), np.tile([0.0, 0.0, 9.81], (2, 1)))
        with pytest.raises(IndexError):
            b.run([-4], np.zeros((5, 1, 3)), np.tile([0.0, 0.0, 9.81], (5, 1, 1)))
        with pytest.raises(ValueError, match="twice"):
            b.step([0, 2, 0], np.zeros((3, 3)), np.tile([0.0, 0.0, 9.81], (3, 1)))
        with pytest.raises(ValueError, match="twice"):
            b.step([1, -2], np.zeros((2, 3)), np.tile([0.0, 0.0, 9.81], (2, 1)))
        with pytest.raises(ValueError, match="twice"):
            b.run([1, 1], np.zeros((5, 2, 3)), np.tile([0.0, 0.0, 9.81], (5, 2, 1)))
    for name, value in before.items():  # nothing changed by the refused calls
        np.testing.assert_array_equal(getattr(bc, name), value, err_msg=name)
    _assert_banks_equal(bc, bn)


@needs_kernel
def test_replaced_or_non_contiguous_state_arrays_are_still_stepped_in_place_correctly():
    gyr, acc, mag = _moving(300)
    bc = FilterBank(100.0, 2, backend="c")
    bn = FilterBank(100.0, 2, backend="python")
    for i in range(len(gyr)):
        if i == 100:  # someone restores a checkpoint with arrays of another layout
            bc.P = np.asfortranarray(bc.P)
            bc.q = bc.q.copy()
            bc.skipped = bc.skipped.astype(np.int32)
        if i == 200:
            bc.params = bc.params.replace(acc_noise=0.1)
            bn.params = bn.params.replace(acc_noise=0.1)
        g, a, m = np.repeat(gyr[i][None], 2, 0), np.repeat(acc[i][None], 2, 0), np.repeat(mag[i][None], 2, 0)
        np.testing.assert_allclose(bc.step([0, 1], g, a, m), bn.step([0, 1], g, a, m), rtol=0, atol=TOL)
    assert bc.P.flags.c_contiguous and bc.skipped.dtype == np.int64
    _assert_banks_equal(bc, bn)


def test_backend_argument_is_checked_and_the_scalar_fallback_is_always_there():
    for name in ("fortran", "numpy"):
        with pytest.raises(ValueError, match="backend"):
            FilterBank(100.0, 1, backend=name)
    assert FilterBank(100.0, 1, backend="python").backend == "python"
    auto = FilterBank(100.0, 1)
    assert auto.backend == ("c" if AVAILABLE else "python")
    if not AVAILABLE:
        with pytest.raises(RuntimeError, match="backend='c'"):
            FilterBank(100.0, 1, backend="c")


@needs_kernel
def test_a_copied_bank_steps_its_own_arrays_and_not_the_original():
    import copy
    import pickle

    gyr, acc, mag = _moving(200)
    bank = FilterBank(100.0, 1, backend="c")
    for i in range(100):
        bank.step([0], gyr[i][None], acc[i][None], mag[i][None])
    twin, thawed = copy.deepcopy(bank), pickle.loads(pickle.dumps(bank))
    assert twin.backend == thawed.backend == "c"
    frozen = bank.q.copy(), bank.P.copy()
    for i in range(100, 200):
        a, b = twin.step([0], gyr[i][None], acc[i][None], mag[i][None]), thawed.step([0], gyr[i][None], acc[i][None], mag[i][None])
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(bank.q, frozen[0])  # the original was not stepped through the copies
    np.testing.assert_array_equal(bank.P, frozen[1])
    assert not np.array_equal(twin.q, bank.q)


@pytest.mark.parametrize("backend", ["c", "python"])
@pytest.mark.parametrize("with_mag_and_dt", [True, False])
def test_step_series_gives_the_numbers_of_one_step_per_row(backend, with_mag_and_dt):
    if backend == "c" and not AVAILABLE:
        pytest.skip(f"compiled kernel unavailable: {REASON}")
    gyr, acc, mag = _moving(700)
    k = 3
    G = np.stack([gyr, gyr[::-1], np.roll(gyr, 50, axis=0)], axis=1)
    A = np.stack([acc, acc[::-1], np.roll(acc, 50, axis=0)], axis=1)
    M = np.stack([mag, mag[::-1], np.roll(mag, 50, axis=0)], axis=1) if with_mag_and_dt else None
    D = np.array([[_dt_for(j, i) for j in range(k)] for i in range(len(gyr))]) if with_mag_and_dt else None
    series, stepped = FilterBank(100.0, 4, backend=backend), FilterBank(100.0, 4, backend=backend)
    idx = np.array([3, 0, 2])  # not every instance, not in order
    got = series.step_series(idx, G, A, M, D)
    want = np.stack([stepped.step(idx, G[i], A[i], None if M is None else M[i], None if D is None else D[i])
                     for i in range(len(G))])
    assert got.shape == (len(G), k, 4) and np.array_equal(got, want)
    _assert_banks_equal(series, stepped)
    # the bank steps on normally afterwards (its own argument buffers are back in place)
    np.testing.assert_array_equal(series.step(idx, G[0], A[0]), stepped.step(idx, G[0], A[0]))
    # negative indices count from the end, as for step()
    back = np.array([-1, 1])
    np.testing.assert_array_equal(series.step_series(back, G[:5, :2], A[:5, :2]),
                                  np.stack([stepped.step(back, G[i, :2], A[i, :2]) for i in range(5)]))
    _assert_banks_equal(series, stepped)
    assert series.step_series(idx, G[:0], A[:0]).shape == (0, k, 4)
