"""The embedded autopilot of the chapter 6 winch leader (issue 5): vehicle 0, sysid 1, on the usual port
plan, PX4-compatible exactly as ``EmbeddedAutopilot`` (heartbeat, modes, arming, offboard rules, telemetry),
for a fully actuated body with three tension-controlled winches (``sim_bridge.vehicles.LeaderBodyVehicle``).

Setpoints (the message choice and its reasons: ``towline.winch_link``):

* SET_POSITION_TARGET_LOCAL_NED, acceleration only: the body force ``F = m_l (a - g e3)`` (6-15), passed
  through as the body realises it (no tilt limit: the force does not tilt a fully actuated body), limited in
  norm to ``max_force_N``.
* SET_ACTUATOR_CONTROL_TARGET group 0: the body torque (6-16); group 1: the winch tensions (6-14).
  A malformed, NaN/inf or out-of-range group is dropped and counted in ``rejected`` ("nonfinite",
  "range", "group"); it never reaches the physics.

Offboard loss, decided like PX4: the offboard stream is the acceleration setpoints *and* both actuator
groups; when any of them is older than ``COM_OF_LOSS_T`` PX4's offboard-loss failsafe runs
(``COM_OBL_RC_ACT``, Hold by default) and the vehicle holds.  Hold is this body's own controller, bumpless:
the last commanded force, torque and tensions as feed-forward, plus a PD on the position (``K``, ``beta``)
about the braking stop point, on the attitude (``k``, ``zeta``) about the attitude at entry, and the winches
*lock*: each holds its cable length at entry with ``lambda = lambda_ff + k_p (|rho| - l_lock) + k_d d|rho|/dt``
(a winch drum that stops paying out, the safe state of a real winch; holding the last tension instead
would let the payload run away as soon as the tensions stop matching its weight).  The gains are the
scenario's Table 6-1 gains (``HoldGains``), the airborne start preloads the hover command.

Telemetry: as ``EmbeddedAutopilot`` (LOCAL_POSITION_NED, ATTITUDE_QUATERNION with the body rates, ...) plus
DEBUG_VECT ``WINCH_L`` (cable lengths, m) and ``WINCH_T`` (applied tensions, N) at ``WINCH_STATE_RATE_HZ``
on both links, so the winch state is in the tlog.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.autopilot import EmbeddedAutopilot
from sim_bridge.autopilot.setpoints import E3
from sim_bridge.vehicles import GRAVITY_M_S2, VehicleCommand, VehicleState
from towline.attitude import antisym_vee, quat_to_dcm
from towline.winch_link import WINCH_LENGTH_NAME, WINCH_TENSION_NAME, decode_actuator_controls

WINCH_STATE_RATE_HZ = 20.0


@dataclass(frozen=True)
class HoldGains:
    """The hold controller's gains (the scenario's Table 6-1 winch-leader gains): position ``K`` N/m and
    ``beta`` N s/m, attitude ``k`` N m/rad and ``zeta`` N m s/rad, winch lock ``k_p`` N/m and ``k_d`` N s/m."""

    K: float
    beta: float
    k: float
    zeta: float
    k_p: float
    k_d: float


class WinchLeaderAutopilot(EmbeddedAutopilot):
    """``EmbeddedAutopilot`` for the winch leader body (module docstring).  ``mass_kg`` is the body's mass,
    ``max_thrust_N`` its force limit; ``hold_gains`` the hold controller's.  The server feeds the winch
    encoders with :meth:`set_winch_state` before each :meth:`update`."""

    def __init__(self, instance: int, *, hold_gains: HoldGains, **kw) -> None:
        super().__init__(instance, **kw)
        self.hold_gains = hold_gains
        for k in ("range", "group"):
            self.rejected.setdefault(k, 0)
        self._torque_sp: tuple[float, np.ndarray] | None = None  # (t, N m body)
        self._tension_sp: tuple[float, np.ndarray] | None = None  # (t, N)
        self._ff = (np.zeros(3), np.zeros(3), np.zeros(3))  # hold feed-forward: force (world), torque, tensions
        self._hold_R = np.eye(3)
        self._lock_m = np.zeros(3)
        self.winch_length_m = np.zeros(3)
        self.winch_rate_m_s = np.zeros(3)
        self.winch_applied_N = np.zeros(3)
        self._winch_next_t = -math.inf

    # ------------------------------------------------------------------ inputs
    def set_winch_state(self, length_m, rate_m_s, applied_N) -> None:
        """The winch encoders and load cells: cable lengths (3,) m, their rates (3,) m/s, applied tensions (3,) N."""
        self.winch_length_m, self.winch_rate_m_s, self.winch_applied_N = length_m, rate_m_s, applied_N

    def preload_winch_hold(self, force_N, torque_Nm, tension_N, state: VehicleState, length_m) -> None:
        """Airborne start: hold the start pose with the hover command (force world N, torque body N m, the
        tensions N) as feed-forward and the start lengths (3,) m locked, as after hovering a while."""
        self._ff = tuple(np.array(v, dtype=float) for v in (force_N, torque_Nm, tension_N))
        self._hold_R = quat_to_dcm(state.quat_wxyz)
        self._lock_m = np.array(length_m, dtype=float)

    def _on_set_actuator_control_target(self, link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        value, reason = decode_actuator_controls(m.group_mlx, m.controls)
        if reason is not None:
            self.rejected[reason] += 1
            return
        if m.group_mlx == 0:
            self._torque_sp = (self._t, value)
        else:
            self._tension_sp = (self._t, value)

    _handlers = {**EmbeddedAutopilot._handlers, "SET_ACTUATOR_CONTROL_TARGET": _on_set_actuator_control_target}

    # ------------------------------------------------------------------ modes
    def _actuators_fresh(self) -> bool:
        limit = self._params["COM_OF_LOSS_T"]
        return all(sp is not None and self._t - sp[0] <= limit for sp in (self._torque_sp, self._tension_sp))

    def _step_modes(self, s: VehicleState) -> None:
        if self.nav_state == "OFFBOARD" and not self._actuators_fresh():
            self._setpoint = None  # one offboard stream: a missing actuator group is an offboard loss
        super()._step_modes(s)

    def _enter_hold(self, nav: str = "AUTO_LOITER") -> None:
        super()._enter_hold(nav)
        c = self._cmd
        if c.motors_on and c.torque_Nm is not None:  # bumpless: the last command is the feed-forward
            self._ff = (np.array(c.force_N), np.array(c.torque_Nm), np.array(c.winch_tension_N))
        if self._state is not None:
            self._hold_R = quat_to_dcm(self._state.quat_wxyz)
        self._lock_m = np.array(self.winch_length_m, dtype=float)

    # ------------------------------------------------------------------ control
    def _control(self, dt: float, s: VehicleState) -> VehicleCommand:
        sp = self._setpoint
        yaw = self._current_yaw()
        if (
            self.nav_state == "OFFBOARD" and sp is not None and sp.kind == "local"
            and np.all(np.isfinite(sp.acc)) and self._actuators_fresh()
        ):  # fmt: skip
            force = self.mass_kg * (sp.acc - GRAVITY_M_S2 * E3)
            n = float(np.linalg.norm(force))
            if n > self.max_thrust_N:
                force *= self.max_thrust_N / n
            torque, tension = self._torque_sp[1], self._tension_sp[1]
        else:  # Hold (and offboard position setpoints: hold there)
            G = self.hold_gains
            f_ff, tau_ff, lam_ff = self._ff
            target = sp.pos if self.nav_state == "OFFBOARD" and sp is not None and _finite(sp.pos) else self._hold_ned
            force = f_ff - G.K * (s.position_m - target) - G.beta * s.velocity_m_s
            att = antisym_vee(self._hold_R.T @ quat_to_dcm(s.quat_wxyz))
            torque = tau_ff - G.k * att - G.zeta * s.omega_rad_s
            tension = lam_ff + G.k_p * (self.winch_length_m - self._lock_m) + G.k_d * self.winch_rate_m_s
        tension = np.maximum(tension, 0.0)
        self._thrust_fraction = float(np.linalg.norm(force)) / self.max_thrust_N
        return VehicleCommand(force, yaw, True, torque_Nm=np.array(torque), winch_tension_N=tension)

    # ------------------------------------------------------------------ telemetry
    def send_telemetry(self, t_s: float, state: VehicleState | None = None) -> int:
        n = super().send_telemetry(t_s, state)
        if self._t >= self._winch_next_t:
            self._winch_next_t = max(self._winch_next_t + 1.0 / WINCH_STATE_RATE_HZ, self._t)
            us = int(self._t * 1e6)
            for name, v in ((WINCH_LENGTH_NAME, self.winch_length_m), (WINCH_TENSION_NAME, self.winch_applied_N)):
                self._send_all(lambda name=name, v=v: _debug_vect(name, us, v))
                n += 2
        return n

    def stats(self) -> dict:
        d = super().stats()
        d["winch_lock_m"] = self._lock_m.tolist()
        return d


def _finite(v) -> bool:
    return bool(np.all(np.isfinite(v)))


def _debug_vect(name: bytes, time_usec: int, v):
    return mavlink.MAVLink_debug_vect_message(name, time_usec, float(v[0]), float(v[1]), float(v[2]))
