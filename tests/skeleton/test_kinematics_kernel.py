"""The compiled kinematics kernel (skeleton/_kinematics.c) against the numpy reference path of
``KinematicsPlan`` — positions and joint angles of the same orientations, to 1e-12 — for stacked
suits, time series, joint subsets, broadcast roots, unwrapping and bad (NaN) quaternions.

Skipped only when the kernel is not available (not built, or built from another source).
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimators import quaternion as quat
from skeleton import load_preset
from skeleton.kinematics import KinematicsPlan, kernel_status
from skeleton.rotations import unit_or_nan

AVAILABLE, REASON = kernel_status()
pytestmark = pytest.mark.skipif(not AVAILABLE, reason=f"compiled kinematics kernel unavailable: {REASON}")


def _plans(model):
    c, ref = KinematicsPlan(model), KinematicsPlan(model)
    ref.backend = "numpy"
    return c, ref


def _orientations(rng, shape, n_seg, bad=False):
    q = unit_or_nan(rng.normal(size=shape + (n_seg, 4)))
    if bad:
        flat = q.reshape(-1, n_seg, 4)
        flat[0, 3] = np.nan
        flat[-1, 0] = np.nan
    return q


@pytest.mark.parametrize("shape", [(1,), (20,), (7, 3), ()])
@pytest.mark.parametrize("bad", [False, True])
def test_positions_and_angles_equal_the_numpy_path(shape, bad):
    model = load_preset("full_body", height_m=1.83)
    c, ref = _plans(model)
    rng = np.random.default_rng(len(shape) * 10 + bad)
    q = _orientations(rng, shape, len(model.order), bad and shape != ())
    np.testing.assert_allclose(c.positions(q), ref.positions(q), atol=1e-12, rtol=0)
    np.testing.assert_allclose(c.angles(q), ref.angles(q), atol=1e-12, rtol=0)
    assert np.isnan(c.positions(q)).any() == np.isnan(ref.positions(q)).any() == (bad and shape != ())


def test_roots_subsets_and_unwrapping_equal_the_numpy_path():
    model = load_preset("full_body")
    c, ref = _plans(model)
    rng = np.random.default_rng(3)
    # a turning series: unwrapping matters (angles pass ±180°)
    t = np.linspace(0.0, 4.0 * np.pi, 200)
    base = quat.from_axis_angle(np.broadcast_to([0.0, 0.0, 1.0], (200, 3)), t)
    q = np.repeat(base[:, None, :], len(model.order), axis=1)
    q[:, 5] = quat.multiply(q[:, 5], quat.from_axis_angle(np.broadcast_to([1.0, 0.0, 0.0], (200, 3)), 2 * t))
    roots = rng.normal(size=(200, 3))
    np.testing.assert_allclose(c.positions(q, roots), ref.positions(q, roots), atol=1e-12, rtol=0)
    np.testing.assert_allclose(c.positions(q, (1.0, 2.0, 3.0)), ref.positions(q, (1.0, 2.0, 3.0)), atol=1e-12, rtol=0)
    chosen = np.array([0, 3, 7, len(c.joints) - 1])
    for unwrap in (False, True):
        np.testing.assert_allclose(c.angles(q, chosen, unwrap=unwrap), ref.angles(q, chosen, unwrap=unwrap),
                                   atol=1e-9, rtol=0)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["full_body", "lower_body", "upper_body", "arm"]))
def test_any_orientations_of_any_preset_give_the_numpy_numbers(seed, preset):
    model = load_preset(preset)
    c, ref = _plans(model)
    q = _orientations(np.random.default_rng(seed), (3,), len(model.order))
    np.testing.assert_allclose(c.positions(q), ref.positions(q), atol=1e-12, rtol=0)
    np.testing.assert_allclose(c.angles(q), ref.angles(q), atol=1e-12, rtol=0)
