"""The towing multibody physics (sim_bridge.physics.towing) against independent answers.

Independent answers used: hand statics (3 x 3 force/moment balance, the generalized inverse of towline.payload),
the thesis' KKT system (C-8) solved as one dense block system with numpy, the rigid-body model of
towline.payload.accel_full, conservation laws (energy with a conservative constant-force potential, linear momentum,
angular momentum in zero gravity) and the stiff-elastic limit of the rigid constraint.  No stored numbers.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import block_diag

from sim_bridge.physics import towing
from towline.attitude import axis_angle_to_dcm, dcm_to_quat, hat, quat_to_dcm, rotation_angle_rad
from towline.payload import PayloadModel, accel_full, adjoint_transpose, disc_attachment_points, generalized_inverse
from towline.winch_geometry import LeaderBodySpec

G = 9.81
E3 = np.array([0.0, 0.0, 1.0])
INERTIA = np.diag([6.333, 6.333, 12.665])  # App. C payload
UP = -E3  # NED


@pytest.fixture(scope="module", autouse=True)
def _compiled():
    towing.warm_up()


def thesis_payload(n: int, cog=(0.1, 0.0, 0.0), gravity=G) -> PayloadModel:
    return PayloadModel(10.0, INERTIA, disc_attachment_points(n, 1.59, cog), gravity_m_s2=gravity)


def make_spec(payload: PayloadModel, length=1.0, uav_mass=1.0, **kw) -> towing.TowingSpec:
    n = payload.attachment_m.shape[0]
    return towing.TowingSpec(payload, np.full(n, uav_mass), np.full(n, float(length)), **kw)


def equilibrium(spec: towing.TowingSpec, R: np.ndarray, r_o: np.ndarray, mu: float):
    """A hanging static equilibrium built with towline.payload's generalized inverse (2-25) plus the zero-wrench
    radial term of 5-5: attachment forces F_p, tensions |F_p|, UAV positions on the cables, UAV forces of 5-2."""
    p = spec.payload.attachment_m
    m_o, g = spec.payload.mass_kg, spec.payload.gravity_m_s2
    w = np.concatenate([np.zeros(3), m_o * g * UP])  # what the cables must supply at the CoG
    F_p = generalized_inverse(R, p) @ w + mu * (p - p.mean(axis=0)) @ R.T
    tension = np.linalg.norm(F_p, axis=1)
    eta = F_p / tension[:, None]
    uav = r_o + p @ R.T + spec.cable_length_m[:, None] * eta
    uav_force = tension[:, None] * eta - spec.uav_mass_kg[:, None] * g * E3  # 0 = m g e3 - T eta + F (5-2)
    return uav, uav_force, tension


def swinging_state(spec, rng, R=None, mu=40.0, extra_stretch=None):
    """Start in equilibrium and add random velocities, projected onto the rigid cables (by initial_state of a
    rigid twin of ``spec``, so that elastic runs start with the same cable-consistent velocities).

    The UAV forces are then held: constant forces.  mu > 0 leans the cables outward, which keeps the swing small;
    with mu < 0 (leaning inward) constant forces are a compressed ring, unstable in yaw (the payload turns over
    within ~2 s and the rigid tensions go negative), physics, not a defect.  ``extra_stretch(T)`` (elastic) moves
    each UAV out along its cable by that much: the static stretch T/k."""
    R = np.eye(3) if R is None else R
    uav, F, T = equilibrium(spec, R, np.zeros(3), mu)
    twin = towing.TowingSpec(spec.payload, spec.uav_mass_kg, spec.cable_length_m)
    x = towing.initial_state(
        twin, dcm_to_quat(R), np.zeros(3), [0.2, -0.1, 0.15], [0.3, 0.2, 0.1], uav, 0.3 * rng.standard_normal(uav.shape)
    )
    if extra_stretch is not None:
        L = towing.layout(spec)
        st = towing.unpack(twin, x)
        eta = st.uav_pos - st.payload_r - spec.payload.attachment_m @ quat_to_dcm(st.payload_q).T
        eta /= spec.cable_length_m[:, None]
        x[L.uav_pos] = (st.uav_pos + eta * extra_stretch(T)[:, None]).ravel()
    return x, F, T


def cable_lengths(spec, x):
    st = towing.unpack(spec, x)
    R = quat_to_dcm(st.payload_q)
    return np.linalg.norm(st.uav_pos - (st.payload_r + spec.payload.attachment_m @ R.T), axis=1)


def run(spec, x, F, steps, dt=1e-3, n_sub=1, **inputs):
    out = []
    for _ in range(steps):
        res = towing.step(spec, x, F, inputs.get("fl"), inputs.get("tl"), inputs.get("tw"), dt, n_sub)
        x = res.x
        out.append(res)
    return out


# ---------------------------------------------------------------------------------------------------------------
# (1) the constraints hold
# ---------------------------------------------------------------------------------------------------------------


def test_rigid_constraints_hold_over_a_5s_run_with_random_forces():
    """13 UAVs (App. C disc), hover forces plus 5 N of white noise each ms for 5 s: after every step the length
    error is below projection_tol (the projection's stopping rule), checked independently from the state with
    numpy; the velocity constraint d . d_dot = 0 holds to round-off (one linear projection is exact for a linear
    constraint: 1e-10 m^2/s is ~1e4 x double eps times |d||d_dot|)."""
    rng = np.random.default_rng(1)
    spec = make_spec(thesis_payload(13))
    x, F, _ = swinging_state(spec, rng)
    tol = spec.projection_tol
    worst = 0.0
    for _ in range(5000):
        res = towing.step(spec, x, F + 5.0 * rng.standard_normal(F.shape), None, None, None, 1e-3, 1)
        x = res.x
        assert res.constraint_error_m < tol
        worst = max(worst, np.abs(cable_lengths(spec, x) - spec.cable_length_m).max())
    assert worst < tol
    st = towing.unpack(spec, x)
    R = quat_to_dcm(st.payload_q)
    d = st.uav_pos - (st.payload_r + spec.payload.attachment_m @ R.T)
    d_dot = st.uav_vel - (st.payload_v + (R @ np.cross(st.payload_omega, spec.payload.attachment_m).T).T)
    assert np.abs(np.sum(d * d_dot, axis=1)).max() < 1e-10
    assert np.isclose(np.linalg.norm(st.payload_q), 1.0, atol=1e-14)  # normalised after each step


def test_coordinate_projection_iterates_to_the_tolerance():
    """At dt = 10 ms RK4 alone leaves length errors of ~1e-8 m per step, so the Newton projection must work in
    every step; it still ends below projection_tol (and below a tighter 1e-14 m: near round-off for 1 m) within
    a few iterations (quadratic convergence)."""
    for tol in (1e-10, 1e-14):
        rng = np.random.default_rng(11)
        spec = make_spec(thesis_payload(13), projection_tol=tol)
        x, F, _ = swinging_state(spec, rng)
        iters = []
        for _ in range(300):
            res = towing.step(spec, x, F + 5.0 * rng.standard_normal(F.shape), None, None, None, 1e-2, 1)
            x = res.x
            assert res.constraint_error_m < tol
            iters.append(res.projection_iterations)
        assert np.abs(cable_lengths(spec, x) - spec.cable_length_m).max() < tol
        assert min(iters) >= 1 and max(iters) <= 3


# ---------------------------------------------------------------------------------------------------------------
# (2) energy
# ---------------------------------------------------------------------------------------------------------------


def total_energy_with_force_potential(spec, x, F):
    """energy() plus the potential -sum F_i . r_i of the held (constant, hence conservative) UAV forces."""
    return towing.energy(spec, x) - float(np.sum(F * towing.unpack(spec, x).uav_pos))


def kinetic(spec, x):
    return towing.energy(spec, x) - towing.energy(spec, _at_rest(spec, x))


def _at_rest(spec, x):
    y = x.copy()
    L = towing.layout(spec)
    y[L.payload_omega] = 0.0
    y[L.payload_v] = 0.0
    y[L.uav_vel] = 0.0
    return y


def test_rigid_energy_is_conserved_while_swinging():
    """3 UAVs held by constant forces (their equilibrium forces: nothing is fixed, every body moves), started with
    random velocities: energy + the constant-force potential is conserved up to the integration error, which is
    always a loss (the mass-metric velocity projection can only remove kinetic energy).  Measured over 5 s on
    1.07 J of kinetic energy: -1.9e-10 J at dt = 1 ms, -1.2e-11 J at 0.5 ms (dt^4: RK4 truncation); at 10 ms, where
    the coordinate projection iterates in every step, -3.5e-6 J, the same as with the coordinate projection
    switched off (projection_tol = 1e-3): the projection itself dissipates next to nothing.  Bounds: 1e-9 x KE at
    1 ms, > 8x smaller at 0.5 ms, 1e-5 x KE at 10 ms."""
    drift = {}
    for dt in (1e-3, 5e-4, 1e-2):
        rng = np.random.default_rng(2)
        spec = make_spec(thesis_payload(3))
        x, F, _ = swinging_state(spec, rng)
        e0 = total_energy_with_force_potential(spec, x, F)
        ke0 = kinetic(spec, x)
        assert ke0 > 0.5  # it really swings
        steps = round(5.0 / dt)
        res = run(spec, x, F, steps, dt=dt)
        e = np.array([total_energy_with_force_potential(spec, r.x, F) for r in res[:: steps // 100]])
        drift[dt] = np.abs(e - e0).max()
        assert np.ptp([kinetic(spec, r.x) for r in res[:: steps // 100]]) > 0.1 * ke0  # energy changes form
        if dt == 1e-2:
            assert np.mean([r.projection_iterations > 0 for r in res]) > 0.9
    assert drift[1e-3] < 1e-9 * ke0
    assert drift[5e-4] < drift[1e-3] / 8.0
    assert drift[1e-2] < 1e-5 * ke0


def test_elastic_energy_is_conserved_without_damping():
    """Same swinging system on undamped elastic cables (k = 2e4 N/m, taut throughout): energy + elastic potential
    + force potential is conserved up to RK4's error, set by the cable mode omega = sqrt(k/m) = 141 rad/s.
    Measured over 5 s on 1.55 J of kinetic energy: 6e-8 J at dt = 1 ms, 1.9e-9 J at 0.5 ms, 6e-11 J at 0.25 ms
    (the step used here, omega dt = 0.035).  Bound 1e-9 x KE."""
    rng = np.random.default_rng(3)
    k = 2e4
    spec = make_spec(thesis_payload(3), cable_model="elastic", stiffness_N_m=k, damping_N_s_m=0.0)
    x, F, T = swinging_state(spec, rng, extra_stretch=lambda T: T / k)
    e0 = total_energy_with_force_potential(spec, x, F)
    ke0 = kinetic(spec, x)
    res = run(spec, x, F, 5000, dt=2.5e-4, n_sub=4)
    assert min(r.tension_N.min() for r in res) > 0.0  # stays taut: the smooth branch of the model
    e = np.array([total_energy_with_force_potential(spec, r.x, F) for r in res[::50]])
    assert np.abs(e - e0).max() < 1e-9 * ke0


# ---------------------------------------------------------------------------------------------------------------
# (3) statics
# ---------------------------------------------------------------------------------------------------------------


def _hang_vertical(payload, length):
    spec = make_spec(payload, length=length)
    p = payload.attachment_m
    uav = p + length * UP  # vertical cables
    x = towing.initial_state(spec, [1, 0, 0, 0], [0, 0, -5.0], np.zeros(3), np.zeros(3), uav - [0, 0, 5.0],
                             np.zeros((3, 3)))  # fmt: skip
    return spec, x


def _statics_vertical(p, m_o, g):
    """Independent statics: vertical cables, sum T = m g, moments about the CoG zero (x and y components)."""
    A = np.vstack([np.ones(3), p[:, 1], p[:, 0]])
    return np.linalg.solve(A, [m_o * g, 0.0, 0.0])


@pytest.mark.parametrize("length", [1.0, 2.0, 0.7])
@pytest.mark.parametrize("symmetric", [True, False])
def test_static_hanging_tensions(length, symmetric):
    """Payload below 3 UAVs on vertical cables, the UAVs held by the forces statics needs: the reported tension
    (N) equals the statics solution (m_o g / 3 each for points symmetric about the CoG; a 3 x 3 force/moment
    balance for the thesis' offset CoG), also for l != 1 m, where the C-4 multiplier alone would be T / l (the
    erratum).  Nothing moves.  Measured: 4e-16 relative, accelerations 3e-15, drift 4e-16 over 0.2 s; bounds
    1e-12 (round-off of the n x n solve, with margin for summation order)."""
    if symmetric:
        p = disc_attachment_points(3, 1.2, [0.0, 0.0, 0.0], phase_slots=3)
    else:
        p = disc_attachment_points(3, 1.59, [0.1, 0.0, 0.0])  # C-1 phases with n+1 slots: CoG off the centroid
    payload = PayloadModel(10.0, INERTIA, p)
    spec, x = _hang_vertical(payload, length)
    T_ref = _statics_vertical(p, 10.0, G)
    if symmetric:
        np.testing.assert_allclose(T_ref, 10.0 * G / 3, rtol=1e-12)
    F = T_ref[:, None] * UP - 1.0 * G * E3
    res = run(spec, x, F, 200)
    np.testing.assert_allclose(res[-1].tension_N, T_ref, rtol=1e-12)
    np.testing.assert_allclose(res[-1].payload_accel, 0.0, atol=1e-12)
    np.testing.assert_allclose(res[-1].uav_accel, 0.0, atol=1e-12)
    assert np.abs(res[-1].x - x).max() < 1e-12


def test_static_hanging_inclined_cables_with_rotated_payload():
    """Cables leaning as 5-5 sets them, payload tilted 20 deg, l = 2 m: tensions = |F_p| of the generalized
    inverse (an independent construction) to 1e-12 relative (round-off)."""
    spec = make_spec(thesis_payload(3), length=2.0)
    R = axis_angle_to_dcm(np.array([1.0, 2.0, 0.5]), np.radians(20.0))
    uav, F, T = equilibrium(spec, R, np.zeros(3), mu=-30.0)
    x = towing.initial_state(spec, dcm_to_quat(R), np.zeros(3), np.zeros(3), np.zeros(3), uav, np.zeros((3, 3)))
    res = run(spec, x, F, 100)
    np.testing.assert_allclose(res[-1].tension_N, T, rtol=1e-12)
    np.testing.assert_allclose(res[-1].payload_accel, 0.0, atol=1e-12)


def test_rigid_model_reports_pushing():
    """UAVs pushed down hard onto a hanging payload: the rigid model keeps the length and reports a negative
    tension; it does not clip (documented)."""
    spec, x = _hang_vertical(PayloadModel(10.0, INERTIA, disc_attachment_points(3, 1.2, [0, 0, 0], 3)), 1.0)
    F = np.tile(200.0 * E3, (3, 1))
    res = towing.step(spec, x, F, None, None, None, 1e-3, 1)
    assert np.all(res.tension_N < 0.0) and np.all(res.rigid_pushing)
    # free fall of the whole system with 600 N extra downwards, internal forces cancel
    np.testing.assert_allclose(res.payload_accel[3:], (G + 600.0 / 13.0) * E3, atol=1e-9)


# ---------------------------------------------------------------------------------------------------------------
# (4) rigid = the stiff elastic limit
# ---------------------------------------------------------------------------------------------------------------


def test_rigid_agrees_with_stiff_elastic_cables():
    """The swinging 3-UAV system for 2 s, rigid vs elastic with k = 1e5 and 1e6 N/m and stiffness-proportional
    damping c = 1e-3 s * k (cable mode damping ratio ~0.5), dt = 0.1 ms, elastic UAVs started at the static
    stretch T/k.  The elastic trajectory converges to the rigid one like 1/k (the compliance T/k ~ 8e-4 m at
    k = 1e5): measured payload position error 5.9e-5 / 5.9e-6 m, attitude 3.9e-5 / 3.9e-6 rad, so bounds
    2e-4 / 2e-5 (m and rad), and the error must fall > 8x from k = 1e5 to 1e6.  Tensions (after 50 ms, once the
    start transient has decayed; ~83 N peak): measured 0.016 / 6.5e-4 N, bounds 1e-3 / 5e-5 of the peak."""
    rng = np.random.default_rng(4)
    rigid = make_spec(thesis_payload(3))
    xr, F, _ = swinging_state(rigid, rng)
    res_r = run(rigid, xr, F, 200, dt=1e-2 / 10, n_sub=10)  # 2 s in 10 ms calls of 10 x 1 ms
    errs = []
    for k, pos_tol, t_tol in ((1e5, 2e-4, 1e-3), (1e6, 2e-5, 5e-5)):
        el = make_spec(thesis_payload(3), cable_model="elastic", stiffness_N_m=k, damping_N_s_m=1e-3 * k)
        rng = np.random.default_rng(4)
        xe, F_e, _ = swinging_state(el, rng, extra_stretch=lambda T, k=k: T / k)
        np.testing.assert_allclose(F_e, F)
        res_e = run(el, xe, F, 200, dt=1e-4, n_sub=100)
        dr = max(np.linalg.norm(a.x[4:7] - b.x[4:7]) for a, b in zip(res_r, res_e, strict=True))
        dq = max(
            float(rotation_angle_rad(quat_to_dcm(a.x[:4]).T @ quat_to_dcm(b.x[:4])))
            for a, b in zip(res_r, res_e, strict=True)
        )
        tmax = max(a.tension_N.max() for a in res_r)
        dT = max(np.abs(a.tension_N - b.tension_N).max() for a, b in zip(res_r[5:], res_e[5:], strict=True))
        assert dr < pos_tol and dq < pos_tol, (k, dr, dq)
        assert dT < t_tol * tmax, (k, dT, tmax)
        errs.append(dr)
    assert errs[1] < errs[0] / 8.0


# ---------------------------------------------------------------------------------------------------------------
# (5) the multiplier elimination is the thesis' constrained dynamics
# ---------------------------------------------------------------------------------------------------------------


def random_consistent_state(spec, rng):
    n = spec.n
    R = axis_angle_to_dcm(rng.standard_normal(3), rng.uniform(0, np.pi))
    eta = rng.standard_normal((n, 3))
    eta[:, 2] = -np.abs(eta[:, 2]) - 0.5
    eta /= np.linalg.norm(eta, axis=1, keepdims=True)
    r_o = rng.standard_normal(3)
    uav = r_o + spec.payload.attachment_m @ R.T + spec.cable_length_m[:, None] * eta
    ls = None
    if spec.leader is not None:
        ls = np.concatenate([dcm_to_quat(axis_angle_to_dcm(rng.standard_normal(3), 0.3)), r_o + [0, 0, -3.0],
                             rng.standard_normal(3), rng.standard_normal(3)])  # fmt: skip
    return towing.initial_state(
        spec, dcm_to_quat(R), r_o, rng.standard_normal(3), rng.standard_normal(3), uav,
        rng.standard_normal((n, 3)), ls,
    )  # fmt: skip


def damped_leader_spec(n=5, model="rigid", length=1.7):
    wp = disc_attachment_points(3, 0.6, [0.05, 0.0, 0.0], phase_slots=3)
    leader = LeaderBodySpec(2.0, np.diag([0.05, 0.07, 0.09]), 0.4 * wp, wp)
    payload = thesis_payload(n)
    return towing.TowingSpec(
        payload, np.linspace(0.8, 1.4, n), np.linspace(0.9, length, n), cable_model=model, leader=leader,
        payload_damping=(np.array([0.3, 0.4, 0.5]), np.array([1.0, 2.0, 3.0])), stiffness_N_m=3e3,
        damping_N_s_m=20.0,
    )  # fmt: skip


def winch_forces(spec, x, t_w):
    """6-1: rho_j and the world force T_j rho_bar_j on the payload."""
    st = towing.unpack(spec, x)
    Ro, Rl = quat_to_dcm(st.payload_q), quat_to_dcm(st.leader_q)
    rho = (st.leader_r + spec.leader.attach_leader_m @ Rl.T) - (st.payload_r + spec.leader.attach_payload_m @ Ro.T)
    return t_w[:, None] * rho / np.linalg.norm(rho, axis=1, keepdims=True), Ro, Rl


@pytest.mark.parametrize("model", ["rigid", "elastic"])
def test_payload_acceleration_is_the_rigid_body_model_under_the_reported_tensions(model):
    """x_dot of the multibody model vs towline.payload.accel_full: M^-1 (-C - G + sum J_pi^T T_i eta_i + winch +
    damping) with the tensions the model reports, and the UAVs' 5-2, the leader's 6-12.  Elastic: the tensions are
    recomputed independently from the spring-damper law.  1e-10 relative: round-off only."""
    rng = np.random.default_rng(5)
    spec = damped_leader_spec(model=model)
    n = spec.n
    for _ in range(20):
        x = random_consistent_state(spec, rng)
        if model == "elastic":  # stretch some cables, slacken one
            L = towing.layout(spec)
            x[L.uav_pos] += 0.05 * rng.standard_normal(3 * n)
        F_u = 10 * rng.standard_normal((n, 3))
        F_l, tau_l, t_w = rng.standard_normal(3), rng.standard_normal(3), rng.uniform(0, 20, 3)
        xdot, T = towing.derivative(spec, x, F_u, F_l, tau_l, t_w)
        st = towing.unpack(spec, x)
        R = quat_to_dcm(st.payload_q)
        d = st.uav_pos - (st.payload_r + spec.payload.attachment_m @ R.T)
        Ln = np.linalg.norm(d, axis=1)
        eta = d / Ln[:, None]
        if model == "elastic":
            arm_vel = (R @ np.cross(st.payload_omega, spec.payload.attachment_m).T).T  # omega x R p, world
            Ld = np.sum(eta * (st.uav_vel - st.payload_v - arm_vel), axis=1)
            spring = spec.stiffness_N_m * (Ln - spec.cable_length_m) + spec.damping_N_s_m * Ld
            T_ref = np.where(Ln > spec.cable_length_m, np.maximum(spring, 0.0), 0.0)
            np.testing.assert_allclose(T, T_ref, rtol=1e-10, atol=1e-10)
        f_w, _, Rl = winch_forces(spec, x, t_w)
        lam_om, lam_r = spec.payload_damping
        wrench = np.einsum("nij,nj->i", adjoint_transpose(R, spec.payload.attachment_m), T[:, None] * eta)
        wrench += np.einsum("nij,nj->i", adjoint_transpose(R, spec.leader.attach_payload_m), f_w)
        wrench += np.concatenate([-lam_om @ st.payload_omega, -lam_r @ st.payload_v])
        nu = np.concatenate([st.payload_omega, st.payload_v])
        ref = accel_full(spec.payload, nu, wrench)
        L = towing.layout(spec)
        np.testing.assert_allclose(xdot[7:13], ref, rtol=1e-10, atol=1e-10 * np.abs(ref).max())
        uav_ref = (F_u + spec.uav_mass_kg[:, None] * G * E3 - T[:, None] * eta) / spec.uav_mass_kg[:, None]
        np.testing.assert_allclose(xdot[L.uav_vel].reshape(n, 3), uav_ref, rtol=1e-10, atol=1e-10)
        lead = PayloadModel(spec.leader.mass_kg, spec.leader.inertia_kgm2, spec.leader.attach_leader_m)
        w_l = np.einsum("nij,nj->i", adjoint_transpose(Rl, spec.leader.attach_leader_m), -f_w)
        w_l += np.concatenate([tau_l, F_l])
        ref_l = accel_full(lead, np.concatenate([st.leader_omega, st.leader_v]), w_l)
        np.testing.assert_allclose(xdot[L.leader_omega.start + 3 : L.leader.stop], ref_l[3:], rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(xdot[L.leader_omega], ref_l[:3], rtol=1e-10, atol=1e-10)


def kkt_reference(spec, x, F_u):
    """C-8 literally: [[M, J^T], [J, 0]] [nu_dot; lambda] = [F; -J_dot nu] with J (C-5) and J_dot (C-6) as
    dense matrices, solved as one system; returns (nu_dot, lambda)."""
    n = spec.n
    st = towing.unpack(spec, x)
    R = quat_to_dcm(st.payload_q)
    Om, p = st.payload_omega, spec.payload.attachment_m
    I_o, m_o = spec.payload.inertia_kgm2, spec.payload.mass_kg
    M = block_diag(I_o, m_o * np.eye(3), *[m * np.eye(3) for m in spec.uav_mass_kg])
    nu = np.concatenate([Om, st.payload_v, st.uav_vel.ravel()])
    F = np.concatenate([-np.cross(Om, I_o @ Om), m_o * G * E3, (F_u + spec.uav_mass_kg[:, None] * G * E3).ravel()])
    J = np.zeros((n, 6 + 3 * n))
    Jd = np.zeros((n, 6 + 3 * n))
    for i in range(n):
        s = st.payload_r + R @ p[i] - st.uav_pos[i]
        s_dot = st.payload_v - R @ hat(p[i]) @ Om - st.uav_vel[i]
        B = np.zeros((3, 6 + 3 * n))
        B[:, :3] = -R @ hat(p[i])
        B[:, 3:6] = np.eye(3)
        B[:, 6 + 3 * i : 9 + 3 * i] = -np.eye(3)
        B2 = np.zeros((3, 6 + 3 * n))
        B2[:, :3] = -R @ hat(Om) @ hat(p[i])
        J[i] = s @ B
        Jd[i] = s_dot @ B + s @ B2
    K = np.block([[M, J.T], [J, np.zeros((n, n))]])
    sol = np.linalg.solve(K, np.concatenate([F, -Jd @ nu]))
    return sol[: 6 + 3 * n], sol[6 + 3 * n :]


def test_rigid_derivative_equals_the_thesis_kkt_system():
    """The Cholesky elimination of the multipliers (J M^-1 J^T lambda = J M^-1 F + b) equals the dense C-8 block
    solve, and the reported tension is lambda * l (C-4 erratum; l between 0.9 and 2.5 m here).  Measured 9e-16
    relative; bound 1e-11 (the KKT matrix is indefinite and less well conditioned than J M^-1 J^T)."""
    rng = np.random.default_rng(6)
    payload = thesis_payload(6)
    spec = towing.TowingSpec(payload, np.linspace(0.8, 1.6, 6), np.linspace(0.9, 2.5, 6))
    for _ in range(20):
        x = random_consistent_state(spec, rng)
        F_u = 20 * rng.standard_normal((6, 3))
        xdot, T = towing.derivative(spec, x, F_u)
        nu_dot, lam = kkt_reference(spec, x, F_u)
        L = towing.layout(spec)
        got = np.concatenate([xdot[7:13], xdot[L.uav_vel]])
        np.testing.assert_allclose(got, nu_dot, rtol=1e-11, atol=1e-11 * np.abs(nu_dot).max())
        np.testing.assert_allclose(T, lam * spec.cable_length_m, rtol=1e-11, atol=1e-11 * np.abs(T).max())


# ---------------------------------------------------------------------------------------------------------------
# (6) the leader body and the winches
# ---------------------------------------------------------------------------------------------------------------


def linear_momentum(spec, x):
    st = towing.unpack(spec, x)
    return (spec.payload.mass_kg * st.payload_v + spec.leader.mass_kg * st.leader_v
            + spec.uav_mass_kg @ st.uav_vel)  # fmt: skip


def angular_momentum(spec, x):
    """About the world origin: sum of R I Omega + r x m v over the rigid bodies, r x m v of the UAVs."""
    st = towing.unpack(spec, x)
    Ro, Rl = quat_to_dcm(st.payload_q), quat_to_dcm(st.leader_q)
    h = Ro @ spec.payload.inertia_kgm2 @ st.payload_omega + spec.payload.mass_kg * np.cross(st.payload_r, st.payload_v)
    h += Rl @ spec.leader.inertia_kgm2 @ st.leader_omega + spec.leader.mass_kg * np.cross(st.leader_r, st.leader_v)
    h += np.sum(spec.uav_mass_kg[:, None] * np.cross(st.uav_pos, st.uav_vel), axis=0)
    return h


@pytest.mark.parametrize("model", ["rigid", "elastic"])
def test_winch_tensions_are_internal_linear_momentum(model):
    """Leader + payload (+ 5 UAVs) under held leader force/torque, UAV forces and winch tensions, no damping:
    the total linear momentum changes exactly by (sum m g e3 + F_l + sum F_i) t; the winch and cable tensions are
    internal.  RK4 integrates a constant rate exactly and the mass-metric projection keeps momentum: measured
    1e-15 relative; bound 1e-13 (round-off over 1000 steps)."""
    rng = np.random.default_rng(7)
    spec = damped_leader_spec(model=model)
    spec = towing.TowingSpec(spec.payload, spec.uav_mass_kg, spec.cable_length_m, cable_model=model,
                             leader=spec.leader, stiffness_N_m=3e3, damping_N_s_m=20.0)  # fmt: skip
    x = random_consistent_state(spec, rng)
    F_u, F_l, tau_l = 5 * rng.standard_normal((5, 3)), rng.standard_normal(3), rng.standard_normal(3)
    t_w = np.array([15.0, 25.0, 35.0])
    P0 = linear_momentum(spec, x)
    res = run(spec, x, F_u, 1000, fl=F_l, tl=tau_l, tw=t_w)
    m_tot = spec.payload.mass_kg + spec.leader.mass_kg + spec.uav_mass_kg.sum()
    P_ref = P0 + 1.0 * (m_tot * G * E3 + F_l + F_u.sum(axis=0))
    np.testing.assert_allclose(linear_momentum(spec, res[-1].x), P_ref, rtol=1e-13, atol=1e-13 * np.abs(P_ref).max())
    np.testing.assert_array_equal(res[-1].winch_tension_applied_N, t_w)


def test_winch_and_cables_conserve_angular_momentum_in_zero_gravity():
    """g = 0, no forces or torques on the bodies, winch tensions held: angular momentum about the origin is
    conserved (tensions are central: along the cable through both attachment points), which checks the sign and
    lever arm of every winch and cable torque.  RK4 at 1 ms over 1 s (~dt^4): measured 2e-12 relative; bound
    1e-10."""
    rng = np.random.default_rng(8)
    base = damped_leader_spec()
    payload = thesis_payload(5, gravity=0.0)
    spec = towing.TowingSpec(payload, base.uav_mass_kg, base.cable_length_m, leader=base.leader)
    x = random_consistent_state(spec, rng)
    H0 = angular_momentum(spec, x)
    res = run(spec, x, np.zeros((5, 3)), 1000, tw=np.array([5.0, 10.0, 15.0]))
    np.testing.assert_allclose(angular_momentum(spec, res[-1].x), H0, rtol=1e-10, atol=1e-10 * np.linalg.norm(H0))
    assert np.abs(res[-1].x - x).max() > 0.1  # it moved


def test_winch_pulls_the_payload_towards_the_leader_and_clips_negative_commands():
    """No single cables (n = 0), g = 0, bodies at rest: the payload accelerates by +sum T_j rho_bar_j / m_o, the
    leader by the opposite force / m_l (6-12, 6-13 at rest).  A negative command is clipped to 0 and reported, and
    gives the same motion as commanding 0."""
    payload = PayloadModel(10.0, INERTIA, np.zeros((0, 3)), gravity_m_s2=0.0)
    wp = disc_attachment_points(3, 0.6, [0.0, 0.0, 0.0], phase_slots=3)
    leader = LeaderBodySpec(2.0, np.diag([0.05, 0.07, 0.09]), 0.4 * wp, wp)
    spec = towing.TowingSpec(payload, np.zeros(0), np.zeros(0), leader=leader)
    ls = np.zeros(13)
    ls[0], ls[6] = 1.0, -2.0
    x = towing.initial_state(spec, [1, 0, 0, 0], np.zeros(3), np.zeros(3), np.zeros(3), np.zeros((0, 3)),
                             np.zeros((0, 3)), ls)  # fmt: skip
    cmd = np.array([-5.0, 10.0, 20.0])
    xdot, _ = towing.derivative(spec, x, np.zeros((0, 3)), None, None, cmd)
    f_w, _, _ = winch_forces(spec, x, np.array([0.0, 10.0, 20.0]))
    np.testing.assert_allclose(xdot[10:13], f_w.sum(axis=0) / 10.0, atol=1e-14)
    np.testing.assert_allclose(xdot[-3:], -f_w.sum(axis=0) / 2.0, atol=1e-14)
    assert xdot[12] < 0.0  # the leader is above (NED z = -2): the payload is pulled up
    a = towing.step(spec, x, np.zeros((0, 3)), None, None, cmd, 1e-3, 10)
    b = towing.step(spec, x, np.zeros((0, 3)), None, None, np.maximum(cmd, 0.0), 1e-3, 10)
    np.testing.assert_array_equal(a.winch_tension_applied_N, [0.0, 10.0, 20.0])
    np.testing.assert_array_equal(a.winch_clipped, [True, False, False])
    assert not b.winch_clipped.any()
    np.testing.assert_array_equal(a.x, b.x)


def test_winch_cables_outside_the_kernel_are_the_kernels_cables():
    """``winch_cables`` (the SITL server steps the bodies apart) against the coupled kernel: turning, moving bodies,
    g = 0, no damping, no other input, so the kernel's payload and leader accelerations are the winch forces alone
    (6-12, 6-13); the reported length rates against a central difference of the lengths along the twists."""
    rng = np.random.default_rng(11)
    payload = PayloadModel(10.0, INERTIA, np.zeros((0, 3)), gravity_m_s2=0.0)
    wp = disc_attachment_points(3, 0.6, [0.1, 0.0, 0.0], phase_slots=3)
    leader = LeaderBodySpec(2.0, np.diag([0.05, 0.07, 0.09]), 0.4 * wp, wp)
    spec = towing.TowingSpec(payload, np.zeros(0), np.zeros(0), leader=leader)
    for _ in range(5):
        ls = np.concatenate([dcm_to_quat(axis_angle_to_dcm(rng.normal(size=3), 0.4)), [0.2, -0.1, -1.5],
                             rng.normal(size=3), rng.normal(size=3)])  # fmt: skip
        qo = dcm_to_quat(axis_angle_to_dcm(rng.normal(size=3), 0.3))
        om_o, v_o = rng.normal(size=3), rng.normal(size=3)
        x = towing.initial_state(spec, qo, np.zeros(3), om_o, v_o, np.zeros((0, 3)), np.zeros((0, 3)), ls)
        st = towing.unpack(spec, x)
        t_w = rng.uniform(5.0, 50.0, 3)
        xdot, _ = towing.derivative(spec, x, np.zeros((0, 3)), None, None, t_w)
        args = (st.payload_q, st.payload_r, st.payload_omega, st.payload_v, st.leader_q, st.leader_r,
                st.leader_omega, st.leader_v)  # fmt: skip
        f, length, rate = towing.winch_cables(leader, *args, t_w)
        f_ref, _, _ = winch_forces(spec, x, t_w)
        np.testing.assert_allclose(f, f_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(xdot[10:13], f.sum(axis=0) / 10.0, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(xdot[-3:], -f.sum(axis=0) / 2.0, rtol=1e-12, atol=1e-12)
        h = 1e-6  # the lengths along the state's own derivative (its kinematics), central difference
        lp = towing.winch_cables(leader, *_along(spec, x, xdot, h), t_w)[1]
        lm = towing.winch_cables(leader, *_along(spec, x, xdot, -h), t_w)[1]
        np.testing.assert_allclose(rate, (lp - lm) / (2 * h), rtol=1e-6, atol=1e-8)
        assert np.all(length > 0.0)


def _along(spec, x, xdot, h):
    y = x + h * xdot
    st = towing.unpack(spec, y)
    return (st.payload_q / np.linalg.norm(st.payload_q), st.payload_r, st.payload_omega, st.payload_v,
            st.leader_q / np.linalg.norm(st.leader_q), st.leader_r, st.leader_omega, st.leader_v)  # fmt: skip


def test_leader_inputs_without_a_leader_are_rejected():
    spec = make_spec(thesis_payload(3))
    x, F, _ = swinging_state(spec, np.random.default_rng(0))
    with pytest.raises(ValueError, match="no leader"):
        towing.step(spec, x, F, None, None, np.ones(3), 1e-3, 1)
    with pytest.raises(ValueError, match="shape"):
        towing.step(spec, x, F[:2], None, None, None, 1e-3, 1)


# ---------------------------------------------------------------------------------------------------------------
# (7) energy() and the elastic cable law
# ---------------------------------------------------------------------------------------------------------------


def test_energy_definition():
    """energy() of a hand-built state: 1/2 Omega.I Omega + 1/2 m v^2 per body, -m g z (NED: higher = more), and
    1/2 k (L - l)^2 for a stretched elastic cable only (a slack one stores nothing)."""
    p = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    payload = PayloadModel(4.0, np.diag([1.0, 2.0, 3.0]), p)
    spec = towing.TowingSpec(payload, np.array([1.5, 0.5]), np.array([1.0, 1.0]), cable_model="elastic",
                             stiffness_N_m=100.0)  # fmt: skip
    uav = np.array([[1.0, 0.0, -11.2], [-1.0, 0.0, -10.5]])  # cable 1 stretched 0.2 m, cable 2 slack
    x = towing.initial_state(spec, [1, 0, 0, 0], [0, 0, -10.0], [1.0, 0.0, 2.0], [0.0, 3.0, 0.0], uav,
                             [[1.0, 0.0, 0.0], [0.0, 0.0, 2.0]])  # fmt: skip
    ke = 0.5 * (1.0 * 1 + 3.0 * 4) + 0.5 * 4.0 * 9 + 0.5 * 1.5 * 1 + 0.5 * 0.5 * 4
    pe = -G * (4.0 * -10.0 + 1.5 * -11.2 + 0.5 * -10.5)
    el = 0.5 * 100.0 * 0.2**2
    assert towing.energy(spec, x) == pytest.approx(ke + pe + el, rel=1e-13)
    rigid = towing.TowingSpec(payload, np.array([1.5, 0.5]), np.array([1.0, 1.0]))
    x_r = towing.initial_state(rigid, [1, 0, 0, 0], [0, 0, -10.0], [1.0, 0.0, 2.0], [0.0, 3.0, 0.0], uav,
                               [[1.0, 0.0, 0.0], [0.0, 0.0, 2.0]], project_onto_constraints=False)  # fmt: skip
    assert towing.energy(rigid, x_r) == pytest.approx(ke + pe, rel=1e-13)


def test_elastic_cables_only_pull():
    """cable_forces_elastic: slack -> 0; taut and shortening fast enough that k dL + c dL/dt < 0 -> 0, not a push;
    taut -> k (L - l) + c dL/dt along eta, equal and opposite on UAV and payload."""
    p = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    payload = PayloadModel(1.0, np.eye(3), p)
    spec = towing.TowingSpec(payload, np.ones(3), np.ones(3), cable_model="elastic", stiffness_N_m=1000.0,
                             damping_N_s_m=10.0)  # fmt: skip
    uav = np.array([[0.0, 0.0, -0.9], [0.0, 0.0, -1.01], [0.0, 0.0, -1.01]])
    vel = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 5.0], [0.0, 0.0, -0.5]])  # NED: +z moves down, towards the payload
    f_uav, f_pay, T = towing.cable_forces_elastic(spec, [1, 0, 0, 0], np.zeros(3), np.zeros(3), np.zeros(3), uav, vel)
    np.testing.assert_allclose(T, [0.0, 0.0, 1000.0 * 0.01 + 10.0 * 0.5], rtol=1e-12)
    np.testing.assert_allclose(f_pay[2], [0.0, 0.0, -T[2]], rtol=1e-12)  # up, towards the UAV
    np.testing.assert_allclose(f_uav, -f_pay)


def test_divergence_and_bad_specs_are_reported():
    """A step far beyond RK4's stability limit (k = 1e7 N/m on 1 kg at 10 ms: omega dt ~ 30) raises instead of
    returning inf/NaN; inconsistent specs are rejected at construction."""
    spec = make_spec(thesis_payload(3), cable_model="elastic", stiffness_N_m=1e7, damping_N_s_m=0.0)
    x, F, _ = swinging_state(spec, np.random.default_rng(0), extra_stretch=lambda T: T / 1e7)
    with pytest.raises(FloatingPointError, match="diverged"):
        for _ in range(200):
            x = towing.step(spec, x, F, None, None, None, 1e-2, 1).x
    payload = thesis_payload(3)
    with pytest.raises(ValueError, match="uav_mass_kg"):
        towing.TowingSpec(payload, np.ones(2), np.ones(3))
    with pytest.raises(ValueError, match="cable_model"):
        towing.TowingSpec(payload, np.ones(3), np.ones(3), cable_model="rope")
    with pytest.raises(ValueError, match="cable_length_m"):
        towing.TowingSpec(payload, np.ones(3), np.array([1.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="leader_state"):
        towing.initial_state(
            towing.TowingSpec(payload, np.ones(3), np.ones(3), leader=damped_leader_spec().leader),
            [1, 0, 0, 0],
            np.zeros(3),
            np.zeros(3),
            np.zeros(3),
            np.zeros((3, 3)),
            np.zeros((3, 3)),
        )
