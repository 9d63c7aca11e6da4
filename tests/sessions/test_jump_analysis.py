"""Jumps in the analysis of a recorded session: a countermovement and a drop jump are listed; the
flights of running, which land on one foot, are running steps and are not."""

from __future__ import annotations

import pytest

from server.offline import analyze

from tests.sessions.helpers import simulated_session


def _jumps(path):
    return analyze.summary(path)["gait"]["jumps"]


@pytest.mark.parametrize("motion", ["cmj", "drop-jump"])
def test_jumps_are_listed(tmp_path, motion):
    path = simulated_session(tmp_path, suit="jp", motion=motion, duration_s=14.0, calibrate_at_s=2.5)
    section = _jumps(path)
    assert section["jumps"], section
    if motion == "drop-jump":
        assert any(j["after_drop"] and j["contact_s"] and j["rsi"] for j in section["jumps"]), section
    assert not any("running steps" in n for n in section["notes"]), section["notes"]


def test_running_flights_are_not_jumps(tmp_path):
    path = simulated_session(tmp_path, suit="rn", motion="run", duration_s=14.0, calibrate_at_s=2.5)
    section = _jumps(path)
    assert section["jumps"] == [], section["jumps"][:3]
    assert any("running steps" in n for n in section["notes"]), section["notes"]
