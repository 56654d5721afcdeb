"""Quaternion / vector helpers against scipy's Rotation (an independent implementation)."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation as R, Slerp

from meep_ik._kernels import quat as Q

finite = st.floats(-10, 10, allow_nan=False, width=64)
vec = st.tuples(finite, finite, finite).filter(lambda v: np.dot(v, v) > 1e-4)
quat = st.tuples(finite, finite, finite, finite).filter(lambda q: np.dot(q, q) > 1e-4)


def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def same_rotation(q1, q2, atol=1e-9):
    q1, q2 = np.asarray(q1), np.asarray(q2)
    return min(np.abs(q1 - q2).max(), np.abs(q1 + q2).max()) < atol


@settings(max_examples=200, deadline=None)
@given(quat, quat)
def test_mul_matches_scipy(a, b):
    a, b = unit(a), unit(b)
    got = Q.q_mul(*a, *b)
    want = (R.from_quat(a) * R.from_quat(b)).as_quat()
    assert same_rotation(got, want)


@settings(max_examples=200, deadline=None)
@given(quat, vec)
def test_rotate_and_conjugate_match_scipy(q, v):
    q = unit(q)
    np.testing.assert_allclose(Q.q_rotate(*q, *v), R.from_quat(q).apply(v), atol=1e-9)
    assert Q.q_conj(*q) == (-q[0], -q[1], -q[2], q[3])
    assert same_rotation(Q.q_conj(*q), R.from_quat(q).inv().as_quat())


@settings(max_examples=200, deadline=None)
@given(vec, st.floats(-7, 7))
def test_axis_angle_matches_scipy(axis, angle):
    got = Q.q_from_axis_angle(*axis, angle)
    want = R.from_rotvec(unit(axis) * angle).as_quat()
    assert same_rotation(got, want)
    assert abs(Q.q_angle(*got) - R.from_quat(want).magnitude()) < 1e-7


def test_axis_angle_zero_axis_is_identity():
    assert Q.q_from_axis_angle(0.0, 0.0, 0.0, 1.0) == (0.0, 0.0, 0.0, 1.0)


@settings(max_examples=300, deadline=None)
@given(vec, vec)
def test_from_unit_vectors_is_shortest_arc(u, v):
    u, v = unit(u), unit(v)
    q = np.array(Q.q_from_unit_vectors(*u, *v))
    assert abs(np.linalg.norm(q) - 1) < 1e-12
    np.testing.assert_allclose(R.from_quat(q).apply(u), v, atol=1e-6)
    # shortest arc: the rotation angle is the angle between u and v
    want_angle = math.acos(np.clip(np.dot(u, v), -1, 1))
    assert abs(R.from_quat(q).magnitude() - want_angle) < 1e-6


@pytest.mark.parametrize("u", [(1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0), (0.6, 0.8, 0.0)])
def test_from_unit_vectors_opposite_is_half_turn(u):
    u = np.array(u)
    q = np.array(Q.q_from_unit_vectors(*u, *(-u)))
    assert np.isfinite(q).all()
    np.testing.assert_allclose(R.from_quat(q).apply(u), -u, atol=1e-12)


@pytest.mark.parametrize("eps", [1e-3, 1e-5, 1e-7, 1e-9])
def test_from_unit_vectors_nearly_opposite_is_accurate(eps):
    u = np.array([0.0, 0.0, -1.0])
    v = unit([0.0, eps, 1.0])
    q = np.array(Q.q_from_unit_vectors(*u, *v))
    np.testing.assert_allclose(R.from_quat(q).apply(u), v, atol=1e-6)  # was off by ~eps before


def test_from_unit_vectors_float32_nearly_opposite_is_finite():
    u = np.array([0.0, 1.0, 0.0], np.float32)
    v = np.array([1e-4, -1.0, 0.0], np.float32)
    v /= np.linalg.norm(v)
    q = np.array(Q.q_from_unit_vectors(*u, *v))
    assert np.isfinite(q).all() and abs(np.linalg.norm(q) - 1) < 1e-6


@settings(max_examples=200, deadline=None)
@given(quat, quat, st.floats(0, 1))
def test_slerp_matches_scipy_on_shorter_path(a, b, t):
    a, b = unit(a), unit(b)
    got = np.array(Q.q_slerp(*a, *b, t))
    want = Slerp([0, 1], R.from_quat([a, b]))([t]).as_quat()[0]
    assert abs(np.linalg.norm(got) - 1) < 1e-12
    # scipy's Slerp also takes the shorter path; agree up to sign (nlerp fallback: 1e-4)
    assert same_rotation(got, want, atol=1e-4)


@settings(max_examples=200, deadline=None)
@given(quat, quat, st.floats(0, 1))
def test_nlerp_unit_shorter_path(a, b, t):
    a, b = unit(a), unit(b)
    got = np.array(Q.q_nlerp(*a, *b, t))
    assert abs(np.linalg.norm(got) - 1) < 1e-12
    # the result's angle to a never exceeds the shorter-path angle between a and b
    ab = R.from_quat(a).inv() * R.from_quat(b)
    ag = R.from_quat(a).inv() * R.from_quat(got)
    assert ag.magnitude() <= ab.magnitude() + 1e-9


def test_slerp_endpoints_and_sign_fix():
    a = unit([0.1, 0.2, 0.3, 0.9])
    b = -unit([0.3, -0.2, 0.1, 0.8])   # same rotation as +b, opposite hemisphere
    assert same_rotation(Q.q_slerp(*a, *b, 0.0), a)
    assert same_rotation(Q.q_slerp(*a, *b, 1.0), b)
    mid = np.array(Q.q_slerp(*a, *b, 0.5))
    assert np.dot(mid, a) > 0       # took the short way


def test_normalize_zero_is_identity_and_vectors_fall_back():
    assert Q.q_normalize(0.0, 0.0, 0.0, 0.0) == (0.0, 0.0, 0.0, 1.0)
    assert Q.v_normalize(0.0, 0.0, 0.0, 0.0, 1.0, 0.0) == (0.0, 1.0, 0.0)
    for v in [(1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0), unit([1, 2, 3])]:
        p = np.array(Q.v_any_perpendicular(*v))
        assert abs(np.dot(p, v)) < 1e-12 and abs(np.linalg.norm(p) - 1) < 1e-12


def test_numpy_quaternion_helpers_match_scipy():
    from meep_ik import quat as NQ

    rng = np.random.default_rng(0)
    a = rng.normal(size=(50, 4))
    b = rng.normal(size=(50, 4))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    v = rng.normal(size=(50, 3))
    ab = NQ.q_mul(a, b)
    want = (R.from_quat(a) * R.from_quat(b)).as_quat()
    assert all(same_rotation(x, y) for x, y in zip(ab, want))
    np.testing.assert_allclose(NQ.q_rotate(a, v), R.from_quat(a).apply(v), atol=1e-12)
    assert all(same_rotation(x, y) for x, y in zip(NQ.q_conj(a), R.from_quat(a).inv().as_quat()))
    assert NQ.q_mul(a.astype(np.float32), b.astype(np.float32)).dtype == np.float32


@pytest.mark.parametrize("dq, dv", [(np.float64, np.float64), (np.float32, np.float32),
                                    (np.float32, np.float64), (np.float64, np.float32)])
def test_numpy_q_rotate_is_the_cross_product_form_bit_for_bit(dq, dv):
    # q_rotate writes np.cross out by hand (speed); the skeleton's forward kinematics and
    # its njit twin rely on these exact products and differences, any broadcast, any dtype
    import meep_ik.quat as NQ

    def with_cross(q, v):
        u, w = q[..., :3], q[..., 3:]
        t = 2 * np.cross(u, v)
        return v + w * t + np.cross(u, t)

    rng = np.random.default_rng(5)
    for qs, vs in (((60, 4), (60, 3)), ((60, 4), (3,)), ((4,), (5, 60, 3)), ((5, 1, 4), (60, 3)),
                   ((4,), (3,))):
        q = (rng.normal(size=qs) * 3).astype(dq)
        v = (rng.normal(size=vs) * 100).astype(dv)
        got, want = NQ.q_rotate(q, v), with_cross(q, v)
        assert got.shape == want.shape and got.dtype == want.dtype
        assert np.array_equal(got, want)


def test_quaternion_order_helpers():
    from scipy.spatial.transform import Rotation

    from meep_ik.quat import from_wxyz, to_wxyz

    rng = np.random.default_rng(3)
    xyzw = Rotation.random(50, random_state=rng).as_quat().astype(np.float32)   # scipy: x y z w
    wxyz = to_wxyz(xyzw)
    assert wxyz.dtype == np.float32 and (wxyz[:, 0] == xyzw[:, 3]).all()
    assert (wxyz[:, 1:] == xyzw[:, :3]).all()
    assert (from_wxyz(wxyz) == xyzw).all()
    assert from_wxyz([1.0, 0.0, 0.0, 0.0]).tolist() == [0.0, 0.0, 0.0, 1.0]   # identity
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        to_wxyz(np.zeros((3, 3)))
