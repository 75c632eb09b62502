"""The embedded autopilot: one PX4-compatible MAVLink endpoint per simulated vehicle.

``EmbeddedAutopilot`` is wired like PX4 SITL instance ``i`` (0-based) and behaves like PX4
(v1.16, with PX4's own SIH simulator as the reference) for offboard use, so that a stock
MAVSDK or pymavlink script flies it unmodified:

* Links (UDP, loopback, non-blocking): the offboard/API link is bound to
  ``host:14580+i`` and sends to ``host:14540+i`` for ``i <= 9`` and ``host:14700+i`` from
  ``i = 10`` on (Towline's rule, DESIGN.md: PX4 itself sends every instance above 9 to 14549);
  the GCS link is bound to ``host:18570+i`` and sends to ``host:14550``.  Like PX4, each link
  also answers whoever talks to it: every address heard from in the last ``PEER_TIMEOUT_S``
  gets the link's traffic too.  MAVLink 2, unsigned (MAVSDK has no signing), sysid ``i+1``,
  compid 1 (MAV_COMP_ID_AUTOPILOT1), type quadrotor, autopilot PX4.
* ``poll(t_s)`` drains the sockets and handles every message (commands are acknowledged at
  once); ``update(t_s, state)`` runs the flight modes and the position/velocity/acceleration
  controller at ``control_rate_hz`` and returns the ``VehicleCommand`` for the vehicle model
  (held between control ticks); ``send_telemetry(t_s, state)`` streams, rate-limited per
  link and message (call it every server tick).  ``t_s`` is the simulation clock: it is the
  autopilot's boot clock (``time_boot_ms``) and every timeout runs on it.
* Flight modes (PX4 ``nav_state``): AUTO_LOITER (Hold), AUTO_TAKEOFF, AUTO_LAND, OFFBOARD.
  Modes that need RC (MANUAL, ALTCTL, POSCTL, STABILIZED, ACRO) and the ones not simulated
  (MISSION, RTL) are rejected with MAV_RESULT_TEMPORARILY_REJECTED, as PX4 rejects a mode
  whose requirements are not met.
* Control (PX4 ``PositionControl`` structure, ``MPC_*`` gains and limits from the parameter
  table): position -> velocity (P), velocity -> acceleration (PID with PX4's anti-windup),
  acceleration feed-forward added, then the thrust force ``F = m (a_sp - g e3)`` -- gravity
  compensated and nothing else, as PX4 with ``MPC_USE_HTE = 0`` and an exact hover thrust --
  clipped with vertical priority to ``MPC_THR_MAX`` x max thrust, ``MPC_THR_MIN`` and the tilt
  limit ``min(MPC_TILTMAX_AIR, vehicle max tilt)``, then ``limit_force``.  While landed and
  not asked to climb, the output is idle thrust and the integrators are reset (PX4's takeoff
  handling).
* Frames: the vehicle state is in the shared world NED frame (scenario origin).  Like PX4,
  LOCAL_POSITION_NED and the LOCAL_NED setpoint frame have their origin at the vehicle's own
  start point (``start_ned_m``); GLOBAL_POSITION_INT, HOME_POSITION and GPS_GLOBAL_ORIGIN
  give the mapping to the shared origin.  Geodetic coordinates use a flat-earth (local
  tangent plane, equirectangular) conversion about the shared origin, the project's one
  mapping (``towline.geo``, also the agents') -- see ``ned_to_geodetic``; its error is far below
  the degE7 (1.1 cm) quantisation within a few km of the origin.

Deviations from PX4, on purpose: a setpoint with a NaN/inf in a field its type_mask uses is
dropped and counted (PX4 treats NaN as "not controlled"), as is one that leaves an axis
without any setpoint (PX4 would fail its controller's input check) and one beyond the physical
ranges ``MAX_SETPOINT_*`` (``out_of_range``; PX4 takes any finite value); a HEARTBEAT is also sent
at once when the mode or arming state changes (PX4 waits for the next 1 Hz one), so clients
see mode changes within milliseconds; forced arming (param2 = 21196) skips the checks.

Hostile traffic (issue 15) costs a bounded amount per ``poll``: a datagram longer than PX4's receive
buffer (``MAX_DATAGRAM_BYTES``) is dropped whole (``oversized``), each link reads at most
``POLL_MAX_BYTES`` and stops after ``POLL_BUDGET_S`` (the rest waits in the socket for the next poll; each cut
is counted in the link's ``budget_hits``); a parameter list (34 replies) is sent at most
once per ``PARAM_LIST_INTERVAL_S`` per requesting system/component and ``PARAM_LISTS_PER_INTERVAL`` times per
link (further requests: ``rate_limited``).  Only an address that sent a whole, valid MAVLink frame becomes a
peer, and a link keeps at most ``MAX_PEERS`` of them (more: ``peers_refused``, logged once per link).
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.vehicles import GRAVITY_M_S2, IDLE, VehicleCommand, VehicleState
from towline.attitude import quat_multiply, quat_to_dcm
from towline.faults import FaultInjector
from towline.geo import geodetic_from_ned, ned_from_geodetic
from towline.mavlink_signing import decode_datagram

Array = np.ndarray
Tap = Callable[[bytes], None]
log = logging.getLogger(__name__)

# --------------------------------------------------------------------------------------
# Wiring
# --------------------------------------------------------------------------------------
OFFBOARD_LOCAL_BASE = 14580
OFFBOARD_REMOTE_BASE = 14540
OFFBOARD_REMOTE_BASE_HIGH = 14700  # Towline: instances >= 10 send to 14700+i (PX4: all to 14549)
GCS_LOCAL_BASE = 18570
GCS_REMOTE_PORT = 14550
PEER_TIMEOUT_S = 10.0  # an address that talked to a link keeps getting its traffic this long
MAX_PEERS = 8  # per link: a GCS, a MAVSDK script, a logger... each gets every stream, so the count is bounded
MAX_DATAGRAM_BYTES = 1600  # PX4's MavlinkReceiver reads UDP into a 1600-byte buffer; a MAVLink 2 frame is <= 280
POLL_MAX_BYTES = 32768  # per link per poll: ~100x what a 100 Hz setpoint stream and a GCS bring in one
POLL_BUDGET_S = 0.001  # per link per poll: a server step is 1-2 ms, and a few vehicles' polls share each one
PARAM_LIST_INTERVAL_S = 1.0  # a full parameter list per source at most this often (QGC/MAVSDK ask once on connect)
PARAM_LISTS_PER_INTERVAL = 4  # ... and per link, whatever the sources claim to be (a sysid costs nothing to forge)
COMP_ID = mavlink.MAV_COMP_ID_AUTOPILOT1


def offboard_remote_port(
    instance: int, base: int = OFFBOARD_REMOTE_BASE, base_high: int = OFFBOARD_REMOTE_BASE_HIGH
) -> int:
    """The port instance ``i`` sends its offboard link to: ``base+i`` for i <= 9, ``base_high+i`` after."""
    if instance < 0:
        raise ValueError("instance must be >= 0")
    return base + instance if instance <= 9 else base_high + instance


# --------------------------------------------------------------------------------------
# PX4 custom mode (src/modules/commander/px4_custom_mode.h)
# --------------------------------------------------------------------------------------
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
SUB_READY, SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND = 1, 2, 3, 4, 5, 6

# nav_state -> (main, sub); names as PX4's vehicle_status NAVIGATION_STATE_*
NAV_STATES: dict[str, tuple[int, int]] = {
    "AUTO_LOITER": (MAIN_AUTO, SUB_LOITER),
    "AUTO_TAKEOFF": (MAIN_AUTO, SUB_TAKEOFF),
    "AUTO_LAND": (MAIN_AUTO, SUB_LAND),
    "OFFBOARD": (MAIN_OFFBOARD, 0),
}


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """HEARTBEAT.custom_mode of PX4: ``main_mode << 16 | sub_mode << 24``."""
    return (main_mode & 0xFF) << 16 | (sub_mode & 0xFF) << 24


def decode_px4_custom_mode(custom_mode: int) -> tuple[int, int]:
    """(main_mode, sub_mode) of a PX4 HEARTBEAT.custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


# --------------------------------------------------------------------------------------
# Flat-earth geodetic conversion about the shared origin
# --------------------------------------------------------------------------------------
def ned_to_geodetic(
    origin_lat_deg: float, origin_lon_deg: float, origin_alt_m: float, ned_m
) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_m AMSL) of a point ``ned_m`` metres from the origin: the
    project's one flat-earth mapping (``towline.geo``), which the agents invert."""
    return geodetic_from_ned(ned_m, (origin_lat_deg, origin_lon_deg, origin_alt_m))


def geodetic_to_ned(
    origin_lat_deg: float, origin_lon_deg: float, origin_alt_m: float, lat_deg: float, lon_deg: float, alt_m: float
) -> Array:
    """Inverse of ``ned_to_geodetic``."""
    return ned_from_geodetic(lat_deg, lon_deg, alt_m, (origin_lat_deg, origin_lon_deg, origin_alt_m))


# --------------------------------------------------------------------------------------
# Parameters (PX4 names, types and defaults unless noted); every one is used below.
# --------------------------------------------------------------------------------------
_INT, _REAL = mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_REAL32


@njit(cache=True)
def _pv_control_kernel(dt, pos, vel, acc_meas, pos_sp, vel_ff, acc_ff, lim_h, lim_up, lim_dn, gains, m, g, t_max,
                       t_min, tilt, vel_int, out, xy_margin=0.0):  # fmt: skip
    """Compiled ``EmbeddedAutopilot._position_velocity_control`` (PX4 PositionControl, see there): writes the
    thrust force to ``out[0:3]`` and the limited velocity setpoint to ``out[3:6]``; updates ``vel_int`` in place.
    ``gains``: MPC_XY_P, MPC_Z_P, MPC_{XY,Z}_VEL_P_ACC, MPC_{XY,Z}_VEL_I_ACC, MPC_{XY,Z}_VEL_D_ACC;
    ``xy_margin``: the thrust (N) kept for the horizontal when the vertical saturates (MPC_THR_XY_MARG)."""
    pgain = (gains[0], gains[0], gains[1])
    kp = (gains[2], gains[2], gains[3])
    ki = (gains[4], gains[4], gains[5])
    kd = (gains[6], gains[6], gains[7])
    vel_sp = np.empty(3)
    vp0 = np.empty(3)
    for k in range(3):
        vsp = (pos_sp[k] - pos[k]) * pgain[k]  # NaN where no position setpoint
        a, b = vel_ff[k], vsp
        vel_sp[k] = (a + b if b == b else a) if a == a else b  # addIfNotNan
        vp0[k] = vsp if vsp == vsp else 0.0
    if np.isfinite(vel_sp[0]) and np.isfinite(vel_sp[1]):  # ControlMath::constrainXY(v0, v1, vmax)
        v0x, v0y = vp0[0], vp0[1]
        v1x, v1y = vel_sp[0] - v0x, vel_sp[1] - v0y
        sx, sy = v0x + v1x, v0y + v1y
        if math.hypot(sx, sy) > lim_h:
            n0 = math.hypot(v0x, v0y)
            if n0 >= lim_h:
                sx, sy = v0x / n0 * lim_h, v0y / n0 * lim_h
            elif math.hypot(v1x - v0x, v1y - v0y) < 1e-3:
                sx, sy = v0x / max(n0, 1e-9) * lim_h, v0y / max(n0, 1e-9) * lim_h
            elif n0 < 1e-3:
                n1 = max(math.hypot(v1x, v1y), 1e-9)
                sx, sy = v1x / n1 * lim_h, v1y / n1 * lim_h
            else:
                n1 = math.hypot(v1x, v1y)
                ux, uy = v1x / n1, v1y / n1
                mm = ux * v0x + uy * v0y
                c = v0x * v0x + v0y * v0y - lim_h * lim_h
                r = -mm + math.sqrt(max(mm * mm - c, 0.0))
                sx, sy = v0x + ux * r, v0y + uy * r
        vel_sp[0], vel_sp[1] = sx, sy
    if np.isfinite(vel_sp[2]):
        vel_sp[2] = min(max(vel_sp[2], -lim_up), lim_dn)
    vel_int[2] = min(max(vel_int[2], -g), g)
    # horizontal: no more than the thrust can deliver sideways (t_max / m); PX4 relies on its tracking
    # anti-windup alone, which an absurd feed-forward defeats (issue 15: afx = 1e38 wound it beyond recovery)
    ih = math.hypot(vel_int[0], vel_int[1])
    ih_max = t_max / m
    if ih > ih_max:
        vel_int[0] *= ih_max / ih
        vel_int[1] *= ih_max / ih
    vel_err = np.empty(3)
    acc_sp = np.empty(3)
    for k in range(3):
        vel_err[k] = vel_sp[k] - vel[k]
        add = vel_err[k] * kp[k] + vel_int[k] - acc_meas[k] * kd[k]
        a = acc_ff[k]
        v = (a + add if add == add else a) if a == a else add
        acc_sp[k] = v if v == v else 0.0
    f = np.empty(3)
    for k in range(3):
        f[k] = m * acc_sp[k]
    f[2] -= m * g
    f[2] = min(f[2], -t_min)
    # PX4 PositionControl::_accelerationControl: the vertical has priority, but keeps MPC_THR_XY_MARG of the
    # thrust for the horizontal (measured on PX4 v1.16 at saturation: 0.300 horizontal, 0.954 vertical of the
    # maximum; docs/px4-conformance.md); then the horizontal gets what is left
    z_cap = math.sqrt(max(t_max * t_max - min(math.hypot(f[0], f[1]), xy_margin) ** 2, 0.0))
    f[2] = max(f[2], -z_cap)
    h_max = min(abs(f[2]) * math.tan(tilt), math.sqrt(max(t_max * t_max - f[2] * f[2], 0.0)))
    hn = math.hypot(f[0], f[1])
    if hn > h_max:
        f[0] *= h_max / hn
        f[1] *= h_max / hn
    # limit_force (sim_bridge.vehicles)
    up = -f[2]
    if up <= 0.0:
        f[0] = f[1] = f[2] = 0.0
    else:
        horiz = math.hypot(f[0], f[1])
        max_h = up * math.tan(tilt)
        if horiz > max_h:
            f[0] *= max_h / horiz
            f[1] *= max_h / horiz
        n = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
        if n > t_max:
            for k in range(3):
                f[k] *= t_max / n
    at_min = f[2] >= -t_min * 1.0001
    at_max = f[2] <= -z_cap * 0.9999
    if np.isfinite(vel_err[2]) and ((at_min and vel_err[2] >= 0.0) or (at_max and vel_err[2] <= 0.0)):
        vel_err[2] = 0.0
    apx, apy = f[0] / m, f[1] / m
    ax, ay = acc_sp[0], acc_sp[1]
    if ax * ax + ay * ay > apx * apx + apy * apy:
        lx, ly = apx, apy
    else:
        lx, ly = ax, ay
    vel_err[0] -= (2.0 / kp[0]) * (ax - lx)
    vel_err[1] -= (2.0 / kp[0]) * (ay - ly)
    for k in range(3):
        e = vel_err[k] if vel_err[k] == vel_err[k] else 0.0
        vel_int[k] += e * ki[k] * dt
    for k in range(3):
        out[k] = f[k]
        out[3 + k] = vel_sp[k]


@dataclass(frozen=True)
class ParamSpec:
    name: str
    type: int
    default: float
    lo: float
    hi: float
    read_only: bool = False


PARAM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("COM_DISARM_LAND", _REAL, 2.0, -1.0, 20.0),  # s landed before auto-disarm (<= 0 off)
    ParamSpec("COM_DISARM_PRFLT", _REAL, 10.0, -1.0, 60.0),  # s armed without takeoff before disarm
    ParamSpec("COM_OBL_RC_ACT", _INT, 5, 0, 7),  # offboard loss action; PX4 default 0 (Position)
    ParamSpec("COM_OF_LOSS_T", _REAL, 1.0, 0.0, 60.0),  # s without setpoint -> offboard lost
    ParamSpec("LNDMC_TRIG_TIME", _REAL, 1.0, 0.1, 10.0),  # s of ground contact -> landed
    ParamSpec("MAV_COMP_ID", _INT, COMP_ID, 1, 255, True),
    ParamSpec("MAV_SYS_ID", _INT, 1, 1, 255, True),  # set per instance
    ParamSpec("MC_YAWRATE_MAX", _REAL, 200.0, 0.0, 1800.0),  # deg/s, offboard yaw slew
    ParamSpec("MIS_TAKEOFF_ALT", _REAL, 2.5, 0.0, 1000.0),  # m above home
    ParamSpec("MPC_ACC_DOWN_MAX", _REAL, 3.0, 0.5, 15.0),  # auto modes, m/s^2
    ParamSpec("MPC_ACC_HOR", _REAL, 3.0, 0.5, 15.0),  # auto modes, m/s^2 (also braking distance)
    ParamSpec("MPC_ACC_UP_MAX", _REAL, 4.0, 0.5, 15.0),  # auto modes, m/s^2
    ParamSpec("MPC_LAND_SPEED", _REAL, 0.7, 0.1, 5.0),  # m/s
    ParamSpec("MPC_THR_MAX", _REAL, 1.0, 0.0, 1.0),  # fraction of max thrust
    ParamSpec("MPC_THR_MIN", _REAL, 0.12, 0.0, 0.5),  # fraction of max thrust (airborne)
    ParamSpec("MPC_THR_XY_MARG", _REAL, 0.3, 0.0, 0.5),  # fraction of max thrust kept for the horizontal
    ParamSpec("MPC_TILTMAX_AIR", _REAL, 45.0, 1.0, 89.0),  # deg
    ParamSpec("MPC_TKO_SPEED", _REAL, 1.5, 0.1, 5.0),  # m/s
    ParamSpec("MPC_USE_HTE", _INT, 0, 0, 1, True),  # PX4 default 1; Towline needs 0 (see reference)
    ParamSpec("MPC_XY_CRUISE", _REAL, 5.0, 0.5, 20.0),  # auto modes, m/s
    ParamSpec("MPC_XY_P", _REAL, 0.95, 0.0, 5.0),
    ParamSpec("MPC_XY_VEL_D_ACC", _REAL, 0.2, 0.0, 2.0),
    ParamSpec("MPC_XY_VEL_I_ACC", _REAL, 0.4, 0.0, 60.0),
    ParamSpec("MPC_XY_VEL_MAX", _REAL, 12.0, 0.0, 20.0),
    ParamSpec("MPC_XY_VEL_P_ACC", _REAL, 1.8, 0.1, 5.0),
    ParamSpec("MPC_YAWRAUTO_MAX", _REAL, 45.0, 0.0, 360.0),  # deg/s, auto modes yaw slew
    ParamSpec("MPC_Z_P", _REAL, 1.0, 0.0, 5.0),
    ParamSpec("MPC_Z_VEL_D_ACC", _REAL, 0.0, 0.0, 2.0),
    ParamSpec("MPC_Z_VEL_I_ACC", _REAL, 2.0, 0.0, 3.0),
    ParamSpec("MPC_Z_VEL_MAX_DN", _REAL, 1.5, 0.5, 4.0),
    ParamSpec("MPC_Z_VEL_MAX_UP", _REAL, 3.0, 0.5, 8.0),
    ParamSpec("MPC_Z_VEL_P_ACC", _REAL, 4.0, 2.0, 15.0),
    ParamSpec("MPC_Z_V_AUTO_DN", _REAL, 1.5, 0.5, 4.0),
    ParamSpec("MPC_Z_V_AUTO_UP", _REAL, 3.0, 0.5, 8.0),
    ParamSpec("NAV_MC_ALT_RAD", _REAL, 0.8, 0.05, 10.0),  # m, takeoff altitude reached
)
_PARAM_INDEX = {p.name: i for i, p in enumerate(PARAM_SPECS)}


# COM_OF_LOSS_T for a towing mission, PX4 and the embedded autopilot alike (PX4's default: 1 s).  Until it runs out
# the autopilot keeps flying the last setpoint, and a cable law's last setpoint is no hover: a leader's carries
# its pilot tone (agents.liveness, 3 N on a 1 kg vehicle) at whatever phase the agent died in.  Measured on PX4
# (ULog of a leader killed at mission t = 12 s): the frozen acceleration setpoint had 30 % less thrust than hover,
# the vehicle sank 1.9 m in the 1 s before Hold, slackened its cable and the payload fell.  0.3 s keeps that sink
# to ~0.15 m and is still 18 setpoint periods of the slowest agent link measured (62 Hz, 13 PX4 on two cores).
MISSION_OFFBOARD_LOSS_S = 0.3


def thrust_min_fraction(mass_kg: float, max_thrust_N: float, gravity_m_s2: float = GRAVITY_M_S2) -> float:
    """``MPC_THR_MIN`` for a vehicle: PX4's default 0.12 of the maximum thrust, or half the vehicle's own hover
    thrust where that is less (at least PX4's floor of 0.05).  A vehicle powered for its cable's load (100 N for
    a 1 kg vehicle under 46 N of cable) would otherwise never get below its own weight once the load is off: it
    could not come down to land beside the payload."""
    return max(0.05, min(0.12, 0.5 * mass_kg * gravity_m_s2 / max_thrust_N))


def _param_to_wire(spec: ParamSpec, value: float) -> float:
    """PX4 encodes INT32 parameters bytewise in PARAM_VALUE.param_value."""
    if spec.type == _INT:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def _param_from_wire(spec: ParamSpec, value: float) -> float:
    if spec.type == _INT:
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return float(value)


# --------------------------------------------------------------------------------------
# Telemetry streams and default rates (Hz).  PX4 SITL starts the offboard link in the
# "onboard" profile and the GCS link in "normal" (src/modules/mavlink/mavlink_main.cpp);
# the values are PX4's except ATTITUDE on the offboard link (PX4: 100 Hz).
# --------------------------------------------------------------------------------------
STREAM_IDS: dict[str, int] = {
    "HEARTBEAT": mavlink.MAVLINK_MSG_ID_HEARTBEAT,
    "SYS_STATUS": mavlink.MAVLINK_MSG_ID_SYS_STATUS,
    "EXTENDED_SYS_STATE": mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "LOCAL_POSITION_NED": mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "ATTITUDE_QUATERNION": mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "ATTITUDE": mavlink.MAVLINK_MSG_ID_ATTITUDE,
    "GLOBAL_POSITION_INT": mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "GPS_RAW_INT": mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
    "HOME_POSITION": mavlink.MAVLINK_MSG_ID_HOME_POSITION,
    "GPS_GLOBAL_ORIGIN": mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
    "BATTERY_STATUS": mavlink.MAVLINK_MSG_ID_BATTERY_STATUS,
    "VFR_HUD": mavlink.MAVLINK_MSG_ID_VFR_HUD,
}
_STREAM_NAMES = {v: k for k, v in STREAM_IDS.items()}
ONBOARD_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
    "LOCAL_POSITION_NED": 30.0,
    "ATTITUDE_QUATERNION": 50.0,
    "ATTITUDE": 50.0,
    "GLOBAL_POSITION_INT": 50.0,
    "GPS_RAW_INT": 5.0,
    "HOME_POSITION": 0.5,
    "GPS_GLOBAL_ORIGIN": 1.0,
    "BATTERY_STATUS": 0.5,
    "VFR_HUD": 10.0,
}
NORMAL_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    "LOCAL_POSITION_NED": 1.0,
    "ATTITUDE_QUATERNION": 10.0,
    "ATTITUDE": 15.0,
    "GLOBAL_POSITION_INT": 5.0,
    "GPS_RAW_INT": 1.0,
    "HOME_POSITION": 0.5,
    "GPS_GLOBAL_ORIGIN": 1.0,
    "BATTERY_STATUS": 0.5,
    "VFR_HUD": 4.0,
}
# messages REQUEST_MESSAGE can ask for, on top of the streams
_REQUESTABLE = set(STREAM_IDS.values()) | {mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION}
_STATELESS = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS,
    mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
}

# SYS_STATUS sensor bits PX4 reports for a healthy quadrotor with GNSS (MAVSDK's health needs
# GYRO, ACCEL, MAG and GPS present+healthy; PREARM_CHECK healthy = armable).
_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
)
_PREARM = mavlink.MAV_SYS_STATUS_PREARM_CHECK

CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
)
FLIGHT_SW_VERSION = (1 << 24) | (16 << 16) | (0 << 8) | mavlink.FIRMWARE_VERSION_TYPE_DEV  # "1.16.0 dev"

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (ignore flags) and SET_ATTITUDE_TARGET bits
TM_X, TM_Y, TM_Z, TM_VX, TM_VY, TM_VZ, TM_AX, TM_AY, TM_AZ = 1, 2, 4, 8, 16, 32, 64, 128, 256
TM_FORCE, TM_YAW, TM_YAW_RATE = 512, 1024, 2048
MASK_POSITION, MASK_VELOCITY, MASK_ACCELERATION = 2552, 2503, 3135  # what MAVSDK sends
ATT_ROLL_RATE, ATT_PITCH_RATE, ATT_YAW_RATE, ATT_THRUST_BODY, ATT_THROTTLE, ATT_ATTITUDE = 1, 2, 4, 32, 64, 128

_E3 = np.array([0.0, 0.0, 1.0])
_NAN3 = np.full(3, np.nan)


# --------------------------------------------------------------------------------------
# Small math helpers
# --------------------------------------------------------------------------------------
def _quat_to_euler(q) -> tuple[float, float, float]:
    w, x, y, z = (float(v) for v in q)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def _finite3(v) -> bool:
    return math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])


MAX_ALT_M = 1e5  # |altitude| a command may ask for: HOME_POSITION / GLOBAL_POSITION_INT carry mm in int32

# Physical ranges of what an offboard setpoint may ask for (issue 15): finite but absurd values are refused and
# counted in ``rejected["out_of_range"]``, as NaN is.  Generous on purpose: no client flying this vehicle wants
# more, so a valid setpoint is never refused.
MAX_SETPOINT_DISTANCE_M = (
    5000.0  # |local position| per axis: the flat-earth mapping (towline.geo) holds within a few km
)
MAX_SETPOINT_SPEED_M_S = 40.0  # |velocity|: twice the highest MPC_XY_VEL_MAX may be set to (20 m/s)
SETPOINT_THRUST_MARGIN = 2.0  # |a - g e3| <= this x max thrust / mass: a = F/m + g e3 with twice the thrust there is
MAX_SETPOINT_YAW_RAD = 2.0 * math.pi  # MAVLink's yaw is -pi..pi; 0..2 pi clients are common
MAX_SETPOINT_RATE_RAD_S = math.radians(1800.0)  # yaw rate, body rates: the top of MC_YAWRATE_MAX's range


def _geodetic_ok(lat_deg: float, lon_deg: float, alt_m: float) -> bool:
    """A commanded position the telemetry can carry back (degE7 and mm in int32): finite, on the globe."""
    return (math.isfinite(lat_deg) and math.isfinite(lon_deg) and math.isfinite(alt_m) and abs(lat_deg) <= 90.0
            and abs(lon_deg) <= 180.0 and abs(alt_m) <= MAX_ALT_M)  # fmt: skip


def _pending(sock: socket.socket) -> bool:
    """A datagram waits on the non-blocking ``sock``."""
    try:
        sock.recv(1, socket.MSG_PEEK)
    except (BlockingIOError, InterruptedError):
        return False
    except OSError:  # an ICMP error queued: there is something, if not a datagram
        return True
    return True


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class _Setpoint:
    """One accepted offboard setpoint, in the shared world frame."""

    t: float
    kind: str  # "local" (position/velocity/acceleration) or "attitude"
    pos: Array = field(default_factory=lambda: _NAN3)
    vel: Array = field(default_factory=lambda: _NAN3)
    acc: Array = field(default_factory=lambda: _NAN3)
    yaw: float = math.nan
    yaw_rate: float = math.nan
    q: Array | None = None  # attitude target FRD -> NED
    rates: Array | None = None  # body rates when the attitude is ignored
    thrust: float = math.nan  # 0..1


class _Link:
    """One UDP MAVLink link: socket, parser/packer (own sequence numbers), peers, stream schedule."""

    def __init__(
        self, name: str, bind: tuple[str, int], dest: tuple[str, int], sysid: int, rates_hz: Mapping[str, float]
    ) -> None:
        self.name = name
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setblocking(False)
            self.sock.bind(bind)
        except OSError:
            self.sock.close()
            raise
        self.dest = dest
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=COMP_ID)
        self.mav.robust_parsing = True
        self.peers: dict[tuple[str, int], float] = {}
        self.peers_refused = 0  # addresses not taken as peers: MAX_PEERS live ones already
        self.peer_cap_logged = False
        self.budget_hits = 0  # polls cut short by POLL_MAX_BYTES or POLL_BUDGET_S (the rest waited)
        self.param_lists: dict[tuple[int, int], float] = {}  # source (sysid, compid) -> time of its last list
        self.param_list_times: deque[float] = deque()  # lists sent within the last PARAM_LIST_INTERVAL_S
        self.default_rates = {k: float(v) for k, v in rates_hz.items()}
        self.interval_s: dict[str, float] = {}  # <= 0: off
        self.next_due: dict[str, float] = {}
        for k, hz in self.default_rates.items():
            self.set_rate(k, hz)
        self.setpoint_times: deque[float] = deque()
        self.setpoints = 0
        self.received = 0
        self.fault: FaultInjector | None = None  # inbound network faults (towline.faults), on the sim clock
        self.fault_out: FaultInjector | None = None  # outbound network faults

    def set_rate(self, stream: str, hz: float) -> None:
        self.interval_s[stream] = 1.0 / hz if hz > 0 else 0.0
        self.next_due[stream] = -math.inf

    def destinations(self, t: float) -> list[tuple[str, int]]:
        out = [self.dest]
        for addr, seen in self.peers.items():
            if t - seen <= PEER_TIMEOUT_S and addr != self.dest:
                out.append(addr)
        return out

    def heard_from(self, addr: tuple[str, int], t: float) -> bool:
        """``addr`` sent a valid frame at ``t``: it becomes (or stays) a peer unless ``MAX_PEERS`` live ones are
        already there; False if refused."""
        if addr == self.dest:  # the link's own destination gets everything anyway
            return True
        if addr in self.peers:
            self.peers[addr] = t
            return True
        if len(self.peers) >= MAX_PEERS:
            self.peers = {a: ts for a, ts in self.peers.items() if t - ts <= PEER_TIMEOUT_S}
            if len(self.peers) >= MAX_PEERS:
                self.peers_refused += 1
                return False
        self.peers[addr] = t
        return True


class EmbeddedAutopilot:
    """A PX4-like MAVLink autopilot for one simulated vehicle (see the module docstring).

    Parameters: ``instance`` (0-based, sysid = instance+1); the vehicle's ``mass_kg``,
    ``max_thrust_N`` and ``max_tilt_rad``; the shared world origin ``origin_lat_deg``,
    ``origin_lon_deg``, ``origin_alt_m`` (AMSL of NED z = 0) and the vehicle's start point
    ``start_ned_m`` in the shared NED frame (the LOCAL_NED origin and initial home); ``tap``
    gets every MAVLink datagram sent or received on any link; port bases and the GCS port
    are overridable (``gcs_remote_port`` for tests, so 14550 stays free for a real GCS);
    ``offboard_rates_hz`` / ``gcs_rates_hz`` override entries of ``ONBOARD_RATES_HZ`` /
    ``NORMAL_RATES_HZ``; ``params`` overrides parameter defaults; ``start_armed`` starts armed
    and holding the start point (for airborne starts); ``offboard_fault`` / ``offboard_fault_out``
    put a network-fault layer (``towline.faults``) on what the offboard link receives / sends:
    datagrams are dropped, or handled / sent later on the simulation clock (the tap sees a received
    one when it reaches the socket, a sent one when it leaves).
    """

    def __init__(
        self,
        instance: int,
        *,
        mass_kg: float,
        max_thrust_N: float,
        max_tilt_rad: float = math.radians(60.0),
        origin_lat_deg: float = 47.397742,
        origin_lon_deg: float = 8.545594,
        origin_alt_m: float = 488.0,
        start_ned_m=(0.0, 0.0, 0.0),
        tap: Tap | None = None,
        host: str = "127.0.0.1",
        offboard_local_base: int = OFFBOARD_LOCAL_BASE,
        offboard_remote_base: int = OFFBOARD_REMOTE_BASE,
        offboard_remote_base_high: int = OFFBOARD_REMOTE_BASE_HIGH,
        gcs_local_base: int = GCS_LOCAL_BASE,
        gcs_remote_port: int = GCS_REMOTE_PORT,
        offboard_rates_hz: Mapping[str, float] | None = None,
        gcs_rates_hz: Mapping[str, float] | None = None,
        params: Mapping[str, float] | None = None,
        control_rate_hz: float = 250.0,
        start_armed: bool = False,
        offboard_fault: FaultInjector | None = None,
        offboard_fault_out: FaultInjector | None = None,
    ) -> None:
        if not 0 <= instance <= 253:
            raise ValueError("instance must be in 0..253 (sysid 1..254)")
        if mass_kg <= 0 or max_thrust_N <= mass_kg * GRAVITY_M_S2:
            raise ValueError("need mass_kg > 0 and max_thrust_N > weight")
        self.instance = instance
        self.sysid = instance + 1
        self.mass_kg = float(mass_kg)
        self.max_thrust_N = float(max_thrust_N)
        self.max_tilt_rad = float(max_tilt_rad)
        self.origin = (float(origin_lat_deg), float(origin_lon_deg), float(origin_alt_m))
        self.start_ned_m = np.array(start_ned_m, dtype=float)
        self.home_ned_m = self.start_ned_m.copy()
        self.home_yaw_rad = 0.0
        self.tap = tap
        self.control_dt_s = 1.0 / float(control_rate_hz)

        self._params = {p.name: float(p.default) for p in PARAM_SPECS}
        self._params_version = 0  # bumped by set_param: compiled controllers re-read their gains
        self._pv_gains: Array | None = None
        self._pv_params_version = -1
        self._params["MAV_SYS_ID"] = float(self.sysid)
        for k, v in (params or {}).items():
            if k not in self._params:
                raise KeyError(f"unknown parameter {k}")
            if not self.set_param(k, v):
                raise ValueError(f"parameter {k}={v} is read-only or out of range")

        for rates in (offboard_rates_hz or {}, gcs_rates_hz or {}):
            unknown = set(rates) - set(STREAM_IDS)
            if unknown:
                raise KeyError(f"unknown streams {sorted(unknown)}")
        onboard = dict(ONBOARD_RATES_HZ, **(offboard_rates_hz or {}))
        normal = dict(NORMAL_RATES_HZ, **(gcs_rates_hz or {}))
        remote = offboard_remote_port(instance, offboard_remote_base, offboard_remote_base_high)
        self.offboard_link = _Link(
            "offboard", (host, offboard_local_base + instance), (host, remote), self.sysid, onboard
        )
        try:
            self.gcs_link = _Link("gcs", (host, gcs_local_base + instance), (host, gcs_remote_port), self.sysid, normal)
        except OSError:
            self.offboard_link.sock.close()
            raise
        self.links = (self.offboard_link, self.gcs_link)
        self.offboard_link.fault = offboard_fault
        self.offboard_link.fault_out = offboard_fault_out

        # vehicle / flight state
        self._t = 0.0
        self._state: VehicleState | None = None
        self.armed = False
        self.nav_state = "AUTO_LOITER"
        self._armed_t = 0.0
        self._took_off = False
        self._landed: bool | None = None  # land detector (None until the first state)
        self._ground_since: float | None = None
        self._landed_since: float | None = None
        self._setpoint: _Setpoint | None = None
        self._hold_ned = self.start_ned_m.copy()
        self._yaw_hold = 0.0
        self._yaw_cmd: float | None = None
        self._takeoff_z = self.start_ned_m[2] - self._params["MIS_TAKEOFF_ALT"]
        self._auto_vel_sp = np.zeros(3)
        self._vel_int = np.zeros(3)
        self._att_q_int: Array | None = None
        self._last_control_t: float | None = None
        self._cmd: VehicleCommand = IDLE
        self._thrust_fraction = 0.0
        self._status_dirty = False
        if start_armed:
            self.armed, self._took_off, self._landed = True, True, False

        # counters
        self.rejected: dict[str, int] = {
            k: 0
            for k in (
                "malformed",
                "nonfinite",
                "out_of_range",
                "force",
                "frame",
                "incomplete",
                "unsupported",
                "other_target",
                "oversized",
                "rate_limited",
            )
        }
        self.commands: dict[int, int] = {}
        self.command_results: dict[int, int] = {}
        self.messages_received = 0
        self.handler_errors = 0
        self.datagrams_sent = 0
        self.send_errors = 0
        self.offboard_loss_events = 0
        self.last_setpoint_t: float | None = None
        self.last_failsafe_t: float | None = None
        self.mode_changes: list[tuple[float, str]] = []

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        for link in self.links:
            link.sock.close()

    def __enter__(self) -> EmbeddedAutopilot:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ public state
    def param(self, name: str) -> float:
        return self._params[name]

    def set_param(self, name: str, value: float) -> bool:
        """Set a parameter as PARAM_SET would (range-checked; read-only ones refused). True if set."""
        spec = PARAM_SPECS[_PARAM_INDEX[name]]
        v = float(value)
        if spec.read_only or not math.isfinite(v) or not spec.lo <= v <= spec.hi:
            return False
        self._params[name] = float(round(v)) if spec.type == _INT else v
        self._params_version += 1
        return True

    @property
    def params(self) -> dict[str, float]:
        return dict(self._params)

    @property
    def landed(self) -> bool:
        return bool(self._landed) if self._landed is not None else True

    @property
    def custom_mode(self) -> int:
        return px4_custom_mode(*NAV_STATES[self.nav_state])

    @property
    def base_mode(self) -> int:
        b = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            b |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.nav_state == "OFFBOARD":
            b |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED  # attitude control on, no auto/manual
        else:  # PX4 auto modes: flag_control_auto_enabled
            b |= (
                mavlink.MAV_MODE_FLAG_AUTO_ENABLED
                | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
                | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
            )
        return b

    def setpoint_rate_hz(self, link: str = "offboard", window_s: float = 1.0) -> float:
        """Accepted setpoints per second on a link over the last ``window_s`` of sim time."""
        lk = self.offboard_link if link == "offboard" else self.gcs_link
        return sum(1 for ts in lk.setpoint_times if ts > self._t - window_s) / window_s

    def stats(self) -> dict:
        return {
            "t_s": self._t,
            "nav_state": self.nav_state,
            "armed": self.armed,
            "landed": self.landed,
            "setpoint_rate_hz": {lk.name: self.setpoint_rate_hz(lk.name) for lk in self.links},
            "setpoints_accepted": {lk.name: lk.setpoints for lk in self.links},
            "messages_received": {lk.name: lk.received for lk in self.links},
            "rejected": dict(self.rejected),
            "handler_errors": self.handler_errors,
            "peers": {lk.name: len(lk.destinations(self._t)) - 1 for lk in self.links},
            "peers_refused": {lk.name: lk.peers_refused for lk in self.links},
            "max_peers": MAX_PEERS,
            "receive_budget_hits": {lk.name: lk.budget_hits for lk in self.links},
            "commands": dict(self.commands),
            "command_results": dict(self.command_results),
            "datagrams_sent": self.datagrams_sent,
            "send_errors": self.send_errors,
            "offboard_loss_events": self.offboard_loss_events,
            "last_setpoint_t": self.last_setpoint_t,
            "last_failsafe_t": self.last_failsafe_t,
            "mode_changes": list(self.mode_changes),
        }

    # ------------------------------------------------------------------ frames
    def local_ned(self, shared_ned) -> Array:
        return np.asarray(shared_ned, dtype=float) - self.start_ned_m

    def shared_ned(self, local_ned) -> Array:
        return np.asarray(local_ned, dtype=float) + self.start_ned_m

    def geodetic(self, shared_ned) -> tuple[float, float, float]:
        return ned_to_geodetic(*self.origin, shared_ned)

    # ------------------------------------------------------------------ I/O
    def _send(self, link: _Link, msg) -> None:
        buf = msg.pack(link.mav)
        link.mav.seq = (link.mav.seq + 1) % 256
        if link.fault_out is not None:  # network faults on what this link sends: out when released
            link.fault_out.offer(buf, self._t)
            return
        self._transmit(link, buf)

    def _release_out(self) -> None:
        for link in self.links:
            if link.fault_out is not None:
                for _, buf in link.fault_out.release(self._t):
                    self._transmit(link, buf)

    def _transmit(self, link: _Link, buf: bytes) -> None:
        for dest in link.destinations(self._t):
            try:
                link.sock.sendto(buf, dest)
                self.datagrams_sent += 1
            except OSError:
                self.send_errors += 1
        if self.tap is not None:
            self.tap(buf)

    def _send_all(self, msg_factory: Callable[[], object]) -> None:
        for link in self.links:
            self._send(link, msg_factory())

    def _statustext(self, severity: int, text: str) -> None:
        self._send_all(lambda: mavlink.MAVLink_statustext_message(severity, text.encode()[:50]))

    def poll(self, t_s: float, max_datagrams: int = 1000) -> int:
        """Drain both sockets (at most ``max_datagrams``, ``POLL_MAX_BYTES`` and ``POLL_BUDGET_S`` each) and
        handle what arrived; returns the number of datagrams read."""
        self._t = float(t_s)
        n = 0
        for link in self.links:  # each its own budget: a flood on one link does not starve the other
            budget, nbytes = max_datagrams, 0
            give_up = time.perf_counter() + POLL_BUDGET_S
            while budget > 0:
                if nbytes >= POLL_MAX_BYTES or time.perf_counter() > give_up:
                    if _pending(link.sock):  # a cut only if something waits (not a poll merely preempted)
                        link.budget_hits += 1
                    break
                budget -= 1
                try:  # one byte more than the limit: the kernel truncates a longer datagram, which tells
                    data, addr = link.sock.recvfrom(MAX_DATAGRAM_BYTES + 1)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # e.g. ICMP errors surfaced on some platforms
                    break
                n += 1
                nbytes += len(data)
                if self.tap is not None:
                    self.tap(data)
                if len(data) > MAX_DATAGRAM_BYTES:
                    self.rejected["oversized"] += 1
                    continue
                if link.fault is None:
                    self.feed(link, data, addr)
                else:
                    link.fault.offer((addr, data), self._t)
            if link.fault is not None:
                for _, (addr, data) in link.fault.release(self._t):
                    self.feed(link, data, addr)
        if self._status_dirty:
            self._status_dirty = False
            self._send_all(self._msg_heartbeat)
        return n

    def _heard_from(self, link: _Link, addr) -> None:
        if not link.heard_from(addr, self._t) and not link.peer_cap_logged:
            link.peer_cap_logged = True
            log.warning("autopilot %d, %s link: %d peers already, %s:%d not added (MAX_PEERS; further refusals "
                        "counted in peers_refused)", self.sysid, link.name, MAX_PEERS, *addr)  # fmt: skip

    def feed(self, link: _Link, data: bytes, addr: tuple[str, int] | None = None) -> int:
        """Handle one received datagram on ``link`` (what :meth:`poll` does per datagram, at the
        autopilot's current time): every message in it is handled; anything else (bad bytes, CRC,
        an unfinished frame, an unknown message id) is one count in ``rejected`` (``malformed`` /
        ``unsupported``) and dropped; nothing that arrives raises. A handler that fails on a
        message is a bug of ours: counted in ``handler_errors`` and logged, never fatal.  The sender ``addr``
        becomes a peer (before its messages are answered) only if there was a valid message; returns their number."""
        msgs, problems = decode_datagram(link.mav, data)
        if msgs and addr is not None:
            self._heard_from(link, addr)
        for reason in problems:
            self.rejected["unsupported" if "unknown MAVLink message ID" in reason else "malformed"] += 1
        for msg in msgs:
            try:
                self._handle(link, msg)
            except Exception:  # noqa: BLE001 - nothing that arrives may stop the simulation
                self.handler_errors += 1
                log.exception("autopilot %d: handling %s failed", self.sysid, msg.get_type())
        return len(msgs)

    # ------------------------------------------------------------------ dispatch
    def _handle(self, link: _Link, msg) -> None:
        mtype = msg.get_type()
        link.received += 1
        self.messages_received += 1
        handler = self._handlers.get(mtype)
        if handler is not None:
            handler(self, link, msg)

    def _for_us(self, target_system: int, target_component: int) -> bool:
        if target_system in (0, self.sysid) and target_component in (0, COMP_ID):
            return True
        self.rejected["other_target"] += 1  # not ours (another vehicle's on a shared link): ignored, counted
        return False

    # ------------------------------------------------------------------ commands
    def _on_command_long(self, link: _Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        self._command(link, m, m.command, p, frame=None)

    def _on_command_int(self, link: _Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        p = (m.param1, m.param2, m.param3, m.param4, m.x * 1e-7, m.y * 1e-7, m.z)
        self._command(link, m, m.command, p, frame=m.frame)

    def _command(self, link: _Link, m, cmd: int, p: tuple, frame: int | None) -> None:
        self.commands[cmd] = self.commands.get(cmd, 0) + 1
        handler = self._command_handlers.get(cmd)
        result = handler(self, link, p, frame) if handler is not None else mavlink.MAV_RESULT_UNSUPPORTED
        self.command_results[result] = self.command_results.get(result, 0) + 1
        ack = mavlink.MAVLink_command_ack_message(cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        self._send(link, ack)
        if self._status_dirty:  # mode/arming changed: tell every link now
            self._status_dirty = False
            self._send_all(self._msg_heartbeat)

    def _alt_to_z(self, alt: float, frame: int | None) -> float:
        """Shared NED z of an altitude parameter (AMSL, or relative to home for relative frames)."""
        if frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            return self.home_ned_m[2] - alt
        return self.origin[2] - alt

    def _cmd_arm_disarm(self, link, p, frame) -> int:
        action = math.floor(p[0] + 0.5) if math.isfinite(p[0]) else -1  # lroundf, as PX4
        forced = math.isfinite(p[1]) and math.floor(p[1] + 0.5) == 21196
        if action == 1:
            if self.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            reason = None if forced else self._arming_check()
            if reason is not None:
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Arming denied: {reason}")
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            self._arm()
            return mavlink.MAV_RESULT_ACCEPTED
        if action == 0:
            if not self.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            if not forced and not self.landed:
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            self._disarm("external command")
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _arming_check(self) -> str | None:
        s = self._state
        if s is None or not (np.all(np.isfinite(s.position_m)) and np.all(np.isfinite(s.velocity_m_s))):
            return "no valid local position"
        if not self.landed:
            return "not landed"
        if self.nav_state == "OFFBOARD" and not self._offboard_signal():
            return "no offboard signal"
        return None

    def _arm(self) -> None:
        s = self._state
        self.armed = True
        self._armed_t = self._t
        self._took_off = False
        self._landed_since = None
        self._vel_int[:] = 0.0
        if s is not None:  # PX4 sets home on arming
            self.home_ned_m = s.position_m.copy()
            self.home_yaw_rad = _quat_to_euler(s.quat_wxyz)[2]
            self._hold_ned = s.position_m.copy()
            self._yaw_hold = self.home_yaw_rad
            if self.nav_state == "AUTO_TAKEOFF":  # armed in takeoff mode: climb from here
                self._hold_ned[2] = self._takeoff_z
        self._status_dirty = True
        self._statustext(mavlink.MAV_SEVERITY_INFO, "Armed by external command")
        self._send_all(self._msg_home_position)

    def _disarm(self, reason: str) -> None:
        self.armed = False
        self._took_off = False
        self._cmd = IDLE
        self._vel_int[:] = 0.0
        if self.nav_state in ("AUTO_LAND", "AUTO_TAKEOFF"):
            self._set_nav("AUTO_LOITER")
            if self._state is not None:
                self._hold_ned = self._state.position_m.copy()
        self._status_dirty = True
        self._statustext(mavlink.MAV_SEVERITY_INFO, f"Disarmed by {reason}")

    def _cmd_set_mode(self, link, p, frame) -> int:
        base = int(p[0]) if math.isfinite(p[0]) else 0
        if not base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED
        main = int(p[1]) if math.isfinite(p[1]) else -1
        sub = int(p[2]) if math.isfinite(p[2]) else 0
        if main == MAIN_OFFBOARD:
            return self._request_mode("OFFBOARD")
        if main == MAIN_AUTO:
            target = {SUB_LOITER: "AUTO_LOITER", SUB_TAKEOFF: "AUTO_TAKEOFF", SUB_LAND: "AUTO_LAND"}.get(sub)
            if target is None:  # READY, MISSION (also sub 0), RTL, ...: not available here
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Switching to this auto mode is not available")
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            return self._request_mode(target)
        if main in (MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_ACRO, MAIN_STABILIZED):
            self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Switching to this mode needs manual control (no RC)")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _request_mode(self, target: str) -> int:
        if target == "OFFBOARD":
            if not self._offboard_signal():
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            if self.nav_state != "OFFBOARD":
                self._set_nav("OFFBOARD")
                self._yaw_hold = self._current_yaw()
                self._att_q_int = None
            return mavlink.MAV_RESULT_ACCEPTED
        if target == "AUTO_LOITER":
            if self.nav_state != "AUTO_LOITER":
                self._enter_hold()
            return mavlink.MAV_RESULT_ACCEPTED
        if target == "AUTO_TAKEOFF":
            self._start_takeoff(math.nan, None)
            return mavlink.MAV_RESULT_ACCEPTED
        if target == "AUTO_LAND":
            self._start_land()
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _cmd_takeoff(self, link, p, frame) -> int:
        if math.isfinite(p[6]) and abs(p[6]) > MAX_ALT_M:
            return mavlink.MAV_RESULT_DENIED
        self._start_takeoff(p[6], frame)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_land(self, link, p, frame) -> int:
        self._start_land()
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_reposition(self, link, p, frame) -> int:
        flags = int(p[1]) if math.isfinite(p[1]) else 0
        if not flags & 1 or flags & ~1:
            return mavlink.MAV_RESULT_UNSUPPORTED  # PX4: a mode switch must be requested, nothing else
        s = self._state
        if s is None:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        lat, lon, alt = p[4], p[5], p[6]
        # NaN keeps the current value (MAVLink); a finite value must be one the telemetry can carry back
        if not _geodetic_ok(*(0.0 if math.isnan(x) else x for x in (lat, lon, alt))):
            return mavlink.MAV_RESULT_DENIED
        self._enter_hold()
        if math.isfinite(lat) and math.isfinite(lon) and (lat != 0.0 or lon != 0.0):
            ned = geodetic_to_ned(*self.origin, lat, lon, self.origin[2])
            self._hold_ned[:2] = ned[:2]
        if math.isfinite(alt):
            self._hold_ned[2] = self._alt_to_z(alt, frame)
        if math.isfinite(p[3]):
            self._yaw_hold = _wrap_pi(p[3])
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_set_home(self, link, p, frame) -> int:
        s = self._state
        if p[0] > 0.5:
            if s is None:
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            self.home_ned_m = s.position_m.copy()
        else:
            lat, lon, alt = p[4], p[5], p[6]
            if not _geodetic_ok(lat, lon, alt):
                return mavlink.MAV_RESULT_DENIED
            ned = geodetic_to_ned(*self.origin, lat, lon, self.origin[2])
            self.home_ned_m = np.array([ned[0], ned[1], self._alt_to_z(alt, frame)])
        self._send_all(self._msg_home_position)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_termination(self, link, p, frame) -> int:
        if not (p[0] > 0.5) or not self.armed:
            return mavlink.MAV_RESULT_DENIED
        self._disarm("flight termination")
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_set_message_interval(self, link, p, frame) -> int:
        name = _STREAM_NAMES.get(int(p[0])) if math.isfinite(p[0]) else None
        if name is None or not math.isfinite(p[1]):
            return mavlink.MAV_RESULT_UNSUPPORTED
        us = p[1]
        if us < 0:
            link.set_rate(name, 0.0)
        elif us == 0:
            link.set_rate(name, link.default_rates.get(name, 0.0))
        else:
            link.set_rate(name, 1e6 / us)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_get_message_interval(self, link, p, frame) -> int:
        name = _STREAM_NAMES.get(int(p[0])) if math.isfinite(p[0]) else None
        if name is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        iv = link.interval_s.get(name, 0.0)
        self._send(link, mavlink.MAVLink_message_interval_message(STREAM_IDS[name], int(iv * 1e6) if iv > 0 else -1))
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, link, p, frame) -> int:
        mid = int(p[0]) if math.isfinite(p[0]) else -1
        if mid not in _REQUESTABLE:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if self._state is None and mid not in _STATELESS:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # no vehicle state yet
        self._send(link, self._build(mid))
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_request_capabilities(self, link, p, frame) -> int:
        self._send(link, self._msg_autopilot_version())
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_run_prearm_checks(self, link, p, frame) -> int:
        self._send(link, self._msg_sys_status())
        return mavlink.MAV_RESULT_ACCEPTED

    _command_handlers: dict[int, Callable] = {
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm_disarm,
        mavlink.MAV_CMD_DO_SET_MODE: _cmd_set_mode,
        mavlink.MAV_CMD_NAV_TAKEOFF: _cmd_takeoff,
        mavlink.MAV_CMD_NAV_LAND: _cmd_land,
        mavlink.MAV_CMD_DO_REPOSITION: _cmd_reposition,
        mavlink.MAV_CMD_DO_SET_HOME: _cmd_set_home,
        mavlink.MAV_CMD_DO_FLIGHTTERMINATION: _cmd_termination,
        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_message_interval,
        mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_message_interval,
        mavlink.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_request_capabilities,
        mavlink.MAV_CMD_RUN_PREARM_CHECKS: _cmd_run_prearm_checks,
    }

    # ------------------------------------------------------------------ parameters
    def _msg_param(self, index: int):
        spec = PARAM_SPECS[index]
        return mavlink.MAVLink_param_value_message(
            spec.name.encode(), _param_to_wire(spec, self._params[spec.name]), spec.type, len(PARAM_SPECS), index
        )

    def _on_param_request_list(self, link: _Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        t, src = self._t, (m.get_srcSystem(), m.get_srcComponent())
        recent = link.param_list_times
        while recent and recent[0] <= t - PARAM_LIST_INTERVAL_S:
            recent.popleft()
        last = link.param_lists.get(src)
        if (last is not None and t - last < PARAM_LIST_INTERVAL_S) or len(recent) >= PARAM_LISTS_PER_INTERVAL:
            self.rejected["rate_limited"] += 1  # the list is on its way (or was just sent): not again yet
            return
        if len(link.param_lists) > 64:  # sources forget their last list once it is old
            link.param_lists = {k: v for k, v in link.param_lists.items() if t - v < PARAM_LIST_INTERVAL_S}
        link.param_lists[src] = t
        recent.append(t)
        for i in range(len(PARAM_SPECS)):
            self._send(link, self._msg_param(i))

    def _on_param_request_read(self, link: _Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        idx = _PARAM_INDEX.get(m.param_id) if m.param_index < 0 else m.param_index
        if idx is not None and 0 <= idx < len(PARAM_SPECS):
            self._send(link, self._msg_param(idx))

    def _on_param_set(self, link: _Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        idx = _PARAM_INDEX.get(m.param_id)
        if idx is None:
            return  # PX4 ignores unknown names (no PARAM_VALUE)
        spec = PARAM_SPECS[idx]
        self.set_param(spec.name, _param_from_wire(spec, m.param_value))  # refused -> old value echoed
        self._send_all(lambda: self._msg_param(idx))

    # ------------------------------------------------------------------ misc messages
    def _on_ping(self, link: _Link, m) -> None:
        if m.target_system == 0 and m.target_component == 0:
            self._send(link, mavlink.MAVLink_ping_message(m.time_usec, m.seq, m.get_srcSystem(), m.get_srcComponent()))

    def _on_timesync(self, link: _Link, m) -> None:
        if m.tc1 == 0:
            self._send(link, mavlink.MAVLink_timesync_message(int(self._t * 1e9), m.ts1))

    # ------------------------------------------------------------------ setpoints
    def _on_set_position_target_local_ned(self, link: _Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        tm = m.type_mask
        frame = m.coordinate_frame
        if frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED):
            self.rejected["frame"] += 1
            return
        used = [
            (m.x, TM_X),
            (m.y, TM_Y),
            (m.z, TM_Z),
            (m.vx, TM_VX),
            (m.vy, TM_VY),
            (m.vz, TM_VZ),
            (m.afx, TM_AX),
            (m.afy, TM_AY),
            (m.afz, TM_AZ),
            (m.yaw, TM_YAW),
            (m.yaw_rate, TM_YAW_RATE),
        ]
        if any(not (tm & bit) and not math.isfinite(v) for v, bit in used):
            self.rejected["nonfinite"] += 1
            return
        if not self._local_in_range(m, tm):
            self.rejected["out_of_range"] += 1
            return

        # scalar Python, not numpy: the server handles ~100 of these per vehicle and second
        nan = math.nan
        pos = (nan if tm & TM_X else m.x, nan if tm & TM_Y else m.y, nan if tm & TM_Z else m.z)
        vel = (nan if tm & TM_VX else m.vx, nan if tm & TM_VY else m.vy, nan if tm & TM_VZ else m.vz)
        acc = (nan if tm & TM_AX else m.afx, nan if tm & TM_AY else m.afy, nan if tm & TM_AZ else m.afz)
        if frame == mavlink.MAV_FRAME_BODY_NED:  # PX4: no position; vel/acc rotated by yaw, all axes or none
            yaw = self._current_yaw()
            c, s = math.cos(yaw), math.sin(yaw)
            pos = (nan, nan, nan)
            vel = (c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], vel[2]) if _finite3(vel) else (nan, nan, nan)
            acc = (c * acc[0] - s * acc[1], s * acc[0] + c * acc[1], acc[2]) if _finite3(acc) else (nan, nan, nan)
        fp, fv, fa = [tuple(math.isfinite(x) for x in v) for v in (pos, vel, acc)]
        if any(fa) and tm & TM_FORCE:
            self.rejected["force"] += 1  # PX4: "SET_POSITION_TARGET_LOCAL_NED force not supported"
            return
        axes_set = all(a or b or c for a, b, c in zip(fp, fv, fa, strict=True))
        if not axes_set or fp[0] != fp[1] or fv[0] != fv[1] or fa[0] != fa[1]:
            self.rejected["incomplete"] += 1
            return
        pos = np.array(pos, dtype=float)
        vel = np.array(vel, dtype=float)
        acc = np.array(acc, dtype=float)
        sp = _Setpoint(
            self._t,
            "local",
            pos + self.start_ned_m,
            vel,
            acc,
            math.nan if tm & TM_YAW else _wrap_pi(float(m.yaw)),
            math.nan if tm & TM_YAW_RATE else float(m.yaw_rate),
        )
        self._accept_setpoint(link, sp)

    def _local_in_range(self, m, tm: int) -> bool:
        """The fields of a SET_POSITION_TARGET_LOCAL_NED its type_mask uses, within their physical ranges (the
        module's ``MAX_SETPOINT_*``); every one is finite here."""
        d = MAX_SETPOINT_DISTANCE_M
        if any(not tm & bit and abs(v) > d for v, bit in ((m.x, TM_X), (m.y, TM_Y), (m.z, TM_Z))):
            return False
        vx, vy, vz = (0.0 if tm & TM_VX else m.vx), (0.0 if tm & TM_VY else m.vy), (0.0 if tm & TM_VZ else m.vz)
        if vx * vx + vy * vy + vz * vz > MAX_SETPOINT_SPEED_M_S**2:
            return False
        if not (tm & TM_AX and tm & TM_AY and tm & TM_AZ):
            ax, ay = (0.0 if tm & TM_AX else m.afx), (0.0 if tm & TM_AY else m.afy)
            az = 0.0 if tm & TM_AZ else m.afz - GRAVITY_M_S2
            a_max = SETPOINT_THRUST_MARGIN * self.max_thrust_N / self.mass_kg
            if ax * ax + ay * ay + az * az > a_max * a_max:
                return False
        if not tm & TM_YAW and abs(m.yaw) > MAX_SETPOINT_YAW_RAD:
            return False
        return tm & TM_YAW_RATE or abs(m.yaw_rate) <= MAX_SETPOINT_RATE_RAD_S

    def _on_set_attitude_target(self, link: _Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        tm = m.type_mask
        vals = list(m.q) + [m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate, m.thrust]
        if not all(math.isfinite(v) for v in vals):  # PX4 requires every field finite
            self.rejected["nonfinite"] += 1
            return
        # MAVLink: thrust 0..1 (-1..1 with reverse thrust, clipped to 0 here); rates in rad/s; a unit quaternion
        # (the tolerance: float32 rounding and clients that normalise loosely; 1e30 is not a rotation)
        qn2 = m.q[0] ** 2 + m.q[1] ** 2 + m.q[2] ** 2 + m.q[3] ** 2
        if (not -1.0 <= m.thrust <= 1.0
                or any(abs(w) > MAX_SETPOINT_RATE_RAD_S for w in (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate))
                or (not tm & ATT_ATTITUDE and not 0.81 <= qn2 <= 1.21)):  # fmt: skip
            self.rejected["out_of_range"] += 1
            return
        if tm & ATT_THRUST_BODY or tm & ATT_THROTTLE:
            self.rejected["unsupported"] += 1  # thrust_body extension / thrust-less targets not simulated
            return
        q = rates = None
        if not tm & ATT_ATTITUDE:
            q = np.array(m.q, dtype=float)
            q = q / float(np.linalg.norm(q))
        else:
            rates = np.array(
                [
                    0.0 if tm & b else float(v)
                    for v, b in zip(
                        (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate),
                        (ATT_ROLL_RATE, ATT_PITCH_RATE, ATT_YAW_RATE),
                        strict=True,
                    )
                ]
            )
        sp = _Setpoint(self._t, "attitude", q=q, rates=rates, thrust=min(max(float(m.thrust), 0.0), 1.0))
        self._accept_setpoint(link, sp)

    def _accept_setpoint(self, link: _Link, sp: _Setpoint) -> None:
        self._setpoint = sp
        self.last_setpoint_t = sp.t
        link.setpoints += 1
        link.setpoint_times.append(sp.t)
        while link.setpoint_times and link.setpoint_times[0] < sp.t - 5.0:
            link.setpoint_times.popleft()

    def _offboard_signal(self) -> bool:
        """PX4's rule of thumb: a setpoint stream of at least 2 Hz, i.e. the last one < 0.5 s old."""
        return self._setpoint is not None and self._t - self._setpoint.t <= min(0.5, self._params["COM_OF_LOSS_T"])

    _handlers: dict[str, Callable] = {
        "COMMAND_LONG": _on_command_long,
        "COMMAND_INT": _on_command_int,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "PING": _on_ping,
        "TIMESYNC": _on_timesync,
        "SET_POSITION_TARGET_LOCAL_NED": _on_set_position_target_local_ned,
        "SET_ATTITUDE_TARGET": _on_set_attitude_target,
    }

    # ------------------------------------------------------------------ modes
    def _set_nav(self, nav: str) -> None:
        if nav != self.nav_state:
            self.nav_state = nav
            self.mode_changes.append((self._t, nav))
            self._status_dirty = True

    def _current_yaw(self) -> float:
        return _quat_to_euler(self._state.quat_wxyz)[2] if self._state is not None else 0.0

    def _enter_hold(self, nav: str = "AUTO_LOITER") -> None:
        """Hold (or land) at the braking stop point (PX4 Navigator::calculate_breaking_stop)."""
        s = self._state
        self._set_nav(nav)
        if s is None:
            return
        p, v = s.position_m, s.velocity_m_s
        hold = p.copy()
        vxy = float(np.hypot(v[0], v[1]))
        if vxy > 1e-3 and not self.landed:
            d = vxy * vxy / (2.0 * self._params["MPC_ACC_HOR"])
            hold[:2] += v[:2] / vxy * d
        self._hold_ned = hold
        self._yaw_hold = self._current_yaw()
        self._auto_vel_sp = v.copy()

    def _start_takeoff(self, alt_amsl: float, frame: int | None) -> None:
        s = self._state
        # PX4: MIS_TAKEOFF_ALT above home; a disarmed vehicle sets its home here when it arms
        ref = s.position_m if (s is not None and not self.armed) else self.home_ned_m
        if math.isfinite(alt_amsl):
            z = self._alt_to_z(alt_amsl, frame)
        else:
            z = ref[2] - self._params["MIS_TAKEOFF_ALT"]
        if s is not None and z > s.position_m[2]:  # already above: just hold the current altitude
            z = s.position_m[2]
        self._takeoff_z = z
        self._hold_ned = (s.position_m if s is not None else ref).copy()
        self._hold_ned[2] = z
        self._yaw_hold = self._current_yaw()
        if s is not None:
            self._auto_vel_sp = s.velocity_m_s.copy()
        self._set_nav("AUTO_TAKEOFF")

    def _start_land(self) -> None:
        self._enter_hold("AUTO_LAND")

    def preload_hover(self, force_N) -> None:
        """Airborne starts (a simulation convenience): preset the velocity loop's integrator
        to the thrust force ``force_N`` (world, N) the vehicle needs to hold still under its
        load, as PX4's integrator would have after hovering a while (MPC_USE_HTE = 0: the
        hover-thrust estimator does not learn the load, the integrator carries it)."""
        self._vel_int = np.asarray(force_N, dtype=float) / self.mass_kg + GRAVITY_M_S2 * _E3
        self._vel_int[2] = min(max(self._vel_int[2], -GRAVITY_M_S2), GRAVITY_M_S2)

    # ------------------------------------------------------------------ control
    def update(self, t_s: float, state: VehicleState) -> VehicleCommand:
        """Run the flight modes and controllers (at ``control_rate_hz``); return the command."""
        self._t = float(t_s)
        first = self._state is None
        self._state = state
        if first:
            self._hold_ned = state.position_m.copy()
            self._yaw_hold = _quat_to_euler(state.quat_wxyz)[2]
            if self._landed is None:
                self._landed = bool(state.landed)
            if self.armed:  # start_armed
                self.home_ned_m = state.position_m.copy()
        if self._last_control_t is not None and self._t - self._last_control_t < self.control_dt_s - 1e-9:
            return self._cmd
        dt = self.control_dt_s if self._last_control_t is None else min(self._t - self._last_control_t, 0.1)
        self._last_control_t = self._t
        self._step_modes(state)
        self._cmd = self._control(dt, state) if self.armed else IDLE
        if self._status_dirty:
            self._status_dirty = False
            self._send_all(self._msg_heartbeat)
        return self._cmd

    def _step_modes(self, s: VehicleState) -> None:
        P = self._params
        # land detector: ground contact for LNDMC_TRIG_TIME -> landed; airborne at once
        if s.landed:
            if self._ground_since is None:
                self._ground_since = self._t
            if not self._landed and self._t - self._ground_since >= P["LNDMC_TRIG_TIME"]:
                self._landed = True
                self._status_dirty = True
        else:
            self._ground_since = None
            if self._landed:
                self._landed = False
                self._status_dirty = True
        # offboard loss -> COM_OBL_RC_ACT
        if self.nav_state == "OFFBOARD" and (self._setpoint is None or self._t - self._setpoint.t > P["COM_OF_LOSS_T"]):
            self.offboard_loss_events += 1
            self.last_failsafe_t = self._t
            act = int(P["COM_OBL_RC_ACT"])
            if act in (6, 7) and self.armed:
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: offboard lost, disarming")
                self._disarm("failsafe")
                self._enter_hold()
            elif act == 4:
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: offboard lost, activating Land")
                self._start_land()
            else:  # 5 Hold; 0-2 need RC and 3 (Return) is not simulated: Hold
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: offboard lost, activating Hold")
                self._enter_hold()
        if not self.armed:
            return
        if not self.landed:
            self._took_off = True
        # takeoff complete -> loiter at the takeoff point
        if (
            self.nav_state == "AUTO_TAKEOFF"
            and self._took_off
            and abs(s.position_m[2] - self._takeoff_z) < P["NAV_MC_ALT_RAD"]
        ):
            self._set_nav("AUTO_LOITER")  # keep the hold point (the takeoff target)
        # auto-disarm: COM_DISARM_LAND after landing, COM_DISARM_PRFLT if it never took off
        if self.landed:
            if self._landed_since is None:
                self._landed_since = self._t
            limit = P["COM_DISARM_LAND"] if self._took_off else P["COM_DISARM_PRFLT"]
            since = self._landed_since if self._took_off else max(self._landed_since, self._armed_t)
            if limit > 0 and self._t - since >= limit:
                self._disarm("landing" if self._took_off else "auto preflight disarming")
        else:
            self._landed_since = None

    def _control(self, dt: float, s: VehicleState) -> VehicleCommand:
        P = self._params
        sp = self._setpoint
        if self.nav_state == "OFFBOARD" and sp is not None and sp.kind == "attitude":
            return self._attitude_command(dt, s, sp)
        yaw_now = _quat_to_euler(s.quat_wxyz)[2]
        if self.nav_state == "OFFBOARD" and sp is not None:
            pos_sp, vel_ff, acc_ff = sp.pos, sp.vel, sp.acc
            lim_h, lim_up, lim_dn = P["MPC_XY_VEL_MAX"], P["MPC_Z_VEL_MAX_UP"], P["MPC_Z_VEL_MAX_DN"]
            if math.isfinite(sp.yaw):
                yaw_sp = self._yaw_hold = sp.yaw  # kept when later setpoints leave the yaw out
            elif math.isfinite(sp.yaw_rate):
                self._yaw_hold = _wrap_pi(self._yaw_hold + sp.yaw_rate * dt)
                yaw_sp = self._yaw_hold
            else:
                yaw_sp = self._yaw_hold
            yaw_rate_max = math.radians(P["MC_YAWRATE_MAX"])
        else:
            pos_sp = _NAN3
            vel_ff, acc_ff = self._auto_velocity(dt, s)
            lim_h = P["MPC_XY_CRUISE"]
            lim_up = P["MPC_TKO_SPEED"] if self.nav_state == "AUTO_TAKEOFF" else P["MPC_Z_V_AUTO_UP"]
            lim_dn = P["MPC_Z_V_AUTO_DN"]
            yaw_sp = self._yaw_hold
            yaw_rate_max = math.radians(P["MPC_YAWRAUTO_MAX"])
        force, vel_sp = self._position_velocity_control(dt, s, pos_sp, vel_ff, acc_ff, lim_h, lim_up, lim_dn)
        # PX4 takeoff handling: on the ground, idle until the setpoint asks to climb
        target_z = self._hold_ned[2] if self.nav_state in ("AUTO_LOITER", "AUTO_TAKEOFF") else pos_sp[2]
        wants_takeoff = (
            (math.isfinite(target_z) and target_z < s.position_m[2] - 0.2)
            or (math.isfinite(vel_sp[2]) and vel_sp[2] < -0.3)
            or (math.isfinite(acc_ff[2]) and acc_ff[2] < -0.3)
        )
        if self.landed and not wants_takeoff:
            self._vel_int[:] = 0.0
            self._auto_vel_sp = np.zeros(3)
            self._thrust_fraction = 0.0
            self._yaw_cmd = yaw_now
            return VehicleCommand(np.zeros(3), yaw_now, True)
        if self._yaw_cmd is None:
            self._yaw_cmd = yaw_now
        step = yaw_rate_max * dt
        self._yaw_cmd = _wrap_pi(self._yaw_cmd + max(-step, min(step, _wrap_pi(yaw_sp - self._yaw_cmd))))
        self._thrust_fraction = float(np.linalg.norm(force)) / self.max_thrust_N
        return VehicleCommand(force, self._yaw_cmd, True)

    def _auto_velocity(self, dt: float, s: VehicleState) -> tuple[Array, Array]:
        """Velocity and acceleration setpoints of the auto modes: P on the hold/takeoff point, cruise
        and climb limits, acceleration-limited (MPC_ACC_HOR, MPC_ACC_UP_MAX, MPC_ACC_DOWN_MAX) with
        the ramp's acceleration fed forward, like PX4's trajectory smoothing."""
        P = self._params
        err = self._hold_ned - s.position_m
        want = np.array([P["MPC_XY_P"] * err[0], P["MPC_XY_P"] * err[1], P["MPC_Z_P"] * err[2]])
        n = float(np.hypot(want[0], want[1]))
        if n > P["MPC_XY_CRUISE"]:
            want[:2] *= P["MPC_XY_CRUISE"] / n
        up = P["MPC_TKO_SPEED"] if self.nav_state == "AUTO_TAKEOFF" else P["MPC_Z_V_AUTO_UP"]
        want[2] = min(max(want[2], -up), P["MPC_Z_V_AUTO_DN"])
        if self.nav_state == "AUTO_LAND":
            want[2] = P["MPC_LAND_SPEED"]
        dv = want - self._auto_vel_sp
        nh = float(np.hypot(dv[0], dv[1]))
        amax = P["MPC_ACC_HOR"] * dt
        if nh > amax:
            dv[:2] *= amax / nh
        dv[2] = max(-P["MPC_ACC_UP_MAX"] * dt, min(P["MPC_ACC_DOWN_MAX"] * dt, dv[2]))
        self._auto_vel_sp = self._auto_vel_sp + dv
        return self._auto_vel_sp.copy(), dv / dt

    def _tilt_limit(self) -> float:
        return min(math.radians(self._params["MPC_TILTMAX_AIR"]), self.max_tilt_rad)

    def _position_velocity_control(
        self,
        dt: float,
        s: VehicleState,
        pos_sp: Array,
        vel_ff: Array,
        acc_ff: Array,
        lim_h: float,
        lim_up: float,
        lim_dn: float,
    ) -> tuple[Array, Array]:
        """PX4 PositionControl::_positionControl / _velocityControl / _accelerationControl, in force: position
        error -> velocity setpoint (P, feed-forward added where finite, constrainXY with the position part first,
        vertical limits) -> acceleration (PID on velocity, the D term on the measured acceleration) -> thrust
        force (PX4 limits: min thrust, tilt, max thrust with vertical priority keeping MPC_THR_XY_MARG for the
        horizontal; ``limit_force``), with PX4's anti-windup (vertical clamp at saturation, horizontal tracking
        ARW).  Compiled (``_pv_control_kernel``): 13 vehicles at 250 Hz cost the server a sixth of a core in numpy.

        Returns the thrust force and the (limited) velocity setpoint."""
        P = self._params
        gains = self._pv_gains
        if gains is None or self._pv_params_version != self._params_version:
            gains = self._pv_gains = np.array([
                P["MPC_XY_P"], P["MPC_Z_P"], P["MPC_XY_VEL_P_ACC"], P["MPC_Z_VEL_P_ACC"], P["MPC_XY_VEL_I_ACC"],
                P["MPC_Z_VEL_I_ACC"], P["MPC_XY_VEL_D_ACC"], P["MPC_Z_VEL_D_ACC"]])  # fmt: skip
            self._pv_params_version = self._params_version
        out = np.empty(6)
        _pv_control_kernel(
            dt, s.position_m, s.velocity_m_s, s.accel_m_s2, np.asarray(pos_sp, dtype=float),
            np.asarray(vel_ff, dtype=float), np.asarray(acc_ff, dtype=float), lim_h, lim_up, lim_dn, gains,
            self.mass_kg, GRAVITY_M_S2, P["MPC_THR_MAX"] * self.max_thrust_N, P["MPC_THR_MIN"] * self.max_thrust_N,
            self._tilt_limit(), self._vel_int, out, P["MPC_THR_XY_MARG"] * self.max_thrust_N,
        )  # fmt: skip
        return out[0:3], out[3:6]

    def _attitude_command(self, dt: float, s: VehicleState, sp: _Setpoint) -> VehicleCommand:
        if sp.q is not None:
            q = sp.q
            self._att_q_int = q.copy()
        else:  # body rates: integrate the reference attitude
            q = self._att_q_int if self._att_q_int is not None else np.asarray(s.quat_wxyz, dtype=float)
            w = sp.rates if sp.rates is not None else np.zeros(3)
            q = q + 0.5 * dt * quat_multiply(q, np.array([0.0, *w]))
            q = q / np.linalg.norm(q)
            self._att_q_int = q
        thrust_n = sp.thrust * self.max_thrust_N
        force = quat_to_dcm(q) @ np.array([0.0, 0.0, -thrust_n])
        self._thrust_fraction = sp.thrust
        self._yaw_cmd = _quat_to_euler(q)[2]
        self._vel_int[:] = 0.0
        return VehicleCommand(force, self._yaw_cmd, True, attitude_wxyz=q.copy(), thrust_fraction=sp.thrust)

    # ------------------------------------------------------------------ telemetry
    def send_telemetry(self, t_s: float, state: VehicleState | None = None) -> int:
        """Send every stream that is due on each link; returns the number of messages sent."""
        self._t = float(t_s)
        if state is not None:
            self._state = state
        if self._state is None:
            return 0
        n = 0
        for link in self.links:
            for name, iv in link.interval_s.items():
                if iv <= 0.0 or self._t < link.next_due[name]:
                    continue
                nd = link.next_due[name] + iv
                link.next_due[name] = nd if nd > self._t else self._t + iv
                self._send(link, self._build(STREAM_IDS[name]))
                n += 1
        self._release_out()
        return n

    def _build(self, msg_id: int):
        return self._builders[msg_id](self)

    def _time_boot_ms(self) -> int:
        return int(self._t * 1000.0) & 0xFFFFFFFF

    def _msg_heartbeat(self):
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, self.base_mode, self.custom_mode, status, 3
        )

    def _armable(self) -> bool:
        return self.armed or self._arming_check() is None

    def _msg_sys_status(self):
        health = _SENSORS | (_PREARM if self._armable() else 0)
        return mavlink.MAVLink_sys_status_message(
            _SENSORS | _PREARM, _SENSORS | _PREARM, health, 100, 16200, -1, 100, 0, 0, 0, 0, 0, 0
        )

    def _msg_extended_sys_state(self):
        if self.landed:
            ls = mavlink.MAV_LANDED_STATE_ON_GROUND
        elif self.armed and self.nav_state == "AUTO_TAKEOFF":
            ls = mavlink.MAV_LANDED_STATE_TAKEOFF
        elif self.armed and self.nav_state == "AUTO_LAND":
            ls = mavlink.MAV_LANDED_STATE_LANDING
        else:
            ls = mavlink.MAV_LANDED_STATE_IN_AIR
        return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, ls)

    def _msg_local_position_ned(self):
        s = self._state
        p = s.position_m - self.start_ned_m
        v = s.velocity_m_s
        return mavlink.MAVLink_local_position_ned_message(self._time_boot_ms(), *map(float, p), *map(float, v))

    def _msg_attitude_quaternion(self):
        s = self._state
        return mavlink.MAVLink_attitude_quaternion_message(
            self._time_boot_ms(), *map(float, s.quat_wxyz), *map(float, s.omega_rad_s)
        )

    def _msg_attitude(self):
        s = self._state
        return mavlink.MAVLink_attitude_message(
            self._time_boot_ms(), *_quat_to_euler(s.quat_wxyz), *map(float, s.omega_rad_s)
        )

    def _msg_global_position_int(self):
        s = self._state
        lat, lon, alt = self.geodetic(s.position_m)
        v = s.velocity_m_s
        hdg = int(round(math.degrees(_quat_to_euler(s.quat_wxyz)[2]) * 100.0)) % 36000

        def cms(x: float) -> int:
            return max(-32767, min(32767, int(round(x * 100.0))))

        return mavlink.MAVLink_global_position_int_message(
            self._time_boot_ms(),
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            int(round(alt * 1000.0)),
            int(round((self.home_ned_m[2] - s.position_m[2]) * 1000.0)),
            cms(v[0]),
            cms(v[1]),
            cms(v[2]),
            hdg,
        )

    def _msg_gps_raw_int(self):
        s = self._state
        lat, lon, alt = self.geodetic(s.position_m)
        v = s.velocity_m_s
        gs = float(np.hypot(v[0], v[1]))
        cog = int(round(math.degrees(math.atan2(v[1], v[0])) * 100.0)) % 36000 if gs > 0.2 else 65535
        return mavlink.MAVLink_gps_raw_int_message(
            int(self._t * 1e6),
            mavlink.GPS_FIX_TYPE_RTK_FIXED,
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            int(round(alt * 1000.0)),
            50,
            80,
            min(int(round(gs * 100.0)), 65534),
            cog,
            16,
        )

    def _msg_home_position(self):
        lat, lon, alt = self.geodetic(self.home_ned_m)
        h = self.home_ned_m - self.start_ned_m
        c, sn = math.cos(self.home_yaw_rad / 2.0), math.sin(self.home_yaw_rad / 2.0)
        return mavlink.MAVLink_home_position_message(
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            int(round(alt * 1000.0)),
            *map(float, h),
            [c, 0.0, 0.0, sn],
            0.0,
            0.0,
            0.0,
            int(self._t * 1e6),
        )

    def _msg_gps_global_origin(self):
        lat, lon, alt = self.geodetic(self.start_ned_m)
        return mavlink.MAVLink_gps_global_origin_message(
            int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000.0)), int(self._t * 1e6)
        )

    def _msg_battery_status(self):
        cells = [4050] * 4 + [65535] * 6
        return mavlink.MAVLink_battery_status_message(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767, cells, -1, -1, -1, 100
        )

    def _msg_vfr_hud(self):
        s = self._state
        v = s.velocity_m_s
        gs = float(np.hypot(v[0], v[1]))
        hdg = int(round(math.degrees(_quat_to_euler(s.quat_wxyz)[2]))) % 360
        alt = self.geodetic(s.position_m)[2]
        thr = int(round(100.0 * self._thrust_fraction)) if self.armed else 0
        return mavlink.MAVLink_vfr_hud_message(gs, gs, hdg, max(0, min(100, thr)), alt, -float(v[2]))

    def _msg_autopilot_version(self):
        return mavlink.MAVLink_autopilot_version_message(
            CAPABILITIES,
            FLIGHT_SW_VERSION,
            0,
            0,
            0,
            list(b"towline\0"),
            [0] * 8,
            [0] * 8,
            0,
            0,
            0x70_0000_0000 + self.sysid,
        )

    _builders: dict[int, Callable] = {
        mavlink.MAVLINK_MSG_ID_HEARTBEAT: _msg_heartbeat,
        mavlink.MAVLINK_MSG_ID_SYS_STATUS: _msg_sys_status,
        mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: _msg_extended_sys_state,
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: _msg_local_position_ned,
        mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: _msg_attitude_quaternion,
        mavlink.MAVLINK_MSG_ID_ATTITUDE: _msg_attitude,
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _msg_global_position_int,
        mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: _msg_gps_raw_int,
        mavlink.MAVLINK_MSG_ID_HOME_POSITION: _msg_home_position,
        mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: _msg_gps_global_origin,
        mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: _msg_battery_status,
        mavlink.MAVLINK_MSG_ID_VFR_HUD: _msg_vfr_hud,
        mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: _msg_autopilot_version,
    }
