"""How the simulation server runs (``ServerOptions``), the winch leader's airborne start, and what the server
can simulate: the server's inputs, apart from the scenario (``sim_bridge.server.SimServer``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from sim_bridge.command_pipeline import PX4_PIPELINE_DELAY_S
from towline.faults import FaultSpec
from towline.scenario import Scenario, ScenarioError
from towline.wiring import (
    BROADCAST_ADDR,
    GCS_LOCAL_BASE,
    GCS_PORT,
    HIL_PORT_BASE,
    MONITOR_PORT,
    OFFBOARD_LOCAL_BASE,
    PAYLOAD_STREAM_PORT,
    VEHICLE_PORT_BASE,
    VEHICLE_PORT_HIGH_BASE,
)

GROUND_CONTACT_MASS_KG = 10.0  # (unscaled, a 2 kg payload's damping pole -2400 1/s diverges at 2 ms steps)
PAYLOAD_CONTACT_POINTS = 8
# the offboard (agent) link: the agent's own position and velocity fast, the rest at low rates
# (PX4's onboard profile streams ~200 messages/s that an agent would parse and drop)
AGENT_LINK_RATES_HZ = {
    "LOCAL_POSITION_NED": 50.0,
    "ATTITUDE_QUATERNION": 10.0,
    "ATTITUDE": 5.0,
    "GLOBAL_POSITION_INT": 5.0,
    "VFR_HUD": 1.0,
}
JSBSIM_DT_S = 0.001  # JSBSim's own step; a server step of 2 ms runs two of them
# the winch leader (issue 5): its law (6-16) needs its own attitude and body rates as fast as its position, at the
# agents' control rate; its autopilot passes the setpoints through at every physics step (the actuators of a fully
# actuated body: no 100 Hz position loop in between, which would add a period of delay to its fast winch modes)
WINCH_LEADER_LINK_RATES_HZ = dict(AGENT_LINK_RATES_HZ, LOCAL_POSITION_NED=100.0, ATTITUDE_QUATERNION=100.0)


@dataclass
class ServerOptions:
    """How to run: vehicle model, autopilot, signing key, output, ports (DESIGN.md defaults)."""

    vehicle: str = "point"  # "point" | "jsbsim"
    autopilot: str = "embedded"  # "embedded" | "px4" (the server as PX4's HIL simulator: sim_bridge.px4_hil)
    key: bytes | None = None
    out_dir: Path | None = None
    duration_s: float | None = None  # None: until SIGINT/SIGTERM
    realtime: bool = True
    payload_stream_dest: tuple[str, int] = (BROADCAST_ADDR, PAYLOAD_STREAM_PORT)
    monitor_dest: tuple[str, int] = (BROADCAST_ADDR, MONITOR_PORT)
    gcs_port: int = GCS_PORT
    offboard_local_base: int = OFFBOARD_LOCAL_BASE
    offboard_remote_base: int = VEHICLE_PORT_BASE
    offboard_remote_high_base: int = VEHICLE_PORT_HIGH_BASE
    gcs_local_base: int = GCS_LOCAL_BASE
    autopilot_rate_hz: float = 100.0  # PX4 runs its position controller at the estimator rate (EKF2: 100 Hz)
    command_delay_s: float = PX4_PIPELINE_DELAY_S  # the embedded autopilot's command to its motors, as PX4's
    truth_rate_hz: float = 100.0
    stats_interval_s: float = 5.0
    ready_file: Path | None = None  # touched when the loop runs (towline run waits for it)
    # fault injection: payload-stream outages (start, duration) in seconds of the mission clock, whose
    # start the server reads from ``mission_file`` (written by towline run) once it appears
    stream_outages: tuple[tuple[float, float], ...] = ()
    sensor_noise: bool = True  # False: the payload IMU node reports the truth (no noise, bias or latency)
    mission_file: Path | None = None
    # --- PX4 mode (autopilot "px4") ---
    hil_port_base: int = HIL_PORT_BASE  # PX4 instance i connects to hil_host:hil_port_base+i (PX4 fixes 4560)
    hil_host: str = "127.0.0.1"  # where the HIL links listen ("0.0.0.0": every address; the field rehearsal's)
    # issue 16: the payload carries a PX4 sensor pod, one more instance (index: the vehicles' count) that the
    # server feeds the payload's motion over HIL; ``towline payload-node`` then produces the payload stream from
    # its EKF2, and the server sends none of its own
    payload_pod: bool = False
    hil_sensor_rate_hz: float = 250.0  # HIL_SENSOR rate (PX4 sets IMU_INTEG_RATE 250); a multiple of 1/dt
    lockstep_timeout_s: float = 1.0  # wall seconds to wait for a HIL_ACTUATOR_CONTROLS before holding the last
    hil_noise: object | None = None  # sim_bridge.px4_hil.HilNoise; None: its defaults
    # the magnetometers' field: None, PX4 v1.16's own tables (what its EKF2 expects: a heading without bias); a
    # decimal year, the WMM's field then (PX4's tables differ from it: 0.38 deg of declination at the default
    # home at the end of 2026, a heading error EKF2 carries; towline.geomagnetic)
    mag_year: float | None = None
    vehicle_fault: FaultSpec | None = None  # issue 7: faults on each autopilot's offboard link, both directions
    # issue 5, the chapter 6 winch leader: its airborne start, from its law (the IKP is agents' code, so the caller
    # solves it): the body state (13,) relative to the payload at the origin and the law's hover command there
    winch_start: WinchStart | None = None


@dataclass(frozen=True)
class WinchStart:
    """The winch leader's airborne start (``agents.laws.winch.hover_command``): ``state`` (13,) [q, r, Omega,
    v] with r relative to the payload CoG at rest, level; the hover ``force_N`` (3,) world (gravity excluded),
    ``torque_Nm`` (3,) body and ``tension_N`` (3,) that hold it there; with followers, their share
    (``mission.towing_study.hover_forces``)."""

    state: tuple
    force_N: tuple
    torque_Nm: tuple
    tension_N: tuple
    follower_force_N: tuple = ()  # (n_f, 3) the followers' cable forces on the payload there (5-2 at rest), N


def embedded_autopilot_params(sc: Scenario) -> dict[str, float]:
    """The parameters a towing mission sets on every embedded autopilot (on PX4: ``mission.px4_sitl.mission_params``):
    PX4's limits set to the vehicle's (DESIGN.md) and the mission's offboard-loss time."""
    from sim_bridge.autopilot import MISSION_OFFBOARD_LOSS_S, thrust_min_fraction

    v = sc.vehicles
    return {
        "MPC_TILTMAX_AIR": v.max_tilt_deg,
        "MPC_THR_MIN": thrust_min_fraction(v.mass_kg, v.max_thrust_N, sc.payload.gravity_m_s2),
        "COM_OF_LOSS_T": MISSION_OFFBOARD_LOSS_S,
    }


def check_simulable(sc: Scenario) -> None:
    """What the server can simulate (a towing scenario with UAV leaders, or free flight); one clear
    ScenarioError otherwise — ``towline run`` asks before it starts anything."""
    if sc.agents.leader_kind == "winch" and sc.payload.present:
        if sc.scenario.start != "airborne":
            raise ScenarioError(sc.source, "scenario.start", "the winch leader starts in the air: 'airborne'")
    if sc.payload.present and not sc.towed:
        raise ScenarioError(
            sc.source, "agents.leader_kind", "SITL needs vehicles: a towed scenario ('uav') or free flight"
        )
