"""The towing physics' compiled kernels (``sim_bridge.physics.towing``: the model, its conventions and the Python
API that calls these): the derivative of the coupled system (C-2..C-11, 6-12, 6-13), the rigid cables' Cholesky
solve and projections, RK4 with held inputs (``towing_rk4_step``, which the lockstep study's compiled loops call
directly).  Arguments are the flat state (``towing_spec.layout``) and ``TowingSpec.kernel_args``."""

from __future__ import annotations

import numpy as np
from numba import njit

# status codes returned by the kernels
STATUS_OK = 0
STATUS_SINGULAR = 1  # J M^-1 J^T not positive definite: a rigid cable of zero length
STATUS_NONFINITE = 2  # the state became inf/NaN: the step is too large for the stiffness, or the inputs are not finite


# numpy's floating-point error model: a diverging state becomes inf/NaN (reported as STATUS_NONFINITE) instead of
# raising ZeroDivisionError from inside the kernel, and divisions need no zero checks
_kernel = njit(cache=True, error_model="numpy")


@_kernel
def quat_to_rot(x, o, R):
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
def quat_dot(x, o, om, out):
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
def _leader_terms(x, n, mats, scal, R, Rl, p_wl, p_wo, f_l, tau_l, t_w, out, v3):
    """The leader body (6-12) and its three winch cables (6-1, 6-13): its x_dot into ``out``; the winch forces and
    torques added to the payload's rows v3[0] (torque, body) and v3[1] (force, world)."""
    g = scal[1]
    lo = 13 + 6 * n
    Il = mats[4]
    Il_inv = mats[5]
    m_l = scal[4]
    quat_to_rot(x, lo, Rl)
    oml = x[lo + 7 : lo + 10]
    tq = v3[0]
    fo = v3[1]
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
    quat_dot(x, lo, oml, out)
    for a in range(3):
        out[lo + 4 + a] = x[lo + 10 + a]
        out[lo + 7 + a] = Il_inv[a, 0] * tl[0] + Il_inv[a, 1] * tl[1] + Il_inv[a, 2] * tl[2]
        out[lo + 10 + a] = fl[a] / m_l


@_kernel
def _rigid_terms(x, n, p_o, m_u, mats, m_o, R, Rp, s, gb, hb, A, rhs, lam, out, tension, v3):
    """The rigid cables' multipliers (C-9..C-11: ``(J M^-1 J^T) lambda = J M^-1 F + b``) and their constraint
    forces ``-J^T lambda`` added to the payload's v3[0], v3[1] and the UAVs' force slots of ``out``; returns the
    status (STATUS_SINGULAR: the multipliers are then 0)."""
    tq = v3[0]
    fo = v3[1]
    om_w = v3[4]
    vb = 13 + 3 * n
    _constraint_matrix(n, p_o, m_u, mats[1], m_o, R, s, gb, hb, A)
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
    status = STATUS_OK
    if not _chol_solve(A, rhs, n, lam):
        status = STATUS_SINGULAR
        for i in range(n):
            lam[i] = 0.0
    # constraint forces -J^T lambda: -g_i lam (torque), -s_i lam (payload force), +s_i lam (UAV i)
    for i in range(n):
        for a in range(3):
            tq[a] -= gb[i, a] * lam[i]
            fo[a] -= s[i, a] * lam[i]
            out[vb + 3 * i + a] += s[i, a] * lam[i]
        tension[i] = lam[i] * np.sqrt(s[i, 0] * s[i, 0] + s[i, 1] * s[i, 1] + s[i, 2] * s[i, 2])
    return status


@_kernel
def _elastic_terms(x, n, p_o, l_c, scal, R, Rp, s, out, tension, eta, v3):
    """The elastic cables' tensions and their forces on the payload (v3[0], v3[1]) and the UAVs (``out``)."""
    tq = v3[0]
    fo = v3[1]
    vb = 13 + 3 * n
    _elastic_tensions(x, n, l_c, scal[2], scal[3], Rp, s, v3[4], tension, eta)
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
    quat_to_rot(x, 0, R)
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
        _leader_terms(x, n, mats, scal, R, Rl, p_wl, p_wo, f_l, tau_l, t_w, out, v3)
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
    status = STATUS_OK
    if rigid and n > 0:
        status = _rigid_terms(x, n, p_o, m_u, mats, m_o, R, Rp, s, gb, hb, A, rhs, lam, out, tension, v3)
    elif n > 0:
        _elastic_terms(x, n, p_o, l_c, scal, R, Rp, s, out, tension, eta, v3)
    for i in range(n):
        for a in range(3):
            out[vb + 3 * i + a] /= m_u[i]
    quat_dot(x, 0, om, out)
    for a in range(3):
        out[4 + a] = x[10 + a]
        out[7 + a] = Io_inv[a, 0] * tq[0] + Io_inv[a, 1] * tq[1] + Io_inv[a, 2] * tq[2]
        out[10 + a] = fo[a] / m_o
    return status


@_kernel
def _max_length_error(x, n, p_o, l_c, R, Rp, s):
    quat_to_rot(x, 0, R)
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
            return err, it, STATUS_SINGULAR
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
        return err, it, STATUS_SINGULAR
    for i in range(n):
        for a in range(3):
            y[7 + a] -= hb[i, a] * mu[i]
            y[10 + a] -= s[i, a] * mu[i] / m_o
            y[vb + 3 * i + a] += s[i, a] * mu[i] / m_u[i]
    return err, it, STATUS_OK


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
    status = STATUS_OK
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
            status = STATUS_NONFINITE
            break
    return y, k1, tension, err, max_it, status


@_kernel
def derivative_once(x, p_o, m_u, l_c, mats, scal, rigid, has_leader, p_wl, p_wo, f_u, f_l, tau_l, t_w):
    n = p_o.shape[0]
    R, Rl, Rp, s, gb, hb, A, rhs, lam, eta, v3 = _workspace(n)
    out = np.empty(x.shape[0])
    tension = np.zeros(n)
    st = _derivative(x, n, p_o, m_u, l_c, mats, scal, rigid, has_leader, p_wl, p_wo, f_u, f_l, tau_l, t_w,
                     out, tension, R, Rl, Rp, s, gb, hb, A, rhs, lam, eta, v3)  # fmt: skip
    return out, tension, st


@_kernel
def project_once(x, p_o, m_u, l_c, mats, m_o, tol, max_iter):
    n = p_o.shape[0]
    R, Rl, Rp, s, gb, hb, A, rhs, lam, eta, v3 = _workspace(n)
    y = x.copy()
    _normalise_quat(y, 0)
    err, it, st = _project(y, n, p_o, m_u, l_c, mats, m_o, tol, max_iter, R, Rp, s, gb, hb, A, rhs, lam)
    return y, err, it, st


@_kernel
def elastic_once(x, p_o, l_c, k, c):
    n = p_o.shape[0]
    R, Rl, Rp, s, gb, hb, A, rhs, lam, eta, v3 = _workspace(n)
    quat_to_rot(x, 0, R)
    om_w = v3[4]
    for a in range(3):
        om_w[a] = R[a, 0] * x[7] + R[a, 1] * x[8] + R[a, 2] * x[9]
    tension = np.zeros(n)
    _cable_geometry(x, n, p_o, R, Rp, s)
    _elastic_tensions(x, n, l_c, k, c, Rp, s, om_w, tension, eta)
    return tension, eta.copy()


def raise_status(status: int) -> None:
    """A kernel's status as the error it means (STATUS_OK: nothing)."""
    if status == STATUS_NONFINITE:
        raise FloatingPointError("towing physics diverged (non-finite state): reduce dt_s for stiff cables")
    if status == STATUS_SINGULAR:
        raise FloatingPointError("rigid cable constraints are singular (a cable of zero length)")
