"""Whole towing studies (chapters 5-6) against the thesis' claims and against
independent runs: the ideal wrench at the CoG, the centralised law, another rate."""

from __future__ import annotations

import numpy as np
import pytest

from mission.catalog import load_scenario
from mission.metrics import deviation, summarize
from mission.study import run_study
from mission.towing_study import feasibility, ideal_wrench_scenario

CONVERGED_POS_M = 1e-4
CONVERGED_ATT_DEG = 0.01


@pytest.fixture(scope="module")
def ch5():
    sc = load_scenario("ch5_three_leaders")
    res = run_study(sc, progress=False)
    return sc, res, summarize(res, None, run_study(ideal_wrench_scenario(sc), progress=False))


def test_ch5_three_leaders_converges_with_taut_cables(ch5):
    sc, res, s = ch5
    assert s["payload"]["final_position_error_m"] < CONVERGED_POS_M
    assert s["payload"]["final_attitude_error_deg"] < CONVERGED_ATT_DEG
    # thesis 5-4-1: the cable direction errors converge ~0.6 s after the step; "within about a second"
    assert s["cables"]["direction_settling_time_s"] < 1.0
    assert s["cables"]["min_tension_N"] > 0.0


def test_ch5_against_the_ideal_wrench(ch5):
    """The thesis calls the towed and the ideal (wrench at the CoG) runs almost
    indistinguishable. Measured: they are identical before the step and after the cables
    have swung to their new directions; in between the step makes every desired
    attachment force jump (cable errors of 25-46 deg at the step), the cables take
    0.7 s to follow, and the payload strays 0.26 m / 12 deg from the ideal path at 4.5 s.
    Asserted: the deviation is confined to that swing and gone at the end."""
    sc, res, s = ch5
    iw = s["ideal_wrench"]
    step = sc.reference.step_time_s
    assert step < iw["max_position_deviation_at_s"] < step + 1.5
    assert iw["max_position_deviation_m"] < 0.5 and iw["max_attitude_deviation_deg"] < 20.0
    ideal = run_study(ideal_wrench_scenario(sc), progress=False)
    late = deviation(res, ideal)  # recomputed over [step, end]; check the final state directly
    assert late["max_position_deviation_m"] == pytest.approx(iw["max_position_deviation_m"])
    np.testing.assert_allclose(res.state[-1, 4:7], ideal.state[-1, 4:7], atol=1e-4)


def test_decentralised_law_is_close_to_the_centralised_one(ch5):
    """Prop 5-2.1 against Theorem 5-1.1 (which reads the true payload accelerations):
    measured 1.5 cm / 0.8 deg at most, cable settling 0.68 s vs 0.59 s."""
    sc, res, s = ch5
    cen = run_study(load_scenario("ch5_three_leaders", ["cables.law=centralized"]), progress=False)
    d = deviation(res, cen)
    assert d["max_position_deviation_m"] < 0.05 and d["max_attitude_deviation_deg"] < 2.0
    assert summarize(cen)["payload"]["final_position_error_m"] < CONVERGED_POS_M


def test_agent_rate_does_not_change_the_run(ch5):
    """The scenarios use a 250 Hz agent rate; at 1 kHz the run differs by millimetres
    (3 mm / 0.14 deg measured), far below the 5 % settling band."""
    sc, res, _ = ch5
    fast = run_study(load_scenario("ch5_three_leaders", ["rates.control_rate_hz=1000"]), progress=False)
    d = deviation(res, fast)
    assert d["max_position_deviation_m"] < 0.01 and d["max_attitude_deviation_deg"] < 0.5


def test_ch5_followers_amplify_the_leaders():
    """Thesis 5-4-2: with ten followers the leaders' cable force drops by about the ratio
    of agents (13/3 = 4.3; the thesis says about four), its feedback part drops too, and
    the payload converges."""
    sc = load_scenario("ch5_three_leaders_ten_followers")
    res = run_study(sc, progress=False)
    s = summarize(res, run_study(sc, alone=True, progress=False))
    assert s["payload"]["final_position_error_m"] < CONVERGED_POS_M
    assert s["payload"]["final_attitude_error_deg"] < CONVERGED_ATT_DEG
    ratio = s["amplification"]["force_rms"]
    assert 13 / 3 * 0.85 < ratio < 13 / 3 * 1.15
    assert s["amplification"]["feedback_force_rms"] > 1.5
    assert s["consensus"]["disagreement_final"] < 1e-6 * s["consensus"]["disagreement_initial"]


def test_feasibility_reports_what_a_real_vehicle_could_not_do():
    issues = feasibility(load_scenario("ch5_three_leaders"))
    assert any("UAV 0" in i and "max_thrust_N" in i for i in issues)  # ~50 N on a 30 N vehicle
    crowded = feasibility(load_scenario("ch5_three_leaders_ten_followers"))
    assert any("apart" in i and "min_separation_m" in i for i in crowded)
    spread = feasibility(load_scenario("ch5_three_leaders_ten_followers", ["cables.lean=outward"]))
    assert not any("apart" in i for i in spread)
    assert feasibility(load_scenario("ch2_underactuated")) == []


@pytest.mark.parametrize("name,extra", [("ch6_single_leader", []), ("ch6_single_leader_ten_followers", [])])
def test_ch6_converges_to_the_ikp_configuration(name, extra):
    """Prop 6-3.1: the payload reaches the desired configuration within the run (the
    dynamic check that the IKP's cable lengths hang it at the desired attitude), the
    winch cables reach the IKP lengths and stay taut."""
    sc = load_scenario(name, extra)
    res = run_study(sc, progress=False)
    s = summarize(res)
    assert s["payload"]["final_position_error_m"] < 1e-3
    assert s["payload"]["final_attitude_error_deg"] < 0.05
    assert s["cables"]["winch_final_length_error_m"] < 1e-4
    assert s["cables"]["winch_min_tension_N"] > 0.0


def test_a_wrong_payload_model_acts_on_the_laws_only():
    """[model_error]: the laws run on the believed payload, the physics on the truth.  Inertia off by
    20 % is tolerated (the attitude loop's feedback absorbs it); a mass 20 % too high makes every agent
    compensate more weight than there is, and a payload at rest looks error-free to the followers, so it
    settles ABOVE the reference (NED: negative z error) by roughly dW / (m K_l) (benchmarks/model_error.py)."""
    base = ["scenario.duration_s=20"]
    inertia = summarize(run_study(load_scenario("ch5_three_leaders", [*base, "model_error.inertia_scale=1.2"]),
                                  progress=False))  # fmt: skip
    assert inertia["payload"]["settling_time_s"] is not None
    res = run_study(load_scenario("ch5_three_leaders", [*base, "model_error.mass_scale=1.2"]), progress=False)
    err = res.state[-1, 4:7] - res.ref[-1, 3:]
    sc = load_scenario("ch5_three_leaders")
    dW = 0.2 * sc.payload.mass_kg * sc.payload.gravity_m_s2
    k = sc.law.k_sum  # three leaders, no followers: the leaders hold all of K_sum
    predicted = dW / (1.2 * sc.payload.mass_kg * k)
    assert err[2] < 0.0
    # the one-axis estimate ignores the cable geometry and the attitude coupling (measured 4 % apart: 0.674
    # vs 0.646 m); 15 % would still catch a wrong gain share or a model error reaching the physics
    assert 0.85 * predicted < abs(err[2]) < 1.15 * predicted, (err, predicted)
