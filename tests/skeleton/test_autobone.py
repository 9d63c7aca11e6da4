"""Leg lengths from a walk (skeleton.autobone) on simulated subjects with known lengths.

The subjects' sensors go through the real filter (``estimators.estimate_many``, simulated
sensor noise and gyroscope bias) and the N-pose calibration; the estimate is compared with the
lengths the simulator walked with."""

from __future__ import annotations

import json

import numpy as np
import pytest

import estimators
from skeleton import calibrate, load_preset
from skeleton.autobone import ESTIMATED, estimate_lengths
from skeleton.simulate import SuitSimulator

RATE = 100.0
N_POSE_S = 3.0
STEADY_S = N_POSE_S + 1.5  # the blend into walking slides the simulated feet: left out
FEET = ("foot_l", "foot_r")


def _subject(height: float, thigh: float, shank: float, preset: str = "lower_body"):
    """The height model and a subject whose thighs and shanks are ``thigh`` and ``shank`` times it."""
    base = load_preset(preset, height)
    true = {n: base.segment(n).length * (thigh if n.startswith("thigh") else shank) for n in ESTIMATED}
    return base, base.with_lengths(true), true


def _filtered_walk(subject, seconds: float, seed: int, motion: str = "walk"):
    """Times, calibrated filtered orientations and foot gyroscopes of the steady part of a walk."""
    sim = SuitSimulator(subject, motion, rate_hz=RATE, seed=seed, n_pose_s=N_POSE_S)
    rec = sim.read(int((STEADY_S + seconds) * RATE))
    names = list(rec)
    est = estimators.estimate_many([(rec[s].gyr, rec[s].acc, rec[s].mag) for s in names], RATE)
    q = {s: est[i] for i, s in enumerate(names)}
    t = rec["pelvis"].t
    window = (t >= N_POSE_S - 2.0) & (t < N_POSE_S - 0.1)
    cal = calibrate(subject, "n-pose", {s: v[window] for s, v in q.items()}, {s: rec[s].gyr[window] for s in rec})
    q = cal.apply_all(q)
    sel = t >= STEADY_S
    return t[sel], {s: v[sel] for s, v in q.items()}, {f: rec[f].gyr[sel] for f in FEET}


@pytest.mark.parametrize("height, thigh, shank, seed", [
    (1.75, 1.08, 0.93, 1), (1.75, 1.08, 0.93, 2), (1.62, 0.94, 1.06, 3), (1.88, 1.05, 0.95, 4)])
def test_leg_lengths_of_a_filtered_walk_are_within_5_percent(height, thigh, shank, seed):
    base, subject, true = _subject(height, thigh, shank)
    t, q, gyr = _filtered_walk(subject, 40.0, seed)
    est = estimate_lengths(base, t, q, gyr)
    assert est.available, est.note
    assert set(est.estimated) == set(ESTIMATED)
    lines = []
    for name in ESTIMATED:
        v = est.lengths[name]
        err = v.value_m / true[name] - 1.0
        lines.append(f"{name} {v.value_m:.4f} ± {v.uncertainty_m:.4f} m (true {true[name]:.4f}, "
                     f"height model {v.model_m:.4f}, error {100 * err:+.2f} %)")
        # measured: at most 2.2 % over these subjects; the issue asks for 5 %
        assert abs(err) <= 0.03, lines[-1]
        # the estimate finds the subject, not the height model it started from
        assert abs(v.value_m - true[name]) < 0.5 * abs(v.model_m - true[name]), lines[-1]
        # the confidence is honest: the error lies within three reported uncertainties
        assert 0.0 < v.uncertainty_m <= 0.05 * v.value_m, lines[-1]
        assert abs(v.value_m - true[name]) <= 3.0 * v.uncertainty_m, lines[-1]
    print("\n" + "\n".join(lines))
    # the rest is kept from the height model and says why
    for name in ("pelvis", "foot_l", "foot_r"):
        assert not est.lengths[name].observable and est.lengths[name].value_m == base.segment(name).length
        assert "not observable" in est.lengths[name].note
    assert "height" in est.scale


def test_a_full_body_keeps_the_upper_body_and_the_estimate_makes_a_body_model():
    base, subject, true = _subject(1.75, 1.08, 0.93, preset="full_body")
    t, q, gyr = _filtered_walk(subject, 25.0, 5)
    est = estimate_lengths(base, t, q, gyr)
    assert est.available, est.note
    assert set(est.estimated) == set(ESTIMATED)
    for name in ESTIMATED:
        assert abs(est.estimated[name] / true[name] - 1.0) <= 0.05
    for name in ("torso", "head", "upper_arm_l", "forearm_r", "hand_l", "pelvis", "foot_r"):
        assert name in est.not_observable and est.lengths[name].value_m == base.segment(name).length
    model = base.with_lengths(est.estimated)
    assert set(model.measured) == set(ESTIMATED)
    doc = est.to_dict()
    assert doc["available"] and doc["lengths"]["thigh_l"]["observable"]
    assert doc["lengths"]["torso"]["observable"] is False and doc["lengths"]["torso"]["uncertainty_m"] is None


@pytest.mark.parametrize("motion", ["still", "squat", "cmj"])
def test_no_walking_is_refused_and_invents_no_lengths(motion):
    base = load_preset("lower_body", 1.75)
    sim = SuitSimulator(base, motion, rate_hz=RATE, seed=1, n_pose_s=1.0, noise=False)
    rec = sim.read(int(30 * RATE))
    est = estimate_lengths(base, rec["pelvis"].t, {s: c.q_segment for s, c in rec.items()},
                           {f: rec[f].gyr for f in FEET})
    assert not est.available, est.note
    assert est.estimated == {}
    assert all(v.value_m == base.segment(n).length for n, v in est.lengths.items())
    assert "not observable" in est.note or "too uncertain" in est.note


def test_a_short_walk_is_refused():
    base = load_preset("lower_body", 1.75)
    sim = SuitSimulator(base, "walk", rate_hz=RATE, seed=1, n_pose_s=1.0, noise=False)
    rec = sim.read(int(6 * RATE))
    est = estimate_lengths(base, rec["pelvis"].t, {s: c.q_segment for s, c in rec.items()},
                           {f: rec[f].gyr for f in FEET})
    assert not est.available and est.estimated == {}
    assert "no walking detected" in est.note


def test_no_feet_or_no_foot_gyroscope_is_refused():
    base = load_preset("lower_body", 1.75)
    sim = SuitSimulator(base, "walk", rate_hz=RATE, seed=1, n_pose_s=1.0, noise=False)
    rec = sim.read(int(20 * RATE))
    t = rec["pelvis"].t
    q = {s: c.q_segment for s, c in rec.items()}
    est = estimate_lengths(base, t, q, {"foot_l": rec["foot_l"].gyr, "foot_r": None})
    assert not est.available and est.estimated == {} and "no gyroscope on foot_r" in est.note
    est = estimate_lengths(base, t, {s: v for s, v in q.items() if s != "shank_l"}, {f: rec[f].gyr for f in FEET})
    assert not est.available and "shank_l" in est.note
    upper = load_preset("upper_body", 1.75)
    usim = SuitSimulator(upper, "arm-swing", rate_hz=RATE, seed=1, n_pose_s=1.0, noise=False)
    urec = usim.read(int(5 * RATE))
    est = estimate_lengths(upper, urec[upper.root.name].t, {s: c.q_segment for s, c in urec.items()}, {})
    assert not est.available and est.estimated == {} and "no thigh_l" in est.note
    assert set(est.lengths) == set(upper.names)


def _recorded_walk(directory, subject, height: float, seconds: float, seed: int):
    """A session file of ``subject`` walking, recorded by the real Recorder (raw samples, an
    N-pose calibration event at 2.5 s) with the height model of ``height`` as its body."""
    import time

    from server.protocol import wire
    from server.session.recorder import Recorder
    from skeleton.simulate import simulate_suit

    base = load_preset("lower_body", height)
    chunks = simulate_suit(subject, "walk", N_POSE_S + seconds, rate_hz=RATE, seed=seed, n_pose_s=N_POSE_S)
    names = list(chunks)
    n = len(chunks[names[0]].t)
    t0_ns = time.time_ns()
    with Recorder(directory, flush_interval_s=0.2, idle_timeout_s=600) as rec:
        rec.set_config("walker", {"body_model": "lower_body", "height_m": height, "body": base.to_dict(),
                                  "frame_rate_hz": RATE, "calibration_window_s": 2.0})
        for start in range(0, n, 10):
            for i, seg in enumerate(names):
                c, sl = chunks[seg], slice(start, min(n, start + 10))
                t_us = (c.t[sl] * 1e6).astype(np.int64) + 5_000_000 * (i + 1)  # each node its own clock
                p = wire.encode_batch(400 + i, start, t_us, c.gyr[sl], c.acc[sl], c.mag[sl])
                rec.raw("walker", seg, p, wire.decode_batch(p), t0_ns + int(c.t[sl][-1] * 1e9) + 3_000_000)
            if start <= 2.5 * RATE < start + 10:
                rec.event("walker", "calibration", {"pose": "n-pose"}, time_ns=t0_ns + int(2.5 * 1e9))
    return next(directory.glob("walker_*.mcap"))


def test_the_cli_estimates_a_body_file_from_a_recorded_walk_that_the_offline_commands_take(tmp_path, capsys):
    from server.cli import main
    from server.session import load
    from server.session.body import session_model

    base, subject, true = _subject(1.75, 1.08, 0.93)
    path = _recorded_walk(tmp_path, subject, 1.75, 40.0, seed=6)
    out = tmp_path / "subject.json"
    assert main(["body", "estimate", str(path), "-o", str(out)]) == 0
    report = capsys.readouterr().err
    print(report)
    doc = json.loads(out.read_text(encoding="utf-8"))
    assert doc["preset"] == "lower_body" and doc["height_m"] == 1.75
    assert set(doc["lengths"]) == set(ESTIMATED)
    for name, value in doc["lengths"].items():
        assert abs(value / true[name] - 1.0) <= 0.05, (name, value, true[name])
    assert "kept: " in report and "pelvis" in report and "±" in report
    # the file is a --body file: the session's model takes the lengths
    data = load.load_session(path, frames=False, orientations=False)
    model = session_model(data.config, list(data.segments), str(out))
    assert all(model.segment(n).length == pytest.approx(v) for n, v in doc["lengths"].items())
    assert main(["analyze", str(path), "-o", str(tmp_path / "report"), "--body", str(out)]) == 0


def test_the_cli_writes_nothing_for_a_recording_without_walking(tmp_path, capsys):
    from server.cli import main

    base = load_preset("lower_body", 1.75)
    path = _recorded_walk(tmp_path, base, 1.75, 0.5, seed=1)
    out = tmp_path / "subject.json"
    assert main(["body", "estimate", str(path), "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert "not observable" in err and "nothing written" in err
    assert not out.exists()
