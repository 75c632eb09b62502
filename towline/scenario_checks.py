"""The scenario checks that a single key's range cannot say (``towline.scenario``): the name, rigid-body inertias,
and the rules that tie keys together (thrust against weight, rates, agents, laws, towing, liveness tones,
followers' start), each a ScenarioError naming the key to change."""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

from towline.scenario_error import ScenarioError

if TYPE_CHECKING:
    from towline.scenario import Scenario

_NAME_CHARS = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]{0,99}")
# principal moments of a rigid body satisfy I_i + I_j >= I_k; the slack covers rounded inputs (the default
# vehicle's 0.062 + 0.062 against 0.125 is 0.8 % short: a flat disc's I_z = I_x + I_y, rounded)
_INERTIA_SLACK = 0.01


def check_name(source: str, name: str) -> None:
    """scenario.name makes the default output directory ``runs/NAME-...``: a plain name, never a path."""
    if not _NAME_CHARS.fullmatch(name):
        raise ScenarioError(source, "scenario.name", f"{name!r} is not a plain name; allowed: up to 100 letters, "
                                                     "digits and _ . + - (no path, no leading dot)")  # fmt: skip


def _check_inertia(source: str, key: str, inertia) -> None:
    a, b, c = (float(v) for v in inertia)
    for i, j, k, name in ((a, b, c, "I_z"), (b, c, a, "I_x"), (a, c, b, "I_y")):
        if i + j < k * (1.0 - _INERTIA_SLACK):
            raise ScenarioError(source, key, f"{list(inertia)} is not a rigid body's: {name} exceeds the sum of "
                                             "the other two principal moments; allowed: I_x + I_y >= I_z and "
                                             "its permutations")  # fmt: skip


def cross_checks(sc: Scenario) -> None:
    """The checks that involve more than one key, each a ScenarioError naming the key to change."""
    _check_vehicles_and_rates(sc)
    _check_agents(sc)
    _check_towing(sc)
    _check_followers(sc)


def _check_vehicles_and_rates(sc: Scenario) -> None:
    src = sc.source
    r = sc.rates
    _check_inertia(src, "payload.inertia_kgm2", sc.payload.inertia_kgm2)
    _check_inertia(src, "vehicles.inertia_kgm2", sc.vehicles.inertia_kgm2)
    _check_inertia(src, "winch_leader.inertia_kgm2", sc.winch_leader.inertia_kgm2)
    v = sc.vehicles
    if (sc.towed or sc.free_flight) and v.max_thrust_N <= v.mass_kg * sc.payload.gravity_m_s2:
        raise ScenarioError(src, "vehicles.max_thrust_N", f"{v.max_thrust_N:g} N cannot lift the vehicle's own "
                                                          f"weight ({v.mass_kg * sc.payload.gravity_m_s2:g} N); "
                                                          "allowed: more than vehicles.mass_kg x gravity")  # fmt: skip
    for key, rate, what in (("rates.control_rate_hz", r.control_rate_hz, "control rate"),
                            ("sitl.control_rate_hz", sc.sitl.control_rate_hz, "SITL control rate")):  # fmt: skip
        ratio = 1.0 / (r.physics_dt_s * rate)
        if ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-6:
            raise ScenarioError(
                src, key, f"the physics rate ({1.0 / r.physics_dt_s:g} Hz) must be an integer multiple of the {what} "
                f"({rate:g} Hz)",
            )  # fmt: skip


def _check_agents(sc: Scenario) -> None:
    src = sc.source
    a = sc.agents
    if a.follower_actuation == "force" and 0 < a.n_followers < 3 and a.leader_kind != "uav":
        raise ScenarioError(
            src,
            "agents.n_followers",
            "force-actuated followers need at least 3 (the generalized inverse 2-25 needs them)",
        )
    if a.follower_actuation == "force" and a.n_followers and 0 < a.attachment_slots < 3:
        raise ScenarioError(
            src,
            "agents.attachment_slots",
            "fewer than 3 attachment slots put every force follower's point on one line: the generalized "
            "inverse (2-25) is singular; allowed: 0 (n_followers + 1, the thesis' C-1) or >= 3",
        )
    if a.gain_shares:
        if len(a.gain_shares) != a.n_agents:
            raise ScenarioError(
                src, "agents.gain_shares", f"needs {a.n_agents} entries (leader first), got {len(a.gain_shares)}"
            )
        if min(a.gain_shares) <= 0.0:
            raise ScenarioError(src, "agents.gain_shares", "entries must be positive")
        if a.follower_actuation == "force" or sc.law.family not in ("mrp_acceleration", "mrp_velocity"):
            raise ScenarioError(
                src,
                "agents.gain_shares",
                "individual gains are only allowed for wrench-actuated followers with the mrp_acceleration or "
                "mrp_velocity law (Props 2-2.1, 4-1.1); the other laws need identical gains",
            )
    if sc.law.family == "ndi_velocity" and a.follower_actuation != "force":
        raise ScenarioError(
            src, "agents.follower_actuation", "the NDI law (Prop 4-3.1) is the underactuated case: 'force'"
        )
    if a.leader_kind == "wrench" and a.n_leaders != 1:
        raise ScenarioError(src, "agents.n_leaders", "a wrench leader (chapters 2-4) is one agent at the CoG: 1")
    if a.leader_kind == "winch" and a.n_leaders != 1:
        raise ScenarioError(src, "agents.n_leaders", "the chapter 6 winch leader is a single UAV: 1")
    if a.leader_kind == "uav":
        if a.n_leaders < 3:
            raise ScenarioError(
                src, "agents.n_leaders", "UAV leaders on single cables need at least 3 to control the payload (5-5)"
            )
        n = a.n_agents
        if a.leader_slots:
            if len(a.leader_slots) != a.n_leaders or len(set(a.leader_slots)) != a.n_leaders:
                raise ScenarioError(src, "agents.leader_slots", f"needs {a.n_leaders} distinct slot indices")
            if min(a.leader_slots) < 0 or max(a.leader_slots) >= n:
                raise ScenarioError(src, "agents.leader_slots", f"slot indices must be in 0..{n - 1}")


def _check_towing(sc: Scenario) -> None:
    src, a = sc.source, sc.agents
    if sc.towed:
        if sc.law.family not in ("mrp_velocity", "mrp_acceleration"):
            raise ScenarioError(
                src, "law.family", "UAVs on cables use the MRP wrench laws: 'mrp_velocity' (5-3) or 'mrp_acceleration'"
            )
        if a.follower_actuation != "force":
            raise ScenarioError(src, "agents.follower_actuation", "UAV followers pull on cables: 'force'")
        if a.gain_shares:
            raise ScenarioError(src, "agents.gain_shares", "towing scenarios split the gains evenly (C-2-1)")
    lv = sc.liveness
    if a.leader_kind == "uav" and lv.tone_force_N > 0.0:
        top = lv.tone_base_hz + (a.n_leaders - 1) * lv.tone_spacing_hz
        if top > sc.sitl.control_rate_hz / 5.0:  # a tone needs >= 5 setpoints per period to be one
            raise ScenarioError(
                src, "liveness.tone_spacing_hz", f"the highest leader tone ({top:g} Hz) must be at most a fifth of the "
                f"SITL control rate ({sc.sitl.control_rate_hz:g} Hz); lower liveness.tone_base_hz or the spacing",
            )  # fmt: skip
        if lv.tone_spacing_hz < 2.0 / lv.window_s - 1e-9:
            raise ScenarioError(
                src, "liveness.tone_spacing_hz", f"tones closer than 2 / liveness.window_s ({2.0 / lv.window_s:g} Hz) "
                "leak into each other's lock-in (the Hann window's main lobe)",
            )  # fmt: skip


def _check_followers(sc: Scenario) -> None:
    src = sc.source
    f = sc.followers
    if f.init_angle_min_deg > f.init_angle_max_deg:
        raise ScenarioError(src, "followers.init_angle_min_deg", "must not exceed followers.init_angle_max_deg")
    if f.init_angle_mode == "split" and f.init_angle_min_deg < 0.0:
        raise ScenarioError(
            src, "followers.init_angle_min_deg", "'split' spreads over [min, max] and [-max, -min]: min must be >= 0"
        )
