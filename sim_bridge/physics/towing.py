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
hot loop (derivative, constraint solve, RK4, projections) is compiled with numba (``towing_kernels``); call
``warm_up()`` once so that timing excludes compilation.  The parameters and the state layout are ``towing_spec``'s;
this module is the Python API over both (and re-exports their public names).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim_bridge.physics.towing_kernels import (
    derivative_once,
    elastic_once,
    project_once,
    raise_status,
    towing_rk4_step,
)
from sim_bridge.physics.towing_spec import (
    BODY_STATE_SIZE,
    CABLE_MODELS,
    PROJECTION_MAX_ITER,
    TowingLayout,
    TowingSpec,
    TowingState,
    layout,
    unpack,
)
from towline.arrays import frozen_array
from towline.attitude import quat_to_dcm
from towline.payload import PayloadModel
from towline.winch_geometry import LeaderBodySpec, winch_geometry

Array = NDArray[np.float64]

__all__ = [  # the spec and layout live in towing_spec, the kernels in towing_kernels; importable from here too
    "BODY_STATE_SIZE", "CABLE_MODELS", "PROJECTION_MAX_ITER", "StepResult", "TowingLayout", "TowingSpec",
    "TowingState", "cable_forces_elastic", "derivative", "energy", "initial_state", "layout", "project", "step",
    "towing_rk4_step", "unpack", "warm_up", "winch_cables",
]  # fmt: skip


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
    raise_status(status)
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
    out, tension, status = derivative_once(x, *spec.kernel_args, f_u, f_l, tau_l, t_w)
    raise_status(status)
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
    y, err, it, status = project_once(x, p_o, m_u, l_c, mats, scal[0], spec.projection_tol, PROJECTION_MAX_ITER)
    raise_status(status)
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
    tension, eta = elastic_once(x, p_o, l_c, float(spec.stiffness_N_m), float(spec.damping_N_s_m))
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
