"""PX4's PositionControl: position -> velocity -> acceleration -> thrust force with PX4's limits, compiled
(``pv_control_kernel``), and the attitude setpoint path (``Control``)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sim_bridge.autopilot.frames import quat_to_euler, wrap_pi
from sim_bridge.autopilot.modes import MANUAL_NAV
from sim_bridge.autopilot.setpoints import E3, NAN3, Setpoint
from sim_bridge.vehicles import GRAVITY_M_S2, IDLE, VehicleCommand, VehicleState
from towline.attitude import quat_multiply, quat_to_dcm

Array = np.ndarray


@njit(cache=True)
def _constrain_xy(v0x, v0y, v1x, v1y, lim_h):
    """PX4's ControlMath::constrainXY(v0, v1, vmax): the horizontal velocity setpoint v0 + v1 within ``lim_h``,
    keeping the position loop's part v0 first; returns (x, y)."""
    sx, sy = v0x + v1x, v0y + v1y
    if math.hypot(sx, sy) > lim_h:
        n0 = math.hypot(v0x, v0y)
        if n0 >= lim_h:
            sx, sy = v0x / n0 * lim_h, v0y / n0 * lim_h
        elif math.hypot(v1x - v0x, v1y - v0y) < 1e-3:
            sx, sy = v0x / max(n0, 1e-9) * lim_h, v0y / max(n0, 1e-9) * lim_h
        elif n0 < 1e-3:
            n1 = max(math.hypot(v1x, v1y), 1e-9)
            sx, sy = v1x / n1 * lim_h, v1y / n1 * lim_h
        else:
            n1 = math.hypot(v1x, v1y)
            ux, uy = v1x / n1, v1y / n1
            mm = ux * v0x + uy * v0y
            c = v0x * v0x + v0y * v0y - lim_h * lim_h
            r = -mm + math.sqrt(max(mm * mm - c, 0.0))
            sx, sy = v0x + ux * r, v0y + uy * r
    return sx, sy


@njit(cache=True)
def _saturate_thrust(f, t_max, tilt, xy_margin):
    """The thrust force ``f`` (3,) within the vehicle's limits, in place, PX4's order: the vertical first but
    ``xy_margin`` (N) kept for the horizontal, then the horizontal in what is left and the tilt, then
    ``sim_bridge.vehicles.limit_force``; returns the vertical cap it applied (N)."""
    z_cap = math.sqrt(max(t_max * t_max - min(math.hypot(f[0], f[1]), xy_margin) ** 2, 0.0))
    f[2] = max(f[2], -z_cap)
    h_max = min(abs(f[2]) * math.tan(tilt), math.sqrt(max(t_max * t_max - f[2] * f[2], 0.0)))
    hn = math.hypot(f[0], f[1])
    if hn > h_max:
        f[0] *= h_max / hn
        f[1] *= h_max / hn
    # limit_force (sim_bridge.vehicles)
    up = -f[2]
    if up <= 0.0:
        f[0] = f[1] = f[2] = 0.0
    else:
        horiz = math.hypot(f[0], f[1])
        max_h = up * math.tan(tilt)
        if horiz > max_h:
            f[0] *= max_h / horiz
            f[1] *= max_h / horiz
        n = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
        if n > t_max:
            for k in range(3):
                f[k] *= t_max / n
    return z_cap


@njit(cache=True)
def pv_control_kernel(dt, pos, vel, acc_meas, pos_sp, vel_ff, acc_ff, lim_h, lim_up, lim_dn, gains, m, g, t_max,
                       t_min, tilt, vel_int, out, xy_margin=0.0):  # fmt: skip
    """Compiled ``EmbeddedAutopilot._position_velocity_control`` (PX4 PositionControl, see there): writes the
    thrust force to ``out[0:3]`` and the limited velocity setpoint to ``out[3:6]``; updates ``vel_int`` in place.
    ``gains``: MPC_XY_P, MPC_Z_P, MPC_{XY,Z}_VEL_P_ACC, MPC_{XY,Z}_VEL_I_ACC, MPC_{XY,Z}_VEL_D_ACC;
    ``xy_margin``: the thrust (N) kept for the horizontal when the vertical saturates (MPC_THR_XY_MARG)."""
    pgain = (gains[0], gains[0], gains[1])
    kp = (gains[2], gains[2], gains[3])
    ki = (gains[4], gains[4], gains[5])
    kd = (gains[6], gains[6], gains[7])
    vel_sp = np.empty(3)
    vp0 = np.empty(3)
    for k in range(3):
        vsp = (pos_sp[k] - pos[k]) * pgain[k]  # NaN where no position setpoint
        a, b = vel_ff[k], vsp
        vel_sp[k] = (a + b if b == b else a) if a == a else b  # addIfNotNan
        vp0[k] = vsp if vsp == vsp else 0.0
    if np.isfinite(vel_sp[0]) and np.isfinite(vel_sp[1]):
        vel_sp[0], vel_sp[1] = _constrain_xy(vp0[0], vp0[1], vel_sp[0] - vp0[0], vel_sp[1] - vp0[1], lim_h)
    if np.isfinite(vel_sp[2]):
        vel_sp[2] = min(max(vel_sp[2], -lim_up), lim_dn)
    vel_int[2] = min(max(vel_int[2], -g), g)
    # horizontal: no more than the thrust can deliver sideways (t_max / m); PX4 relies on its tracking
    # anti-windup alone, which an absurd feed-forward defeats (issue 15: afx = 1e38 wound it beyond recovery)
    ih = math.hypot(vel_int[0], vel_int[1])
    ih_max = t_max / m
    if ih > ih_max:
        vel_int[0] *= ih_max / ih
        vel_int[1] *= ih_max / ih
    vel_err = np.empty(3)
    acc_sp = np.empty(3)
    for k in range(3):
        vel_err[k] = vel_sp[k] - vel[k]
        add = vel_err[k] * kp[k] + vel_int[k] - acc_meas[k] * kd[k]
        a = acc_ff[k]
        v = (a + add if add == add else a) if a == a else add
        acc_sp[k] = v if v == v else 0.0
    f = np.empty(3)
    for k in range(3):
        f[k] = m * acc_sp[k]
    f[2] -= m * g
    f[2] = min(f[2], -t_min)
    # PX4 PositionControl::_accelerationControl: the vertical has priority, but keeps MPC_THR_XY_MARG of the
    # thrust for the horizontal (measured on PX4 v1.16 at saturation: 0.300 horizontal, 0.954 vertical of the
    # maximum; docs/px4-conformance.md); then the horizontal gets what is left
    z_cap = _saturate_thrust(f, t_max, tilt, xy_margin)
    at_min = f[2] >= -t_min * 1.0001
    at_max = f[2] <= -z_cap * 0.9999
    if np.isfinite(vel_err[2]) and ((at_min and vel_err[2] >= 0.0) or (at_max and vel_err[2] <= 0.0)):
        vel_err[2] = 0.0
    apx, apy = f[0] / m, f[1] / m
    ax, ay = acc_sp[0], acc_sp[1]
    if ax * ax + ay * ay > apx * apx + apy * apy:
        lx, ly = apx, apy
    else:
        lx, ly = ax, ay
    vel_err[0] -= (2.0 / kp[0]) * (ax - lx)
    vel_err[1] -= (2.0 / kp[0]) * (ay - ly)
    for k in range(3):
        e = vel_err[k] if vel_err[k] == vel_err[k] else 0.0
        vel_int[k] += e * ki[k] * dt
    for k in range(3):
        out[k] = f[k]
        out[3 + k] = vel_sp[k]


class Control:
    """EmbeddedAutopilot's position control (a mixin: its state lives in ``EmbeddedAutopilot.__init__``)."""

    def preload_hover(self, force_N) -> None:
        """Airborne starts (a simulation convenience): preset the velocity loop's integrator
        to the thrust force ``force_N`` (world, N) the vehicle needs to hold still under its
        load, as PX4's integrator would have after hovering a while (MPC_USE_HTE = 0: the
        hover-thrust estimator does not learn the load, the integrator carries it)."""
        self._vel_int = np.asarray(force_N, dtype=float) / self.mass_kg + GRAVITY_M_S2 * E3
        self._vel_int[2] = min(max(self._vel_int[2], -GRAVITY_M_S2), GRAVITY_M_S2)

    # ------------------------------------------------------------------ control
    def update(self, t_s: float, state: VehicleState) -> VehicleCommand:
        """Run the flight modes and controllers (at ``control_rate_hz``); return the command."""
        self._t = float(t_s)
        first = self._state is None
        self._state = state
        if first:
            self._hold_ned = state.position_m.copy()
            self._yaw_hold = quat_to_euler(state.quat_wxyz)[2]
            if self._landed is None:
                self._landed = bool(state.landed)
            if self.armed:  # start_armed
                self.home_ned_m = state.position_m.copy()
        if self._last_control_t is not None and self._t - self._last_control_t < self.control_dt_s - 1e-9:
            return self._cmd
        dt = self.control_dt_s if self._last_control_t is None else min(self._t - self._last_control_t, 0.1)
        self._last_control_t = self._t
        self._step_modes(state)
        self._step_navigator(state, dt)
        self._step_manual_loss()
        self._step_battery(dt)
        self._cmd = self._control(dt, state) if self.armed else IDLE
        if self._status_dirty:
            self._status_dirty = False
            self._send_all(self._msg_heartbeat)
        return self._cmd

    def _control(self, dt: float, s: VehicleState) -> VehicleCommand:
        P = self._params
        sp = self._setpoint
        if self.nav_state == "OFFBOARD" and sp is not None and sp.kind == "attitude":
            return self._attitude_command(dt, s, sp)
        yaw_now = quat_to_euler(s.quat_wxyz)[2]
        if self.nav_state == "OFFBOARD" and sp is not None:
            pos_sp, vel_ff, acc_ff = sp.pos, sp.vel, sp.acc
            lim_h, lim_up, lim_dn = P["MPC_XY_VEL_MAX"], P["MPC_Z_VEL_MAX_UP"], P["MPC_Z_VEL_MAX_DN"]
            if math.isfinite(sp.yaw):
                yaw_sp = self._yaw_hold = sp.yaw  # kept when later setpoints leave the yaw out
            elif math.isfinite(sp.yaw_rate):
                self._yaw_hold = wrap_pi(self._yaw_hold + sp.yaw_rate * dt)
                yaw_sp = self._yaw_hold
            else:
                yaw_sp = self._yaw_hold
            yaw_rate_max = math.radians(P["MC_YAWRATE_MAX"])
        elif self.nav_state in MANUAL_NAV:
            pos_sp, vel_ff, acc_ff = self._manual_setpoints(dt, s)
            lim_h, lim_up, lim_dn = P["MPC_VEL_MANUAL"], P["MPC_Z_VEL_MAX_UP"], P["MPC_Z_VEL_MAX_DN"]
            yaw_sp = self._yaw_hold
            yaw_rate_max = math.radians(P["MPC_MAN_Y_MAX"])
        else:
            pos_sp = NAN3
            vel_ff, acc_ff = self._auto_velocity(dt, s)
            lim_h = max(self._cruise_speed(), float(np.hypot(*self._nav_vel_ff[:2])))
            lim_up = P["MPC_TKO_SPEED"] if self.nav_state == "AUTO_TAKEOFF" else P["MPC_Z_V_AUTO_UP"]
            lim_dn = P["MPC_Z_V_AUTO_DN"]
            yaw_sp = self._yaw_hold
            yaw_rate_max = math.radians(P["MPC_YAWRAUTO_MAX"])
        force, vel_sp = self._position_velocity_control(dt, s, pos_sp, vel_ff, acc_ff, lim_h, lim_up, lim_dn)
        # PX4 takeoff handling: on the ground, idle until the setpoint asks to climb
        target_z = self._hold_ned[2] if self.nav_state not in ("OFFBOARD", *MANUAL_NAV) else pos_sp[2]
        wants_takeoff = (
            (math.isfinite(target_z) and target_z < s.position_m[2] - 0.2)
            or (math.isfinite(vel_sp[2]) and vel_sp[2] < -0.3)
            or (math.isfinite(acc_ff[2]) and acc_ff[2] < -0.3)
        )
        if self.landed and not wants_takeoff:
            self._vel_int[:] = 0.0
            self._auto_vel_sp = np.zeros(3)
            self._thrust_fraction = 0.0
            self._yaw_cmd = yaw_now
            return VehicleCommand(np.zeros(3), yaw_now, True)
        if self._yaw_cmd is None:
            self._yaw_cmd = yaw_now
        step = yaw_rate_max * dt
        self._yaw_cmd = wrap_pi(self._yaw_cmd + max(-step, min(step, wrap_pi(yaw_sp - self._yaw_cmd))))
        self._thrust_fraction = float(np.linalg.norm(force)) / self.max_thrust_N
        return VehicleCommand(force, self._yaw_cmd, True)

    def _auto_velocity(self, dt: float, s: VehicleState) -> tuple[Array, Array]:
        """Velocity and acceleration setpoints of the auto modes: P on the hold/takeoff point, cruise
        and climb limits, acceleration-limited (MPC_ACC_HOR, MPC_ACC_UP_MAX, MPC_ACC_DOWN_MAX) with
        the ramp's acceleration fed forward, like PX4's trajectory smoothing."""
        P = self._params
        err = self._hold_ned - s.position_m
        want = np.array([P["MPC_XY_P"] * err[0], P["MPC_XY_P"] * err[1], P["MPC_Z_P"] * err[2]]) + self._nav_vel_ff
        n = float(np.hypot(want[0], want[1]))
        cruise = max(self._cruise_speed(), float(np.hypot(*self._nav_vel_ff[:2])))
        if n > cruise:
            want[:2] *= cruise / n
        up = P["MPC_TKO_SPEED"] if self.nav_state == "AUTO_TAKEOFF" else P["MPC_Z_V_AUTO_UP"]
        want[2] = min(max(want[2], -up), P["MPC_Z_V_AUTO_DN"])
        if self.nav_state == "AUTO_LAND" or self._nav_landing:
            want[2] = self._land_speed(s)
        dv = want - self._auto_vel_sp
        nh = float(np.hypot(dv[0], dv[1]))
        amax = P["MPC_ACC_HOR"] * dt
        if nh > amax:
            dv[:2] *= amax / nh
        dv[2] = max(-P["MPC_ACC_UP_MAX"] * dt, min(P["MPC_ACC_DOWN_MAX"] * dt, dv[2]))
        self._auto_vel_sp = self._auto_vel_sp + dv
        return self._auto_vel_sp.copy(), dv / dt

    def _land_speed(self, s: VehicleState) -> float:
        """PX4 FlightTaskAuto's landing descent: MPC_Z_V_AUTO_DN above MPC_LAND_ALT1 over the ground (home's
        altitude, or the Return destination's), MPC_LAND_SPEED below MPC_LAND_ALT2, linear between."""
        P = self._params
        h = self._land_ground_z - s.position_m[2]
        lo, hi = P["MPC_LAND_ALT2"], P["MPC_LAND_ALT1"]
        slow, fast = P["MPC_LAND_SPEED"], max(P["MPC_Z_V_AUTO_DN"], P["MPC_LAND_SPEED"])
        if h <= lo or hi <= lo:
            return slow if h <= lo else fast
        return slow + (fast - slow) * min((h - lo) / (hi - lo), 1.0)

    def _tilt_limit(self) -> float:
        return min(math.radians(self._params["MPC_TILTMAX_AIR"]), self.max_tilt_rad)

    def _position_velocity_control(
        self,
        dt: float,
        s: VehicleState,
        pos_sp: Array,
        vel_ff: Array,
        acc_ff: Array,
        lim_h: float,
        lim_up: float,
        lim_dn: float,
    ) -> tuple[Array, Array]:
        """PX4 PositionControl::_positionControl / _velocityControl / _accelerationControl, in force: position
        error -> velocity setpoint (P, feed-forward added where finite, constrainXY with the position part first,
        vertical limits) -> acceleration (PID on velocity, the D term on the measured acceleration) -> thrust
        force (PX4 limits: min thrust, tilt, max thrust with vertical priority keeping MPC_THR_XY_MARG for the
        horizontal; ``limit_force``), with PX4's anti-windup (vertical clamp at saturation, horizontal tracking
        ARW).  Compiled (``pv_control_kernel``): 13 vehicles at 250 Hz cost the server a sixth of a core in numpy.

        Returns the thrust force and the (limited) velocity setpoint."""
        P = self._params
        gains = self._pv_gains
        if gains is None or self._pv_params_version != self._params_version:
            gains = self._pv_gains = np.array([
                P["MPC_XY_P"], P["MPC_Z_P"], P["MPC_XY_VEL_P_ACC"], P["MPC_Z_VEL_P_ACC"], P["MPC_XY_VEL_I_ACC"],
                P["MPC_Z_VEL_I_ACC"], P["MPC_XY_VEL_D_ACC"], P["MPC_Z_VEL_D_ACC"]])  # fmt: skip
            self._pv_params_version = self._params_version
        out = np.empty(6)
        pv_control_kernel(
            dt, s.position_m, s.velocity_m_s, s.accel_m_s2, np.asarray(pos_sp, dtype=float),
            np.asarray(vel_ff, dtype=float), np.asarray(acc_ff, dtype=float), lim_h, lim_up, lim_dn, gains,
            self.mass_kg, GRAVITY_M_S2, P["MPC_THR_MAX"] * self.max_thrust_N, P["MPC_THR_MIN"] * self.max_thrust_N,
            self._tilt_limit(), self._vel_int, out, P["MPC_THR_XY_MARG"] * self.max_thrust_N,
        )  # fmt: skip
        return out[0:3], out[3:6]

    def _attitude_command(self, dt: float, s: VehicleState, sp: Setpoint) -> VehicleCommand:
        if sp.q is not None:
            q = sp.q
            self._att_q_int = q.copy()
        else:  # body rates: integrate the reference attitude
            q = self._att_q_int if self._att_q_int is not None else np.asarray(s.quat_wxyz, dtype=float)
            w = sp.rates if sp.rates is not None else np.zeros(3)
            q = q + 0.5 * dt * quat_multiply(q, np.array([0.0, *w]))
            q = q / np.linalg.norm(q)
            self._att_q_int = q
        thrust_n = sp.thrust * self.max_thrust_N
        force = quat_to_dcm(q) @ np.array([0.0, 0.0, -thrust_n])
        self._thrust_fraction = sp.thrust
        self._yaw_cmd = quat_to_euler(q)[2]
        self._vel_int[:] = 0.0
        return VehicleCommand(force, self._yaw_cmd, True, attitude_wxyz=q.copy(), thrust_fraction=sp.thrust)
