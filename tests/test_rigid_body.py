"""The compiled RK4 rigid-body integrator against independent answers: a numpy
formulation of (A-30)/(A-31) integrated by scipy, and the conservation laws."""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from sim_bridge.physics import rigid_body
from towline.attitude import quat_multiply, quat_to_dcm
from towline.payload import PayloadModel, accel_full, adjoint_transpose, disc_attachment_points

MODEL = PayloadModel(10.0, np.diag([6.333, 6.333, 12.665]), disc_attachment_points(10, 1.59, [0.1, 0.0, 0.0]))


def reference_rhs(tau_body, f_world, forces):
    """(A-32) with the wrench of world forces at the attachment points (A-37, A-38)."""

    def rhs(_t, y):
        q = y[:4] / np.linalg.norm(y[:4])
        R = quat_to_dcm(q)
        w = np.concatenate([tau_body, f_world]) + np.einsum(
            "nij,nj->i", adjoint_transpose(R, MODEL.attachment_m), forces
        )
        nu_dot = accel_full(MODEL, y[7:13], w)
        q_dot = 0.5 * quat_multiply(q, np.concatenate([[0.0], y[7:10]]))
        return np.concatenate([q_dot, y[10:13], nu_dot])

    return rhs


def test_rk4_matches_an_independent_integration():
    """1 s under held torque, force and ten attachment forces: the compiled RK4 at
    1 ms (global error ~ dt^4 ~ 1e-12 times the state's derivatives) agrees with
    scipy's DOP853 at rtol 1e-12 to 1e-8."""
    rng = np.random.default_rng(0)
    tau, f = rng.standard_normal(3), rng.standard_normal(3) * 5
    F = rng.standard_normal((10, 3)) * 3
    x0 = np.zeros(13)
    x0[:4] = [1.0, 0.0, 0.0, 0.0]
    x0[7:10] = [0.3, 0.2, 0.1]
    x0[10:13] = [0.3, 0.2, 0.1]
    acc = np.zeros(6)
    x = rigid_body.rk4_step(
        x0,
        tau,
        f + F.sum(axis=0),
        MODEL.attachment_m.T @ F,
        MODEL.inertia_kgm2,
        np.linalg.inv(MODEL.inertia_kgm2),
        MODEL.mass_kg,
        MODEL.gravity_m_s2,
        1e-3,
        1000,
        acc,
    )
    sol = solve_ivp(reference_rhs(tau, f, F), (0.0, 1.0), x0, method="DOP853", rtol=1e-12, atol=1e-12)
    ref = sol.y[:, -1]
    ref[:4] /= np.linalg.norm(ref[:4])
    np.testing.assert_allclose(x, ref, atol=1e-8)
    np.testing.assert_allclose(acc, reference_rhs(tau, f, F)(1.0, x)[7:13], atol=1e-9)


def test_free_rotation_conserves_energy_and_momentum():
    """No torque, no force but gravity: rotational energy and the world-frame angular
    momentum R I Omega stay constant; RK4 at 1 ms over 20 s of a tumbling body holds
    them to 1e-9 relative (its error per step is ~ (|Omega| dt)^5)."""
    x = np.zeros(13)
    x[:4] = [1.0, 0.0, 0.0, 0.0]
    x[7:10] = [1.0, 0.5, 2.0]
    I = MODEL.inertia_kgm2
    z3 = np.zeros(3)

    def invariants(y):
        om = y[7:10]
        return 0.5 * om @ I @ om, quat_to_dcm(y[:4]) @ I @ om

    e0, h0 = invariants(x)
    acc = np.zeros(6)
    x = rigid_body.rk4_step(x, z3, z3, np.zeros((3, 3)), I, np.linalg.inv(I), MODEL.mass_kg, 9.81, 1e-3, 20000, acc)
    e1, h1 = invariants(x)
    assert abs(e1 - e0) / e0 < 1e-9
    np.testing.assert_allclose(h1, h0, rtol=1e-9, atol=1e-9 * np.linalg.norm(h0))
    # the CoG falls freely: v_dot = g e3
    np.testing.assert_allclose(acc[3:], [0.0, 0.0, 9.81], atol=1e-12)
