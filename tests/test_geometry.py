"""Property tests of vbm.geometry: SO(3)/SE(3)/Sim(3) exp/log, quaternions, inverses, Umeyama vs evo."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from vbm.errors import DataError
from vbm.geometry.lie import (compose, hat, make_pose, pose_inverse, rotation_angle, se3_exp, se3_log,
                              sim3_exp, sim3_log, sim3_split, so3_exp, so3_log, transform_points, vee)
from vbm.geometry.quaternion import matrix_to_quat, quat_multiply, quat_to_matrix
from vbm.geometry.umeyama import umeyama_alignment

PROPS = settings(max_examples=150, deadline=None)

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


@st.composite
def unit_vectors(draw):
    v = np.array(draw(st.lists(finite, min_size=3, max_size=3)))
    assume(np.linalg.norm(v) > 1e-3)
    return v / np.linalg.norm(v)


# angles of every regime: tiny (Taylor branches), ordinary, and just below π (the log's hard case)
angles = st.one_of(
    st.floats(0.0, 1e-5),
    st.floats(1e-5, np.pi - 1e-3),
    st.floats(np.pi - 1e-3, np.pi - 1e-12),
)


@st.composite
def rotation_vectors(draw):
    return draw(unit_vectors()) * draw(angles)


vec3 = arrays(np.float64, 3, elements=st.floats(-10, 10, allow_nan=False))


def is_rotation(R, tol=1e-12):
    return np.allclose(R @ R.T, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1) < tol


# ---------------------------------------------------------------- SO(3)

@PROPS
@given(rotation_vectors())
def test_so3_log_of_exp_is_identity(w):
    R = so3_exp(w)
    assert is_rotation(R)
    np.testing.assert_allclose(so3_log(R), w, atol=1e-9)
    np.testing.assert_allclose(rotation_angle(R), np.linalg.norm(w), atol=1e-7)


@PROPS
@given(unit_vectors(), st.floats(np.pi - 1e-6, np.pi))
def test_so3_exp_of_log_near_pi(axis, th):
    # at π the log is ±axis·π: only exp∘log is unique
    R = so3_exp(axis * th)
    w = so3_log(R)
    assert np.linalg.norm(w) == pytest.approx(th, abs=1e-9)
    np.testing.assert_allclose(so3_exp(w), R, atol=1e-12)


def test_so3_exact_pi_and_zero():
    for axis in np.eye(3):
        R = so3_exp(axis * np.pi)
        np.testing.assert_allclose(np.abs(so3_log(R)), axis * np.pi, atol=1e-12)
    np.testing.assert_array_equal(so3_log(np.eye(3)), np.zeros(3))


@PROPS
@given(vec3, vec3)
def test_hat_vee(w, v):
    np.testing.assert_allclose(hat(w) @ v, np.cross(w, v), atol=1e-12)
    np.testing.assert_allclose(vee(hat(w)), w, atol=0)


def test_so3_batched_matches_single():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(4, 5, 3))
    w[0, 0] = 0.0
    w[1, 1] *= np.pi / np.linalg.norm(w[1, 1]) * (1 - 1e-9)
    R = so3_exp(w)
    assert R.shape == (4, 5, 3, 3)
    for i, j in np.ndindex(4, 5):
        np.testing.assert_allclose(R[i, j], so3_exp(w[i, j]), atol=1e-15)
    np.testing.assert_allclose(so3_exp(so3_log(R)), R, atol=1e-12)


# ---------------------------------------------------------------- SE(3), Sim(3)

@PROPS
@given(vec3, rotation_vectors())
def test_se3_log_of_exp(rho, w):
    xi = np.concatenate([rho, w])
    T = se3_exp(xi)
    assert is_rotation(T[:3, :3]) and np.array_equal(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(se3_exp(se3_log(T)), T, atol=1e-9)
    if np.linalg.norm(w) < np.pi - 1e-6:  # away from the π ambiguity the tangent vector is unique
        np.testing.assert_allclose(se3_log(T), xi, atol=1e-7)


def test_se3_exp_pure_translation_and_pure_rotation():
    T = se3_exp(np.array([1.0, 2.0, 3.0, 0, 0, 0]))
    np.testing.assert_array_equal(T[:3, 3], [1, 2, 3])
    np.testing.assert_array_equal(T[:3, :3], np.eye(3))
    w = np.array([0, 0, np.pi / 2])
    np.testing.assert_allclose(se3_exp(np.r_[0, 0, 0, w])[:3, :3], so3_exp(w), atol=0)


@PROPS
@given(vec3, rotation_vectors(), st.floats(-3.0, 3.0))
def test_sim3_log_of_exp(rho, w, sigma):
    xi = np.concatenate([rho, w, [sigma]])
    S = sim3_exp(xi)
    R, s, t = sim3_split(S)
    assert is_rotation(R, 1e-9) and s == pytest.approx(np.exp(sigma), rel=1e-12)
    np.testing.assert_allclose(sim3_exp(sim3_log(S)), S, atol=1e-9 * max(1.0, np.abs(S).max()))
    if np.linalg.norm(w) < np.pi - 1e-6:
        np.testing.assert_allclose(sim3_log(S), xi, atol=1e-7)


def test_sim3_zero_scale_is_se3():
    rng = np.random.default_rng(1)
    for _ in range(20):
        xi = rng.normal(size=6)
        np.testing.assert_allclose(sim3_exp(np.r_[xi, 0.0]), se3_exp(xi), atol=1e-13)


def test_sim3_exp_closed_form_pure_scale_translation():
    # w = 0: V = (e^σ - 1)/σ I, the closed form that the quadrature must reproduce
    sigma = 0.7
    S = sim3_exp(np.array([1.0, -2.0, 0.5, 0, 0, 0, sigma]))
    np.testing.assert_allclose(S[:3, 3], np.array([1.0, -2.0, 0.5]) * (np.exp(sigma) - 1) / sigma, atol=1e-14)


@PROPS
@given(vec3, rotation_vectors(), st.floats(-3.0, 3.0))
def test_pose_inverse_and_compose(t, w, sigma):
    for T in (make_pose(so3_exp(w), t), make_pose(so3_exp(w), t, np.exp(sigma))):
        Ti = pose_inverse(T)
        np.testing.assert_allclose(compose(T, Ti), np.eye(4), atol=1e-9)
        np.testing.assert_allclose(compose(Ti, T), np.eye(4), atol=1e-9)
        np.testing.assert_allclose(Ti, np.linalg.inv(T), atol=1e-9 * max(1, np.abs(Ti).max()))
        P = np.array([[0.1, 0.2, 0.3], [-1.0, 4.0, 2.0]])
        np.testing.assert_allclose(transform_points(Ti, transform_points(T, P)), P, atol=1e-9)
        np.testing.assert_allclose(transform_points(T, P), (T[:3, :3] @ P.T).T + T[:3, 3], atol=1e-12)


# ---------------------------------------------------------------- quaternions

quats = arrays(np.float64, 4, elements=st.floats(-1, 1, allow_nan=False)).filter(lambda q: np.linalg.norm(q) > 1e-3)


@PROPS
@given(quats)
def test_quaternion_matrix_roundtrip_and_sign(q):
    qn = q / np.linalg.norm(q)
    R = quat_to_matrix(q)  # normalises its input
    assert is_rotation(R)
    q2 = matrix_to_quat(R)
    assert q2[3] >= 0 and np.linalg.norm(q2) == pytest.approx(1, abs=1e-15)
    # q and -q are the same rotation; the convention picks qw >= 0 (either sign when qw ≈ 0)
    err = min(np.abs(q2 - qn).max(), np.abs(q2 + qn).max())
    assert err < 1e-12
    if abs(qn[3]) > 1e-9:
        np.testing.assert_allclose(q2, qn * np.sign(qn[3]), atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(q2), R, atol=1e-12)


@PROPS
@given(quats)
def test_quaternion_matches_scipy_hamilton_xyzw(q):
    from scipy.spatial.transform import Rotation

    np.testing.assert_allclose(quat_to_matrix(q), Rotation.from_quat(q).as_matrix(), atol=1e-12)


def test_quaternion_convention_by_hand():
    # Hamilton, TUM order: +90° about z is (0, 0, sin 45°, cos 45°) and maps x to y
    q = np.array([0, 0, np.sqrt(0.5), np.sqrt(0.5)])
    np.testing.assert_allclose(quat_to_matrix(q) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(matrix_to_quat(so3_exp(np.array([0, 0, np.pi / 2]))), q, atol=1e-15)
    # a rotation by π has qw = 0; w >= 0 still holds and the matrix round-trips
    R = so3_exp(np.array([np.pi, 0, 0]))
    q = matrix_to_quat(R)
    assert q[3] >= 0 and abs(abs(q[0]) - 1) < 1e-15
    np.testing.assert_allclose(quat_to_matrix(q), R, atol=1e-15)


@PROPS
@given(quats, quats)
def test_quat_multiply_is_matrix_product(a, b):
    np.testing.assert_allclose(quat_to_matrix(quat_multiply(a, b)), quat_to_matrix(a) @ quat_to_matrix(b),
                               atol=1e-12)


def test_quaternions_batched_shape():
    rng = np.random.default_rng(2)
    q = rng.normal(size=(3, 7, 4))
    R = quat_to_matrix(q)
    assert R.shape == (3, 7, 3, 3) and matrix_to_quat(R).shape == (3, 7, 4)
    np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(R)), R, atol=1e-12)


# ---------------------------------------------------------------- Umeyama

@st.composite
def sim3_and_points(draw):
    w = draw(rotation_vectors())
    t = draw(vec3)
    s = float(np.exp(draw(st.floats(-2.0, 2.0))))
    n = draw(st.integers(3, 60))
    seed = draw(st.integers(0, 2**32 - 1))
    P = np.random.default_rng(seed).normal(size=(n, 3)) * draw(st.floats(0.1, 10.0))
    return so3_exp(w), t, s, P


@PROPS
@given(sim3_and_points())
def test_umeyama_recovers_sim3_and_agrees_with_evo(case):
    from evo.core.geometry import umeyama_alignment as evo_umeyama

    R, t, s, P = case
    Q = s * P @ R.T + t
    R2, t2, s2 = umeyama_alignment(P, Q, with_scale=True)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(t2, t, atol=1e-9 * max(1, np.abs(t).max()))
    assert s2 == pytest.approx(s, rel=1e-9)
    Re, te, se = evo_umeyama(P.T, Q.T, True)
    np.testing.assert_allclose(R2, Re, atol=1e-9)
    np.testing.assert_allclose(t2, te, atol=1e-9 * max(1, np.abs(t).max()))
    assert s2 == pytest.approx(se, rel=1e-9)


def test_umeyama_noisy_and_without_scale_agree_with_evo():
    from evo.core.geometry import umeyama_alignment as evo_umeyama

    rng = np.random.default_rng(3)
    for _ in range(20):
        P = rng.normal(size=(40, 3))
        R = so3_exp(rng.normal(size=3))
        Q = 2.5 * P @ R.T + rng.normal(size=3) + rng.normal(scale=0.05, size=P.shape)
        for with_scale in (True, False):
            ours = umeyama_alignment(P, Q, with_scale)
            theirs = evo_umeyama(P.T, Q.T, with_scale)
            for a, b in zip(ours, theirs):
                np.testing.assert_allclose(a, b, atol=1e-9)
        assert umeyama_alignment(P, Q, False)[2] == 1.0


def test_umeyama_reflection_is_never_returned():
    rng = np.random.default_rng(4)
    P = rng.normal(size=(30, 3))
    Q = P * np.array([1, 1, -1])  # a mirror image: best proper rotation, det +1
    R, _, _ = umeyama_alignment(P, Q)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_umeyama_degenerate_inputs_raise():
    rng = np.random.default_rng(5)
    with pytest.raises(DataError, match="at least 3"):
        umeyama_alignment(np.zeros((2, 3)), np.zeros((2, 3)))
    same = np.tile([1.0, 2.0, 3.0], (10, 1))
    with pytest.raises(DataError, match="degenerate"):
        umeyama_alignment(same, rng.normal(size=(10, 3)))
    line = np.outer(np.linspace(0, 5, 20), [1.0, 2.0, -0.5]) + [3, 1, 2]
    with pytest.raises(DataError, match="degenerate"):
        umeyama_alignment(line, line * 2.0)
    with pytest.raises(DataError, match="equal size"):
        umeyama_alignment(rng.normal(size=(5, 3)), rng.normal(size=(6, 3)))
    # planar (rank 2) configurations are fine: the rotation is still unique
    plane = np.column_stack([rng.normal(size=(10, 2)), np.zeros(10)])
    R = so3_exp(np.array([0.3, -0.2, 0.1]))
    R2, _, _ = umeyama_alignment(plane, plane @ R.T)
    np.testing.assert_allclose(R2, R, atol=1e-9)
