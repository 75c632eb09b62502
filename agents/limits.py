"""The setpoint arithmetic every phase of the agent flies with, pure: the safety limits on an acceleration
setpoint and the PD that tracks a position through acceleration setpoints."""

from __future__ import annotations

import math

import numpy as np

from towline.payload import E3


def limit_accel(a: np.ndarray, g: float, max_thrust_accel: float, max_tilt_deg: float) -> np.ndarray:
    """Safety limits on the acceleration setpoint ``a`` (= F/m + g e3): the thrust part
    ``a - g e3`` points within ``max_tilt_deg`` of straight up, has at least 10 % of g
    upward, and at most ``max_thrust_accel`` (= max thrust / mass) in magnitude."""
    thrust = a - g * E3
    up = -thrust[2]
    if up < 0.1 * g:
        thrust = np.array([thrust[0], thrust[1], -0.1 * g])
        up = 0.1 * g
    h = math.hypot(thrust[0], thrust[1])
    hmax = up * math.tan(math.radians(max_tilt_deg))
    if h > hmax:
        thrust[:2] *= hmax / h
    n = math.sqrt(thrust[0] * thrust[0] + thrust[1] * thrust[1] + thrust[2] * thrust[2])
    if n > max_thrust_accel:
        thrust *= max_thrust_accel / n
    return thrust + g * E3


def track_accel(accel_ff, pos_sp, vel_sp, pos, vel, kp, kd) -> np.ndarray:
    """An acceleration setpoint (= F/m + g e3, shared NED) that flies ``pos_sp`` / ``vel_sp``: the feed-forward
    plus a PD on the offsets, ``kp`` (1/s^2) and ``kd`` (1/s) scalars or per axis. What an agent sends when it
    tracks a position itself through the acceleration setpoints it flies the mission with (the leader-loss hold,
    the landing): a position setpoint would engage the autopilot's velocity integrator, frozen since before the
    mission with a share of the cable load in it, on top of the feed-forward."""
    return accel_ff + kp * (np.asarray(pos_sp) - pos) + kd * (np.asarray(vel_sp) - vel)


def force_setpoint(F: np.ndarray, mass_kg: float, g: float, max_thrust_accel: float, max_tilt_deg: float) -> np.ndarray:
    """The acceleration setpoint that flies the laws' force ``F`` (N, shared NED, gravity excluded) on a UAV of
    ``mass_kg``: ``a = F / m + g e3`` within ``limit_accel``, and never NaN or inf (a zero acceleration setpoint,
    the autopilot's hover, instead: bounded by ``limit_accel``, only a non-finite force gives a non-finite a)."""
    a = limit_accel(F / mass_kg + g * E3, g, max_thrust_accel, max_tilt_deg)
    if not math.isfinite(a[0] + a[1] + a[2]):
        return np.zeros(3)
    return a
