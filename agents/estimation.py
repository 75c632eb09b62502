"""Payload state for the laws, from the broadcast payload-IMU stream (agents side).

The stream carries ODOMETRY (~50 Hz: pose in the shared NED frame, twist in body axes,
RTK-grade, ~20 ms old on arrival) and HIGHRES_IMU (~250 Hz: specific force and body
rate, ~2 ms old).  The estimate at the control instant is the latest pose propagated
to the latest IMU sample with the IMU:

    R = R_odom exp(hat(gyro) dt),  v = R_odom v_body + a dt,  r = r_odom + v_odom dt + a dt^2 / 2,

with ``a = R f + g e3`` the coordinate acceleration from the specific force ``f``, and
``dt`` the age of the pose in stream time.  Angular acceleration (chapters 2-3) comes
from the gyro by filtered differentiation (first-order, ``derivative_tau_s``).
Latency: what remains is the IMU's own latency (~2 ms) plus the control period; the
pose's ~20 ms are propagated away.  The MRPs follow a sign-continuous quaternion
(``towline.measurement.continuous_quat``), as in the study.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from towline.attitude import quat_exp, quat_multiply, quat_to_dcm, quat_to_mrp
from towline.measurement import PayloadMeasurement, continuous_quat
from towline.payload import E3, GRAVITY_M_S2

Array = NDArray[np.float64]


@dataclass
class PayloadEstimator:
    gravity_m_s2: float = GRAVITY_M_S2
    derivative_tau_s: float = 0.02
    max_pose_age_s: float = 0.5  # older than this: no estimate (the stream is lost)
    _q_prev: Array | None = None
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
            a = R_o @ np.asarray(imu.accel_m_s2, dtype=float) + self.gravity_m_s2 * E3
            q = quat_multiply(q_o, quat_exp(gyro * dt))  # R = R_o exp(hat(gyro) dt), in quaternions
            omega = gyro
        else:
            a = np.zeros(3)
            q, omega = q_o, np.asarray(odom.omega_rad_s, dtype=float)
        q = continuous_quat(q, self._q_prev)
        self._q_prev = q
        return PayloadMeasurement(
            t_s=t,
            sigma=quat_to_mrp(q),
            R=quat_to_dcm(q),
            omega_rad_s=omega,
            position_m=r_o + v_o * dt + 0.5 * a * dt * dt,
            velocity_m_s=v_o + a * dt,
            omega_dot_rad_s2=None if self._omega_dot is None else self._omega_dot.copy(),
            accel_m_s2=a,
        )
