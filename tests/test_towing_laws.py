"""The chapter 5 UAV law's ingredients against independent answers: the desired
attachment force's time derivatives (B-3-2) against finite differences along the
desired motion (5-18), the cable reference (5-20) against the differentiated
direction, and the cable-direction controller (5-10) against its Lyapunov function."""

from __future__ import annotations

import numpy as np

from agents.laws.setup import agent_layout, build_laws, payload_model
from agents.laws.towing import (
    ForceDerivatives,
    cable_reference,
    desired_force_derivatives,
    desired_motion,
    mu_for_cable_angle,
)
from mission.catalog import load_scenario
from towline.attitude import mrp_kinematics, mrp_to_dcm
from towline.payload import jt_apply


def _towing_scenario():
    return load_scenario(
        "ch2_underactuated",
        ["agents.leader_kind=uav", "agents.n_leaders=3", "agents.n_followers=4", "law.family=mrp_velocity"],
    )


def _f_des(x, zeta, K):
    """The desired payload motion (5-18) for one agent: x = [sigma, nu(6), e(6)]."""
    s, nu, e = x[:3], x[3:9], x[9:]
    Xi = mrp_kinematics(s)
    nu_dot = -zeta * nu - K * jt_apply(Xi, e)
    q_dot = np.concatenate([Xi @ nu[:3], nu[3:]])
    return np.concatenate([Xi @ nu[:3], nu_dot, q_dot])


def _flow(x, t, zeta, K, steps=40):
    h = t / steps
    for _ in range(steps):
        k1 = _f_des(x, zeta, K)
        k2 = _f_des(x + 0.5 * h * k1, zeta, K)
        k3 = _f_des(x + 0.5 * h * k2, zeta, K)
        k4 = _f_des(x + h * k3, zeta, K)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def test_desired_force_derivatives_match_finite_differences():
    """h_dot, h_ddot of (B-76) equal central differences of h along the integrated desired
    motion. eps = 1e-3 s: truncation ~eps^2 |h'''| ~ 1e-6 relative, round-off ~1e-16/eps^2
    ~1e-10 for h_ddot, hence rtol 1e-4 (h_dot) and 1e-3 (h_ddot) of the largest entry."""
    sc = _towing_scenario()
    laws, model = build_laws(sc), payload_model(sc)
    n = sc.agents.n_agents
    rows = np.arange(n)
    rng = np.random.default_rng(7)
    zeta = np.vstack([laws.leader_gains.zeta, laws.follower_gains.zeta])
    K = np.vstack([laws.leader_gains.K, laws.follower_gains.K])
    mu = mu_for_cable_angle(model.mass_kg, model.gravity_m_s2, model.attachment_m, 45.0, "inward")
    for _ in range(4):
        sigma = 0.3 * rng.standard_normal(3)
        nu = 0.5 * rng.standard_normal(6)
        e = 0.5 * rng.standard_normal((n, 6))

        def h_of(x, i):
            s, v, ee = x[:3], x[3:9], x[9:]
            R = mrp_to_dcm(s)
            one = desired_force_derivatives(
                model,
                R,
                s,
                v,
                ee[None],
                v[None],
                zeta[i : i + 1],
                K[i : i + 1],
                n,
                mu,
                desired_motion(model, s, v, ee[None], laws.zeta_sum, laws.k_sum),
                rows[i : i + 1],
            )
            return one.h[0]

        fd = desired_force_derivatives(
            model,
            mrp_to_dcm(sigma),
            sigma,
            nu,
            e,
            np.tile(nu, (n, 1)),
            zeta,
            K,
            n,
            mu,
            desired_motion(model, sigma, nu, e, laws.zeta_sum, laws.k_sum),
            rows,
        )
        eps = 1e-3
        for i in range(n):
            x0 = np.concatenate([sigma, nu, e[i]])
            hp = h_of(_flow(x0, eps, laws.zeta_sum, laws.k_sum), i)
            hm = h_of(_flow(x0, -eps, laws.zeta_sum, laws.k_sum), i)
            h0 = h_of(x0, i)
            np.testing.assert_allclose(fd.h[i], h0, atol=1e-12)
            np.testing.assert_allclose(fd.h_dot[i], (hp - hm) / (2 * eps), atol=1e-4 * np.abs(fd.h_dot[i]).max())
            np.testing.assert_allclose(
                fd.h_ddot[i], (hp - 2 * h0 + hm) / eps**2, atol=1e-3 * max(1.0, np.abs(fd.h_ddot[i]).max())
            )


def test_cable_reference_is_the_differentiated_direction():
    """For h(t) = h0 + h1 t + h2 t^2/2: eta_des = h/|h|, w_des = eta x eta_dot and its rate
    from differentiating eta numerically (eps = 1e-4: truncation ~eps^2 times the third
    derivative, up to ~1e-6 of the entry near a small |h|; hence rtol 1e-5)."""
    rng = np.random.default_rng(1)
    h0, h1, h2 = rng.standard_normal((3, 5, 3))
    ref = cable_reference(ForceDerivatives(h0, h1, h2))

    def eta(t):
        h = h0 + h1 * t + 0.5 * h2 * t * t
        return h / np.linalg.norm(h, axis=-1, keepdims=True)

    eps = 1e-4
    eta_dot = (eta(eps) - eta(-eps)) / (2 * eps)
    np.testing.assert_allclose(ref.eta, eta(0.0), atol=1e-14)
    np.testing.assert_allclose(ref.omega, np.cross(eta(0.0), eta_dot), atol=1e-7)

    def omega(t):
        e = eta(t)
        ed = (eta(t + eps) - eta(t - eps)) / (2 * eps)
        return np.cross(e, ed)

    np.testing.assert_allclose(ref.omega_dot, (omega(eps) - omega(-eps)) / (2 * eps), rtol=1e-5, atol=1e-6)


def test_cable_direction_law_decreases_its_lyapunov_function():
    """With omega_dot = P varpi (B-57, P = I - eta eta^T), the law (5-10) makes
    V = |w - P w_des|^2 / 2 + k_p (1 - eta_des . eta) non-increasing: dV/dt = -k_d |w - P w_des|^2.
    Checked on the closed-form derivative at random states, to round-off."""
    from agents.laws.towing import CableGains

    g = CableGains(100.0, 14.14)
    rng = np.random.default_rng(3)
    for _ in range(50):
        eta = rng.standard_normal(3)
        eta /= np.linalg.norm(eta)
        w = np.cross(eta, rng.standard_normal(3))  # perpendicular to eta
        h0, h1, h2 = rng.standard_normal((3, 3))
        ref = cable_reference(ForceDerivatives(h0[None], h1[None], h2[None]))
        ed, wd, wdd = ref.eta[0], ref.omega[0], ref.omega_dot[0]
        varpi = wdd - g.k_d * (w - wd) - g.k_p * np.cross(ed, eta) + np.cross(eta, np.cross(wd, np.cross(w, eta)))
        P = np.eye(3) - np.outer(eta, eta)
        w_dot = P @ varpi
        eta_dot = np.cross(w, eta)
        ed_dot = np.cross(wd, ed)
        e_w = w - P @ wd
        P_dot = -(np.outer(eta_dot, eta) + np.outer(eta, eta_dot))
        e_w_dot = w_dot - P_dot @ wd - P @ wdd
        V_dot = e_w @ e_w_dot - g.k_p * (ed_dot @ eta + ed @ eta_dot)
        assert abs(V_dot + g.k_d * (e_w @ e_w)) < 1e-9 * (1 + abs(V_dot))


def test_mu_gives_the_cable_angle():
    """The hover attachment force of the even split tilts by the requested angle; the
    thesis' mu = -m g / n would give ~58 deg for |p^c| = 1.59 m (erratum)."""
    sc = load_scenario(
        "ch2_underactuated",
        ["agents.leader_kind=uav", "agents.n_leaders=3", "agents.n_followers=0", "payload.cog_offset_m=[0,0,0]"],
    )
    model = payload_model(sc)
    n = model.attachment_m.shape[0]
    mu = mu_for_cable_angle(model.mass_kg, model.gravity_m_s2, model.attachment_m, 45.0, "inward")
    laws = build_laws(sc)
    e = np.zeros((n, 6))
    nu = np.zeros(6)
    fd = desired_force_derivatives(
        model,
        np.eye(3),
        np.zeros(3),
        nu,
        e,
        e,
        laws.leader_gains.zeta,
        laws.leader_gains.K,
        n,
        mu,
        desired_motion(model, np.zeros(3), nu, e, laws.zeta_sum, laws.k_sum),
        np.arange(n),
    )
    tilt = np.degrees(np.arccos(-fd.h[:, 2] / np.linalg.norm(fd.h, axis=-1)))
    np.testing.assert_allclose(tilt, 45.0, atol=1e-9)
    inward = np.sum(fd.h[:, :2] * model.attachment_m[:, :2], axis=-1) < 0
    assert inward.all()
    thesis_mu = -model.mass_kg * model.gravity_m_s2 / n
    assert abs(np.degrees(np.arctan(abs(thesis_mu) * 1.59 * n / (model.mass_kg * model.gravity_m_s2))) - 57.8) < 0.2
    assert agent_layout(sc).leader_rows.tolist() == [0, 1, 2]


def test_cable_commands_is_its_five_steps_in_turn():
    """cable_commands runs desired_motion, desired_force_derivatives, cable_reference, cable_kinematics and
    uav_force inside one compiled call; called one by one (the public functions) they must give the same
    numbers, for all rows at once, for one agent's own row (what an agent process runs), and with the true
    motion given (Theorem 5-1.1). 1e-12: the same kernels on the same doubles; only the wiring (which array
    goes where) can differ, and a wrong wiring is off by O(1)."""
    from agents.laws.setup import cable_agents
    from agents.laws.towing import DesiredMotion, cable_commands, cable_kinematics, uav_force
    from towline.attitude import quat_to_dcm, quat_to_mrp

    sc = load_scenario("ch5_three_leaders_ten_followers")
    rng = np.random.default_rng(3)
    for rows in (None, [4], [0, 7, 12]):
        ca = cable_agents(sc, rows=rows)
        n = ca.rows.size
        for trial in range(20):
            q = rng.normal(size=4)
            q = q / np.linalg.norm(q) * (1 if q[0] > 0 else -1)
            R, sigma = quat_to_dcm(q), quat_to_mrp(q)
            nu, r_o = rng.normal(0, 0.5, 6), rng.normal(0, 1, 3)
            e, rate = rng.normal(0, 0.3, (n, 6)), rng.normal(0, 0.5, (n, 6))
            P = ca.model.attachment_m[ca.rows]
            pos = r_o + P + rng.normal(0, 0.2, (n, 3)) + np.array([0.0, 0.0, -1.0])
            vel = rng.normal(0, 0.5, (n, 3))
            true = DesiredMotion(rng.normal(size=(n, 6)), rng.normal(size=(n, 6))) if trial % 2 else None
            cc = cable_commands(ca, R, sigma, nu, r_o, e, rate, pos, vel, true)
            motion = true or desired_motion(ca.model, sigma, nu, e, ca.zeta_sum, ca.k_sum)
            fd = desired_force_derivatives(ca.model, R, sigma, nu, e, rate, ca.zeta, ca.K, ca.n_agents, ca.mu, motion,
                                           ca.rows)  # fmt: skip
            ref = cable_reference(fd)
            cab = cable_kinematics(R, r_o, nu[3:], nu[:3], P, pos, vel)
            F = uav_force(cab, ref, fd.h, ca.uav_mass_kg, ca.cable_length_m, R, nu[:3], motion.nu_dot[:, :3],
                          motion.nu_dot[:, 3:], P, ca.gains, ca.model.gravity_m_s2)  # fmt: skip
            got = (cc.force_N, *cc.desired, *cc.reference, *cc.cable)
            for a, b in zip(got, (F, *fd, *ref, *cab), strict=True):
                np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
