"""Simulated vehicles behind the autopilot: one interface, two models.

The autopilot (embedded, ``sim_bridge.autopilot``) turns MAVLink setpoints into a
``VehicleCommand``; a vehicle model realises it and integrates its own motion under
gravity, ground contact and an external (cable) force the server passes in.

    class Vehicle:
        mass_kg, max_thrust_N, max_tilt_rad
        state() -> VehicleState
        step(dt_s, cmd: VehicleCommand, external_force_N: (3,) world) -> None

``LeaderBodyVehicle`` is the chapter 6 leader (6-12): a fully actuated rigid body whose
force and torque act as commanded; its winch cables are the server's (``towing.winch_cables``).
``PointVehicle`` is the thesis' fully actuated point mass: it applies the commanded
force (limited to the maximum thrust, and to the maximum tilt from the vertical) as
it is.  ``sim_bridge.physics.jsbsim_vehicle.JsbsimVehicle`` is the 6-DoF multirotor
with the inner loops a real autopilot runs.

Frames: world NED with the shared scenario origin, body FRD; the ground is the plane
z = 0 (z > 0 is underground).  SI units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from sim_bridge.physics import rigid_body

Array = NDArray[np.float64]
GRAVITY_M_S2 = 9.81


@dataclass
class VehicleState:
    """position_m, velocity_m_s, accel_m_s2 (3,) world NED; quat_wxyz (4,) body FRD -> NED;
    omega_rad_s (3,) body; landed: resting on the ground."""

    position_m: Array
    velocity_m_s: Array
    quat_wxyz: Array
    omega_rad_s: Array
    accel_m_s2: Array
    landed: bool


@dataclass(frozen=True)
class VehicleCommand:
    """What the vehicle must produce.

        force_N (3,) world: the thrust force (gravity excluded), e.g. ``m (a_sp - g e3)`` for an
        acceleration setpoint ``a_sp`` (DESIGN.md: a = F/m + g e3); ``yaw_rad`` the heading to
        hold.  ``motors_on`` False: disarmed, no thrust.  For SET_ATTITUDE_TARGET the autopilot
        fills ``attitude_wxyz`` and ``thrust_fraction`` (0..1 of max thrust along body -z)
        instead, and leaves ``force_N`` as the equivalent world force.  The winch leader's autopilot
    (``sim_bridge.winch_autopilot``) adds the body torque and the winch tensions."""

    force_N: Array
    yaw_rad: float = 0.0
    motors_on: bool = True
    attitude_wxyz: Array | None = None
    thrust_fraction: float | None = None
    torque_Nm: Array | None = None  # the chapter 6 leader body only: body FRD torque (6-16)
    winch_tension_N: Array | None = None  # ... and its three winch tensions (6-14), N


IDLE = VehicleCommand(np.zeros(3), 0.0, False)
_ZERO3 = np.zeros(3)


def limit_force(force_N: Array, max_thrust_N: float, max_tilt_rad: float) -> Array:
    """Clip a thrust force to the vehicle's envelope: at most ``max_thrust_N``, at most
    ``max_tilt_rad`` from straight up (-e3), never pushing down."""
    fx, fy, fz = float(force_N[0]), float(force_N[1]), float(force_N[2])
    up = -fz
    if up <= 0.0:
        return np.zeros(3)
    horiz = math.hypot(fx, fy)
    max_h = up * math.tan(max_tilt_rad)
    if horiz > max_h:
        fx, fy = fx * max_h / horiz, fy * max_h / horiz
    n = math.sqrt(fx * fx + fy * fy + fz * fz)
    if n > max_thrust_N:
        k = max_thrust_N / n
        fx, fy, fz = fx * k, fy * k, fz * k
    return np.array([fx, fy, fz])


@dataclass
class PointVehicle:
    """A point mass (5-2) with a ground plane: the autopilot's force acts directly.

    Ground contact: below z = 0 a stiff spring-damper pushes up and Coulomb-like viscous
    friction holds it; it counts as landed when on the ground with no upward net force.
    Integration: semi-implicit Euler at the server's dt (exact for constant force in
    velocity, second order in position for the 1 ms steps used)."""

    mass_kg: float
    max_thrust_N: float
    max_tilt_rad: float
    position_m: Array
    velocity_m_s: Array = field(default_factory=lambda: np.zeros(3))
    yaw_rad: float = 0.0
    gravity_m_s2: float = GRAVITY_M_S2
    ground_stiffness_N_m: float = 2e4
    ground_damping_N_s_m: float = 400.0
    _accel: Array = field(default_factory=lambda: np.zeros(3))
    _landed: bool = False

    def __post_init__(self) -> None:
        self.position_m = np.array(self.position_m, dtype=float)
        self.velocity_m_s = np.array(self.velocity_m_s, dtype=float)
        self._landed = self.position_m[2] >= -1e-6

    def state(self) -> VehicleState:
        h = 0.5 * self.yaw_rad  # math, not numpy, on one float: the server takes every vehicle's state each step
        return VehicleState(
            self.position_m.copy(), self.velocity_m_s.copy(), np.array([math.cos(h), 0.0, 0.0, math.sin(h)]),
            np.zeros(3), self._accel.copy(), self._landed,
        )  # fmt: skip

    def step(self, dt_s: float, cmd: VehicleCommand, external_force_N: Array) -> None:
        thrust = limit_force(cmd.force_N, self.max_thrust_N, self.max_tilt_rad) if cmd.motors_on else _ZERO3
        ex, ey, ez = external_force_N[0], external_force_N[1], external_force_N[2]
        m = self.mass_kg
        fx, fy, fz = thrust[0] + ex, thrust[1] + ey, thrust[2] + ez + m * self.gravity_m_s2
        p, v = self.position_m, self.velocity_m_s
        on_ground = p[2] >= 0.0
        if on_ground:  # plain floats: this runs for every vehicle at every physics step
            c = self.ground_damping_N_s_m
            fz -= self.ground_stiffness_N_m * p[2] + c * v[2]
            fx -= c * v[0]
            fy -= c * v[1]
        ax, ay, az = fx / m, fy / m, fz / m
        vx, vy, vz = v[0] + dt_s * ax, v[1] + dt_s * ay, v[2] + dt_s * az
        self._accel = np.array([ax, ay, az])
        self.velocity_m_s = np.array([vx, vy, vz])
        self.position_m = np.array([p[0] + dt_s * vx, p[1] + dt_s * vy, p[2] + dt_s * vz])
        self._landed = on_ground and thrust[2] > -m * self.gravity_m_s2 and abs(vz) < 0.2
        if cmd.motors_on:
            self.yaw_rad = float(cmd.yaw_rad)


class LeaderBodyVehicle:
    """The chapter 6 leader body (6-12): a rigid body under its commanded world force ``force_N``
    (gravity excluded, limited in norm to ``max_force_N``) and body torque ``torque_Nm`` (each axis limited
    to ``max_torque_Nm``), gravity, and the winch cables' forces the server passes in.  Airborne only (no
    ground contact: ``check_simulable`` allows airborne starts).  ``state_x`` (13,) as ``rigid_body``:
    [q body FRD -> NED, r m, Omega rad/s body, v m/s world]; RK4 at the server's dt."""

    def __init__(self, mass_kg: float, inertia_kgm2: Array, state_x: Array, max_force_N: float,
                 max_torque_Nm: float, gravity_m_s2: float = GRAVITY_M_S2):  # fmt: skip
        self.mass_kg = float(mass_kg)
        self.inertia_kgm2 = np.array(inertia_kgm2, dtype=float)
        self._inertia_inv = np.linalg.inv(self.inertia_kgm2)
        self.x = np.array(state_x, dtype=float)
        self.max_thrust_N = self.max_force_N = float(max_force_N)
        self.max_torque_Nm = float(max_torque_Nm)
        self.max_tilt_rad = math.pi / 2  # fully actuated: the force does not tilt the body
        self.gravity_m_s2 = float(gravity_m_s2)
        self._accel = np.zeros(6)

    def state(self) -> VehicleState:
        x = self.x
        return VehicleState(x[4:7].copy(), x[10:13].copy(), x[:4].copy(), x[7:10].copy(), self._accel[3:].copy(),
                            False)  # fmt: skip

    def step(self, dt_s: float, cmd: VehicleCommand, external_force_N: Array, moment_arms=None) -> None:
        """``external_force_N`` (3,) world: the sum of the cable forces; ``moment_arms`` (3, 3)
        ``sum_j p_j f_j^T`` of those forces at body points ``p_j`` (their torque turns with the body)."""
        force = _ZERO3
        torque = _ZERO3
        if cmd.motors_on:
            f = np.asarray(cmd.force_N, dtype=float)
            n = float(np.linalg.norm(f))
            force = f * (self.max_force_N / n) if n > self.max_force_N else f
            if cmd.torque_Nm is not None:
                torque = np.clip(np.asarray(cmd.torque_Nm, dtype=float), -self.max_torque_Nm, self.max_torque_Nm)
        arms = np.zeros((3, 3)) if moment_arms is None else moment_arms
        self.x = rigid_body.rk4_step(
            self.x, torque, force + external_force_N, arms, self.inertia_kgm2, self._inertia_inv, self.mass_kg,
            self.gravity_m_s2, dt_s, 1, self._accel,
        )  # fmt: skip
