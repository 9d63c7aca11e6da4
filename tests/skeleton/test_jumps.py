"""Countermovement jumps: take-off, landing and height against the simulator's known jumps."""

from __future__ import annotations

import numpy as np
import pytest

from skeleton import load_preset
from skeleton.jumps import detect_jumps
from skeleton.simulate import SuitSimulator

RATE = 100.0


@pytest.mark.parametrize("height", [0.2, 0.35])
def test_jump_heights_within_2_cm_and_events_within_a_sample(height):
    sim = SuitSimulator(load_preset("full_body", 1.75), "cmj", rate_hz=RATE, seed=5, jump_height_m=height)
    duration = 16.0
    rec = sim.read(int(duration * RATE))
    p = rec["pelvis"]
    res = detect_jumps(p.t, p.acc, p.q_sensor)
    truth = sim.jump_events(duration)
    assert len(res.jumps) == len(truth["takeoff"]) == 3, res.notes
    for jump, to, land in zip(res.jumps, truth["takeoff"], truth["landing"]):
        assert jump.takeoff_s == pytest.approx(to, abs=1.5 / RATE)
        assert jump.landing_s == pytest.approx(land, abs=1.5 / RATE)
        assert jump.height_flight_m == pytest.approx(height, abs=0.02)
        assert jump.height_velocity_m == pytest.approx(height, abs=0.02)
        assert jump.contact_s is None  # countermovement jumps, far apart


def test_walking_has_no_jumps_and_a_missing_sensor_is_reported():
    sim = SuitSimulator(load_preset("full_body", 1.75), "walk", rate_hz=RATE, seed=5)
    p = sim.read(1000)["pelvis"]
    res = detect_jumps(p.t, p.acc, p.q_sensor)
    assert res.jumps == [] and any("no flight" in n for n in res.notes)
    res = detect_jumps(p.t, None)
    assert res.jumps == [] and any("no pelvis accelerometer" in n for n in res.notes)
