"""PX4's navigator for a multicopter, as the embedded autopilot flies it (``Navigator``): Return (AUTO_RTL), Mission
(AUTO_MISSION), Orbit, the cruise speed DO_CHANGE_SPEED sets, and the geofence.

Each of them moves the auto modes' hold point (``_hold_ned``, which ``position_control._auto_velocity`` flies to with
PX4's cruise, climb and acceleration limits), adds a velocity feed-forward (``_nav_vel_ff``: Orbit's tangential
speed) or asks for the landing descent (``_nav_landing``: over the hold point, at PX4's landing speed profile).

* Return (PX4 ``RTL``, ``RTL_TYPE`` 0, direct): the destination is the closest of home and the rally points; the
  return altitude is PX4's ``RTL::computeReturnAltitude`` (``return_height``: ``RTL_RETURN_ALT`` above the
  destination, within ``RTL_MIN_DIST`` the ``RTL_CONE_ANG`` cone, never below twice ``NAV_ACC_RAD`` nor below the
  present altitude); phases climb (in place, at the braking point), return (at the cruise speed), then -- PX4 v1.16
  -- land at once with ``RTL_LAND_DELAY`` = 0, or descend to ``RTL_DESCEND_ALT`` and wait there that long first
  (-1: for ever).  A landed vehicle is refused Return.
* Mission: the uploaded items in order from the current one.  NAV_WAYPOINT (acceptance radius param2, else
  ``NAV_ACC_RAD``; ``NAV_MC_ALT_RAD`` vertically; hold time param1), NAV_TAKEOFF, NAV_LOITER_TIME, NAV_LOITER_UNLIM,
  NAV_LAND, NAV_RETURN_TO_LAUNCH (Return), DO_CHANGE_SPEED; any other command (camera, gimbal, ...) is passed over
  as done, as PX4 passes over what it has no payload for.  Started on the ground (armed) it first climbs in place to
  ``max(MIS_TAKEOFF_ALT, the first item's altitude)`` (PX4's implicit takeoff).  Each item done is a
  MISSION_ITEM_REACHED, each new current item a MISSION_CURRENT; after the last one it holds there.  Hold pauses
  it, Mission resumes it at the current item.
* Orbit (MAV_CMD_DO_ORBIT): a circle of param1 m (at most ``MC_ORBIT_RAD_MAX``) at param2 m/s (positive clockwise
  seen from above), about param5/param6 (NaN: here) at param7 (AMSL, whatever the command's frame, as PX4 reads it;
  NaN: this altitude), nose to the centre (yaw behaviour 0) or along the path (3).
* Geofence (PX4 ``Geofence``): the vehicle is out when higher than ``GF_MAX_VER_DIST`` above home, farther than
  ``GF_MAX_HOR_DIST`` from home (each 0: no limit), outside an inclusion polygon or circle or inside an exclusion one
  of the uploaded fence; on the way out ``GF_ACTION`` acts once: 1 warning, 2 Hold, 3 Return, 4 terminate, 5 Land.
  Deviation from PX4: ``GF_MAX_VER_DIST`` defaults to 120 m (PX4: 0, no limit), so that no setpoint -- MAVSDK's
  "60 % thrust" attitude example on a vehicle that hovers at 50 % -- climbs the simulated vehicle out of sight.
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.autopilot.frames import geodetic_to_ned, wrap_pi
from sim_bridge.autopilot.mission import FENCE, MISSION, RALLY, PlanItem
from sim_bridge.vehicles import VehicleState

Array = np.ndarray

# mission items the navigator flies to (the others are done as soon as they are current)
NAV_POSITION = {
    mavlink.MAV_CMD_NAV_WAYPOINT,
    mavlink.MAV_CMD_NAV_TAKEOFF,
    mavlink.MAV_CMD_NAV_LOITER_TIME,
    mavlink.MAV_CMD_NAV_LOITER_UNLIM,
    mavlink.MAV_CMD_NAV_LAND,
}

RELATIVE_FRAMES = {mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}


def return_height(d_m: float, h_now_m: float, P) -> float:
    """PX4 ``RTL::computeReturnAltitude`` for a multicopter: the height above the destination to return at, ``d_m``
    metres away horizontally, flying ``h_now_m`` above it now (``P``: the parameter table)."""
    ret, acc, cone = P["RTL_RETURN_ALT"], P["NAV_ACC_RAD"], P["RTL_CONE_ANG"]
    if cone <= 0:
        return max(h_now_m, ret)
    alt = ret
    if d_m <= acc:
        alt = 2.0 * d_m
    else:
        if d_m <= P["RTL_MIN_DIST"]:
            alt = min(d_m / math.tan(math.radians(min(max(cone, 1.0), 89.0))), alt)
        alt = max(alt, 2.0 * acc)
    return h_now_m if alt < h_now_m else min(alt, ret)


def point_in_polygon(p: Array, poly: list[Array]) -> bool:
    """Ray casting in the horizontal plane."""
    inside = False
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        if (a[1] > p[1]) != (b[1] > p[1]):
            x = a[0] + (p[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
            if p[0] < x:
                inside = not inside
    return inside


class Navigator:
    """EmbeddedAutopilot's navigator (a mixin: its state lives in ``EmbeddedAutopilot.__init__``)."""

    # ------------------------------------------------------------------ helpers
    def _item_ned(self, it: PlanItem, here: Array) -> Array:
        """Shared NED of an item's position (0/0 lat/lon or NaN: ``here``'s horizontal)."""
        out = here.copy()
        if it.x != 0 or it.y != 0:
            out[:2] = geodetic_to_ned(*self.origin, it.lat_deg, it.lon_deg, self.origin[2])[:2]
        if math.isfinite(it.z):
            out[2] = self.home_ned_m[2] - it.z if it.frame in RELATIVE_FRAMES else self.origin[2] - it.z
        return out

    def _cruise_speed(self) -> float:
        P = self._params
        v = self._cruise_m_s if self._cruise_m_s is not None else P["MPC_XY_CRUISE"]
        return min(v, P["MPC_XY_VEL_MAX"])

    def _reset_nav(self) -> None:
        """Leaving a navigator mode: no feed-forward, no landing descent."""
        self._nav_vel_ff = np.zeros(3)
        self._nav_landing = False
        self._land_ground_z = self.home_ned_m[2]

    def _face(self, target: Array) -> None:
        s = self._state
        d = target[:2] - s.position_m[:2]
        if float(np.hypot(*d)) > 1.0:
            self._yaw_hold = math.atan2(d[1], d[0])

    # ------------------------------------------------------------------ Return
    def _rtl_destination(self) -> Array:
        """Home, or the closest rally point if one is closer (RTL_TYPE 0)."""
        s = self._state
        best = self.home_ned_m.copy()
        for it in self._plans[RALLY]:
            p = self._item_ned(it, self.home_ned_m)
            if np.hypot(*(p[:2] - s.position_m[:2])) < np.hypot(*(best[:2] - s.position_m[:2])):
                best = p
        return best

    def _start_rtl(self) -> int:
        s = self._state
        if s is None or not self.armed or self.landed:
            self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Return mode denied: vehicle landed")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        self._enter_hold("AUTO_RTL")  # climb at the braking point
        self._reset_nav()
        dest = self._rtl_destination()
        d = float(np.hypot(*(dest[:2] - s.position_m[:2])))
        h = return_height(d, dest[2] - s.position_m[2], self._params)
        self._rtl_dest = dest
        self._rtl_z = dest[2] - h
        self._hold_ned[2] = min(self._rtl_z, s.position_m[2])
        self._rtl_phase = "climb"
        self._land_ground_z = dest[2]
        return mavlink.MAV_RESULT_ACCEPTED

    def _step_rtl(self, s: VehicleState) -> None:
        P = self._params
        p = s.position_m
        if self._rtl_phase == "climb" and abs(p[2] - self._hold_ned[2]) < P["NAV_MC_ALT_RAD"]:
            self._rtl_phase = "return"
            self._hold_ned = np.array([self._rtl_dest[0], self._rtl_dest[1], self._hold_ned[2]])
        if self._rtl_phase == "return":
            self._face(self._rtl_dest)
            if np.hypot(*(p[:2] - self._rtl_dest[:2])) < P["NAV_ACC_RAD"]:
                delay = P["RTL_LAND_DELAY"]
                self._rtl_phase = "land" if delay == 0 else "descend"
                self._hold_ned[2] = max(self._hold_ned[2], self._rtl_dest[2] - P["RTL_DESCEND_ALT"])
        if self._rtl_phase == "descend" and abs(p[2] - self._hold_ned[2]) < P["NAV_MC_ALT_RAD"]:
            self._rtl_phase, self._rtl_wait_t = "loiter", self._t
        if (
            self._rtl_phase == "loiter"
            and P["RTL_LAND_DELAY"] >= 0
            and self._t - self._rtl_wait_t >= P["RTL_LAND_DELAY"]
        ):
            self._rtl_phase = "land"
        if self._rtl_phase == "land":
            self._nav_landing = True

    # ------------------------------------------------------------------ Mission
    def _mission_state(self) -> int:
        items = self._plans[MISSION]
        if not items:
            return mavlink.MISSION_STATE_NO_MISSION
        if self._mis_done:
            return mavlink.MISSION_STATE_COMPLETE
        if self.nav_state == "AUTO_MISSION":
            return mavlink.MISSION_STATE_ACTIVE
        return mavlink.MISSION_STATE_PAUSED if self._mis_started else mavlink.MISSION_STATE_NOT_STARTED

    def _mission_changed(self) -> None:
        """A new mission (or none): start over at its first item; a running mission holds where it is."""
        self._mis_current, self._mis_done, self._mis_started = 0, False, False
        if self.nav_state == "AUTO_MISSION":
            self._enter_hold()
        self._send_all(self._msg_mission_current)

    def _set_mission_current(self, seq: int) -> bool:
        if not 0 <= seq < len(self._plans[MISSION]):
            return False
        self._mis_current, self._mis_done = seq, False
        if self.nav_state == "AUTO_MISSION":
            self._begin_item()
        self._send_all(self._msg_mission_current)
        return True

    def _mission_problem(self) -> str | None:
        """Why the uploaded mission cannot fly (None: it can)."""
        items = self._plans[MISSION]
        if not any(it.command in NAV_POSITION for it in items):
            return "no valid mission available"
        first = next((it for it in items if it.command in NAV_POSITION and (it.x != 0 or it.y != 0)), None)
        limit = self._params["MIS_DIST_1WP"]
        if first is not None and limit > 0 and self._state is not None:
            d = float(np.hypot(*(self._item_ned(first, self.home_ned_m)[:2] - self.home_ned_m[:2])))
            if d > limit:  # PX4's feasibility check (MissionFeasibilityChecker::checkDistanceToFirstWaypoint)
                return f"first waypoint too far away: {d:.0f} m"
        return None

    def _start_mission(self) -> int:
        why = self._mission_problem()
        if why is not None:
            self._statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Mission rejected: {why}")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if self._mis_done:  # a finished mission starts over
            self._mis_current, self._mis_done = 0, False
        self._set_nav("AUTO_MISSION")
        self._reset_nav()
        self._mis_started = True
        self._mis_takeoff = False
        if self._state is not None:
            self._enter_hold("AUTO_MISSION")
            if self.armed and self.landed:
                self._mission_takeoff()
            else:
                self._begin_item()
        self._send_all(self._msg_mission_current)
        return mavlink.MAV_RESULT_ACCEPTED

    def _mission_takeoff(self) -> None:
        """PX4's implicit takeoff: in place to max(MIS_TAKEOFF_ALT, the first position item's height)."""
        s = self._state
        first = next((it for it in self._plans[MISSION][self._mis_current :] if it.command in NAV_POSITION), None)
        h = self._params["MIS_TAKEOFF_ALT"]
        if first is not None:
            h = max(h, self.home_ned_m[2] - self._item_ned(first, s.position_m)[2])
        self._hold_ned = s.position_m.copy()
        self._hold_ned[2] = self.home_ned_m[2] - h
        self._mis_takeoff = True

    def _begin_item(self) -> None:
        """Make the current item the navigator's target (items without a position are done at once)."""
        items = self._plans[MISSION]
        while self._mis_current < len(items):
            it = items[self._mis_current]
            if it.command in NAV_POSITION:
                self._hold_ned = self._item_ned(it, self._state.position_m)
                self._nav_landing = False
                self._mis_hold_since = None
                return
            if it.command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                self._item_reached()
                self._start_rtl()
                return
            if it.command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
                self._change_speed(it.params[0], it.params[1])
            self._item_reached(advance_only=True)
        self._mission_finished()

    def _item_reached(self, advance_only: bool = False) -> None:
        seq = self._mis_current
        self._send_all(lambda: mavlink.MAVLink_mission_item_reached_message(seq))
        self._mis_current = seq + 1
        if self._mis_current < len(self._plans[MISSION]):
            self._send_all(self._msg_mission_current)
        if not advance_only:
            self._begin_item()

    def _mission_finished(self) -> None:
        self._mis_done = True
        self._mis_current = max(len(self._plans[MISSION]) - 1, 0)
        self._send_all(self._msg_mission_current)
        if self._state is not None and not self._nav_landing:
            self._hold_ned = self._state.position_m.copy() if self.landed else self._hold_ned

    def _step_mission(self, s: VehicleState) -> None:
        P = self._params
        if self._mis_done or not self.armed:
            return
        if self._mis_takeoff:
            if abs(s.position_m[2] - self._hold_ned[2]) < P["NAV_MC_ALT_RAD"]:
                self._mis_takeoff = False
                self._begin_item()
            return
        items = self._plans[MISSION]
        if self._mis_current >= len(items):
            return
        it = items[self._mis_current]
        if it.command == mavlink.MAV_CMD_NAV_LAND:
            self._land_ground_z = self.home_ned_m[2]
            if np.hypot(*(s.position_m[:2] - self._hold_ned[:2])) < P["NAV_ACC_RAD"]:
                self._nav_landing = True
            if not self.armed or self.landed and self._took_off:
                self._item_reached(advance_only=True)
                self._mission_finished()
            return
        self._face(self._hold_ned)
        if not math.isnan(it.params[3]) and it.command == mavlink.MAV_CMD_NAV_WAYPOINT:
            self._yaw_hold = wrap_pi(math.radians(it.params[3]))
        acc = it.params[1] if it.command == mavlink.MAV_CMD_NAV_WAYPOINT and it.params[1] > 0 else P["NAV_ACC_RAD"]
        d = s.position_m - self._hold_ned
        if np.hypot(d[0], d[1]) > acc or abs(d[2]) > P["NAV_MC_ALT_RAD"]:
            return
        if self._mis_hold_since is None:
            self._mis_hold_since = self._t
        if it.command == mavlink.MAV_CMD_NAV_LOITER_UNLIM:
            return
        hold = it.params[0] if it.command in (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_LOITER_TIME) else 0.0
        if self._t - self._mis_hold_since >= (hold if math.isfinite(hold) else 0.0):
            self._item_reached()

    # ------------------------------------------------------------------ Orbit, speed
    def _start_orbit(self, p: tuple, frame: int | None) -> int:
        s = self._state
        P = self._params
        if s is None or not self.armed or self.landed:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        r = p[0] if math.isfinite(p[0]) else self._orbit_r
        v = p[1] if math.isfinite(p[1]) else self._orbit_v
        if not 1.0 <= abs(r) <= P["MC_ORBIT_RAD_MAX"] or abs(v) > P["MPC_XY_VEL_MAX"]:
            return mavlink.MAV_RESULT_DENIED
        center = s.position_m.copy()
        if math.isfinite(p[4]) and math.isfinite(p[5]) and (p[4] != 0.0 or p[5] != 0.0):
            if not (abs(p[4]) <= 90.0 and abs(p[5]) <= 180.0):
                return mavlink.MAV_RESULT_DENIED
            center[:2] = geodetic_to_ned(*self.origin, p[4], p[5], self.origin[2])[:2]
        if math.isfinite(p[6]):  # AMSL whatever the frame says, as PX4's FlightTaskOrbit reads it (MAVSDK's
            center[2] = self.origin[2] - p[6]  # do_orbit sends an AMSL altitude in MAV_FRAME_GLOBAL_RELATIVE_ALT)
        self._enter_hold("ORBIT")
        self._reset_nav()
        d = s.position_m[:2] - center[:2]
        self._orbit_center, self._orbit_r, self._orbit_v = center, abs(r), v
        self._orbit_yaw_mode = int(p[2]) if math.isfinite(p[2]) else 0
        self._orbit_angle = math.atan2(d[1], d[0]) if float(np.hypot(*d)) > 0.1 else 0.0
        return mavlink.MAV_RESULT_ACCEPTED

    def _step_orbit(self, dt: float) -> None:
        c, r, v = self._orbit_center, self._orbit_r, self._orbit_v
        self._orbit_angle = wrap_pi(self._orbit_angle + v / r * dt)
        a = self._orbit_angle
        self._hold_ned = np.array([c[0] + r * math.cos(a), c[1] + r * math.sin(a), c[2]])
        self._nav_vel_ff = np.array([-v * math.sin(a), v * math.cos(a), 0.0])
        self._yaw_hold = math.atan2(-math.sin(a), -math.cos(a))  # nose to the centre
        if self._orbit_yaw_mode == mavlink.ORBIT_YAW_BEHAVIOUR_HOLD_FRONT_TANGENT_TO_CIRCLE:
            self._yaw_hold = math.atan2(self._nav_vel_ff[1], self._nav_vel_ff[0])

    def _change_speed(self, speed_type: float, speed: float) -> bool:
        """DO_CHANGE_SPEED for a multicopter: the ground (or air) speed of the auto modes; -1 no change, -2 (or
        0 with PX4) back to MPC_XY_CRUISE; climb/descent speed types are not taken."""
        if not (math.isfinite(speed) and math.isfinite(speed_type)) or int(speed_type) not in (0, 1):
            return False
        if speed == -2.0 or speed == 0.0:
            self._cruise_m_s = None
        elif speed > 0:
            self._cruise_m_s = min(speed, self._params["MPC_XY_VEL_MAX"])
        return True

    # ------------------------------------------------------------------ geofence
    def _outside_fence(self, s: VehicleState) -> str | None:
        P = self._params
        p, home = s.position_m, self.home_ned_m
        if P["GF_MAX_VER_DIST"] > 0 and home[2] - p[2] > P["GF_MAX_VER_DIST"]:
            return "max altitude"
        if P["GF_MAX_HOR_DIST"] > 0 and np.hypot(*(p[:2] - home[:2])) > P["GF_MAX_HOR_DIST"]:
            return "max distance"
        items = self._plans[FENCE]
        i = 0
        while i < len(items):
            it = items[i]
            if it.command in (mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION):
                c = self._item_ned(it, p)
                inside = np.hypot(*(p[:2] - c[:2])) <= it.params[0]
                if inside != (it.command == mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION):
                    return "fence circle"
                i += 1
            elif it.command in (mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                                mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION):  # fmt: skip
                n = max(int(it.params[0]), 1)
                poly = [self._item_ned(v, p)[:2] for v in items[i : i + n]]
                inside = len(poly) >= 3 and point_in_polygon(p[:2], poly)
                if inside != (it.command == mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION):
                    return "fence polygon"
                i += n
            else:
                i += 1
        return None

    def _step_geofence(self, s: VehicleState) -> None:
        why = self._outside_fence(s) if self.armed and not self.landed else None
        breach = why is not None
        if breach and not self._fence_breached:
            self.geofence_breaches += 1
            act = int(self._params["GF_ACTION"])
            self._statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Geofence exceeded ({why})")
            if act == 2:
                self._enter_hold()
            elif act == 3:
                if self._start_rtl() != mavlink.MAV_RESULT_ACCEPTED:
                    self._enter_hold()
            elif act == 4:
                self._disarm("flight termination (geofence)")
            elif act == 5:
                self._start_land()
        self._fence_breached = breach

    # ------------------------------------------------------------------ the step
    def _step_navigator(self, s: VehicleState, dt: float) -> None:
        self._step_geofence(s)
        if not self.armed:
            return
        if self.nav_state == "AUTO_RTL":
            self._step_rtl(s)
        elif self.nav_state == "AUTO_MISSION":
            self._step_mission(s)
        elif self.nav_state == "ORBIT":
            self._step_orbit(dt)
