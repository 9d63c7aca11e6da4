"""The causal (live) root translation, ``skeleton.translation.OnlineTranslation``, against the
offline form and the simulator's pelvis path, and inside the frame assembler."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from estimators import quaternion as quat
from skeleton import calibrate, forward_kinematics, load_preset
from skeleton.rotations import yaw_quaternion
from skeleton.simulate import SuitSimulator
from skeleton.translation import FEET, OnlineTranslation, root_translation
from tests.skeleton.helpers import fused

RATE = 100.0
N_POSE_S = 3.0
SPEED = 1.2
STEADY_S = N_POSE_S + 1.5  # the blend into walking (first second) slides the simulated feet


@pytest.fixture(scope="module")
def walk30():
    model = load_preset("full_body", 1.75)
    sim = SuitSimulator(model, "walk", rate_hz=RATE, seed=2, n_pose_s=N_POSE_S, speed_m_s=SPEED, cadence_spm=120.0)
    rec = sim.read(int((STEADY_S + 30.0 / SPEED + 0.1) * RATE))
    return model, sim, rec


def _chain(model, q, rec):
    """The online form's inputs: ankles relative to the root from the chain, the feet's gyroscope norms."""
    rel = forward_kinematics(model, q, root_position=(0.0, 0.0, 0.0))
    return rel, {f: np.linalg.norm(rec[f].gyr, axis=1) for f in FEET}


def _online(model, t, q, rec) -> tuple[np.ndarray, OnlineTranslation]:
    """The online form fed frame by frame: ankles from the chain, the feet's gyroscope norms."""
    rel, rates = _chain(model, q, rec)
    tr = OnlineTranslation(model, RATE)
    root = np.array([tr.step(t[k], rel["foot_l"][k], rel["foot_r"][k], rates["foot_l"][k], rates["foot_r"][k])
                     for k in range(len(t))])
    return root, tr


def _errors(root, truth, t):
    start = t >= STEADY_S
    est = root[-1, :2] - root[start][0, :2]
    true = truth[-1, :2] - truth[start][0, :2]
    distance = abs(np.linalg.norm(est) - np.linalg.norm(true)) / np.linalg.norm(true)
    return distance, float(np.linalg.norm(est - true)), float(np.ptp(root[start, 2] - truth[start, 2])), \
        float(np.linalg.norm(true))


def test_true_orientations_the_online_root_walks_30_m_as_the_offline_one(walk30):
    model, sim, rec = walk30
    t = rec["pelvis"].t
    q = {s: c.q_segment for s, c in rec.items()}
    root, _ = _online(model, t, q, rec)
    offline = root_translation(model, t, q, {f: rec[f].gyr for f in FEET}).root
    dist, final, vert, length = _errors(root, sim.pelvis_position(t), t)
    steady = t >= STEADY_S
    apart = np.linalg.norm(root[steady, :2] - offline[steady, :2], axis=1)
    print(f"\nonline, true orientations: distance error {100 * dist:.3f} %, final {final:.3f} m, vertical range "
          f"{100 * vert:.1f} cm; from the offline form at most {100 * apart.max():.2f} cm")
    assert length > 29.0
    assert dist <= 0.02 and final <= 0.5 and vert <= 0.05, (dist, final, vert)
    assert apart.max() <= 0.02  # measured 0.65 cm: the waits for a contact, extrapolated, then the same anchor


def test_with_the_filter_in_the_loop_the_online_root_meets_the_offline_limits(walk30):
    model, sim, rec = walk30
    q = fused(rec, RATE)
    t = rec["pelvis"].t
    window = (t >= N_POSE_S - 2.0) & (t < N_POSE_S - 0.1)
    cal = calibrate(model, "n-pose", {s: v[window] for s, v in q.items()}, {s: rec[s].gyr[window] for s in rec})
    q_cal = cal.apply_all(q)
    root, _ = _online(model, t, q_cal, rec)
    truth = quat.rotate(yaw_quaternion(-math.radians(cal.heading_deg)), sim.pelvis_position(t))
    dist, final, vert, _ = _errors(root, truth, t)
    offline = root_translation(model, t, q_cal, {f: rec[f].gyr for f in FEET}).root
    odist, ofinal, overt, _ = _errors(offline, truth, t)
    print(f"\nfiltered walk, online: distance error {100 * dist:.2f} %, final {final:.3f} m, vertical range "
          f"{100 * vert:.1f} cm (offline: {100 * odist:.2f} %, {ofinal:.3f} m, {100 * overt:.1f} cm)")
    # the limits (2 %, 0.5 m, 5 cm); measured 0.45 %, 0.14 m, 3.1 cm
    assert dist <= 0.02 and final <= 0.5 and vert <= 0.05, (dist, final, vert)
    assert np.linalg.norm(root[-1] - offline[-1]) <= 0.25  # measured 0.06 m


def test_state_stays_bounded_over_a_long_session(walk30):
    model, _sim, rec = walk30
    t = rec["pelvis"].t
    q = {s: c.q_segment for s, c in rec.items()}
    rel = forward_kinematics(model, q, root_position=(0.0, 0.0, 0.0))
    tr = OnlineTranslation(model, RATE)
    sizes = []
    for k in range(len(t)):
        tr.step(t[k], rel["foot_l"][k], rel["foot_r"][k], np.linalg.norm(rec["foot_l"].gyr[k]),
                np.linalg.norm(rec["foot_r"].gyr[k]))
        if k in (500, len(t) - 1):
            sizes.append((len(tr._past), *(len(w) for w in tr._norms)))
    assert sizes[0] == sizes[1]  # 500 frames or 3000: the same state
    assert sizes[1][0] <= math.ceil((0.15 + 0.02) * RATE) + 4


def test_a_body_without_feet_keeps_the_fixed_root_and_says_why():
    upper = load_preset("upper_body", 1.75)
    tr = OnlineTranslation(upper, RATE)
    assert not tr.available and tr.note == "fixed: the body model has no foot_l or foot_r"
    assert tr.step(0.0, (0, 0, 0), (0, 0, 0), 0.0, 0.0) == (0.0, 0.0, upper.root_height)


def test_a_frame_without_the_leg_chain_holds_the_previous_root(walk30):
    model, _sim, rec = walk30
    t = rec["pelvis"].t
    q = {s: c.q_segment for s, c in rec.items()}
    rel, rates = _chain(model, q, rec)
    tr = OnlineTranslation(model, RATE)
    k0 = int(8.0 * RATE)
    for k in range(k0):
        last = tr.step(t[k], rel["foot_l"][k], rel["foot_r"][k], rates["foot_l"][k], rates["foot_r"][k])
    held = tr.step(t[k0], (np.nan,) * 3, rel["foot_r"][k0], np.nan, 0.0)
    assert held == last and all(math.isfinite(v) for v in held)
    after = tr.step(t[k0 + 1], rel["foot_l"][k0 + 1], rel["foot_r"][k0 + 1], 0.0, 0.0)
    assert all(math.isfinite(v) for v in after)


def test_the_assembler_adds_each_suits_root_and_its_note_in_both_encodings():
    """Two suits in one batched call: one with a translation (its root from the ankles and the
    feet's rates), one fixed; the templated JSON equals pydantic's, positions = FK + root."""
    from server.live.frames import FrameAssembler, SuitInput

    model = load_preset("full_body", 1.75)
    names = [s.name for s in model.segments]
    rng = np.random.default_rng(5)
    q = quat.normalize(np.array([1.0, 0.0, 0.0, 0.0]) + 0.05 * rng.standard_normal((len(names), 4)))
    status = {n: "ok" for n in names}
    outputs = []
    for reference in (False, True):
        moving = OnlineTranslation(model, RATE)
        moving.pos = (2.0, -1.0, model.root_height)  # as if it had walked there
        suits = [SuitInput("a", 0, 10.0, names, q, status, None, translation=moving, foot_rate=(5.0, 5.0),
                           translation_note=moving.note),
                 SuitInput("b", 0, 10.0, names, q, status, None, translation_note="fixed: the body model has no foot_l")]
        outputs.append(FrameAssembler(model, pydantic_encoding=reference).build(suits))
    (fast_a, fast_b), (ref_a, ref_b) = outputs
    assert json.loads(fast_a.json) == json.loads(ref_a.json) and json.loads(fast_b.json) == json.loads(ref_b.json)
    doc_a, doc_b = json.loads(fast_a.json), json.loads(fast_b.json)
    assert doc_a["translation"] == "from foot contacts (stance foot pinned)"
    assert doc_b["translation"] == "fixed: the body model has no foot_l"
    fk = forward_kinematics(model, {n: q[i] for i, n in enumerate(names)})
    for n in names:  # no contact (feet moving fast), no flight yet: the root stays where it was
        assert np.allclose(doc_b["segments"][n]["position"], fk[n], atol=2e-5)
        assert np.allclose(np.array(doc_a["segments"][n]["position"]) - doc_b["segments"][n]["position"],
                           [2.0, -1.0, 0.0], atol=2e-5)


def test_without_contacts_for_over_a_second_the_root_stops_instead_of_drifting(walk30):
    """Both foot sensors stale mid-walk (their rates NaN): ballistic for up to 1 s, then held."""
    model, _sim, rec = walk30
    t = rec["pelvis"].t
    q = {s: c.q_segment for s, c in rec.items()}
    rel, rates = _chain(model, q, rec)
    tr = OnlineTranslation(model, RATE)
    k0 = int(10.0 * RATE)
    path = []
    for k in range(k0 + int(4.0 * RATE)):
        rate = (rates["foot_l"][k], rates["foot_r"][k]) if k < k0 else (np.nan,) * 2
        path.append(tr.step(t[k], rel["foot_l"][k], rel["foot_r"][k], *rate))
    path = np.array(path)
    late = path[k0 + int(1.2 * RATE):]
    assert np.ptp(late[:, 0]) < 1e-9 and np.ptp(late[:, 1]) < 1e-9  # held horizontally
    assert np.linalg.norm(path[k0 + int(1.2 * RATE), :2] - path[k0, :2]) < 1.5 * SPEED  # at most ~1 s of walking


def test_segment_history_gives_the_gyroscope_norm_between_outputs_and_held_at_the_ends():
    from server.live.frames import SegmentHistory

    rng = np.random.default_rng(0)
    h = SegmentHistory(64)  # 100 outputs appended: the oldest fall out
    h.append(np.sort(rng.uniform(0.0, 1.0, 100)), np.tile([1.0, 0.0, 0.0, 0.0], (100, 1)), rng.standard_normal((100, 3)))
    grid = np.linspace(-0.2, 1.2, 57)
    expected = np.linalg.norm(np.stack([np.interp(grid, h.times, h.gyros[:, c]) for c in range(3)], axis=1), axis=1)
    assert np.allclose(h.rates_at(grid), expected, atol=1e-12)
    assert np.allclose([h.rate_at(x) for x in grid], expected, atol=1e-12)
    assert math.isnan(SegmentHistory(4).rate_at(0.0)) and np.isnan(SegmentHistory(4).rates_at(grid)).all()
