"""Accuracy regression on shared BROAD trials (the full table is `bodycap bench accuracy`).

Reads ../shared/data/broad (or $BODYCAP_BROAD); skips with a message only where it is absent.
Bounds: the figures measured when the defaults were tuned (docs/accuracy.md) plus a 10 % margin,
and never worse than VQF 9D run here on the same trial.  The offline method (fixed-interval
smoother) must beat or equal the causal filter in total error on the trials of ``OFFLINE`` and in
inclination on every trial here; on trial 33 its heading is not compared: the undisturbed field
there points 1-2° away from the optical reference's north at both ends of a 55 s disturbance
that the causal filter coasts through, so the causal filter's bias drift happens to cross the
reference while the smoother stays with the field (docs/accuracy.md, "Offline smoother").
"""

import numpy as np
import pytest

import estimators
from estimators.evaluation import broad

TRIALS = {
    # trial: tuned total RMSE of two-stage-ekf (docs/accuracy.md)
    "02_undisturbed_slow_rotation_B": 1.34,
    "33_disturbed_attached_magnet_2cm": 1.65,
}
OFFLINE = {
    # trial: (total, inclination) RMSE of two-stage-ekf-offline (docs/accuracy.md)
    "02_undisturbed_slow_rotation_B": (0.98, 0.29),
    "07_undisturbed_fast_rotation_B": (0.73, 0.43),
    "35_disturbed_attached_magnet_4cm": (1.30, 0.39),
}
INCLINATION_ONLY = {"33_disturbed_attached_magnet_2cm": (1.87, 0.36)}  # see the module docstring

DIR = broad.default_broad_dir()
pytestmark = pytest.mark.skipif(
    DIR is None or not (DIR / f"{next(iter(TRIALS))}.hdf5").is_file(),
    reason="BROAD trials not found: put them in ../shared/data/broad or set BODYCAP_BROAD",
)


@pytest.fixture(scope="module")
def trials():
    return {name: broad.load_trial(DIR / f"{name}.hdf5") for name in {**TRIALS, **OFFLINE, **INCLINATION_ONLY}}


@pytest.fixture(scope="module")
def ours(trials):
    names = list(trials)
    qs = estimators.estimate_many([(trials[n].gyr, trials[n].acc, trials[n].mag) for n in names], trials[names[0]].rate_hz)
    return dict(zip(names, qs))


@pytest.fixture(scope="module")
def offline(trials):
    names = list(trials)
    qs = estimators.estimate_many([(trials[n].gyr, trials[n].acc, trials[n].mag) for n in names],
                                  trials[names[0]].rate_hz, method="two-stage-ekf-offline")
    return dict(zip(names, qs))


@pytest.mark.parametrize("name", list(TRIALS))
def test_two_stage_ekf_total_rmse_stays_at_its_tuned_figure(name, trials, ours):
    err = broad.rmse(ours[name], trials[name])
    assert err["total"] <= TRIALS[name] * 1.10, err
    assert err["inclination"] <= 0.65, err


@pytest.mark.parametrize("name", list(TRIALS))
def test_two_stage_ekf_is_not_worse_than_vqf_on_the_same_trial(name, trials, ours):
    vqf = pytest.importorskip("vqf")
    t = trials[name]
    q = vqf.VQF(1.0 / t.rate_hz).updateBatch(np.ascontiguousarray(t.gyr), np.ascontiguousarray(t.acc), np.ascontiguousarray(t.mag))["quat9D"]
    assert broad.rmse(ours[name], t)["total"] <= broad.rmse(q, t)["total"] * 1.10


def test_metric_is_zero_for_the_reference_itself(trials):
    t = trials["02_undisturbed_slow_rotation_B"]
    q = np.where(np.isfinite(t.quat_ref), t.quat_ref, [1.0, 0, 0, 0])
    assert broad.rmse(q, t)["total"] < 1e-6


@pytest.mark.parametrize("name", list(OFFLINE) + list(INCLINATION_ONLY))
def test_offline_smoother_stays_at_its_measured_figures_and_beats_or_equals_the_causal_filter(name, trials, ours, offline):
    t = trials[name]
    err, causal = broad.rmse(offline[name], t), broad.rmse(ours[name], t)
    total, inclination = {**OFFLINE, **INCLINATION_ONLY}[name]
    assert err["total"] <= total * 1.10 and err["inclination"] <= inclination * 1.10, err
    assert err["inclination"] <= causal["inclination"], (err, causal)
    if name in OFFLINE:
        assert err["total"] <= causal["total"], (err, causal)
