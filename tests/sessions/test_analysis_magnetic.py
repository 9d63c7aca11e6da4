"""The magnetic-disturbance figure of the analysis: ~0 % on the simulator's clean field, the
disturbed seconds flagged when a magnet-like field is added to one segment, and on BROAD the
trials with a magnet attached to the sensor flagged while the undisturbed trials are not."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from server.offline import analyze, magnetic
from server.protocol import wire
from server.session.recorder import Recorder

from tests.sessions.helpers import simulated_session

DISTURBED = "forearm_l"
WINDOW_S = (4.0, 7.0)
MAGNET_UT = np.array([18.0, -12.0, 25.0])  # a magnet fixed to the sensor: a constant offset in its frame


def _session_with_magnet(directory: Path, duration_s: float = 10.0) -> Path:
    """A simulated walk recorded like ``simulated_session``, with MAGNET_UT added to one
    segment's field during WINDOW_S."""
    import skeleton
    from skeleton.simulate import simulate_suit

    model = skeleton.load_preset("full_body")
    chunks = simulate_suit(model, "walk", duration_s, rate_hz=100.0, seed=2)
    t0_ns = time.time_ns()
    names = list(chunks)
    n = len(chunks[names[0]].t)
    with Recorder(directory, flush_interval_s=0.2, idle_timeout_s=600) as rec:
        rec.set_config("mag", {"body_model": "full_body", "height_m": 1.75, "body": model.to_dict(),
                               "frame_rate_hz": 100.0})
        for start in range(0, n, 10):
            for i, seg in enumerate(names):
                c = chunks[seg]
                sl = slice(start, min(n, start + 10))
                mag = c.mag[sl].copy()
                if seg == DISTURBED:
                    inside = (c.t[sl] >= WINDOW_S[0]) & (c.t[sl] < WINDOW_S[1])
                    mag[inside] += MAGNET_UT
                t_us = (c.t[sl] * 1e6).astype(np.int64) + 5_000_000 * (i + 1)
                p = wire.encode_batch(300 + i, start, t_us, c.gyr[sl], c.acc[sl], mag)
                rec.raw("mag", seg, p, wire.decode_batch(p), t0_ns + int(c.t[sl][-1] * 1e9) + 3_000_000)
    return next(Path(directory).glob("mag_*.mcap"))


def test_the_simulators_clean_field_reads_undisturbed(tmp_path):
    path = simulated_session(tmp_path, duration_s=12.0, calibrate_at_s=2.5)
    result = analyze.analyze(path)
    assert len(result.segments) == 15
    for seg in result.segments:
        assert seg.mag_present
        assert seg.mag_disturbed_pct < 0.5, (seg.segment, seg.mag_disturbed_pct)


def test_a_magnet_on_one_segment_is_flagged_there_and_only_then(tmp_path):
    result = analyze.analyze(_session_with_magnet(tmp_path))
    by_name = {s.segment: s for s in result.segments}
    for name, seg in by_name.items():
        if name != DISTURBED:
            assert seg.mag_disturbed_pct < 0.5, (name, seg.mag_disturbed_pct)
    t, _, flags = result._mag[DISTURBED]
    rel = t - t[0]
    inside = (rel >= WINDOW_S[0] + 0.05) & (rel < WINDOW_S[1] - 0.05)
    outside = (rel < WINDOW_S[0] - 0.05) | (rel >= WINDOW_S[1] + 0.05)
    assert flags[inside].mean() > 0.8, flags[inside].mean()
    assert flags[outside].mean() < 0.005, flags[outside].mean()
    share = 100.0 * (WINDOW_S[1] - WINDOW_S[0]) / (rel[-1] - rel[0])
    assert 0.8 * share < by_name[DISTURBED].mag_disturbed_pct < 1.05 * share


def test_the_dip_test_ignores_the_accelerometers_motion():
    """A still field and an accelerating sensor: the raw accelerometer's direction swings by tens
    of degrees, the field's dip against the filter's inclination does not."""
    rate = 100.0
    t = np.arange(0, 20, 1 / rate)
    gyr = np.zeros((len(t), 3))
    acc = np.tile([0.0, 0.0, 9.81], (len(t), 1))
    acc[:, 0] = 4.0 * np.sin(2 * np.pi * 1.5 * t)  # shaken back and forth: ±22° of apparent tilt
    rng = np.random.default_rng(0)
    mag = np.tile([0.0, 20.0, -40.0], (len(t), 1)) + rng.normal(0, 0.3, (len(t), 3))
    flags, rel = magnetic.magnetic_disturbance(gyr, acc, mag, rate)
    assert flags.mean() < 0.005 and np.nanmax(np.abs(rel - 1)) < 0.05


BROAD = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "broad"


@pytest.mark.skipif(not BROAD.is_dir(), reason="BROAD data (../shared/data/broad) not present")
def test_broad_trials_with_a_magnet_on_the_sensor_are_flagged_and_undisturbed_ones_are_not():
    pytest.importorskip("h5py", reason="h5py reads the BROAD trials")
    from estimators.evaluation import broad

    seen = {"attached": 0, "undisturbed": 0}
    for path in broad.list_trials(BROAD):
        if "attached_magnet" in path.stem:
            kind = "attached"
        elif "undisturbed" in path.stem:
            kind = "undisturbed"
        else:
            continue
        trial = broad.load_trial(path)
        flags, _ = magnetic.magnetic_disturbance(trial.gyr, trial.acc, trial.mag, trial.rate_hz)
        pct = 100.0 * flags.mean()
        if kind == "attached":
            assert pct > 5.0, (path.stem, pct)
        else:
            assert pct < 1.0, (path.stem, pct)
        seen[kind] += 1
    if not all(seen.values()):
        pytest.skip(f"the BROAD folder lacks attached-magnet or undisturbed trials: {seen}")
