"""Quaternion maths: identities that must hold for any input (hypothesis)."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from estimators import quaternion as quat

finite = st.floats(-10, 10, allow_nan=False, allow_infinity=False)


def unit_quats(n=None):
    shape = (4,) if n is None else (n, 4)
    return arrays(float, shape, elements=finite).filter(lambda a: np.all(np.linalg.norm(a, axis=-1) > 1e-3)).map(quat.normalize)


vectors = arrays(float, (3,), elements=finite)


@given(unit_quats(), unit_quats(), unit_quats())
def test_product_is_associative(a, b, c):
    np.testing.assert_allclose(quat.multiply(quat.multiply(a, b), c), quat.multiply(a, quat.multiply(b, c)), atol=1e-12)


@given(unit_quats(), vectors)
def test_rotate_matches_matrix_and_sandwich_product(q, v):
    sandwich = quat.multiply(quat.multiply(q, np.r_[0.0, v]), quat.conjugate(q))[1:]
    np.testing.assert_allclose(quat.rotate(q, v), sandwich, atol=1e-9)
    np.testing.assert_allclose(quat.to_matrix(q) @ v, sandwich, atol=1e-9)


@given(unit_quats())
def test_matrix_round_trip_gives_the_same_rotation(q):
    back = quat.from_matrix(quat.to_matrix(q))
    assert quat.angle_between(back, q) < 1e-6


@given(unit_quats(5))
def test_vectorised_over_leading_axes(qs):
    m = quat.to_matrix(qs)
    assert m.shape == (5, 3, 3)
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", m, m), np.broadcast_to(np.eye(3), (5, 3, 3)), atol=1e-9)
    assert np.all(quat.angle_between(quat.from_matrix(m), qs) < 1e-6)


@given(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))
def test_euler_round_trip_per_eq_3(roll, pitch, yaw):
    e = quat.to_euler(quat.from_euler(np.array([roll, pitch, yaw])))
    np.testing.assert_allclose(e, [roll, pitch, yaw], atol=1e-7)


def test_euler_of_a_pure_yaw_is_yaw():
    q = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.radians(30.0))
    np.testing.assert_allclose(np.degrees(quat.to_euler(q)), [0.0, 0.0, 30.0], atol=1e-9)


@given(arrays(float, (3,), elements=st.floats(-3, 3)))
def test_exp_log_round_trip(v):
    if np.linalg.norm(v) >= np.pi:
        return
    np.testing.assert_allclose(quat.log_map(quat.exp_map(v)), v, atol=1e-8)


@given(unit_quats(), unit_quats(), st.floats(0, 1))
def test_slerp_moves_at_constant_rate_along_the_short_arc(a, b, t):
    total = quat.angle_between(a, b)
    s = quat.slerp(a, b, t)
    np.testing.assert_allclose(quat.angle_between(a, s), t * total, atol=1e-6)
    np.testing.assert_allclose(quat.angle_between(s, b), (1 - t) * total, atol=1e-6)
    assert abs(np.linalg.norm(s) - 1.0) < 1e-12


@given(vectors, vectors)
def test_from_two_vectors_maps_a_onto_b(a, b):
    if np.linalg.norm(a) < 1e-3 or np.linalg.norm(b) < 1e-3:
        return
    q = quat.from_two_vectors(a, b)
    np.testing.assert_allclose(quat.rotate(q, a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-7)


def test_from_two_vectors_handles_opposite_directions():
    q = quat.from_two_vectors(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0]))
    np.testing.assert_allclose(quat.rotate(q, [0.0, 0.0, 1.0]), [0.0, 0.0, -1.0], atol=1e-12)


def test_normalize_turns_zero_and_nan_into_identity():
    out = quat.normalize(np.array([[0.0, 0, 0, 0], [np.nan, 0, 0, 0], [2.0, 0, 0, 0]]))
    np.testing.assert_array_equal(out, [[1, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0]])
