"""The agents' payload estimator (agents.estimation) on a synthetic stream: an analytic payload motion
sampled as the payload node samples it (ODOMETRY at 50 Hz with 20 ms latency, HIGHRES_IMU at 250 Hz),
read at the agents' 100 Hz."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from agents.estimation import PayloadEstimator
from towline.attitude import (
    antisym_vee,
    axis_angle_to_dcm,
    dcm_to_quat,
    quat_exp,
    quat_log,
    quat_multiply,
    quat_to_dcm,
    quat_to_mrp,
    so3_exp,
)
from towline.measurement import continuous_quat

G = 9.81
A0 = np.array([0.4, -0.2, 0.1])  # constant world acceleration (gravity excluded), m/s^2
V0 = np.array([0.3, 0.2, -0.1])
W = np.array([0.0, 0.0, 0.2])  # constant body rate about down, rad/s


def truth(t):
    R = axis_angle_to_dcm(np.array([0.0, 0.0, 1.0]), W[2] * t)
    return R, V0 * t + 0.5 * A0 * t * t + np.array([0.0, 0.0, -5.0]), V0 + A0 * t


def run(est: PayloadEstimator, noise_m: float, seconds: float = 20.0, seed: int = 0, noise_rad: float = 0.0):
    rng = np.random.default_rng(seed)
    odom = imu = None
    errs_r, errs_v, errs_a = [], [], []
    for k in range(int(seconds * 1000)):
        t = k * 1e-3
        if k % 4 == 0:  # IMU at 250 Hz, the truth at t
            R, _, _ = truth(t)
            f = R.T @ (A0 - G * np.array([0.0, 0.0, 1.0]))
            imu = SimpleNamespace(time_usec=int(round(t * 1e6)), accel_m_s2=f, gyro_rad_s=W)
        if k % 20 == 0 and t >= 0.02:  # ODOMETRY at 50 Hz, 20 ms old on arrival
            to = t - 0.02
            R, r, v = truth(to)
            Rn = R @ so3_exp(rng.normal(0.0, noise_rad, 3))
            odom = SimpleNamespace(time_usec=int(round(to * 1e6)), quat_wxyz=dcm_to_quat(Rn),
                                   position_m=r + rng.normal(0.0, noise_m, 3),
                                   velocity_body_m_s=R.T @ (v + rng.normal(0.0, noise_m, 3)),
                                   omega_rad_s=W)  # fmt: skip
        if k % 10 == 0 and odom is not None:  # the agent's 100 Hz tick
            m = est.measurement(odom, imu)
            R, r, v = truth(m.t_s)
            assert abs(m.t_s - imu.time_usec * 1e-6) < 1e-9  # the estimate is for the latest IMU sample
            errs_a.append(antisym_vee(R.T @ m.R))
            errs_r.append(m.position_m - r)
            errs_v.append(m.velocity_m_s - v)
    # position, velocity and attitude errors (rotation vector of R_true^T R), after a 0.5 s settling-in
    return np.array(errs_r[50:]), np.array(errs_v[50:]), np.array(errs_a[50:])


def test_noise_free_motion_is_reproduced_exactly_with_and_without_the_filter():
    """Constant acceleration and body rate: pose propagation and the filter are exact (the IMU's
    acceleration is exact), whatever the filter constant."""
    for tau in (0.0, 0.1):
        est = PayloadEstimator(gravity_m_s2=G, translation_tau_s=tau, attitude_tau_s=tau)
        er, ev, ea = run(est, noise_m=0.0, seconds=5.0)
        assert np.abs(er).max() < 1e-9 and np.abs(ev).max() < 1e-9 and np.abs(ea).max() < 1e-9


def test_the_complementary_filter_cuts_pose_noise():
    """2 cm / 2 cm/s white noise on each pose: the filter (tau 0.1 s at 50 Hz, k = 0.18) passes
    sqrt(k / (2 - k)) = 0.32 of it; 0.45 leaves room for the 100 Hz sampling of a 50 Hz filter
    and for 2000 samples' scatter, and still fails a filter that does nothing."""
    raw_r, raw_v, _ = run(PayloadEstimator(gravity_m_s2=G, translation_tau_s=0.0), noise_m=0.02)
    f_r, f_v, _ = run(PayloadEstimator(gravity_m_s2=G, translation_tau_s=0.1), noise_m=0.02)
    assert f_r.std() < 0.45 * raw_r.std()
    assert f_v.std() < 0.45 * raw_v.std()
    assert abs(f_r.mean()) < 3e-3 and abs(f_v.mean()) < 3e-3  # and no bias


def test_the_attitude_filter_cuts_pose_attitude_noise():
    """0.2 deg white noise on each pose's attitude (the payload node's default): the same 0.45 bound."""
    noise = np.radians(0.2)
    raw = run(PayloadEstimator(gravity_m_s2=G, attitude_tau_s=0.0), 0.0, noise_rad=noise)[2]
    filt = run(PayloadEstimator(gravity_m_s2=G, attitude_tau_s=0.1), 0.0, noise_rad=noise)[2]
    assert filt.std() < 0.45 * raw.std()
    assert np.abs(filt.mean(axis=0)).max() < 0.1 * noise


class _NumpyReference:
    """The estimator as it was written before its arithmetic became one compiled kernel (numpy calls on
    towline.attitude's functions): the independent implementation the kernel must reproduce."""

    def __init__(self, g, tau_r, tau_q, max_age=0.5):
        self.g, self.tau_r, self.tau_q, self.max_age = g, tau_r, tau_q, max_age
        self.q_prev = self.q_f = self.t_qf = self.odom_tq = None
        self.r_f = self.v_f = self.t_f = self.odom_t = None

    def _translation(self, t, t_o, r, v, a):
        if self.tau_r <= 0.0:
            return r, v
        if self.t_f is None or t < self.t_f or t - self.t_f > self.max_age:
            self.r_f, self.v_f, self.t_f, self.odom_t = r.copy(), v.copy(), t, t_o
            return r, v
        h = t - self.t_f
        self.r_f = self.r_f + self.v_f * h + 0.5 * a * h * h
        self.v_f = self.v_f + a * h
        self.t_f = t
        if t_o > self.odom_t:
            k = 1.0 - math.exp(-(t_o - self.odom_t) / self.tau_r)
            self.r_f = self.r_f + k * (r - self.r_f)
            self.v_f = self.v_f + k * (v - self.v_f)
            self.odom_t = t_o
        return self.r_f.copy(), self.v_f.copy()

    def _attitude(self, t, t_o, q, gyro):
        if self.tau_q <= 0.0:
            return q
        if self.t_qf is None or t < self.t_qf or t - self.t_qf > self.max_age:
            self.q_f, self.t_qf, self.odom_tq = q.copy(), t, t_o
            return q
        q_f = quat_multiply(self.q_f, quat_exp(gyro * (t - self.t_qf)))
        self.t_qf = t
        if t_o > self.odom_tq:
            k = 1.0 - math.exp(-(t_o - self.odom_tq) / self.tau_q)
            q_err = quat_multiply(q_f * np.array([1.0, -1.0, -1.0, -1.0]), q)
            q_f = quat_multiply(q_f, quat_exp(k * quat_log(q_err)))
            self.odom_tq = t_o
        self.q_f = q_f / np.linalg.norm(q_f)
        return self.q_f.copy()

    def measurement(self, odom, imu):
        t_o = odom.time_usec * 1e-6
        t = t_o if imu is None else max(t_o, imu.time_usec * 1e-6)
        dt = t - t_o
        if dt > self.max_age:
            return None
        q_o = np.asarray(odom.quat_wxyz, dtype=float)
        q_o = q_o / np.linalg.norm(q_o)
        R_o = quat_to_dcm(q_o)
        v_o = R_o @ np.asarray(odom.velocity_body_m_s, dtype=float)
        r_o = np.asarray(odom.position_m, dtype=float)
        if imu is not None:
            gyro = np.asarray(imu.gyro_rad_s, dtype=float)
            q = quat_multiply(q_o, quat_exp(gyro * dt))
            a = quat_to_dcm(q) @ np.asarray(imu.accel_m_s2, dtype=float) + self.g * np.array([0.0, 0.0, 1.0])
            omega = gyro
            q = self._attitude(t, t_o, q, gyro)
        else:
            a, q, omega = np.zeros(3), q_o, np.asarray(odom.omega_rad_s, dtype=float)
        q = continuous_quat(q, self.q_prev)
        self.q_prev = q
        r, v = self._translation(t, t_o, r_o + v_o * dt + 0.5 * a * dt * dt, v_o + a * dt, a)
        return t, quat_to_mrp(q), quat_to_dcm(q), omega, r, v, a


def test_the_compiled_estimator_matches_the_numpy_one():
    """The kernel against the numpy implementation it replaced, on a tumbling noisy stream with what the
    filters must survive: IMU-less ticks, a pose too old (None), a stream-time jump backwards and a gap longer
    than max_pose_age (both reset the filters), attitudes through the quaternion sign flip. Tolerance 1e-12:
    the same operations in the same order on doubles (the kernel's helpers are towline.attitude's formulas);
    only LLVM's different rounding of e.g. sqrt/sin could differ, at ~1e-16."""
    rng = np.random.default_rng(11)
    for tau in (0.0, 0.1):
        est = PayloadEstimator(gravity_m_s2=G, translation_tau_s=tau, attitude_tau_s=tau)
        ref = _NumpyReference(G, tau, tau)
        t_odom, odom, n_none, n_cmp = 0.0, None, 0, 0
        for k in range(3000):
            t = 1.0 + k * 0.004 + (5.0 if k >= 2000 else 0.0) - (0.3 if 1500 <= k < 1510 else 0.0)
            if k % 5 == 0 or odom is None:
                t_odom = t - 0.02 - (0.6 if k % 700 == 350 else 0.0)  # now and then a pose too old
                q = rng.normal(size=4)
                odom = SimpleNamespace(time_usec=int(round(t_odom * 1e6)), quat_wxyz=q * rng.uniform(0.9, 1.1),
                                       position_m=rng.normal(0, 3, 3), velocity_body_m_s=rng.normal(0, 1, 3),
                                       omega_rad_s=rng.normal(0, 1, 3))  # fmt: skip
            imu = SimpleNamespace(time_usec=int(round(t * 1e6)), gyro_rad_s=rng.normal(0, 2, 3),
                                  accel_m_s2=rng.normal(0, 5, 3))  # fmt: skip
            if k % 13 == 0:
                imu = None
            m, want = est.measurement(odom, imu), ref.measurement(odom, imu)
            if want is None:
                assert m is None
                n_none += 1
                continue
            got = (m.t_s, m.sigma, m.R, m.omega_rad_s, m.position_m, m.velocity_m_s, m.accel_m_s2)
            for a, b in zip(got, want, strict=True):
                np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
            n_cmp += 1
        assert n_none >= 3 and n_cmp > 2900
