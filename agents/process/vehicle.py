"""The agent's link to its own vehicle: the one place in ``agents/`` that talks MAVSDK (MAVSDK 4, asyncio).

``connect`` opens the link as a companion computer (compid 191), waits for the autopilot, subscribes the
telemetry the agent reads into a typed ``VehicleTelemetry`` and trims the streams it does not read; on the way
out it unsubscribes and hands the vehicle back to hold.  ``VehicleLink`` offers what the phases fly with:
offboard start/stop (``switch_offboard``: a lossy or refusing link cannot crash the agent), the setpoints
(acceleration; position with velocity and acceleration fed forward; the winch leader's actuator groups), arm,
disarm, and the vehicle's local origin (``agents.process.origin``)."""

from __future__ import annotations

import asyncio
import json
import logging
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager

import numpy as np
from mavsdk.asyncio import Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
from mavsdk.asyncio.plugins.offboard import (
    AccelerationNed,
    ActuatorControl,
    ActuatorControlGroup,
    OffboardAsync,
    PositionNedYaw,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.param import ParamAsync, ParamError
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync, TelemetryError
from mavsdk.exceptions import MavsdkError
from mavsdk.plugins.mavlink_direct.mavlink_direct import MavlinkDirectError, MavlinkMessage

from agents.process.failsafe import HOLD_MODE, OFFBOARD_MODE, PilotWatch, px4_mode_name
from agents.process.origin import local_origin, origin_failure
from agents.process.telemetry import PositionVelocity, VehicleTelemetry
from towline.geo import ned_from_geodetic
from towline.winch_link import encode_actuator_controls
from towline.wiring import AUTOPILOT_COMPID, ONBOARD_COMPID, vehicle_sysid

log = logging.getLogger(__name__)

# The vehicle's streams on this link that the agent does not read, or reads rarely, turned off or down once
# connected (MAVSDK's set_rate_*: MAV_CMD_SET_MESSAGE_INTERVAL on this link only; a negative rate stops a stream),
# as a companion computer does: PX4's "onboard" profile sends ATTITUDE at 100 Hz (the embedded autopilot 50) and
# ATTITUDE_QUATERNION and GLOBAL_POSITION_INT at 50 Hz, ~210 messages a second in all, which the autopilot packs
# and this process's MAVSDK parses for nothing (towline run's embedded autopilots start the agents' links trimmed
# already, sim_bridge.server_options.AGENT_LINK_RATES_HZ). Every message costs the agent a wake-up of MAVSDK's threads
# (measured with perf, 13 agents on two cores: a fifth of an agent's CPU is MAVSDK's receive and callback
# threads). Kept: LOCAL_POSITION_NED (the loop's own position, 50 Hz), HEARTBEAT, SYS_STATUS, HOME_POSITION;
# GLOBAL_POSITION_INT at 1 Hz for the heading (read once, by the ground start), GPS_RAW_INT at 1 Hz,
# EXTENDED_SYS_STATE at 2 Hz (in_air: the landing's touchdown); the winch leader keeps ATTITUDE_QUATERNION.
TRIMMED_STREAMS_HZ = {"set_rate_attitude_euler": -1.0, "set_rate_fixedwing_metrics": -1.0, "set_rate_position": 1.0,
                      "set_rate_gps_info": 1.0, "set_rate_in_air": 2.0,
                      "set_rate_attitude_quaternion": -1.0}  # fmt: skip
# The vehicle's mode, watched for a pilot's takeover (issue 16): HEARTBEAT is 1 Hz on PX4 and PX4 refuses to
# change its rate (MavlinkReceiver::set_message_interval), so a mode switch could go unseen for a second;
# CURRENT_MODE (#436, PX4 v1.15 on) goes out when vehicle_status changes, at most at the rate asked for here.
# The embedded autopilot sends it as PX4 v1.16 does (the intended mode a failsafe's interrupted one) and a
# HEARTBEAT on every link at once when its mode changes.
MODE_MESSAGES = ("HEARTBEAT", "CURRENT_MODE")
CURRENT_MODE_INTERVAL_US = 20_000  # 50 Hz at most: a takeover seen within 20 ms of PX4's commander publishing it
# HEARTBEAT.system_status of an armed autopilot in a failsafe (PX4: MAV_STATE_CRITICAL while vehicle_status.failsafe,
# EMERGENCY in a failed landing, FLIGHT_TERMINATION): the mode it reports then is the failsafe's (PilotWatch)
FAILSAFE_STATES = (5, 6, 8)  # MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY, MAV_STATE_FLIGHT_TERMINATION


async def switch_offboard(call: Callable[[], Awaitable[None]], what: str, uav: int) -> bool:
    """``call`` (an offboard start or stop) such that a lossy or refusing vehicle link cannot crash the agent
    (issue 7): MAVSDK raises when its retries go unanswered or the vehicle refuses; False, and the caller tries
    again."""
    try:
        await call()
    except MavsdkError as e:
        log.warning("uav %d: offboard %s failed (%s); trying again", uav, what, e)
        await asyncio.sleep(0.5)  # no setpoint is due meanwhile: not in offboard yet, or no stream to act on
        return False
    return True


class VehicleLink:
    """The connected vehicle (see ``connect``): its telemetry, whether the agent flies it offboard, and the
    commands and setpoints the phases send."""

    def __init__(self, uav: int, system, keep_attitude: bool):
        self.uav = uav
        self.telemetry = VehicleTelemetry()
        self.offboard = False  # the agent flies the vehicle offboard (its last switch succeeded)
        self.keep_attitude = keep_attitude
        self._tel = TelemetryAsync(system)
        self._off = OffboardAsync(system)
        self._action = ActionAsync(system)
        self._param = ParamAsync(system)
        # The bindings' blocking calls: a setpoint only queues one MAVLink message (~0.1 ms), and made directly it
        # saves the thread-pool round trip the async wrapper pays per setpoint (~a third of the agent's CPU at
        # 100 Hz, which 13 agents on two cores cannot afford); the callback subscriptions likewise skip the event
        # loop.  MAVSDK-Python's async plugins keep them as ``_plugin``: used here and nowhere else.
        self._tel_sync = self._tel._plugin
        self._off_sync = self._off._plugin
        self._subscriptions: list = []
        self._direct_async = MavlinkDirectAsync(system)  # held: the wrapper's end destroys its plugin
        self._direct = self._direct_async._plugin
        self._direct_subs: list = []
        self.sysid = system._system.get_system_id()
        self.pilot = PilotWatch()  # whether someone else took the vehicle out of the agent's mode
        self._pilot_lock = threading.Lock()  # MAVSDK's callback thread observes, the loop commands
        self._armed = True  # from the HEARTBEAT's base_mode (CURRENT_MODE carries none): watched until seen
        self.last_setpoint_s: float | None = None  # time.monotonic() of the last setpoint sent
        self.current_mode_seen = False  # the autopilot sends CURRENT_MODE (PX4 v1.15 on, 0.5 Hz by default)
        self.taken_over = False  # set once, on MAVSDK's callback thread: no setpoint or switch goes out after it
        self.takeover_report: str | None = None  # the message that showed it (HEARTBEAT or CURRENT_MODE)

    # -- the pilot's takeover
    def _on_mode(self, msg, _ud=None) -> None:
        """HEARTBEAT / CURRENT_MODE from the autopilot: its mode into ``pilot``; on a takeover the agent's
        setpoints and switches stop here at once (``taken_over``), and the phase's next tick ``release``s the
        vehicle."""
        if msg.component_id != AUTOPILOT_COMPID or self.taken_over:
            return
        if msg.message_name == "CURRENT_MODE":
            self.current_mode_seen = True
        failsafe, intended = False, None
        try:
            f = json.loads(msg.fields_json)
            custom = int(f["custom_mode"])
            if msg.message_name == "HEARTBEAT":
                self._armed = bool(int(f["base_mode"]) & 128)  # MAV_MODE_FLAG_SAFETY_ARMED
                failsafe = int(f["system_status"]) in FAILSAFE_STATES
            elif int(f.get("intended_custom_mode", 0)):  # CURRENT_MODE; 0: the intention is not known
                intended = px4_mode_name(int(f["intended_custom_mode"]))
        except (ValueError, KeyError, TypeError):
            return
        mode = px4_mode_name(custom)
        with self._pilot_lock:
            took = self.pilot.observe(time.monotonic(), mode, self._armed, failsafe, intended)
        if took:
            self.taken_over = True
            self.takeover_report = msg.message_name
            who = "the autopilot's failsafe" if self.pilot.by_autopilot else "pilot took over"
            log.warning("uav %d: the vehicle left %s for %s: %s", self.uav, self.pilot.expected, mode, who)

    def release(self) -> None:
        """After a takeover: MAVSDK's offboard plugin destroyed, which ends its own 20 Hz resend of the last
        setpoint (on the loop's thread, so that no setpoint call can meet a destroyed plugin)."""
        self._off_sync.destroy()

    def _commanded(self, mode: str) -> None:
        with self._pilot_lock:
            self.pilot.commanded(time.monotonic(), mode)

    async def request_mode_stream(self, wait_s: float = 5.0) -> None:
        """CURRENT_MODE at ``CURRENT_MODE_INTERVAL_US``, asked of an autopilot that sends CURRENT_MODE at all (PX4
        does, at 0.5 Hz on its onboard link, measured; the embedded autopilot has none and sends a HEARTBEAT on
        every mode change instead, and would only refuse the request): waits up to ``wait_s`` for the first."""
        end = time.monotonic() + wait_s
        while not self.current_mode_seen:
            if time.monotonic() > end:
                return
            await asyncio.sleep(0.1)
        fields = {"target_system": self.sysid, "target_component": AUTOPILOT_COMPID, "command": 511,
                  "confirmation": 0, "param1": 436, "param2": CURRENT_MODE_INTERVAL_US, "param3": 0, "param4": 0,
                  "param5": 0, "param6": 0, "param7": 0}  # fmt: skip
        cmd = MavlinkMessage("COMMAND_LONG", 0, 0, self.sysid, AUTOPILOT_COMPID, json.dumps(fields))
        try:
            ack = await asyncio.to_thread(self._direct.send_command, cmd)
            result = json.loads(ack.fields_json).get("result")
        except (MavlinkDirectError, ValueError) as e:
            result = str(e)
        if result != 0:
            log.warning("uav %d: CURRENT_MODE at 50 Hz refused (%s): a mode switch is seen at the heartbeat (1 Hz)",
                        self.uav, result)  # fmt: skip

    # -- telemetry
    def subscribe(self) -> None:
        """Telemetry straight from MAVSDK's callback thread into ``telemetry``."""
        tel, T = self.telemetry, self._tel_sync

        def on_pv(pv, _ud=None):
            p, v = pv.position, pv.velocity
            tel.pv = PositionVelocity(np.array([p.north_m, p.east_m, p.down_m]),
                                      np.array([v.north_m_s, v.east_m_s, v.down_m_s]), time.monotonic())  # fmt: skip

        def on(attr: str, read: Callable):
            def cb(value, _ud=None):
                setattr(tel, attr, read(value))

            return cb

        subs = [
            (T.subscribe_position_velocity_ned(on_pv), T.unsubscribe_position_velocity_ned),
            (T.subscribe_armed(on("armed", lambda x: x)), T.unsubscribe_armed),
            (T.subscribe_in_air(on("in_air", lambda x: x)), T.unsubscribe_in_air),
            (T.subscribe_heading(on("heading_deg", lambda h: h.heading_deg)), T.unsubscribe_heading),
            (T.subscribe_flight_mode(on("flight_mode", lambda m: getattr(m, "name", None))), T.unsubscribe_flight_mode),
        ]
        if self.keep_attitude:  # the winch leader's law needs its attitude and rates (both from ATTITUDE_QUATERNION)
            quat = {"q": None}

            def on_quat(q, _ud=None):
                quat["q"] = np.array([q.w, q.x, q.y, q.z])

            def on_rates(w, _ud=None):  # MAVSDK calls it after on_quat for the same message: one pair
                if quat["q"] is not None:
                    tel.attitude = (quat["q"], np.array([w.roll_rad_s, w.pitch_rad_s, w.yaw_rad_s]))

            subs.append((T.subscribe_attitude_angular_velocity_body(on_rates),
                         T.unsubscribe_attitude_angular_velocity_body))  # fmt: skip
            subs.append((T.subscribe_attitude_quaternion(on_quat), T.unsubscribe_attitude_quaternion))
        self._subscriptions = subs
        self._direct_subs = [self._direct.subscribe_message(name, self._on_mode) for name in MODE_MESSAGES]

    def unsubscribe(self) -> None:
        for handle, unsubscribe in self._subscriptions:
            unsubscribe(handle)
        self._subscriptions = []
        for handle in self._direct_subs:
            self._direct.unsubscribe_message(handle)
        self._direct_subs = []

    async def trim_streams(self) -> None:
        """Turn off or down the vehicle's streams the agent does not read (``TRIMMED_STREAMS_HZ``). A vehicle that
        refuses or does not answer keeps sending them: a warning, not a failure (it costs CPU, not correctness)."""
        for call, hz in TRIMMED_STREAMS_HZ.items():
            if self.keep_attitude and call == "set_rate_attitude_quaternion":
                continue
            try:
                await getattr(self._tel, call)(hz)
            except MavsdkError as e:
                log.warning(
                    "uav %d: %s(%s) refused (%s): the stream stays at the vehicle's rate", self.uav, call, hz, e
                )

    async def read_local_origin(self, geo_origin: tuple[float, float, float], given_m) -> dict:
        """``telemetry.origin_m``: the shared-frame NED of the vehicle's LOCAL_NED origin (``local_origin``), from
        its estimator's origin (MAVSDK's ``get_gps_global_origin``: REQUEST_MESSAGE for GPS_GLOBAL_ORIGIN) in the
        shared frame of ``geo_origin`` (lat deg, lon deg, alt m), asked again every half second until the
        estimator has one; a refused ``given_m`` (--local-origin) sets ``telemetry.origin_rejected``.  Returns
        what ``local_origin`` reports."""
        while True:
            try:
                o = await self._tel.get_gps_global_origin()
            except TelemetryError:  # no origin yet (no position estimate) or no answer in MAVSDK's timeout
                await asyncio.sleep(0.5)
                continue
            reported = ned_from_geodetic(o.latitude_deg, o.longitude_deg, o.altitude_m, geo_origin)
            use, info = local_origin(reported, given_m)
            if use is not None:
                self.telemetry.origin_m = use
            else:
                self.telemetry.origin_rejected = origin_failure(info)
            return info

    # -- parameters (the preflight's check: agents.process.params)
    async def get_params(self) -> dict[str, float] | None:
        """Every parameter of the autopilot (one PARAM_REQUEST_LIST: asking ~35 names one by one costs MAVSDK's
        timeout for each the vehicle lacks), INT32 and REAL32 alike as floats; None if the list did not come."""
        try:
            every = await self._param.get_all_params()
        except ParamError as e:
            log.warning("uav %d: the parameter list: %s", self.uav, e)
            return None
        values = {p.name: float(p.value) for p in every.float_params}
        values.update({p.name: float(p.value) for p in every.int_params})
        return values

    async def set_param(self, name: str, value: float, is_int: bool) -> bool:
        """Set the autopilot's parameter ``name``; False if it refused or did not answer."""
        try:
            if is_int:
                await self._param.set_param_int(name, int(value))
            else:
                await self._param.set_param_float(name, float(value))
        except ParamError as e:
            log.warning("uav %d: setting %s to %s failed: %s", self.uav, name, value, e)
            return False
        return True

    # -- offboard and commands
    async def start_offboard(self) -> bool:
        """Offboard on (PX4's rule: the setpoint stream runs before the switch); False if it failed this time,
        and always once someone else took the vehicle (``taken_over``: never taken back)."""
        if self.taken_over:
            return False
        if await switch_offboard(self._off.start, "start", self.uav):
            self.offboard = True
            self._commanded(OFFBOARD_MODE)
        return self.offboard

    async def stop_offboard(self) -> bool:
        """Offboard off: the autopilot's hold; False if it failed this time, or the vehicle was taken over."""
        if self.taken_over:
            return False
        if await switch_offboard(self._off.stop, "stop (hold)", self.uav):
            self.offboard = False
            self._commanded(HOLD_MODE)
            return True
        return False

    async def start_offboard_and_arm(self) -> None:
        """Offboard on, then arm; raises MAVSDK's OffboardError / ActionError (they carry the reason)."""
        await self._off.start()
        self._commanded(OFFBOARD_MODE)
        await self._action.arm()
        self.offboard = True

    async def disarm(self) -> None:
        """Disarm (accepted once landed); raises MAVSDK's ActionError."""
        await self._action.disarm()

    def hold_quietly(self, timeout_s: float) -> None:
        """Hand the vehicle back to hold at exit, waiting at most ``timeout_s``: on a daemon thread, because
        MAVSDK's blocking stop retries for a vehicle that is gone, and asyncio's default executor would hold
        the process's exit until it gives up.  A vehicle someone else took keeps the mode they chose."""
        if self.taken_over:
            return

        def stop() -> None:
            try:
                self._off_sync.stop()
            except Exception:  # noqa: BLE001 - the vehicle may already be gone; exit anyway
                pass

        t = threading.Thread(target=stop, name="offboard-stop", daemon=True)
        t.start()
        t.join(timeout_s)

    # -- setpoints
    def send_acceleration(self, a_m_s2: np.ndarray) -> None:
        """An acceleration setpoint (3,) m/s^2, NED (= F/m + g e3); none once the vehicle was taken over."""
        if self.taken_over:
            return
        self.last_setpoint_s = time.monotonic()
        self._off_sync.set_acceleration_ned(AccelerationNed(float(a_m_s2[0]), float(a_m_s2[1]), float(a_m_s2[2])))

    def send_position_velocity_acceleration(self, p_m, v_m_s, a_m_s2, yaw_deg: float) -> None:
        """A position setpoint (3,) m in the vehicle's LOCAL_NED with velocity (3,) m/s and acceleration (3,)
        m/s^2 fed forward, and a heading ``yaw_deg``; none once the vehicle was taken over."""
        if self.taken_over:
            return
        self.last_setpoint_s = time.monotonic()
        self._off_sync.set_position_velocity_acceleration_ned(
            PositionNedYaw(float(p_m[0]), float(p_m[1]), float(p_m[2]), yaw_deg),
            VelocityNedYaw(float(v_m_s[0]), float(v_m_s[1]), float(v_m_s[2]), yaw_deg),
            AccelerationNed(float(a_m_s2[0]), float(a_m_s2[1]), float(a_m_s2[2])),
        )

    def send_actuators(self, torque_Nm: np.ndarray, tension_N: np.ndarray) -> None:
        """The winch leader's torque (3,) N m body and tensions (n,) N as SET_ACTUATOR_CONTROL_TARGET groups 0 and
        1 (the contract and the saturation: ``towline.winch_link``).  A non-finite command is not sent: the
        autopilot's offboard-loss hold takes over if it persists."""
        try:
            g0, g1 = encode_actuator_controls(torque_Nm, tension_N)
        except ValueError:
            return
        if self.taken_over:
            return
        self.last_setpoint_s = time.monotonic()
        self._off_sync.set_actuator_control(ActuatorControl([ActuatorControlGroup(g0), ActuatorControlGroup(g1)]))


@asynccontextmanager
async def connect(uav: int, url: str, timeout_s: float, keep_attitude: bool) -> AsyncIterator[VehicleLink]:
    """The link to vehicle ``uav`` at the MAVSDK connection ``url``: raises TimeoutError if no autopilot answers
    within ``timeout_s``; ``keep_attitude``: subscribe ATTITUDE_QUATERNION (the winch leader).  On exit the
    subscriptions end and the vehicle is handed to hold (``hold_quietly``)."""
    # its own MAVLink identity: its vehicle's sysid, the onboard computer's compid (MAVSDK's companion default is
    # 1:195 for every agent alike, which a log cannot tell apart)
    config = Configuration.create_manual(vehicle_sysid(uav), ONBOARD_COMPID, True)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(url)
        system = await mavsdk.first_autopilot(timeout_s=timeout_s)
        link = VehicleLink(uav, system, keep_attitude)
        link.subscribe()
        try:
            mode_stream = asyncio.ensure_future(link.request_mode_stream())  # alongside: PX4 sends it at 0.5 Hz
            await link.trim_streams()
            yield link
        finally:
            mode_stream.cancel()
            link.unsubscribe()
            if link.taken_over:
                link.release()
            link.hold_quietly(2.0)
