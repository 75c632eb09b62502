"""MANUAL_CONTROL and the stick modes of a PX4 multicopter (``Manual``): Position (POSCTL) and Altitude (ALTCTL).

The sticks (MANUAL_CONTROL, as PX4's ``MavlinkReceiver`` reads it): x pitch (forward +), y roll (right +), r yaw,
each -1000..1000, and z the throttle 0..1000 with 500 the centre.  As PX4 v1.16's ``Sticks``, the horizontal,
vertical and yaw sticks of both modes pass its ``expo_deadzone``: centred within ``MPC_HOLD_DZ``, rescaled outside
it and bent by ``MPC_XY_MAN_EXPO``, ``MPC_Z_MAN_EXPO`` and ``MPC_YAW_EXPO`` (``expo_deadzone``).

* Position (PX4's default MPC_POS_MODE 4, ``StickAccelerationXY``): the horizontal sticks ask for an
  acceleration along the vehicle's heading, 2 ``MPC_ACC_HOR`` at full stick, slewed at ``MPC_JERK_MAX`` and tilted
  no more than ``MPC_TILTMAX_AIR``; a drag, 2 ``MPC_ACC_HOR`` / ``MPC_VEL_MANUAL`` times the speed (its square root
  below 1 m/s, boosted while the sticks are centred), brings the velocity setpoint to ``MPC_VEL_MANUAL`` times the
  stick and back to rest, and at rest the vehicle holds the point where it stopped.  The throttle asks for a climb
  (up to ``MPC_Z_VEL_MAX_UP``) or a descent (``MPC_Z_VEL_MAX_DN``); centred, it holds the altitude.  Yaw: a rate,
  full stick ``MPC_MAN_Y_MAX``.
* Altitude (``StickTiltXY``): as Position vertically and in yaw; the horizontal sticks, as they come (no deadzone),
  ask for the horizontal acceleration stick g tan(``MPC_MAN_TILT_MAX``), and nothing holds the position.

Not modelled: PX4's jerk-limited smoothing of the vertical velocity (``ManualVelocitySmoothingZ``) and its yaw
filter (``MPC_MAN_Y_TAU``, 0.08 s).

Either needs the sticks: a mode switch without MANUAL_CONTROL in the last ``COM_RC_LOSS_T`` is refused, as PX4
refuses it without RC; losing them in flight is PX4's manual control loss, ``NAV_RCL_ACT`` (1 Hold, 2 Return, 3 Land,
6 disarm).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.autopilot.link import Link
from sim_bridge.autopilot.setpoints import NAN3
from sim_bridge.vehicles import GRAVITY_M_S2, VehicleState

Array = np.ndarray

FLT_EPSILON = 1.2e-7  # PX4's "is zero" for a squared stick, acceleration or velocity (float32's epsilon)


def expo_deadzone(v: float, e: float, dz: float) -> float:
    """PX4's ``math::expo_deadzone``: 0 within ``dz`` of the centre, rescaled to reach +-1 at full stick outside it,
    then ``(1 - e) x + e x^3``."""
    x = max(-1.0, min(1.0, v))
    x = 0.0 if abs(x) <= dz else math.copysign((abs(x) - dz) / (1.0 - dz), x)
    e = max(0.0, min(1.0, e))
    return (1.0 - e) * x + e * x**3


def _into_heading(xy, c: float, sn: float) -> Array:
    """Body-horizontal (forward, right) into NED (north, east) for a heading of cos ``c``, sin ``sn`` (PX4's
    ``Sticks::rotateIntoHeadingFrameXY``)."""
    return np.array([c * xy[0] - sn * xy[1], sn * xy[0] + c * xy[1]])


def sqrt_linear(v: float) -> float:
    """PX4's ``math::sqrt_linear``: 0 below 0, the square root on [0, 1), the value itself above."""
    return 0.0 if v < 0.0 else math.sqrt(v) if v < 1.0 else v


class Manual:
    """EmbeddedAutopilot's stick modes (a mixin: its state lives in ``EmbeddedAutopilot.__init__``: ``_sticks``,
    ``_sticks_t``, ``_stick_lock``)."""

    def _on_manual_control(self, link: Link, m) -> None:
        if m.target not in (0, self.sysid):
            self.rejected["other_target"] += 1
            return
        vals = (m.x, m.y, m.z, m.r)
        if not all(-1000 <= v <= 1000 for v in vals) or m.z < 0:
            self.rejected["out_of_range"] += 1
            return
        self._sticks = np.array([m.x / 1000.0, m.y / 1000.0, (m.z - 500) / 500.0, m.r / 1000.0])
        self._sticks_t = self._t

    def _sticks_fresh(self) -> bool:
        return self._sticks_t is not None and self._t - self._sticks_t <= self._params["COM_RC_LOSS_T"]

    def _request_manual(self, nav: str) -> int:
        if not self.armed:  # PX4 takes any mode disarmed; arming then needs the sticks (FlightModes._arming_check)
            self._select_disarmed(nav)
            return mavlink.MAV_RESULT_ACCEPTED
        if not self._sticks_fresh():
            self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Switching to this mode needs manual control (no RC)")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        self.failsafe_active = False  # the user's mode change ends the failsafe's (PX4: user takeover)
        if self.nav_state != nav:
            self._set_nav(nav)
            self._enter_manual()
        return mavlink.MAV_RESULT_ACCEPTED

    def _enter_manual(self) -> None:
        """PX4's activate() of a stick mode's flight task: no lock, the velocity as it is."""
        s = self._state
        self._stick_lock = np.full(3, np.nan)
        self._stick_vel = s.velocity_m_s[:2].copy() if s is not None else np.zeros(2)
        self._stick_acc = np.zeros(2)
        self._yaw_hold = self._current_yaw()

    def _step_manual_loss(self) -> None:
        if not self.armed or self.nav_state not in ("POSCTL", "ALTCTL") or self._sticks_fresh():
            return  # (disarmed, PX4's failsafes take no action: a mode selected on the ground waits for its arming)
        act = int(self._params["NAV_RCL_ACT"])
        self._begin_failsafe()
        self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: manual control lost")
        if act == 6:  # (armed: the check above)
            self._disarm("failsafe")
            self._enter_hold()
        elif act == 3:
            self._start_land()
        elif not (act == 2 and self._start_rtl() == mavlink.MAV_RESULT_ACCEPTED):
            self._enter_hold()

    def _manual_setpoints(self, dt: float, s: VehicleState) -> tuple[Array, Array, Array]:
        """(position, velocity, acceleration) setpoints of the stick modes, NaN where not controlled."""
        P = self._params
        dz = P["MPC_HOLD_DZ"]
        sx, sy = (expo_deadzone(v, P["MPC_XY_MAN_EXPO"], dz) for v in self._sticks[:2])
        sz = expo_deadzone(self._sticks[2], P["MPC_Z_MAN_EXPO"], dz)
        sr = expo_deadzone(self._sticks[3], P["MPC_YAW_EXPO"], dz)
        yaw = self._yaw_hold = (self._yaw_hold + sr * math.radians(P["MPC_MAN_Y_MAX"]) * dt + math.pi) % (
            2 * math.pi
        ) - math.pi
        c, sn = math.cos(yaw), math.sin(yaw)
        pos, vel, acc = NAN3.copy(), NAN3.copy(), NAN3.copy()
        if sz != 0.0:
            vel[2] = -sz * (P["MPC_Z_VEL_MAX_UP"] if sz > 0 else P["MPC_Z_VEL_MAX_DN"])
            self._stick_lock[2] = math.nan
        else:
            if not math.isfinite(self._stick_lock[2]):
                self._stick_lock[2] = s.position_m[2]
            pos[2] = self._stick_lock[2]
        if self.nav_state == "ALTCTL":  # StickTiltXY: the raw sticks (MC_MAN_TILT_TAU 0: unfiltered)
            xy = np.array(self._sticks[:2], dtype=float)
            xy /= max(1.0, float(np.hypot(*xy)))
            acc[:2] = _into_heading(xy * math.tan(math.radians(P["MPC_MAN_TILT_MAX"])) * GRAVITY_M_S2, c, sn)
            return pos, vel, acc
        pos[:2], vel[:2], acc[:2] = self._stick_acceleration_xy(dt, s, np.array([sx, sy]), c, sn)
        return pos, vel, acc

    def _stick_acceleration_xy(self, dt: float, s: VehicleState, stick: Array, c: float, sn: float):
        """PX4 v1.16's ``StickAccelerationXY::generateSetpoints``: the horizontal (position, velocity, acceleration)
        setpoints of Position mode from the expo'd sticks ``stick`` (2,), the heading's cos ``c`` and sin ``sn``."""
        P = self._params
        acc_scale, vel_scale = 2.0 * P["MPC_ACC_HOR"], P["MPC_VEL_MANUAL"]  # x2: with the drag, the mean is half
        stick = stick / max(1.0, float(np.hypot(*stick)))
        stick = _into_heading(stick, c, sn)
        step = P["MPC_JERK_MAX"] * dt  # the jerk limit: the acceleration's slew rate
        self._stick_acc = self._stick_acc + np.clip(stick * acc_scale - self._stick_acc, -step, step)
        centred = float(stick @ stick) < FLT_EPSILON
        boost = max(2.0, math.sqrt(vel_scale)) if centred else 1.0  # the brake boost, filtered over 0.8 s
        self._brake_boost += dt / (dt + 0.8) * (boost - self._brake_boost)
        speed = float(np.hypot(*self._stick_vel))
        unit = self._stick_vel / speed if speed > 0.0 else np.zeros(2)
        drag = acc_scale / vel_scale * self._brake_boost * unit * sqrt_linear(speed)
        a = self._stick_acc.copy()
        if float(a @ a) < FLT_EPSILON and speed**2 < float(drag @ drag) * dt * dt:
            drag[:] = 0.0  # the drag would reverse the velocity: stop instead
            self._stick_vel = np.zeros(2)
        a -= drag
        a_max = math.tan(math.radians(P["MPC_TILTMAX_AIR"])) * GRAVITY_M_S2
        a *= min(1.0, a_max / max(float(np.hypot(*a)), 1e-12))
        self._stick_vel = self._stick_vel + a * dt
        moving = float(self._stick_vel @ self._stick_vel) > FLT_EPSILON
        locked = bool(np.isfinite(self._stick_lock[:2]).any())
        if not moving and not locked:
            self._stick_lock[:2] = s.position_m[:2]
        elif moving and locked:
            self._stick_lock[:2] = math.nan
            self._stick_vel = s.velocity_m_s[:2].copy()  # PX4: the position loop's velocity setpoint
        return self._stick_lock[:2].copy(), self._stick_vel.copy(), a

    manual_handlers: dict[str, Callable] = {"MANUAL_CONTROL": _on_manual_control}
