"""The payload as a free rigid body (A-30, A-31) under held wrenches, RK4-integrated.

State ``x`` (13,) = [quaternion (w, x, y, z) body->world; r (3) CoG, world NED, m;
Omega (3) body rate, rad/s; v (3) CoG velocity, world, m/s].

Inputs are held over a step (zero-order hold, as a sampled controller holds them):
``tau_body`` (3) N m, body axes; ``f_world`` (3) N, world axes, the sum of every
force on the body except gravity; ``moment_arms`` (3, 3) = sum_i p_i F_i^T for
world forces F_i applied at body points p_i, whose torque ``sum_i p_i x (R^T F_i)``
is re-evaluated at every RK4 stage because R turns during the step.  The hot loop
is compiled with numba: one step is a few microseconds, which is what lets a study
with ten followers run many times faster than real time.
"""

from __future__ import annotations

import numpy as np
from numba import njit

STATE_SIZE = 13
Q, R_POS, OMEGA, VEL = slice(0, 4), slice(4, 7), slice(7, 10), slice(10, 13)


@njit(cache=True)
def _derivative(x, tau_body, f_world, moment_arms, inertia, inertia_inv, mass, g, out):
    w, qx, qy, qz = x[0], x[1], x[2], x[3]
    # R(q), body -> world
    r00 = 1 - 2 * (qy * qy + qz * qz)
    r01 = 2 * (qx * qy - w * qz)
    r02 = 2 * (qx * qz + w * qy)
    r10 = 2 * (qx * qy + w * qz)
    r11 = 1 - 2 * (qx * qx + qz * qz)
    r12 = 2 * (qy * qz - w * qx)
    r20 = 2 * (qx * qz - w * qy)
    r21 = 2 * (qy * qz + w * qx)
    r22 = 1 - 2 * (qx * qx + qy * qy)
    A = moment_arms
    # S = A R; torque_k = eps_kab S_ab
    s01 = A[0, 0] * r01 + A[0, 1] * r11 + A[0, 2] * r21
    s02 = A[0, 0] * r02 + A[0, 1] * r12 + A[0, 2] * r22
    s10 = A[1, 0] * r00 + A[1, 1] * r10 + A[1, 2] * r20
    s12 = A[1, 0] * r02 + A[1, 1] * r12 + A[1, 2] * r22
    s20 = A[2, 0] * r00 + A[2, 1] * r10 + A[2, 2] * r20
    s21 = A[2, 0] * r01 + A[2, 1] * r11 + A[2, 2] * r21
    t0 = tau_body[0] + s12 - s21
    t1 = tau_body[1] + s20 - s02
    t2 = tau_body[2] + s01 - s10
    ox, oy, oz = x[7], x[8], x[9]
    h0 = inertia[0, 0] * ox + inertia[0, 1] * oy + inertia[0, 2] * oz
    h1 = inertia[1, 0] * ox + inertia[1, 1] * oy + inertia[1, 2] * oz
    h2 = inertia[2, 0] * ox + inertia[2, 1] * oy + inertia[2, 2] * oz
    # I Omega_dot = -Omega x I Omega + tau
    m0 = t0 - (oy * h2 - oz * h1)
    m1 = t1 - (oz * h0 - ox * h2)
    m2 = t2 - (ox * h1 - oy * h0)
    out[7] = inertia_inv[0, 0] * m0 + inertia_inv[0, 1] * m1 + inertia_inv[0, 2] * m2
    out[8] = inertia_inv[1, 0] * m0 + inertia_inv[1, 1] * m1 + inertia_inv[1, 2] * m2
    out[9] = inertia_inv[2, 0] * m0 + inertia_inv[2, 1] * m1 + inertia_inv[2, 2] * m2
    out[10] = f_world[0] / mass
    out[11] = f_world[1] / mass
    out[12] = f_world[2] / mass + g
    # q_dot = q * (0, Omega) / 2
    out[0] = 0.5 * (-qx * ox - qy * oy - qz * oz)
    out[1] = 0.5 * (w * ox + qy * oz - qz * oy)
    out[2] = 0.5 * (w * oy - qx * oz + qz * ox)
    out[3] = 0.5 * (w * oz + qx * oy - qy * ox)
    out[4] = x[10]
    out[5] = x[11]
    out[6] = x[12]


@njit(cache=True)
def rk4_step(x, tau_body, f_world, moment_arms, inertia, inertia_inv, mass, g, dt, n_steps, accel_out):
    """Advance ``x`` by ``n_steps`` RK4 steps of ``dt`` with the inputs held; returns the
    new state and writes the accelerations [Omega_dot; v_dot] (6) at the end state
    (with the same inputs: what an ideal IMU reads just before the next command)."""
    n = x.shape[0]
    k1 = np.empty(n)
    k2 = np.empty(n)
    k3 = np.empty(n)
    k4 = np.empty(n)
    tmp = np.empty(n)
    y = x.copy()
    for _ in range(n_steps):
        _derivative(y, tau_body, f_world, moment_arms, inertia, inertia_inv, mass, g, k1)
        for i in range(n):
            tmp[i] = y[i] + 0.5 * dt * k1[i]
        _derivative(tmp, tau_body, f_world, moment_arms, inertia, inertia_inv, mass, g, k2)
        for i in range(n):
            tmp[i] = y[i] + 0.5 * dt * k2[i]
        _derivative(tmp, tau_body, f_world, moment_arms, inertia, inertia_inv, mass, g, k3)
        for i in range(n):
            tmp[i] = y[i] + dt * k3[i]
        _derivative(tmp, tau_body, f_world, moment_arms, inertia, inertia_inv, mass, g, k4)
        for i in range(n):
            y[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        qn = np.sqrt(y[0] * y[0] + y[1] * y[1] + y[2] * y[2] + y[3] * y[3])
        for i in range(4):
            y[i] /= qn
    _derivative(y, tau_body, f_world, moment_arms, inertia, inertia_inv, mass, g, k1)
    for i in range(6):
        accel_out[i] = k1[7 + i]
    return y


def derivative(x, tau_body, f_world, moment_arms, inertia, mass, g):
    """The continuous-time right-hand side (for tests and reference integrators)."""
    out = np.empty(STATE_SIZE)
    _derivative(
        np.asarray(x, float),
        np.asarray(tau_body, float),
        np.asarray(f_world, float),
        np.asarray(moment_arms, float),
        np.asarray(inertia, float),
        np.linalg.inv(inertia),
        float(mass),
        float(g),
        out,
    )
    return out


def warm_up() -> None:
    """Compile (or load from numba's cache) the integrator, so timing excludes it."""
    x = np.zeros(STATE_SIZE)
    x[0] = 1.0
    z3, eye = np.zeros(3), np.eye(3)
    rk4_step(x, z3, z3, np.zeros((3, 3)), eye, eye, 1.0, 9.81, 1e-3, 1, np.zeros(6))
