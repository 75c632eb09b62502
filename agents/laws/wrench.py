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
