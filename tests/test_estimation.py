"""The agents' payload estimator (agents.estimation) on a synthetic stream: an analytic payload motion
sampled as the payload node samples it (ODOMETRY at 50 Hz with 20 ms latency, HIGHRES_IMU at 250 Hz),
read at the agents' 100 Hz."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from agents.estimation import PayloadEstimator
from towline.attitude import antisym_vee, axis_angle_to_dcm, dcm_to_quat, so3_exp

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
