"""The agent process: what runs aboard each UAV (``towline agent``).

One process per UAV.  It talks to its own vehicle only (MAVSDK 4, asyncio, offboard
acceleration setpoints), receives the signed payload-IMU broadcast, estimates the
payload state, and every control period calls the same law functions as the study:
its wrench share (2-3 leader / 4-1 follower), the follower observer (Prop 4-2.1 or
2-3.1, its own discrete integrator), the cable law (Prop 5-2.1) and sends
``a = F / m + g e3`` (DESIGN.md); the chapter 6 winch leader (``WinchAgentLaw``) also sends its
torque and winch tensions (``towline.winch_link``).  A follower receives its vehicle link and the payload
stream, nothing else; no agent reads another's estimate.  It publishes its own
estimate on the monitoring bus.

Clock: the payload stream's ``time_usec`` is the simulation (or field) clock every
agent shares; the mission starts at ``mission_start_s`` on it (observers start there,
the leaders' reference step is ``reference.step_time_s`` after it).

Phases: connect -> airborne start: offboard (setpoints streamed first, then switched) ->
mission -> hold at the end; ground start (``agents.ground``): preflight (vehicle link and
local position, landed and disarmed; payload stream present and correctly signed; payload
at rest on the ground; this vehicle within reach of its cable) -> setpoints, offboard, arm
-> the lift of ``agents.liftoff`` (take off, tension, climb to the hover formation) ->
mission (observers start: all airborne, cables taut) -> hold, or (``scenario.finish = "land"``,
``agents.landing``) the landing: level, descend together until the payload rests on the ground, release the
tension, slack the cable, move out beside the payload, land and disarm (``exit_reason`` 'landed').  A failed
check exits cleanly with ``exit_reason`` saying which.  Failsafes: payload stream older than
``stream_timeout_s`` -> hold where it is, in offboard, still carrying its cable's share at the last attitude seen
(``_loaded_hold``; the winch leader, or a UAV agent that never saw the payload, hands over to the autopilot's
hold), back to the mission once the stream is healthy for ``stream_resume_s``; vehicle link lost -> clean exit.
Safety: the commanded acceleration is limited in magnitude and tilt, and a geofence around the start holds.
"""

from __future__ import annotations

import asyncio
import gc
import json
import logging
import math
import signal
import socket
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from agents.estimation import PayloadEstimator
from agents.laws.setup import agent_layout, believed, build_laws, cable_agents, initial_guesses, reference_at
from agents.laws.towing import cable_commands
from agents.liveness import LivenessDetector, leader_tone, liveness_plan
from agents.payload_stream import PayloadStreamReceiver
from towline.faults import FaultInjector, FaultSpec, stream_seed
from towline.geo import ned_from_geodetic
from towline.payload import E3
from towline.scenario import Scenario

log = logging.getLogger(__name__)

ONBOARD_COMPID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
OFFBOARD_AFTER_SETPOINTS = 5  # streamed before switching to offboard (>= 2 Hz for PX4 by then)
MAX_OBSERVER_STEP_S = 0.05  # longer gaps (a stalled agent) are capped; the stream-loss failsafe covers real stalls
CPU_PARTS = ("receive", "estimate", "laws", "setpoint", "monitor")  # the control loop's parts (AgentStats.cpu_s)
# the parts are timed on every CPU_SAMPLE_EVERY-th tick and weighted by it: a thread CPU clock read is a system
# call, and six a tick were ~5 % of the loop's own CPU (py-spy, holding the GIL)
CPU_SAMPLE_EVERY = 10
# The vehicle's streams on this link that the agent does not read, or reads rarely, turned off or down once
# connected (MAVSDK's set_rate_*: MAV_CMD_SET_MESSAGE_INTERVAL on this link only; a negative rate stops a stream),
# as a companion computer does: PX4's "onboard" profile sends ATTITUDE at 100 Hz (the embedded autopilot 50) and
# ATTITUDE_QUATERNION and GLOBAL_POSITION_INT at 50 Hz, ~210 messages a second in all, which the autopilot packs
# and this process's MAVSDK parses for nothing (towline run's embedded autopilots start the agents' links trimmed
# already, sim_bridge.server.AGENT_LINK_RATES_HZ). Every message costs the agent a wake-up of MAVSDK's threads
# (measured with perf, 13 agents on two cores: a fifth of an agent's CPU is MAVSDK's receive and callback
# threads). Kept: LOCAL_POSITION_NED (the loop's own position, 50 Hz), HEARTBEAT, SYS_STATUS, HOME_POSITION;
# GLOBAL_POSITION_INT at 1 Hz for the heading (read once, by the ground start), GPS_RAW_INT at 1 Hz,
# EXTENDED_SYS_STATE at 2 Hz (in_air: the landing's touchdown); the winch leader keeps ATTITUDE_QUATERNION.
TRIMMED_STREAMS_HZ = {"set_rate_attitude_euler": -1.0, "set_rate_fixedwing_metrics": -1.0, "set_rate_position": 1.0,
                      "set_rate_gps_info": 1.0, "set_rate_in_air": 2.0,
                      "set_rate_attitude_quaternion": -1.0}  # fmt: skip


def vehicle_port(index: int, low_base: int = 14540, high_base: int = 14700) -> int:
    """The API port of vehicle ``index`` (DESIGN.md): 14540+i up to i = 9, 14700+i after."""
    return low_base + index if index <= 9 else high_base + index


@dataclass
class AgentOptions:
    uav: int
    vehicle_url: str | None = None  # default udpin://0.0.0.0:<vehicle_port(uav)>
    stream_port: int = 14650
    key: bytes | None = None
    mission_start_s: float = 3.0
    mission_end_s: float | None = None
    stream_timeout_s: float = 0.5
    stream_resume_s: float = 0.3  # after a stream loss: healthy this long before leaving hold
    max_thrust_N: float | None = None  # default: the scenario's vehicles.max_thrust_N
    max_tilt_deg: float | None = None  # default: the scenario's vehicles.max_tilt_deg
    geofence_m: float = 30.0
    monitor_dest: tuple[str, int] = ("127.255.255.255", 14651)
    stats_path: Path | None = None
    connect_timeout_s: float = 60.0
    mission_file: Path | None = None  # by towline run: {"mission_start_s", "mission_end_s"[, "lift_start_s"]}
    lift_start_s: float | None = None  # ground start: the lift schedule's start on the stream clock
    command_key: bytes | None = None  # leaders: the GCS command link's key (towline.commands); None: no link
    command_port: int = 14652
    ready_file: Path | None = None  # touched once connected with a valid stream (ground: preflight passed)
    preflight_timeout_s: float = 20.0  # ground start: wall seconds for the vehicle and the payload stream
    payload_fault: FaultSpec | None = None  # issue 7: --fault, network faults on the received payload stream
    # the shared-frame NED of the vehicle's LOCAL_NED origin (towline run: the server's spawn point, exact); None:
    # from GPS_GLOBAL_ORIGIN, whose degE7 latitude/longitude are ~1.1 cm / ~0.7 cm steps (see local_origin)
    local_origin_m: tuple[float, float, float] | None = None


@dataclass
class AgentStats:
    setpoints: int = 0
    setpoint_times: list = field(default_factory=list)
    latencies_ms: list = field(default_factory=list)
    holds: list = field(default_factory=list)
    stream_rates_hz: list = field(default_factory=list)  # HIGHRES_IMU arrival rate, sampled once a second
    exit_reason: str = ""
    reference_changes: list = field(default_factory=list)  # accepted live changes (stream clock)
    command_link: dict | None = None  # the command receiver's counters (leaders with a link)
    # CPU seconds of the control loop's parts (thread CPU time) and of the whole process, over the mission
    cpu_s: dict = field(default_factory=lambda: dict.fromkeys(CPU_PARTS, 0.0))
    mission_cpu0: tuple | None = None  # (wall, process CPU) at the mission start
    mission_cpu1: tuple | None = None  # ... at the last timed tick (CPU_SAMPLE_EVERY)
    ground: dict | None = None  # ground start: preflight, arming and the lift (agents.ground)
    origin: dict | None = None  # where the vehicle's local frame sits in the shared one, and how it was found
    liveness: dict | None = None  # leaders: the tone they send (agents.liveness)
    watch: object | None = None  # followers: their LivenessDetector (its statistics: what they heard)
    landing: dict | None = None  # scenario.finish = "land": the plan and the touchdown (agents.landing)

    def charge(self, part: str, t0: float | None) -> float | None:
        """Add the thread CPU time since ``t0`` to ``part``, weighted by ``CPU_SAMPLE_EVERY`` (a tick that is
        not timed passes None: nothing is read); returns the new mark."""
        if t0 is None:
            return None
        t = time.thread_time()
        self.cpu_s[part] += (t - t0) * CPU_SAMPLE_EVERY
        return t

    def cpu_summary(self) -> dict | None:
        if self.mission_cpu0 is None or self.mission_cpu1 is None or self.mission_cpu1[0] <= self.mission_cpu0[0]:
            return None
        wall = self.mission_cpu1[0] - self.mission_cpu0[0]
        return {
            "process_percent": 100.0 * (self.mission_cpu1[1] - self.mission_cpu0[1]) / wall,
            "loop_percent": {k: 100.0 * v / wall for k, v in self.cpu_s.items()},
            # the cyclic collector's runs per generation over the process's life (a full one walks every object:
            # ~85 ms with MAVSDK, numpy and numba loaded)
            "gc_collections": [d["collections"] for d in gc.get_stats()],
        }

    def summary(self, rx_counters: dict) -> dict:
        t = np.array(self.setpoint_times)
        rates = 1.0 / np.diff(t) if t.size > 2 else np.array([0.0])
        # the rate over 1 s windows: robust to a single late tick
        windows = []
        if t.size > 2:
            for start in np.arange(t[0], t[-1] - 1.0, 1.0):
                windows.append(np.sum((t >= start) & (t < start + 1.0)))
        lat = np.array(self.latencies_ms) if self.latencies_ms else np.zeros(1)
        return {
            "setpoints": self.setpoints,
            "setpoint_rate_hz_p50": float(np.median(windows)) if windows else float(np.median(rates)),
            "setpoint_rate_hz_min": float(np.min(windows)) if windows else 0.0,
            "loop_latency_ms_p50": float(np.percentile(lat, 50)),
            "loop_latency_ms_p99": float(np.percentile(lat, 99)),
            "payload_stream": rx_counters,
            "holds": self.holds,
            "payload_stream_rate_hz": float(np.median(self.stream_rates_hz)) if self.stream_rates_hz else None,
            "exit_reason": self.exit_reason,
            "reference_changes": self.reference_changes,
            "command_link": self.command_link,
            "cpu": self.cpu_summary(),
            "ground": self.ground,
            "origin": self.origin,
            "liveness": self.watch.stats() if self.watch is not None else self.liveness,
            "landing": self.landing,
        }


# A given local origin (--local-origin) against the vehicle's reported one: the degE7 steps (here at most
# ~7 mm) and, on a ground start, the few millimetres between the spawn and where the vehicle armed
LOCAL_ORIGIN_TOLERANCE_M = 0.05


def local_origin(
    reported_ned_m: np.ndarray, given_m, source: str = "GPS_GLOBAL_ORIGIN"
) -> tuple[np.ndarray | None, dict]:
    """Where the vehicle's LOCAL_NED origin is in the shared frame, from the origin the vehicle reports
    (``reported_ned_m``: the shared-frame NED of its estimator's origin, GPS_GLOBAL_ORIGIN, named by ``source``)
    and the origin ``given_m`` (or None).

    LOCAL_POSITION_NED is relative to the estimator's origin, not to the home: PX4 sets its home from its
    global position estimate when that first becomes valid, a few centimetres (the estimate's error then)
    from its EKF origin, and moves it on arming (measured on PX4 v1.16 SITL: a home 2-3 cm off the EKF origin).
    GPS_GLOBAL_ORIGIN carries latitude and longitude in 1e-7 deg: 1.1 cm north, 0.7 cm east at 52 deg.  A UAV's
    world position is that origin plus its local position, and the cable direction (5-8) comes from it and
    the payload's pose: a 3 mm error is 0.17 deg on a 1 m cable, a static force error of 0.04 N on a 13 N
    cable.  With one leader of eleven (ch6_single_leader_ten_followers) only the leader's 1/11 of the gain
    answers a static error (the followers see no motion, their estimates stay at zero): measured, a 3.2 deg /
    5 cm offset with exact sensors.  So towline run passes the spawn point where it knows the vehicle's origin
    (the embedded autopilot); a deployment passes a surveyed origin or accepts the steps.  Returns the origin
    to use (None: the given one disagrees with the reported one by more than LOCAL_ORIGIN_TOLERANCE_M -- a
    wrong origin or a wrong vehicle) and what to report."""
    reported = np.asarray(reported_ned_m, dtype=float)
    if given_m is None:
        return reported.copy(), {"source": source, "reported_gap_m": 0.0, "origin_m": reported.tolist()}
    given = np.asarray(given_m, dtype=float)
    gap = float(np.linalg.norm(reported - given))
    info = {"source": "--local-origin", "checked_against": source, "reported_gap_m": gap, "origin_m": given.tolist()}
    return (given.copy() if gap <= LOCAL_ORIGIN_TOLERANCE_M else None), info


def origin_failure(info: dict) -> str:
    """The exit reason of a rejected --local-origin (``local_origin``'s report)."""
    return (f"vehicle link: --local-origin is {info['reported_gap_m']:.3f} m from the vehicle's "
            f"{info['checked_against']} "
            f"(allowed {LOCAL_ORIGIN_TOLERANCE_M} m): a wrong origin or a wrong vehicle")  # fmt: skip


def _leader_error(sc: Scenario, t_mission_s: float, changes, ref_origin_m, meas):
    """A leader's reference at ``t_mission_s`` (``reference_at`` with the live ``changes``), moved from the start
    pose to the shared frame by ``ref_origin_m``, and its true error e (6,) = [sigma - sigma_des; r - r_des]."""
    from agents.laws.consensus import Reference

    ref = reference_at(sc, t_mission_s, changes)
    ref = Reference(ref.sigma, ref.R, ref.r + ref_origin_m)
    return ref, np.concatenate([meas.sigma - ref.sigma, meas.position_m - ref.r])


class AgentLaw:
    """The laws of one UAV row: a leader (its true error from the reference) or a
    follower (its own observer), then the cable law. Pure apart from its own state."""

    actuators = None  # no actuator stream besides the acceleration setpoints (``WinchAgentLaw`` has one)

    def __init__(self, sc: Scenario, uav: int):
        sc = believed(sc)  # the payload as this agent's model has it (scenario model_error; the truth otherwise)
        self.sc = sc
        self.mass_kg = sc.vehicles.mass_kg
        lay = agent_layout(sc)
        self.row = uav
        self.is_leader = uav in set(lay.leader_rows.tolist())
        laws = build_laws(sc)
        self.laws = laws
        self.ca = cable_agents(sc, rows=[uav])
        self.observer = None
        self.state = None
        self._t_last = None
        self.reference_changes: list = []  # leaders: live changes from the GCS, on the mission clock
        # references are relative to the start pose (DESIGN.md): airborne, the payload starts
        # hanging at start_altitude_m above the shared origin; a ground start's lift-off hover pose is
        # start_altitude_m above where the payload lay (set by the ground start from the payload stream)
        self.ref_origin_m = np.array([0.0, 0.0, -sc.scenario.start_altitude_m])
        if not self.is_leader:
            j = int(np.flatnonzero(lay.follower_rows == uav)[0])
            self.follower_index = j
            self.observer = _observer_row(laws.observer, j)

    def warm_up(self) -> None:
        """Run the laws once on a level payload at rest so every compiled kernel is built (or
        loaded from numba's cache) before the vehicle is flown: a first compile takes seconds
        and must not stall the control loop."""
        from towline.measurement import PayloadMeasurement

        z = np.zeros(3)
        meas = PayloadMeasurement(0.0, z, np.eye(3), z, z, z, z, z)
        start = self.ca.model.attachment_m[self.row] + np.array([0.0, 0.0, -1.0])
        saved = (self.state, self._t_last)
        self.start(meas)
        self.force(0.0, meas, 0.01, start, z)
        self.state, self._t_last = saved

    def start(self, meas) -> None:
        """Observers start with the mission, initialised as the scenario says (C-1)."""
        self._t_last = meas.t_s
        if self.observer is not None:
            guess = initial_guesses(self.sc, meas.position_m, meas.nu)
            j = self.follower_index
            g = type(guess)(*(a[j : j + 1] for a in guess))
            self.state = self.observer.init_state(meas, g)

    def force(self, t_mission_s: float, meas, dt: float, uav_pos, uav_vel) -> tuple[np.ndarray, np.ndarray]:
        """F (3,) world on the UAV body and the 6-vector estimate e (for the monitor).

        The observer advances by the stream-clock time since its last step (not the nominal
        period): a late or skipped tick must not make the estimate lose time."""
        if self.observer is not None:
            elapsed = dt if self._t_last is None else meas.t_s - self._t_last
            self._t_last = meas.t_s
            if elapsed > 0.0:
                self.state = self.observer.step(self.state, meas, min(elapsed, MAX_OBSERVER_STEP_S))
            e = self.observer.estimate6(self.state)
            rate = self.observer.control_inputs(self.state, meas).rate6
            rate = rate.reshape(1, 6)
        else:
            e = _leader_error(self.sc, t_mission_s, self.reference_changes, self.ref_origin_m, meas)[1][None]
            rate = meas.nu[None]
        cc = cable_commands(
            self.ca, meas.R, meas.sigma, meas.nu, meas.position_m, e, rate, uav_pos[None], uav_vel[None]
        )
        return cc.force_N[0], e[0]


class WinchAgentLaw:
    """The chapter 6 winch leader (vehicle 0, issue 5): Prop 6-3.1 (``agents.laws.winch``) from the payload
    measurement and its own body state, as ``AgentLaw`` offers it to the mission loop.  ``force`` returns the
    body force ``F_l`` (6-15, world, gravity excluded: the loop sends ``a = F_l / m_l + g e3``) and keeps the
    torque (6-16) and the winch tensions (6-14) in ``actuators`` for the loop's SET_ACTUATOR_CONTROL_TARGET
    (``towline.winch_link``).  Its attitude and body rates come from ``own["att"]`` (q (4,) FRD -> NED,
    Omega (3,) rad/s body), which ``run_agent`` fills from the vehicle's ATTITUDE_QUATERNION."""

    is_leader = True

    def __init__(self, sc: Scenario):
        from agents.laws.winch import build_winch_leader

        self.sc = believed(sc)
        self.law = build_winch_leader(self.sc)
        self.mass_kg = self.sc.winch_leader.mass_kg
        self.reference_changes: list = []
        self.ref_origin_m = np.array([0.0, 0.0, -sc.scenario.start_altitude_m])
        self.own: dict = {"att": None}
        self.actuators: tuple[np.ndarray, np.ndarray] | None = None  # (torque N m body, tensions N)

    def warm_up(self) -> None:
        """The IKP of the references (the start and the step) solved before flying: each takes ~0.1 s."""
        from agents.laws.winch import hover_command

        hover_command(self.law)
        self.law.ikp(reference_at(self.sc, self.sc.reference.step_time_s).R)

    def start(self, meas) -> None:
        pass  # no observer

    def force(self, t_mission_s: float, meas, dt: float, pos, vel) -> tuple[np.ndarray | None, np.ndarray]:
        from agents.laws.winch import LeaderBodyState

        att = self.own["att"]
        ref, e = _leader_error(self.sc, t_mission_s, self.reference_changes, self.ref_origin_m, meas)
        if att is None:  # no attitude yet: nothing to send (the vehicle holds)
            self.actuators = None
            return None, e
        cmd = self.law.command(LeaderBodyState(att[0], pos, att[1], vel), meas, ref)
        self.actuators = (cmd.torque_Nm, cmd.tension_N)
        return cmd.force_N, e


def _observer_row(obs, j: int):
    """The observer of follower j alone (its gains' row): what its own process runs."""
    kw = {}
    for name, val in vars(obs).items():
        if isinstance(val, np.ndarray) and val.ndim == 2:
            kw[name] = val[j : j + 1]
    return replace(obs, **kw)


def limit_accel(a: np.ndarray, g: float, max_thrust_accel: float, max_tilt_deg: float) -> np.ndarray:
    """Safety limits on the acceleration setpoint ``a`` (= F/m + g e3): the thrust part
    ``a - g e3`` points within ``max_tilt_deg`` of straight up, has at least 10 % of g
    upward, and at most ``max_thrust_accel`` (= max thrust / mass) in magnitude."""
    thrust = a - g * E3
    up = -thrust[2]
    if up < 0.1 * g:
        thrust = np.array([thrust[0], thrust[1], -0.1 * g])
        up = 0.1 * g
    h = math.hypot(thrust[0], thrust[1])
    hmax = up * math.tan(math.radians(max_tilt_deg))
    if h > hmax:
        thrust[:2] *= hmax / h
    n = math.sqrt(thrust[0] * thrust[0] + thrust[1] * thrust[1] + thrust[2] * thrust[2])
    if n > max_thrust_accel:
        thrust *= max_thrust_accel / n
    return thrust + g * E3


def track_accel(accel_ff, pos_sp, vel_sp, pos, vel, kp, kd) -> np.ndarray:
    """An acceleration setpoint (= F/m + g e3, shared NED) that flies ``pos_sp`` / ``vel_sp``: the feed-forward
    plus a PD on the offsets, ``kp`` (1/s^2) and ``kd`` (1/s) scalars or per axis. What an agent sends when it
    tracks a position itself through the acceleration setpoints it flies the mission with (the leader-loss hold,
    the landing): a position setpoint would engage the autopilot's velocity integrator, frozen since before the
    mission with a share of the cable load in it, on top of the feed-forward."""
    return accel_ff + kp * (np.asarray(pos_sp) - pos) + kd * (np.asarray(vel_sp) - vel)


class MonitorTx:
    """This agent's estimate on the monitoring bus (DEBUG_VECT ``est_mrp``, ``est_pos``)."""

    def __init__(self, sysid: int, dest):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        self.sock.setblocking(False)
        self.dest = dest
        outer = self

        class _W:
            def write(self, data):
                try:
                    outer.sock.sendto(data, outer.dest)
                except OSError:
                    pass

        self.mav = mavlink2.MAVLink(_W(), srcSystem=sysid, srcComponent=ONBOARD_COMPID)

    def send(self, t_s: float, e: np.ndarray) -> None:
        us = int(t_s * 1e6)
        self.mav.debug_vect_send(b"est_mrp", us, float(e[0]), float(e[1]), float(e[2]))
        self.mav.debug_vect_send(b"est_pos", us, float(e[3]), float(e[4]), float(e[5]))

    def close(self) -> None:
        self.sock.close()


async def run_agent(sc: Scenario, opts: AgentOptions) -> dict:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import AccelerationNed, OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    task = asyncio.current_task()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):  # stop the mission loop cleanly: hold, stats, exit
        loop.add_signal_handler(sig, task.cancel)
    winch = sc.agents.leader_kind == "winch" and opts.uav == 0
    if winch:  # a fully actuated body: its force is not tilted (limit only its norm), up to the body's limit
        from towline.winch_link import BODY_MAX_FORCE_N

        opts = replace(opts, max_thrust_N=opts.max_thrust_N or BODY_MAX_FORCE_N, max_tilt_deg=89.9)
    else:  # the limits the mission and the landing fly with: the options', else the scenario's vehicle
        v = sc.vehicles
        opts = replace(opts, max_thrust_N=v.max_thrust_N if opts.max_thrust_N is None else opts.max_thrust_N,
                       max_tilt_deg=v.max_tilt_deg if opts.max_tilt_deg is None else opts.max_tilt_deg)  # fmt: skip
    # with the winch leader as vehicle 0 the followers' cable rows start at 0 with vehicle 1
    row = opts.uav - 1 if sc.agents.leader_kind == "winch" else opts.uav
    law = WinchAgentLaw(sc) if winch else AgentLaw(sc, row)
    law.warm_up()
    g = sc.payload.gravity_m_s2
    m = law.mass_kg
    geo_origin = (sc.scenario.origin_lat_deg, sc.scenario.origin_lon_deg, sc.scenario.origin_alt_m)  # shared NED
    dt = 1.0 / sc.sitl.control_rate_hz
    stats = AgentStats()
    rx = PayloadStreamReceiver(opts.key, port=opts.stream_port, fault=_fault(opts, sc)) if opts.key else None
    if rx is None:
        raise ValueError("an agent needs the payload stream's key (--key)")
    est = PayloadEstimator(gravity_m_s2=g)
    est.warm_up()
    # what start-up loaded (numpy, MAVSDK, pymavlink, numba's kernels: ~130,000 objects) leaves the cyclic
    # collector's view: a full collection mid-mission would walk it all (~85 ms, eight ticks, measured here)
    gc.freeze()
    mon = MonitorTx(opts.uav + 1, opts.monitor_dest)
    cmd = None
    if law.is_leader and opts.command_key is not None:  # followers never bind the command port
        from agents.command_link import CommandReceiver

        cmd = CommandReceiver(opts.command_key, opts.uav + 1, opts.command_port, opts.geofence_m)
    url = opts.vehicle_url or f"udpin://0.0.0.0:{vehicle_port(opts.uav)}"
    own = {"pv": None, "origin": None, "armed": None, "in_air": None, "heading_deg": None, "flight_mode": None}
    config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
    try:
        async with Mavsdk(config) as mavsdk:
            await mavsdk.add_any_connection(url)
            system = await mavsdk.first_autopilot(timeout_s=opts.connect_timeout_s)
            tel = TelemetryAsync(system)
            off = OffboardAsync(system)

            # telemetry straight from MAVSDK's callback thread into ``own`` (plain assignments under the GIL):
            # the async subscriptions would wake the event loop for every sample, ~60 times a second
            def on_pv(pv, _ud=None):
                p, v = pv.position, pv.velocity
                # one assignment: the control loop never sees a position and a velocity of different samples
                own["pv"] = (np.array([p.north_m, p.east_m, p.down_m]), np.array([v.north_m_s, v.east_m_s, v.down_m_s]),
                             time.monotonic())  # fmt: skip

            def on_value(key, attr=None):
                def cb(value, _ud=None):
                    own[key] = getattr(value, attr) if attr else value

                return cb

            T = tel._plugin
            subs = [
                (T.subscribe_position_velocity_ned(on_pv), T.unsubscribe_position_velocity_ned),
                (T.subscribe_armed(on_value("armed")), T.unsubscribe_armed),
                (T.subscribe_in_air(on_value("in_air")), T.unsubscribe_in_air),
                (T.subscribe_heading(on_value("heading_deg", "heading_deg")), T.unsubscribe_heading),
                (T.subscribe_flight_mode(on_value("flight_mode")), T.unsubscribe_flight_mode),  # the landing's check
            ]
            if winch:  # the winch leader's law needs its attitude and rates (both from ATTITUDE_QUATERNION)
                quat = {"q": None}

                def on_quat(q, _ud=None):
                    quat["q"] = np.array([q.w, q.x, q.y, q.z])

                def on_rates(w, _ud=None):  # MAVSDK calls it after on_quat for the same message: one pair
                    if quat["q"] is not None:
                        law.own["att"] = (quat["q"], np.array([w.roll_rad_s, w.pitch_rad_s, w.yaw_rad_s]))

                subs.append((T.subscribe_attitude_angular_velocity_body(on_rates),
                             T.unsubscribe_attitude_angular_velocity_body))  # fmt: skip
                subs.append((T.subscribe_attitude_quaternion(on_quat), T.unsubscribe_attitude_quaternion))
            await _trim_streams(tel, keep_attitude=winch, uav=opts.uav)
            origin_task = asyncio.ensure_future(_read_local_origin(tel, geo_origin, opts.local_origin_m, stats, own))
            try:
                ground = sc.scenario.start == "ground"
                if ground:
                    from agents.ground import ground_start

                    lifted = await ground_start(sc, opts, law, rx, own, off, ActionAsync(system), stats, dt)
                if not ground or lifted:  # a failed ground start has said why in exit_reason: hold and exit
                    last_accel, offboard = await _mission_loop(
                        sc, opts, law, rx, est, mon, own, off, AccelerationNed, stats, dt, g, m, cmd, in_offboard=ground
                    )
                    if sc.scenario.finish == "land" and stats.exit_reason == "mission complete":
                        from agents.landing import land

                        await land(sc, opts, rx, own, off, ActionAsync(system), stats, dt, last_accel, offboard)
            finally:
                origin_task.cancel()
                for handle, unsubscribe in subs:
                    unsubscribe(handle)
                _hold_quietly(off, 2.0)
    except TimeoutError:
        stats.exit_reason = "vehicle link: no autopilot within the connect timeout"
    except asyncio.CancelledError:  # SIGTERM/SIGINT (the launcher's teardown): the statistics still get written
        stats.exit_reason = stats.exit_reason or "terminated"
    finally:
        if cmd is not None:
            stats.command_link = dict(cmd.counters)
            cmd.close()
        summary = stats.summary(dict(rx.counters))
        rx.close()
        mon.close()
        if opts.stats_path is not None:
            opts.stats_path.write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _send_actuators(off, torque_Nm: np.ndarray, tension_N: np.ndarray) -> None:
    """The winch leader's torque and tensions as SET_ACTUATOR_CONTROL_TARGET groups 0 and 1 (MAVSDK's
    ``set_actuator_control``; the contract and the saturation: ``towline.winch_link``).  A non-finite
    command is not sent: the autopilot's offboard-loss hold takes over if it persists."""
    from mavsdk.asyncio.plugins.offboard import ActuatorControl, ActuatorControlGroup

    from towline.winch_link import encode_actuator_controls

    try:
        g0, g1 = encode_actuator_controls(torque_Nm, tension_N)
    except ValueError:
        return
    off._plugin.set_actuator_control(ActuatorControl([ActuatorControlGroup(g0), ActuatorControlGroup(g1)]))


async def _read_local_origin(tel, geo_origin, given_m, stats: AgentStats, own: dict) -> None:
    """``own["origin"]``: the shared-frame NED of the vehicle's LOCAL_NED origin (``local_origin``), from its
    estimator's origin (MAVSDK's ``get_gps_global_origin``: REQUEST_MESSAGE for GPS_GLOBAL_ORIGIN), asked again
    every half second until the estimator has one; a refused --local-origin sets ``own["origin_rejected"]``."""
    from mavsdk.asyncio.plugins.telemetry import TelemetryError

    while True:
        try:
            o = await tel.get_gps_global_origin()
        except TelemetryError:  # no origin yet (no position estimate) or no answer in MAVSDK's timeout
            await asyncio.sleep(0.5)
            continue
        reported = ned_from_geodetic(o.latitude_deg, o.longitude_deg, o.altitude_m, geo_origin)
        use, stats.origin = local_origin(reported, given_m)
        if use is not None:
            own["origin"] = use
        else:
            own["origin_rejected"] = origin_failure(stats.origin)
        return


async def _trim_streams(tel, keep_attitude: bool, uav: int) -> None:
    """Turn off or down the vehicle's streams the agent does not read (``TRIMMED_STREAMS_HZ``). A vehicle that
    refuses or does not answer keeps sending them: a warning, not a failure (it costs CPU, not correctness)."""
    from mavsdk.exceptions import MavsdkError

    for call, hz in TRIMMED_STREAMS_HZ.items():
        if keep_attitude and call == "set_rate_attitude_quaternion":
            continue
        try:
            await getattr(tel, call)(hz)
        except MavsdkError as e:
            log.warning("uav %d: %s(%s) refused (%s): the stream stays at the vehicle's rate", uav, call, hz, e)


async def _switch(call, what: str, uav: int) -> bool:
    """``off.start()`` / ``off.stop()`` that a lossy or refusing vehicle link cannot crash (issue 7):
    MAVSDK raises when its retries go unanswered or the vehicle refuses; the caller tries again."""
    from mavsdk.exceptions import MavsdkError

    try:
        await call()
    except MavsdkError as e:
        log.warning("uav %d: offboard %s failed (%s); trying again", uav, what, e)
        await asyncio.sleep(0.5)  # no setpoint is due meanwhile: not in offboard yet, or no stream to act on
        return False
    return True


def _fault(opts: AgentOptions, sc: Scenario) -> FaultInjector | None:
    """This agent's own fault layer (issue 7), seeded from the scenario seed and its UAV index."""
    f = opts.payload_fault
    return FaultInjector(f, stream_seed(f, sc.scenario.seed, opts.uav)) if f is not None and f.active else None


def _hold_quietly(off, timeout_s: float) -> None:
    """Hand the vehicle back to hold at exit, waiting at most ``timeout_s``: on a daemon thread, because
    MAVSDK's blocking stop retries for a vehicle that is gone, and asyncio's default executor would hold
    the process's exit until it gives up."""

    def stop() -> None:
        try:
            off._plugin.stop()
        except Exception:  # noqa: BLE001 - the vehicle may already be gone; exit anyway
            pass

    t = threading.Thread(target=stop, name="offboard-stop", daemon=True)
    t.start()
    t.join(timeout_s)


# the leader-loss hold's position loop: PX4's defaults as a cascade, P = MPC_XY_P / MPC_Z_P (0.95, 1.0) times the
# velocity loop's MPC_XY/Z_VEL_P_ACC (1.8, 4.0), D = the velocity loop's gain
HOLD_KP_S2 = np.array([0.95 * 1.8, 0.95 * 1.8, 1.0 * 4.0])
HOLD_KD_S = np.array([1.8, 1.8, 4.0])


def _loaded_hold(law: AgentLaw, meas, uav_pos, m: float, g: float) -> tuple[np.ndarray, np.ndarray]:
    """A UAV agent's hold (a follower after a leader loss; any UAV agent after a payload-stream loss): where to
    stay (``uav_pos``, shared NED) and the acceleration its own cable law commands for the payload at rest where
    it is now with no error (Prop 5-2.1 with e = 0, nu = 0: its share of the gravity compensation at the current
    attitude, 2-25, through its cable), the feed-forward of its ``track_accel`` hold. Through the mission's
    acceleration setpoints (not a position setpoint) because, measured, a position setpoint with this
    feed-forward doubled the follower's thrust and lifted the payload 0.9 m (the autopilot's frozen velocity
    integrator added the share again); PX4's own hold (no feed-forward) let it sink 0.8 m."""
    z6 = np.zeros((1, 6))
    cc = cable_commands(law.ca, meas.R, meas.sigma, np.zeros(6), meas.position_m, z6, z6, uav_pos[None],
                        np.zeros((1, 3)))  # fmt: skip
    a_ff = cc.force_N[0] / m + g * E3
    if not np.all(np.isfinite(a_ff)):
        a_ff = np.zeros(3)  # a zero acceleration setpoint: the autopilot's hover
    return np.asarray(uav_pos, dtype=float).copy(), a_ff


def _fly_hold(off, AccelerationNed, hold_sp, uav_pos, uav_vel, g: float, max_thrust_accel: float, max_tilt_deg: float):
    """One tick of a ``_loaded_hold``: PX4's position-loop gains about the held point, its feed-forward, the
    mission's limits, sent as the acceleration setpoint; returns it."""
    a = track_accel(hold_sp[1], hold_sp[0], np.zeros(3), uav_pos, uav_vel, HOLD_KP_S2, HOLD_KD_S)
    a = limit_accel(a, g, max_thrust_accel, max_tilt_deg)
    off._plugin.set_acceleration_ned(AccelerationNed(float(a[0]), float(a[1]), float(a[2])))
    return a


def _read_mission(opts: AgentOptions) -> bool:
    """Take the mission window from ``opts.mission_file`` once the launcher wrote it."""
    if opts.mission_file is None:
        return True
    try:
        d = json.loads(opts.mission_file.read_text())
    except (OSError, ValueError):
        return False
    opts.mission_start_s = float(d["mission_start_s"])
    opts.mission_end_s = float(d["mission_end_s"]) if d.get("mission_end_s") is not None else None
    if d.get("lift_start_s") is not None:  # ground starts
        opts.lift_start_s = float(d["lift_start_s"])
    return True


async def _mission_loop(
    sc, opts, law, rx, est, mon, own, off, AccelerationNed, stats, dt, g, m, cmd=None, in_offboard=False
) -> tuple[np.ndarray | None, bool]:
    """The mission (and, airborne, the wait for it in hold). ``in_offboard``: after a ground start, already
    flying offboard at the hover formation and ready (the lift flew up to the mission start).  Returns the
    last acceleration setpoint sent (None if none) and whether the vehicle is still in offboard: where a
    landing takes over."""
    max_thrust, max_tilt = opts.max_thrust_N, opts.max_tilt_deg  # resolved by run_agent
    mission_started = False
    held_for_stream = False
    stream_ok_since = None
    have_mission = _read_mission(opts)
    # issue 7: leaders send their pilot tone, followers watch every leader's (agents.liveness)
    plan = liveness_plan(sc)
    tone_k = plan.leader_rows.index(law.row) if plan.enabled and law.is_leader else None
    watch = stats.watch = LivenessDetector(plan) if plan.enabled and not law.is_leader else None
    if tone_k is not None:
        stats.liveness = {"tone_hz": plan.frequencies_hz[tone_k], "tone_force_N": plan.tone_force_N}
    leader_lost = None
    hold_sp = None  # after a leader loss or a stream loss: (position shared NED, acceleration feed-forward)
    stream_hold = False  # hold_sp is the stream loss's (left when the stream is back), not the leader loss's
    last_meas = None  # the last measurement of a healthy stream: the stream-loss hold's attitude
    ready = in_offboard
    offboard = in_offboard
    start_pos = None
    last_a = None
    next_tick = time.monotonic()
    tick = 0
    last_mon = 0.0
    last_rate = time.monotonic()
    while True:
        next_tick += dt
        if time.monotonic() - next_tick > dt:  # running late: skip ticks instead of bursting
            next_tick = time.monotonic()
        tick += 1
        timed = tick % CPU_SAMPLE_EVERY == 0
        c0 = time.thread_time() if timed else None
        rx.poll()
        c0 = stats.charge("receive", c0)
        imu, odom = rx.latest_imu, rx.latest_odometry
        if imu is not None:
            est.update_imu_derivative(imu.time_usec * 1e-6, np.asarray(imu.gyro_rad_s))
        meas = est.measurement(odom, imu)
        c0 = stats.charge("estimate", c0)
        now = time.monotonic()
        pv = own["pv"]
        if pv is None or own["origin"] is None:
            if own.get("origin_rejected"):
                stats.exit_reason = own["origin_rejected"]
                return last_a, offboard
            await asyncio.sleep(max(0.0, next_tick - time.monotonic()))
            continue
        if now - pv[2] > 2.0:
            stats.exit_reason = "vehicle link lost"
            return last_a, offboard
        uav_pos, uav_vel = own["origin"] + pv[0], pv[1]
        if start_pos is None:
            start_pos = uav_pos.copy()
        stream_ok = meas is not None and odom is not None and now - odom.arrival_s < opts.stream_timeout_s
        t_sim = meas.t_s if meas is not None else None
        if not stream_ok:
            stream_ok_since = None
            if watch is not None:
                watch.reset()  # the leaders hold too (their tones stop): judge afresh once flying again
            if offboard and not held_for_stream:
                log.warning("uav %d: payload stream lost: hold", opts.uav)
                if hold_sp is None and last_meas is not None and isinstance(law, AgentLaw):
                    # a UAV agent in the mission holds where it is with its cable's share of the payload's
                    # weight at the last attitude it saw (_loaded_hold): PX4's own hold has no feed-forward and,
                    # measured, let the payload sink 1.4 m in a 2 s outage (tests/test_faults_run.py)
                    hold_sp, stream_hold = _loaded_hold(law, last_meas, uav_pos, m, g), True
                # a leader-loss hold needs no stream and goes on; the winch leader, or an agent that has seen no
                # pose yet, hands over to the autopilot's hold (else: again next tick)
                if hold_sp is not None or await _switch(off.stop, "stop (hold)", opts.uav):
                    stats.holds.append({"t_wall": now, "reason": "payload stream lost"})
                    held_for_stream = True
                    offboard = hold_sp is not None
            if hold_sp is not None and offboard:
                last_a = _fly_hold(off, AccelerationNed, hold_sp, uav_pos, uav_vel, g, max_thrust / m, max_tilt)
                stats.setpoints += 1
            await asyncio.sleep(max(0.0, next_tick - time.monotonic()))
            continue
        if stream_ok_since is None:
            stream_ok_since = now
        if held_for_stream and now - stream_ok_since < opts.stream_resume_s:
            # a returning stream must be healthy for a while before the vehicle leaves hold: its first
            # samples may pair a fresh IMU with a stale pose, and a flapping stream must not flap the vehicle
            if hold_sp is not None and offboard:
                last_a = _fly_hold(off, AccelerationNed, hold_sp, uav_pos, uav_vel, g, max_thrust / m, max_tilt)
                stats.setpoints += 1
            await asyncio.sleep(max(0.0, next_tick - time.monotonic()))
            continue
        held_for_stream = False
        if stream_hold:  # the stream is back: the mission goes on from where the laws left it
            hold_sp, stream_hold = None, False
        last_meas = meas
        if not ready and opts.ready_file is not None:
            opts.ready_file.write_text(json.dumps({"t_sim_s": t_sim}))
            ready = True
        if not have_mission:
            have_mission = _read_mission(opts)
            if not have_mission:
                await asyncio.sleep(max(0.0, next_tick - time.monotonic()))
                continue
        t_mission = t_sim - opts.mission_start_s
        if cmd is not None:
            for change in cmd.poll(t_sim):  # activation on the stream clock -> the laws' mission clock
                stats.reference_changes.append(change.as_json())
                law.reference_changes.append(replace(change, t_activate_s=change.t_activate_s - opts.mission_start_s))
        if opts.mission_end_s is not None and t_sim >= opts.mission_end_s:
            stats.exit_reason = "mission complete" if leader_lost is None else f"leader lost: uav {leader_lost}"
            return last_a, offboard
        if math.dist(uav_pos, start_pos) > opts.geofence_m:
            log.warning("uav %d: geofence: at %s, started at %s", opts.uav, uav_pos.round(2), start_pos.round(2))
            stats.exit_reason = "geofence"
            stats.holds.append({"t_wall": now, "reason": "geofence"})
            return last_a, offboard
        if t_mission >= 0.0 and not mission_started:
            law.start(meas)
            mission_started = True
        if watch is not None and mission_started and leader_lost is None and offboard:
            watch.update(meas.t_s, meas.accel_m_s2)
            k = watch.check(meas.t_s)
            if k is not None:
                leader_lost = plan.leader_rows[k]
                log.warning("uav %d: leader uav %d's tone is gone: hold", opts.uav, leader_lost)
                stats.holds.append({"t_wall": now, "reason": "leader lost", "leader_uav": leader_lost})
                hold_sp = _loaded_hold(law, meas, uav_pos, m, g)
        if leader_lost is not None:
            # a leader no longer flies: this follower stops amplifying what it cannot interpret and holds where
            # it is, still carrying its cable's share of the payload's weight (_loaded_hold)
            last_a = _fly_hold(off, AccelerationNed, hold_sp, uav_pos, uav_vel, g, max_thrust / m, max_tilt)
            stats.setpoints += 1
            if not offboard:  # back from a stream-loss hold: offboard again once setpoints flow
                offboard = await _switch(off.start, "start", opts.uav)
            await asyncio.sleep(max(0.0, next_tick - time.monotonic()))
            continue
        if mission_started:
            if stats.mission_cpu0 is None:
                stats.mission_cpu0 = (now, time.process_time())
                stats.cpu_s = dict.fromkeys(CPU_PARTS, 0.0)
            c0 = time.thread_time() if timed else None
            F, e = law.force(t_mission, meas, dt, uav_pos, uav_vel)
            if tone_k is not None:
                # on the stream clock, as the followers hear it: the vehicles' time, whatever the wall's (lockstepped
                # PX4s may run below real time), carried on by the wall clock from the latest sample's arrival so
                # it stays continuous between samples and through a stream outage until the hold takes over
                # (frozen there, the tone was a static 3 N push: the payload moved 4.7 cm, not < 3)
                latest = imu if imu is not None else odom
                t_tone = t_sim + max(0.0, now - latest.arrival_s)
                F = F + leader_tone(plan, tone_k, t_tone, F)
            c0 = stats.charge("laws", c0)
        else:
            # before the mission: hold where we are with the hover feed-forward of the cable
            F, e = None, np.zeros(6)
        if F is not None:
            a = limit_accel(F / m + g * E3, g, max_thrust / m, max_tilt)
            if not math.isfinite(a[0] + a[1] + a[2]):  # (bounded by limit_accel: only a NaN or inf is not finite)
                a = np.array([0.0, 0.0, 0.0])  # never send NaN: a zero acceleration setpoint is a hover
            # the binding's blocking call only queues one MAVLink message (~0.1 ms): made directly it
            # saves the thread-pool round trip the async wrapper pays per setpoint (~a third of the
            # agent's CPU at 100 Hz, which 13 agents on two cores cannot afford)
            off._plugin.set_acceleration_ned(AccelerationNed(float(a[0]), float(a[1]), float(a[2])))
            if law.actuators is not None:  # the winch leader: torque and tensions, same tick
                _send_actuators(off, *law.actuators)
            last_a = a
            stats.setpoints += 1
            stats.setpoint_times.append(time.monotonic())
            stats.latencies_ms.append((time.monotonic() - imu.arrival_s) * 1e3 if imu is not None else 0.0)
            if not offboard and stats.setpoints >= OFFBOARD_AFTER_SETPOINTS:
                offboard = await _switch(off.start, "start", opts.uav)  # PX4's rule: setpoints before the switch
            c0 = stats.charge("setpoint", c0)
        if now - last_mon > 0.05:
            c0 = time.thread_time() if timed else None
            mon.send(t_sim, e)
            last_mon = now
            stats.charge("monitor", c0)
        if mission_started and timed:
            stats.mission_cpu1 = (time.monotonic(), time.process_time())
        if mission_started and now - last_rate > 1.0:
            stats.stream_rates_hz.append(rx.rates_hz(now).get("HIGHRES_IMU", 0.0))
            last_rate = now
        await asyncio.sleep(max(0.0, next_tick - time.monotonic()))
