"""What an agent knows about the payload at one control instant.

The study runner fills it from the simulated truth; the agent process fills it
from its estimator of the broadcast payload-IMU stream. The laws read nothing else
about the payload.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from towline.attitude import mrp_kinematics, quat_to_dcm, quat_to_mrp

Array = NDArray[np.float64]


@dataclass(frozen=True)
class PayloadMeasurement:
    """Payload state at time ``t_s``.

    sigma (3,)            MRPs of R_o on a continuous branch (``continuous_quat``)
    R (3, 3)              body (FRD) -> world (NED) rotation
    omega_rad_s (3,)      body rate, body axes
    position_m (3,)       CoG position, world NED
    velocity_m_s (3,)     CoG velocity, world NED
    omega_dot_rad_s2 (3,) body angular acceleration (chapters 2-3 only; else None)
    accel_m_s2 (3,)       CoG acceleration dv/dt, world, gravity included (chapters 2-3 only)
    """

    t_s: float
    sigma: Array
    R: Array
    omega_rad_s: Array
    position_m: Array
    velocity_m_s: Array
    omega_dot_rad_s2: Array | None = None
    accel_m_s2: Array | None = None

    # Derived quantities are computed once per measurement: every agent's laws share them.
    @cached_property
    def nu(self) -> Array:
        """Twist [Omega; v] (6,)."""
        return np.concatenate([self.omega_rad_s, self.velocity_m_s])

    @cached_property
    def q(self) -> Array:
        """Configuration [sigma; r] (6,)."""
        return np.concatenate([self.sigma, self.position_m])

    @cached_property
    def Xi(self) -> Array:
        """MRP kinematic matrix Xi(sigma) (A-28), (3, 3)."""
        return mrp_kinematics(self.sigma)

    @cached_property
    def Xi_inv(self) -> Array:
        """Xi^-1 = 16/(1 + s.s)^2 Xi^T (A-29)."""
        ss = float(self.sigma @ self.sigma)
        return (16.0 / (1.0 + ss) ** 2) * self.Xi.T

    @cached_property
    def q_dot(self) -> Array:
        """q_dot = J_o nu (2-2), (6,)."""
        return np.concatenate([self.Xi @ self.omega_rad_s, self.velocity_m_s])

    @cached_property
    def nu_dot(self) -> Array:
        if self.omega_dot_rad_s2 is None or self.accel_m_s2 is None:
            raise ValueError("this measurement carries no accelerations (a velocity-measurement law needs none)")
        return np.concatenate([self.omega_dot_rad_s2, self.accel_m_s2])


def continuous_quat(q: Array, q_prev: Array | None) -> Array:
    """Pick the sign of ``q`` on the hemisphere of ``q_prev``, so that the MRPs
    ``quat_to_mrp(q)`` evolve continuously (they move to the shadow set only by
    passing through 360 deg, which Assumption 2-1.1 excludes)."""
    if q_prev is None:
        return q if q[0] >= 0.0 else -q
    return q if float(np.dot(q, q_prev)) >= 0.0 else -q


def from_quaternion(
    t_s: float,
    quat_wxyz: Array,
    omega_rad_s: Array,
    position_m: Array,
    velocity_m_s: Array,
    omega_dot_rad_s2: Array | None = None,
    accel_m_s2: Array | None = None,
) -> PayloadMeasurement:
    """Build a measurement from a (sign-continuous) quaternion."""
    return PayloadMeasurement(
        t_s=t_s,
        sigma=quat_to_mrp(quat_wxyz),
        R=quat_to_dcm(quat_wxyz),
        omega_rad_s=np.asarray(omega_rad_s, dtype=float),
        position_m=np.asarray(position_m, dtype=float),
        velocity_m_s=np.asarray(velocity_m_s, dtype=float),
        omega_dot_rad_s2=omega_dot_rad_s2,
        accel_m_s2=accel_m_s2,
    )
