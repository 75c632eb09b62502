"""The PX4 HIL link: the server as PX4's external simulator (``--autopilot px4``), one TCP link per vehicle.

PX4 SITL with an external simulator (``PX4_SIM_MODEL=none_iris``) runs ``simulator_mavlink start -c 4560+i``
(``px4-rc.simulator``): PX4 is the TCP *client* and retries until something listens on 127.0.0.1:4560+i.
``Px4HilLink`` is that listener for vehicle ``i`` and speaks what PX4's ``SimulatorMavlink.cpp`` reads
(``/work/shared/reference/px4-mavlink.md``):

* simulator -> PX4: HIL_SENSOR (#107, every sensor period, 250 Hz: PX4 sets IMU_INTEG_RATE 250) with
  ``fields_updated`` carrying whole groups only -- accel 0b111 and gyro 0b111000 in every message, the
  magnetometer 0b111000000 in every ``mag_every``-th (125 Hz), the barometer (abs_pressure, pressure_alt,
  temperature: 0b1101000000000) in every ``baro_every``-th (50 Hz), never diff_pressure; ``id`` 0, the instance
  PX4 takes its clock from.  HIL_GPS (#113) at ``gps_rate_hz`` (10 Hz) with noise about the vehicle's true
  position (its start is PX4's home).  HIL_STATE_QUATERNION (#115, ground truth) at the interval PX4 asks for
  with SET_MESSAGE_INTERVAL (it asks for 200 Hz after connecting).
* PX4 -> simulator: HEARTBEAT once, COMMAND_LONG SET_MESSAGE_INTERVAL (answered with COMMAND_ACK), then
  HIL_ACTUATOR_CONTROLS (#93) once per HIL_SENSOR when its outputs are running: ``controls[0:4]`` are the
  quad-x motors in [0, 1] (zeros disarmed), ``mode`` bit 128 armed, ``flags`` bit 1 lockstep.

Sensor models (``HilNoise``), body FRD, world NED: accel ``R^T (a - g e3) + n`` (specific force, an upright
body at rest reads ``[0, 0, -g]``), gyro ``Omega + n``, mag ``R^T B + n`` with ``B`` the field PX4's tables give at home
(``towline.geomagnetic``), barometer from the ISA at the vehicle's MSL altitude (``origin_alt_m - z``: the
same altitude HIL_GPS reports, so baro and GNSS heights agree), white noise on each; GNSS position and
velocity white noise (RTK grade by default: the agents' cable geometry comes from these positions).

Lockstep (``wait_for_actuators``): a link turns lockstep on with the first HIL_ACTUATOR_CONTROLS whose
``flags`` has bit 1; from then on the server sends a HIL_SENSOR and does not step past its time until that
link's next HIL_ACTUATOR_CONTROLS arrived (or ``timeout_s`` of wall time passed: counted, logged, the last
controls held).  Before its first actuator message PX4 is still booting (it publishes no outputs yet) and the
sensors flow without waiting, as PX4 needs them to boot at all.

Robustness: undecodable bytes (bad CRC, garbage) are dropped and counted (``counters["bad_packets"]``), never
raised; a PX4 that disconnects is logged and counted, its motors go to zero and the link listens again, so a
restarted instance reconnects.  Every frame sent and received is tapped into the run's tlog.
"""

from __future__ import annotations

import datetime as _dt
import logging
import math
import select
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.payload_imu import pressure_altitude_m, standard_atmosphere
from towline.attitude import quat_to_dcm
from towline.geo import geodetic_from_ned
from towline.scenario import Scenario, ScenarioError

log = logging.getLogger(__name__)

SIM_COMPID = mavlink2.MAV_COMP_ID_IMU  # the simulator's frames: sysid of the vehicle, this compid

# HIL_SENSOR fields_updated groups (PX4 SimulatorMavlink SensorSource): a group counts only when all its bits are set
FIELDS_ACCEL = 0b111
FIELDS_GYRO = 0b111 << 3
FIELDS_MAG = 0b111 << 6
FIELDS_BARO = (
    mavlink2.HIL_SENSOR_UPDATED_ABS_PRESSURE
    | mavlink2.HIL_SENSOR_UPDATED_PRESSURE_ALT
    | mavlink2.HIL_SENSOR_UPDATED_TEMPERATURE
)  # 0b1101000000000

# PX4's airframe 10016_none_iris (ROMFS/px4fmu_common/init.d-posix/airframes): CA_ROTOR<i>_PX/PY (m, body FRD)
# and CA_ROTOR<i>_KM (m; > 0 counter-clockwise seen from above, whose drag yaws the body nose-right).  PX4's control
# allocation mixes with this geometry, so the simulated vehicle carries its rotors exactly there.
PX4_IRIS_ROTOR_XY_M = ((0.1515, 0.245), (-0.1515, -0.1875), (0.1515, -0.245), (-0.1515, 0.1875))
PX4_IRIS_ROTOR_KM_M = 0.05
PX4_MOTOR_COUNT = 4


@dataclass(frozen=True)
class HilNoise:
    """White-noise standard deviations of the simulated sensors (per axis, per sample)."""

    accel_m_s2: float = 0.03
    gyro_rad_s: float = 0.002
    mag_gauss: float = 0.002
    baro_Pa: float = 1.0  # ~8 cm of altitude at sea level
    gps_horizontal_m: float = 0.02
    gps_vertical_m: float = 0.04
    gps_velocity_m_s: float = 0.02
    gps_eph_m: float = 0.1  # the accuracy HIL_GPS reports (PX4 checks it against EKF2_REQ_EPH / _EPV)
    gps_epv_m: float = 0.15

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"HilNoise.{f.name} must be a finite number >= 0, got {v!r}")

    @classmethod
    def none(cls) -> HilNoise:
        return cls(**{f.name: 0.0 for f in fields(cls) if not f.name.startswith("gps_ep")})


class _Frames:
    """pymavlink's ``file`` for encoding: collects the frames of one send."""

    __slots__ = ("chunks",)

    def __init__(self) -> None:
        self.chunks: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.chunks.append(bytes(data))


def _unix_us() -> int:
    return int(_dt.datetime.now(_dt.UTC).timestamp() * 1e6)


class Px4HilLink:
    """Vehicle ``index``'s end of PX4's simulator link: a TCP listener on ``host:port`` (one PX4 at a time).

    ``origin`` is the scenario's shared origin ``(lat_deg, lon_deg, alt_m MSL)``; positions given to
    ``send_sensors`` are NED metres about it.  ``field_ned_gauss`` (3,) is the Earth field at the vehicle's home.
    ``tap(frame_bytes)`` receives every frame sent and received (the tlog)."""

    def __init__(
        self,
        index: int,
        port: int,
        origin: tuple[float, float, float],
        field_ned_gauss: Sequence[float],
        *,
        host: str = "127.0.0.1",
        noise: HilNoise | None = None,
        seed: int = 0,
        gravity_m_s2: float = 9.81,
        gps_rate_hz: float = 10.0,
        mag_every: int = 2,
        baro_every: int = 5,
        state_interval_us: int = 5000,
        tap: Callable[[bytes], None] | None = None,
    ) -> None:
        if not (gps_rate_hz > 0 and mag_every >= 1 and baro_every >= 1):
            raise ValueError("gps_rate_hz must be > 0, mag_every and baro_every >= 1")
        self.index = int(index)
        self.port = int(port)
        self.origin = tuple(float(v) for v in origin)
        self.field_ned_gauss = np.asarray(field_ned_gauss, dtype=float).reshape(3)
        self.noise = noise or HilNoise()
        self.g = float(gravity_m_s2)
        self._gps_period_s = 1.0 / gps_rate_hz
        self._mag_every, self._baro_every = int(mag_every), int(baro_every)
        self._state_interval_us = int(state_interval_us)
        self._tap = tap
        self._rng = np.random.default_rng([int(seed), self.index])
        self._frames = _Frames()
        self._last_vel: tuple[float, np.ndarray] | None = None  # (t_s, velocity) at the last HIL_SENSOR
        self._mav = mavlink2.MAVLink(self._frames, srcSystem=self.index + 1, srcComponent=SIM_COMPID)
        self._parser = self._new_parser()
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listener.bind((host, self.port))
        except OSError as exc:
            self._listener.close()
            raise OSError(
                exc.errno, f"PX4 HIL link {self.index}: cannot listen on {host}:{self.port}: {exc.strerror}"
            ) from exc
        self._listener.listen(1)
        self._listener.setblocking(False)
        self._sock: socket.socket | None = None
        self.controls = np.zeros(16)
        self.armed = False
        self.lockstep = False
        self.awaiting = False
        self.last_actuator_time_usec: int | None = None
        self._n_sensor = 0
        self._next_gps_s: float | None = None
        self._next_state_s: float | None = None
        self._unix0_us = _unix_us()
        self.counters = {
            "connects": 0, "disconnects": 0, "sensors_sent": 0, "gps_sent": 0, "state_sent": 0,
            "actuators_received": 0, "bad_packets": 0, "other_messages": 0, "lockstep_timeouts": 0,
            "send_errors": 0,
        }  # fmt: skip

    # --- connection -----------------------------------------------------------------------------------------

    def _new_parser(self):
        p = mavlink2.MAVLink(None)
        p.robust_parsing = True
        return p

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def fileno(self) -> int:
        """The socket select() should watch: the connection, or the listener while none is up."""
        return (self._sock or self._listener).fileno()

    def _accept(self) -> None:
        try:
            sock, addr = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        self._sock = sock
        self._parser = self._new_parser()
        self.lockstep = self.awaiting = self.armed = False
        self.controls[:] = 0.0
        self._next_gps_s = self._next_state_s = None
        self.counters["connects"] += 1
        log.info("PX4 instance %d connected on port %d from %s:%d", self.index, self.port, *addr[:2])

    def _close_connection(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
        self._sock = None

    def _drop(self, why: str) -> None:
        self._close_connection()
        self.lockstep = self.awaiting = self.armed = False
        self.controls[:] = 0.0  # PX4 gone: its motors stop
        self._last_vel = None  # the next PX4's first sample: no mean over the gap
        self.counters["disconnects"] += 1
        log.warning("PX4 instance %d on port %d disconnected (%s): motors off, listening again", self.index,
                    self.port, why)  # fmt: skip

    # --- receiving ------------------------------------------------------------------------------------------

    def poll(self) -> None:
        """Accept a waiting PX4, read and handle everything that arrived; never blocks."""
        if self._sock is None:
            self._accept()
            if self._sock is None:
                return
        while self._sock is not None:
            try:
                data = self._sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self._drop(exc.strerror or "recv error")
                return
            if not data:
                self._drop("connection closed")
                return
            self._receive(data)

    def _receive(self, data: bytes) -> None:
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - a parser failure on bad bytes must never stop the simulation
            self.counters["bad_packets"] += 1
            self._parser = self._new_parser()
            return
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.counters["bad_packets"] += 1
                continue
            if self._tap is not None:
                self._tap(bytes(m.get_msgbuf()))
            self._handle(m)

    def _handle(self, m) -> None:
        mid = m.get_msgId()
        if mid == mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS:
            c = np.asarray(m.controls, dtype=float)
            if c.shape != (16,) or not np.all(np.isfinite(c)):
                self.counters["bad_packets"] += 1
                return
            self.armed = bool(m.mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
            self.controls = np.clip(c, -1.0, 1.0) if self.armed else np.zeros(16)
            self.last_actuator_time_usec = int(m.time_usec)
            if m.flags & mavlink2.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP and not self.lockstep:
                self.lockstep = True
                log.info("PX4 instance %d: lockstep on", self.index)
            self.awaiting = False
            self.counters["actuators_received"] += 1
        elif mid == mavlink2.MAVLINK_MSG_ID_COMMAND_LONG:
            result = mavlink2.MAV_RESULT_UNSUPPORTED
            if m.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
                if int(m.param1) == mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION:
                    self._state_interval_us = int(m.param2)  # -1 off, 0 default (5000), else the interval
                    self._next_state_s = None
                    result = mavlink2.MAV_RESULT_ACCEPTED
            self._send([self._mav.command_ack_encode(m.command, result, 0, 0, m.get_srcSystem(),
                                                     m.get_srcComponent())])  # fmt: skip
        elif mid == mavlink2.MAVLINK_MSG_ID_HEARTBEAT:
            pass
        else:
            self.counters["other_messages"] += 1

    # --- sending --------------------------------------------------------------------------------------------

    def _send(self, msgs) -> None:
        if self._sock is None:
            return
        frames = self._frames
        frames.chunks.clear()
        for msg in msgs:
            self._mav.send(msg)  # packs, counts the sequence, writes into ``frames``
        data = b"".join(frames.chunks)
        if self._tap is not None:
            for c in frames.chunks:
                self._tap(c)
        try:
            self._sock.setblocking(True)
            self._sock.settimeout(1.0)
            self._sock.sendall(data)
        except TimeoutError:
            self.counters["send_errors"] += 1
        except OSError as exc:
            self._drop(exc.strerror or "send error")
            return
        finally:
            if self._sock is not None:
                self._sock.setblocking(False)

    def send_sensors(self, t_s: float, state) -> None:
        """Send HIL_SENSOR for simulation time ``t_s`` (> 0) from the vehicle's true ``state``
        (``sim_bridge.vehicles.VehicleState``), plus HIL_GPS and HIL_STATE_QUATERNION when due.
        In lockstep the link then awaits PX4's actuator reply."""
        if self._sock is None:
            return
        nz = self.noise
        rng = self._rng
        t_us = int(round(t_s * 1e6))
        q = np.asarray(state.quat_wxyz, dtype=float)
        R = quat_to_dcm(q)
        pos, vel = np.asarray(state.position_m, dtype=float), np.asarray(state.velocity_m_s, dtype=float)
        # the accelerometer as a delta-velocity IMU gives it (and PX4's EKF2 integrates it): the mean acceleration
        # since the last HIL_SENSOR, not the last physics step's.  A taut cable at its unstretched length chatters
        # step to step (period 2 at a 2 ms physics step: the truth's tension alternated 4.4 / 5.1 N); sampling
        # every other step always caught the same phase, a steady bias that EKF2 integrated into a 0.3 m/s
        # vertical velocity error against GNSS for 8 s and a 36 cm height error, on the vehicle left dragging at
        # a landing's release (tests/test_px4_sitl.py::test_px4_lands_the_formation)
        acc = np.asarray(state.accel_m_s2, dtype=float)
        if self._last_vel is not None and t_s > self._last_vel[0]:
            acc = (vel - self._last_vel[1]) / (t_s - self._last_vel[0])
        self._last_vel = (t_s, vel.copy())
        f_body = R.T @ (acc - np.array([0.0, 0.0, self.g]))
        n = rng.standard_normal(10)
        a = f_body + nz.accel_m_s2 * n[0:3]
        w = np.asarray(state.omega_rad_s, dtype=float) + nz.gyro_rad_s * n[3:6]
        mag = R.T @ self.field_ned_gauss + nz.mag_gauss * n[6:9]
        alt_msl = self.origin[2] - float(pos[2])
        p_Pa, T_K = standard_atmosphere(alt_msl)
        p_Pa += nz.baro_Pa * n[9]
        k = self._n_sensor
        flags = FIELDS_ACCEL | FIELDS_GYRO
        if k % self._mag_every == 0:
            flags |= FIELDS_MAG
        if k % self._baro_every == 0:
            flags |= FIELDS_BARO
        self._n_sensor += 1
        msgs = [self._mav.hil_sensor_encode(
            t_us, a[0], a[1], a[2], w[0], w[1], w[2], mag[0], mag[1], mag[2], p_Pa / 100.0, 0.0,
            pressure_altitude_m(p_Pa), T_K - 273.15, flags, 0,
        )]  # fmt: skip
        self.counters["sensors_sent"] += 1
        if self._next_gps_s is None or t_s + 1e-9 >= self._next_gps_s:
            self._next_gps_s = (self._next_gps_s or t_s) + self._gps_period_s
            if self._next_gps_s <= t_s:  # after a stall: no burst of owed fixes
                self._next_gps_s = t_s + self._gps_period_s
            msgs.append(self._gps(t_us, pos, vel))
        iv = self._state_interval_us if self._state_interval_us != 0 else 5000
        if iv > 0 and (self._next_state_s is None or t_s + 1e-9 >= self._next_state_s):
            self._next_state_s = (self._next_state_s or t_s) + iv * 1e-6
            if self._next_state_s <= t_s:
                self._next_state_s = t_s + iv * 1e-6
            msgs.append(self._state(t_us, q, np.asarray(state.omega_rad_s, dtype=float), pos, vel, f_body))
        self._send(msgs)
        if self.lockstep and self._sock is not None:
            self.awaiting = True

    def _gps(self, t_us: int, pos, vel):
        nz, rng = self.noise, self._rng
        n = rng.standard_normal(6)
        p = pos + np.array([nz.gps_horizontal_m * n[0], nz.gps_horizontal_m * n[1], nz.gps_vertical_m * n[2]])
        v = vel + nz.gps_velocity_m_s * n[3:6]
        lat, lon, alt = geodetic_from_ned(p, self.origin)
        ground = math.hypot(v[0], v[1])
        cog = int(round(math.degrees(math.atan2(v[1], v[0])) % 360.0 * 100.0)) % 36000 if ground > 0.1 else 65535
        self.counters["gps_sent"] += 1
        return self._mav.hil_gps_encode(
            self._unix0_us + t_us, 3, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000.0)),
            int(round(nz.gps_eph_m * 100.0)), int(round(nz.gps_epv_m * 100.0)), min(int(round(ground * 100.0)), 65534),
            _cm_s(v[0]), _cm_s(v[1]), _cm_s(v[2]), cog, 16, 0, 0,
        )  # fmt: skip

    def _state(self, t_us: int, q, w, pos, vel, f_body):
        lat, lon, alt = geodetic_from_ned(pos, self.origin)
        speed = min(int(round(float(np.linalg.norm(vel)) * 100.0)), 65535)
        mg = np.clip(np.round(f_body / self.g * 1000.0), -32768, 32767).astype(int)  # mG
        self.counters["state_sent"] += 1
        return self._mav.hil_state_quaternion_encode(
            t_us, [float(x) for x in q], w[0], w[1], w[2], int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round(alt * 1000.0)), _cm_s(vel[0]), _cm_s(vel[1]), _cm_s(vel[2]), speed, speed,
            int(mg[0]), int(mg[1]), int(mg[2]),
        )  # fmt: skip

    def lockstep_timed_out(self) -> None:
        self.awaiting = False
        self.counters["lockstep_timeouts"] += 1
        c = self.counters["lockstep_timeouts"]
        if c <= 3 or c % 100 == 0:
            log.warning("PX4 instance %d: no HIL_ACTUATOR_CONTROLS within the lockstep timeout (%d times): "
                        "last controls held", self.index, c)  # fmt: skip

    def close(self) -> None:
        self._close_connection()
        self._listener.close()


def _cm_s(v: float) -> int:
    return int(max(-32767, min(32767, round(float(v) * 100.0))))


def wait_for_actuators(links: Sequence[Px4HilLink], timeout_s: float) -> int:
    """Block until every connected link in lockstep that awaits a reply has its HIL_ACTUATOR_CONTROLS (or
    ``timeout_s`` of wall time passed: those links count a lockstep timeout).  Returns how many timed out."""
    deadline = time.perf_counter() + timeout_s
    while True:
        waiting = [lk for lk in links if lk.awaiting and lk.connected]
        if not waiting:
            return 0
        left = deadline - time.perf_counter()
        if left <= 0.0:
            for lk in waiting:
                lk.lockstep_timed_out()
            return len(waiting)
        try:
            readable, _, _ = select.select(waiting, [], [], left)
        except InterruptedError:
            continue
        for lk in readable:
            lk.poll()


def wait_for_connections(
    links: Sequence[Px4HilLink], should_stop: Callable[[], bool], report_every_s: float = 10.0
) -> bool:
    """Hold until every link has a PX4 connected (True) or ``should_stop()`` (False), logging who is missing."""
    next_report = time.monotonic()
    while not should_stop():
        for lk in links:
            lk.poll()
        missing = [lk for lk in links if not lk.connected]
        if not missing:
            return True
        if time.monotonic() >= next_report:
            log.info("waiting for PX4: instance(s) %s on TCP port(s) %s (the clock starts when all are connected)",
                     ", ".join(str(lk.index) for lk in missing), ", ".join(str(lk.port) for lk in missing))  # fmt: skip
            next_report = time.monotonic() + report_every_s
        try:
            select.select([lk for lk in missing], [], [], 0.1)
        except InterruptedError:
            pass
    return False


# --- the server's PX4 instances (issue 6): one link per vehicle, lockstep over all of them --------------------

PX4_AIRFRAME = {"rotor_positions_m": PX4_IRIS_ROTOR_XY_M, "rotor_km_m": PX4_IRIS_ROTOR_KM_M}  # JsbsimVehicle's


def hil_sensor_every(sc: Scenario, vehicle: str, hil_sensor_rate_hz: float) -> int:
    """Physics steps per HIL_SENSOR, after checking that PX4 can fly the scenario (JSBSim rotors, a ground start,
    a sensor period that is a whole number of steps); a ScenarioError naming the key otherwise."""
    dt = sc.rates.physics_dt_s
    if vehicle != "jsbsim":
        raise ScenarioError(sc.source, "vehicles.model", "PX4 flies rotors: 'jsbsim' (--vehicle jsbsim)")
    if sc.scenario.start != "ground":
        raise ScenarioError(sc.source, "scenario.start", "PX4 boots disarmed on the ground: 'ground'")
    steps = 1.0 / (hil_sensor_rate_hz * dt)
    if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:
        raise ScenarioError(
            sc.source, "rates.physics_dt_s",
            f"the HIL sensor period 1/{hil_sensor_rate_hz:g} s must be a multiple of the step {dt:g} s",
        )  # fmt: skip
    return int(round(steps))


class Px4HilFleet:
    """The server as the simulator of ``len(start_positions)`` PX4 instances: instance i connects to TCP
    ``port_base + i`` (``Px4HilLink``), each with the field PX4 expects at its home.  ``exchange(k, t, states)``
    is a lockstep step's sensor half (HIL_SENSOR at t every ``every``-th step, then every PX4's
    HIL_ACTUATOR_CONTROLS);
    ``controls[i]`` are vehicle i's motor commands in [0, 1] afterwards."""

    def __init__(self, start_positions, origin: tuple[float, float, float], every: int, *, port_base: int, noise,
                 seed: int, gravity_m_s2: float, mag_year: float | None, timeout_s: float, tap=None,
                 host: str = "127.0.0.1"):  # fmt: skip
        from towline.geomagnetic import earth_field_ned_gauss, px4_table_field_ned_gauss

        self.every, self.timeout_s = every, timeout_s
        self.links: list[Px4HilLink] = []
        try:
            for i, pos in enumerate(start_positions):
                lat, lon, alt = geodetic_from_ned(pos, origin)
                # the field PX4 expects (its own tables, as PX4's simulators serve), unless a WMM year is asked
                # for: that field differs from the tables by their age and grid (towline.geomagnetic)
                field_ned = px4_table_field_ned_gauss(lat, lon) if mag_year is None else earth_field_ned_gauss(
                    lat, lon, alt, mag_year)  # fmt: skip
                self.links.append(Px4HilLink(i, port_base + i, origin, field_ned, host=host, noise=noise, seed=seed,
                                             gravity_m_s2=gravity_m_s2, tap=tap))  # fmt: skip
        except OSError:
            self.close()
            raise
        log.info("PX4 HIL: listening on TCP %s:%d..%d", host, port_base, port_base + len(self.links) - 1)

    def sensors_due(self, k: int) -> bool:
        """Whether step ``k`` sends HIL_SENSOR (PX4's clock is the sensor time: > 0, strictly increasing)."""
        return k > 0 and k % self.every == 0

    def exchange(self, k: int, t: float, states) -> None:
        """``states``: one per link when ``sensors_due(k)``, else not read."""
        for lk in self.links:
            lk.poll()
        if self.sensors_due(k):
            for lk, st in zip(self.links, states, strict=True):
                lk.send_sensors(t, st)
            wait_for_actuators(self.links, self.timeout_s)

    @property
    def controls(self) -> list:
        return [lk.controls for lk in self.links]

    def wait_for_connections(self, should_stop: Callable[[], bool]) -> bool:
        return wait_for_connections(self.links, should_stop)

    def counters(self) -> list[dict]:
        return [dict(lk.counters) for lk in self.links]

    def close(self) -> None:
        for lk in self.links:
            lk.close()
