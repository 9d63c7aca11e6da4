"""The analysis works on a uniform frame series.  Irregular recorded frames (intervals of 0.3–40 ms,
rows repeating the previous one, a stall, a segment dropping out) of a file with raw samples are
rebuilt from the raw samples on the grid, so velocities are those of the motion; without raw
samples they are resampled between their own times; frames already on the grid are used as
recorded.  The report says which, shows frame gaps and prints each angle convention once."""

from __future__ import annotations

import csv
import html
import json

import numpy as np
import pytest

from server.offline import analyze, export, reprocess
from server.protocol import wire
from server.schemas import SkeletonFrame
from server.session import load, reader
from server.session.recorder import Recorder

from tests.sessions.helpers import simulated_session

RATE = 100.0
STALL = (4.0, 0.15)           # a 150 ms stall of the frame thread at 4 s
DROPOUT = (5.0, 6.2)          # hand_r sends nothing from 5.0 s to 6.2 s
DROPPED = "hand_r"
STALE_AFTER_S = 0.5           # the live server's stale_after_s


def _truth(sim):
    """The simulated session reprocessed onto the uniform grid: the reference motion."""
    import skeleton

    series = export.series_from_raw(load.load_session(sim, frames=False, orientations=False))
    positions, angles = skeleton.positions_and_angles(series.model, series.q)
    return series, positions, angles


def _irregular_frames(series, positions, angles, seed: int = 3):
    """What a loaded live server recorded: each frame at an irregular time shows the newest grid
    value 5 ms before it (held when nothing new came: repeated rows)."""
    rng = np.random.default_rng(seed)
    t = series.t
    times = [t[0] + 0.005]
    while times[-1] < t[-1]:
        u = rng.random()
        step = rng.uniform(0.0003, 0.009) if u < 0.55 else rng.uniform(0.010, 0.042)
        rel = times[-1] - t[0]
        if rel < STALL[0] <= rel + step:
            step = STALL[1]
        times.append(times[-1] + step)
    times = np.array(times[:-1])
    idx = np.clip(np.searchsorted(t, times - 0.005, side="right") - 1, 0, len(t) - 1)
    frames = []
    for seq, (tau, i) in enumerate(zip(times, idx)):
        rel = tau - t[0]
        segments = {}
        for s in series.q:
            k, status = i, str(series.status[s][i])
            if s == DROPPED and DROPOUT[0] <= rel < DROPOUT[1]:
                k = int(np.searchsorted(t, t[0] + DROPOUT[0]))  # held at its last value …
                status = "ok" if rel < DROPOUT[0] + STALE_AFTER_S else "stale"  # … stale after 0.5 s
            segments[s] = {"orientation": [float(c) for c in series.q[s][k]],
                           "position": [float(c) for c in positions[s][k]], "status": status}
        joints = {j: {"convention": a.convention, "names": list(a.names),
                      "degrees": [float(d) for d in np.nan_to_num(a.degrees[i])]} for j, a in angles.items()}
        frames.append(SkeletonFrame.model_validate({"suit": "irr", "seq": seq, "time": float(tau),
                                                    "segments": segments, "joints": joints}))
    return frames


def _node_t0(sim, segment, _cache={}):
    """The node clock (s) of ``segment``'s first sample: the simulated motion's time 0."""
    key = (sim, segment)
    if key not in _cache:
        _cache[key] = float(load.load_session(sim, frames=False, orientations=False).segments[segment].t_us[0]) * 1e-6
    return _cache[key]


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    import skeleton

    tmp = tmp_path_factory.mktemp("series")
    sim = simulated_session(tmp / "sim", duration_s=9.0, calibrate_at_s=2.5)
    series, positions, angles = _truth(sim)
    frames = _irregular_frames(series, positions, angles)
    model = skeleton.load_preset("full_body")
    with Recorder(tmp / "live", idle_timeout_s=600) as rec:
        rec.set_config("irr", {"body_model": "full_body", "height_m": 1.75, "body": model.to_dict(),
                               "frame_rate_hz": RATE, "calibration_window_s": 2.0})
        for topic, msg in reader.iter_messages(sim, {"/events"}, prefixes=("/raw/",)):
            if topic == "/events":
                ev = json.loads(msg.data)
                if ev["kind"] == "calibration":
                    rec.event("irr", "calibration", ev["data"], time_ns=msg.log_time)
                continue
            batch = wire.decode_batch(msg.data)
            rel = batch.t_us.astype(float) * 1e-6 - _node_t0(sim, topic[5:])
            if topic[5:] == DROPPED and np.any((rel >= DROPOUT[0]) & (rel < DROPOUT[1])):
                continue
            rec.raw("irr", topic[5:], msg.data, batch, msg.log_time)
        for f in frames:
            rec.frame(f, f.model_dump_json().encode())
    live = next((tmp / "live").glob("irr_*.mcap"))
    with Recorder(tmp / "frames", idle_timeout_s=600) as rec:
        rec.set_config("irr", {"body_model": "full_body", "height_m": 1.75, "body": model.to_dict(),
                               "frame_rate_hz": RATE, "calibration_window_s": 2.0})
        rec.start_session("irr")
        for f in frames:
            rec.frame(f, f.model_dump_json().encode())
    frames_only = next((tmp / "frames").glob("irr_*.mcap"))
    uniform = tmp / "uniform.mcap"
    reprocess.run(sim, uniform)
    return {"sim": sim, "series": series, "frames": frames, "live": live, "frames_only": frames_only,
            "uniform": uniform, "tmp": tmp}


def _peak(result, joint="knee_l", angle="flexion", key="peak_abs_velocity_dps"):
    return next(getattr(j, key) for j in result.joints if j.joint == joint and j.angle == angle)


def _truth_peak(series):
    import skeleton

    a = skeleton.joint_angles(series.model, series.q)["knee_l"]
    ok = (series.status["thigh_l"] == "ok") & (series.status["shank_l"] == "ok")
    deg = np.where(ok, a.degrees[:, list(a.names).index("flexion")], np.nan)
    step = np.diff(deg)
    return float(np.nanmax(np.abs(step)) * RATE)


def _naive_peak(frames) -> float:
    """Peak knee flexion velocity from differences between the recorded frames' own times."""
    t = np.array([f.time for f in frames])
    knee = np.array([f.joints["knee_l"].degrees[0] for f in frames])
    return float(np.max(np.abs(np.diff(knee)) / np.diff(t)))


def test_irregular_live_frames_are_rebuilt_on_the_grid_from_the_raw_samples(recordings):
    frames = recordings["frames"]
    truth = _truth_peak(recordings["series"])
    assert _naive_peak(frames) > 3 * truth  # the recording is as irregular as a loaded live server's
    result = analyze.analyze(recordings["live"])
    info = result.frames
    assert info.resampled and info.from_raw and info.recorded_frames == len(frames)
    assert info.repeated_rows > 0.1 * len(frames)
    assert info.interval_p50_ms < 10 < info.interval_p99_ms
    assert info.grid_frames == len(recordings["series"].t)
    assert _peak(result) == pytest.approx(truth, rel=0.02)
    assert result.source == "reprocessed"
    assert result.notes[0].startswith("frames: resampled onto a uniform 100 Hz grid")
    assert "from the raw samples" in result.notes[0]
    assert f"{len(frames)} frames, intervals p50" in result.notes[0]
    assert f"{info.repeated_rows} rows" in result.notes[0]


def test_irregular_frames_without_raw_samples_are_resampled_between_their_times(recordings):
    frames = recordings["frames"]
    result = analyze.analyze(recordings["frames_only"])
    info = result.frames
    assert info.resampled and not info.from_raw and result.source == "recorded frames"
    span = frames[-1].time - frames[0].time
    assert info.grid_frames == pytest.approx(span * RATE, abs=2)
    assert "from the recorded frames (slerp between their times)" in result.notes[0]
    assert _peak(result) < 0.75 * _naive_peak(frames)


def test_the_analysis_starts_at_the_first_calibrated_frame(recordings):
    result = analyze.analyze(recordings["live"])
    assert result.frames.first_calibrated_s == pytest.approx(2.5, abs=0.1)
    assert result._t[0] - recordings["frames"][0].time == pytest.approx(2.5, abs=0.1)
    assert all(np.isfinite(deg).any() for _, deg in result._angles.values() if len(deg))


@pytest.mark.parametrize("which", ["live", "frames_only"])
def test_frame_gaps_are_shown_for_the_session_and_per_segment(recordings, which):
    result = analyze.analyze(recordings[which])
    assert result.frames.frame_gaps >= 1
    assert result.frames.longest_frame_gap_s == pytest.approx(STALL[1], abs=0.05)
    series_t0 = result._t[0] - (result.frames.first_calibrated_s or 0.0)
    # the dropout is not data: the wrist has no angle there (no held copy, no interpolation)
    wrist = result._angles["wrist_r"][1]
    t = result._t - series_t0
    inside = (t > DROPOUT[0] + 0.1) & (t < DROPOUT[1] - 0.1)
    assert inside.any() and np.isnan(wrist[inside]).all()
    assert np.isfinite(wrist[t < DROPOUT[0] - 0.1]).any() and np.isfinite(wrist[t > DROPOUT[1] + 0.1]).any()
    if which == "live":  # per segment (segments with raw samples)
        hand = next(s for s in result.segments if s.segment == DROPPED)
        assert hand.frame_gaps == 1
        assert hand.longest_frame_gap_s == pytest.approx(DROPOUT[1] - DROPOUT[0], abs=0.15)
        assert next(s for s in result.segments if s.segment == "shank_l").frame_gaps == 0


def test_frames_already_on_the_grid_are_used_as_recorded(recordings):
    result = analyze.analyze(recordings["uniform"])
    info = result.frames
    assert not info.resampled and info.repeated_rows == 0
    assert info.grid_frames == info.recorded_frames
    assert "already on a uniform 100 Hz grid: used as recorded" in result.notes[0]
    truth = _truth_peak(recordings["series"])
    assert _peak(result) == pytest.approx(truth, rel=0.02)


def test_the_report_prints_the_frame_series_and_each_convention_once(recordings, tmp_path):
    paths = analyze.write_report(recordings["live"], tmp_path / "report")
    page = paths["html"].read_text()
    result = analyze.analyze(recordings["live"])
    assert html.escape(result.frames.describe()) in page
    conventions = set(result.conventions.values())
    assert len(conventions) >= 2
    for c in conventions:
        assert page.count(html.escape(c)) == 1, c
    with open(paths["segments_csv"]) as f:
        rows = {r["segment"]: r for r in csv.DictReader(f)}
    assert int(rows[DROPPED]["frame_gaps"]) == 1 and int(rows["thigh_l"]["frame_gaps"]) == 0
    assert list(rows)[:3] == ["pelvis", "torso", "head"]  # anatomical order
