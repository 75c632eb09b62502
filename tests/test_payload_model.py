"""Property tests of towline.payload with the thesis' appendix C payload.

Every check is against an independent answer: the defining identity of the
generalized inverse, numpy's Moore-Penrose pseudo-inverse, the explicit rigid-body
equations (A-30), the thesis' own form of the parameterised Coriolis term (A-36),
or matrices inverted numerically.  No stored numbers.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import block_diag

from towline.attitude import hat, mrp_kinematics, mrp_kinematics_dot, mrp_kinematics_inv, quat_to_dcm
from towline.payload import (
    E3,
    GRAVITY_M_S2,
    PayloadModel,
    accel_full,
    adjoint_transpose,
    consensus_weights,
    coriolis,
    disc_attachment_points,
    generalized_inverse,
    j_apply,
    jinvt_apply,
    jt_apply,
    kinematic_jacobian,
    kinematic_jacobian_inv,
    parameterized_coriolis,
    parameterized_mass,
)

SETTINGS = settings(max_examples=120, deadline=None)

N_F = 10
MODEL = PayloadModel(
    mass_kg=10.0,
    inertia_kgm2=np.diag([6.333, 6.333, 12.665]),
    attachment_m=disc_attachment_points(N_F, 1.59, [0.1, 0.0, 0.0]),
)
P = MODEL.attachment_m

finite = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
vec6 = st.tuples(*[finite] * 6).map(np.array)
rotations = (
    st.tuples(finite, finite, finite, finite)
    .filter(lambda v: np.linalg.norm(v) > 0.1)
    .map(lambda v: quat_to_dcm(np.array(v) / np.linalg.norm(v)))
)
mrps = vec3.map(lambda v: v / 6.0)  # |sigma| up to ~2.9, both sides of the unit sphere


def spd_weights(seed: int) -> np.ndarray:
    """n random symmetric positive definite 3x3 weights A_i (condition number <= ~1e3)."""
    rng = np.random.default_rng(seed)
    B = rng.normal(size=(N_F, 3, 3))
    return B @ np.swapaxes(B, -1, -2) + 0.05 * np.eye(3)


seeds = st.integers(min_value=0, max_value=2**32 - 1)

# The 6x6 normal matrix S = sum J^T A J has entries up to ~n * l^2 ~ 25 and is inverted once:
# with its condition number (~1e2 unweighted, up to ~1e5 weighted) the products below carry
# round-off of ~1e-13 (unweighted) and ~1e-10 (weighted).  The tolerances sit a decade or two above.
TOL = 1e-11
TOL_W = 1e-8


def stacked(R, weights=None):
    """G = [J_p1^T ... J_pn^T] (6, 3n) and vstack(J_pi^dagger) (3n, 6)."""
    JT = adjoint_transpose(R, P)
    G = np.concatenate(list(JT), axis=1)
    Jdag = generalized_inverse(R, P, weights)
    return G, np.concatenate(list(Jdag), axis=0)


# --- the generalized inverse and the consensus weights ------------------------------------


@SETTINGS
@given(rotations)
def test_sum_of_consensus_weights_is_nf_identity(R):
    """Note below (2-28): sum_i W_i = n_f I_6."""
    W = consensus_weights(MODEL, R)
    assert W.shape == (N_F, 6, 6)
    # M and M^-1 conjugate with entries up to 12.7 and 1/6.3: round-off grows by cond(M) ~ 2
    np.testing.assert_allclose(W.sum(axis=0), N_F * np.eye(6), atol=N_F * TOL)


@SETTINGS
@given(rotations, seeds)
def test_sum_of_weighted_consensus_weights_is_nf_identity(R, seed):
    W = consensus_weights(MODEL, R, spd_weights(seed))
    np.testing.assert_allclose(W.sum(axis=0), N_F * np.eye(6), atol=N_F * TOL_W)


@SETTINGS
@given(rotations)
def test_generalized_inverse_is_a_right_inverse(R):
    JT = adjoint_transpose(R, P)
    Jdag = generalized_inverse(R, P)
    assert Jdag.shape == (N_F, 3, 6)
    np.testing.assert_allclose(np.einsum("nij,njk->ik", JT, Jdag), np.eye(6), atol=TOL)
    G, D = stacked(R)
    np.testing.assert_allclose(G @ D, np.eye(6), atol=TOL)


@SETTINGS
@given(rotations, seeds)
def test_weighted_generalized_inverse_is_a_right_inverse(R, seed):
    A = spd_weights(seed)
    JT = adjoint_transpose(R, P)
    Jdag = generalized_inverse(R, P, A)
    np.testing.assert_allclose(np.einsum("nij,njk->ik", JT, Jdag), np.eye(6), atol=TOL_W)
    G, D = stacked(R, A)
    np.testing.assert_allclose(G @ D, np.eye(6), atol=TOL_W)


@SETTINGS
@given(rotations, vec6)
def test_generalized_inverse_is_the_minimum_norm_solution(R, w):
    """F = vstack(J_pi^dagger w) is pinv(G) w: the least-norm forces giving the wrench w."""
    G, D = stacked(R)
    F = D @ w
    # pinv via SVD of a 6x30 matrix with |w| <= 25: absolute round-off ~1e-13
    np.testing.assert_allclose(F, np.linalg.pinv(G) @ w, atol=TOL * 10)
    np.testing.assert_allclose(G @ F, w, atol=TOL * 10)


@SETTINGS
@given(rotations, vec6, seeds)
def test_weighted_inverse_is_the_weighted_minimum_norm_solution(R, w, seed):
    """(2-46) minimises sum F_i^T A_i^-1 F_i subject to sum J_pi^T F_i = w.

    With A = L L^T (block Cholesky) and F = L y this is min |y| s.t. G L y = w, so
    F = L pinv(G L) w, computed without the code's normal equations."""
    A = spd_weights(seed)
    G, D = stacked(R, A)
    L = block_diag(*np.linalg.cholesky(A))
    F_ref = L @ np.linalg.pinv(G @ L) @ w
    # condition numbers multiply (S up to ~1e5): relative error ~1e-11 of forces up to ~1e2
    np.testing.assert_allclose(D @ w, F_ref, atol=TOL_W * 10)


@SETTINGS
@given(rotations, vec3, vec3)
def test_distribution_body_matches_generalized_inverse(R, tau, f):
    """J_pi^dagger [tau; f] == R (D_i [tau; R^T f]) with the constant body-frame D_i (B-2)."""
    D = MODEL.distribution_body
    assert D.shape == (N_F, 3, 6)
    direct = generalized_inverse(R, P) @ np.concatenate([tau, f])
    body = np.concatenate([tau, R.T @ f])
    via_body = (R @ (D @ body)[..., None])[..., 0]
    # two rotations and one 6x6 solve on wrenches up to ~17: round-off ~1e-14 of O(1) forces
    np.testing.assert_allclose(via_body, direct, atol=TOL)


@SETTINGS
@given(st.lists(vec6, min_size=N_F, max_size=N_F))
def test_distribution_body_blocks_is_block_diagonal(wrenches):
    D = MODEL.distribution_body
    B = MODEL.distribution_body_blocks
    assert B.shape == (3 * N_F, 6 * N_F)
    expected = block_diag(*D)
    np.testing.assert_array_equal(B, expected)  # the same numbers copied into place: exact
    # one product distributes all wrenches (same dot products in the same order: ~ulps)
    W = np.stack(wrenches)
    np.testing.assert_allclose(B @ W.ravel(), np.einsum("nij,nj->ni", D, W).ravel(), rtol=1e-13, atol=1e-13)


@SETTINGS
@given(rotations, vec3, vec3)
def test_adjoint_transpose_is_the_wrench_of_a_point_force(R, F, p):
    """(2-24, A-38): a world force F at body point p gives the CoG wrench [p x (R^T F); F]."""
    JT = adjoint_transpose(R, p[None])
    assert JT.shape == (1, 6, 3)
    expected = np.concatenate([np.cross(p, R.T @ F), F])
    np.testing.assert_allclose(JT[0] @ F, expected, atol=1e-12)  # cross product of O(10) vectors
    # all attachment points at once against the single-point form
    JT_all = adjoint_transpose(R, P)
    for i in range(N_F):
        np.testing.assert_allclose(JT_all[i] @ F, np.concatenate([np.cross(P[i], R.T @ F), F]), atol=1e-12)


def test_disc_attachment_points_follow_c1():
    b = np.array([0.1, 0.0, 0.0])
    for i, p in enumerate(P, start=1):
        th = 2 * math.pi * i / (N_F + 1)
        # one cos/sin and one addition: ulps of 1.59
        np.testing.assert_allclose(p, [1.59 * math.cos(th) + 0.1, 1.59 * math.sin(th), 0.0], atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(P - b, axis=1), 1.59, rtol=1e-14)
    q = disc_attachment_points(4, 2.0, np.zeros(3), phase_slots=4)
    np.testing.assert_allclose(q, [[0, 2, 0], [-2, 0, 0], [0, -2, 0], [2, 0, 0]], atol=1e-14)


# --- mass tensor, gravity, Coriolis ----------------------------------------------------------


def test_mass_tensor_gravity_and_inverse():
    M = MODEL.mass_tensor
    assert M.shape == (6, 6)
    np.testing.assert_array_equal(M, block_diag(np.diag([6.333, 6.333, 12.665]), 10.0 * np.eye(3)))
    # inverting a diagonal matrix: one division per entry
    np.testing.assert_allclose(MODEL.mass_tensor_inv @ M, np.eye(6), atol=1e-15)
    np.testing.assert_allclose(MODEL.mass_tensor_inv, np.linalg.inv(M), rtol=1e-15)
    G = MODEL.gravity_term
    assert G.shape == (6,)
    np.testing.assert_array_equal(G, [0, 0, 0, 0, 0, -10.0 * GRAVITY_M_S2])
    np.testing.assert_array_equal(E3, [0, 0, 1])
    m2 = PayloadModel(4.0, np.eye(3), P, gravity_m_s2=1.62)
    np.testing.assert_array_equal(m2.gravity_term, [0, 0, 0, 0, 0, -4.0 * 1.62])


@SETTINGS
@given(st.lists(vec6, min_size=1, max_size=5))
def test_coriolis_single_vs_batch_and_explicit(nus):
    N = np.stack(nus)
    C_batch = coriolis(MODEL, N)
    assert C_batch.shape == N.shape
    Inert = MODEL.inertia_kgm2
    for nu, cb in zip(nus, C_batch, strict=True):
        c1 = coriolis(MODEL, nu)
        assert c1.shape == (6,)
        # the same cross-product formula in both paths: a few ulps of |Omega|^2 |I| ~ 1e3
        np.testing.assert_allclose(c1, cb, rtol=1e-15, atol=1e-12)
        explicit = np.concatenate([np.cross(nu[:3], Inert @ nu[:3]), np.zeros(3)])
        np.testing.assert_allclose(c1, explicit, rtol=1e-13, atol=1e-11)
    assert coriolis(MODEL, N[None]).shape == (1,) + N.shape


@SETTINGS
@given(vec6, vec6, rotations)
def test_accel_full_is_the_explicit_rigid_body(nu, w, R):
    """(A-30): I Omega_dot = -Omega x I Omega + tau, m v_dot = m g b3 + F."""
    nd = accel_full(MODEL, nu, w)
    Inert, m = MODEL.inertia_kgm2, MODEL.mass_kg
    Om = nu[:3]
    om_dot = np.linalg.solve(Inert, -np.cross(Om, Inert @ Om) + w[:3])
    v_dot = GRAVITY_M_S2 * np.array([0, 0, 1.0]) + w[3:] / m
    # O(100) terms divided by O(10) inertia: ulps of ~10
    np.testing.assert_allclose(nd, np.concatenate([om_dot, v_dot]), rtol=1e-13, atol=1e-12)
    # the force-follower wrench summed through the adjoint is applied the same way
    F = np.tile(w[3:] / N_F, (N_F, 1))
    total = np.einsum("nij,nj->i", adjoint_transpose(R, P), F)
    np.testing.assert_allclose(total[3:], w[3:], atol=1e-12)


# --- kinematic Jacobian helpers ----------------------------------------------------------


@SETTINGS
@given(mrps, vec6, st.lists(mrps, min_size=2, max_size=3))
def test_jacobian_apply_helpers(s, e, more):
    J = kinematic_jacobian(s)
    Ji = kinematic_jacobian_inv(s)
    # J ~ (1+ss)/4 <= 2.3 and J^-1 its inverse: O(1) products, round-off ~1e-15
    np.testing.assert_allclose(J @ Ji, np.eye(6), atol=1e-12)
    np.testing.assert_allclose(Ji, np.linalg.inv(J), atol=1e-12)
    np.testing.assert_allclose(J, block_diag(mrp_kinematics(s), np.eye(3)), atol=0)
    Xi, Xi_inv = mrp_kinematics(s), mrp_kinematics_inv(s)
    # |e| <= 25 times entries <= ~4: ~1e-14 absolute
    np.testing.assert_allclose(jt_apply(Xi, e), J.T @ e, atol=1e-12)
    np.testing.assert_allclose(j_apply(Xi, e), J @ e, atol=1e-12)
    np.testing.assert_allclose(jinvt_apply(Xi_inv, e), np.linalg.inv(J).T @ e, atol=1e-11)
    # stacked Xi with stacked vectors, and one Xi with stacked vectors
    S = np.stack(more)
    E = np.tile(e, (len(more), 1))
    XS = mrp_kinematics(S)
    JS = kinematic_jacobian(S)
    assert JS.shape == (len(more), 6, 6)
    np.testing.assert_allclose(jt_apply(XS, E), np.einsum("nji,nj->ni", JS, E), atol=1e-12)
    np.testing.assert_allclose(j_apply(XS, E), np.einsum("nij,nj->ni", JS, E), atol=1e-12)
    np.testing.assert_allclose(jt_apply(Xi, E), np.tile(J.T @ e, (len(more), 1)), atol=1e-12)
    np.testing.assert_allclose(j_apply(Xi, E), np.tile(J @ e, (len(more), 1)), atol=1e-12)
    np.testing.assert_allclose(kinematic_jacobian_inv(S), np.linalg.inv(JS), atol=1e-11)
    # the input is not modified in place
    e0 = e.copy()
    jt_apply(Xi, e)
    np.testing.assert_array_equal(e, e0)


# --- parameterised dynamics (A-35, A-36) --------------------------------------------------


def _j_dot(s, sigma_dot):
    Jd = np.zeros((6, 6))
    Jd[:3, :3] = mrp_kinematics_dot(s, sigma_dot)
    return Jd


@SETTINGS
@given(mrps, vec6, vec6)
def test_parameterized_dynamics_reproduce_the_twist_dynamics(s, nu, w):
    """M_check q_ddot + C_check + G == J^-T w along the true motion (A-32 -> A-35)."""
    J = kinematic_jacobian(s)
    J_inv_T = np.linalg.inv(J).T  # numerically, independent of
    q_dot = J @ nu
    nu_dot = accel_full(MODEL, nu, w)
    q_ddot = J @ nu_dot + _j_dot(s, q_dot[:3]) @ nu
    lhs = parameterized_mass(MODEL, s) @ q_ddot + parameterized_coriolis(MODEL, s, q_dot) + MODEL.gravity_term
    rhs = J_inv_T @ w
    # Terms up to ~|J^-T| |M| |nu|^2 ~ 16 * 13 * 100: relative round-off ~1e-15 of ~1e4 -> ~1e-11
    scale = max(1.0, float(np.abs(parameterized_coriolis(MODEL, s, q_dot)).max()), float(np.abs(rhs).max()))
    np.testing.assert_allclose(lhs, rhs, atol=1e-12 * scale * 100)


@SETTINGS
@given(mrps, vec6)
def test_parameterized_coriolis_matches_the_thesis_form(s, q_dot):
    """C_check = -J^-T (M J^-1 J_dot + rho_tilde) J^-1 q_dot, rho = M J^-1 q_dot (A-36)."""
    M = MODEL.mass_tensor
    Ji = np.linalg.inv(kinematic_jacobian(s))
    rho = M @ Ji @ q_dot
    rho_tilde = block_diag(hat(rho[:3]), np.zeros((3, 3)))
    expected = -Ji.T @ (M @ Ji @ _j_dot(s, q_dot[:3]) + rho_tilde) @ Ji @ q_dot
    got = parameterized_coriolis(MODEL, s, q_dot)
    assert got.shape == (6,)
    # round-off scales with the terms that cancel, not with the result (which can be ~0, e.g. at
    # sigma = 0 where the gyroscopic terms of an axisymmetric body vanish): |rho| |J^-1 q_dot| and
    # |M J^-1 J_dot| |J^-1 q_dot|^2 reach ~1e5; relative round-off ~1e-15 of that
    terms = float(np.linalg.norm(rho) * np.linalg.norm(Ji @ q_dot))
    terms += float(np.abs(M @ Ji @ _j_dot(s, q_dot[:3])).max() * np.linalg.norm(Ji @ q_dot))
    scale = max(1.0, float(np.abs(expected).max()), terms * float(np.abs(Ji).max()))
    np.testing.assert_allclose(got, expected, atol=1e-13 * scale)


@SETTINGS
@given(mrps)
def test_parameterized_mass_is_spd(s):
    Mc = parameterized_mass(MODEL, s)
    Ji = np.linalg.inv(kinematic_jacobian(s))
    expected = Ji.T @ MODEL.mass_tensor @ Ji
    # entries up to 16 * 12.7 ~ 200: relative round-off ~1e-15
    np.testing.assert_allclose(Mc, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(Mc, Mc.T, rtol=1e-13, atol=1e-13)  # J^-T M J^-1 with diagonal M
    eig = np.linalg.eigvalsh(sym_part := 0.5 * (Mc + Mc.T))
    assert eig.min() > 0.0
    # the smallest eigenvalue is at least min(M) * sigma_min(J^-1)^2 = 6.333 * (4/(1+ss))^2 / ... > 0;
    # check it against the bound with 1e-9 relative slack for eigvalsh's round-off
    ss = float(s @ s)
    bound = 6.333 * min(1.0, (4.0 / (1.0 + ss)) ** 2)
    assert eig.min() >= bound * (1 - 1e-9)
    assert sym_part.shape == (6, 6)
