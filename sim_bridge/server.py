"""The real-time simulation server (``towline sim``): the truth of a SITL run.

One process steps the physics at ``dt`` paced to the wall clock: the payload rigid body
(A-30) with ground contact, every vehicle (point mass or JSBSim multirotor) behind its
embedded PX4-compatible autopilot, elastic cables between them (taut/slack
spring-dampers: the same ``sim_bridge.physics.towing`` cable law the studies test
against the rigid model), the chapter 6 winch leader's body and its three winch cables
behind ``sim_bridge.winch_autopilot`` (vehicle 0; docs/winch-leader-sitl.md), the payload's
IMU node broadcasting the signed payload stream, and the monitoring bus.  If it falls behind it
runs slower than real time rather than taking bigger steps or catching up in a burst (at most
``MAX_CATCH_UP_S``), and says so (real-time factor, step lag, ``slips`` and ``slipped_s``).  Every
MAVLink datagram it sends or receives goes into the run's ``telemetry.tlog``; the truth
is logged to ``truth.npz``; statistics to ``sim_stats.json``.  SIGINT/SIGTERM stop it
cleanly with everything flushed.

Nothing lost (issue 7): the truth is also flushed as it goes, in chunks a killed server leaves behind
(``sim_bridge.truth_log``: ``TruthLog``, and ``load_truth`` that reads either).
"""

from __future__ import annotations

import gc
import logging
import math
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from sim_bridge.command_pipeline import PX4_PIPELINE_DELAY_S
from sim_bridge.monitor_bus import MonitorPublisher
from sim_bridge.physics import rigid_body, towing
from sim_bridge.tlog import TlogWriter
from sim_bridge.truth_log import TRUTH_KEYS, WINCH_TRUTH_KEYS, TruthLog
from sim_bridge.vehicles import IDLE, PointVehicle, VehicleCommand
from towline.attitude import quat_to_dcm, quat_to_mrp
from towline.cables import hover_attachment_forces, mu_for_cable_angle
from towline.faults import FaultInjector, FaultSpec, stream_seed
from towline.jsonfile import OutputWriteError, write_json_atomic
from towline.mission_window import read_mission_window
from towline.payload import E3, PayloadModel, disc_attachment_points, rim_points
from towline.scenario import Scenario, ScenarioError
from towline.winch_geometry import leader_body_from_scenario
from towline.winch_link import BODY_MAX_FORCE_N, TORQUE_SCALE_NM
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

log = logging.getLogger(__name__)
Array = NDArray[np.float64]

GROUND_STIFFNESS_N_M = 2e4  # per payload contact point, for the C-1 payload (10 kg); scaled with the payload mass:
GROUND_DAMPING_N_S_M = 600.0  # the contact's eigenvalues then stay those of C-1, inside RK4's stability at dt = 2 ms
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
    hil_port_base: int = HIL_PORT_BASE  # PX4 instance i connects to 127.0.0.1:hil_port_base+i (PX4 fixes 4560)
    hil_sensor_rate_hz: float = 250.0  # HIL_SENSOR rate (PX4 sets IMU_INTEG_RATE 250); a multiple of 1/dt
    lockstep_timeout_s: float = 1.0  # wall seconds to wait for a HIL_ACTUATOR_CONTROLS before holding the last
    hil_noise: object | None = None  # sim_bridge.px4_hil.HilNoise; None: its defaults
    mag_year: float | None = None  # decimal year of the WMM field; None: today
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


@dataclass
class ServerStats:
    steps: int = 0
    sim_time_s: float = 0.0
    wall_s: float = 0.0
    lags_ms: list = field(default_factory=list)  # one array per stats interval
    behind_since_s: float | None = None
    slips: int = 0  # times the schedule was moved on instead of caught up (MAX_CATCH_UP_S)
    slipped_s: float = 0.0  # wall time given up in those: sim_time_s = wall_s - slipped_s, give or take a step
    stalls: list = field(default_factory=list)  # (sim t_s, lag_ms) of every step late by > STALL_S (the first
    stall_count: int = 0  # MAX_STALLS_LISTED listed; all counted)
    pinned_until_s: float | None = None  # an airborne start held as set up until then (sim clock)

    def summary(self) -> dict:
        lags = np.concatenate(self.lags_ms) if self.lags_ms else np.zeros(1)
        return {
            "steps": self.steps,
            "sim_time_s": self.sim_time_s,
            "wall_s": self.wall_s,
            "realtime_factor": self.sim_time_s / self.wall_s if self.wall_s > 0 else None,
            "step_lag_ms_p50": float(np.percentile(lags, 50)),
            "step_lag_ms_p99": float(np.percentile(lags, 99)),
            "step_lag_ms_max": float(lags.max()),
            "slips": self.slips,
            "slipped_s": self.slipped_s,
            "pinned_until_s": self.pinned_until_s,
            "stall_count": self.stall_count,
            "stall_max_ms": max((lag for _, lag in self.stalls), default=None),
            "stalls": [{"t_s": t, "lag_ms": lag} for t, lag in self.stalls],
        }


# The most a late server catches up in one burst of steps. Behind by more (a host stall: measured 100-170 ms
# lags on a loaded two-core host), it moves its schedule on and runs slower than real time (DESIGN.md): a
# catch-up burst steps the physics faster than the agents can answer, i.e. open loop for as long as the stall,
# which made the 6-DoF followers of tests/test_sitl_run.py lose the payload (4 m, cables slack). One agent
# control period at 100 Hz: a burst never outruns the agents by more than one of their ticks.
MAX_CATCH_UP_S = 0.01
# A step this late is a stall (issue 15): ten agent control periods without physics, the agents flying open
# loop on old data. Every one is recorded (ServerStats.stalls) and logged, at most one line per STALL_LOG_S of
# wall time (with the count since the last line), never only once per run.
STALL_S = 0.1
STALL_LOG_S = 1.0
MAX_STALLS_LISTED = 1000


def _vehicle_spacing(count: int) -> Array:
    """Free flight: the vehicles side by side along east, 2 m apart, centred on the origin."""
    east = 2.0 * (np.arange(count) - (count - 1) / 2.0)
    return np.stack([np.zeros(count), east, np.zeros(count)], axis=-1)


MAX_INSTANCES = 254  # sysid i + 1 of vehicle i is 1..254 (255: a GCS)


def port_plan(n_vehicles: int, *, payload_stream: int, monitor: int, gcs: int, offboard_local_base: int,
              offboard_remote_base: int, offboard_remote_high_base: int, gcs_local_base: int,
              command: int | None = None) -> dict[int, str]:  # fmt: skip
    """Every UDP port a run of ``n_vehicles`` embedded autopilots uses (port -> what it is), checked as a whole
    (issue 15): from 71 vehicles on the standard plan's offboard ports ran into the payload, monitor and command
    ports. Raises ValueError naming the port and its two uses, or a port beyond 65535."""
    from sim_bridge.autopilot import offboard_remote_port

    uses = [("the payload stream", payload_stream), ("the monitoring bus", monitor), ("the GCS port", gcs)]
    if command is not None:
        uses.append(("the GCS command link", command))
    for i in range(n_vehicles):
        uses += [(f"vehicle {i}'s offboard link", offboard_local_base + i),
                 (f"vehicle {i}'s agent", offboard_remote_port(i, offboard_remote_base, offboard_remote_high_base)),
                 (f"vehicle {i}'s GCS link", gcs_local_base + i)]  # fmt: skip
    plan: dict[int, str] = {}
    for what, port in uses:
        if not 0 < port < 65536:
            raise ValueError(f"{what} would be on port {port}: beyond 1..65535")
        if port in plan:
            raise ValueError(f"port {port} would be both {plan[port]} and {what}")
        plan[port] = what
    return plan


def max_vehicles(**ports) -> int:
    """The most vehicles ``port_plan`` allows with these ports (its keyword arguments, not ``n_vehicles``)."""
    for n in range(1, MAX_INSTANCES + 1):
        try:
            port_plan(n, **ports)
        except ValueError:
            return n - 1
    return MAX_INSTANCES


def check_port_plan(sc: Scenario, n_vehicles: int, ports: dict) -> None:
    """``port_plan`` as a ScenarioError naming the scenario's vehicle count and the most the plan allows."""
    try:
        port_plan(n_vehicles, **ports)
    except ValueError as exc:
        key = "vehicles.count" if sc.free_flight else "agents.n_followers"
        raise ScenarioError(
            sc.source,
            key,
            f"{n_vehicles} vehicles do not fit the port plan: {exc}; allowed: at "
            f"most {max_vehicles(**ports)} vehicles with these ports",
        ) from None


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


class SimServer:
    """Build from a scenario; ``run()`` until the duration or a stop signal."""

    def __init__(self, sc: Scenario, opts: ServerOptions):
        check_simulable(sc)
        self.sc, self.opts = sc, opts
        self.dt = sc.rates.physics_dt_s
        self.px4 = opts.autopilot == "px4"
        if opts.autopilot not in ("embedded", "px4"):
            raise ValueError(f"ServerOptions.autopilot must be 'embedded' or 'px4', got {opts.autopilot!r}")
        if self.px4:
            self._check_px4_mode()
        self.winch = sc.payload.present and sc.agents.leader_kind == "winch"
        if self.winch and (self.px4 or opts.winch_start is None):
            problem = "the winch leader needs the embedded autopilot and its start (ServerOptions.winch_start)"
            raise ScenarioError(sc.source, "agents.leader_kind", problem)
        if not self.px4:  # before any socket: the whole plan, not the first bind that fails
            check_port_plan(sc, sc.vehicles.count if sc.free_flight else sc.agents.n_agents, self._ports())
        self.stats = ServerStats()
        self._stop = threading.Event()
        # issue 15, class 12: a launcher's airborne start (it writes the mission file) holds until its mission.
        # Point vehicles only: a JSBSim multirotor's rotors and inner loops must fly to settle into their hover;
        # held from its first step it was released mid-transient (measured: two cables slack for 20 ms at the
        # release). Its run reports where the mission started instead (sitl.started_as_planned)
        self._pin_start = (not self.px4 and opts.vehicle == "point" and sc.payload.present
                           and sc.scenario.start == "airborne" and opts.mission_file is not None)  # fmt: skip
        self._pinned = False
        self._outage_windows: list[tuple[float, float]] | None = None
        self._in_outage = False
        out = opts.out_dir
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
        self.tlog = TlogWriter(out / "telemetry.tlog") if out is not None else None
        tap = self.tlog.write if self.tlog is not None else None
        self._build_world()
        if self.px4:
            self._build_hil_links(tap)
        else:
            self._build_autopilots(tap)
        self.monitor = MonitorPublisher(opts.monitor_dest, tap=tap)
        self.imu = None
        if sc.payload.present:
            from sim_bridge.payload_imu import ImuNoise, PayloadImuNode

            noise = ImuNoise() if opts.sensor_noise else ImuNoise.none()
            self.imu = PayloadImuNode(opts.key, dest=opts.payload_stream_dest, noise=noise, seed=sc.scenario.seed,
                                      tap=tap)  # fmt: skip
        self.truth = TruthLog(opts.out_dir, TRUTH_KEYS + (WINCH_TRUTH_KEYS if self.winch else ()))
        self._incomplete: dict[str, str] = {}  # output file -> why the device refused it (issue 15, class 9)

    # --- construction -------------------------------------------------------------------

    def _ports(self) -> dict:
        o = self.opts
        return {"payload_stream": o.payload_stream_dest[1], "monitor": o.monitor_dest[1], "gcs": o.gcs_port,
                "offboard_local_base": o.offboard_local_base, "offboard_remote_base": o.offboard_remote_base,
                "offboard_remote_high_base": o.offboard_remote_high_base,
                "gcs_local_base": o.gcs_local_base}  # fmt: skip

    def _make_vehicle(self, position: Array, velocity: Array, yaw: float = 0.0):
        v = self.sc.vehicles
        if self.opts.vehicle == "jsbsim":
            from sim_bridge.physics.jsbsim_vehicle import JsbsimVehicle

            sc = self.sc.scenario
            return JsbsimVehicle(
                mass_kg=v.mass_kg, inertia_kgm2=v.inertia_kgm2, max_thrust_N=v.max_thrust_N,
                max_tilt_rad=math.radians(v.max_tilt_deg), position_m=position, yaw_rad=yaw,
                dt_s=JSBSIM_DT_S if self.dt % JSBSIM_DT_S < 1e-12 else self.dt,
                seed=sc.seed, origin_lat_deg=sc.origin_lat_deg, origin_lon_deg=sc.origin_lon_deg,
                gravity_m_s2=self.sc.payload.gravity_m_s2, **self._px4_airframe(),
            )  # fmt: skip
        return PointVehicle(
            mass_kg=v.mass_kg, max_thrust_N=v.max_thrust_N, max_tilt_rad=math.radians(v.max_tilt_deg),
            position_m=position, velocity_m_s=velocity, yaw_rad=yaw, gravity_m_s2=self.sc.payload.gravity_m_s2,
        )  # fmt: skip

    def _build_world(self) -> None:
        sc = self.sc
        g = sc.payload.gravity_m_s2
        airborne = sc.scenario.start == "airborne"
        h = sc.scenario.start_altitude_m if airborne else 0.0
        self.hover_force = []
        self.leader = None  # the chapter 6 winch leader body's spec (towline.winch_geometry.LeaderBodySpec), vehicle 0
        self._payload_damping = 0.0
        if sc.free_flight:
            self.spec = None
            self.payload_x = None
            starts = _vehicle_spacing(sc.vehicles.count) + np.array([0.0, 0.0, -h])
            self.vehicles = [self._make_vehicle(p, np.zeros(3)) for p in starts]
            self.hover_force = [np.array([0.0, 0.0, -sc.vehicles.mass_kg * g])] * len(starts)
            return
        p = sc.payload
        # single-cable attachment points: every agent on the rim (chapter 5 layout); with the winch leader (its own
        # three cables) the followers at the C-1 points (agents.laws.setup.agent_layout)
        if self.winch:
            n = sc.agents.n_followers
            attach = disc_attachment_points(n, p.radius_m, np.array(p.cog_offset_m), sc.agents.attachment_slots or None)
        else:
            n = sc.agents.n_agents
            attach = rim_points(n, p.radius_m, np.array(p.cog_offset_m))
        model = PayloadModel(p.mass_kg, np.diag(p.inertia_kgm2), attach, g)
        c = sc.cables
        self.spec = towing.TowingSpec(
            payload=model, uav_mass_kg=np.full(n, sc.vehicles.mass_kg), cable_length_m=np.full(n, c.length_m),
            cable_model="elastic", stiffness_N_m=c.stiffness_N_m, damping_N_s_m=c.damping_N_s_m,
        )  # fmt: skip
        self.model = model
        ring = disc_attachment_points(PAYLOAD_CONTACT_POINTS - 1, p.radius_m, np.array(p.cog_offset_m))
        self.contact_m = np.vstack([ring, np.zeros((1, 3))])  # rim points and the CoG
        self._contact_reach_m = float(np.linalg.norm(self.contact_m, axis=-1).max()) + 0.01
        x = np.zeros(rigid_body.STATE_SIZE)
        x[0] = 1.0
        x[4:7] = [0.0, 0.0, -h]
        # SITL starts at rest: the vehicles hold for seconds before the mission, so an initial
        # payload twist (C-2) would have decayed by then; the studies apply it at t = 0
        self.payload_x = x
        self.ref_origin = x[4:7].copy()  # references are relative to the start pose (DESIGN.md)
        if airborne:
            if self.winch:  # the followers' share of the laws' equilibrium (the caller's, as the leader's start)
                F = np.array(self.opts.winch_start.follower_force_N, dtype=float).reshape(n, 3)
            else:
                F = hover_attachment_forces(model, mu_for_cable_angle(p.mass_kg, g, attach, c.angle_deg, c.lean))
            lam = np.linalg.norm(F, axis=-1)
            eta = F / lam[:, None]
            stretch = lam / c.stiffness_N_m
            pos = x[4:7] + attach + (c.length_m + stretch)[:, None] * eta
            vel = np.tile(x[10:13], (n, 1)) + np.cross(x[7:10], attach)
            self.hover_force = [lam[i] * eta[i] - sc.vehicles.mass_kg * g * E3 for i in range(n)]
        else:
            # landed beside their attachment points, cables slack
            radial = attach - attach.mean(axis=0)
            radial[:, 2] = 0.0
            radial /= np.linalg.norm(radial, axis=-1, keepdims=True)
            pos = attach + 0.6 * c.length_m * radial
            pos[:, 2] = 0.0
            vel = np.zeros((n, 3))
            self.hover_force = [np.array([0.0, 0.0, -sc.vehicles.mass_kg * g])] * n
        self.vehicles = [self._make_vehicle(pos[i], vel[i]) for i in range(n)]
        if self.winch:  # issue 5: the leader body, vehicle 0, hovers over the payload (its law's IKP)
            from sim_bridge.vehicles import LeaderBodyVehicle

            ws = self.opts.winch_start
            self.leader = leader_body_from_scenario(sc)
            xl = np.array(ws.state, dtype=float)
            xl[4:7] += x[4:7]
            # the external payload damping of 6-13: the leader alone (6-5-1); 6-5-2 removes it with followers
            self._payload_damping = sc.winch_leader.payload_damping if not n else 0.0
            self.vehicles.insert(0, LeaderBodyVehicle(
                self.leader.mass_kg, self.leader.inertia_kgm2, xl, BODY_MAX_FORCE_N, TORQUE_SCALE_NM, g,
            ))  # fmt: skip
            self.hover_force.insert(0, np.array(ws.force_N, dtype=float))

    def ready_info(self) -> dict:
        """What the ready file says: with the embedded autopilots, each vehicle's LOCAL_NED origin in the shared
        frame (its spawn point, exactly; towline run passes it to the agents: GPS_GLOBAL_ORIGIN's degE7 would round
        it to ~1 cm, agents.agent.local_origin).  PX4 sets its own origin at its first GPS fix: not given."""
        info: dict = {"ready": True}
        if not self.px4:
            info["local_origins_ned_m"] = [[float(v) for v in ap.start_ned_m] for ap in self.autopilots]
        return info

    def _build_autopilots(self, tap) -> None:
        from sim_bridge.autopilot import EmbeddedAutopilot
        from sim_bridge.command_pipeline import CommandPipeline

        o, sc = self.opts, self.sc
        airborne = sc.scenario.start == "airborne"
        self.autopilots = []
        vf = o.vehicle_fault if o.vehicle_fault is not None and o.vehicle_fault.active else None
        for i, veh in enumerate(self.vehicles):
            st = veh.state()
            fault = FaultInjector(vf, stream_seed(vf, sc.scenario.seed, i)) if vf is not None else None
            fault_out = FaultInjector(vf, stream_seed(vf, sc.scenario.seed, 1000 + i)) if vf is not None else None
            common = dict(
                origin_lat_deg=sc.scenario.origin_lat_deg,
                origin_lon_deg=sc.scenario.origin_lon_deg, origin_alt_m=sc.scenario.origin_alt_m,
                start_ned_m=st.position_m, tap=tap, offboard_local_base=o.offboard_local_base,
                offboard_remote_base=o.offboard_remote_base, offboard_remote_base_high=o.offboard_remote_high_base,
                gcs_local_base=o.gcs_local_base, gcs_remote_port=o.gcs_port,
                control_rate_hz=o.autopilot_rate_hz, start_armed=airborne,
                offboard_fault=fault, offboard_fault_out=fault_out,
            )  # fmt: skip
            if self.winch and i == 0:
                from sim_bridge.winch_autopilot import HoldGains, WinchLeaderAutopilot

                w = sc.winch_leader
                common["control_rate_hz"] = 1.0 / self.dt
                ap = WinchLeaderAutopilot(
                    i, mass_kg=veh.mass_kg, max_thrust_N=veh.max_force_N, offboard_rates_hz=WINCH_LEADER_LINK_RATES_HZ,
                    hold_gains=HoldGains(K=w.K, beta=w.beta, k=w.k, zeta=w.zeta, k_p=w.k_p, k_d=w.k_d), **common,
                )  # fmt: skip
                ws = self.opts.winch_start
                _, length, _ = self._winch_geometry([st])
                ap.preload_winch_hold(ws.force_N, ws.torque_Nm, ws.tension_N, st, length)
                self.autopilots.append(ap)
                continue
            ap = EmbeddedAutopilot(
                i, mass_kg=sc.vehicles.mass_kg, max_thrust_N=sc.vehicles.max_thrust_N,
                max_tilt_rad=math.radians(sc.vehicles.max_tilt_deg), offboard_rates_hz=AGENT_LINK_RATES_HZ,
                params=embedded_autopilot_params(sc), **common,
            )  # fmt: skip
            if airborne:
                ap.preload_hover(self.hover_force[i])
            self.autopilots.append(ap)
        # an airborne start's vehicles hover from the first step: each autopilot's first command now, not idle until
        # its first staggered tick (up to 1 / autopilot_rate_hz) and the pipeline's delay after it (the winch leader's
        # autopilot needs its winch state first: it runs on every step from the first)
        self.commands: list[VehicleCommand] = [
            ap.update(0.0, veh.state()) if airborne and not (self.winch and i == 0) else IDLE
            for i, (ap, veh) in enumerate(zip(self.autopilots, self.vehicles, strict=True))
        ]
        # what reaches the motors: PX4's staged controllers' delay (sim_bridge.command_pipeline); the winch leader is
        # no PX4 vehicle (its body carries winches PX4 cannot drive): its commands apply at once
        self.pipelines = [CommandPipeline(c, 0.0 if self.winch and i == 0 else o.command_delay_s)
                          for i, c in enumerate(self.commands)]  # fmt: skip

    # --- PX4 mode (issue 6): the server as PX4's simulator; sim_bridge.px4_hil has the protocol ------------

    def _check_px4_mode(self) -> None:
        sc, o = self.sc, self.opts
        if o.vehicle != "jsbsim":
            raise ScenarioError(sc.source, "vehicles.model", "PX4 flies rotors: 'jsbsim' (--vehicle jsbsim)")
        if sc.scenario.start != "ground":
            raise ScenarioError(sc.source, "scenario.start", "PX4 boots disarmed on the ground: 'ground'")
        steps = 1.0 / (o.hil_sensor_rate_hz * self.dt)
        if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:
            raise ScenarioError(
                sc.source, "rates.physics_dt_s",
                f"the HIL sensor period 1/{o.hil_sensor_rate_hz:g} s must be a multiple of the step {self.dt:g} s",
            )  # fmt: skip
        self._hil_every = int(round(steps))

    def _px4_airframe(self) -> dict:
        """PX4 mode: the vehicle carries PX4's none_iris rotor geometry and moment ratio (PX4 mixes with them)."""
        if not self.px4:
            return {}
        from sim_bridge.px4_hil import PX4_IRIS_ROTOR_KM_M, PX4_IRIS_ROTOR_XY_M

        return {"rotor_positions_m": PX4_IRIS_ROTOR_XY_M, "rotor_km_m": PX4_IRIS_ROTOR_KM_M}

    def _build_hil_links(self, tap) -> None:
        from sim_bridge.px4_hil import Px4HilLink
        from towline.geo import geodetic_from_ned
        from towline.geomagnetic import earth_field_ned_gauss

        o, s = self.opts, self.sc.scenario
        origin = (s.origin_lat_deg, s.origin_lon_deg, s.origin_alt_m)
        self.autopilots = []
        self.hil_links = []
        try:
            for i, veh in enumerate(self.vehicles):
                lat, lon, alt = geodetic_from_ned(veh.state().position_m, origin)
                field_ned = earth_field_ned_gauss(lat, lon, alt, o.mag_year)
                self.hil_links.append(Px4HilLink(
                    i, o.hil_port_base + i, origin, field_ned, noise=o.hil_noise, seed=s.seed,
                    gravity_m_s2=self.sc.payload.gravity_m_s2, tap=tap,
                ))  # fmt: skip
        except OSError:
            for lk in self.hil_links:
                lk.close()
            raise
        self.commands = [IDLE] * len(self.vehicles)
        last = o.hil_port_base + len(self.vehicles) - 1
        log.info("PX4 HIL: listening on TCP 127.0.0.1:%d..%d", o.hil_port_base, last)

    def _step_px4(self, k: int) -> None:
        """Lockstep: HIL_SENSOR at t, wait for every PX4's HIL_ACTUATOR_CONTROLS, then step t -> t + dt."""
        from sim_bridge.px4_hil import wait_for_actuators

        t = k * self.dt
        states = [v.state() for v in self.vehicles]
        links = self.hil_links
        for lk in links:
            lk.poll()
        if k > 0 and k % self._hil_every == 0:  # PX4's clock is the sensor time: > 0, strictly increasing
            for lk, st in zip(links, states, strict=True):
                lk.send_sensors(t, st)
            wait_for_actuators(links, self.opts.lockstep_timeout_s)
        f_uav, f_pay, tension = self._cable_forces(states)
        for i, v in enumerate(self.vehicles):
            v.step_rotors(self.dt, links[i].controls, f_uav[i])
        self._payload_and_imu(t, f_pay)
        self._log(k, t, states, tension)

    # --- stepping -----------------------------------------------------------------------

    def _payload_step(self, f_pay: Array) -> None:
        x = self.payload_x
        R_pts = self.contact_m
        A = self.model.attachment_m.T @ f_pay
        f = f_pay.sum(axis=0)
        tau = np.zeros(3)
        if self.leader is not None:  # the winch cables at their payload points, and the 6-13 external damping
            A = A + self.leader.attach_payload_m.T @ self._winch_force
            f = f + self._winch_force.sum(axis=0) - self._payload_damping * x[10:13]
            tau = -self._payload_damping * x[7:10]
        if x[6] > -self._contact_reach_m:  # near the ground: contact forces at the rim points and the CoG
            R = quat_to_dcm(x[:4])
            pw = R_pts @ R.T + x[4:7]
            vw = x[10:13] + np.cross(R @ x[7:10], R_pts @ R.T)
            pen = pw[:, 2]
            on = pen > 0.0
            if on.any():
                f_ground = np.zeros_like(pw)
                scale = self.model.mass_kg / GROUND_CONTACT_MASS_KG
                fn = scale * (GROUND_STIFFNESS_N_M * pen[on] + GROUND_DAMPING_N_S_M * vw[on, 2])
                f_ground[on, 2] = -np.maximum(fn, 0.0)
                f_ground[on, :2] = -scale * GROUND_DAMPING_N_S_M * vw[on, :2]
                A = A + R_pts.T @ f_ground
                f = f + f_ground.sum(axis=0)
        self._accel = np.zeros(6)
        self.payload_x = rigid_body.rk4_step(
            x, tau, f, A, self.model.inertia_kgm2, self._inertia_inv, self.model.mass_kg,
            self.model.gravity_m_s2, self.dt, 1, self._accel,
        )  # fmt: skip

    def _winch_geometry(self, states):
        """The winch leader's cables at the current payload and leader states: (unit directions rho_bar (3, 3)
        world, payload point -> leader point, i.e. the force per newton of tension on the payload; lengths (3,) m;
        their rates (3,) m/s)."""
        x, sl = self.payload_x, states[0]
        return towing.winch_cables(
            self.leader, x[:4], x[4:7], x[7:10], x[10:13], sl.quat_wxyz, sl.position_m, sl.omega_rad_s,
            sl.velocity_m_s, np.ones(3),
        )  # fmt: skip

    def _cable_forces(self, states):
        """(forces on the UAVs (n, 3), on the payload's attachment points (n, 3) or None, tensions or None)."""
        if self.spec is None:
            return np.zeros((len(self.vehicles), 3)), None, None
        x = self.payload_x
        if self.leader is not None:  # the single-cable vehicles come after the leader body
            states = states[1:]
        pos = np.array([s.position_m for s in states]).reshape(-1, 3)
        vel = np.array([s.velocity_m_s for s in states]).reshape(-1, 3)
        return towing.cable_forces_elastic(self.spec, x[:4], x[4:7], x[7:10], x[10:13], pos, vel)

    def _payload_and_imu(self, t: float, f_pay) -> None:
        if self.spec is None:
            return
        self._payload_step(f_pay)
        x = self.payload_x
        if self._stream_out(t + self.dt):
            return
        self.imu.update(t + self.dt, x[:4], x[4:7], x[10:13], x[7:10], self._accel[3:])

    def _stream_out(self, t: float) -> bool:
        """Inside an injected payload-stream outage (``ServerOptions.stream_outages``, placed on the sim
        clock by ``_place_outages`` once the mission file is there)?"""
        if not self._outage_windows:
            return False
        out = any(a <= t < b for a, b in self._outage_windows)
        if out != self._in_outage:
            self._in_outage = out
            log.warning("payload stream %s at t = %.2f s (fault injection)", "stopped" if out else "resumed", t)
        return out

    def _mission_start(self) -> float | None:
        """The mission start (sim clock) from ``ServerOptions.mission_file``, None while it is not there."""
        try:
            w = read_mission_window(self.opts.mission_file)
        except ValueError:  # not ours to judge: the agents refuse it; the server keeps holding
            return None
        return None if w is None else w.mission_start_s

    def _place_outages(self) -> bool:
        """Read the mission start from ``ServerOptions.mission_file`` and put the outages on the sim clock;
        False while the file is not there yet.  Called from the run loop, outside the physics step."""
        o = self.opts
        start = self._mission_start()
        if start is None:
            return False
        self._outage_windows = [(start + a, start + a + d) for a, d in o.stream_outages]
        log.info("payload stream outages (sim clock): %s", self._outage_windows)
        return True

    def _step_pinned(self, k: int) -> None:
        """An airborne start waiting for its agents (issue 12 of 15): the system stays as it was set up -- the
        payload hanging still, the vehicles where they hover, the cables loaded -- while the clock, the
        autopilots' links and the payload stream go on (the stream reports the payload at rest).  No physics runs,
        so nothing sinks however long the agents take to connect; the autopilots run as usual on the held state (at
        their hover point with no motion: their integrators stay where the hover put them; their commands wait),
        so their controllers' clocks and inner loops carry on without a jump when the physics resumes."""
        t = k * self.dt
        n_ap = max(1, int(round(1.0 / (self.dt * self.opts.autopilot_rate_hz))))
        states = [v.state() for v in self.vehicles]
        if self.leader is not None:
            _, self._winch_length, rate = self._winch_geometry(states)
            self.autopilots[0].set_winch_state(self._winch_length, rate, self._winch_applied)
        _, _, tension = self._cable_forces(states)
        for i, ap in enumerate(self.autopilots):
            if (k + i) % n_ap == 0 or (i == 0 and self.leader is not None):
                ap.poll(t)
                self.commands[i] = ap.update(t, states[i])
                self.pipelines[i].push(t, self.commands[i])
        x = self.payload_x
        if not self._stream_out(t + self.dt):
            self.imu.update(t + self.dt, x[:4], x[4:7], x[10:13], x[7:10], np.zeros(3))
        for i, ap in enumerate(self.autopilots):
            if (k + i) % n_ap == 0 or (i == 0 and self.leader is not None):
                ap.send_telemetry(t, states[i])
        self._log(k, t, states, tension)

    def step(self, k: int) -> None:
        if self.px4:
            self._step_px4(k)
            return
        if self._pinned:
            self._step_pinned(k)
            return
        t = k * self.dt
        n_ap = max(1, int(round(1.0 / (self.dt * self.opts.autopilot_rate_hz))))
        states = [v.state() for v in self.vehicles]
        # the autopilots run at their own rate, staggered over the steps so no step carries all of them
        if self.leader is not None:  # the winch encoders: lengths and rates before the autopilot runs
            rho_bar, self._winch_length, rate = self._winch_geometry(states)
            self.autopilots[0].set_winch_state(self._winch_length, rate, self._winch_applied)
        for i, ap in enumerate(self.autopilots):
            if (k + i) % n_ap == 0 or (i == 0 and self.leader is not None):
                ap.poll(t)
                self.commands[i] = ap.update(t, states[i])
                self.pipelines[i].push(t, self.commands[i])
        f_uav, f_pay, tension = self._cable_forces(states)
        applied = [p.at(t) for p in self.pipelines]
        if self.leader is not None:
            c = applied[0]
            lam = c.winch_tension_N if c.motors_on and c.winch_tension_N is not None else np.zeros(3)
            self._winch_applied = np.maximum(lam, 0.0)  # a winch pulls only (as towing.step clips)
            self._winch_force = rho_bar * self._winch_applied[:, None]
            fw = -self._winch_force  # on the leader at its cable points
            self.vehicles[0].step(self.dt, c, fw.sum(axis=0), self.leader.attach_leader_m.T @ fw)
            f_uav = np.vstack([np.zeros((1, 3)), f_uav])
        for i, v in enumerate(self.vehicles):
            if i or self.leader is None:
                v.step(self.dt, applied[i], f_uav[i])
        self._payload_and_imu(t, f_pay)
        for i, ap in enumerate(self.autopilots):
            if (k + i) % n_ap == 0 or (i == 0 and self.leader is not None):
                ap.send_telemetry(t, states[i])
        self._log(k, t, states, tension)

    def _log(self, k: int, t: float, states, tension) -> None:
        every = max(1, int(round(1.0 / (self.dt * self.opts.truth_rate_hz))))
        if k % every:
            return
        self.truth.append(
            t_s=t,
            payload=self.payload_x.copy() if self.payload_x is not None else np.zeros(13),
            vehicle_pos=np.array([s.position_m for s in states]),
            vehicle_quat=np.array([s.quat_wxyz for s in states]),
            tension=np.zeros(len(states)) if tension is None else tension.copy(),
            force=np.array([c.force_N if c.motors_on else np.zeros(3) for c in self.commands]),
        )
        if self.leader is not None:
            self.truth.append(leader_body=self.vehicles[0].x.copy(), winch_tension=self._winch_applied.copy(),
                              winch_length=self._winch_length.copy())  # fmt: skip
        payload = None
        if self.payload_x is not None:
            x = self.payload_x
            payload = {"pl_pos": x[4:7], "pl_mrp": quat_to_mrp(x[:4] if x[0] >= 0 else -x[:4])}
        self.monitor.publish(t, payload, [s.position_m for s in states], self._health)

    # --- the loop -----------------------------------------------------------------------

    def stop(self) -> None:
        self._stop.set()

    def install_signal_handlers(self) -> None:
        def handler(signum, _frame):
            log.info("signal %d: stopping", signum)
            self.stop()

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    def prepare(self) -> None:
        """What :meth:`run` does before its first step (for callers that step the server themselves)."""
        self._inertia_inv = np.linalg.inv(self.model.inertia_kgm2) if self.spec is not None else None
        self._winch_force = np.zeros((3, 3))
        self._winch_applied = np.zeros(3)
        self._winch_length = np.zeros(3)
        self._accel = np.zeros(6)
        self._health = {"rtf": 1.0, "lag_ms": 0.0}
        rigid_body.warm_up()
        towing.warm_up()

    def run(self) -> dict:
        self.prepare()
        end = self.opts.duration_s
        dt = self.dt
        chunk: list[float] = []
        self.step(0)  # compiles every kernel on the path before the clock starts
        k = 1
        # towline run's airborne start: held as set up until the mission starts (its file says when)
        self._pinned = self._pin_start
        next_pin_check = 0.0 if self._pinned else None
        if self._pinned:
            log.info("airborne start: the payload and the vehicles are held as set up until the mission starts")
        if self.px4:  # the clock holds at 0 until every PX4 is connected (they all start from the same time)
            from sim_bridge.px4_hil import wait_for_connections

            if not wait_for_connections(self.hil_links, self._stop.is_set):
                self.close()
                return self.stats.summary()
        # real-time loop: no automatic cyclic-GC pauses (the step allocates no reference cycles);
        # a young-generation collection runs at each statistics interval instead
        gc.freeze()
        gc_was_enabled = gc.isenabled()
        gc.disable()
        wall0 = time.perf_counter() - dt  # the schedule: step k is due at wall0 + k dt (moved on by a slip)
        wall_start = wall0
        next_stats = self.opts.stats_interval_s
        # injected stream outages wait for the mission file (towline run writes it): looked for twice a second
        next_outage_check = 0.0 if self.opts.stream_outages and self.opts.mission_file is not None else None
        behind_logged = False
        stall_logged_at, stalls_logged, worst_unlogged = -math.inf, 0, 0.0
        if self.opts.ready_file is not None:
            write_json_atomic(self.opts.ready_file, self.ready_info())  # towline run reads it once it exists
        try:
            while not self._stop.is_set() and (end is None or k * dt < end - 1e-12):
                self.step(k)
                k += 1
                due = wall0 + k * dt
                now = time.perf_counter()
                lag = now - due
                chunk.append(max(lag, 0.0) * 1e3)
                if self.opts.realtime and lag < -2e-4:
                    time.sleep(-lag)
                elif self.opts.realtime and lag > MAX_CATCH_UP_S:
                    wall0 += lag - MAX_CATCH_UP_S  # slower than real time from here, not a burst of steps
                    self.stats.slips += 1
                    self.stats.slipped_s += lag - MAX_CATCH_UP_S
                    if lag > STALL_S:
                        st = self.stats
                        st.stall_count += 1
                        if len(st.stalls) < MAX_STALLS_LISTED:
                            st.stalls.append((k * dt, lag * 1e3))
                        worst_unlogged = max(worst_unlogged, lag)
                        if now - stall_logged_at >= STALL_LOG_S:
                            log.warning(
                                "STALL: step at t = %.2f s ran %.0f ms late (%d stall(s) since the last report, the "
                                "worst %.0f ms; %d in all): the physics stood still meanwhile",
                                k * dt, lag * 1e3, st.stall_count - stalls_logged, worst_unlogged * 1e3,
                                st.stall_count,
                            )  # fmt: skip
                            stall_logged_at, stalls_logged, worst_unlogged = now, st.stall_count, 0.0
                    elif not behind_logged:
                        log.warning(
                            "fell behind real time by %.0f ms: running slower rather than catching up in a burst "
                            "(slips and slipped_s in the statistics)", lag * 1e3,
                        )  # fmt: skip
                        behind_logged = True
                if next_pin_check is not None and k * dt >= next_pin_check:
                    start = self._mission_start()
                    if start is not None and k * dt >= start - 1e-9:
                        self._pinned, next_pin_check = False, None
                        self.stats.pinned_until_s = k * dt
                        log.info("mission start at t = %.2f s: the physics runs", k * dt)
                    else:  # to the step once the start is known, else ten times a second
                        next_pin_check = start if start is not None and start - k * dt < 0.1 else k * dt + 0.1
                if next_outage_check is not None and k * dt >= next_outage_check:
                    next_outage_check = None if self._place_outages() else next_outage_check + 0.5
                if k * dt >= next_stats:
                    self.stats.lags_ms.append(np.array(chunk))
                    chunk = []
                    wall = time.perf_counter() - wall_start
                    self._health = {"rtf": k * dt / wall, "lag_ms": float(np.percentile(self.stats.lags_ms[-1], 99))}
                    log.info(
                        "sim t=%.1f s, real-time factor %.3f, step lag p99 %.2f ms",
                        k * dt, self._health["rtf"], self._health["lag_ms"],
                    )  # fmt: skip
                    next_stats += self.opts.stats_interval_s
                    if self.stats.stall_count > stalls_logged:  # stalls the rate limit kept out of the log
                        log.warning(
                            "STALL: %d more step(s) late by > %.0f ms since the last report, the worst %.0f ms",
                            self.stats.stall_count - stalls_logged,
                            STALL_S * 1e3,
                            worst_unlogged * 1e3,
                        )
                        stall_logged_at, stalls_logged, worst_unlogged = (
                            time.perf_counter(),
                            self.stats.stall_count,
                            0.0,
                        )
                    self._report_refusals()
                    self.truth.flush_chunk()
                    gc.collect(0)
        finally:
            if gc_was_enabled:
                gc.enable()
            if chunk:
                self.stats.lags_ms.append(np.array(chunk))
            self.stats.steps = k
            self.stats.sim_time_s = k * dt
            self.stats.wall_s = time.perf_counter() - wall_start
            self.close()
        return self.stats.summary()

    def _report_refusals(self) -> None:
        """One warning per statistics interval in which the autopilots refused hostile or absurd traffic (what
        and how much), so a run under attack says so while it goes on, not only in sim_stats.json."""
        now: dict[str, int] = {}
        for ap in getattr(self, "autopilots", []):
            for key in ("out_of_range", "oversized", "rate_limited", "malformed", "nonfinite"):
                now[key] = now.get(key, 0) + ap.rejected.get(key, 0)
            for lk in ap.links:
                now["receive_budget_hits"] = now.get("receive_budget_hits", 0) + lk.budget_hits
                now["peers_refused"] = now.get("peers_refused", 0) + lk.peers_refused
        last = getattr(self, "_refusals_reported", {})
        grew = {k: v - last.get(k, 0) for k, v in now.items() if v > last.get(k, 0)}
        self._refusals_reported = now
        if grew:
            log.warning("autopilots refused in the last %.0f s: %s", self.opts.stats_interval_s,
                        ", ".join(f"{k} {v}" for k, v in sorted(grew.items())))  # fmt: skip

    def close(self) -> None:
        for ap in getattr(self, "autopilots", []):
            ap.close()
        for lk in getattr(self, "hil_links", []):
            lk.close()
        self.monitor.close()
        if self.imu is not None:
            self.imu.close()
        if self.tlog is not None:  # first, so that its fate is in the statistics
            self.tlog.close()
            if self.tlog.error is not None:
                self._incomplete["telemetry.tlog"] = self.tlog.error
        self.truth.close()
        self._incomplete.update(self.truth.incomplete)
        out = self.opts.out_dir
        if out is not None:
            summary = self.stats.summary()
            summary["imu_sent"] = dict(self.imu.counters) if self.imu is not None else {}
            summary["autopilots"] = [
                {"rejected": dict(ap.rejected), "handler_errors": ap.handler_errors,
                 **{f"offboard_{name}": dict(f.counters) for name, f in (("fault", ap.offboard_link.fault),
                                                                         ("fault_out", ap.offboard_link.fault_out))
                    if f is not None}}
                for ap in getattr(self, "autopilots", [])
            ]  # fmt: skip
            if self.px4:
                summary["px4_hil"] = [dict(lk.counters) for lk in self.hil_links]
            else:  # each vehicle's autopilot: modes flown, failsafes, what it rejected
                summary["autopilots"] = [ap.stats() for ap in self.autopilots]
            # what the output device refused (issue 15, class 9): the launcher fails the run on it
            summary["incomplete"] = dict(self._incomplete)
            try:
                write_json_atomic(out / "sim_stats.json", summary, indent=2)
            except OutputWriteError as e:
                log.error("%s", e)
