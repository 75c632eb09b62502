"""The inner loops a real multirotor autopilot runs, compiled (numba), as ``sim_bridge.physics.jsbsim_vehicle``
runs them once per JSBSim step (``dt_s``, default 1 ms = 1 kHz) on two float64 arrays: ``p`` (parameters,
``P_*``) and ``s`` (commands, controller state, outputs, ``S_*``).

Inner loops (gains: ``InnerLoopGains``, defaults in brackets)
    1. Force -> thrust + attitude (skipped for SET_ATTITUDE_TARGET commands, ``cmd.attitude_wxyz`` set).
       ``cmd.force_N`` (world NED, gravity excluded) is clipped by ``sim_bridge.vehicles.limit_force`` (max thrust,
       max tilt from the vertical, never down).  Desired thrust axis along the clipped force, heading
       ``cmd.yaw_rad``: PX4's ``ControlMath::bodyzToAttitude``.  Collective thrust = the clipped force projected on
       the *current* thrust axis, ``T = -F . R e3`` (>= 0; Lee et al. 2010): while the vehicle is still tilting, the
       component along its present axis is already right, so a horizontal step hardly moves the vertical force.
    2. Attitude P, PX4's ``AttitudeControl`` (reduced attitude first, yaw blended in with the yaw weight [0.4]):
       rate setpoint ``2 K_att . imag(q^-1 q_d)``, K_att [14, 14, 2.8] rad/s per rad, limited to [220, 220, 45]
       deg/s (PX4's MC_ROLLRATE_MAX/MC_PITCHRATE_MAX, and MPC_YAWRAUTO_MAX for yaw: with the thesis' Izz = 0.125 and
       km = 0.016 m the yaw authority is ~1.2 rad/s^2, and PX4's 200 deg/s yaw-rate limit would overshoot a yaw step
       by radians).  PX4's MC_ROLL_P 6.5 would give a ~1.5 Hz attitude, hence horizontal-force, bandwidth and a
       150 ms low-frequency lag; 14 gives 3.7 Hz and 71 ms with 5 % overshoot.
    3. Rate controller in torque units (our design), per axis ``tau = J (Kp e + Ki int(e) - Kd d(omega)/dt)
       + omega x J omega``, ``e = omega_sp - omega``, D on the measurement (as PX4).  Kp [60, 60, 20] 1/s;
       Kd = Kp * tau_motor (the ratio D/P = 0.02 s of PX4's MC_ROLLRATE_P/D = 0.15/0.003, which equals the default
       motor time constant): the D zero cancels the motor pole, the rate loop gain is ``Kp / s`` and the rate closed
       loop ``Kp / ((tau_m s + 1)(s + Kp))`` -- no resonance, -3 dB at 5.6 Hz.  Ki [0]: the model has no steady
       torque disturbance (rotors exact, drag and cable at the CoG), and a PI rate loop leaves a slow tail (with
       PX4's I/P = 1.33 1/s: ~1 % of a horizontal force step for ~1 s) that biases the force source; set ``rate_i``
       (e.g. 1.33 Kp) to have one: it runs only while the collective exceeds 30 % of the weight and is clamped to
       ``rate_int_limit`` [0.3] of the axis' largest torque (PX4 MC_RR_INT_LIM).
    4. Mixer: the exact inverse of the quad-x effectiveness (collective, roll, pitch, yaw) into rotor thrusts in
       ``[0, max_thrust_N / 4]``, saturation as PX4 without airmode: roll/pitch scaled to fit a rotor's range, the
       collective reduced (never raised) to make room at the top, roll/pitch reduced when the collective is too low
       for them, then yaw scaled into what is left (thrust and roll/pitch before yaw).
    5. First-order motor lag, time constant ``motor_time_constant_s`` [0.02 s], exact discretisation.

    Bandwidths (-3 dB, small signals, measured by sine fits on the real model in ``tests/test_jsbsim_vehicle.py``,
    default gains): rate loop 5.7 Hz; attitude loop 3.7 Hz (gain flat within 0.5 % to 1.5 Hz); acceleration
    horizontal 3.7 Hz (the attitude loop), vertical 8.0 Hz (the motor lag alone, 1 / (2 pi tau)).  At low frequency
    the cascade is a pure delay: 1 / K_att = 71 ms horizontally, tau + 1 ms vertically (JSBSim applies a force from
    the step after it is set); a horizontal 2 m/s^2 step rises (10-90 %) in 96 ms.  The ~5 Hz cable laws upstream,
    whose forces change far more slowly, see a near-ideal force source, exact in steady state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

# p: parameters
P_MASS, P_G, P_TMAX, P_ALPHA, P_DT = 0, 1, 2, 3, 4
P_KATT, P_YAWW, P_RMAX = 5, 8, 9  # P_KATT 5..7, P_RMAX 9..11
P_KP, P_KI, P_KD, P_J, P_ILIM = 12, 15, 18, 21, 24  # 3 each
P_A, P_KM, P_N2LBF, P_ITHR = 27, 28, 29, 30
NP = 31
# s: commands, controller state, outputs
S_MODE, S_F, S_YAW, S_QSP, S_TSP, S_RCMD, S_ROT = 0, 1, 4, 5, 9, 10, 13
S_INT, S_WPREV, S_THR, S_OUT, S_QD, S_RSP, S_TAU, S_COLL, S_WARM, S_FIRST = 17, 20, 23, 27, 31, 35, 38, 41, 42, 43
NS = 44
MODE_OFF, MODE_FORCE, MODE_ATTITUDE, MODE_RATES, MODE_ROTORS = 0, 1, 2, 3, 4
# rotor geometry in units of a (body FRD) and spin (+1 CCW seen from above)
ROTOR_X = np.array([1.0, -1.0, 1.0, -1.0])
ROTOR_Y = np.array([1.0, -1.0, -1.0, 1.0])
ROTOR_SPIN = np.array([1.0, 1.0, -1.0, -1.0])


@dataclass(frozen=True)
class InnerLoopGains:
    """Autopilot inner-loop gains (see the module docstring).  Rate gains are angular accelerations per rate error
    (the torque is ``J`` times them); ``rate_d=None`` means ``motor_time_constant_s * rate_p`` (cancels the motor
    pole).  ``rate_i`` is off by default; PX4's I/P ratio would be ``1.33 * rate_p``."""

    attitude_p: tuple[float, float, float] = (14.0, 14.0, 2.8)
    yaw_weight: float = 0.4
    rate_max_rad_s: tuple[float, float, float] = (math.radians(220.0), math.radians(220.0), math.radians(45.0))
    rate_p: tuple[float, float, float] = (60.0, 60.0, 20.0)
    rate_i: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rate_d: tuple[float, float, float] | None = None
    rate_int_limit: float = 0.3


# --- the kernel ----------------------------------------------------------------------------------------------------


@njit(cache=True)
def qmul_scalars(aw, ax, ay, az, bw, bx, by, bz):
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


@njit(cache=True)
def quat_from_euler(phi, theta, psi):
    """Hamilton (w, x, y, z), body -> NED, of ZYX Euler angles: ``q_z(psi) q_y(theta) q_x(phi)``."""
    cr, sr = math.cos(0.5 * phi), math.sin(0.5 * phi)
    cp, sp = math.cos(0.5 * theta), math.sin(0.5 * theta)
    cy, sy = math.cos(0.5 * psi), math.sin(0.5 * psi)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


@njit(cache=True)
def quat_from_dcm_scalars(r00, r01, r02, r10, r11, r12, r20, r21, r22):
    tr = r00 + r11 + r22
    if tr > 0.0:
        t = math.sqrt(tr + 1.0) * 2.0
        return 0.25 * t, (r21 - r12) / t, (r02 - r20) / t, (r10 - r01) / t
    if r00 > r11 and r00 > r22:
        t = math.sqrt(1.0 + r00 - r11 - r22) * 2.0
        return (r21 - r12) / t, 0.25 * t, (r01 + r10) / t, (r02 + r20) / t
    if r11 > r22:
        t = math.sqrt(1.0 + r11 - r00 - r22) * 2.0
        return (r02 - r20) / t, (r01 + r10) / t, 0.25 * t, (r12 + r21) / t
    t = math.sqrt(1.0 + r22 - r00 - r11) * 2.0
    return (r10 - r01) / t, (r02 + r20) / t, (r12 + r21) / t, 0.25 * t


@njit(cache=True)
def _attitude_from_thrust_axis(zx, zy, zz, yaw):
    """PX4 ControlMath::bodyzToAttitude: body z axis (NED, unit) and heading -> quaternion."""
    ycx, ycy = -math.sin(yaw), math.cos(yaw)
    bxx, bxy, bxz = ycy * zz, -ycx * zz, ycx * zy - ycy * zx  # y_C x body_z
    if zz < 0.0:
        bxx, bxy, bxz = -bxx, -bxy, -bxz
    if abs(zz) < 1e-6:
        bxx, bxy, bxz = 0.0, 0.0, 1.0
    n = math.sqrt(bxx * bxx + bxy * bxy + bxz * bxz)
    bxx, bxy, bxz = bxx / n, bxy / n, bxz / n
    byx, byy, byz = zy * bxz - zz * bxy, zz * bxx - zx * bxz, zx * bxy - zy * bxx  # body_z x body_x
    return quat_from_dcm_scalars(bxx, byx, zx, bxy, byy, zy, bxz, byz, zz)


@njit(cache=True)
def _attitude_control(p, qw, qx, qy, qz, dw, dx, dy, dz):
    """PX4 AttitudeControl::update: rate setpoint (body) from the attitude q and the setpoint qd."""
    # thrust axes (third DCM columns) now and desired
    ezx, ezy, ezz = 2.0 * (qx * qz + qw * qy), 2.0 * (qy * qz - qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy)
    edx, edy, edz = 2.0 * (dx * dz + dw * dy), 2.0 * (dy * dz - dw * dx), 1.0 - 2.0 * (dx * dx + dy * dy)
    # shortest rotation e_z -> e_z_d (world frame), applied to q: the reduced desired attitude
    cx, cy, cz = ezy * edz - ezz * edy, ezz * edx - ezx * edz, ezx * edy - ezy * edx
    rw = ezx * edx + ezy * edy + ezz * edz + 1.0
    n = math.sqrt(rw * rw + cx * cx + cy * cy + cz * cz)
    if n < 1e-9:
        rdw, rdx, rdy, rdz = dw, dx, dy, dz
    else:
        rdw, rdx, rdy, rdz = qmul_scalars(rw / n, cx / n, cy / n, cz / n, qw, qx, qy, qz)
        if abs(rdx) > 1.0 - 1e-5 or abs(rdy) > 1.0 - 1e-5:
            rdw, rdx, rdy, rdz = dw, dx, dy, dz
    # blend in the yaw part with the yaw weight
    mw, mx, my, mz = qmul_scalars(rdw, -rdx, -rdy, -rdz, dw, dx, dy, dz)
    if mw < 0.0:
        mw, mz = -mw, -mz
    mw = min(max(mw, -1.0), 1.0)
    mz = min(max(mz, -1.0), 1.0)
    yw = p[P_YAWW]
    a = yw * math.acos(mw)
    b = yw * math.asin(mz)
    fw, fx, fy, fz = qmul_scalars(rdw, rdx, rdy, rdz, math.cos(a), 0.0, 0.0, math.sin(b))
    ew, ex, ey, ez = qmul_scalars(qw, -qx, -qy, -qz, fw, fx, fy, fz)
    if ew < 0.0:
        ex, ey, ez = -ex, -ey, -ez
    kz = p[P_KATT + 2] / yw if yw > 1e-4 else p[P_KATT + 2]
    rx = min(max(2.0 * ex * p[P_KATT], -p[P_RMAX]), p[P_RMAX])
    ry = min(max(2.0 * ey * p[P_KATT + 1], -p[P_RMAX + 1]), p[P_RMAX + 1])
    rz = min(max(2.0 * ez * kz, -p[P_RMAX + 2]), p[P_RMAX + 2])
    return rx, ry, rz


@njit(cache=True)
def _mix(p, coll, tl, tm, tn):
    """Quad-x allocation, saturation handled as PX4 without airmode (ControlAllocationSequentialDesaturation):
    roll/pitch scaled to fit a rotor's range, the collective reduced (never raised) to make room at the top, roll/pitch
    reduced when the collective is too low for them, then yaw with what is left.  Rotor thrusts (N)."""
    a, km, tmax = p[P_A], p[P_KM], p[P_TMAX]
    u = (-tl + tm) / (4.0 * a)  # roll/pitch share of rotor 0; rotor 1: -u; rotor 2: v; rotor 3: -v
    v = (tl + tm) / (4.0 * a)
    d0, d1, d2, d3 = u, -u, v, -v
    dmax = max(abs(u), abs(v))
    if 2.0 * dmax > tmax:
        sc = tmax / (2.0 * dmax)
        d0, d1, d2, d3 = d0 * sc, d1 * sc, d2 * sc, d3 * sc
        dmax = 0.5 * tmax
    c = min(0.25 * coll, tmax - dmax)  # the collective may be reduced to make room, never raised (no airmode)
    if c < dmax:  # not enough thrust for the roll/pitch spread: reduce roll/pitch
        sc = max(c, 0.0) / dmax
        d0, d1, d2, d3 = d0 * sc, d1 * sc, d2 * sc, d3 * sc
        c = max(c, 0.0)
    y = tn / (4.0 * km)  # rotors 0, 1: +y; 2, 3: -y
    k = 1.0
    if y > 0.0:
        k = min(k, (tmax - c - max(d0, d1)) / y, (c + min(d2, d3)) / y)
    elif y < 0.0:
        k = min(k, (c + min(d0, d1)) / -y, (tmax - c - max(d2, d3)) / -y)
    k = max(k, 0.0)
    ky = k * y
    return c + d0 + ky, c + d1 + ky, c + d2 - ky, c + d3 - ky


@njit(cache=True)
def rate_control(p, s, phi, theta, psi, wx, wy, wz):
    """One inner-loop update at the JSBSim rate: measurements in, rotor thrusts (lbf) into s[S_OUT:S_OUT+4]."""
    qw, qx, qy, qz = quat_from_euler(phi, theta, psi)
    dt = p[P_DT]
    if s[S_FIRST] != 0.0:
        s[S_WPREV], s[S_WPREV + 1], s[S_WPREV + 2] = wx, wy, wz
        s[S_FIRST] = 0.0
    ddx = (wx - s[S_WPREV]) / dt
    ddy = (wy - s[S_WPREV + 1]) / dt
    ddz = (wz - s[S_WPREV + 2]) / dt
    s[S_WPREV], s[S_WPREV + 1], s[S_WPREV + 2] = wx, wy, wz
    mode = int(s[S_MODE])
    tmax = p[P_TMAX]
    c0 = c1 = c2 = c3 = 0.0
    if mode == MODE_OFF:
        s[S_INT] = s[S_INT + 1] = s[S_INT + 2] = 0.0
        s[S_RSP] = s[S_RSP + 1] = s[S_RSP + 2] = 0.0
        s[S_TAU] = s[S_TAU + 1] = s[S_TAU + 2] = 0.0
        s[S_COLL] = 0.0
    elif mode == MODE_ROTORS:
        c0 = min(max(s[S_ROT], 0.0), tmax)
        c1 = min(max(s[S_ROT + 1], 0.0), tmax)
        c2 = min(max(s[S_ROT + 2], 0.0), tmax)
        c3 = min(max(s[S_ROT + 3], 0.0), tmax)
    else:
        if mode == MODE_FORCE:
            fx, fy, fz = s[S_F], s[S_F + 1], s[S_F + 2]
            fn = math.sqrt(fx * fx + fy * fy + fz * fz)
            if fn > 1e-9:
                zx, zy, zz = -fx / fn, -fy / fn, -fz / fn
            else:
                zx, zy, zz = 0.0, 0.0, 1.0
            bx, by, bz = 2.0 * (qx * qz + qw * qy), 2.0 * (qy * qz - qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy)
            coll = max(0.0, -(fx * bx + fy * by + fz * bz))
            dw, dx, dy, dz = _attitude_from_thrust_axis(zx, zy, zz, s[S_YAW])
            s[S_QD], s[S_QD + 1], s[S_QD + 2], s[S_QD + 3] = dw, dx, dy, dz
        else:
            coll = s[S_TSP]
            dw, dx, dy, dz = s[S_QSP], s[S_QSP + 1], s[S_QSP + 2], s[S_QSP + 3]
            s[S_QD], s[S_QD + 1], s[S_QD + 2], s[S_QD + 3] = dw, dx, dy, dz
        if mode == MODE_RATES:
            rx, ry, rz = s[S_RCMD], s[S_RCMD + 1], s[S_RCMD + 2]
        else:
            rx, ry, rz = _attitude_control(p, qw, qx, qy, qz, dw, dx, dy, dz)
        s[S_RSP], s[S_RSP + 1], s[S_RSP + 2] = rx, ry, rz
        ex, ey, ez = rx - wx, ry - wy, rz - wz
        if coll > p[P_ITHR]:
            s[S_INT] = min(max(s[S_INT] + ex * dt, -p[P_ILIM]), p[P_ILIM])
            s[S_INT + 1] = min(max(s[S_INT + 1] + ey * dt, -p[P_ILIM + 1]), p[P_ILIM + 1])
            s[S_INT + 2] = min(max(s[S_INT + 2] + ez * dt, -p[P_ILIM + 2]), p[P_ILIM + 2])
        ax = p[P_KP] * ex + p[P_KI] * s[S_INT] - p[P_KD] * ddx
        ay = p[P_KP + 1] * ey + p[P_KI + 1] * s[S_INT + 1] - p[P_KD + 1] * ddy
        az = p[P_KP + 2] * ez + p[P_KI + 2] * s[S_INT + 2] - p[P_KD + 2] * ddz
        jx, jy, jz = p[P_J], p[P_J + 1], p[P_J + 2]
        tl = jx * ax + (wy * jz * wz - wz * jy * wy)
        tm = jy * ay + (wz * jx * wx - wx * jz * wz)
        tn = jz * az + (wx * jy * wy - wy * jx * wx)
        s[S_TAU], s[S_TAU + 1], s[S_TAU + 2] = tl, tm, tn
        s[S_COLL] = coll
        c0, c1, c2, c3 = _mix(p, coll, tl, tm, tn)
    if s[S_WARM] != 0.0:
        s[S_THR], s[S_THR + 1], s[S_THR + 2], s[S_THR + 3] = c0, c1, c2, c3
        s[S_WARM] = 0.0
    else:
        al = p[P_ALPHA]
        s[S_THR] += al * (c0 - s[S_THR])
        s[S_THR + 1] += al * (c1 - s[S_THR + 1])
        s[S_THR + 2] += al * (c2 - s[S_THR + 2])
        s[S_THR + 3] += al * (c3 - s[S_THR + 3])
    k = p[P_N2LBF]
    s[S_OUT] = s[S_THR] * k
    s[S_OUT + 1] = s[S_THR + 1] * k
    s[S_OUT + 2] = s[S_THR + 2] * k
    s[S_OUT + 3] = s[S_THR + 3] * k
