"""COMMAND_LONG / COMMAND_INT: each MAV_CMD the embedded autopilot answers, acknowledged at once (``Commands``)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.autopilot.frames import MAX_ALT_M, geodetic_ok, geodetic_to_ned, wrap_pi
from sim_bridge.autopilot.link import Link
from sim_bridge.autopilot.modes import (
    MAIN_ACRO,
    MAIN_ALTCTL,
    MAIN_AUTO,
    MAIN_MANUAL,
    MAIN_OFFBOARD,
    MAIN_POSCTL,
    MAIN_STABILIZED,
    SUB_LAND,
    SUB_LOITER,
    SUB_MISSION,
    SUB_RTL,
    SUB_TAKEOFF,
    decode_px4_custom_mode,
)
from sim_bridge.autopilot.streams import REQUESTABLE, STATELESS, STREAM_IDS, STREAM_NAMES


class Commands:
    """EmbeddedAutopilot's commands (a mixin: its state lives in ``EmbeddedAutopilot.__init__``)."""

    # ------------------------------------------------------------------ commands
    def _on_command_long(self, link: Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        self._command(link, m, m.command, p, frame=None)

    def _on_command_int(self, link: Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        p = (m.param1, m.param2, m.param3, m.param4, m.x * 1e-7, m.y * 1e-7, m.z)
        self._command(link, m, m.command, p, frame=m.frame)

    def _command(self, link: Link, m, cmd: int, p: tuple, frame: int | None) -> None:
        self.commands[cmd] = self.commands.get(cmd, 0) + 1
        handler = self._command_handlers.get(cmd)
        result = handler(self, link, p, frame) if handler is not None else mavlink.MAV_RESULT_UNSUPPORTED
        self.command_results[result] = self.command_results.get(result, 0) + 1
        ack = mavlink.MAVLink_command_ack_message(cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        self._send(link, ack)
        if self._status_dirty:  # mode/arming changed: tell every link now
            self._status_dirty = False
            self._send_all(self._msg_heartbeat)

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

    def _cmd_set_mode(self, link, p, frame) -> int:
        base = int(p[0]) if math.isfinite(p[0]) else 0
        if not base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED
        main = int(p[1]) if math.isfinite(p[1]) else -1
        sub = int(p[2]) if math.isfinite(p[2]) else 0
        if main == MAIN_OFFBOARD:
            return self._request_mode("OFFBOARD")
        if main == MAIN_AUTO:
            target = {SUB_LOITER: "AUTO_LOITER", SUB_TAKEOFF: "AUTO_TAKEOFF", SUB_LAND: "AUTO_LAND",
                      SUB_RTL: "AUTO_RTL", SUB_MISSION: "AUTO_MISSION"}.get(sub)  # fmt: skip
            if target is None:  # READY, follow-target, precision land, ...: not available here
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Switching to this auto mode is not available")
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            return self._request_mode(target)
        if main in (MAIN_POSCTL, MAIN_ALTCTL) and sub == 0:
            return self._request_manual("POSCTL" if main == MAIN_POSCTL else "ALTCTL")
        if main in (MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_ACRO, MAIN_STABILIZED):
            self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "This mode is not available (no attitude-only modes)")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _cmd_takeoff(self, link, p, frame) -> int:
        if math.isfinite(p[6]) and abs(p[6]) > MAX_ALT_M:
            return mavlink.MAV_RESULT_DENIED
        self._start_takeoff(p[6], frame)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_land(self, link, p, frame) -> int:
        self._start_land()
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_rtl(self, link, p, frame) -> int:
        if self.nav_state == "AUTO_RTL":
            return mavlink.MAV_RESULT_ACCEPTED
        return self._start_rtl()

    def _cmd_mission_start(self, link, p, frame) -> int:
        first = int(p[0]) if math.isfinite(p[0]) else 0
        if first > 0 and not self._set_mission_current(first):
            return mavlink.MAV_RESULT_DENIED
        return mavlink.MAV_RESULT_ACCEPTED if self.nav_state == "AUTO_MISSION" else self._start_mission()

    def _cmd_set_mission_current(self, link, p, frame) -> int:
        seq = int(p[0]) if math.isfinite(p[0]) else -1
        return mavlink.MAV_RESULT_ACCEPTED if self._set_mission_current(seq) else mavlink.MAV_RESULT_DENIED

    def _cmd_orbit(self, link, p, frame) -> int:
        return self._start_orbit(p, frame)

    def _cmd_change_speed(self, link, p, frame) -> int:
        return mavlink.MAV_RESULT_ACCEPTED if self._change_speed(p[0], p[1]) else mavlink.MAV_RESULT_DENIED

    def _cmd_flight_information(self, link, p, frame) -> int:
        self._send(link, self._msg_flight_information())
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
        if not geodetic_ok(*(0.0 if math.isnan(x) else x for x in (lat, lon, alt))):
            return mavlink.MAV_RESULT_DENIED
        self._enter_hold()
        if math.isfinite(lat) and math.isfinite(lon) and (lat != 0.0 or lon != 0.0):
            ned = geodetic_to_ned(*self.origin, lat, lon, self.origin[2])
            self._hold_ned[:2] = ned[:2]
        if math.isfinite(alt):
            self._hold_ned[2] = self._alt_to_z(alt, frame)
        if math.isfinite(p[3]):
            self._yaw_hold = wrap_pi(p[3])
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_set_home(self, link, p, frame) -> int:
        s = self._state
        if p[0] > 0.5:
            if s is None:
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            self.home_ned_m = s.position_m.copy()
        else:
            lat, lon, alt = p[4], p[5], p[6]
            if not geodetic_ok(lat, lon, alt):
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
        name = STREAM_NAMES.get(int(p[0])) if math.isfinite(p[0]) else None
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
        name = STREAM_NAMES.get(int(p[0])) if math.isfinite(p[0]) else None
        if name is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        iv = link.interval_s.get(name, 0.0)
        self._send(link, mavlink.MAVLink_message_interval_message(STREAM_IDS[name], int(iv * 1e6) if iv > 0 else -1))
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, link, p, frame) -> int:
        mid = int(p[0]) if math.isfinite(p[0]) else -1
        if mid not in REQUESTABLE:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if self._state is None and mid not in STATELESS:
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
        mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: _cmd_rtl,
        mavlink.MAV_CMD_MISSION_START: _cmd_mission_start,
        mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: _cmd_set_mission_current,
        mavlink.MAV_CMD_DO_ORBIT: _cmd_orbit,
        mavlink.MAV_CMD_DO_CHANGE_SPEED: _cmd_change_speed,
        mavlink.MAV_CMD_REQUEST_FLIGHT_INFORMATION: _cmd_flight_information,
        mavlink.MAV_CMD_DO_SET_HOME: _cmd_set_home,
        mavlink.MAV_CMD_DO_FLIGHTTERMINATION: _cmd_termination,
        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_message_interval,
        mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_message_interval,
        mavlink.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_request_capabilities,
        mavlink.MAV_CMD_RUN_PREARM_CHECKS: _cmd_run_prearm_checks,
    }

    def _on_set_mode(self, link: Link, m) -> None:
        """SET_MODE (#11, deprecated for MAV_CMD_DO_SET_MODE): PX4's MavlinkReceiver turns it into DO_SET_MODE
        (param1 base_mode, param2 main mode, param3 sub mode of custom_mode), which Commander answers with a
        COMMAND_ACK for MAV_CMD_DO_SET_MODE; a SET_MODE for another system is not taken."""
        if not self._for_us(m.target_system, 0):
            return
        main, sub = decode_px4_custom_mode(m.custom_mode)
        self._command(link, m, mavlink.MAV_CMD_DO_SET_MODE, (float(m.base_mode), float(main), float(sub),
                                                             0.0, 0.0, 0.0, 0.0), frame=None)  # fmt: skip

    def _on_log_request_list(self, link: Link, m) -> None:
        """PX4's log handler with no log on its storage: one LOG_ENTRY saying there are none."""
        if not self._for_us(m.target_system, m.target_component):
            return
        self._send(link, mavlink.MAVLink_log_entry_message(0, 0, 0, 0, 0))

    commands_handlers: dict[str, Callable] = {
        "COMMAND_LONG": _on_command_long,
        "COMMAND_INT": _on_command_int,
        "LOG_REQUEST_LIST": _on_log_request_list,
        "SET_MODE": _on_set_mode,
    }
