"""The compiled closed loop of the chapter 2-4 study (``mission.study._closed_loop``) against the laws the
agents run: each compiled kernel against its per-agent law on the same inputs (1e-12), and whole studies
against the step-by-step Python loop through those laws (``run_study(..., compiled=False)``)."""

from __future__ import annotations

import numpy as np
import pytest

from agents.laws.consensus import (
    GeometricState,
    Reference,
    geometric_inputs_kernel,
    geometric_step_kernel,
    jt_rows_kernel,
    mrp_acceleration_step_kernel,
    ndi_velocity_rk4_kernel,
)
from agents.laws.ikp import leader_reference
from agents.laws.setup import build_laws, payload_model
from agents.laws.winch import WINCH_KERNEL_ROWS, LeaderBodyState, build_winch_leader, winch_command_kernel
from agents.laws.wrench import (
    ControlInputs,
    attachment_forces,
    attachment_forces_kernel,
    compensation_kernel,
    gain_feedback_kernel,
    ndi_matrices_kernel,
    ndi_wrench,
    pd_wrench,
)
from mission.catalog import load_scenario
from mission.study import run_study
from mission.towing_study import compiles
from towline.attitude import axis_angle_to_dcm, dcm_to_mrp, dcm_to_mrp_batch, quat_to_dcm, quat_to_mrp, so3_exp
from towline.measurement import PayloadMeasurement

TOL = 1e-12  # the bar for "the same law": the kernels sum in other orders than numpy/BLAS (~1e-16)
FAMILIES = {
    "mrp_acceleration": "ch2_underactuated",
    "geometric_acceleration": "ch3_geometric",
    "mrp_velocity": "ch4_velocity_observer",
    "ndi_velocity": "ch4_ndi",
}


def random_measurement(rng: np.random.Generator) -> PayloadMeasurement:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    q *= np.sign(q[0])
    return PayloadMeasurement(
        t_s=1.0,
        sigma=quat_to_mrp(q),
        R=quat_to_dcm(q),
        omega_rad_s=rng.normal(size=3),
        position_m=rng.normal(size=3),
        velocity_m_s=rng.normal(size=3),
        omega_dot_rad_s2=rng.normal(size=3),
        accel_m_s2=rng.normal(size=3) + [0.0, 0.0, 9.81],
    )


def close(a, b):
    np.testing.assert_allclose(a, b, rtol=TOL, atol=TOL * max(1.0, float(np.max(np.abs(b)))))


@pytest.mark.parametrize("seed", range(5))
def test_observer_kernels_are_the_observers(seed):
    rng = np.random.default_rng(seed)
    meas = random_measurement(rng)
    dt = 1e-3 * (1 + seed)
    for family, name in FAMILIES.items():
        sc = load_scenario(name, ["law.epsilon=0.03"] if family == "mrp_acceleration" else [])
        obs = build_laws(sc).observer
        n = sc.agents.n_followers
        if family == "mrp_acceleration":
            e = rng.normal(size=(n, 6))
            out = np.empty_like(e)
            mrp_acceleration_step_kernel(e, obs.gamma, obs.k_sum, obs.zeta_sum, obs.epsilon, meas.Xi, meas.Xi_inv,
                                         meas.nu, meas.nu_dot, dt, out)  # fmt: skip
            close(out, obs.step(e, meas, dt))
            err = np.empty_like(e)
            jt_rows_kernel(meas.Xi, e, err)
            close(err, obs.control_inputs(e, meas).error6)
        elif family == "geometric_acceleration":
            E = so3_exp(rng.normal(size=(n, 3)) * 2.0)
            e_r = rng.normal(size=(n, 3))
            E_out, er_out = np.empty_like(E), np.empty_like(e_r)
            gamma_r = np.ascontiguousarray(obs.gamma_r)
            geometric_step_kernel(E, e_r, obs.gamma_R, obs.k_sum, obs.zeta_sum, gamma_r, obs.K_r_sum, obs.beta_sum,
                                  meas.nu, meas.nu_dot, dt, E_out, er_out)  # fmt: skip
            want = obs.step(GeometricState(E, e_r), meas, dt)
            close(E_out, want.E)
            close(er_out, want.e_r)
            err = np.empty((n, 6))
            geometric_inputs_kernel(E, e_r, err)
            close(err, obs.control_inputs(GeometricState(E, e_r), meas).error6)
        elif family == "ndi_velocity":
            x = rng.normal(size=(n, 12))
            g_nu = np.ascontiguousarray(obs.gamma_nu)
            g_e = np.ascontiguousarray(obs.gamma_e)
            close(ndi_velocity_rk4_kernel(x, g_nu, g_e, obs.k_sum, obs.zeta_sum, meas.q_dot, dt), obs.step(x, meas, dt))
        else:  # MrpVelocityObserver.step is its compiled kernel already; its control inputs:
            x = rng.normal(size=(n, 12))
            err = np.empty((n, 6))
            jt_rows_kernel(meas.Xi, x[:, 6:], err)
            close(err, obs.control_inputs(x, meas).error6)


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("law", ["pd", "ndi"])
def test_wrench_kernels_are_the_wrench_laws(seed, law):
    rng = np.random.default_rng(100 + seed)
    meas = random_measurement(rng)
    sc = load_scenario("ch4_ndi" if law == "ndi" else "ch2_underactuated", ["payload.inertia_kgm2=[6.3, 7.1, 12.6]"])
    laws = build_laws(sc)
    model = payload_model(sc)
    g = laws.follower_gains
    n = g.K.shape[0]
    inputs = ControlInputs(rng.normal(size=(n, 6)), rng.normal(size=(n, 6)))
    A, comp = np.empty((6, 6)), np.empty(6)
    I, m, grav = model.inertia_kgm2, model.mass_kg, model.gravity_m_s2
    if law == "ndi":
        ndi_matrices_kernel(I, m, grav, meas.sigma, meas.Xi, meas.nu, float(laws.n_agents), A, comp)
        want = ndi_wrench(model, meas, inputs, g, laws.n_agents)
    else:
        compensation_kernel(I, m, grav, meas.nu, float(laws.n_agents), comp)
        A[:] = model.mass_tensor
        want = pd_wrench(model, meas, inputs, g, laws.n_agents)
    total, fb = np.empty((n, 6)), np.empty((n, 6))
    gain_feedback_kernel(A, g.zeta, g.K, inputs.error6, inputs.rate6, comp, total, fb)
    close(total, want.total)
    close(fb, want.feedback)
    # one measured rate for every row, as the followers' pd laws feed back
    shared = ControlInputs(inputs.error6, meas.nu)
    gain_feedback_kernel(A, g.zeta, g.K, shared.error6, meas.nu.reshape(1, 6), comp, total, fb)
    want = (ndi_wrench if law == "ndi" else pd_wrench)(model, meas, shared, g, laws.n_agents)
    close(total, want.total)
    F = np.empty((n, 3))
    attachment_forces_kernel(np.ascontiguousarray(model.distribution_body), meas.R, want.total, float(n), F)
    close(F, attachment_forces(model, meas.R, want.total))


def test_dcm_to_mrp_batch_is_dcm_to_mrp_at_the_singular_angles():
    rng = np.random.default_rng(7)
    axes = rng.normal(size=(500, 3))
    angles = np.concatenate([rng.uniform(-np.pi, np.pi, 494), [0.0, np.pi, -np.pi, 1e-9, np.pi - 1e-9, 2.0]])
    R = axis_angle_to_dcm(axes / np.linalg.norm(axes, axis=-1, keepdims=True), angles)
    R = np.concatenate([R, np.eye(3)[None], np.diag([1.0, -1.0, -1.0])[None]])  # identity; 180 deg about x
    np.testing.assert_array_equal(dcm_to_mrp_batch(R), dcm_to_mrp(R))  # the same operations: bit for bit
    np.testing.assert_array_equal(dcm_to_mrp_batch(R.reshape(-1, 2, 3, 3)), dcm_to_mrp(R.reshape(-1, 2, 3, 3)))


SERIES = ("state", "mrp", "ref", "leader_wrench", "leader_feedback", "leader_error6", "estimates", "follower_command")


@pytest.mark.parametrize(
    "name, extra",
    [
        ("ch2_full_actuation", []),
        ("ch2_underactuated", []),
        ("ch2_underactuated", ["reference.shaping='smooth'", "reference.transition_s=0.5"]),
        ("ch3_geometric", []),
        ("ch4_velocity_observer", []),
        ("ch4_ndi", []),
        ("ch2_underactuated", ["rates.control_rate_hz=250"]),  # four physics steps per control period
    ],
)
@pytest.mark.parametrize("alone", [False, True])
def test_compiled_study_is_the_python_loop(name, extra, alone):
    sc = load_scenario(name, ["scenario.duration_s=1.2", "reference.step_time_s=0.4", *extra])
    a = run_study(sc, alone, progress=False, compiled=True)
    b = run_study(sc, alone, progress=False, compiled=False)
    assert np.array_equal(a.t_s, b.t_s)
    for f in SERIES:
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape, f
        # the same laws in the same order; sums over agents and 6x6 products associate differently from
        # numpy/BLAS (~1e-16 a step), and the closed loop does not amplify that over 1.2 s
        scale = float(np.max(np.abs(y))) if y.size else 1.0
        np.testing.assert_allclose(x, y, rtol=1e-10, atol=1e-10 * max(1.0, scale), err_msg=f)


def test_compiled_study_reports_divergence_as_the_python_loop_does():
    sc = load_scenario("ch2_underactuated", ["scenario.duration_s=1", "law.k_sum=9000"])
    with pytest.raises(FloatingPointError) as a:
        run_study(sc, progress=False)
    with pytest.raises(FloatingPointError) as b:
        run_study(sc, progress=False, compiled=False)
    assert str(a.value) == str(b.value) and "diverged at t = 0.300 s" in str(a.value)


TOWING_SERIES = ("uav_pos", "uav_force", "tension", "cable_err_deg", "leader_uav_force")


@pytest.mark.parametrize(
    "name, extra",
    [
        ("ch5_three_leaders", []),
        ("ch5_three_leaders", ["cables.law='centralized'"]),
        ("ch5_three_leaders_ten_followers", []),
        ("ch5_three_leaders_ten_followers", ["law.family='mrp_acceleration'", "model_error.mass_scale=1.1"]),
        ("ch5_three_leaders", ["cables.model='elastic'"]),
    ],
)
@pytest.mark.parametrize("alone", [False, True])
def test_compiled_towing_study_is_the_python_loop(name, extra, alone):
    sc = load_scenario(name, ["scenario.duration_s=1.2", "reference.step_time_s=0.4", *extra])
    a = run_study(sc, alone, progress=False, compiled=True)
    b = run_study(sc, alone, progress=False, compiled=False)
    pairs = [(f, getattr(a, f), getattr(b, f)) for f in SERIES]
    pairs += [(f, getattr(a.towing, f), getattr(b.towing, f)) for f in TOWING_SERIES]
    for f, x, y in pairs:
        assert x.shape == y.shape, f
        scale = float(np.max(np.abs(y))) if y.size else 1.0
        # as for the chapter 2-4 loop; cable_err_deg is an arccos near 1, whose slope turns 1e-16 in the cosine
        # into ~1e-8 deg: compared absolutely at 1e-6 deg
        if f == "cable_err_deg":
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-6, err_msg=f)
        else:
            np.testing.assert_allclose(x, y, rtol=1e-10, atol=1e-10 * max(1.0, scale), err_msg=f)


def winch_kernel_command(law, meas, x_l: np.ndarray, ref: Reference) -> dict:
    """``winch_command_kernel`` on the inputs ``WinchLeaderLaw.command`` reads, its rows by name."""
    sol = law.ikp(ref.R)
    r_l_des, R_l_des = leader_reference(sol, ref.r)
    out = np.empty((8, 3))
    b = law.body
    winch_command_kernel(meas.R, meas.position_m, meas.omega_rad_s, meas.velocity_m_s, x_l, b.attach_leader_m,
                         b.attach_payload_m, sol.cable_lengths_m, sol.tensions_N, sol.cable_dirs, r_l_des, R_l_des,
                         law.kernel_gains, out)  # fmt: skip
    return dict(zip(WINCH_KERNEL_ROWS, out, strict=True))


@pytest.mark.parametrize("name", ["ch6_single_leader", "ch6_single_leader_ten_followers"])
def test_winch_kernel_is_the_winch_law(name):
    """``winch_command_kernel`` (the study's compiled loop) against ``WinchLeaderLaw.command`` (the SITL winch
    agent's law) on the same random payload measurements, leader states and references: every WinchCommand field
    to 1e-12.  The leader's velocities are spread so that some winch commands come out negative (the clipped
    branch of the wrenches) and some positive."""
    rng = np.random.default_rng(18)
    sc = load_scenario(name)
    law = build_winch_leader(sc)
    signs = set()
    for _ in range(6):
        ref_R = axis_angle_to_dcm(rng.normal(size=3), np.radians(rng.uniform(0.0, 30.0)))
        ref = Reference(dcm_to_mrp(ref_R), ref_R, rng.normal(size=3))
        meas = random_measurement(rng)
        x_l = law.initial_state(rng.normal(size=3))
        x_l[:4] = rng.normal(size=4)
        x_l[:4] /= np.linalg.norm(x_l[:4])
        x_l[4:7] += meas.position_m + 0.3 * rng.normal(size=3)
        x_l[7:10] = rng.normal(size=3)
        x_l[10:13] = meas.velocity_m_s + 2.0 * rng.normal(size=3)  # k_d |rho_dot| ~ 50 N against ~10-100 N
        cmd = law.command(LeaderBodyState(x_l[:4], x_l[4:7], x_l[7:10], x_l[10:13]), meas, ref)
        signs |= set(np.sign(cmd.tension_N))
        got = winch_kernel_command(law, meas, x_l, ref)
        close(got["force_N"], cmd.force_N)
        close(got["torque_Nm"], cmd.torque_Nm)
        close(got["tension_N"], cmd.tension_N)
        close(np.concatenate([got["payload_torque"], got["payload_force"]]), cmd.payload_wrench)
        close(np.concatenate([got["feedback_torque"], got["feedback_force"]]), cmd.payload_feedback_wrench)
        close(got["length_error_m"], cmd.length_error_m)
    assert {-1.0, 1.0} <= signs, "both sides of the winch's clipping exercised"


@pytest.mark.parametrize(
    "name, extra",
    [
        ("ch6_single_leader", []),
        ("ch6_single_leader_ten_followers", []),
        ("ch6_single_leader_ten_followers", ["law.family='mrp_acceleration'", "model_error.mass_scale=1.1"]),
    ],
)
@pytest.mark.parametrize("alone", [False, True])
def test_compiled_winch_study_is_the_python_loop(name, extra, alone):
    """Chapter 6's winch leader through the compiled loop against the step-by-step Python loop (its per-agent
    laws), as the chapter 5 studies above, the winch's own series included."""
    sc = load_scenario(name, ["scenario.duration_s=1.2", "reference.step_time_s=0.4", *extra])
    assert compiles(sc, alone)
    a = run_study(sc, alone, progress=False, compiled=True)
    b = run_study(sc, alone, progress=False, compiled=False)
    series_a, series_b = a.towing.series(), b.towing.series()
    assert series_a.keys() == series_b.keys() and "winch_tension" in series_b
    pairs = [(f, getattr(a, f), getattr(b, f)) for f in SERIES] + [(f, series_a[f], series_b[f]) for f in series_b]
    for f, x, y in pairs:
        assert x.shape == y.shape, f
        scale = float(np.max(np.abs(y))) if y.size else 1.0
        # as for chapter 5 above (cable_err_deg: an arccos near 1, compared absolutely)
        if f == "cable_err_deg":
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-6, err_msg=f)
        else:
            np.testing.assert_allclose(x, y, rtol=1e-10, atol=1e-10 * max(1.0, scale), err_msg=f)


def test_the_winch_mrp_torque_law_keeps_the_python_loop():
    """The winch's MRP torque law (B-95) has no kernel: ``compiles`` says so and the study runs the Python loop."""
    sc = load_scenario("ch6_single_leader", ["scenario.duration_s=0.2", "winch_leader.torque_law='mrp'"])
    assert not compiles(sc)
    a = run_study(sc, progress=False, compiled=True)
    b = run_study(sc, progress=False, compiled=False)
    np.testing.assert_array_equal(a.state, b.state)


def test_every_shipped_towing_scenario_runs_the_compiled_loop():
    """What benchmarks/study_speed.py times: every shipped chapter 5-6 scenario (and its benchmark run) goes
    through the compiled loop, the winch leader's included."""
    from mission.catalog import shipped

    towed = [load_scenario(name) for name in shipped()]
    towed = [sc for sc in towed if sc.towed]
    assert {sc.agents.leader_kind for sc in towed} == {"uav", "winch"}
    for sc in towed:
        assert compiles(sc) and compiles(sc, alone=True), sc.name
