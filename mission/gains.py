"""LQ gain design (appendix C-2-1 and section 4-5): ``towline gains SCENARIO``.

Tracking gains.  With every agent's law cancelling the model, the linearised payload
(one axis of 2-7 with all estimates agreed) is the unit double integrator
``e_ddot = u`` (the gains multiply M_o).  The LQ state feedback ``u = -K e - zeta e_dot``
for ``Q = diag(q_e, q_v)``, ``R = r`` gives the centralised gains K_sum and zeta_sum
of Table C-2; the MRP attitude gain is multiplied by 16 (C-2-1), and each agent gets
``1/n`` of them.

Observer gains (4-5).  With the disagreement gone the mean estimation error obeys
(4-20): ``dnu_dot = -(zeta_l + Gamma_nu) dnu - K_l de``, ``de_dot = (1 + Gamma_e) dnu``
(linearised, per axis), the leader's share ``zeta_l = zeta_sum/n``, ``K_l = K_sum/n``.
That is the estimation error of a Luenberger observer of the plant
``x = [nu; e]``, ``A = [[-zeta_l, -K_l], [1, 0]]`` measuring ``nu`` (C = [1, 0]),
with output-injection gain ``L = [Gamma_nu; -Gamma_e]``; the LQ-optimal observer
(the dual Riccati equation, a steady-state Kalman gain) with ``Q_o``, ``R_o`` gives it.

Weights (stated here, chosen to reproduce the thesis' numbers):
    tracking  Q = diag(6.4, 4.94), R = 1   ->  K_sum = 2.53, zeta_sum = 3.16
    observer  Q_o = diag(2.3, 99.8), R_o = 1, n = 11  ->  Gamma_nu = 2.27, Gamma_e = 9.04
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.linalg import solve_continuous_are

from towline.scenario import Scenario

TRACKING_Q = (6.4, 4.94)
TRACKING_R = 1.0
OBSERVER_Q = (2.3, 99.8)
OBSERVER_R = 1.0


@dataclass(frozen=True)
class GainDesign:
    tracking_weights_Q: tuple[float, float]
    tracking_weight_R: float
    k_sum: float
    zeta_sum: float
    tracking_eigenvalues: list[complex]
    mrp_gain_factor: float
    n_agents: int
    per_agent_k_position: float
    per_agent_k_attitude_mrp: float
    per_agent_zeta: float
    observer_weights_Q: tuple[float, float]
    observer_weight_R: float
    gamma_nu: float
    gamma_e: float
    observer_eigenvalues: list[complex]
    scenario_consensus_rates_per_s: dict

    def as_json(self) -> dict:
        d = asdict(self)
        for key in ("tracking_eigenvalues", "observer_eigenvalues"):
            d[key] = [[float(np.real(z)), float(np.imag(z))] for z in d[key]]
        return d


def lq_tracking(q=TRACKING_Q, r=TRACKING_R) -> tuple[float, float, np.ndarray]:
    """LQ state feedback on the unit double integrator; returns K, zeta and A - B K."""
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    P = solve_continuous_are(A, B, np.diag(q), np.array([[r]]))
    Kx = (B.T @ P / r).ravel()  # u = -Kx [e; e_dot]
    return float(Kx[0]), float(Kx[1]), A - B @ Kx[None, :]


def lq_observer(zeta_l: float, k_l: float, q=OBSERVER_Q, r=OBSERVER_R) -> tuple[float, float, np.ndarray]:
    """LQ-optimal output injection for the mean-estimation-error dynamics (4-20);
    returns Gamma_nu, Gamma_e and the error-dynamics matrix A - L C."""
    A = np.array([[-zeta_l, -k_l], [1.0, 0.0]])
    C = np.array([[1.0, 0.0]])
    P = solve_continuous_are(A.T, C.T, np.diag(q), np.array([[r]]))
    L = (P @ C.T / r).ravel()
    return float(L[0]), float(-L[1]), A - L[:, None] @ C


def consensus_rates(sc: Scenario) -> dict:
    """The decay rates (1/s) the scenario's observer gains imply, per the laws as
    implemented: first-order laws decay at Gamma K_sum (2-31: not n_f Gamma K, see
    the erratum), the second-order ones (4-17, 4-29) at the slowest real part of
    their linearised disagreement dynamics."""
    L = sc.law
    k_att = L.k_sum * (L.mrp_gain_factor if L.family != "geometric_acceleration" else 1.0)
    if L.family in ("mrp_acceleration", "geometric_acceleration"):
        return {"attitude": L.gamma_attitude * k_att, "position": L.gamma_position * L.k_sum, "order": 1}
    out = {"order": 2}
    for axis, k in (("attitude", k_att / (16.0 if L.family == "mrp_velocity" else 1.0)), ("position", L.k_sum)):
        A = np.array([[-(L.zeta_sum + L.gamma_nu), -k], [1.0 + L.gamma_e, 0.0]])
        out[axis] = float(-np.max(np.linalg.eigvals(A).real))
    return out


def design(sc: Scenario) -> GainDesign:
    k_sum, zeta_sum, Acl = lq_tracking()
    n = sc.agents.n_agents
    g_nu, g_e, Aobs = lq_observer(zeta_sum / n, k_sum / n)
    return GainDesign(
        tracking_weights_Q=TRACKING_Q,
        tracking_weight_R=TRACKING_R,
        k_sum=k_sum,
        zeta_sum=zeta_sum,
        tracking_eigenvalues=list(np.linalg.eigvals(Acl)),
        mrp_gain_factor=sc.law.mrp_gain_factor,
        n_agents=n,
        per_agent_k_position=k_sum / n,
        per_agent_k_attitude_mrp=16.0 * k_sum / n,
        per_agent_zeta=zeta_sum / n,
        observer_weights_Q=OBSERVER_Q,
        observer_weight_R=OBSERVER_R,
        gamma_nu=g_nu,
        gamma_e=g_e,
        observer_eigenvalues=list(np.linalg.eigvals(Aobs)),
        scenario_consensus_rates_per_s=consensus_rates(sc),
    )


def format_design(d: GainDesign, sc: Scenario) -> str:
    def eig(zs):
        return ", ".join(f"{z.real:.4f}{z.imag:+.4f}j" for z in zs)

    rates = d.scenario_consensus_rates_per_s
    lines = [
        f"LQ gain design for {sc.name} ({d.n_agents} agents)",
        "tracking (unit double integrator, appendix C-2-1):",
        f"  weights Q = diag{d.tracking_weights_Q}, R = {d.tracking_weight_R}",
        f"  K_sum = {d.k_sum:.4f}   zeta_sum = {d.zeta_sum:.4f}   (Table C-2: 2.53, 3.16)",
        f"  closed-loop eigenvalues: {eig(d.tracking_eigenvalues)}",
        f"  per agent (1/{d.n_agents}): K_r = {d.per_agent_k_position:.4f}, k_sigma = 16 x {d.per_agent_k_position:.4f}"
        f" = {d.per_agent_k_attitude_mrp:.4f}, zeta = {d.per_agent_zeta:.4f}",
        "observer (mean estimation error 4-20, LQ / dual Riccati, section 4-5):",
        f"  weights Q_o = diag{d.observer_weights_Q}, R_o = {d.observer_weight_R}",
        f"  Gamma_nu = {d.gamma_nu:.4f}   Gamma_e = {d.gamma_e:.4f}   (section 4-5: 2.27, 9.04)",
        f"  error-dynamics eigenvalues: {eig(d.observer_eigenvalues)}",
        f"this scenario's observer gains ({sc.law.family}) imply consensus rates "
        f"(order {rates['order']}): attitude {rates['attitude']:.3f}/s, position {rates['position']:.3f}/s",
    ]
    return "\n".join(lines)
