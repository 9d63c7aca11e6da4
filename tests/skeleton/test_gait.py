"""Gait events and temporal parameters against the simulator's known events."""

from __future__ import annotations

import numpy as np
import pytest

from skeleton import load_preset
from skeleton.gait import detect_events, gait_parameters
from skeleton.simulate import SuitSimulator

RATE = 100.0


@pytest.fixture(scope="module")
def walk():
    model = load_preset("full_body", 1.75)
    sim = SuitSimulator(model, "walk", rate_hz=RATE, seed=4, speed_m_s=1.2, cadence_spm=120.0)
    duration = 30.0
    rec = sim.read(int(duration * RATE))
    return sim, rec, sim.gait_events(duration)


def _matched_errors(found: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.array([np.min(np.abs(found - x)) for x in truth])


def test_events_are_within_20_ms_of_the_truth(walk):
    sim, rec, truth = walk
    for foot in ("foot_l", "foot_r"):
        ev = detect_events(rec[foot].t, rec[foot].gyr)
        for key, found in (("ic", ev.ic), ("to", ev.to)):
            true = truth[foot][key]
            true = true[(true > found.min() - 0.3) & (true < found.max() + 0.3)]
            err = _matched_errors(found, true)
            assert true.size > 20
            assert np.mean(err <= 0.020) >= 0.95, (foot, key, np.sort(err)[-5:])
            assert found.size <= true.size + 1  # nothing invented


def test_cadence_stance_and_symmetry_of_a_simulated_walk(walk):
    sim, rec, _ = walk
    t = rec["foot_l"].t
    res = gait_parameters(t, {"foot_l": rec["foot_l"].gyr, "foot_r": rec["foot_r"].gyr})
    assert res.cadence_spm == pytest.approx(sim.cadence_spm, rel=0.01)
    for foot in ("foot_l", "foot_r"):
        assert res.stride_time_s[foot] == pytest.approx(120.0 / sim.cadence_spm, rel=0.01)
        assert res.stance_pct[foot] == pytest.approx(60.0, abs=3.0)
    assert res.symmetry_index_pct["stride_time"] < 2.0


def test_no_walking_and_a_missing_foot_are_reported_not_invented():
    model = load_preset("full_body", 1.75)
    rec = SuitSimulator(model, "still", rate_hz=RATE, seed=1).read(1000)
    res = gait_parameters(rec["foot_l"].t, {"foot_l": rec["foot_l"].gyr, "foot_r": None})
    assert res.cadence_spm is None and res.stride_time_s["foot_l"] is None and res.stride_time_s["foot_r"] is None
    assert any("no sensor" in n for n in res.notes) and any("no walking" in n for n in res.notes)


def test_the_offline_analysis_has_a_gait_section_with_tables_and_curves(tmp_path):
    from server.offline import analyze
    from tests.sessions.helpers import simulated_session

    path = simulated_session(tmp_path, duration_s=16.0, calibrate_at_s=2.5)
    a = analyze.analyze(path)
    gait = a.gait
    assert gait["translation"]["available"], gait["notes"]
    assert gait["cadence_spm"] == pytest.approx(108.0, rel=0.01)  # the simulator's default walk
    sim = SuitSimulator(load_preset("full_body", 1.75), "walk")
    for foot in ("foot_l", "foot_r"):
        row = gait["feet"][foot]
        assert row["strides"] >= 8
        assert row["stride_length_m"] == pytest.approx(sim.stride_length_m, rel=0.03)
        assert row["speed_m_s"] == pytest.approx(sim.speed_m_s, rel=0.03)
    knee = gait["normalised_curves"]["knee_l"]
    assert len(knee["mean_deg"]) == 101 and max(knee["mean_deg"]) > 40.0
    out = analyze.write_report(path, tmp_path / "report")
    assert out["gait_csv"].exists() and out["gait_curves_csv"].exists()
    page = out["html"].read_text()
    assert "<h2>Gait</h2>" in page and "gait-cycle-normalised" in page


def test_the_offline_analysis_of_a_body_without_feet_says_so(tmp_path):
    from server.offline import analyze
    from tests.sessions.helpers import simulated_session

    path = simulated_session(tmp_path, suit="arm", preset="arm", duration_s=2.0, calibrate_at_s=None)
    gait = analyze.analyze(path).gait
    assert "feet" not in gait and any("no feet" in n or "no orientation" in n for n in gait["notes"])
