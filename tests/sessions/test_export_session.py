"""Session exports: one uniform frame series, statuses, calibrated rows, exact rates, C3D, bad input.

Files are real: simulated suits recorded through the Recorder (raw samples, reprocessed on
export), their reprocessed versions (offline layout), and live-like files whose ``/pose`` frames
come at irregular times with repeated rows, as a busy machine records them.
"""

from __future__ import annotations

import argparse
import csv
import io
import shutil
from pathlib import Path

import numpy as np
import pytest

import skeleton
from estimators import quaternion as quat
from server.commands import export as export_cmd
from server.offline import reprocess
from server.offline.export import ExportError, export, export_session, load_series, sensible_rate
from server.schemas import SkeletonFrame
from server.session import load, reader
from server.session import store as sessions
from server.session.recorder import Recorder
from skeleton.simulate import simulate_suit
from tests.sessions.helpers import simulated_session

RATE = 100.0


def _cli(*argv: str) -> int:
    parser = argparse.ArgumentParser()
    export_cmd.register(parser.add_subparsers())
    args = parser.parse_args(argv)
    return args.func(args)


def _read_csv(path: Path) -> tuple[dict[str, str], list[str], list[list[str]]]:
    lines = path.read_text().splitlines()
    meta = dict(x[2:].split(": ", 1) for x in lines if x.startswith("# "))
    rows = list(csv.reader(x for x in lines if not x.startswith("#")))
    return meta, rows[0], rows[1:]


def live_like_session(directory: Path, *, segments=("pelvis", "thigh_r", "shank_r"), calibrate_at_s: float | None = 1.0,
                      duration_s: float = 4.0, gap: tuple[str, float, float] | None = ("shank_r", 2.0, 2.8),
                      seed: int = 3, clock_step_at: int | None = None, frame_rate_in_config: bool = False) -> tuple[Path, dict]:
    """``/pose`` frames of a simulated walk at irregular times (100 Hz ticks up to 8 ms late, 3 %
    skipped, four stalls of 100–300 ms; a fifth of the rows repeating the previous one), uncalibrated before ``calibrate_at_s``, one segment without data
    during ``gap``.  Returns the file and the truth: ``{segment: (t, q_segment)}`` at 1 kHz."""
    model = skeleton.load_preset("lower_body", 1.75)
    truth = simulate_suit(model, "walk", duration_s + 0.1, rate_hz=1000.0, seed=seed, n_pose_s=0.5, noise=False)
    rng = np.random.default_rng(seed)
    t0 = 1.8e9
    ticks = np.arange(int(duration_s * RATE)) / RATE
    late = rng.uniform(0.0, 0.008, len(ticks)) * (rng.uniform(size=len(ticks)) < 0.5)
    kept = rng.uniform(size=len(ticks)) > 0.03           # ticks skipped
    for start in rng.choice(len(ticks) - 40, 4):         # stalls of 100-300 ms
        kept[start:start + rng.integers(10, 30)] = False
    times = (ticks + late)[kept]
    if clock_step_at is not None:
        times[clock_step_at:] -= 3.0
    config = {"body_model": "lower_body", "height_m": 1.75, "body": model.to_dict(), "calibration_window_s": 0.5}
    if frame_rate_in_config:
        config["frame_rate_hz"] = RATE
    held: dict[str, list] = {}
    with Recorder(directory, flush_interval_s=0.2, idle_timeout_s=600) as rec:
        rec.set_config("live", config)
        rec.start_session("live")
        if calibrate_at_s is not None:
            rec.event("live", "calibration", {"pose": "n-pose"}, time_ns=int((t0 + calibrate_at_s) * 1e9))
        for k, t in enumerate(times):
            segs = {}
            for s in segments:
                i = min(int(round(max(t, 0.0) * 1000)), len(truth[s].t) - 1)
                wobble = np.concatenate([[1.0], rng.normal(0, 1e-4, 3)])  # a filter's output never repeats
                q = quat.normalize(quat.multiply(truth[s].q_segment[i], wobble)).tolist()
                if k and rng.uniform() < 0.2 and s in held:
                    q = held[s]  # the frame thread held an old filter output
                held[s] = q
                status = "ok" if calibrate_at_s is not None and t >= calibrate_at_s else "uncalibrated"
                if status == "uncalibrated":
                    q = quat.multiply(np.array([0.0, 0.0, 0.0, 1.0]), np.array(q)).tolist()  # another frame
                if gap and s == gap[0] and gap[1] <= t < gap[2]:
                    status = "stale"
                segs[s] = {"orientation": q, "position": [0.0, 0.0, 0.0], "status": status}
            frame = SkeletonFrame(suit="live", seq=k, time=t0 + float(t), segments=segs)
            rec.frame(frame, frame.model_dump_json().encode())
    path = next(Path(directory).glob("live_*.mcap"))
    return path, {s: (t0 + truth[s].t, truth[s].q_segment) for s in segments}


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    return live_like_session(tmp_path_factory.mktemp("live"))


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    return simulated_session(tmp_path_factory.mktemp("sim"), duration_s=6.0, calibrate_at_s=2.5)


@pytest.fixture(scope="module")
def recovered(simulated, tmp_path_factory):
    """The session cut at 80 % of its bytes (as a crash leaves it), then recovered."""
    cut = tmp_path_factory.mktemp("cut") / simulated.name
    data = simulated.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.8)])
    assert not reader.is_complete(cut)
    sessions.recover(cut)
    return cut.with_name(f"{cut.stem}.recovered.mcap")


# --- the uniform series -------------------------------------------------------------------
def test_sensible_rate_rounds_the_median_interval_to_a_usual_rate():
    assert sensible_rate(0.00999) == 100.0 and sensible_rate(1 / 59.5) == 60.0 and sensible_rate(1 / 77.0) == 77.0


def test_irregular_live_frames_come_out_on_an_exact_grid_close_to_the_truth(live):
    path, truth = live
    series = load_series(path)
    assert series.source == "recorded frames" and series.rate_hz == RATE
    k = np.arange(len(series.t))
    np.testing.assert_array_equal(series.t, series.t[0] + k / RATE)
    assert series.resampled.startswith("yes:") and "repeating the previous frame" in series.resampled
    assert list(series.q) == ["pelvis", "thigh_r", "shank_r"]  # anatomical order
    recorded = np.array([f["time"] for f in load.load_session(path).frames])
    j = np.clip(np.searchsorted(recorded, series.t), 1, len(recorded) - 1)
    framed = np.minimum(np.abs(recorded[j] - series.t), np.abs(series.t - recorded[j - 1])) < 0.02  # not in a stall
    for s, (t_true, q_true) in truth.items():
        ok = (series.status[s] == "ok") & framed
        assert ok.sum() > 150
        i = np.round((series.t[ok] - t_true[0]) * 1000).astype(int)
        err = np.degrees(quat.angle_between(series.q[s][ok], q_true[i]))
        # frames hold values up to 8 ms old (across a stall of 300 ms of walking the slerp is off
        # by more; those grid times are left out here)
        assert np.median(err) < 1.0 and np.percentile(err, 95) < 5.0, s
    # the gap: stale inside it (not data), ok again after it
    rel = series.t - series.t[0]
    st = series.status["shank_r"]
    assert np.all(st[(rel > 2.05) & (rel < 2.75)] == "stale")
    assert np.all(st[(rel > 3.15)] == "ok") and np.all(series.status["thigh_r"][rel > 1.05] == "ok")
    assert np.all(np.isin(series.status["pelvis"][rel < 0.95], ["uncalibrated"]))


def test_csv_starts_at_the_first_calibrated_frame_with_statuses_and_metadata(live, tmp_path):
    path, _ = live
    out = tmp_path / "live.csv"
    frames, source = export(path, "csv", out)
    meta, header, rows = _read_csv(out)
    assert source == "recorded frames" and len(rows) == frames
    assert meta["rate_hz"] == "100.0" and meta["resampled"].startswith("yes:")
    assert "body heading frame" in meta["quaternion_frame"] and meta["segments"] == "pelvis thigh_r shank_r"
    assert "first calibrated frame" in meta["rows"]
    assert header[:6] == ["time_s", "pelvis_qw", "pelvis_qx", "pelvis_qy", "pelvis_qz", "pelvis_status"]
    t = np.array([float(r[0]) for r in rows])
    np.testing.assert_allclose(t, np.arange(len(t)) / RATE, atol=5e-7)
    status = {s: [r[header.index(f"{s}_status")] for r in rows] for s in ("pelvis", "shank_r")}
    assert status["pelvis"][0] == "ok" and set(status["pelvis"]) == {"ok"}
    stale = [r for r in rows if r[header.index("shank_r_status")] == "stale"]
    assert 70 <= len(stale) <= 110  # the 0.8 s gap (longer where a stall meets it)
    qi, ki = header.index("shank_r_qw"), header.index("knee_r_flexion_deg")
    assert all(r[qi] == "" and r[ki] == "" for r in stale)  # no copy presented as data
    assert all(r[header.index("hip_r_flexion_deg")] != "" for r in stale)


def test_include_uncalibrated_keeps_every_frame_flagged(live, tmp_path):
    path, _ = live
    out = tmp_path / "all.csv"
    assert _cli("export", str(path), "--format", "csv", "--include-uncalibrated", "-o", str(out)) == 0
    meta, header, rows = _read_csv(out)
    st = [r[header.index("pelvis_status")] for r in rows]
    assert st[0] == "uncalibrated" and st[-1] == "ok" and 90 <= st.count("uncalibrated") <= 101
    assert meta["rows"].startswith("all frames")


def test_bvh_and_sto_write_exact_rates_and_a_status_companion(live, tmp_path):
    path, _ = live
    report = export_session(path, "bvh", tmp_path / "live.bvh")
    text = (tmp_path / "live.bvh").read_text()
    assert "Frame Time: 0.01\n" in text and f"Frames: {report.frames}\n" in text
    meta, header, rows = _read_csv(tmp_path / "live.status.csv")
    assert header == ["time_s", "pelvis_status", "thigh_r_status", "shank_r_status"] and len(rows) == report.frames
    export_session(path, "sto", tmp_path / "live.sto")
    head = (tmp_path / "live.sto").read_text().split("endheader")[0]
    assert "DataRate=100.0\n" in head and "bodycap_quaternion_frame=" in head


def test_a_session_without_frames_is_reprocessed_onto_the_grid(simulated, tmp_path, capsys):
    out = tmp_path / "sim.csv"
    assert _cli("export", str(simulated), "--format", "csv", "-o", str(out)) == 0
    assert "frames from reprocessed" in capsys.readouterr().out
    meta, header, rows = _read_csv(out)
    assert meta["resampled"].startswith("no: reprocessed") and meta["segments"].split() == list(
        skeleton.load_preset("full_body").anatomical_order)
    assert abs(len(rows) - 350) <= 1  # 2.5 s → 6 s at 100 Hz (the grid of the raw samples)


def test_export_uses_recorded_frames_when_the_file_has_them(simulated, tmp_path, capsys):
    re_file = tmp_path / "re.mcap"
    reprocess.run(simulated, re_file)
    shutil.copy(re_file, tmp_path / "copy.mcap")
    assert _cli("export", str(tmp_path / "copy.mcap"), "--format", "csv") == 0
    assert "frames from recorded frames" in capsys.readouterr().out
    meta, header, rows = _read_csv(tmp_path / "copy.csv")
    assert header[0] == "time_s" and abs(len(rows) - 350) <= 1
    assert meta["resampled"].startswith("no: the") and "on a uniform grid" in meta["resampled"]
    numbers = np.array([[v for h, v in zip(header, r) if not h.endswith("_status")] for r in rows], dtype=float)
    assert np.all(np.isfinite(numbers))


@pytest.mark.parametrize("fmt, first", [("bvh", "HIERARCHY"), ("csv", "# bodycap_export: csv"), ("sto", None), ("c3d", None)])
def test_export_runs_on_a_recovered_file(recovered, tmp_path, fmt, first, capsys):
    out = tmp_path / f"out.{fmt}"
    assert _cli("export", str(recovered), "--format", fmt, "-o", str(out)) == 0
    assert "frames from reprocessed" in capsys.readouterr().out
    if fmt == "c3d":
        import ezc3d

        assert ezc3d.c3d(str(out))["data"]["points"].shape[2] > 100
        return
    text = out.read_text()
    if first:
        assert text.startswith(first)
    else:
        assert "endheader" in text and "pelvis_imu" in text and "recovered.mcap" in text
    assert len(text.splitlines()) > 100


def test_export_reads_a_truncated_file_directly(recovered, tmp_path):
    cut = recovered.with_name(recovered.name.replace(".recovered", ""))
    assert not reader.is_complete(cut)
    report = export_session(cut, "csv", tmp_path / "cut.csv")
    meta, header, rows = _read_csv(tmp_path / "cut.csv")
    assert meta["session"].endswith("(truncated file)") and len(rows) == report.frames > 100


# --- C3D ----------------------------------------------------------------------------------
def test_c3d_markers_read_back_with_ezc3d_and_an_independent_reader(live, tmp_path):
    import ezc3d

    c3d = pytest.importorskip("c3d", reason="the c3d reader is in the dev extras")
    path, _ = live
    out = tmp_path / "live.c3d"
    report = export_session(path, "c3d", out)
    series = load_series(path)
    rows = slice(len(series.t) - report.frames, None)
    q = {s: v[rows] for s, v in series.q.items()}
    prox = skeleton.forward_kinematics(series.model, q)
    end = skeleton.distal_positions(series.model, q, prox)

    f = ezc3d.c3d(str(out))
    labels = list(f["parameters"]["POINT"]["LABELS"]["value"])
    assert labels[:4] == ["pelvis_prox", "pelvis_end", "thigh_r_prox", "thigh_r_end"]
    assert f["parameters"]["POINT"]["RATE"]["value"][0] == RATE
    assert f["parameters"]["POINT"]["UNITS"]["value"] == ["mm"]
    pts = f["data"]["points"]
    assert pts.shape[2] == report.frames
    k = labels.index("shank_r_prox")
    valid = ~np.isin(series.status["shank_r"][rows], ["stale", "missing"])
    np.testing.assert_allclose(pts[:3, k, valid].T, prox["shank_r"][valid] * 1000, atol=0.01)
    ke = labels.index("shank_r_end")
    np.testing.assert_allclose(pts[:3, ke, valid].T, end["shank_r"][valid] * 1000, atol=0.01)
    residuals = f["data"]["meta_points"]["residuals"][0, k]
    assert np.all(residuals[~valid] < 0) and np.all(residuals[valid] >= 0) and (~valid).sum() > 50
    assert list(f["parameters"]["EVENT"]["LABELS"]["value"]) == ["calibration"]
    analog = list(f["parameters"]["ANALOG"]["LABELS"]["value"])
    assert analog == ["pelvis_status", "thigh_r_status", "shank_r_status"]

    with open(out, "rb") as fh:
        r = c3d.Reader(fh)
        assert r.point_rate == RATE and r.point_used == len(labels)
        assert [x.strip() for x in r.point_labels] == labels
        frames = list(r.read_frames())
    assert len(frames) == report.frames
    i = int(np.flatnonzero(valid)[10])
    _, points, analog_values = frames[i]
    np.testing.assert_allclose(points[k, :3], prox["shank_r"][i] * 1000, atol=0.05)
    assert points[k, 3] >= 0 and frames[int(np.flatnonzero(~valid)[0])][1][k, 3] < 0


# --- bad input ----------------------------------------------------------------------------
def test_a_session_never_calibrated_is_refused_unless_asked_for(tmp_path, capsys):
    path, _ = live_like_session(tmp_path, calibrate_at_s=None, duration_s=1.5, gap=None)
    out = tmp_path / "never.csv"
    assert _cli("export", str(path), "--format", "csv", "-o", str(out)) == 1
    err = capsys.readouterr().err
    assert "never calibrated" in err and "--include-uncalibrated" in err and not out.exists()
    assert _cli("export", str(path), "--format", "csv", "-o", str(out), "--include-uncalibrated") == 0
    _, header, rows = _read_csv(out)
    assert {r[header.index("pelvis_status")] for r in rows} == {"uncalibrated"}


def test_one_segment_only_exports_its_orientations_but_no_skeleton(tmp_path):
    path, _ = live_like_session(tmp_path, segments=("pelvis",), duration_s=2.0, gap=None)
    for fmt in ("bvh", "c3d"):
        with pytest.raises(ExportError, match="only pelvis has data.*at least two"):
            export_session(path, fmt, tmp_path / f"one.{fmt}")
        assert not (tmp_path / f"one.{fmt}").exists()
    report = export_session(path, "csv", tmp_path / "one.csv")
    meta, header, rows = _read_csv(tmp_path / "one.csv")
    assert header[:6] == ["time_s", "pelvis_qw", "pelvis_qx", "pelvis_qy", "pelvis_qz", "pelvis_status"]
    assert "thigh_r" in meta["segments_without_data"] and any("no data from" in n for n in report.notes)


def test_frame_times_stepping_back_are_refused_with_the_reason(tmp_path):
    path, _ = live_like_session(tmp_path, duration_s=2.0, gap=None, clock_step_at=100)
    with pytest.raises(ExportError, match="step back by .* at frame seq 100.*clock"):
        export_session(path, "csv", tmp_path / "x.csv")
    assert not (tmp_path / "x.csv").exists()


def test_a_file_without_frames_or_samples_says_so(tmp_path):
    with Recorder(tmp_path, flush_interval_s=0.2, idle_timeout_s=600) as rec:
        rec.set_config("empty", {"body_model": "full_body", "height_m": 1.75})
        rec.start_session("empty")
        rec.event("empty", "node_join", {"segment": "pelvis"})
    path = next(tmp_path.glob("empty_*.mcap"))
    with pytest.raises(ExportError, match="neither skeleton frames nor raw samples"):
        export_session(path, "bvh", tmp_path / "x.bvh")


def test_the_map_option_overrides_and_refuses_two_sensors_on_one_body(live, tmp_path, capsys):
    path, _ = live
    out = tmp_path / "m.sto"
    assert _cli("export", str(path), "--format", "sto", "--opensim-model", "rajagopal2015",
                "--map", "thigh_r=femur_l", "-o", str(out)) == 0
    columns = out.read_text().split("endheader\n")[1].split("\n")[0].split("\t")
    assert columns == ["time", "pelvis_imu", "femur_l_imu", "tibia_r_imu"]
    assert (tmp_path / "m_imu_placer.xml").is_file() and (tmp_path / "m_imu_ik.xml").is_file()
    assert _cli("export", str(path), "--format", "sto", "--opensim-model", "rajagopal2015",
                "--map", "thigh_r=tibia_r", "-o", str(out)) == 1
    assert "both map to body 'tibia_r'" in capsys.readouterr().err
    assert _cli("export", str(path), "--format", "csv", "--map", "thigh_r=femur_r", "-o", str(out)) == 1


def test_writers_reject_bad_status_lengths():
    t = np.arange(3) / RATE
    q = {"pelvis": np.tile([1.0, 0, 0, 0], (3, 1))}
    with pytest.raises(ValueError, match="status of 'pelvis'"):
        skeleton.write_csv(io.StringIO(), t, q, status={"pelvis": np.array(["ok"] * 2)})
