"""The embedded autopilot at the MAVLink level: real pymavlink, real UDP on loopback.

The autopilot and a point vehicle run in lockstep (``sitl_helpers.LockstepSim``: sim time,
as fast as the CPU allows) so every timing claim is exact; the client is a plain pymavlink
MAVLink 2 codec on its own socket.  Independent answers: PX4's own encodings and rules, the
DESIGN formula F = m (a - g e3), hand-computed geodesy, a separately integrated linear model
of PX4's velocity PID, PX4's braking-distance formula.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from sitl_helpers import (
    HOST,
    LockstepSim,
    MavClient,
    find_free_instances,
    free_port_bases,
    free_udp_port,
    make_autopilot,
    make_vehicle,
)

from sim_bridge.autopilot import (
    MASK_ACCELERATION,
    MASK_POSITION,
    MASK_VELOCITY,
    OFFBOARD_LOCAL_BASE,
    PARAM_SPECS,
    TM_FORCE,
    decode_px4_custom_mode,
    geodetic_to_ned,
    ned_to_geodetic,
    offboard_remote_port,
    px4_custom_mode,
)
from sim_bridge.vehicles import GRAVITY_M_S2, VehicleState

R = mavlink  # constants
ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED = (
    R.MAV_RESULT_ACCEPTED,
    R.MAV_RESULT_TEMPORARILY_REJECTED,
    R.MAV_RESULT_DENIED,
    R.MAV_RESULT_UNSUPPORTED,
)
HOLD_MODE = (4, 3)
NAN = float("nan")


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture
def make_sim():
    made: list[LockstepSim] = []

    def factory(start=(0.0, 0.0, 0.0), armed=False, **kw):
        inst = find_free_instances(1, start=60)
        veh = make_vehicle(start)
        kw.setdefault("gcs_remote_port", free_udp_port())
        taps: list[bytes] = []
        ap = make_autopilot(inst, veh, start_armed=armed, tap=taps.append, **kw)
        sim = LockstepSim([(ap, veh)])
        client = MavClient(bind_port=offboard_remote_port(inst), dest=(HOST, OFFBOARD_LOCAL_BASE + inst))
        sim.clients.append(client)
        sim.taps = taps
        made.append(sim)
        sim.advance(0.05)
        return sim, client

    yield factory
    for s in made:
        s.close()


def command(sim, client, cmd, *params, target=None):
    client.command_long(sim.ap.sysid if target is None else target, cmd, *params)
    ack = sim.wait_for(client, "COMMAND_ACK", lambda m: m.command == cmd, timeout_s=0.5)
    return None if ack is None else ack.result


def sp_local(
    sysid,
    mask,
    frame=R.MAV_FRAME_LOCAL_NED,
    pos=(0.0, 0.0, 0.0),
    vel=(0.0, 0.0, 0.0),
    acc=(0.0, 0.0, 0.0),
    yaw=0.0,
    yaw_rate=0.0,
):
    return R.MAVLink_set_position_target_local_ned_message(0, sysid, 1, frame, mask, *pos, *vel, *acc, yaw, yaw_rate)


def sp_attitude(sysid, q, thrust, mask=7, rates=(0.0, 0.0, 0.0)):
    return R.MAVLink_set_attitude_target_message(0, sysid, 1, mask, list(q), *rates, thrust)


def stream(sim, client, msg, seconds, rate_hz=50.0):
    """Send ``msg`` (or msg() if callable) at rate_hz while the simulation advances."""
    period = 1.0 / rate_hz
    t_end = sim.t + seconds
    while sim.t < t_end - 1e-9:
        client.send(msg() if callable(msg) else msg)
        sim.advance(period)


def start_offboard(sim, client, msg):
    stream(sim, client, msg, 0.2)
    client.command_long(sim.ap.sysid, R.MAV_CMD_DO_SET_MODE, 1 | 128, 6, 0)
    client.send(msg)
    ack = sim.wait_for(client, "COMMAND_ACK", lambda m: m.command == R.MAV_CMD_DO_SET_MODE, 0.5)
    assert ack is not None and ack.result == ACCEPTED
    assert sim.ap.nav_state == "OFFBOARD"


def heartbeats(client, sysid=None):
    return client.take("HEARTBEAT", lambda m: sysid is None or m.get_srcSystem() == sysid)


def quat_from_euler(roll, pitch, yaw):
    cr, sr, cp, spi, cy, sy = (
        math.cos(roll / 2),
        math.sin(roll / 2),
        math.cos(pitch / 2),
        math.sin(pitch / 2),
        math.cos(yaw / 2),
        math.sin(yaw / 2),
    )
    return np.array(
        [
            cr * cp * cy + sr * spi * sy,
            sr * cp * cy - cr * spi * sy,
            cr * spi * cy + sr * cp * sy,
            cr * cp * sy - sr * spi * cy,
        ]
    )


def yaw_of(q):
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


# ----------------------------------------------------------------------------- wiring and identity
def test_offboard_port_rule():
    assert [offboard_remote_port(i) for i in (0, 1, 9, 10, 11, 25)] == [14540, 14541, 14549, 14710, 14711, 14725]
    assert offboard_remote_port(3, base=24540, base_high=24700) == 24543
    assert offboard_remote_port(12, base=24540, base_high=24700) == 24712
    with pytest.raises(ValueError):
        offboard_remote_port(-1)


def test_heartbeat_fields_and_encoding(make_sim):
    sim, client = make_sim()
    ap = sim.ap
    sim.advance(1.1)
    hb = heartbeats(client)[-1]
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (ap.instance + 1, R.MAV_COMP_ID_AUTOPILOT1)
    assert (hb.type, hb.autopilot, hb.mavlink_version) == (R.MAV_TYPE_QUADROTOR, R.MAV_AUTOPILOT_PX4, 3)
    assert hb.base_mode & R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not hb.base_mode & R.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.base_mode == 1 | 4 | 8 | 16  # PX4 auto mode: CUSTOM | AUTO | GUIDED | STABILIZE
    assert hb.custom_mode == 0x03040000 == px4_custom_mode(4, 3)  # AUTO.LOITER = MAVSDK "Hold"
    assert decode_px4_custom_mode(hb.custom_mode) == HOLD_MODE
    assert hb.system_status == R.MAV_STATE_STANDBY
    # every datagram the autopilot sent is MAVLink 2 (magic 0xFD), one message each
    sent = [b for b in sim.taps if b[0] == 0xFD and b[5] == ap.sysid]
    assert sent and all(len(b) == 12 + b[1] for b in sent)

    t_cmd = sim.t
    assert command(sim, client, R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    hb = heartbeats(client)[-1]  # sent with the ack, not a second later
    assert sim.t - t_cmd < 0.02
    assert hb.base_mode == 1 | 4 | 8 | 16 | 128 and hb.system_status == R.MAV_STATE_ACTIVE
    assert decode_px4_custom_mode(hb.custom_mode) == HOLD_MODE
    # 1 Hz
    sim.advance(3.0)
    assert 2 <= len(heartbeats(client)) <= 4


# ----------------------------------------------------------------------------- commands
def test_every_command_is_acknowledged(make_sim):
    sim, client = make_sim()
    ap = sim.ap
    sent = 0

    def check(cmd, *params, expect):
        nonlocal sent
        sent += 1
        assert command(sim, client, cmd, *params) == expect, (cmd, params)

    check(R.MAV_CMD_REQUEST_MESSAGE, R.MAVLINK_MSG_ID_AUTOPILOT_VERSION, expect=ACCEPTED)
    av = client.take("AUTOPILOT_VERSION")[-1]
    need = (
        R.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        | R.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        | R.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
        | R.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
        | R.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    )
    assert av.capabilities & need == need and av.capabilities & R.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert not av.capabilities & R.MAV_PROTOCOL_CAPABILITY_FTP  # no MAVLink FTP served: not claimed
    check(R.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1, expect=ACCEPTED)
    assert client.take("AUTOPILOT_VERSION")
    check(R.MAV_CMD_REQUEST_MESSAGE, R.MAVLINK_MSG_ID_HOME_POSITION, expect=ACCEPTED)
    assert client.take("HOME_POSITION")
    check(R.MAV_CMD_REQUEST_MESSAGE, 12345, expect=UNSUPPORTED)
    check(R.MAV_CMD_SET_MESSAGE_INTERVAL, R.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 100000, expect=ACCEPTED)  # 10 Hz
    client.take("EXTENDED_SYS_STATE")
    sim.advance(2.0)
    assert 18 <= len(client.take("EXTENDED_SYS_STATE")) <= 22
    check(R.MAV_CMD_SET_MESSAGE_INTERVAL, R.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, -1, expect=ACCEPTED)  # off
    client.take("EXTENDED_SYS_STATE")
    sim.advance(1.0)
    assert not client.take("EXTENDED_SYS_STATE")
    check(R.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 100000, expect=UNSUPPORTED)
    check(R.MAV_CMD_GET_MESSAGE_INTERVAL, R.MAVLINK_MSG_ID_LOCAL_POSITION_NED, expect=ACCEPTED)
    assert client.take("MESSAGE_INTERVAL")[-1].interval_us == 33333  # PX4 onboard profile: 30 Hz
    # modes, disarmed: PX4 v1.16 takes any, and arming in one whose requirements are not met is what it refuses
    # (measured on its SITL over its GCS link: each of these ACCEPTED, its HEARTBEAT in the mode, then the arming
    # TEMPORARILY_REJECTED)
    check(R.MAV_CMD_DO_SET_MODE, 1, 4, 3, expect=ACCEPTED)  # hold
    # Position and Altitude without MANUAL_CONTROL, Mission without a mission, Return on the ground
    for main, sub in ((3, 0), (2, 0), (4, 4), (4, 5)):
        check(R.MAV_CMD_DO_SET_MODE, 1, main, sub, expect=ACCEPTED)
        assert decode_px4_custom_mode(ap.custom_mode) == (main, sub) and not ap.armed
        check(R.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=TEMP_REJECTED)
    check(R.MAV_CMD_DO_SET_MODE, 1, 6, 0, expect=ACCEPTED)  # Offboard without setpoints: taken, and Hold flown
    assert decode_px4_custom_mode(ap.custom_mode) == HOLD_MODE
    check(R.MAV_CMD_DO_SET_MODE, 1, 4, 6, expect=ACCEPTED)  # Land on the ground: taken, the arming refused
    check(R.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=TEMP_REJECTED)
    check(R.MAV_CMD_DO_SET_MODE, 1, 4, 3, expect=ACCEPTED)  # hold again: it arms there
    check(R.MAV_CMD_DO_SET_MODE, 0, 4, 3, expect=UNSUPPORTED)  # base mode without the custom flag
    check(R.MAV_CMD_DO_SET_MODE, 1, 42, 0, expect=UNSUPPORTED)
    # arming
    check(R.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=ACCEPTED)
    check(R.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=ACCEPTED)  # already armed: PX4 says accepted
    check(R.MAV_CMD_COMPONENT_ARM_DISARM, 0, expect=ACCEPTED)  # landed: disarm allowed
    check(R.MAV_CMD_COMPONENT_ARM_DISARM, 3, expect=UNSUPPORTED)
    assert not ap.armed
    check(R.MAV_CMD_NAV_TAKEOFF, NAN, NAN, NAN, NAN, NAN, NAN, NAN, expect=ACCEPTED)
    assert ap.nav_state == "AUTO_TAKEOFF"
    check(R.MAV_CMD_NAV_LAND, 0, 0, 0, NAN, expect=ACCEPTED)
    assert ap.nav_state == "AUTO_LAND"
    check(R.MAV_CMD_DO_SET_HOME, 1, expect=ACCEPTED)
    check(R.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, NAN, NAN, NAN, expect=DENIED)
    check(R.MAV_CMD_RUN_PREARM_CHECKS, expect=ACCEPTED)
    check(R.MAV_CMD_DO_FLIGHTTERMINATION, 1, expect=DENIED)  # not armed
    # not implemented here -> UNSUPPORTED, never silence
    check(R.MAV_CMD_DO_SET_SERVO, 1, 1500, expect=UNSUPPORTED)
    check(R.MAV_CMD_NAV_RETURN_TO_LAUNCH, expect=TEMP_REJECTED)  # landed (PX4: no Return on the ground)
    check(R.MAV_CMD_DO_CHANGE_SPEED, 1, 3, -1, expect=ACCEPTED)

    # COMMAND_INT: set home to a given place, an unsupported one
    lat, lon, alt = ned_to_geodetic(*ap.origin, (20.0, -10.0, 0.0))
    client.send(
        R.MAVLink_command_int_message(
            ap.sysid,
            1,
            R.MAV_FRAME_GLOBAL,
            R.MAV_CMD_DO_SET_HOME,
            0,
            0,
            0,
            0,
            0,
            NAN,
            round(lat * 1e7),
            round(lon * 1e7),
            alt + 3.0,
        )
    )
    ack = sim.wait_for(client, "COMMAND_ACK", lambda m: m.command == R.MAV_CMD_DO_SET_HOME)
    assert ack.result == ACCEPTED and ack.target_system == 245 and ack.target_component == 190
    home = sim.wait_for(client, "HOME_POSITION")
    expect_home = (round(lat * 1e7), round(lon * 1e7), round(alt * 1e3 + 3e3))
    assert (home.latitude, home.longitude, home.altitude) == expect_home
    assert np.allclose([home.x, home.y, home.z], [20.0, -10.0, -3.0], atol=0.02)
    client.send(R.MAVLink_command_int_message(ap.sysid, 1, 0, R.MAV_CMD_DO_SET_SERVO, 0, 0, 1, 1500, 0, 0, 0, 0, 0))
    assert sim.wait_for(client, "COMMAND_ACK", lambda m: m.command == R.MAV_CMD_DO_SET_SERVO).result == UNSUPPORTED
    sent += 2
    # a command for another system gets no answer
    assert command(sim, client, R.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=ap.sysid + 1) is None
    assert not ap.armed
    assert sum(ap.commands.values()) == sent


def test_takeoff_land_and_auto_disarm_follow_px4_parameters(make_sim):
    sim, client = make_sim()
    ap, veh = sim.ap, sim.vehicle
    assert command(sim, client, R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    assert command(sim, client, R.MAV_CMD_NAV_TAKEOFF, *[NAN] * 7) == ACCEPTED  # what MAVSDK sends
    zs, vz, modes = [], [], []
    for _ in range(800):  # 8 s
        sim.advance(0.01)
        zs.append(veh.position_m[2])
        vz.append(veh.velocity_m_s[2])
        modes.append(ap.nav_state)
    assert min(vz) > -ap.param("MPC_TKO_SPEED") - 0.05  # climb limited to MPC_TKO_SPEED
    k = modes.index("AUTO_LOITER")  # takeoff done within NAV_MC_ALT_RAD of MIS_TAKEOFF_ALT
    assert abs(zs[k] + ap.param("MIS_TAKEOFF_ALT")) <= ap.param("NAV_MC_ALT_RAD") + 0.01
    assert abs(zs[-1] + 2.5) < 0.1 and abs(vz[-1]) < 0.05
    ess = client.take("EXTENDED_SYS_STATE")
    assert {m.landed_state for m in ess} >= {R.MAV_LANDED_STATE_TAKEOFF, R.MAV_LANDED_STATE_IN_AIR}
    assert command(sim, client, R.MAV_CMD_COMPONENT_ARM_DISARM, 0) == TEMP_REJECTED  # in the air

    assert command(sim, client, R.MAV_CMD_NAV_LAND, 0, 0, 0, NAN) == ACCEPTED
    t_touch = t_landed = t_disarm = None
    descent = []
    while sim.t < 30.0 and t_disarm is None:
        sim.advance(0.01)
        if veh.position_m[2] < -0.5 and veh.position_m[2] > -1.5:
            descent.append(veh.velocity_m_s[2])
        if t_touch is None and veh.state().landed:
            t_touch = sim.t
        if t_landed is None and ap.landed:
            t_landed = sim.t
        if not ap.armed:
            t_disarm = sim.t
    assert abs(np.mean(descent) - ap.param("MPC_LAND_SPEED")) < 0.05
    assert abs((t_landed - t_touch) - ap.param("LNDMC_TRIG_TIME")) < 0.03
    assert abs((t_disarm - t_landed) - ap.param("COM_DISARM_LAND")) < 0.03
    assert any(m.landed_state == R.MAV_LANDED_STATE_LANDING for m in client.take("EXTENDED_SYS_STATE"))
    assert ap.nav_state == "AUTO_LOITER"

    # takeoff to an AMSL altitude (param7), then disarm without taking off: COM_DISARM_PRFLT
    assert command(sim, client, R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    assert command(sim, client, R.MAV_CMD_NAV_TAKEOFF, *[NAN] * 6, ap.origin[2] + 4.0) == ACCEPTED
    sim.advance(9.0)
    assert abs(veh.position_m[2] + 4.0) < 0.1
    assert command(sim, client, R.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196) == ACCEPTED  # forced: even in the air
    assert not ap.armed
    sim.advance(3.0)  # falls to the ground
    assert command(sim, client, R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    t_arm = sim.t
    while ap.armed and sim.t < t_arm + 15.0:
        sim.advance(0.01)
    assert abs(sim.t - t_arm - ap.param("COM_DISARM_PRFLT")) < 0.05


# ----------------------------------------------------------------------------- offboard rules
def test_offboard_refused_without_a_setpoint_stream(make_sim):
    sim, client = make_sim()
    ap = sim.ap
    hold_sp = sp_local(ap.sysid, MASK_VELOCITY)
    # disarmed, PX4 takes Offboard without a stream and stays in Hold (measured on PX4 v1.16 SITL: ACCEPTED, its
    # HEARTBEAT Hold); armed, the mode change is refused (test_force_bit_acceleration_is_rejected)
    assert command(sim, client, R.MAV_CMD_DO_SET_MODE, 1, 6, 0) == ACCEPTED and ap.nav_state == "AUTO_LOITER"
    stream(sim, client, hold_sp, 0.3, rate_hz=20.0)
    assert 5.0 <= ap.setpoint_rate_hz("offboard") <= 7.0  # 6 in the last second
    assert command(sim, client, R.MAV_CMD_DO_SET_MODE, 1, 6, 0) == ACCEPTED
    hb = sim.wait_for(client, "HEARTBEAT", lambda m: decode_px4_custom_mode(m.custom_mode) == (6, 0), 0.05)
    assert hb is not None and hb.base_mode == 1 | 16  # OFFBOARD: custom + stabilize (attitude control)
    # a stream below 2 Hz is no stream: arming in OFFBOARD is refused 0.6 s after the last setpoint
    sim.advance(0.6)
    assert ap.nav_state == "OFFBOARD"  # COM_OF_LOSS_T (1 s) has not run out yet
    assert command(sim, client, R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == TEMP_REJECTED
    client.send(hold_sp)
    assert command(sim, client, R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    assert command(sim, client, R.MAV_CMD_COMPONENT_ARM_DISARM, 0) == ACCEPTED
    sim.advance(1.0)  # lost -> hold; then flying Offboard again needs a fresh stream
    assert ap.nav_state == "AUTO_LOITER" and ap.offboard_loss_events == 1
    assert command(sim, client, R.MAV_CMD_DO_SET_MODE, 1, 6, 0) == ACCEPTED and ap.nav_state == "AUTO_LOITER"


def test_force_bit_acceleration_is_rejected(make_sim):
    sim, client = make_sim(start=(0.0, 0.0, -3.0), armed=True)
    ap = sim.ap
    stream(sim, client, sp_local(ap.sysid, MASK_ACCELERATION | TM_FORCE, acc=(0.0, 0.0, -9.81)), 0.3)
    assert ap.rejected["force"] == 15 and ap.offboard_link.setpoints == 0
    assert command(sim, client, R.MAV_CMD_DO_SET_MODE, 1 | 128, 6, 0) == TEMP_REJECTED
    # the FORCE bit only matters when the acceleration is used (PX4)
    stream(sim, client, sp_local(ap.sysid, MASK_POSITION | TM_FORCE), 0.1)
    assert ap.offboard_link.setpoints == 5 and ap.rejected["force"] == 15


def test_nan_setpoints_are_ignored_and_counted(make_sim):
    sim, client = make_sim(start=(0.0, 0.0, -3.0), armed=True)
    ap = sim.ap
    good = sp_local(ap.sysid, MASK_VELOCITY, vel=(1.0, 0.0, 0.0))
    start_offboard(sim, client, good)
    bad = [
        sp_local(ap.sysid, MASK_VELOCITY, vel=(NAN, 0.0, 0.0)),
        sp_local(ap.sysid, MASK_VELOCITY, vel=(1.0, 0.0, 0.0), yaw=math.inf),
        sp_local(ap.sysid, MASK_ACCELERATION, acc=(0.0, NAN, 0.0)),
        sp_attitude(ap.sysid, (NAN, 0.0, 0.0, 0.0), 0.5),
    ]
    for i in range(200):  # 4 s: good and bad interleaved
        client.send(good if i % 2 else bad[i % 4])
        sim.advance(0.02)
        assert np.all(np.isfinite(sim.last_cmd[0].force_N))
    assert ap.rejected["nonfinite"] == 100
    assert abs(sim.vehicle.velocity_m_s[0] - 1.0) < 0.1
    # NaN in fields the mask ignores is fine
    client.send(sp_local(ap.sysid, MASK_VELOCITY, pos=(NAN, NAN, NAN), vel=(0.0, 0.0, 0.0), acc=(NAN, NAN, NAN)))
    sim.advance(0.02)
    assert ap.rejected["nonfinite"] == 100 and ap.nav_state == "OFFBOARD"
    # a stream of NaN only is a lost stream: Hold after COM_OF_LOSS_T, finite commands all along
    t_last = ap.last_setpoint_t
    for _ in range(75):
        client.send(bad[0])
        sim.advance(0.02)
        assert np.all(np.isfinite(sim.last_cmd[0].force_N))
    assert ap.nav_state == "AUTO_LOITER"
    assert ap.param("COM_OF_LOSS_T") <= ap.last_failsafe_t - t_last <= ap.param("COM_OF_LOSS_T") + 0.005
    # malformed datagrams are counted, not fatal
    client.send_raw(b"\xfd\x09garbage-not-mavlink")
    sim.advance(0.01)
    assert ap.rejected["malformed"] >= 1


# ----------------------------------------------------------------------------- setpoint semantics
def _px4_velocity_step_model(t_query, kp=1.8, ki=0.4, kd=0.2, dt=1e-4):
    """Independent linear model of PX4's horizontal velocity loop for a unit step:
    (1 + Kd) v' = Kp (1 - v) + I,  I' = Ki (1 - v)."""
    v = i_term = 0.0
    out, t = {}, 0.0
    for tq in sorted(t_query):
        while t < tq - 1e-12:
            e = 1.0 - v
            a = (kp * e + i_term) / (1.0 + kd)
            i_term += ki * e * dt
            v += a * dt
            t += dt
        out[tq] = v
    return out


def test_mavsdk_masks_position_velocity_acceleration(make_sim):
    sim, client = make_sim(start=(5.0, -2.0, -3.0), armed=True)  # LOCAL_NED origin = this start point
    ap, veh = sim.ap, sim.vehicle
    sim.advance(0.5)
    m = veh.mass_kg
    junk = (7.0, -9.0, 3.0)  # values in fields the masks tell the autopilot to ignore

    # position mask 2552: x, y, z, yaw used; velocity/acceleration/yaw rate ignored
    pos_sp = sp_local(ap.sysid, MASK_POSITION, pos=(2.0, -1.0, -1.0), vel=junk, acc=junk, yaw=0.3, yaw_rate=5.0)
    start_offboard(sim, client, pos_sp)
    stream(sim, client, pos_sp, 12.0)
    assert np.allclose(ap.local_ned(veh.position_m), [2.0, -1.0, -1.0], atol=0.03)
    assert np.allclose(veh.velocity_m_s, 0.0, atol=0.02) and abs(veh.yaw_rad - 0.3) < 1e-6
    lpn = sim.wait_for(client, "LOCAL_POSITION_NED")
    assert np.allclose([lpn.x, lpn.y, lpn.z], [2.0, -1.0, -1.0], atol=0.03)

    # velocity mask 2503: vx, vy, vz, yaw used; the response is PX4's PID (independent model)
    vel_cmd = np.array([1.0, -0.5, 0.0])
    vel_sp = sp_local(ap.sysid, MASK_VELOCITY, pos=junk, vel=tuple(vel_cmd), acc=junk, yaw=0.0, yaw_rate=5.0)
    t0 = sim.t
    checks = (0.5, 1.0, 2.0, 3.0, 5.0)
    model = _px4_velocity_step_model(checks)
    got = {}
    for tq in checks:
        stream(sim, client, vel_sp, t0 + tq - sim.t)
        got[tq] = veh.velocity_m_s.copy()
    for tq in checks:
        assert np.allclose(got[tq][:2], vel_cmd[:2] * model[tq], atol=0.015), (tq, got[tq], model[tq])
        assert abs(got[tq][2]) < 0.01
    assert abs(veh.yaw_rad) < 1e-6

    # acceleration mask 3135: afx, afy, afz used directly; F = m (a - g e3) (DESIGN)
    a_cmd = np.array([0.5, -0.3, -0.4])
    acc_sp = sp_local(ap.sysid, MASK_ACCELERATION, pos=junk, vel=junk, acc=tuple(a_cmd), yaw=2.0, yaw_rate=5.0)
    stream(sim, client, acc_sp, 0.1)
    a_wire = a_cmd.astype(np.float32).astype(float)  # MAVLink carries float32
    f_expect = m * (a_wire - GRAVITY_M_S2 * np.array([0.0, 0.0, 1.0]))
    assert np.allclose(sim.last_cmd[0].force_N, f_expect, rtol=0, atol=1e-9)
    v0, t0 = veh.velocity_m_s.copy(), sim.t
    stream(sim, client, acc_sp, 1.0)
    assert np.allclose((veh.velocity_m_s - v0) / (sim.t - t0), a_cmd, atol=2e-3)
    assert abs(veh.yaw_rad) < 1e-6  # yaw ignored by 3135: heading held


def test_velocity_setpoint_converges_and_body_ned_rotates_by_yaw(make_sim):
    sim, client = make_sim(start=(0.0, 0.0, -3.0), armed=True)
    ap, veh = sim.ap, sim.vehicle
    yaw_sp = sp_local(ap.sysid, MASK_VELOCITY, vel=(0.0, 0.0, 0.0), yaw=math.pi / 2)
    start_offboard(sim, client, yaw_sp)
    stream(sim, client, yaw_sp, 1.0)
    assert abs(veh.yaw_rad - math.pi / 2) < 1e-6  # MC_YAWRATE_MAX 200 deg/s: 0.45 s for 90 deg
    # BODY_NED (8): velocity in the heading frame; forward while facing east = east
    body_mask = 1479  # MAVSDK set_velocity_body: vx, vy, vz, yaw rate
    fwd = sp_local(ap.sysid, body_mask, frame=R.MAV_FRAME_BODY_NED, vel=(1.0, 0.0, -0.2), yaw=-1.0, yaw_rate=0.0)
    stream(sim, client, fwd, 20.0)
    assert np.allclose(veh.velocity_m_s, [0.0, 1.0, -0.2], atol=0.02)
    assert abs(veh.yaw_rad - math.pi / 2) < 1e-6
    # yaw left out (acceleration mask 3135): the last commanded heading is kept
    stream(sim, client, sp_local(ap.sysid, MASK_ACCELERATION, acc=(0.0, 0.0, 0.0)), 0.5)
    assert abs(veh.yaw_rad - math.pi / 2) < 1e-6
    # BODY_NED has no position: a position-only setpoint leaves axes uncontrolled -> rejected
    n = ap.rejected["incomplete"]
    stream(sim, client, sp_local(ap.sysid, MASK_POSITION, frame=R.MAV_FRAME_BODY_NED, pos=(1.0, 0.0, 0.0)), 0.1)
    assert ap.rejected["incomplete"] == n + 5
    stream(sim, client, sp_local(ap.sysid, MASK_POSITION, frame=R.MAV_FRAME_LOCAL_OFFSET_NED), 0.1)
    assert ap.rejected["frame"] == 5


def test_set_attitude_target(make_sim):
    sim, client = make_sim(start=(0.0, 0.0, -3.0), armed=True)
    ap, veh = sim.ap, sim.vehicle
    pitch = math.radians(-10.0)  # nose down: thrust tilts forward (north)
    q = quat_from_euler(0.0, pitch, 0.0)
    thrust = veh.mass_kg * GRAVITY_M_S2 / (math.cos(pitch) * veh.max_thrust_N)  # level flight
    att = sp_attitude(ap.sysid, q, thrust)
    start_offboard(sim, client, att)
    stream(sim, client, att, 0.1)
    cmd = sim.last_cmd[0]
    assert np.allclose(cmd.attitude_wxyz, q, atol=1e-6) and abs(cmd.thrust_fraction - thrust) < 1e-6
    t_n = thrust * veh.max_thrust_N
    assert np.allclose(cmd.force_N, [t_n * math.sin(-pitch), 0.0, -t_n * math.cos(pitch)], atol=1e-5)
    v0, t0 = veh.velocity_m_s.copy(), sim.t
    stream(sim, client, att, 1.0)
    acc = (veh.velocity_m_s - v0) / (sim.t - t0)
    assert np.allclose(acc, [GRAVITY_M_S2 * math.tan(-pitch), 0.0, 0.0], atol=1e-4)  # g tan(theta)
    # attitude ignored (bit 7): body rates integrated, here a yaw rate of 0.5 rad/s
    rates = sp_attitude(ap.sysid, (1.0, 0.0, 0.0, 0.0), thrust, mask=128, rates=(0.0, 0.0, 0.5))
    stream(sim, client, rates, 0.02)
    y0, t0 = yaw_of(sim.last_cmd[0].attitude_wxyz), sim.t
    stream(sim, client, rates, 1.0)
    assert abs(yaw_of(sim.last_cmd[0].attitude_wxyz) - y0 - 0.5 * (sim.t - t0)) < 0.01


def test_offboard_loss_holds_at_the_braking_point(make_sim):
    sim, client = make_sim(start=(0.0, 0.0, -3.0), armed=True)
    ap, veh = sim.ap, sim.vehicle
    v = 2.0
    sp = sp_local(ap.sysid, MASK_VELOCITY, vel=(v, 0.0, 0.0))
    start_offboard(sim, client, sp)
    stream(sim, client, sp, 8.0)
    client.take("HEARTBEAT")
    t_last = ap.last_setpoint_t
    while ap.nav_state == "OFFBOARD":
        sim.advance(0.001)
    t_loss = sim.t
    loss_after = t_loss - t_last
    assert ap.param("COM_OF_LOSS_T") < loss_after <= ap.param("COM_OF_LOSS_T") + ap.control_dt_s + 1e-9
    # Hold = PX4's braking stop point: p + v^2 / (2 MPC_ACC_HOR) along the velocity
    s = veh.state()
    expect = s.position_m + np.array([s.velocity_m_s[0] ** 2 / (2 * ap.param("MPC_ACC_HOR")), 0.0, 0.0])
    hb = sim.wait_for(client, "HEARTBEAT", timeout_s=0.01)
    assert hb is not None and decode_px4_custom_mode(hb.custom_mode) == HOLD_MODE
    sim.advance(10.0)
    assert np.allclose(veh.position_m, expect, atol=0.05) and np.allclose(veh.velocity_m_s, 0.0, atol=0.01)
    text = [m.text for m in client.take("STATUSTEXT")]
    assert any("offboard lost" in t for t in text)


def test_a_failsafe_keeps_the_users_intention_in_current_mode(make_sim):
    """PX4's CURRENT_MODE (streams/CURRENT_MODE.hpp): custom_mode is the nav state, intended_custom_mode the user's
    intention (vehicle_status.nav_state_user_intention).  An offboard loss flies Hold while the intention stays
    Offboard (what the agents' takeover watch tells a failsafe by), until the user asks for a mode."""
    from pymavlink.dialects.v20 import development

    sim, client = make_sim(start=(0.0, 0.0, -3.0), armed=True)
    ap = sim.ap
    client.mav = development.MAVLink(None, srcSystem=client.mav.srcSystem, srcComponent=client.mav.srcComponent)
    client.mav.robust_parsing = True
    offboard, hold = 6 << 16, 4 << 16 | 3 << 24
    sp = sp_local(ap.sysid, MASK_VELOCITY)
    start_offboard(sim, client, sp)
    client.command_long(ap.sysid, R.MAV_CMD_SET_MESSAGE_INTERVAL, 436, 100_000)
    client.send(sp)
    m = sim.wait_for(client, "CURRENT_MODE", timeout_s=0.6)
    assert m is not None and m.custom_mode == m.intended_custom_mode == offboard
    while ap.nav_state == "OFFBOARD":  # no more setpoints: COM_OF_LOSS_T later the failsafe's Hold
        sim.advance(0.01)
    m = sim.wait_for(client, "CURRENT_MODE", lambda m: m.custom_mode == hold, timeout_s=0.6)
    assert m is not None and m.intended_custom_mode == offboard
    hb = sim.wait_for(client, "HEARTBEAT", timeout_s=1.5)
    assert hb is not None and hb.system_status == R.MAV_STATE_CRITICAL  # vehicle_status.failsafe
    # the user asks for Hold: that ends the failsafe, and Hold is the intention now
    assert command(sim, client, R.MAV_CMD_DO_SET_MODE, 1, 4, 3) == ACCEPTED
    m = sim.wait_for(client, "CURRENT_MODE", lambda m: m.intended_custom_mode == hold, timeout_s=0.6)
    assert m is not None and m.custom_mode == hold
    hb = sim.wait_for(client, "HEARTBEAT", timeout_s=1.5)
    assert hb is not None and hb.system_status == R.MAV_STATE_ACTIVE


# ----------------------------------------------------------------------------- parameters
def test_parameters_are_served_and_used(make_sim):
    sim, client = make_sim(start=(0.0, 0.0, -3.0), armed=True)
    ap = sim.ap
    client.send(R.MAVLink_param_request_list_message(ap.sysid, 1))
    sim.advance(0.05)
    values = client.take("PARAM_VALUE")
    assert len(values) == len(PARAM_SPECS) and {v.param_index for v in values} == set(range(len(PARAM_SPECS)))
    assert all(v.param_count == len(PARAM_SPECS) for v in values)
    by_name = {v.param_id: v for v in values}
    assert by_name["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    assert by_name["MPC_XY_VEL_P_ACC"].param_value == pytest.approx(1.8)
    hte = by_name["MPC_USE_HTE"]  # INT32, PX4 bytewise encoding
    assert hte.param_type == R.MAV_PARAM_TYPE_INT32 and hte.param_value == 0.0
    sysid_bits = np.array([by_name["MAV_SYS_ID"].param_value], dtype=np.float32).view(np.int32)[0]
    assert sysid_bits == ap.sysid

    def pset(name, value, ptype=R.MAV_PARAM_TYPE_REAL32):
        wire = (
            float(np.array([value], dtype=np.int32).view(np.float32)[0]) if ptype == R.MAV_PARAM_TYPE_INT32 else value
        )
        client.send(R.MAVLink_param_set_message(ap.sysid, 1, name.encode(), wire, ptype))
        return sim.wait_for(client, "PARAM_VALUE", lambda m: m.param_id == name)

    assert pset("COM_OF_LOSS_T", 0.3).param_value == pytest.approx(0.3)
    assert pset("MPC_USE_HTE", 1, R.MAV_PARAM_TYPE_INT32).param_value == 0.0  # read-only: old value echoed
    assert pset("MPC_THR_MAX", 1.7).param_value == pytest.approx(1.0)  # out of range: refused
    client.send(R.MAVLink_param_request_read_message(ap.sysid, 1, b"MIS_TAKEOFF_ALT", -1))
    assert sim.wait_for(client, "PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT").param_value == 2.5

    sp = sp_local(ap.sysid, MASK_VELOCITY)
    start_offboard(sim, client, sp)
    t_last = ap.last_setpoint_t
    sim.advance(0.5)
    assert ap.nav_state == "AUTO_LOITER" and ap.last_failsafe_t - t_last == pytest.approx(0.3, abs=0.005)

    assert pset("COM_OBL_RC_ACT", 4, R.MAV_PARAM_TYPE_INT32) is not None  # offboard loss -> Land
    start_offboard(sim, client, sp)
    sim.advance(0.5)
    assert ap.nav_state == "AUTO_LAND"


# ----------------------------------------------------------------------------- frames
def test_local_and_global_positions_agree_through_the_origin(make_sim):
    origin = (47.397742, 8.545594, 488.0)
    start = np.array([10.0, -5.0, 0.0])
    sim, client = make_sim(
        start=tuple(start), origin_lat_deg=origin[0], origin_lon_deg=origin[1], origin_alt_m=origin[2]
    )
    ap = sim.ap
    yaw = math.radians(30.0)
    state = VehicleState(
        np.array([13.0, -1.0, -4.0]),
        np.array([1.0, 2.0, -0.5]),
        np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]),
        np.zeros(3),
        np.zeros(3),
        False,
    )
    client.pump()
    client.inbox.clear()
    for k in range(120):  # 2.4 s of telemetry about this one state
        ap.send_telemetry(10.0 + 0.02 * k, state)
    client.pump()
    lpn = client.take("LOCAL_POSITION_NED")[-1]
    assert np.allclose([lpn.x, lpn.y, lpn.z], [3.0, 4.0, -4.0], atol=1e-5)  # relative to its own start
    assert np.allclose([lpn.vx, lpn.vy, lpn.vz], [1.0, 2.0, -0.5], atol=1e-6)
    gpi = client.take("GLOBAL_POSITION_INT")[-1]
    # the project's one flat-earth mapping (towline.geo): WGS-84's equatorial radius, the same sphere the
    # JSBSim vehicles fly on (PX4's own map projection uses 6371 km; 0.1 % apart, mm at these ranges)
    m_per_deg_lat = 6378137.0 * math.pi / 180.0
    m_per_deg_lon = m_per_deg_lat * math.cos(math.radians(origin[0]))
    assert gpi.lat == round((origin[0] + 13.0 / m_per_deg_lat) * 1e7)  # shared-origin NED 13 m north
    assert gpi.lon == round((origin[1] - 1.0 / m_per_deg_lon) * 1e7)
    assert gpi.alt == 492000 and gpi.relative_alt == 4000  # AMSL mm; above home (= start)
    assert (gpi.vx, gpi.vy, gpi.vz, gpi.hdg) == (100, 200, -50, 3000)
    home = client.take("HOME_POSITION")[-1]
    assert (home.x, home.y, home.z) == (0.0, 0.0, 0.0)
    org = client.take("GPS_GLOBAL_ORIGIN")[-1]
    assert (org.latitude, org.longitude, org.altitude) == (home.latitude, home.longitude, home.altitude)
    # what an agent does: global -> shared NED, minus the local origin -> LOCAL_POSITION_NED
    p_shared = geodetic_to_ned(*origin, gpi.lat * 1e-7, gpi.lon * 1e-7, gpi.alt * 1e-3)
    p_origin = geodetic_to_ned(*origin, org.latitude * 1e-7, org.longitude * 1e-7, org.altitude * 1e-3)
    assert np.allclose(p_shared, [13.0, -1.0, -4.0], atol=0.01)
    assert np.allclose(p_shared - p_origin, [lpn.x, lpn.y, lpn.z], atol=0.02)
    att = client.take("ATTITUDE")[-1]
    assert abs(att.yaw - yaw) < 1e-6 and abs(att.roll) < 1e-9 and abs(att.pitch) < 1e-9
    aq = client.take("ATTITUDE_QUATERNION")[-1]
    assert np.allclose([aq.q1, aq.q2, aq.q3, aq.q4], state.quat_wxyz, atol=1e-7)
    sys_status = client.take("SYS_STATUS")[-1]  # what MAVSDK's health reads
    need = (
        R.MAV_SYS_STATUS_SENSOR_3D_GYRO
        | R.MAV_SYS_STATUS_SENSOR_3D_ACCEL
        | R.MAV_SYS_STATUS_SENSOR_3D_MAG
        | R.MAV_SYS_STATUS_SENSOR_GPS
    )
    assert sys_status.onboard_control_sensors_present & need == need
    assert sys_status.onboard_control_sensors_health & need == need


# ----------------------------------------------------------------------------- GCS link
def test_gcs_link_sees_several_autopilots_and_answers_any_peer():
    gcs_port = free_udp_port()
    listener = MavClient(bind_port=gcs_port)
    bases = free_port_bases(3)  # instances 0..2 = sysids 1..3, on free test ports
    gcs_base = bases["gcs_local_base"]
    pairs = []
    try:
        for i in range(3):
            veh = make_vehicle()
            pairs.append((make_autopilot(i, veh, gcs_remote_port=gcs_port, **bases), veh))
        sim = LockstepSim(pairs)
        sim.clients.append(listener)
        sim.advance(1.2)
        hbs = listener.take("HEARTBEAT")
        assert {m.get_srcSystem() for m in hbs} == {1, 2, 3}
        assert all(m.get_srcComponent() == 1 and m.autopilot == R.MAV_AUTOPILOT_PX4 for m in hbs)
        assert listener.senders == {(HOST, gcs_base + i) for i in range(3)}
        # a second GCS on another port, talking to sysid 2's GCS link, is answered there
        peer = MavClient(dest=(HOST, gcs_base + 1))
        sim.clients.append(peer)
        peer.send(R.MAVLink_param_request_read_message(2, 1, b"MAV_SYS_ID", -1))
        pv = sim.wait_for(peer, "PARAM_VALUE")
        assert pv is not None and pv.get_srcSystem() == 2
        sim.advance(1.1)
        assert {m.get_srcSystem() for m in peer.take("HEARTBEAT")} == {2}
        assert {m.get_srcSystem() for m in listener.take("HEARTBEAT")} == {1, 2, 3}
        # and the link takes setpoints and commands like the offboard one (PX4: any link)
        peer.send(R.MAVLink_command_long_message(2, 1, R.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        assert sim.wait_for(peer, "COMMAND_ACK").result == ACCEPTED and pairs[1][0].armed
        peer.send(sp_local(2, MASK_VELOCITY))
        sim.advance(0.01)
        assert pairs[1][0].gcs_link.setpoints == 1 and pairs[1][0].offboard_link.setpoints == 0
    finally:
        for ap, _ in pairs:
            ap.close()
        listener.close()


def test_tap_sees_every_datagram_sent_and_received(make_sim):
    sim, client = make_sim()
    ap = sim.ap
    n_before = len(sim.taps)
    assert command(sim, client, R.MAV_CMD_REQUEST_MESSAGE, R.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == ACCEPTED
    rx = mavlink.MAVLink(None, 255, 0)
    rx.robust_parsing = True
    msgs = [m for b in sim.taps[n_before:] for m in rx.parse_buffer(b) or ()]
    kinds = {(m.get_srcSystem(), m.get_type()) for m in msgs}
    assert (245, "COMMAND_LONG") in kinds  # received
    assert (ap.sysid, "COMMAND_ACK") in kinds and (ap.sysid, "AUTOPILOT_VERSION") in kinds  # sent
    sent_by_ap = sum(1 for m in msgs if m.get_srcSystem() == ap.sysid)
    assert sent_by_ap >= 2
