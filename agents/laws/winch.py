"""The chapter 6 single leader: a UAV body towing the payload by three extendable
cables whose tensions it sets (Proposition 6-3.1).

    lambda_i = k_p (|rho_i| - l_i,des) + lambda_i,des + k_d rho_dot_i . rho_bar_i      (6-14)
    F_l = -(m_l + m_o) g b3 - beta v_l - K (r_l - r_l,des)                             (6-15)
    tau_l = sum hat(p_i^l) R_l^T rho_bar_i,des lambda_i,des - zeta Omega_l
            - k P_a{R_l,des^T R_l}^V                      (6-16, geometric)
          or  ... - k Xi(sigma_l)^T (sigma_l - sigma_l,des)    (B-95, MRPs)

with rho_i = (r_l + R_l p_i^l) - (r_o + R_o p_i^o) (6-1) and the references of (6-11)
from the IKP (Proposition 6-2.1, ``agents.laws.ikp``).  6-16 prints ``p_bar``; by its
proof (B-90) it is ``hat(p_i^l)``.  With followers (6-4, 6-5): the payload mass in the
IKP and in 6-15 is divided by the number of agents, every Table 6-1 gain too except the
leader body damping (zeta, beta), and the external payload damping (6-13) is removed.
A winch cannot push: negative tensions are clipped by the physics and reported.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from agents.laws.consensus import Reference
from agents.laws.ikp import IkpGeometry, IkpSolution, leader_reference, solve_ikp
from towline.attitude import antisym_vee, cross, dcm_to_mrp, mrp_kinematics, quat_to_dcm
from towline.measurement import PayloadMeasurement
from towline.payload import E3
from towline.scenario import Scenario, ScenarioError
from towline.winch_geometry import LeaderBodySpec, leader_body_from_scenario, winch_geometry

Array = NDArray[np.float64]


class WinchCommand(NamedTuple):
    force_N: Array  # (3,) on the leader body, world (without gravity: the physics adds it)
    torque_Nm: Array  # (3,) leader body axes
    tension_N: Array  # (3,) commanded winch tensions (may be negative: clipped by the winch)
    payload_wrench: Array  # (6,) [torque body; force world] the (clipped) winch cables apply at the CoG
    payload_feedback_wrench: Array  # (6,) the same minus the IKP's static share
    length_error_m: Array  # (3,) |rho_i| - l_i,des


@dataclass
class WinchLeaderLaw:
    """Gains (already divided by the number of agents where 6-5 says so), the body, and
    the IKP solutions per reference (solved once per reference change)."""

    body: LeaderBodySpec
    geometry: IkpGeometry
    dz_m: float
    k_p: float
    k_d: float
    K: float
    k: float
    zeta: float
    beta: float
    payload_damping: float
    torque_law: str
    payload_mass_share_kg: float
    gravity_m_s2: float
    tol: float
    source: str
    _cache: dict = field(default_factory=dict, repr=False)

    def ikp(self, R_o_des: Array) -> IkpSolution:
        key = tuple(np.round(R_o_des, 12).ravel())
        if key not in self._cache:
            sol = solve_ikp(self.geometry, R_o_des, self.dz_m, tol=self.tol)
            if not sol.converged:
                problem = f"the IKP (Prop 6-2.1) has no usable solution: {sol.message}"
                raise ScenarioError(self.source, "reference", problem)
            self._cache[key] = sol
        return self._cache[key]

    def initial_state(self, v0: Array) -> Array:
        """Leader pose over the payload at rest at the identity attitude (the IKP at 0 deg),
        moving with the payload's initial velocity: [q, r, Omega, v] (13,)."""
        sol = self.ikp(np.eye(3))
        r_l, _ = leader_reference(sol, np.zeros(3))
        psi = sol.leader_yaw_rad
        return np.concatenate([[np.cos(psi / 2), 0.0, 0.0, np.sin(psi / 2)], r_l, np.zeros(3), v0])

    def command(self, st, meas: PayloadMeasurement, ref: Reference) -> WinchCommand:
        """``st``: the leader's own state (``towing.unpack`` fields leader_q/r/omega/v) —
        what its autopilot knows — and the payload measurement."""
        sol = self.ikp(ref.R)
        r_l_des, R_l_des = leader_reference(sol, ref.r)
        R_l = quat_to_dcm(st.leader_q)
        p_l, p_o = self.body.attach_leader_m, self.body.attach_payload_m
        R_o = meas.R
        rho_bar, L, L_dot = winch_geometry(self.body, R_o, meas.position_m, meas.omega_rad_s, meas.velocity_m_s,
                                           R_l, st.leader_r, st.leader_omega, st.leader_v)  # fmt: skip
        lam = self.k_p * (L - sol.cable_lengths_m) + sol.tensions_N + self.k_d * L_dot
        g = self.gravity_m_s2
        force = -(self.body.mass_kg + self.payload_mass_share_kg) * g * E3 - self.beta * st.leader_v
        force = force - self.K * (st.leader_r - r_l_des)
        static = np.sum(cross(p_l, (sol.cable_dirs * sol.tensions_N[:, None]) @ R_l), axis=0)
        if self.torque_law == "geometric":
            att = antisym_vee(R_l_des.T @ R_l)
        else:
            s, s_des = dcm_to_mrp(R_l), dcm_to_mrp(R_l_des)
            att = mrp_kinematics(s).T @ (s - s_des)
        torque = static - self.zeta * st.leader_omega - self.k * att
        lam_applied = np.maximum(lam, 0.0)
        f_cab = rho_bar * lam_applied[:, None]
        f_des = sol.cable_dirs * sol.tensions_N[:, None]
        wrench = np.concatenate([cross(p_o, f_cab @ R_o).sum(0), f_cab.sum(0)])
        fb = f_cab - f_des
        feedback = np.concatenate([cross(p_o, fb @ R_o).sum(0), fb.sum(0)])
        return WinchCommand(force, torque, lam, wrench, feedback, L - sol.cable_lengths_m)

    @property
    def kernel_gains(self) -> Array:
        """The gains as ``winch_command_kernel`` takes them: (8,) [k_p, k_d, K, k, zeta, beta,
        m_l + the payload share (kg), g (m/s^2)]."""
        m = self.body.mass_kg + self.payload_mass_share_kg
        return np.array([self.k_p, self.k_d, self.K, self.k, self.zeta, self.beta, m, self.gravity_m_s2])


WINCH_KERNEL_ROWS = ("force_N", "torque_Nm", "tension_N", "payload_torque", "payload_force", "feedback_torque",
                     "feedback_force", "length_error_m")  # fmt: skip


@njit(cache=True, error_model="numpy")
def winch_command_kernel(R_o, r_o, omega_o, v_o, x_l, p_l, p_o, l_des, t_des, dirs_des, r_l_des, R_l_des, gains, out):
    """``WinchLeaderLaw.command`` (6-14, 6-15, 6-16 geometric) compiled, for the lockstep study's loop; a test holds
    the two equal (1e-12) on the same inputs.  Payload: ``R_o`` (3, 3) body -> world, ``r_o`` m world, ``omega_o``
    rad/s body, ``v_o`` m/s world; the leader's own state ``x_l`` (13,) [q w x y z, r, Omega body, v]; the body's
    cable points ``p_l``, ``p_o`` (3, 3) (``LeaderBodySpec``); the IKP solution of the reference: lengths
    ``l_des`` (3,) m, tensions ``t_des`` (3,) N, directions ``dirs_des`` (3, 3) rows, world; ``r_l_des`` (3,),
    ``R_l_des`` (3, 3) (``leader_reference``); ``gains`` (``kernel_gains``).  Writes ``out`` (8, 3), the rows
    named by ``WINCH_KERNEL_ROWS``: WinchCommand's fields, its wrenches split in torque (body) and force (world)."""
    k_p, k_d, K, k, zeta, beta, m, g = gains[0], gains[1], gains[2], gains[3], gains[4], gains[5], gains[6], gains[7]
    w, qx, qy, qz = x_l[0], x_l[1], x_l[2], x_l[3]
    R_l = np.array([[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - w * qz), 2 * (qx * qz + w * qy)],
                    [2 * (qx * qy + w * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - w * qx)],
                    [2 * (qx * qz - w * qy), 2 * (qy * qz + w * qx), 1 - 2 * (qx * qx + qy * qy)]])  # fmt: skip
    r_l, om_l, v_l = x_l[4:7], x_l[7:10], x_l[10:13]
    wo, wl = R_o @ omega_o, R_l @ om_l  # the bodies' rates in world axes (winch_geometry)
    out[:] = 0.0
    static = np.zeros(3)
    for j in range(3):
        po_w, pl_w = R_o @ p_o[j], R_l @ p_l[j]
        rho = (r_l + pl_w) - (r_o + po_w)  # 6-1
        L = np.sqrt(rho[0] * rho[0] + rho[1] * rho[1] + rho[2] * rho[2])
        rho_bar = rho / max(L, 1e-12)
        rho_dot = (v_l + np.cross(wl, pl_w)) - (v_o + np.cross(wo, po_w))
        lam = k_p * (L - l_des[j]) + t_des[j] + k_d * (rho_dot[0] * rho_bar[0] + rho_dot[1] * rho_bar[1]
                                                       + rho_dot[2] * rho_bar[2])  # 6-14  # fmt: skip
        out[2, j] = lam
        out[7, j] = L - l_des[j]
        f_cab = rho_bar * max(lam, 0.0)  # a winch cannot push
        f_des = dirs_des[j] * t_des[j]
        static += np.cross(p_l[j], R_l.T @ f_des)
        out[3] += np.cross(p_o[j], R_o.T @ f_cab)
        out[4] += f_cab
        out[5] += np.cross(p_o[j], R_o.T @ (f_cab - f_des))
        out[6] += f_cab - f_des
    out[0] = -beta * v_l - K * (r_l - r_l_des)  # 6-15
    out[0, 2] -= m * g
    A = R_l_des.T @ R_l  # 6-16, geometric: P_a{R_l,des^T R_l}^V
    att = 0.5 * np.array([A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1]])
    out[1] = static - zeta * om_l - k * att


class LeaderBodyState(NamedTuple):
    """The leader's own state as its autopilot reports it (the ``towing.unpack`` field names):
    ``leader_q`` (4,) body FRD -> NED, ``leader_r`` (3,) m world, ``leader_omega`` (3,) rad/s body,
    ``leader_v`` (3,) m/s world."""

    leader_q: Array
    leader_r: Array
    leader_omega: Array
    leader_v: Array


def hover_command(law: WinchLeaderLaw) -> tuple[Array, WinchCommand]:
    """The airborne start: the leader's state (13,) over the level payload at rest at the origin (the IKP at
    0 deg) and the law's command there (the hover force, the static torque and the IKP tensions), which
    SITL's autopilot holds until the mission starts."""
    x = law.initial_state(np.zeros(3))
    z = np.zeros(3)
    meas = PayloadMeasurement(0.0, z, np.eye(3), z, z, z)
    st = LeaderBodyState(x[:4], x[4:7], x[7:10], x[10:13])
    return x, law.command(st, meas, Reference(z, np.eye(3), z))


def build_winch_leader(sc: Scenario, alone: bool = False) -> WinchLeaderLaw:
    w, p = sc.winch_leader, sc.payload
    n = 1 if alone else sc.agents.n_agents
    body = leader_body_from_scenario(sc)
    share = p.mass_kg / n
    geom = IkpGeometry(body.attach_leader_m, body.attach_payload_m, share, p.gravity_m_s2)
    return WinchLeaderLaw(
        body=body,
        geometry=geom,
        dz_m=w.dz_m,
        k_p=w.k_p / n,
        k_d=w.k_d / n,
        K=w.K / n,
        k=w.k / n,
        zeta=w.zeta,
        beta=w.beta,
        payload_damping=w.payload_damping if n == 1 else 0.0,
        torque_law=w.torque_law,
        payload_mass_share_kg=share,
        gravity_m_s2=p.gravity_m_s2,
        tol=w.ikp_tolerance,
        source=sc.source,
    )
