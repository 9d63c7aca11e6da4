"""Markers in exports: C3D ``EVENT``s with the marker's label, a CSV ``marker`` column.

Real files: frames on an exact 100 Hz grid recorded through the Recorder with ``marker``
events at known times (the live path), and a simulated suit's raw samples reprocessed on export.
The C3D is read back with ezc3d, the CSV with the csv module.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

import skeleton
from server.offline.export import export_session, marker_rows
from server.schemas import SkeletonFrame
from server.session.recorder import Recorder
from skeleton.simulate import simulate_suit
from tests.sessions.helpers import simulated_session

RATE = 100.0
T0 = 1.8e9          # the first frame, server time (s)
CAL_S = 0.5         # calibration: rows start at the frame after it
SEGMENTS = ("pelvis", "thigh_r", "shank_r")
# (seconds after T0, label, source): rows are frames from CAL_S on, 10 ms apart
MARKERS = ((0.2, "before rows", "api"), (1.004, "jump", "api"), (1.006, "land", "sync"),
           (2.0, "clap", "api"), (2.001, "plate", "sync"), (3.2, "after rows", "api"))


def _read_csv(path: Path) -> tuple[dict[str, str], list[str], list[list[str]]]:
    lines = path.read_text().splitlines()
    meta = dict(x[2:].split(": ", 1) for x in lines if x.startswith("# "))
    rows = list(csv.reader(x for x in lines if not x.startswith("#")))
    return meta, rows[0], rows[1:]


def grid_session(directory: Path, markers=MARKERS, duration_s: float = 3.0) -> Path:
    """``/pose`` frames of a simulated walk on the 100 Hz grid from ``T0``, calibrated at ``CAL_S``."""
    model = skeleton.load_preset("lower_body", 1.75)
    n = int(duration_s * RATE)
    truth = simulate_suit(model, "walk", duration_s + 0.1, rate_hz=RATE, seed=4, n_pose_s=0.5, noise=False)
    with Recorder(directory, flush_interval_s=0.2, idle_timeout_s=600) as rec:
        rec.set_config("mk", {"body_model": "lower_body", "height_m": 1.75, "body": model.to_dict(),
                              "calibration_window_s": 0.5, "frame_rate_hz": RATE})
        sid = rec.start_session("mk").id
        rec.event("mk", "calibration", {"pose": "n-pose"}, time_ns=int(round((T0 + CAL_S) * 1e9)))
        for at_s, label, source in markers:
            rec.event("mk", "marker", {"label": label, "source": source}, time_ns=int(round((T0 + at_s) * 1e9)))
        for k in range(n):
            t = k / RATE
            status = "ok" if t > CAL_S else "uncalibrated"
            segs = {s: {"orientation": truth[s].q_segment[k].tolist(), "position": [0.0, 0.0, 0.0], "status": status}
                    for s in SEGMENTS}
            frame = SkeletonFrame(suit="mk", seq=k, time=T0 + t, segments=segs)
            rec.frame(frame, frame.model_dump_json().encode())
        path = rec.session_path(sid)
    return path


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    return grid_session(tmp_path_factory.mktemp("markers"))


def test_the_csv_marker_column_holds_each_label_at_the_nearest_row(session, tmp_path):
    out = tmp_path / "mk.csv"
    report = export_session(session, "csv", out)
    meta, header, rows = _read_csv(out)
    assert header[-1] == "marker" and len(rows) == report.frames
    t = np.array([float(r[0]) for r in rows])
    start = T0 + CAL_S + 1 / RATE  # the first calibrated frame
    labelled = {round(float(r[0]) + start - T0, 3): r[-1] for r in rows if r[-1]}
    assert labelled == {1.0: "jump", 1.01: "land", 2.0: "clap; plate"}
    assert sum(1 for r in rows if r[-1]) == 3 and np.all(np.diff(t) > 0)
    assert "2 outside the exported rows left out" in meta["markers"]
    assert any("2 marker(s) outside" in note for note in report.notes)


def test_c3d_events_carry_the_markers_with_their_labels(session, tmp_path):
    import ezc3d

    out = tmp_path / "mk.c3d"
    export_session(session, "c3d", out)
    c = ezc3d.c3d(str(out))
    ev = c["parameters"]["EVENT"]
    labels = [x.strip() for x in ev["LABELS"]["value"]]
    descriptions = [x.strip() for x in ev["DESCRIPTIONS"]["value"]]
    times = np.asarray(ev["TIMES"]["value"], dtype=float)
    seconds = times[0] * 60 + times[1]
    assert int(ev["USED"]["value"][0]) == len(labels)
    got = {lab: (round(float(s), 3), d) for lab, s, d in zip(labels, seconds, descriptions)}
    start = CAL_S + 1 / RATE  # time 0 of the C3D: the first calibrated frame
    assert got["jump"] == (round(1.004 - start, 3), "marker (api)")
    assert got["land"] == (round(1.006 - start, 3), "marker (sync)")
    assert got["clap"][1] == "marker (api)" and got["plate"][1] == "marker (sync)"
    assert "before rows" not in got and "after rows" not in got and "marker" not in got
    assert [x.strip() for x in ev["CONTEXTS"]["value"]] == ["General"] * len(labels)


def test_a_session_without_markers_has_no_marker_column(tmp_path):
    path = grid_session(tmp_path / "none", markers=(), duration_s=1.5)
    out = tmp_path / "none.csv"
    export_session(path, "csv", out)
    meta, header, _ = _read_csv(out)
    assert "marker" not in header and "markers" not in meta


def test_a_reprocessed_session_carries_its_markers(tmp_path):
    path = simulated_session(tmp_path, preset="lower_body", duration_s=6.0, calibrate_at_s=2.5,
                             events=((4.0, "marker", {"label": "hop", "source": "sync"}),))
    out = tmp_path / "sim.csv"
    report = export_session(path, "csv", out)
    assert report.source == "reprocessed"
    _, header, rows = _read_csv(out)
    assert [r[-1] for r in rows if r[-1]] == ["hop"] and header[-1] == "marker"
    export_session(path, "c3d", tmp_path / "sim.c3d")
    import ezc3d

    labels = [x.strip() for x in ezc3d.c3d(str(tmp_path / "sim.c3d"))["parameters"]["EVENT"]["LABELS"]["value"]]
    assert "hop" in labels


def test_marker_rows_pick_the_nearest_row_and_count_those_outside():
    t = np.arange(5) / 10.0
    cells, outside = marker_rows(t, [(-0.06, "far before", ""), (-0.04, "a", ""), (0.149, "b", ""),
                                     (0.151, "c", ""), (0.44, "d", ""), (0.46, "far after", "")], 10.0)
    assert cells == ["a", "b", "c", "", "d"] and outside == 2
