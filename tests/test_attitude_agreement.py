"""The compiled attitude math exists where the kernels need it -- the payload estimator (agents/estimation.py),
the cable law (agents/laws/towing.py), the consensus observers (agents/laws/consensus.py), the towing physics
(sim_bridge/physics/towing_kernels.py) and the JSBSim bridge's inner loops (sim_bridge/physics/inner_loops.py) --
beside the one reference, towline.attitude (itself tested against the thesis' identities in tests/test_attitude.py).
Every copy must agree with the reference on the same inputs (issue 17): random quaternions, rotation vectors
(large, small and within the small-angle series) and MRPs.

Tolerance 1e-12: the copies are the same formulas written out per element (or, the physics' R(q), scaled by
1/|q|^2), so they differ from the reference by float64 rounding of O(1) quantities, ~1e-15; the small-angle
series branches are taken on both sides at the same thresholds (or agree to their truncation error, < 1e-20
there)."""

from __future__ import annotations

import numpy as np
import pytest

from agents import estimation
from agents.laws import consensus
from agents.laws import towing as law_towing
from sim_bridge.physics import inner_loops, towing_kernels
from towline import attitude

TOL = 1e-12
RNG = np.random.default_rng(20261223)


def _quats(n: int = 200) -> np.ndarray:
    q = RNG.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _rotvecs() -> list[np.ndarray]:
    big = list(RNG.normal(size=(100, 3)) * 1.5)
    small = [RNG.normal(size=3) * s for s in (1e-3, 1e-5, 1e-7, 1e-9)]
    return [*big, *small, np.zeros(3)]


@pytest.mark.parametrize("q", list(_quats(50)))
def test_the_estimators_quaternion_kernels_are_the_reference(q):
    p = _quats(1)[0]
    np.testing.assert_allclose(estimation.qmul(p, q), attitude.quat_multiply(p, q), atol=TOL, rtol=0)
    np.testing.assert_allclose(estimation.qdcm(q), attitude.quat_to_dcm(q), atol=TOL, rtol=0)
    np.testing.assert_allclose(estimation.qlog(q), attitude.quat_log(q), atol=TOL, rtol=0)


@pytest.mark.parametrize("phi", _rotvecs())
def test_the_exponentials_are_the_reference(phi):
    """quat_exp (estimator) and so3_exp (geometric observer) of the same vector: the same rotation."""
    np.testing.assert_allclose(estimation.qexp(phi), attitude.quat_exp(phi), atol=TOL, rtol=0)
    R = np.empty((3, 3))
    consensus.so3_exp_into(phi, R)
    np.testing.assert_allclose(R, attitude.so3_exp(phi), atol=TOL, rtol=0)
    np.testing.assert_allclose(R, attitude.quat_to_dcm(attitude.quat_exp(phi)), atol=TOL, rtol=0)


def test_the_cable_laws_mrp_kinematics_and_products_are_the_reference():
    for s in RNG.normal(size=(100, 3)) * 0.6:
        np.testing.assert_allclose(law_towing.xi3(s), attitude.mrp_kinematics(s), atol=TOL, rtol=0)
        np.testing.assert_allclose(law_towing.hat3(s), attitude.hat(s), atol=TOL, rtol=0)
        A, x = RNG.normal(size=(3, 3)), RNG.normal(size=3)
        np.testing.assert_allclose(law_towing.mat_vec3(A, x), A @ x, atol=TOL, rtol=0)
        np.testing.assert_allclose(law_towing.cross3(s, x), np.cross(s, x), atol=TOL, rtol=0)


def test_the_physics_rotation_and_quaternion_rate_are_the_reference():
    """R(q) also for a quaternion off the unit sphere (between normalisations): the rotation of q/|q|."""
    R = np.empty((3, 3))
    out = np.zeros(5)
    for q in _quats():
        scaled = np.concatenate([[9.0], q * 1.001])  # at an offset in the state, 0.1 % off the unit norm
        towing_kernels.quat_to_rot(scaled, 1, R)
        np.testing.assert_allclose(R, attitude.quat_to_dcm(q), atol=TOL, rtol=0)
        om = RNG.normal(size=3)
        towing_kernels.quat_dot(np.concatenate([[0.0], q]), 1, om, out)
        np.testing.assert_allclose(out[1:], 0.5 * attitude.quat_multiply(q, np.concatenate([[0.0], om])),
                                   atol=TOL, rtol=0)  # fmt: skip


def test_the_jsbsim_bridges_quaternions_are_the_reference():
    for q in _quats():
        p = _quats(1)[0]
        np.testing.assert_allclose(inner_loops.qmul_scalars(*p, *q), attitude.quat_multiply(p, q), atol=TOL, rtol=0)
        back = np.array(inner_loops.quat_from_dcm_scalars(*attitude.quat_to_dcm(q).ravel()))
        np.testing.assert_allclose(back * np.sign(back[0] * q[0] or 1.0), q, atol=TOL, rtol=0)  # q and -q: one R
    for phi, theta, psi in RNG.uniform(-1.4, 1.4, size=(50, 3)) * (1.0, 1.0, 2.2):
        q = np.array(inner_loops.quat_from_euler(phi, theta, psi))
        qz = attitude.quat_exp([0.0, 0.0, psi])
        qy = attitude.quat_exp([0.0, theta, 0.0])
        qx = attitude.quat_exp([phi, 0.0, 0.0])
        np.testing.assert_allclose(q, attitude.quat_multiply(attitude.quat_multiply(qz, qy), qx), atol=TOL, rtol=0)
