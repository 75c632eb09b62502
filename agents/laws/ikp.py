"""The Inverse Kinematics Problem (IKP) of thesis section 6-2: from a desired payload
attitude to the leader's reference signals (6-11).

A single leader tows the payload by three extendable cables.  Given the desired
payload attitude ``R_o,des`` and the vertical offset ``dz`` (Definition 6-2.1), find
the leader yaw ``psi``, the planar offset ``dx, dy`` and the cable tensions
``lambda_i`` that put the payload in static equilibrium (6-2).  The cable lengths,
directions and the load on the leader then follow (6-11).

Conventions: world NED (z down, gravity ``+g e3``), ``R`` maps body to world.  The
payload hangs below the leader, ``r_o^l = r_o - r_l = [dx, dy, dz]`` with ``dz > 0``.
The cable vector (6-3) runs from the payload attachment point to the leader's,

    rho_i = R_z(psi) p_i^l - R_o,des p_i^o - [dx, dy, dz],

and a tension ``lambda_i >= 0`` pulls the payload along ``rho_bar_i = rho_i / |rho_i|``.

The unknowns are ``X = [psi, dx, dy, lambda_1, lambda_2, lambda_3]`` (6-6); note the
last three are tensions (N), not lengths.  The residual ``c(Theta, X)`` (6-7) stacks
the force balance (world frame) and the torque balance about the CoG (payload body
frame, as the thesis writes it).

With follower UAV the caller passes ``m_o / n_agents`` as the payload mass (section
6-4).  Pure functions, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from towline.attitude import axis_angle_to_dcm, dcm_to_quat, hat, so3_exp

Array = NDArray[np.float64]

_E3 = np.array([0.0, 0.0, 1.0])
_HAT_E3 = hat(_E3)
# Relative singular-value floor below which J is treated as singular (the step of (6-10) is undefined).
_SINGULAR_RCOND = 1e-12
_CONTINUATION_SUBSTEPS = 10
_CONTINUATION_MAX_SUBSTEPS = 320
_DIVERGED_FACTOR = 100.0


@dataclass(frozen=True)
class IkpGeometry:
    """Constant parameters Theta (6-5) apart from the attitude and ``dz``."""

    attach_leader_m: Array  # (3, 3) rows p_i^l, leader body frame
    attach_payload_m: Array  # (3, 3) rows p_i^o, payload body frame (from the payload CoG)
    payload_mass_kg: float  # with followers the caller passes m_o / n_agents (section 6-4)
    gravity_m_s2: float = 9.81

    @property
    def weight_N(self) -> float:
        return float(self.payload_mass_kg * self.gravity_m_s2)


@dataclass(frozen=True)
class IkpSolution:
    """Result of ``solve_ikp`` (the reference signals of (6-11))."""

    converged: bool  # ||c|| < tol, every tension >= -tol and (require_stable) a stable equilibrium
    iterations: int  # Gauss-Newton steps spent in the call (a failed direct attempt and all substeps included)
    residual_norm: float  # ||c(Theta, X*)||
    leader_yaw_rad: float  # psi*, wrapped to [-pi, pi]
    offset_m: Array  # (3,) [dx, dy, dz] = r_o - r_l
    tensions_N: Array  # (3,) lambda*
    cable_lengths_m: Array  # (3,) l_i = |rho_i|
    cable_dirs: Array  # (3, 3) rows rho_bar_i,des (unit, world frame, payload point -> leader point)
    leader_force_N: Array  # (3,) F_l^* = -sum rho_bar lambda (= m_o g e3) (6-11)
    leader_torque_Nm: Array  # (3,) tau_l^* = -sum hat(p_i^l) R_z^T rho_bar lambda (6-11), leader body frame
    continuation_steps: int  # attitude substeps of the continuation; 0 if the direct solve converged
    stable: bool = True  # a strict minimum of the payload's potential energy at these cable lengths
    min_stiffness: float = float("nan")  # smallest eigenvalue of equilibrium_stiffness (its sign is what counts)
    message: str = ""  # why it failed (empty on success)

    @property
    def x(self) -> Array:
        """The solution vector X* = [psi, dx, dy, lambda_1..3] (6-6)."""
        return np.concatenate([[self.leader_yaw_rad], self.offset_m[:2], self.tensions_N])


def rot_z(psi: float) -> Array:
    """R_z(psi) of (6-4)."""
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def cable_vectors(geom: IkpGeometry, R_o_des: Array, dz: float, X: Array) -> Array:
    """rho_i of (6-3), rows (3, 3), world frame."""
    X = np.asarray(X, dtype=float)
    d = np.array([X[1], X[2], dz])
    return geom.attach_leader_m @ rot_z(X[0]).T - geom.attach_payload_m @ np.asarray(R_o_des).T - d


def ikp_residual(geom: IkpGeometry, R_o_des: Array, dz: float, X: Array) -> Array:
    """c(Theta, X) of (6-7): [sum rho_bar_i lambda_i + m g e3 ; sum hat(p_i^o) R_o^T rho_bar_i lambda_i] (6,)."""
    X = np.asarray(X, dtype=float)
    R_o_des = np.asarray(R_o_des, dtype=float)
    rho = cable_vectors(geom, R_o_des, dz, X)
    u = rho / np.linalg.norm(rho, axis=1, keepdims=True)
    lam = X[3:6]
    f = u.T @ lam + geom.weight_N * _E3
    u_body = u @ R_o_des  # rows R_o^T rho_bar_i
    tau = np.cross(geom.attach_payload_m, u_body).T @ lam
    return np.concatenate([f, tau])


def ikp_jacobian(geom: IkpGeometry, R_o_des: Array, dz: float, X: Array) -> Array:
    """Analytic d c / d X (6-9), (6, 6).

    With ``P_i = (I - u_i u_i^T) / |rho_i|`` (derivative of the unit vector),
    ``d rho_i / d psi = hat(e3) R_z p_i^l``, ``d rho_i / d dx = -e1``, ``d rho_i / d dy = -e2``
    and ``d (rho_bar_i lambda_i) / d lambda_i = rho_bar_i``.
    """
    X = np.asarray(X, dtype=float)
    R_o_des = np.asarray(R_o_des, dtype=float)
    Rz = rot_z(X[0])
    rho = cable_vectors(geom, R_o_des, dz, X)
    n = np.linalg.norm(rho, axis=1)
    u = rho / n[:, None]
    lam = X[3:6]
    J = np.zeros((6, 6))
    for i in range(3):
        P = (np.eye(3) - np.outer(u[i], u[i])) / n[i]
        drho = np.zeros((3, 3))  # columns: d rho_i / d (psi, dx, dy)
        drho[:, 0] = _HAT_E3 @ Rz @ geom.attach_leader_m[i]
        drho[0, 1] = -1.0
        drho[1, 2] = -1.0
        dF = lam[i] * P @ drho  # d (rho_bar_i lambda_i) / d (psi, dx, dy)
        T = hat(geom.attach_payload_m[i]) @ R_o_des.T
        J[:3, :3] += dF
        J[3:, :3] += T @ dF
        J[:3, 3 + i] = u[i]
        J[3:, 3 + i] = T @ u[i]
    return J


def default_guess(geom: IkpGeometry) -> Array:
    """The symmetric guess of 6-2-4: psi = dx = dy = 0, equal tensions m g / 3 (knowingly
    ignoring the cable inclination, as the thesis does in 6-2-5)."""
    return np.array([0.0, 0.0, 0.0] + [geom.weight_N / 3.0] * 3)


def _gauss_newton(geom, R, dz, x0, tol, max_iter) -> tuple[Array, int, float, str]:
    """Proposition 6-2.1 from ``x0``.  Returns (X, iterations, ||c||, failure message or "")."""
    x = np.array(x0, dtype=float)
    size = np.linalg.norm(np.vstack([geom.attach_leader_m, geom.attach_payload_m]), axis=1).max()
    scale = dz + 2.0 * size
    for k in range(max_iter + 1):
        c = ikp_residual(geom, R, dz, x)
        cn = float(np.linalg.norm(c))
        if not np.isfinite(cn):
            return x, k, cn, "residual is not finite (a cable of zero length?)"
        if cn < tol:  # step 3
            return x, k, cn, ""
        if np.linalg.norm(cable_vectors(geom, R, dz, x), axis=1).max() > _DIVERGED_FACTOR * scale:
            return x, k, cn, f"diverged (a cable longer than {_DIVERGED_FACTOR:g} x the system size)"
        if k == max_iter:
            break
        J = ikp_jacobian(geom, R, dz, x)
        s = np.linalg.svd(J, compute_uv=False)
        if not s[-1] > _SINGULAR_RCOND * s[0]:
            return x, k, cn, f"singular Jacobian (sigma_min/sigma_max = {s[-1] / s[0]:.1e})"
        # Step 4: dX = -(J^T J)^-1 J^T c, the minimiser of (6-8); lstsq computes it without forming J^T J.
        dx = np.linalg.lstsq(J, -c, rcond=None)[0]
        x = x + dx  # step 5
    return x, max_iter, cn, f"no convergence in {max_iter} iterations (||c|| = {cn:.3e})"


def _log_so3(R: Array) -> Array:
    """Rotation vector phi with so3_exp(phi) = R, |phi| in [0, pi]."""
    q = dcm_to_quat(R)  # w >= 0
    v = q[1:]
    nv = np.linalg.norm(v)
    if nv < 1e-15:
        return np.zeros(3)
    return 2.0 * np.arctan2(nv, q[0]) * v / nv


def equilibrium_stiffness(geom: IkpGeometry, R_o_des: Array, dz: float, X: Array) -> Array:
    """Eigenvalues (3,), ascending, of the reduced Hessian of the payload's potential energy
    on the manifold of payload poses that keep the three cable lengths, at the pose of X
    with the leader held fixed.

    Not in the thesis: a root of (6-7) with non-negative tensions is an equilibrium, but the
    payload only *hangs* there if it is a strict local minimum of ``U = -m g e3 . r_o``
    (NED) subject to ``|rho_i| = l_i`` (Lagrange-Dirichlet).  Pose perturbation
    ``r_o + dr``, ``exp(hat(phi)) R_o``; constraint ``h_i = (|rho_i|^2 - l_i^2)/2`` with
    gradient ``-[rho_i ; p_i x rho_i]`` and Hessian ``A_i^T A_i + diag(0, (rho_i.p_i) I -
    sym(rho_i p_i^T))``, ``A_i = [I, -hat(p_i)]``, ``p_i = R_o p_i^o``; the multipliers
    are ``mu_i = -lambda_i / l_i``, so the Lagrangian Hessian is ``sum lambda_i / l_i H_i``,
    projected on the null space of the constraint gradients.  All positive: stable.  The
    values mix units (m and rad); only their signs are invariant.
    """
    X = np.asarray(X, dtype=float)
    R_o_des = np.asarray(R_o_des, dtype=float)
    rho = cable_vectors(geom, R_o_des, dz, X)
    lengths = np.linalg.norm(rho, axis=1)
    p_w = geom.attach_payload_m @ R_o_des.T
    H = np.zeros((6, 6))
    G = np.zeros((3, 6))
    for i in range(3):
        A = np.hstack([np.eye(3), -hat(p_w[i])])
        Hi = A.T @ A
        Hi[3:, 3:] += (rho[i] @ p_w[i]) * np.eye(3) - 0.5 * (np.outer(rho[i], p_w[i]) + np.outer(p_w[i], rho[i]))
        H += X[3 + i] / lengths[i] * Hi
        G[i] = -np.concatenate([rho[i], np.cross(p_w[i], rho[i])])
    N = np.linalg.svd(G)[2][3:].T  # orthonormal basis of the tangent space (6, 3)
    return np.linalg.eigvalsh(N.T @ H @ N)


def _make_solution(geom, R, dz, x, iterations, cn, steps, message, tol, require_stable) -> IkpSolution:
    rho = cable_vectors(geom, R, dz, x)
    lengths = np.linalg.norm(rho, axis=1)
    u = rho / lengths[:, None]
    lam = np.array(x[3:6], dtype=float)
    psi = float(np.arctan2(np.sin(x[0]), np.cos(x[0])))
    Rz = rot_z(psi)
    k_min = float(equilibrium_stiffness(geom, R, dz, x)[0]) if np.all(np.isfinite(x)) else float("nan")
    stable = bool(k_min > 0.0)
    # A tension within the residual tolerance of zero is zero at the solution precision (a slack cable).
    if not message and np.any(lam < -tol):
        message = f"the equilibrium found needs a pushing cable: tensions {np.array2string(lam, precision=3)} N"
    if not message and require_stable and not stable:
        message = f"the equilibrium found is unstable (min stiffness eigenvalue {k_min:.3g})"
    forces = u * lam[:, None]
    return IkpSolution(
        converged=not message,
        iterations=int(iterations),
        residual_norm=float(cn),
        leader_yaw_rad=psi,
        offset_m=np.array([x[1], x[2], dz], dtype=float),
        tensions_N=lam,
        cable_lengths_m=lengths,
        cable_dirs=u,
        leader_force_N=-forces.sum(axis=0),
        leader_torque_Nm=-np.cross(geom.attach_leader_m, forces @ Rz).sum(axis=0),
        continuation_steps=int(steps),
        stable=stable,
        min_stiffness=k_min,
        message=message,
    )


def solve_ikp(
    geom: IkpGeometry,
    R_o_des: Array,
    dz: float,
    x0: Array | None = None,
    tol: float = 1e-8,
    max_iter: int = 50,
    require_stable: bool = True,
) -> IkpSolution:
    """Solve the IKP (Proposition 6-2.1), with attitude continuation as the fallback.

    First the Gauss-Newton iteration from ``x0`` (default: the symmetric guess).  It fails
    if it does not reach ``||c|| < tol`` in ``max_iter`` steps, meets a singular Jacobian
    or diverges, or ends at a root that needs a pushing cable (``lambda_i < -tol``) or,
    with ``require_stable``, at an unstable equilibrium (``equilibrium_stiffness``: (6-7)
    has several roots, e.g. with the cables twisted by the leader yaw, that the payload
    cannot hang at).  Then the desired attitude is moved from the identity to ``R_o_des``
    along the geodesic ``so3_exp(s log R_o_des)`` in N equal substeps (N = 10, doubled up
    to 320 while a substep fails), each solved from the previous solution, the first from
    the symmetric guess (the incremental change suggested at the end of 6-2-4): this
    follows the branch of roots connected to the plain hanging rest.  ``converged`` is
    False, with ``message`` saying why, when that also gives no valid equilibrium.
    """
    R = np.asarray(R_o_des, dtype=float)
    if not dz > 0.0:
        raise ValueError("dz must be > 0: the payload hangs below the leader (NED)")

    def finish(x, it, cn, steps, msg):
        return _make_solution(geom, R, dz, x, it, cn, steps, msg, tol, require_stable)

    start = default_guess(geom) if x0 is None else np.asarray(x0, dtype=float)
    x, it, cn, msg = _gauss_newton(geom, R, dz, start, tol, max_iter)
    direct = finish(x, it, cn, 0, msg)
    if direct.converged:
        return direct
    total = it
    phi = _log_so3(R)
    n_sub = _CONTINUATION_SUBSTEPS
    while True:
        xk, sub_msg = default_guess(geom), ""
        for j in range(1, n_sub + 1):
            xk, itj, cn, sub_msg = _gauss_newton(geom, so3_exp(phi * (j / n_sub)), dz, xk, tol, max_iter)
            total += itj
            if sub_msg:
                sub_msg = f"substep {j}/{n_sub}: {sub_msg}"
                break
        if not sub_msg:
            sol = finish(xk, total, cn, n_sub, "")
            if sol.converged:
                return sol
            # The branch reached an invalid root; more substeps follow the same branch.
            return finish(xk, total, cn, n_sub, f"direct solve: {direct.message}; continuation: {sol.message}")
        if 2 * n_sub > _CONTINUATION_MAX_SUBSTEPS:
            break
        n_sub *= 2
    # Report the failed direct attempt's end point (the continuation's X is only for an intermediate attitude).
    return finish(x, total, direct.residual_norm, n_sub, f"direct solve: {direct.message}; continuation: {sub_msg}")


def solve_ikp_sequence(
    geom: IkpGeometry, axis: Array, angles_rad: Array, dz: float, tol: float = 1e-8
) -> list[IkpSolution]:
    """The IKP along a sequence of rotations about one axis (the 6-2-5 example), each
    warm-started from the previous solution (the first from the symmetric guess).  A
    failed step does not seed the next one."""
    out: list[IkpSolution] = []
    x0 = None
    for a in np.asarray(angles_rad, dtype=float).ravel():
        sol = solve_ikp(geom, axis_angle_to_dcm(np.asarray(axis, dtype=float), a), dz, x0=x0, tol=tol)
        out.append(sol)
        if sol.converged:
            x0 = sol.x
    return out


def leader_reference(sol: IkpSolution, r_o_des: Array) -> tuple[Array, Array]:
    """Leader reference position and attitude of (6-11): (r_l,des (3,), R_l,des = R_z(psi*) (3, 3))."""
    # Erratum: (6-11) prints r_l,des = r_o,des + [dx, dy, dz]; with r_o^l = r_o - r_l = [dx, dy, dz] (6-3)
    # the consistent form is r_l,des = r_o,des - [dx, dy, dz], which puts the leader above the payload in NED.
    r_l = np.asarray(r_o_des, dtype=float) - sol.offset_m
    return r_l, rot_z(sol.leader_yaw_rad)


def default_geometry_6_2_5(payload_mass_kg: float = 10.0, cog_offset_m=(0.0, 0.0, 0.0)) -> IkpGeometry:
    """Geometry of the numerical example 6-2-5: leader points on a 0.5 m circle, payload
    points on a 0.9 m circle, both at 0, 120, 240 deg (cable i joins the i-th points).

    The CoG offset follows (C-1): ``p_i^o = ring_i + b``, i.e. the ring centre lies at
    ``b`` from the payload CoG (the CoG at ``-b`` from the ring centre)."""
    th = np.radians([0.0, 120.0, 240.0])
    ring = np.stack([np.cos(th), np.sin(th), np.zeros(3)], axis=-1)
    return IkpGeometry(
        attach_leader_m=0.5 * ring,
        attach_payload_m=0.9 * ring + np.asarray(cog_offset_m, dtype=float),
        payload_mass_kg=float(payload_mass_kg),
    )


def as_json(sol: IkpSolution) -> dict:
    """A JSON-ready summary (plain floats and lists)."""
    return {
        "converged": bool(sol.converged),
        "iterations": int(sol.iterations),
        "residual_norm": float(sol.residual_norm),
        "cable_lengths_m": [float(v) for v in sol.cable_lengths_m],
        "tensions_N": [float(v) for v in sol.tensions_N],
        "leader_yaw_deg": float(np.degrees(sol.leader_yaw_rad)),
        "leader_offset_m": [float(v) for v in -sol.offset_m],  # r_l - r_o
        "offset_payload_from_leader_m": [float(v) for v in sol.offset_m],  # r_o - r_l
        "continuation_steps": int(sol.continuation_steps),
        "stable": bool(sol.stable),
        "message": sol.message,
    }


def format_solution(sol: IkpSolution) -> str:
    """Human-readable summary for the ``towline ikp`` CLI."""

    def vec(v) -> str:
        return "[" + ", ".join(f"{x:.4f}" for x in v) + "]"

    lines = [
        f"converged:          {sol.converged}" + (f"  ({sol.message})" if sol.message else ""),
        f"iterations:         {sol.iterations}"
        + (f"  (continuation, {sol.continuation_steps} substeps)" if sol.continuation_steps else ""),
        f"residual_norm:      {sol.residual_norm:.3e}",
        f"cable_lengths_m:    {vec(sol.cable_lengths_m)}",
        f"tensions_N:         {vec(sol.tensions_N)}",
        f"leader_yaw_deg:     {np.degrees(sol.leader_yaw_rad):.4f}",
        f"leader_offset_m:    {vec(-sol.offset_m)}  (r_l - r_o, NED: the leader above the payload)",
    ]
    return "\n".join(lines)
