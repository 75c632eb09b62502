"""Follower consensus observers of chapters 2-4: each follower's estimate of the
leader's tracking error, reconstructed from the payload's motion alone.

One signature for the role (every observer here implements it; a test enumerates
them):

    step(state, meas, dt) -> state            the agent's own discrete integrator,
                                              measurement held over ``dt`` (ZOH)
    rate(state, meas) -> d state / dt         the continuous law, as in the thesis
    control_inputs(state, meas) -> ControlInputs  what the follower's wrench law feeds back
    estimate6(state) -> (..., n, 6)           the 6-vector tracking-error estimate e_i
                                              (MRP part, position part) for metrics;
                                              accepts states stacked over time too
    init_state(meas, guess) -> state          from the followers' initial guesses

``state`` is stacked over followers (leading axis n).  All gains are diagonal
entries; ``k_sum``/``zeta_sum`` are the sums over every agent, leader included.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from agents.laws.wrench import ControlInputs
from towline.attitude import antisym_vee, dcm_to_mrp, hat, so3_exp
from towline.measurement import PayloadMeasurement
from towline.payload import j_apply, jinvt_apply, jt_apply

Array = NDArray[np.float64]


class DesiredGuess(NamedTuple):
    """Followers' initial guesses of the desired configuration (C-1): MRPs ``sigma``
    (n, 3), the same attitude as ``R`` (n, 3, 3), position ``r`` (n, 3) world, and a
    twist guess ``nu`` (n, 6) for the velocity observers."""

    sigma: Array
    R: Array
    r: Array
    nu: Array


@dataclass(frozen=True)
class Reference:
    """The leader's desired configuration: MRPs, the same attitude as a matrix, position."""

    sigma: Array
    R: Array
    r: Array


def _zoh_first_order(x: Array, rate: Array, u: Array, dt: float) -> Array:
    """Exact step of ``x_dot = -rate * x + u`` with ``u`` held: the discrete form of
    ``e_dot = ... - Gamma K_sum e`` that keeps the disagreement decay exactly
    ``exp(-Gamma K_sum t)`` at any control rate."""
    a = np.exp(-rate * dt)
    return a * x + (1.0 - a) / rate * u


def rk4_held(f, x: Array, dt: float) -> Array:
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


@njit(cache=True)
def mrp_velocity_rk4(x, Xi, nu, g_nu, g_e, k_sum, zeta_sum, e_nu, e_e, dt):
    """RK4 over ``dt`` of Props 4-1.1/4-2.1 for each row of ``x`` (n, 12) = [nu_hat, e_hat], the measurement
    (``Xi`` (3, 3) = Xi(sigma), ``nu`` (6,)) held.  With it held the law is linear, x_dot = A x + c:

        nu_hat_dot = -(zeta_sum + Gamma_nu) nu_hat - K_sum J^T e_hat + (Gamma_nu + eps_nu) nu
        e_hat_dot  =  J (1 + Gamma_e) nu_hat + J (eps_e - Gamma_e) nu        (Gamma_e commutes with J, 2-6)

    with J = diag(Xi, I).  Gains (n, 6) per row, ``k_sum``/``zeta_sum`` (6,)."""
    n = x.shape[0]
    out = np.empty_like(x)
    c = np.empty(12)
    a_nu = np.empty(6)
    b_e = np.empty(6)
    y = np.empty(12)
    acc = np.empty(12)
    k = np.empty(12)
    w = np.empty(6)
    for i in range(n):
        for j in range(6):
            a_nu[j] = -(zeta_sum[j] + g_nu[i, j])
            b_e[j] = 1.0 + g_e[i, j]
            c[j] = (g_nu[i, j] + e_nu[i, j]) * nu[j]
            w[j] = (e_e[i, j] - g_e[i, j]) * nu[j]
        for r in range(3):  # c[6:] = J w
            c[6 + r] = Xi[r, 0] * w[0] + Xi[r, 1] * w[1] + Xi[r, 2] * w[2]
            c[9 + r] = w[3 + r]
        for j in range(12):
            y[j] = x[i, j]
            acc[j] = 0.0
        for stage in range(4):
            # k = A y + c
            for r in range(3):  # J^T e_hat: Xi^T on the attitude block
                jt = Xi[0, r] * y[6] + Xi[1, r] * y[7] + Xi[2, r] * y[8]
                k[r] = a_nu[r] * y[r] - k_sum[r] * jt + c[r]
                k[3 + r] = a_nu[3 + r] * y[3 + r] - k_sum[3 + r] * y[9 + r] + c[3 + r]
            for r in range(3):
                k[6 + r] = (Xi[r, 0] * b_e[0] * y[0] + Xi[r, 1] * b_e[1] * y[1] + Xi[r, 2] * b_e[2] * y[2]) + c[6 + r]
                k[9 + r] = b_e[3 + r] * y[3 + r] + c[9 + r]
            wgt = 1.0 if stage == 0 or stage == 3 else 2.0
            for j in range(12):
                acc[j] += wgt * k[j]
            h = 0.5 * dt if stage < 2 else dt
            if stage < 3:
                for j in range(12):
                    y[j] = x[i, j] + h * k[j]
        for j in range(12):
            out[i, j] = x[i, j] + dt / 6.0 * acc[j]
    return out


# --- chapter 2: MRPs, acceleration measurements -----------------------------------


@dataclass(frozen=True)
class MrpAccelerationObserver:
    """Props 2-2.1 and 2-3.1: ``e_dot_i = (1 + eps_i) J nu - Gamma_i (K_sum e_i - y)``,
    ``y = -J^-T (nu_dot + zeta_sum nu)``, ``eps_i = Gamma_i eps``.

    Erratum: 2-10 prints ``y`` without the minus sign; the reduced dynamics (2-7,
    2-33) give ``y = K_l e_l + sum_i K_i e_i`` only with it (2-32), used here.
    With identical gains and eps = 0 this is Prop 2-3.1; the disagreement then
    decays as exp(-Gamma K_sum t) (what 2-31 implies; 2-37 states n_f Gamma K).
    """

    gamma: Array  # (n, 6)
    k_sum: Array  # (6,)
    zeta_sum: Array  # (6,)
    epsilon: float = 0.0
    needs_acceleration = True

    def measurement(self, meas: PayloadMeasurement) -> Array:
        return -jinvt_apply(meas.Xi_inv, meas.nu_dot + self.zeta_sum * meas.nu)

    def rate(self, e: Array, meas: PayloadMeasurement) -> Array:
        q_dot = meas.q_dot
        return (1.0 + self.gamma * self.epsilon) * q_dot - self.gamma * (self.k_sum * e - self.measurement(meas))

    def step(self, e: Array, meas: PayloadMeasurement, dt: float) -> Array:
        q_dot = meas.q_dot
        u = (1.0 + self.gamma * self.epsilon) * q_dot + self.gamma * self.measurement(meas)
        return _zoh_first_order(e, self.gamma * self.k_sum, u, dt)

    def control_inputs(self, e: Array, meas: PayloadMeasurement) -> ControlInputs:
        return ControlInputs(jt_apply(meas.Xi, e), meas.nu)

    def estimate6(self, e: Array) -> Array:
        return e

    def init_state(self, meas: PayloadMeasurement, guess: DesiredGuess) -> Array:
        return np.concatenate([meas.sigma - guess.sigma, meas.position_m - guess.r], axis=-1)


# --- chapter 3: rotation matrices, acceleration measurements -----------------------


class GeometricState(NamedTuple):
    E: Array  # (n, 3, 3) estimate of E_i = R_des,i^T R_o
    e_r: Array  # (n, 3) estimate of r_o - r_des,i


@dataclass(frozen=True)
class GeometricAccelerationObserver:
    """Props 3-2.1, 3-3.1 and 3-4.1 (3-11, 3-27, 3-65):
    ``E_dot = E hat(Omega) - gamma E (k_sum P_a{E} - hat(y_R))``,
    ``e_r_dot = v - Gamma (K_sum e_r - y_r)``, ``y_R = -Omega_dot - zeta_sum Omega``,
    ``y_r = -v_dot - beta_sum v`` (3-12).  Without a leader (3-2.1) ``k_sum`` and
    ``K_sum`` are the followers' sums only.

    The SO(3) part is integrated on the group (second-order Runge-Kutta-Munthe-Kaas:
    ``E_dot = E S(E)`` with ``S`` skew), so ``E`` stays a rotation at any rate.
    """

    gamma_R: float  # identical for all followers (the proof needs it)
    k_sum: float
    zeta_sum: Array  # (3,) attitude damping sum
    gamma_r: Array  # (n, 3)
    K_r_sum: Array  # (3,)
    beta_sum: Array  # (3,)
    needs_acceleration = True

    def _spin(self, E: Array, meas: PayloadMeasurement) -> Array:
        y_R = -meas.omega_dot_rad_s2 - self.zeta_sum * meas.omega_rad_s
        return meas.omega_rad_s - self.gamma_R * (self.k_sum * antisym_vee(E) - y_R)

    def _y_r(self, meas: PayloadMeasurement) -> Array:
        return -meas.accel_m_s2 - self.beta_sum * meas.velocity_m_s

    def rate(self, state: GeometricState, meas: PayloadMeasurement) -> GeometricState:
        E_dot = state.E @ hat(self._spin(state.E, meas))
        e_r_dot = meas.velocity_m_s - self.gamma_r * (self.K_r_sum * state.e_r - self._y_r(meas))
        return GeometricState(E_dot, e_r_dot)

    def step(self, state: GeometricState, meas: PayloadMeasurement, dt: float) -> GeometricState:
        k1 = self._spin(state.E, meas)
        k2 = self._spin(state.E @ so3_exp(dt * k1), meas)
        E = state.E @ so3_exp(0.5 * dt * (k1 + k2))
        u = meas.velocity_m_s + self.gamma_r * self._y_r(meas)
        e_r = _zoh_first_order(state.e_r, self.gamma_r * self.K_r_sum, u, dt)
        return GeometricState(E, e_r)

    def control_inputs(self, state: GeometricState, meas: PayloadMeasurement) -> ControlInputs:
        err = np.concatenate([antisym_vee(state.E), state.e_r], axis=-1)
        return ControlInputs(err, meas.nu)

    def estimate6(self, state: GeometricState) -> Array:
        """MRP of E_i (principal set) with e_r: the same 6-vector the MRP chapters use."""
        return np.concatenate([dcm_to_mrp(state.E), state.e_r], axis=-1)

    def init_state(self, meas: PayloadMeasurement, guess: DesiredGuess) -> GeometricState:
        return GeometricState(np.swapaxes(guess.R, -1, -2) @ meas.R, meas.position_m - guess.r)


# --- chapter 4: MRPs, velocity measurements ----------------------------------------


@dataclass(frozen=True)
class MrpVelocityObserver:
    """Props 4-1.1 (individual gains, coupling eps) and 4-2.1 (identical gains):

        nu_hat_dot = -zeta_sum nu_hat - K_sum J^T e_hat - Gamma_nu (nu_hat - nu) + eps_nu nu
        e_hat_dot  =  J nu_hat + Gamma_e J (nu_hat - nu) + eps_e J nu

    Erratum: 4-15 prints ``-zeta_sum nu_i``; by 4-4 (a copy of the reduced dynamics)
    it is the estimate ``nu_hat_i``, used here.  ``Gamma_e`` has the structure (2-6)
    so it commutes with J.  State (n, 12) = [nu_hat, e_hat].
    """

    gamma_nu: Array  # (n, 6)
    gamma_e: Array  # (n, 6)
    k_sum: Array  # (6,)
    zeta_sum: Array  # (6,)
    epsilon_nu: Array | float = 0.0
    epsilon_e: Array | float = 0.0
    needs_acceleration = False

    def rate(self, x: Array, meas: PayloadMeasurement) -> Array:
        nu = meas.nu
        nu_hat, e_hat = x[..., :6], x[..., 6:]
        d_nu = nu_hat - nu
        nu_hat_dot = (
            -self.zeta_sum * nu_hat
            - self.k_sum * jt_apply(meas.Xi, e_hat)
            - self.gamma_nu * d_nu
            + self.epsilon_nu * nu
        )
        e_hat_dot = j_apply(meas.Xi, nu_hat + self.gamma_e * d_nu + self.epsilon_e * nu)
        return np.concatenate([nu_hat_dot, e_hat_dot], axis=-1)

    def kernel_gains(self, n: int) -> tuple:
        """The gains as the kernel takes them, (n, 6) contiguous rows, built once per n (the dataclass is
        frozen: the cache lives in the instance dict)."""
        cache = self.__dict__.setdefault("_kernel_cache", {})
        if n not in cache:
            rows = [np.ascontiguousarray(np.broadcast_to(np.asarray(g, dtype=float), (n, 6)))
                    for g in (self.gamma_nu, self.gamma_e)]  # fmt: skip
            eps = [np.ascontiguousarray(np.broadcast_to(np.asarray(g, dtype=float), (n, 6)))
                   for g in (self.epsilon_nu, self.epsilon_e)]  # fmt: skip
            cache[n] = (rows[0], rows[1], np.asarray(self.k_sum, dtype=float), np.asarray(self.zeta_sum, dtype=float),
                        eps[0], eps[1])  # fmt: skip
        return cache[n]

    def step(self, x: Array, meas: PayloadMeasurement, dt: float) -> Array:
        """Classical RK4 over the held measurement (a test checks it equals RK4 on ``rate``), compiled:
        ``mrp_velocity_rk4`` (one follower's step is a few hundred flops; numpy glue cost ~50 us)."""
        xs = np.ascontiguousarray(np.atleast_2d(x), dtype=float)
        out = mrp_velocity_rk4(xs, meas.Xi, meas.nu, *self.kernel_gains(xs.shape[0]), float(dt))
        return out.reshape(np.shape(x))

    def control_inputs(self, x: Array, meas: PayloadMeasurement) -> ControlInputs:
        return ControlInputs(jt_apply(meas.Xi, x[..., 6:]), x[..., :6])

    def estimate6(self, x: Array) -> Array:
        return x[..., 6:]

    def init_state(self, meas: PayloadMeasurement, guess: DesiredGuess) -> Array:
        e = np.concatenate([meas.sigma - guess.sigma, meas.position_m - guess.r], axis=-1)
        return np.concatenate([guess.nu, e], axis=-1)


@dataclass(frozen=True)
class NdiVelocityObserver:
    """Prop 4-3.1 (4-27), in configuration coordinates:

        q_hat_ddot = -zeta_sum q_hat_dot - K_sum e_hat - Gamma_nu (q_hat_dot - q_dot)
        e_hat_dot  =  q_hat_dot + Gamma_e (q_hat_dot - q_dot)

    State (n, 12) = [q_hat_dot, e_hat].
    """

    gamma_nu: Array  # (n, 6)
    gamma_e: Array  # (n, 6)
    k_sum: Array  # (6,)
    zeta_sum: Array  # (6,)
    needs_acceleration = False

    def rate(self, x: Array, meas: PayloadMeasurement) -> Array:
        q_dot = meas.q_dot
        qh_dot, e_hat = x[..., :6], x[..., 6:]
        d = qh_dot - q_dot
        return np.concatenate(
            [-self.zeta_sum * qh_dot - self.k_sum * e_hat - self.gamma_nu * d, qh_dot + self.gamma_e * d], axis=-1
        )

    def step(self, x: Array, meas: PayloadMeasurement, dt: float) -> Array:
        return rk4_held(lambda s: self.rate(s, meas), x, dt)

    def control_inputs(self, x: Array, meas: PayloadMeasurement) -> ControlInputs:
        return ControlInputs(x[..., 6:], x[..., :6])

    def estimate6(self, x: Array) -> Array:
        return x[..., 6:]

    def init_state(self, meas: PayloadMeasurement, guess: DesiredGuess) -> Array:
        e = np.concatenate([meas.sigma - guess.sigma, meas.position_m - guess.r], axis=-1)
        return np.concatenate([j_apply(meas.Xi, guess.nu), e], axis=-1)


OBSERVERS = (MrpAccelerationObserver, GeometricAccelerationObserver, MrpVelocityObserver, NdiVelocityObserver)


# --- the leader's side: its true error, in each family's coordinates -----------------


def leader_inputs(family: str, meas: PayloadMeasurement, ref: Reference) -> tuple[ControlInputs, Array]:
    """The leader's wrench-law inputs from its known reference, and its true e_l as the
    6-vector the followers estimate (``estimate6``'s counterpart), each (1, 6)."""
    e_pos = meas.position_m - ref.r
    if family == "geometric_acceleration":
        E_l = ref.R.T @ meas.R  # E_l = R_des^T R_o (3-25)
        err = np.concatenate([antisym_vee(E_l), e_pos])
        e6 = np.concatenate([dcm_to_mrp(E_l), e_pos])
        return ControlInputs(err[None], meas.nu[None]), e6[None]
    e_l = np.concatenate([meas.sigma - ref.sigma, e_pos])  # 2-4
    if family == "ndi_velocity":
        return ControlInputs(e_l[None], meas.q_dot[None]), e_l[None]
    return ControlInputs(jt_apply(meas.Xi, e_l)[None], meas.nu[None]), e_l[None]


# --- compiled forms for the lockstep study's closed loop (mission.study) ----------------------------
# Each is its observer's ``step`` / ``control_inputs`` for every follower at once, from the measurement's
# parts, without Python in between (``MrpVelocityObserver.step`` already is ``mrp_velocity_rk4``);
# tests/test_study_compiled.py checks each against the observer's own method to 1e-12.


@njit(cache=True)
def mrp_acceleration_step_kernel(e, gamma, k_sum, zeta_sum, epsilon, Xi, Xi_inv, nu, nu_dot, dt, out):
    """``MrpAccelerationObserver.step`` into ``out``: e (n, 6), gamma (n, 6), ``Xi`` (3, 3) = Xi(sigma) and
    ``Xi_inv`` its inverse (as ``PayloadMeasurement`` has them), nu / nu_dot (6,), k_sum / zeta_sum (6,)."""
    w = np.empty(6)
    for j in range(6):
        w[j] = nu_dot[j] + zeta_sum[j] * nu[j]
    y = np.empty(6)
    q_dot = np.empty(6)
    for r in range(3):  # y = -J^-T w (2-10 with its erratum), q_dot = J nu
        y[r] = -(w[0] * Xi_inv[0, r] + w[1] * Xi_inv[1, r] + w[2] * Xi_inv[2, r])
        y[3 + r] = -w[3 + r]
        q_dot[r] = Xi[r, 0] * nu[0] + Xi[r, 1] * nu[1] + Xi[r, 2] * nu[2]
        q_dot[3 + r] = nu[3 + r]
    for i in range(e.shape[0]):
        for j in range(6):
            u = (1.0 + gamma[i, j] * epsilon) * q_dot[j] + gamma[i, j] * y[j]
            rate = gamma[i, j] * k_sum[j]
            a = np.exp(-rate * dt)
            out[i, j] = a * e[i, j] + (1.0 - a) / rate * u


@njit(cache=True)
def jt_rows_kernel(Xi, e6, out):
    """``jt_apply`` for rows: out_i = [Xi^T e_i[:3]; e_i[3:]], e6 (n, 6) (a view of wider rows is fine)."""
    for i in range(e6.shape[0]):
        for r in range(3):
            out[i, r] = e6[i, 0] * Xi[0, r] + e6[i, 1] * Xi[1, r] + e6[i, 2] * Xi[2, r]
            out[i, 3 + r] = e6[i, 3 + r]


@njit(cache=True)
def so3_exp_into(phi, out):
    """``towline.attitude.so3_exp`` of one vector (its small-angle branch included)."""
    th = np.sqrt(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2])
    if th < 1e-6:
        a = 1.0 - th**2 / 6.0
        b = 0.5 - th**2 / 24.0
    else:
        a = np.sin(th) / th
        b = (1.0 - np.cos(th)) / th**2
    x, y, z = phi[0], phi[1], phi[2]
    # hat(phi) and hat(phi)^2 = phi phi^T - |phi|^2 I, written out (no 3x3 products through BLAS)
    P = ((0.0, -z, y), (z, 0.0, -x), (-y, x, 0.0))
    for r in range(3):
        for c in range(3):
            pp = P[r][0] * P[0][c] + P[r][1] * P[1][c] + P[r][2] * P[2][c]
            out[r, c] = (1.0 if r == c else 0.0) + a * P[r][c] + b * pp


@njit(cache=True)
def _mm3_into(A, B, out):
    """out = A B for 3x3 matrices (``out`` not ``A`` or ``B``)."""
    for r in range(3):
        for c in range(3):
            out[r, c] = A[r, 0] * B[0, c] + A[r, 1] * B[1, c] + A[r, 2] * B[2, c]


@njit(cache=True)
def _geometric_spin(E, omega, y_R, gamma_R, k_sum, out):
    av0 = 0.5 * (E[2, 1] - E[1, 2])
    av1 = 0.5 * (E[0, 2] - E[2, 0])
    av2 = 0.5 * (E[1, 0] - E[0, 1])
    out[0] = omega[0] - gamma_R * (k_sum * av0 - y_R[0])
    out[1] = omega[1] - gamma_R * (k_sum * av1 - y_R[1])
    out[2] = omega[2] - gamma_R * (k_sum * av2 - y_R[2])


@njit(cache=True)
def geometric_step_kernel(E, e_r, gamma_R, k_sum, zeta_sum, gamma_r, K_r_sum, beta_sum, nu, nu_dot, dt,
                          E_out, e_r_out):  # fmt: skip
    """``GeometricAccelerationObserver.step`` into ``E_out`` (n, 3, 3) and ``e_r_out`` (n, 3): E (n, 3, 3),
    e_r (n, 3), gamma_r (n, 3), zeta_sum / K_r_sum / beta_sum (3,), nu = [Omega; v], nu_dot (6,)."""
    omega = nu[:3]
    y_R = np.empty(3)
    y_r = np.empty(3)
    for j in range(3):
        y_R[j] = -nu_dot[j] - zeta_sum[j] * omega[j]
        y_r[j] = -nu_dot[3 + j] - beta_sum[j] * nu[3 + j]
    k1 = np.empty(3)
    k2 = np.empty(3)
    phi = np.empty(3)
    X = np.empty((3, 3))
    EX = np.empty((3, 3))
    for i in range(E.shape[0]):
        Ei = E[i]
        _geometric_spin(Ei, omega, y_R, gamma_R, k_sum, k1)
        for j in range(3):
            phi[j] = dt * k1[j]
        so3_exp_into(phi, X)
        _mm3_into(Ei, X, EX)
        _geometric_spin(EX, omega, y_R, gamma_R, k_sum, k2)
        for j in range(3):
            phi[j] = 0.5 * dt * (k1[j] + k2[j])
        so3_exp_into(phi, X)
        _mm3_into(Ei, X, E_out[i])
        for j in range(3):
            u = nu[3 + j] + gamma_r[i, j] * y_r[j]
            rate = gamma_r[i, j] * K_r_sum[j]
            a = np.exp(-rate * dt)
            e_r_out[i, j] = a * e_r[i, j] + (1.0 - a) / rate * u


@njit(cache=True)
def geometric_inputs_kernel(E, e_r, out):
    """``GeometricAccelerationObserver.control_inputs``' error: [P_a{E_i}^V; e_r,i] (n, 6)."""
    for i in range(E.shape[0]):
        out[i, 0] = 0.5 * (E[i, 2, 1] - E[i, 1, 2])
        out[i, 1] = 0.5 * (E[i, 0, 2] - E[i, 2, 0])
        out[i, 2] = 0.5 * (E[i, 1, 0] - E[i, 0, 1])
        for j in range(3):
            out[i, 3 + j] = e_r[i, j]


@njit(cache=True)
def _ndi_rate(x, gamma_nu, gamma_e, k_sum, zeta_sum, q_dot, out):
    for i in range(x.shape[0]):
        for j in range(6):
            d = x[i, j] - q_dot[j]
            out[i, j] = -zeta_sum[j] * x[i, j] - k_sum[j] * x[i, 6 + j] - gamma_nu[i, j] * d
            out[i, 6 + j] = x[i, j] + gamma_e[i, j] * d


@njit(cache=True)
def ndi_velocity_rk4_kernel(x, gamma_nu, gamma_e, k_sum, zeta_sum, q_dot, dt):
    """``NdiVelocityObserver.step``: classical RK4 of 4-27 over ``dt``, q_dot (6,) held; x (n, 12)."""
    k1 = np.empty_like(x)
    k2 = np.empty_like(x)
    k3 = np.empty_like(x)
    k4 = np.empty_like(x)
    _ndi_rate(x, gamma_nu, gamma_e, k_sum, zeta_sum, q_dot, k1)
    _ndi_rate(x + 0.5 * dt * k1, gamma_nu, gamma_e, k_sum, zeta_sum, q_dot, k2)
    _ndi_rate(x + 0.5 * dt * k2, gamma_nu, gamma_e, k_sum, zeta_sum, q_dot, k3)
    _ndi_rate(x + dt * k3, gamma_nu, gamma_e, k_sum, zeta_sum, q_dot, k4)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
