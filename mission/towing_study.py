"""The lockstep study of the towed payload (chapters 5-6): UAVs on cables.

Each control period every UAV agent reads the payload measurement (the truth here)
and its own vehicle's position and velocity, advances its observer (followers),
computes its wrench share (2-3 leaders, 4-1 followers), the desired force at its
attachment point h (5-12) with the cable reference (Theorem 5-1.1 centralised or
Proposition 5-2.1 decentralised) and its force F_i (5-8); the chapter 6 leader sets
its three winch tensions, its body force and torque (Proposition 6-3.1).  The
commands are held while the multibody physics (payload, point-mass UAVs, rigid or
elastic cables, leader body) integrates at ``dt``.
"""

from __future__ import annotations

import copy
import logging
import time

import numpy as np
from numpy.typing import NDArray

from agents.laws.consensus import Reference
from agents.laws.ikp import leader_reference
from agents.laws.setup import (
    agent_layout,
    believed,
    build_laws,
    cable_agents,
    initial_guesses,
    payload_model,
    reference_at,
)
from agents.laws.towing import CableAgents, DesiredMotion, cable_commands
from agents.laws.winch import WinchLeaderLaw, build_winch_leader
from mission.lockstep import (
    CHUNKS,
    StudyResult,
    TowingSeries,
    gain_rows,
    measure,
    references,
    stack_states,
)
from mission.towing_loop import TOWING_FAMILIES, towing_loop
from sim_bridge.physics import towing
from sim_bridge.physics.towing_kernels import raise_status
from towline.attitude import cross
from towline.payload import E3
from towline.scenario import Scenario, from_dict

log = logging.getLogger(__name__)
Array = NDArray[np.float64]
_SERIES = ("uav_pos", "uav_force", "tension", "cable_err_deg", "leader_uav_force")  # TowingSeries' from ``out``
_WINCH_SERIES = ("winch_tension", "winch_length_error", "leader_body_pose")  # the winch leader's


def towing_spec(sc: Scenario, alone: bool, winch: WinchLeaderLaw | None) -> towing.TowingSpec:
    model = payload_model(sc, alone)
    n = model.attachment_m.shape[0]
    c, v = sc.cables, sc.vehicles
    damping = np.full(3, winch.payload_damping if winch is not None else 0.0)
    return towing.TowingSpec(
        payload=model,
        uav_mass_kg=np.full(n, v.mass_kg),
        cable_length_m=np.full(n, c.length_m),
        cable_model=c.model,
        stiffness_N_m=c.stiffness_N_m,
        damping_N_s_m=c.damping_N_s_m,
        payload_damping=(damping, damping),
        leader=winch.body if winch is not None else None,
    )


def hover_command(ca: CableAgents):
    """The cable law at the equilibrium everyone agrees on (level payload at rest, zero
    error): its desired attachment forces give the airborne start's cable directions
    (DESIGN.md) and the hover forces of the feasibility check."""
    n = ca.rows.size
    e = np.zeros((n, 6))
    pos = ca.model.attachment_m[ca.rows] + ca.cable_length_m[:, None] * np.array([0.0, 0.0, -1.0])
    return cable_commands(ca, np.eye(3), np.zeros(3), np.zeros(6), np.zeros(3), e, e, pos, np.zeros((n, 3)))


def compiles(sc: Scenario, alone: bool = False) -> bool:
    """Whether ``run_towing_study(compiled=True)`` runs the compiled loop (``mission.towing_loop``): UAV leaders
    (chapter 5) or the winch leader with the geometric torque law (chapter 6), with MRP followers; the winch's
    MRP torque law (B-95) and the other observer families run the Python loop."""
    if build_laws(believed(sc), alone).family not in TOWING_FAMILIES:
        return False
    kind = sc.agents.leader_kind
    return kind == "uav" or (kind == "winch" and sc.winch_leader.torque_law == "geometric")


def run_towing_study(sc: Scenario, alone: bool = False, progress: bool = True, compiled: bool = True) -> StudyResult:
    """``compiled`` (where ``compiles``): the loop of ``_run_towing_python`` in one compiled function
    (``mission.towing_loop``, through the same laws' kernels); else that step-by-step Python loop."""
    if compiled and compiles(sc, alone):
        return _run_towing_compiled(sc, alone, progress)
    return _run_towing_python(sc, alone, progress)


def airborne_start(sc: Scenario, model, spec: towing.TowingSpec, ca: CableAgents, winch: WinchLeaderLaw | None):
    """The studies' start (both loops): the payload ``model`` at the origin, level, with the scenario's twist, the
    cables taut along the hover directions the laws agree on, the winch leader (if any) at its IKP pose over it."""
    P = model.attachment_m
    p = sc.payload
    om0, v0 = np.array(p.initial_omega_rad_s), np.array(p.initial_velocity_m_s)
    eta0 = hover_command(ca).reference.eta if P.shape[0] else np.zeros((0, 3))
    uav_pos = P + ca.cable_length_m[:, None] * eta0
    uav_vel = v0 + cross(om0, P)  # R = I: the points' velocity, cables not turning
    leader_state = winch.initial_state(v0) if winch is not None else None
    return towing.initial_state(spec, np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), om0, v0, uav_pos, uav_vel,
                                leader_state)  # fmt: skip


def _python_outputs(n_steps: int, n_lw: int, n_f: int, n_c: int, winch: bool) -> dict[str, Array]:
    out = {
        "state": np.empty((n_steps, 13)), "mrp": np.empty((n_steps, 3)), "ref": np.empty((n_steps, 6)),
        "lw": np.zeros((n_steps, n_lw, 6)), "lfb": np.zeros((n_steps, n_lw, 6)), "le": np.empty((n_steps, 6)),
        "est": np.empty((n_steps, n_f, 6)), "fc": np.empty((n_steps, n_f, 3)), "uav_pos": np.empty((n_steps, n_c, 3)),
        "uav_force": np.empty((n_steps, n_c, 3)), "tension": np.empty((n_steps, n_c)),
        "cable_err_deg": np.empty((n_steps, n_c)), "leader_uav_force": np.zeros((n_steps, n_lw, 3)),
    }  # fmt: skip
    if winch:
        out |= {k: np.empty((n_steps, 7 if k == "leader_body_pose" else 3)) for k in _WINCH_SERIES}
    return out


def _python_cables(sc, k, out, model, ca, lay, obs, est, meas, e_l, st, tension, accel, accel_prev, dt_c) -> Array:
    """Every single cable's law at step k (the UAV leaders on the true error, the followers on their estimates),
    the leaders' effort recorded (with the true payload ``model``: what their cables do, not what the agents
    believe); returns the UAV forces (n_c, 3) N world."""
    n_c = model.attachment_m.shape[0]
    P, R = model.attachment_m, meas.R
    uav_leaders = sc.agents.leader_kind == "uav"
    e_rows = np.zeros((n_c, 6))
    rate_rows = np.zeros((n_c, 6))
    if uav_leaders:
        e_rows[lay.leader_rows] = e_l
        rate_rows[lay.leader_rows] = meas.nu
    if est is not None:
        e_rows[lay.follower_rows] = obs.estimate6(est)
        rate_rows[lay.follower_rows] = obs.control_inputs(est, meas).rate6
    true_motion = None
    if sc.cables.law == "centralized":
        # Theorem 5-1.1 reads the full state: the true payload acceleration, and its rate from the
        # last two steps (the jerk along the true closed loop, one control period late)
        nu_ddot = (accel - accel_prev) / dt_c if k > 1 else np.zeros(6)
        true_motion = DesiredMotion(np.tile(accel, (n_c, 1)), np.tile(nu_ddot, (n_c, 1)))
    cc = cable_commands(ca, R, meas.sigma, meas.nu, meas.position_m, e_rows, rate_rows, st.uav_pos, st.uav_vel,
                        true_motion)  # fmt: skip
    F, cab, cref = cc.force_N, cc.cable, cc.reference
    out["cable_err_deg"][k] = np.degrees(np.arccos(np.clip(np.sum(cab.eta * cref.eta, -1), -1.0, 1.0)))
    cable_force = tension[:, None] * cab.eta  # on the payload, world
    if uav_leaders:
        lr = lay.leader_rows
        fl = cable_force[lr]
        out["lw"][k] = np.concatenate([cross(P[lr], fl @ R), fl], axis=-1)
        Z, K = ca.zeta, ca.K
        fb = -(Z[lr] * meas.nu + K[lr] * np.concatenate([e_l[:3] @ meas.Xi, e_l[3:]])[None]) @ model.mass_tensor.T
        D = model.distribution_body[lr]
        f_fb = n_c * np.einsum("nij,nj->ni", D, np.concatenate([fb[:, :3], fb[:, 3:] @ R], -1)) @ R.T
        out["lfb"][k] = np.concatenate([cross(P[lr], f_fb @ R), f_fb], axis=-1)
        out["leader_uav_force"][k] = F[lr]
    if est is not None:
        out["fc"][k] = cable_force[lay.follower_rows]
    return F


def _python_winch(k, out, winch: WinchLeaderLaw, st, meas, ref: Reference):
    """The winch leader's law (Prop 6-3.1) at step k, recorded; returns its force, torque and winch commands."""
    cmd = winch.command(st, meas, ref)
    out["lw"][k, 0] = cmd.payload_wrench
    out["lfb"][k, 0] = cmd.payload_feedback_wrench
    out["leader_uav_force"][k, 0] = cmd.force_N
    out["winch_tension"][k] = np.maximum(cmd.tension_N, 0.0)
    out["winch_length_error"][k] = cmd.length_error_m
    out["leader_body_pose"][k] = np.concatenate([st.leader_q, st.leader_r])
    return cmd.force_N, cmd.torque_Nm, cmd.tension_N


def _run_towing_python(sc: Scenario, alone: bool, progress: bool) -> StudyResult:
    laws = build_laws(believed(sc), alone)  # the agents' model (model_error); the physics below: the truth
    lay = agent_layout(sc, alone)
    model = payload_model(sc, alone)
    winch = build_winch_leader(sc, alone) if sc.agents.leader_kind == "winch" else None
    spec = towing_spec(sc, alone, winch)
    n_c = model.attachment_m.shape[0]  # UAVs on single cables
    n_f = 0 if alone else sc.agents.n_followers
    obs = laws.observer
    dt, n_sub = sc.rates.physics_dt_s, sc.rates.physics_steps_per_control
    dt_c = dt * n_sub
    n_steps = int(round(sc.scenario.duration_s / dt_c)) + 1
    ca = cable_agents(believed(sc), alone)
    x = airborne_start(sc, model, spec, ca, winch)
    towing.warm_up()
    t_s = np.arange(n_steps) * dt_c
    n_lw = sc.agents.n_leaders if sc.agents.leader_kind == "uav" or winch is not None else 0
    out = _python_outputs(n_steps, n_lw, n_f, n_c, winch is not None)
    accel, accel_prev, tension = np.zeros(6), np.zeros(6), np.zeros(n_c)
    meas, q_prev = measure(0.0, x[:13], accel, None)
    est = obs.init_state(meas, initial_guesses(sc, meas.position_m, meas.nu)) if n_f else None
    ref_before, ref_after = reference_at(sc, 0.0), reference_at(sc, sc.reference.step_time_s)
    shaped = sc.reference.shaping != "step"  # a moving reference: evaluated every step (else two constants)
    states = []
    wall0 = time.perf_counter()
    next_report = 0.1
    for k in range(n_steps):
        t = t_s[k]
        if k:
            meas, q_prev = measure(t, x[:13], accel, q_prev)
            if n_f:
                est = obs.step(est, meas, dt_c)
        ref: Reference = reference_at(sc, t) if shaped else (ref_after if t >= sc.reference.step_time_s else ref_before)
        e_l = np.concatenate([meas.sigma - ref.sigma, meas.position_m - ref.r])
        st = towing.unpack(spec, x)
        F = np.zeros((n_c, 3))
        if n_c:
            F = _python_cables(sc, k, out, model, ca, lay, obs, est, meas, e_l, st, tension, accel, accel_prev,
                               dt_c)  # fmt: skip
        f_l = tau_l = lam = None
        if winch is not None:
            f_l, tau_l, lam = _python_winch(k, out, winch, st, meas, ref)
        if n_f:
            states.append(est)
        for name, v in (("state", x[:13]), ("mrp", meas.sigma), ("le", e_l), ("uav_pos", st.uav_pos),
                        ("uav_force", F), ("tension", tension)):  # fmt: skip
            out[name][k] = v
        out["ref"][k, :3], out["ref"][k, 3:] = ref.sigma, ref.r
        if k + 1 < n_steps:
            res = towing.step(spec, x, F, f_l, tau_l, lam, dt, n_sub)
            x, accel_prev, accel, tension = res.x, accel, res.payload_accel, res.tension_N
        if progress and (k + 1) / n_steps >= next_report:
            log.info(
                "%s%s: %3.0f%% (%.1f of %.1f s simulated, %.1f s wall)",
                sc.name, " benchmark" if alone else "", 100.0 * (k + 1) / n_steps, t, sc.scenario.duration_s,
                time.perf_counter() - wall0,
            )  # fmt: skip
            next_report += 0.1
    if n_f:
        out["est"][:] = obs.estimate6(stack_states(states))
    wall = time.perf_counter() - wall0
    winch_series = {k: out[k] for k in _WINCH_SERIES if k in out}
    towed = TowingSeries(attach_m=model.attachment_m, **{k: out[k] for k in _SERIES}, **winch_series)
    return StudyResult(
        scenario=sc, alone=alone, t_s=t_s, state=out["state"], mrp=out["mrp"], ref=out["ref"],
        leader_wrench=out["lw"], leader_feedback=out["lfb"], leader_error6=out["le"], estimates=out["est"],
        follower_command=out["fc"], wall_s=wall, model=model, towing=towed,
    )  # fmt: skip


def hover_forces(sc: Scenario) -> tuple[Array, Array]:
    """Each single-cable UAV's hover force at the airborne equilibrium (N, world) and its
    position (m): F_i = lambda_i eta_i - m_i g e3 (5-2 at rest)."""
    ca = cable_agents(sc)
    if not ca.rows.size:
        return np.zeros((0, 3)), np.zeros((0, 3))
    hc = hover_command(ca)
    F = hc.desired.h - sc.vehicles.mass_kg * ca.model.gravity_m_s2 * E3
    return F, ca.model.attachment_m + sc.cables.length_m * hc.reference.eta


def winch_start(sc: Scenario):
    """The SITL server's airborne start of a winch-leader scenario (``sim_bridge.server_options.WinchStart``): the
    leader's state and hover command from its law (the IKP at 0 deg) and the followers' cable forces on the
    payload at the laws' equilibrium (``hover_forces``: F_i + m_i g e3), which together hold the payload."""
    from agents.laws.winch import hover_command
    from sim_bridge.server_options import WinchStart

    x, c = hover_command(build_winch_leader(sc))
    F, _ = hover_forces(sc)
    h = F + sc.vehicles.mass_kg * sc.payload.gravity_m_s2 * E3
    return WinchStart(tuple(x), tuple(c.force_N), tuple(c.torque_Nm), tuple(c.tension_N), tuple(map(tuple, h)))


def feasibility(sc: Scenario) -> list[str]:
    """DESIGN.md's checks: each vehicle's hover thrust <= 70 % of its maximum and tilt <=
    35 deg (for 6-DoF vehicles), and a minimum separation between UAVs. Returns one
    line per problem, naming the vehicle and the limit; empty when it fits."""
    if not sc.towed:
        return []
    F, pos = hover_forces(sc)
    v = sc.vehicles
    issues = []
    for i, f in enumerate(F):
        thrust = float(np.linalg.norm(f))
        tilt = float(np.degrees(np.arccos(np.clip(-f[2] / thrust, -1.0, 1.0))))
        if thrust > 0.7 * v.max_thrust_N:
            issues.append(
                f"UAV {i}: hover thrust {thrust:.1f} N exceeds 70 % of vehicles.max_thrust_N ({v.max_thrust_N:g} N)"
            )
        if tilt > 35.0:
            issues.append(f"UAV {i}: hover tilt {tilt:.1f} deg exceeds 35 deg")
    if len(pos) > 1:
        d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
        d[np.diag_indices(len(pos))] = np.inf
        i, j = np.unravel_index(np.argmin(d), d.shape)
        if d[i, j] < v.min_separation_m:
            issues.append(
                f"UAVs {i} and {j}: {d[i, j]:.2f} m apart in hover, below vehicles.min_separation_m "
                f"({v.min_separation_m:g} m); cables.lean = 'outward' spreads them"
            )
    return issues


def ideal_wrench_scenario(sc: Scenario) -> Scenario:
    """The same payload, reference, laws and rates with the towing replaced by one wrench
    at the CoG carrying the full gains: the ideal case the thesis compares against (5-4-1)."""
    data = copy.deepcopy(sc.raw)
    data.setdefault("agents", {}).update(
        {"leader_kind": "wrench", "n_leaders": 1, "n_followers": 0, "leader_slots": []}
    )
    return from_dict(data, sc.source + " (ideal wrench)", default_name=sc.name)


# --- the compiled loop's set-up (mission.towing_loop) --------------------------------------------------------------


def _plain(a) -> Array:
    """A writable C-contiguous float copy: the loop's arguments all of one array type (the scenario's frozen arrays
    are read-only), so that one compiled signature of ``towing_loop`` serves every scenario."""
    return np.array(a, dtype=float, order="C")


def _observer_args(sc: Scenario, alone: bool, x: Array, n_f: int) -> tuple[tuple, Array]:
    """The followers' observer as ``towing_loop`` takes it (``obs``) and its initial state."""
    laws = build_laws(believed(sc), alone)
    obs = laws.observer
    family = TOWING_FAMILIES[laws.family]
    est = np.zeros((n_f, 12 if family == 2 else 6))
    if n_f:
        meas, _ = measure(0.0, x[:13], np.zeros(6), None)
        est[:] = obs.init_state(meas, initial_guesses(sc, meas.position_m, meas.nu))
    one = np.ones((max(n_f, 1), 6))
    if n_f and family == 2:
        g1, g2, _, _, e1, e2 = obs.kernel_gains(n_f)
    elif n_f:
        g1, g2, e1, e2 = gain_rows(obs.gamma, n_f), one, one, one
    else:
        g1 = g2 = e1 = e2 = one
    epsilon = float(getattr(obs, "epsilon", 0.0)) if family == 0 and n_f else 0.0
    k_sum = np.ascontiguousarray(laws.k_sum, dtype=float)
    zeta_sum = np.ascontiguousarray(laws.zeta_sum, dtype=float)
    g1, g2, e1, e2 = map(_plain, (g1, g2, e1, e2))
    return (family, g1, g2, e1, e2, k_sum, zeta_sum, epsilon), est


def _cable_args(sc: Scenario, alone: bool, lead: Array) -> tuple:
    """The single cables' law constants and the UAV leaders' gains as ``towing_loop`` takes them (``cab``); with
    no single cable (the winch leader alone) empty arrays of the same kinds, which the loop never reads."""
    model = payload_model(sc, alone)
    ca = cable_agents(believed(sc), alone)
    P = np.ascontiguousarray(model.attachment_m, dtype=float)
    if P.shape[0]:
        D_lead = np.ascontiguousarray(model.distribution_body[lead])
        constants = ca.kernel_constants
        Z, K = np.ascontiguousarray(ca.zeta), np.ascontiguousarray(ca.K)
        rows = (ca.zeta, ca.K, ca.zeta_sum, ca.k_sum)
        per_uav = (ca.uav_mass_kg, ca.cable_length_m)
    else:
        D_lead, Z = np.zeros((0, 3, 6)), np.zeros((0, 6))
        constants = (D_lead, np.zeros((0, 3)), np.zeros((0, 3)), np.eye(3), np.zeros(7))
        K, rows, per_uav = Z, (Z, Z, np.zeros(6), np.zeros(6)), (np.zeros(0), np.zeros(0))
    arrays = (P, D_lead, model.mass_tensor, Z, K, *rows, *constants[:4], *per_uav, constants[4])
    return (sc.cables.law == "centralized", *map(_plain, arrays))


def _winch_args(winch: WinchLeaderLaw | None, ref_R: Array) -> tuple:
    """The winch leader as ``towing_loop`` takes it (``winch``): its body, gains and the IKP solution of every
    distinct reference (solved here, before the clock, as the Python loop's ``WinchLeaderLaw.ikp`` caches them)."""
    n = ref_R.shape[0]
    if winch is None:
        z3, z33 = np.zeros((1, 3)), np.zeros((1, 3, 3))
        return (False, np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(8), np.zeros(n, np.int64), z3, z3, z33, z3, z33)
    index, sols = np.empty(n, np.int64), {}
    for k in range(n):
        sol = winch.ikp(ref_R[k])
        index[k] = sols.setdefault(id(sol), (len(sols), sol))[0]
    rows = [sol for _, sol in sols.values()]
    R_l_des = np.array([leader_reference(sol, np.zeros(3))[1] for sol in rows])
    return (True, _plain(winch.body.attach_leader_m), _plain(winch.body.attach_payload_m), winch.kernel_gains, index,
            np.array([s.cable_lengths_m for s in rows]),
            np.array([s.tensions_N for s in rows]), np.ascontiguousarray([s.cable_dirs for s in rows]),
            np.array([s.offset_m for s in rows]), R_l_des)  # fmt: skip


def _compiled_outputs(n_steps: int, n_l: int, n_f: int, n_c: int, width: int, winch: bool) -> dict[str, Array]:
    out = {
        "state": np.empty((n_steps, 13)), "mrp": np.empty((n_steps, 3)), "lw": np.zeros((n_steps, n_l, 6)),
        "lfb": np.zeros((n_steps, n_l, 6)), "le": np.empty((n_steps, 6)), "est": np.empty((n_steps, n_f, width)),
        "fc": np.empty((n_steps, n_f, 3)), "uav_pos": np.empty((n_steps, n_c, 3)),
        "uav_force": np.empty((n_steps, n_c, 3)), "tension": np.empty((n_steps, n_c)),
        "cable_err_deg": np.empty((n_steps, n_c)), "leader_uav_force": np.zeros((n_steps, n_l, 3)),
    }  # fmt: skip
    rows = n_steps if winch else 1  # without a winch leader the loop writes none of its series
    out |= {"winch_tension": np.empty((rows, 3)), "winch_length_error": np.empty((rows, 3)),
            "leader_body_pose": np.empty((rows, 7))}  # fmt: skip
    return out


def _run_towing_compiled(sc: Scenario, alone: bool, progress: bool) -> StudyResult:
    """``run_towing_study`` through ``towing_loop``: the same set-up and outputs as the Python loop."""
    lay = agent_layout(sc, alone)
    model = payload_model(sc, alone)
    winch = build_winch_leader(sc, alone) if sc.agents.leader_kind == "winch" else None
    spec = towing_spec(sc, alone, winch)
    n_c = model.attachment_m.shape[0]
    n_f = 0 if alone else sc.agents.n_followers
    dt, n_sub = sc.rates.physics_dt_s, sc.rates.physics_steps_per_control
    dt_c = dt * n_sub
    n_steps = int(round(sc.scenario.duration_s / dt_c)) + 1
    x = airborne_start(sc, model, spec, cable_agents(believed(sc), alone), winch)
    t_s = np.arange(n_steps) * dt_c
    obs, est = _observer_args(sc, alone, x, n_f)
    ref_sigma, ref_R, ref_r = references(sc, t_s)
    lead = np.ascontiguousarray(lay.leader_rows, dtype=np.int64)
    rows = (lead, np.ascontiguousarray(lay.follower_rows, dtype=np.int64))
    n_l = sc.agents.n_leaders if (winch is not None or sc.agents.leader_kind == "uav") else 0
    out = _compiled_outputs(n_steps, n_l, n_f, n_c, est.shape[1], winch is not None)
    names = ("state", "mrp", "lw", "lfb", "le", "est", "fc", "uav_pos", "uav_force", "tension", "cable_err_deg",
             "leader_uav_force", "winch_tension", "winch_length_error", "leader_body_pose")  # fmt: skip
    p_o, m_u, l_c, mats, scal, rigid, has_leader, p_wl, p_wo = spec.kernel_args
    phys = (n_sub, dt, *map(_plain, (p_o, m_u, l_c, mats, scal)), rigid, has_leader, _plain(p_wl), _plain(p_wo),
            float(spec.projection_tol), towing.PROJECTION_MAX_ITER)  # fmt: skip
    args = (x, np.zeros(6), np.zeros(6), np.zeros(n_c), np.zeros(4), est, ref_sigma, ref_r, dt_c, rows, obs,
            _cable_args(sc, alone, lead), _winch_args(winch, ref_R), phys, tuple(out[k] for k in names))  # fmt: skip
    towing_loop(0, 0, *args)  # compile or load from numba's cache before the clock starts
    wall0 = time.perf_counter()
    bounds = np.linspace(0, n_steps, min(CHUNKS, n_steps) + 1).round().astype(int)
    for k0, k1 in zip(bounds[:-1], bounds[1:], strict=True):
        _, status = towing_loop(int(k0), int(k1), *args)
        raise_status(status)
        if progress:
            done = 100.0 * k1 / n_steps
            log.info("%s%s: %3.0f%% (%.1f of %.1f s simulated, %.1f s wall)", sc.name, " benchmark" * alone, done,
                     t_s[k1 - 1], sc.scenario.duration_s, time.perf_counter() - wall0)  # fmt: skip
    est_out = build_laws(believed(sc), alone).observer.estimate6(out["est"]) if n_f else np.empty((n_steps, 0, 6))
    wall = time.perf_counter() - wall0
    winch_series = {k: out[k] for k in _WINCH_SERIES} if winch is not None else {}
    towed = TowingSeries(attach_m=model.attachment_m, **{k: out[k] for k in _SERIES}, **winch_series)
    return StudyResult(
        scenario=sc, alone=alone, t_s=t_s, state=out["state"], mrp=out["mrp"],
        ref=np.concatenate([ref_sigma, ref_r], axis=-1), leader_wrench=out["lw"], leader_feedback=out["lfb"],
        leader_error6=out["le"], estimates=np.ascontiguousarray(est_out), follower_command=out["fc"], wall_s=wall,
        model=model, towing=towed,
    )  # fmt: skip
