"""Scenario schema: frozen dataclasses, TOML loading, ``--set`` overrides, validation.

A scenario file is TOML with the sections below. Every key is declared once in
``_SCHEMA`` with its type, default, allowed range and unit; anything else in a
file is an error that names the file, the key and what is allowed.  Agents and
the simulator read scenarios too, so the schema lives here, below them.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from towline.scenario_checks import check_name, cross_checks
from towline.scenario_error import ScenarioError

# --- field specifications -------------------------------------------------------


@dataclass(frozen=True)
class _Spec:
    kind: str  # "float" "int" "str" "bool" "vec3" "floats" "ints" "strs"
    default: Any
    check: Callable[[Any], str | None] | None = None  # returns a problem or None
    allowed: str = ""  # human text for the error message
    choices: tuple[str, ...] = ()


def _range(lo=None, hi=None, lo_open=False, hi_open=False):
    def check(x):
        vals = np.atleast_1d(np.asarray(x, dtype=float))
        for v in vals:
            if lo is not None and (v < lo or (lo_open and v == lo)):
                return "out of range"
            if hi is not None and (v > hi or (hi_open and v == hi)):
                return "out of range"
        return None

    lo_s = "" if lo is None else (f"> {lo}" if lo_open else f">= {lo}")
    hi_s = "" if hi is None else (f"< {hi}" if hi_open else f"<= {hi}")
    return check, " and ".join(s for s in (lo_s, hi_s) if s)


def _floored(check, txt: str, floor):
    """A range with a physical floor above its open lower bound (issue 15): the smallest value the laws and
    integrators were checked to run at, the other fields at their defaults; below it they diverge."""
    if floor is None:
        return check, txt

    def chk(x):
        if any(v < floor for v in np.atleast_1d(np.asarray(x, dtype=float))):
            return "out of range"
        return check(x)

    return chk, f"{txt}, and >= {floor:g} (the smallest the physics is checked at)"


def _f(default, lo=None, hi=None, lo_open=False, hi_open=False, kind="float", floor=None):
    check, txt = _floored(*_range(lo, hi, lo_open, hi_open), floor)
    return _Spec(kind, default, check, f"a number {txt}".strip() if kind == "float" else f"{kind} {txt}")


def _i(default, lo=None, hi=None):
    check, txt = _range(lo, hi)
    return _Spec("int", default, check, f"an integer {txt}".strip())


def _v3(default, nonzero=False, lo=None, lo_open=False, floor=None):
    check, txt = _floored(*_range(lo, None, lo_open), floor)

    def chk(x):
        if nonzero and np.linalg.norm(x) == 0.0:
            return "must not be the zero vector"
        return check(x)

    return _Spec(
        "vec3", default, chk, "three numbers" + (f" {txt}" if txt else "") + (", not all zero" if nonzero else "")
    )


def _bounded3(default, bound: float, unit: str):
    return _Spec("vec3", default, _range(-bound, bound)[0], f"three numbers ({unit}), each in -{bound:g}..{bound:g}")


def _s(default, *choices):
    return _Spec(
        "str", default, None, "one of " + ", ".join(repr(c) for c in choices) if choices else "a string", choices
    )


FAMILIES = ("mrp_acceleration", "geometric_acceleration", "mrp_velocity", "ndi_velocity")

_SCHEMA: dict[str, dict[str, _Spec]] = {
    "scenario": {
        "name": _s(""),
        "description": _s(""),
        "thesis": _s(""),
        "duration_s": _f(20.0, 0.0, 3600.0, lo_open=True),
        "seed": _i(1, 0, 2**32 - 1),
        "start": _s("airborne", "airborne", "ground"),
        "finish": _s("hold", "hold", "land"),  # after the mission: hover in hold, or land (agents.process.landing)
        "start_altitude_m": _f(5.0, 0.5, 1000.0),
        "origin_lat_deg": _f(52.0, -89.0, 89.0),
        "origin_lon_deg": _f(4.37, -180.0, 180.0),
        "origin_alt_m": _f(0.0, -500.0, 9000.0),
    },
    "payload": {
        "present": _Spec("bool", True, None, "true or false"),
        "mass_kg": _f(10.0, 0.0, 1e4, lo_open=True, floor=0.1),
        "radius_m": _f(1.59, 0.0, 100.0, lo_open=True, floor=0.1),
        "inertia_kgm2": _v3([6.333, 6.333, 12.665], lo=0.0, lo_open=True, floor=0.01),
        "cog_offset_m": _v3([0.1, 0.0, 0.0]),
        "initial_omega_rad_s": _v3([0.3, 0.2, 0.1]),
        "initial_velocity_m_s": _v3([0.3, 0.2, 0.1]),
        "gravity_m_s2": _f(9.81, 0.0, 30.0, lo_open=True, floor=1.0),
        # the payload's sensor (issue 16: towline payload-node's mounting): roll, pitch, yaw of its FRD axes in the
        # payload's (z-y-x, as PX4's SENS_BOARD_ROT), and its position in the payload body frame from the body
        # origin, m; the node's --mount-rpy-deg / --lever-arm-m override them
        "sensor_mount_rpy_deg": _bounded3([0.0, 0.0, 0.0], 180.0, "degrees"),
        "sensor_lever_arm_m": _bounded3([0.0, 0.0, 0.0], 100.0, "metres"),
    },
    "reference": {
        "step_time_s": _f(4.0, 0.0),
        "angle_deg": _f(60.0, -359.0, 359.0),
        "axis": _v3([3.0, 2.0, 1.0], nonzero=True),
        "position_m": _v3([3.0, 2.0, 1.0]),
        # DESIGN.md's optional reference shaping: "step" (the thesis) or "smooth" (a minimum-jerk move of the
        # position and a constant-axis turn of the attitude over transition_s, from where the reference was)
        "shaping": _s("step", "step", "smooth"),
        "transition_s": _f(5.0, 0.0, 600.0, lo_open=True),
    },
    "agents": {
        "n_leaders": _i(1, 1, 20),
        "leader_kind": _s("wrench", "wrench", "uav", "winch"),
        "leader_slots": _Spec("ints", [], None, "a list of distinct attachment slot indices, one per leader"),
        "n_followers": _i(10, 0, 200),
        "follower_actuation": _s("force", "force", "wrench"),
        "attachment_slots": _i(0, 0, 1000),
        "gain_shares": _Spec("floats", [], None, "a list of positive numbers, one per agent (leader first)"),
    },
    "law": {
        "family": _s("mrp_acceleration", *FAMILIES),
        "k_sum": _f(2.53, 0.0, 1e4, lo_open=True),
        "zeta_sum": _f(3.16, 0.0, 1e4, lo_open=True),
        "mrp_gain_factor": _f(16.0, 0.0, 1e3, lo_open=True),
        "epsilon": _f(0.0, 0.0, 1.0),
        "gamma_attitude": _f(0.40, 0.0, 1e4, lo_open=True),
        "gamma_position": _f(6.32, 0.0, 1e4, lo_open=True),
        "gamma_nu": _f(2.27, -1e4, 1e4),
        "gamma_e": _f(9.04, 0.0, 1e4, lo_open=True),
        "epsilon_nu": _f(0.0, 0.0, 1.0),
        "epsilon_e": _f(0.0, 0.0, 1.0),
    },
    "followers": {
        "init_angle_mode": _s("linspace", "linspace", "split"),
        "init_angle_min_deg": _f(-180.0, -180.0, 180.0),
        "init_angle_max_deg": _f(180.0, -180.0, 180.0),
        "init_position_spread_m": _f(1.0, 0.0, 100.0),
        "init_velocity_spread": _f(0.1, 0.0, 100.0),
    },
    "rates": {
        "physics_dt_s": _f(0.001, 1e-5, 0.1),
        "control_rate_hz": _f(1000.0, 1.0, 1e5),
        "trace_rate_hz": _f(100.0, 1.0, 1e5),
    },
    # how the agents' payload model differs from the true payload (robustness studies): the laws use
    # mass * mass_scale, inertia * inertia_scale and the CoG at cog_offset_m + cog_error_m; the physics the truth
    "model_error": {
        "mass_scale": _f(1.0, 0.1, 10.0),
        "inertia_scale": _f(1.0, 0.1, 10.0),
        "cog_error_m": _v3([0.0, 0.0, 0.0]),
    },
    # what changes when the scenario flies in SITL (towline run / sim / agent): the agents' real-time
    # control rate (DESIGN.md: 100 Hz in SITL) and overrides that make a thesis setup flyable
    "sitl": {
        "control_rate_hz": _f(100.0, 1.0, 1e4),
        "set": _Spec("strs", [], None, 'a list of "SECTION.KEY=VALUE" overrides, e.g. ["cables.lean=\'outward\'"]'),
    },
    # Towline extension (issue 7), not in the thesis: UAV leaders add a pilot tone to their cable force so
    # the followers can tell from the payload's motion alone that every leader still flies (agents.liveness)
    "liveness": {
        "tone_force_N": _f(3.0, 0.0, 1e3),  # 0: off
        "tone_base_hz": _f(4.0, 0.5, 100.0),
        "tone_spacing_hz": _f(1.0, 0.1, 100.0),
        "window_s": _f(2.0, 0.2, 60.0),
        "detect_fraction": _f(0.25, 0.0, 1.0, lo_open=True),
        "lost_after_s": _f(1.0, 0.0, 60.0),
    },
    # chapters 5-6: UAVs on cables
    "vehicles": {
        "model": _s("point", "point", "jsbsim"),
        "count": _i(1, 1, 100),
        "mass_kg": _f(1.0, 0.0, 100.0, lo_open=True, floor=0.05),
        "inertia_kgm2": _v3([0.062, 0.062, 0.125], lo=0.0, lo_open=True, floor=1e-3),
        "max_thrust_N": _f(30.0, 0.0, 1e4, lo_open=True),
        "max_tilt_deg": _f(45.0, 0.0, 90.0, lo_open=True),
        "min_separation_m": _f(0.5, 0.0, 100.0),
    },
    "cables": {
        "model": _s("rigid", "rigid", "elastic"),
        "length_m": _f(1.0, 0.0, 100.0, lo_open=True, floor=0.1),
        "angle_deg": _f(45.0, 0.0, 80.0),
        "lean": _s("inward", "inward", "outward"),
        "stiffness_N_m": _f(2e4, 0.0, 1e8, lo_open=True, floor=100.0),
        "damping_N_s_m": _f(50.0, 0.0, 1e6),
        "k_p": _f(100.0, 0.0, 1e6, lo_open=True),
        "k_d": _f(14.14, 0.0, 1e6, lo_open=True),
        "law": _s("decentralized", "decentralized", "centralized"),
    },
    "winch_leader": {
        "mass_kg": _f(1.0, 0.0, 100.0, lo_open=True, floor=0.05),
        "inertia_kgm2": _v3([0.062, 0.062, 0.125], lo=0.0, lo_open=True, floor=1e-3),
        "attach_leader_radius_m": _f(0.5, 0.0, 10.0, lo_open=True),
        "attach_payload_radius_m": _f(0.9, 0.0, 10.0, lo_open=True),
        "dz_m": _f(1.5, 0.0, 100.0, lo_open=True),
        "k_p": _f(31.62, 0.0, 1e6, lo_open=True),
        "k_d": _f(25.35, 0.0, 1e6),
        "K": _f(31.62, 0.0, 1e6, lo_open=True),
        "k": _f(31.62, 0.0, 1e6, lo_open=True),
        "zeta": _f(2.53, 0.0, 1e6, lo_open=True),
        "beta": _f(2.53, 0.0, 1e6, lo_open=True),
        "payload_damping": _f(25.35, 0.0, 1e6),
        "torque_law": _s("geometric", "geometric", "mrp"),
        "ikp_tolerance": _f(1e-8, 1e-14, 1e-2),
    },
}


# --- the dataclasses ---------------------------------------------------------------


@dataclass(frozen=True)
class ScenarioMeta:
    name: str
    description: str
    thesis: str
    duration_s: float
    seed: int
    start: str
    finish: str
    start_altitude_m: float
    origin_lat_deg: float
    origin_lon_deg: float
    origin_alt_m: float


@dataclass(frozen=True)
class PayloadSpec:
    present: bool
    mass_kg: float
    radius_m: float
    inertia_kgm2: tuple[float, float, float]
    cog_offset_m: tuple[float, float, float]
    initial_omega_rad_s: tuple[float, float, float]
    initial_velocity_m_s: tuple[float, float, float]
    gravity_m_s2: float
    sensor_mount_rpy_deg: tuple[float, float, float]
    sensor_lever_arm_m: tuple[float, float, float]


@dataclass(frozen=True)
class ReferenceSpec:
    step_time_s: float
    angle_deg: float
    axis: tuple[float, float, float]
    position_m: tuple[float, float, float]
    shaping: str
    transition_s: float


@dataclass(frozen=True)
class AgentsSpec:
    n_leaders: int
    leader_kind: str
    leader_slots: tuple[int, ...]
    n_followers: int
    follower_actuation: str
    attachment_slots: int
    gain_shares: tuple[float, ...]

    @property
    def n_agents(self) -> int:
        return self.n_leaders + self.n_followers


@dataclass(frozen=True)
class LawSpec:
    family: str
    k_sum: float
    zeta_sum: float
    mrp_gain_factor: float
    epsilon: float
    gamma_attitude: float
    gamma_position: float
    gamma_nu: float
    gamma_e: float
    epsilon_nu: float
    epsilon_e: float


@dataclass(frozen=True)
class FollowersSpec:
    init_angle_mode: str
    init_angle_min_deg: float
    init_angle_max_deg: float
    init_position_spread_m: float
    init_velocity_spread: float


@dataclass(frozen=True)
class RatesSpec:
    physics_dt_s: float
    control_rate_hz: float
    trace_rate_hz: float

    @property
    def physics_steps_per_control(self) -> int:
        return int(round(1.0 / (self.physics_dt_s * self.control_rate_hz)))


@dataclass(frozen=True)
class ModelErrorSpec:
    mass_scale: float
    inertia_scale: float
    cog_error_m: tuple[float, float, float]


@dataclass(frozen=True)
class SitlSpec:
    control_rate_hz: float
    set: tuple[str, ...]


@dataclass(frozen=True)
class LivenessSpec:
    tone_force_N: float
    tone_base_hz: float
    tone_spacing_hz: float
    window_s: float
    detect_fraction: float
    lost_after_s: float


@dataclass(frozen=True)
class VehiclesSpec:
    model: str
    count: int
    mass_kg: float
    inertia_kgm2: tuple[float, float, float]
    max_thrust_N: float
    max_tilt_deg: float
    min_separation_m: float


@dataclass(frozen=True)
class CablesSpec:
    model: str
    length_m: float
    angle_deg: float
    lean: str
    stiffness_N_m: float
    damping_N_s_m: float
    k_p: float
    k_d: float
    law: str


@dataclass(frozen=True)
class WinchLeaderSpec:
    mass_kg: float
    inertia_kgm2: tuple[float, float, float]
    attach_leader_radius_m: float
    attach_payload_radius_m: float
    dz_m: float
    k_p: float
    k_d: float
    K: float
    k: float
    zeta: float
    beta: float
    payload_damping: float
    torque_law: str
    ikp_tolerance: float


@dataclass(frozen=True)
class Scenario:
    source: str
    scenario: ScenarioMeta
    payload: PayloadSpec
    reference: ReferenceSpec
    agents: AgentsSpec
    law: LawSpec
    followers: FollowersSpec
    rates: RatesSpec
    vehicles: VehiclesSpec
    cables: CablesSpec
    winch_leader: WinchLeaderSpec
    model_error: ModelErrorSpec
    sitl: SitlSpec
    liveness: LivenessSpec
    raw: dict = field(repr=False, compare=False, default_factory=dict)

    @property
    def name(self) -> str:
        return self.scenario.name

    @property
    def towed(self) -> bool:
        """Chapters 5-6: the payload hangs from UAVs on cables (otherwise it is actuated directly)."""
        return self.payload.present and self.agents.leader_kind != "wrench"

    @property
    def free_flight(self) -> bool:
        """Vehicles with no payload (autopilot checks with any MAVLink client)."""
        return not self.payload.present


_SECTION_TYPES = {
    "scenario": ScenarioMeta,
    "payload": PayloadSpec,
    "reference": ReferenceSpec,
    "agents": AgentsSpec,
    "law": LawSpec,
    "followers": FollowersSpec,
    "rates": RatesSpec,
    "vehicles": VehiclesSpec,
    "cables": CablesSpec,
    "winch_leader": WinchLeaderSpec,
    "model_error": ModelErrorSpec,
    "sitl": SitlSpec,
    "liveness": LivenessSpec,
}


# --- loading ------------------------------------------------------------------------


def resolve(name_or_path: str, shipped_dir: Path) -> Path:
    """A shipped scenario name (a ``NAME.toml`` in ``shipped_dir``) or a path to a TOML file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists() or p.is_symlink():
        if not p.is_file():
            raise ScenarioError(str(p), "file", _not_a_file(p) + "; allowed: a TOML file or a shipped name")
        return p
    shipped = shipped_dir / f"{name_or_path}.toml"
    if shipped.is_file():
        return shipped
    names = sorted(q.stem for q in shipped_dir.glob("*.toml"))
    raise ScenarioError(
        name_or_path, "scenario", "not a shipped scenario or a file (shipped: " + ", ".join(names) + ")"
    )


def _not_a_file(p: Path) -> str:
    """What ``p`` is when it is not a regular file: a scenario is read whole, so a FIFO (which would block) or a
    device is refused by name, as are a directory and a symlink that leads nowhere or in a loop."""
    import errno
    import os

    from towline.keys import file_kind

    try:
        mode = os.stat(p).st_mode
    except FileNotFoundError:
        return "a symlink to nothing" if p.is_symlink() else "no such scenario file"
    except OSError as e:
        return "a symlink loop" if e.errno == errno.ELOOP else f"cannot be read ({e.strerror})"
    return f"is {file_kind(mode)}, not a scenario file"


def parse_override(text: str) -> tuple[str, Any]:
    """``section.key=value``; the value is read as a TOML value (numbers, booleans,
    arrays, quoted strings); anything that is not valid TOML is taken as a bare string."""
    if "=" not in text:
        raise ScenarioError("--set", text, "expected KEY=VALUE, e.g. payload.mass_kg=4")
    key, value = text.split("=", 1)
    key = key.strip()
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()
    return key, parsed


def load(path: Path, overrides: list[str] | tuple[str, ...] = (), sitl: bool = False) -> Scenario:
    """Read, override and validate one scenario file (see ``resolve`` for shipped names).

    ``sitl``: the scenario flies in SITL (``towline run``/``sim``/``agent``): its own ``sitl.set``
    overrides apply first, then ``overrides`` (the command line's ``--set``)."""
    path = Path(path)
    source = str(path)
    try:
        with path.open("rb") as fh:  # TOML is UTF-8 by definition, whatever the locale says
            data = tomllib.load(fh)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError(source, "file", f"not valid TOML ({exc})") from None
    except OSError as exc:
        raise ScenarioError(source, "file", f"cannot be read ({exc.strerror})") from None
    own: tuple[str, ...] = ()
    if sitl:
        section = data.get("sitl", {})
        if isinstance(section, dict) and "set" in section:
            own = _coerce(source, "sitl.set", _SCHEMA["sitl"]["set"], section["set"])
    for where, text in [(source, t) for t in own] + [("--set", t) for t in overrides]:
        key, value = parse_override(text)
        parts = key.split(".")
        if len(parts) != 2:
            raise ScenarioError(where, key, "keys are SECTION.KEY, sections: " + ", ".join(_SCHEMA))
        if parts[0] == "sitl" and where != "--set":
            raise ScenarioError(where, "sitl.set", "cannot override the sitl section itself")
        data.setdefault(parts[0], {})
        if not isinstance(data[parts[0]], dict):
            raise ScenarioError(where, key, f"{parts[0]} is not a section")
        data[parts[0]][parts[1]] = value
    return from_dict(data, source, default_name=path.stem)


def _coerce(source: str, key: str, spec: _Spec, value: Any) -> Any:
    def bad(problem: str):
        return ScenarioError(source, key, f"{problem}; allowed: {spec.allowed}")

    if spec.kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad(f"expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise bad(f"{value!r} is not finite")
    elif spec.kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad(f"expected an integer, got {value!r}")
    elif spec.kind == "str":
        if not isinstance(value, str):
            raise bad(f"expected a string, got {value!r}")
        if spec.choices and value not in spec.choices:
            raise bad(f"{value!r} is not allowed")
        return value
    elif spec.kind == "bool":
        if not isinstance(value, bool):
            raise bad(f"expected true or false, got {value!r}")
        return value
    elif spec.kind == "strs":
        if not isinstance(value, list) or any(not isinstance(v, str) for v in value):
            raise bad(f"expected a list of strings, got {value!r}")
        value = tuple(value)
    elif spec.kind == "ints":
        if not isinstance(value, list) or any(isinstance(v, bool) or not isinstance(v, int) for v in value):
            raise bad(f"expected a list of integers, got {value!r}")
        value = tuple(value)
    elif spec.kind in ("vec3", "floats"):
        if not isinstance(value, list) or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
            raise bad(f"expected a list of numbers, got {value!r}")
        if spec.kind == "vec3" and len(value) != 3:
            raise bad(f"expected 3 numbers, got {len(value)}")
        if not all(math.isfinite(v) for v in value):
            raise bad("values must be finite")
        value = tuple(float(v) for v in value)
    if spec.check is not None:
        problem = spec.check(value)
        if problem:
            raise bad(f"{value!r} is {problem}" if "range" in problem else problem)
    return value


def from_dict(data: dict, source: str = "<scenario>", default_name: str = "scenario") -> Scenario:
    for section in data:
        if section not in _SCHEMA:
            raise ScenarioError(source, section, "unknown section; allowed: " + ", ".join(_SCHEMA))
        if not isinstance(data[section], dict):
            raise ScenarioError(source, section, "must be a table ([section])")
    built = {}
    for section, specs in _SCHEMA.items():
        given = data.get(section, {})
        for key in given:
            if key not in specs:
                raise ScenarioError(source, f"{section}.{key}", "unknown key; allowed: " + ", ".join(specs))
        values = {}
        for key, spec in specs.items():
            values[key] = _coerce(source, f"{section}.{key}", spec, given[key]) if key in given else spec.default
            if spec.kind in ("vec3", "floats") and key not in given:
                values[key] = tuple(float(v) for v in spec.default)
            if spec.kind in ("ints", "strs") and key not in given:
                values[key] = tuple(spec.default)
        built[section] = _SECTION_TYPES[section](**values)
    if not built["scenario"].name:
        built["scenario"] = ScenarioMeta(**{**built["scenario"].__dict__, "name": default_name})
    else:
        check_name(source, built["scenario"].name)
    sc = Scenario(source=source, raw=data, **built)
    cross_checks(sc)
    return sc
