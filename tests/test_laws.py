"""The laws of chapters 2-4 against independent answers: every observer is an exact
copy of the dynamics (initialised at the truth it stays there), the reduced models
(2-27, 3-63, 4-11, 4-25) equal the full model's accelerations, the distribution of
the follower wrenches over the attachment points, and the gain constraint (4-5)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import total_wrench, true_accel

from agents.laws.consensus import OBSERVERS, DesiredGuess, GeometricState, leader_inputs
from agents.laws.setup import build_laws, payload_model, reference_at
from agents.laws.wrench import attachment_forces
from mission.catalog import load_scenario
from mission.study import run_study
from towline.attitude import antisym_vee, mrp_kinematics, mrp_kinematics_dot, quat_multiply
from towline.measurement import PayloadMeasurement, from_quaternion
from towline.payload import (
    accel_full,
    adjoint_transpose,
    consensus_weights,
    generalized_inverse,
    jt_apply,
    kinematic_jacobian,
    kinematic_jacobian_inv,
    parameterized_mass,
)
from towline.scenario import FAMILIES, ScenarioError

FAMILY_ACTUATION = {
    "mrp_acceleration": ["force", "wrench"],
    "geometric_acceleration": ["force", "wrench"],
    "mrp_velocity": ["force", "wrench"],
    "ndi_velocity": ["force"],
}


def scenario_for(family: str, actuation: str = "force", extra=()):
    factor = "1.0" if family in ("geometric_acceleration", "ndi_velocity") else "16.0"
    return load_scenario(
        "ch2_underactuated",
        [f"law.family={family}", f"agents.follower_actuation={actuation}", f"law.mrp_gain_factor={factor}", *extra],
    )


def random_state(rng):
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    q = q if q[0] > 0 else -q
    return q, rng.standard_normal(3), 0.5 * rng.standard_normal(3), rng.standard_normal(3)


def meas_of(q, r, omega, v, accel=None, t=10.0) -> PayloadMeasurement:
    return from_quaternion(
        t, q, omega, r, v, None if accel is None else accel[:3], None if accel is None else accel[3:]
    )


def truth_guess(ref, n, nu) -> DesiredGuess:
    """Every follower guesses the leader's true reference and the true twist."""
    return DesiredGuess(
        np.tile(ref.sigma, (n, 1)), np.tile(ref.R, (n, 1, 1)), np.tile(ref.r, (n, 1)), np.tile(nu, (n, 1))
    )


def flat(state) -> np.ndarray:
    if isinstance(state, GeometricState):
        return np.concatenate([state.E.ravel(), state.e_r.ravel()])
    return np.asarray(state).ravel()


@pytest.mark.parametrize("family,actuation", [(f, a) for f in FAMILIES for a in FAMILY_ACTUATION[f]])
def test_observer_initialised_at_the_truth_stays_there(family, actuation):
    """Each observer is a local copy of the closed-loop payload dynamics: evaluated at
    the true state (every follower's estimate equal to the leader's error, the true
    twist), its rate equals the rate of the truth along the closed loop. The truth's
    rate is taken independently, by a central difference of the same initialisation
    along the full model's motion (h = 1e-6 s: truncation ~1e-12, round-off ~1e-10,
    hence the 1e-7 tolerance)."""
    sc = scenario_for(family, actuation)
    laws = build_laws(sc)
    model = payload_model(sc)
    obs = laws.observer
    n = sc.agents.n_followers
    ref = reference_at(sc, 10.0)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q, r, om, v = random_state(rng)
        meas = meas_of(q, r, om, v)
        state = obs.init_state(meas, truth_guess(ref, n, meas.nu))
        acc = true_accel(laws, model, meas, ref, state)
        meas_a = meas_of(q, r, om, v, acc)
        rate = flat(obs.rate(state, meas_a))

        def truth_at(h, q=q, r=r, om=om, v=v, acc=acc):
            qd = 0.5 * quat_multiply(q, np.concatenate([[0.0], om]))
            qh = q + h * qd
            qh /= np.linalg.norm(qh)
            mh = meas_of(qh, r + h * v, om + h * acc[:3], v + h * acc[3:])
            return flat(obs.init_state(mh, truth_guess(ref, n, mh.nu)))

        h = 1e-6
        fd = (truth_at(h) - truth_at(-h)) / (2 * h)
        np.testing.assert_allclose(rate, fd, atol=1e-7 * max(1.0, np.abs(fd).max()))


def test_every_observer_is_covered():
    covered = {type(build_laws(scenario_for(f)).observer) for f in FAMILIES}
    assert covered == set(OBSERVERS)


@pytest.fixture(scope="module")
def trajectory():
    """Payload states along a real closed-loop run (ch2, through the step)."""
    res = run_study(load_scenario("ch2_underactuated", ["scenario.duration_s=6"]), progress=False)
    return res.state[::500]


def _random_estimates(rng, n):
    return 0.3 * rng.standard_normal((n, 6))


def test_reduced_model_2_27(trajectory):
    """(2-27): nu_dot = -zeta_sum nu - K_l J^T e_l - sum_i W_i K J^T e_i equals the full
    model (2-23) under the leader law (2-3) and the follower forces (2-26). 1e-9: both
    are a few dozen floating-point operations on O(10) numbers."""
    sc = scenario_for("mrp_acceleration")
    laws, model = build_laws(sc), payload_model(sc)
    ref = reference_at(sc, 10.0)
    rng = np.random.default_rng(0)
    for x in trajectory:
        meas = meas_of(x[:4], x[4:7], x[7:10], x[10:13])
        e = _random_estimates(rng, sc.agents.n_followers)
        full = true_accel(laws, model, meas, ref, e)
        _, e_l = leader_inputs(laws.family, meas, ref)
        W = consensus_weights(model, meas.R)
        K = laws.follower_gains.K[0]
        reduced = -laws.zeta_sum * meas.nu - laws.leader_gains.K[0] * jt_apply(meas.Xi, e_l[0])
        reduced -= np.einsum("nij,nj->i", W, K * jt_apply(meas.Xi, e))
        np.testing.assert_allclose(full, reduced, atol=1e-9)


def test_reduced_model_3_63(trajectory):
    """(3-63) for the geometric law with underactuated followers."""
    sc = scenario_for("geometric_acceleration")
    laws, model = build_laws(sc), payload_model(sc)
    ref = reference_at(sc, 10.0)
    rng = np.random.default_rng(1)
    n = sc.agents.n_followers
    for x in trajectory:
        meas = meas_of(x[:4], x[4:7], x[7:10], x[10:13])
        E = np.stack([np.linalg.qr(rng.standard_normal((3, 3)))[0] for _ in range(n)])
        E *= np.sign(np.linalg.det(E))[:, None, None]
        state = GeometricState(E, rng.standard_normal((n, 3)))
        full = true_accel(laws, model, meas, ref, state)
        E_l = ref.R.T @ meas.R
        K = laws.follower_gains.K[0]
        reduced = -laws.zeta_sum * meas.nu
        reduced -= laws.leader_gains.K[0] * np.concatenate([antisym_vee(E_l), meas.position_m - ref.r])
        W = consensus_weights(model, meas.R)
        reduced -= np.einsum("nij,nj->i", W, K * np.concatenate([antisym_vee(state.E), state.e_r], axis=-1))
        np.testing.assert_allclose(full, reduced, atol=1e-9)


def test_reduced_model_4_11(trajectory):
    """(4-11): nu_dot = -zeta_l nu - J^T K_l e_l - sum_i W_i [zeta nu_hat_i + J^T K e_hat_i]."""
    sc = scenario_for("mrp_velocity")
    laws, model = build_laws(sc), payload_model(sc)
    ref = reference_at(sc, 10.0)
    rng = np.random.default_rng(2)
    n = sc.agents.n_followers
    for x in trajectory:
        meas = meas_of(x[:4], x[4:7], x[7:10], x[10:13])
        state = rng.standard_normal((n, 12)) * 0.3
        full = true_accel(laws, model, meas, ref, state)
        _, e_l = leader_inputs(laws.family, meas, ref)
        Z, K = laws.follower_gains.zeta[0], laws.follower_gains.K[0]
        reduced = -laws.leader_gains.zeta[0] * meas.nu - laws.leader_gains.K[0] * jt_apply(meas.Xi, e_l[0])
        W = consensus_weights(model, meas.R)
        reduced -= np.einsum("nij,nj->i", W, Z * state[:, :6] + K * jt_apply(meas.Xi, state[:, 6:]))
        np.testing.assert_allclose(full, reduced, atol=1e-9)


def test_reduced_model_4_25(trajectory):
    """(4-25) with (4-26): q_ddot = -zeta_l q_dot - K_l e_l - sum_i W_i (zeta q_hat_dot_i + K e_hat_i),
    W_i = n_f M_check^-1 J^-T J_pi^T J_pi^dagger J^T M_check; the full side is
    q_ddot = J nu_dot + J_dot nu of the full model (2-23)."""
    sc = scenario_for("ndi_velocity")
    laws, model = build_laws(sc), payload_model(sc)
    ref = reference_at(sc, 10.0)
    rng = np.random.default_rng(4)
    n = sc.agents.n_followers
    for x in trajectory:
        meas = meas_of(x[:4], x[4:7], x[7:10], x[10:13])
        state = rng.standard_normal((n, 12)) * 0.3
        nu_dot = true_accel(laws, model, meas, ref, state)
        J = kinematic_jacobian(meas.sigma)
        J_dot = np.zeros((6, 6))
        J_dot[:3, :3] = mrp_kinematics_dot(meas.sigma, mrp_kinematics(meas.sigma) @ meas.omega_rad_s)
        q_ddot = J @ nu_dot + J_dot @ meas.nu
        Mc = parameterized_mass(model, meas.sigma)
        Ji = kinematic_jacobian_inv(meas.sigma)
        JT = adjoint_transpose(meas.R, model.attachment_m)
        Jd = generalized_inverse(meas.R, model.attachment_m)
        W = n * np.linalg.inv(Mc) @ Ji.T @ (JT @ Jd) @ J.T @ Mc
        np.testing.assert_allclose(W.sum(axis=0), n * np.eye(6), atol=1e-9)  # sum_i W_i = n_f I (4-3-1)
        _, e_l = leader_inputs(laws.family, meas, ref)
        Z, K = laws.follower_gains.zeta[0], laws.follower_gains.K[0]
        reduced = -laws.leader_gains.zeta[0] * meas.q_dot - laws.leader_gains.K[0] * e_l[0]
        reduced -= np.einsum("nij,nj->i", W, Z * state[:, :6] + K * state[:, 6:])
        np.testing.assert_allclose(q_ddot, reduced, atol=1e-9)


def test_agreed_followers_apply_their_wrench_exactly():
    """With identical follower wrenches w, the forces (2-26) produce n_f w at the CoG
    (sum_i J_pi^T J_pi^dagger = I)."""
    sc = scenario_for("mrp_acceleration")
    model = payload_model(sc)
    rng = np.random.default_rng(5)
    n = sc.agents.n_followers
    for _ in range(5):
        q, *_ = random_state(rng)
        R = meas_of(q, np.zeros(3), np.zeros(3), np.zeros(3)).R
        w = rng.standard_normal(6)
        F = attachment_forces(model, R, np.tile(w, (n, 1)))
        np.testing.assert_allclose(
            np.einsum("nij,nj->i", adjoint_transpose(R, model.attachment_m), F), n * w, atol=1e-10
        )


def test_gravity_is_shared_and_the_hover_is_an_equilibrium():
    """At rest at the reference with every estimate correct, the agents' wrenches sum
    to exactly the weight: the payload does not accelerate (C + G cancelled, 2-3/2-5)."""
    for family in FAMILIES:
        sc = scenario_for(family)
        laws, model = build_laws(sc), payload_model(sc)
        ref = reference_at(sc, 10.0)
        q = np.concatenate(
            [[np.cos(0.5 * np.radians(60))], np.sin(0.5 * np.radians(60)) * np.array([3, 2, 1]) / np.sqrt(14)]
        )
        meas = meas_of(q, ref.r, np.zeros(3), np.zeros(3))
        state = laws.observer.init_state(meas, truth_guess(ref, sc.agents.n_followers, meas.nu))
        w = total_wrench(laws, model, meas, ref, state)
        np.testing.assert_allclose(accel_full(model, meas.nu, w), 0.0, atol=1e-10)


def test_observer_gain_constraint_4_5():
    """Prop 4-1.1's constraint: with equal gains any Gamma_nu > -zeta_l passes (4-9).
    Gain shares scale zeta_i and K_i together, so the bound stays -zeta_l, but with the
    leader's share smaller (1/20 instead of 1/11) it tightens from -0.287 to -0.158."""
    base = ["agents.follower_actuation=wrench", "law.family=mrp_velocity"]
    build_laws(load_scenario("ch2_underactuated", [*base, "law.gamma_nu=-0.2"]))  # -zeta_l = -0.287 < -0.2
    with pytest.raises(ScenarioError) as err:
        build_laws(load_scenario("ch2_underactuated", [*base, "law.gamma_nu=-0.3"]))
    assert err.value.key == "law.gamma_nu" and "4-5" in err.value.problem
    shares = "agents.gain_shares=[1,10,1,1,1,1,1,1,1,1,1]"
    with pytest.raises(ScenarioError):
        build_laws(load_scenario("ch2_underactuated", [*base, shares, "law.gamma_nu=-0.2"]))
    build_laws(load_scenario("ch2_underactuated", [*base, shares, "law.gamma_nu=-0.15"]))


def test_velocity_observer_step_is_rk4_of_its_rate():
    """The observer's discrete step (through its linear form) equals classical RK4 on the
    law's rate with the measurement held (1e-12: the same arithmetic, reordered)."""
    from agents.laws.consensus import rk4_held

    for extra in ([], ["agents.follower_actuation=wrench", "law.epsilon_nu=0.01", "law.epsilon_e=0.02"]):
        sc = scenario_for("mrp_velocity", extra=extra)
        obs = build_laws(sc).observer
        rng = np.random.default_rng(9)
        q, r, om, v = random_state(rng)
        meas = meas_of(q, r, om, v)
        x = rng.standard_normal((sc.agents.n_followers, 12))
        expected = rk4_held(lambda s, obs=obs, meas=meas: obs.rate(s, meas), x, 0.01)
        np.testing.assert_allclose(obs.step(x, meas, 0.01), expected, rtol=1e-12, atol=1e-12)
