"""Payload state for the laws, from the broadcast payload-IMU stream (agents side).

The stream carries ODOMETRY (~50 Hz: pose in the shared NED frame, twist in body axes,
RTK-grade, ~20 ms old on arrival) and HIGHRES_IMU (~250 Hz: specific force and body
rate, ~2 ms old).  The estimate at the control instant is the latest pose propagated
to the latest IMU sample with the IMU:

    R = R_odom exp(hat(gyro) dt),  v = R_odom v_body + a dt,  r = r_odom + v_odom dt + a dt^2 / 2,

with ``a = R f + g e3`` the coordinate acceleration from the specific force ``f``, and
``dt`` the age of the pose in stream time.  Angular acceleration (chapters 2-3) comes
from the gyro by filtered differentiation (first-order, ``derivative_tau_s``).
Attitude and translation are then smoothed by complementary filters (``attitude_tau_s``,
``translation_tau_s``, 0.1 s): each integrates the gyro / the IMU's acceleration between
control instants and blends each new pose in with weight ``1 - exp(-dt_pose / tau)``, so the
pose's white noise reaches the laws ~3x smaller (sqrt(k / (2 - k)) at 50 Hz) without lag on
what the IMU sees; an accelerometer bias b leaves b tau in the velocity, a gyro bias w_b
leaves w_b tau in the attitude.  Latency: what remains is the IMU's own latency (~2 ms) plus
the control period; the pose's ~20 ms are propagated away.  The MRPs follow a sign-continuous
quaternion (``towline.measurement.continuous_quat``), as in the study.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from towline.attitude import quat_exp, quat_log, quat_multiply, quat_to_dcm, quat_to_mrp
from towline.measurement import PayloadMeasurement, continuous_quat
from towline.payload import E3, GRAVITY_M_S2

Array = NDArray[np.float64]


@dataclass
class PayloadEstimator:
    gravity_m_s2: float = GRAVITY_M_S2
    derivative_tau_s: float = 0.02
    max_pose_age_s: float = 0.5  # older than this: no estimate (the stream is lost)
    # translation: a complementary filter, the IMU's acceleration integrated between poses and each new
    # pose blended in with this time constant (0: the latest pose alone, propagated).  The followers'
    # observers integrate the measured velocity (Gamma_e ~ 9 on nu_hat - nu), so white pose noise becomes
    # a random walk of their estimates that only the leaders' share of the gain pulls back
    translation_tau_s: float = 0.1
    # attitude: the same with the gyro integrated between control instants (0: the latest pose alone)
    attitude_tau_s: float = 0.1
    _q_prev: Array | None = None
    _q_f: Array | None = None
    _t_qf: float | None = None
    _odom_tq: float | None = None
    _r_f: Array | None = None
    _v_f: Array | None = None
    _t_f: float | None = None
    _odom_t: float | None = None
    _gyro_prev: Array | None = None
    _t_gyro_prev: float | None = None
    _omega_dot: Array | None = None

    def update_imu_derivative(self, t_s: float, gyro: Array) -> None:
        """Feed every IMU sample (stream time ``t_s``): the filtered angular acceleration."""
        if self._gyro_prev is not None and t_s > self._t_gyro_prev:
            dt = t_s - self._t_gyro_prev
            raw = (gyro - self._gyro_prev) / dt
            a = dt / (self.derivative_tau_s + dt)
            self._omega_dot = raw if self._omega_dot is None else self._omega_dot + a * (raw - self._omega_dot)
        self._gyro_prev, self._t_gyro_prev = np.array(gyro, dtype=float), t_s
        if self._omega_dot is None:
            self._omega_dot = np.zeros(3)

    def _filter_translation(self, t: float, t_o: float, r: Array, v: Array, a: Array) -> tuple[Array, Array]:
        """Position and velocity at ``t``: the filter's own, propagated with the IMU acceleration ``a`` since
        its last call, pulled toward the propagated pose (``r``, ``v``) when a new pose (``t_o``) arrived."""
        tau = self.translation_tau_s
        if tau <= 0.0:
            return r, v
        if self._t_f is None or t < self._t_f or t - self._t_f > self.max_pose_age_s:
            self._r_f, self._v_f, self._t_f, self._odom_t = r.copy(), v.copy(), t, t_o
            return r, v
        h = t - self._t_f
        self._r_f = self._r_f + self._v_f * h + 0.5 * a * h * h
        self._v_f = self._v_f + a * h
        self._t_f = t
        if t_o > self._odom_t:  # a new pose: blend it in, weighted by the time it stands for
            k = 1.0 - math.exp(-(t_o - self._odom_t) / tau)
            self._r_f = self._r_f + k * (r - self._r_f)
            self._v_f = self._v_f + k * (v - self._v_f)
            self._odom_t = t_o
        return self._r_f.copy(), self._v_f.copy()

    def _filter_attitude(self, t: float, t_o: float, q: Array, gyro: Array) -> Array:
        """The attitude at ``t``: the filter's own, turned by the gyro since its last call, pulled toward the
        propagated pose ``q`` (along the rotation between them) when a new pose (``t_o``) arrived."""
        tau = self.attitude_tau_s
        if tau <= 0.0:
            return q
        if self._t_qf is None or t < self._t_qf or t - self._t_qf > self.max_pose_age_s:
            self._q_f, self._t_qf, self._odom_tq = q.copy(), t, t_o
            return q
        q_f = quat_multiply(self._q_f, quat_exp(gyro * (t - self._t_qf)))
        self._t_qf = t
        if t_o > self._odom_tq:
            k = 1.0 - math.exp(-(t_o - self._odom_tq) / tau)
            q_err = quat_multiply(q_f * np.array([1.0, -1.0, -1.0, -1.0]), q)  # q_f^-1 q, body axes
            q_f = quat_multiply(q_f, quat_exp(k * quat_log(q_err)))
            self._odom_tq = t_o
        self._q_f = q_f / np.linalg.norm(q_f)
        return self._q_f.copy()

    def measurement(self, odom, imu) -> PayloadMeasurement | None:
        """The payload state at the latest IMU sample's time, or None without a recent pose.

        ``odom``: position_m (NED), quat_wxyz, velocity_body_m_s, omega_rad_s, time_usec;
        ``imu``: accel_m_s2 (specific force, FRD), gyro_rad_s, time_usec (stream clock)."""
        if odom is None:
            return None
        t_o = odom.time_usec * 1e-6
        t = t_o if imu is None else max(t_o, imu.time_usec * 1e-6)
        dt = t - t_o
        if dt > self.max_pose_age_s:
            return None
        q_o = np.asarray(odom.quat_wxyz, dtype=float)
        q_o = q_o / np.linalg.norm(q_o)
        R_o = quat_to_dcm(q_o)
        v_o = R_o @ np.asarray(odom.velocity_body_m_s, dtype=float)
        r_o = np.asarray(odom.position_m, dtype=float)
        if imu is not None:
            gyro = np.asarray(imu.gyro_rad_s, dtype=float)
            q = quat_multiply(q_o, quat_exp(gyro * dt))  # R = R_o exp(hat(gyro) dt), in quaternions
            # the specific force is measured now: rotate it with the attitude now, not the pose's
            a = quat_to_dcm(q) @ np.asarray(imu.accel_m_s2, dtype=float) + self.gravity_m_s2 * E3
            omega = gyro
        else:
            a = np.zeros(3)
            q, omega = q_o, np.asarray(odom.omega_rad_s, dtype=float)
        if imu is not None:
            q = self._filter_attitude(t, t_o, q, gyro)
        q = continuous_quat(q, self._q_prev)
        self._q_prev = q
        r = r_o + v_o * dt + 0.5 * a * dt * dt
        v = v_o + a * dt
        r, v = self._filter_translation(t, t_o, r, v, a)
        return PayloadMeasurement(
            t_s=t,
            sigma=quat_to_mrp(q),
            R=quat_to_dcm(q),
            omega_rad_s=omega,
            position_m=r,
            velocity_m_s=v,
            omega_dot_rad_s2=None if self._omega_dot is None else self._omega_dot.copy(),
            accel_m_s2=a,
        )
