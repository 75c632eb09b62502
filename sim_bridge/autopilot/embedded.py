"""``EmbeddedAutopilot``: one PX4-compatible MAVLink endpoint per simulated vehicle, composed of the concerns the
other modules of this package hold (the package docstring says what it does and how it differs from PX4)."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

import numpy as np

from sim_bridge.autopilot.battery import Battery
from sim_bridge.autopilot.commands import Commands
from sim_bridge.autopilot.frames import Frames
from sim_bridge.autopilot.ftp import Ftp
from sim_bridge.autopilot.link import (
    GCS_LOCAL_BASE,
    GCS_REMOTE_PORT,
    MAX_PEERS,
    OFFBOARD_LOCAL_BASE,
    OFFBOARD_REMOTE_BASE,
    OFFBOARD_REMOTE_BASE_HIGH,
    Link,
    LinkIO,
    Tap,
    offboard_remote_port,
)
from sim_bridge.autopilot.manual import Manual
from sim_bridge.autopilot.mission import FENCE, MISSION, RALLY, MissionProtocol
from sim_bridge.autopilot.modes import FlightModes
from sim_bridge.autopilot.navigator import Navigator
from sim_bridge.autopilot.parameters import PARAM_SPECS, ParameterProtocol
from sim_bridge.autopilot.position_control import Control
from sim_bridge.autopilot.setpoints import Setpoint, Setpoints
from sim_bridge.autopilot.streams import NORMAL_RATES_HZ, ONBOARD_RATES_HZ, STREAM_IDS, Telemetry
from sim_bridge.vehicles import GRAVITY_M_S2, IDLE, VehicleCommand, VehicleState
from towline.faults import FaultInjector

Array = np.ndarray


class EmbeddedAutopilot(
    LinkIO,
    ParameterProtocol,
    Commands,
    MissionProtocol,
    Setpoints,
    Manual,
    FlightModes,
    Navigator,
    Control,
    Telemetry,
    Battery,
    Frames,
    Ftp,
):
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

    _handlers: dict[str, Callable] = {
        **LinkIO.link_handlers,
        **Commands.commands_handlers,
        **ParameterProtocol.parameters_handlers,
        **MissionProtocol.mission_handlers,
        **Manual.manual_handlers,
        **Setpoints.setpoints_handlers,
        **Ftp.ftp_handlers,
    }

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

        self._init_params(params)
        self._init_links(
            host, offboard_local_base, offboard_remote_base, offboard_remote_base_high, gcs_local_base, gcs_remote_port,
            offboard_rates_hz, gcs_rates_hz, offboard_fault, offboard_fault_out,
        )  # fmt: skip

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
        self._setpoint: Setpoint | None = None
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
        self._init_navigator()
        if start_armed:
            self.armed, self._took_off, self._landed = True, True, False

        self._init_counters()

    def _init_params(self, params: Mapping[str, float] | None) -> None:
        """PX4's defaults (``PARAM_SPECS``), this instance's MAV_SYS_ID, then ``params`` (each checked)."""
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

    def _init_links(
        self, host, offboard_local_base, offboard_remote_base, offboard_remote_base_high, gcs_local_base,
        gcs_remote_port, offboard_rates_hz, gcs_rates_hz, offboard_fault, offboard_fault_out,
    ) -> None:  # fmt: skip
        """The offboard (API) and GCS links on this instance's ports (PX4's port rule), their stream rates."""
        for rates in (offboard_rates_hz or {}, gcs_rates_hz or {}):
            unknown = set(rates) - set(STREAM_IDS)
            if unknown:
                raise KeyError(f"unknown streams {sorted(unknown)}")
        onboard = dict(ONBOARD_RATES_HZ, **(offboard_rates_hz or {}))
        normal = dict(NORMAL_RATES_HZ, **(gcs_rates_hz or {}))
        remote = offboard_remote_port(self.instance, offboard_remote_base, offboard_remote_base_high)
        self.offboard_link = Link(
            "offboard", (host, offboard_local_base + self.instance), (host, remote), self.sysid, onboard
        )
        try:
            self.gcs_link = Link(
                "gcs", (host, gcs_local_base + self.instance), (host, gcs_remote_port), self.sysid, normal
            )
        except OSError:
            self.offboard_link.sock.close()
            raise
        self.links = (self.offboard_link, self.gcs_link)
        self.offboard_link.fault = offboard_fault
        self.offboard_link.fault_out = offboard_fault_out

    def _init_navigator(self) -> None:
        """The navigator's state (Return, Mission, Orbit, speed, geofence), the plans, sticks and battery."""
        self._plans: dict[int, list] = {MISSION: [], FENCE: [], RALLY: []}
        self._upload = None
        self._mis_current, self._mis_done, self._mis_started, self._mis_takeoff = 0, False, False, False
        self._mis_hold_since: float | None = None
        self._nav_vel_ff = np.zeros(3)
        self._nav_landing = False
        self._land_ground_z = self.home_ned_m[2]
        self._cruise_m_s: float | None = None
        self._rtl_phase, self._rtl_dest, self._rtl_z, self._rtl_wait_t = "", self.home_ned_m.copy(), 0.0, 0.0
        self._orbit_center, self._orbit_r, self._orbit_v = self.home_ned_m.copy(), 10.0, 2.0
        self._orbit_angle, self._orbit_yaw_mode = 0.0, 0
        self._fence_breached = False
        self._sticks = np.array([0.0, 0.0, 0.0, 0.0])  # MANUAL_CONTROL x, y, z (centred), r; -1..1
        self._sticks_t: float | None = None
        self._stick_lock = np.full(3, np.nan)
        self._stick_vel, self._stick_acc, self._brake_boost = np.zeros(2), np.zeros(2), 1.0  # StickAccelerationXY
        self._bat_used_J, self._bat_power_W, self._bat_level = 0.0, 0.0, 0
        self.geofence_breaches = 0
        self._armed_utc_us = self._takeoff_utc_us = 0
        self._flight_uuid = 0

    def _init_counters(self) -> None:
        """What the autopilot counts: rejected traffic by reason, commands and results, messages, errors."""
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
        # a failsafe's mode holds (PX4's vehicle_status.failsafe: HEARTBEAT system_status CRITICAL while armed), until
        # a commanded mode change or the disarm clears it (PX4's ClearCondition::OnModeChangeOrDisarm)
        self.failsafe_active = False
        # the mode the user asked for, kept while a failsafe flies another (PX4's nav_state_user_intention)
        self.intended_custom_mode: int | None = None
        self.mode_changes: list[tuple[float, str]] = []
        self.ftp_requests = 0  # MAVLink FTP requests answered (all with PX4's answers for no file: ftp.py)
        self._ftp_last: dict[str, bytes] = {}  # link name -> the last FTP answer (resent to a retry)
        self._status_pubs, self._status_pub_t, self._status_last = 0, -math.inf, None  # streams._publish_status
        self._current_mode_sent: dict[str, int] = {}  # link name -> the publication its last CURRENT_MODE carried

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        for link in self.links:
            link.sock.close()

    def __enter__(self) -> EmbeddedAutopilot:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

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
            "geofence_breaches": self.geofence_breaches,
            "ftp_requests": self.ftp_requests,
            "battery_remaining": self.battery_remaining,
        }
