"""Forward kinematics and joint angles: positions in the N-pose, anatomical signs, continuity."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimators import quaternion as quat
from skeleton import distal_positions, forward_kinematics, joint_angles, load_preset
from skeleton.rotations import axis_rotation, from_sequence, to_sequence

H = 1.75
X, Y, Z = 0, 1, 2


@pytest.mark.parametrize("seq", ["xyz", "xzy", "yxz", "yzx", "zxy", "zyx"])
def test_every_sequence_round_trips(seq):
    rng = np.random.default_rng(1)
    angles = np.stack([rng.uniform(-3.1, 3.1, 500), rng.uniform(-1.5, 1.5, 500), rng.uniform(-3.1, 3.1, 500)], axis=1)
    q = from_sequence(seq, angles)
    np.testing.assert_allclose(to_sequence(seq, q), angles, atol=1e-9)
    # intrinsic: the product of the three single-axis rotations, in order
    i, j, k = ("xyz".index(c) for c in seq)
    manual = quat.multiply(quat.multiply(axis_rotation(i, angles[:, 0]), axis_rotation(j, angles[:, 1])), axis_rotation(k, angles[:, 2]))
    np.testing.assert_allclose(manual, q, atol=1e-12)


def test_n_pose_joint_heights_follow_the_anthropometric_ratios():
    m = load_preset("full_body", H)
    ident = {s: quat.identity() for s in m.names}
    pos = forward_kinematics(m, ident)
    ends = distal_positions(m, ident, pos)
    assert pos["thigh_l"][2] == pytest.approx(0.530 * H)  # hip
    assert pos["shank_l"][2] == pytest.approx(0.285 * H)  # knee
    assert pos["foot_r"][2] == pytest.approx(0.039 * H)  # ankle
    assert pos["upper_arm_l"][2] == pytest.approx(0.818 * H)  # shoulder
    assert pos["forearm_r"][2] == pytest.approx(0.632 * H)  # elbow
    assert ends["hand_l"][2] == pytest.approx(0.378 * H)  # fingertip
    assert ends["head"][2] == pytest.approx(1.0 * H)  # top of the head
    assert pos["upper_arm_l"][1] - pos["upper_arm_r"][1] == pytest.approx(0.259 * H)  # shoulder width
    assert pos["upper_arm_l"][1] > 0  # y is the subject's left


def test_forward_kinematics_is_vectorised_over_time():
    m = load_preset("lower_body", H)
    rng = np.random.default_rng(2)
    q = {s: quat.normalize(rng.standard_normal((50, 4))) for s in m.names}
    batch = forward_kinematics(m, q, root_position=np.zeros((50, 3)))
    for k in (0, 17, 49):
        one = forward_kinematics(m, {s: v[k] for s, v in q.items()}, root_position=(0.0, 0.0, 0.0))
        for s in m.names:
            np.testing.assert_allclose(batch[s][k], one[s], atol=1e-12)


def test_flexed_knee_moves_the_ankle_backwards_and_up():
    m = load_preset("lower_body", H)
    q = {s: quat.identity() for s in m.names}
    q["shank_l"] = axis_rotation(Y, math.radians(90))  # knee flexed 90°: shank horizontal, pointing back
    pos = forward_kinematics(m, q)
    assert pos["foot_l"][0] == pytest.approx(-m.segment("shank_l").length)
    assert pos["foot_l"][2] == pytest.approx(pos["shank_l"][2])
    ang = joint_angles(m, q)["knee_l"]
    assert ang.names == ["flexion", "adduction", "internal_rotation"]
    np.testing.assert_allclose(ang.degrees, [90.0, 0.0, 0.0], atol=1e-9)


def test_a_missing_segment_takes_its_parents_orientation_and_its_joint_is_left_out():
    m = load_preset("full_body", H)
    q = {s: quat.identity() for s in m.names if s != "forearm_l"}
    q["upper_arm_l"] = axis_rotation(Y, math.radians(-90))  # arm raised forwards
    pos = forward_kinematics(m, q)
    # the forearm continues the upper arm: the hand's proximal joint lies straight ahead
    reach = m.segment("upper_arm_l").length + m.segment("forearm_l").length
    assert pos["hand_l"][0] - pos["upper_arm_l"][0] == pytest.approx(reach)
    ja = joint_angles(m, q)
    assert "elbow_l" not in ja and "wrist_l" not in ja
    assert "shoulder_l" in ja and "elbow_r" in ja


def _one(model, segment, q):
    qs = {s: quat.identity() for s in model.names}
    qs[segment] = q
    return joint_angles(model, qs)


@pytest.mark.parametrize(
    "segment, rotation, joint, angle, expected",
    [
        ("thigh_l", (Y, -30), "hip_l", "flexion", 30),  # thigh forwards
        ("thigh_r", (Y, -30), "hip_r", "flexion", 30),
        ("thigh_l", (X, -10), "hip_l", "adduction", 10),  # left thigh towards the midline (−y)
        ("thigh_r", (X, 10), "hip_r", "adduction", 10),  # right thigh towards the midline (+y)
        ("thigh_l", (Z, -15), "hip_l", "internal_rotation", 15),
        ("thigh_r", (Z, 15), "hip_r", "internal_rotation", 15),
        ("foot_l", (Y, -20), "ankle_l", "dorsiflexion", 20),  # toes up
        ("foot_r", (X, 12), "ankle_r", "inversion", 12),  # right sole turned medially
        ("upper_arm_l", (X, 90), "shoulder_l", "abduction", 90),  # arm sideways to the left
        ("upper_arm_r", (X, -90), "shoulder_r", "abduction", 90),
        ("upper_arm_r", (Y, -60), "shoulder_r", "flexion", 60),  # arm forwards
        ("forearm_l", (Y, -45), "elbow_l", "flexion", 45),  # forearm forwards
        ("forearm_r", (Z, 40), "elbow_r", "pronation", 40),  # right palm turned backwards
        ("torso", (Y, 20), "trunk", "flexion", 20),  # bending forwards
        ("torso", (X, -10), "trunk", "lateral_bending", 10),  # towards the left
        ("head", (Z, 30), "neck", "axial_rotation", 30),  # looking left
    ],
)
def test_anatomical_angles_are_positive_in_their_named_direction(segment, rotation, joint, angle, expected):
    m = load_preset("full_body", H)
    axis, deg = rotation
    series = _one(m, segment, axis_rotation(axis, math.radians(deg)))[joint]
    values = dict(zip(series.names, series.degrees))
    assert values[angle] == pytest.approx(expected, abs=1e-9)
    assert all(abs(v) < 1e-9 for n, v in values.items() if n != angle)
    assert "intrinsic" in series.convention


def test_joint_angles_stay_continuous_through_180_degrees():
    m = load_preset("full_body", H)
    t = np.linspace(0.0, 1.0, 400)
    turn = np.radians(400.0) * t  # the head turns 400° about its long axis
    q = {s: quat.identity((len(t),)) for s in m.names}
    q["head"] = axis_rotation(Z, turn)
    deg = joint_angles(m, q)["neck"].degrees
    assert np.max(np.abs(np.diff(deg, axis=0))) < 2.0
    assert deg[-1, 2] == pytest.approx(400.0, abs=1e-6)
    # a single frame is not unwrapped
    assert abs(joint_angles(m, {s: v[-1] for s, v in q.items()})["neck"].degrees[2] - 40.0) < 1e-6


def test_joint_angles_ignore_a_common_rotation_of_the_whole_body():
    m = load_preset("full_body", H)
    rng = np.random.default_rng(4)
    q = {s: quat.normalize(rng.standard_normal((20, 4))) for s in m.names}
    turn = quat.normalize(rng.standard_normal(4))
    a = joint_angles(m, q)
    b = joint_angles(m, {s: quat.multiply(turn, v) for s, v in q.items()})
    for j in a:
        np.testing.assert_allclose(a[j].degrees, b[j].degrees, atol=1e-7)


def test_bad_quaternions_give_nan_not_a_silent_identity():
    m = load_preset("lower_body", H)
    q = {s: quat.identity((5,)) for s in m.names}
    q["shank_l"] = q["shank_l"].copy()
    q["shank_l"][2] = [0.0, 0.0, 0.0, 0.0]
    q["thigh_r"] = q["thigh_r"].copy()
    q["thigh_r"][3, 0] = np.nan
    ja = joint_angles(m, q)
    assert np.all(np.isnan(ja["knee_l"].degrees[2])) and np.all(np.isnan(ja["ankle_l"].degrees[2]))
    assert np.all(np.isfinite(np.delete(ja["knee_l"].degrees, 2, axis=0)))
    assert np.all(np.isnan(ja["hip_r"].degrees[3]))
    pos = forward_kinematics(m, q)
    assert np.all(np.isnan(pos["foot_l"][2])) and np.all(np.isfinite(pos["shank_l"][2]))
    assert np.all(np.isnan(pos["shank_r"][3])) and np.all(np.isfinite(pos["thigh_r"]))


def test_a_single_frame_gives_principal_values_equal_to_each_frame_of_a_series():
    m = load_preset("full_body", H)
    rng = np.random.default_rng(9)
    q = {s: quat.normalize(rng.standard_normal((30, 4))) for s in m.names}
    series = joint_angles(m, q, unwrap=False)
    for k in (0, 13, 29):
        one = joint_angles(m, {s: v[k] for s, v in q.items()})
        for j, a in one.items():
            assert a.degrees.shape == (3,)
            assert np.all(np.abs(a.degrees) <= 180.0 + 1e-9)
            np.testing.assert_allclose(a.degrees, series[j].degrees[k], atol=1e-9, err_msg=j)


# --- the batched implementation against a plain per-segment one (the previous code) -----------
def _reference_fk(model, q_segments, root_position=None):
    from skeleton.rotations import unit_or_nan

    root = np.asarray((0.0, 0.0, model.root_height) if root_position is None else root_position, dtype=float)
    lead = np.broadcast_shapes(*[np.shape(v)[:-1] for k, v in q_segments.items() if k in model], root.shape[:-1])
    orient = {}
    for name in model.order:
        parent = model.segment(name).parent
        orient[name] = unit_or_nan(q_segments[name]) if name in q_segments else (
            orient[parent] if parent else quat.identity(lead))
    pos = {model.root.name: np.broadcast_to(root, lead + (3,))}
    for name in model.order[1:]:
        parent = model.segment(name).parent
        pos[name] = pos[parent] + np.broadcast_to(quat.to_matrix(orient[parent]), lead + (3, 3)) @ model.offset_of(name)
    return pos


def _reference_angles(model, q_segments):
    from skeleton.kinematics import model_joints
    from skeleton.rotations import unit_or_nan

    out = {}
    for j in model_joints(model):
        if j.parent in q_segments and j.child in q_segments:
            rel = quat.multiply(quat.conjugate(unit_or_nan(q_segments[j.parent])), unit_or_nan(q_segments[j.child]))
            out[j.name] = np.degrees(to_sequence(j.sequence, rel) * np.array(j.signs))
    return out


@pytest.mark.parametrize("case", ["suits", "series", "missing", "broadcast", "bad"])
def test_batched_kinematics_equal_a_per_segment_computation_to_1e_12(case):
    model = load_preset("full_body", height_m=1.8)
    rng = np.random.default_rng(7)
    names = list(model.order)
    shape = {"suits": (20,), "series": (50,), "missing": (4,), "broadcast": (6,), "bad": (5,)}[case]
    q = {n: quat.normalize(rng.normal(size=shape + (4,))) * rng.uniform(0.5, 2.0) for n in names}
    if case == "missing":
        for n in ("head", "thigh_l", "hand_r", "pelvis"):
            del q[n]
    if case == "broadcast":
        q["torso"] = quat.normalize(rng.normal(size=4))
    if case == "bad":
        q["shank_r"][1] = 0.0
        q["torso"][2, 0] = np.nan
    fk, ref = forward_kinematics(model, q), _reference_fk(model, q)
    assert list(fk) == names
    for n in names:
        np.testing.assert_allclose(fk[n], ref[n], atol=1e-12, rtol=0)
    angles, ref_angles = joint_angles(model, q, unwrap=False), _reference_angles(model, q)
    assert set(angles) == set(ref_angles) and angles
    for j, series in angles.items():
        np.testing.assert_allclose(series.degrees, ref_angles[j], atol=1e-12, rtol=0)
    if case == "bad":
        assert np.isnan(fk["foot_r"][1]).all() and not np.isnan(fk["foot_r"][0]).any()


def test_positions_and_angles_gives_the_numbers_of_the_two_functions():
    from skeleton import positions_and_angles

    m = load_preset("full_body", H)
    rng = np.random.default_rng(5)
    q = {s: quat.normalize(rng.normal(size=(300, 4))) for s in m.names if s != "forearm_l"}  # one missing
    q["head"][7] = 0.0  # a bad quaternion: NaN where it matters, in both
    positions, angles = positions_and_angles(m, q)
    want_pos, want_angles = forward_kinematics(m, q), joint_angles(m, q)
    assert set(positions) == set(want_pos) and set(angles) == set(want_angles) and "elbow_l" not in angles
    for s in want_pos:
        np.testing.assert_array_equal(positions[s], want_pos[s])
    for j, a in want_angles.items():
        assert (angles[j].convention, angles[j].names) == (a.convention, a.names)
        np.testing.assert_array_equal(angles[j].degrees, a.degrees)
    root = np.zeros((300, 3))
    np.testing.assert_array_equal(positions_and_angles(m, q, root)[0]["shank_r"], forward_kinematics(m, q, root)["shank_r"])


def test_unwrap_time_equals_numpy_unwrap_when_only_some_columns_jump():
    from skeleton.rotations import unwrap_time

    rng = np.random.default_rng(9)
    smooth = np.cumsum(rng.normal(0, 0.01, (400, 5, 3)), axis=0)
    wrapped = (np.cumsum(rng.normal(0, 0.6, (400, 5, 3)), axis=0) + np.pi) % (2 * np.pi) - np.pi
    mixed = smooth.copy()
    mixed[:, 2, 0], mixed[:, 4, 2] = wrapped[:, 2, 0], wrapped[:, 4, 2]
    for angles in (smooth, wrapped, mixed):
        np.testing.assert_array_equal(unwrap_time(angles), np.unwrap(angles, axis=0))


def test_an_unusable_kinematics_kernel_falls_back_with_one_warning_and_its_reason(monkeypatch, caplog):
    import logging

    from skeleton import kinematics

    monkeypatch.setattr(kinematics, "_kernel_loader", kinematics._Kernel())
    monkeypatch.setattr(kinematics, "_KERNEL_ABI", 999)  # the Python side wants an ABI no build has
    model = load_preset("full_body")
    plan, ref = kinematics.KinematicsPlan(model), kinematics.KinematicsPlan(model)
    ref.backend = "numpy"
    q = quat.normalize(np.random.default_rng(4).normal(size=(5, len(model.order), 4)))
    with caplog.at_level(logging.WARNING, logger="skeleton.kinematics"):
        np.testing.assert_array_equal(plan.positions(q), ref.positions(q))
        np.testing.assert_array_equal(plan.angles(q), ref.angles(q))
    available, reason = kinematics.kernel_status()
    assert not available and reason
    assert "999" in reason or "not built" in reason or "another" in reason
    warnings = [r for r in caplog.records if r.name == "skeleton.kinematics"]
    assert len(warnings) == 1 and reason in warnings[0].getMessage()
