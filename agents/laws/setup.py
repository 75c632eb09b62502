"""From a scenario to the laws every agent runs: gains split over the agents (C-2-1),
the observer with its gains, the wrench law, the followers' initial guesses (C-1).

The agent process and the study runner both call ``build_laws``, so a follower in
SITL runs exactly what it runs in the study.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from agents.laws.consensus import (
    DesiredGuess,
    GeometricAccelerationObserver,
    MrpAccelerationObserver,
    MrpVelocityObserver,
    NdiVelocityObserver,
    Reference,
)
from agents.laws.wrench import Gains, ndi_wrench, pd_wrench
from towline.attitude import (
    axis_angle_to_dcm,
    axis_angle_to_mrp,
    mrp_to_quat,
    quat_exp,
    quat_log,
    quat_multiply,
    quat_to_dcm,
    quat_to_principal_mrp,
)
from towline.payload import PayloadModel, disc_attachment_points, rim_points
from towline.scenario import Scenario, ScenarioError

Array = NDArray[np.float64]


@dataclass(frozen=True)
class LawSet:
    family: str
    n_agents: int  # leader(s) + followers sharing the gravity compensation
    leader_gains: Gains  # (n_leaders, 6)
    follower_gains: Gains  # (n_f, 6)
    observer: object | None  # one of consensus.OBSERVERS, None without followers
    wrench: Callable  # pd_wrench or ndi_wrench
    follower_actuation: str  # "force" (at the attachment point) or "wrench" (at the CoG)
    k_sum: Array  # (6,)
    zeta_sum: Array  # (6,)


@dataclass(frozen=True)
class AgentLayout:
    """Where the force-actuated agents pull. ``attach_m`` (n, 3) body-frame points from the
    CoG are the rows of ``PayloadModel.attachment_m`` the wrench is distributed over (2-25);
    ``leader_rows`` / ``follower_rows`` index them.  A CoG-wrench leader (chapters 2-4) or the
    winch leader (chapter 6) has no row: its ``leader_rows`` is empty."""

    attach_m: Array
    leader_rows: Array
    follower_rows: Array


def default_leader_slots(n_agents: int, n_leaders: int) -> tuple[int, ...]:
    """Leaders spread evenly over the rim (section 5-4: three leaders ~120 deg apart)."""
    return tuple(int(round(j * n_agents / n_leaders)) % n_agents for j in range(n_leaders))


def believed(sc: Scenario) -> Scenario:
    """The scenario as the agents believe it: the payload with ``model_error`` applied (mass and inertia
    scaled, the CoG moved by ``cog_error_m``), so that the laws run on a wrong model while the physics
    runs the truth.  The scenario itself when there is no model error."""
    me = sc.model_error
    if me.mass_scale == 1.0 and me.inertia_scale == 1.0 and not any(me.cog_error_m):
        return sc
    p = sc.payload
    payload = replace(
        p,
        mass_kg=p.mass_kg * me.mass_scale,
        inertia_kgm2=tuple(v * me.inertia_scale for v in p.inertia_kgm2),
        cog_offset_m=tuple(a + b for a, b in zip(p.cog_offset_m, me.cog_error_m, strict=True)),
    )
    return replace(sc, payload=payload, model_error=replace(me, mass_scale=1.0, inertia_scale=1.0,
                                                              cog_error_m=(0.0, 0.0, 0.0)))  # fmt: skip


def agent_layout(sc: Scenario, alone: bool = False) -> AgentLayout:
    """Chapters 2-4 and 6: the followers on the rim at the C-1 points (slot 0 of n_f + 1
    left free: the leader acts at the CoG or through its own cables).  Chapter 5: every
    agent on the rim, equally spaced (slot k at 2 pi k / n), leaders at ``leader_slots``.
    ``alone`` (the benchmark) keeps the leaders' rows only."""
    p, a = sc.payload, sc.agents
    b = np.array(p.cog_offset_m)
    if a.leader_kind == "uav":
        n = a.n_agents
        pts = rim_points(n, p.radius_m, b)
        lead = np.array(a.leader_slots or default_leader_slots(n, a.n_leaders), dtype=int)
        if alone:
            return AgentLayout(pts[lead], np.arange(lead.size), np.arange(0))
        foll = np.array([k for k in range(n) if k not in set(lead.tolist())], dtype=int)
        return AgentLayout(pts, lead, foll)
    if alone:
        return AgentLayout(np.zeros((0, 3)), np.arange(0), np.arange(0))
    pts = disc_attachment_points(a.n_followers, p.radius_m, b, a.attachment_slots or None)
    return AgentLayout(pts, np.arange(0), np.arange(a.n_followers))


def leader_agents(sc: Scenario) -> tuple[int, ...]:
    """The agent (process, vehicle) indices of the leaders in SITL: the chapter 6 winch leader is vehicle 0, before
    the single-cable followers; UAV leaders are their cable rows (``agent_layout``)."""
    if sc.agents.leader_kind == "winch":
        return (0,)
    return tuple(int(r) for r in agent_layout(sc).leader_rows)


def payload_model(sc: Scenario, alone: bool = False) -> PayloadModel:
    p = sc.payload
    return PayloadModel(
        mass_kg=p.mass_kg,
        inertia_kgm2=np.diag(p.inertia_kgm2),
        attachment_m=agent_layout(sc, alone).attach_m,
        gravity_m_s2=p.gravity_m_s2,
    )


def gain_sums(sc: Scenario) -> tuple[Array, Array]:
    """K_sum and zeta_sum as 6-vectors [attitude; position] (Table C-2).  The MRP laws
    with ``J^T`` in the feedback see the attitude gain divided by 16 when linearised
    (Xi ~ I/4 twice), hence ``mrp_gain_factor`` (C-2-1); the geometric law (sin th ~ th)
    and the NDI law (which imposes sigma_ddot = -zeta sigma_dot - K e) use factor 1,
    which their scenario files set."""
    L = sc.law
    k_att = L.k_sum * (L.mrp_gain_factor if L.family in ("mrp_acceleration", "mrp_velocity", "ndi_velocity") else 1.0)
    k_sum = np.array([k_att] * 3 + [L.k_sum] * 3)
    zeta_sum = np.full(6, L.zeta_sum)
    return k_sum, zeta_sum


def gain_shares(sc: Scenario, alone: bool = False) -> Array:
    """Each agent's share of the centralised gains (leaders first): even by default (C-2-1).
    ``alone`` (the benchmark): the leaders alone share the full gains."""
    if alone:
        return np.full(sc.agents.n_leaders, 1.0 / sc.agents.n_leaders)
    if sc.agents.gain_shares:
        s = np.asarray(sc.agents.gain_shares, dtype=float)
        return s / s.sum()
    return np.full(sc.agents.n_agents, 1.0 / sc.agents.n_agents)


def build_laws(sc: Scenario, alone: bool = False) -> LawSet:
    """``alone=True`` is the benchmark: the leader with the full gains and no followers."""
    L, a = sc.law, sc.agents
    k_sum, zeta_sum = gain_sums(sc)
    shares = gain_shares(sc, alone)
    n_l = a.n_leaders
    n_f = 0 if alone else a.n_followers
    K = shares[:, None] * k_sum
    Z = shares[:, None] * zeta_sum
    leader = Gains(Z[:n_l], K[:n_l])
    follower = Gains(Z[n_l:], K[n_l:])
    obs = None
    if n_f:
        ones = np.ones((n_f, 6))
        if L.family == "mrp_acceleration":
            gamma = ones * np.array([L.gamma_attitude] * 3 + [L.gamma_position] * 3)
            obs = MrpAccelerationObserver(gamma=gamma, k_sum=k_sum, zeta_sum=zeta_sum, epsilon=L.epsilon)
        elif L.family == "geometric_acceleration":
            obs = GeometricAccelerationObserver(
                gamma_R=L.gamma_attitude,
                k_sum=float(k_sum[0]),
                zeta_sum=zeta_sum[:3],
                gamma_r=ones[:, :3] * L.gamma_position,
                K_r_sum=k_sum[3:],
                beta_sum=zeta_sum[3:],
            )
        elif L.family == "mrp_velocity":
            obs = MrpVelocityObserver(
                gamma_nu=ones * L.gamma_nu,
                gamma_e=ones * L.gamma_e,
                k_sum=k_sum,
                zeta_sum=zeta_sum,
                epsilon_nu=L.epsilon_nu,
                epsilon_e=L.epsilon_e,
            )
            check_observer_gain_constraint(sc, obs, leader, follower)
        else:
            obs = NdiVelocityObserver(
                gamma_nu=ones * L.gamma_nu, gamma_e=ones * L.gamma_e, k_sum=k_sum, zeta_sum=zeta_sum
            )
    return LawSet(
        family=L.family,
        n_agents=n_l + n_f,
        leader_gains=leader,
        follower_gains=follower,
        observer=obs,
        wrench=ndi_wrench if L.family == "ndi_velocity" else pd_wrench,
        follower_actuation=a.follower_actuation,
        k_sum=k_sum,
        zeta_sum=zeta_sum,
    )


def cable_agents(sc: Scenario, alone: bool = False, rows=None):
    """The single-cable UAV agents of a towing scenario (chapters 5-6) with their gains;
    ``rows`` selects some of them (an agent process: its own row)."""
    from agents.laws.towing import CableAgents, CableGains, mu_for_cable_angle

    laws = build_laws(sc, alone)
    lay = agent_layout(sc, alone)
    model = payload_model(sc, alone)
    n = model.attachment_m.shape[0]
    Z, K = np.zeros((n, 6)), np.zeros((n, 6))
    if sc.agents.leader_kind == "uav":
        Z[lay.leader_rows], K[lay.leader_rows] = laws.leader_gains.zeta, laws.leader_gains.K
    if lay.follower_rows.size:
        Z[lay.follower_rows], K[lay.follower_rows] = laws.follower_gains.zeta, laws.follower_gains.K
    c = sc.cables
    mu = mu_for_cable_angle(model.mass_kg, model.gravity_m_s2, model.attachment_m, c.angle_deg, c.lean) if n else 0.0
    rows = np.arange(n) if rows is None else np.atleast_1d(np.asarray(rows))
    return CableAgents(
        model=model, rows=rows, zeta=Z[rows], K=K[rows], n_agents=laws.n_agents, mu=mu, zeta_sum=laws.zeta_sum,
        k_sum=laws.k_sum, uav_mass_kg=np.full(rows.size, sc.vehicles.mass_kg),
        cable_length_m=np.full(rows.size, c.length_m), gains=CableGains(c.k_p, c.k_d),
    )  # fmt: skip


def check_observer_gain_constraint(sc: Scenario, obs: MrpVelocityObserver, leader: Gains, follower: Gains) -> None:
    """The constraint (4-5) of Prop 4-1.1, per follower i and diagonal entry:

    Gamma_v,i > -zeta_l - 1/2 sum_j zeta_j + 1/2 K_i^-1 (Gamma_e,i + I)^-1 (sum_j (Gamma_e,j + I) K_j) zeta_i
    """
    zl = leader.zeta.sum(axis=0)
    zsum_f = follower.zeta.sum(axis=0)
    ge1 = obs.gamma_e + 1.0
    total = (ge1 * follower.K).sum(axis=0)
    bound = -zl - 0.5 * zsum_f + 0.5 * total * follower.zeta / (follower.K * ge1)
    bad = np.argwhere(obs.gamma_nu <= bound)
    if bad.size:
        i, j = bad[0]
        raise ScenarioError(
            sc.source,
            "law.gamma_nu",
            f"violates the observer gain constraint (4-5) for follower {i + 1}, axis {j}: "
            f"needs > {bound[i, j]:.4g}, has {obs.gamma_nu[i, j]:.4g}",
        )


def _target_at(sc: Scenario, t_s: float, changes=()) -> Reference:
    """The reference as a sequence of steps: the origin until the scenario's step (C-1), then the step, then
    the live changes from the GCS: the latest one activated by ``t_s`` wins."""
    live = [c for c in changes if c.t_activate_s <= t_s]
    if live:
        c = max(live, key=lambda c: c.t_activate_s)
        sigma, R = c.sigma_R()
        return Reference(sigma, R, np.array(c.position_m))
    if t_s < sc.reference.step_time_s:
        return Reference(np.zeros(3), np.eye(3), np.zeros(3))
    ref = sc.reference
    return _step_reference(tuple(ref.axis), float(ref.angle_deg), tuple(ref.position_m))


@lru_cache(maxsize=16)
def _step_reference(axis: tuple, angle_deg: float, position_m: tuple) -> Reference:
    """The scenario's step as a Reference, built once (a leader agent asks for it every tick; the axis-angle
    conversions were a third of its laws' time). Its arrays are read-only: every caller shares them."""
    th = np.radians(angle_deg)
    out = Reference(axis_angle_to_mrp(np.array(axis), th), axis_angle_to_dcm(np.array(axis), th), np.array(position_m))
    for a in (out.sigma, out.R, out.r):
        a.flags.writeable = False
    return out


def reference_at(sc: Scenario, t_s: float, changes=()) -> Reference:
    """The leader's reference at ``t_s`` on the mission clock: the steps of ``_target_at`` (``changes``:
    ``towline.commands.ReferenceChange``, ``t_activate_s`` on the same clock), or with
    ``reference.shaping = "smooth"`` each step made a move over ``reference.transition_s`` from where the
    reference was when the step came (DESIGN.md's optional shaping for SITL): the position along the
    minimum-jerk profile ``s = 10u^3 - 15u^4 + 6u^5``, the attitude turned about the one axis between the
    two, by ``s`` of the angle (a geodesic on SO(3)). A leader's law then sees an error that grows with
    the move instead of the whole step at once."""
    target = _target_at(sc, t_s, changes)
    ref = sc.reference
    if ref.shaping == "step":
        return target
    past = [s for s in {ref.step_time_s, *(c.t_activate_s for c in changes)} if s <= t_s]
    if not past or t_s - max(past) >= ref.transition_s:
        return target
    t_k = max(past)
    prev = reference_at(sc, t_k - 1e-9, changes)  # where the reference was (earlier switches only: terminates)
    u = (t_s - t_k) / ref.transition_s
    s = u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)
    q0, q1 = mrp_to_quat(prev.sigma), mrp_to_quat(target.sigma)
    q = quat_multiply(q0, quat_exp(s * quat_log(quat_multiply(q0 * np.array([1.0, -1.0, -1.0, -1.0]), q1))))
    return Reference(quat_to_principal_mrp(q), quat_to_dcm(q), prev.r + s * (target.r - prev.r))


def initial_guesses(sc: Scenario, r0: Array, nu0: Array) -> DesiredGuess:
    """C-1: the followers' guesses of the desired attitude spread over the scenario's
    angle range with equal spacing, about random axes (standard normal, seeded);
    positions and twist guesses random around the true start (``init_*_spread``).

    ``linspace`` spans [min, max] inclusive (the thesis' -180..+180 deg, C-1);
    ``split`` puts half in [min, max] and half in [-max, -min], at the midpoints of
    equal sub-intervals so that no estimate sits on the +-90 deg border (3-6).
    """
    n = sc.agents.n_followers
    f = sc.followers
    rng = np.random.default_rng(sc.scenario.seed)
    axes = rng.standard_normal((n, 3))
    if f.init_angle_mode == "linspace":
        ang = np.linspace(f.init_angle_min_deg, f.init_angle_max_deg, n) if n > 1 else np.array([f.init_angle_min_deg])
    else:
        n_neg = n // 2
        n_pos = n - n_neg

        def mids(m):
            return f.init_angle_min_deg + (f.init_angle_max_deg - f.init_angle_min_deg) * (np.arange(m) + 0.5) / max(
                m, 1
            )

        ang = np.concatenate([-mids(n_neg)[::-1], mids(n_pos)])
    th = np.radians(ang)
    r = r0 + f.init_position_spread_m * rng.standard_normal((n, 3))
    nu = nu0 + f.init_velocity_spread * rng.standard_normal((n, 6))
    return DesiredGuess(axis_angle_to_mrp(axes, th), axis_angle_to_dcm(axes, th), r, nu)
