"""Wrench laws of chapters 2-4: what each agent asks of the payload.

One signature for the role: ``law(model, meas, inputs, gains, n_agents) -> WrenchCommand``
where ``inputs`` carries the (estimated or true) tracking error and velocity the
law feeds back, stacked over the agents that call it (shape (n, 6)).  A leader
passes its true error (``leader_inputs`` in ``consensus``), a follower its
observer's estimate.  Gains are the diagonal entries, (n, 6) = [attitude; position].

Wrenches are ``[tau (body, N m); F (world, N)]`` at the CoG, as ``nu`` is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray

from towline.measurement import PayloadMeasurement
from towline.payload import (
    PayloadModel,
    coriolis,
    generalized_inverse,
    kinematic_jacobian,
    parameterized_coriolis,
    parameterized_mass,
)

Array = NDArray[np.float64]


@dataclass(frozen=True)
class ControlInputs:
    """What a wrench law feeds back, per agent: ``error6`` (n, 6) and ``rate6`` (n, 6),
    or (6,) when every agent feeds back the same measured rate (it broadcasts).

    pd laws:  error6 = J_o^T e (MRP) or [P_a{E}^V; e_r] (geometric), rate6 = nu (or nu_hat)
    ndi law:  error6 = e (configuration error), rate6 = q_dot (or its estimate)
    """

    error6: Array
    rate6: Array


@dataclass(frozen=True)
class Gains:
    """Diagonal gains per agent, (n, 6) each: damping ``zeta`` and stiffness ``K``."""

    zeta: Array
    K: Array


@dataclass(frozen=True)
class WrenchCommand:
    """``total`` (n, 6) is what the agent applies; ``feedback`` (n, 6) the same without
    the gravity/Coriolis compensation share (the part consensus must supply)."""

    total: Array
    feedback: Array


def compensation_share(model: PayloadModel, meas: PayloadMeasurement, n_agents: int) -> Array:
    """(C_o(nu) + G_o) / n: each agent's even share of the model cancellation (2-3, 2-5, 3-7, 4-1)."""
    return (coriolis(model, meas.nu) + model.gravity_term) / n_agents


def pd_wrench(
    model: PayloadModel, meas: PayloadMeasurement, inputs: ControlInputs, gains: Gains, n_agents: int
) -> WrenchCommand:
    """w = (C + G)/n - M (zeta nu + K J^T e)   (2-3 leader, 2-5 follower, 4-1 with estimates).

    The geometric law (3-7) is the same expression with ``J^T e`` replaced by
    ``[P_a{R_des^T R}^V; r - r_des]``: its ``+ hat(Omega) I Omega / n`` and
    ``- m g b3 / n`` terms are exactly (C + G)/n of (A-33). (3-7 divides by n_f;
    with a leader present the shares must sum to one, so we divide by all agents.)
    """
    M = model.mass_tensor
    fb = -(gains.zeta * inputs.rate6 + gains.K * inputs.error6) @ M.T
    return WrenchCommand(total=fb + compensation_share(model, meas, n_agents), feedback=fb)


def ndi_wrench(
    model: PayloadModel, meas: PayloadMeasurement, inputs: ControlInputs, gains: Gains, n_agents: int
) -> WrenchCommand:
    """NDI wrench (4-23): w = J^T (C_check + G)/n - J^T M_check (zeta q_dot + K e).

    Erratum (DESIGN.md): 4-23 prints ``zeta_l q_dot - K_l e_l``; the reduced dynamics
    4-25 (``q_ddot = -zeta q_dot - K e``) need ``+ K_l e_l``, used here.
    """
    sigma = meas.sigma
    J = kinematic_jacobian(sigma)
    q_dot = J @ meas.nu
    Mc = parameterized_mass(model, sigma)
    comp = J.T @ (parameterized_coriolis(model, sigma, q_dot) + model.gravity_term) / n_agents
    fb = -(gains.zeta * inputs.rate6 + gains.K * inputs.error6) @ (J.T @ Mc).T
    return WrenchCommand(total=fb + comp, feedback=fb)


def attachment_forces(model: PayloadModel, R: Array, wrenches: Array, weights: Array | None = None) -> Array:
    """F_pi = n_f J_pi^dagger w_i (2-26, 4-24): each follower's CoG wrench as a world
    force at its attachment point; (n_f, 6) -> (n_f, 3).  ``weights`` (n_f, 3, 3)
    selects the weighted inverse (2-46); without them the constant body-frame form
    ``PayloadModel.distribution_body`` is used (the same matrix, cheaper)."""
    n = model.attachment_m.shape[0]
    if weights is not None:
        return n * np.einsum("nij,nj->ni", generalized_inverse(R, model.attachment_m, weights), wrenches)
    w_body = np.concatenate([wrenches[:, :3], wrenches[:, 3:] @ R], axis=-1)  # force to body axes: R^T f
    f_body = (model.distribution_body_blocks @ w_body.ravel()).reshape(n, 3)
    return n * f_body @ R.T


# --- compiled forms for the lockstep study's closed loop (mission.study) ----------------------------
# The same expressions as the laws above, for one measurement and every agent of a group, without
# Python in between; tests/test_study_compiled.py checks each against its law to 1e-12.


@njit(cache=True)
def compensation_kernel(inertia, mass, g, nu, n_agents, out):
    """``compensation_share``: (C_o(nu) + G_o) / n into ``out`` (6,); inertia (3, 3) body, kg m^2."""
    ox, oy, oz = nu[0], nu[1], nu[2]
    hx = inertia[0, 0] * ox + inertia[0, 1] * oy + inertia[0, 2] * oz
    hy = inertia[1, 0] * ox + inertia[1, 1] * oy + inertia[1, 2] * oz
    hz = inertia[2, 0] * ox + inertia[2, 1] * oy + inertia[2, 2] * oz
    out[0] = (oy * hz - oz * hy) / n_agents
    out[1] = (oz * hx - ox * hz) / n_agents
    out[2] = (ox * hy - oy * hx) / n_agents
    out[3] = 0.0
    out[4] = 0.0
    out[5] = (-mass * g) / n_agents


@njit(cache=True)
def gain_feedback_kernel(A, zeta, K, error6, rate6, comp, total, feedback):
    """``pd_wrench`` / ``ndi_wrench`` for every row: feedback_i = -A (zeta_i rate_i + K_i error_i), total_i =
    feedback_i + comp. ``A`` (6, 6) is M_o (pd) or J^T M_check (ndi); rows (n, 6); ``rate6`` (n, 6), or (1, 6)
    when every row feeds back the same measured rate."""
    n = error6.shape[0]
    u = np.empty(6)
    for i in range(n):
        ri = i if rate6.shape[0] == n else 0
        for j in range(6):
            u[j] = zeta[i, j] * rate6[ri, j] + K[i, j] * error6[i, j]
        for a in range(6):
            acc = 0.0
            for b in range(6):
                acc += u[b] * A[a, b]
            feedback[i, a] = -acc
            total[i, a] = -acc + comp[a]


@njit(cache=True)
def ndi_matrices_kernel(inertia, mass, g, sigma, Xi, nu, n_agents, A, comp):
    """``ndi_wrench``'s model terms (4-23): ``A`` = J^T M_check (6, 6) and ``comp`` = J^T (C_check + G)/n (6,),
    with M_check = J^-T M J^-1 (A-36) and C_check = J^-T (C(nu') - M J^-1 J_dot nu'), nu' = J^-1 J nu."""
    ss = sigma[0] * sigma[0] + sigma[1] * sigma[1] + sigma[2] * sigma[2]
    c = 16.0 / (1.0 + ss) ** 2
    J = np.zeros((6, 6))
    Ji = np.zeros((6, 6))
    M = np.zeros((6, 6))
    for a in range(3):
        for b in range(3):
            J[a, b] = Xi[a, b]
            Ji[a, b] = c * Xi[b, a]
            M[a, b] = inertia[a, b]
        J[3 + a, 3 + a] = 1.0
        Ji[3 + a, 3 + a] = 1.0
        M[3 + a, 3 + a] = mass
    q_dot = J @ nu
    Mc = Ji.T @ M @ Ji
    A[:, :] = J.T @ Mc
    nu2 = Ji @ q_dot
    sd = q_dot[:3]
    d_ss = 2.0 * (sigma[0] * sd[0] + sigma[1] * sd[1] + sigma[2] * sd[2])
    J_dot = np.zeros((6, 6))
    hat_sd = np.array([[0.0, -sd[2], sd[1]], [sd[2], 0.0, -sd[0]], [-sd[1], sd[0], 0.0]])
    for a in range(3):
        for b in range(3):
            J_dot[a, b] = 0.25 * ((-d_ss if a == b else 0.0) + 2.0 * hat_sd[a, b]
                                  + 2.0 * (sd[a] * sigma[b] + sigma[a] * sd[b]))  # fmt: skip
    cor = np.empty(6)
    compensation_kernel(inertia, mass, g, nu2, 1.0, cor)  # C(nu') + G
    inner = cor - M @ (Ji @ (J_dot @ nu2))
    res = J.T @ (Ji.T @ inner)
    for a in range(6):
        comp[a] = res[a] / n_agents


@njit(cache=True)
def attachment_forces_kernel(D, R, wrenches, n, out):
    """``attachment_forces`` without weights: F_i = n R D_i [tau_i; R^T f_i] (2-26), ``D`` rows of the constant
    ``PayloadModel.distribution_body`` (m, 3, 6), ``n`` the number of points it was built for (the model's rows:
    m when every row is given), R (3, 3) body->world, wrenches (m, 6) -> out (m, 3) world."""
    wb = np.empty(6)
    fb = np.empty(3)
    for i in range(D.shape[0]):
        for j in range(3):
            wb[j] = wrenches[i, j]
            wb[3 + j] = R[0, j] * wrenches[i, 3] + R[1, j] * wrenches[i, 4] + R[2, j] * wrenches[i, 5]
        for r in range(3):
            acc = 0.0
            for j in range(6):
                acc += D[i, r, j] * wb[j]
            fb[r] = n * acc
        for r in range(3):
            out[i, r] = fb[0] * R[r, 0] + fb[1] * R[r, 1] + fb[2] * R[r, 2]
