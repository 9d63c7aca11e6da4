"""The OpenSim export in the real OpenSim: IMU placer and IMU inverse kinematics on a simulated walk.

The Rajagopal 2015 OpenSense model is not available offline, so the test builds a small model
with the opensim API whose bodies and coordinates are named like Rajagopal's (pelvis on a free
joint; femur, tibia, calcn on pin joints hip_flexion, knee_angle, ankle_angle per side), runs
the setup files the export wrote, and compares OpenSim's joint angles with bodycap's own (the
CSV export of the same session).  Skips where the ``opensim`` package (extra ``opensim``) is
not installed.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from server.offline.export import export_session
from tests.sessions.helpers import simulated_session

osim = pytest.importorskip("opensim", reason="the opensim package is not installed (pip install -e '.[opensim]')")

# (OpenSim coordinate, bodycap CSV column) — positive in the same direction in the model below
PAIRS = [("knee_angle_r", "knee_r_flexion_deg"), ("hip_flexion_r", "hip_r_flexion_deg"),
         ("ankle_angle_r", "ankle_r_dorsiflexion_deg")]


def _build_model(path: Path) -> None:
    """Pelvis (free) → femur (hip_flexion) → tibia (knee_angle) → calcn (ankle_angle), both sides.

    OpenSim body frames: x forward, y up, z right; a pin turns about +z of its joint frames.
    Hip flexion and ankle dorsiflexion turn about +z; the knee's joint frames are turned by π
    about x, so knee flexion (the shank swinging back) is positive too."""
    m = osim.Model()
    m.setName("rajagopal_named")

    def body(name: str, length: float):
        b = osim.Body(name, 1.0, osim.Vec3(0, -length / 2, 0), osim.Inertia(0.01, 0.01, 0.01))
        m.addBody(b)
        return b

    pelvis = body("pelvis", 0.1)
    m.addJoint(osim.FreeJoint("ground_pelvis", m.getGround(), osim.Vec3(0, 0.93, 0), osim.Vec3(0),
                              pelvis, osim.Vec3(0), osim.Vec3(0)))
    flip = osim.Vec3(math.pi, 0, 0)
    for side, z in (("r", 0.08), ("l", -0.08)):
        femur, tibia, calcn = body(f"femur_{side}", 0.43), body(f"tibia_{side}", 0.43), body(f"calcn_{side}", 0.1)
        for joint, coord, parent, loc, child, orient in (
                (f"hip_{side}", f"hip_flexion_{side}", pelvis, osim.Vec3(0, 0, z), femur, osim.Vec3(0)),
                (f"knee_{side}", f"knee_angle_{side}", femur, osim.Vec3(0, -0.43, 0), tibia, flip),
                (f"ankle_{side}", f"ankle_angle_{side}", tibia, osim.Vec3(0, -0.43, 0), calcn, osim.Vec3(0))):
            j = osim.PinJoint(joint, parent, loc, orient, child, osim.Vec3(0), orient)
            j.updCoordinate().setName(coord)
            m.addJoint(j)
    m.finalizeConnections()
    m.printToXML(str(path))


def _table(path: Path) -> tuple[str, dict[str, np.ndarray]]:
    """(header text, columns) of a .sto/.mot (``endheader``) or a bodycap CSV (``#`` lines)."""
    lines = path.read_text().splitlines()
    if "endheader" in lines:
        end = lines.index("endheader")
        head, body = lines[:end], lines[end + 1:]
    else:
        head = [x for x in lines if x.startswith("#")]
        body = [x for x in lines if not x.startswith("#")]
    sep = "\t" if "\t" in body[0] else ","
    names = [c.strip() for c in body[0].split(sep)]
    rows = [x.split(sep) for x in body[1:] if x.strip()]
    cols = {}
    for k, name in enumerate(names):
        try:
            cols[name] = np.array([float(r[k]) if r[k] else np.nan for r in rows])
        except ValueError:
            cols[name] = np.array([r[k] for r in rows])
    return "\n".join(head), cols


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    d = tmp_path_factory.mktemp("opensim")
    session = simulated_session(d, motion="walk", duration_s=8.0, calibrate_at_s=2.5)
    _build_model(d / "model.osim")
    report = export_session(session, "sto", d / "walk.sto", opensim_model="rajagopal2015",
                            opensim_model_file="model.osim")
    export_session(session, "csv", d / "walk.csv")
    return d, report


def test_the_sto_names_the_model_bodies_and_starts_with_the_calibration_pose(walk):
    d, report = walk
    head, cols = _table(d / "walk.sto")
    assert {p.name for p in report.files} == {"walk.sto", "walk.status.csv", "walk_imu_placer.xml", "walk_imu_ik.xml"}
    assert [c for c in cols if c != "time"] == [
        "pelvis_imu", "torso_imu", "humerus_l_imu", "radius_l_imu", "hand_l_imu", "humerus_r_imu", "radius_r_imu",
        "hand_r_imu", "femur_l_imu", "tibia_l_imu", "calcn_l_imu", "femur_r_imu", "tibia_r_imu", "calcn_r_imu"]
    assert "bodycap_unmapped_segments=head" in head and "DataRate=100.0" in head
    assert "N-pose window of the calibration" in head
    # the calibration window (2 s before the event at 2.5 s) comes first: every segment ≈ the N-pose
    first = np.array(cols["femur_r_imu"][0].split(","), dtype=float)
    assert abs(first[0]) > math.cos(math.radians(3) / 2)  # within 3° of the N-pose
    assert np.allclose(np.diff(cols["time"]), 0.01, atol=1e-9)


def test_opensim_ik_on_the_export_agrees_with_bodycaps_angles(walk, monkeypatch):
    d, _ = walk
    osim.Logger.setLevelString("warn")
    monkeypatch.chdir(d)  # the setup files name their files relative to the export's directory
    osim.IMUPlacer("walk_imu_placer.xml").run(False)
    assert (d / "walk_placed.osim").is_file()
    osim.IMUInverseKinematicsTool("walk_imu_ik.xml").run(False)
    head_sto, _ = _table(d / "walk.sto")
    head_csv, ours = _table(d / "walk.csv")
    _, mot = _table(d / "walk_ik.mot")
    t_mot = mot["time"] + float(re.search(r"bodycap_start_time_s=([0-9.]+)", head_sto).group(1))
    t_csv = ours["time_s"] + float(re.search(r"start_time_s: ([0-9.]+)", head_csv).group(1))
    inside = (t_mot >= t_csv[0]) & (t_mot <= t_csv[-1])
    assert inside.sum() > 500
    for coord, column in PAIRS:
        theirs = mot[coord][inside]
        mine = np.interp(t_mot[inside], t_csv, ours[column])
        rms = float(np.sqrt(np.mean((theirs - mine) ** 2)))
        assert np.ptp(mine) > 20, column  # a walk, not a still pose
        assert rms < 1.5, f"{coord}: RMS {rms:.2f}° between OpenSim and bodycap"
