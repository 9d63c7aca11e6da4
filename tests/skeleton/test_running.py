"""Running: the simulated run's geometry, gait events and the root translation across flights."""

from __future__ import annotations

import numpy as np
import pytest

from skeleton import joint_angles, load_preset
from skeleton.gait import gait_parameters
from skeleton.simulate import SuitSimulator
from skeleton.translation import root_translation

RATE = 100.0
SPEED = 3.0
STEADY_S = 3.0 + 1.5
FEET = ("foot_l", "foot_r")


def _pairs(events: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Each initial contact with the toe-off that ends its stance."""
    ic = np.array([a for a in events["ic"] if (events["to"] > a).any()])
    return ic, np.array([events["to"][events["to"] > a][0] for a in ic])


@pytest.fixture(scope="module")
def run30():
    model = load_preset("full_body", 1.75)
    sim = SuitSimulator(model, "run", rate_hz=RATE, seed=2, speed_m_s=SPEED, cadence_spm=170.0)
    rec = sim.read(int((STEADY_S + 30.0 / SPEED + 0.2) * RATE))
    return model, sim, rec


def test_the_run_has_flight_phases_and_running_knee_angles(run30):
    model, sim, rec = run30
    t = rec["pelvis"].t
    ev = sim.gait_events(t[-1])
    assert sim.speed_m_s == pytest.approx(SPEED) and sim.cadence_spm == pytest.approx(170.0)
    stance = {f: np.zeros(t.size, bool) for f in FEET}
    for f in FEET:
        for a, b in zip(*_pairs(ev[f])):
            stance[f] |= (t >= a) & (t < b)
    steady = t >= STEADY_S
    flight = steady & ~stance["foot_l"] & ~stance["foot_r"]
    assert flight.mean() > 0.1  # both feet off the ground between steps
    assert not np.any(stance["foot_l"] & stance["foot_r"] & steady)  # never double support
    mid, stance_max, peak = _knee_profile(model, rec, ev)
    print(f"\nrun: mid-stance knee {np.mean(mid):.1f}°, swing peak {np.mean(peak):.1f}°, flight {100 * flight[steady].mean():.0f} % of the time")
    assert 20.0 <= np.min(mid) and np.max(mid) <= 45.0  # a runner's mid-stance knee
    assert np.max(stance_max) <= 45.0  # and nowhere deeper in the stance
    assert 90.0 <= np.min(peak) and np.max(peak) <= 130.0  # a running swing


def _knee_profile(model, rec, ev) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left knee flexion (°) per stride: at mid-stance (half-way from contact to toe-off), its
    largest value in the stance, its peak in the swing."""
    t = rec["pelvis"].t
    j = joint_angles(model, {s: c.q_segment for s, c in rec.items()})["knee_l"]
    knee = j.degrees[:, j.names.index("flexion")]
    ic, to = _pairs(ev["foot_l"])
    mid = np.array([np.interp(0.5 * (a + b), t, knee) for a, b in zip(ic, to)])
    stance_max = np.array([knee[(t >= a) & (t <= b)].max() for a, b in zip(ic, to)])
    peak = np.array([knee[(t > b) & (t < a)].max() for b, a in zip(to, ic[1:])])
    return mid, stance_max, peak


@pytest.mark.parametrize("speed, cadence", [(2.5, 160.0), (3.0, 180.0), (2.0, 150.0)])
def test_the_stance_knee_stays_a_runners_at_other_speeds_and_cadences(speed, cadence):
    model = load_preset("full_body", 1.75)
    sim = SuitSimulator(model, "run", rate_hz=RATE, seed=3, speed_m_s=speed, cadence_spm=cadence)
    rec = sim.read(int((STEADY_S + 5.0) * RATE))
    assert sim.speed_m_s == pytest.approx(speed) and sim.cadence_spm == pytest.approx(cadence)
    mid, stance_max, peak = _knee_profile(model, rec, sim.gait_events(rec["pelvis"].t[-1]))
    print(f"\nrun {speed} m/s, {cadence:.0f} steps/min: mid-stance knee {mid.mean():.1f}°, stance max "
          f"{stance_max.mean():.1f}°, swing peak {peak.mean():.1f}°")
    assert mid.size >= 4
    assert 20.0 <= mid.min() and mid.max() <= 45.0 and stance_max.max() <= 45.0
    assert 90.0 <= peak.min() and peak.max() <= 130.0


def test_translation_over_30_m_of_running_within_5_percent(run30):
    model, sim, rec = run30
    t = rec["pelvis"].t
    tr = root_translation(model, t, {s: c.q_segment for s, c in rec.items()}, {f: rec[f].gyr for f in FEET})
    assert tr.available, tr.note
    truth = sim.pelvis_position(t)
    start = t >= STEADY_S
    est = tr.root[-1, :2] - tr.root[start][0, :2]
    true = truth[-1, :2] - truth[start][0, :2]
    err = abs(np.linalg.norm(est) - np.linalg.norm(true)) / np.linalg.norm(true)
    vertical = float(np.ptp(tr.root[start, 2] - truth[start, 2]))
    print(f"\nrun 30 m: distance error {100 * err:.3f} %, final error {np.linalg.norm(est - true):.3f} m, vertical range {vertical:.3f} m")
    assert np.linalg.norm(true) > 29.0
    assert err <= 0.05 and np.linalg.norm(est - true) <= 1.0 and vertical <= 0.1


def test_gait_events_of_the_run_within_20_ms(run30):
    model, sim, rec = run30
    t = rec["pelvis"].t
    res = gait_parameters(t, {f: rec[f].gyr for f in FEET})
    truth = sim.gait_events(t[-1])
    errors = []
    for f in FEET:
        for key in ("ic", "to"):
            est = getattr(res.events[f], key)
            assert est.size >= len(truth[f][key]) - 1
            errors += [float(np.min(np.abs(est - x))) for x in truth[f][key]]
    errors = np.array(errors)
    print(f"\nrun events: median error {1000 * np.median(errors):.1f} ms, {100 * np.mean(errors <= 0.02):.0f} % within 20 ms; "
          f"cadence {res.cadence_spm:.1f} vs {sim.cadence_spm:.1f} steps/min")
    assert np.mean(errors <= 0.02) >= 0.95
    assert res.cadence_spm == pytest.approx(sim.cadence_spm, rel=0.02)


def test_with_the_filter_in_the_loop_30_m_of_running_within_5_percent(run30):
    from skeleton import calibrate
    from tests.skeleton.helpers import fused

    model, sim, rec = run30
    q = fused(rec, RATE)
    t = rec["pelvis"].t
    window = (t >= 1.0) & (t < 2.9)
    cal = calibrate(model, "n-pose", {s: v[window] for s, v in q.items()}, {s: rec[s].gyr[window] for s in rec})
    tr = root_translation(model, t, cal.apply_all(q), {f: rec[f].gyr for f in FEET})
    assert tr.available, tr.note
    start = t >= STEADY_S
    truth = sim.pelvis_position(t)
    est_path = tr.root[-1, :2] - tr.root[start][0, :2]
    true_path = truth[-1, :2] - truth[start][0, :2]
    err = abs(np.linalg.norm(est_path) - np.linalg.norm(true_path)) / np.linalg.norm(true_path)
    vertical = float(np.ptp(tr.root[start, 2] - truth[start, 2]))
    print(f"\nfiltered run 30 m: distance error {100 * err:.2f} %, vertical range {vertical:.3f} m")
    assert err <= 0.05 and vertical <= 0.3, (err, vertical)
