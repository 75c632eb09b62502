"""The winch leader's MAVLink commands (issue 5): the contract of ``towline.winch_link`` through real
pymavlink bytes, and the winch leader's autopilot (``sim_bridge.winch_autopilot``) fed those bytes: what is
malformed, NaN or out of range is dropped and counted and never reaches the command the physics gets; the
offboard-loss hold locks the winches.  Independent answers: the message's own normalisation (MAVLink common.xml:
controls in -1..1, one-way actuators 0..1) and float32 wire precision; the lock law written out by hand.
And the server's airborne start of both ch6 scenarios, stepped without agents: a true equilibrium."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from sitl_helpers import free_port_bases, free_udp_port, udp_port_free

from mission.catalog import load_scenario
from mission.towing_study import winch_start
from sim_bridge.autopilot import MASK_ACCELERATION
from sim_bridge.server import SimServer
from sim_bridge.server_options import ServerOptions
from sim_bridge.vehicles import GRAVITY_M_S2, VehicleState
from sim_bridge.winch_autopilot import HoldGains, WinchLeaderAutopilot
from towline.winch_link import (
    GROUP_TORQUE,
    GROUP_WINCH,
    TENSION_SCALE_N,
    TORQUE_SCALE_NM,
    decode_actuator_controls,
    encode_actuator_controls,
)

F32 = 2.0**-23  # float32 relative resolution: the wire carries float controls


def _wire(group: int, controls, sysid: int = 1) -> bytes:
    """One SET_ACTUATOR_CONTROL_TARGET as MAVSDK's offboard plugin sends it, from the agent's component."""
    enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=191)
    return mavlink.MAVLink_set_actuator_control_target_message(0, group, sysid, 1, list(controls)).pack(enc)


def _parse(data: bytes):
    dec = mavlink.MAVLink(None)
    (msg,) = dec.parse_buffer(data)
    return msg


def test_round_trip_through_real_bytes():
    torque = np.array([12.5, -40.0, 3.25])
    tension = np.array([26.5, 37.48, 110.0])
    g0, g1 = encode_actuator_controls(torque, tension)
    for group, controls, want in ((GROUP_TORQUE, g0, torque), (GROUP_WINCH, g1, tension)):
        msg = _parse(_wire(group, controls))
        assert msg.group_mlx == group
        value, reason = decode_actuator_controls(msg.group_mlx, msg.controls)
        assert reason is None
        np.testing.assert_allclose(value, want, rtol=4 * F32, atol=0)


def test_encode_saturates_to_the_contract():
    # a winch cannot push (negative -> 0) and nothing beyond full scale is sent (the agent's safety limit)
    g0, g1 = encode_actuator_controls([2 * TORQUE_SCALE_NM, -3 * TORQUE_SCALE_NM, 0.0], [-5.0, 1e4, 50.0])
    assert g0[:3] == [1.0, -1.0, 0.0] and g0[3:] == [0.0] * 5
    assert g1[:3] == [0.0, 1.0, 50.0 / TENSION_SCALE_N]
    with pytest.raises(ValueError):
        encode_actuator_controls([math.nan, 0.0, 0.0], [1.0, 1.0, 1.0])


@pytest.mark.parametrize(
    "group,controls,reason",
    [
        (GROUP_TORQUE, [math.nan, 0, 0, 0, 0, 0, 0, 0], "nonfinite"),
        (GROUP_WINCH, [0.1, math.inf, 0.1, 0, 0, 0, 0, 0], "nonfinite"),
        (GROUP_TORQUE, [1.5, 0, 0, 0, 0, 0, 0, 0], "range"),
        (GROUP_WINCH, [0.1, -0.2, 0.1, 0, 0, 0, 0, 0], "range"),  # a winch tension below 0: pushing
        (GROUP_WINCH, [0.1, 0.2, 1.01, 0, 0, 0, 0, 0], "range"),
        (3, [0, 0, 0, 0, 0, 0, 0, 0], "group"),
    ],
)
def test_decode_drops_what_is_not_a_command(group, controls, reason):
    msg = _parse(_wire(group, controls))
    assert decode_actuator_controls(msg.group_mlx, msg.controls) == (None, reason)


# ----------------------------------------------------------------------------- the autopilot
GAINS = HoldGains(K=31.62, beta=2.53, k=31.62, zeta=2.53, k_p=31.62, k_d=25.35)
HOVER = (np.array([0.0, 0.0, -107.91]), np.array([0.0, -5.45, 0.0]), np.array([26.5, 37.5, 37.5]))
LOCK_M = np.array([1.56, 1.55, 1.55])


@pytest.fixture
def ap():
    a = WinchLeaderAutopilot(
        0, hold_gains=GAINS, mass_kg=1.0, max_thrust_N=400.0, start_armed=True, control_rate_hz=1000.0,
        start_ned_m=(0.0, 0.0, -6.5), gcs_remote_port=free_udp_port(), **free_port_bases(1),
    )  # fmt: skip
    st = _state()
    a.preload_winch_hold(*HOVER, st, LOCK_M)
    a.set_winch_state(LOCK_M, np.zeros(3), HOVER[2])
    yield a
    a.close()


def _state(pos=(0.0, 0.0, -6.5)) -> VehicleState:
    z = np.zeros(3)
    return VehicleState(np.array(pos), z.copy(), np.array([1.0, 0.0, 0.0, 0.0]), z.copy(), z.copy(), False)


def _offboard_tick(ap, t, acc, torque, tension, extra=()):
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    sp = mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, MASK_ACCELERATION, 0, 0, 0, 0, 0, 0,
                                                                *acc, 0, 0)  # fmt: skip
    g0, g1 = encode_actuator_controls(torque, tension)
    ap._t = t
    for data in (sp.pack(enc), _wire(0, g0), _wire(1, g1), *extra):
        ap.feed(ap.offboard_link, data)
    return ap.update(t, _state())


def _to_offboard(ap, acc, torque, tension) -> float:
    t = 0.0
    for _ in range(5):
        t += 0.01
        _offboard_tick(ap, t, acc, torque, tension)
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    cmd = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 129, 6, 0, 0, 0, 0, 0)
    ap.feed(ap.offboard_link, cmd.pack(enc))
    assert ap.nav_state == "OFFBOARD"
    return t


def test_offboard_commands_reach_the_vehicle_command(ap):
    acc = (1.0, -2.0, -95.0)
    torque, tension = np.array([1.0, -5.0, 0.5]), np.array([30.0, 35.0, 40.0])
    t = _to_offboard(ap, acc, torque, tension)
    cmd = _offboard_tick(ap, t + 0.01, acc, torque, tension)
    np.testing.assert_allclose(cmd.force_N, 1.0 * (np.array(acc) - GRAVITY_M_S2 * np.array([0, 0, 1])), rtol=1e-6)
    np.testing.assert_allclose(cmd.torque_Nm, torque, rtol=4 * F32)
    np.testing.assert_allclose(cmd.winch_tension_N, tension, rtol=4 * F32)


def test_bad_groups_are_counted_and_never_reach_the_physics(ap):
    acc = (0.0, 0.0, -98.0)
    torque, tension = np.array([0.0, -5.45, 0.0]), np.array([26.5, 37.5, 37.5])
    t = _to_offboard(ap, acc, torque, tension)
    bad = [
        _wire(0, [math.nan] + [0.0] * 7),
        _wire(1, [0.2, -0.5, 0.2] + [0.0] * 5),  # a pushing winch
        _wire(1, [0.2, 0.2, 7.0] + [0.0] * 5),  # beyond full scale
        _wire(5, [0.0] * 8),
        _wire(1, [0.9] * 8)[:-3],  # cut short: not a MAVLink frame
    ]
    before = dict(ap.rejected)
    for data in bad:
        ap.feed(ap.offboard_link, data)
    cmd = ap.update(t + 0.01, _state())
    assert ap.rejected["nonfinite"] == before["nonfinite"] + 1
    assert ap.rejected["range"] == before["range"] + 2
    assert ap.rejected["group"] == before["group"] + 1
    assert ap.rejected["malformed"] == before["malformed"] + 1
    np.testing.assert_allclose(cmd.torque_Nm, torque, rtol=4 * F32)  # still the last good ones
    np.testing.assert_allclose(cmd.winch_tension_N, tension, rtol=4 * F32)
    assert np.all(np.isfinite(cmd.force_N)) and np.all(cmd.winch_tension_N >= 0.0)


def test_actuator_loss_is_offboard_loss_and_the_winches_lock(ap):
    acc = (0.0, 0.0, -98.0)
    torque, tension = np.array([0.0, -5.45, 0.0]), np.array([26.5, 37.5, 37.5])
    t = _to_offboard(ap, acc, torque, tension)
    last = _offboard_tick(ap, t + 0.01, acc, torque, tension)
    lock = np.array([1.5, 1.5, 1.5])
    ap.set_winch_state(lock, np.zeros(3), last.winch_tension_N)
    # only the acceleration keeps coming: after COM_OF_LOSS_T the actuator groups count as lost
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    sp = mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, MASK_ACCELERATION, 0, 0, 0, 0, 0, 0,
                                                                *acc, 0, 0).pack(enc)  # fmt: skip
    t_end = t + 0.01 + ap.param("COM_OF_LOSS_T") + 0.05
    tt = t + 0.01
    while tt < t_end:
        tt += 0.01
        ap._t = tt
        ap.feed(ap.offboard_link, sp)
        ap.update(tt, _state())
    assert ap.nav_state == "AUTO_LOITER" and ap.offboard_loss_events == 1
    # locked at the lengths of the moment: a cable paid out by 2 cm, one pulled in by 1 cm, at 0.1 m/s
    ap.set_winch_state(lock + [0.02, -0.01, 0.0], np.array([0.0, 0.0, 0.1]), last.winch_tension_N)
    cmd = ap.update(tt + 0.01, _state())
    want = last.winch_tension_N + GAINS.k_p * np.array([0.02, -0.01, 0.0]) + GAINS.k_d * np.array([0.0, 0.0, 0.1])
    np.testing.assert_allclose(cmd.winch_tension_N, want, rtol=1e-9)
    np.testing.assert_allclose(cmd.torque_Nm, last.torque_Nm, atol=1e-9)  # at rest at the held attitude


def test_airborne_start_holds_the_hover_command(ap):
    cmd = ap.update(0.001, _state())
    assert ap.nav_state == "AUTO_LOITER"
    for got, want in zip((cmd.force_N, cmd.torque_Nm, cmd.winch_tension_N), HOVER, strict=True):
        np.testing.assert_allclose(got, want, atol=1e-12)


@pytest.mark.parametrize("name", ["ch6_single_leader", "ch6_single_leader_ten_followers"])
@pytest.mark.sitl
def test_the_servers_airborne_start_is_an_equilibrium(name):
    """Every autopilot holding from t = 0 (no agent), the server stepped 3 s as fast as it goes: the payload and
    the leader body stay where they started (the laws' equilibrium: the IKP's tensions and the followers' hover
    forces hold the payload's weight and moment) and the winches keep their IKP tensions.  5 mm / 0.1 N: alone the
    payload moves by round-off; with followers it sinks ~2 mm while their PX4-like position loops (soft: a few N/m
    per vehicle) and elastic cables settle; winch tensions 20 % off their IKP values fail this for both."""
    sc = load_scenario(name, [], sitl=True)
    ws = winch_start(sc)
    n = sc.agents.n_agents
    b = next(b for b in range(31000, 60000, 60) if all(udp_port_free(b + k) for k in range(51)))
    # 11 vehicles: instance 10's remote port is offboard_remote_high_base + 10, just past the low block
    opts = ServerOptions(
        realtime=False, winch_start=ws, key=bytes(32), payload_stream_dest=("127.0.0.1", free_udp_port()),
        monitor_dest=("127.0.0.1", free_udp_port()), gcs_port=free_udp_port(), offboard_local_base=b,
        offboard_remote_base=b + 20, offboard_remote_high_base=b + 20, gcs_local_base=b + 40,
    )  # fmt: skip
    srv = SimServer(sc, opts)
    assert len(srv.world.vehicles) == n
    try:
        srv.prepare()
        x0, l0 = srv.world.payload_x.copy(), srv.world.vehicles[0].x.copy()
        for k in range(int(round(3.0 / srv.dt))):
            srv.step(k)
        assert np.abs(srv.world.payload_x[4:7] - x0[4:7]).max() < 5e-3
        assert np.abs(srv.world.payload_x[:4] - x0[:4]).max() < 1e-3
        assert np.abs(srv.world.vehicles[0].x[4:7] - l0[4:7]).max() < 5e-3
        np.testing.assert_allclose(srv.winch_applied, ws.tension_N, atol=0.1)
        assert {ap.nav_state for ap in srv.autopilots} == {"AUTO_LOITER"}
    finally:
        srv.close()
