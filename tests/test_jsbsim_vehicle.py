"""JsbsimVehicle: the JSBSim quad-x and its inner loops, against independent answers.

Independent answers used: JSBSim's own attitude matrix (Tl2b) for the quaternion convention, F = m a for external
forces, the analytic first-order motor lag and linear-drag solutions, JSBSim's mass properties for the unit
conversions, PX4's published quad-x rotor table (airframe 10016_none_iris CA_ROTOR*), the rigid-body moment
``r x F / J`` for each rotor, and the point-mass model ``PointVehicle`` for the low-frequency behaviour.
Simulated time is cheap (~7 us per 1 ms step), so the tests fly the real model; the whole file runs in seconds.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim_bridge.physics.inner_loops import InnerLoopGains
from sim_bridge.physics.jsbsim_vehicle import (
    FT,
    GEAR_HEIGHT_M,
    LBF,
    SLUG_FT2,
    JsbsimVehicle,
)
from sim_bridge.vehicles import PointVehicle, VehicleCommand, limit_force
from towline.attitude import axis_angle_to_dcm, quat_multiply, quat_to_dcm

G = 9.81
DT = 0.001
ZERO = np.zeros(3)
HOVER = VehicleCommand(np.array([0.0, 0.0, -G]), 0.0, True)
REPO = Path(__file__).resolve().parent.parent


def airborne(**kw) -> JsbsimVehicle:
    kw.setdefault("position_m", (0.0, 0.0, -20.0))
    return JsbsimVehicle(**kw)


def fly(v, cmd, seconds, ext=ZERO):
    """Step ``seconds`` under a held command (or ``cmd(t)``); the list of states after each step."""
    out = []
    for k in range(round(seconds / DT)):
        v.step(DT, cmd(k * DT) if callable(cmd) else cmd, ext)
        out.append(v.state())
    return out


def thrust_accel(states):
    """Acceleration from thrust alone (drag 0, no external force): total acceleration minus gravity."""
    a = np.array([s.accel_m_s2 for s in states])
    a[:, 2] -= G
    return a


def sine_gain(t, u, y, w):
    """Complex gain y/u at angular frequency w (least-squares sine fit, offsets removed)."""
    X = np.column_stack([np.sin(w * t), np.cos(w * t), np.ones_like(t)])
    cu = np.linalg.lstsq(X, u, rcond=None)[0]
    cy = np.linalg.lstsq(X, y, rcond=None)[0]
    return complex(cy[0], cy[1]) / complex(cu[0], cu[1])


def roll_of(q):
    w, x, y, z = q
    return math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))


def yaw_of(q):
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


# --- loading, units, frames ----------------------------------------------------------------------------------------


@pytest.mark.sitl
def test_loads_silently_from_any_working_directory(tmp_path):
    """The model is found through the package path, and JSBSim prints nothing (banner, model echo, warnings)."""
    code = (
        "import numpy as np\n"
        "from sim_bridge.physics.jsbsim_vehicle import JsbsimVehicle\n"
        "from sim_bridge.vehicles import VehicleCommand\n"
        "v = JsbsimVehicle(position_m=(0, 0, -5), mass_kg=1.5)\n"  # non-default mass: the rewritten model file
        "w = JsbsimVehicle()\n"
        "for _ in range(10):\n"
        "    v.step(0.001, VehicleCommand(np.array([0, 0, -14.7])), np.zeros(3))\n"
        "    w.step(0.001, VehicleCommand(np.zeros(3), 0.0, False), np.zeros(3))\n"
        "assert v.state().position_m[2] < -4.9\n"
    )
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout == ""
    assert r.stderr == ""


@pytest.mark.parametrize(
    "mass, inertia",
    [(1.0, (0.062, 0.062, 0.125)), (2.3, (0.03, 0.05, 0.07))],
)
def test_mass_properties_reach_jsbsim(mass, inertia):
    """kg -> slug and kg m^2 -> slug ft^2 (1 slug = 14.5939 kg, 1 slug ft^2 = 1.35582 kg m^2), default file and the
    rewritten one."""
    fdm = JsbsimVehicle(mass_kg=mass, inertia_kgm2=inertia).fdm
    assert fdm["inertia/mass-slugs"] * 14.593903 == pytest.approx(mass, rel=1e-6)
    assert SLUG_FT2 == pytest.approx(1.3558179, rel=1e-6)
    for axis, j in zip("xyz", inertia, strict=True):
        assert fdm[f"inertia/i{axis}{axis}-slugs_ft2"] * SLUG_FT2 == pytest.approx(j, rel=1e-6)
    # the planet: g = 9.81 at the surface (GM = g R^2 on a non-rotating sphere)
    assert fdm["accelerations/gravity-ft_sec2"] * FT == pytest.approx(G, abs=1e-4)


@pytest.mark.filterwarnings("ignore::PendingDeprecationWarning")  # JSBSim's binding returns an np.matrix
def test_quaternion_convention_against_jsbsim_attitude_matrix():
    """state().quat_wxyz is Hamilton body FRD -> NED: R(q) equals JSBSim's Tl2b transposed and the ZYX Euler product
    Rz(psi) Ry(theta) Rx(phi); the body rate is the FRD rate of q_dot = q (0, omega) / 2."""
    v = airborne(yaw_rad=0.7, position_m=(0.0, 0.0, -50.0))
    for _ in range(400):  # tumble into a generic attitude
        v.step_body_rates(DT, (1.0, -0.7, 0.5), 0.33, ZERO)
    s0 = v.state()
    R = quat_to_dcm(s0.quat_wxyz)
    tl2b = np.array(v.fdm.get_propagate().get_Tl2b(), dtype=float)  # an np.matrix
    np.testing.assert_allclose(R, tl2b.T, atol=1e-12)
    phi, theta, psi = (v.fdm[f"attitude/{a}-rad"] for a in ("phi", "theta", "psi"))
    assert min(abs(phi), abs(theta)) > 0.1  # really a generic attitude
    e = np.eye(3)
    R_euler = axis_angle_to_dcm(e[2], psi) @ axis_angle_to_dcm(e[1], theta) @ axis_angle_to_dcm(e[0], phi)
    np.testing.assert_allclose(R, R_euler, atol=1e-12)
    assert s0.quat_wxyz[0] >= 0.0 and np.linalg.norm(s0.quat_wxyz) == pytest.approx(1.0, abs=1e-12)
    # kinematics: one more step, q1 ~ q0 (x) exp(omega dt / 2) with omega in body axes
    v.step_body_rates(DT, (1.0, -0.7, 0.5), 0.33, ZERO)
    s1 = v.state()
    w_mid = 0.5 * (s0.omega_rad_s + s1.omega_rad_s)
    dq = np.concatenate([[1.0], 0.5 * DT * w_mid])
    q_pred = quat_multiply(s0.quat_wxyz, dq / np.linalg.norm(dq))
    assert abs(abs(float(np.dot(q_pred, s1.quat_wxyz))) - 1.0) < 1e-9
    # heading: with yaw 90 deg the nose (body x) points east
    s = JsbsimVehicle(yaw_rad=math.pi / 2).state()  # landed: the feet settle to a ~1e-10 rad tilt
    np.testing.assert_allclose(quat_to_dcm(s.quat_wxyz) @ e[0], e[1], atol=1e-8)


def test_position_is_flat_earth_ned_consistent_with_velocity():
    """The NED position (from JSBSim's lat/lon/alt) moves as the NED velocity says: finite differences agree to
    5e-6 relative over a 2 s horizontal sprint.  The mapping is towline.geo's flat earth on JSBSim's sphere of the same
    R; its east scale uses cos(lat0), off by tan(lat) dlat = 1e-6 relative per 5 m north."""
    v = airborne(position_m=(3.0, -4.0, -10.0), drag_N_s_m=0.0)
    start = v.state().position_m
    np.testing.assert_allclose(start, [3.0, -4.0, -10.0], atol=1e-9)
    states = fly(v, VehicleCommand(np.array([3.0, -2.0, -G]), 0.3, True), 2.0)
    p = np.array([s.position_m for s in states])
    vel = np.array([s.velocity_m_s for s in states])
    dp = (p[1:] - p[:-1]) / DT
    v_mid = 0.5 * (vel[1:] + vel[:-1])
    assert np.max(np.abs(dp - v_mid)) < 5e-6 * np.max(np.abs(vel)) + 1e-7
    assert np.linalg.norm(p[-1] - start) > 5.0


# --- the model: forces, torques, rotors ------------------------------------------------------------------------


def test_external_force_pulls_with_f_equals_ma():
    """5 N world-x (LOCAL frame, whatever the heading) on a 1 kg vehicle hovering with thrust = weight and no drag:
    a = 5 m/s^2 along world x; after 1 s, x = 2.5 m.  Tolerance 0.5 %: the attitude loop holds level to 1e-6 rad."""
    for yaw in (0.0, 1.0):
        v = airborne(yaw_rad=yaw, drag_N_s_m=0.0)
        x0 = v.state().position_m
        states = fly(v, VehicleCommand(np.array([0.0, 0.0, -G]), yaw, True), 1.0, ext=np.array([5.0, 0.0, 0.0]))
        a = np.array([s.accel_m_s2 for s in states[5:]])
        np.testing.assert_allclose(a.mean(axis=0), [5.0, 0.0, 0.0], atol=0.01)
        d = states[-1].position_m - x0
        assert d[0] == pytest.approx(2.5, rel=5e-3)
        assert abs(d[1]) < 1e-3 and abs(d[2]) < 1e-3
    # and with a mass of 2 kg the same force gives half the acceleration
    v = airborne(mass_kg=2.0, drag_N_s_m=0.0)
    states = fly(v, VehicleCommand(np.array([0.0, 0.0, -2 * G])), 0.5, ext=np.array([0.0, 5.0, 0.0]))
    assert np.mean([s.accel_m_s2[1] for s in states[5:]]) == pytest.approx(2.5, rel=2e-3)


# PX4 airframe 10016_none_iris: CA_ROTOR<i>_PX, _PY, _KM (positive KM: CCW seen from above)
PX4_IRIS = [(0.1515, 0.245, 0.05), (-0.1515, -0.1875, 0.05), (0.1515, -0.245, -0.05), (-0.1515, 0.1875, -0.05)]


@pytest.mark.parametrize("i", range(4))
def test_each_rotor_pushes_where_px4_says(i):
    """Rotor i alone above hover: the body angular acceleration is r_i x F_i / J plus the drag torque KM T / J_z,
    with r_i at PX4's quad-x position signs and KM's sign (CCW +) -- checked against the Iris CA_ROTOR table."""
    arm, km, dT = 0.225, 0.016, 0.4
    v = airborne(arm_length_m=arm, rotor_km_m=km, drag_N_s_m=0.0, motor_time_constant_s=1e-4)
    hover = G / 4 / 7.5  # normalised output at hover (max 30 N / 4 per rotor)
    u = [hover] * 4
    u[i] += dT / 7.5
    for _ in range(3):  # the motors reach the command (tau = 0.1 ms), then JSBSim integrates the new torque
        v.step_rotors(DT, u, ZERO)
    w0 = v.state().omega_rad_s
    for _ in range(10):
        v.step_rotors(DT, u, ZERO)
    alpha = (v.state().omega_rad_s - w0) / (10 * DT)
    a = arm / math.sqrt(2)
    px, py, kmi = PX4_IRIS[i]
    x, y = math.copysign(a, px), math.copysign(a, py)
    expected = np.array([-y * dT / 0.062, x * dT / 0.062, math.copysign(km, kmi) * dT / 0.125])
    np.testing.assert_allclose(alpha, expected, rtol=1e-3, atol=1e-4)  # measured: 1.02645 / 0.0512 rad/s^2
    assert v.rotor_thrusts_N[i] == pytest.approx(G / 4 + dT, rel=1e-3)


def test_yaw_command_spins_the_ccw_pair_faster():
    """A right (positive) yaw step: PX4's rotors 0 and 1 (CCW, reaction +z) speed up, 2 and 3 slow down, the heading
    follows; the collective (thrust priority over yaw) holds the weight within 1 %."""
    v = airborne()
    fly(v, HOVER, 0.3)
    cmd = VehicleCommand(np.array([0.0, 0.0, -G]), 0.5, True)
    v.step(DT, cmd, ZERO)
    t = []
    for _ in range(30):
        v.step(DT, cmd, ZERO)
        t.append(v.rotor_thrusts_N)
    t = np.mean(t, axis=0)
    assert min(t[0], t[1]) > max(t[2], t[3]) + 0.05
    assert t.sum() == pytest.approx(G, rel=0.01)
    states = fly(v, cmd, 5.0)
    assert yaw_of(states[-1].quat_wxyz) == pytest.approx(0.5, abs=0.01)
    assert abs(states[-1].position_m[2] + 20.0) < 0.01
    # and left: the CW pair
    cmd = VehicleCommand(np.array([0.0, 0.0, -G]), -0.5, True)
    fly(v, cmd, 0.01)
    t = v.rotor_thrusts_N
    assert min(t[2], t[3]) > max(t[0], t[1])


def test_motor_lag_is_first_order():
    """Rotor thrust after a command step: T (1 - exp(-t / tau)), tau = motor_time_constant_s (exact ZOH)."""
    tau = 0.03
    v = airborne(motor_time_constant_s=tau)
    hover = G / 30
    fly(v, HOVER, 0.2)
    t0 = v.rotor_thrusts_N.copy()
    n = 30
    for _ in range(n):
        v.step_rotors(DT, [hover + 0.2] * 4, ZERO)
    got = v.rotor_thrusts_N - t0
    target = (hover + 0.2) * 7.5 - t0
    np.testing.assert_allclose(got, target * (1 - math.exp(-n * DT / tau)), rtol=1e-6)


def test_drag_against_the_wind_is_linear():
    """Level hover in a 5 m/s north wind, drag c = 0.1 N s/m, 1 kg: v(t) = 5 (1 - exp(-c t / m)) (JSBSim's wind,
    our linear drag).  2 %: the vehicle is not exactly level (tilt < 1e-3 rad) and the integrator is AB2."""
    v = airborne(wind_m_s=(5.0, 0.0, 0.0), drag_N_s_m=0.1)
    states = fly(v, HOVER, 5.0)
    assert states[-1].velocity_m_s[0] == pytest.approx(5.0 * (1 - math.exp(-0.5)), rel=0.02)
    assert states[10].accel_m_s2[0] == pytest.approx(0.5, rel=0.02)
    assert abs(states[-1].velocity_m_s[1]) < 1e-6


def test_turbulence_is_seeded_and_scaled():
    """MIL-F-8785C turbulence from JSBSim's atmosphere: same seed -> same run, other seed -> other run.  Scale: below
    1000 ft the vertical gust has sigma_w = 0.1 W20; at 3 m (JSBSim clips the height at 10 ft, L_w = 10 ft) in a
    5 m/s wind its correlation time is L_w / (2 V) = 0.3 s, so 30 s give ~100 independent samples: 10 %."""
    w20 = 10.0

    def run(seed, seconds, z=-3.0, drag=0.0):
        v = JsbsimVehicle(position_m=(0, 0, z), wind_m_s=(5.0, 0.0, 0.0), turbulence_w20_m_s=w20, seed=seed,
                          drag_N_s_m=drag)  # fmt: skip
        turb, acc = [], []
        for _ in range(round(seconds / DT)):
            v.step(DT, HOVER, ZERO)
            turb.append(v.fdm["atmosphere/turb-down-fps"] * FT)
            acc.append(v.state().accel_m_s2[2])
        return np.array(turb), np.array(acc)

    a, _ = run(1, 0.5)
    b, _ = run(1, 0.5)
    c, _ = run(2, 0.5)
    np.testing.assert_array_equal(a, b)
    assert np.max(np.abs(a - c)) > 1e-3
    w, acc = run(3, 30.0)
    assert np.std(w) == pytest.approx(0.1 * w20, rel=0.10)
    assert np.std(acc) < 1e-6  # no drag: the gusts do not reach the vehicle
    # with drag they do: the vertical gust's drag c w / m is what the vehicle feels, open loop in z
    _, acc = run(3, 2.0, drag=0.3)
    assert np.std(acc) > 0.3 * 0.1 * w20 * 0.2


# --- the ground --------------------------------------------------------------------------------------------------


def test_sits_still_on_the_ground_and_takes_off():
    """Motors off on the ground for 5 s: no drift > 1 cm (measured: micrometres) and landed.  Thrust 0.8 m g: still
    landed.  Thrust 1.3 m g: it lifts off, z(t) ~ -0.3 g (t - t0)^2 / 2 after the ~motor-lag delay."""
    v = JsbsimVehicle(position_m=(1.0, 2.0, 0.0), yaw_rad=0.4)
    s0 = v.state()
    assert s0.landed
    assert s0.position_m[2] == pytest.approx(-GEAR_HEIGHT_M, abs=2e-3)  # the CoG above the feet
    off = VehicleCommand(np.zeros(3), 0.4, False)
    states = fly(v, off, 5.0)
    drift = max(np.linalg.norm(s.position_m - s0.position_m) for s in states)
    assert drift < 0.01
    assert all(s.landed for s in states)
    states = fly(v, VehicleCommand(np.array([0.0, 0.0, -0.8 * G]), 0.4, True), 2.0)
    assert np.linalg.norm(states[-1].position_m - s0.position_m) < 0.01
    assert states[-1].landed
    states = fly(v, VehicleCommand(np.array([0.0, 0.0, -1.3 * G]), 0.4, True), 2.0)
    assert not states[-1].landed
    rise = s0.position_m[2] - states[-1].position_m[2]
    assert 0.5 * 0.3 * G * 1.9**2 < rise < 0.5 * 0.3 * G * 2.0**2 + 0.01
    assert np.linalg.norm(states[-1].position_m[:2] - s0.position_m[:2]) < 0.01


# --- the inner loops -----------------------------------------------------------------------------------------------


def test_hover_holds_altitude_for_10_s():
    """Command m g up: the altitude stays within 5 mm for 10 s and the position within 1 mm horizontally.  The only
    modelled mismatch is JSBSim's inverse-square gravity, 9.81 (1 - 2 h / R) at h = 20 m: 6e-5 m/s^2, 3 mm in 10 s."""
    v = airborne()
    z0 = v.state().position_m
    states = fly(v, HOVER, 10.0)
    p = np.array([s.position_m for s in states])
    assert np.max(np.abs(p[:, 2] - z0[2])) < 0.005
    assert np.max(np.abs(p[:, :2] - z0[:2])) < 0.001
    assert abs(roll_of(states[-1].quat_wxyz)) < 1e-6


def _step_response(v, axis, amplitude, seconds=1.0):
    fly(v, HOVER, 0.2)
    f = np.array([0.0, 0.0, -G])
    f[axis] += amplitude
    a = thrust_accel(fly(v, VehicleCommand(f, 0.0, True), seconds))
    y = (a[:, axis] - (-G if axis == 2 else 0.0)) / amplitude
    t = np.arange(1, len(y) + 1) * DT
    return t, y, a


def test_vertical_force_step():
    """Vertical: the thrust goes straight through the motor lag, so the rise (10-90 %) is 2.2 tau (+ 1 ms: JSBSim
    applies a force from the step after it is set) and the steady state is exact (0.1 %)."""
    tau = 0.02
    t, y, _ = _step_response(airborne(drag_N_s_m=0.0), 2, -3.0)
    t10, t90 = t[np.argmax(y >= 0.1)], t[np.argmax(y >= 0.9)]
    assert t90 - t10 == pytest.approx(2.2 * tau, abs=0.003)
    assert np.max(y) < 1.01
    assert np.mean(y[-200:]) == pytest.approx(1.0, abs=1e-3)


def test_horizontal_force_step():
    """Horizontal 2 m/s^2 step: rise (10-90 %) ~0.35 / f_bw for the ~3.7 Hz attitude bandwidth (95 ms; the loop is
    only roughly first-order, so +-30 %), overshoot < 10 %, steady state within 0.2 % after 0.6 s, and the vertical
    component within 0.1 m/s^2 meanwhile (thrust projected on the current axis)."""
    t, y, a = _step_response(airborne(drag_N_s_m=0.0), 0, 2.0)
    t10, t90 = t[np.argmax(y >= 0.1)], t[np.argmax(y >= 0.9)]
    assert 0.35 / 3.7 * 0.7 < t90 - t10 < 0.35 / 3.7 * 1.3
    assert np.max(y) < 1.10
    assert np.all(np.abs(y[600:] - 1.0) < 2e-3)
    assert np.max(np.abs(a[:, 2] + G)) < 0.1
    assert np.max(np.abs(a[:, 1])) < 0.01


def _bandwidth(kind):
    """-3 dB frequency (Hz) of one loop from sine responses on the real model (small signals, linear range)."""
    prev = None
    for f in (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 12.0):
        v = airborne(drag_N_s_m=0.0)
        w = 2 * math.pi * f
        n = round((2.0 + 4.0) / f / DT)  # 2 periods to settle, 4 to fit
        t = (np.arange(n) + 0.5) * DT
        u = np.sin(w * t)
        y = np.empty(n)
        for k in range(n):
            if kind == "rate":
                v.step_body_rates(DT, (0.2 * u[k], 0.0, 0.0), G / 30, ZERO)
                y[k] = v.state().omega_rad_s[0] / 0.2
            elif kind == "attitude":
                r = math.radians(3.0) * u[k]
                q = np.array([math.cos(r / 2), math.sin(r / 2), 0.0, 0.0])
                v.step(DT, VehicleCommand(np.zeros(3), 0.0, True, q, G / math.cos(r) / 30), ZERO)
                y[k] = roll_of(v.state().quat_wxyz) / math.radians(3.0)
            elif kind == "accel_xy":
                v.step(DT, VehicleCommand(np.array([0.5 * u[k], 0.0, -G]), 0.0, True), ZERO)
                y[k] = v.state().accel_m_s2[0] / 0.5
            else:
                v.step(DT, VehicleCommand(np.array([0.0, 0.0, -G - 0.5 * u[k]]), 0.0, True), ZERO)
                y[k] = -v.state().accel_m_s2[2] / 0.5
        sel = t > 2.0 / f
        g = abs(sine_gain(t[sel], u[sel], y[sel], w))
        if prev is not None and prev[1] >= 1 / math.sqrt(2) > g:
            return prev[0] + (f - prev[0]) * (prev[1] - 1 / math.sqrt(2)) / (prev[1] - g)
        prev = (f, g)
    raise AssertionError(f"{kind}: no -3 dB crossing below 12 Hz")


def test_inner_loop_bandwidths():
    """Measured -3 dB bandwidths match the module's statement: rate ~5.7 Hz, attitude ~3.7 Hz, horizontal
    acceleration = attitude, vertical acceleration = the motor lag 1 / (2 pi tau) = 7.96 Hz (an independent answer).
    The rate loop's linear model Kp / ((tau s + 1)(s + Kp)) (poles 50 and 60 rad/s) has its -3 dB at 5.6 Hz."""
    bw = {k: _bandwidth(k) for k in ("rate", "attitude", "accel_xy", "accel_z")}
    assert 5.0 < bw["rate"] < 6.5, bw
    assert 3.2 < bw["attitude"] < 4.2, bw
    assert bw["accel_xy"] == pytest.approx(bw["attitude"], rel=0.05), bw
    assert bw["accel_z"] == pytest.approx(1 / (2 * math.pi * 0.02), rel=0.05), bw


def test_attitude_target_mode():
    """SET_ATTITUDE_TARGET: attitude held (0.1 deg) and the collective = thrust_fraction * max thrust."""
    v = airborne(drag_N_s_m=0.0)
    roll = math.radians(10.0)
    q = np.array([math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0])
    cmd = VehicleCommand(np.zeros(3), 0.0, True, q, 0.35)
    states = fly(v, cmd, 2.0)
    assert roll_of(states[-1].quat_wxyz) == pytest.approx(roll, abs=math.radians(0.1))
    assert v.rotor_thrusts_N.sum() == pytest.approx(0.35 * 30.0, rel=1e-3)
    a = thrust_accel(states[-100:]).mean(axis=0)
    np.testing.assert_allclose(a, 10.5 * np.array([0.0, math.sin(roll), -math.cos(roll)]), atol=0.01)  # -T R e3


def test_thrust_and_tilt_limits():
    """A 100 N up command gives at most 30 N (7.5 N per rotor): a = 30/m - g.  A force 59 deg from the vertical is
    flown at the 45 deg tilt limit with limit_force's force (the attitude loop overshoots < 3 deg on the way)."""
    v = airborne(drag_N_s_m=0.0)
    states = fly(v, VehicleCommand(np.array([0.0, 0.0, -100.0])), 0.5)
    assert np.all(v.rotor_thrusts_N <= 7.5 + 1e-12)
    assert thrust_accel(states[-50:])[:, 2].mean() == pytest.approx(-30.0, rel=1e-3)
    v = airborne(drag_N_s_m=0.0)
    f = np.array([20.0, 0.0, -12.0])
    states = fly(v, VehicleCommand(f), 1.5)
    tilt = [math.degrees(math.acos(quat_to_dcm(s.quat_wxyz)[2, 2])) for s in states]
    assert max(tilt) < 48.0
    assert tilt[-1] == pytest.approx(45.0, abs=0.05)
    expected = limit_force(f, 30.0, math.radians(45))
    np.testing.assert_allclose(thrust_accel(states[-100:]).mean(axis=0), expected, atol=0.01)


def test_saturation_keeps_thrust_and_attitude_before_yaw():
    """A 1.5 rad yaw step saturates the (weak: Izz = 0.125, km = 0.016 m) yaw authority; hover thrust and level
    attitude are kept -- yaw has the lowest priority -- so the altitude moves < 1 cm while the heading turns at the
    45 deg/s yaw-rate limit and settles without overshooting past 0.05 rad."""
    v = airborne()
    z0 = v.state().position_m[2]
    states = fly(v, VehicleCommand(np.array([0.0, 0.0, -G]), 1.5, True), 4.0)
    z = np.array([s.position_m[2] for s in states])
    assert np.max(np.abs(z - z0)) < 0.01
    tilt = [math.degrees(math.acos(min(1.0, quat_to_dcm(s.quat_wxyz)[2, 2]))) for s in states]
    assert max(tilt) < 0.5
    yaw = np.array([yaw_of(s.quat_wxyz) for s in states])
    assert np.max(np.abs(np.diff(yaw))) / DT < math.radians(45.0) * 1.05
    assert np.max(yaw) < 1.55
    assert yaw[-1] == pytest.approx(1.5, abs=0.01)


def _delayed(history, k, lag_steps, axis_slice):
    return history[max(k - lag_steps, 0)][axis_slice]


def test_matches_point_vehicle_at_low_frequency():
    """Same command sequence (0.2 Hz horizontal, 0.1 Hz vertical, 0.5 m/s^2, 10 s, > 10 m travelled), no drag.

    At low frequency the cascade is a pure delay: 1 / K_att = 71 ms horizontally (attitude P loop; the faster rate
    loop enters only at second order) and tau_motor + one JSBSim step = 21 ms vertically.  So (1) a PointVehicle fed
    the command delayed by those amounts follows the same trajectory within 2 cm, and (2) the undelayed PointVehicle
    differs by at most delay x velocity (+ 2 cm for the second-order terms)."""
    kw = dict(position_m=(0.0, 0.0, -20.0))
    j = JsbsimVehicle(drag_N_s_m=0.0, **kw)
    p_same = PointVehicle(1.0, 30.0, math.radians(45), np.array(kw["position_m"]))
    p_lag = PointVehicle(1.0, 30.0, math.radians(45), np.array(kw["position_m"]))
    lag_xy, lag_z = round(1 / 14.0 / DT), round(0.021 / DT)
    w1, w2 = 2 * math.pi * 0.2, 2 * math.pi * 0.1
    forces = []
    err_lag = 0.0
    for k in range(10_000):
        t = k * DT
        forces.append(np.array([0.5 * (1 - math.cos(w1 * t)), 0.5 * math.sin(w1 * t), -G - 0.5 * math.sin(w2 * t)]))
        c = VehicleCommand(forces[-1], 0.0, True)
        j.step(DT, c, ZERO)
        p_same.step(DT, c, ZERO)
        f_lag = np.concatenate([_delayed(forces, k, lag_xy, slice(0, 2)), _delayed(forces, k, lag_z, slice(2, 3))])
        p_lag.step(DT, VehicleCommand(f_lag, 0.0, True), ZERO)
        sj, sp = j.state(), p_same.state()
        err_lag = max(err_lag, float(np.linalg.norm(sj.position_m - p_lag.state().position_m)))
        d = np.abs(sj.position_m - sp.position_m)
        bound = np.abs(sp.velocity_m_s) * np.array([lag_xy, lag_xy, lag_z]) * DT * 1.1 + 0.02
        assert np.all(d <= bound), (t, d, bound)
    assert np.linalg.norm(p_same.state().position_m - np.array(kw["position_m"])) > 10.0
    assert err_lag < 0.02


def test_step_takes_multiples_of_the_jsbsim_step():
    v = airborne(dt_s=0.0005)
    v.step(0.004, HOVER, ZERO)
    assert v.time_s == pytest.approx(0.004, abs=1e-9)
    with pytest.raises(ValueError):
        v.step(0.0007, HOVER, ZERO)
    with pytest.raises(ValueError):
        JsbsimVehicle(mass_kg=-1.0)


def test_inner_loop_gains_are_settings():
    """PX4's default MC_ROLL_P 6.5: a lower bandwidth, so a slower horizontal step (the gains reach the kernel)."""
    fast = _step_response(airborne(drag_N_s_m=0.0), 0, 1.0)[1]
    slow = _step_response(airborne(drag_N_s_m=0.0, gains=InnerLoopGains(attitude_p=(6.5, 6.5, 2.8))), 0, 1.0)[1]
    assert np.argmax(slow >= 0.9) > 1.3 * np.argmax(fast >= 0.9)
    assert LBF == pytest.approx(4.4482216, rel=1e-7)
