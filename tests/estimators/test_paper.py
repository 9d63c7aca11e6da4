"""The seed paper's AKF: Jacobians against finite differences, and the rotation-table experiment."""

import numpy as np
import pytest

import estimators
from estimators import paper
from estimators import quaternion as quat
from estimators.evaluation.simulation import rotation_table


def _numeric_jacobian(h, q, eps=1e-7):
    return np.stack([(h(q + eps * e) - h(q - eps * e)) / (2 * eps) for e in np.eye(4)], axis=1)


@pytest.mark.parametrize("seed", range(5))
def test_h1_jacobian_as_printed_in_eq_15_matches_finite_differences(seed):
    q = quat.normalize(np.random.default_rng(seed).normal(size=4))
    np.testing.assert_allclose(paper.H1(q), _numeric_jacobian(paper.h1, q), atol=1e-6)


@pytest.mark.parametrize("seed", range(5))
def test_h2_jacobian_derived_from_h2_matches_finite_differences(seed):
    q = quat.normalize(np.random.default_rng(seed).normal(size=4))
    np.testing.assert_allclose(paper.H2(q), _numeric_jacobian(paper.h2, q), atol=1e-6)


def test_printed_h2_of_eq_16_has_a_sign_typo_in_its_second_row():
    q = quat.normalize(np.array([0.9, 0.1, 0.3, -0.2]))
    q0, q1, q2, q3 = q
    printed = 2 * np.array([[q3, q2, q1, q0], [q0, -q1, -q2, -q3], [-q1, -q0, q3, q2]])
    numeric = _numeric_jacobian(paper.h2, q)
    diff = np.abs(printed - numeric) > 1e-6
    assert diff.sum() == 1 and diff[1, 2]  # only row 2, the q2 entry


def test_h1_is_gravity_in_the_sensor_frame():
    q = quat.from_euler(np.radians([20.0, -35.0, 80.0]))
    np.testing.assert_allclose(paper.h1(q), quat.rotate(quat.conjugate(q), [0.0, 0.0, 1.0]), atol=1e-12)
    np.testing.assert_allclose(paper.h2(q), quat.rotate(quat.conjugate(q), [0.0, 1.0, 0.0]), atol=1e-12)


def test_omega_matrix_of_eq_11_is_right_multiplication_by_the_rate():
    q = quat.normalize(np.array([0.7, 0.2, -0.5, 0.1]))
    w = np.array([0.3, -1.2, 2.0])
    np.testing.assert_allclose(paper.omega_matrix(w) @ q, quat.multiply(q, np.r_[0.0, w]), atol=1e-12)


def test_rotation_table_paper_keeps_roll_and_pitch_within_1_degree_while_dkf_does_not():
    rec = rotation_table()
    tilt = {}
    for method in ("paper", "dkf"):
        q = estimators.estimate(rec.gyr, rec.acc, rec.mag, rec.rate_hz, method=method)
        tilt[method] = np.degrees(np.abs(quat.to_euler(q)[:, :2])).max()
        yaw = np.degrees(np.unwrap(quat.to_euler(q)[:, 2]))
        assert yaw[-1] - yaw[0] > 360.0  # the yaw sweeps through full turns
    assert tilt["paper"] < 1.0
    assert tilt["dkf"] > 1.3  # clearly outside the 1° band


def test_static_compensation_takes_the_bias_from_the_first_rest_window():
    rec = rotation_table(gyr_bias=(0.01, -0.02, 0.015))
    f = paper.PaperAKF(rec.rate_hz)
    for g, a, m in zip(rec.gyr[:400], rec.acc[:400], rec.mag[:400]):
        f.update(g, a, m)
    assert f.bias_fixed
    np.testing.assert_allclose(f.bias, [0.01, -0.02, 0.015], atol=0.002)
