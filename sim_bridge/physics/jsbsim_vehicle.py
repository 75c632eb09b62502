"""A 6-DoF quad-x multirotor in JSBSim, with the inner loops a real autopilot runs.

``JsbsimVehicle`` implements the ``sim_bridge.vehicles`` interface (``mass_kg``, ``max_thrust_N``,
``max_tilt_rad``, ``state()``, ``step(dt_s, cmd, external_force_N)``) on a JSBSim model
(``sim_bridge/models/towline_quad/towline_quad.xml``): JSBSim integrates the rigid body under four rotor thrusts and
rotor drag torques (external reactions, BODY frame), the cable force (external reaction, LOCAL = NED frame, at the
CoG), gravity, a linear drag against its atmosphere's wind and turbulence, and four contact feet.  The autopilot
inner loops below are ours; they run once per JSBSim step (``dt_s``, default 1 ms = 1 kHz).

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

Rotors, PX4 quad-x numbering (``CA_ROTOR<i>`` of airframes 10015_gazebo-classic_iris / 10016_none_iris = PX4 motor
i+1 = ``HIL_ACTUATOR_CONTROLS.controls[i]``), ``a = arm_length_m / sqrt(2)``, body FRD:

    index  position (x, y)   where        spin seen from above   drag-torque reaction on the body (FRD z)
    0      (+a, +a)          front right  CCW                    +km T  (yaws the nose right)
    1      (-a, -a)          rear left    CCW                    +km T
    2      (+a, -a)          front left   CW                     -km T
    3      (-a, +a)          rear right   CW                     -km T

    PX4's ``CA_ROTOR<i>_KM`` is positive for CCW rotors and its yaw torque is ``KM T`` about body +z (down): the drag
    of a CCW rotor turns the body clockwise seen from above, i.e. positive yaw.  To yaw right the CCW pair (0, 1)
    speeds up.  (The comment in px4-jsbsim-bridge's quadrotor_x model, "front and rear motors spin clockwise", is
    stale; its torque signs +1, +1, -1, -1 agree with this table.)  ``step_rotors`` takes PX4's normalised motor
    outputs in this order: rotor thrust ``u_i max_thrust_N / 4`` (linear, PX4's THR_MDL_FAC = 0), then the lag.

Frames and units
    World NED about the shared scenario origin, body FRD, quaternions Hamilton ``(w, x, y, z)`` body -> NED; the
    position is the CoG's.  JSBSim works in ft, slug, lbf; every value crosses with an explicit factor (``FT``,
    ``LBF``, ``SLUG_FT2``).  An external force's ``magnitude`` is in lbf whatever a ``unit`` attribute says: the
    rotors' are written in lbf; the cable's is fixed at 1/4.448 so its ``x, y, z`` take newtons.
    Planet (model file): a non-rotating sphere of radius ``towline.geo.EARTH_RADIUS_M`` with ``g = gravity_m_s2``
    at the surface, so JSBSim's gravity is the agents' 9.81 (it falls as 1/r^2: -3e-5 m/s^2 at 10 m, 1.5 mm in 10 s
    of open-loop hover).  Position: flat earth about the origin, exactly ``towline.geo``'s mapping on that sphere,
    ``north = (lat - lat0) R``, ``east = (lon - lon0) R cos(lat0)``, ``down = -h`` (JSBSim's ground is its sea
    level; the origin altitude only offsets what a server reports).  Velocities are JSBSim's local NED ones.
    Attitude: ``q = q_z(psi) q_y(theta) q_x(phi)`` from JSBSim's ZYX Euler angles (local NED -> body), checked
    against JSBSim's own Tl2b matrix in the tests; scalar part kept >= 0.  The ground is ``z = 0``; the feet are
    ``GEAR_HEIGHT_M`` below the CoG, so a landed vehicle reports ``z ~ -0.049`` m, and one built with
    ``position_m[2] > -GEAR_HEIGHT_M`` starts landed, resting on its feet.

Performance: cached property nodes (``FGPropertyManager.get_node``, bound getters/setters), one numba kernel on two
float64 arrays, no per-substep allocation: a 1 ms step costs ~7 us (JSBSim's run ~3.6 us), ``state()`` ~3.5 us
(``benchmarks/jsbsim_vehicles.py``).  JSBSim's debug level is a process-wide static, set to 0 (silent) here.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import jsbsim
import numpy as np
from numba import njit

from sim_bridge.vehicles import GRAVITY_M_S2, Array, VehicleCommand, VehicleState, limit_force
from towline.geo import EARTH_RADIUS_M

FT = 0.3048  # m per ft
LBF = 4.4482216152605  # N per lbf
SLUG_FT2 = LBF * FT  # kg m^2 per slug ft^2  (1 slug ft^2 = 1.35582 kg m^2)
MODEL_DIR = Path(__file__).parent.parent / "models"
MODEL_NAME = "towline_quad"
GEAR_HEIGHT_M = 0.05  # feet below the CoG (the model file's contact points)
_FOOT_SPRING_N_M = 2500.0  # per foot for 1 kg (scaled with the mass)
_FOOT_DAMPING_N_S_M = 50.0
_DEFAULT_KM_M = 0.016
_DEFAULT_DRAG = 0.1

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


# --- the model file ------------------------------------------------------------------------------------------------


def _model_text(mass_kg: float, inertia_kgm2, gravity_m_s2: float) -> str | None:
    """The aircraft file for these parameters, or None when the shipped file already has them."""
    shipped = (1.0, (0.062, 0.062, 0.125), GRAVITY_M_S2)
    if (mass_kg, tuple(inertia_kgm2), gravity_m_s2) == shipped:
        return None
    tree = ET.parse(MODEL_DIR / MODEL_NAME / f"{MODEL_NAME}.xml")
    root = tree.getroot()
    mb = root.find("mass_balance")
    mb.find("emptywt").text = f" {mass_kg!r} "
    for tag, value in zip(("ixx", "iyy", "izz"), inertia_kgm2, strict=True):
        mb.find(tag).text = f" {float(value) / SLUG_FT2!r} "  # the file's unit is SLUG*FT2
    r_ft = EARTH_RADIUS_M / FT
    root.find("planet").find("GM").text = f" {gravity_m_s2 / FT * r_ft * r_ft!r} "
    for contact in root.find("ground_reactions").findall("contact"):
        contact.find("spring_coeff").text = f" {_FOOT_SPRING_N_M * mass_kg!r} "
        contact.find("damping_coeff").text = f" {_FOOT_DAMPING_N_S_M * mass_kg!r} "
    return ET.tostring(root, encoding="unicode")


def _quiet() -> None:
    # JSBSim's debug level is a process-wide static: 0 = no start-up banner nor model echo.
    jsbsim.FGJSBBase().debug_lvl = 0


def _load_fdm(mass_kg: float, inertia_kgm2, gravity_m_s2: float) -> jsbsim.FGFDMExec:
    _quiet()
    text = _model_text(mass_kg, inertia_kgm2, gravity_m_s2)
    if text is None:
        fdm = jsbsim.FGFDMExec(str(MODEL_DIR))
        ok = fdm.load_model_with_paths(MODEL_NAME, str(MODEL_DIR), str(MODEL_DIR), str(MODEL_DIR), True)
    else:
        tmp = tempfile.mkdtemp(prefix="towline_jsbsim_")
        try:
            os.makedirs(os.path.join(tmp, MODEL_NAME))
            with open(os.path.join(tmp, MODEL_NAME, f"{MODEL_NAME}.xml"), "w", encoding="utf-8") as f:
                f.write(text)
            fdm = jsbsim.FGFDMExec(tmp)
            ok = fdm.load_model_with_paths(MODEL_NAME, tmp, tmp, tmp, True)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    if not ok:
        raise RuntimeError(f"JSBSim could not load {MODEL_DIR / MODEL_NAME}")
    fdm.disable_output()
    return fdm


# --- the vehicle ---------------------------------------------------------------------------------------------------


class JsbsimVehicle:
    """A JSBSim quad-x with PX4-like inner loops (module docstring).  Interface of ``sim_bridge.vehicles``.

    ``position_m`` is the initial CoG position (world NED, m; ground at z = 0: with ``z > -GEAR_HEIGHT_M`` it starts
    landed), ``yaw_rad`` its heading.  ``dt_s`` is JSBSim's own step; ``step`` takes any multiple of it.
    ``wind_m_s`` (NED, the air's velocity) and turbulence are JSBSim's atmosphere: ``turbulence_w20_m_s`` > 0
    switches on JSBSim's MIL-F-8785C turbulence (``turbulence_model`` "milspec" or "tustin"), ``w20`` being the wind
    speed at 20 ft that scales it (light ~7.7 m/s, moderate ~15, severe ~23), ``turbulence_severity`` the
    probability-of-exceedance index 1..7 that matters above 1000 ft.  The turbulence is frozen-field (Dryden time
    constants L/V): it needs airspeed, i.e. a mean wind or motion.  ``seed`` seeds JSBSim's random generators.
    ``drag_N_s_m``: linear drag against the air velocity, isotropic (0 = none).
    ``rotor_km_m``: rotor drag torque / thrust.  ``rotor_positions_m``: (4, 2) body FRD (x, y) of the rotors in
    PX4 order (default: the symmetric X of ``arm_length_m``); a PX4 airframe's ``CA_ROTOR<i>_PX/PY`` where PX4 mixes
    (``step_rotors``) -- our own mixer in ``step`` assumes the symmetric X.
    ``origin_lat_deg/lon_deg``: the scenario origin (``position_m``
    is relative to it).  ``gravity_m_s2``: the planet's surface gravity.
    """

    def __init__(
        self,
        mass_kg: float = 1.0,
        inertia_kgm2=(0.062, 0.062, 0.125),
        arm_length_m: float = 0.225,
        max_thrust_N: float = 30.0,
        max_tilt_rad: float = math.radians(45.0),
        motor_time_constant_s: float = 0.02,
        rotor_km_m: float = _DEFAULT_KM_M,
        position_m=(0.0, 0.0, 0.0),
        yaw_rad: float = 0.0,
        dt_s: float = 0.001,
        wind_m_s=(0.0, 0.0, 0.0),
        turbulence_w20_m_s: float = 0.0,
        turbulence_severity: int = 3,
        turbulence_model: str = "milspec",
        seed: int = 0,
        *,
        origin_lat_deg: float = 52.0,
        origin_lon_deg: float = 4.37,
        drag_N_s_m: float = _DEFAULT_DRAG,
        gravity_m_s2: float = GRAVITY_M_S2,
        gains: InnerLoopGains | None = None,
        rotor_positions_m=None,
    ) -> None:
        inertia = tuple(float(v) for v in inertia_kgm2)
        checks = {
            "mass_kg": mass_kg > 0,
            "inertia_kgm2": len(inertia) == 3 and min(inertia) > 0,
            "arm_length_m": arm_length_m > 0,
            "max_thrust_N": max_thrust_N > 0,
            "max_tilt_rad": 0 < max_tilt_rad <= math.pi / 2,
            "motor_time_constant_s": motor_time_constant_s > 0,
            "rotor_km_m": rotor_km_m > 0,
            "dt_s": 0 < dt_s <= 0.01,
            "turbulence_w20_m_s": turbulence_w20_m_s >= 0,
            "turbulence_severity": 1 <= int(turbulence_severity) <= 7,
            "turbulence_model": turbulence_model in ("milspec", "tustin"),
            "drag_N_s_m": drag_N_s_m >= 0,
            "gravity_m_s2": gravity_m_s2 > 0,
            "origin_lat_deg": -89.0 <= origin_lat_deg <= 89.0,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"JsbsimVehicle: invalid {', '.join(bad)}")
        self.mass_kg = float(mass_kg)
        self.max_thrust_N = float(max_thrust_N)
        self.max_tilt_rad = float(max_tilt_rad)
        self.inertia_kgm2 = inertia
        self.arm_length_m = float(arm_length_m)
        self.motor_time_constant_s = float(motor_time_constant_s)
        self.rotor_km_m = float(rotor_km_m)
        self.gravity_m_s2 = float(gravity_m_s2)
        self.dt_s = float(dt_s)
        self.gains = gains or InnerLoopGains()
        self._weight = self.mass_kg * self.gravity_m_s2
        self._lat0 = math.radians(origin_lat_deg)
        self._lon0 = math.radians(origin_lon_deg)
        self._r = EARTH_RADIUS_M
        self._r_cos = EARTH_RADIUS_M * math.cos(self._lat0)

        fdm = self._fdm = _load_fdm(self.mass_kg, inertia, self.gravity_m_s2)
        fdm.set_dt(self.dt_s)
        pos = np.asarray(position_m, dtype=float)
        on_ground = pos[2] > -GEAR_HEIGHT_M
        # resting on the feet: the CoG at the leg height less the static compression m g / (4 k), k = 2500 m N/m
        h_m = GEAR_HEIGHT_M - self.gravity_m_s2 / (4 * _FOOT_SPRING_N_M) if on_ground else -float(pos[2])
        fdm["ic/lat-gc-rad"] = self._lat0 + pos[0] / self._r
        fdm["ic/long-gc-rad"] = self._lon0 + pos[1] / self._r_cos
        fdm["ic/h-sl-ft"] = h_m / FT
        fdm["ic/psi-true-rad"] = float(yaw_rad) % (2 * math.pi)
        for k in ("ic/phi-rad", "ic/theta-rad", "ic/vn-fps", "ic/ve-fps", "ic/vd-fps", "ic/p-rad_sec",
                  "ic/q-rad_sec", "ic/r-rad_sec"):  # fmt: skip
            fdm[k] = 0.0
        fdm["atmosphere/randomseed"] = int(seed)
        fdm["simulation/randomseed"] = int(seed)
        hover_lbf = 0.0 if on_ground else self.mass_kg * self.gravity_m_s2 / 4.0 / LBF
        for i in range(4):  # JSBSim's first derivatives (and its multistep integrators' history) see these
            fdm[f"external_reactions/rotor{i}/magnitude"] = hover_lbf
        if not fdm.run_ic():
            raise RuntimeError("JSBSim run_ic failed")

        node = fdm.get_property_manager().get_node
        # model parameters that live in properties
        a = self.arm_length_m / math.sqrt(2.0)
        if rotor_positions_m is None:
            xy = np.stack([ROTOR_X * a, ROTOR_Y * a], axis=-1)
        else:
            xy = np.asarray(rotor_positions_m, dtype=float)
            if xy.shape != (4, 2) or not np.all(np.isfinite(xy)):
                raise ValueError("JsbsimVehicle: rotor_positions_m must be four body (x, y) pairs in metres")
        self.rotor_positions_m = xy.copy()
        for i in range(4):
            base = f"external_reactions/rotor{i}/"
            node(base + "location-x-in").set_double_value(-xy[i, 0] / 0.0254)  # structural x is aft
            node(base + "location-y-in").set_double_value(xy[i, 1] / 0.0254)
            node(base + "location-z-in").set_double_value(0.0)
        node("towline/rotor-km-ft").set_double_value(self.rotor_km_m / FT)
        node("towline/drag-lbf_per_fps").set_double_value(drag_N_s_m * FT / LBF)
        node("external_reactions/cable/magnitude").set_double_value(1.0 / LBF)  # x, y, z then take newtons
        self._wind = tuple(node(f"atmosphere/wind-{c}-fps") for c in ("north", "east", "down"))
        self.set_wind(wind_m_s)
        if turbulence_w20_m_s > 0:
            node("atmosphere/turb-type").set_double_value(3.0 if turbulence_model == "milspec" else 4.0)
            node("atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps").set_double_value(turbulence_w20_m_s / FT)
            node("atmosphere/turbulence/milspec/severity").set_double_value(float(int(turbulence_severity)))
        else:
            node("atmosphere/turb-type").set_double_value(0.0)

        # cached nodes: setters / getters as bound methods
        self._set_rotor = tuple(node(f"external_reactions/rotor{i}/magnitude").set_double_value for i in range(4))
        self._set_cable = tuple(node(f"external_reactions/cable/{c}").set_double_value for c in "xyz")
        self._get_att = tuple(node(f"attitude/{c}-rad").get_double_value for c in ("phi", "theta", "psi"))
        self._get_pqr = tuple(node(f"velocities/{c}-rad_sec").get_double_value for c in "pqr")
        self._get_vel = tuple(node(f"velocities/v-{c}-fps").get_double_value for c in ("north", "east", "down"))
        self._get_pos = (node("position/lat-gc-rad").get_double_value, node("position/long-gc-rad").get_double_value,
                         node("position/h-sl-ft").get_double_value)  # fmt: skip
        self._get_wow = tuple(node(f"contact/unit[{i}]/WOW").get_double_value for i in range(4))
        self._get_time = node("simulation/sim-time-sec").get_double_value
        self._run = fdm.run
        for set_c in self._set_cable:  # the model file's direction is only a placeholder
            set_c(0.0)

        self._p = self._params()
        s = self._s = np.zeros(NS)
        s[S_QSP] = 1.0
        s[S_FIRST] = 1.0
        if not on_ground:
            s[S_THR : S_THR + 4] = hover_lbf * LBF
        # airborne start: the rotors start at the first command's thrusts, and JSBSim's initial derivatives are
        # recomputed with them (run_ic before the first time step), so a hovering start has no transient
        self._warm = not on_ground
        self._cmd: VehicleCommand | None = None
        self._cmd_key: tuple[float, float, float, float] | None = None
        self._cable = (0.0, 0.0, 0.0)
        self._n_for_dt: tuple[float, int] = (self.dt_s, 1)
        if on_ground:  # let the feet settle (the start above is at the static compression already)
            self._measure()
            for _ in range(200):
                self._substep()
        self._measure()
        self._vel = tuple(g() * FT for g in self._get_vel)
        self._acc = (0.0, 0.0, 0.0)  # (v_end - v_start) / dt_s of the last step, world NED, gravity included

    # --- parameters ---

    def _params(self) -> Array:
        g, p = self.gains, np.zeros(NP)
        tmax = self.max_thrust_N / 4.0
        a = self.arm_length_m / math.sqrt(2.0)
        p[P_MASS], p[P_G], p[P_TMAX] = self.mass_kg, self.gravity_m_s2, tmax
        p[P_ALPHA] = 1.0 - math.exp(-self.dt_s / self.motor_time_constant_s)
        p[P_DT] = self.dt_s
        p[P_KATT : P_KATT + 3] = g.attitude_p
        p[P_YAWW] = min(max(g.yaw_weight, 0.0), 1.0)
        p[P_RMAX : P_RMAX + 3] = g.rate_max_rad_s
        kp = np.asarray(g.rate_p, dtype=float)
        ki = np.asarray(g.rate_i, dtype=float)
        kd = np.asarray(g.rate_d, dtype=float) if g.rate_d is not None else kp * self.motor_time_constant_s
        p[P_KP : P_KP + 3], p[P_KI : P_KI + 3], p[P_KD : P_KD + 3] = kp, ki, kd
        j = np.asarray(self.inertia_kgm2)
        p[P_J : P_J + 3] = j
        tau_max = np.array([4 * a * tmax / 2, 4 * a * tmax / 2, 4 * self.rotor_km_m * tmax / 2])
        with np.errstate(divide="ignore"):
            p[P_ILIM : P_ILIM + 3] = np.where(ki > 0, g.rate_int_limit * tau_max / j / np.maximum(ki, 1e-12), 0.0)
        p[P_A], p[P_KM], p[P_N2LBF] = a, self.rotor_km_m, 1.0 / LBF
        p[P_ITHR] = 0.3 * self.mass_kg * self.gravity_m_s2
        return p

    # --- stepping ---

    def _n(self, dt_s: float) -> int:
        last_dt, last_n = self._n_for_dt
        if dt_s == last_dt:
            return last_n
        n = round(dt_s / self.dt_s)
        if n < 1 or abs(n * self.dt_s - dt_s) > 1e-9 * max(dt_s, 1e-3):
            raise ValueError(f"dt_s={dt_s} is not a multiple of the JSBSim step {self.dt_s}")
        self._n_for_dt = (dt_s, n)
        return n

    def _measure(self) -> None:
        ga, gw = self._get_att, self._get_pqr
        self._meas = (ga[0](), ga[1](), ga[2](), gw[0](), gw[1](), gw[2]())

    def _substep(self) -> None:
        s = self._s
        if self._warm:
            s[S_WARM] = 1.0
        rate_control(self._p, s, *self._meas)
        sr = self._set_rotor
        sr[0](s[S_OUT])
        sr[1](s[S_OUT + 1])
        sr[2](s[S_OUT + 2])
        sr[3](s[S_OUT + 3])
        if self._warm:
            self._warm = False
            self._fdm.run_ic()  # still the initial state: only the derivatives change
            self.set_wind(self._wind_m_s)  # run_ic restored the initial condition's (zero) wind
        self._run()
        self._measure()

    def _advance(self, dt_s: float, external_force_N) -> None:
        n = self._n(dt_s)
        fx, fy, fz = float(external_force_N[0]), float(external_force_N[1]), float(external_force_N[2])
        if (fx, fy, fz) != self._cable:
            sc = self._set_cable
            sc[0](fx)
            sc[1](fy)
            sc[2](fz)
            self._cable = (fx, fy, fz)
        for _ in range(n):
            self._substep()
        gv = self._get_vel
        vn, ve, vd = gv[0]() * FT, gv[1]() * FT, gv[2]() * FT
        v0 = self._vel
        k = 1.0 / dt_s
        self._acc = ((vn - v0[0]) * k, (ve - v0[1]) * k, (vd - v0[2]) * k)
        self._vel = (vn, ve, vd)

    def _load_command(self, cmd: VehicleCommand) -> None:
        s = self._s
        self._cmd = cmd
        if not cmd.motors_on:
            s[S_MODE] = MODE_OFF
            self._cmd_key = None
            return
        if cmd.attitude_wxyz is None:  # a new object with the same force and heading: nothing to recompute
            f = cmd.force_N
            key = (float(f[0]), float(f[1]), float(f[2]), float(cmd.yaw_rad))
            if key == self._cmd_key:
                return
            self._cmd_key = key
        else:
            self._cmd_key = None
        if cmd.attitude_wxyz is not None:
            q = np.asarray(cmd.attitude_wxyz, dtype=float)
            q = q / np.linalg.norm(q)
            s[S_QSP : S_QSP + 4] = q
            if cmd.thrust_fraction is not None:
                s[S_TSP] = min(max(float(cmd.thrust_fraction), 0.0), 1.0) * self.max_thrust_N
            else:
                s[S_TSP] = min(float(np.linalg.norm(cmd.force_N)), self.max_thrust_N)
            s[S_MODE] = MODE_ATTITUDE
            return
        f = limit_force(cmd.force_N, self.max_thrust_N, self.max_tilt_rad)
        s[S_F : S_F + 3] = f
        s[S_YAW] = float(cmd.yaw_rad)
        s[S_MODE] = MODE_FORCE

    def step(self, dt_s: float, cmd: VehicleCommand, external_force_N) -> None:
        """Advance by ``dt_s`` (a multiple of ``self.dt_s``) under the autopilot command ``cmd`` and the external
        (cable) force ``external_force_N`` (world NED, N, at the CoG), both held over the step.  A command object
        is read when it is a new object (``VehicleCommand`` is frozen: do not mutate its arrays in place)."""
        if cmd is not self._cmd:
            self._load_command(cmd)
        self._advance(dt_s, external_force_N)

    def step_rotors(self, dt_s: float, controls, external_force_N) -> None:
        """Advance with PX4's normalised motor outputs (``HIL_ACTUATOR_CONTROLS.controls[0:4]``, 0..1, PX4 quad-x
        order: see the rotor table) instead of our inner loops: rotor i's thrust command is
        ``controls[i] * max_thrust_N / 4`` (then the motor lag)."""
        s = self._s
        self._cmd = self._cmd_key = None
        tmax = self.max_thrust_N / 4.0
        for i in range(4):
            s[S_ROT + i] = min(max(float(controls[i]), 0.0), 1.0) * tmax
        s[S_MODE] = MODE_ROTORS
        self._advance(dt_s, external_force_N)

    def step_body_rates(self, dt_s: float, rates_rad_s, thrust_fraction: float, external_force_N) -> None:
        """Advance with a body-rate setpoint (rad/s, FRD) and collective thrust (0..1 of max), as
        SET_ATTITUDE_TARGET with body rates: the rate loop, mixer and motors only."""
        s = self._s
        self._cmd = self._cmd_key = None
        s[S_RCMD : S_RCMD + 3] = np.asarray(rates_rad_s, dtype=float)
        s[S_TSP] = min(max(float(thrust_fraction), 0.0), 1.0) * self.max_thrust_N
        s[S_MODE] = MODE_RATES
        self._advance(dt_s, external_force_N)

    # --- outputs ---

    def state(self) -> VehicleState:
        """Position (CoG), velocity, acceleration (``(v_end - v_start) / dt_s`` over the last step, gravity
        included, as ``PointVehicle``) in world NED; attitude body FRD -> NED (scalar part >= 0); body rates;
        ``landed``: a foot on the ground, rotor thrust below the weight and |v_z| < 0.2 m/s."""
        gp = self._get_pos
        pos = np.array(((gp[0]() - self._lat0) * self._r, (gp[1]() - self._lon0) * self._r_cos, -gp[2]() * FT))
        m = self._meas
        qw, qx, qy, qz = quat_from_euler(m[0], m[1], m[2])
        quat = np.array((qw, qx, qy, qz) if qw >= 0.0 else (-qw, -qx, -qy, -qz))  # JSBSim's psi is in [0, 2 pi)
        s = self._s
        landed = False
        if abs(self._vel[2]) < 0.2 and s[S_THR] + s[S_THR + 1] + s[S_THR + 2] + s[S_THR + 3] < self._weight:
            gw = self._get_wow
            landed = gw[0]() + gw[1]() + gw[2]() + gw[3]() > 0.5
        return VehicleState(pos, np.array(self._vel), quat, np.array(m[3:6]), np.array(self._acc), landed)

    def set_wind(self, wind_m_s) -> None:
        """Steady wind, NED m/s (the velocity of the air)."""
        self._wind_m_s = tuple(float(w) for w in np.asarray(wind_m_s, dtype=float))
        for node_w, w in zip(self._wind, self._wind_m_s, strict=True):
            node_w.set_double_value(w / FT)

    @property
    def time_s(self) -> float:
        """JSBSim's simulation time (s), including the ground-settling steps at construction."""
        return self._get_time()

    @property
    def rotor_thrusts_N(self) -> Array:
        """Actual rotor thrusts (after the motor lag), PX4 quad-x order."""
        return self._s[S_THR : S_THR + 4].copy()

    @property
    def attitude_setpoint_wxyz(self) -> Array:
        return self._s[S_QD : S_QD + 4].copy()

    @property
    def rate_setpoint_rad_s(self) -> Array:
        return self._s[S_RSP : S_RSP + 3].copy()

    @property
    def torque_setpoint_Nm(self) -> Array:
        return self._s[S_TAU : S_TAU + 3].copy()

    @property
    def fdm(self) -> jsbsim.FGFDMExec:
        """The JSBSim executive (for inspection: e.g. ``fdm.get_propagate().get_Tl2b()``)."""
        return self._fdm
