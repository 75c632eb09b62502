"""A rigid payload towed by n point-mass UAVs on cables, plus an optional leader body (thesis ch. 5, 6, App. C-3).

Bodies
    payload   rigid body (5-3, 6-13): mass ``m_o``, inertia ``I_o`` (body, about the CoG), attachment
              points ``p_i`` (body frame, from the CoG) of the n single cables.
    UAV i     point mass ``m_i`` (5-2) driven by the commanded world force ``F_i``; gravity is added here.
    leader    optional rigid body (6-12) driven by its force ``F_l`` (world) and torque ``tau_l`` (leader body),
              tied to the payload by three winch cables whose tensions are inputs.

Conventions (DESIGN.md): world NED (gravity ``+g e3``, ``g`` from ``PayloadModel.gravity_m_s2``), body FRD,
Hamilton scalar-first quaternions with ``R(q)`` body -> world, ``Omega`` body rate, SI units.  Cable i:
``d_i = r_i - (r_o + R_o p_i)``, ``eta_i = d_i / |d_i|`` points from the attachment point to the UAV
(``r_i = r_o + R_o p_i + l_i eta_i``, 5-1); a tension ``lambda_i >= 0`` pulls the payload along ``+eta_i``
at ``p_i`` and the UAV along ``-eta_i`` (5-2, 5-3).  Winch cable j (6-1):
``rho_j = (r_l + R_l p^l_j) - (r_o + R_o p^o_j)``; tension ``T_j`` acts as ``+T_j rho_bar_j`` on the payload at
``p^o_j`` and ``-T_j rho_bar_j`` on the leader at ``p^l_j`` (6-12, 6-13).  Payload damping of 6-13: torque
``-Lambda_Omega Omega`` (body), force ``-Lambda_r v`` (world).

State: one flat float64 vector, see ``TowingLayout`` / ``layout(spec)`` / ``unpack(spec, x)``::

    [payload: q (4), r (3) m world, Omega (3) rad/s body, v (3) m/s world]      13
    [UAV positions (n, 3) m world, row-major]                                     3n
    [UAV velocities (n, 3) m/s world, row-major]                                  3n
    [leader: q (4), r (3), Omega (3), v (3)]                                      13, only with a leader

Cable models
    ``"rigid"``  appendix C-3: the unconstrained dynamics (C-2, C-3) of the payload and the UAVs plus the holonomic
        constraints ``D_i = 1/2 |r_o + R_o p_i - r_i|^2 - 1/2 l_i^2`` (C-4) with Lagrange multipliers (C-8).  The
        multipliers are eliminated as in C-9..C-11, but without forming an inverse: with ``J`` (C-5) and
        ``b = J_dot nu`` (C-6), ``(J M^-1 J^T) lambda = J M^-1 F + b`` is solved (Cholesky, n x n, SPD) and
        ``nu_dot = M^-1 (F - J^T lambda)``.  RK4, then the coordinate projection of C-3, iterated (Newton) until
        ``max_i | |d_i| - l_i | < projection_tol``, then one linear projection of the velocities (``D_dot = 0`` to
        round-off).  Both projections are least squares in the kinetic-energy (mass) metric, i.e.
        ``dX = -M^-1 J^T (J M^-1 J^T)^-1 D``: the thesis does not name the metric; this one is unit-consistent
        (rad vs m), keeps the centre of mass, the linear and the angular momentum, and the velocity step can only
        remove kinetic energy.
        The attitude is integrated as a quaternion (normalised after every step) instead of the MRPs of C-3: the
        two describe the same rotation and the same ``Omega`` dynamics, the quaternion has no shadow-set switch.
        The reported tension is ``lambda_i * |d_i|`` (= ``lambda_i l_i``): with C-4 the multiplier is the tension
        only for ``l_i = 1 m`` (thesis erratum, DESIGN.md).  A rigid cable cannot go slack: the tension is
        *signed* and not clipped; a negative value means the model is pushing (the real cable would be slack),
        which ``StepResult.rigid_pushing`` exposes so the caller can detect it.
    ``"elastic"`` spring-dampers that only pull: ``L = |d_i|``, tension ``max(0, k (L - l) + c dL/dt)`` while
        ``L > l``, else 0.  Works with any vehicle model (``cable_forces_elastic``).  Stiff cables need small steps:
        RK4 needs ``dt * omega < ~2.8`` for the cable mode ``omega ~ sqrt(k / m_uav)`` (and ``dt c / m_uav < ~2.8``);
        ``dt sqrt(k / m_uav) <= 0.1`` keeps the mode accurate.

The leader body (if any) is a free rigid body; its only coupling is through the winch tensions.

Inputs are held over ``n_sub`` RK4 steps of ``dt_s`` (zero-order hold, as a sampled controller holds them).  The
hot loop (derivative, constraint solve, RK4, projections) is compiled with numba; call ``warm_up()`` once so that
timing excludes compilation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numba import njit
from numpy.typing import NDArray

from towline.arrays import check_inertia, frozen_array
from towline.attitude import quat_to_dcm
from towline.payload import PayloadModel
from towline.winch_geometry import LeaderBodySpec, winch_geometry

Array = NDArray[np.float64]

BODY_STATE_SIZE = 13  # [q (4), r (3), Omega (3), v (3)], the layout of sim_bridge.physics.rigid_body
CABLE_MODELS = ("rigid", "elastic")
PROJECTION_MAX_ITER = 50  # Newton converges quadratically: 0-2 iterations are typical, 50 means "did not converge"

# status codes returned by the kernels
_OK = 0
_SINGULAR = 1  # J M^-1 J^T not positive definite: a rigid cable of zero length
_NONFINITE = 2  # the state became inf/NaN: the step is too large for the stiffness, or the inputs are not finite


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


# ----------------------------------------------------------------------------------------------------------------
# Compiled kernels
# ----------------------------------------------------------------------------------------------------------------

# numpy's floating-point error model: a diverging state becomes inf/NaN (reported as _NONFINITE) instead of raising
# ZeroDivisionError from inside the kernel, and divisions need no zero checks
_kernel = njit(cache=True, error_model="numpy")


@_kernel
def _quat_to_rot(x, o, R):
    """R(q) of the quaternion at ``x[o:o+4]``, scaled by 1/|q|^2 so it stays orthogonal between normalisations."""
    w, a, b, c = x[o], x[o + 1], x[o + 2], x[o + 3]
    s = 2.0 / (w * w + a * a + b * b + c * c)
    R[0, 0] = 1.0 - s * (b * b + c * c)
    R[0, 1] = s * (a * b - w * c)
    R[0, 2] = s * (a * c + w * b)
    R[1, 0] = s * (a * b + w * c)
    R[1, 1] = 1.0 - s * (a * a + c * c)
    R[1, 2] = s * (b * c - w * a)
    R[2, 0] = s * (a * c - w * b)
    R[2, 1] = s * (b * c + w * a)
    R[2, 2] = 1.0 - s * (a * a + b * b)


@_kernel
def _quat_dot(x, o, om, out):
    """q_dot = q * (0, Omega) / 2 for the quaternion at ``x[o:o+4]``."""
    w, a, b, c = x[o], x[o + 1], x[o + 2], x[o + 3]
    out[o] = 0.5 * (-a * om[0] - b * om[1] - c * om[2])
    out[o + 1] = 0.5 * (w * om[0] + b * om[2] - c * om[1])
    out[o + 2] = 0.5 * (w * om[1] - a * om[2] + c * om[0])
    out[o + 3] = 0.5 * (w * om[2] + a * om[1] - b * om[0])


@_kernel
def _normalise_quat(y, o):
    qn = np.sqrt(y[o] * y[o] + y[o + 1] * y[o + 1] + y[o + 2] * y[o + 2] + y[o + 3] * y[o + 3])
    for k in range(4):
        y[o + k] /= qn


@_kernel
def _cross(a, b, out):
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@_kernel
def _chol_solve(A, b, n, sol):
    """Solve A sol = b for SPD A (n, n) by Cholesky; A is overwritten by its factor. False if not SPD."""
    for j in range(n):
        d = A[j, j]
        for k in range(j):
            d -= A[j, k] * A[j, k]
        if not d > 0.0:
            return False
        d = np.sqrt(d)
        A[j, j] = d
        for i in range(j + 1, n):
            t = A[i, j]
            for k in range(j):
                t -= A[i, k] * A[j, k]
            A[i, j] = t / d
    for i in range(n):
        t = b[i]
        for k in range(i):
            t -= A[i, k] * sol[k]
        sol[i] = t / A[i, i]
    for i in range(n - 1, -1, -1):
        t = sol[i]
        for k in range(i + 1, n):
            t -= A[k, i] * sol[k]
        sol[i] = t / A[i, i]
    return True


@_kernel
def _cable_geometry(x, n, p_o, R, Rp, s):
    """Lever arms ``Rp_i = R_o p_i`` (world) and ``s_i = r_o + R_o p_i - r_i`` (= -d_i, the C-4 vector)."""
    for i in range(n):
        for a in range(3):
            Rp[i, a] = R[a, 0] * p_o[i, 0] + R[a, 1] * p_o[i, 1] + R[a, 2] * p_o[i, 2]
            s[i, a] = x[4 + a] + Rp[i, a] - x[13 + 3 * i + a]


@_kernel
def _constraint_matrix(n, p_o, m_u, Io_inv, m_o, R, s, gb, hb, A):
    """J M^-1 J^T of C-5 for the stacked constraints.  Row i of J is
    ``[g_i^T (Omega_o), s_i^T (v_o), -s_i^T (v_i)]`` with ``g_i = p_i x (R_o^T s_i) = (-R_o p~_i)^T s_i``;
    ``h_i = I_o^-1 g_i`` is the rotational part of ``M^-1 J_i^T``."""
    for i in range(n):
        t0 = R[0, 0] * s[i, 0] + R[1, 0] * s[i, 1] + R[2, 0] * s[i, 2]
        t1 = R[0, 1] * s[i, 0] + R[1, 1] * s[i, 1] + R[2, 1] * s[i, 2]
        t2 = R[0, 2] * s[i, 0] + R[1, 2] * s[i, 1] + R[2, 2] * s[i, 2]
        gb[i, 0] = p_o[i, 1] * t2 - p_o[i, 2] * t1
        gb[i, 1] = p_o[i, 2] * t0 - p_o[i, 0] * t2
        gb[i, 2] = p_o[i, 0] * t1 - p_o[i, 1] * t0
        for a in range(3):
            hb[i, a] = Io_inv[a, 0] * gb[i, 0] + Io_inv[a, 1] * gb[i, 1] + Io_inv[a, 2] * gb[i, 2]
    inv_mo = 1.0 / m_o
    for i in range(n):
        for j in range(i + 1):
            v = (gb[i, 0] * hb[j, 0] + gb[i, 1] * hb[j, 1] + gb[i, 2] * hb[j, 2]) + inv_mo * (
                s[i, 0] * s[j, 0] + s[i, 1] * s[j, 1] + s[i, 2] * s[j, 2]
            )
            if i == j:
                v += (s[i, 0] * s[i, 0] + s[i, 1] * s[i, 1] + s[i, 2] * s[i, 2]) / m_u[i]
            A[i, j] = v
            A[j, i] = v


@_kernel
def _elastic_tensions(x, n, l_c, k, c, Rp, s, om_w, tension, eta):
    """Pull-only spring-damper tensions (N) and directions eta_i (world, attachment point -> UAV)."""
    for i in range(n):
        L = np.sqrt(s[i, 0] * s[i, 0] + s[i, 1] * s[i, 1] + s[i, 2] * s[i, 2])
        tension[i] = 0.0
        for a in range(3):
            eta[i, a] = 0.0
        if L > l_c[i]:
            for a in range(3):
                eta[i, a] = -s[i, a] / L
            # dL/dt = eta . (v_i - v_o - omega_w x R_o p_i)
            ax = om_w[1] * Rp[i, 2] - om_w[2] * Rp[i, 1]
            ay = om_w[2] * Rp[i, 0] - om_w[0] * Rp[i, 2]
            az = om_w[0] * Rp[i, 1] - om_w[1] * Rp[i, 0]
            vb = 13 + 3 * n + 3 * i
            Ld = eta[i, 0] * (x[vb] - x[10] - ax)
            Ld += eta[i, 1] * (x[vb + 1] - x[11] - ay)
            Ld += eta[i, 2] * (x[vb + 2] - x[12] - az)
            t = k * (L - l_c[i]) + c * Ld
            tension[i] = t if t > 0.0 else 0.0


@_kernel
def _derivative(
    x, n, p_o, m_u, l_c, mats, scal, rigid, has_leader, p_wl, p_wo, f_u, f_l, tau_l, t_w,
    out, tension, R, Rl, Rp, s, gb, hb, A, rhs, lam, eta, v3,
):  # fmt: skip
    """x_dot of the whole system and the cable tensions (N) at ``x``; returns a status code.

    v3 (8, 3) scratch rows: 0 payload generalized torque (body), 1 payload force (world), 2 leader torque (body),
    3 leader force (world), 4 omega_world, 5..7 temporaries.
    """
    Io = mats[0]
    Io_inv = mats[1]
    lam_om = mats[2]
    lam_r = mats[3]
    m_o = scal[0]
    g = scal[1]
    _quat_to_rot(x, 0, R)
    om = x[7:10]
    tq = v3[0]
    fo = v3[1]
    # unconstrained payload terms (C-3 plus the 6-13 damping):
    # torque -Omega x I Omega - Lambda_Omega Omega (body), force m g e3 - Lambda_r v (world)
    for a in range(3):
        v3[5, a] = Io[a, 0] * om[0] + Io[a, 1] * om[1] + Io[a, 2] * om[2]
    _cross(om, v3[5], v3[6])
    for a in range(3):
        tq[a] = -v3[6, a] - (lam_om[a, 0] * om[0] + lam_om[a, 1] * om[1] + lam_om[a, 2] * om[2])
        fo[a] = -(lam_r[a, 0] * x[10] + lam_r[a, 1] * x[11] + lam_r[a, 2] * x[12])
    fo[2] += m_o * g

    if has_leader:
        lo = 13 + 6 * n
        Il = mats[4]
        Il_inv = mats[5]
        m_l = scal[4]
        _quat_to_rot(x, lo, Rl)
        oml = x[lo + 7 : lo + 10]
        tl = v3[2]
        fl = v3[3]
        for a in range(3):
            v3[5, a] = Il[a, 0] * oml[0] + Il[a, 1] * oml[1] + Il[a, 2] * oml[2]
        _cross(oml, v3[5], v3[6])
        for a in range(3):
            tl[a] = tau_l[a] - v3[6, a]
            fl[a] = f_l[a]
        fl[2] += m_l * g
        for j in range(3):
            if t_w[j] <= 0.0:
                continue
            # rho_j = (r_l + R_l p^l_j) - (r_o + R_o p^o_j) (6-1)
            nr = 0.0
            for a in range(3):
                al = Rl[a, 0] * p_wl[j, 0] + Rl[a, 1] * p_wl[j, 1] + Rl[a, 2] * p_wl[j, 2]
                ao = R[a, 0] * p_wo[j, 0] + R[a, 1] * p_wo[j, 1] + R[a, 2] * p_wo[j, 2]
                v3[7, a] = x[lo + 4 + a] + al - x[4 + a] - ao
                nr += v3[7, a] * v3[7, a]
            nr = np.sqrt(nr)
            if nr == 0.0:
                continue
            for a in range(3):
                v3[7, a] *= t_w[j] / nr  # the force T_j rho_bar_j, world
                fo[a] += v3[7, a]
                fl[a] -= v3[7, a]
            # torques p x (R^T f): + on the payload (6-13), - on the leader (6-12)
            for a in range(3):
                v3[5, a] = R[0, a] * v3[7, 0] + R[1, a] * v3[7, 1] + R[2, a] * v3[7, 2]
            _cross(p_wo[j], v3[5], v3[6])
            for a in range(3):
                tq[a] += v3[6, a]
                v3[5, a] = Rl[0, a] * v3[7, 0] + Rl[1, a] * v3[7, 1] + Rl[2, a] * v3[7, 2]
            _cross(p_wl[j], v3[5], v3[6])
            for a in range(3):
                tl[a] -= v3[6, a]
        _quat_dot(x, lo, oml, out)
        for a in range(3):
            out[lo + 4 + a] = x[lo + 10 + a]
            out[lo + 7 + a] = Il_inv[a, 0] * tl[0] + Il_inv[a, 1] * tl[1] + Il_inv[a, 2] * tl[2]
            out[lo + 10 + a] = fl[a] / m_l

    # UAVs: unconstrained force m_i g e3 + F_i, kept in out's velocity slots until divided by m_i
    pb = 13
    vb = 13 + 3 * n
    for i in range(n):
        for a in range(3):
            out[pb + 3 * i + a] = x[vb + 3 * i + a]
            out[vb + 3 * i + a] = f_u[i, a]
        out[vb + 3 * i + 2] += m_u[i] * g

    om_w = v3[4]
    for a in range(3):
        om_w[a] = R[a, 0] * om[0] + R[a, 1] * om[1] + R[a, 2] * om[2]
    if n > 0:
        _cable_geometry(x, n, p_o, R, Rp, s)
    status = _OK
    if rigid and n > 0:
        _constraint_matrix(n, p_o, m_u, Io_inv, m_o, R, s, gb, hb, A)
        inv_mo = 1.0 / m_o
        for i in range(n):
            # b_i = J_dot_i nu (C-6) = |u_i|^2 + s_i . (omega x (omega x R p_i)), u_i = v_o + omega x R p_i - v_i
            ax = om_w[1] * Rp[i, 2] - om_w[2] * Rp[i, 1]
            ay = om_w[2] * Rp[i, 0] - om_w[0] * Rp[i, 2]
            az = om_w[0] * Rp[i, 1] - om_w[1] * Rp[i, 0]
            ux = x[10] + ax - x[vb + 3 * i]
            uy = x[11] + ay - x[vb + 3 * i + 1]
            uz = x[12] + az - x[vb + 3 * i + 2]
            cx = om_w[1] * az - om_w[2] * ay
            cy = om_w[2] * ax - om_w[0] * az
            cz = om_w[0] * ay - om_w[1] * ax
            b = ux * ux + uy * uy + uz * uz + s[i, 0] * cx + s[i, 1] * cy + s[i, 2] * cz
            # (J M^-1 F)_i
            jmf = hb[i, 0] * tq[0] + hb[i, 1] * tq[1] + hb[i, 2] * tq[2]
            jmf += inv_mo * (s[i, 0] * fo[0] + s[i, 1] * fo[1] + s[i, 2] * fo[2])
            jmf -= (s[i, 0] * out[vb + 3 * i] + s[i, 1] * out[vb + 3 * i + 1] + s[i, 2] * out[vb + 3 * i + 2]) / m_u[i]
            rhs[i] = jmf + b
        if not _chol_solve(A, rhs, n, lam):
            status = _SINGULAR
            for i in range(n):
                lam[i] = 0.0
        # constraint forces -J^T lambda: -g_i lam (torque), -s_i lam (payload force), +s_i lam (UAV i)
        for i in range(n):
            for a in range(3):
                tq[a] -= gb[i, a] * lam[i]
                fo[a] -= s[i, a] * lam[i]
                out[vb + 3 * i + a] += s[i, a] * lam[i]
            tension[i] = lam[i] * np.sqrt(s[i, 0] * s[i, 0] + s[i, 1] * s[i, 1] + s[i, 2] * s[i, 2])
    elif n > 0:
        _elastic_tensions(x, n, l_c, scal[2], scal[3], Rp, s, om_w, tension, eta)
        for i in range(n):
            for a in range(3):
                v3[7, a] = tension[i] * eta[i, a]  # world force on the payload at p_i
                fo[a] += v3[7, a]
                out[vb + 3 * i + a] -= v3[7, a]
            for a in range(3):
                v3[5, a] = R[0, a] * v3[7, 0] + R[1, a] * v3[7, 1] + R[2, a] * v3[7, 2]
            _cross(p_o[i], v3[5], v3[6])
            for a in range(3):
                tq[a] += v3[6, a]

    for i in range(n):
        for a in range(3):
            out[vb + 3 * i + a] /= m_u[i]
    _quat_dot(x, 0, om, out)
    for a in range(3):
        out[4 + a] = x[10 + a]
        out[7 + a] = Io_inv[a, 0] * tq[0] + Io_inv[a, 1] * tq[1] + Io_inv[a, 2] * tq[2]
        out[10 + a] = fo[a] / m_o
    return status


@_kernel
def _max_length_error(x, n, p_o, l_c, R, Rp, s):
    _quat_to_rot(x, 0, R)
    _cable_geometry(x, n, p_o, R, Rp, s)
    err = 0.0
    for i in range(n):
        e = abs(np.sqrt(s[i, 0] * s[i, 0] + s[i, 1] * s[i, 1] + s[i, 2] * s[i, 2]) - l_c[i])
        if e > err:
            err = e
    return err


@_kernel
def _project(y, n, p_o, m_u, l_c, mats, m_o, tol, max_iter, R, Rp, s, gb, hb, A, rhs, mu):
    """Coordinate projection (C-3), then the velocity projection, in place on ``y``.

    Positions: Newton on D(X) = 0 with the minimum kinetic-energy-metric correction
    ``dX = -M^-1 J^T (J M^-1 J^T)^-1 D``, iterated until max | |d_i| - l_i | < tol.  Velocities: one linear step
    ``nu -= M^-1 J^T (J M^-1 J^T)^-1 J nu`` so that ``D_dot = J nu = 0``.
    Returns (max length error after projection (m), iterations, status).
    """
    Io_inv = mats[1]
    vb = 13 + 3 * n
    it = 0
    err = _max_length_error(y, n, p_o, l_c, R, Rp, s)
    while err >= tol and it < max_iter:
        _constraint_matrix(n, p_o, m_u, Io_inv, m_o, R, s, gb, hb, A)
        for i in range(n):
            rhs[i] = 0.5 * (s[i, 0] * s[i, 0] + s[i, 1] * s[i, 1] + s[i, 2] * s[i, 2] - l_c[i] * l_c[i])
        if not _chol_solve(A, rhs, n, mu):
            return err, it, _SINGULAR
        d0 = 0.0
        d1 = 0.0
        d2 = 0.0
        for i in range(n):
            d0 -= hb[i, 0] * mu[i]
            d1 -= hb[i, 1] * mu[i]
            d2 -= hb[i, 2] * mu[i]
            for a in range(3):
                y[4 + a] -= s[i, a] * mu[i] / m_o
                y[13 + 3 * i + a] += s[i, a] * mu[i] / m_u[i]
        # R <- R exp(d theta~): q <- q * (1, d theta / 2), then normalise
        w, a1, a2, a3 = y[0], y[1], y[2], y[3]
        h0, h1, h2 = 0.5 * d0, 0.5 * d1, 0.5 * d2
        y[0] = w - a1 * h0 - a2 * h1 - a3 * h2
        y[1] = a1 + w * h0 + a2 * h2 - a3 * h1
        y[2] = a2 + w * h1 - a1 * h2 + a3 * h0
        y[3] = a3 + w * h2 + a1 * h1 - a2 * h0
        _normalise_quat(y, 0)
        it += 1
        err = _max_length_error(y, n, p_o, l_c, R, Rp, s)
    # velocities (R, s are those of the projected positions)
    _constraint_matrix(n, p_o, m_u, Io_inv, m_o, R, s, gb, hb, A)
    for i in range(n):
        jn = gb[i, 0] * y[7] + gb[i, 1] * y[8] + gb[i, 2] * y[9]
        for a in range(3):
            jn += s[i, a] * (y[10 + a] - y[vb + 3 * i + a])
        rhs[i] = jn
    if not _chol_solve(A, rhs, n, mu):
        return err, it, _SINGULAR
    for i in range(n):
        for a in range(3):
            y[7 + a] -= hb[i, a] * mu[i]
            y[10 + a] -= s[i, a] * mu[i] / m_o
            y[vb + 3 * i + a] += s[i, a] * mu[i] / m_u[i]
    return err, it, _OK


@_kernel
def _workspace(n):
    return (
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((n, 3)),
        np.empty((n, 3)),
        np.empty((n, 3)),
        np.empty((n, 3)),
        np.empty((n, n)),
        np.empty(n),
        np.empty(n),
        np.empty((n, 3)),
        np.empty((8, 3)),
    )


@_kernel
def towing_rk4_step(
    x, p_o, m_u, l_c, mats, scal, rigid, has_leader, p_wl, p_wo, f_u, f_l, tau_l, t_w, dt, n_sub, tol, max_iter
):
    """n_sub RK4 steps of dt with held inputs, each followed (rigid) by the projections.

    Returns (new state, x_dot at the new state, tensions (N) at the new state, max length error (m),
    max projection iterations over the substeps, status)."""
    n = p_o.shape[0]
    size = x.shape[0]
    R, Rl, Rp, s, gb, hb, A, rhs, lam, eta, v3 = _workspace(n)
    tension = np.zeros(n)
    k1 = np.empty(size)
    k2 = np.empty(size)
    k3 = np.empty(size)
    k4 = np.empty(size)
    tmp = np.empty(size)
    y = x.copy()
    lo = 13 + 6 * n
    status = _OK
    max_it = 0
    err = 0.0
    for _ in range(n_sub):
        st = _derivative(y, n, p_o, m_u, l_c, mats, scal, rigid, has_leader, p_wl, p_wo, f_u, f_l, tau_l, t_w,
                         k1, tension, R, Rl, Rp, s, gb, hb, A, rhs, lam, eta, v3)  # fmt: skip
        status = max(status, st)
        for i in range(size):
            tmp[i] = y[i] + 0.5 * dt * k1[i]
        st = _derivative(tmp, n, p_o, m_u, l_c, mats, scal, rigid, has_leader, p_wl, p_wo, f_u, f_l, tau_l, t_w,
                         k2, tension, R, Rl, Rp, s, gb, hb, A, rhs, lam, eta, v3)  # fmt: skip
        status = max(status, st)
        for i in range(size):
            tmp[i] = y[i] + 0.5 * dt * k2[i]
        st = _derivative(tmp, n, p_o, m_u, l_c, mats, scal, rigid, has_leader, p_wl, p_wo, f_u, f_l, tau_l, t_w,
                         k3, tension, R, Rl, Rp, s, gb, hb, A, rhs, lam, eta, v3)  # fmt: skip
        status = max(status, st)
        for i in range(size):
            tmp[i] = y[i] + dt * k3[i]
        st = _derivative(tmp, n, p_o, m_u, l_c, mats, scal, rigid, has_leader, p_wl, p_wo, f_u, f_l, tau_l, t_w,
                         k4, tension, R, Rl, Rp, s, gb, hb, A, rhs, lam, eta, v3)  # fmt: skip
        status = max(status, st)
        for i in range(size):
            y[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        _normalise_quat(y, 0)
        if has_leader:
            _normalise_quat(y, lo)
        if rigid and n > 0:
            err, it, st = _project(y, n, p_o, m_u, l_c, mats, scal[0], tol, max_iter, R, Rp, s, gb, hb, A, rhs, lam)
            status = max(status, st)
            max_it = max(max_it, it)
    st = _derivative(y, n, p_o, m_u, l_c, mats, scal, rigid, has_leader, p_wl, p_wo, f_u, f_l, tau_l, t_w,
                     k1, tension, R, Rl, Rp, s, gb, hb, A, rhs, lam, eta, v3)  # fmt: skip
    status = max(status, st)
    if n > 0:
        err = _max_length_error(y, n, p_o, l_c, R, Rp, s)
    for i in range(size):
        if not np.isfinite(y[i]):
            status = _NONFINITE
            break
    return y, k1, tension, err, max_it, status


@_kernel
def _derivative_once(x, p_o, m_u, l_c, mats, scal, rigid, has_leader, p_wl, p_wo, f_u, f_l, tau_l, t_w):
    n = p_o.shape[0]
    R, Rl, Rp, s, gb, hb, A, rhs, lam, eta, v3 = _workspace(n)
    out = np.empty(x.shape[0])
    tension = np.zeros(n)
    st = _derivative(x, n, p_o, m_u, l_c, mats, scal, rigid, has_leader, p_wl, p_wo, f_u, f_l, tau_l, t_w,
                     out, tension, R, Rl, Rp, s, gb, hb, A, rhs, lam, eta, v3)  # fmt: skip
    return out, tension, st


@_kernel
def _project_once(x, p_o, m_u, l_c, mats, m_o, tol, max_iter):
    n = p_o.shape[0]
    R, Rl, Rp, s, gb, hb, A, rhs, lam, eta, v3 = _workspace(n)
    y = x.copy()
    _normalise_quat(y, 0)
    err, it, st = _project(y, n, p_o, m_u, l_c, mats, m_o, tol, max_iter, R, Rp, s, gb, hb, A, rhs, lam)
    return y, err, it, st


@_kernel
def _elastic_once(x, p_o, l_c, k, c):
    n = p_o.shape[0]
    R, Rl, Rp, s, gb, hb, A, rhs, lam, eta, v3 = _workspace(n)
    _quat_to_rot(x, 0, R)
    om_w = v3[4]
    for a in range(3):
        om_w[a] = R[a, 0] * x[7] + R[a, 1] * x[8] + R[a, 2] * x[9]
    tension = np.zeros(n)
    _cable_geometry(x, n, p_o, R, Rp, s)
    _elastic_tensions(x, n, l_c, k, c, Rp, s, om_w, tension, eta)
    return tension, eta.copy()


# ----------------------------------------------------------------------------------------------------------------
# Python API
# ----------------------------------------------------------------------------------------------------------------


@dataclass(slots=True)
class StepResult:
    """What ``step`` returns; everything is evaluated at the end state with the held inputs.

    x                        (size,) the new state (layout: ``layout(spec)``)
    tension_N                (n,) N, single cables.  Elastic: >= 0.  Rigid: signed, negative = the rigid model is
                             pushing (a real cable would be slack), see ``rigid_pushing``
    payload_accel            (6,) [Omega_dot (rad/s^2, body); v_dot (m/s^2, world)]
    uav_accel                (n, 3) m/s^2, world
    leader_accel             (6,) [Omega_dot body; v_dot world] of the leader, or None
    constraint_error_m       max_i | |d_i| - l_i |, m (rigid: after projection; elastic: the largest stretch or sag)
    winch_tension_applied_N  (3,) N, the winch tensions after clipping negative commands to 0 (zeros: no leader)
    winch_clipped            (3,) bool, which winch commands were negative and clipped
    projection_iterations    rigid: the most Newton iterations any substep's coordinate projection needed
    """

    x: Array
    tension_N: Array
    payload_accel: Array
    uav_accel: Array
    leader_accel: Array | None
    constraint_error_m: float
    winch_tension_applied_N: Array
    winch_clipped: NDArray[np.bool_]
    projection_iterations: int = 0

    @property
    def rigid_pushing(self) -> NDArray[np.bool_]:
        """(n,) bool: cables whose (rigid-model) tension is negative."""
        return self.tension_N < 0.0


_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False
_NOT_CLIPPED = np.zeros(3, dtype=np.bool_)
_NOT_CLIPPED.flags.writeable = False


def _vec3(a, name: str) -> Array:
    if a is None:
        return _ZERO3
    out = np.asarray(a, dtype=np.float64)
    if out.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {out.shape}")
    return out


def _check_state(spec: TowingSpec, x) -> Array:
    x = np.ascontiguousarray(x, dtype=np.float64)
    size = BODY_STATE_SIZE * (2 if spec.leader is not None else 1) + 6 * spec.n
    if x.shape != (size,):
        raise ValueError(f"state must have shape ({size},), got {x.shape}")
    return x


def _inputs(spec: TowingSpec, uav_force_N, leader_force_N, leader_torque_Nm, winch_tension_N):
    """Validated kernel inputs; None leader inputs are zeros.  Kept lean: it runs once per step."""
    n = spec.n
    f_u = np.zeros((n, 3)) if uav_force_N is None else np.ascontiguousarray(uav_force_N, dtype=np.float64)
    if f_u.shape != (n, 3):
        if f_u.size == 0 and n == 0:
            f_u = np.zeros((0, 3))
        else:
            raise ValueError(f"uav_force_N must have shape ({n}, 3), got {f_u.shape}")
    f_l = _vec3(leader_force_N, "leader_force_N")
    tau_l = _vec3(leader_torque_Nm, "leader_torque_Nm")
    if winch_tension_N is None:
        t_w, clipped = _ZERO3, _NOT_CLIPPED
    else:
        t_cmd = _vec3(winch_tension_N, "winch_tension_N")
        clipped = t_cmd < 0.0  # a cable cannot push
        t_w = np.maximum(t_cmd, 0.0)
    if spec.leader is None and (f_l is not _ZERO3 or tau_l is not _ZERO3 or t_w is not _ZERO3):
        if f_l.any() or tau_l.any() or t_w.any() or clipped.any():
            raise ValueError("leader force, torque or winch tension given, but the spec has no leader body")
    return f_u, f_l, tau_l, t_w, clipped


def _raise_status(status: int) -> None:
    if status == _NONFINITE:
        raise FloatingPointError("towing physics diverged (non-finite state): reduce dt_s for stiff cables")
    if status == _SINGULAR:
        raise FloatingPointError("rigid cable constraints are singular (a cable of zero length)")


def step(
    spec: TowingSpec,
    x: Array,
    uav_force_N: Array | None,
    leader_force_N: Array | None,
    leader_torque_Nm: Array | None,
    winch_tension_N: Array | None,
    dt_s: float,
    n_sub: int,
) -> StepResult:
    """Advance the state ``x`` by ``n_sub`` RK4 steps of ``dt_s`` seconds with the inputs held.

    uav_force_N       (n, 3) N, world: the commanded force F_i on each UAV (gravity is added here); None = 0
    leader_force_N    (3,) N, world, on the leader CoG (gravity added here); None = 0
    leader_torque_Nm  (3,) N m, leader body axes; None = 0
    winch_tension_N   (3,) N, the three winch cable tensions; negative commands are clipped to 0 and reported
                      (``winch_clipped``); None = 0.  Leader inputs must be None/0 if the spec has no leader.
    Raises FloatingPointError if the state becomes non-finite or the rigid constraints become singular.
    """
    x = _check_state(spec, x)
    f_u, f_l, tau_l, t_w, clipped = _inputs(spec, uav_force_N, leader_force_N, leader_torque_Nm, winch_tension_N)
    p_o, m_u, l_c, mats, scal, rigid, has_leader, p_wl, p_wo = spec.kernel_args
    y, xdot, tension, err, iters, status = towing_rk4_step(
        x, p_o, m_u, l_c, mats, scal, rigid, has_leader, p_wl, p_wo, f_u, f_l, tau_l, t_w,
        float(dt_s), int(n_sub), float(spec.projection_tol), PROJECTION_MAX_ITER,
    )  # fmt: skip
    _raise_status(status)
    n = spec.n
    lo = BODY_STATE_SIZE + 6 * n
    return StepResult(
        x=y,
        tension_N=tension,
        payload_accel=xdot[7:13],
        uav_accel=xdot[13 + 3 * n : lo].reshape(n, 3),
        leader_accel=xdot[lo + 7 : lo + 13] if has_leader else None,
        constraint_error_m=float(err),
        winch_tension_applied_N=t_w.copy(),
        winch_clipped=clipped.copy(),
        projection_iterations=int(iters),
    )


def derivative(
    spec: TowingSpec,
    x: Array,
    uav_force_N: Array | None,
    leader_force_N: Array | None = None,
    leader_torque_Nm: Array | None = None,
    winch_tension_N: Array | None = None,
) -> tuple[Array, Array]:
    """The continuous-time right-hand side: (x_dot (size,), single-cable tensions (n,) N) at ``x``.

    Rigid: the constrained dynamics (C-11) with the multipliers eliminated; tensions signed. Inputs as in ``step``.
    """
    x = _check_state(spec, x)
    f_u, f_l, tau_l, t_w, _ = _inputs(spec, uav_force_N, leader_force_N, leader_torque_Nm, winch_tension_N)
    out, tension, status = _derivative_once(x, *spec.kernel_args, f_u, f_l, tau_l, t_w)
    _raise_status(status)
    return out, tension


def project(spec: TowingSpec, x: Array) -> tuple[Array, float, int]:
    """Rigid cables: project ``x`` onto the constraints (positions iterated, velocities once), as ``step`` does.

    Returns (projected state, max length error (m), Newton iterations).  The state is returned unchanged (quaternions
    normalised) for the elastic model.
    """
    x = _check_state(spec, x).copy()
    if not spec.rigid or spec.n == 0:
        for sl in (layout(spec).payload_q, layout(spec).leader_q):
            if sl is not None:
                x[sl] /= np.linalg.norm(x[sl])
        return x, 0.0, 0
    p_o, m_u, l_c, mats, scal, *_ = spec.kernel_args
    y, err, it, status = _project_once(x, p_o, m_u, l_c, mats, scal[0], spec.projection_tol, PROJECTION_MAX_ITER)
    _raise_status(status)
    L = layout(spec)
    if L.has_leader:
        y[L.leader_q] /= np.linalg.norm(y[L.leader_q])
    return y, float(err), int(it)


def initial_state(
    spec: TowingSpec,
    payload_q: Array,
    payload_r: Array,
    payload_omega: Array,
    payload_v: Array,
    uav_pos: Array,
    uav_vel: Array,
    leader_state: Array | None = None,
    *,
    project_onto_constraints: bool = True,
) -> Array:
    """The flat state from its parts (quaternions normalised).

    payload_q (4,) w, x, y, z body -> world; payload_r (3,) m world; payload_omega (3,) rad/s body;
    payload_v (3,) m/s world; uav_pos, uav_vel (n, 3) world; leader_state (13,) [q, r, Omega, v] of the leader
    (required iff the spec has a leader).  Rigid cables: the state is projected onto the constraints (positions in
    the mass metric, then velocities) unless ``project_onto_constraints=False``; a state that violates them grossly
    is moved accordingly, so give cable-consistent positions (``r_i = r_o + R_o p_i + l_i eta_i``).
    """
    L = layout(spec)
    x = np.zeros(L.size)
    x[L.payload_q] = frozen_array(payload_q, (4,), "payload_q")
    x[L.payload_r] = frozen_array(payload_r, (3,), "payload_r")
    x[L.payload_omega] = frozen_array(payload_omega, (3,), "payload_omega")
    x[L.payload_v] = frozen_array(payload_v, (3,), "payload_v")
    x[L.uav_pos] = frozen_array(uav_pos, (L.n, 3), "uav_pos").ravel()
    x[L.uav_vel] = frozen_array(uav_vel, (L.n, 3), "uav_vel").ravel()
    if L.has_leader:
        if leader_state is None:
            raise ValueError("the spec has a leader body: give leader_state (13,)")
        x[L.leader] = frozen_array(leader_state, (13,), "leader_state")
    elif leader_state is not None:
        raise ValueError("leader_state given, but the spec has no leader body")
    for sl in (L.payload_q, L.leader_q):
        if sl is not None:
            nq = np.linalg.norm(x[sl])
            if nq == 0.0:
                raise ValueError("a quaternion must be non-zero")
            x[sl] /= nq
    if project_onto_constraints and spec.rigid and L.n > 0:
        x, _, _ = project(spec, x)
    return x


def cable_forces_elastic(
    spec: TowingSpec,
    payload_q: Array,
    payload_r: Array,
    payload_omega: Array,
    payload_v: Array,
    uav_pos: Array,
    uav_vel: Array,
) -> tuple[Array, Array, Array]:
    """The elastic (pull-only spring-damper) cable forces for any vehicle model, e.g. a 6-DoF JSBSim coupling.

    Arguments as in ``initial_state`` (uav_pos/uav_vel (n, 3) world: the cable's end on each vehicle).  Uses
    ``spec.stiffness_N_m``, ``spec.damping_N_s_m`` and ``spec.cable_length_m`` whatever ``spec.cable_model`` is.
    Returns (force on each UAV (n, 3) N world = ``-T_i eta_i``, force on the payload at each attachment point
    (n, 3) N world = ``+T_i eta_i``, tension (n,) N >= 0).  The payload wrench at the CoG is
    ``sum_i adjoint_transpose(R_o, p)[i] @ force_on_payload[i]``.
    """
    n = spec.n
    x = np.zeros(13 + 6 * n)
    x[0:4] = payload_q
    x[0:4] /= np.linalg.norm(x[0:4])
    x[4:7] = payload_r
    x[7:10] = payload_omega
    x[10:13] = payload_v
    x[13 : 13 + 3 * n] = np.asarray(uav_pos, dtype=np.float64).reshape(3 * n)
    x[13 + 3 * n :] = np.asarray(uav_vel, dtype=np.float64).reshape(3 * n)
    p_o, _, l_c, *_ = spec.kernel_args
    tension, eta = _elastic_once(x, p_o, l_c, float(spec.stiffness_N_m), float(spec.damping_N_s_m))
    f_payload = tension[:, None] * eta
    return -f_payload, f_payload, tension


def winch_cables(
    leader: LeaderBodySpec,
    payload_q: Array,
    payload_r: Array,
    payload_omega: Array,
    payload_v: Array,
    leader_q: Array,
    leader_r: Array,
    leader_omega: Array,
    leader_v: Array,
    tension_N: Array,
) -> tuple[Array, Array, Array]:
    """The three winch cables between a payload and the leader body outside the coupled kernel (the SITL
    server steps the bodies apart, as it does with ``cable_forces_elastic``): the same force law as ``step``.

    Poses and twists as in ``initial_state`` (q Hamilton body -> world, r m world, Omega rad/s body, v m/s
    world), ``tension_N`` (3,) the winch tensions (negative commands pull nothing: clipped to 0 as ``step``
    does).  Returns (force on the payload at each ``attach_payload_m`` point (3, 3) N world
    = ``+T_j rho_bar_j``, the leader gets the negative at ``attach_leader_m``; cable lengths ``|rho_j|`` (3,) m;
    their rates d|rho_j|/dt (3,) m/s), with ``rho_j`` of 6-1 (``winch_geometry``)."""
    rho_bar, length, rate = winch_geometry(
        leader, quat_to_dcm(np.asarray(payload_q, dtype=float)), payload_r, payload_omega, payload_v,
        quat_to_dcm(np.asarray(leader_q, dtype=float)), leader_r, leader_omega, leader_v,
    )  # fmt: skip
    t = np.maximum(np.asarray(tension_N, dtype=float), 0.0)
    return rho_bar * t[:, None], length, rate


def energy(spec: TowingSpec, x: Array) -> float:
    """Total mechanical energy, J: kinetic (translation + rotation of the payload and leader, UAV translation)
    + gravitational potential ``-m g z`` of every body (NED, z down) + for elastic cables ``1/2 k (L - l)^2`` of the
    taut ones.  Inputs (UAV and leader forces, winch tensions, damping) are not part of it: they do work on it."""
    x = _check_state(spec, x)
    st = unpack(spec, x)
    g = spec.gravity_m_s2
    I_o = np.asarray(spec.payload.inertia_kgm2, dtype=np.float64)
    m_o = float(spec.payload.mass_kg)
    e = 0.5 * st.payload_omega @ I_o @ st.payload_omega + 0.5 * m_o * st.payload_v @ st.payload_v
    e -= m_o * g * st.payload_r[2]
    e += 0.5 * float(np.sum(spec.uav_mass_kg * np.sum(st.uav_vel**2, axis=1)))
    e -= g * float(spec.uav_mass_kg @ st.uav_pos[:, 2])
    if spec.leader is not None:
        lb = spec.leader
        e += 0.5 * st.leader_omega @ lb.inertia_kgm2 @ st.leader_omega + 0.5 * lb.mass_kg * st.leader_v @ st.leader_v
        e -= lb.mass_kg * g * st.leader_r[2]
    if not spec.rigid and spec.n > 0:
        R = quat_to_dcm(st.payload_q / np.linalg.norm(st.payload_q))
        d = st.uav_pos - (st.payload_r + spec.payload.attachment_m @ R.T)
        stretch = np.maximum(np.linalg.norm(d, axis=1) - spec.cable_length_m, 0.0)
        e += 0.5 * spec.stiffness_N_m * float(stretch @ stretch)
    return float(e)


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel, so timing excludes it."""
    p = np.array([[1.0, 0.0, 0.0], [-0.5, 0.8, 0.0], [-0.5, -0.8, 0.0]])
    payload = PayloadModel(1.0, np.eye(3), p)
    lead = LeaderBodySpec(1.0, np.eye(3), p, p)
    for model in CABLE_MODELS:
        for leader in (None, lead):
            spec = TowingSpec(payload, np.ones(3), np.ones(3), cable_model=model, leader=leader)
            ls = None if leader is None else np.array([1.0, 0, 0, 0, 0, 0, -3.0, 0, 0, 0, 0, 0, 0])
            uav = p + np.array([0.0, 0.0, -1.0])
            x = initial_state(spec, [1.0, 0, 0, 0], np.zeros(3), np.zeros(3), np.zeros(3), uav, np.zeros((3, 3)), ls)
            step(spec, x, np.zeros((3, 3)), None, None, None, 1e-3, 1)
            derivative(spec, x, np.zeros((3, 3)))
            cable_forces_elastic(spec, [1.0, 0, 0, 0], np.zeros(3), np.zeros(3), np.zeros(3), uav, np.zeros((3, 3)))
