"""The two-stage EKF: contract, bank-vs-scalar agreement, bad input, behaviour on known motion."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import estimators
from estimators import FilterBank, TwoStageEKF
from estimators import quaternion as quat
from estimators.evaluation.simulation import EARTH_FIELD_UT, rotation_table


def _wobble(n=3000, rate=100.0, seed=1, rest_s=5.0):
    """A sensor at rest, then turning about all axes with a linear jiggle: gyr, acc, mag, truth."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    w = np.stack([1.5 * np.sin(0.7 * t), 1.0 * np.sin(1.1 * t + 1), 2.0 * np.sin(0.3 * t + 2)], axis=1)
    w *= np.clip(t - rest_s, 0.0, 1.0)[:, None]  # still, then a one-second ramp into the motion
    q = np.empty((n, 4))
    q[0] = quat.identity()
    for i in range(1, n):
        q[i] = quat.normalize(quat.multiply(q[i - 1], quat.exp_map(w[i - 1] / rate)))
    lin = np.stack([np.sin(3 * t), np.sin(2 * t), 0.5 * np.sin(5 * t)], axis=1)
    lin *= np.clip(t - rest_s, 0.0, 1.0)[:, None]
    acc = quat.rotate(quat.conjugate(q), lin + [0.0, 0.0, 9.81])
    mag = quat.rotate(quat.conjugate(q), np.broadcast_to(EARTH_FIELD_UT, (n, 3)))
    gyr = w + [0.01, -0.02, 0.005] + rng.normal(0, 0.003, (n, 3))
    return gyr, acc + rng.normal(0, 0.03, (n, 3)), mag + rng.normal(0, 0.3, (n, 3)), q


def _with_garbage(gyr, acc, mag):
    gyr, acc, mag = gyr.copy(), acc.copy(), mag.copy()
    gyr[100] = np.nan
    acc[200] = np.inf
    acc[300] = [200.0, 0.0, 0.0]  # beyond 16 g
    gyr[400] = [40.0, 0.0, 0.0]  # beyond 35 rad/s
    mag[500] = 0.0  # all-zero magnetometer
    mag[600] = [np.nan, 1.0, 2.0]
    mag[700:800] = np.nan  # magnetometer absent for a second
    return gyr, acc, mag


def test_estimate_returns_unit_quaternions_for_every_method():
    gyr, acc, mag, _ = _wobble(600)
    for method in estimators.METHODS:
        q = estimators.estimate(gyr, acc, mag, 100.0, method=method)
        assert q.shape == (600, 4) and q.dtype == np.float64
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)


def test_unknown_method_and_bad_shapes_say_what_is_wrong():
    gyr, acc, mag, _ = _wobble(10)
    with pytest.raises(ValueError, match="unknown method"):
        estimators.estimate(gyr, acc, mag, 100.0, method="kalman-magic")
    with pytest.raises(ValueError, match=r"\(N,3\)"):
        estimators.estimate(gyr[:, :2], acc, mag, 100.0)
    with pytest.raises(TypeError, match="unknown filter parameter"):
        estimators.estimate(gyr, acc, mag, 100.0, acc_nosie=0.1)


def test_bank_matches_scalar_reference_to_1e_9_with_garbage_and_own_dt():
    gyr, acc, mag, _ = _wobble(2000)
    gyr, acc, mag = _with_garbage(gyr, acc, mag)
    scalar = [TwoStageEKF(100.0, backend="python"), TwoStageEKF(100.0, backend="python")]
    bank = FilterBank(100.0, 3)
    dt_b = 0.0125  # instance 1 runs at its own (slower) rate; instance 2 steps only every 3rd sample
    for i in range(len(gyr)):
        idx = [0, 1] + ([2] if i % 3 == 0 else [])
        dts = [0.01, dt_b] + ([0.03] if i % 3 == 0 else [])
        m = np.nan_to_num(mag[i], nan=np.nan)
        out = bank.step(idx, np.repeat(gyr[i][None], len(idx), 0), np.repeat(acc[i][None], len(idx), 0),
                        np.repeat(m[None], len(idx), 0), dts)
        expected0 = scalar[0].update(gyr[i], acc[i], mag[i], dt=0.01)
        expected1 = scalar[1].update(gyr[i], acc[i], mag[i], dt=dt_b)
        assert np.max(np.abs(out[0] - expected0)) < 1e-9, i
        assert np.max(np.abs(out[1] - expected1)) < 1e-9, i
    assert bank.skipped[0] == scalar[0].state.skipped == 4
    assert bank.mag_skipped[0] == scalar[0].state.mag_skipped == 2


def test_invalid_samples_are_skipped_counted_and_never_fused():
    gyr, acc, mag, _ = _wobble(1000)
    f = TwoStageEKF(100.0, backend="python")
    q_before = None
    for i in range(1000):
        if i == 250:
            q_before = f.q
            out = f.update([np.nan, 0, 0], acc[i], mag[i])
            np.testing.assert_array_equal(out, q_before)  # skipped: estimate unchanged
            continue
        f.update(gyr[i], acc[i], mag[i])
    f.update(gyr[0], acc[0], mag[0], dt=0.0)
    f.update(gyr[0], acc[0], mag[0], dt=-1.0)
    f.update(gyr[0], acc[0], mag[0], dt=5.0)
    f.update(gyr[0], [0.0, 0.0, 0.0], mag[0])
    f.update(gyr[0], acc[0], mag[0], dt=1e-320)  # denormal step: its noise scaling would overflow
    assert f.state.skipped == 6
    assert f.state.fused == 999


finite_or_not = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.sampled_from([0.0, 1e308, -1e308, 1e-320, 9.81, 200.0, 40.0]),
)


@settings(max_examples=60, deadline=None)
@given(arrays(float, (40, 10), elements=finite_or_not))
def test_random_garbage_never_gives_nan_or_non_unit_output(data):
    f = TwoStageEKF(100.0, backend="python")
    bank = FilterBank(100.0, 1)
    for row in data:
        gyr, acc, mag, dt = row[0:3], row[3:6], row[6:9], row[9]
        dt = dt if np.isfinite(dt) else 0.01
        for q in (f.update(gyr, acc, mag, dt=dt), bank.step([0], gyr[None], acc[None], mag[None], [dt])[0]):
            assert np.all(np.isfinite(q))
            assert abs(np.linalg.norm(q) - 1.0) < 1e-9


def test_stepping_some_instances_leaves_the_others_untouched():
    gyr, acc, mag, _ = _wobble(50)
    bank = FilterBank(100.0, 3)
    for i in range(20):
        bank.step([0, 1, 2], np.repeat(gyr[i][None], 3, 0), np.repeat(acc[i][None], 3, 0), np.repeat(mag[i][None], 3, 0))
    frozen = bank.q[1].copy(), bank.P[1].copy()
    for i in range(20, 50):
        bank.step([2, 0], np.repeat(gyr[i][None], 2, 0), np.repeat(acc[i][None], 2, 0), np.repeat(mag[i][None], 2, 0))
    np.testing.assert_array_equal(bank.q[1], frozen[0])
    np.testing.assert_array_equal(bank.P[1], frozen[1])
    np.testing.assert_array_equal(bank.q[0], bank.q[2])
    bank.reset([0])
    assert not bank.initialized[0] and bank.initialized[2]
    new = bank.add(2)
    np.testing.assert_array_equal(new, [3, 4])
    assert bank.n == 5 and not bank.initialized[3]


def test_tracks_a_turning_and_jiggling_sensor():
    gyr, acc, mag, q_true = _wobble(6000)
    q = estimators.estimate(gyr, acc, mag, 100.0)
    err = np.degrees(quat.angle_between(q[1000:], q_true[1000:]))
    assert np.sqrt(np.mean(err**2)) < 2.0


def test_gyro_bias_is_estimated_at_rest_and_kept_through_motion():
    gyr, acc, mag, _ = _wobble(6000)
    f = TwoStageEKF(100.0, backend="python")
    for i, (g, a, m) in enumerate(zip(gyr, acc, mag)):
        f.update(g, a, m)
        if i == 480:  # end of the 5 s rest
            np.testing.assert_allclose(f.bias, [0.01, -0.02, 0.005], atol=0.001)
            assert f.state.at_rest
    np.testing.assert_allclose(f.bias, [0.01, -0.02, 0.005], atol=0.003)


def test_centripetal_acceleration_on_the_rotation_table_barely_tilts_roll_or_pitch():
    # a filter that trusted the raw accelerometer would lean atan(ω²r/g) = 6.4° towards the axis
    rec = rotation_table()
    q = estimators.estimate(rec.gyr, rec.acc, rec.mag, rec.rate_hz)
    tilt = np.degrees(np.abs(quat.to_euler(q)[:, :2]))
    assert tilt.max() < 3.5
    assert np.sqrt(np.mean(tilt**2)) < 1.5


def test_heading_follows_the_magnetometer_and_is_unobserved_without_it():
    yaw = np.radians(70.0)
    q_true = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), yaw)
    n = 500
    acc = np.tile(quat.rotate(quat.conjugate(q_true), [0.0, 0.0, 9.81]), (n, 1))
    mag = np.tile(quat.rotate(quat.conjugate(q_true), EARTH_FIELD_UT), (n, 1))
    gyr = np.zeros((n, 3))
    q9 = estimators.estimate(gyr, acc, mag, 100.0)
    assert np.degrees(quat.angle_between(q9[-1], q_true)) < 0.5
    q6 = estimators.estimate(gyr, acc, None, 100.0)
    assert abs(np.degrees(quat.to_euler(q6[-1])[2])) < 0.5  # 6D: heading stays at its start, 0


def test_a_magnetic_disturbance_is_rejected_and_heading_holds():
    n = 3000
    gyr = np.zeros((n, 3)) + np.random.default_rng(3).normal(0, 0.002, (n, 3))
    acc = np.tile([0.0, 0.0, 9.81], (n, 1))
    mag = np.tile(EARTH_FIELD_UT, (n, 1)).astype(float)
    mag[1000:2000] += [40.0, 20.0, 10.0]  # a magnet nearby for 10 s
    q = estimators.estimate(gyr, acc, mag, 100.0)
    heading = np.degrees(np.abs(quat.to_euler(q)[:, 2]))
    assert heading[1000:2000].max() < 2.0
    f = FilterBank(100.0, 1)
    for i in range(1500):
        f.step([0], gyr[i][None], acc[i][None], mag[i][None])
    assert f.mag_disturbed[0]


def test_offline_smoother_is_at_least_as_good_as_the_forward_filter():
    gyr, acc, mag, q_true = _wobble(4000, seed=4)
    fwd = estimators.estimate(gyr, acc, mag, 100.0)
    off = estimators.estimate(gyr, acc, mag, 100.0, method="two-stage-ekf-offline")
    rms = lambda q: np.sqrt(np.mean(np.degrees(quat.angle_between(q[500:], q_true[500:])) ** 2))  # noqa: E731
    assert rms(off) <= rms(fwd) * 1.02


def test_estimate_many_equals_estimate_one_by_one():
    recs = [_wobble(300, seed=s)[:3] for s in (5, 6)]
    recs[1] = (recs[1][0][:200], recs[1][1][:200], None)
    many = estimators.estimate_many(recs, 100.0)
    for (g, a, m), q in zip(recs, many):
        np.testing.assert_allclose(q, estimators.estimate(g, a, m, 100.0), atol=1e-9)


def test_per_instance_parameters_tune_each_instance():
    gyr, acc, mag, _ = _wobble(300)
    bank = FilterBank(100.0, 2, acc_noise=np.array([0.02, 0.5]))
    for i in range(300):
        out = bank.step([0, 1], np.repeat(gyr[i][None], 2, 0), np.repeat(acc[i][None], 2, 0), np.repeat(mag[i][None], 2, 0))
    single = estimators.estimate(gyr, acc, mag, 100.0, acc_noise=0.5)
    np.testing.assert_allclose(out[1], single[-1], atol=1e-9)
    assert not math.isclose(out[0][0], out[1][0], abs_tol=1e-12)


def test_a_steady_turn_is_not_taken_for_rest_and_absorbed_as_bias():
    # a turntable at a constant 300 °/s: gyro steady, accelerometer steady — but not at rest
    n = 800
    w = np.radians(300.0)
    yaw = w * np.arange(n) / 100.0
    q_true = quat.from_axis_angle(np.broadcast_to([0.0, 0.0, 1.0], (n, 3)), yaw)
    gyr = np.tile([0.0, 0.0, w], (n, 1))
    acc = np.tile([0.0, 0.0, 9.81], (n, 1))
    mag = quat.rotate(quat.conjugate(q_true), np.broadcast_to(EARTH_FIELD_UT, (n, 3)))
    f = TwoStageEKF(100.0, backend="python")
    q = np.array([f.update(g, a, m) for g, a, m in zip(gyr, acc, mag)])
    assert not f.state.at_rest
    assert abs(f.bias[2]) < 0.01
    assert np.degrees(quat.angle_between(q[-1], q_true[-1])) < 2.0


def test_online_filter_through_the_kernel_equals_the_python_reference_and_shares_its_state():
    from estimators.bank import kernel_status

    if not kernel_status()[0]:
        pytest.skip(f"compiled kernel unavailable: {kernel_status()[1]}")
    gyr, acc, mag, _ = _wobble(1500)
    gyr, acc, mag = _with_garbage(gyr, acc, mag)
    ref, fast = TwoStageEKF(100.0, backend="python"), TwoStageEKF(100.0, backend="c")
    for i in range(len(gyr)):
        m = None if i % 7 == 0 else mag[i]
        np.testing.assert_allclose(fast.update(gyr[i], acc[i], m), ref.update(gyr[i], acc[i], m), atol=1e-9)
    a, b = ref.state, fast.state
    assert (a.skipped, a.mag_skipped, a.fused, a.at_rest) == (b.skipped, b.mag_skipped, b.fused, b.at_rest)
    np.testing.assert_allclose(b.P, a.P, atol=1e-9)
    saved = fast.state  # a value: assigning it back restores the filter
    q1 = fast.update(gyr[10], acc[10], mag[10])
    fast.state = saved
    np.testing.assert_array_equal(fast.update(gyr[10], acc[10], mag[10]), q1)
