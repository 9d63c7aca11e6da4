"""Root translation from foot contacts against the simulator's pelvis path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimators import quaternion as quat
from skeleton.rotations import yaw_quaternion
from skeleton import calibrate, load_preset
from skeleton.simulate import SuitSimulator
from skeleton.translation import root_translation
from tests.skeleton.helpers import fused

RATE = 100.0
N_POSE_S = 3.0
SPEED = 1.2
STEADY_S = N_POSE_S + 1.5


def _walk(seconds: float, seed: int = 2):
    model = load_preset("full_body", 1.75)
    sim = SuitSimulator(model, "walk", rate_hz=RATE, seed=seed, n_pose_s=N_POSE_S, speed_m_s=SPEED, cadence_spm=120.0)
    rec = sim.read(int(seconds * RATE))
    return model, sim, rec


def _check(model, sim, rec, q_segments, heading_deg: float = 0.0):
    """Distance error (fraction), final position error (m), range of the height error (m) and
    the true path length; the truth is turned into the frame of ``q_segments`` (the calibration's
    body heading frame: ``heading_deg``)."""
    t = rec["pelvis"].t
    tr = root_translation(model, t, q_segments, {f: rec[f].gyr for f in ("foot_l", "foot_r")})
    assert tr.available, tr.note
    truth = quat.rotate(yaw_quaternion(-math.radians(heading_deg)), sim.pelvis_position(t))
    start = t >= STEADY_S  # the blend into walking (first second) slides the simulated feet
    est_path = tr.root[-1, :2] - tr.root[start][0, :2]
    true_path = truth[-1, :2] - truth[start][0, :2]
    distance_err = abs(np.linalg.norm(est_path) - np.linalg.norm(true_path)) / np.linalg.norm(true_path)
    final_err = np.linalg.norm(est_path - true_path)
    vertical = tr.root[start, 2] - truth[start, 2]
    return distance_err, final_err, float(np.ptp(vertical)), np.linalg.norm(true_path)


@pytest.fixture(scope="module")
def walk30():
    return _walk(STEADY_S + 30.0 / SPEED + 0.1)


def test_true_orientations_walk_30_m_within_the_limits(walk30):
    model, sim, rec = walk30
    dist, final, vert, length = _check(model, sim, rec, {s: c.q_segment for s, c in rec.items()})
    assert length > 29.0
    assert dist <= 0.02 and final <= 0.5 and vert <= 0.05, (dist, final, vert)


def test_with_the_filter_in_the_loop_walk_30_m_within_the_limits(walk30):
    model, sim, rec = walk30
    q = fused(rec, RATE)
    t = rec["pelvis"].t
    window = (t >= N_POSE_S - 2.0) & (t < N_POSE_S - 0.1)
    cal = calibrate(model, "n-pose", {s: v[window] for s, v in q.items()}, {s: rec[s].gyr[window] for s in rec})
    dist, final, vert, _ = _check(model, sim, rec, cal.apply_all(q), cal.heading_deg)
    print(f"\nfiltered walk: distance error {100 * dist:.2f} %, final error {final:.3f} m, vertical range {vert:.3f} m")
    assert dist <= 0.02 and final <= 0.5 and vert <= 0.05, (dist, final, vert)


def test_no_feet_or_no_foot_sensor_keeps_the_root_fixed_and_says_why():
    upper = load_preset("upper_body", 1.75) if "upper_body" in __import__("skeleton").PRESETS else None
    model, sim, rec = _walk(6.0)
    t = rec["pelvis"].t
    q = {s: c.q_segment for s, c in rec.items()}
    tr = root_translation(model, t, q, {"foot_l": rec["foot_l"].gyr, "foot_r": None})
    assert not tr.available and "foot_r" in tr.note
    assert np.allclose(tr.root, [0.0, 0.0, model.root_height])
    if upper is not None:
        tr = root_translation(upper, t, {}, {})
        assert not tr.available and "no foot" in tr.note.replace("no foot_l", "no foot")


def test_from_orientations_alone_the_root_walks_as_from_the_gyroscopes(walk30):
    from skeleton.translation import root_from_orientations

    model, sim, rec = walk30
    t = rec["pelvis"].t
    q = {s: c.q_segment for s, c in rec.items()}
    tr = root_from_orientations(model, t, q, RATE)
    assert tr.available and np.all(np.isfinite(tr.root))
    truth = sim.pelvis_position(t)
    start = np.flatnonzero(t >= STEADY_S)[0]
    err = np.linalg.norm((tr.root[-1, :2] - tr.root[start, :2]) - (truth[-1, :2] - truth[start, :2]))
    assert err <= 0.5


def test_a_bvh_export_of_a_walk_carries_the_root_translation(tmp_path):
    from server.offline.export import export_session
    from tests.sessions.helpers import simulated_session

    path = simulated_session(tmp_path, duration_s=12.0, calibrate_at_s=2.5)
    out = tmp_path / "walk.bvh"
    report = export_session(path, "bvh", out)
    assert any("stance foot pinned" in n for n in report.notes)
    motion = out.read_text().split("MOTION", 1)[1].splitlines()
    rows = np.array([[float(x) for x in line.split()[:3]] for line in motion[3:] if line.strip()])
    travel = np.linalg.norm(rows[-1, [0, 2]] - rows[0, [0, 2]])  # BVH is y-up: x and z are horizontal
    assert travel > 3.0  # the walk moves the root (≈ 0.87 m/s for ~8 s)
    assert np.ptp(rows[:, 1]) < 0.2  # and keeps it at walking height
