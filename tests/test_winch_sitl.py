"""The chapter 6 winch leader in SITL end to end (issue 5): ``towline run ch6_single_leader``'s launcher with real
processes -- the server (the leader body and its three winches behind ``WinchLeaderAutopilot``), the leader's
agent over MAVSDK (acceleration setpoints + SET_ACTUATOR_CONTROL_TARGET), the signed payload stream -- on free
loopback ports.  Against the thesis' claim for figure 6-10 ("the payload eventually converges to the desired
configuration", the cables to their IKP lengths) and against the in-process study of the same scenario."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pymavlink import mavutil
from sitl_helpers import assert_setpoint_loop_ran, free_run_ports

from mission.catalog import load_scenario
from mission.metrics import summarize
from mission.run import RunOptions, RunPorts, run
from mission.study import run_study

pytestmark = pytest.mark.sitl  # starts a run's processes or a server on real sockets: -m 'not sitl' leaves it out

NAME = "ch6_single_leader"
DURATION_S = 12.0  # the step at 4 s and ~4.3 s to settle (study): 3.7 s of margin in the band


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    sc = load_scenario(NAME, [], sitl=True)
    out = tmp_path_factory.mktemp("winch") / "run"
    opts = RunOptions(NAME, [], out, duration_s=DURATION_S, ports=RunPorts(**free_run_ports(1)), ready_timeout_s=120)
    return sc, out, run(sc, opts)


def test_winch_leader_converges_as_in_the_study(flown):
    sc, out, s = flown
    # a real-time closed loop: on a host too busy to keep real time (measured: real-time factor 0.3-0.5, stalls of
    # seconds) the stream-loss failsafe holds the leader mid-mission; every message below says how the host kept up
    host = {k: s["sitl"][k] for k in ("realtime_factor", "step_lag_ms_p99", "step_lag_ms_max")}
    study = summarize(run_study(load_scenario(NAME, ["scenario.duration_s=12"], sitl=True), progress=False))
    p = s["payload"]
    # fig 6-10: converged.  Measured in SITL 2-9 mm and 0.04-0.2 deg at 12-20 s (the study: 1e-5 m): the payload pose
    # reaches the leader through a 2 cm RTK-grade noisy stream and one or two control periods of link delay, so 3 cm
    # / 0.5 deg (about 5x and 10x those) -- still six times inside the 5 % settling band of 0.19 m
    assert p["final_position_error_m"] < 0.03, (p, host)
    assert p["final_attitude_error_deg"] < 0.5, (p, host)
    # settling: measured 4.30-4.37 s after the step in SITL, 4.40 s in the study (with the [sitl] body); 1 s covers
    # where the noise and the delays move the last band crossing
    assert p["settling_time_s"] is not None, (p, host)
    assert abs(p["settling_time_s"] - study["payload"]["settling_time_s"]) < 1.0, (p, host)
    c = s["cables"]
    # the IKP lengths (6-5-1: "converge ... without much disturbance"): measured 3-14 mm, the leader following the
    # payload pose the noisy stream gives it, so the position's 3 cm
    assert c["winch_final_length_error_m"] < 0.03, (c, host)
    # taut (Assumption 6-3.1): the study's least tension is 5.7 N; in SITL the stream's noise through k_p, k_d
    # (~1 N) and the step's transient have touched 0 for an instant, so: slack in under 1 % of the samples
    lam = np.load(out / "sim" / "truth.npz")["winch_tension"]
    assert (lam <= 0.0).any(axis=1).mean() < 0.01
    # the leader's effort: the force is the same law on the same body, gravity-dominated, so RMS within 10 %; the
    # torque on the payload carries the stream's noise through the tension law (measured 1.0-1.45x the study's)
    for key in ("force_rms_N", "uav_force_rms_N"):
        assert s["leader"][key] == pytest.approx(study["leader"][key], rel=0.1), key
    assert s["leader"]["torque_rms_Nm"] < 2.0 * study["leader"]["torque_rms_Nm"]


def test_winch_leader_flew_offboard_on_standard_messages(flown):
    sc, out, s = flown
    assert s["sitl"]["agent_exit_reasons"] == ["mission complete"]
    # the leader listens on the GCS command link (towline reference), as UAV leaders do: measured by hand, a live
    # change 3.4 s into a 20 s run accepted and flown to 1.5 mm / 0.24 deg
    leader = json.loads((out / "agents" / "uav_00.json").read_text())
    assert leader["command_link"] is not None and leader["command_link"]["malformed"] == 0, leader["command_link"]
    assert_setpoint_loop_ran(s["sitl"])
    (ap,) = json.loads((out / "sim" / "sim_stats.json").read_text())["autopilots"]
    assert sum(ap["rejected"].values()) == 0 and ap["offboard_loss_events"] == 0
    assert ap["mode_changes"][0][1] == "OFFBOARD"
    groups, winch, setpoints = set(), {}, 0
    tlog = mavutil.mavlink_connection(str(out / "sim" / "telemetry.tlog"), dialect="common")
    while (m := tlog.recv_match(type=["SET_ACTUATOR_CONTROL_TARGET", "DEBUG_VECT", "SET_POSITION_TARGET_LOCAL_NED"],
                                blocking=False)) is not None:  # fmt: skip
        if m.get_type() == "SET_ACTUATOR_CONTROL_TARGET":
            groups.add(m.group_mlx)
        elif m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
            setpoints += 1
        elif m.get_srcSystem() == 1 and m.name in ("WINCH_L", "WINCH_T"):
            winch.setdefault(m.name, []).append((m.time_usec * 1e-6, m.x, m.y, m.z))
    assert groups == {0, 1}  # torque and tensions
    assert setpoints > 90 * DURATION_S
    # the winch state in the tlog is the truth's (lengths m, applied tensions N)
    truth = np.load(out / "sim" / "truth.npz")
    t_l, lengths = np.array(winch["WINCH_L"])[:, 0], np.array(winch["WINCH_L"])[:, 1:]
    assert np.ptp(lengths, axis=0).max() > 0.05  # the cables moved with the step
    # the server sends the winch state at its own rate and logs the truth every few steps, so a DEBUG_VECT sample
    # falls between two truth samples (CI once saw one 2.2e-6 m above the truth's largest sample): each sample is
    # the truth interpolated at its time_usec.  Linear interpolation errs by at most h^2/8 max|l''|, about
    # max|second difference|/8; a quarter of the second difference allows twice that where the step kinks the
    # lengths, plus float32 rounding (DEBUG_VECT's fields; 2.4e-7 m at 2 m).  Measured: 3.4e-6 m against 0.6 mm
    tt, tl = truth["t_s"], truth["winch_length"]
    in_span = (t_l >= tt[0]) & (t_l <= tt[-1])
    assert in_span.mean() > 0.95, (t_l[[0, -1]], tt[[0, -1]])  # the two clocks are one (the sim's)
    tol = np.abs(np.diff(tl, 2, axis=0)).max() / 4 + 5e-7
    for j in range(3):
        err = np.abs(lengths[in_span, j] - np.interp(t_l[in_span], tt, tl[:, j]))
        assert err.max() <= tol, (j, err.max(), tol)
    assert np.min(np.array(winch["WINCH_T"])[:, 1:]) >= 0.0


def test_with_exact_sensors_ten_followers_reach_the_reference_as_the_study_does(tmp_path):
    """Section 6-5-2 flown: the winch leader and ten follower processes, the payload stream exact
    (``--no-sensor-noise``), against the study of the same [sitl] settings at the same control rate.  With one
    leader of eleven a payload at rest is held by the leader's 1/11 of the gain alone, so this is the check that
    nothing in SITL pulls statically: HOME_POSITION's degE7 rounding of each vehicle's origin (2-4 mm) held the
    payload 3.2 deg / 5 cm off for good before towline run passed the exact spawn points (agents.agent.local_origin)."""
    name, duration = "ch6_single_leader_ten_followers", 40.0
    sc = load_scenario(name, [], sitl=True)
    out = tmp_path / "run"
    opts = RunOptions(name, [], out, duration_s=duration, ports=RunPorts(**free_run_ports(sc.agents.n_agents)),
                      ready_timeout_s=120, sensor_noise=False)  # fmt: skip
    s = run(sc, opts)
    host = {k: s["sitl"][k] for k in ("realtime_factor", "step_lag_ms_p99", "step_lag_ms_max")}
    study_sc = load_scenario(name, [f"scenario.duration_s={duration}", "rates.control_rate_hz=100"], sitl=True)
    study = summarize(run_study(study_sc, progress=False))["payload"]
    p = s["payload"]
    assert s["sitl"]["agent_exit_reasons"] == ["mission complete"] * sc.agents.n_agents, s["sitl"]
    # measured at 40 s: SITL 0.6 mm / 0.30 deg, the study 0.5 mm / 0.45 deg, both still in the slow attitude tail;
    # the rounding's static offset was 5 cm / 3.2 deg.  1 cm and 1 deg sit between
    assert p["final_position_error_m"] < 0.01, (p, host)
    assert p["final_attitude_error_deg"] < 1.0, (p, host)
    # settling (5 % / 3 deg band): measured 17.1-17.4 s in SITL, 18.5 s in the study; the last crossing of a slow tail
    # moves with the run's delays, so 2.5 s
    assert p["settling_time_s"] is not None, (p, host)
    assert abs(p["settling_time_s"] - study["settling_time_s"]) < 2.5, (p, study, host)
