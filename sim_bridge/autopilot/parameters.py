"""PX4's parameters as the embedded autopilot keeps them: the table (names, types, defaults, ranges) and the
parameter protocol (``ParameterProtocol``)."""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.autopilot.link import COMP_ID, Link
from sim_bridge.vehicles import GRAVITY_M_S2

PARAM_LIST_INTERVAL_S = 1.0  # a full parameter list per source at most this often (QGC/MAVSDK ask once on connect)

PARAM_LISTS_PER_INTERVAL = 4  # ... and per link, whatever the sources claim to be (a sysid costs nothing to forge)

PARAM_INT32, PARAM_REAL32 = mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_REAL32


@dataclass(frozen=True)
class ParamSpec:
    name: str
    type: int
    default: float
    lo: float
    hi: float
    read_only: bool = False


PARAM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("BAT1_CAPACITY", PARAM_REAL32, 5000.0, -1.0, 100000.0),  # mAh (PX4 -1 = unknown; Towline sets one)
    ParamSpec("BAT1_N_CELLS", PARAM_INT32, 4, 1, 50),  # PX4 SITL rcS: 4
    ParamSpec("BAT1_V_CHARGED", PARAM_REAL32, 4.05, 3.0, 5.0),  # V per cell, full
    ParamSpec("BAT1_V_EMPTY", PARAM_REAL32, 3.6, 2.5, 4.5),  # V per cell, empty
    ParamSpec("BAT_CRIT_THR", PARAM_REAL32, 0.07, 0.05, 0.5),  # remaining fraction: critical
    ParamSpec("BAT_EMERGEN_THR", PARAM_REAL32, 0.05, 0.03, 0.5),  # remaining fraction: emergency
    ParamSpec("BAT_LOW_THR", PARAM_REAL32, 0.15, 0.12, 0.5),  # remaining fraction: low (warning)
    ParamSpec("COM_DISARM_LAND", PARAM_REAL32, 2.0, -1.0, 20.0),  # s landed before auto-disarm (<= 0 off)
    ParamSpec("COM_DISARM_PRFLT", PARAM_REAL32, 10.0, -1.0, 60.0),  # s armed without takeoff before disarm
    ParamSpec(
        "COM_LOW_BAT_ACT", PARAM_INT32, 3, 0, 3
    ),  # 0 warn, 2 land, 3 return at critical/land at emergency (SITL rcS: 3)
    ParamSpec("COM_OBL_RC_ACT", PARAM_INT32, 5, 0, 7),  # offboard loss action; PX4 default 0 (Position)
    ParamSpec("COM_OF_LOSS_T", PARAM_REAL32, 1.0, 0.0, 60.0),  # s without setpoint -> offboard lost
    ParamSpec("COM_RC_LOSS_T", PARAM_REAL32, 0.5, 0.0, 35.0),  # s without MANUAL_CONTROL: manual control lost
    ParamSpec("GF_ACTION", PARAM_INT32, 2, 0, 5),  # 0 none, 1 warning, 2 hold, 3 return, 4 terminate, 5 land
    ParamSpec("GF_MAX_HOR_DIST", PARAM_REAL32, 0.0, 0.0, 10000.0),  # m from home (0: off)
    ParamSpec("GF_MAX_VER_DIST", PARAM_REAL32, 120.0, 0.0, 10000.0),  # m above home (PX4 0 = off; see docs)
    ParamSpec("LNDMC_TRIG_TIME", PARAM_REAL32, 1.0, 0.1, 10.0),  # s of ground contact -> landed
    ParamSpec("MAV_COMP_ID", PARAM_INT32, COMP_ID, 1, 255, True),
    ParamSpec("MAV_SYS_ID", PARAM_INT32, 1, 1, 255, True),  # set per instance
    ParamSpec("MC_ORBIT_RAD_MAX", PARAM_REAL32, 1000.0, 1.0, 10000.0),  # m
    ParamSpec("MC_YAWRATE_MAX", PARAM_REAL32, 200.0, 0.0, 1800.0),  # deg/s, offboard yaw slew
    ParamSpec("MIS_DIST_1WP", PARAM_REAL32, 10000.0, -1.0, 100000.0),  # m, home to the first waypoint at most
    ParamSpec("MIS_TAKEOFF_ALT", PARAM_REAL32, 2.5, 0.0, 1000.0),  # m above home
    ParamSpec("MPC_ACC_DOWN_MAX", PARAM_REAL32, 3.0, 0.5, 15.0),  # auto modes, m/s^2
    ParamSpec("MPC_ACC_HOR", PARAM_REAL32, 3.0, 0.5, 15.0),  # auto and Position modes, m/s^2 (also braking distance)
    ParamSpec("MPC_ACC_UP_MAX", PARAM_REAL32, 4.0, 0.5, 15.0),  # auto modes, m/s^2
    ParamSpec("MPC_HOLD_DZ", PARAM_REAL32, 0.1, 0.0, 1.0),  # the sticks' deadzone in Position and Altitude
    ParamSpec("MPC_HOLD_MAX_XY", PARAM_REAL32, 0.8, 0.0, 3.0),  # m/s: PX4's MPC_POS_MODE 0 only (not modelled)
    ParamSpec("MPC_JERK_MAX", PARAM_REAL32, 8.0, 0.5, 500.0),  # m/s^3, Position mode's stick acceleration slew
    ParamSpec("MPC_LAND_ALT1", PARAM_REAL32, 10.0, 0.0, 122.0),  # m: below it the descent slows
    ParamSpec("MPC_LAND_ALT2", PARAM_REAL32, 5.0, 0.0, 122.0),  # m: below it MPC_LAND_SPEED
    ParamSpec("MPC_LAND_SPEED", PARAM_REAL32, 0.7, 0.1, 5.0),  # m/s
    ParamSpec("MPC_MAN_TILT_MAX", PARAM_REAL32, 35.0, 1.0, 70.0),  # deg, Altitude mode stick tilt
    ParamSpec("MPC_MAN_Y_MAX", PARAM_REAL32, 150.0, 0.0, 400.0),  # deg/s, manual yaw rate
    ParamSpec("MPC_THR_MAX", PARAM_REAL32, 1.0, 0.0, 1.0),  # fraction of max thrust
    ParamSpec("MPC_THR_MIN", PARAM_REAL32, 0.12, 0.0, 0.5),  # fraction of max thrust (airborne)
    ParamSpec("MPC_THR_XY_MARG", PARAM_REAL32, 0.3, 0.0, 0.5),  # fraction of max thrust kept for the horizontal
    ParamSpec("MPC_TILTMAX_AIR", PARAM_REAL32, 45.0, 1.0, 89.0),  # deg
    ParamSpec("MPC_TKO_SPEED", PARAM_REAL32, 1.5, 0.1, 5.0),  # m/s
    ParamSpec("MPC_USE_HTE", PARAM_INT32, 0, 0, 1, True),  # PX4 default 1; Towline needs 0 (see reference)
    ParamSpec("MPC_VEL_MANUAL", PARAM_REAL32, 10.0, 3.0, 20.0),  # m/s, Position mode full stick
    ParamSpec("MPC_XY_CRUISE", PARAM_REAL32, 5.0, 0.5, 20.0),  # auto modes, m/s
    ParamSpec("MPC_XY_MAN_EXPO", PARAM_REAL32, 0.6, 0.0, 1.0),  # the horizontal sticks' expo
    ParamSpec("MPC_XY_P", PARAM_REAL32, 0.95, 0.0, 5.0),
    ParamSpec("MPC_XY_VEL_D_ACC", PARAM_REAL32, 0.2, 0.0, 2.0),
    ParamSpec("MPC_XY_VEL_I_ACC", PARAM_REAL32, 0.4, 0.0, 60.0),
    ParamSpec("MPC_XY_VEL_MAX", PARAM_REAL32, 12.0, 0.0, 20.0),
    ParamSpec("MPC_XY_VEL_P_ACC", PARAM_REAL32, 1.8, 0.1, 5.0),
    ParamSpec("MPC_YAWRAUTO_MAX", PARAM_REAL32, 45.0, 0.0, 360.0),  # deg/s, auto modes yaw slew
    ParamSpec("MPC_YAW_EXPO", PARAM_REAL32, 0.6, 0.0, 1.0),  # the yaw stick's expo
    ParamSpec("MPC_Z_MAN_EXPO", PARAM_REAL32, 0.6, 0.0, 1.0),  # the throttle stick's expo
    ParamSpec("MPC_Z_P", PARAM_REAL32, 1.0, 0.0, 5.0),
    ParamSpec("MPC_Z_VEL_D_ACC", PARAM_REAL32, 0.0, 0.0, 2.0),
    ParamSpec("MPC_Z_VEL_I_ACC", PARAM_REAL32, 2.0, 0.0, 3.0),
    ParamSpec("MPC_Z_VEL_MAX_DN", PARAM_REAL32, 1.5, 0.5, 4.0),
    ParamSpec("MPC_Z_VEL_MAX_UP", PARAM_REAL32, 3.0, 0.5, 8.0),
    ParamSpec("MPC_Z_VEL_P_ACC", PARAM_REAL32, 4.0, 2.0, 15.0),
    ParamSpec("MPC_Z_V_AUTO_DN", PARAM_REAL32, 1.5, 0.5, 4.0),
    ParamSpec("MPC_Z_V_AUTO_UP", PARAM_REAL32, 3.0, 0.5, 8.0),
    ParamSpec("NAV_ACC_RAD", PARAM_REAL32, 2.0, 0.05, 200.0),  # m, waypoint acceptance (rc.mc_defaults: 2)
    ParamSpec("NAV_MC_ALT_RAD", PARAM_REAL32, 0.8, 0.05, 10.0),  # m, takeoff altitude reached
    ParamSpec("NAV_RCL_ACT", PARAM_INT32, 2, 1, 6),  # manual control loss: 1 Hold, 2 Return, 3 Land, 6 disarm
    ParamSpec("RTL_CONE_ANG", PARAM_INT32, 45, 0, 90),  # deg, return altitude cone half-angle (0: off)
    ParamSpec("RTL_DESCEND_ALT", PARAM_REAL32, 10.0, 0.0, 10000.0),  # m, loiter altitude (rc.mc_defaults: 10)
    ParamSpec("RTL_LAND_DELAY", PARAM_REAL32, 0.0, -1.0, 300.0),  # s at RTL_DESCEND_ALT (0: land at once, -1 never)
    ParamSpec("RTL_MIN_DIST", PARAM_REAL32, 10.0, 0.5, 10000.0),  # m: within it the cone applies
    ParamSpec("RTL_RETURN_ALT", PARAM_REAL32, 30.0, 0.0, 10000.0),  # m above home (rc.mc_defaults: 30)
    ParamSpec("RTL_TYPE", PARAM_INT32, 0, 0, 0, True),  # 0: closest of home and rally points, direct
)

PARAM_INDEX = {p.name: i for i, p in enumerate(PARAM_SPECS)}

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


def param_to_wire(spec: ParamSpec, value: float) -> float:
    """PX4 encodes INT32 parameters bytewise in PARAM_VALUE.param_value."""
    if spec.type == PARAM_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def param_from_wire(spec: ParamSpec, value: float) -> float:
    if spec.type == PARAM_INT32:
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return float(value)


class ParameterProtocol:
    """EmbeddedAutopilot's parameters (a mixin: its state lives in ``EmbeddedAutopilot.__init__``)."""

    # ------------------------------------------------------------------ public state
    def param(self, name: str) -> float:
        return self._params[name]

    def set_param(self, name: str, value: float) -> bool:
        """Set a parameter as PARAM_SET would (range-checked; read-only ones refused). True if set."""
        spec = PARAM_SPECS[PARAM_INDEX[name]]
        v = float(value)
        if spec.read_only or not math.isfinite(v) or not spec.lo <= v <= spec.hi:
            return False
        self._params[name] = float(round(v)) if spec.type == PARAM_INT32 else v
        self._params_version += 1
        return True

    @property
    def params(self) -> dict[str, float]:
        return dict(self._params)

    # ------------------------------------------------------------------ parameters
    def _msg_param(self, index: int):
        spec = PARAM_SPECS[index]
        return mavlink.MAVLink_param_value_message(
            spec.name.encode(), param_to_wire(spec, self._params[spec.name]), spec.type, len(PARAM_SPECS), index
        )

    def _on_param_request_list(self, link: Link, m) -> None:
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

    def _on_param_request_read(self, link: Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        idx = PARAM_INDEX.get(m.param_id) if m.param_index < 0 else m.param_index
        if idx is not None and 0 <= idx < len(PARAM_SPECS):
            self._send(link, self._msg_param(idx))

    def _on_param_set(self, link: Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        idx = PARAM_INDEX.get(m.param_id)
        if idx is None:
            return  # PX4 ignores unknown names (no PARAM_VALUE)
        spec = PARAM_SPECS[idx]
        self.set_param(spec.name, param_from_wire(spec, m.param_value))  # refused -> old value echoed
        self._send_all(lambda: self._msg_param(idx))

    parameters_handlers: dict[str, Callable] = {
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
    }
