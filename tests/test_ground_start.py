"""The ground start end to end (DESIGN: "payload and vehicles landed, slack cables; the agents take off,
tension the cables and lift together"): ``towline run``'s launcher with real processes -- the server, one
agent per UAV over MAVSDK, the signed payload stream -- on a port plan moved to free loopback ports.  Every
vehicle arms in offboard, the payload leaves the ground during the climb and hangs at the lift-off hover
pose when the mission starts, and the mission then converges on the reference (relative to that pose).

And the preflight checks, in-process against a real payload stream: a stream signed with another key, or
a payload that is not at rest on the ground, stops the agent with a reason before anything arms."""

from __future__ import annotations

import asyncio
import json
import time

import numpy as np
import pytest
from sitl_helpers import free_port_bases, free_udp_port

from agents.liftoff import phase_times
from agents.payload_stream import PayloadStreamReceiver
from agents.process.ground import preflight
from agents.process.options import AgentOptions
from agents.process.telemetry import PositionVelocity, VehicleTelemetry
from mission.catalog import load_scenario
from mission.run import RunOptions, RunPorts, run
from sim_bridge.payload_imu import PayloadImuNode

ARM = 400  # MAV_CMD_COMPONENT_ARM_DISARM


def _free_ports() -> RunPorts:
    b = free_port_bases(3)
    return RunPorts(
        payload_stream=free_udp_port(), monitor=free_udp_port(), command=free_udp_port(), gcs=free_udp_port(),
        offboard_local_base=b["offboard_local_base"], offboard_remote_base=b["offboard_remote_base"],
        offboard_remote_high_base=b["offboard_remote_base_high"], gcs_local_base=b["gcs_local_base"],
    )  # fmt: skip


@pytest.mark.parametrize(
    ("name", "vehicle"),
    [
        ("ch5_three_leaders", "point"),  # 10 kg on three point masses, 46 N per cable
        ("ch5_three_leaders_6dof", "jsbsim"),  # 2 kg on three JSBSim multirotors behind PX4-like inner loops
    ],
)
@pytest.mark.sitl
def test_ground_start_lifts_the_payload_and_flies_the_mission(name, vehicle, tmp_path):
    # the scenarios' 5 m hover: their reference (60 deg about [3,2,1], 1 m down) tilts the 1.6 m disc's rim 1.4 m
    # lower, so a hover pose much lower than that would ask the laws to put the payload into the ground
    overrides = ["scenario.start=ground", f"vehicles.model={vehicle}"]
    sc = load_scenario(name, overrides, sitl=True)
    out = tmp_path / "run"
    opts = RunOptions(name, overrides, out, vehicle=vehicle, duration_s=14.0, ports=_free_ports(), ready_timeout_s=120)
    s = run(sc, opts)

    agents = [json.loads((out / "agents" / f"uav_{i:02d}.json").read_text()) for i in range(sc.agents.n_agents)]
    assert [a["exit_reason"] for a in agents] == ["mission complete"] * 3
    assert all(a["ground"]["armed"] for a in agents)
    mission = json.loads((out / "mission.json").read_text())
    # what the autopilots saw: one arm command each, accepted, offboard before the lift, no setpoint rejected
    for ap in json.loads((out / "sim" / "sim_stats.json").read_text())["autopilots"]:
        assert ap["commands"].get(str(ARM)) == 1 and set(ap["command_results"]) == {"0"}  # MAV_RESULT_ACCEPTED
        assert ap["mode_changes"][0][1] == "OFFBOARD" and ap["mode_changes"][0][0] < mission["lift_start_s"]
        assert sum(ap["rejected"].values()) == 0 and ap["armed"]
    times = phase_times(sc)
    assert mission["mission_start_s"] == pytest.approx(mission["lift_start_s"] + times["settle"][1])
    truth = np.load(out / "sim" / "truth.npz")
    t, x, veh = truth["t_s"], truth["payload"], truth["vehicle_pos"]
    before = t < mission["lift_start_s"] - 2.5  # before anything armed: all on the ground
    assert np.abs(veh[before, :, 2]).max() < 0.05 and np.abs(x[before, 6]).max() < 0.05
    g = s["ground_start"]
    # the payload stays down until the cables carry it, leaves the ground within the climb's first seconds
    # (the tension phase feeds the full hover force forward; the climb's setpoints then pull it up) ...
    climb0 = times["climb"][0]
    assert climb0 - 0.5 <= g["liftoff_s"] <= climb0 + 2.0
    # ... and hangs at the hover pose when the mission starts: measured 9 cm (point, 10 kg on PX4's soft
    # position loops, ~4 N/m vertically per vehicle) and 2 mm (JSBSim, 2 kg) at 5 m; 0.2 m is ~twice the worst,
    # and the level/yaw bound is the mission's settling band (3 deg), so the laws start where airborne runs do
    assert g["hover_position_error_m"] < 0.2
    assert g["hover_tilt_deg"] < 3.0 and abs(g["hover_yaw_deg"]) < 3.0
    assert g["min_tension_N"] > 1.0  # every cable taut
    assert g["min_vehicle_altitude_m"] > sc.scenario.start_altitude_m
    # the mission after it: the reference relative to the lift-off hover pose, reached as in airborne runs
    # (test_sitl_run: < 0.1 m and 2 deg for the JSBSim vehicles; measured 1-3 cm, 0.3-0.4 deg after 15-16 s)
    assert s["payload"]["final_position_error_m"] < 0.1
    assert s["payload"]["final_attitude_error_deg"] < 2.0
    assert s["sitl"]["payload_packets_rejected"] == 0


class _Stream:
    """A real payload node (sim_bridge.payload_imu) broadcasting a payload state to a real receiver."""

    def __init__(self, key: bytes):
        self.port = free_udp_port()
        self.node = PayloadImuNode(key, dest=("127.0.0.1", self.port), seed=1)
        self.t = 0.0

    def send(self, seconds: float, position=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0)) -> None:
        q, w, a = np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), np.zeros(3)
        end = self.t + seconds
        while self.t < end:
            self.t += 0.004
            self.node.update(self.t, q, np.array(position), np.array(velocity), w, a)
            time.sleep(0.004)


def _run_preflight(stream_key: bytes, agent_key: bytes, **motion) -> dict | str:
    stream = _Stream(stream_key)
    rx = PayloadStreamReceiver(agent_key, port=stream.port)
    own = VehicleTelemetry(PositionVelocity(np.zeros(3), np.zeros(3), time.monotonic()), np.zeros(3), armed=False,
                           in_air=False)  # fmt: skip
    opts = AgentOptions(uav=0, preflight_timeout_s=2.0)

    async def main():
        task = asyncio.create_task(preflight(opts, rx, own, 0.01))
        while not task.done():
            await asyncio.to_thread(stream.send, 0.1, **motion)
            own.pv = PositionVelocity(np.zeros(3), np.zeros(3), time.monotonic())
        return task.result()

    try:
        return asyncio.run(main())
    finally:
        rx.close()
        stream.node.close()


def test_preflight_passes_a_payload_at_rest_on_the_ground():
    key = bytes(range(32))
    found = _run_preflight(key, key)
    assert isinstance(found, dict), found
    assert np.linalg.norm(found["payload_ground_m"]) < 0.05


def test_preflight_refuses_a_wrongly_signed_stream():
    reason = _run_preflight(bytes(range(32)), bytes(range(1, 33)))
    assert isinstance(reason, str) and reason.startswith("preflight: payload stream wrongly signed"), reason


def test_preflight_refuses_a_moving_or_airborne_payload():
    key = bytes(range(32))
    assert "not at rest" in _run_preflight(key, key, velocity=(0.5, 0.0, 0.0))
    assert "not on the ground" in _run_preflight(key, key, position=(0.0, 0.0, -1.0))
