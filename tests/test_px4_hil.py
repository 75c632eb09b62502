"""Conformance of the server's PX4 HIL link (``towline sim --autopilot px4``) with what PX4 expects.

PX4 is not installed here, so the tests play PX4: ``Px4LikeClient`` is written from the public protocol
(MAVLink common.xml and PX4 v1.16's ``SimulatorMavlink.cpp``), not from the server's code, and imports
no constant of ours: it connects to the link's TCP port as PX4 does, sends the HEARTBEAT and the
SET_MESSAGE_INTERVAL request for HIL_STATE_QUATERNION at 200 Hz that PX4 sends, and answers every
HIL_SENSOR with a HIL_ACTUATOR_CONTROLS (lockstep flag set, armed) as PX4's simulator module does.

Expected values come from PX4's source, typed in here:
* ``10016_none_iris`` (ROMFS/px4fmu_common/init.d-posix/airframes): CA_ROTOR0..3 PX/PY/KM -> ``PX4_ROTORS``.
* PX4 v1.16's own log (a ULog of ``towline run --autopilot px4`` at the default home, 52.0 N 4.37 E): the field
  EKF2 expects there, ``estimator_status.mag_inclination_ref_deg`` and ``mag_strength_ref_gs``, and the declination
  EKF2 saved on disarm (``EKF2_MAG_DECL``, from its tables) -> ``PX4_FIELD_AT_HOME``.
* ``SimulatorMavlink.cpp``: the HIL_SENSOR field groups PX4 reads (accel 0b111, gyro 0b111000, mag 0b111000000,
  baro 0b1101000000000), HIL_STATE_QUATERNION requested with interval 5000 us, ``id`` 0 sets PX4's clock.

Ports: the links listen on a high base (45600+) found free at run time, never PX4's 4560+ nor the SITL
UDP ports; the server's monitor bus and payload stream go to free high loopback ports too.
"""

from __future__ import annotations

import math
import select
import socket
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2
from sitl_helpers import free_udp_port

from mission.catalog import load_scenario
from sim_bridge.server import SimServer
from sim_bridge.server_options import ServerOptions
from towline.attitude import quat_to_dcm

HOST = "127.0.0.1"
G = 9.81

# --- PX4's numbers (see the module docstring) -----------------------------------------------------------------
# (PX, PY, KM) of rotors 0..3 = motors 1..4 = HIL_ACTUATOR_CONTROLS.controls[0..3]
PX4_ROTORS = ((0.1515, 0.245, 0.05), (-0.1515, -0.1875, 0.05), (0.1515, -0.245, -0.05), (-0.1515, 0.1875, -0.05))
# (declination deg, inclination deg, strength gauss) PX4 v1.16 expects at 52.0 N, 4.37 E (module docstring)
PX4_FIELD_AT_HOME = (2.2476184, 66.96834, 0.49355432)
PX4_ACCEL, PX4_GYRO, PX4_MAG, PX4_BARO = 0b111, 0b111000, 0b111000000, 0b1101000000000
PX4_DIFF_PRESSURE = 0b10000000000


# --- ports, scenario, server ----------------------------------------------------------------------------------


def free_tcp_base(count: int, start: int = 45600, stop: int = 48000) -> int:
    for base in range(start, stop, 16):
        socks = []
        try:
            for k in range(count):
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                socks.append(s)
                s.bind((HOST, base + k))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free TCP port block")


def scenario(count: int = 1):
    return load_scenario("free_flight", [f"vehicles.count={count}", "vehicles.model=jsbsim"])


class ServerThread:
    """The real server, real time, in a thread; stopped and joined at exit."""

    def __init__(self, tmp_path: Path, count: int = 1, lockstep_timeout_s: float = 5.0, sc=None):
        self.sc = sc if sc is not None else scenario(count)
        count = self.sc.agents.n_agents if self.sc.payload.present else count
        self.base = free_tcp_base(count)
        opts = ServerOptions(
            vehicle="jsbsim", autopilot="px4", out_dir=tmp_path / "sim", hil_port_base=self.base,
            lockstep_timeout_s=lockstep_timeout_s, monitor_dest=(HOST, free_udp_port()),
            payload_stream_dest=(HOST, free_udp_port()), stats_interval_s=1.0,
        )  # fmt: skip
        self.server = SimServer(self.sc, opts)
        self.result: dict | None = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            self.result = self.server.run()
        except BaseException as exc:  # noqa: BLE001 - re-raised in the test thread
            self.error = exc

    def port(self, i: int) -> int:
        return self.base + i

    def stop(self) -> dict:
        self.server.stop()
        self.thread.join(timeout=10.0)
        assert not self.thread.is_alive(), "the server did not stop"
        if self.error is not None:
            raise self.error
        return self.result


@pytest.fixture
def make_server(tmp_path):
    made = []

    def make(**kw) -> ServerThread:
        s = ServerThread(tmp_path, **kw)
        made.append(s)
        return s

    yield make
    for s in made:
        if s.thread.is_alive():
            s.server.stop()
            s.thread.join(timeout=10.0)


# --- the PX4-like client --------------------------------------------------------------------------------------


class Px4LikeClient:
    """PX4's simulator_mavlink end, from the protocol: TCP client, MAVLink 2, sysid ``instance + 1``, compid 1."""

    def __init__(self, port: int, instance: int = 0, timeout_s: float = 10.0):
        deadline = time.monotonic() + timeout_s
        while True:  # PX4 retries the connect until the simulator listens
            try:
                self.sock = socket.create_connection((HOST, port), timeout=1.0)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.mav = mavlink2.MAVLink(None, srcSystem=instance + 1, srcComponent=1)
        self.mav.robust_parsing = True
        self.pending: list = []
        self.received: list = []  # (wall time, message)
        self.last_state = None
        self.last_gps = None

    def send(self, msg) -> None:
        self.sock.sendall(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256

    def hello(self) -> None:
        """What PX4 sends first: one HEARTBEAT (autopilot PX4), then the HIL_STATE_QUATERNION interval request."""
        self.send(self.mav.heartbeat_encode(0, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 0))
        hsq = mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
        interval = mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
        self.send(self.mav.command_long_encode(0, 0, interval, 0, hsq, 5000, 0, 0, 0, 0, 0))

    def _fill(self, timeout_s: float) -> bool:
        r, _, _ = select.select([self.sock], [], [], max(timeout_s, 0.0))
        if not r:
            return False
        data = self.sock.recv(65536)
        if not data:
            raise ConnectionError("the simulator closed the link")
        now = time.monotonic()
        for m in self.mav.parse_buffer(data) or []:
            if m.get_type() == "BAD_DATA":
                continue
            self.received.append((now, m))
            if m.get_type() == "HIL_STATE_QUATERNION":
                self.last_state = m
            elif m.get_type() == "HIL_GPS":
                self.last_gps = m
            self.pending.append(m)
        return True

    def next_sensor(self, timeout_s: float = 30.0):  # the first one waits for the server to warm up
        """The next HIL_SENSOR, having read every message that came with it."""
        deadline = time.monotonic() + timeout_s
        while True:
            for j, m in enumerate(self.pending):
                if m.get_type() == "HIL_SENSOR":
                    del self.pending[: j + 1]
                    while self._fill(0.0):  # whatever was sent with it (GPS, ground truth)
                        pass
                    return m
            self.pending.clear()
            if not self._fill(deadline - time.monotonic()):
                raise TimeoutError("no HIL_SENSOR")

    def drain(self, quiet_s: float = 0.3):
        """Read until the simulator has been silent for ``quiet_s``; the last HIL_SENSOR of it all."""
        while self._fill(quiet_s):
            pass
        sensors = [m for m in self.pending if m.get_type() == "HIL_SENSOR"]
        self.pending.clear()
        return sensors[-1]

    def actuate(self, time_usec: int, motors, armed: bool = True, lockstep: bool = True) -> None:
        controls = [0.0] * 16
        controls[: len(motors)] = [float(u) for u in motors]
        mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        self.send(self.mav.hil_actuator_controls_encode(time_usec, controls, mode, 1 if lockstep else 0))

    def close(self) -> None:
        self.sock.close()

    def of_type(self, name: str) -> list:
        return [m for _, m in self.received if m.get_type() == name]


def hover_fraction(sc) -> float:
    """Motor output that holds the weight if thrust is linear in the output (PX4's THR_MDL_FAC = 0)."""
    return sc.vehicles.mass_kg * G / sc.vehicles.max_thrust_N


# --- the tests ------------------------------------------------------------------------------------------------


@pytest.mark.sitl
def test_protocol_rates_groups_and_clock(make_server):
    """Field groups, rates on PX4's clock, monotonic time, the interval request answered, real-time pacing."""
    srv = make_server()
    c = Px4LikeClient(srv.port(0))
    c.hello()
    u0 = hover_fraction(srv.sc) * 0.5  # stays on the ground
    sensors, walls = [], []
    for _ in range(500):  # 2 s of PX4 time
        s = c.next_sensor()
        sensors.append(s)
        walls.append(time.monotonic())
        c.actuate(s.time_usec, [u0] * 4)
    stats = srv.stop()
    c.close()

    acks = c.of_type("COMMAND_ACK")
    assert any(
        a.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL and a.result == mavlink2.MAV_RESULT_ACCEPTED for a in acks
    )
    t = np.array([s.time_usec for s in sensors], dtype=np.int64)
    assert t[0] > 0  # PX4 treats timestamp 0 as "never"
    assert np.all(np.diff(t) == 4000)  # 250 Hz on the simulation clock, strictly monotonic
    assert all(s.id == 0 for s in sensors)
    groups = (PX4_ACCEL, PX4_GYRO, PX4_MAG, PX4_BARO, PX4_DIFF_PRESSURE)
    for s in sensors:
        f = s.fields_updated
        assert f & PX4_ACCEL == PX4_ACCEL and f & PX4_GYRO == PX4_GYRO  # the IMU in every message
        for grp in groups:
            assert f & grp in (0, grp), f"partial group {grp:b} in {f:b}"  # PX4 ignores a partial group
        assert f & ~(PX4_ACCEL | PX4_GYRO | PX4_MAG | PX4_BARO) == 0  # nothing else (no airspeed sensor)
    span_s = (t[-1] - t[0]) * 1e-6
    n_mag = sum(1 for s in sensors if s.fields_updated & PX4_MAG)
    n_baro = sum(1 for s in sensors if s.fields_updated & PX4_BARO)
    assert n_mag / span_s >= 100.0 and n_baro / span_s >= 40.0
    gps = c.of_type("HIL_GPS")
    state = c.of_type("HIL_STATE_QUATERNION")
    assert len(gps) / span_s >= 9.5  # >= 10 Hz (one fix may fall outside the window)
    assert 190.0 <= len(state) / span_s <= 210.0  # the 200 Hz PX4 asked for, on a 4 ms sensor grid
    ts = np.array([m.time_usec for m in state])
    assert np.all(np.diff(ts) > 0)
    assert all(g.fix_type >= 3 and g.satellites_visible >= 6 and g.eph <= 300 and g.epv <= 500 for g in gps)
    # paced to the wall clock: never faster than real time; slower only by what the server booked as slips (a
    # lockstep step waits for this Python client, which on a loaded two-core CI host ran at 0.77 of real time):
    # its books balance, sim_time_s = wall_s - slipped_s, to within MAX_CATCH_UP_S of lag carried at the end plus
    # a few 4 ms steps (0.05 s)
    wall = walls[-1] - walls[0]
    assert span_s / wall <= 1.05, (span_s, wall)
    assert stats["realtime_factor"] <= 1.05
    assert abs(stats["sim_time_s"] - (stats["wall_s"] - stats["slipped_s"])) < 0.05, stats
    # every HIL frame, both ways, is in the run's tlog (pymavlink reads it as MAVProxy's)
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(srv.server.opts.out_dir / "telemetry.tlog"), dialect="common")
    seen: dict[str, int] = {}
    while (m := log.recv_match()) is not None:
        seen[m.get_type()] = seen.get(m.get_type(), 0) + 1
    log.close()
    assert seen.get("HIL_SENSOR", 0) >= 500 and seen.get("HIL_ACTUATOR_CONTROLS", 0) == 500
    assert seen.get("HIL_GPS", 0) >= 20 and seen.get("HIL_STATE_QUATERNION", 0) >= 380
    assert seen.get("COMMAND_LONG") == 1 and seen.get("COMMAND_ACK") == 1 and seen.get("HEARTBEAT", 0) >= 1


@pytest.mark.sitl
def test_sensors_at_rest_match_px4_expectations(make_server):
    """On the ground, level: specific force, gyro, the field vs what PX4 expects at the GPS home, baro vs GPS."""
    srv = make_server()
    c = Px4LikeClient(srv.port(0))
    c.hello()
    acc, gyro, mag_ned, baro_alt, gps_alt = [], [], [], [], []
    for _ in range(400):
        s = c.next_sensor()
        c.actuate(s.time_usec, [0.0] * 4, armed=False)
        if c.last_state is None or c.last_gps is None:
            continue
        q = np.array(c.last_state.attitude_quaternion, dtype=float)
        R = quat_to_dcm(q)  # body FRD -> NED (MAVLink: "from NED to FRD" frame rotation)
        acc.append(R @ np.array([s.xacc, s.yacc, s.zacc]))
        gyro.append([s.xgyro, s.ygyro, s.zgyro])
        if s.fields_updated & PX4_MAG == PX4_MAG:
            mag_ned.append(R @ np.array([s.xmag, s.ymag, s.zmag]))
        if s.fields_updated & PX4_BARO == PX4_BARO:
            baro_alt.append(s.pressure_alt)
            # ISA: abs_pressure (hPa) and the reported pressure altitude describe the same height
            p_isa = 1013.25 * (1.0 - 0.0065 * s.pressure_alt / 288.15) ** 5.255877
            assert s.abs_pressure == pytest.approx(p_isa, rel=1e-4)
            assert 0.0 < s.temperature < 30.0
        gps_alt.append(c.last_gps.alt * 1e-3)
    srv.stop()
    c.close()
    # a vehicle at rest reads minus gravity along down: the specific force (noise ~0.03 m/s^2 averages out)
    np.testing.assert_allclose(np.mean(acc, axis=0), [0.0, 0.0, -G], atol=0.05)
    np.testing.assert_allclose(np.mean(gyro, axis=0), 0.0, atol=2e-3)
    # the field at home against what PX4 expects there (at the GPS position PX4 itself would use)
    lat, lon = c.last_gps.lat * 1e-7, c.last_gps.lon * 1e-7
    assert (lat, lon) == pytest.approx((52.0, 4.37), abs=1e-4)  # free_flight's origin, one vehicle
    b = np.mean(mag_ned, axis=0)
    decl = math.degrees(math.atan2(b[1], b[0]))
    incl = math.degrees(math.atan2(b[2], math.hypot(b[0], b[1])))
    strength = float(np.linalg.norm(b))
    # Tolerances: the mean of 200 magnetometer samples with 0.002 G of white noise per axis is 1.5e-4 G off at
    # one sigma, i.e. 0.04 deg of declination (against a horizontal field of 0.19 G), 0.02 deg of inclination and
    # 0.03 % of strength; four sigma of each.  A declination error is a heading error of the same size in EKF2:
    # the WMM's own field today (0.38 deg from PX4's tables here) fails this
    decl_px4, incl_px4, strength_px4 = PX4_FIELD_AT_HOME
    assert decl == pytest.approx(decl_px4, abs=0.17)
    assert incl == pytest.approx(incl_px4, abs=0.08)
    assert strength == pytest.approx(strength_px4, rel=0.0012)
    # barometer and GNSS agree on the height (EKF2 fuses both); GPS noise is cm-level
    assert np.mean(baro_alt) == pytest.approx(np.mean(gps_alt), abs=0.3)


@pytest.mark.sitl
def test_lockstep_waits_for_every_vehicle(make_server):
    """With two PX4s in lockstep the shared physics waits while either one has not answered."""
    srv = make_server(count=2)
    a, b = Px4LikeClient(srv.port(0), 0), Px4LikeClient(srv.port(1), 1)
    for c in (a, b):
        c.hello()
    # PX4 boots on sensors before it publishes outputs: the server must not wait for a silent client yet
    sa = [a.next_sensor() for _ in range(25)]
    sb = [b.next_sensor() for _ in range(25)]
    assert [s.time_usec for s in sa] == [s.time_usec for s in sb]  # one clock for all vehicles
    # the first lockstep replies; then the server waits for replies to its newest sensor: drain the backlog
    a.actuate(sa[-1].time_usec, [0.0] * 4, armed=False)
    b.actuate(sb[-1].time_usec, [0.0] * 4, armed=False)
    time.sleep(0.3)
    last_a, last_b = a.drain(), b.drain()
    assert last_a.time_usec == last_b.time_usec
    for _ in range(10):
        a.actuate(last_a.time_usec, [0.0] * 4, armed=False)
        b.actuate(last_b.time_usec, [0.0] * 4, armed=False)
        s_a, s_b = a.next_sensor(), b.next_sensor()
        assert s_a.time_usec == s_b.time_usec == last_a.time_usec + 4000
        last_a, last_b = s_a, s_b
    a.actuate(last_a.time_usec, [0.0] * 4, armed=False)
    b.actuate(last_b.time_usec, [0.0] * 4, armed=False)
    s_a, s_b = a.next_sensor(), b.next_sensor()
    a.actuate(s_a.time_usec, [0.0] * 4, armed=False)  # b holds back
    with pytest.raises(TimeoutError):
        a.next_sensor(timeout_s=0.5)  # the clock stands still for a too
    b.actuate(s_b.time_usec, [0.0] * 4, armed=False)
    s2 = a.next_sensor(timeout_s=2.0)
    assert s2.time_usec == s_a.time_usec + 4000  # exactly one step later: nothing was skipped
    stats = srv.stop()
    a.close()
    b.close()
    assert stats["sim_time_s"] > 0


@pytest.mark.sitl
def test_hover_holds_altitude_and_motor_geometry_is_px4s(make_server):
    """Climb with a simple altitude loop, hold at the hover output open loop, then pulse each motor and
    recover PX4's CA_ROTOR positions and moment ratios from the body's angular response."""
    srv = make_server()
    sc = srv.sc
    m, tmax = sc.vehicles.mass_kg, sc.vehicles.max_thrust_N
    J = np.array(sc.vehicles.inertia_kgm2)
    u_h = hover_fraction(sc)
    c = Px4LikeClient(srv.port(0))
    c.hello()

    def step(motors):
        s = c.next_sensor()
        c.actuate(s.time_usec, motors)
        return s

    while c.last_state is None:
        step([0.0] * 4)
    alt0 = c.last_state.alt * 1e-3
    for _ in range(int(4.0 / 0.004)):  # climb to 1.5 m: a = 4 (e) - 4 (v), thrust linear in the output
        st = c.last_state
        e = 1.5 - (st.alt * 1e-3 - alt0)
        a_up = 4.0 * e - 4.0 * (-st.vz * 1e-2)
        step([min(max(m * (G + a_up) / tmax, 0.0), 1.0)] * 4)
    st = c.last_state
    assert st.alt * 1e-3 - alt0 == pytest.approx(1.5, abs=0.05)
    # open loop at the hover output: the rotors carry exactly the weight
    h_start, t_start = st.alt * 1e-3, st.time_usec
    for _ in range(250):
        step([u_h] * 4)
    st = c.last_state
    dt_s = (st.time_usec - t_start) * 1e-6
    assert dt_s > 0.9
    assert abs(st.alt * 1e-3 - h_start) < 0.03 and abs(st.vz) <= 3  # cm/s
    # motor pulses: +delta on motor i for N sensor periods, then the same impulse back to stop the rotation
    delta, n_pulse = 0.05, 20
    impulse_Ns = delta * tmax / 4.0 * n_pulse * 0.004  # linear thrust; the motor lag keeps the integral

    def rates():
        s = c.last_state
        return np.array([s.rollspeed, s.pitchspeed, s.yawspeed], dtype=float)

    for i, (px, py, km) in enumerate(PX4_ROTORS):
        for _ in range(25):
            step([u_h] * 4)
        w0 = rates()
        pulse = [u_h] * 4
        pulse[i] += delta
        for _ in range(n_pulse):
            step(pulse)
        for _ in range(40):  # 160 ms: the motor lag has settled (tau ~ 20 ms)
            step([u_h] * 4)
        dw = rates() - w0
        torque_per_N = J * dw / impulse_Ns  # body torque per newton of rotor i's thrust
        # thrust along body -z at (px, py, 0): torque (-py, px, 0) T; drag torque +km T about body z (PX4 sign)
        np.testing.assert_allclose(torque_per_N, [-py, px, km], rtol=0.06, atol=0.004, err_msg=f"rotor {i}")
        back = [u_h] * 4
        back[i] -= delta
        for _ in range(n_pulse):
            step(back)
    srv.stop()
    c.close()


@pytest.mark.sitl
def test_towing_scenario_rests_on_the_ground_until_px4_flies(make_server):
    """The flyable towing scenario as PX4 runs it: landed vehicles, a light (2 kg) payload resting on the ground
    at the 2 ms physics step, every PX4 disarmed. Nothing may move: the payload's ground contact has to stay
    stable for this payload too (its contact forces scale with its mass)."""
    sc = load_scenario("ch5_three_leaders_6dof", ["scenario.start=ground"])
    srv = make_server(sc=sc)
    n = sc.agents.n_agents
    clients = [Px4LikeClient(srv.port(i), i) for i in range(n)]
    for c in clients:
        c.hello()
    for _ in range(int(4.0 / 0.004)):  # 4 s of PX4 time
        for c in clients:
            s = c.next_sensor()
            c.actuate(s.time_usec, [0.0] * 4, armed=False)
    srv.stop()
    for c in clients:
        c.close()
    truth = srv.server.truth.rows
    settled = np.array(truth["t_s"]) >= 0.5  # after the first contact (it starts touching, at z = 0)
    x = np.array(truth["payload"])[settled]
    assert np.all(np.isfinite(x))
    assert np.abs(x[:, 4:7]).max() < 0.01  # the CoG stays where it rests (m)
    assert np.abs(x[:, 10:13]).max() < 0.01 and np.abs(x[:, 7:10]).max() < 0.01  # at rest
    assert np.array(truth["tension"])[settled].max() == 0.0  # the cables stay slack
    v = np.array(truth["vehicle_pos"])[settled]
    assert np.abs(v - v[0]).max() < 0.01  # and the vehicles stay landed


@pytest.mark.sitl
def test_bad_packets_and_disconnects_do_not_stop_the_server(make_server):
    srv = make_server(lockstep_timeout_s=0.2)
    c = Px4LikeClient(srv.port(0))
    c.hello()
    s = c.next_sensor()
    c.actuate(s.time_usec, [0.0] * 4, armed=False)
    good = c.mav.hil_actuator_controls_encode(s.time_usec, [0.0] * 16, 1, 1).pack(c.mav)
    c.sock.sendall(b"\x00\xffgarbage\xfd\x10" + good[:-2] + bytes([good[-2] ^ 0xFF, good[-1]]))  # junk, bad CRC
    s = c.next_sensor()
    c.actuate(s.time_usec, [0.0] * 4, armed=False)
    c.next_sensor()  # still served
    c.close()  # PX4 dies
    time.sleep(0.3)
    c2 = Px4LikeClient(srv.port(0))  # ... and a new instance connects
    c2.hello()
    s = c2.next_sensor()
    c2.actuate(s.time_usec, [0.0] * 4, armed=False)
    assert c2.next_sensor().time_usec > s.time_usec
    srv.stop()
    c2.close()
    counters = srv.server.hil.links[0].counters
    assert counters["bad_packets"] >= 1
    assert counters["disconnects"] == 1 and counters["connects"] == 2


# --- towline run --autopilot px4: the build check, the instances' start-up, the parameters ---------------------

REPO = Path(__file__).resolve().parents[1]


def fake_build(root: Path, tag: str | None = "v1.16.0", airframe: bool = True) -> Path:
    """The files of a PX4 SITL build directory that Towline looks at (no real PX4 here)."""
    (root / "bin").mkdir(parents=True)
    px4 = root / "bin" / "px4"
    px4.write_text("#!/bin/sh\nexit 0\n")
    px4.chmod(0o755)
    posix = root / "etc" / "init.d-posix"
    (posix / "airframes").mkdir(parents=True)
    (posix / "rcS").write_text("#!/bin/sh\n")
    if airframe:
        (posix / "airframes" / "10016_none_iris").write_text("#!/bin/sh\n")
    if tag is not None:
        (root / "src" / "lib" / "version").mkdir(parents=True)
        (root / "src" / "lib" / "version" / "build_git_version.h").write_text(
            f'#define PX4_GIT_VERSION_STR "0123abcd"\n#define PX4_GIT_TAG_STR "{tag}"\n'
        )
    return root


def _cli(args: list[str], cwd: Path):
    import os
    import subprocess
    import sys

    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("TOWLINE_PX4_BUILD", None)  # CI points it at the shared build; "no-option" tests the missing --px4
    return subprocess.run([sys.executable, "-m", "mission.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=60, env=env)  # fmt: skip


@pytest.mark.parametrize(
    "case, expect",
    [
        ("no-option", "--px4: PX4_BUILD_DIR: required"),
        ("missing-dir", "no such directory"),
        ("no-binary", "no executable bin/px4"),
        ("no-airframe", "none_iris airframe"),
        ("wrong-version", "PX4 v1.14.3: Towline's PX4 mode needs v1.16.x"),
    ],
)
@pytest.mark.sitl
def test_run_px4_refuses_a_missing_or_wrong_build(case, expect, tmp_path):
    build = tmp_path / "build"
    if case == "no-binary":
        build.mkdir()
    elif case == "no-airframe":
        fake_build(build, airframe=False)
    elif case == "wrong-version":
        fake_build(build, tag="v1.14.3")
    args = ["run", "ch5_three_leaders_6dof", "--autopilot", "px4", "--out", str(tmp_path / "out")]
    if case != "no-option":
        args += ["--px4", str(build)]
    proc = _cli(args, tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("towline: error: ") and expect in lines[0], proc.stderr
    assert not (tmp_path / "out").exists()  # nothing started


def test_build_check_accepts_v1_16(tmp_path):
    from mission.px4_sitl import check_build, instance_command

    b = check_build(fake_build(tmp_path / "build", tag="v1.16.1"))
    assert b.version == "v1.16.1" and b.binary.name == "px4"
    cmd = instance_command(b, tmp_path / "out", 3)
    px4 = cmd[cmd.index("--") + 1 :]  # behind the private-/tmp launcher (mission.px4_private_tmp)
    assert cmd[1:3] == ["-m", "mission.px4_private_tmp"]
    out = tmp_path / "out" / "px4"
    assert px4 == [str(out / "bin" / "px4"), "-d", "-i", "3", "-w", str(out / "3"), str(b.etc)]


@pytest.mark.sitl
def test_rc_wrapper_gives_high_instances_their_own_offboard_port(tmp_path):
    """PX4's rcS runs `. px4-rc.mavlink` with etc/init.d-posix appended to PATH: our wrapper, first on PATH, runs
    PX4's own script and adds a link to 14700+i for instances above 9 (DESIGN.md's port plan)."""
    import os
    import subprocess

    from mission.px4_sitl import instance_env, prepare_instances

    work = tmp_path / "work"
    (work / "etc" / "init.d-posix").mkdir(parents=True)
    calls = tmp_path / "calls.txt"
    # stand-ins: PX4's own px4-rc.mavlink and its `mavlink` command, recording what they were asked
    (work / "etc" / "init.d-posix" / "px4-rc.mavlink").write_text(f'echo "stock $px4_instance" >> {calls}\n')
    bindir = tmp_path / "bin"
    bindir.mkdir()
    (bindir / "mavlink").write_text(f'#!/bin/sh\necho "mavlink $*" >> {calls}\n')
    (bindir / "mavlink").chmod(0o755)
    rc = prepare_instances(tmp_path / "out", 1)
    env = instance_env(rc, {"PATH": f"{bindir}{os.pathsep}{os.environ['PATH']}"})
    assert env["PX4_SIM_MODEL"] == "none_iris"
    for inst in (3, 12):
        script = f'px4_instance={inst}; PATH="$PATH:etc/init.d-posix"; . px4-rc.mavlink'  # as rcS does
        subprocess.run(["/bin/sh", "-c", script], cwd=work, env=env, check=True, timeout=10)
    lines = calls.read_text().splitlines()
    assert lines[0] == "stock 3"
    assert lines[1] == "stock 12"
    assert lines[2] == "mavlink start -x -u 14892 -r 4000000 -f -m onboard -o 14712"
    assert len(lines) == 3


class FakePx4Params(threading.Thread):
    """PX4's parameter protocol from the MAVLink spec, bytewise (PX4's encoding): heartbeats to the client's port,
    PARAM_SET answered by PARAM_VALUE; drops the first PARAM_SET of ``drop_first`` and clamps ``clamp``."""

    def __init__(self, client_port: int, sysid: int, drop_first: str, clamp: dict):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((HOST, 0))
        self.sock.settimeout(0.05)
        self.dest = (HOST, client_port)
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.parser = mavlink2.MAVLink(None)
        self.values: dict[str, bytes] = {}
        self.drop_first, self.clamp, self.sets = drop_first, clamp, []
        self.halt = threading.Event()

    def tx(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.dest)
        self.mav.seq = (self.mav.seq + 1) % 256

    def run(self) -> None:
        last_hb = 0.0
        while not self.halt.is_set():
            if time.monotonic() - last_hb > 0.2:
                self.tx(self.mav.heartbeat_encode(2, 12, 0, 0, 0))
                last_hb = time.monotonic()
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            for m in self.parser.parse_buffer(data) or []:
                if m.get_type() != "PARAM_SET" or m.target_system != self.mav.srcSystem:
                    continue
                name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
                self.sets.append(name)
                if name == self.drop_first and self.sets.count(name) == 1:
                    continue  # lost on the way
                raw = struct.pack("<f", m.param_value)
                if name in self.clamp:
                    raw = struct.pack("<f", self.clamp[name])
                self.values[name] = raw
                value = struct.unpack("<f", raw)[0]
                self.tx(self.mav.param_value_encode(name.encode(), value, m.param_type, 1, 0))


@pytest.mark.sitl
def test_parameters_are_set_and_confirmed(tmp_path):
    from mission.px4_sitl import INT32, REAL32, Px4SetupError, mission_params, set_parameters

    sc = load_scenario("ch5_three_leaders_6dof", ["scenario.start=ground"])
    params = mission_params(sc)
    assert params["MPC_USE_HTE"] == (0, INT32)
    assert params["MPC_THR_HOVER"][0] == pytest.approx(1.0 * 9.81 / 30.0)  # m g / max thrust: linear rotors
    assert params["MPC_TILTMAX_AIR"] == (45.0, REAL32)
    port = free_udp_port()
    fake = FakePx4Params(port, sysid=3, drop_first="COM_OBL_RC_ACT", clamp={})
    fake.start()
    try:
        got = set_parameters(port, 3, params, heartbeat_timeout_s=10.0, reply_timeout_s=0.3)
    finally:
        fake.halt.set()
        fake.join(2.0)
    assert got == {k: pytest.approx(v) for k, (v, _) in params.items()}
    assert fake.sets.count("COM_OBL_RC_ACT") == 2  # retried after the lost one
    # integers travel bytewise (PX4's MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE): 5 is the int32 5, not 5.0f
    assert struct.unpack("<i", fake.values["COM_OBL_RC_ACT"])[0] == 5
    assert struct.unpack("<f", fake.values["MPC_TILTMAX_AIR"])[0] == 45.0
    # a parameter PX4 clamps is an error naming it
    port = free_udp_port()
    fake = FakePx4Params(port, sysid=1, drop_first="", clamp={"MPC_TILTMAX_AIR": 35.0})
    fake.start()
    try:
        with pytest.raises(Px4SetupError, match="MPC_TILTMAX_AIR stays 35"):
            set_parameters(port, 1, params, heartbeat_timeout_s=10.0, tries=2, reply_timeout_s=0.3)
    finally:
        fake.halt.set()
        fake.join(2.0)


@pytest.mark.parametrize(
    "extra, expect",
    [
        (["--vehicle", "point"], "vehicles.model: PX4 flies rotors"),
        (["--set", "scenario.start=airborne"], "scenario.start: PX4 boots disarmed on the ground"),
    ],
)
@pytest.mark.sitl
def test_sim_px4_refuses_what_px4_cannot_fly(extra, expect, tmp_path):
    # refused while building the server, before any socket is opened
    proc = _cli(["sim", "free_flight", "--autopilot", "px4", "--out", str(tmp_path / "out"), *extra], tmp_path)
    assert proc.returncode == 2, proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("towline: error: ")]
    assert len(errors) == 1 and expect in errors[0] and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.splitlines()[-1] == errors[0]  # (after the no---key warning)


@pytest.mark.sitl
def test_run_px4_refuses_the_winch_leader_with_the_reason(tmp_path):
    """The chapter 6 winch leader commands torques and tensions over SET_ACTUATOR_CONTROL_TARGET, which PX4 v1.14
    removed: refused before anything starts, with the reason and where to read on, not a server dying later."""
    build = fake_build(tmp_path / "build")
    proc = _cli(["run", "ch6_single_leader", "--autopilot", "px4", "--px4", str(build), "--out", str(tmp_path / "out")],
                tmp_path)  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    line = proc.stderr.strip()
    assert "\n" not in line and "agents.leader_kind" in line and "SET_ACTUATOR_CONTROL_TARGET" in line, line
    assert not (tmp_path / "out").exists()
