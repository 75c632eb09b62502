"""PX4's flight modes (``nav_state``, the custom-mode codec) and their logic: arming, hold, takeoff, land, the land
detector, offboard loss (``FlightModes``)."""

from __future__ import annotations

import math
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.autopilot.frames import quat_to_euler
from sim_bridge.vehicles import IDLE, VehicleState

MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7

SUB_READY, SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND = 1, 2, 3, 4, 5, 6

SUB_POSCTL_ORBIT = 1  # PX4_CUSTOM_SUB_MODE_POSCTL_ORBIT

# nav_state -> (main, sub); names as PX4's vehicle_status NAVIGATION_STATE_*
NAV_STATES: dict[str, tuple[int, int]] = {
    "AUTO_LOITER": (MAIN_AUTO, SUB_LOITER),
    "AUTO_TAKEOFF": (MAIN_AUTO, SUB_TAKEOFF),
    "AUTO_LAND": (MAIN_AUTO, SUB_LAND),
    "AUTO_RTL": (MAIN_AUTO, SUB_RTL),
    "AUTO_MISSION": (MAIN_AUTO, SUB_MISSION),
    "OFFBOARD": (MAIN_OFFBOARD, 0),
    "POSCTL": (MAIN_POSCTL, 0),
    "ORBIT": (MAIN_POSCTL, SUB_POSCTL_ORBIT),
    "ALTCTL": (MAIN_ALTCTL, 0),
}

# nav_state -> MAV_STANDARD_MODE, as PX4's mode_util::getStandardModeFromNavState for a multicopter (not VTOL); the
# others (Hold, Offboard) are NON_STANDARD (0)
STANDARD_MODES: dict[str, int] = {
    "POSCTL": mavlink.MAV_STANDARD_MODE_POSITION_HOLD,
    "ORBIT": mavlink.MAV_STANDARD_MODE_ORBIT,
    "ALTCTL": mavlink.MAV_STANDARD_MODE_ALTITUDE_HOLD,
    "AUTO_RTL": mavlink.MAV_STANDARD_MODE_SAFE_RECOVERY,
    "AUTO_MISSION": mavlink.MAV_STANDARD_MODE_MISSION,
    "AUTO_LAND": mavlink.MAV_STANDARD_MODE_LAND,
    "AUTO_TAKEOFF": mavlink.MAV_STANDARD_MODE_TAKEOFF,
}

MANUAL_NAV = ("POSCTL", "ALTCTL")  # the nav states that fly MANUAL_CONTROL's sticks
# PX4's mode_requirements.cpp: the modes that set mode_req_prevent_arming (of those flown here)
PREVENT_ARMING = ("AUTO_RTL", "AUTO_LAND", "ORBIT")
# the modes a disarmed vehicle selects without their armed-time checks (the others' own code already takes them
# disarmed: Hold, Takeoff, Land; Mission without a valid mission too, with one it starts as when armed)
DISARMED_AS_IS = ("AUTO_RTL", "POSCTL", "ALTCTL")


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """HEARTBEAT.custom_mode of PX4: ``main_mode << 16 | sub_mode << 24``."""
    return (main_mode & 0xFF) << 16 | (sub_mode & 0xFF) << 24


def decode_px4_custom_mode(custom_mode: int) -> tuple[int, int]:
    """(main_mode, sub_mode) of a PX4 HEARTBEAT.custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


class FlightModes:
    """EmbeddedAutopilot's modes (a mixin: its state lives in ``EmbeddedAutopilot.__init__``)."""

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
        elif self.nav_state in ("POSCTL", "ALTCTL", "ORBIT"):  # PX4 position / altitude: manual input, stabilised
            b |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
            if self.nav_state != "ALTCTL":
                b |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        else:  # PX4 auto modes: flag_control_auto_enabled
            b |= (
                mavlink.MAV_MODE_FLAG_AUTO_ENABLED
                | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
                | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
            )
        return b

    def _arming_check(self) -> str | None:
        s = self._state
        if s is None or not (np.all(np.isfinite(s.position_m)) and np.all(np.isfinite(s.velocity_m_s))):
            return "no valid local position"
        if not self.landed:
            return "not landed"
        # the mode's own requirements, as PX4's mode_requirements.cpp lists them for arming in it
        if self.nav_state in PREVENT_ARMING:
            return f"{self.nav_state} does not allow arming"
        if self.nav_state == "OFFBOARD" and not self._offboard_signal():
            return "no offboard signal"
        if self.nav_state == "AUTO_MISSION" and (why := self._mission_problem()) is not None:
            return why
        if self.nav_state in MANUAL_NAV and not self._sticks_fresh():
            return "no manual control input"
        return None

    def _arm(self) -> None:
        s = self._state
        self.armed = True
        self._armed_t = self._t
        self._armed_utc_us, self._takeoff_utc_us = int(time.time() * 1e6), 0
        self._flight_uuid = (self._flight_uuid + 1) & 0xFFFFFFFFFFFFFFFF
        self._took_off = False
        self._landed_since = None
        self._vel_int[:] = 0.0
        if s is not None:  # PX4 sets home on arming
            self.home_ned_m = s.position_m.copy()
            self.home_yaw_rad = quat_to_euler(s.quat_wxyz)[2]
            self._hold_ned = s.position_m.copy()
            self._yaw_hold = self.home_yaw_rad
            if self.nav_state == "AUTO_TAKEOFF":  # armed in takeoff mode: climb from here
                self._hold_ned[2] = self._takeoff_z
        if self.nav_state in MANUAL_NAV:  # armed in a stick mode (selected disarmed): its controller starts here
            self._enter_manual()
        self._status_dirty = True
        self._statustext(mavlink.MAV_SEVERITY_INFO, "Armed by external command")
        self._send_all(self._msg_home_position)

    def _disarm(self, reason: str) -> None:
        self.armed = False
        self.failsafe_active = False
        self._took_off = False
        self._cmd = IDLE
        self._vel_int[:] = 0.0
        if self.nav_state in ("AUTO_LAND", "AUTO_TAKEOFF", "AUTO_RTL", "ORBIT"):
            self._set_nav("AUTO_LOITER")
            if self._state is not None:
                self._hold_ned = self._state.position_m.copy()
        self._status_dirty = True
        self._statustext(mavlink.MAV_SEVERITY_INFO, f"Disarmed by {reason}")

    def _begin_failsafe(self) -> None:
        """A failsafe takes the vehicle: the modes from now on are the failsafe's, and the user's intention stays
        the mode it interrupted (PX4: vehicle_status.nav_state_user_intention, CURRENT_MODE's intended_custom_mode)
        until a mode asked for or the disarm ends the failsafe."""
        if not self.failsafe_active:
            self.intended_custom_mode = self.custom_mode
        self.last_failsafe_t = self._t
        self.failsafe_active = True

    def _request_mode(self, target: str) -> int:
        """A mode commanded over a link (DO_SET_MODE / SET_MODE): accepted, it ends a failsafe's mode (PX4: the
        user intention changed, the failsafe's OnModeChangeOrDisarm actions cleared).  Disarmed, any mode is taken
        as it is (PX4's UserModeIntention::change: "Always allow mode change while disarmed"; measured on PX4 v1.16
        SITL: Mission without a mission, Position and Altitude without sticks, Return on the ground all ACCEPTED and
        reported as the mode; Offboard without setpoints ACCEPTED and reported as Hold), and arming in it is what
        checks it (``_arming_check``)."""
        if not self.armed and (target in DISARMED_AS_IS or target == "AUTO_MISSION" and self._mission_problem()):
            self._select_disarmed(target)
            return mavlink.MAV_RESULT_ACCEPTED
        if not self.armed and target == "OFFBOARD" and not self._offboard_signal():
            # PX4 v1.16 SITL, measured: ACCEPTED, and its HEARTBEAT goes on reporting Hold (no signal to fly).  PX4
            # keeps Offboard as the intention and refuses the arming; here no intention is kept apart while
            # disarmed, so the arming in Hold is taken (a difference left: docs/ground-stations.md)
            if self.nav_state != "AUTO_LOITER":
                self._enter_hold()
            self.failsafe_active = False
            return mavlink.MAV_RESULT_ACCEPTED
        result = self._commanded_mode(target)
        if result == mavlink.MAV_RESULT_ACCEPTED:
            self.failsafe_active = False
        return result

    def _select_disarmed(self, nav: str) -> None:
        """A disarmed vehicle in mode ``nav``, waiting where it stands for the arming that starts it (a mode asked
        for: it ends a failsafe's)."""
        self.failsafe_active = False
        self._set_nav(nav)
        if self._state is not None:
            self._hold_ned = self._state.position_m.copy()
        self._yaw_hold = self._current_yaw()

    def _commanded_mode(self, target: str) -> int:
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
        if target == "AUTO_RTL":
            return mavlink.MAV_RESULT_ACCEPTED if self.nav_state == "AUTO_RTL" else self._start_rtl()
        if target == "AUTO_MISSION":
            return mavlink.MAV_RESULT_ACCEPTED if self.nav_state == "AUTO_MISSION" else self._start_mission()
        return mavlink.MAV_RESULT_UNSUPPORTED

    # ------------------------------------------------------------------ modes
    def _set_nav(self, nav: str) -> None:
        if nav != self.nav_state:
            self.nav_state = nav
            self.mode_changes.append((self._t, nav))
            self._status_dirty = True
            self._reset_nav()

    def _current_yaw(self) -> float:
        return quat_to_euler(self._state.quat_wxyz)[2] if self._state is not None else 0.0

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
            self._begin_failsafe()  # the disarm below clears it again
            act = int(P["COM_OBL_RC_ACT"])
            if act in (6, 7) and self.armed:
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: offboard lost, disarming")
                self._disarm("failsafe")
                self._enter_hold()
            elif act == 4:
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: offboard lost, activating Land")
                self._start_land()
            elif act == 3 and self._start_rtl() == mavlink.MAV_RESULT_ACCEPTED:
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: offboard lost, activating Return")
            else:  # 5 Hold; 0-2 need RC; Return refused (landed): Hold
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: offboard lost, activating Hold")
                self._enter_hold()
        if not self.armed:
            return
        if not self.landed:
            if not self._took_off:
                self._takeoff_utc_us = int(time.time() * 1e6)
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

    def _armable(self) -> bool:
        return self.armed or self._arming_check() is None
