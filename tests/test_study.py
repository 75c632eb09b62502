"""Whole studies against the thesis' claims (chapters 2-4) and the disagreement
dynamics (2-37, 4-17, 4-29) against the closed-loop simulation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from agents.laws.setup import build_laws, initial_guesses, payload_model
from mission.catalog import load_scenario
from mission.lockstep import measure
from mission.metrics import errors, stays_below_from, summarize
from mission.study import run_study
from towline.attitude import mrp_kinematics, rotation_angle_rad

CONVERGED_POS_M = 1e-4  # issue 2: final errors below 1e-4 m and 0.01 deg
CONVERGED_ATT_DEG = 0.01


def study(name, *extra, bench=False):
    sc = load_scenario(name, list(extra))
    res = run_study(sc, progress=False)
    b = run_study(sc, alone=True, progress=False) if bench else None
    return sc, res, summarize(res, b)


def disagreement_vectors(est):
    return est - est.mean(axis=1, keepdims=True)


@pytest.fixture(scope="module")
def ch2():
    return study("ch2_underactuated", bench=True)


def test_ch2_converges_and_amplifies(ch2):
    sc, res, s = ch2
    assert s["payload"]["final_position_error_m"] < CONVERGED_POS_M
    assert s["payload"]["final_attitude_error_deg"] < CONVERGED_ATT_DEG
    a = s["amplification"]
    n = sc.agents.n_agents
    # the leader's force is lowered by about the number of agents (thesis 2-4: ~11);
    # largely by construction of the 1/n gravity share, hence the 5 % band ...
    assert abs(a["force_rms"] - n) / n < 0.05
    # ... while the feedback part is what the consensus earns: well above one
    assert a["feedback_force_rms"] > 3.0 and a["feedback_torque_rms"] > 3.0
    assert s["payload"]["settling_delay_vs_benchmark_s"] > 0.0


def _settle_linear(A, x0, tol, dt=1e-3, t_end=16.0):
    E = expm(A * dt)
    x, traj = np.array(x0, float), []
    for _ in range(int(t_end / dt)):
        traj.append(abs(x[0]))
        x = E @ x
    bad = np.flatnonzero(np.array(traj) >= tol)
    return 0.0 if not bad.size else (bad[-1] + 1) * dt


def test_ch2_settling_delay_is_the_mean_estimation_error(ch2):
    """Settling is delayed only by the consensus: with the disagreement gone (rate 16/s)
    the mean estimation error decays at Gamma K_l (2-38), and the position error obeys
    x_ddot = -zeta_sum x_dot - K_sum x - n_f K de_mean.  That linear cascade, started
    by the step (x = -1, de_mean = 1 in units of the step), predicts the position's
    settling to 5 % of the step; the full nonlinear study agrees to 0.05 s (the
    attitude coupling through W_i and the CoG offset are all it neglects)."""
    sc, res, s = ch2
    n = sc.agents.n_agents
    K, Z, G = sc.law.k_sum, sc.law.zeta_sum, sc.law.gamma_position
    A = np.array([[0, 1, 0], [-K, -Z, -(K - K / n)], [0, 0, -G * K / n]])
    predicted = _settle_linear(A, [-1.0, 0.0, 1.0], 0.05)
    pos, _ = errors(res)
    measured = stays_below_from(res.t_s, pos < 0.05 * np.linalg.norm(sc.reference.position_m), sc.reference.step_time_s)
    assert measured == pytest.approx(predicted, abs=0.05)
    bench_pred = _settle_linear(np.array([[0, 1], [-K, -Z]]), [-1.0, 0.0], 0.05)
    assert s["benchmark"]["payload"]["settling_time_s"] <= bench_pred + 0.05


def test_ch2_disagreement_decays_at_gamma_k_sum(ch2):
    """(2-36) from the implemented law 2-31: d(delta e_i)/dt = -Gamma K_sum delta e_i,
    per component and independent of the payload motion (2-37 prints n_f Gamma K,
    the erratum in DESIGN.md). The observer's step is the exact zero-order-hold
    solution, so the match is to round-off (1e-9 relative over the first second)."""
    sc, res, s = ch2
    laws = build_laws(sc)
    lam = laws.observer.gamma[0] * laws.k_sum  # (6,)
    d = disagreement_vectors(res.estimates)
    sel = res.t_s <= 1.0
    predicted = d[0][None] * np.exp(-lam[None, None, :] * res.t_s[sel, None, None])
    np.testing.assert_allclose(d[sel], predicted, rtol=1e-9, atol=1e-12 * np.abs(d[0]).max())
    # the summary's fitted rate is the slowest component's
    assert s["consensus"]["disagreement_decay_rate_per_s"] == pytest.approx(lam.min(), rel=0.01)
    n_f = sc.agents.n_followers
    printed = n_f * laws.observer.gamma[0] * laws.follower_gains.K[0]  # 2-37 as printed
    assert not np.allclose(printed, lam, rtol=0.05)


def _second_order_disagreement(res, sc, A_of_t):
    """Integrate the autonomous disagreement dynamics (no payload measurement enters)
    with the same held-input RK4 the observer uses and return delta e_hat (N, n, 6)."""
    laws = build_laws(sc)
    meas0, _ = measure(0.0, res.state[0], None, None)
    x0 = laws.observer.init_state(meas0, initial_guesses(sc, meas0.position_m, meas0.nu))
    z = x0 - x0.mean(axis=0, keepdims=True)  # (n, 12) = [delta nu_hat | delta q_hat_dot, delta e_hat]
    out = [z[:, 6:].copy()]
    dt = res.t_s[1] - res.t_s[0]
    for k in range(1, res.t_s.size):
        damping, stiffness, kinematics = A_of_t(k)  # held over the step, as the observer holds J

        def f(y, damping=damping, stiffness=stiffness, kinematics=kinematics):
            return np.concatenate([-damping * y[:, :6] - stiffness(y[:, 6:]), kinematics(y[:, :6])], axis=-1)

        k1 = f(z)
        k2 = f(z + 0.5 * dt * k1)
        k3 = f(z + 0.5 * dt * k2)
        k4 = f(z + dt * k3)
        z = z + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(z[:, 6:].copy())
    return np.stack(out)


def test_ch4_disagreement_follows_4_17():
    """(4-17): d(delta nu)/dt = -(zeta_sum + Gamma_nu) delta nu - K_sum J^T delta e,
    d(delta e)/dt = (I + Gamma_e) J delta nu, driven only by J(q_o(t)). Integrated on
    its own along the simulated attitude it reproduces the followers' disagreement
    (1e-8: both integrate at 1 ms with J held, only round-off differs)."""
    sc = load_scenario("ch4_velocity_observer", ["scenario.duration_s=3"])
    res = run_study(sc, progress=False)
    laws = build_laws(sc)
    obs = laws.observer
    c = laws.zeta_sum + obs.gamma_nu[0]
    ge = obs.gamma_e[0]

    def A_of_t(k):
        Xi = mrp_kinematics(res.mrp[k])

        def kj(e):
            out = e.copy()
            out[:, :3] = e[:, :3] @ Xi
            return laws.k_sum * out

        def j1(v):
            out = v.copy()
            out[:, :3] = v[:, :3] @ Xi.T
            return (1.0 + ge) * out

        return (c, kj, j1)

    d_ode = _second_order_disagreement(res, sc, A_of_t)
    d_sim = disagreement_vectors(res.estimates)
    np.testing.assert_allclose(d_sim, d_ode, atol=1e-8 * np.abs(d_sim[0]).max())


def test_ch4_ndi_disagreement_is_the_linear_system_4_29():
    """(4-29) is linear with constant coefficients: delta e(t) from the matrix
    exponential; the observer's RK4 at 1 ms agrees to 1e-8 (its error ~ (lambda dt)^4)."""
    sc = load_scenario("ch4_ndi", ["scenario.duration_s=3"])
    res = run_study(sc, progress=False)
    laws = build_laws(sc)
    obs = laws.observer
    meas0, _ = measure(0.0, res.state[0], None, None)
    x0 = obs.init_state(meas0, initial_guesses(sc, meas0.position_m, meas0.nu))
    z0 = x0 - x0.mean(axis=0, keepdims=True)
    d_sim = disagreement_vectors(res.estimates)
    for j in range(6):
        A = np.array([[-(laws.zeta_sum[j] + obs.gamma_nu[0, j]), -laws.k_sum[j]], [1.0 + obs.gamma_e[0, j], 0.0]])
        for t_idx in (100, 500, 1500, 3000):
            pred = (expm(A * res.t_s[t_idx]) @ np.stack([z0[:, j], z0[:, 6 + j]]))[1]
            np.testing.assert_allclose(d_sim[t_idx, :, j], pred, atol=1e-8 * np.abs(z0).max())


@pytest.mark.parametrize("name", ["ch2_full_actuation", "ch4_velocity_observer", "ch4_ndi"])
def test_other_chapter_2_4_studies_converge(name):
    sc, res, s = study(name, bench=name == "ch4_velocity_observer")
    assert s["payload"]["final_position_error_m"] < CONVERGED_POS_M
    assert s["payload"]["final_attitude_error_deg"] < CONVERGED_ATT_DEG
    c = s["consensus"]
    assert c["disagreement_final"] < 1e-6 * c["disagreement_initial"]
    if "amplification" in s:
        n = sc.agents.n_agents
        assert abs(s["amplification"]["force_rms"] - n) / n < 0.05
        assert s["amplification"]["feedback_force_rms"] > 2.0


def test_ch3_converges_from_outside_the_proof_region():
    """Thesis 3-6: the geometric law converges from a 135 deg step with every initial
    estimate of the attitude error outside +-90 deg."""
    sc = load_scenario("ch3_geometric")
    laws = build_laws(sc)
    meas0, _ = measure(
        0.0,
        run_study(
            load_scenario("ch3_geometric", ["scenario.duration_s=0.01", "reference.step_time_s=0.005"]), progress=False
        ).state[0],
        None,
        None,
    )
    E0 = laws.observer.init_state(meas0, initial_guesses(sc, meas0.position_m, meas0.nu)).E
    assert np.all(np.degrees(rotation_angle_rad(E0)) > 90.0)
    assert sc.reference.angle_deg == 135.0
    res = run_study(sc, progress=False)
    s = summarize(res)
    assert s["payload"]["final_position_error_m"] < CONVERGED_POS_M
    assert s["payload"]["final_attitude_error_deg"] < CONVERGED_ATT_DEG


def test_benchmark_is_the_leader_alone_with_full_gains(ch2):
    sc, _, _ = ch2
    laws = build_laws(sc, alone=True)
    assert laws.observer is None and laws.n_agents == 1
    np.testing.assert_allclose(laws.leader_gains.K[0], laws.k_sum)
    assert payload_model(sc).attachment_m.shape == (sc.agents.n_followers, 3)
