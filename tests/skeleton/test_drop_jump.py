"""Drop jumps: the drop, the ground contact and the rebound against the simulator's known values."""

from __future__ import annotations

import numpy as np
import pytest

from skeleton import load_preset
from skeleton.jumps import detect_jumps
from skeleton.simulate import SuitSimulator

RATE = 100.0


@pytest.mark.parametrize("box,height,contact", [(0.3, 0.25, 0.22), (0.45, 0.35, 0.3)])
def test_drop_jump_heights_within_2_cm_and_contact_within_20_ms(box, height, contact):
    sim = SuitSimulator(load_preset("full_body", 1.75), "drop-jump", rate_hz=RATE, seed=4,
                        box_height_m=box, jump_height_m=height, contact_time_s=contact)
    duration = 17.0
    p = sim.read(int(duration * RATE))["pelvis"]
    res = detect_jumps(p.t, p.acc, p.q_sensor)
    truth = sim.jump_events(duration)
    assert len(res.drops) == len(res.jumps) == len(truth["takeoff"]) == 2, res.notes
    for drop, jump, k in zip(res.drops, res.jumps, range(2)):
        assert drop.takeoff_s == pytest.approx(truth["drop_off"][k], abs=0.02)
        assert drop.landing_s == pytest.approx(truth["drop_landing"][k], abs=0.02)
        assert drop.drop_height_m == pytest.approx(box, abs=0.03)
        assert jump.after_drop and jump.contact_s == pytest.approx(contact, abs=0.02)
        assert jump.height_flight_m == pytest.approx(height, abs=0.02)
        assert jump.height_velocity_m == pytest.approx(height, abs=0.02)
        assert jump.rsi == pytest.approx(jump.height_flight_m / jump.contact_s)
        print(f"\ndrop {box} m: fall {drop.drop_height_m:.3f} m, contact {1000 * jump.contact_s:.0f} ms (true {1000 * contact:.0f}), "
              f"height {jump.height_flight_m:.3f} / {jump.height_velocity_m:.3f} m (true {height}), RSI {jump.rsi:.2f}")


def test_countermovement_jumps_are_not_drops_and_bad_drop_settings_are_refused():
    sim = SuitSimulator(load_preset("full_body", 1.75), "cmj", rate_hz=RATE, seed=5)
    p = sim.read(1200)["pelvis"]
    res = detect_jumps(p.t, p.acc, p.q_sensor)
    assert res.jumps and res.drops == [] and not any(j.after_drop for j in res.jumps)
    with pytest.raises(ValueError, match="box_height_m"):
        SuitSimulator(load_preset("full_body", 1.75), "drop-jump", box_height_m=2.0)
    with pytest.raises(ValueError, match="contact_time_s"):
        SuitSimulator(load_preset("full_body", 1.75), "drop-jump", contact_time_s=0.0)


def test_the_drop_jump_simulation_is_deterministic():
    a = SuitSimulator(load_preset("full_body", 1.75), "drop-jump", seed=9).read(900)
    b = SuitSimulator(load_preset("full_body", 1.75), "drop-jump", seed=9).read(900)
    assert all(np.array_equal(a[s].acc, b[s].acc) and np.array_equal(a[s].gyr, b[s].gyr) for s in a)
