"""UAV cable-tracking laws of chapter 5: how a UAV on one cable makes its cable apply
the force its wrench law asks for at the attachment point.

Every function is vectorised over the agents that call it (leading axis n) and pure.
Cable geometry (5-1): ``r_i = r_o + R_o p_i + l_i eta_i``, ``eta_i`` from the
attachment point to the UAV, tension pulls the payload along ``+eta_i``.

Law (Theorem 5-1.1, 5-8..5-12):
    F_i = eta eta^T h + (-m l hat(eta) varpi) + m(-g b3 + r_o_ddot + R hat(Om)^2 p - R hat(p) Om_dot - l |w|^2 eta)
with the desired attachment force ``h = mu R p^c + n J_pi^dagger w_i`` (5-12) and the cable
direction reference ``eta_des = h/|h|``, ``w_des``, ``w_dot_des`` from h and its time
derivatives (5-14).  Theorem 5-1.1 needs the derivatives along the true closed loop
(centralised, 5-17); Proposition 5-2.1 takes them along the desired payload motion
(5-18..5-20), computed step by step as in appendix B-3-2 (``desired_force_derivatives``).

Errata (DESIGN.md): in 5-14/5-20 ``||h~||^2`` is ``||h||^2`` (``eta_des x eta_des_dot =
h x h_dot / |h|^2``); B-77 writes ``(h~^T h_dot)`` where ``h^T h_dot`` is meant; B-64 has a
spurious ``w~`` in the last term of varpi, 5-10 is the consistent form (the term equals
``-(eta . w_des) eta_dot``, the feed-forward that keeps ``w - P w_des`` a PD error).
Appendix B-3-2 leaves the Coriolis term out of the desired torque (B-70, B-72); here the
desired closed loop is exactly the reduced dynamics (2-7) the wrench laws produce, with
the Coriolis cancellation of 2-3/4-1 included.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from towline.cables import mu_for_cable_angle  # noqa: F401 - re-exported: the laws set mu from the angle
from towline.payload import PayloadModel

Array = NDArray[np.float64]


class CableKinematics(NamedTuple):
    eta: Array  # (n, 3) unit cable direction, attachment point -> UAV, world
    eta_dot: Array  # (n, 3)
    omega: Array  # (n, 3) cable angular velocity eta x eta_dot (5-4), world
    length_m: Array  # (n,) current distance attachment point -> UAV


class ForceDerivatives(NamedTuple):
    """The desired attachment force ``h`` (5-12) and its first two time derivatives, world, N."""

    h: Array
    h_dot: Array
    h_ddot: Array


class CableReference(NamedTuple):
    eta: Array  # (n, 3)
    omega: Array  # (n, 3)
    omega_dot: Array  # (n, 3)


@dataclass(frozen=True)
class CableGains:
    """Cable-direction PD gains of 5-10 (section 5-4: k_p = 100, k_d = 14.14)."""

    k_p: float
    k_d: float


def cable_kinematics(
    R: Array, r_o: Array, v_o: Array, omega_o: Array, attach_m: Array, r_uav: Array, v_uav: Array
) -> CableKinematics:
    """Cable state from the payload pose/twist and each UAV's own position and velocity
    (all an agent can measure locally: its vehicle and the payload stream)."""
    n = attach_m.shape[0]
    eta, eta_dot, omega, L = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty(n)
    _cable_kinematics_kernel(
        np.ascontiguousarray(R, dtype=float), np.asarray(r_o, float), np.asarray(v_o, float),
        np.asarray(omega_o, float), np.ascontiguousarray(attach_m, dtype=float),
        np.ascontiguousarray(r_uav, dtype=float), np.ascontiguousarray(v_uav, dtype=float), eta, eta_dot, omega, L,
    )  # fmt: skip
    return CableKinematics(eta, eta_dot, omega, L)


@njit(cache=True)
def _cable_kinematics_kernel(R, r_o, v_o, omega_o, attach, r_uav, v_uav, eta, eta_dot, omega, L):
    w_world = _tmv(R, omega_o)
    for i in range(attach.shape[0]):
        p_w = _tmv(R, attach[i])
        d = _tsub(r_uav[i], _tadd(r_o, p_w))
        Li = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        e = (d[0] / Li, d[1] / Li, d[2] / Li)
        d_dot = _tsub(v_uav[i], _tadd(v_o, _tcross(w_world, p_w)))
        dd = e[0] * d_dot[0] + e[1] * d_dot[1] + e[2] * d_dot[2]
        ed = ((d_dot[0] - e[0] * dd) / Li, (d_dot[1] - e[1] * dd) / Li, (d_dot[2] - e[2] * dd) / Li)
        om = _tcross(e, ed)
        for a in range(3):
            eta[i, a], eta_dot[i, a], omega[i, a] = e[a], ed[a], om[a]
        L[i] = Li


class DesiredMotion(NamedTuple):
    """Payload twist derivatives along which ``h`` is differentiated: nu_dot and nu_ddot
    (n, 6) [body angular; world linear].  ``desired_motion`` gives the decentralised
    (5-18) ones; a centralised caller passes the true payload accelerations instead."""

    nu_dot: Array
    nu_ddot: Array


def desired_motion(
    model: PayloadModel, sigma: Array, nu: Array, e: Array, zeta_sum: Array, k_sum: Array
) -> DesiredMotion:
    """B-3-2 steps 1-2 with the consistent closed loop (2-7): along the desired motion
    ``nu_dot = -zeta_sum nu - K_sum J^T e``, ``e_dot = J nu``; hence
    ``nu_ddot = -zeta_sum nu_dot - K_sum (J_dot^T e + J^T e_dot)``.  ``e`` (n, 6) is each
    agent's own tracking error (true for leaders, estimated for followers)."""
    n = e.shape[0]
    nd, ndd = np.empty((n, 6)), np.empty((n, 6))
    _desired_motion_kernel(
        np.asarray(sigma, float), np.asarray(nu, float), np.ascontiguousarray(e, dtype=float),
        np.asarray(zeta_sum, float), np.asarray(k_sum, float), nd, ndd,
    )  # fmt: skip
    return DesiredMotion(nd, ndd)


@njit(cache=True)
def mat_vec3(A, x):
    return np.array(
        [
            A[0, 0] * x[0] + A[0, 1] * x[1] + A[0, 2] * x[2],
            A[1, 0] * x[0] + A[1, 1] * x[1] + A[1, 2] * x[2],
            A[2, 0] * x[0] + A[2, 1] * x[1] + A[2, 2] * x[2],
        ]
    )


@njit(cache=True)
def _mm3(A, B):
    """A @ B of two (3, 3) matrices written out: numba's ``@`` calls BLAS, whose per-call cost on 3 x 3 was most
    of the cable law's time in a 13-cable study (measured: ~70 % of ``cable_commands_kernel``)."""
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return out


@njit(cache=True)
def _mm3_into(A, B, out):
    """``_mm3`` into ``out``."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@njit(cache=True)
def _mtv(A, x):
    return np.array(
        [
            A[0, 0] * x[0] + A[1, 0] * x[1] + A[2, 0] * x[2],
            A[0, 1] * x[0] + A[1, 1] * x[1] + A[2, 1] * x[2],
            A[0, 2] * x[0] + A[1, 2] * x[1] + A[2, 2] * x[2],
        ]
    )


@njit(cache=True)
def _dmv(D, off, x):
    """D[:, off:off+3] @ x for a (3, 6) block (without a non-contiguous slice)."""
    out = np.zeros(3)
    for r in range(3):
        for j in range(3):
            out[r] += D[r, off + j] * x[j]
    return out


@njit(cache=True)
def cross3(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


@njit(cache=True)
def hat3(a):
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


@njit(cache=True)
def xi3(s):
    """Xi(sigma) (A-28)."""
    d = 1.0 - (s[0] * s[0] + s[1] * s[1] + s[2] * s[2])
    out = 2.0 * hat3(s)
    for i in range(3):
        out[i, i] += d
        for j in range(3):
            out[i, j] += 2.0 * s[i] * s[j]
    return 0.25 * out


@njit(cache=True)
def _xi_rate(s, sd, sdd):
    """d/dt Xi for sigma_dot = sd (sdd = 0), or its second derivative's sigma_ddot part
    plus the sigma_dot^2 part when sdd is given: Xi is quadratic in sigma, so
    Xi_dot = Xi'(s; sd) and Xi_ddot = Xi'(s; sdd) + Xi''(sd, sd) (A-28)."""
    a = -2.0 * (sd[0] * sd[0] + sd[1] * sd[1] + sd[2] * sd[2]) if sdd is not None else 0.0
    out = np.zeros((3, 3))
    if sdd is None:
        v = sd
        tr = -2.0 * (s[0] * v[0] + s[1] * v[1] + s[2] * v[2])
        out = 2.0 * hat3(v)
        for i in range(3):
            out[i, i] += tr
            for j in range(3):
                out[i, j] += 2.0 * (v[i] * s[j] + s[i] * v[j])
        return 0.25 * out
    tr = a - 2.0 * (s[0] * sdd[0] + s[1] * sdd[1] + s[2] * sdd[2])
    out = 2.0 * hat3(sdd)
    for i in range(3):
        out[i, i] += tr
        for j in range(3):
            out[i, j] += 2.0 * (sdd[i] * s[j] + 2.0 * sd[i] * sd[j] + s[i] * sdd[j])
    return 0.25 * out


@njit(cache=True)
def _xi_second_rate(s, sd, sdd, out):
    """``_xi_rate(s, sd, sdd)`` (the second derivative's case) into ``out`` (3, 3), the same operations."""
    a = -2.0 * (sd[0] * sd[0] + sd[1] * sd[1] + sd[2] * sd[2])
    tr = a - 2.0 * (s[0] * sdd[0] + s[1] * sdd[1] + s[2] * sdd[2])
    out[0, 0], out[0, 1], out[0, 2] = 2.0 * 0.0, 2.0 * -sdd[2], 2.0 * sdd[1]
    out[1, 0], out[1, 1], out[1, 2] = 2.0 * sdd[2], 2.0 * 0.0, 2.0 * -sdd[0]
    out[2, 0], out[2, 1], out[2, 2] = 2.0 * -sdd[1], 2.0 * sdd[0], 2.0 * 0.0
    for i in range(3):
        out[i, i] += tr
        for j in range(3):
            out[i, j] += 2.0 * (sdd[i] * s[j] + 2.0 * sd[i] * sd[j] + s[i] * sdd[j])
    for i in range(3):
        for j in range(3):
            out[i, j] = 0.25 * out[i, j]


@njit(cache=True)
def _desired_motion_kernel(sigma, nu, e, zeta_sum, k_sum, nd, ndd):
    Om = nu[:3]
    Xi = xi3(sigma)
    sig_dot = mat_vec3(Xi, Om)
    Xi_d = _xi_rate(sigma, sig_dot, None)
    for i in range(e.shape[0]):
        es = (e[i, 0], e[i, 1], e[i, 2])
        jte = _tmtv(Xi, es)
        d_jte = _tadd(_tmtv(Xi_d, es), _tmtv(Xi, sig_dot))
        for j in range(3):
            nd[i, j] = -zeta_sum[j] * nu[j] - k_sum[j] * jte[j]
            nd[i, 3 + j] = -zeta_sum[3 + j] * nu[3 + j] - k_sum[3 + j] * e[i, 3 + j]
            ndd[i, j] = -zeta_sum[j] * nd[i, j] - k_sum[j] * d_jte[j]
            ndd[i, 3 + j] = -zeta_sum[3 + j] * nd[i, 3 + j] - k_sum[3 + j] * nu[3 + j]


@njit(cache=True, inline="always")
def _tmv(A, x):
    """A @ x of a (3, 3) matrix and a 3-vector (array or tuple), as a tuple: no heap array (see below)."""
    return (A[0, 0] * x[0] + A[0, 1] * x[1] + A[0, 2] * x[2],
            A[1, 0] * x[0] + A[1, 1] * x[1] + A[1, 2] * x[2],
            A[2, 0] * x[0] + A[2, 1] * x[1] + A[2, 2] * x[2])  # fmt: skip


@njit(cache=True, inline="always")
def _tmtv(A, x):
    """A^T @ x, as ``_tmv``."""
    return (A[0, 0] * x[0] + A[1, 0] * x[1] + A[2, 0] * x[2],
            A[0, 1] * x[0] + A[1, 1] * x[1] + A[2, 1] * x[2],
            A[0, 2] * x[0] + A[1, 2] * x[1] + A[2, 2] * x[2])  # fmt: skip


@njit(cache=True, inline="always")
def _tdmv(D, off, x):
    """D[:, off:off+3] @ x of a (3, 6) block, as ``_tmv`` (``_dmv``'s sums, in its order)."""
    return (((0.0 + D[0, off] * x[0]) + D[0, off + 1] * x[1]) + D[0, off + 2] * x[2],
            ((0.0 + D[1, off] * x[0]) + D[1, off + 1] * x[1]) + D[1, off + 2] * x[2],
            ((0.0 + D[2, off] * x[0]) + D[2, off + 1] * x[1]) + D[2, off + 2] * x[2])  # fmt: skip


@njit(cache=True, inline="always")
def _tcross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@njit(cache=True, inline="always")
def _tadd(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@njit(cache=True, inline="always")
def _tsub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


@njit(cache=True, inline="always")
def _tscale(c, a):
    return (c * a[0], c * a[1], c * a[2])


@njit(cache=True, inline="always")
def _tgain(z, r, k, x, off):
    """z[off+j] r[off+j] + k[off+j] x[j], j = 0..2: a row's zeta rate + K error."""
    return (z[off] * r[off] + k[off] * x[0], z[off + 1] * r[off + 1] + k[off + 1] * x[1],
            z[off + 2] * r[off + 2] + k[off + 2] * x[2])  # fmt: skip


@njit(cache=True)
def _force_derivatives_kernel(R, sigma, nu, e, rate6, zeta, K, nd, ndd, D, pc, inertia, mass, gravity, n_agents,
                              n_pts, mu, h, h_d, h_dd):  # fmt: skip
    """``desired_force_derivatives``' arithmetic.  The per-agent 3-vectors are tuples (``_tmv`` ...), not arrays:
    written with numpy-style temporaries it allocated ~100 small arrays per agent, which was most of a 13-cable
    study's time (measured: 72 of 97 us per control step); the sums are the same, in the same order."""
    Om = nu[:3]
    Xi = xi3(sigma)
    sig_dot = mat_vec3(Xi, Om)
    Xi_d = _xi_rate(sigma, sig_dot, None)
    Wh = hat3(Om)
    Rd = _mm3(R, Wh)
    WW = _mm3(Wh, Wh)
    IOm = _tmv(inertia, Om)
    C = _tcross(Om, IOm)
    Xi_dd, WH, Rdd = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    for i in range(e.shape[0]):
        Om_d = (nd[i, 0], nd[i, 1], nd[i, 2])
        Om_dd = (ndd[i, 0], ndd[i, 1], ndd[i, 2])
        sig_dd = _tadd(_tmv(Xi_d, Om), _tmv(Xi, Om_d))
        _xi_second_rate(sigma, sig_dot, sig_dd, Xi_dd)
        es, er = (e[i, 0], e[i, 1], e[i, 2]), (e[i, 3], e[i, 4], e[i, 5])
        # J^T e and its derivatives along the motion (e_dot = J nu, e_ddot = J_dot nu + J nu_dot)
        jte_s = _tmtv(Xi, es)
        jte_d_s = _tadd(_tmtv(Xi_d, es), _tmtv(Xi, sig_dot))
        jte_dd_s = _tadd(_tadd(_tmtv(Xi_dd, es), _tscale(2.0, _tmtv(Xi_d, sig_dot))), _tmtv(Xi, sig_dd))
        C_d = _tadd(_tcross(Om_d, IOm), _tcross(Om, _tmv(inertia, Om_d)))
        C_dd = _tadd(_tadd(_tcross(Om_dd, IOm), _tscale(2.0, _tcross(Om_d, _tmv(inertia, Om_d)))),
                     _tcross(Om, _tmv(inertia, Om_dd)))  # fmt: skip
        z, k, r6 = zeta[i], K[i], rate6[i]
        # w = (C + G)/n - M (zeta rate + K J^T e), M = blkdiag(I, m 1)
        tau = _tsub((C[0] / n_agents, C[1] / n_agents, C[2] / n_agents), _tmv(inertia, _tgain(z, r6, k, jte_s, 0)))
        f = _tscale(-mass, _tgain(z, r6, k, er, 3))
        f = (f[0], f[1], f[2] - mass * gravity / n_agents)
        tau_d = _tsub((C_d[0] / n_agents, C_d[1] / n_agents, C_d[2] / n_agents),
                      _tmv(inertia, _tgain(z, Om_d, k, jte_d_s, 0)))  # fmt: skip
        f_d = _tscale(-mass, _tgain(z, nd[i], k, nu[3:], 3))
        tau_dd = _tsub((C_dd[0] / n_agents, C_dd[1] / n_agents, C_dd[2] / n_agents),
                       _tmv(inertia, _tgain(z, Om_dd, k, jte_dd_s, 0)))  # fmt: skip
        f_dd = _tscale(-mass, _tgain(z, ndd[i], k, nd[i, 3:], 3))
        for a in range(3):  # R (hat(Om)^2 + hat(Om_dot)), as _mm3(R, WW + hat3(Om_d))
            for b in range(3):
                WH[a, b] = WW[a, b] + (0.0 if a == b else (Om_d[3 - a - b] if (b - a) % 3 == 2 else -Om_d[3 - a - b]))
        _mm3_into(R, WH, Rdd)
        RTf = _tmtv(R, f)
        RTf_d = _tadd(_tmtv(Rd, f), _tmtv(R, f_d))
        RTf_dd = _tadd(_tadd(_tmtv(Rdd, f), _tscale(2.0, _tmtv(Rd, f_d))), _tmtv(R, f_dd))
        Di = D[i]
        b = _tadd(_tscale(mu, pc[i]), _tscale(n_pts, _tadd(_tdmv(Di, 0, tau), _tdmv(Di, 3, RTf))))
        b_d = _tscale(n_pts, _tadd(_tdmv(Di, 0, tau_d), _tdmv(Di, 3, RTf_d)))
        b_dd = _tscale(n_pts, _tadd(_tdmv(Di, 0, tau_dd), _tdmv(Di, 3, RTf_dd)))
        hv = _tmv(R, b)
        hv_d = _tadd(_tmv(Rd, b), _tmv(R, b_d))
        hv_dd = _tadd(_tadd(_tmv(Rdd, b), _tscale(2.0, _tmv(Rd, b_d))), _tmv(R, b_dd))
        for a in range(3):
            h[i, a] = hv[a]
            h_d[i, a] = hv_d[a]
            h_dd[i, a] = hv_dd[a]


def desired_force_derivatives(
    model: PayloadModel,
    R: Array,
    sigma: Array,
    nu: Array,
    e: Array,
    rate6: Array,
    zeta: Array,
    K: Array,
    n_agents: int,
    mu: float,
    motion: DesiredMotion,
    attach_idx: Array,
) -> ForceDerivatives:
    """h = mu R p^c + n R D_i [tau; R^T f] (5-12 in the body form B-73) and its time
    derivatives (B-74..B-76), for the agents ``attach_idx`` of ``model.attachment_m``.

    The wrench share ``w_i = (C(nu) + G)/n - M (zeta_i rate6_i + K_i J^T e_i)`` is each
    agent's wrench law (2-3 / 4-1; ``rate6`` is nu for leaders, nu_hat for followers); its
    derivatives follow ``motion`` with e_dot = J nu, treating rate6's rate as nu_dot
    (for a follower the estimate nu_hat tracks nu within the observer's time constant).
    Shapes: e, rate6, zeta, K (n, 6); returns (n, 3) each.  The per-agent arithmetic
    (about a thousand flops of 3-vectors) is compiled with numba: numpy's per-call
    overhead on such small arrays is what would otherwise dominate a 13-UAV study.
    """
    n = e.shape[0]
    h, h_d, h_dd = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    pc = model.attachment_from_centroid_m[attach_idx]
    rate6 = rate6 if np.shape(rate6) == e.shape else np.broadcast_to(rate6, e.shape)
    _force_derivatives_kernel(
        np.ascontiguousarray(R, dtype=float), np.asarray(sigma, float), np.asarray(nu, float),
        np.ascontiguousarray(e, dtype=float), np.ascontiguousarray(rate6, dtype=float),
        np.ascontiguousarray(zeta, dtype=float), np.ascontiguousarray(K, dtype=float),
        np.ascontiguousarray(motion.nu_dot, dtype=float), np.ascontiguousarray(motion.nu_ddot, dtype=float),
        np.ascontiguousarray(model.distribution_body[attach_idx]), np.ascontiguousarray(pc), model.inertia_kgm2,
        float(model.mass_kg), float(model.gravity_m_s2), float(n_agents), float(model.attachment_m.shape[0]),
        float(mu), h, h_d, h_dd,
    )  # fmt: skip
    return ForceDerivatives(h, h_d, h_dd)


def cable_reference(fd: ForceDerivatives) -> CableReference:
    """eta_des = h/|h|, w_des = h x h_dot/|h|^2, w_dot_des = (h x h_ddot - 2 (h.h_dot) w_des)/|h|^2
    (5-14/5-20, B-77 with the errata above)."""
    n = fd.h.shape[0]
    eta, w, w_dot = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    _cable_reference_kernel(
        np.ascontiguousarray(fd.h, dtype=float), np.ascontiguousarray(fd.h_dot, dtype=float),
        np.ascontiguousarray(fd.h_ddot, dtype=float), eta, w, w_dot,
    )  # fmt: skip
    return CableReference(eta, w, w_dot)


@njit(cache=True)
def _cable_reference_kernel(h, h_d, h_dd, eta, w, w_dot):
    for i in range(h.shape[0]):
        hi = (h[i, 0], h[i, 1], h[i, 2])
        h2 = hi[0] * hi[0] + hi[1] * hi[1] + hi[2] * hi[2]
        sq = np.sqrt(h2)
        c = _tcross(hi, h_d[i])
        wi = (c[0] / h2, c[1] / h2, c[2] / h2)
        c2 = _tcross(hi, h_dd[i])
        s2 = 2.0 * (hi[0] * h_d[i, 0] + hi[1] * h_d[i, 1] + hi[2] * h_d[i, 2])
        for a in range(3):
            eta[i, a] = hi[a] / sq
            w[i, a] = wi[a]
            w_dot[i, a] = (c2[a] - s2 * wi[a]) / h2


def uav_force(
    cable: CableKinematics,
    ref: CableReference,
    h: Array,
    uav_mass_kg: Array,
    cable_length_m: Array,
    R: Array,
    omega_o: Array,
    omega_dot_o: Array,
    accel_o: Array,
    attach_m: Array,
    gains: CableGains,
    gravity_m_s2: float,
) -> Array:
    """F_i of (5-8)-(5-10): tension along the cable, cable-direction PD, and cancellation
    of the UAV's share of the payload-point acceleration. ``omega_dot_o`` (n, 3) body and
    ``accel_o`` (n, 3) world are the payload accelerations the agent assumes (desired or true)."""
    n = h.shape[0]
    out = np.empty((n, 3))
    _uav_force_kernel(
        np.ascontiguousarray(cable.eta), np.ascontiguousarray(cable.omega), np.ascontiguousarray(ref.eta),
        np.ascontiguousarray(ref.omega), np.ascontiguousarray(ref.omega_dot), np.ascontiguousarray(h, dtype=float),
        np.asarray(uav_mass_kg, float), np.asarray(cable_length_m, float), np.ascontiguousarray(R, dtype=float),
        np.asarray(omega_o, float), np.ascontiguousarray(np.broadcast_to(omega_dot_o, (n, 3)), dtype=float),
        np.ascontiguousarray(np.broadcast_to(accel_o, (n, 3)), dtype=float),
        np.ascontiguousarray(attach_m, dtype=float), float(gains.k_p), float(gains.k_d), float(gravity_m_s2), out,
    )  # fmt: skip
    return out


@njit(cache=True)
def _uav_force_kernel(eta, w, eta_d, w_d, w_dot_d, h, m, l, R, omega_o, omega_dot_o, accel_o, attach, k_p, k_d,
                      g, out):  # fmt: skip
    for i in range(h.shape[0]):
        e, wi = (eta[i, 0], eta[i, 1], eta[i, 2]), (w[i, 0], w[i, 1], w[i, 2])
        te = e[0] * h[i, 0] + e[1] * h[i, 1] + e[2] * h[i, 2]
        wd = w_d[i]
        pd = _tsub(_tsub(w_dot_d[i], _tscale(k_d, _tsub(wi, wd))), _tscale(k_p, _tcross(eta_d[i], e)))
        varpi = _tadd(pd, _tcross(e, _tcross(wd, _tcross(wi, e))))
        direction = _tscale(-m[i] * l[i], _tcross(e, varpi))
        # R hat(Om)^2 p - R hat(p) Om_dot = R (Om x (Om x p)) + R (Om_dot x p)
        p = attach[i]
        centripetal = _tmv(R, _tcross(omega_o, _tcross(omega_o, p)))
        tangential = _tmv(R, _tcross(omega_dot_o[i], p))
        w2 = wi[0] * wi[0] + wi[1] * wi[1] + wi[2] * wi[2]
        lw2 = l[i] * w2
        acc = accel_o[i]
        for a in range(3):
            cancel = m[i] * (((acc[a] + centripetal[a]) + tangential[a]) - lw2 * e[a])
            if a == 2:
                cancel -= m[i] * g
            out[i, a] = (e[a] * te + direction[a]) + cancel


@dataclass(frozen=True)
class CableAgents:
    """UAV agents on single cables (rows of ``model.attachment_m``): the study computes all
    of them at once, an agent process its own row.  zeta, K (n, 6) their wrench gains;
    uav_mass_kg, cable_length_m (n,); ``n_agents`` shares the compensation (2-3)."""

    model: PayloadModel
    rows: Array
    zeta: Array
    K: Array
    n_agents: int
    mu: float
    zeta_sum: Array
    k_sum: Array
    uav_mass_kg: Array
    cable_length_m: Array
    gains: CableGains

    @cached_property
    def kernel_constants(self) -> tuple:
        """What ``cable_commands``' kernel needs of the model and the rows, gathered once (contiguous):
        D_i, p^c_i, p_i of the rows, the inertia, and the scalars (mass, gravity, n, points, mu, k_p, k_d)."""
        m = self.model
        scalars = np.array([m.mass_kg, m.gravity_m_s2, self.n_agents, m.attachment_m.shape[0], self.mu,
                            self.gains.k_p, self.gains.k_d], dtype=float)  # fmt: skip
        return (np.ascontiguousarray(m.distribution_body[self.rows], dtype=float),
                np.ascontiguousarray(m.attachment_from_centroid_m[self.rows], dtype=float),
                np.ascontiguousarray(m.attachment_m[self.rows], dtype=float),
                np.ascontiguousarray(m.inertia_kgm2, dtype=float), scalars)  # fmt: skip


class CableCommand(NamedTuple):
    force_N: Array  # (n, 3) F_i of 5-8, world, gravity excluded
    desired: ForceDerivatives
    reference: CableReference
    cable: CableKinematics


def cable_commands(
    ca: CableAgents,
    R: Array,
    sigma: Array,
    nu: Array,
    position_m: Array,
    e_rows: Array,
    rate_rows: Array,
    uav_pos: Array,
    uav_vel: Array,
    true_motion: DesiredMotion | None = None,
) -> CableCommand:
    """One control step of the cable law for the agents ``ca.rows``: the desired attachment
    force and its reference (Prop 5-2.1 along the desired motion, or Theorem 5-1.1 when
    the true payload ``true_motion`` is given) and the UAV force (5-8).  e_rows, rate_rows
    (n, 6): each agent's tracking error and fed-back twist; uav_pos, uav_vel (n, 3) world.

    The steps are ``desired_motion``, ``desired_force_derivatives``, ``cable_reference``,
    ``cable_kinematics`` and ``uav_force``, their kernels called in turn inside one compiled
    call (``cable_commands_kernel``): called one by one from Python, their argument
    conversions and dispatch were most of an agent's laws time per tick."""
    e = np.ascontiguousarray(e_rows, dtype=float)
    n = e.shape[0]
    rate = np.ascontiguousarray(rate_rows if np.shape(rate_rows) == e.shape else np.broadcast_to(rate_rows, e.shape),
                                dtype=float)  # fmt: skip
    if true_motion is None:
        nd, ndd = np.empty((n, 6)), np.empty((n, 6))
    else:
        nd = np.ascontiguousarray(true_motion.nu_dot, dtype=float)
        ndd = np.ascontiguousarray(true_motion.nu_ddot, dtype=float)
    D, pc, P, inertia, scalars = ca.kernel_constants
    out = np.empty((10, n, 3))
    L = np.empty(n)
    cable_commands_kernel(
        np.ascontiguousarray(R, dtype=float), np.ascontiguousarray(sigma, dtype=float),
        np.ascontiguousarray(nu, dtype=float), np.ascontiguousarray(position_m, dtype=float), e, rate,
        np.ascontiguousarray(uav_pos, dtype=float), np.ascontiguousarray(uav_vel, dtype=float), true_motion is None,
        nd, ndd, ca.zeta, ca.K, ca.zeta_sum, ca.k_sum, D, pc, P, inertia, ca.uav_mass_kg, ca.cable_length_m, scalars,
        out, L,
    )  # fmt: skip
    h, h_d, h_dd, eta_des, w_des, w_dot_des, eta, eta_dot, omega, F = out[:10]
    return CableCommand(F, ForceDerivatives(h, h_d, h_dd), CableReference(eta_des, w_des, w_dot_des),
                        CableKinematics(eta, eta_dot, omega, L))  # fmt: skip


@njit(cache=True)
def cable_commands_kernel(R, sigma, nu, r_o, e, rate6, uav_pos, uav_vel, compute_motion, nd, ndd, zeta, K, zeta_sum,
                           k_sum, D, pc, P, inertia, m_uav, l_cable, scalars, out, L):  # fmt: skip
    """``cable_commands``' five steps: ``scalars`` = (mass, gravity, n_agents, n_points, mu, k_p, k_d); ``out``
    (10, n, 3) receives h, h_dot, h_ddot, eta_des, w_des, w_dot_des, eta, eta_dot, omega, F; ``nd``, ``ndd``
    are filled along the desired motion when ``compute_motion``, else given."""
    mass, gravity, n_agents, n_pts, mu, k_p, k_d = scalars
    if compute_motion:
        _desired_motion_kernel(sigma, nu, e, zeta_sum, k_sum, nd, ndd)
    _force_derivatives_kernel(R, sigma, nu, e, rate6, zeta, K, nd, ndd, D, pc, inertia, mass, gravity, n_agents,
                              n_pts, mu, out[0], out[1], out[2])  # fmt: skip
    _cable_reference_kernel(out[0], out[1], out[2], out[3], out[4], out[5])
    _cable_kinematics_kernel(R, r_o, nu[3:].copy(), nu[:3].copy(), P, uav_pos, uav_vel, out[6], out[7], out[8], L)
    _uav_force_kernel(out[6], out[8], out[3], out[4], out[5], out[0], m_uav, l_cable, R, nu[:3].copy(),
                      nd[:, :3].copy(), nd[:, 3:].copy(), P, k_p, k_d, gravity, out[9])  # fmt: skip
