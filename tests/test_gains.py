"""The LQ gain design (C-2-1, section 4-5) against independent answers: the closed-loop
eigenvalues are the stable eigenvalues of the Hamiltonian matrix, and the designs
reproduce the thesis' tables."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from mission.catalog import load_scenario
from mission.gains import (
    OBSERVER_Q,
    OBSERVER_R,
    TRACKING_Q,
    TRACKING_R,
    consensus_rates,
    design,
    lq_observer,
    lq_tracking,
)


def _stable_hamiltonian_eigs(A, B, Q, R):
    """The optimal closed loop's eigenvalues are the left-half-plane eigenvalues of
    H = [[A, -B R^-1 B^T], [-Q, -A^T]] (an answer independent of the Riccati solver)."""
    H = np.block([[A, -B @ np.linalg.solve(R, B.T)], [-Q, -A.T]])
    ev = np.linalg.eigvals(H)
    return np.sort_complex(ev[ev.real < 0])


def test_tracking_design_eigenvalues_and_table_c2():
    k, z, Acl = lq_tracking()
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    ham = _stable_hamiltonian_eigs(A, B, np.diag(TRACKING_Q), np.array([[TRACKING_R]]))
    # 1e-9: two eigen-solvers on a 2x2 / 4x4 problem
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(Acl)), ham, atol=1e-9)
    # the closed loop of the reduced dynamics: s^2 + zeta s + K with the designed gains
    np.testing.assert_allclose(np.sort_complex(np.roots([1.0, z, k])), ham, atol=1e-9)
    assert round(k, 2) == 2.53 and round(z, 2) == 3.16  # Table C-2


def test_observer_design_eigenvalues_and_section_4_5():
    n = 11
    k, z, _ = lq_tracking()
    g_nu, g_e, Aerr = lq_observer(z / n, k / n)
    A = np.array([[-z / n, -k / n], [1.0, 0.0]])
    C = np.array([[1.0, 0.0]])
    # the observer error dynamics are the dual LQ closed loop: eig(A - L C) = stable eig of the dual Hamiltonian
    ham = _stable_hamiltonian_eigs(A.T, C.T, np.diag(OBSERVER_Q), np.array([[OBSERVER_R]]))
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(Aerr)), ham, atol=1e-9)
    # and they are the mean-estimation-error dynamics (4-20) with these Gamma's
    A420 = np.array([[-(z / n + g_nu), -k / n], [1.0 + g_e, 0.0]])
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(A420)), ham, atol=1e-9)
    assert round(g_nu, 2) == 2.27 and round(g_e, 2) == 9.04  # section 4-5


def test_consensus_rates_of_the_shipped_gains():
    """Chapter 2's Gamma's make the consensus about a decade faster than the payload
    (C-1): Gamma K_sum = 16/s against the payload's 1.58/s."""
    r = consensus_rates(load_scenario("ch2_underactuated"))
    assert r["order"] == 1
    np.testing.assert_allclose([r["attitude"], r["position"]], [0.40 * 2.53 * 16, 6.32 * 2.53])
    payload = -np.roots([1.0, 3.16, 2.53]).real.min()
    assert 9 < r["position"] / payload < 11
    r4 = consensus_rates(load_scenario("ch4_velocity_observer"))
    A = np.array([[-(3.16 + 2.27), -2.53], [1 + 9.04, 0.0]])
    assert abs(r4["position"] + np.linalg.eigvals(A).real.max()) < 1e-12


@pytest.mark.sitl
def test_gains_cli_json():
    out = subprocess.run(
        [sys.executable, "-m", "mission.cli", "gains", "ch4_velocity_observer", "--json"],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    d = json.loads(out.stdout)
    assert d["n_agents"] == 11 and abs(d["k_sum"] - 2.53) < 0.005 and abs(d["gamma_e"] - 9.04) < 0.005
    assert design(load_scenario("ch4_velocity_observer")).per_agent_k_position == d["per_agent_k_position"]
