"""Ground truth: a simulated suit (60 s walk after an N-pose, random mounts, noise and gyro bias)
through the real two-stage EKF, N-pose calibration and kinematics; joint angles against the truth.

The estimator runs as the server runs it: one ``estimators.FilterBank`` instance per segment,
all stepped together (the bank agrees with ``estimators.estimate(..., "two-stage-ekf")``, which
runs the same bank one sensor at a time, ~10× slower here).  9D: the simulated field is
undisturbed.
"""

from __future__ import annotations

import numpy as np
import pytest

import estimators
from skeleton import calibrate, forward_kinematics, joint_angles, load_preset
from skeleton.simulate import simulate_suit

RATE = 100.0
N_POSE_S = 3.0
WALK_S = 60.0
LIMIT_DEG = 3.0


def _estimate_all(rec: dict) -> dict[str, np.ndarray]:
    names = list(rec)
    gyr = np.stack([rec[s].gyr for s in names], axis=1)
    acc = np.stack([rec[s].acc for s in names], axis=1)
    mag = np.stack([rec[s].mag for s in names], axis=1)
    bank = estimators.FilterBank(RATE, len(names))
    idx = np.arange(len(names))
    out = np.empty(gyr.shape[:2] + (4,))
    for k in range(len(gyr)):
        out[k] = bank.step(idx, gyr[k], acc[k], mag[k])
    return {s: out[:, i] for i, s in enumerate(names)}


@pytest.fixture(scope="module")
def walk_result():
    model = load_preset("full_body", 1.75)
    rec = simulate_suit(model, "walk", N_POSE_S + WALK_S, rate_hz=RATE, seed=0, n_pose_s=N_POSE_S)
    est = _estimate_all(rec)
    t = rec["pelvis"].t
    window = (t >= N_POSE_S - 2.0) & (t < N_POSE_S - 0.1)  # the last ~2 s of the N-pose
    cal = calibrate(model, "n-pose", {s: q[window] for s, q in est.items()}, {s: rec[s].gyr[window] for s in rec})
    segments = cal.apply_all(est)
    truth = {s: c.q_segment for s, c in rec.items()}
    # the bank is the contract's estimator: estimate(..., "two-stage-ekf") gives the same numbers
    head = slice(0, int(5 * RATE))
    c = rec["foot_l"]
    one = estimators.estimate(c.gyr[head], c.acc[head], c.mag[head], RATE, method="two-stage-ekf")
    np.testing.assert_allclose(one, est["foot_l"][head], atol=1e-9)
    return model, t, cal, segments, truth


def test_walk_joint_angles_are_within_3_degrees_rmse_after_an_n_pose(walk_result):
    model, t, cal, segments, truth = walk_result
    walking = t >= N_POSE_S
    est = joint_angles(model, segments)
    ref = joint_angles(model, truth)
    assert set(est) == set(ref) and len(ref) == 14
    report = {}
    for joint, series in ref.items():
        err = est[joint].degrees[walking] - series.degrees[walking]
        report[joint] = np.sqrt(np.mean(err ** 2, axis=0))
    lines = "\n".join(f"{j:11s} " + " ".join(f"{n}={v:.2f}" for n, v in zip(ref[j].names, r)) for j, r in report.items())
    print("\njoint-angle RMSE (deg) over the walk:\n" + lines)
    worst = max(float(r.max()) for r in report.values())
    assert worst <= LIMIT_DEG, f"worst joint-angle RMSE {worst:.2f}° > {LIMIT_DEG}°:\n{lines}"


def test_the_calibrated_body_is_upright_and_the_calibration_was_still(walk_result):
    model, t, cal, segments, truth = walk_result
    for s, (tilt, still) in cal.quality.items():
        assert tilt < 1.0 and still < 3.0, s
    pos = forward_kinematics(model, {s: q[t < N_POSE_S] for s, q in segments.items()})
    # in the N-pose the head sits above the pelvis and the feet below it
    assert np.all(pos["head"][:, 2] > pos["pelvis"][:, 2] + 0.4)
    assert np.all(pos["foot_l"][:, 2] < 0.15)
