"""Offline work on recorded files: reprocess, analyze and export — also on a recovered file."""

from __future__ import annotations

import argparse
import csv
import json

import numpy as np
import pytest
from mcap.reader import make_reader

from server.offline import analyze
from server.offline import reprocess
from server.session import load, reader
from server.session import store as sessions
from server.commands import analyze as analyze_cmd
from server.commands import export as export_cmd
from server.commands import reprocess as reprocess_cmd

from tests.sessions.helpers import messages, simulated_session


def _cli(*argv: str) -> int:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    for m in (analyze_cmd, export_cmd, reprocess_cmd):
        m.register(sub)
    args = parser.parse_args(argv)
    return args.func(args)


@pytest.fixture(scope="module")
def session_file(tmp_path_factory):
    return simulated_session(tmp_path_factory.mktemp("sim"), duration_s=8.0, calibrate_at_s=2.5)


@pytest.fixture(scope="module")
def recovered(session_file, tmp_path_factory):
    """The session cut at 80 % of its bytes (as a crash leaves it), then recovered."""
    d = tmp_path_factory.mktemp("cut")
    cut = d / session_file.name
    data = session_file.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.8)])
    assert not reader.is_complete(cut)
    report = sessions.recover(cut)
    assert not report.source_complete and report.bytes_lost > 0
    return cut.with_name(f"{cut.stem}.recovered.mcap")


def test_reprocess_writes_a_new_session_with_frames_and_the_raw_payloads_bit_for_bit(session_file, tmp_path, capsys):
    out = tmp_path / "re.mcap"
    assert _cli("reprocess", str(session_file), "-o", str(out)) == 0
    printed = capsys.readouterr()
    assert "n-pose recomputed from its 2 s window" in printed.out
    assert "estimate" in printed.err and "100%" in printed.err  # the progress bar, on stderr
    src, new = messages(session_file), messages(out)
    raw_topics = sorted(t for t in src if t.startswith("/raw/"))
    assert len(raw_topics) == 15
    for t in raw_topics:
        assert [m.data for _, m in new[t]] == [m.data for _, m in src[t]]
    # offline files: no /pose; /skeleton, /joints (conventions in its channel metadata), /status
    assert "/pose" not in new and {n for n, _ in new["/skeleton"]} == {"foxglove.FrameTransforms"}
    assert 790 <= len(new["/skeleton"]) <= 810 and len(new["/joints"]) == len(new["/skeleton"])
    status = [json.loads(m.data)["segments"] for _, m in new["/status"]]
    assert all(s == "ok" for s in status[-1].values()) and len(status) < 10
    joints = [json.loads(m.data) for _, m in new["/joints"]]
    assert 40 < max(j["joints"]["knee_l"]["degrees"][0] for j in joints[400:]) < 90  # walking knee flexion
    frames = load.load_session(out, orientations=False).frames  # readers rebuild the frames
    assert len(frames) == len(joints) and all(s["status"] == "ok" for s in frames[-1]["segments"].values())
    assert [f["joints"]["knee_l"]["degrees"] for f in frames] == [j["joints"]["knee_l"]["degrees"] for j in joints]
    assert frames[-1]["joints"]["knee_l"]["convention"] and frames[-1]["joints"]["knee_l"]["names"][0] == "flexion"
    with open(out, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert json.loads(meta["bodycap.config"]["estimator"]) == {"method": "two-stage-ekf", "params": {}}
    assert meta["bodycap.config"]["reprocessed_from"] == session_file.name


def test_reprocess_with_another_method_and_parameters(session_file, tmp_path):
    arm = simulated_session(tmp_path, suit="arm", preset="arm", duration_s=2.0, calibrate_at_s=None)
    a = reprocess.run(arm, tmp_path / "a.mcap", method="two-stage-ekf-offline", calibration="none")
    b = reprocess.run(session_file, tmp_path / "b.mcap", params={"acc_noise": 0.1}, calibration="recorded")
    assert a.method == "two-stage-ekf-offline" and a.frames > 190
    assert b.params == {"acc_noise": 0.1}
    frame = load.load_session(tmp_path / "a.mcap", orientations=False).frames[-1]
    assert all(s["status"] == "uncalibrated" for s in frame["segments"].values())


def test_reprocess_refuses_bad_input_with_clear_errors(session_file, tmp_path, capsys):
    assert _cli("reprocess", str(session_file), "-o", str(tmp_path / "x.mcap"), "--param", "novalue") == 1
    assert "expected KEY=VALUE" in capsys.readouterr().err
    assert _cli("reprocess", str(session_file), "-o", str(session_file)) == 1
    assert "exists" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _cli("reprocess", str(session_file), "-o", str(tmp_path / "y.mcap"), "--method", "nope")
    assert reprocess.parse_params(["k_a=0.5", "flag=true", "name=abc"]) == {"k_a": 0.5, "flag": True, "name": "abc"}


def test_analyze_runs_on_a_recovered_file(recovered, tmp_path):
    assert _cli("analyze", str(recovered), "-o", str(tmp_path / "report")) == 0
    page = (tmp_path / "report" / "report.html").read_text()
    assert page.count("data:image/png;base64,") >= 3
    with open(tmp_path / "report" / "joints.csv") as f:
        joints = {(r["joint"], r["angle"]): r for r in csv.DictReader(f)}
    knee = joints[("knee_l", "flexion")]
    assert 40 < float(knee["range_of_motion_deg"]) < 90
    assert float(knee["peak_abs_velocity_dps"]) > 100
    with open(tmp_path / "report" / "segments.csv") as f:
        segs = list(csv.DictReader(f))
    assert len(segs) == 15 and all(int(s["dropped"]) == 0 for s in segs)


def test_analysis_counts_drops_gaps_and_magnetic_disturbance(tmp_path):
    from server.protocol import wire
    from server.session.recorder import Recorder
    from tests.sessions.helpers import make_payload

    with Recorder(tmp_path) as rec:
        t0 = 1_800_000_000_000_000_000
        for k in range(100):
            if 40 <= k < 45:
                continue  # 5 batches (50 samples, 0.5 s) never arrive
            p = make_payload(0, 10 * k, 10, seed=k)
            b = wire.decode_batch(p)
            if 70 <= k < 80:  # a magnet near the sensor
                b = wire.decode_batch(wire.encode_batch(b.clock_id, b.seq, b.t_us, b.gyr, b.acc, b.mag * 2.0))
                p = b.encode()
            rec.raw("q", "pelvis", p, b, t0 + k * 100_000_000)
    path = next(tmp_path.glob("q_*.mcap"))
    result = analyze.summary(path)
    (seg,) = result["segments"]
    assert seg["expected"] == 1000 and seg["samples"] == 950 and seg["dropped"] == 50
    assert seg["gaps"] == 1 and seg["longest_gap_s"] == pytest.approx(0.51, abs=0.02)
    assert seg["mag_disturbed_pct"] == pytest.approx(100 * 100 / 950, abs=1.0)
    assert seg["mag_episodes"] == 1


# exports of a recovered file and of recorded frames: tests/sessions/test_export_session.py


def test_segment_series_holds_a_late_segments_first_value_and_a_gaps_last_value(tmp_path):
    q_first = [0.8, 0.6, 0.0, 0.0]
    q_later = [0.0, 0.0, 0.6, 0.8]
    frames = []
    for i in range(6):  # forearm_r absent from frames 0-1 and 4
        segs = {"torso": {"orientation": [1.0, 0.0, 0.0, 0.0]}}
        if i in (2, 3):
            segs["forearm_r"] = {"orientation": q_first if i == 2 else q_later}
        elif i == 5:
            segs["forearm_r"] = {"orientation": q_first}
        frames.append({"suit": "s", "seq": i, "time": i / 100, "segments": segs})
    data = load.SessionData(path=tmp_path / "s_20260101T000000Z.mcap", metadata={}, segments={},
                            frames=frames, events=[], orientations={})
    t, q, model, source = reprocess.segment_series(data, preset="arm")
    assert source == "recorded frames" and t.tolist() == [i / 100 for i in range(6)]
    assert q["forearm_r"].tolist() == [q_first, q_first, q_first, q_later, q_later, q_first]
    assert q["torso"].tolist() == [[1.0, 0.0, 0.0, 0.0]] * 6
