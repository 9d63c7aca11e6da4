"""The offline method (fixed-interval RTS smoother in both directions, ``estimators.smoother``):
never worse than the causal filter on simulated recordings with a known truth — rest periods,
fast combined motion, magnetic disturbances, other sensors' noise figures — and the kernel's
recording of the whole covariance equal to the scalar fallback's."""

import numpy as np
import pytest

import estimators
from estimators import quaternion as quat
from estimators.bank import FilterBank, kernel_status
from estimators.frames import EARTH_FIELD_UT, GRAVITY

RATE = 100.0


def simulate(seconds=60.0, seed=0, fast=1.0, rest=((0.0, 3.0),), magnet=(), room=(), lin_acc=1.0,
             gyr_noise=0.003, gyr_bias=0.01, acc_noise=0.03, mag_noise=0.3, rate=RATE):
    """A sensor turning about all axes with a linear jiggle, still in the ``rest`` intervals (s),
    with ``magnet`` intervals (s) where a nearby magnet adds a 30 µT field that turns with the
    sensor (an attached magnet: the field's norm and direction change) and ``room`` intervals
    where the earth-frame field is turned by 7° about the vertical with its norm and dip kept (a
    disturbance the magnetometer cannot see).  Returns gyr, acc, mag, truth.  The truth is
    integrated at 10× the sample rate from a continuous rate; gyro sample i is that rate at the
    sample instant.  Both methods run with their defaults (the same output timing)."""
    rng = np.random.default_rng(seed)
    n = int(seconds * rate)
    sub = 10
    t = np.arange(n * sub) / (rate * sub)
    moving = np.ones_like(t)
    for a, b in rest:
        ramp = np.clip(np.minimum(t - a, b - t) / 0.5, 0.0, 1.0)  # half-second ramps in and out
        moving *= 1.0 - ramp
    freqs = rng.uniform(0.1, 1.5, (3, 3)) * fast
    amps = rng.uniform(0.5, 2.0, (3, 3)) * fast
    phases = rng.uniform(0, 2 * np.pi, (3, 3))
    w = np.stack([sum(amps[a, k] * np.sin(2 * np.pi * freqs[a, k] * t + phases[a, k]) for k in range(3))
                  for a in range(3)], axis=1) * moving[:, None]
    q = np.empty((len(t), 4))
    q[0] = quat.normalize(rng.normal(size=4))
    step = quat.exp_map(w[:-1] / (rate * sub))
    for i in range(1, len(t)):
        q[i] = quat.multiply(q[i - 1], step[i - 1])
    q = quat.normalize(q[::sub])
    w = w[::sub]
    ts = t[::sub]
    lin = lin_acc * fast * np.stack([np.sin(2.1 * ts + 1), np.sin(1.7 * ts), 0.5 * np.sin(3.3 * ts + 2)], axis=1)
    lin *= moving[::sub, None]
    acc = quat.rotate(quat.conjugate(q), lin + [0.0, 0.0, GRAVITY])
    field = np.tile(np.asarray(EARTH_FIELD_UT, dtype=float), (n, 1))
    for a, b in room:
        inside = (ts >= a) & (ts < b)
        field[inside] = quat.rotate(quat.from_axis_angle([0.0, 0.0, 1.0], np.radians(7.0)), field[inside])
    mag = quat.rotate(quat.conjugate(q), field)
    for a, b in magnet:
        inside = (ts >= a) & (ts < b)
        mag[inside] += np.array([20.0, -15.0, 15.0])  # sensor frame: attached to the sensor
    gyr = w + rng.normal(0.0, gyr_bias, 3) + rng.normal(0.0, gyr_noise, (n, 3))
    return gyr, acc + rng.normal(0, acc_noise, (n, 3)), mag + rng.normal(0, mag_noise, (n, 3)), q


def rms(q, q_true, skip=300):
    return float(np.sqrt(np.mean(np.degrees(quat.angle_between(q[skip:], q_true[skip:])) ** 2)))


CASES = {
    "rest-and-motion": dict(seed=1, rest=((0.0, 3.0), (20.0, 26.0), (45.0, 50.0))),
    "fast-combined": dict(seed=2, fast=2.0, lin_acc=3.0),
    "slow-rotation": dict(seed=3, fast=0.3, lin_acc=0.2),
    "attached-magnet": dict(seed=4, magnet=((15.0, 35.0),)),
    "magnet-at-the-end": dict(seed=5, magnet=((45.0, 60.0),)),
    "turned-room-field": dict(seed=12, room=((5.0, 25.0), (30.0, 50.0)), rest=((0.0, 3.0), (25.0, 30.0), (50.0, 55.0))),
    "noisy-low-cost-sensor": dict(seed=6, gyr_noise=0.02, gyr_bias=0.05, acc_noise=0.3, mag_noise=2.0),
}


@pytest.mark.parametrize("name", list(CASES))
def test_offline_is_not_worse_than_the_causal_filter_on_simulated_motion(name):
    gyr, acc, mag, q_true = simulate(**CASES[name])
    causal = rms(estimators.estimate(gyr, acc, mag, RATE), q_true)
    offline = rms(estimators.estimate(gyr, acc, mag, RATE, method="two-stage-ekf-offline"), q_true)
    assert offline <= causal, (offline, causal)


def tilt_rms(q, q_true, skip=300):
    """RMS angle (degrees) between the estimated and the true vertical, in the sensor frame."""
    up = np.broadcast_to([0.0, 0.0, 1.0], (len(q), 3))
    cos = np.einsum("ij,ij->i", quat.rotate(quat.conjugate(q), up), quat.rotate(quat.conjugate(q_true), up))
    return float(np.sqrt(np.mean(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))[skip:] ** 2)))


def test_offline_without_magnetometer_keeps_tilt_at_least_as_well():
    gyr, acc, _, q_true = simulate(seed=7, fast=2.0, lin_acc=2.0)
    causal = tilt_rms(estimators.estimate(gyr, acc, None, RATE), q_true)
    offline = tilt_rms(estimators.estimate(gyr, acc, None, RATE, method="two-stage-ekf-offline"), q_true)
    assert offline <= causal, (offline, causal)


def test_offline_handles_garbage_samples_and_short_or_empty_input():
    gyr, acc, mag, _ = simulate(seconds=5.0, seed=8)
    gyr[10] = np.nan
    acc[20] = np.inf
    mag[30] = np.nan
    q = estimators.estimate(gyr, acc, mag, RATE, method="two-stage-ekf-offline")
    assert q.shape == (len(gyr), 4) and np.all(np.isfinite(q))
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert estimators.estimate(gyr[:1], acc[:1], mag[:1], RATE, method="two-stage-ekf-offline").shape == (1, 4)
    assert estimators.estimate(np.empty((0, 3)), np.empty((0, 3)), None, RATE,
                               method="two-stage-ekf-offline").shape == (0, 4)


@pytest.mark.skipif(not kernel_status()[0], reason=f"compiled kernel not built: {kernel_status()[1]}")
def test_the_kernel_records_the_whole_covariance_as_the_scalar_fallback_does():
    gyr, acc, mag, _ = simulate(seconds=4.0, seed=9)
    gyr[50] = np.nan
    G, A, M = (np.stack([x, x[::-1]], axis=1) for x in (gyr, acc, mag))
    got = FilterBank(RATE, 2, backend="c").run([0, 1], G, A, M, keep=("P_full", "P_att"))
    want = FilterBank(RATE, 2, backend="python").run([0, 1], G, A, M, keep=("P_full", "P_att"))
    np.testing.assert_allclose(got["P_full"], want["P_full"], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(got["P_full"][..., :3, :3], got["P_att"])
