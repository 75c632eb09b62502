"""Issue 15, the embedded autopilot under hostile but well-formed traffic: real UDP on 127.0.0.1, real
pymavlink frames, the autopilot and a point vehicle in lockstep (``sitl_helpers.LockstepSim``).

* class 1: finite but absurd setpoints are refused and counted (``out_of_range``), every integrator is
  clamped, and a vehicle that was sent one keeps flying what the good setpoints say;
* class 2: a poll's work is bounded in bytes (datagrams beyond PX4's 1600-byte buffer dropped whole, a byte
  budget per link) and parameter lists are rate-limited per source and per link;
* class 3: only an address that sent a valid frame becomes a peer, and peers are capped.
"""

from __future__ import annotations

import math
import socket

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink
from sitl_helpers import HOST, LockstepSim, MavClient, find_free_instances, make_autopilot, make_vehicle

import sim_bridge.autopilot.link as autopilot_link
from sim_bridge.autopilot import (
    MASK_VELOCITY,
    MAX_DATAGRAM_BYTES,
    MAX_PEERS,
    MAX_SETPOINT_DISTANCE_M,
    MAX_SETPOINT_RATE_RAD_S,
    MAX_SETPOINT_SPEED_M_S,
    OFFBOARD_LOCAL_BASE,
    PARAM_LIST_INTERVAL_S,
    PARAM_LISTS_PER_INTERVAL,
    PARAM_SPECS,
    POLL_MAX_BYTES,
    SETPOINT_THRUST_MARGIN,
    offboard_remote_port,
)
from sim_bridge.autopilot.position_control import pv_control_kernel
from sim_bridge.vehicles import GRAVITY_M_S2
from towline.mavlink_signing import decode_datagram

R = mavlink
SLOW_OK = [HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
N_PARAMS = len(PARAM_SPECS)


@pytest.fixture
def sim():
    """An armed point vehicle hovering 5 m up behind its autopilot, a client on its offboard port."""
    inst = find_free_instances(1, start=120)
    veh = make_vehicle((0.0, 0.0, -5.0))
    gcs = _gcs_end()
    ap = make_autopilot(inst, veh, start_armed=True, gcs_remote_port=gcs.getsockname()[1])
    s = LockstepSim([(ap, veh)])
    client = MavClient(bind_port=offboard_remote_port(inst), dest=(HOST, OFFBOARD_LOCAL_BASE + inst))
    s.clients.append(client)
    s.advance(0.05)
    yield s, client
    s.close()
    gcs.close()


def _gcs_end() -> socket.socket:
    """The far end of the autopilot's GCS link, bound for the test's length: a port found free and closed again
    (``free_udp_port``) is no reservation, and CI once handed it to one of the garbage test's own sockets, which
    then got the GCS link's telemetry."""
    sk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sk.bind((HOST, 0))
    return sk


def _local(sysid, mask, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0), yaw=0.0, yaw_rate=0.0):
    return R.MAVLink_set_position_target_local_ned_message(0, sysid, 1, R.MAV_FRAME_LOCAL_NED, mask, *pos, *vel,
                                                           *acc, yaw, yaw_rate)  # fmt: skip


def _pack(msg, sysid=245, compid=190) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return msg.pack(mav)


def _offboard(s, client, msg, seconds=0.3):
    for _ in range(int(seconds / 0.02)):
        client.send(msg)
        s.advance(0.02)
    client.command_long(s.ap.sysid, R.MAV_CMD_DO_SET_MODE, 1 | 128, 6, 0)
    client.send(msg)
    s.advance(0.02)
    assert s.ap.nav_state == "OFFBOARD"


# ----------------------------------------------------------------------------- class 1: absurd setpoints
# (field name, type_mask that uses it among a complete setpoint): every field SET_POSITION_TARGET_LOCAL_NED has
FIELDS = ["x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate"]
MASK_USE_ALL = 0  # position, velocity, acceleration, yaw and yaw rate all used (PX4 adds them up)


def _limit_of(field: str, ap) -> float:
    if field in ("x", "y", "z"):
        return MAX_SETPOINT_DISTANCE_M
    if field.startswith("v"):
        return MAX_SETPOINT_SPEED_M_S
    if field.startswith("af"):
        return SETPOINT_THRUST_MARGIN * ap.max_thrust_N / ap.mass_kg + (GRAVITY_M_S2 if field == "afz" else 0.0)
    return 2.0 * math.pi if field == "yaw" else MAX_SETPOINT_RATE_RAD_S


@settings(max_examples=300, suppress_health_check=SLOW_OK)
@given(st.sampled_from(FIELDS), st.floats(1.0001, 1e30), st.sampled_from([1.0, -1.0]),  # x limit: float32
       st.sampled_from([MASK_USE_ALL, 2048, 1024]))  # fmt: skip
def test_any_field_beyond_its_range_is_refused_and_counted(sim, field, factor, sign, mask):
    s, _ = sim
    ap = s.ap
    if (field == "yaw" and mask & 1024) or (field == "yaw_rate" and mask & 2048):
        mask = MASK_USE_ALL  # the field must be one the mask uses
    vals = dict.fromkeys(FIELDS, 0.0)
    # afz's range is about gravity (a = F/m + g e3): beyond it on either side means the limit from g
    lim = _limit_of(field, ap)
    vals[field] = sign * lim * factor if field != "afz" or sign > 0 else GRAVITY_M_S2 - (lim - GRAVITY_M_S2) * factor
    m = _local(ap.sysid, mask, [vals[k] for k in "xyz"], [vals[k] for k in ("vx", "vy", "vz")],
               [vals[k] for k in ("afx", "afy", "afz")], vals["yaw"], vals["yaw_rate"])  # fmt: skip
    before, t_sp = ap.rejected["out_of_range"], ap.last_setpoint_t
    ap.feed(ap.offboard_link, _pack(m))
    assert ap.rejected["out_of_range"] == before + 1
    assert ap.last_setpoint_t == t_sp  # not accepted


@settings(max_examples=200, suppress_health_check=SLOW_OK)
@given(st.sampled_from(FIELDS), st.floats(0.0, 0.999), st.sampled_from([1.0, -1.0]))
def test_any_field_within_its_range_is_taken(sim, field, factor, sign):
    s, _ = sim
    ap = s.ap
    vals = dict.fromkeys(FIELDS, 0.0)
    vals["afz"] = GRAVITY_M_S2  # a hover, so that the other fields are the only load on the range
    lim = _limit_of(field, ap)
    vals[field] = sign * (lim - (GRAVITY_M_S2 if field == "afz" else 0.0)) * factor + (
        GRAVITY_M_S2 if field == "afz" else 0.0)  # fmt: skip
    m = _local(ap.sysid, MASK_USE_ALL, [vals[k] for k in "xyz"], [vals[k] for k in ("vx", "vy", "vz")],
               [vals[k] for k in ("afx", "afy", "afz")], vals["yaw"], vals["yaw_rate"])  # fmt: skip
    before = ap.offboard_link.setpoints
    ap.feed(ap.offboard_link, _pack(m))
    assert ap.offboard_link.setpoints == before + 1 and ap.rejected["out_of_range"] == 0


@pytest.mark.parametrize("afx", [1e38, 1e5, 3e3])
def test_one_absurd_setpoint_does_not_wind_the_vehicle_away(sim, afx):
    """The issue's example (type_mask 2048: position, velocity and acceleration all used, afx absurd) between
    good position setpoints at 50 Hz: refused, and the vehicle stays at the held point."""
    s, client = sim
    ap = s.ap
    good = _local(ap.sysid, 2048 | 1024)  # hold the local origin (the start point), zero velocity and acc ff
    _offboard(s, client, good)
    client.send(_local(ap.sysid, 2048, acc=(afx, 0.0, 0.0)))
    for _ in range(int(10.0 / 0.02)):
        client.send(good)
        s.advance(0.02)
    assert ap.rejected["out_of_range"] == 1
    # 5 cm: the point vehicle settles on its hold point; the 1e38 of the issue flew it 2.6 km away
    assert np.linalg.norm(s.vehicle.position_m - np.array([0.0, 0.0, -5.0])) < 0.05


def test_a_long_saturating_but_valid_feed_forward_leaves_the_vehicle_recoverable(sim):
    """An in-range acceleration feed-forward that saturates the thrust for 10 s, then a velocity setpoint of
    zero. PX4's tracking anti-windup makes the horizontal integrator cancel the feed-forward's excess over the
    tilt limit, so it winds while the push lasts; the clamp stops it at what the thrust can deliver (t_max / m),
    and the vehicle comes back to rest."""
    s, client = sim
    ap = s.ap
    a_in = 0.9 * SETPOINT_THRUST_MARGIN * ap.max_thrust_N / ap.mass_kg  # in range, far beyond the tilt limit
    push = _local(ap.sysid, 2048 | 1024 | 7, acc=(a_in, 0.0, GRAVITY_M_S2))
    _offboard(s, client, push)
    for _ in range(int(10.0 / 0.02)):
        client.send(push)
        s.advance(0.02)
    assert ap.rejected["out_of_range"] == 0
    # the clamp, plus one control step's integration (MPC_XY_VEL_I_ACC x a velocity error of ~10 m/s x 4 ms)
    assert math.hypot(*ap._vel_int[:2]) <= ap.max_thrust_N / ap.mass_kg + 0.4 * 10.0 * 0.004
    stop = _local(ap.sysid, MASK_VELOCITY)
    x0 = s.vehicle.position_m[0]
    for _ in range(int(30.0 / 0.02)):
        client.send(stop)
        s.advance(0.02)
    # measured: the integral unwinds over ~20 s while the vehicle flies back 36.4 m past where the push ended
    # (without the clamp the same push wound it to -32.6 m/s^2 and the vehicle flew back 69.7 m; with the
    # issue's unbounded values there was no way back); 45 m: the clamped figure and a margin for the float32
    # rounding of the setpoints, well below the unclamped one
    assert abs(s.vehicle.position_m[0] - x0) < 45.0
    assert np.linalg.norm(s.vehicle.velocity_m_s) < 0.1  # at rest again (measured 0.08 m/s at 30 s, 0.01 at 38)


def test_the_velocity_integrator_is_clamped_in_every_direction():
    """``pv_control_kernel`` directly: whatever the integral comes in as, its horizontal norm leaves at most
    t_max / m (plus one step of integration) and its vertical part within +-g (PX4's clamp)."""
    m, g, t_max = 1.5, GRAVITY_M_S2, 29.4
    defaults = {p.name: p.default for p in PARAM_SPECS}
    gains = np.array([defaults[k] for k in ("MPC_XY_P", "MPC_Z_P", "MPC_XY_VEL_P_ACC", "MPC_Z_VEL_P_ACC",
                                            "MPC_XY_VEL_I_ACC", "MPC_Z_VEL_I_ACC", "MPC_XY_VEL_D_ACC",
                                            "MPC_Z_VEL_D_ACC")])  # fmt: skip
    dt = 0.01
    for ang in np.linspace(0.0, 2 * np.pi, 13):
        vel_int = np.array([1e30 * math.cos(ang), 1e30 * math.sin(ang), -1e30])
        out = np.empty(6)
        nan3 = np.full(3, np.nan)
        pv_control_kernel(dt, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), nan3, nan3, 12.0, 3.0, 1.5,
                           gains, m, g, t_max, 0.1 * t_max, math.radians(45.0), vel_int, out)  # fmt: skip
        # one step's integration after the clamp: ki x (error <= a few m/s from the P term) x dt
        assert math.hypot(vel_int[0], vel_int[1]) <= t_max / m + 0.4 * 20.0 * dt
        assert abs(vel_int[2]) <= g + 2.0 * 20.0 * dt
        assert np.all(np.isfinite(out))


@pytest.mark.parametrize("bad", [
    {"thrust": 2.0}, {"thrust": -1.5}, {"rates": (MAX_SETPOINT_RATE_RAD_S * 1.01, 0.0, 0.0)},
    {"rates": (0.0, 0.0, -1e38)}, {"q": (1e19, 0.0, 0.0, 0.0)}, {"q": (0.0, 0.0, 0.0, 0.0)},
    {"q": (0.5, 0.0, 0.0, 0.0)},
])  # fmt: skip
def test_absurd_attitude_targets_are_refused_and_counted(sim, bad):
    s, client = sim
    ap = s.ap
    q = bad.get("q", (1.0, 0.0, 0.0, 0.0))
    rates = bad.get("rates", (0.0, 0.0, 0.0))
    m = R.MAVLink_set_attitude_target_message(0, ap.sysid, 1, 0, list(q), *rates, bad.get("thrust", 0.5))
    ap.feed(ap.offboard_link, _pack(m))
    assert ap.rejected["out_of_range"] == 1 and ap.offboard_link.setpoints == 0
    # the same with every field in range is taken
    ap.feed(ap.offboard_link, _pack(R.MAVLink_set_attitude_target_message(0, ap.sysid, 1, 0, [1, 0, 0, 0], 0, 0,
                                                                          0, 0.5)))  # fmt: skip
    assert ap.offboard_link.setpoints == 1


# ----------------------------------------------------------------------------- class 2: bounded receive work
def _param_list_frames(count: int, sysid: int) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
    out = b""
    for _ in range(count):
        out += R.MAVLink_param_request_list_message(sysid, 1).pack(mav)
        mav.seq = (mav.seq + 1) % 256
    return out


@settings(max_examples=60, suppress_health_check=SLOW_OK)
@given(st.integers(1, 65507), st.sampled_from(["zeros", "random", "param_lists"]), st.randoms(use_true_random=False))
def test_a_datagram_of_any_size_costs_at_most_one_parameter_list(sim, size, content, rnd):
    """One datagram of any size up to UDP's 65,507 bytes, of zeros, random bytes or packed PARAM_REQUEST_LIST
    frames (the issue's 322 k replies): beyond MAX_DATAGRAM_BYTES it is dropped whole and counted; within, the
    parameter lists it asks for are answered once (rate limit per source)."""
    s, client = sim
    ap = s.ap
    s.advance(PARAM_LIST_INTERVAL_S + 0.01)  # examples share the autopilot: the last one's list is old
    one = len(_param_list_frames(1, ap.sysid))
    if content == "zeros":
        data = bytes(size)
    elif content == "random":
        data = bytes(rnd.getrandbits(8) for _ in range(min(size, 4096))) + bytes(max(0, size - 4096))
    else:
        data = _param_list_frames(size // one + 1, ap.sysid)[:size]
    before = dict(ap.rejected)
    sent0 = ap.datagrams_sent
    client.pump()
    client.inbox.clear()
    client.send_raw(data)
    n = 0
    for _ in range(1000):  # loopback delivers at once; a bound all the same
        n = ap.poll(s.t)
        if n:
            break
    assert n == 1
    client.pump()
    values = client.take("PARAM_VALUE")
    if size > MAX_DATAGRAM_BYTES:
        assert ap.rejected["oversized"] == before["oversized"] + 1
        assert ap.datagrams_sent == sent0 and not values
    elif content == "param_lists" and size >= one:
        assert len(values) == N_PARAMS  # one list, to the one peer (the client)
        assert ap.rejected["rate_limited"] == before["rate_limited"] + size // one - 1
    else:
        assert len(values) <= N_PARAMS


def test_parameter_lists_are_rate_limited_per_source_and_per_link(sim):
    s, client = sim
    ap = s.ap
    s.advance(0.1)
    client.pump()
    client.inbox.clear()
    for _ in range(5):  # one source asks five times in 0.1 s: one list
        client.send(R.MAVLink_param_request_list_message(ap.sysid, 1))
        s.advance(0.02)
    assert len(client.take("PARAM_VALUE")) == N_PARAMS and ap.rejected["rate_limited"] == 4
    s.advance(PARAM_LIST_INTERVAL_S)
    # six sources (sysids 200..205) in one interval: PARAM_LISTS_PER_INTERVAL lists, the rest refused
    for sysid in range(200, 206):
        client.send_raw(_pack(R.MAVLink_param_request_list_message(ap.sysid, 1), sysid=sysid))
    s.advance(0.05)
    assert len(client.take("PARAM_VALUE")) == PARAM_LISTS_PER_INTERVAL * N_PARAMS
    assert ap.rejected["rate_limited"] == 4 + 6 - PARAM_LISTS_PER_INTERVAL
    # and after the interval the first source is answered again
    s.advance(PARAM_LIST_INTERVAL_S)
    client.send(R.MAVLink_param_request_list_message(ap.sysid, 1))
    s.advance(0.05)
    assert len(client.take("PARAM_VALUE")) == N_PARAMS


def test_one_poll_reads_a_bounded_number_of_bytes_and_the_rest_waits(sim, monkeypatch):
    s, client = sim
    ap = s.ap
    monkeypatch.setattr(autopilot_link, "POLL_BUDGET_S", 60.0)  # the byte budget alone (the time one: below)
    hb = _pack(R.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    datagram = hb * (MAX_DATAGRAM_BYTES // len(hb))  # as large as a datagram may be, all valid frames
    count = 3 * POLL_MAX_BYTES // len(datagram) + 3
    for _ in range(count):
        client.send_raw(datagram)
    first = ap.poll(s.t)
    # the byte budget is checked before each read: passed by the last datagram read
    assert first == math.ceil(POLL_MAX_BYTES / len(datagram))
    assert ap.offboard_link.budget_hits == 1
    total, polls = first, 1
    while total < count and polls < 50:
        total += ap.poll(s.t)
        polls += 1
    assert total == count and ap.rejected["oversized"] == 0  # nothing lost, only spread over polls


def test_a_poll_stops_at_its_time_budget(sim, monkeypatch):
    """POLL_BUDGET_S is a setting: at zero no datagram is read (the budget is checked before each read) and
    the cut is counted; at its default the same datagrams are read."""
    s, client = sim
    ap = s.ap
    for _ in range(5):
        client.send(R.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    monkeypatch.setattr(autopilot_link, "POLL_BUDGET_S", -1.0)
    assert ap.poll(s.t) == 0 and ap.offboard_link.budget_hits == 1
    monkeypatch.undo()
    assert ap.poll(s.t) == 5


# ----------------------------------------------------------------------------- class 3: peers
def _sockets(count: int) -> list[socket.socket]:
    out = []
    for _ in range(count):
        sk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sk.bind((HOST, 0))
        sk.setblocking(False)
        out.append(sk)
    return out


def _drain(sk: socket.socket) -> int:
    n = 0
    while True:
        try:
            sk.recv(65535)
        except BlockingIOError:
            return n
        n += 1


@settings(max_examples=30, suppress_health_check=SLOW_OK)
@given(st.lists(st.binary(min_size=1, max_size=64), min_size=1, max_size=40))
def test_garbage_from_any_number_of_sources_makes_no_peer(sim, junk):
    s, _ = sim
    ap = s.ap
    socks = _sockets(len(junk))
    try:
        dest = (HOST, ap.offboard_link.sock.getsockname()[1])
        for sk, data in zip(socks, junk, strict=True):
            if decode_datagram(mavlink.MAVLink(None), data)[0]:  # a valid frame by chance is not garbage
                continue
            sk.sendto(data, dest)
        s.advance(0.5)
        assert ap.stats()["peers"]["offboard"] == 0
        assert all(_drain(sk) == 0 for sk in socks)  # none of them got any telemetry
    finally:
        for sk in socks:
            sk.close()


def test_peers_are_capped_counted_and_expire():
    inst = find_free_instances(1, start=140)
    veh = make_vehicle((0.0, 0.0, -5.0))
    gcs = _gcs_end()
    ap = make_autopilot(inst, veh, start_armed=True, gcs_remote_port=gcs.getsockname()[1])
    s = LockstepSim([(ap, veh)])
    socks = _sockets(MAX_PEERS + 5)
    try:
        dest = (HOST, ap.offboard_link.sock.getsockname()[1])
        hb = _pack(R.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
        for sk in socks:
            sk.sendto(hb, dest)
            s.advance(0.01)
        st_ = ap.stats()
        assert st_["peers"]["offboard"] == MAX_PEERS and st_["peers_refused"]["offboard"] == 5
        assert st_["max_peers"] == MAX_PEERS
        for sk in socks:
            _drain(sk)
        s.advance(1.0)
        got = [_drain(sk) for sk in socks]
        assert all(n > 0 for n in got[:MAX_PEERS]) and got[MAX_PEERS:] == [0] * 5, got
        # the first MAX_PEERS fall silent: after PEER_TIMEOUT_S a refused one is taken
        s.advance(autopilot_link.PEER_TIMEOUT_S + 0.1)
        socks[-1].sendto(hb, dest)
        s.advance(0.5)
        _drain(socks[-1])
        s.advance(1.0)
        assert _drain(socks[-1]) > 0
    finally:
        for sk in socks:
            sk.close()
        s.close()
        gcs.close()


def test_at_saturation_the_horizontal_keeps_px4s_margin():
    """PX4 v1.16 (PositionControl::_accelerationControl) keeps MPC_THR_XY_MARG (0.3) of the thrust for the
    horizontal when the vertical saturates: a setpoint asking 12 N sideways and more than the whole 30 N upwards
    gets 0.300 x 30 N sideways and sqrt(1 - 0.3^2) = 0.954 x 30 N up -- what PX4's own log shows for that
    setpoint (docs/px4-conformance.md).  Below the margin the horizontal is served in full; float rounding only."""
    m, g, t_max = 1.0, 9.81, 30.0
    gains = np.array([0.95, 1.0, 1.8, 4.0, 0.4, 2.0, 0.2, 0.0])
    nan3 = np.full(3, np.nan)
    for ask_h, want_h in ((12.0, 9.0), (5.0, 5.0)):
        out = np.empty(6)
        acc = np.array([ask_h / m, 0.0, -30.0])  # far more than 30 N up
        pv_control_kernel(0.004, np.zeros(3), np.zeros(3), np.zeros(3), nan3, nan3, acc, 12.0, 3.0, 1.5, gains, m,
                           g, t_max, 0.1 * t_max, math.radians(60.0), np.zeros(3), out, 0.3 * t_max)  # fmt: skip
        assert math.hypot(out[0], out[1]) == pytest.approx(want_h, rel=1e-12)
        assert -out[2] == pytest.approx(math.sqrt(t_max**2 - want_h**2), rel=1e-12)
