"""The two loops of the autopilot conformance study (``mission.conformance``): one JSBSim vehicle stepped by this
process, behind the embedded autopilot (``EmbeddedLoop``) or real PX4 SITL as its HIL simulator (``Px4Loop``),
and the offboard client both are flown through (``OffboardClient``: the agents' MAVLink, pymavlink on the
vehicle's offboard port)."""

from __future__ import annotations

import logging
import math
import os
import signal
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from towline.wiring import AUTOPILOT_COMPID, ONBOARD_COMPID, vehicle_port, vehicle_sysid

log = logging.getLogger(__name__)

OFFBOARD_PORT = vehicle_port(0)  # instance 0's offboard link (PX4 px4-rc.mavlink; EmbeddedAutopilot's default)
SYSID = vehicle_sysid(0)
CLIENT_COMPID = ONBOARD_COMPID  # the agents' component
SCENARIO = "ch5_three_leaders_6dof"


@dataclass(frozen=True)
class Setpoint:
    """One SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED, the vehicle's own origin); fields the mask ignores are 0."""

    type_mask: int
    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0


# ----------------------------------------------------------------------------------------------- the client


class OffboardClient:
    """The offboard side: a pymavlink endpoint listening on the vehicle's offboard port (the autopilot sends there
    first; pymavlink answers to the address it heard), polled from the simulation loop."""

    def __init__(self, port: int = OFFBOARD_PORT, host: str = "127.0.0.1"):
        self.conn = mavutil.mavlink_connection(f"udpin:{host}:{port}", source_system=SYSID,
                                               source_component=CLIENT_COMPID, dialect="common")  # fmt: skip
        self.heartbeat = None
        self.local_position = None
        self.home = False
        self.statustexts: list[tuple[float, str]] = []
        self.acks: dict[int, int] = {}
        self._t = 0.0

    @property
    def armed(self) -> bool:
        return self.heartbeat is not None and bool(self.heartbeat.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def offboard(self) -> bool:
        return self.heartbeat is not None and (self.heartbeat.custom_mode >> 16) & 0xFF == 6

    @property
    def local_position_m(self) -> np.ndarray | None:
        lp = self.local_position
        return None if lp is None else np.array([lp.x, lp.y, lp.z])

    def poll(self, t_s: float) -> None:
        self._t = t_s
        while True:
            m = self.conn.recv_match(blocking=False)
            if m is None:
                return
            if m.get_srcSystem() != SYSID or m.get_srcComponent() != AUTOPILOT_COMPID:
                continue
            kind = m.get_type()
            if kind == "HEARTBEAT":
                self.heartbeat = m
            elif kind == "LOCAL_POSITION_NED":
                self.local_position = m
            elif kind == "HOME_POSITION":
                self.home = True
            elif kind == "COMMAND_ACK":
                self.acks[m.command] = m.result
            elif kind == "STATUSTEXT":
                text = m.text if isinstance(m.text, str) else m.text.decode(errors="replace")
                text = text.rstrip("\x00")
                if not self.statustexts or self.statustexts[-1][1] != text:
                    log.info("  vehicle: %s", text)
                self.statustexts.append((t_s, text))

    def send_heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(SYSID, AUTOPILOT_COMPID, command, 0, *p)

    def send_setpoint(self, t_s: float, sp: Setpoint) -> None:
        self.conn.mav.set_position_target_local_ned_send(
            int(t_s * 1e3) & 0xFFFFFFFF, SYSID, AUTOPILOT_COMPID, mavlink2.MAV_FRAME_LOCAL_NED, sp.type_mask,
            *sp.position_m, *sp.velocity_m_s, *sp.accel_m_s2, sp.yaw_rad, 0.0,
        )  # fmt: skip

    def close(self) -> None:
        self.conn.close()


# ----------------------------------------------------------------------------------------------- the vehicle


def scenario():
    """``ch5_three_leaders_6dof`` as ``towline run --autopilot px4`` loads it (ground start, JSBSim vehicles)."""
    from mission.catalog import load_scenario

    return load_scenario(SCENARIO, ["scenario.start=ground", "vehicles.model=jsbsim"], sitl=True)


def make_vehicle(sc, position_m=(0.0, 0.0, 0.0)):
    """The scenario's vehicle exactly as ``SimServer._make_vehicle`` builds it in PX4 mode (``_px4_airframe``:
    PX4's none_iris rotor positions and moment ratio), for both autopilots: the same airframe under each."""
    from sim_bridge.physics.jsbsim_vehicle import JsbsimVehicle
    from sim_bridge.px4_hil import PX4_IRIS_ROTOR_KM_M, PX4_IRIS_ROTOR_XY_M
    from sim_bridge.server_options import JSBSIM_DT_S

    v, s, dt = sc.vehicles, sc.scenario, sc.rates.physics_dt_s
    return JsbsimVehicle(
        mass_kg=v.mass_kg, inertia_kgm2=v.inertia_kgm2, max_thrust_N=v.max_thrust_N,
        max_tilt_rad=math.radians(v.max_tilt_deg), position_m=position_m, yaw_rad=0.0,
        dt_s=JSBSIM_DT_S if dt % JSBSIM_DT_S < 1e-12 else dt, seed=s.seed, origin_lat_deg=s.origin_lat_deg,
        origin_lon_deg=s.origin_lon_deg, gravity_m_s2=sc.payload.gravity_m_s2,
        rotor_positions_m=PX4_IRIS_ROTOR_XY_M, rotor_km_m=PX4_IRIS_ROTOR_KM_M,
    )  # fmt: skip


# A setpoint waits for the autopilot's next controller run.  In a towline run the agents' setpoints arrive at random
# phases: 0-10 ms for the embedded autopilot's 100 Hz tick (5 ms on average), 0-8 ms for PX4's position controller,
# which runs on every EKF2 output (125 Hz in lockstep at 250 Hz IMU).  Here the client sends on a 10 ms grid of the
# simulation clock: PX4 then waits 0-8 ms (4.0 ms on average: ULog, trajectory_setpoint -> vehicle_attitude_setpoint,
# --full-rate-log), and the embedded autopilot's tick is put 2 steps (4 ms) after the send, the same average wait,
# so that what differs is the autopilots' own pipelines (in phase with the send it would wait 0 ms).
EMBEDDED_TICK_OFFSET_STEPS = 2


class EmbeddedLoop:
    """The embedded autopilot and its vehicle, stepped as ``SimServer.step`` steps them (poll + update at the
    autopilot's rate before the physics step, telemetry after)."""

    name = "embedded"

    def __init__(self, sc, vehicle, tick_offset_steps: int = EMBEDDED_TICK_OFFSET_STEPS,
                 command_delay_s: float | None = None):  # fmt: skip
        from sim_bridge.autopilot import EmbeddedAutopilot
        from sim_bridge.command_pipeline import CommandPipeline
        from sim_bridge.server_options import AGENT_LINK_RATES_HZ, ServerOptions, embedded_autopilot_params
        from sim_bridge.vehicles import IDLE

        o = ServerOptions(vehicle="jsbsim")
        v, s = sc.vehicles, sc.scenario
        self.dt = sc.rates.physics_dt_s
        self.vehicle = vehicle
        self.ap = EmbeddedAutopilot(
            0, mass_kg=v.mass_kg, max_thrust_N=v.max_thrust_N, max_tilt_rad=math.radians(v.max_tilt_deg),
            offboard_rates_hz=AGENT_LINK_RATES_HZ, params=embedded_autopilot_params(sc),
            origin_lat_deg=s.origin_lat_deg, origin_lon_deg=s.origin_lon_deg, origin_alt_m=s.origin_alt_m,
            start_ned_m=vehicle.state().position_m, control_rate_hz=o.autopilot_rate_hz, start_armed=False,
            gcs_remote_port=o.gcs_port,
        )  # fmt: skip
        self.n_ap = max(1, int(round(1.0 / (self.dt * o.autopilot_rate_hz))))
        self.tick_offset = int(tick_offset_steps) % self.n_ap
        self.cmd = None
        # the command reaches the vehicle as in a run (the server's pipeline, PX4's staged controllers' delay);
        # --embedded-command-delay-ms tries another
        self.pipeline = CommandPipeline(IDLE, o.command_delay_s if command_delay_s is None else command_delay_s)
        self.lockstep = True  # nothing to wait for: every step is the autopilot's

    def ready(self) -> bool:
        return True

    def step(self, k: int, external_force_N) -> None:
        t = k * self.dt
        st = self.vehicle.state()
        tick = (k - self.tick_offset) % self.n_ap == 0
        if tick or self.cmd is None:
            self.ap.poll(t)
            self.cmd = self.ap.update(t, st)
            self.pipeline.push(t, self.cmd)
        self.vehicle.step(self.dt, self.pipeline.at(t), external_force_N)
        if tick:
            self.ap.send_telemetry(t, st)

    def close(self) -> None:
        self.ap.close()

    def info(self) -> dict:
        return {"autopilot": "embedded", "control_rate_hz": 1.0 / (self.n_ap * self.dt),
                "setpoint_wait_s": self.tick_offset * self.dt,
                "command_delay_s": self.pipeline.delay_s}  # fmt: skip


# what the evidence needs at every sample (``--full-rate-log``): the setpoint's way through PX4 to its motors
FULL_RATE_TOPICS = (
    "trajectory_setpoint",
    "vehicle_local_position",
    "vehicle_attitude",
    "vehicle_attitude_setpoint",
    "vehicle_rates_setpoint",
    "vehicle_angular_velocity",
    "vehicle_thrust_setpoint",
    "vehicle_torque_setpoint",
    "actuator_motors",
    "rate_ctrl_status",
    "vehicle_control_mode",
    "vehicle_status",
    "offboard_control_mode",
)


class Px4Loop:
    """A real PX4 instance 0 and its vehicle in lockstep, as ``towline run --autopilot px4`` runs them: PX4 started
    through ``mission.px4_sitl``, the HIL link on TCP 4560, ``SimServer._step_px4``'s stepping, and the mission's
    parameters set over the offboard port (``set_parameters`` in a thread while the simulation runs: PX4's
    lockstep needs the clock to move to answer)."""

    name = "px4"

    def __init__(self, sc, vehicle, build_dir, out: Path, hil_sensor_rate_hz: float = 250.0,
                 full_rate_log: bool = False, extra_params: dict | None = None):  # fmt: skip
        from mission.px4_sitl import (
            INT32,
            REAL32,
            check_build,
            instance_command,
            instance_env,
            mission_params,
            prepare_instances,
        )
        from sim_bridge.px4_hil import HilNoise, Px4HilLink
        from towline.geo import geodetic_from_ned
        from towline.geomagnetic import px4_table_field_ned_gauss
        from towline.wiring import HIL_PORT_BASE

        self.dt = sc.rates.physics_dt_s
        self.vehicle = vehicle
        self.build = check_build(build_dir)
        self.out = out
        s = sc.scenario
        origin = (s.origin_lat_deg, s.origin_lon_deg, s.origin_alt_m)
        lat, lon, _ = geodetic_from_ned(vehicle.state().position_m, origin)
        self.link = Px4HilLink(0, HIL_PORT_BASE, origin, px4_table_field_ned_gauss(lat, lon), noise=HilNoise(),
                               seed=s.seed, gravity_m_s2=sc.payload.gravity_m_s2)  # fmt: skip
        self.hil_every = int(round(1.0 / (hil_sensor_rate_hz * self.dt)))
        self.params = mission_params(sc)
        for name, value in (extra_params or {}).items():  # experiments only (--px4-param): not towline run's set
            text = str(value)
            ptype = INT32 if text.endswith(":int") else self.params.get(name, (0.0, REAL32))[1]
            self.params[name] = (float(text.removesuffix(":int")), ptype)
        self.params_set: dict | None = None
        self.params_error: BaseException | None = None
        self._param_thread: threading.Thread | None = None
        rc = prepare_instances(out, 1, build=self.build)
        if full_rate_log:
            # PX4's logger takes <work>/etc/logging/logger_topics.txt instead of its profile (logging only: control
            # unchanged).  PX4 links <work>/etc to the build's etc when there is none: here it is a directory of
            # links to the build's entries (the build is read-only) plus the logging directory.
            etc = out / "px4" / "0" / "etc"
            (etc / "logging").mkdir(parents=True, exist_ok=True)
            for entry in self.build.etc.iterdir():
                if not (etc / entry.name).exists():
                    (etc / entry.name).symlink_to(entry)
            (etc / "logging" / "logger_topics.txt").write_text("".join(f"{n} 0\n" for n in FULL_RATE_TOPICS))
        (out / "logs").mkdir(parents=True, exist_ok=True)
        self._log = (out / "logs" / "px4_00.log").open("w")
        self.proc = subprocess.Popen(instance_command(self.build, out, 0), env=instance_env(rc), cwd=out / "px4" / "0",
                                     stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip
        log.info("PX4 %s started (pid %d), waiting for it on TCP %d", self.build.version, self.proc.pid, HIL_PORT_BASE)
        deadline = time.monotonic() + 60.0
        while not self.link.connected:
            self.link.poll()
            if self.proc.poll() is not None:
                raise RuntimeError(f"PX4 exited with {self.proc.returncode} before connecting (see {self._log.name})")
            if time.monotonic() > deadline:
                raise RuntimeError(f"PX4 did not connect within 60 s (see {self._log.name})")
            time.sleep(0.01)

    @property
    def lockstep(self) -> bool:
        return self.link.lockstep

    def ready(self) -> bool:
        """Parameters confirmed (started, once PX4's lockstep runs, in a thread)."""
        if self.params_error is not None:
            raise RuntimeError(f"PX4 parameters: {self.params_error}")
        if self._param_thread is None and self.link.lockstep:
            from mission.px4_sitl import set_parameters

            def work():
                try:
                    self.params_set = set_parameters(OFFBOARD_PORT, SYSID, self.params)
                except BaseException as exc:  # noqa: BLE001 - handed to the simulation loop
                    self.params_error = exc

            self._param_thread = threading.Thread(target=work, name="px4-params", daemon=True)
            self._param_thread.start()
        return self.params_set is not None

    def step(self, k: int, external_force_N) -> None:
        from sim_bridge.px4_hil import wait_for_actuators

        t = k * self.dt
        st = self.vehicle.state()
        lk = self.link
        lk.poll()
        if k > 0 and k % self.hil_every == 0:
            lk.send_sensors(t, st)
            wait_for_actuators([lk], 1.0)
        if self.proc.poll() is not None:
            raise RuntimeError(f"PX4 exited with {self.proc.returncode} (see {self._log.name})")
        self.vehicle.step_rotors(self.dt, lk.controls, external_force_N)

    def ulog(self) -> str | None:
        logs = sorted((self.out / "px4" / "0" / "log").rglob("*.ulg"))
        return str(logs[-1]) if logs else None

    def close(self) -> None:
        self.link.close()
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
                self.proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
            except ProcessLookupError:
                pass
        self._log.close()

    def info(self) -> dict:
        return {"autopilot": "px4", "version": self.build.version, "build": str(self.build.root),
                "ulog": self.ulog(), "parameters": {k: float(v) for k, v in (self.params_set or {}).items()},
                "counters": dict(self.link.counters)}  # fmt: skip
