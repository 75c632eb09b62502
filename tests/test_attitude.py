"""Property tests of towline.attitude against independent answers.

The references are closed forms (Rodrigues, the cross product, the angle of an
axis-angle pair), scipy's Rotation and expm, and numerical integration of the
kinematics; never stored numbers.  Attitudes are compared as rotation matrices
wherever a parameter set has two members (an MRP and its shadow, q and -q).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from towline.attitude import (
    antisym,
    antisym_vee,
    attitude_error_deg,
    axis_angle_to_dcm,
    axis_angle_to_mrp,
    dcm_to_mrp,
    dcm_to_quat,
    hat,
    mrp_kinematics,
    mrp_kinematics_dot,
    mrp_kinematics_inv,
    mrp_shadow,
    mrp_to_dcm,
    mrp_to_quat,
    quat_exp,
    quat_log,
    quat_multiply,
    quat_to_dcm,
    quat_to_mrp,
    quat_to_principal_mrp,
    rotation_angle_rad,
    so3_exp,
    sym,
    vee,
)

SETTINGS = settings(max_examples=150, deadline=None)
FEW = settings(max_examples=40, deadline=None)

# Matrix entries are O(1) and each formula is a few dozen flops: round-off is ~1e-15;
# 1e-12 leaves three decades of margin while still catching any wrong sign or factor.
TOL = 1e-12

finite = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
axes = vec3.filter(lambda v: np.linalg.norm(v) > 0.1).map(lambda v: v / np.linalg.norm(v))
# Angles over two full turns plus the edge cases the brief names: 0, exactly 180 deg,
# exactly -180 deg, and a hair short of +-360 deg (where the MRP is ~2300 long).
angles = st.one_of(
    st.floats(min_value=-2 * math.pi, max_value=2 * math.pi, allow_nan=False),
    st.sampled_from(
        [0.0, math.pi, -math.pi, math.radians(359.9), -math.radians(359.9), math.radians(359.999), math.pi - 1e-9]
    ),
)
quats = st.one_of(
    st.tuples(finite, finite, finite, finite)
    .filter(lambda v: np.linalg.norm(v) > 0.1)
    .map(lambda v: np.array(v) / np.linalg.norm(v)),
    # w exactly 0 (180 deg) and w near -1 (near 360 deg: sigma = v / (1 + w) is huge)
    axes.map(lambda e: np.concatenate([[0.0], e])),
    axes.map(lambda e: np.concatenate([[-math.cos(1e-3)], math.sin(1e-3) * e])),
)
mrps = vec3.map(lambda v: v / 4.0)  # |sigma| up to ~4.3: both sides of the unit sphere


def assert_rotation(R, tol=TOL):
    R = np.asarray(R)
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=tol)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=tol)


def scipy_dcm(axis, angle):
    return Rotation.from_rotvec(np.asarray(axis) * angle).as_matrix()


# --- hat / vee / antisym -------------------------------------------------------------


@SETTINGS
@given(vec3, vec3)
def test_hat_is_the_cross_product_and_vee_inverts_it(a, b):
    # a cross product of O(10) entries: round-off ~1e-14, exact structure otherwise
    np.testing.assert_allclose(hat(a) @ b, np.cross(a, b), atol=1e-12)
    np.testing.assert_array_equal(vee(hat(a)), a)  # vee only reads entries: exact
    np.testing.assert_array_equal(hat(a), -hat(a).T)  # skew by construction: exact


@SETTINGS
@given(st.lists(vec3, min_size=1, max_size=5))
def test_hat_batch_matches_single(vs):
    a = np.stack(vs)
    H = hat(a)
    assert H.shape == (len(vs), 3, 3)
    for i, v in enumerate(vs):
        np.testing.assert_array_equal(H[i], hat(v))  # both paths only copy entries: exact
    np.testing.assert_array_equal(vee(H), a)


@SETTINGS
@given(st.tuples(*[finite] * 9).map(lambda t: np.array(t).reshape(3, 3)))
def test_sym_antisym_split_and_antisym_vee(A):
    # additions and halvings of O(10) entries: a few ulps of 10
    np.testing.assert_allclose(sym(A) + antisym(A), A, atol=1e-13)
    np.testing.assert_allclose(antisym_vee(A), vee(antisym(A)), atol=1e-13)
    np.testing.assert_allclose(antisym(A), -antisym(A).T, atol=0)


@SETTINGS
@given(axes, angles)
def test_antisym_vee_of_rodrigues_is_sin_theta_axis(e, th):
    """(A-20): P_a{R}^V = sin(theta) epsilon."""
    R = axis_angle_to_dcm(e, th)
    # entries of R are O(1); the antisymmetric part has no cancellation beyond round-off
    np.testing.assert_allclose(antisym_vee(R), math.sin(th) * e, atol=TOL)


# --- Rodrigues, MRP and quaternion conversions ------------------------------------------


@SETTINGS
@given(axes, angles)
def test_rodrigues_matches_scipy_and_is_a_rotation(e, th):
    R = axis_angle_to_dcm(e, th)
    assert_rotation(R)
    np.testing.assert_allclose(R, scipy_dcm(e, th), atol=TOL)  # independent implementation, same O(eps) round-off


@SETTINGS
@given(axes, angles, st.floats(min_value=0.2, max_value=5.0))
def test_axis_is_normalised(e, th, scale):
    # scaling the axis changes its entries by one rounding each
    np.testing.assert_allclose(axis_angle_to_dcm(scale * e, th), axis_angle_to_dcm(e, th), atol=TOL)
    np.testing.assert_allclose(axis_angle_to_mrp(scale * e, th), axis_angle_to_mrp(e, th), rtol=1e-13, atol=1e-15)


def test_zero_axis_is_rejected():
    with pytest.raises(ValueError):
        axis_angle_to_dcm(np.zeros(3), 1.0)


@SETTINGS
@given(axes, angles)
def test_mrp_of_axis_angle_gives_the_rodrigues_matrix(e, th):
    """R(sigma(e, th)) (A-25, A-26) == R(e, th) (A-19), both proper rotations."""
    s = axis_angle_to_mrp(e, th)
    # one tan, one norm; the atol covers angles so tiny that norm()'s squares underflow
    np.testing.assert_allclose(np.linalg.norm(s), abs(math.tan(th / 4.0)), rtol=1e-12, atol=1e-150)
    R_mrp = mrp_to_dcm(s)
    assert_rotation(R_mrp)
    # Near 360 deg |sigma| ~ 2e3 and divides by (1 + s.s)^2 ~ 3e13; the quotient is still
    # accurate to a few ulps relative to its O(1/|s|) size, so the O(1) tolerance holds.
    np.testing.assert_allclose(R_mrp, axis_angle_to_dcm(e, th), atol=TOL)


@SETTINGS
@given(axes, angles)
def test_mrp_dcm_mrp_round_trip(e, th):
    s = axis_angle_to_mrp(e, th)
    R = mrp_to_dcm(s)
    s2 = dcm_to_mrp(R)
    # the principal set: |sigma| <= 1 (round-off of a unit-norm quotient)
    assert np.linalg.norm(s2) <= 1.0 + 1e-12
    # same attitude: compare matrices, not parameters
    np.testing.assert_allclose(mrp_to_dcm(s2), R, atol=TOL)
    # and the parameters are sigma itself or its shadow (at exactly 180 deg both have norm 1)
    if np.linalg.norm(s) > 1e-6:
        cands = [s, mrp_shadow(s)]
        # |sigma| <= 1 for the candidate that matches: the comparison is in O(1) units
        assert min(np.max(np.abs(s2 - c)) for c in cands if np.linalg.norm(c) <= 1 + 1e-9) < 1e-9
    else:
        np.testing.assert_allclose(s2, s, atol=1e-12)  # tiny rotation: principal set is sigma


@SETTINGS
@given(quats)
def test_quat_dcm_quat_round_trip(q):
    R = quat_to_dcm(q)
    assert_rotation(R)
    np.testing.assert_allclose(R, Rotation.from_quat(q, scalar_first=True).as_matrix(), atol=TOL)
    q2 = dcm_to_quat(R)
    assert q2[0] >= 0.0
    np.testing.assert_allclose(np.linalg.norm(q2), 1.0, atol=TOL)
    # q and -q are the same attitude: compare matrices, and the quaternion up to sign
    np.testing.assert_allclose(quat_to_dcm(q2), R, atol=TOL)
    # Shepperd's method divides by the largest component (>= 1/2): error stays ~1e-15
    assert min(np.max(np.abs(q2 - q)), np.max(np.abs(q2 + q))) < 1e-12


@SETTINGS
@given(quats)
def test_quat_to_mrp_and_back(q):
    """quat_to_mrp(q) and quat_to_mrp(-q) are an MRP and its shadow: one attitude."""
    R = quat_to_dcm(q)
    for qq in (q, -q):
        if 1.0 + qq[0] < 1e-6:
            continue  # v / (1 + w) of a 360 deg rotation: singular by design
        s = quat_to_mrp(qq)
        # |s| up to ~2e3 at w ~ -1: R(s) entries still carry only a few ulps of error
        np.testing.assert_allclose(mrp_to_dcm(s), R, atol=1e-11)
        q_back = mrp_to_quat(s)
        np.testing.assert_allclose(q_back, qq, atol=1e-11)  # w=(1-ss)/(1+ss): relative error ~eps in ss
    sp = quat_to_principal_mrp(q)
    assert np.linalg.norm(sp) <= 1.0 + 1e-12  # |v|/(1+|w|) <= 1, round-off only
    np.testing.assert_allclose(mrp_to_dcm(sp), R, atol=TOL)


@SETTINGS
@given(mrps.filter(lambda s: 1e-3 < np.linalg.norm(s)))
def test_shadow_set_is_the_same_attitude(s):
    sh = mrp_shadow(s)
    # |shadow| up to 1e3: the O(1) matrix is still exact to a few ulps
    np.testing.assert_allclose(mrp_to_dcm(sh), mrp_to_dcm(s), atol=1e-11)
    np.testing.assert_allclose(np.linalg.norm(s) * np.linalg.norm(sh), 1.0, rtol=1e-13)  # |s| |shadow| = 1
    np.testing.assert_allclose(mrp_shadow(sh), s, rtol=1e-12, atol=1e-15)  # an involution, two roundings


@SETTINGS
@given(mrps)
def test_quat_of_mrp_gives_the_same_matrix(s):
    q = mrp_to_quat(s)
    np.testing.assert_allclose(np.linalg.norm(q), 1.0, atol=TOL)  # unit by construction, round-off only
    np.testing.assert_allclose(quat_to_dcm(q), mrp_to_dcm(s), atol=TOL)
    np.testing.assert_allclose(quat_to_mrp(q), s, rtol=1e-12, atol=1e-14)  # the inverse map, O(|s|) round-off


@SETTINGS
@given(quats, quats)
def test_quat_multiply_composes_rotations(p, q):
    """R(p * q) == R(p) R(q) (Hamilton, scalar first)."""
    pq = quat_multiply(p, q)
    np.testing.assert_allclose(np.linalg.norm(pq), 1.0, atol=TOL)  # product of unit quaternions
    np.testing.assert_allclose(quat_to_dcm(pq), quat_to_dcm(p) @ quat_to_dcm(q), atol=TOL)
    # batch form: stacking two products gives the same as computing them one by one (same flops: exact)
    batch = quat_multiply(np.stack([p, q]), np.stack([q, p]))
    np.testing.assert_array_equal(batch[0], pq)
    np.testing.assert_array_equal(batch[1], quat_multiply(q, p))


# --- kinematic matrix Xi ---------------------------------------------------------------


@SETTINGS
@given(mrps)
def test_xi_inverse_and_near_orthogonality(s):
    """(A-29) Xi^-1 Xi = I, and Xi^T Xi = ((1 + s.s)/4)^2 I."""
    Xi = mrp_kinematics(s)
    Xi_inv = mrp_kinematics_inv(s)
    ss = float(s @ s)
    # Xi ~ (1 + ss)/4 and Xi^-1 ~ 4/(1 + ss): the product is O(1) with ~1e-15 round-off
    np.testing.assert_allclose(Xi_inv @ Xi, np.eye(3), atol=TOL)
    np.testing.assert_allclose(Xi @ Xi_inv, np.eye(3), atol=TOL)
    # entries of Xi^T Xi are up to ((1 + 18.75)/4)^2 ~ 25: scale the tolerance with them
    scale = ((1.0 + ss) / 4.0) ** 2
    np.testing.assert_allclose(Xi.T @ Xi, scale * np.eye(3), atol=TOL * max(1.0, scale))
    np.testing.assert_allclose(Xi_inv, np.linalg.inv(Xi), atol=TOL * max(1.0, 1.0 / scale))


@SETTINGS
@given(st.lists(mrps, min_size=1, max_size=4), st.lists(vec3, min_size=1, max_size=4))
def test_fast_paths_match_batch_paths(ss, vs):
    """The 1-D fast paths give the batch result (same formula, possibly another flop order: ulps)."""
    S = np.stack(ss)
    V = np.stack(vs)
    for s in ss:
        np.testing.assert_allclose(mrp_kinematics(s), mrp_kinematics(s[None])[0], rtol=1e-15, atol=1e-15)
        np.testing.assert_allclose(mrp_to_dcm(s), mrp_to_dcm(s[None])[0], rtol=1e-15, atol=1e-15)
        np.testing.assert_allclose(mrp_kinematics_inv(s), mrp_kinematics_inv(s[None])[0], rtol=1e-15, atol=1e-15)
        q = mrp_to_quat(s)
        np.testing.assert_allclose(quat_to_dcm(q), quat_to_dcm(q[None])[0], rtol=1e-15, atol=1e-15)
        np.testing.assert_array_equal(hat(s), hat(s[None])[0])
    # a whole batch at once against the single calls, and a 2-D batch shape carried through
    np.testing.assert_allclose(mrp_kinematics(S), np.stack([mrp_kinematics(s) for s in ss]), rtol=1e-15, atol=1e-15)
    Q = mrp_to_quat(S)
    np.testing.assert_allclose(quat_to_dcm(Q), np.stack([quat_to_dcm(q) for q in Q]), rtol=1e-15, atol=1e-15)
    assert mrp_kinematics(S[None]).shape == (1, len(ss), 3, 3)
    assert so3_exp(V[None]).shape == (1, len(vs), 3, 3)
    np.testing.assert_allclose(so3_exp(V), np.stack([so3_exp(v) for v in V]), rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(
        dcm_to_mrp(mrp_to_dcm(S)), np.stack([dcm_to_mrp(mrp_to_dcm(s)) for s in ss]), rtol=1e-15, atol=1e-15
    )
    np.testing.assert_allclose(
        rotation_angle_rad(mrp_to_dcm(S)), [rotation_angle_rad(mrp_to_dcm(s)) for s in ss], rtol=1e-15, atol=1e-15
    )


def _rk4_mrp(s0, omega, t_end, n):
    h = t_end / n
    s = s0.copy()

    def f(x):
        return mrp_kinematics(x) @ omega

    for _ in range(n):
        k1 = f(s)
        k2 = f(s + 0.5 * h * k1)
        k3 = f(s + 0.5 * h * k2)
        k4 = f(s + h * k3)
        s = s + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


@FEW
@given(mrps.filter(lambda s: np.linalg.norm(s) <= 1.0), vec3.map(lambda v: v / 5.0))
def test_mrp_kinematics_integrate_to_the_exponential(s0, omega):
    """sigma_dot = Xi(sigma) Omega (A-27) integrates to R0 exp(hat(Omega) t) (R_dot = R hat(Omega))."""
    t_end = 0.5
    s = _rk4_mrp(s0, omega, t_end, 200)
    R_expected = mrp_to_dcm(s0) @ so3_exp(omega * t_end)
    # |Omega t| <= 1.7 rad so |sigma| stays below ~1.7; RK4 with h = 2.5e-3 has a global error
    # ~h^4 * |Omega|^5 ~ 1e-9 at most; 1e-7 is tight enough that a wrong sign in Xi fails by O(1)
    np.testing.assert_allclose(mrp_to_dcm(s), R_expected, atol=1e-7)


@SETTINGS
@given(mrps, vec3)
def test_mrp_kinematics_dot_is_the_time_derivative(s, sd):
    h = 1e-3
    fd = (mrp_kinematics(s + h * sd) - mrp_kinematics(s - h * sd)) / (2 * h)
    # Xi is quadratic in sigma, so the central difference has no truncation error; only
    # round-off of O(|Xi| eps / h) ~ 20 * 2e-16 / 1e-3 ~ 5e-12 remains
    np.testing.assert_allclose(mrp_kinematics_dot(s, sd), fd, atol=1e-9)
    # batch path
    np.testing.assert_allclose(
        mrp_kinematics_dot(s[None], sd[None])[0], mrp_kinematics_dot(s, sd), rtol=1e-15, atol=1e-15
    )


# --- angles and errors -------------------------------------------------------------------


@SETTINGS
@given(axes, angles)
def test_rotation_angle_of_rodrigues(e, th):
    R = axis_angle_to_dcm(e, th)
    expected = abs(math.remainder(th, 2 * math.pi))  # the angle in [0, pi]
    # atan2(|P_a|, cos) keeps ~1e-15 absolute accuracy over [0, pi], including both ends
    assert abs(rotation_angle_rad(R) - expected) < 1e-12


@pytest.mark.parametrize("th", [0.0, 1e-12, 1e-9, 1e-6, 1e-3, math.pi - 1e-3, math.pi - 1e-6, math.pi - 1e-9, math.pi])
def test_rotation_angle_edges(th):
    e = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    R = axis_angle_to_dcm(e, th)
    got = float(rotation_angle_rad(R))
    if th < 1e-3:
        # tiny angles: sin(th) is read from off-diagonal entries without cancellation -> relative accuracy
        assert got == pytest.approx(th, rel=1e-9, abs=1e-300)
    else:
        # near pi the cosine is flat but the sine branch of atan2 keeps ~1e-15 absolute error
        assert got == pytest.approx(th, abs=1e-12)
    assert float(rotation_angle_rad(np.eye(3))) == 0.0  # identity: atan2(0, 1) exactly


@SETTINGS
@given(quats, quats)
def test_attitude_error_deg(p, q):
    A, B = quat_to_dcm(p), quat_to_dcm(q)
    # R^T R = I + O(eps): the angle is O(1e-16) rad
    assert float(attitude_error_deg(A, A)) < 1e-9
    # the angle of A^T B equals that of B^T A (inverse rotation): round-off of O(1) matrices
    assert abs(float(attitude_error_deg(A, B)) - float(attitude_error_deg(B, A))) < 1e-9
    # independent: the relative quaternion's angle 2 acos(|w|)
    rel = quat_multiply(p * np.array([1, -1, -1, -1]), q)
    w = min(1.0, abs(float(rel[0])))
    expected = math.degrees(2 * math.atan2(np.linalg.norm(rel[1:]), w))
    assert abs(float(attitude_error_deg(A, B)) - expected) < 1e-9  # both atan2 forms: ~1e-14 deg


@SETTINGS
@given(axes, angles, quats)
def test_attitude_error_of_a_known_offset(e, th, q):
    A = quat_to_dcm(q)
    B = A @ axis_angle_to_dcm(e, th)
    expected = math.degrees(abs(math.remainder(th, 2 * math.pi)))
    assert abs(float(attitude_error_deg(A, B)) - expected) < 1e-9  # products of O(1) rotations, in degrees


# --- so3_exp -----------------------------------------------------------------------------


@SETTINGS
@given(vec3)
def test_so3_exp_is_rodrigues_and_expm(phi):
    R = so3_exp(phi)
    assert_rotation(R)
    # expm of an O(10) skew matrix (scaling and squaring): round-off ~1e-14
    np.testing.assert_allclose(R, expm(hat(phi)), atol=1e-11)
    th = float(np.linalg.norm(phi))
    if th > 0:
        np.testing.assert_allclose(R, axis_angle_to_dcm(phi, th), atol=TOL)
    np.testing.assert_allclose(so3_exp(-phi), R.T, atol=TOL)  # exp(-A) = exp(A)^T for skew A


@pytest.mark.parametrize("th", [0.0, 1e-9, 1e-7, 1e-6 * (1 - 1e-12), 1e-6, 1e-6 * (1 + 1e-12), 1e-5, 1e-4])
def test_so3_exp_small_angle_branch(th):
    """Both sides of the 1e-6 switch agree with the series I + P + P^2/2 + P^3/6 (error ~th^4/24)."""
    e = np.array([0.3, -0.4, 0.5]) / np.linalg.norm([0.3, -0.4, 0.5])
    P = hat(th * e)
    series = np.eye(3) + P + P @ P / 2 + P @ P @ P / 6
    # The series truncation is th^4/24 <= 4e-18, and (1 - cos th)/th^2 loses ~eps/th^2 relative
    # accuracy but multiplies P^2 ~ th^2, so the absolute error stays ~1e-16
    np.testing.assert_allclose(so3_exp(th * e), series, rtol=0, atol=1e-15)
    assert_rotation(so3_exp(th * e), tol=1e-15)


def test_so3_exp_continuity_across_switch():
    e = np.array([0.3, -0.4, 0.5]) / np.linalg.norm([0.3, -0.4, 0.5])
    below = so3_exp(1e-6 * (1 - 1e-12) * e)
    above = so3_exp(1e-6 * (1 + 1e-12) * e)
    # the inputs differ by 2e-18 rad, so the outputs may differ by that plus round-off (~1e-16)
    np.testing.assert_allclose(below, above, rtol=0, atol=1e-15)


@given(vec3)
@SETTINGS
def test_quat_exp_is_the_quaternion_of_rodrigues(phi):
    """The agents propagate the payload's attitude with quat_exp; it must be so3_exp's rotation
    (Rodrigues, tested against scipy above) for rotation vectors of any length, incl. tiny ones."""
    for v in (phi, phi * 1e-6):
        q = quat_exp(v)
        assert abs(np.linalg.norm(q) - 1.0) < TOL
        assert np.abs(quat_to_dcm(q) - so3_exp(v)).max() < 1e-10


@given(st.tuples(finite, finite, finite, finite), st.tuples(finite, finite, finite, finite))
@SETTINGS
def test_quat_multiply_single_pair_matches_the_batch_form(p, q):
    p, q = np.array(p), np.array(q)
    # the same four sums of four products, in plain floats and in numpy: they differ by rounding only
    # (entries up to 10, products up to 100: a few ulps of 400 is ~1e-13)
    assert np.abs(quat_multiply(p, q) - quat_multiply(p[None], q[None])[0]).max() < 1e-12


@given(axes, st.floats(min_value=0.0, max_value=math.pi, allow_nan=False))
@SETTINGS
def test_quat_log_inverts_quat_exp(e, th):
    """Rotation vectors up to 180 deg come back (the short way round; at exactly pi either sign is the
    same rotation); tiny ones through the series."""
    for angle in (th, th * 1e-9):
        phi = e * angle
        back = quat_log(quat_exp(phi))
        if angle < math.pi - 1e-9:
            np.testing.assert_allclose(back, phi, atol=1e-9)
        else:
            np.testing.assert_allclose(quat_to_dcm(quat_exp(back)), quat_to_dcm(quat_exp(phi)), atol=1e-9)
        np.testing.assert_allclose(quat_log(-quat_exp(phi)), back, atol=1e-9)  # q and -q: one rotation
