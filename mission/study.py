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
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agents.laws.consensus import leader_inputs
from agents.laws.setup import LawSet, build_laws, initial_guesses, payload_model, reference_at
from agents.laws.wrench import attachment_forces
from sim_bridge.physics import rigid_body
from towline.attitude import quat_to_dcm, quat_to_mrp
from towline.measurement import PayloadMeasurement, continuous_quat
from towline.payload import PayloadModel
from towline.scenario import Scenario

log = logging.getLogger(__name__)
Array = NDArray[np.float64]


@dataclass
class StudyResult:
    """Time series at the control rate (k = 0..N-1 at t_s[k]); frames as in the names.

    state (N, 13)            payload [q_wxyz, r_world, Omega_body, v_world] at t_k
    mrp (N, 3)               payload MRPs on the continuous branch
    ref (N, 6)               leader reference [sigma_des; r_des]
    leader_wrench (N, nl, 6) applied [tau_body N m; F_world N] at the CoG
    leader_feedback (N, nl, 6) the same without the compensation share
    leader_error6 (N, 6)     the true tracking error e_l (the followers' target)
    estimates (N, nf, 6)     followers' tracking-error estimates e_i
    follower_command (N, nf, 3|6)  world force at p_i (force) or CoG wrench (wrench)
    """

    scenario: Scenario
    alone: bool
    t_s: Array
    state: Array
    mrp: Array
    ref: Array
    leader_wrench: Array
    leader_feedback: Array
    leader_error6: Array
    estimates: Array
    follower_command: Array
    wall_s: float = 0.0
    model: PayloadModel | None = field(default=None, repr=False)
    extra: dict = field(default_factory=dict, repr=False)  # towing series (mission.towing_study)


def stack_states(states: list):
    """Observer states recorded per step -> one state stacked over time (leading axis N),
    for plain arrays and for tuple states (the geometric observer's (E, e_r))."""
    if isinstance(states[0], tuple):
        return type(states[0])(*(np.stack(parts) for parts in zip(*states, strict=True)))
    return np.stack(states)


def measure(t_s: float, x: Array, accel: Array | None, q_prev: Array | None) -> tuple[PayloadMeasurement, Array]:
    """Truth -> measurement; returns it with the sign-continuous quaternion used."""
    q = continuous_quat(x[rigid_body.Q], q_prev)
    R = quat_to_dcm(q)
    meas = PayloadMeasurement(
        t_s=t_s,
        sigma=quat_to_mrp(q),
        R=R,
        omega_rad_s=x[rigid_body.OMEGA].copy(),
        position_m=x[rigid_body.R_POS].copy(),
        velocity_m_s=x[rigid_body.VEL].copy(),
        omega_dot_rad_s2=None if accel is None else accel[:3].copy(),
        accel_m_s2=None if accel is None else accel[3:].copy(),
    )
    return meas, q


def run_study(sc: Scenario, alone: bool = False, progress: bool = True) -> StudyResult:
    """Integrate one scenario; ``alone`` runs the benchmark (the leader(s) with the full gains)."""
    if sc.towed:
        from mission.towing_study import run_towing_study

        return run_towing_study(sc, alone, progress)
    laws: LawSet = build_laws(sc, alone)
    model = payload_model(sc, alone)
    p = sc.payload
    dt = sc.rates.physics_dt_s
    n_sub = sc.rates.physics_steps_per_control
    dt_c = dt * n_sub
    n_steps = int(round(sc.scenario.duration_s / dt_c)) + 1
    n_l = sc.agents.n_leaders
    n_f = 0 if alone else sc.agents.n_followers
    obs = laws.observer
    force_act = laws.follower_actuation == "force"

    x = np.zeros(rigid_body.STATE_SIZE)
    x[0] = 1.0
    x[rigid_body.OMEGA] = p.initial_omega_rad_s
    x[rigid_body.VEL] = p.initial_velocity_m_s
    inertia = model.inertia_kgm2
    inertia_inv = np.linalg.inv(inertia)
    accel = np.zeros(6)
    P = model.attachment_m

    t_s = np.arange(n_steps) * dt_c
    out_state = np.empty((n_steps, rigid_body.STATE_SIZE))
    out_mrp = np.empty((n_steps, 3))
    out_ref = np.empty((n_steps, 6))
    out_lw = np.empty((n_steps, n_l, 6))
    out_lfb = np.empty((n_steps, n_l, 6))
    out_le = np.empty((n_steps, 6))
    out_est = np.empty((n_steps, n_f, 6))
    out_fc = np.empty((n_steps, n_f, 3 if force_act else 6))

    needs_accel = obs is not None and obs.needs_acceleration
    meas, q_prev = measure(0.0, x, accel if needs_accel else None, None)
    est_state = None
    if n_f:
        guess = initial_guesses(sc, meas.position_m, meas.nu)
        est_state = obs.init_state(meas, guess)
    ref_before, ref_after = reference_at(sc, 0.0), reference_at(sc, sc.reference.step_time_s)
    shaped = sc.reference.shaping != "step"  # a moving reference: evaluated every step (else two constants)
    zeros33 = np.zeros((3, 3))
    states = []  # observer states per step, converted to estimates in one batch afterwards
    rigid_body.warm_up()  # load the compiled integrator before the clock starts
    wall0 = time.perf_counter()
    next_report = 0.1
    for k in range(n_steps):
        t = t_s[k]
        if k:
            meas, q_prev = measure(t, x, accel if needs_accel else None, q_prev)
            if n_f:
                est_state = obs.step(est_state, meas, dt_c)
        ref = reference_at(sc, t) if shaped else (ref_after if t >= sc.reference.step_time_s else ref_before)
        l_in, e_l = leader_inputs(laws.family, meas, ref)
        lw = laws.wrench(model, meas, l_in, laws.leader_gains, laws.n_agents)
        tau = lw.total[:, :3].sum(axis=0)
        force = lw.total[:, 3:].sum(axis=0)
        arms = zeros33
        if n_f:
            f_in = obs.control_inputs(est_state, meas)
            fw = laws.wrench(model, meas, f_in, laws.follower_gains, laws.n_agents).total
            if force_act:
                F = attachment_forces(model, meas.R, fw)
                force = force + F.sum(axis=0)
                arms = P.T @ F
                out_fc[k] = F
            else:
                tau = tau + fw[:, :3].sum(axis=0)
                force = force + fw[:, 3:].sum(axis=0)
                out_fc[k] = fw
            states.append(est_state)
        out_state[k] = x
        out_mrp[k] = meas.sigma
        out_ref[k, :3] = ref.sigma
        out_ref[k, 3:] = ref.r
        out_lw[k] = lw.total
        out_lfb[k] = lw.feedback
        out_le[k] = e_l[0]
        if k + 1 < n_steps:
            x = rigid_body.rk4_step(
                x,
                tau,
                force,
                arms,
                inertia,
                inertia_inv,
                model.mass_kg,
                model.gravity_m_s2,
                dt,
                n_sub,
                accel,
            )
            if k % 100 == 0 and not np.all(np.isfinite(x)):
                raise FloatingPointError(f"{sc.name}: the payload state diverged at t = {t:.3f} s")
        if progress and (k + 1) / n_steps >= next_report:
            log.info(
                "%s%s: %3.0f%% (%.1f of %.1f s simulated, %.1f s wall)",
                sc.name,
                " benchmark" if alone else "",
                100.0 * (k + 1) / n_steps,
                t,
                sc.scenario.duration_s,
                time.perf_counter() - wall0,
            )
            next_report += 0.1
    if n_f:
        out_est[:] = obs.estimate6(stack_states(states))
    wall = time.perf_counter() - wall0
    return StudyResult(
        scenario=sc,
        alone=alone,
        t_s=t_s,
        state=out_state,
        mrp=out_mrp,
        ref=out_ref,
        leader_wrench=out_lw,
        leader_feedback=out_lfb,
        leader_error6=out_le,
        estimates=out_est,
        follower_command=out_fc,
        wall_s=wall,
        model=model,
    )
