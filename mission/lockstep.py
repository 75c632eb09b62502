"""What the two lockstep study loops share (``mission.study``, chapters 2-4, the one entry ``run_study``;
``mission.towing_study``, chapters 5-6): the result, the truth read as a measurement (in Python and compiled),
the gains and references as the compiled loops take them, and the loops' numba cache kept honest."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
from numba import njit
from numpy.typing import NDArray

from agents.laws.setup import reference_at
from sim_bridge.physics import rigid_body
from towline.attitude import quat_to_dcm, quat_to_mrp
from towline.measurement import PayloadMeasurement, continuous_quat
from towline.payload import PayloadModel
from towline.scenario import Scenario

Array = NDArray[np.float64]


@dataclass
class TowingSeries:
    """A towed payload's series (chapters 5-6), sampled as ``StudyResult``'s; the trace stores them under these
    names (docs/trace.md).

    attach_m (n, 3)              the n single cables' attachment points, payload body frame from the CoG, m
    uav_pos (N, n, 3)            every single-cable UAV's position, world NED, m
    uav_force (N, n, 3)          commanded force on each UAV body (5-8), world, N (gravity not included)
    tension (N, n)               cable tension at the end of the previous step, N (rigid: signed, < 0 pushing)
    cable_err_deg (N, n)         angle between each cable and its reference direction eta_des (5-21), deg
    leader_uav_force (N, nl, 3)  the leaders' commanded body force, world, N
    winch_tension (N, 3)         winch leader (else None): applied tensions (negative commands clipped), N
    winch_length_error (N, 3)    winch leader: cable length minus the IKP length, m
    leader_body_pose (N, 7)      winch leader body: quaternion (w, x, y, z) and position, world NED, m
    """

    attach_m: Array
    uav_pos: Array
    uav_force: Array
    tension: Array
    cable_err_deg: Array
    leader_uav_force: Array
    winch_tension: Array | None = None
    winch_length_error: Array | None = None
    leader_body_pose: Array | None = None

    def series(self) -> dict[str, Array]:
        """The time series by name (``attach_m`` is none; the winch leader's only with one)."""
        named = ((f.name, getattr(self, f.name)) for f in fields(self) if f.name != "attach_m")
        return {name: v for name, v in named if v is not None}


@dataclass
class StudyResult:
    """Time series at the control rate (k = 0..N-1 at t_s[k]); frames as in the names.

    state (N, 13)            payload [q_wxyz, r_world, Omega_body, v_world] at t_k
    mrp (N, 3)               payload MRPs on the continuous branch
    ref (N, 6)               leader reference [sigma_des; r_des]
    leader_wrench (N, nl, 6) applied [tau_body N m; F_world N] at the CoG
    leader_feedback (N, nl, 6) the same without the compensation share
    leader_error6 (N, 6)     the true tracking error e_l (the followers' target)
    estimates (N, nf, 6)     followers' tracking-error estimates e_i
    follower_command (N, nf, 3|6)  world force at p_i (force) or CoG wrench (wrench)
    towing                   the cables' and UAVs' series (chapters 5-6), None for chapters 2-4
    """

    scenario: Scenario
    alone: bool
    t_s: Array
    state: Array
    mrp: Array
    ref: Array
    leader_wrench: Array
    leader_feedback: Array
    leader_error6: Array
    estimates: Array
    follower_command: Array
    wall_s: float = 0.0
    model: PayloadModel | None = field(default=None, repr=False)
    towing: TowingSeries | None = field(default=None, repr=False)


def stack_states(states: list):
    """Observer states recorded per step -> one state stacked over time (leading axis N),
    for plain arrays and for tuple states (the geometric observer's (E, e_r))."""
    if isinstance(states[0], tuple):
        return type(states[0])(*(np.stack(parts) for parts in zip(*states, strict=True)))
    return np.stack(states)


def measure(t_s: float, x: Array, accel: Array | None, q_prev: Array | None) -> tuple[PayloadMeasurement, Array]:
    """Truth -> measurement; returns it with the sign-continuous quaternion used."""
    q = continuous_quat(x[rigid_body.Q], q_prev)
    R = quat_to_dcm(q)
    meas = PayloadMeasurement(
        t_s=t_s,
        sigma=quat_to_mrp(q),
        R=R,
        omega_rad_s=x[rigid_body.OMEGA].copy(),
        position_m=x[rigid_body.R_POS].copy(),
        velocity_m_s=x[rigid_body.VEL].copy(),
        omega_dot_rad_s2=None if accel is None else accel[:3].copy(),
        accel_m_s2=None if accel is None else accel[3:].copy(),
    )
    return meas, q


CHUNKS = 10  # the loop returns to Python ten times: progress lines, and nothing else


@njit(cache=True)
def mrp_matrices(sigma, Xi, Xi_inv):
    """Xi(sigma) (A-27, ``towline.attitude.mrp_kinematics``) and its inverse 16 Xi^T / (1 + s.s)^2, in place: the
    compiled loops' MRP kinematics."""
    sx, sy, sz = sigma[0], sigma[1], sigma[2]
    ss = sx * sx + sy * sy + sz * sz
    d = 1.0 - ss
    Xi[0, 0] = 0.25 * (d + 2 * sx * sx)
    Xi[0, 1] = 0.25 * (2 * (sx * sy - sz))
    Xi[0, 2] = 0.25 * (2 * (sx * sz + sy))
    Xi[1, 0] = 0.25 * (2 * (sx * sy + sz))
    Xi[1, 1] = 0.25 * (d + 2 * sy * sy)
    Xi[1, 2] = 0.25 * (2 * (sy * sz - sx))
    Xi[2, 0] = 0.25 * (2 * (sx * sz - sy))
    Xi[2, 1] = 0.25 * (2 * (sy * sz + sx))
    Xi[2, 2] = 0.25 * (d + 2 * sz * sz)
    c = 16.0 / (1.0 + ss) ** 2
    for a in range(3):
        for b in range(3):
            Xi_inv[a, b] = c * Xi[b, a]


@njit(cache=True)
def measure_into(x, q_prev, first, q, R, sigma, nu):
    """The compiled loops' ``measure``: the payload state ``x`` (13,: quaternion w x y z body -> world, position,
    body twist) read as the laws see it -- the quaternion on the previous one's hemisphere (``q_prev``, updated;
    the first on w >= 0), ``R`` (3, 3) body -> world, the MRPs ``sigma`` (3,) and the twist ``nu`` (6,)."""
    dot = x[0] * q_prev[0] + x[1] * q_prev[1] + x[2] * q_prev[2] + x[3] * q_prev[3]
    flip = (x[0] < 0.0) if first else (dot < 0.0)
    for j in range(4):
        q[j] = -x[j] if flip else x[j]
        q_prev[j] = q[j]
    w, qx, qy, qz = q[0], q[1], q[2], q[3]
    R[0, 0] = 1 - 2 * (qy * qy + qz * qz)
    R[0, 1] = 2 * (qx * qy - w * qz)
    R[0, 2] = 2 * (qx * qz + w * qy)
    R[1, 0] = 2 * (qx * qy + w * qz)
    R[1, 1] = 1 - 2 * (qx * qx + qz * qz)
    R[1, 2] = 2 * (qy * qz - w * qx)
    R[2, 0] = 2 * (qx * qz - w * qy)
    R[2, 1] = 2 * (qy * qz + w * qx)
    R[2, 2] = 1 - 2 * (qx * qx + qy * qy)
    for j in range(3):
        sigma[j] = q[1 + j] / (1.0 + q[0])
        nu[j] = x[7 + j]
        nu[3 + j] = x[10 + j]


def flush_if_kernels_changed(dispatcher, modules) -> None:
    """numba keys a cached function by its own file's time stamp only: a study loop compiled with an
    older kernel from another module would be loaded as it was. A digest of those modules' sources kept
    beside the cache drops it when one of them changed."""
    cache = getattr(dispatcher, "_cache", None)
    where = getattr(cache, "cache_path", None)
    if not where:
        return
    digest = hashlib.sha256(b"".join(Path(m.__file__).read_bytes() for m in modules)).hexdigest()
    stamp = Path(where) / f"{dispatcher.__name__}.kernels-sha256"
    try:
        if stamp.read_text() == digest:
            return
    except OSError:
        pass
    cache.flush()
    try:
        stamp.write_text(digest)
    except OSError:  # a read-only cache: numba then compiles in memory anyway
        pass


def gain_rows(a, n: int) -> Array:
    """Gains as the kernels take them: (n, 6) contiguous float rows."""
    return np.ascontiguousarray(np.broadcast_to(np.asarray(a, dtype=float), (n, np.shape(a)[-1])))


def references(sc: Scenario, t_s: Array) -> tuple[Array, Array, Array]:
    """The leader's reference at every control instant: MRPs (N, 3), the same as matrices (N, 3, 3), position
    (N, 3). A step is two constants (before / after it); a shaped move is evaluated at each instant."""
    if sc.reference.shaping != "step":
        refs = [reference_at(sc, float(t)) for t in t_s]
        return (np.array([r.sigma for r in refs]), np.array([r.R for r in refs]), np.array([r.r for r in refs]))
    before, after = reference_at(sc, 0.0), reference_at(sc, sc.reference.step_time_s)
    late = (t_s >= sc.reference.step_time_s)[:, None]
    sigma = np.where(late, after.sigma, before.sigma)
    r = np.where(late, after.r, before.r)
    R = np.where(late[:, :, None], after.R, before.R)
    return np.ascontiguousarray(sigma), np.ascontiguousarray(R), np.ascontiguousarray(r)
