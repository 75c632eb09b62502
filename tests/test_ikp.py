"""The IKP of thesis section 6-2 (agents/laws/ikp.py) against independent answers:
central finite differences of the residual, the closed form of the symmetric hanging
rest, force and torque balances written out in the world frame, the geometry of (6-1),
and a minimum-potential-energy search for the pose the payload actually takes when it
hangs from strings of the solved lengths (scipy SLSQP, which knows nothing of the IKP).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import minimize, root

from agents.laws.ikp import (
    as_json,
    cable_vectors,
    default_geometry_6_2_5,
    default_guess,
    equilibrium_stiffness,
    format_solution,
    ikp_jacobian,
    ikp_residual,
    leader_reference,
    rot_z,
    solve_ikp,
    solve_ikp_sequence,
)
from towline.attitude import attitude_error_deg, axis_angle_to_dcm, hat, so3_exp

DZ = 1.5  # 6-2-5
TOL = 1e-8  # 6-2-5
G = 9.81


def R_of(axis, angle_deg):
    return axis_angle_to_dcm(np.asarray(axis, dtype=float), math.radians(angle_deg))


def random_rotation(rng):
    return so3_exp(rng.uniform(-1.0, 1.0, 3) * 1.5)


# --- the residual and its Jacobian --------------------------------------------------------------


def test_jacobian_matches_central_differences():
    # Why: (6-10) needs J = dc/dX (6-9); a wrong term would still converge (slowly) and hide.
    # Central differences have error O(h^2 c''') + O(eps |c| / h) ~ 1e-9 at h = 1e-6, so 1e-6 is loose yet
    # far below any real term (entries are O(1..100)).
    rng = np.random.default_rng(7)
    for k in range(20):
        geom = default_geometry_6_2_5(cog_offset_m=rng.uniform(-0.2, 0.2, 3) if k % 2 else (0.0, 0.0, 0.0))
        R = random_rotation(rng)
        X = np.concatenate([[rng.uniform(-math.pi, math.pi)], rng.uniform(-0.5, 0.5, 2), rng.uniform(-20.0, 60.0, 3)])
        J = ikp_jacobian(geom, R, DZ, X)
        h = 1e-6
        J_fd = np.column_stack(
            [(ikp_residual(geom, R, DZ, X + h * e) - ikp_residual(geom, R, DZ, X - h * e)) / (2 * h) for e in np.eye(6)]
        )
        np.testing.assert_allclose(J, J_fd, atol=1e-6, rtol=0)


def test_residual_is_the_world_frame_balance():
    # Why: (6-7) writes the torque in the payload frame; about the CoG the world-frame torque is R_o times it,
    # so c[3:] must equal R_o^T sum (R_o p_i) x f_i, written out here with np.cross of world vectors.
    rng = np.random.default_rng(3)
    geom = default_geometry_6_2_5(cog_offset_m=(0.1, 0.0, 0.0))
    R = random_rotation(rng)
    X = np.concatenate([[0.3], [0.1, -0.2], [20.0, 30.0, 40.0]])
    rho = cable_vectors(geom, R, DZ, X)
    f = X[3:, None] * rho / np.linalg.norm(rho, axis=1, keepdims=True)
    force = f.sum(axis=0) + geom.payload_mass_kg * G * np.array([0.0, 0.0, 1.0])
    torque_world = np.cross(geom.attach_payload_m @ R.T, f).sum(axis=0)
    c = ikp_residual(geom, R, DZ, X)
    np.testing.assert_allclose(c[:3], force, atol=1e-12)
    np.testing.assert_allclose(R @ c[3:], torque_world, atol=1e-12)


# --- the numerical example 6-2-5 ----------------------------------------------------------------


@pytest.fixture(scope="module")
def sequence_6_2_5():
    geom = default_geometry_6_2_5()
    angles = np.radians(np.r_[np.linspace(0.0, 60.0, 11), 0.0])  # 0 -> 60 deg in ten steps, then the drop to 0
    return geom, angles, solve_ikp_sequence(geom, [3.0, 2.0, 1.0], angles, DZ, tol=TOL)


def test_6_2_5_sequence_converges_in_few_iterations(sequence_6_2_5):
    # Why: the thesis reports 2-3 iterations per step below 90 deg and the most for the 60 -> 0 drop (Fig. 6-6f).
    _, _, sols = sequence_6_2_5
    for s in sols:
        assert s.converged, s.message
        assert s.residual_norm < TOL
        assert np.all(s.tensions_N > 0.0)
        assert s.continuation_steps == 0  # Proposition 6-2.1 alone suffices here
    small = [s.iterations for s in sols[1:-1]]
    assert max(small) <= 5
    drop = sols[-1]
    assert drop.iterations > max(small)


def test_6_2_5_drop_returns_to_the_rest_solution(sequence_6_2_5):
    # Why: the IKP at 0 deg has one (symmetric) answer whatever the initial guess: the drop, started from the
    # 60 deg solution, must land exactly where the first step (from the symmetric guess) did.
    _, _, sols = sequence_6_2_5
    np.testing.assert_allclose(sols[-1].x, sols[0].x, atol=1e-9)


def test_6_2_5_leader_load(sequence_6_2_5):
    # Why: (6-11) F_l^* = -sum rho_bar lambda = m_o g e3 at every solution (the force balance seen from the
    # leader), and tau_l^* written out from its definition in the leader body frame.
    geom, _, sols = sequence_6_2_5
    for s in sols:
        np.testing.assert_allclose(s.leader_force_N, [0.0, 0.0, geom.payload_mass_kg * G], atol=1e-8)
        Rz = rot_z(s.leader_yaw_rad)
        tau = -sum(hat(geom.attach_leader_m[i]) @ Rz.T @ s.cable_dirs[i] * s.tensions_N[i] for i in range(3))
        np.testing.assert_allclose(s.leader_torque_Nm, tau, atol=1e-10)


def test_rest_is_symmetric_closed_form():
    # Why: at 0 deg with the CoG at the ring centroid every cable is the same slant line, from radius 0.9 m to
    # 0.5 m over dz: l = sqrt(0.4^2 + dz^2), and the vertical balance gives lambda = (m g / 3) / (dz / l).
    # By symmetry psi = dx = dy = 0.
    geom = default_geometry_6_2_5()
    s = solve_ikp(geom, np.eye(3), DZ)
    l_ref = math.hypot(0.4, DZ)
    assert s.converged
    np.testing.assert_allclose(s.cable_lengths_m, l_ref, rtol=1e-12)
    np.testing.assert_allclose(s.tensions_N, (geom.payload_mass_kg * G / 3.0) / (DZ / l_ref), rtol=1e-10)
    assert abs(s.leader_yaw_rad) < 1e-12
    np.testing.assert_allclose(s.offset_m, [0.0, 0.0, DZ], atol=1e-12)


# --- the solutions are equilibria, and the payload hangs at them --------------------------------

CASES = [  # (axis, angle deg, CoG offset b of (C-1), solved by continuation)
    ([3.0, 2.0, 1.0], 60.0, (0.0, 0.0, 0.0), False),
    ([3.0, 2.0, 1.0], 30.0, (0.1, 0.0, 0.0), False),
    ([1.0, 0.0, 0.0], 45.0, (0.0, 0.1, 0.05), False),
    ([1.0, 0.0, 0.0], 150.0, (0.0, 0.0, 0.0), False),
    ([0.0, 1.0, 0.0], 80.0, (0.0, 0.0, 0.0), True),
    ([1.0, -1.0, 1.0], 90.0, (0.0, 0.0, 0.0), True),
    ([0.0, 0.0, 1.0], 0.0, (0.1, 0.0, 0.0), False),
]


@pytest.fixture(scope="module", params=CASES, ids=lambda c: f"{c[0]}-{c[1]:g}deg-b{c[2]}")
def solved(request):
    axis, angle, b, via_continuation = request.param
    geom = default_geometry_6_2_5(cog_offset_m=b)
    R = R_of(axis, angle)
    s = solve_ikp(geom, R, DZ, tol=TOL)
    assert (s.continuation_steps > 0) == via_continuation  # the direct solve fails exactly where expected
    return geom, R, s


def test_static_equilibrium_world_frame(solved):
    # Why: the definition of static equilibrium (6-2), written independently in the world frame, and the
    # thesis' body-frame torque hat(p_i) R^T rho lambda: all three must vanish to the solver precision.
    geom, R, s = solved
    assert s.converged, s.message
    f = s.cable_dirs * s.tensions_N[:, None]
    W = geom.payload_mass_kg * G
    np.testing.assert_allclose(f.sum(axis=0) + W * np.array([0.0, 0.0, 1.0]), 0.0, atol=TOL)
    p_world = geom.attach_payload_m @ R.T
    np.testing.assert_allclose(np.cross(p_world, f).sum(axis=0), 0.0, atol=TOL)
    body = sum(hat(geom.attach_payload_m[i]) @ R.T @ f[i] for i in range(3))
    np.testing.assert_allclose(body, 0.0, atol=TOL)
    assert np.all(s.tensions_N >= 0.0)
    # The returned directions and lengths are those of (6-1) at the reference poses.
    r_o = np.array([1.0, -2.0, -30.0])
    r_l, R_l = leader_reference(s, r_o)
    rho = (r_l + geom.attach_leader_m @ R_l.T) - (r_o + geom.attach_payload_m @ R.T)
    np.testing.assert_allclose(np.linalg.norm(rho, axis=1), s.cable_lengths_m, atol=1e-12)
    np.testing.assert_allclose(rho / s.cable_lengths_m[:, None], s.cable_dirs, atol=1e-12)


def hanging_pose(geom, lengths, psi, r0, R_start, strings: str):
    """Minimum of the payload's potential energy U = -m g z (NED) over poses (r, exp(phi) R_start) hanging
    from a fixed leader at r_l = 0, R_l = R_z(psi), by three cables of the given lengths: rigid links
    (|rho_i| = l_i) or strings (|rho_i| <= l_i)."""
    a = geom.attach_leader_m @ rot_z(psi).T
    p = geom.attach_payload_m

    def pose(q):
        return q[:3], so3_exp(q[3:]) @ R_start

    def rho_sq(q):
        r, R = pose(q)
        return np.sum((a - r - p @ R.T) ** 2, axis=1)

    if strings == "rigid":
        cons = {"type": "eq", "fun": lambda q: rho_sq(q) - lengths**2}
    else:
        cons = {"type": "ineq", "fun": lambda q: lengths**2 - rho_sq(q)}
    res = minimize(
        lambda q: -q[2],  # U / (m g)
        np.concatenate([r0, np.zeros(3)]),
        method="SLSQP",
        constraints=[cons],
        options={"ftol": 1e-14, "maxiter": 500},
    )
    # SLSQP's status 8 ("Positive directional derivative for linesearch") at this ftol is its line search
    # meeting rounding at the optimum: on an AMD EPYC host two slack cases stopped so at the rigid links' pose
    # (to 1e-8) with the objective 2.5e-14 below -1.5, i.e. the constraints off by ~1e-14 m^2. Accepted only
    # with every constraint met to 1e-9 m^2 (1 nm on a metre cable); the caller's pose checks still judge it.
    violation = np.max(np.abs(cons["fun"](res.x)) if strings == "rigid" else np.maximum(0.0, -cons["fun"](res.x)))
    assert res.success or (res.status == 8 and violation < 1e-9), (res.message, violation)
    return pose(res.x)


@pytest.mark.parametrize("strings", ["rigid", "slack"])
def test_payload_hangs_at_the_desired_attitude(solved, strings):
    # Why: "simulating the result shows the payload hanging at the desired attitude": hang the payload from
    # a fixed leader (r_l = 0, R_z(psi)) by cables of the solved lengths, start 8 deg and 5 cm off, and let
    # the potential energy find its minimum. It must come back to R_o,des (0.5 deg) and r_o = r_l + offset
    # (1 cm). Strings that may go slack must give the same answer, since every solved tension pulls.
    geom, R_des, s = solved
    rng = np.random.default_rng(11)
    tilt = rng.standard_normal(3)
    R_start = so3_exp(math.radians(8.0) * tilt / np.linalg.norm(tilt)) @ R_des
    r0 = s.offset_m + np.array([0.03, -0.03, 0.02])
    r, R = hanging_pose(geom, s.cable_lengths_m, s.leader_yaw_rad, r0, R_start, strings)
    assert attitude_error_deg(R_des, R) < 0.5
    assert np.linalg.norm(r - s.offset_m) < 0.01
    assert s.stable and s.min_stiffness > 0.0


def test_stiffness_matches_finite_differences():
    # Why: equilibrium_stiffness decides whether a root of (6-7) is kept; check its reduced Hessian against a
    # second central difference of the Lagrangian U - sum mu_i h_i (mu from the KKT condition by least
    # squares), over the same tangent basis. Second differences at h = 1e-4 are good to ~1e-5 here.
    geom = default_geometry_6_2_5(cog_offset_m=(0.1, 0.0, 0.0))
    for axis, angle in [([3, 2, 1], 60.0), ([1, 0, 0], 150.0)]:
        R = R_of(axis, angle)
        s = solve_ikp(geom, R, DZ, require_stable=False)
        assert s.residual_norm < TOL
        a = geom.attach_leader_m @ rot_z(s.leader_yaw_rad).T
        L = s.cable_lengths_m

        def h_of(q, a=a, R=R, L=L, s=s):
            rho = a - (s.offset_m + q[:3]) - geom.attach_payload_m @ (so3_exp(q[3:]) @ R).T
            return 0.5 * (np.sum(rho**2, axis=1) - L**2)

        def u_of(q, s=s):
            return -geom.payload_mass_kg * G * (s.offset_m[2] + q[2])

        eps = 1e-6
        E = np.eye(6)
        grad_h = np.array([(h_of(eps * e) - h_of(-eps * e)) / (2 * eps) for e in E]).T  # (3, 6)
        grad_u = np.array([(u_of(eps * e) - u_of(-eps * e)) / (2 * eps) for e in E])
        mu = np.linalg.lstsq(grad_h.T, grad_u, rcond=None)[0]
        np.testing.assert_allclose(mu * L, -s.tensions_N, rtol=1e-6)  # the multipliers are the tensions

        def lag(q, mu=mu, h_of=h_of, u_of=u_of):
            return u_of(q) - mu @ h_of(q)

        hh = 1e-4
        H = np.array(
            [
                [
                    (lag(hh * (ei + ej)) - lag(hh * (ei - ej)) - lag(hh * (ej - ei)) + lag(-hh * (ei + ej)))
                    / (4 * hh**2)
                    for ej in E
                ]
                for ei in E
            ]
        )
        N = np.linalg.svd(grad_h)[2][3:].T
        np.testing.assert_allclose(
            equilibrium_stiffness(geom, R, DZ, s.x), np.linalg.eigvalsh(N.T @ H @ N), rtol=1e-4, atol=1e-3
        )


# --- the erratum in (6-11) ----------------------------------------------------------------------


def test_leader_reference_puts_the_leader_above_the_payload():
    # Why: (6-11) prints r_l,des = r_o,des + [dx, dy, dz]; with r_o^l = r_o - r_l (6-3) that would put the
    # leader dz *below* the payload (NED z down). The consistent r_l = r_o - offset is above it, and with it
    # (6-1) reproduces the cable vectors of (6-3).
    geom = default_geometry_6_2_5()
    R = R_of([3, 2, 1], 60.0)
    s = solve_ikp(geom, R, DZ)
    r_o = np.array([5.0, 2.0, -20.0])
    r_l, R_l = leader_reference(s, r_o)
    assert r_l[2] < r_o[2]
    np.testing.assert_allclose(r_l[2], r_o[2] - DZ)
    np.testing.assert_allclose(R_l, rot_z(s.leader_yaw_rad))
    rho_61 = (r_l + geom.attach_leader_m @ R_l.T) - (r_o + geom.attach_payload_m @ R.T)
    np.testing.assert_allclose(rho_61, cable_vectors(geom, R, DZ, s.x), atol=1e-12)
    out = as_json(s)
    np.testing.assert_allclose(out["leader_offset_m"], r_l - r_o, atol=1e-12)
    assert out["leader_offset_m"][2] == pytest.approx(-DZ)


# --- continuation, and reporting when there is no valid equilibrium ------------------------------


def test_pure_yaw_needs_continuation_and_matches_symmetry():
    # Why: a 90 deg yaw of the payload defeats Gauss-Newton from the symmetric guess (psi = 0, a quarter
    # twist of the cables); continuation recovers it. Independent answer: the rest solution rotated about the
    # vertical, psi = 90 deg, dx = dy = 0, the rest tensions and lengths.
    geom = default_geometry_6_2_5()
    rest = solve_ikp(geom, np.eye(3), DZ)
    s = solve_ikp(geom, R_of([0, 0, 1], 90.0), DZ)
    assert s.converged, s.message
    assert s.continuation_steps >= 10
    assert s.leader_yaw_rad == pytest.approx(math.pi / 2, abs=1e-9)
    np.testing.assert_allclose(s.offset_m, rest.offset_m, atol=1e-9)
    np.testing.assert_allclose(s.tensions_N, rest.tensions_N, rtol=1e-9)
    np.testing.assert_allclose(s.cable_lengths_m, rest.cable_lengths_m, rtol=1e-9)


def test_unstable_root_is_rejected():
    # Why: (6-7) has several roots. At 120 deg about [3,2,1] Gauss-Newton from the symmetric guess lands on one
    # with pulling cables that is *unstable*: hung from those lengths the payload falls away from R_o,des (the
    # energy search ends far off), so solve_ikp must not return it as converged.
    geom = default_geometry_6_2_5()
    R = R_of([3, 2, 1], 120.0)
    raw = solve_ikp(geom, R, DZ, require_stable=False)
    assert raw.converged and raw.continuation_steps == 0 and np.all(raw.tensions_N > 0.0)
    assert not raw.stable
    rng = np.random.default_rng(5)
    tilt = rng.standard_normal(3)
    R_start = so3_exp(math.radians(5.0) * tilt / np.linalg.norm(tilt)) @ R
    r, R_hang = hanging_pose(geom, raw.cable_lengths_m, raw.leader_yaw_rad, raw.offset_m, R_start, "slack")
    assert attitude_error_deg(R, R_hang) > 5.0
    s = solve_ikp(geom, R, DZ)
    assert not s.converged
    assert "unstable" in s.message


def test_infeasible_attitude_reported():
    # Why: at 130 deg about [1,-1,1] the branch continued from the rest needs a pushing cable, and a
    # multi-start search (scipy's hybrid root finder, 300 starts over yaw and offset) finds no root of (6-7)
    # that both pulls on every cable and is stable: solve_ikp must say converged=False, not return garbage.
    geom = default_geometry_6_2_5()
    R = R_of([1, -1, 1], 130.0)
    s = solve_ikp(geom, R, DZ)
    assert not s.converged
    assert "pushing" in s.message
    assert s.continuation_steps >= 10
    assert np.any(s.tensions_N < 0.0)
    valid = []
    W3 = geom.payload_mass_kg * G / 3.0
    for psi in np.radians(np.arange(-180.0, 180.0, 30.0)):
        for dx in np.linspace(-1.0, 1.0, 5):
            for dy in np.linspace(-1.0, 1.0, 5):
                res = root(lambda X: ikp_residual(geom, R, DZ, X), np.array([psi, dx, dy, W3, W3, W3]), method="hybr")
                X = res.x
                if np.linalg.norm(ikp_residual(geom, R, DZ, X)) < 1e-6 and np.all(X[3:] >= -1e-6):
                    if np.linalg.norm(X[1:3]) < 10.0 and equilibrium_stiffness(geom, R, DZ, X)[0] > 0.0:
                        valid.append(X)
    assert valid == []


# --- output helpers -----------------------------------------------------------------------------


def test_as_json_and_format():
    # Why: the CLI prints these keys; values must be plain JSON types matching the solution.
    import json

    geom = default_geometry_6_2_5()
    s = solve_ikp(geom, R_of([3, 2, 1], 60.0), DZ)
    out = json.loads(json.dumps(as_json(s)))
    for key in (
        "converged",
        "iterations",
        "residual_norm",
        "cable_lengths_m",
        "tensions_N",
        "leader_yaw_deg",
        "leader_offset_m",
        "offset_payload_from_leader_m",
        "continuation_steps",
    ):
        assert key in out
    assert out["leader_yaw_deg"] == pytest.approx(math.degrees(s.leader_yaw_rad))
    np.testing.assert_allclose(out["offset_payload_from_leader_m"], s.offset_m)
    text = format_solution(s)
    for word in ("iterations", "residual_norm", "cable_lengths_m", "tensions_N", "leader_yaw_deg", "leader_offset"):
        assert word in text


def test_default_guess_and_mass_per_agent():
    # Why: the symmetric guess is m g / 3 per cable (6-2-4); with followers the caller divides the mass
    # (section 6-4), so tensions scale linearly with the mass passed in while the geometry stays put.
    geom = default_geometry_6_2_5(payload_mass_kg=10.0)
    np.testing.assert_allclose(default_guess(geom), [0, 0, 0, 10 * G / 3, 10 * G / 3, 10 * G / 3])
    R = R_of([3, 2, 1], 40.0)
    full = solve_ikp(geom, R, DZ)
    quarter = solve_ikp(default_geometry_6_2_5(payload_mass_kg=2.5), R, DZ)
    np.testing.assert_allclose(quarter.tensions_N, full.tensions_N / 4.0, rtol=1e-8)
    np.testing.assert_allclose(quarter.cable_lengths_m, full.cable_lengths_m, rtol=1e-8)
