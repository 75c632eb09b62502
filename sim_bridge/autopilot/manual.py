"""MANUAL_CONTROL and the stick modes of a PX4 multicopter (``Manual``): Position (POSCTL) and Altitude (ALTCTL).

The sticks (MANUAL_CONTROL, as PX4's ``MavlinkReceiver`` reads it): x pitch (forward +), y roll (right +), r yaw,
each -1000..1000, and z the throttle 0..1000 with 500 the centre.  A stick within ``DEADZONE`` of its centre is
centred (PX4 MPC_HOLD_DZ).

* Position: the horizontal sticks ask for a velocity along the vehicle's heading, full stick ``MPC_VEL_MANUAL``;
  centred, the vehicle holds the point where it came to rest.  The throttle asks for a climb (up to
  ``MPC_Z_VEL_MAX_UP``) or a descent (``MPC_Z_VEL_MAX_DN``); centred, it holds the altitude.  Yaw: a rate, full
  stick ``MPC_MAN_Y_MAX``.
* Altitude: as Position vertically and in yaw; the horizontal sticks tilt the vehicle (full stick
  ``MPC_MAN_TILT_MAX``), i.e. ask for the horizontal acceleration g tan(tilt), and nothing holds the position.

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

DEADZONE = 0.1  # PX4 MPC_HOLD_DZ: sticks within this of the centre are centred

Array = np.ndarray


def _dz(v: float) -> float:
    """PX4's deadzone: 0 inside, rescaled to reach +-1 at full stick outside."""
    if abs(v) <= DEADZONE:
        return 0.0
    return math.copysign((abs(v) - DEADZONE) / (1.0 - DEADZONE), v)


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
        if not self._sticks_fresh():
            self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Switching to this mode needs manual control (no RC)")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        self.failsafe_active = False  # the user's mode change ends the failsafe's (PX4: user takeover)
        if self.nav_state != nav:
            self._set_nav(nav)
            s = self._state
            self._stick_lock = s.position_m.copy() if s is not None else np.full(3, np.nan)
            self._yaw_hold = self._current_yaw()
        return mavlink.MAV_RESULT_ACCEPTED

    def _step_manual_loss(self) -> None:
        if self.nav_state not in ("POSCTL", "ALTCTL") or self._sticks_fresh():
            return
        act = int(self._params["NAV_RCL_ACT"])
        self.last_failsafe_t = self._t
        self.failsafe_active = True
        self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: manual control lost")
        if act == 6 and self.armed:
            self._disarm("failsafe")
            self._enter_hold()
        elif act == 3:
            self._start_land()
        elif not (act == 2 and self._start_rtl() == mavlink.MAV_RESULT_ACCEPTED):
            self._enter_hold()

    def _manual_setpoints(self, dt: float, s: VehicleState) -> tuple[Array, Array, Array]:
        """(position, velocity, acceleration) setpoints of the stick modes, NaN where not controlled."""
        P = self._params
        sx, sy, sz, sr = (_dz(v) for v in self._sticks)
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
        if self.nav_state == "ALTCTL":
            tilt = math.radians(P["MPC_MAN_TILT_MAX"])
            ax, ay = math.tan(sx * tilt) * GRAVITY_M_S2, math.tan(sy * tilt) * GRAVITY_M_S2
            acc[0], acc[1] = c * ax - sn * ay, sn * ax + c * ay
            return pos, vel, acc
        if sx != 0.0 or sy != 0.0:
            v = P["MPC_VEL_MANUAL"]
            vel[0], vel[1] = (c * sx - sn * sy) * v, (sn * sx + c * sy) * v
            self._stick_lock[:2] = math.nan
        else:
            if not math.isfinite(self._stick_lock[0]):
                if float(np.hypot(*s.velocity_m_s[:2])) > P["MPC_HOLD_MAX_XY"]:
                    vel[0] = vel[1] = 0.0  # brake first, then hold where it stops
                    return pos, vel, acc
                self._stick_lock[:2] = s.position_m[:2]
            pos[:2] = self._stick_lock[:2]
        return pos, vel, acc

    manual_handlers: dict[str, Callable] = {"MANUAL_CONTROL": _on_manual_control}
