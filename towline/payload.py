"""The payload rigid body of appendix A-4 and the matrices the laws are built from.

State of the payload (thesis 2-2-1): twist ``nu = [Omega; v]`` with ``Omega`` the
body (FRD) rate in rad/s and ``v`` the world (NED) velocity of the CoG in m/s;
configuration ``q = [sigma; r]`` with ``sigma`` the MRPs of ``R_o`` and ``r`` the
world position of the CoG in m.  A wrench ``w = [tau; F]`` acting at the CoG has
its torque in body axes (N m) and its force in world axes (N), matching ``nu``.
Attachment points ``p_i`` are body-frame vectors from the CoG (C-1).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from towline.attitude import hat, mrp_kinematics, mrp_kinematics_dot, mrp_kinematics_inv

Array = NDArray[np.float64]

GRAVITY_M_S2 = 9.81
E3 = np.array([0.0, 0.0, 1.0])  # b3: NED "down", gravity is +g * E3


@dataclass(frozen=True)
class PayloadModel:
    """Rigid payload parameters. ``inertia_kgm2`` (3, 3) is about the CoG in body axes;
    ``attachment_m`` (n, 3) are the follower attachment points, body frame, from the CoG."""

    mass_kg: float
    inertia_kgm2: Array
    attachment_m: Array
    gravity_m_s2: float = GRAVITY_M_S2

    @cached_property
    def mass_tensor(self) -> Array:
        """M_o = blkdiag(I_o, m_o I) (A-33), (6, 6)."""
        M = np.zeros((6, 6))
        M[:3, :3] = self.inertia_kgm2
        M[3:, 3:] = self.mass_kg * np.eye(3)
        return M

    @cached_property
    def mass_tensor_inv(self) -> Array:
        Mi = np.zeros((6, 6))
        Mi[:3, :3] = np.linalg.inv(self.inertia_kgm2)
        Mi[3:, 3:] = np.eye(3) / self.mass_kg
        return Mi

    @cached_property
    def gravity_term(self) -> Array:
        """G_o = [0; -m_o g b3] (A-33), so that ``M nu_dot = -C - G + sum w``."""
        return np.concatenate([np.zeros(3), -self.mass_kg * self.gravity_m_s2 * E3])

    @cached_property
    def attachment_from_centroid_m(self) -> Array:
        """The attachment points relative to their centroid, body (n, 3), constant (the p^c of 5-5)."""
        return self.attachment_m - self.attachment_m.mean(axis=0)

    @cached_property
    def distribution_body(self) -> Array:
        """The generalized inverse (2-25) in body coordinates, (n, 3, 6), constant.

        ``S = sum_j J_pj^T J_pj = T S_b T^T`` with ``T = blkdiag(I, R)`` and the constant
        ``S_b = [[sum hat(p) hat(p)^T, sum hat(p)], [sum hat(p)^T, n I]]``, hence
        ``J_pi^dagger = R [hat(p_i)^T, I] S_b^-1 blkdiag(I, R^T)``: rotate the wrench's
        force to body axes, apply this matrix, rotate the result back to world axes.
        ``generalized_inverse`` is the direct form; a test checks they agree.
        """
        P = hat(self.attachment_m)  # (n, 3, 3)
        n = P.shape[0]
        Sb = np.zeros((6, 6))
        Sb[:3, :3] = np.einsum("nij,nkj->ik", P, P)
        Sb[:3, 3:] = P.sum(axis=0)
        Sb[3:, :3] = P.sum(axis=0).T
        Sb[3:, 3:] = n * np.eye(3)
        Jb = np.concatenate([np.swapaxes(P, -1, -2), np.broadcast_to(np.eye(3), (n, 3, 3))], axis=-1)  # (n, 3, 6)
        return Jb @ np.linalg.inv(Sb)

    @cached_property
    def distribution_body_blocks(self) -> Array:
        """``distribution_body`` as one block-diagonal (3n, 6n) matrix: a single product
        distributes every follower's wrench at once."""
        D = self.distribution_body
        n = D.shape[0]
        out = np.zeros((3 * n, 6 * n))
        for i in range(n):
            out[3 * i : 3 * i + 3, 6 * i : 6 * i + 6] = D[i]
        return out


def coriolis(model: PayloadModel, nu: Array) -> Array:
    """C_o(nu) = [hat(Omega) I Omega; 0] (A-33); nu (..., 6) -> (..., 6)."""
    Om = nu[..., :3]
    h = Om @ model.inertia_kgm2.T
    if np.ndim(nu) == 1:
        ox, oy, oz = Om.tolist()
        hx, hy, hz = h.tolist()
        return np.array([oy * hz - oz * hy, oz * hx - ox * hz, ox * hy - oy * hx, 0.0, 0.0, 0.0])
    out = np.zeros(np.shape(nu))
    out[..., 0] = Om[..., 1] * h[..., 2] - Om[..., 2] * h[..., 1]
    out[..., 1] = Om[..., 2] * h[..., 0] - Om[..., 0] * h[..., 2]
    out[..., 2] = Om[..., 0] * h[..., 1] - Om[..., 1] * h[..., 0]
    return out


def kinematic_jacobian(sigma: Array) -> Array:
    """J_o(q) = blkdiag(Xi(sigma), I) (A-34); sigma (..., 3) -> (..., 6, 6)."""
    J = np.zeros(np.shape(sigma)[:-1] + (6, 6))
    J[..., :3, :3] = mrp_kinematics(sigma)
    J[..., 3:, 3:] = np.eye(3)
    return J


def kinematic_jacobian_inv(sigma: Array) -> Array:
    """J_o^-1 via (A-29)."""
    J = np.zeros(np.shape(sigma)[:-1] + (6, 6))
    J[..., :3, :3] = mrp_kinematics_inv(sigma)
    J[..., 3:, 3:] = np.eye(3)
    return J


def _block_apply(X: Array, v: Array, transpose: bool) -> Array:
    """[X 0; 0 I] v (or with X^T) for one X (3, 3) and stacked v (..., 6), or stacked X."""
    out = np.array(v, dtype=float, copy=True)
    if X.ndim == 2:
        out[..., :3] = v[..., :3] @ (X if transpose else X.T)
    else:
        out[..., :3] = np.einsum("...ji,...j->...i" if transpose else "...ij,...j->...i", X, v[..., :3])
    return out


def jt_apply(Xi: Array, e: Array) -> Array:
    """J_o(q)^T e for stacked 6-vectors ``e`` (..., 6); ``Xi = mrp_kinematics(sigma)``."""
    return _block_apply(Xi, e, transpose=True)


def j_apply(Xi: Array, nu: Array) -> Array:
    """q_dot = J_o(q) nu (2-2), (..., 6); ``Xi = mrp_kinematics(sigma)``."""
    return _block_apply(Xi, nu, transpose=False)


def jinvt_apply(Xi_inv: Array, x: Array) -> Array:
    """J_o(q)^-T x, (..., 6); ``Xi_inv = mrp_kinematics_inv(sigma)``."""
    return _block_apply(Xi_inv, x, transpose=True)


def adjoint_transpose(R: Array, p: Array) -> Array:
    """J_pi(R)^T = [hat(p_i) R^T; I] (2-24, A-38): world force at p_i -> CoG wrench.

    R (3, 3) body-to-world; p (n, 3) body-frame attachment points -> (n, 6, 3).
    """
    n = p.shape[0]
    out = np.empty((n, 6, 3))
    out[:, :3, :] = hat(p) @ R.T
    out[:, 3:, :] = np.eye(3)
    return out


def generalized_inverse(R: Array, p: Array, weights: Array | None = None) -> Array:
    """J_pi^dagger (2-25), or the weighted form (2-46) with ``weights`` A_i (n, 3, 3).

    Returns (n, 3, 6): ``F_pi = J_pi^dagger w`` distributes a CoG wrench over the
    attachment points so that ``sum_i J_pi^T J_pi^dagger = I_6``.
    """
    JT = adjoint_transpose(R, p)  # (n, 6, 3)
    Jp = np.swapaxes(JT, -1, -2)  # (n, 3, 6)
    AJ = Jp if weights is None else weights @ Jp
    S = np.einsum("nij,njk->ik", JT, AJ)  # sum_j J^T A J, (6, 6)
    return AJ @ np.linalg.inv(S)


def consensus_weights(model: PayloadModel, R: Array, weights: Array | None = None) -> Array:
    """W_i = n_f M^-1 J_pi^T J_pi^dagger M (2-28, 3-64, 4-12), (n, 6, 6)."""
    n = model.attachment_m.shape[0]
    Jdag = generalized_inverse(R, model.attachment_m, weights)
    JT = adjoint_transpose(R, model.attachment_m)
    return n * model.mass_tensor_inv @ (JT @ Jdag) @ model.mass_tensor


def parameterized_mass(model: PayloadModel, sigma: Array) -> Array:
    """M_check(q) = J^-T M J^-1 (A-36), (6, 6)."""
    Ji = kinematic_jacobian_inv(sigma)
    return np.swapaxes(Ji, -1, -2) @ model.mass_tensor @ Ji


def parameterized_coriolis(model: PayloadModel, sigma: Array, q_dot: Array) -> Array:
    """C_check(q_dot, q) of (A-35) derived from (A-32): with nu = J^-1 q_dot,
    ``C_check = J^-T (C(nu) - M J^-1 J_dot nu)``.  The thesis writes the same term
    as ``-J^-T (M J^-1 J_dot + hat(rho)) J^-1 q_dot`` with ``rho = M J^-1 q_dot``
    (A-36); a test checks that the two agree."""
    Ji = kinematic_jacobian_inv(sigma)
    nu = Ji @ q_dot
    J_dot = np.zeros((6, 6))
    J_dot[:3, :3] = mrp_kinematics_dot(sigma, q_dot[:3])
    inner = coriolis(model, nu) - model.mass_tensor @ (Ji @ (J_dot @ nu))
    return Ji.T @ inner


def accel_full(model: PayloadModel, nu: Array, wrench_total: Array) -> Array:
    """nu_dot of the full model (2-2): M^-1 (-C - G + sum w)."""
    return model.mass_tensor_inv @ (-coriolis(model, nu) - model.gravity_term + wrench_total)


def disc_attachment_points(n: int, radius_m: float, cog_offset_m: Array, phase_slots: int | None = None) -> Array:
    """Attachment points of C-1: ``p_i = [l cos th_i, l sin th_i, 0] + b``, ``th_i = 2 pi i / slots``,
    i = 1..n, with ``slots = n + 1`` as in the thesis unless given."""
    slots = n + 1 if phase_slots is None else phase_slots
    th = 2.0 * np.pi * np.arange(1, n + 1) / slots
    pts = np.stack([radius_m * np.cos(th), radius_m * np.sin(th), np.zeros(n)], axis=-1)
    return pts + np.asarray(cog_offset_m, dtype=float)


def rim_points(n: int, radius_m: float, cog_offset_m: Array) -> Array:
    """Chapter 5 layout: n points equally spaced on the rim, slot k at angle 2 pi k / n,
    offset by the CoG offset b as in C-1; (n, 3) body frame from the CoG."""
    th = 2.0 * np.pi * np.arange(n) / n
    return np.stack([radius_m * np.cos(th), radius_m * np.sin(th), np.zeros(n)], axis=-1) + np.asarray(cog_offset_m)
