"""The embedded autopilot's navigator and mission protocol at the MAVLink level (issue 19): real pymavlink on
loopback UDP, the autopilot and a point vehicle in lockstep (``sitl_helpers.LockstepSim``, sim time).

Independent answers: PX4's return-altitude table (RTL::computeReturnAltitude worked by hand for PX4's multicopter
parameters), the MAVLink mission protocol's message sequence, the waypoints' own coordinates, ``git rev-parse`` for
the firmware hash, the host clock for SYSTEM_TIME, g for the resting accelerometer.
"""

from __future__ import annotations

import math
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from sitl_helpers import HOST, LockstepSim, MavClient, find_free_instances, free_udp_port, make_autopilot, make_vehicle

from sim_bridge.autopilot import OFFBOARD_LOCAL_BASE, ned_to_geodetic, offboard_remote_port
from sim_bridge.autopilot.navigator import return_height

R = mavlink
ACCEPTED, TEMP_REJECTED = R.MAV_RESULT_ACCEPTED, R.MAV_RESULT_TEMPORARILY_REJECTED
NAN = float("nan")
DT = 0.004  # the control period (250 Hz): the point vehicle integrates exactly enough at it, 4x faster than 1 ms


@pytest.fixture
def sim_factory():
    made: list[LockstepSim] = []

    def factory(**kw):
        inst = find_free_instances(1, start=120)
        veh = make_vehicle((0.0, 0.0, 0.0))
        kw.setdefault("gcs_remote_port", free_udp_port())
        ap = make_autopilot(inst, veh, **kw)
        sim = LockstepSim([(ap, veh)], dt_s=DT)
        client = MavClient(bind_port=offboard_remote_port(inst), dest=(HOST, OFFBOARD_LOCAL_BASE + inst))
        sim.clients.append(client)
        made.append(sim)
        sim.advance(0.1)
        return sim, client

    yield factory
    for s in made:
        s.close()


def command(sim, client, cmd, *params):
    client.command_long(sim.ap.sysid, cmd, *params)
    ack = sim.wait_for(client, "COMMAND_ACK", lambda m: m.command == cmd, timeout_s=0.5)
    return None if ack is None else ack.result


def run_until(sim, pred, timeout_s, what, record=None):
    t_end = sim.t + timeout_s
    while not pred():
        assert sim.t < t_end, f"timed out: {what}"
        sim.advance(0.02)
        if record is not None:
            s = sim.vehicle.state()
            record.append((sim.t, s.position_m.copy(), s.velocity_m_s.copy(), sim.ap.nav_state))


def item(sysid, seq, n, e, rel_alt, cmd=R.MAV_CMD_NAV_WAYPOINT, params=(0.0, 0.0, 0.0, NAN), mtype=0, ap=None):
    lat, lon, _ = ned_to_geodetic(*ap.origin, (n, e, 0.0))
    frame = R.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    return R.MAVLink_mission_item_int_message(sysid, 1, seq, frame, cmd, 0, 1, *params, int(round(lat * 1e7)),
                                              int(round(lon * 1e7)), rel_alt, mtype)  # fmt: skip


def upload(sim, client, items, mtype=0):
    """The MAVLink mission upload as a GCS runs it; returns the MISSION_ACK's result and the sequence asked for."""
    ap = sim.ap
    client.take("MISSION_ACK")
    client.send(R.MAVLink_mission_count_message(ap.sysid, 1, len(items), mtype))
    asked = []
    while True:
        req = sim.wait_for(client, "MISSION_REQUEST_INT", timeout_s=0.1)
        ack = client.take("MISSION_ACK")
        if ack:
            return ack[-1].type, asked
        if req is None:
            ack = sim.wait_for(client, "MISSION_ACK", timeout_s=0.5)
            return (None if ack is None else ack.type), asked
        asked.append(req.seq)
        client.send(items[req.seq])


def download(sim, client, mtype=0):
    ap = sim.ap
    client.send(R.MAVLink_mission_request_list_message(ap.sysid, 1, mtype))
    cnt = sim.wait_for(client, "MISSION_COUNT", timeout_s=0.5)
    out = []
    for seq in range(cnt.count):
        client.send(R.MAVLink_mission_request_int_message(ap.sysid, 1, seq, mtype))
        out.append(sim.wait_for(client, "MISSION_ITEM_INT", lambda m, s=seq: m.seq == s, timeout_s=0.5))
    client.send(R.MAVLink_mission_ack_message(ap.sysid, 1, R.MAV_MISSION_ACCEPTED, mtype))
    return cnt.count, out


def take_off(sim, client, alt_m):
    ap = sim.ap
    assert command(sim, client, R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    assert command(sim, client, R.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, ap.origin[2] + alt_m) == ACCEPTED
    run_until(sim, lambda: ap.nav_state == "AUTO_LOITER" and abs(sim.vehicle.velocity_m_s[2]) < 0.05, 30, "takeoff")


# ----------------------------------------------------------------------------- PX4's return altitude
def test_return_height_is_px4s_cone():
    # RTL::computeReturnAltitude worked by hand: RTL_RETURN_ALT 30, NAV_ACC_RAD 2, RTL_MIN_DIST 15, cone 45 deg
    P = {"RTL_RETURN_ALT": 30.0, "NAV_ACC_RAD": 2.0, "RTL_MIN_DIST": 15.0, "RTL_CONE_ANG": 45.0}
    assert return_height(10.0, 2.0, P) == pytest.approx(10.0)  # in the cone: d / tan 45
    assert return_height(3.0, 1.0, P) == pytest.approx(4.0)  # at least twice the acceptance radius
    assert return_height(1.5, 0.5, P) == pytest.approx(3.0)  # inside the acceptance radius: 2 d
    assert return_height(20.0, 5.0, P) == pytest.approx(30.0)  # beyond RTL_MIN_DIST: RTL_RETURN_ALT
    assert return_height(300.0, 50.0, P) == pytest.approx(50.0)  # never down first
    assert return_height(10.0, 2.0, {**P, "RTL_CONE_ANG": 0.0}) == pytest.approx(30.0)  # no cone
    assert return_height(12.0, 2.0, {**P, "RTL_CONE_ANG": 30.0}) == pytest.approx(12.0 / math.tan(math.radians(30)))


# ----------------------------------------------------------------------------- the protocol
def test_mission_protocol_upload_download_clear_and_acks(sim_factory):
    sim, client = sim_factory()
    ap = sim.ap
    items = [item(ap.sysid, k, 10.0 * k, 0.0, 5.0, ap=ap) for k in range(3)]
    result, asked = upload(sim, client, items)
    assert result == R.MAV_MISSION_ACCEPTED and asked == [0, 1, 2]
    n, got = download(sim, client)
    assert n == 3 and [(m.seq, m.x, m.y, m.z, m.command) for m in got] == [
        (m.seq, m.x, m.y, m.z, m.command) for m in items
    ]
    # an item out of order is answered with a request for the one wanted (PX4), then the transfer goes on
    client.send(R.MAVLink_mission_count_message(ap.sysid, 1, 2, 0))
    assert sim.wait_for(client, "MISSION_REQUEST_INT", timeout_s=0.2).seq == 0
    client.send(items[1])
    assert sim.wait_for(client, "MISSION_REQUEST_INT", timeout_s=0.2).seq == 0
    # a sender that goes silent: re-asked every 0.25 s, 5 times, then cancelled; the old plan is kept
    reqs = []
    t0 = sim.t
    ack = None
    while ack is None and sim.t - t0 < 3.0:
        sim.advance(0.05)
        reqs += client.take("MISSION_REQUEST_INT")
        ack = (client.take("MISSION_ACK") or [None])[-1]
    assert ack is not None and ack.type == R.MAV_MISSION_OPERATION_CANCELLED and len(reqs) == 5
    assert len(ap.plan()) == 3
    # geofence: a polygon of 4 inclusion vertices and a circle; a waypoint is not a fence item
    fence = [item(ap.sysid, k, n_, e_, 0.0, R.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, (4, 0, 0, 0), 1, ap)
             for k, (n_, e_) in enumerate([(-50, -50), (-50, 50), (50, 50), (50, -50)])]  # fmt: skip
    assert upload(sim, client, fence, 1)[0] == R.MAV_MISSION_ACCEPTED
    bad = [item(ap.sysid, 0, 0, 0, 5.0, mtype=1, ap=ap)]
    assert upload(sim, client, bad, 1)[0] == R.MAV_MISSION_UNSUPPORTED
    rally = [item(ap.sysid, 0, 30.0, 0.0, 10.0, R.MAV_CMD_NAV_RALLY_POINT, mtype=2, ap=ap)]
    assert upload(sim, client, rally, 2)[0] == R.MAV_MISSION_ACCEPTED
    assert [download(sim, client, t)[0] for t in (0, 1, 2)] == [3, 4, 1]
    # set current, clear one type, clear all
    client.send(R.MAVLink_mission_set_current_message(ap.sysid, 1, 2))
    assert sim.wait_for(client, "MISSION_CURRENT", lambda m: m.seq == 2, timeout_s=0.3) is not None
    client.send(R.MAVLink_mission_clear_all_message(ap.sysid, 1, 2))
    assert sim.wait_for(client, "MISSION_ACK", timeout_s=0.3).type == R.MAV_MISSION_ACCEPTED
    assert [download(sim, client, t)[0] for t in (0, 1, 2)] == [3, 4, 0]
    client.send(R.MAVLink_mission_clear_all_message(ap.sysid, 1, R.MAV_MISSION_TYPE_ALL))
    assert sim.wait_for(client, "MISSION_ACK", timeout_s=0.3).type == R.MAV_MISSION_ACCEPTED
    assert [download(sim, client, t)[0] for t in (0, 1, 2)] == [0, 0, 0]
    # the empty mission cannot be flown (PX4: no valid mission): disarmed, Mission is taken and the arming refused
    assert command(sim, client, R.MAV_CMD_DO_SET_MODE, 1, 4, 4) == ACCEPTED
    assert command(sim, client, R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == TEMP_REJECTED and not ap.armed
    assert command(sim, client, R.MAV_CMD_DO_SET_MODE, 1, 4, 3) == ACCEPTED
    # log listing with no logs: one LOG_ENTRY, num_logs 0 (PX4's answer)
    client.send(R.MAVLink_log_request_list_message(ap.sysid, 1, 0, 0xFFFF))
    entry = sim.wait_for(client, "LOG_ENTRY", timeout_s=0.3)
    assert entry is not None and entry.num_logs == 0


# ----------------------------------------------------------------------------- flying a mission
def test_mission_flies_the_waypoints_in_order(sim_factory):
    sim, client = sim_factory()
    ap = sim.ap
    wps = [(20.0, 0.0, 10.0), (20.0, 20.0, 10.0), (0.0, 20.0, 10.0)]
    items = [
        item(ap.sysid, 0, *wps[0], ap=ap),
        item(ap.sysid, 1, 0, 0, 0, R.MAV_CMD_DO_CHANGE_SPEED, (1, 2.0, -1, 0), ap=ap),
        item(ap.sysid, 2, *wps[1], ap=ap),
        item(ap.sysid, 3, 0, 0, 0, R.MAV_CMD_IMAGE_START_CAPTURE, (0, 0, 1, 0), ap=ap),  # no camera: passed over
        item(ap.sysid, 4, *wps[2], params=(0.0, 1.0, 0.0, NAN), ap=ap),  # acceptance radius 1 m
    ]
    assert upload(sim, client, items)[0] == R.MAV_MISSION_ACCEPTED
    assert command(sim, client, R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    assert command(sim, client, R.MAV_CMD_DO_SET_MODE, 1, 4, 4) == ACCEPTED
    rec, reached = [], []

    def done():
        for m in client.take("MISSION_ITEM_REACHED"):
            s = sim.vehicle.state()
            reached.append((m.seq, s.position_m.copy()))
        return reached and reached[-1][0] == 4

    run_until(sim, done, 90.0, "mission done", rec)
    assert [r[0] for r in reached] == [0, 1, 2, 3, 4]
    for seq, wp, acc in ((0, wps[0], 2.0), (2, wps[1], 2.0), (4, wps[2], 1.0)):
        p = dict(reached)[seq]
        assert np.hypot(p[0] - wp[0], p[1] - wp[1]) < acc + 0.1, (seq, p)  # one 20 ms sample of travel late at most
        assert abs(-p[2] - wp[2]) < ap.param("NAV_MC_ALT_RAD") + 0.05, (seq, p)
    t, p, v = (np.array([r[k] for r in rec]) for k in range(3))
    climb = -p[:, 2] < 9.0
    assert np.max(np.hypot(p[climb, 0], p[climb, 1])) < 0.3  # implicit takeoff: straight up first
    t_r0 = next(r[0] for r in rec if np.hypot(r[1][0] - wps[0][0], r[1][1]) < 2.0)
    leg1 = t < t_r0
    leg2 = (p[:, 1] > 3.0) & (p[:, 1] < 17.0) & (p[:, 0] > 15.0)
    assert 4.8 < np.max(np.hypot(v[leg1, 0], v[leg1, 1])) < 5.2  # MPC_XY_CRUISE 5 m/s (velocity loop overshoot)
    assert 1.9 < np.max(np.hypot(v[leg2, 0], v[leg2, 1])) < 2.15  # DO_CHANGE_SPEED 2 m/s
    cur = sim.wait_for(client, "MISSION_CURRENT", timeout_s=1.5)
    assert cur.mission_state == R.MISSION_STATE_COMPLETE and ap.nav_state == "AUTO_MISSION"
    sim.advance(3.0)
    s = sim.vehicle.state()
    assert np.linalg.norm(s.position_m - np.array([0.0, 20.0, -10.0])) < 1.1  # holds at the last waypoint


# ----------------------------------------------------------------------------- Return
def test_return_climbs_flies_home_and_lands_as_px4(sim_factory):
    sim, client = sim_factory()
    ap = sim.ap
    take_off(sim, client, 5.0)
    lat, lon, _ = ned_to_geodetic(*ap.origin, (30.0, 0.0, 0.0))
    assert command(sim, client, R.MAV_CMD_DO_REPOSITION, -1, 1, 0, NAN, lat, lon, ap.origin[2] + 5.0) == ACCEPTED
    run_until(sim, lambda: np.linalg.norm(sim.vehicle.velocity_m_s) < 0.05 and sim.t > 12, 40, "at 30 m N")
    assert command(sim, client, R.MAV_CMD_NAV_RETURN_TO_LAUNCH) == ACCEPTED
    assert ap.nav_state == "AUTO_RTL"
    start = sim.vehicle.position_m.copy()
    rec = []
    run_until(sim, lambda: not ap.armed, 120, "landed and disarmed", rec)
    t, p, v = (np.array([r[k] for r in rec]) for k in range(3))
    h = -p[:, 2]
    h_ret = return_height(30.0, 5.0, ap.params)  # 30 m N of home, beyond RTL_MIN_DIST: RTL_RETURN_ALT
    assert h_ret == ap.param("RTL_RETURN_ALT") == 30.0
    assert h_ret - ap.param("NAV_MC_ALT_RAD") < h.max() < h_ret + 0.3
    low = h < h_ret - ap.param("NAV_MC_ALT_RAD") - 0.1
    first_high = np.argmax(~low)
    assert np.max(np.hypot(*(p[:first_high, :2] - start[:2]).T)) < 0.1  # climbed in place
    assert np.hypot(*p[-1, :2]) < 0.2 and h[-1] < 0.05  # down at home
    desc = v[:, 2] > 0.05
    fast = desc & (h > ap.param("MPC_LAND_ALT1") + 1.0) & (h < h_ret - 3.0)
    slow = desc & (h < ap.param("MPC_LAND_ALT2") - 0.5) & (h > 0.5)
    assert abs(np.median(v[fast, 2]) - ap.param("MPC_Z_V_AUTO_DN")) < 0.05  # PX4's descent above MPC_LAND_ALT1
    assert abs(np.median(v[slow, 2]) - ap.param("MPC_LAND_SPEED")) < 0.05  # and below MPC_LAND_ALT2
    assert ap.nav_state == "AUTO_LOITER"


# ----------------------------------------------------------------------------- geofence, orbit
def test_altitude_geofence_stops_an_attitude_climb(sim_factory):
    sim, client = sim_factory(params={"GF_MAX_VER_DIST": 15.0})
    ap = sim.ap
    take_off(sim, client, 2.5)
    sp = R.MAVLink_set_attitude_target_message(0, ap.sysid, 1, 7, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.6)
    for _ in range(10):
        client.send(sp)
        sim.advance(0.02)
    assert command(sim, client, R.MAV_CMD_DO_SET_MODE, 1, 6, 0) == ACCEPTED
    v_breach, h_max = None, 0.0
    t_end = sim.t + 30.0
    while sim.t < t_end:
        client.send(sp)  # 60 % thrust on a vehicle that hovers at 50 %: it climbs at 0.2 g
        sim.advance(0.02)
        h_max = max(h_max, -sim.vehicle.position_m[2])
        if v_breach is None and ap.nav_state == "AUTO_LOITER":
            v_breach = -sim.vehicle.velocity_m_s[2]
    assert v_breach is not None and ap.geofence_breaches == 1
    # the Hold brakes the climb at MPC_ACC_DOWN_MAX from the breach speed (one 20 ms sample of climb on top)
    assert h_max < 15.0 + v_breach**2 / (2 * ap.param("MPC_ACC_DOWN_MAX")) + v_breach * 0.02 + 0.5
    assert abs(sim.vehicle.velocity_m_s[2]) < 0.05 and -sim.vehicle.position_m[2] < 16.0


def test_orbit_circles_at_the_commanded_radius_and_speed(sim_factory):
    sim, client = sim_factory()
    ap = sim.ap
    take_off(sim, client, 10.0)
    c = sim.vehicle.position_m.copy()
    assert command(sim, client, R.MAV_CMD_DO_ORBIT, 8.0, 2.0, 0, NAN, NAN, NAN, NAN) == ACCEPTED
    assert ap.nav_state == "ORBIT"
    sim.advance(15.0)
    rec = []
    run_until(sim, lambda: False if len(rec) < 500 else True, 20, "10 s of orbit", rec)
    p, v = np.array([r[1] for r in rec]), np.array([r[2] for r in rec])
    r = np.hypot(p[:, 0] - c[0], p[:, 1] - c[1])
    assert abs(r.mean() - 8.0) < 0.2 and np.ptp(r) < 0.4  # radius held within the velocity loop's lag
    assert abs(np.hypot(v[:, 0], v[:, 1]).mean() - 2.0) < 0.1
    assert np.max(np.abs(p[:, 2] - c[2])) < 0.1
    ang = np.unwrap(np.arctan2(p[:, 1] - c[1], p[:, 0] - c[0]))
    assert ang[-1] > ang[0]  # positive velocity: clockwise seen from above (north to east)


def test_orbit_execution_status_while_orbiting(sim_factory):
    """PX4's ORBIT_EXECUTION_STATUS (FlightTaskOrbit::sendTelemetry, 5 Hz on an onboard link): only while the
    orbit runs; the radius signed as the velocity, frame 0 (global), the centre in 1e7 deg, the altitude AMSL.
    (PX4 v1.16 SITL measured on its GCS link during MAVSDK's do_orbit at +2 m/s: 2.00 Hz for the 20 s of the
    orbit only, radius +10.0, frame 0, the centre's lat/lon, z 490.5 m AMSL, time_usec its boot time.)"""
    sim, client = sim_factory()
    ap = sim.ap
    take_off(sim, client, 10.0)
    assert client.take("ORBIT_EXECUTION_STATUS") == []  # no orbit yet
    c = sim.vehicle.position_m.copy()
    assert command(sim, client, R.MAV_CMD_DO_ORBIT, 8.0, -2.0, 0, NAN, NAN, NAN, NAN) == ACCEPTED
    client.take("ORBIT_EXECUTION_STATUS")
    sim.advance(2.0)
    got = client.take("ORBIT_EXECUTION_STATUS")
    assert 9 <= len(got) <= 11  # 5 Hz over 2 s, give or take the phase of the first
    lat, lon, alt = ap.geodetic(c)
    m = got[-1]
    assert m.radius == pytest.approx(-8.0) and m.frame == R.MAV_FRAME_GLOBAL  # counter-clockwise: negative
    assert (m.x, m.y) == (round(lat * 1e7), round(lon * 1e7)) and m.z == pytest.approx(alt, abs=1e-3)
    assert 0 < got[-1].time_usec - got[0].time_usec <= 2_000_000
    assert command(sim, client, R.MAV_CMD_DO_SET_MODE, 1, 4, 3) == ACCEPTED  # Hold
    client.take("ORBIT_EXECUTION_STATUS")
    sim.advance(1.0)
    assert client.take("ORBIT_EXECUTION_STATUS") == []


# ----------------------------------------------------------------------------- the rest of the surface
def test_version_time_flight_information_and_imu_rate(sim_factory):
    sim, client = sim_factory()
    assert command(sim, client, R.MAV_CMD_REQUEST_MESSAGE, R.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == ACCEPTED
    av = client.take("AUTOPILOT_VERSION")[-1]
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True)
    assert bytes(av.flight_custom_version).hex() == head.stdout.strip()[:16]
    assert av.flight_sw_version >> 8 == (1 << 16) | (16 << 8) | 0  # 1.16.0
    caps = R.MAV_PROTOCOL_CAPABILITY_MISSION_INT | R.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    assert av.capabilities & caps == caps and not av.capabilities & R.MAV_PROTOCOL_CAPABILITY_FTP
    client.take("SYSTEM_TIME")
    sim.advance(2.05)
    st = client.take("SYSTEM_TIME")
    assert len(st) in (2, 3) and abs(st[-1].time_unix_usec * 1e-6 - time.time()) < 2.0
    assert command(sim, client, R.MAV_CMD_REQUEST_MESSAGE, R.MAVLINK_MSG_ID_FLIGHT_INFORMATION) == ACCEPTED
    assert client.take("FLIGHT_INFORMATION")[-1].arming_time_utc == 0  # never armed yet
    t_arm = time.time()
    assert command(sim, client, R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    assert command(sim, client, R.MAV_CMD_REQUEST_MESSAGE, R.MAVLINK_MSG_ID_FLIGHT_INFORMATION) == ACCEPTED
    assert abs(client.take("FLIGHT_INFORMATION")[-1].arming_time_utc * 1e-6 - t_arm) < 1.0
    # MAVSDK's set_rate_imu: HIGHRES_IMU at 50 Hz; at rest the accelerometer reads -g on body z
    assert command(sim, client, R.MAV_CMD_SET_MESSAGE_INTERVAL, R.MAVLINK_MSG_ID_HIGHRES_IMU, 20000) == ACCEPTED
    client.take("HIGHRES_IMU")
    sim.advance(2.0)
    imu = client.take("HIGHRES_IMU")
    assert 98 <= len(imu) <= 102
    assert abs(imu[-1].zacc + 9.80665) < 0.05 and abs(imu[-1].xacc) < 0.05
