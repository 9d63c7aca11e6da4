"""Calibration: N-pose and T-pose recover the mounting rotations, refusals say why, heading reset,
serialisation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from estimators import quaternion as quat
from skeleton import Calibration, CalibrationError, calibrate, joint_angles, load_preset, pose_orientation
from skeleton.rotations import yaw_quaternion
from skeleton.simulate import simulate_suit

RATE = 100.0


def _window(rec, t0, t1):
    t = next(iter(rec.values())).t
    sel = (t >= t0) & (t < t1)
    return {s: c.q_sensor[sel] for s, c in rec.items()}, {s: c.gyr[sel] for s, c in rec.items()}


@pytest.fixture(scope="module")
def model():
    return load_preset("full_body", 1.75)


@pytest.fixture(scope="module")
def walk(model):
    return simulate_suit(model, "walk", 6.0, rate_hz=RATE, seed=3, n_pose_s=3.0)


def _true_mounts(model, seed):
    from skeleton.simulate import SuitSimulator

    sim = SuitSimulator(model, "walk", seed=seed, n_pose_s=3.0)
    return sim.mounts, sim.heading_deg


def test_n_pose_recovers_the_true_mounting_rotations(model, walk):
    quats, gyr = _window(walk, 0.5, 2.5)
    cal = calibrate(model, "n-pose", quats, gyr)
    mounts, heading = _true_mounts(model, 3)
    assert cal.segments == set(model.names)
    assert cal.heading_deg == pytest.approx(heading, abs=1e-6)
    for s in model.names:
        assert math.degrees(quat.angle_between(cal.mounts[s], mounts[s])) < 1e-4
    # applied to the whole walk: the true segment orientations, in the body heading frame
    for s, c in walk.items():
        expect = quat.multiply(quat.conjugate(yaw_quaternion(math.radians(heading))), c.q_segment)
        assert np.degrees(quat.angle_between(cal.apply(s, c.q_sensor), expect)).max() < 1e-4
        assert np.degrees(quat.angle_between(cal.apply(s, c.q_sensor, frame="earth"), c.q_segment)).max() < 1e-4
    assert cal.quality["pelvis"][0] < 0.05 and cal.quality["pelvis"][1] < 1.0


def test_quality_reports_tilt_spread_and_mean_gyro_norm(model, walk):
    quats, gyr = _window(walk, 0.5, 2.5)
    cal = calibrate(model, "n-pose", quats, gyr)
    for s in model.names:
        tilt, still = cal.quality[s]
        assert still == pytest.approx(np.degrees(np.linalg.norm(gyr[s], axis=1).mean()))
        assert 0.0 <= tilt < 0.01  # noise-free orientations of a still subject


def test_t_pose_recovers_mounts_and_reads_ninety_degrees_of_shoulder_abduction(model):
    rng = np.random.default_rng(5)
    heading = 1.1
    q_h = yaw_quaternion(heading)
    mounts = {s: quat.normalize(rng.standard_normal(4)) for s in model.names}
    seg = {s: quat.multiply(q_h, pose_orientation("t-pose", s)) for s in model.names}
    # the pelvis sensor worn as documented: its z axis out of the back (segment −x)
    mounts["pelvis"] = quat.conjugate(quat.multiply(quat.from_two_vectors([0, 0, 1.0], [-1.0, 0, 0]), quat.from_axis_angle([0, 0, 1.0], 0.7)))
    sensors = {s: np.tile(quat.multiply(seg[s], quat.conjugate(mounts[s])), (50, 1)) for s in model.names}
    gyr = {s: np.zeros((50, 3)) for s in model.names}
    cal = calibrate(model, "t-pose", sensors, gyr)
    assert cal.pose == "t-pose"
    assert math.radians(cal.heading_deg) == pytest.approx(heading)
    for s in model.names:
        assert math.degrees(quat.angle_between(cal.mounts[s], mounts[s])) < 1e-4
    ja = joint_angles(model, cal.apply_all({s: q[0] for s, q in sensors.items()}))
    for side in ("l", "r"):
        np.testing.assert_allclose(ja[f"shoulder_{side}"].degrees, [90.0, 0.0, 0.0], atol=1e-6)
        np.testing.assert_allclose(ja[f"elbow_{side}"].degrees, [0.0, 0.0, 0.0], atol=1e-6)


def test_a_moving_subject_is_refused_with_the_segments_that_move(model, walk):
    quats, gyr = _window(walk, 4.5, 6.0)
    with pytest.raises(CalibrationError, match=r"moving .*shank_l .*°/s.*hold the n-pose still"):
        calibrate(model, "n-pose", quats, gyr)


def test_a_missing_sensor_is_refused_by_name(model, walk):
    quats, gyr = _window(walk, 0.5, 2.5)
    del quats["hand_r"], gyr["hand_r"]
    with pytest.raises(CalibrationError, match="no data from the sensor of hand_r"):
        calibrate(model, "n-pose", quats, gyr)


def test_bad_data_and_bad_requests_are_refused_clearly(model, walk):
    quats, gyr = _window(walk, 0.5, 2.5)
    bad = dict(quats)
    bad["torso"] = bad["torso"].copy()
    bad["torso"][3, 1] = np.nan
    with pytest.raises(CalibrationError, match="torso.*NaN"):
        calibrate(model, "n-pose", bad, gyr)
    with pytest.raises(CalibrationError, match="too few samples"):
        calibrate(model, "n-pose", {s: q[:3] for s, q in quats.items()}, {s: g[:3] for s, g in gyr.items()})
    with pytest.raises(CalibrationError, match="unknown calibration pose"):
        calibrate(model, "a-pose", quats, gyr)


def test_sensors_outside_the_body_model_are_not_calibrated(walk):
    legs = load_preset("lower_body", 1.75)
    quats, gyr = _window(walk, 0.5, 2.5)  # all 15 sensors of the full suit
    cal = calibrate(legs, "n-pose", quats, gyr)
    assert cal.segments == set(legs.names)
    assert set(cal.apply_all(quats)) == set(legs.names)


def test_a_pelvis_sensor_facing_up_gives_no_heading_and_is_refused(model, walk):
    quats, gyr = _window(walk, 0.5, 2.5)
    quats = dict(quats)
    quats["pelvis"] = np.tile(quat.identity(), (len(gyr["pelvis"]), 1))  # z axis vertical
    with pytest.raises(CalibrationError, match="within 30° of vertical"):
        calibrate(model, "n-pose", quats, gyr)
    cal = calibrate(model, "n-pose", quats, gyr, heading_deg=30.0)  # a known heading still works
    assert cal.heading_deg == pytest.approx(30.0)


def test_heading_reset_realigns_heading_and_keeps_the_mounts(model, walk):
    quats, gyr = _window(walk, 0.5, 2.5)
    cal = calibrate(model, "n-pose", quats, gyr)
    turn = yaw_quaternion(math.radians(90.0))  # the subject turned left by 90°
    turned = {s: quat.multiply(turn, q) for s, q in quats.items()}
    before = cal.apply("pelvis", turned["pelvis"][0])
    assert np.degrees(quat.angle_between(before, yaw_quaternion(math.radians(90.0)))) < 1e-4
    reset = cal.heading_reset({"pelvis": turned["pelvis"]})
    assert reset.heading_deg == pytest.approx(((cal.heading_deg + 90.0 + 180.0) % 360.0) - 180.0)
    for s in model.names:
        np.testing.assert_array_equal(reset.mounts[s], cal.mounts[s])
    after = reset.apply("pelvis", turned["pelvis"][0])
    assert math.degrees(quat.angle_between(after, quat.identity())) < 1e-4
    with pytest.raises(CalibrationError, match="needs the sensor of segment 'pelvis'"):
        cal.heading_reset({"torso": quats["torso"]})


def test_calibration_round_trips_through_json(model, walk):
    quats, gyr = _window(walk, 0.5, 2.5)
    cal = calibrate(model, "n-pose", quats, gyr)
    doc = json.loads(json.dumps(cal.to_dict()))
    back = Calibration.from_dict(doc)
    assert back.pose == cal.pose and back.heading_deg == cal.heading_deg and back.segments == cal.segments
    for s in model.names:
        np.testing.assert_allclose(back.mounts[s], cal.mounts[s], atol=1e-15)
        assert back.quality[s] == pytest.approx(cal.quality[s])
    doc["mounts"]["torso"] = [2.0, 0.0, 0.0, 0.0]
    with pytest.raises(CalibrationError, match="mounts.torso is not a unit quaternion"):
        Calibration.from_dict(doc)
    with pytest.raises(CalibrationError, match="invalid calibration document"):
        Calibration.from_dict({"pose": "n-pose"})


def test_apply_refuses_an_uncalibrated_segment(model, walk):
    quats, gyr = _window(walk, 0.5, 2.5)
    cal = calibrate(model, "n-pose", quats, gyr)
    with pytest.raises(CalibrationError, match="'wing' is not calibrated"):
        cal.apply("wing", quat.identity())


def test_apply_stacked_gives_the_numbers_of_apply_segment_by_segment_to_rounding(model, walk):
    quats, gyr = _window(walk, 0.5, 2.5)
    cal = calibrate(model, "n-pose", quats, gyr)
    names = ["thigh_l", "pelvis", "hand_r"]
    stacked = np.stack([walk[s].q_sensor for s in names], axis=1)  # (T, 3, 4)
    stacked[4, 1] = 0.0  # a bad quaternion: NaN in both
    for frame in ("heading", "earth"):
        got = cal.apply_stacked(names, stacked, frame)
        for k, s in enumerate(names):
            want = cal.apply(s, stacked[:, k], frame)
            assert np.array_equal(np.isnan(got[:, k]), np.isnan(want)) and np.isnan(want[4]).all() == (k == 1)
            np.testing.assert_allclose(got[:, k], want, rtol=0, atol=1e-15)
    with pytest.raises(CalibrationError, match="wing"):
        cal.apply_stacked(["pelvis", "wing"], stacked[:, :2])


@pytest.mark.parametrize("motion", ["walk", "squat", "arm-swing"])
def test_with_true_sensor_orientations_calibrated_joint_angles_are_exact(model, motion):
    rec = simulate_suit(model, motion, 8.0, rate_hz=RATE, seed=12, n_pose_s=3.0)
    quats, gyr = _window(rec, 0.8, 2.8)
    cal = calibrate(model, "n-pose", quats, gyr)
    got = joint_angles(model, cal.apply_all({s: c.q_sensor for s, c in rec.items()}))
    ref = joint_angles(model, {s: c.q_segment for s, c in rec.items()})
    for j in ref:
        np.testing.assert_allclose(got[j].degrees, ref[j].degrees, atol=1e-6, err_msg=j)


def test_a_simulated_t_pose_start_calibrates_exactly(model):
    rec = simulate_suit(model, "arm-swing", 7.0, rate_hz=RATE, seed=13, n_pose_s=3.0, start_pose="t-pose")
    quats, gyr = _window(rec, 0.8, 2.8)
    cal = calibrate(model, "t-pose", quats, gyr)
    got = joint_angles(model, cal.apply_all({s: c.q_sensor for s, c in rec.items()}))
    ref = joint_angles(model, {s: c.q_segment for s, c in rec.items()})
    np.testing.assert_allclose(ref["shoulder_l"].degrees[:250, 0], 90.0, atol=1e-9)  # the T-pose held
    for j in ref:
        np.testing.assert_allclose(got[j].degrees, ref[j].degrees, atol=1e-6, err_msg=j)


@pytest.mark.parametrize("preset", ["lower_body", "upper_body", "arm"])
def test_every_preset_simulates_and_calibrates(preset):
    body = load_preset(preset, 1.62)
    rec = simulate_suit(body, "arm-swing" if preset == "arm" else "walk", 6.0, rate_hz=RATE, seed=2)
    assert set(rec) == set(body.names)
    quats, gyr = _window(rec, 0.8, 2.8)
    cal = calibrate(body, "n-pose", quats, gyr)
    assert cal.heading_segment == ("torso" if preset == "arm" else "pelvis")
    got = joint_angles(body, cal.apply_all({s: c.q_sensor for s, c in rec.items()}))
    ref = joint_angles(body, {s: c.q_segment for s, c in rec.items()})
    assert got and set(got) == set(ref)
    for j in ref:
        np.testing.assert_allclose(got[j].degrees, ref[j].degrees, atol=1e-6, err_msg=j)
