"""The towing multibody system's parameters and its flat state (``sim_bridge.physics.towing``, whose docstring
gives the bodies, conventions and cable models): ``TowingSpec``, ``TowingLayout`` / ``layout``, ``TowingState`` /
``unpack``.  State::

    [payload: q (4), r (3) m world, Omega (3) rad/s body, v (3) m/s world]      13
    [UAV positions (n, 3) m world, row-major]                                     3n
    [UAV velocities (n, 3) m/s world, row-major]                                  3n
    [leader: q (4), r (3), Omega (3), v (3)]                                      13, only with a leader
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from towline.arrays import check_inertia, frozen_array
from towline.payload import PayloadModel
from towline.winch_geometry import LeaderBodySpec

Array = NDArray[np.float64]

BODY_STATE_SIZE = 13  # [q (4), r (3), Omega (3), v (3)], the layout of sim_bridge.physics.rigid_body
CABLE_MODELS = ("rigid", "elastic")
PROJECTION_MAX_ITER = 50  # Newton converges quadratically: 0-2 iterations are typical, 50 means "did not converge"


# ----------------------------------------------------------------------------------------------------------------
# Specification
# ----------------------------------------------------------------------------------------------------------------


def _damping_matrix(d, name: str) -> Array:
    d = np.asarray(d, dtype=np.float64)
    if d.shape == (3,):
        d = np.diag(d)
    return frozen_array(d, (3, 3), name)


def _no_damping() -> tuple:
    return (np.zeros(3), np.zeros(3))


@dataclass(frozen=True, eq=False)
class TowingSpec:
    """Parameters of the towing multibody system.

    payload          the rigid payload; ``payload.attachment_m`` (n, 3) are where the n single-cable UAVs attach
                     (n may be 0: a payload towed by the leader body alone)
    uav_mass_kg      (n,) kg, the point-mass UAVs
    cable_length_m   (n,) m, rigid length / elastic rest length
    cable_model      ``"rigid"`` (App. C-3 constraints) or ``"elastic"`` (pull-only spring-dampers)
    stiffness_N_m    elastic: spring constant of each cable, N/m
    damping_N_s_m    elastic: damper, N s/m, acts only while taut
    payload_damping  (Lambda_Omega, Lambda_r) of 6-13, each (3,) (a diagonal) or (3, 3), stored as read-only
                     (3, 3): torque ``-Lambda_Omega Omega`` in body axes (N m), force ``-Lambda_r v`` in world axes (N)
    leader           the chapter 6 leader body, or None
    projection_tol   rigid: the coordinate projection is iterated until ``max_i | |d_i| - l_i | < tol`` (m)
    """

    payload: PayloadModel
    uav_mass_kg: Array
    cable_length_m: Array
    cable_model: str = "rigid"
    stiffness_N_m: float = 2e4
    damping_N_s_m: float = 50.0
    payload_damping: tuple = field(default_factory=_no_damping)
    leader: LeaderBodySpec | None = None
    projection_tol: float = 1e-10

    def __post_init__(self) -> None:
        p = np.asarray(self.payload.attachment_m, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"payload.attachment_m must have shape (n, 3), got {p.shape}")
        n = p.shape[0]
        object.__setattr__(self, "uav_mass_kg", frozen_array(self.uav_mass_kg, (n,), "uav_mass_kg"))
        object.__setattr__(self, "cable_length_m", frozen_array(self.cable_length_m, (n,), "cable_length_m"))
        if np.any(self.uav_mass_kg <= 0.0):
            raise ValueError("uav_mass_kg must be positive")
        if np.any(self.cable_length_m <= 0.0):
            raise ValueError("cable_length_m must be positive")
        if self.cable_model not in CABLE_MODELS:
            raise ValueError(f"cable_model must be one of {CABLE_MODELS}, got {self.cable_model!r}")
        if not (self.stiffness_N_m > 0.0 and np.isfinite(self.stiffness_N_m)):
            raise ValueError(f"stiffness_N_m must be positive, got {self.stiffness_N_m}")
        if not (self.damping_N_s_m >= 0.0 and np.isfinite(self.damping_N_s_m)):
            raise ValueError(f"damping_N_s_m must be >= 0, got {self.damping_N_s_m}")
        if not (self.projection_tol > 0.0):
            raise ValueError(f"projection_tol must be positive, got {self.projection_tol}")
        if len(self.payload_damping) != 2:
            raise ValueError("payload_damping must be (Lambda_Omega, Lambda_r)")
        object.__setattr__(
            self,
            "payload_damping",
            (
                _damping_matrix(self.payload_damping[0], "payload_damping[0] (Lambda_Omega)"),
                _damping_matrix(self.payload_damping[1], "payload_damping[1] (Lambda_r)"),
            ),
        )
        if not (self.payload.mass_kg > 0.0):
            raise ValueError("payload mass_kg must be positive")
        check_inertia(np.asarray(self.payload.inertia_kgm2, dtype=np.float64), "payload inertia_kgm2")

    @property
    def n(self) -> int:
        """Number of single-cable UAVs."""
        return int(self.uav_mass_kg.shape[0])

    @property
    def rigid(self) -> bool:
        return self.cable_model == "rigid"

    @property
    def gravity_m_s2(self) -> float:
        return float(self.payload.gravity_m_s2)

    @cached_property
    def kernel_args(self) -> tuple:
        """The parameters as the compiled kernels take them (built once per spec)."""
        Io = np.ascontiguousarray(self.payload.inertia_kgm2, dtype=np.float64)
        mats = np.zeros((6, 3, 3))
        mats[0] = Io
        mats[1] = np.linalg.inv(Io)
        mats[2] = self.payload_damping[0]
        mats[3] = self.payload_damping[1]
        wl = np.zeros((3, 3))
        wo = np.zeros((3, 3))
        ml = 1.0
        if self.leader is not None:
            mats[4] = self.leader.inertia_kgm2
            mats[5] = np.linalg.inv(self.leader.inertia_kgm2)
            wl[:] = self.leader.attach_leader_m
            wo[:] = self.leader.attach_payload_m
            ml = self.leader.mass_kg
        else:
            mats[4] = mats[5] = np.eye(3)
        scal = np.array(
            [self.payload.mass_kg, self.payload.gravity_m_s2, self.stiffness_N_m, self.damping_N_s_m, ml],
            dtype=np.float64,
        )
        p = np.ascontiguousarray(self.payload.attachment_m, dtype=np.float64).reshape(self.n, 3)
        return (
            p,
            np.ascontiguousarray(self.uav_mass_kg),
            np.ascontiguousarray(self.cable_length_m),
            mats,
            scal,
            self.rigid,
            self.leader is not None,
            wl,
            wo,
        )


# ----------------------------------------------------------------------------------------------------------------
# State layout
# ----------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TowingLayout:
    """Where each part lives in the flat state vector (see the module docstring)."""

    n: int
    has_leader: bool
    size: int
    payload: slice
    payload_q: slice
    payload_r: slice
    payload_omega: slice
    payload_v: slice
    uav_pos: slice  # reshape (n, 3)
    uav_vel: slice  # reshape (n, 3)
    leader: slice | None
    leader_q: slice | None
    leader_r: slice | None
    leader_omega: slice | None
    leader_v: slice | None


def layout(spec: TowingSpec) -> TowingLayout:
    """Slices into the state of ``spec`` (and ``n``, ``size``)."""
    n = spec.n
    lo = BODY_STATE_SIZE + 6 * n
    has = spec.leader is not None

    def body(o):
        return slice(o, o + 13), slice(o, o + 4), slice(o + 4, o + 7), slice(o + 7, o + 10), slice(o + 10, o + 13)

    pl = body(0)
    ll = body(lo) if has else (None,) * 5
    return TowingLayout(
        n=n,
        has_leader=has,
        size=lo + (BODY_STATE_SIZE if has else 0),
        payload=pl[0],
        payload_q=pl[1],
        payload_r=pl[2],
        payload_omega=pl[3],
        payload_v=pl[4],
        uav_pos=slice(13, 13 + 3 * n),
        uav_vel=slice(13 + 3 * n, 13 + 6 * n),
        leader=ll[0],
        leader_q=ll[1],
        leader_r=ll[2],
        leader_omega=ll[3],
        leader_v=ll[4],
    )


@dataclass(frozen=True)
class TowingState:
    """Named views into a flat state (writing into them writes the state). Leader fields are None without one."""

    payload_q: Array  # (4,) w, x, y, z, payload body -> world
    payload_r: Array  # (3,) m, CoG, world NED
    payload_omega: Array  # (3,) rad/s, body
    payload_v: Array  # (3,) m/s, CoG, world
    uav_pos: Array  # (n, 3) m, world
    uav_vel: Array  # (n, 3) m/s, world
    leader_q: Array | None
    leader_r: Array | None
    leader_omega: Array | None
    leader_v: Array | None


def unpack(spec: TowingSpec, x: Array) -> TowingState:
    """Named views of the flat state ``x`` of ``spec``."""
    L = layout(spec)
    if x.shape != (L.size,):
        raise ValueError(f"state must have shape ({L.size},), got {x.shape}")
    lead = (
        (x[L.leader_q], x[L.leader_r], x[L.leader_omega], x[L.leader_v]) if L.has_leader else (None, None, None, None)
    )
    return TowingState(
        x[L.payload_q],
        x[L.payload_r],
        x[L.payload_omega],
        x[L.payload_v],
        x[L.uav_pos].reshape(L.n, 3),
        x[L.uav_vel].reshape(L.n, 3),
        *lead,
    )
