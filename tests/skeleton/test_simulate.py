"""The suit simulator: seamless streaming, physically consistent sensor signals, noise and bias."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimators import quaternion as quat
from skeleton import joint_angles, load_preset
from skeleton.simulate import GRAVITY, SuitSimulator, simulate_suit

RATE = 100.0


@pytest.fixture(scope="module")
def model():
    return load_preset("full_body", 1.75)


def test_reads_continue_seamlessly_whatever_the_chunking(model):
    whole = simulate_suit(model, "walk", 6.0, rate_hz=RATE, seed=11)
    sim = SuitSimulator(model, "walk", rate_hz=RATE, seed=11)
    parts = [sim.read(n) for n in (1, 7, 0, 130, 62, 250, 150)]  # the last one after the blend
    assert sim.time_s == pytest.approx(6.0)
    for s in model.names:
        for field in ("t", "gyr", "acc", "mag", "q_sensor", "q_segment"):
            joined = np.concatenate([getattr(p[s], field) for p in parts])
            np.testing.assert_array_equal(joined, getattr(whole[s], field), err_msg=f"{s}.{field}")
    assert np.all(np.diff(whole["pelvis"].t) > 0)


def test_shapes_and_the_truth_follow_the_contract(model):
    sim = SuitSimulator(model, "squat", seed=2)
    chunk = sim.read(10)
    assert set(chunk) == set(model.names) == set(sim.mounts)
    c = chunk["thigh_r"]
    assert c.t.shape == (10,) and c.gyr.shape == c.acc.shape == c.mag.shape == (10, 3)
    assert c.q_sensor.shape == c.q_segment.shape == (10, 4)
    # q_segment = q_sensor ⊗ q_mount
    np.testing.assert_allclose(np.abs(np.sum(quat.multiply(c.q_sensor, sim.mounts["thigh_r"]) * c.q_segment, axis=1)), 1.0, atol=1e-12)


def test_an_accelerometer_at_rest_reads_plus_g_along_its_up_axis(model):
    rec = simulate_suit(model, "walk", 2.5, rate_hz=RATE, seed=4, noise=False)  # still in the N-pose
    for s, c in rec.items():
        np.testing.assert_allclose(quat.rotate(c.q_sensor, c.acc), np.tile([0.0, 0.0, GRAVITY], (len(c.t), 1)), atol=1e-6)
        np.testing.assert_allclose(c.gyr, 0.0, atol=1e-9)


def test_the_magnetometer_sees_the_earth_field_in_the_sensor_frame(model):
    rec = simulate_suit(model, "arm-swing", 6.0, rate_hz=RATE, seed=4, noise=False)
    for s, c in rec.items():
        np.testing.assert_allclose(quat.rotate(c.q_sensor, c.mag), np.tile([0.0, 20.0, -40.0], (len(c.t), 1)), atol=1e-9)


@pytest.mark.parametrize("motion", ["walk", "arm-swing", "squat"])
def test_the_gyroscope_integrates_to_the_true_orientation(model, motion):
    rate = 1000.0
    rec = simulate_suit(model, motion, 5.0, rate_hz=rate, seed=6, n_pose_s=1.0, noise=False)
    for s in ("foot_l", "forearm_r", "pelvis"):
        c = rec[s]
        q = c.q_sensor[0]
        worst = 0.0
        for k in range(1, len(c.t)):
            q = quat.normalize(quat.multiply(q, quat.exp_map(0.5 * (c.gyr[k - 1] + c.gyr[k]) / rate)))
            worst = max(worst, quat.angle_between(q, c.q_sensor[k]))
        assert math.degrees(worst) < 0.05, (motion, s)


def test_over_whole_strides_the_accelerometer_averages_to_gravity(model):
    # the velocity of every body point repeats each stride, so linear acceleration averages out
    rec = simulate_suit(model, "walk", 5.0 + 10 / 0.9, rate_hz=RATE, seed=8, n_pose_s=1.0, noise=False)
    t = rec["pelvis"].t
    sel = t >= t[-1] - 9 / 0.9  # nine whole strides in steady walking
    for s, c in rec.items():
        earth = quat.rotate(c.q_sensor[sel], c.acc[sel])
        np.testing.assert_allclose(earth.mean(axis=0), [0.0, 0.0, GRAVITY], atol=0.05, err_msg=s)
        assert np.linalg.norm(c.acc[sel], axis=1).max() > GRAVITY + 1.0  # the limbs do accelerate


def test_noise_and_a_constant_gyro_bias_appear_only_with_noise(model):
    sim = SuitSimulator(model, "still", seed=9, noise=True)
    rec = sim.read(3000)
    for s in ("pelvis", "hand_l"):
        g = rec[s].gyr
        np.testing.assert_allclose(g.mean(axis=0), sim.gyr_bias[s], atol=3 * sim.sensor_noise.gyr_rad_s / math.sqrt(3000) + 1e-4)
        assert g.std(axis=0) == pytest.approx([sim.sensor_noise.gyr_rad_s] * 3, rel=0.1)
        assert np.linalg.norm(sim.gyr_bias[s]) > 0
    clean = SuitSimulator(model, "still", seed=9, noise=False)
    assert np.all(clean.read(100)["pelvis"].gyr == 0.0)


def test_mounts_are_random_per_seed_and_the_pelvis_sensor_faces_backwards(model):
    a, b = SuitSimulator(model, seed=1), SuitSimulator(model, seed=2)
    assert all(quat.angle_between(a.mounts[s], b.mounts[s]) > 1e-3 for s in model.names)
    again = SuitSimulator(model, seed=1)
    assert all(np.array_equal(a.mounts[s], again.mounts[s]) for s in model.names)
    # the sensor's z axis, seen in the pelvis frame, points out of the back (−x)
    z_in_pelvis = quat.rotate(quat.conjugate(a.mounts["pelvis"]), [0.0, 0.0, 1.0])
    np.testing.assert_allclose(z_in_pelvis, [-1.0, 0.0, 0.0], atol=1e-12)


def _angles(model, motion, seconds=12.0):
    rec = simulate_suit(model, motion, seconds, rate_hz=50.0, seed=1, noise=False)
    t = rec["pelvis"].t
    return t, joint_angles(model, {s: c.q_segment for s, c in rec.items()})


def test_walking_has_a_normal_gait_pattern(model):
    t, ja = _angles(model, "walk")
    steady = t > 5.0
    knee = ja["knee_l"].degrees[steady, 0]
    hip = ja["hip_r"].degrees[steady, 0]
    assert 0.0 < knee.min() < 20.0 and 50.0 < knee.max() < 70.0  # a near-straight stance knee, a ~60° swing peak
    assert -25.0 < hip.min() < -10.0 and 25.0 < hip.max() < 40.0
    assert np.all(ja["knee_l"].degrees[t < 3.0] == pytest.approx(0.0, abs=1e-9))  # the N-pose first


def test_walking_plants_each_stance_foot(model):
    sim = SuitSimulator(model, "walk", seed=3, noise=False)
    t = np.arange(6.0, 6.0 + 10 / 0.9, 0.005)  # ten steady strides
    _, _, pos = sim._pose(t)
    names = list(sim.segments)
    for foot in ("foot_l", "foot_r"):
        ankle = pos[:, names.index(foot)]
        speed = np.linalg.norm(np.diff(ankle, axis=0), axis=1) / 0.005
        still = speed < 1e-3
        assert 0.55 < still.mean() < 0.65, foot  # stance: 60 % of the stride
        assert np.ptp(ankle[1:][still, 2]) < 1e-6  # on the ground
        assert ankle[:, 2].max() > ankle[:, 2].min() + 0.05  # and lifted in swing
    travel = pos[-1, 0, :2] - pos[0, 0, :2]
    assert np.linalg.norm(travel) / (t[-1] - t[0]) == pytest.approx(0.55 * 1.75 * 0.9, rel=0.01)


def test_squat_bends_the_knees_and_keeps_the_left_foot_planted(model):
    from skeleton import forward_kinematics

    rec = simulate_suit(model, "squat", 9.0, rate_hz=50.0, seed=1, noise=False)
    q = {s: c.q_segment for s, c in rec.items()}
    ja = joint_angles(model, q)
    assert ja["knee_r"].degrees[:, 0].max() == pytest.approx(110.0, abs=1.0)
    sim = SuitSimulator(model, "squat", rate_hz=50.0, seed=1, noise=False)
    _, _, pos = sim._pose(rec["pelvis"].t)
    ankle = pos[:, list(sim.segments).index("foot_l")]
    np.testing.assert_allclose(ankle - ankle[0], 0.0, atol=1e-9)
    assert pos[:, 0, 2].min() < pos[0, 0, 2] - 0.2  # the pelvis goes down
    assert set(forward_kinematics(model, q)) == set(model.names)


def test_still_stays_in_the_n_pose_and_arm_swing_moves_the_elbows(model):
    t, ja = _angles(model, "still", 6.0)
    for j in ja.values():
        np.testing.assert_allclose(j.degrees, 0.0, atol=1e-9)
    t, ja = _angles(model, "arm-swing", 8.0)
    elbow = ja["elbow_r"].degrees[t > 5.0, 0]
    assert elbow.max() - elbow.min() > 60.0


def test_bad_arguments_are_refused(model):
    with pytest.raises(ValueError, match="unknown motion 'dance'"):
        SuitSimulator(model, "dance")
    with pytest.raises(ValueError, match="rate_hz"):
        SuitSimulator(model, rate_hz=0.0)
    with pytest.raises(ValueError, match="n must be"):
        SuitSimulator(model).read(-1)


@pytest.mark.parametrize("motion", ["walk", "squat", "arm-swing"])
def test_tabulated_steady_motion_equals_the_motion_computed_directly(model, motion):
    sim = SuitSimulator(model, motion, rate_hz=RATE, seed=3, noise=False)
    sim.read(2500)  # well past the first repeat of the steady motion (10 s for the walk)
    later = sim.read(50)
    assert sim._table and len(sim._table[1]) in (1000, 250, 100)
    direct = sim._clean(2500 + np.arange(50))
    names = list(sim.segments)
    for s in ("pelvis", "foot_r", "hand_l"):
        i = names.index(s)
        np.testing.assert_allclose(later[s].gyr, direct[:, i, 0:3], atol=1e-6)
        np.testing.assert_allclose(later[s].acc, direct[:, i, 3:6], atol=1e-5)
        np.testing.assert_allclose(later[s].mag, direct[:, i, 6:9], atol=1e-9)
        np.testing.assert_allclose(np.abs(np.sum(later[s].q_sensor * direct[:, i, 9:13], axis=1)), 1.0, atol=1e-12)


def test_the_held_pose_is_static_and_equal_to_the_motion_at_its_start(model):
    sim = SuitSimulator(model, "walk", rate_hz=RATE, seed=5, noise=False)
    held = sim.read(250)
    direct = sim._clean(np.arange(250))
    names = list(sim.segments)
    for s in ("pelvis", "shank_r"):
        i = names.index(s)
        np.testing.assert_array_equal(held[s].acc, direct[:, i, 3:6])
        np.testing.assert_array_equal(held[s].q_segment, direct[:, i, 13:17])
