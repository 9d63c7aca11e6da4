"""estimators.magcal: the ellipsoid fit recovers a known distortion, its refusals name their
reason, the hard-iron tracker follows a slow drift, and a fitted calibration gives the two-stage
EKF back the heading of an undistorted magnetometer (simulated, and on BROAD trials).

Sensors are simulated here with numpy: a field ``b`` (sensor frame) read as ``S·b + o + noise``
with offsets up to 50 µT, scales 0.8-1.25, cross-axis terms up to 10 % and 0.3 µT noise.
The fitted ``matrix`` is compared with the symmetric correction ``(S Sᵀ)^(−1/2)`` scaled to
det 1, the normalisation ``estimators.magcal`` documents.  The figures of docs/accuracy.md,
"Magnetometer calibration", are printed by running this file:
``.venv/bin/python tests/estimators/test_magcal.py``.
"""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import estimators
from estimators import magcal
from estimators import quaternion as quat

from estimators.evaluation import broad
from estimators.frames import EARTH_FIELD_UT, GRAVITY

FIELD = np.array(EARTH_FIELD_UT, dtype=float)
NOISE_UT = 0.3


# --- simulation ---------------------------------------------------------------------------------


def distortion(rng, symmetric: bool = False):
    """A random soft-iron matrix (scale 0.8-1.25, cross-axis up to 10 %) and hard-iron offset (≤ 50 µT)."""
    cross = rng.uniform(-0.1, 0.1, (3, 3))
    if symmetric:
        cross = 0.5 * (cross + cross.T)
    S = np.diag(rng.uniform(0.8, 1.25, 3)) + cross * (1.0 - np.eye(3))
    return S, rng.uniform(-50.0, 50.0, 3)


def expected_matrix(S):
    """``(S Sᵀ)^(−1/2)`` scaled to det 1: the symmetric correction of ``S``."""
    w, V = np.linalg.eigh(S @ S.T)
    W = (V / np.sqrt(w)) @ V.T
    return W / np.cbrt(np.linalg.det(W))


def uniform_directions(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def hand_turned(rng, n, rate_hz, rms_rad_s=1.2, corr_s=0.5):
    """Orientations (N,4) and body rates (N,3) of a smooth, random hand-turned path: the angular
    rate is white noise low-passed twice (correlation ``corr_s``), scaled to ``rms_rad_s``."""
    a = np.exp(-1.0 / (rate_hz * corr_s))
    e = rng.normal(size=(n, 3)) * np.sqrt(1.0 - a * a)
    v = np.zeros(3)
    w = np.zeros((n, 3))
    for i in range(1, n):
        v = a * v + e[i]
        w[i] = a * w[i - 1] + (1.0 - a) * v
    w *= rms_rad_s / np.sqrt(np.mean(np.sum(w * w, axis=1)))
    q = np.empty((n, 4))
    q[0] = quat.normalize(rng.normal(size=4))
    dq = quat.exp_map(w / rate_hz)
    for i in range(1, n):
        q[i] = quat.multiply(q[i - 1], dq[i - 1])
    return q, w


def field_in_sensor(q):
    return quat.rotate(quat.conjugate(q), np.broadcast_to(FIELD, (len(q), 3)))


def read(rng, b, S, o, noise=NOISE_UT):
    return b @ S.T + o + rng.normal(0.0, noise, b.shape)


def check_recovered(cal, S, o):
    assert np.max(np.abs(cal.offset - o)) < 1.0, (cal.offset, o)
    assert np.linalg.norm(cal.matrix - expected_matrix(S), 2) < 0.01, (cal.matrix, expected_matrix(S))


# --- the fit ------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(6))
def test_fit_recovers_offset_and_matrix_from_random_orientations(seed):
    rng = np.random.default_rng(seed)
    S, o = distortion(rng)
    b = uniform_directions(rng, 1500) * np.linalg.norm(FIELD)
    cal = magcal.fit(read(rng, b, S, o))
    check_recovered(cal, S, o)
    # |corrected| is the fitted norm, which is the true one scaled by det(S)^(1/3)
    assert cal.field_norm_ut == pytest.approx(np.linalg.norm(FIELD) * np.cbrt(np.linalg.det(S)), rel=0.005)
    assert cal.coverage == 1.0 and cal.samples == 1500 and cal.nonfinite == 0
    assert cal.residual_ut == pytest.approx(NOISE_UT, rel=0.2)
    assert cal.residual_rel == pytest.approx(cal.residual_ut / cal.field_norm_ut)


@pytest.mark.parametrize("seed", range(4))
def test_fit_recovers_offset_and_matrix_from_a_hand_turned_path(seed):
    rng = np.random.default_rng(100 + seed)
    S, o = distortion(rng)
    q, _ = hand_turned(rng, 2000, 50.0)  # 40 s at 50 Hz
    cal = magcal.fit(read(rng, field_in_sensor(q), S, o))
    check_recovered(cal, S, o)
    assert cal.coverage >= 0.7  # a hand-turned path leaves some bins sparse


def test_corrected_field_is_the_true_field_up_to_scale_and_the_soft_irons_rotation():
    rng = np.random.default_rng(7)
    S, o = distortion(rng)
    b = uniform_directions(rng, 1500) * np.linalg.norm(FIELD)
    cal = magcal.fit(read(rng, b, S, o))
    R = cal.matrix @ S / np.cbrt(np.linalg.det(S))  # corrected = R·b·det(S)^(1/3) in the noise-free limit
    assert np.linalg.norm(R.T @ R - np.eye(3), 2) < 0.01
    assert np.allclose(cal.matrix, cal.matrix.T) and np.linalg.det(cal.matrix) == pytest.approx(1.0)


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    scales=st.tuples(*[st.floats(0.8, 1.25)] * 3),
    cross=st.tuples(*[st.floats(-0.1, 0.1)] * 6),
    offset=st.tuples(*[st.floats(-50.0, 50.0)] * 3),
)
def test_fit_recovers_any_distortion_in_the_specified_range(seed, scales, cross, offset):
    rng = np.random.default_rng(seed)
    S = np.diag(scales)
    S[~np.eye(3, dtype=bool)] = cross
    o = np.array(offset)
    b = uniform_directions(rng, 1200) * np.linalg.norm(FIELD)
    check_recovered(magcal.fit(read(rng, b, S, o)), S, o)


@pytest.mark.parametrize("options", [{"refine": True}, {"balance": False}, {"balance": False, "refine": True}])
def test_fit_variants_recover_the_distortion_too(options):
    rng = np.random.default_rng(8)
    S, o = distortion(rng)
    q, _ = hand_turned(rng, 2000, 50.0)
    check_recovered(magcal.fit(read(rng, field_in_sensor(q), S, o), **options), S, o)


def test_apply_takes_one_sample_or_many():
    rng = np.random.default_rng(3)
    S, o = distortion(rng)
    raw = read(rng, uniform_directions(rng, 800) * 45.0, S, o)
    cal = magcal.fit(raw)
    many = cal.apply(raw)
    assert many.shape == raw.shape
    assert np.allclose(cal.apply(raw[5]), many[5])
    assert np.allclose(many, (raw - cal.offset) @ cal.matrix.T)


def test_to_dict_is_json_safe_and_round_trips():
    rng = np.random.default_rng(4)
    S, o = distortion(rng)
    raw = read(rng, uniform_directions(rng, 800) * 45.0, S, o)
    cal = magcal.fit(raw, node_id="node-3", clock_id="clk-a")
    back = magcal.MagCalibration.from_dict(json.loads(json.dumps(cal.to_dict())))
    assert np.allclose(back.apply(raw), cal.apply(raw), atol=1e-12)
    assert (back.node_id, back.clock_id, back.samples) == ("node-3", "clk-a", 800)
    assert back.coverage == cal.coverage and back.residual_ut == cal.residual_ut
    with pytest.raises(ValueError, match="not a magnetometer calibration"):
        magcal.MagCalibration.from_dict({"offset_ut": [0, 0], "matrix": np.eye(3).tolist(), "field_norm_ut": 45})


def test_a_few_nonfinite_samples_are_removed_and_counted():
    rng = np.random.default_rng(5)
    S, o = distortion(rng)
    raw = read(rng, uniform_directions(rng, 1000) * 45.0, S, o)
    raw[::25, 1] = np.nan  # 4 %
    raw[3, 0] = np.inf
    cal = magcal.fit(raw)
    assert cal.nonfinite == 41 and cal.samples == 959
    check_recovered(cal, S, o)


# --- refusals -----------------------------------------------------------------------------------


def good_raw(seed=11, n=1000):
    rng = np.random.default_rng(seed)
    S, o = distortion(rng)
    return rng, S, o, read(rng, uniform_directions(rng, n) * np.linalg.norm(FIELD), S, o)


def test_refuses_too_few_samples():
    *_, raw = good_raw(n=60)
    with pytest.raises(magcal.MagCalibrationError, match="too few samples"):
        magcal.fit(raw)


def test_refuses_rotation_about_one_axis():
    rng = np.random.default_rng(12)
    S, o = distortion(rng)
    angle = np.linspace(0.0, 4.0 * np.pi, 1000)
    q = quat.from_axis_angle(np.broadcast_to([0.0, 0.0, 1.0], (1000, 3)), angle)
    with pytest.raises(magcal.MagCalibrationError, match="too few directions.*one axis"):
        magcal.fit(read(rng, field_in_sensor(q), S, o))


def test_refuses_a_sensor_that_was_not_turned():
    rng = np.random.default_rng(13)
    S, o = distortion(rng)
    b = np.broadcast_to(FIELD, (500, 3)) + rng.normal(0.0, 2.0, (500, 3))
    with pytest.raises(magcal.MagCalibrationError, match="too few directions.*not turned"):
        magcal.fit(read(rng, b, S, o))


def test_refuses_directions_from_one_cap_only():
    rng = np.random.default_rng(14)
    S, o = distortion(rng)
    d = uniform_directions(rng, 4000)
    d = d[d[:, 2] > 0.5][:1000]  # within 60° of +z
    with pytest.raises(magcal.MagCalibrationError, match="too few directions.*direction bins"):
        magcal.fit(read(rng, d * np.linalg.norm(FIELD), S, o))


def test_refuses_a_saturated_axis():
    _, _, o, raw = good_raw()
    raw[:, 0] = np.clip(raw[:, 0], o[0] - 30.0, o[0] + 30.0)
    with pytest.raises(magcal.MagCalibrationError, match="saturated axis: magnetometer x"):
        magcal.fit(raw)


@pytest.mark.parametrize("value", [0.0, 17.25])
def test_refuses_a_dead_axis(value):
    *_, raw = good_raw()
    raw[:, 1] = value
    with pytest.raises(magcal.MagCalibrationError, match="dead axis: magnetometer y"):
        magcal.fit(raw)


def test_refuses_an_axis_stuck_for_most_samples():
    *_, raw = good_raw()
    raw[:700, 2] = -3.5
    with pytest.raises(magcal.MagCalibrationError, match="dead axis: magnetometer z"):
        magcal.fit(raw)


def test_refuses_a_field_far_from_the_earths():
    rng, S, o, _ = good_raw()
    b = uniform_directions(rng, 1000) * np.linalg.norm(FIELD) * 5.0
    with pytest.raises(magcal.MagCalibrationError, match="field far from the earth's: fitted field norm 2[0-9][0-9]"):
        magcal.fit(read(rng, b, S, o))


def test_refuses_many_nan_samples():
    *_, raw = good_raw()
    raw[::4] = np.nan
    with pytest.raises(magcal.MagCalibrationError, match="non-finite samples: 250 of 1000"):
        magcal.fit(raw)


def test_refuses_a_field_that_changes_during_the_movement():
    rng, S, o, _ = good_raw()
    b = uniform_directions(rng, 1000) * np.linalg.norm(FIELD) * rng.uniform(0.85, 1.15, (1000, 1))
    with pytest.raises(magcal.MagCalibrationError, match="residual too large"):
        magcal.fit(read(rng, b, S, o))


def test_refuses_samples_that_are_not_on_an_ellipsoid():
    rng = np.random.default_rng(15)
    u = rng.uniform(-1.2, 1.2, 1500)
    phi = rng.uniform(0.0, 2.0 * np.pi, 1500)
    r = np.sqrt(1.0 + u * u)  # one-sheet hyperboloid x² + y² − z² = 1
    pts = 40.0 * np.stack([r * np.cos(phi), r * np.sin(phi), u], axis=1)
    with pytest.raises(magcal.MagCalibrationError, match="not an ellipsoid|residual too large"):
        magcal.fit(pts + rng.normal(0.0, NOISE_UT, pts.shape))


def test_the_definiteness_check_rejects_a_hyperboloid_quadric():
    # x² + y² − z² − 1 = 0: the quadric the "not an ellipsoid" refusal guards against
    assert magcal._ellipsoid(np.array([1.0, 1.0, -1.0, 0, 0, 0, 0, 0, 0, -1.0])) is None
    assert magcal._ellipsoid(np.array([1.0, 1.0, 1.0, 0, 0, 0, 0, 0, 0, -1.0])) is not None


def test_refusal_is_a_value_error():
    assert issubclass(magcal.MagCalibrationError, ValueError)


# --- online hard-iron tracking ------------------------------------------------------------------


def tracking_setup(seed, seconds, rate_hz=50.0):
    rng = np.random.default_rng(seed)
    S, o = distortion(rng)
    q, _ = hand_turned(rng, 2000, rate_hz)
    cal = magcal.fit(read(rng, field_in_sensor(q), S, o))
    qt, _ = hand_turned(rng, int(seconds * rate_hz), rate_hz, rms_rad_s=0.8)
    return rng, S, o, cal, field_in_sensor(qt)


def test_tracker_follows_a_slow_offset_drift():
    rate = 50.0
    rng, S, o, cal, b = tracking_setup(21, 400.0, rate)
    n = len(b)
    t = np.arange(n) / rate
    drift = np.array([4.0, -3.0, 2.5]) * np.clip(t / 250.0, 0.0, 1.0)[:, None]  # 5.6 µT over 250 s, then held
    raw = b @ S.T + o + drift + rng.normal(0.0, NOISE_UT, b.shape)
    tracker = magcal.HardIronTracker(cal, rate, time_constant_s=30.0)
    out = tracker.update(raw)
    assert out.shape == raw.shape
    assert np.linalg.norm(tracker.offset - (cal.offset + drift[-1])) < 0.25
    # the corrected norm is back at the fitted norm, which a fixed calibration misses by the drift
    tail = slice(n - int(50 * rate), n)
    fixed = np.linalg.norm(cal.apply(raw[tail]), axis=1) - cal.field_norm_ut
    tracked = np.linalg.norm(out[tail], axis=1) - cal.field_norm_ut
    assert np.sqrt(np.mean(tracked**2)) < 0.5 * np.sqrt(np.mean(fixed**2))
    assert tracker.current().offset.tolist() == tracker.offset.tolist()


def test_tracker_stays_put_on_clean_data():
    rate = 50.0
    rng, S, o, cal, b = tracking_setup(22, 300.0, rate)
    tracker = magcal.HardIronTracker(cal, rate, time_constant_s=30.0)
    tracker.update(read(rng, b, S, o))
    assert np.linalg.norm(tracker.offset - cal.offset) < 0.1
    assert tracker.updates > 0.9 * len(b)


def test_tracker_ignores_implausible_and_nonfinite_samples():
    rng, S, o, cal, b = tracking_setup(23, 20.0)
    tracker = magcal.HardIronTracker(cal, 50.0, time_constant_s=5.0)
    magnet = read(rng, b * 2.0, S, o)  # a magnet nearby: the norm doubles
    tracker.update(magnet)
    assert np.isnan(tracker.update([np.nan, 0.0, 0.0])).all()
    assert tracker.updates == 0 and tracker.offset.tolist() == cal.offset.tolist()


def test_tracker_step_is_bounded():
    rng, S, o, cal, b = tracking_setup(24, 10.0)
    tracker = magcal.HardIronTracker(cal, 50.0, time_constant_s=0.1, max_drift_ut_s=1.0)
    tracker.update(read(rng, b, S, o + np.array([5.0, 0.0, 0.0])))  # 10 s at ≤ 1 µT/s
    assert np.linalg.norm(tracker.offset - cal.offset) <= 10.0 + 1e-9


def test_track_step_is_the_trackers_rule_for_many_trackers_at_once():
    rng, S, o, cal, b = tracking_setup(25, 40.0)
    raw = read(rng, b, S, o + np.array([2.0, -1.0, 0.5]))
    raw[100] = np.nan
    raw[200] *= 2.0  # implausible: no update
    trackers = [magcal.HardIronTracker(cal, 50.0, time_constant_s=5.0),
                magcal.HardIronTracker(cal, 50.0, time_constant_s=60.0, max_drift_ut_s=1.0 / 12.0)]
    expected = [tr.update(raw) for tr in trackers]
    offset = np.tile(cal.offset, (2, 1))
    matrix = np.tile(cal.matrix, (2, 1, 1))
    norm = np.full(2, cal.field_norm_ut)
    moves = np.zeros(2, dtype=int)
    out = np.empty((len(raw), 2, 3))
    for j, m in enumerate(raw):
        # dt enters the gain 3·dt/τ and the bound max_drift·dt: the first tracker's τ = 5 s and
        # 1 µT/s at 50 Hz are dt = 0.24 s with τ = 60 s and 1/12 µT/s
        out[j], moved = magcal.track_step(offset, matrix, norm, np.tile(m, (2, 1)), np.array([0.24, 0.02]),
                                          time_constant_s=60.0, max_drift_ut_s=1.0 / 12.0)
        moves += moved
    np.testing.assert_allclose(offset[1], trackers[1].offset, atol=1e-12)
    np.testing.assert_allclose(out[:, 1], expected[1], atol=1e-9, equal_nan=True)
    assert moves[1] == trackers[1].updates == len(raw) - 2
    np.testing.assert_allclose(offset[0], trackers[0].offset, atol=1e-9)


# --- heading of the two-stage EKF ---------------------------------------------------------------


def heading_rmse_deg(q, q_ref, skip=0):
    """RMSE of the heading part of ``q ⊗ q_ref⁻¹`` (the BROAD definition), degrees."""
    e = quat.multiply(q, quat.conjugate(q_ref))[skip:]
    h = np.degrees(2.0 * np.arctan2(np.abs(e[:, 3]), np.abs(e[:, 0])))
    return float(np.sqrt(np.mean(h * h)))


def simulated_heading_figures(seed):
    """Heading RMSE (°) of the distorted and the corrected run against the clean run of one
    simulated recording (60 s, 100 Hz, hand-turned), the calibration fitted on a separate movement."""
    rng = np.random.default_rng(200 + seed)
    rate = 100.0
    S, o = distortion(rng, symmetric=True)  # a symmetric correction cannot undo an axis rotation
    q, w = hand_turned(rng, 6000, rate, rms_rad_s=1.0)
    b = field_in_sensor(q)
    gyr = w + rng.normal(0.0, 0.003, w.shape)
    acc = quat.rotate(quat.conjugate(q), np.broadcast_to([0.0, 0.0, GRAVITY], (len(q), 3))) + rng.normal(0.0, 0.03, w.shape)
    mag = b + rng.normal(0.0, NOISE_UT, b.shape)
    distorted = read(rng, b, S, o)
    qc, _ = hand_turned(rng, 2000, 50.0)  # the separate calibration movement
    cal = magcal.fit(read(rng, field_in_sensor(qc), S, o))
    runs = {name: estimators.estimate(gyr, acc, m, rate, method="two-stage-ekf")
            for name, m in (("clean", mag), ("distorted", distorted), ("corrected", cal.apply(distorted)))}
    return {k: heading_rmse_deg(runs[k], runs["clean"]) for k in ("distorted", "corrected")}


@pytest.mark.parametrize("seed", [0, 1])
def test_calibrated_magnetometer_gives_the_ekf_the_undistorted_heading(seed):
    fig = simulated_heading_figures(seed)
    assert fig["distorted"] > 3.0, fig
    assert fig["corrected"] < 0.3, fig


BROAD_DIR = broad.default_broad_dir()
BROAD_TRIALS = ["02_undisturbed_slow_rotation_B", "07_undisturbed_fast_rotation_B", "24_disturbed_tapping_A"]
"""trials turned through many directions in the room's undisturbed field (coverage 0.96, 0.58,
1.00); docs/accuracy.md gives the figures of every trial, the refused ones and trial 30, whose
stationary magnet the fit takes for soft iron."""


def broad_heading_figures(path, **options):
    """BROAD heading RMSE (°) of a trial with its magnetometer as recorded, distorted, and the
    distorted one corrected by a calibration fitted on the distorted samples themselves."""
    trial = broad.load_trial(path)
    rng = np.random.default_rng(7)
    cross = rng.uniform(-0.1, 0.1, (3, 3))
    S = np.diag([1.2, 0.85, 1.1]) + 0.5 * (cross + cross.T) * (1.0 - np.eye(3))
    distorted = trial.mag @ S.T + np.array([30.0, -20.0, 40.0])
    cal = magcal.fit(distorted, **options)
    qs = estimators.estimate_many([(trial.gyr, trial.acc, m) for m in (trial.mag, distorted, cal.apply(distorted))],
                                  trial.rate_hz, method="two-stage-ekf")
    clean, bent, fixed = (broad.rmse(q, trial)["heading"] for q in qs)
    return {"clean": clean, "distorted": bent, "corrected": fixed, "coverage": cal.coverage,
            "residual_ut": cal.residual_ut}


@pytest.mark.parametrize("name", BROAD_TRIALS)
def test_calibration_of_a_distorted_broad_trial_restores_its_heading(name):
    path = None if BROAD_DIR is None else BROAD_DIR / f"{name}.hdf5"
    if path is None or not path.is_file():
        pytest.skip(f"BROAD trial {name} not found: put it in ../shared/data/broad or set BODYCAP_BROAD")
    fig = broad_heading_figures(path)
    assert fig["distorted"] > 20.0, fig
    # one-sided: the fit also removes some of the recorded magnetometer's own residual distortion,
    # so the corrected run may beat the recorded one (trials 02 and 07 do, docs/accuracy.md)
    assert fig["corrected"] - fig["clean"] < 0.3, fig


def _print_figures() -> None:
    """The figures of docs/accuracy.md, "Magnetometer calibration"."""
    for kind in ("random orientations", "hand-turned path"):
        eo, em, cov = [], [], []
        for seed in range(20):
            rng = np.random.default_rng(1000 + seed)
            S, o = distortion(rng)
            if kind == "random orientations":
                b = uniform_directions(rng, 1500) * np.linalg.norm(FIELD)
            else:
                b = field_in_sensor(hand_turned(rng, 2000, 50.0)[0])
            c = magcal.fit(read(rng, b, S, o))
            eo.append(np.max(np.abs(c.offset - o)))
            em.append(np.linalg.norm(c.matrix - expected_matrix(S), 2))
            cov.append(c.coverage)
        print(f"{kind}, 20 seeds: offset error median {np.median(eo):.3f} max {max(eo):.3f} µT; matrix error "
              f"median {100 * np.median(em):.2f} % max {100 * max(em):.2f} %; coverage min {min(cov):.2f}")
    for refine in (False, True):
        em = []
        for seed in range(20):
            rng = np.random.default_rng(1000 + seed)
            S, o = distortion(rng)
            b = field_in_sensor(hand_turned(rng, 2000, 50.0)[0])
            em.append(np.linalg.norm(magcal.fit(read(rng, b, S, o, noise=1.0), refine=refine).matrix - expected_matrix(S), 2))
        print(f"hand-turned path, 1 µT noise, refine={refine}: matrix error max {100 * max(em):.2f} %")
    for seed, seconds, drift in ((21, 400.0, [4.0, -3.0, 2.5]), (22, 300.0, [0.0, 0.0, 0.0])):
        rng, S, o, cal, b = tracking_setup(seed, seconds, 50.0)
        ramp = np.asarray(drift) * np.clip(np.arange(len(b)) / 50.0 / 250.0, 0.0, 1.0)[:, None]
        tracker = magcal.HardIronTracker(cal, 50.0, time_constant_s=30.0)
        tracker.update(b @ S.T + o + ramp + rng.normal(0.0, NOISE_UT, b.shape))
        print(f"tracker, drift {np.linalg.norm(drift):.1f} µT over 250 s, {seconds:.0f} s: final offset error "
              f"{np.linalg.norm(tracker.offset - (cal.offset + ramp[-1])):.3f} µT")
    for seed in range(5):
        fig = simulated_heading_figures(seed)
        print(f"simulated EKF seed {seed}: heading RMSE vs clean run: distorted {fig['distorted']:.2f}°, "
              f"corrected {fig['corrected']:.3f}°")
    if BROAD_DIR is not None:
        for path in sorted(BROAD_DIR.glob("*.hdf5")):
            try:
                fig = broad_heading_figures(path)
            except magcal.MagCalibrationError as exc:
                print(f"{path.stem}: refused: {exc}")
                continue
            if path.stem.startswith("07_"):
                print(f"{path.stem}, refine=True: corrected {broad_heading_figures(path, refine=True)['corrected']:.3f}°")
            print(f"{path.stem}: heading RMSE clean {fig['clean']:.3f}°, distorted {fig['distorted']:.1f}°, corrected "
                  f"{fig['corrected']:.3f}° (Δ {fig['corrected'] - fig['clean']:+.3f}°; coverage {fig['coverage']:.2f}, "
                  f"residual {fig['residual_ut']:.2f} µT)")


if __name__ == "__main__":
    _print_figures()
