"""The chapter 5-6 lockstep study's closed loop in one compiled function (``towing_loop``), for
``mission.towing_study.run_towing_study``: UAV leaders (chapter 5) or the winch leader (chapter 6), MRP followers.

It runs the same operations in the same order as the study's step-by-step Python loop, through the laws' own
kernels (``agents.laws.towing.cable_commands_kernel``, ``agents.laws.winch.winch_command_kernel``, the observers'
step kernels of ``agents.laws.consensus``) and the physics' (``sim_bridge.physics.towing_kernels``); the loop's
arguments are grouped in tuples (built by ``run_towing_study``):

    rows     (lead_rows, foll_rows) int64: the single cables of the UAV leaders and of the followers
    obs      (family, g1, g2, e1, e2, k_sum, zeta_sum, epsilon): the followers' observer (``TOWING_FAMILIES``)
    cab      (centralized, P, D_lead, M, Z, K, ca_zeta, ca_K, ca_zeta_sum, ca_k_sum, ca_D, ca_pc, ca_P, ca_inertia,
             ca_m, ca_l, ca_scal): the cable law's constants (``CableAgents.kernel_constants``) and the leaders'
    winch    (has_winch, p_l, p_o, gains, ikp_index (N,), l_des, t_des, dirs_des, offset, R_l_des): the winch
             leader's body and gains and the IKP solutions (one row per distinct reference, ``ikp_index`` per step)
    phys     (n_sub, dt, p_o, m_u, l_c, mats, scal, rigid, has_leader, p_wl, p_wo, proj_tol, proj_iter)
    outs     the recorded series (see ``run_towing_study``)
"""

from __future__ import annotations

import numpy as np
from numba import njit

from agents.laws import consensus, wrench
from agents.laws import towing as agents_towing
from agents.laws import winch as agents_winch
from agents.laws.consensus import mrp_acceleration_step_kernel, mrp_velocity_rk4
from agents.laws.towing import cable_commands_kernel
from agents.laws.winch import winch_command_kernel
from agents.laws.wrench import attachment_forces_kernel
from mission import lockstep
from mission.lockstep import flush_if_kernels_changed, measure_into
from sim_bridge.physics import towing_kernels
from sim_bridge.physics.towing_kernels import towing_rk4_step

TOWING_FAMILIES = {"mrp_acceleration": 0, "mrp_velocity": 2}  # estimate6 and rate6 without a conversion

# The helpers are not cached on their own: numba would key each by this file's time stamp only and keep a copy of
# the laws' kernels they call as they were compiled (``flush_if_kernels_changed`` guards ``towing_loop``, whose
# cache holds them compiled in); without a cache they are compiled afresh whenever ``towing_loop`` is.
_jit = njit(error_model="numpy")


@_jit
def _mrp_matrices(sigma, Xi, Xi_inv):
    """Xi(sigma) (A-27) and its inverse 16 Xi^T / (1 + s.s)^2, in place."""
    sx, sy, sz = sigma[0], sigma[1], sigma[2]
    ss = sx * sx + sy * sy + sz * sz
    d = 1.0 - ss
    Xi[0, 0] = 0.25 * (d + 2 * sx * sx)
    Xi[0, 1] = 0.25 * (2 * (sx * sy - sz))
    Xi[0, 2] = 0.25 * (2 * (sx * sz + sy))
    Xi[1, 0] = 0.25 * (2 * (sx * sy + sz))
    Xi[1, 1] = 0.25 * (d + 2 * sy * sy)
    Xi[1, 2] = 0.25 * (2 * (sy * sz - sx))
    Xi[2, 0] = 0.25 * (2 * (sx * sz - sy))
    Xi[2, 1] = 0.25 * (2 * (sy * sz + sx))
    Xi[2, 2] = 0.25 * (d + 2 * sz * sz)
    c = 16.0 / (1.0 + ss) ** 2
    for a in range(3):
        for b in range(3):
            Xi_inv[a, b] = c * Xi[b, a]


@_jit
def _observe(obs, est, new_est, Xi, Xi_inv, nu, accel, dt_c):
    """One step of the followers' observers (``obs``: see the module docstring), ``est`` in place."""
    family, g1, g2, e1, e2, k_sum, zeta_sum, epsilon = obs
    if family == 0:
        mrp_acceleration_step_kernel(est, g1, k_sum, zeta_sum, epsilon, Xi, Xi_inv, nu, accel, dt_c, new_est)
        est[:] = new_est
    else:
        est[:] = mrp_velocity_rk4(est, Xi, nu, g1, g2, k_sum, zeta_sum, e1, e2, dt_c)


@_jit
def _cable_rows(rows, family, est, e_l, nu, e_rows, rate_rows):
    """The tracking errors and rates each single cable's law reads: the true ones (UAV leaders), the estimates
    (followers)."""
    lead_rows, foll_rows = rows
    for i in range(lead_rows.shape[0]):
        for j in range(6):
            e_rows[lead_rows[i], j] = e_l[j]
            rate_rows[lead_rows[i], j] = nu[j]
    for i in range(foll_rows.shape[0]):
        for j in range(6):
            e_rows[foll_rows[i], j] = est[i, 6 + j] if family == 2 else est[i, j]
            rate_rows[foll_rows[i], j] = est[i, j] if family == 2 else nu[j]


@_jit
def _cable_commands(k, x, cab, R, sigma, nu, accel, accel_prev, dt_c, e_rows, rate_rows, nd, ndd, out, L, o_err):
    """Every single cable's law (Theorem 5-1.1 centralised or Prop 5-2.1) into ``out`` (10, n_c, 3)
    (``cable_commands_kernel``'s rows: 6 the cable direction, 3 its reference, 9 the UAV force) and the
    direction errors (deg) into ``o_err[k]``."""
    centralized = cab[0]
    n_c = e_rows.shape[0]
    n_uav = n_c
    if centralized:  # Theorem 5-1.1: the true acceleration and its rate from the last two steps
        for i in range(n_c):
            for j in range(6):
                nd[i, j] = accel[j]
                ndd[i, j] = (accel[j] - accel_prev[j]) / dt_c if k > 1 else 0.0
    uav_pos = x[13 : 13 + 3 * n_uav].reshape((n_uav, 3)).copy()
    uav_vel = x[13 + 3 * n_uav : 13 + 6 * n_uav].reshape((n_uav, 3)).copy()
    (_, _, _, _, _, _, zeta, K, zeta_sum, k_sum, D, pc, P, inertia, m, l_c, scal) = cab
    cable_commands_kernel(R, sigma, nu, x[4:7].copy(), e_rows, rate_rows, uav_pos, uav_vel, not centralized, nd,
                          ndd, zeta, K, zeta_sum, k_sum, D, pc, P, inertia, m, l_c, scal, out, L)  # fmt: skip
    for i in range(n_c):
        cs = out[6, i, 0] * out[3, i, 0] + out[6, i, 1] * out[3, i, 1] + out[6, i, 2] * out[3, i, 2]
        o_err[k, i] = np.degrees(np.arccos(min(max(cs, -1.0), 1.0)))


@_jit
def _body_torque(R, p, f_world, out):
    """out[0:3] = p x (R^T f): the torque (body) of a world force ``f_world`` at the body point ``p``."""
    fbody = R.T @ f_world
    out[0] = p[1] * fbody[2] - p[2] * fbody[1]
    out[1] = p[2] * fbody[0] - p[0] * fbody[2]
    out[2] = p[0] * fbody[1] - p[1] * fbody[0]


@_jit
def _uav_leaders_effort(k, lead_rows, cab, R, nu, e_l, Xi, tension, out, o_lw, o_lfb, o_luf):
    """The UAV leaders' effort: their cables' wrench on the payload and its feedback share (2-3 with the leaders'
    gains, through the distribution 4-1), and their UAV forces."""
    _, P, D_lead, M, Z, K = cab[0], cab[1], cab[2], cab[3], cab[4], cab[5]
    n_l = lead_rows.shape[0]
    n_c = out.shape[1]
    for i in range(n_l):
        r_ = lead_rows[i]
        for j in range(3):
            o_lw[k, i, 3 + j] = tension[r_] * out[6, r_, j]
            o_luf[k, i, j] = out[9, r_, j]
        _body_torque(R, P[r_], o_lw[k, i, 3:], o_lw[k, i, :3])
    u = np.empty((n_l, 6))
    fb = np.empty((n_l, 6))
    f_fb = np.empty((n_l, 3))
    jt = np.empty(3)
    for a in range(3):
        jt[a] = e_l[0] * Xi[0, a] + e_l[1] * Xi[1, a] + e_l[2] * Xi[2, a]
    for i in range(n_l):
        r_ = lead_rows[i]
        for j in range(3):
            u[i, j] = Z[r_, j] * nu[j] + K[r_, j] * jt[j]
            u[i, 3 + j] = Z[r_, 3 + j] * nu[3 + j] + K[r_, 3 + j] * e_l[3 + j]
        for a in range(6):
            acc = 0.0
            for b in range(6):
                acc += u[i, b] * M[a, b]
            fb[i, a] = -acc
    attachment_forces_kernel(D_lead, R, fb, float(n_c), f_fb)
    for i in range(n_l):
        _body_torque(R, P[lead_rows[i]], f_fb[i], o_lfb[k, i, :3])
        for j in range(3):
            o_lfb[k, i, 3 + j] = f_fb[i, j]


@_jit
def _winch_effort(k, x, lo, R, ref_r, winch, wout, o_lw, o_lfb, o_luf, o_wt, o_wle, o_pose):
    """The winch leader's law (Prop 6-3.1) on its own state ``x[lo:lo+13]`` and the payload's; ``wout`` (8, 3)
    as ``winch_command_kernel`` fills it (row 0 the body force, 1 the torque, 2 the commanded tensions)."""
    _, p_l, p_o, gains, ikp_index, l_des, t_des, dirs_des, offset, R_l_des = winch
    m = ikp_index[k]
    r_l_des = ref_r[k] - offset[m]
    winch_command_kernel(R, x[4:7].copy(), x[7:10].copy(), x[10:13].copy(), x[lo : lo + 13].copy(), p_l, p_o,
                         l_des[m], t_des[m], dirs_des[m], r_l_des, R_l_des[m], gains, wout)  # fmt: skip
    for j in range(3):
        o_lw[k, 0, j] = wout[3, j]
        o_lw[k, 0, 3 + j] = wout[4, j]
        o_lfb[k, 0, j] = wout[5, j]
        o_lfb[k, 0, 3 + j] = wout[6, j]
        o_luf[k, 0, j] = wout[0, j]
        o_wt[k, j] = max(wout[2, j], 0.0)
        o_wle[k, j] = wout[7, j]
    for j in range(7):
        o_pose[k, j] = x[lo + j]


@njit(cache=True, error_model="numpy")
def towing_loop(k0, k1, x, accel, accel_prev, tension, q_prev, est, ref_sigma, ref_r, dt_c, rows, obs, cab, winch,
                phys, outs):  # fmt: skip
    """Steps k0..k1-1 of ``run_towing_study``'s loop (the same order of operations; see it for the why); state
    carried in ``x``, ``accel``, ``accel_prev``, ``tension``, ``q_prev``, ``est``.  Returns (-1, 0), or
    (k, status) when the physics reported ``status`` (``sim_bridge.physics.towing_kernels``) at k."""
    lead_rows, foll_rows = rows
    family = obs[0]
    has_winch = winch[0]
    n_sub, dt, p_o, m_u, l_c, mats, scal, rigid, has_leader, p_wl, p_wo, proj_tol, proj_iter = phys
    o_state, o_mrp, o_lw, o_lfb, o_le, o_est, o_fc, o_uav_pos, o_uav_force, o_tension, o_err, o_luf = outs[:12]
    o_wt, o_wle, o_pose = outs[12], outs[13], outs[14]
    n_f = foll_rows.shape[0]
    n_c = p_o.shape[0]
    N = o_state.shape[0]
    lo = 13 + 6 * n_c
    q, sigma, R, nu = np.empty(4), np.empty(3), np.empty((3, 3)), np.empty(6)
    Xi, Xi_inv, e_l = np.empty((3, 3)), np.empty((3, 3)), np.empty(6)
    e_rows, rate_rows = np.zeros((n_c, 6)), np.zeros((n_c, 6))
    nd, ndd = np.empty((n_c, 6)), np.empty((n_c, 6))
    out = np.zeros((10, n_c, 3))
    L = np.empty(n_c)
    new_est = np.empty(est.shape)
    wout = np.zeros((8, 3))
    f_l, tau_l, t_w = np.zeros(3), np.zeros(3), np.zeros(3)
    for k in range(k0, k1):
        measure_into(x, q_prev, k == 0, q, R, sigma, nu)  # lockstep.measure, as the chapter 2-4 loop reads it
        _mrp_matrices(sigma, Xi, Xi_inv)
        if k > 0 and n_f > 0:
            _observe(obs, est, new_est, Xi, Xi_inv, nu, accel, dt_c)
        for j in range(3):
            e_l[j] = sigma[j] - ref_sigma[k, j]
            e_l[3 + j] = x[4 + j] - ref_r[k, j]
        if n_c > 0:
            _cable_rows(rows, family, est, e_l, nu, e_rows, rate_rows)
            _cable_commands(k, x, cab, R, sigma, nu, accel, accel_prev, dt_c, e_rows, rate_rows, nd, ndd, out, L,
                            o_err)  # fmt: skip
            if lead_rows.shape[0] > 0:
                _uav_leaders_effort(k, lead_rows, cab, R, nu, e_l, Xi, tension, out, o_lw, o_lfb, o_luf)
        if has_winch:
            _winch_effort(k, x, lo, R, ref_r, winch, wout, o_lw, o_lfb, o_luf, o_wt, o_wle, o_pose)
            f_l[:] = wout[0]
            tau_l[:] = wout[1]
            for j in range(3):
                t_w[j] = max(wout[2, j], 0.0)  # towing.step clips a winch's negative command
        for i in range(n_f):
            for j in range(3):
                o_fc[k, i, j] = tension[foll_rows[i]] * out[6, foll_rows[i], j]
            o_est[k, i] = est[i]
        o_state[k] = x[:13]
        o_mrp[k] = sigma
        o_le[k] = e_l
        o_uav_pos[k] = x[13 : 13 + 3 * n_c].reshape((n_c, 3))
        o_uav_force[k] = out[9]
        o_tension[k] = tension
        if k + 1 < N:
            y, xdot, ten, _, _, status = towing_rk4_step(x, p_o, m_u, l_c, mats, scal, rigid, has_leader, p_wl, p_wo,
                                                         out[9].copy(), f_l, tau_l, t_w, dt, n_sub, proj_tol,
                                                         proj_iter)  # fmt: skip
            if status != 0:
                return k, status
            x[:] = y
            for j in range(6):
                accel_prev[j] = accel[j]
                accel[j] = xdot[7 + j]
            tension[:] = ten
    return -1, 0


flush_if_kernels_changed(towing_loop, (consensus, wrench, agents_towing, agents_winch, towing_kernels, lockstep))
