"""The landing end to end (issue 5: "... -> mission -> land"): ``towline run``'s launcher with real processes --
the server, one agent per UAV over MAVSDK, the signed payload stream -- on a port plan moved to free loopback
ports (as tests/test_ground_start.py).  Three leaders fly a short airborne mission, then land together from the
mission end: the payload comes down onto the ground and lies level, every vehicle lands beside it, its
autopilot disarms it, every agent exits 'landed', and nothing is left running."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sitl_helpers import free_run_ports, processes_naming

from agents.liftoff import CLIMB_SPEED_M_S, DISC_MARGIN_M, landing_duration_s
from agents.process.ground import LIFT_STREAM_LOSS_S
from agents.process.landing import DISARM_WAIT_S
from mission.catalog import load_scenario
from mission.run import RunFailed, RunOptions, RunPorts, run

pytestmark = pytest.mark.sitl  # starts a run's processes or a server on real sockets: -m 'not sitl' leaves it out


def test_the_team_lands_the_payload_and_itself_after_the_mission(tmp_path):
    # 2 m up and a 2 s mission (before the reference step at 4 s): ~24 s of landing, ~31 s wall in all (measured)
    overrides = ["scenario.finish=land", "scenario.start_altitude_m=2"]
    name = "ch5_three_leaders"  # point vehicles, 10 kg on three 1 kg UAVs, outward cables ([sitl])
    sc = load_scenario(name, overrides, sitl=True)
    out = tmp_path / "run"
    ports = RunPorts(**free_run_ports(3))
    s = run(sc, RunOptions(name, overrides, out, duration_s=2.0, ports=ports, ready_timeout_s=120))

    agents = [json.loads((out / "agents" / f"uav_{i:02d}.json").read_text()) for i in range(sc.agents.n_agents)]
    assert [a["exit_reason"] for a in agents] == ["landed"] * 3
    assert processes_naming(out) == []  # the launcher tore everything down
    g = s["landing"]
    assert g["agents_planned"] == 3 and g["phase_times_agree"]  # one plan, the same clock, nobody talking
    # the payload rests on the ground, level: its CoG within 2 cm of where a lying disc rests (the ground
    # contact's penetration under 10 kg is millimetres; measured 0.6 mm) and tilted less than 2 deg (flat
    # simulated ground: a disc resting on its rim or on a vehicle would be tilted tens of degrees; measured 0.004)
    assert g["payload_on_ground"]
    assert abs(g["final_payload_height_m"]) < 0.02
    assert g["final_payload_tilt_deg"] < 2.0
    # it came down gently: at most the planned 0.5 m/s plus 20 % tracking overshoot (measured 0.507), and onto the
    # ground at under 0.2 m/s -- the speed the descent's last cosine ramp still has 5 cm before its end, i.e.
    # the payload hanging 5 cm lower than the plan (measured 0.04 m/s, 0.4 s before the descent's end)
    assert g["max_descent_speed_m_s"] < 1.2 * CLIMB_SPEED_M_S
    assert g["touchdown_speed_m_s"] < 0.2
    # the formation carried it all the way down: no cable went slack before it touched (measured >= 41 N)
    assert g["min_tension_descent_N"] > 1.0
    # every vehicle landed and disarmed -- the autopilots' own state, not the agents' word -- and on the ground
    assert g["all_landed_and_disarmed"] and g["vehicles_landed"] == [True] * 3
    assert g["final_vehicle_altitude_max_m"] < 0.05
    # within the plan plus the autopilot's land detector (1 s) and auto-disarm (2 s), and the agents' margin
    # (measured: 24.1 s for a 21 s plan, every vehicle disarmed by its autopilot)
    plan_s = landing_duration_s(sc, agents[0]["landing"]["descent_height_m"])
    assert plan_s < g["all_disarmed_after_s"] < plan_s + DISARM_WAIT_S + 2.0
    # each on its own landing spot beside the payload, outside its disc (the truth, against the agents' plan)
    truth = np.load(out / "sim" / "truth.npz")
    veh, x = truth["vehicle_pos"][-1], truth["payload"][-1]
    spots = np.array([a["landing"]["spot_m"] for a in agents])
    assert np.abs(veh[:, :2] - spots[:, :2]).max() < 0.1  # 10 cm: the PD's error on the ground, measured ~1 cm
    radial = np.linalg.norm(veh[:, :2] - x[4:6], axis=-1)  # from the CoG: 0.1 m off the disc's centre (C-1)
    assert radial.min() > sc.payload.radius_m + DISC_MARGIN_M - 0.1
    for ap in json.loads((out / "sim" / "sim_stats.json").read_text())["autopilots"]:
        assert not ap["armed"] and ap["landed"] and ap["offboard_loss_events"] == 0
        assert sum(ap["rejected"].values()) == 0


def test_a_payload_stream_lost_during_the_landing_hands_the_team_to_hold_in_the_air(tmp_path):
    """A landing failure path: the payload stream stops 6 s into the landing and stays off (fault injection,
    ``--stream-outage``).  The plan runs on the stream's clock, so it pauses, each agent tracking its last
    setpoint with its cable's feed-forward; after LIFT_STREAM_LOSS_S of silence every agent gives up with its
    reason and hands its vehicle to PX4's hold -- no descent on dead reckoning, no landing blind -- and the
    launcher tears down.  (What PX4's hold then does with the load is the autopilot's: the embedded one, as PX4
    with MPC_USE_HTE = 0, clamps its vertical integrator at 1 g and lets a vehicle carrying three times its
    weight sink: docs/px4-sitl.md, "The landing".)"""
    overrides = ["scenario.finish=land", "scenario.start_altitude_m=2"]
    name = "ch5_three_leaders"
    sc = load_scenario(name, overrides, sitl=True)
    out = tmp_path / "run"
    mission_s, lost_after_s = 2.0, 6.0  # the outage from 6 s into the landing: levelled, descending
    with pytest.raises(RunFailed) as failed:  # a landing that did not land is a failed run (issue 15, class 4)
        run(sc, RunOptions(name, overrides, out, duration_s=mission_s, ports=RunPorts(**free_run_ports(3)),
                           ready_timeout_s=120, stream_outages=[(mission_s + lost_after_s, 600.0)]))  # fmt: skip
    s = failed.value.summary
    assert "landing: payload stream lost" in s["failed"] and s == json.loads((out / "summary.json").read_text())

    agents = [json.loads((out / "agents" / f"uav_{i:02d}.json").read_text()) for i in range(sc.agents.n_agents)]
    reasons = [a["exit_reason"] for a in agents]
    assert reasons == [f"landing: payload stream lost for {LIFT_STREAM_LOSS_S:g} s: hold"] * 3, reasons
    assert processes_naming(out) == []
    g = s["landing"]
    assert g["agents_planned"] == 3 and not g["all_landed_and_disarmed"]
    assert g["vehicles_landed"] == [False] * 3 and g["vehicles_disarmed"] == [False] * 3
    end = json.loads((out / "mission.json").read_text())["mission_end_s"]
    aps = json.loads((out / "sim" / "sim_stats.json").read_text())["autopilots"]
    # each vehicle's last mode is PX4's hold, entered once the agents gave up: the stream's last sample (6 s in)
    # plus LIFT_STREAM_LOSS_S, within a second (the agents' loop and MAVSDK's mode switch; measured 11.0 s)
    handover = []
    for ap in aps:
        t_mode, mode = ap["mode_changes"][-1]
        assert mode == "AUTO_LOITER", ap["mode_changes"]
        handover.append(t_mode - end)
    assert all(lost_after_s + LIFT_STREAM_LOSS_S - 0.5 < t < lost_after_s + LIFT_STREAM_LOSS_S + 1.0
               for t in handover), handover  # fmt: skip
    # until then the agents held the team in the air on their own feed-forward through the silence: the payload
    # 0.5 m or more off the ground (it was descending from 1.5 m; measured 0.72 m at least) and every cable taut
    # (10 kg on three: ~45 N; measured 43 N at least)
    truth = np.load(out / "sim" / "truth.npz")
    t = truth["t_s"] - end
    silent = (t > lost_after_s + 2.0) & (t < min(handover) - 0.05)  # 2 s: stopping from the 0.5 m/s descent
    assert silent.sum() > 100
    assert (-truth["payload"][silent, 6]).min() > 0.5
    assert truth["tension"][silent].min() > 20.0
    # the payload's vertical speed that of a hold, not a fall (measured 0.11 m/s at most)
    assert np.abs(truth["payload"][silent, 12]).max() < 0.2
