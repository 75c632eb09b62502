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
from types import SimpleNamespace

import numpy as np
from numba import njit
from numpy.typing import NDArray

from agents.laws.towing import mat_vec3  # the compiled 3x3 matrix-vector product the cable law's kernels use
from towline.measurement import PayloadMeasurement
from towline.payload import GRAVITY_M_S2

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
    _state: Array | None = None  # the filters' state (``_estimate``'s S), from the first measurement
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

    def warm_up(self) -> None:
        """Build (or load from numba's cache) the kernel for the stream's read-only sample arrays before the
        vehicle is flown: a first compile takes seconds and must not stall the control loop. The state is
        left as it was."""
        ro = np.zeros(3)
        ro.flags.writeable = False
        q = np.array([1.0, 0.0, 0.0, 0.0])
        q.flags.writeable = False
        sample = SimpleNamespace(time_usec=0, quat_wxyz=q, velocity_body_m_s=ro, position_m=ro, omega_rad_s=ro,
                                 gyro_rad_s=ro, accel_m_s2=ro)  # fmt: skip
        saved, self._state = self._state, None
        self.measurement(sample, sample)
        self._state = saved

    def measurement(self, odom, imu) -> PayloadMeasurement | None:
        """The payload state at the latest IMU sample's time, or None without a recent pose.

        ``odom``: position_m (NED), quat_wxyz, velocity_body_m_s, omega_rad_s, time_usec;
        ``imu``: accel_m_s2 (specific force, FRD), gyro_rad_s, time_usec (stream clock).
        The arithmetic is one compiled kernel (``_estimate``): as numpy calls on 3- and 4-vectors it was a
        sixth of an agent's CPU, most of it per-call overhead (tests/test_estimation.py checks the two agree)."""
        if odom is None:
            return None
        if self._state is None:
            self._state = np.zeros(_STATE_LEN)
        has_imu = imu is not None
        out = np.empty(_OUT_LEN)
        ok = _estimate(
            odom.time_usec * 1e-6, np.asarray(odom.quat_wxyz, dtype=float),
            np.asarray(odom.velocity_body_m_s, dtype=float), np.asarray(odom.position_m, dtype=float),
            np.asarray(odom.omega_rad_s, dtype=float), has_imu, imu.time_usec * 1e-6 if has_imu else 0.0,
            np.asarray(imu.gyro_rad_s, dtype=float) if has_imu else _ZERO3,
            np.asarray(imu.accel_m_s2, dtype=float) if has_imu else _ZERO3, float(self.gravity_m_s2),
            float(self.attitude_tau_s), float(self.translation_tau_s), float(self.max_pose_age_s), self._state, out,
        )  # fmt: skip
        if not ok:
            return None
        return PayloadMeasurement(
            t_s=float(out[0]),
            sigma=out[1:4],
            R=out[4:13].reshape(3, 3),
            omega_rad_s=out[13:16],
            position_m=out[16:19],
            velocity_m_s=out[19:22],
            omega_dot_rad_s2=None if self._omega_dot is None else self._omega_dot.copy(),
            accel_m_s2=out[22:25],
        )


# _estimate's state vector: the sign-continuous quaternion's last value, the attitude filter's quaternion and the
# stream times it stands for, the translation filter's position, velocity and times; each block with a flag
# "set" (the original's None)
_QP, _QP_SET = 0, 4
_QF, _QF_T, _QF_ODOM_T, _QF_SET = 5, 9, 10, 11
_RF, _VF, _F_T, _F_ODOM_T, _F_SET = 12, 15, 18, 19, 20
_STATE_LEN = 21
_OUT_LEN = 25  # t, sigma (3), R (9, row-major), omega (3), r (3), v (3), a (3)
_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False  # as the stream's sample arrays are: the same compiled kernel


@njit(cache=True)
def qmul(p, q):
    """``towline.attitude.quat_multiply`` for one pair, compiled."""
    return np.array([
        p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3],
        p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2],
        p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1],
        p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0],
    ])  # fmt: skip


@njit(cache=True)
def qexp(phi):
    """``towline.attitude.quat_exp``, compiled (the same small-angle series)."""
    th = math.sqrt(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2])
    k = 0.5 - th * th / 48.0 if th < 1e-4 else math.sin(0.5 * th) / th
    return np.array([math.cos(0.5 * th), k * phi[0], k * phi[1], k * phi[2]])


@njit(cache=True)
def qlog(q):
    """``towline.attitude.quat_log``, compiled (the short way round, the same series)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    k = 2.0 / w * (1.0 + s * s / (3.0 * w * w)) if s < 1e-8 else 2.0 * math.atan2(s, w) / s
    return np.array([k * x, k * y, k * z])


@njit(cache=True)
def qdcm(q):
    """``towline.attitude.quat_to_dcm`` for one quaternion, compiled."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


@njit(cache=True)
def _estimate(t_o, q_in, v_body, r_o, w_odom, has_imu, t_imu, gyro, accel, g, att_tau, trans_tau, max_age, S, out):
    """One ``PayloadEstimator.measurement`` (the module docstring's propagation and filters) into ``out``; False
    when the pose is older than ``max_age`` (nothing written, the state untouched).

    Inputs (SI, stream clock in s): the pose's ``t_o``, ``q_in`` (4,) wxyz body FRD -> world NED (any norm),
    ``v_body`` (3,) body FRD, ``r_o`` (3,) world NED, ``w_odom`` (3,) body rate; the IMU's ``t_imu``, ``gyro``
    (3,) body FRD rad/s, ``accel`` (3,) specific force body FRD m/s^2 (ignored unless ``has_imu``); ``S``
    (_STATE_LEN,) the filters' state, updated in place. ``out`` (_OUT_LEN,): t, sigma (3), R (9, row-major,
    FRD -> NED), omega (3, body), r (3, NED), v (3, NED), a (3, NED, gravity included)."""
    t = t_imu if has_imu and t_imu > t_o else t_o
    dt = t - t_o
    if dt > max_age:
        return False
    qn = math.sqrt(q_in[0] * q_in[0] + q_in[1] * q_in[1] + q_in[2] * q_in[2] + q_in[3] * q_in[3])
    q_o = q_in / qn
    v_o = mat_vec3(qdcm(q_o), v_body)
    if has_imu:
        q = qmul(q_o, qexp(gyro * dt))  # R = R_o exp(hat(gyro) dt)
        a = mat_vec3(qdcm(q), accel)  # the specific force is measured now: rotated with the attitude now
        a[2] += g
        omega = gyro.copy()
        if att_tau > 0.0:  # the attitude filter: the gyro between calls, each new pose blended in
            if S[_QF_SET] == 0.0 or t < S[_QF_T] or t - S[_QF_T] > max_age:
                S[_QF : _QF + 4] = q
                S[_QF_T], S[_QF_ODOM_T], S[_QF_SET] = t, t_o, 1.0
            else:
                q_f = qmul(S[_QF : _QF + 4], qexp(gyro * (t - S[_QF_T])))
                S[_QF_T] = t
                if t_o > S[_QF_ODOM_T]:
                    k = 1.0 - math.exp(-(t_o - S[_QF_ODOM_T]) / att_tau)
                    conj = np.array([q_f[0], -q_f[1], -q_f[2], -q_f[3]])
                    q_f = qmul(q_f, qexp(k * qlog(qmul(conj, q))))  # along q_f^-1 q, body axes
                    S[_QF_ODOM_T] = t_o
                q = q_f / math.sqrt(q_f[0] * q_f[0] + q_f[1] * q_f[1] + q_f[2] * q_f[2] + q_f[3] * q_f[3])
                S[_QF : _QF + 4] = q
    else:
        a = np.zeros(3)
        q = q_o
        omega = w_odom.copy()
    # continuous_quat: the sign on the hemisphere of the last one
    if S[_QP_SET] == 0.0:
        if q[0] < 0.0:
            q = -q
    elif q[0] * S[_QP] + q[1] * S[_QP + 1] + q[2] * S[_QP + 2] + q[3] * S[_QP + 3] < 0.0:
        q = -q
    S[_QP : _QP + 4] = q
    S[_QP_SET] = 1.0
    r = r_o + v_o * dt + 0.5 * a * dt * dt
    v = v_o + a * dt
    if trans_tau > 0.0:  # the translation filter: the IMU's acceleration between calls, each new pose blended in
        if S[_F_SET] == 0.0 or t < S[_F_T] or t - S[_F_T] > max_age:
            S[_RF : _RF + 3] = r
            S[_VF : _VF + 3] = v
            S[_F_T], S[_F_ODOM_T], S[_F_SET] = t, t_o, 1.0
        else:
            h = t - S[_F_T]
            r_f = S[_RF : _RF + 3] + S[_VF : _VF + 3] * h + 0.5 * a * h * h
            v_f = S[_VF : _VF + 3] + a * h
            S[_F_T] = t
            if t_o > S[_F_ODOM_T]:  # a new pose, weighted by the time it stands for
                k = 1.0 - math.exp(-(t_o - S[_F_ODOM_T]) / trans_tau)
                r_f = r_f + k * (r - r_f)
                v_f = v_f + k * (v - v_f)
                S[_F_ODOM_T] = t_o
            S[_RF : _RF + 3] = r_f
            S[_VF : _VF + 3] = v_f
            r, v = r_f, v_f
    out[0] = t
    out[1:4] = q[1:] / (1.0 + q[0])  # quat_to_mrp
    out[4:13] = qdcm(q).ravel()
    out[13:16] = omega
    out[16:19] = r
    out[19:22] = v
    out[22:25] = a
    return True
