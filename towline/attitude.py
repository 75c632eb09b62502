"""Attitude math: skew operators, rotation matrices, MRPs and quaternions.

Conventions (DESIGN.md): a rotation matrix ``R`` maps body (FRD) vectors to the
world (NED) frame and obeys ``R_dot = R hat(Omega)`` with ``Omega`` the body rate
(A-9).  Quaternions are Hamilton, scalar first ``(w, x, y, z)``, and ``R(q)`` is
the same body-to-world map.  MRPs are ``sigma = tan(theta/4) * axis`` (A-25).

Every function accepts stacked inputs: a leading batch shape ``...`` is carried
through (``(..., 3)`` vectors, ``(..., 3, 3)`` matrices, ``(..., 4)`` quaternions),
so the same code serves one payload or many agents.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

Vec3 = NDArray[np.float64]  # shape (..., 3)
Mat3 = NDArray[np.float64]  # shape (..., 3, 3)
Quat = NDArray[np.float64]  # shape (..., 4), (w, x, y, z)

_EYE3 = np.eye(3)


def hat(a: Vec3) -> Mat3:
    """The tilde operator (A-10): ``hat(a) @ b == cross(a, b)``; (..., 3) -> (..., 3, 3)."""
    a = np.asarray(a, dtype=float)
    if a.ndim == 1:  # one vector: built from floats, several times faster than the batch path
        x, y, z = a.tolist()
        return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    out = np.zeros(a.shape[:-1] + (3, 3))
    out[..., 0, 1] = -a[..., 2]
    out[..., 0, 2] = a[..., 1]
    out[..., 1, 0] = a[..., 2]
    out[..., 1, 2] = -a[..., 0]
    out[..., 2, 0] = -a[..., 1]
    out[..., 2, 1] = a[..., 0]
    return out


def cross(a: Vec3, b: Vec3) -> Vec3:
    """a x b for broadcastable (..., 3) arrays: the same as ``np.cross``, several times
    faster for the small stacks the laws use (np.cross moves axes on every call)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def vee(S: Mat3) -> Vec3:
    """The untilde operator (A-11) of the skew part's entries; (..., 3, 3) -> (..., 3).

    Reads the entries of a skew-symmetric matrix; for a general matrix apply
    ``antisym`` first (``vee(antisym(A))``).
    """
    S = np.asarray(S, dtype=float)
    return np.stack([S[..., 2, 1], S[..., 0, 2], S[..., 1, 0]], axis=-1)


def antisym(A: Mat3) -> Mat3:
    """P_a{A} = (A - A^T)/2 (A-12)."""
    return 0.5 * (A - np.swapaxes(A, -1, -2))


def sym(A: Mat3) -> Mat3:
    """P_s{A} = (A + A^T)/2 (A-12)."""
    return 0.5 * (A + np.swapaxes(A, -1, -2))


def antisym_vee(A: Mat3) -> Vec3:
    """P_a{A}^V without forming the matrix: ``((A32-A23), (A13-A31), (A21-A12))/2``."""
    return 0.5 * np.stack(
        [A[..., 2, 1] - A[..., 1, 2], A[..., 0, 2] - A[..., 2, 0], A[..., 1, 0] - A[..., 0, 1]],
        axis=-1,
    )


def axis_angle_to_dcm(axis: Vec3, angle_rad) -> Mat3:
    """Rodrigues' formula (A-19): ``I + sin(th) hat(e) + (1 - cos(th)) hat(e)^2``.

    ``axis`` need not be unit length; it is normalised. ``angle_rad`` broadcasts
    against the batch shape of ``axis``.
    """
    e = unit(axis)
    th = np.asarray(angle_rad, dtype=float)[..., None, None]
    E = hat(e)
    return _EYE3 + np.sin(th) * E + (1.0 - np.cos(th)) * (E @ E)


def axis_angle_to_mrp(axis: Vec3, angle_rad) -> Vec3:
    """sigma = tan(theta/4) * e (A-25)."""
    return np.tan(np.asarray(angle_rad, dtype=float) / 4.0)[..., None] * unit(axis)


def unit(v: Vec3) -> Vec3:
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(n == 0.0):
        raise ValueError("a rotation axis must be non-zero")
    return v / n


def mrp_to_dcm(sigma: Vec3) -> Mat3:
    """R(sigma) = I + (8 hat(s)^2 + 4 (1 - s.s) hat(s)) / (1 + s.s)^2 (A-26)."""
    s = np.asarray(sigma, dtype=float)
    ss = np.sum(s * s, axis=-1)[..., None, None]
    S = hat(s)
    return _EYE3 + (8.0 * (S @ S) + 4.0 * (1.0 - ss) * S) / (1.0 + ss) ** 2


def mrp_to_quat(sigma: Vec3) -> Quat:
    """Quaternion of an MRP: ``w = (1 - s.s)/(1 + s.s)``, ``v = 2 s/(1 + s.s)``."""
    s = np.asarray(sigma, dtype=float)
    ss = np.sum(s * s, axis=-1, keepdims=True)
    return np.concatenate([(1.0 - ss) / (1.0 + ss), 2.0 * s / (1.0 + ss)], axis=-1)


def quat_to_mrp(q: Quat) -> Vec3:
    """sigma = v / (1 + w). The sign of ``q`` selects the MRP set: ``q`` and ``-q``
    give an MRP and its shadow. Singular only at ``w = -1`` (a 360 deg rotation)."""
    q = np.asarray(q, dtype=float)
    return q[..., 1:] / (1.0 + q[..., :1])


def quat_to_principal_mrp(q: Quat) -> Vec3:
    """The MRP with ``|sigma| <= 1`` (rotation angle within +-180 deg)."""
    q = np.asarray(q, dtype=float)
    sign = np.where(q[..., :1] < 0.0, -1.0, 1.0)
    return quat_to_mrp(sign * q)


def mrp_shadow(sigma: Vec3) -> Vec3:
    """The shadow set ``-sigma / |sigma|^2``: the same attitude, angle shifted by 360 deg."""
    s = np.asarray(sigma, dtype=float)
    return -s / np.sum(s * s, axis=-1, keepdims=True)


def quat_to_dcm(q: Quat) -> Mat3:
    """Body-to-world rotation matrix of a unit quaternion (w, x, y, z)."""
    q = np.asarray(q, dtype=float)
    if q.ndim == 1:
        w, x, y, z = q.tolist()
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - w * z)
    out[..., 0, 2] = 2 * (x * z + w * y)
    out[..., 1, 0] = 2 * (x * y + w * z)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - w * x)
    out[..., 2, 0] = 2 * (x * z - w * y)
    out[..., 2, 1] = 2 * (y * z + w * x)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def dcm_to_quat(R: Mat3) -> Quat:
    """Unit quaternion with ``w >= 0`` of a rotation matrix (Shepperd's method,
    branch-free over the batch: the largest of w, x, y, z is computed first)."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R, axis1=-2, axis2=-1)
    d = np.stack([tr, R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]], axis=-1)
    k = np.argmax(d, axis=-1)
    out = np.empty(R.shape[:-2] + (4,))
    r = R
    cand = np.stack(
        [
            np.stack(
                [1 + tr, r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1
            ),
            np.stack(
                [
                    r[..., 2, 1] - r[..., 1, 2],
                    1 + 2 * r[..., 0, 0] - tr,
                    r[..., 0, 1] + r[..., 1, 0],
                    r[..., 0, 2] + r[..., 2, 0],
                ],
                -1,
            ),
            np.stack(
                [
                    r[..., 0, 2] - r[..., 2, 0],
                    r[..., 0, 1] + r[..., 1, 0],
                    1 + 2 * r[..., 1, 1] - tr,
                    r[..., 1, 2] + r[..., 2, 1],
                ],
                -1,
            ),
            np.stack(
                [
                    r[..., 1, 0] - r[..., 0, 1],
                    r[..., 0, 2] + r[..., 2, 0],
                    r[..., 1, 2] + r[..., 2, 1],
                    1 + 2 * r[..., 2, 2] - tr,
                ],
                -1,
            ),
        ],
        axis=-2,
    )
    out = np.take_along_axis(cand, k[..., None, None], axis=-2)[..., 0, :]
    out = out / np.linalg.norm(out, axis=-1, keepdims=True)
    return np.where(out[..., :1] < 0.0, -out, out)


def dcm_to_mrp(R: Mat3) -> Vec3:
    """Principal MRP (``|sigma| <= 1``) of a rotation matrix."""
    return quat_to_principal_mrp(dcm_to_quat(R))


def quat_multiply(p: Quat, q: Quat) -> Quat:
    """Hamilton product ``p * q`` (so ``R(p*q) = R(p) R(q)``)."""
    if np.ndim(p) == 1 and np.ndim(q) == 1:  # one pair: plain floats (the agents' per-tick path)
        pw, px, py, pz = (float(v) for v in p)
        qw, qx, qy, qz = (float(v) for v in q)
        return np.array(
            [
                pw * qw - px * qx - py * qy - pz * qz,
                pw * qx + px * qw + py * qz - pz * qy,
                pw * qy - px * qz + py * qw + pz * qx,
                pw * qz + px * qy - py * qx + pz * qw,
            ]
        )
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def mrp_kinematics(sigma: Vec3) -> Mat3:
    """Xi(sigma) = ((1 - s.s) I + 2 hat(s) + 2 s s^T) / 4, ``sigma_dot = Xi Omega`` (A-27, A-28)."""
    s = np.asarray(sigma, dtype=float)
    if s.ndim == 1:
        x, y, z = s.tolist()
        d = 1.0 - (x * x + y * y + z * z)
        return 0.25 * np.array(
            [
                [d + 2 * x * x, 2 * (x * y - z), 2 * (x * z + y)],
                [2 * (x * y + z), d + 2 * y * y, 2 * (y * z - x)],
                [2 * (x * z - y), 2 * (y * z + x), d + 2 * z * z],
            ]
        )
    ss = np.sum(s * s, axis=-1)[..., None, None]
    return 0.25 * ((1.0 - ss) * _EYE3 + 2.0 * hat(s) + 2.0 * s[..., :, None] * s[..., None, :])


def mrp_kinematics_inv(sigma: Vec3) -> Mat3:
    """Xi^-1 = 16 / (1 + s.s)^2 Xi^T (A-29)."""
    s = np.asarray(sigma, dtype=float)
    ss = np.sum(s * s, axis=-1)[..., None, None]
    return 16.0 / (1.0 + ss) ** 2 * np.swapaxes(mrp_kinematics(s), -1, -2)


def mrp_kinematics_dot(sigma: Vec3, sigma_dot: Vec3) -> Mat3:
    """d/dt Xi(sigma) for a given ``sigma_dot`` (needed by the parameterised dynamics A-36)."""
    s = np.asarray(sigma, dtype=float)
    sd = np.asarray(sigma_dot, dtype=float)
    d_ss = 2.0 * np.sum(s * sd, axis=-1)[..., None, None]
    return 0.25 * (
        -d_ss * _EYE3 + 2.0 * hat(sd) + 2.0 * (sd[..., :, None] * s[..., None, :] + s[..., :, None] * sd[..., None, :])
    )


def rotation_angle_rad(R: Mat3) -> NDArray[np.float64]:
    """Angle in [0, pi] of a rotation matrix, robust near 0 and pi (atan2 of |P_a|, cos)."""
    R = np.asarray(R, dtype=float)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    s = np.linalg.norm(antisym_vee(R), axis=-1)
    return np.arctan2(s, c)


def attitude_error_deg(R_des: Mat3, R: Mat3) -> NDArray[np.float64]:
    """The report metric (DESIGN.md): angle of ``R_des^T R`` in degrees."""
    return np.degrees(rotation_angle_rad(np.swapaxes(R_des, -1, -2) @ R))


def quat_exp(phi: Vec3) -> Quat:
    """The unit quaternion of the rotation vector ``phi`` (one (3,) vector): ``R(quat_exp(phi)) == so3_exp(phi)``."""
    x, y, z = (float(v) for v in phi)
    th = math.sqrt(x * x + y * y + z * z)
    # sin(th/2)/th, with its series below 1e-4 rad (error < th^4 / 1920 relative)
    k = 0.5 - th * th / 48.0 if th < 1e-4 else math.sin(0.5 * th) / th
    return np.array([math.cos(0.5 * th), k * x, k * y, k * z])


def quat_log(q: Quat) -> Vec3:
    """The rotation vector (axis * angle, angle in [0, pi]) of one unit quaternion: ``quat_exp``'s inverse."""
    w, x, y, z = (float(v) for v in q)
    if w < 0.0:  # the short way round
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    # angle / sin(angle / 2) with angle = 2 atan2(s, w); its series 2 / w (1 + s^2/(3 w^2)) for tiny s
    k = 2.0 / w * (1.0 + s * s / (3.0 * w * w)) if s < 1e-8 else 2.0 * math.atan2(s, w) / s
    return np.array([k * x, k * y, k * z])


def so3_exp(phi: Vec3) -> Mat3:
    """Matrix exponential of ``hat(phi)`` (Rodrigues), accurate for small ``|phi|``."""
    phi = np.asarray(phi, dtype=float)
    th = np.linalg.norm(phi, axis=-1)[..., None, None]
    P = hat(phi)
    small = th < 1e-6
    th_safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(th_safe) / th_safe)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(th_safe)) / th_safe**2)
    return _EYE3 + a * P + b * (P @ P)


# --- compiled batch forms (the lockstep study's post-processing of whole runs) ----------------------


def dcm_to_mrp_batch(R: Mat3) -> Vec3:
    """``dcm_to_mrp`` of many matrices (..., 3, 3) at once, compiled: the same Shepperd branch and
    normalisation per matrix (a test checks they agree to 1e-15), ~50x faster than the vectorised form
    on the (steps x followers) matrices of a study."""
    R = np.asarray(R, dtype=float)
    flat = np.ascontiguousarray(R.reshape(-1, 3, 3))
    out = np.empty((flat.shape[0], 3))
    _dcm_to_mrp_rows(flat, out)
    return out.reshape(R.shape[:-2] + (3,))


@njit(cache=True)
def _dcm_to_mrp_rows(R, out):
    """R (m, 3, 3) -> out (m, 3): ``dcm_to_quat`` then ``quat_to_principal_mrp``, one matrix at a time."""
    for m in range(R.shape[0]):
        r = R[m]
        tr = r[0, 0] + r[1, 1] + r[2, 2]
        k = 0
        best = tr
        for j in range(3):
            if r[j, j] > best:
                best = r[j, j]
                k = j + 1
        if k == 0:
            q0, q1, q2, q3 = 1 + tr, r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]
        elif k == 1:
            q0, q1, q2, q3 = r[2, 1] - r[1, 2], 1 + 2 * r[0, 0] - tr, r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]
        elif k == 2:
            q0, q1, q2, q3 = r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], 1 + 2 * r[1, 1] - tr, r[1, 2] + r[2, 1]
        else:
            q0, q1, q2, q3 = r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], 1 + 2 * r[2, 2] - tr
        n = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
        q0, q1, q2, q3 = q0 / n, q1 / n, q2 / n, q3 / n
        if q0 < 0.0:  # dcm_to_quat's w >= 0 (quat_to_principal_mrp's own sign is then a no-op)
            q0, q1, q2, q3 = -q0, -q1, -q2, -q3
        out[m, 0] = q1 / (1.0 + q0)
        out[m, 1] = q2 / (1.0 + q0)
        out[m, 2] = q3 / (1.0 + q0)


def rpy_deg_to_dcm(roll_pitch_yaw_deg) -> Mat3:
    """The rotation of roll, pitch, yaw (deg, z-y-x: R = Rz(yaw) Ry(pitch) Rx(roll), as PX4's SENS_BOARD_ROT
    angles): a sensor's FRD axes in its carrier's, mapping sensor vectors to carrier ones."""
    r, p, y = (math.radians(float(a)) for a in roll_pitch_yaw_deg)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])  # fmt: skip
