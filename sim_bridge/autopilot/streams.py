"""Telemetry: the streams, their default rates per link profile (PX4's onboard / normal) and the message builders
(``Telemetry``)."""

from __future__ import annotations

import functools
import math
import platform
import re
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink
from pymavlink.dialects.v20 import development  # CURRENT_MODE (#436): in PX4's dialect, not yet in common

from sim_bridge.autopilot.frames import quat_to_euler
from sim_bridge.autopilot.modes import STANDARD_MODES
from sim_bridge.vehicles import GRAVITY_M_S2, VehicleState
from towline.attitude import quat_to_dcm

Array = np.ndarray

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
    "SYSTEM_TIME": mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
    "MISSION_CURRENT": mavlink.MAVLINK_MSG_ID_MISSION_CURRENT,
    "HIGHRES_IMU": mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
    "SCALED_IMU": mavlink.MAVLINK_MSG_ID_SCALED_IMU,
    "CURRENT_MODE": development.MAVLINK_MSG_ID_CURRENT_MODE,
    "ORBIT_EXECUTION_STATUS": mavlink.MAVLINK_MSG_ID_ORBIT_EXECUTION_STATUS,
}

STREAM_NAMES = {v: k for k, v in STREAM_IDS.items()}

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
    "SYSTEM_TIME": 1.0,
    "MISSION_CURRENT": 1.0,
    "HIGHRES_IMU": 0.0,  # off until SET_MESSAGE_INTERVAL asks (MAVSDK's set_rate_imu)
    "SCALED_IMU": 0.0,
    "CURRENT_MODE": 0.5,  # PX4 v1.16 SITL, measured on both links; sent only on a vehicle_status publication
    # PX4 v1.16 mavlink_main.cpp (onboard 5, normal 2 Hz); sent only while an orbit publishes orbit_status
    "ORBIT_EXECUTION_STATUS": 5.0,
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
    "SYSTEM_TIME": 1.0,
    "MISSION_CURRENT": 1.0,
    "HIGHRES_IMU": 0.0,
    "SCALED_IMU": 0.0,
    "CURRENT_MODE": 0.5,
    "ORBIT_EXECUTION_STATUS": 2.0,
}

STATUS_PUBLISH_S = 0.5  # PX4's Commander publishes vehicle_status on a change and at least this often (2 Hz)

# messages REQUEST_MESSAGE can ask for, on top of the streams
REQUESTABLE = set(STREAM_IDS.values()) | {
    mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
    mavlink.MAVLINK_MSG_ID_FLIGHT_INFORMATION,
}

STATELESS = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS,
    mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT,
    mavlink.MAVLINK_MSG_ID_FLIGHT_INFORMATION,
    development.MAVLINK_MSG_ID_CURRENT_MODE,
}

# SYS_STATUS sensor bits PX4 reports for a healthy quadrotor with GNSS (MAVSDK's health needs
# GYRO, ACCEL, MAG and GPS present+healthy; PREARM_CHECK healthy = armable).
SENSORS_PRESENT = (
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

PREARM_CHECK = mavlink.MAV_SYS_STATUS_PREARM_CHECK

# what it does serve (PX4 v1.16 also claims MAVLink FTP and SET_ACTUATOR_TARGET, which it is not asked for here)
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
)

FLIGHT_SW_VERSION = (
    (1 << 24) | (16 << 16) | (0 << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
)  # "1.16.0", as PX4 v1.16.0


@functools.cache
def git_hash_bytes() -> list[int]:
    """The first 8 bytes of this checkout's commit hash, binary (PX4 puts its own there: px4_firmware_version_binary);
    zeros outside a git checkout."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True,
                             timeout=5, check=True).stdout.strip()  # fmt: skip
        return list(bytes.fromhex(out[:16]))
    except (OSError, subprocess.SubprocessError, ValueError):
        return [0] * 8


def os_sw_version() -> int:
    """The host kernel's version in MAVLink's packing (PX4 posix: px4_os_version, from uname)."""
    nums = [int(x) for x in re.findall(r"\d+", platform.release())[:3]] + [0, 0, 0]
    return (
        (nums[0] & 0xFF) << 24 | (nums[1] & 0xFF) << 16 | (nums[2] & 0xFF) << 8 | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
    )


class Telemetry:
    """EmbeddedAutopilot's streams (a mixin: its state lives in ``EmbeddedAutopilot.__init__``)."""

    def _statustext(self, severity: int, text: str) -> None:
        self._send_all(lambda: mavlink.MAVLink_statustext_message(severity, text.encode()[:50]))

    # ------------------------------------------------------------------ telemetry
    def send_telemetry(self, t_s: float, state: VehicleState | None = None) -> int:
        """Send every stream that is due on each link; returns the number of messages sent."""
        self._t = float(t_s)
        if state is not None:
            self._state = state
        self._step_mission_transfer()
        if self._state is None:
            return 0
        n = 0
        self._publish_status()
        for link in self.links:
            for name, iv in link.interval_s.items():
                if iv <= 0.0 or self._t < link.next_due[name]:
                    continue
                if name == "CURRENT_MODE" and self._status_pubs == self._current_mode_sent.get(link.name):
                    continue  # PX4's stream sends only a new vehicle_status (so ~2 Hz at most unless it changes)
                if name == "ORBIT_EXECUTION_STATUS" and self.nav_state != "ORBIT":
                    continue  # PX4's FlightTaskOrbit publishes orbit_status only while it runs
                nd = link.next_due[name] + iv
                link.next_due[name] = nd if nd > self._t else self._t + iv
                if name == "CURRENT_MODE":
                    self._current_mode_sent[link.name] = self._status_pubs
                self._send(link, self._build(STREAM_IDS[name]))
                n += 1
        self._release_out()
        return n

    def _publish_status(self) -> None:
        """PX4's vehicle_status publication (what its CURRENT_MODE stream waits for): on a change of mode or
        arming, else every ``STATUS_PUBLISH_S``."""
        now = (self.custom_mode, self.armed)
        if now != self._status_last or self._t - self._status_pub_t >= STATUS_PUBLISH_S:
            self._status_last, self._status_pub_t = now, self._t
            self._status_pubs += 1

    def _build(self, msg_id: int):
        return self._builders[msg_id](self)

    def _time_boot_ms(self) -> int:
        return int(self._t * 1000.0) & 0xFFFFFFFF

    def _msg_heartbeat(self):
        # PX4's HEARTBEAT stream: CRITICAL while armed in a failsafe (vehicle_status.failsafe)
        status = mavlink.MAV_STATE_STANDBY
        if self.armed:
            status = mavlink.MAV_STATE_CRITICAL if self.failsafe_active else mavlink.MAV_STATE_ACTIVE
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, self.base_mode, self.custom_mode, status, 3
        )

    def _msg_sys_status(self):
        health = SENSORS_PRESENT | (PREARM_CHECK if self._armable() else 0)
        return mavlink.MAVLink_sys_status_message(
            SENSORS_PRESENT | PREARM_CHECK,
            SENSORS_PRESENT | PREARM_CHECK,
            health,
            100,
            int(round(1000.0 * self.battery_voltage())),
            int(round(100.0 * self.battery_current())),
            int(round(100.0 * self.battery_remaining)),
            0,
            0,
            0,
            0,
            0,
            0,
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
            self._time_boot_ms(), *quat_to_euler(s.quat_wxyz), *map(float, s.omega_rad_s)
        )

    def _msg_global_position_int(self):
        s = self._state
        lat, lon, alt = self.geodetic(s.position_m)
        v = s.velocity_m_s
        hdg = int(round(math.degrees(quat_to_euler(s.quat_wxyz)[2]) * 100.0)) % 36000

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

    def _msg_vfr_hud(self):
        s = self._state
        v = s.velocity_m_s
        gs = float(np.hypot(v[0], v[1]))
        hdg = int(round(math.degrees(quat_to_euler(s.quat_wxyz)[2]))) % 360
        alt = self.geodetic(s.position_m)[2]
        thr = int(round(100.0 * self._thrust_fraction)) if self.armed else 0
        return mavlink.MAVLink_vfr_hud_message(gs, gs, hdg, max(0, min(100, thr)), alt, -float(v[2]))

    def _msg_autopilot_version(self):
        # vendor / product: PX4 SITL sends 0 (no USB device: CONFIG_CDCACM_VENDORID unset); so does this
        return mavlink.MAVLink_autopilot_version_message(
            CAPABILITIES,
            FLIGHT_SW_VERSION,
            FLIGHT_SW_VERSION,
            os_sw_version(),
            0,
            git_hash_bytes(),
            git_hash_bytes(),
            [0] * 8,
            0,
            0,
            0x70_0000_0000 + self.sysid,
        )

    def _msg_system_time(self):
        return mavlink.MAVLink_system_time_message(int(time.time() * 1e6), self._time_boot_ms())

    def _msg_flight_information(self):
        return mavlink.MAVLink_flight_information_message(
            self._time_boot_ms(), self._armed_utc_us, self._takeoff_utc_us, self._flight_uuid
        )

    def _msg_current_mode(self):
        """PX4's CURRENT_MODE stream: the MAV_STANDARD_MODE of the nav state, its custom mode, and the one the user
        asked for (PX4's nav_state_user_intention: during a failsafe the mode it interrupted)."""
        intended = self.intended_custom_mode if self.failsafe_active else None
        return development.MAVLink_current_mode_message(
            STANDARD_MODES.get(self.nav_state, development.MAV_STANDARD_MODE_NON_STANDARD), self.custom_mode,
            self.custom_mode if intended is None else intended,
        )  # fmt: skip

    def _msg_orbit_execution_status(self):
        """PX4's FlightTaskOrbit::sendTelemetry through its ORBIT_EXECUTION_STATUS stream: the radius signed as the
        velocity (positive clockwise), frame 0 (MAV_FRAME_GLOBAL), the centre's latitude and longitude in 1e7 deg
        and the orbit's altitude AMSL (m); time_usec is PX4's boot time."""
        lat, lon, alt = self.geodetic(self._orbit_center)
        radius = math.copysign(self._orbit_r, self._orbit_v) if self._orbit_v != 0.0 else self._orbit_r
        return mavlink.MAVLink_orbit_execution_status_message(
            self._time_boot_ms() * 1000, float(radius), mavlink.MAV_FRAME_GLOBAL, int(round(lat * 1e7)),
            int(round(lon * 1e7)), float(alt),
        )  # fmt: skip

    def _msg_highres_imu(self):
        s = self._state
        f = self._specific_force_body(s)
        w = np.asarray(s.omega_rad_s, dtype=float)
        alt = float(self.geodetic(s.position_m)[2])
        p_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588  # ISA pressure at that altitude
        mag = (0.2, 0.0, 0.4)  # gauss, a fixed field
        return mavlink.MAVLink_highres_imu_message(int(self._t * 1e6), *map(float, f), *map(float, w), *mag, p_hpa,
                                                   0.0, alt, 20.0, 0x1FFF)  # fmt: skip

    def _msg_scaled_imu(self):
        s = self._state
        f = self._specific_force_body(s)
        w = np.asarray(s.omega_rad_s, dtype=float)
        mg = [int(round(x / 9.80665 * 1000.0)) for x in f]
        mrad = [int(round(x * 1000.0)) for x in w]
        return mavlink.MAVLink_scaled_imu_message(self._time_boot_ms(), *mg, *mrad, 200, 0, 400)

    def _specific_force_body(self, s) -> Array:
        """What an accelerometer reads (body FRD, m/s^2): R^T (a - g e3)."""
        a = np.asarray(s.accel_m_s2, dtype=float) - np.array([0.0, 0.0, GRAVITY_M_S2])
        return quat_to_dcm(np.asarray(s.quat_wxyz, dtype=float)).T @ a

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
        mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: lambda self: self._msg_battery_status(),  # battery.Battery
        mavlink.MAVLINK_MSG_ID_VFR_HUD: _msg_vfr_hud,
        mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: _msg_autopilot_version,
        mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: _msg_system_time,
        mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: lambda self: self._msg_mission_current(),
        mavlink.MAVLINK_MSG_ID_FLIGHT_INFORMATION: _msg_flight_information,
        mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: _msg_highres_imu,
        mavlink.MAVLINK_MSG_ID_SCALED_IMU: _msg_scaled_imu,
        development.MAVLINK_MSG_ID_CURRENT_MODE: _msg_current_mode,
        mavlink.MAVLINK_MSG_ID_ORBIT_EXECUTION_STATUS: _msg_orbit_execution_status,
    }
