"""Exports parsed back: BVH with a parser written from the format's description, CSV, OpenSim .sto."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest

from estimators import quaternion as quat
from skeleton import forward_kinematics, joint_angles, load_preset, write_bvh, write_csv, write_sto
from skeleton.simulate import simulate_suit

RATE = 50.0


@pytest.fixture(scope="module")
def recording():
    model = load_preset("full_body", 1.75)
    rec = simulate_suit(model, "walk", 6.0, rate_hz=RATE, seed=5, n_pose_s=1.0, noise=False)
    return model, rec["pelvis"].t, {s: c.q_segment for s, c in rec.items()}


# --- a BVH reader written from the format description ---------------------------------------
def _parse_bvh(text: str):
    tokens = text.split()
    pos = 0

    def take(expected=None):
        nonlocal pos
        tok = tokens[pos]
        pos += 1
        if expected is not None and tok != expected:
            raise AssertionError(f"expected {expected!r}, got {tok!r} at token {pos}")
        return tok

    joints = []  # (name, parent index, offset, channels)

    def joint(parent):
        name = take()
        take("{")
        take("OFFSET")
        offset = np.array([float(take()) for _ in range(3)])
        take("CHANNELS")
        channels = [take() for _ in range(int(take()))]
        me = len(joints)
        joints.append((name, parent, offset, channels))
        while True:
            tok = take()
            if tok == "JOINT":
                joint(me)
            elif tok == "End":
                take("Site")
                take("{")
                take("OFFSET")
                [float(take()) for _ in range(3)]
                take("}")
            elif tok == "}":
                return
            else:
                raise AssertionError(f"unexpected token {tok!r}")

    take("HIERARCHY")
    take("ROOT")
    joint(-1)
    take("MOTION")
    take("Frames:")
    frames = int(take())
    take("Frame")
    take("Time:")
    frame_time = float(take())
    values = np.array([float(t) for t in tokens[pos:]])
    width = sum(len(j[3]) for j in joints)
    assert values.size == frames * width
    return joints, frame_time, values.reshape(frames, width)


def _rot(axis: str, deg: np.ndarray) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    m = np.zeros(a.shape + (3, 3))
    i = "XYZ".index(axis)
    j, k = (i + 1) % 3, (i + 2) % 3
    m[..., i, i] = 1.0
    m[..., j, j] = c
    m[..., k, k] = c
    m[..., j, k] = -s
    m[..., k, j] = s
    return m


def test_bvh_reproduces_the_segment_orientations_and_joint_positions(recording):
    model, t, q = recording
    buf = io.StringIO()
    write_bvh(buf, model, q, RATE)
    joints, frame_time, table = _parse_bvh(buf.getvalue())
    assert frame_time == 1.0 / RATE and "Frame Time: 0.02\n" in buf.getvalue()  # exact: 1 / rate as written
    assert [j[0] for j in joints][0] == "pelvis" and {j[0] for j in joints} == set(model.names)
    assert joints[0][3][:3] == ["Xposition", "Yposition", "Zposition"]

    # BVH is Y up, subject facing +Z: world (x forward, y left, z up) → BVH (y, z, x)
    c = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    fk = forward_kinematics(model, q)
    col = 0
    world: list[np.ndarray] = []
    where: list[np.ndarray] = []
    for name, parent, offset, channels in joints:
        r_local = np.broadcast_to(np.eye(3), (len(t), 3, 3)).copy()
        p_local = np.zeros((len(t), 3))
        for ch in channels:
            if ch.endswith("position"):
                p_local[:, "XYZ".index(ch[0])] = table[:, col]
            else:
                r_local = r_local @ _rot(ch[0], table[:, col])
            col += 1
        if parent < 0:
            world.append(r_local)
            where.append(p_local)
        else:
            world.append(world[parent] @ r_local)
            where.append(where[parent] + (world[parent] @ offset))
        r_ours = c.T @ world[-1] @ c
        err = np.degrees(quat.angle_between(quat.from_matrix(r_ours), q[name]))
        assert err.max() < 1e-3, name
        np.testing.assert_allclose(where[-1] @ c, fk[name], atol=1e-5, err_msg=name)


def test_csv_has_time_quaternions_and_joint_angles(recording):
    model, t, q = recording
    angles = joint_angles(model, q)
    buf = io.StringIO()
    write_csv(buf, t, q, angles)
    rows = list(csv.reader(io.StringIO(buf.getvalue())))
    header, body = rows[0], np.array(rows[1:], dtype=float)
    assert header[0] == "time_s" and len(body) == len(t)
    np.testing.assert_allclose(body[:, 0], t, atol=1e-6)
    i = header.index("shank_l_qw")
    assert header[i:i + 4] == ["shank_l_qw", "shank_l_qx", "shank_l_qy", "shank_l_qz"]
    np.testing.assert_allclose(body[:, i:i + 4], q["shank_l"], atol=1e-6)
    k = header.index("knee_l_flexion_deg")
    np.testing.assert_allclose(body[:, k], angles["knee_l"].degrees[:, 0], atol=1e-6)


def test_sto_is_an_opensense_orientation_file(recording, tmp_path):
    model, t, q = recording
    path = tmp_path / "orientations.sto"
    write_sto(path, t, q, RATE)
    lines = path.read_text().split("\n")
    end = lines.index("endheader")
    header = dict(line.split("=", 1) for line in lines[:end])
    assert header["DataRate"] == "50.0" and header["DataType"] == "Quaternion" and header["version"] == "3"
    assert "OpenSimVersion" in header
    columns = lines[end + 1].split("\t")
    assert columns[0] == "time" and columns[1:] == [f"{s}_imu" for s in q]
    rows = [line.split("\t") for line in lines[end + 2:] if line]
    assert len(rows) == len(t)
    col = columns.index("foot_r_imu")
    parsed = np.array([[float(v) for v in r[col].split(",")] for r in rows])
    np.testing.assert_allclose(parsed, q["foot_r"], atol=1e-8)
    np.testing.assert_allclose([float(r[0]) for r in rows], t, atol=1e-6)


def test_exports_refuse_inconsistent_input(recording):
    model, t, q = recording
    with pytest.raises(ValueError, match="differ in length"):
        write_sto(io.StringIO(), t, {"pelvis": q["pelvis"], "torso": q["torso"][:-1]}, RATE)
    with pytest.raises(ValueError, match="time has"):
        write_csv(io.StringIO(), t[:-1], q)
    bad = q["pelvis"].copy()
    bad[2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        write_bvh(io.StringIO(), model, {"pelvis": bad}, RATE)


def test_csv_with_statuses_leaves_no_data_cells_empty_and_writes_metadata(recording):
    model, t, q = recording
    q2 = {s: q[s] for s in ("pelvis", "thigh_l")}
    status = {"pelvis": np.array(["ok"] * len(t)), "thigh_l": np.array(["ok"] * (len(t) - 3) + ["stale"] * 3)}
    buf = io.StringIO()
    write_csv(buf, t, q2, status=status, metadata={"rate_hz": "50.0", "note": "two\nlines"})
    lines = buf.getvalue().splitlines()
    assert lines[:2] == ["# rate_hz: 50.0", "# note: two lines"]
    rows = list(csv.reader(lines[2:]))
    assert rows[0] == ["time_s", "pelvis_qw", "pelvis_qx", "pelvis_qy", "pelvis_qz", "pelvis_status",
                       "thigh_l_qw", "thigh_l_qx", "thigh_l_qy", "thigh_l_qz", "thigh_l_status"]
    assert rows[-1][6:] == ["", "", "", "", "stale"] and rows[-4][10] == "ok" and rows[-4][6] != ""


def test_sto_columns_and_metadata_and_the_status_companion(recording):
    from skeleton.export import write_status

    model, t, q = recording
    buf = io.StringIO()
    write_sto(buf, t, {"thigh_r": q["thigh_r"]}, RATE, columns={"thigh_r": "femur_r_imu"},
              metadata={"bodycap_frame": "heading"})
    head, body = buf.getvalue().split("endheader\n")
    assert head.startswith("bodycap_frame=heading\nDataRate=50.0\n") and body.startswith("time\tfemur_r_imu\n")
    with pytest.raises(ValueError, match="share one .sto column"):
        write_sto(io.StringIO(), t, {"a": q["pelvis"], "b": q["torso"]}, RATE, columns={"a": "x_imu", "b": "x_imu"})
    out = io.StringIO()
    write_status(out, t[:2], {"femur_r_imu": np.array(["ok", "stale"])})
    assert out.getvalue() == "time_s,femur_r_imu_status\n0.000000,ok\n0.020000,stale\n"


def test_anatomical_order_is_root_first_then_each_chain():
    model = load_preset("full_body")
    assert model.anatomical_order == ("pelvis", "torso", "head", "upper_arm_l", "forearm_l", "hand_l", "upper_arm_r",
                                      "forearm_r", "hand_r", "thigh_l", "shank_l", "foot_l", "thigh_r", "shank_r",
                                      "foot_r")
    for m in ("lower_body", "upper_body", "arm"):
        order = load_preset(m).anatomical_order
        assert sorted(order) == sorted(load_preset(m).names) and order[0] == load_preset(m).root.name


def test_rajagopal_mapping_and_overrides():
    from skeleton.opensim import body_mapping, parse_map

    names = load_preset("full_body").anatomical_order
    mapping, unmapped = body_mapping("rajagopal2015", names)
    assert unmapped == ["head"] and mapping["thigh_r"] == "femur_r" and mapping["foot_l"] == "calcn_l"
    assert mapping["forearm_r"] == "radius_r" and mapping["upper_arm_l"] == "humerus_l" and len(mapping) == 14
    mapping, unmapped = body_mapping("rajagopal2015", names, parse_map(["head=skull", "hand_l="]))
    assert mapping["head"] == "skull" and unmapped == ["hand_l"]
    with pytest.raises(ValueError, match="both map to body 'torso'"):
        body_mapping("rajagopal2015", names, {"head": "torso"})
    with pytest.raises(ValueError, match="no segment 'tail'"):
        body_mapping("rajagopal2015", names, {"tail": "x"})
    with pytest.raises(ValueError, match="expected SEGMENT=BODY"):
        parse_map(["head"])


def test_c3d_writer_marks_stale_points_invalid(recording, tmp_path):
    ezc3d = pytest.importorskip("ezc3d")
    from skeleton.c3d import write_c3d

    model, t, q = recording
    status = {s: np.array(["ok"] * len(t), dtype=object) for s in q}
    status["hand_r"][:5] = "missing"
    write_c3d(tmp_path / "x.c3d", model, q, RATE, status=status, events=[(1.0, "calibration", "n-pose")],
              metadata={"source": "test"})
    f = ezc3d.c3d(str(tmp_path / "x.c3d"))
    labels = list(f["parameters"]["POINT"]["LABELS"]["value"])
    assert len(labels) == 2 * len(model.names) and labels[0] == "pelvis_prox"
    k = labels.index("hand_r_end")
    res = f["data"]["meta_points"]["residuals"][0, k]
    assert np.all(res[:5] < 0) and np.all(res[5:] >= 0)
    fk = forward_kinematics(model, q)
    np.testing.assert_allclose(f["data"]["points"][:3, labels.index("shank_l_prox"), :].T, fk["shank_l"] * 1000,
                               atol=0.01)
    assert f["parameters"]["EVENT"]["TIMES"]["value"][1][0] == pytest.approx(1.0)
    assert list(f["parameters"]["BODYCAP"]["SOURCE"]["value"]) == ["test"]
