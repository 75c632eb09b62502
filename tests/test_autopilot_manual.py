"""MANUAL_CONTROL in PX4's Position and Altitude modes on the embedded autopilot (issue 19), lockstep, real UDP.

Independent answers: the stick scaling PX4 v1.16 documents and codes (Position: a stick's steady speed
MPC_VEL_MANUAL times the stick after the MPC_HOLD_DZ deadzone and the MPC_XY_MAN_EXPO curve, the identity of
StickAccelerationXY's drag, 2 MPC_ACC_HOR / MPC_VEL_MANUAL, against its acceleration, 2 MPC_ACC_HOR times the
stick; Altitude: stick g tan(MPC_MAN_TILT_MAX) from the raw stick; MPC_Z_VEL_MAX_UP for full throttle), PX4's own
expo written out here as a polynomial, and PX4's manual control loss action (NAV_RCL_ACT 2: Return).
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink
from test_autopilot_navigator import command, sim_factory  # noqa: F401 - the fixture, shared

from sim_bridge.vehicles import GRAVITY_M_S2

R = mavlink
ACCEPTED, TEMP_REJECTED = R.MAV_RESULT_ACCEPTED, R.MAV_RESULT_TEMPORARILY_REJECTED


def sticks(sim, client, seconds, x=0, y=0, z=500, r=0, rec=None):
    """MANUAL_CONTROL at 20 Hz (a joystick's rate) while the simulation runs; the sim time of the last one."""
    t_end = sim.t + seconds
    t_sent = sim.t
    while sim.t < t_end - 1e-9:
        client.send(R.MAVLink_manual_control_message(sim.ap.sysid, x, y, z, r, 0))
        t_sent = sim.t
        sim.advance(0.05)
        if rec is not None:
            s = sim.vehicle.state()
            rec.append((sim.t, s.position_m.copy(), s.velocity_m_s.copy()))
    return t_sent


def expo_stick(stick: float, expo: float = 0.6, dz: float = 0.1) -> float:
    """PX4's MPC_HOLD_DZ deadzone then its MPC_XY_MAN_EXPO curve (defaults 0.1, 0.6), for a stick outside the
    deadzone: x = (|s| - dz) / (1 - dz), (1 - e) x + e x^3."""
    x = (abs(stick) - dz) / (1.0 - dz)
    return (1.0 - expo) * x + expo * x**3


def test_position_mode_flies_the_sticks_and_fails_over_to_return(sim_factory):  # noqa: F811
    sim, client = sim_factory()
    ap = sim.ap
    # disarmed, Position is taken without sticks (PX4 v1.16, measured) and the arming in it refused until they come
    assert command(sim, client, R.MAV_CMD_DO_SET_MODE, 1, 3, 0) == ACCEPTED
    assert ap.nav_state == "POSCTL"
    assert command(sim, client, R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == TEMP_REJECTED
    sticks(sim, client, 0.3)
    assert command(sim, client, R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    rec = []
    sticks(sim, client, 6.0, z=1000, rec=rec)  # full throttle: climb at MPC_Z_VEL_MAX_UP
    vz = np.array([r[2][2] for r in rec if r[0] > rec[0][0] + 5.0])
    # 3 %: the tail of PX4's velocity-PID step overshoot (its slow integrator pole; test_autopilot_mavsdk.py)
    assert abs(-vz.mean() - ap.param("MPC_Z_VEL_MAX_UP")) < 0.03 * ap.param("MPC_Z_VEL_MAX_UP")
    rec = []
    sticks(sim, client, 5.0, rec=rec)  # centred: the altitude held
    z = np.array([r[1][2] for r in rec if r[0] > rec[0][0] + 3.0])
    assert np.ptp(z) < 0.05
    rec = []
    stick = 550  # half stick after the deadzone: 0.275 after the expo
    sticks(sim, client, 15.0, x=stick, rec=rec)
    v = np.array([r[2] for r in rec if r[0] > rec[0][0] + 12.0])
    v_want = expo_stick(stick / 1000) * ap.param("MPC_VEL_MANUAL")  # nose north: forward is north
    # 12 s in, the drag's time constant (MPC_VEL_MANUAL / (2 MPC_ACC_HOR) = 1.7 s) has left 0.1 % of the step;
    # 3 %: the velocity loop's tail (its slow integrator pole, as for the climb above)
    assert abs(v[:, 0].mean() - v_want) < 0.03 * v_want and np.abs(v[:, 1]).max() < 0.05
    early = np.array([r[2][0] for r in rec if r[0] <= rec[0][0] + 1.0])
    assert early.max() < 0.5 * v_want  # an acceleration, not a velocity step: 1 s in, well short of it
    rec = []
    t_last = sticks(sim, client, 15.0, rec=rec)  # released: brakes, holds the point below MPC_HOLD_MAX_XY
    p = np.array([r[1] for r in rec if r[0] > rec[0][0] + 13.0])
    assert np.max(np.linalg.norm(p - p[-1], axis=1)) < 0.05
    sim.advance(1.0)  # no more sticks: manual control lost -> NAV_RCL_ACT 2, Return
    assert ap.nav_state == "AUTO_RTL"
    # the autopilot reads the last MANUAL_CONTROL at the next poll (one 4 ms step) and checks every control tick
    assert ap.param("COM_RC_LOSS_T") <= ap.last_failsafe_t - t_last <= ap.param("COM_RC_LOSS_T") + 0.01


def test_altitude_mode_tilts_with_the_sticks(sim_factory):  # noqa: F811
    sim, client = sim_factory()
    ap = sim.ap
    sticks(sim, client, 0.3)
    assert command(sim, client, R.MAV_CMD_DO_SET_MODE, 1, 2, 0) == ACCEPTED
    assert ap.nav_state == "ALTCTL"
    assert command(sim, client, R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    sticks(sim, client, 4.0, z=1000)
    sticks(sim, client, 3.0)
    rec = []
    stick = -550  # half stick left
    sticks(sim, client, 2.0, y=stick, rec=rec)
    t = np.array([r[0] for r in rec])
    v = np.array([r[2] for r in rec])
    late = t > t[0] + 0.5
    a_east = np.polyfit(t[late], v[late, 1], 1)[0]
    # StickTiltXY: the raw stick (no deadzone), times tan(MPC_MAN_TILT_MAX) g
    a_want = stick / 1000 * math.tan(math.radians(ap.param("MPC_MAN_TILT_MAX"))) * GRAVITY_M_S2
    assert abs(a_east - a_want) < 0.03 * abs(a_want)  # no position or velocity hold in Altitude mode
    assert np.abs(v[:, 2]).max() < 0.1  # altitude held meanwhile
