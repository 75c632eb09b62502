"""The in-process lockstep study runner (``towline study``) for the directly actuated
payload of chapters 2-4.

Each control period (DESIGN.md, conventions): every agent reads the measurement of
the payload at t_k (from the simulated truth; accelerations are those at t_k^-,
under the previous commands, as an IMU sampled just before the new command reads),
advances its own observer over the last period with the agent's own discrete
integrator, computes its wrench; the commands are held (zero-order hold) while the
full rigid-body payload dynamics (not the reduced models) are integrated with RK4
at the physics ``dt``.  The leader applies its wrench at the CoG; followers their
wrench at the CoG (full actuation) or their force at their attachment point.
"""

from __future__ import annotations

import logging
import time

import numpy as np
from numba import njit
from numpy.typing import NDArray

from agents.laws import consensus, wrench
from agents.laws.consensus import (
    geometric_inputs_kernel,
    geometric_step_kernel,
    jt_rows_kernel,
    leader_inputs,
    mrp_acceleration_step_kernel,
    mrp_velocity_rk4,
    ndi_velocity_rk4_kernel,
)
from agents.laws.setup import LawSet, build_laws, initial_guesses, payload_model, reference_at
from agents.laws.wrench import (
    attachment_forces,
    attachment_forces_kernel,
    compensation_kernel,
    gain_feedback_kernel,
    ndi_matrices_kernel,
)
from mission import lockstep
from mission.lockstep import (
    CHUNKS,
    StudyResult,
    flush_if_kernels_changed,
    gain_rows,
    measure,
    measure_into,
    references,
    stack_states,
)
from mission.towing_study import run_towing_study
from sim_bridge.physics import rigid_body
from sim_bridge.physics.rigid_body import rk4_step
from towline.attitude import dcm_to_mrp_batch, quat_to_dcm
from towline.scenario import Scenario

log = logging.getLogger(__name__)
Array = NDArray[np.float64]


def run_study(sc: Scenario, alone: bool = False, progress: bool = True, compiled: bool = True) -> StudyResult:
    """Integrate one scenario; ``alone`` runs the benchmark (the leader(s) with the full gains).

    ``compiled`` (chapters 2-4): the closed loop in one compiled function (``_closed_loop``, built from the
    laws' compiled forms), else step by step in Python through the agents' own per-agent laws, the form
    tests hold the compiled one to."""
    if sc.towed:
        return run_towing_study(sc, alone, progress, compiled)
    if compiled:
        return _run_compiled(sc, alone, progress)
    return _PythonLoop(sc, alone).run(progress)


def initial_payload_state(sc: Scenario) -> Array:
    """The payload's state (13,) at t = 0: level at the origin with the scenario's initial twist (C-2)."""
    p = sc.payload
    x = np.zeros(rigid_body.STATE_SIZE)
    x[0] = 1.0
    x[rigid_body.OMEGA] = p.initial_omega_rad_s
    x[rigid_body.VEL] = p.initial_velocity_m_s
    return x


def _report_progress(sc: Scenario, alone: bool, done: float, t: float, wall0: float) -> None:
    log.info("%s%s: %3.0f%% (%.1f of %.1f s simulated, %.1f s wall)", sc.name, " benchmark" * alone, 100.0 * done, t,
             sc.scenario.duration_s, time.perf_counter() - wall0)  # fmt: skip


class _PythonLoop:
    """``run_study`` step by step in Python: each control period every agent's own law (``build_laws``), then
    the payload's RK4 over the period under the held commands."""

    def __init__(self, sc: Scenario, alone: bool):
        self.sc, self.alone = sc, alone
        self.laws: LawSet = build_laws(sc, alone)
        self.model = payload_model(sc, alone)
        self.dt = sc.rates.physics_dt_s
        self.n_sub = sc.rates.physics_steps_per_control
        self.dt_c = self.dt * self.n_sub
        n = self.n_steps = int(round(sc.scenario.duration_s / self.dt_c)) + 1
        n_l = sc.agents.n_leaders
        self.n_f = n_f = 0 if alone else sc.agents.n_followers
        self.obs = self.laws.observer
        self.force_act = self.laws.follower_actuation == "force"
        self.x = initial_payload_state(sc)
        self.inertia_inv = np.linalg.inv(self.model.inertia_kgm2)
        self.accel = np.zeros(6)
        self.t_s = np.arange(n) * self.dt_c
        self.out = {"state": np.empty((n, rigid_body.STATE_SIZE)), "mrp": np.empty((n, 3)), "ref": np.empty((n, 6)),
                    "lw": np.empty((n, n_l, 6)), "lfb": np.empty((n, n_l, 6)), "le": np.empty((n, 6)),
                    "est": np.empty((n, n_f, 6)), "fc": np.empty((n, n_f, 3 if self.force_act else 6))}  # fmt: skip
        self.needs_accel = self.obs is not None and self.obs.needs_acceleration
        self.meas, self.q_prev = measure(0.0, self.x, self.accel if self.needs_accel else None, None)
        self.est_state = None
        if n_f:
            guess = initial_guesses(sc, self.meas.position_m, self.meas.nu)
            self.est_state = self.obs.init_state(self.meas, guess)
        self.ref_before, self.ref_after = reference_at(sc, 0.0), reference_at(sc, sc.reference.step_time_s)
        self.shaped = sc.reference.shaping != "step"  # a moving reference: evaluated every step (else two constants)
        self.states = []  # observer states per step, converted to estimates in one batch afterwards

    def run(self, progress: bool) -> StudyResult:
        rigid_body.warm_up()  # load the compiled integrator before the clock starts
        wall0 = time.perf_counter()
        next_report = 0.1
        for k in range(self.n_steps):
            self._step(k)
            if progress and (k + 1) / self.n_steps >= next_report:
                _report_progress(self.sc, self.alone, (k + 1) / self.n_steps, self.t_s[k], wall0)
                next_report += 0.1
        o = self.out
        if self.n_f:
            o["est"][:] = self.obs.estimate6(stack_states(self.states))
        return StudyResult(
            scenario=self.sc, alone=self.alone, t_s=self.t_s, state=o["state"], mrp=o["mrp"], ref=o["ref"],
            leader_wrench=o["lw"], leader_feedback=o["lfb"], leader_error6=o["le"], estimates=o["est"],
            follower_command=o["fc"], wall_s=time.perf_counter() - wall0, model=self.model,
        )  # fmt: skip

    def _step(self, k: int) -> None:
        sc, laws, model, o = self.sc, self.laws, self.model, self.out
        t = self.t_s[k]
        if k:
            self.meas, self.q_prev = measure(t, self.x, self.accel if self.needs_accel else None, self.q_prev)
            if self.n_f:
                self.est_state = self.obs.step(self.est_state, self.meas, self.dt_c)
        meas = self.meas
        if self.shaped:
            ref = reference_at(sc, t)
        else:
            ref = self.ref_after if t >= sc.reference.step_time_s else self.ref_before
        l_in, e_l = leader_inputs(laws.family, meas, ref)
        lw = laws.wrench(model, meas, l_in, laws.leader_gains, laws.n_agents)
        tau = lw.total[:, :3].sum(axis=0)
        force = lw.total[:, 3:].sum(axis=0)
        arms = np.zeros((3, 3))
        if self.n_f:
            f_in = self.obs.control_inputs(self.est_state, meas)
            fw = laws.wrench(model, meas, f_in, laws.follower_gains, laws.n_agents).total
            if self.force_act:
                F = attachment_forces(model, meas.R, fw)
                force = force + F.sum(axis=0)
                arms = model.attachment_m.T @ F
                o["fc"][k] = F
            else:
                tau = tau + fw[:, :3].sum(axis=0)
                force = force + fw[:, 3:].sum(axis=0)
                o["fc"][k] = fw
            self.states.append(self.est_state)
        o["state"][k] = self.x
        o["mrp"][k] = meas.sigma
        o["ref"][k, :3] = ref.sigma
        o["ref"][k, 3:] = ref.r
        o["lw"][k] = lw.total
        o["lfb"][k] = lw.feedback
        o["le"][k] = e_l[0]
        if k + 1 < self.n_steps:
            self.x = rigid_body.rk4_step(self.x, tau, force, arms, model.inertia_kgm2, self.inertia_inv, model.mass_kg,
                                         model.gravity_m_s2, self.dt, self.n_sub, self.accel)  # fmt: skip
            if k % 100 == 0 and not np.all(np.isfinite(self.x)):
                raise FloatingPointError(f"{sc.name}: the payload state diverged at t = {t:.3f} s")


# --- the compiled closed loop (chapters 2-4) ----------------------------------------------------------

FAMILY_CODES = {"mrp_acceleration": 0, "geometric_acceleration": 1, "mrp_velocity": 2, "ndi_velocity": 3}


@njit(cache=True)
def _kinematics(sigma, nu, Xi, Xi_inv, q_dot):
    """The MRP kinematics at ``sigma``: Xi (A-9, ``towline.attitude.mrp_kinematics``), its inverse
    ``16 / (1 + s^2)^2 Xi^T``, and ``q_dot = (Xi omega, v)`` from the twist ``nu``, written into the arrays."""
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
    for a in range(3):
        q_dot[a] = Xi[a, 0] * nu[0] + Xi[a, 1] * nu[1] + Xi[a, 2] * nu[2]
        q_dot[3 + a] = nu[3 + a]


@njit(cache=True)
def _observers_step(family, est, E, g1, g2, e1, e2, k_sum, zeta_sum, gamma_R, k_sum_R, epsilon, Xi, Xi_inv, nu,
                    nu_dot, q_dot, dt_c, new_est, E_new, er_new):  # fmt: skip
    """Every follower's observer over one control period, by family (``_closed_loop``'s codes), in place."""
    if family == 0:
        mrp_acceleration_step_kernel(est, g1, k_sum, zeta_sum, epsilon, Xi, Xi_inv, nu, nu_dot, dt_c, new_est)
        est[:] = new_est
    elif family == 1:
        geometric_step_kernel(E, est, gamma_R, k_sum_R, zeta_sum[:3], g1[:, :3], k_sum[3:],
                              zeta_sum[3:], nu, nu_dot, dt_c, E_new, er_new)  # fmt: skip
        E[:] = E_new
        est[:] = er_new
    elif family == 2:
        est[:] = mrp_velocity_rk4(est, Xi, nu, g1, g2, k_sum, zeta_sum, e1, e2, dt_c)
    else:
        est[:] = ndi_velocity_rk4_kernel(est, g1, g2, k_sum, zeta_sum, q_dot, dt_c)


@njit(cache=True)
def _leader_error(family, k, x, sigma, R, Xi, ref_sigma, ref_R, ref_r, A, l_err, out_le):
    """The leader's true error at step k in its family's coordinates (``consensus.leader_inputs``) into ``l_err``
    (1, 6) and ``out_le[k]`` (the geometric family's attitude part after the loop, in one batch; ``A`` is
    scratch)."""
    for j in range(3):
        l_err[0, 3 + j] = x[4 + j] - ref_r[k, j]
        out_le[k, 3 + j] = l_err[0, 3 + j]
    if family == 1:
        for a in range(3):  # E_l = R_des^T R; its MRPs (e_l) are added after the loop, in one batch
            for b in range(3):
                A[a, b] = ref_R[k, 0, a] * R[0, b] + ref_R[k, 1, a] * R[1, b] + ref_R[k, 2, a] * R[2, b]
        l_err[0, 0] = 0.5 * (A[2, 1] - A[1, 2])
        l_err[0, 1] = 0.5 * (A[0, 2] - A[2, 0])
        l_err[0, 2] = 0.5 * (A[1, 0] - A[0, 1])
    else:
        for j in range(3):
            l_err[0, j] = sigma[j] - ref_sigma[k, j]
            out_le[k, j] = l_err[0, j]
        if family != 3:
            jt_rows_kernel(Xi, out_le[k : k + 1], l_err)


@njit(cache=True)
def _followers(family, force_act, A, fz, fK, est, E, Xi, nu, comp, D, R, P, f_err, f_tot, f_fb, F, tau, force, arms,
               out_fc_k):  # fmt: skip
    """The followers' wrenches from their estimates (2-17 with their own inputs), added to ``tau``, ``force``
    (and, force-actuated, their attachment forces' ``arms``) after the leaders'; their commands into ``out_fc_k``."""
    n_f = fz.shape[0]
    if family == 0:
        jt_rows_kernel(Xi, est, f_err)
        gain_feedback_kernel(A, fz, fK, f_err, nu.reshape((1, 6)), comp, f_tot, f_fb)
    elif family == 1:
        geometric_inputs_kernel(E, est, f_err)
        gain_feedback_kernel(A, fz, fK, f_err, nu.reshape((1, 6)), comp, f_tot, f_fb)
    elif family == 2:
        jt_rows_kernel(Xi, est[:, 6:], f_err)
        gain_feedback_kernel(A, fz, fK, f_err, est[:, :6], comp, f_tot, f_fb)
    else:
        gain_feedback_kernel(A, fz, fK, est[:, 6:], est[:, :6], comp, f_tot, f_fb)
    if force_act:
        attachment_forces_kernel(D, R, f_tot, float(n_f), F)
        for j in range(3):  # the followers' sum, then added: the Python loop's association
            acc = 0.0
            for i in range(n_f):
                acc += F[i, j]
            force[j] += acc
        for a in range(3):
            for b in range(3):
                for i in range(n_f):
                    arms[a, b] += P[i, a] * F[i, b]
        out_fc_k[:] = F
    else:
        for j in range(3):
            acc_t = 0.0
            acc_f = 0.0
            for i in range(n_f):
                acc_t += f_tot[i, j]
                acc_f += f_tot[i, 3 + j]
            tau[j] += acc_t
            force[j] += acc_f
        out_fc_k[:] = f_tot


@njit(cache=True)
def _closed_loop(k0, k1, family, force_act, n_sub, dt, dt_c, x, accel, q_prev, est, E,
                 ref_sigma, ref_R, ref_r, inertia, inertia_inv, mass, g, M, n_agents,
                 lz, lK, fz, fK, D, P, g1, g2, e1, e2, k_sum, zeta_sum, gamma_R, k_sum_R, epsilon,
                 out_state, out_mrp, out_lw, out_lfb, out_le, out_fc, out_est, out_E):  # fmt: skip
    """Steps k0..k1-1 of ``run_study``'s loop (the same order of operations, see it for the why), the state
    carried in ``x`` (13,), ``accel`` (6,), ``q_prev`` (4,), ``est`` (n_f, 12) and ``E`` (n_f, 3, 3, the
    geometric observer's) between calls. Observer gains by family: 0 mrp_acceleration g1 = Gamma;
    1 geometric g1[:, :3] = gamma_r (gamma_R, k_sum_R its scalars); 2 mrp_velocity g1, g2 = Gamma_nu,
    Gamma_e, e1, e2 = eps_nu, eps_e; 3 ndi_velocity g1, g2. Returns -1, or the step at which the
    payload's state stopped being finite."""
    n_l = lz.shape[0]
    n_f = fz.shape[0]
    N = out_state.shape[0]
    q = np.empty(4)
    sigma = np.empty(3)
    R = np.empty((3, 3))
    nu = np.empty(6)
    nu_dot = np.empty(6)
    q_dot = np.empty(6)
    Xi = np.empty((3, 3))
    Xi_inv = np.empty((3, 3))
    comp = np.empty(6)
    A = np.empty((6, 6))
    l_err = np.empty((1, 6))
    l_rate = np.empty((1, 6))
    l_tot = np.empty((n_l, 6))
    l_fb = np.empty((n_l, 6))
    f_err = np.empty((n_f, 6))
    f_tot = np.empty((n_f, 6))
    f_fb = np.empty((n_f, 6))
    F = np.empty((n_f, 3))
    tau = np.empty(3)
    force = np.empty(3)
    arms = np.zeros((3, 3))
    new_est = np.empty(est.shape)
    E_new = np.empty((n_f, 3, 3))
    er_new = np.empty((n_f, 3))
    for k in range(k0, k1):
        # measure (lockstep.measure): the quaternion on the previous one's hemisphere, R, MRPs, twist
        measure_into(x, q_prev, k == 0, q, R, sigma, nu)
        for j in range(3):
            nu_dot[j] = accel[j]
            nu_dot[3 + j] = accel[3 + j]
        _kinematics(sigma, nu, Xi, Xi_inv, q_dot)
        # each follower's observer over the last period (its own discrete integrator)
        if k > 0 and n_f > 0:
            _observers_step(family, est, E, g1, g2, e1, e2, k_sum, zeta_sum, gamma_R, k_sum_R, epsilon, Xi, Xi_inv,
                            nu, nu_dot, q_dot, dt_c, new_est, E_new, er_new)  # fmt: skip
        # the leader(s): its true error in its family's coordinates (consensus.leader_inputs)
        _leader_error(family, k, x, sigma, R, Xi, ref_sigma, ref_R, ref_r, A, l_err, out_le)
        for j in range(6):
            l_rate[0, j] = q_dot[j] if family == 3 else nu[j]
        if family == 3:
            ndi_matrices_kernel(inertia, mass, g, sigma, Xi, nu, n_agents, A, comp)
        else:
            compensation_kernel(inertia, mass, g, nu, n_agents, comp)
            A[:, :] = M
        for i in range(n_l):
            gain_feedback_kernel(A, lz[i : i + 1], lK[i : i + 1], l_err, l_rate, comp, l_tot[i : i + 1],
                                 l_fb[i : i + 1])  # fmt: skip
        for j in range(3):
            tau[j] = 0.0
            force[j] = 0.0
            for i in range(n_l):
                tau[j] += l_tot[i, j]
                force[j] += l_tot[i, 3 + j]
        arms[:, :] = 0.0
        if n_f > 0:
            _followers(family, force_act, A, fz, fK, est, E, Xi, nu, comp, D, R, P, f_err, f_tot, f_fb, F, tau, force,
                       arms, out_fc[k])  # fmt: skip
            out_est[k] = est
            if family == 1:
                out_E[k] = E
        out_state[k] = x
        out_mrp[k] = sigma
        out_lw[k] = l_tot
        out_lfb[k] = l_fb
        if k + 1 < N:
            x[:] = rk4_step(x, tau, force, arms, inertia, inertia_inv, mass, g, dt, n_sub, accel)
            if k % 100 == 0:
                for j in range(13):
                    if not np.isfinite(x[j]):
                        return k
    return -1


flush_if_kernels_changed(_closed_loop, (consensus, wrench, rigid_body, lockstep))


def _run_compiled(sc: Scenario, alone: bool, progress: bool) -> StudyResult:
    """``run_study`` through ``_closed_loop``: the same set-up and outputs as the Python loop above."""
    laws: LawSet = build_laws(sc, alone)
    model = payload_model(sc, alone)
    dt = sc.rates.physics_dt_s
    n_sub = sc.rates.physics_steps_per_control
    dt_c = dt * n_sub
    n_steps = int(round(sc.scenario.duration_s / dt_c)) + 1
    n_l = sc.agents.n_leaders
    n_f = 0 if alone else sc.agents.n_followers
    obs = laws.observer
    family = FAMILY_CODES[laws.family]
    force_act = laws.follower_actuation == "force"
    x = initial_payload_state(sc)
    inertia = np.ascontiguousarray(model.inertia_kgm2, dtype=float)
    inertia_inv = np.linalg.inv(inertia)
    t_s = np.arange(n_steps) * dt_c

    width = (6, 3, 12, 12)[family]
    est = np.zeros((n_f, width))
    E = np.zeros((n_f, 3, 3))
    if n_f:
        meas, _ = measure(0.0, x, np.zeros(6) if obs.needs_acceleration else None, None)
        state = obs.init_state(meas, initial_guesses(sc, meas.position_m, meas.nu))
        if family == 1:
            E[:], est[:] = state.E, state.e_r
        else:
            est[:] = state
    ref_sigma, ref_R, ref_r = references(sc, t_s)
    g1, g2, e1, e2, gamma_R, k_sum_R, epsilon = _observer_gains(family, obs if n_f else None, n_f)
    D = np.ascontiguousarray(model.distribution_body) if n_f and force_act else np.zeros((0, 3, 6))
    P = np.ascontiguousarray(model.attachment_m, dtype=float) if n_f else np.zeros((0, 3))

    out_state = np.empty((n_steps, rigid_body.STATE_SIZE))
    out_mrp = np.empty((n_steps, 3))
    out_lw = np.empty((n_steps, n_l, 6))
    out_lfb = np.empty((n_steps, n_l, 6))
    out_le = np.empty((n_steps, 6))
    out_est = np.empty((n_steps, n_f, width))
    out_fc = np.empty((n_steps, n_f, 3 if force_act else 6))
    out_E = np.empty((n_steps if family == 1 else 0, n_f, 3, 3))
    accel = np.zeros(6)
    q_prev = np.zeros(4)
    args = (family, force_act, n_sub, dt, dt_c, x, accel, q_prev, est, E, ref_sigma, ref_R, ref_r, inertia,
            inertia_inv, float(model.mass_kg), float(model.gravity_m_s2), np.ascontiguousarray(model.mass_tensor),
            float(laws.n_agents), gain_rows(laws.leader_gains.zeta, n_l), gain_rows(laws.leader_gains.K, n_l),
            gain_rows(laws.follower_gains.zeta, n_f), gain_rows(laws.follower_gains.K, n_f), D, P, g1, g2, e1, e2,
            np.ascontiguousarray(laws.k_sum, dtype=float), np.ascontiguousarray(laws.zeta_sum, dtype=float),
            gamma_R, k_sum_R, epsilon, out_state, out_mrp, out_lw, out_lfb, out_le, out_fc, out_est, out_E)  # fmt: skip
    _closed_loop(0, 0, *args)  # compile or load from numba's cache before the clock starts
    dcm_to_mrp_batch(np.eye(3)[None])
    wall0 = time.perf_counter()
    bounds = np.linspace(0, n_steps, min(CHUNKS, n_steps) + 1).round().astype(int)
    for k0, k1 in zip(bounds[:-1], bounds[1:], strict=True):
        bad = _closed_loop(int(k0), int(k1), *args)
        if bad >= 0:
            raise FloatingPointError(f"{sc.name}: the payload state diverged at t = {t_s[bad]:.3f} s")
        if progress:
            _report_progress(sc, alone, k1 / n_steps, t_s[k1 - 1], wall0)
    if family == 1:  # consensus.leader_inputs' e_l and GeometricAccelerationObserver.estimate6, in compiled batches
        out_le[:, :3] = dcm_to_mrp_batch(np.swapaxes(ref_R, -1, -2) @ quat_to_dcm(out_state[:, :4]))
    if not n_f:
        estimates = np.empty((n_steps, 0, 6))
    elif family == 1:
        estimates = np.concatenate([dcm_to_mrp_batch(out_E), out_est], axis=-1)
    else:
        estimates = obs.estimate6(out_est)
    wall = time.perf_counter() - wall0
    out_ref = np.concatenate([ref_sigma, ref_r], axis=-1)
    return StudyResult(
        scenario=sc, alone=alone, t_s=t_s, state=out_state, mrp=out_mrp, ref=out_ref, leader_wrench=out_lw,
        leader_feedback=out_lfb, leader_error6=out_le, estimates=np.ascontiguousarray(estimates),
        follower_command=out_fc, wall_s=wall, model=model,
    )  # fmt: skip


def _observer_gains(family: int, f, n_f: int):
    """The followers' observer gains as ``_closed_loop`` takes them (its docstring has the codes): (g1, g2, e1,
    e2) rows per follower, and the geometric observer's gamma_R, k_sum and the acceleration observer's epsilon;
    ones and zeros where a family has no such gain (or there are no followers: ``f`` None)."""
    one = np.ones((max(n_f, 1), 6))
    if family == 0 and f is not None:
        g1, g2, e1, e2 = gain_rows(f.gamma, n_f), one, one, one
    elif family == 1 and f is not None:
        g1 = np.zeros((n_f, 6))
        g1[:, :3] = f.gamma_r
        g2, e1, e2 = one, one, one
    elif family == 2 and f is not None:
        g1, g2, _, _, e1, e2 = f.kernel_gains(n_f)
    elif family == 3 and f is not None:
        g1, g2, e1, e2 = gain_rows(f.gamma_nu, n_f), gain_rows(f.gamma_e, n_f), one, one
    else:
        g1 = g2 = e1 = e2 = one
    gamma_R = float(f.gamma_R) if family == 1 and f is not None else 0.0
    k_sum_R = float(f.k_sum) if family == 1 and f is not None else 0.0
    epsilon = float(f.epsilon) if family == 0 and f is not None else 0.0
    return g1, g2, e1, e2, gamma_R, k_sum_R, epsilon
