"""Scenario loading, validation and the CLI's error contract.

Every bad input is one row of BAD_INPUTS; the same rows run in-process (a
ScenarioError naming the source, the key and a helpful problem) and through the
real CLI as a subprocess (exit code 2, one line on stderr, no traceback).  A CLI
row only runs after the in-process check proved it invalid, so no study starts.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from mission import catalog
from mission.catalog import load_scenario
from towline.scenario import ScenarioError

SHIPPED_DIR = catalog.SCENARIO_DIR
REPO = Path(__file__).resolve().parents[1]


def test_every_shipped_scenario_loads():
    names = catalog.shipped()
    assert names, "no shipped scenarios found"
    assert names == sorted(p.stem for p in SHIPPED_DIR.glob("*.toml"))
    for name in names:
        sc = load_scenario(name)
        assert sc.name == name  # the name is the file stem
        assert Path(sc.source).resolve() == (SHIPPED_DIR / f"{name}.toml").resolve()
        # loading by path gives the same scenario as loading by name
        by_path = load_scenario(str(SHIPPED_DIR / f"{name}.toml"))
        assert by_path == sc
        assert sc.rates.physics_steps_per_control >= 1
        assert sc.reference.step_time_s < sc.scenario.duration_s


# --- the table of bad inputs ------------------------------------------------------------


@dataclass(frozen=True)
class Bad:
    id: str
    key: str  # expected ScenarioError.key
    snippets: tuple[str, ...]  # substrings the problem text must contain (the helpful part)
    overrides: tuple[str, ...] = ()
    scenario: str = "ch2_full_actuation"  # a shipped name, or "FILE" for file_text, or a literal name
    file_text: str | bytes | None = None  # written to tmp_path/bad.toml when scenario == "FILE"
    source: str = "SCENARIO"  # "SCENARIO": the file that was loaded; otherwise the literal source


ALLOWED_PAYLOAD_KEYS = ("mass_kg", "radius_m", "inertia_kgm2", "cog_offset_m")
SHIPPED_NAMES = ("ch2_full_actuation", "ch2_underactuated", "ch3_geometric", "ch4_ndi", "ch4_velocity_observer")

BAD_INPUTS = [
    Bad(
        "unknown-section-file",
        "bogus",
        ("unknown section", "payload", "rates"),
        scenario="FILE",
        file_text="[bogus]\nx = 1\n",
    ),
    Bad("unknown-section-set", "bogus", ("unknown section", "payload"), overrides=("bogus.x=1",)),
    Bad("section-not-a-table", "payload", ("table",), scenario="FILE", file_text="payload = 3\n"),
    Bad("unknown-key", "payload.mass", ("unknown key", *ALLOWED_PAYLOAD_KEYS), overrides=("payload.mass=4",)),
    Bad(
        "unknown-key-file",
        "law.gain",
        ("unknown key", "k_sum", "zeta_sum"),
        scenario="FILE",
        file_text="[law]\ngain = 2.0\n",
    ),
    Bad(
        "string-for-number-quoted",
        "payload.mass_kg",
        ("expected a number", "'heavy'", "> 0.0"),
        overrides=('payload.mass_kg="heavy"',),
    ),
    Bad(
        "string-for-number-bare",
        "payload.mass_kg",
        ("expected a number", "'heavy'"),
        overrides=("payload.mass_kg=heavy",),
    ),
    Bad(
        "string-for-number-file",
        "payload.mass_kg",
        ("expected a number", "'10'"),
        scenario="FILE",
        file_text='[payload]\nmass_kg = "10"\n',
    ),
    Bad("bool-for-number", "law.k_sum", ("expected a number", "True"), overrides=("law.k_sum=true",)),
    Bad(
        "float-for-integer", "agents.n_followers", ("expected an integer", "3.5"), overrides=("agents.n_followers=3.5",)
    ),
    Bad("negative-mass", "payload.mass_kg", ("-1.0", "out of range", "> 0.0"), overrides=("payload.mass_kg=-1",)),
    Bad("zero-mass", "payload.mass_kg", ("out of range", "> 0.0"), overrides=("payload.mass_kg=0",)),
    Bad(
        "negative-followers", "agents.n_followers", ("-1", "out of range", ">= 0"), overrides=("agents.n_followers=-1",)
    ),
    Bad("angle-400", "reference.angle_deg", ("400", "out of range", "<= 359"), overrides=("reference.angle_deg=400",)),
    Bad(
        "negative-inertia",
        "payload.inertia_kgm2",
        ("out of range", "> 0.0"),
        overrides=("payload.inertia_kgm2=[1,-1,1]",),
    ),
    Bad("nan-mass", "payload.mass_kg", ("nan", "not finite"), overrides=("payload.mass_kg=nan",)),
    Bad("inf-mass", "payload.mass_kg", ("inf", "not finite"), overrides=("payload.mass_kg=inf",)),
    Bad("minus-inf-gain", "law.k_sum", ("not finite",), overrides=("law.k_sum=-inf",)),
    Bad("overflow-to-inf", "scenario.duration_s", ("not finite",), overrides=("scenario.duration_s=1e400",)),
    Bad("nan-in-vec3", "reference.axis", ("finite",), overrides=("reference.axis=[nan,0,0]",)),
    Bad("vec3-two-elements", "reference.axis", ("expected 3 numbers", "got 2"), overrides=("reference.axis=[1,0]",)),
    Bad(
        "vec3-not-a-list",
        "payload.cog_offset_m",
        ("expected a list of numbers",),
        overrides=("payload.cog_offset_m=0.1",),
    ),
    Bad("zero-axis", "reference.axis", ("zero vector",), overrides=("reference.axis=[0,0,0]",)),
    Bad(
        "enum-pid",
        "law.family",
        ("'pid'", "not allowed", "mrp_acceleration", "ndi_velocity"),
        overrides=("law.family=pid",),
    ),
    Bad(
        "enum-finish",
        "scenario.finish",
        ("'crash'", "not allowed", "'hold'", "'land'"),
        overrides=("scenario.finish=crash",),
    ),
    Bad(
        "enum-actuation",
        "agents.follower_actuation",
        ("'rope'", "'force'", "'wrench'"),
        overrides=("agents.follower_actuation=rope",),
    ),
    Bad(
        "rate-not-multiple",
        "rates.control_rate_hz",
        ("integer multiple", "1000 Hz", "300 Hz"),
        overrides=("rates.physics_dt_s=0.001", "rates.control_rate_hz=300"),
    ),
    Bad(
        "control-faster-than-physics",
        "rates.control_rate_hz",
        ("integer multiple",),
        overrides=("rates.physics_dt_s=0.01", "rates.control_rate_hz=1000"),
    ),
    Bad(
        "sitl-set-not-strings",
        "sitl.set",
        ("expected a list of strings",),
        scenario="FILE",
        file_text="[sitl]\nset = [1, 2]\n",
    ),
    Bad(
        "sitl-rate-not-multiple",
        "sitl.control_rate_hz",
        ("integer multiple", "SITL control rate", "300 Hz"),
        overrides=("rates.physics_dt_s=0.001", "sitl.control_rate_hz=300"),
    ),
    Bad(
        "two-force-followers",
        "agents.n_followers",
        ("at least 3",),
        scenario="ch2_underactuated",
        overrides=("agents.n_followers=2",),
    ),
    Bad(
        "gain-shares-wrong-length",
        "agents.gain_shares",
        ("needs 11 entries", "got 2"),
        overrides=("agents.gain_shares=[1,1]",),
    ),
    Bad(
        "gain-shares-not-positive",
        "agents.gain_shares",
        ("positive",),
        overrides=("agents.gain_shares=[1,1,1,1,1,1,1,1,1,1,0]",),
    ),
    Bad(
        "gain-shares-with-force",
        "agents.gain_shares",
        ("wrench-actuated",),
        scenario="ch2_underactuated",
        overrides=("agents.gain_shares=[2,1,1,1,1,1,1,1,1,1,1]",),
    ),
    # two slots put all ten force followers' points on one line through the CoG offset: the sum
    # in the generalized inverse (2-25) is singular, the study runs on NaNs
    Bad(
        "attachment-slots-collinear",
        "agents.attachment_slots",
        ("attachment",),
        scenario="ch2_underactuated",
        overrides=("agents.attachment_slots=2",),
    ),
    Bad(
        "ndi-with-wrench",
        "agents.follower_actuation",
        ("'force'",),
        scenario="ch4_ndi",
        overrides=("agents.follower_actuation=wrench",),
    ),
    Bad(
        "init-angle-min-above-max",
        "followers.init_angle_min_deg",
        ("init_angle_max_deg",),
        overrides=("followers.init_angle_min_deg=10", "followers.init_angle_max_deg=0"),
    ),
    Bad("set-without-equals", "payload.mass_kg", ("KEY=VALUE",), overrides=("payload.mass_kg",), source="--set"),
    Bad(
        "set-three-part-key",
        "payload.mass.kg",
        ("SECTION.KEY", "payload"),
        overrides=("payload.mass.kg=4",),
        source="--set",
    ),
    Bad("set-one-part-key", "mass_kg", ("SECTION.KEY",), overrides=("mass_kg=4",), source="--set"),
    Bad(
        "unknown-scenario-name",
        "scenario",
        ("not a shipped scenario", *SHIPPED_NAMES),
        scenario="no_such_scenario",
        source="no_such_scenario",
    ),
    Bad("invalid-toml", "file", ("not valid TOML",), scenario="FILE", file_text="[payload\nmass_kg = \n"),
    Bad("invalid-toml-value", "file", ("not valid TOML",), scenario="FILE", file_text="[payload]\nmass_kg = 1 2\n"),
    # TOML files are UTF-8 by the spec: invalid bytes are a bad file like any other syntax error
    Bad("not-utf8", "file", ("TOML",), scenario="FILE", file_text=b"[payload]\nmass_kg = 1.0\n# \xff\xfe\n"),
    Bad("missing-file", "file", ("no such scenario file",), scenario="MISSING"),
]


def _materialise(case: Bad, tmp_path: Path) -> tuple[str, str]:
    """The SCENARIO argument and the expected ``ScenarioError.source`` for a row."""
    if case.scenario == "FILE":
        path = tmp_path / "bad.toml"
        if isinstance(case.file_text, bytes):
            path.write_bytes(case.file_text)
        else:
            path.write_text(case.file_text, encoding="utf-8")
        arg = str(path)
    elif case.scenario == "MISSING":
        arg = str(tmp_path / "does_not_exist.toml")
    else:
        arg = case.scenario
    if case.source != "SCENARIO":
        return arg, case.source
    if case.scenario in catalog.shipped():
        return arg, str(SHIPPED_DIR / f"{case.scenario}.toml")
    return arg, arg


@pytest.mark.parametrize("case", BAD_INPUTS, ids=lambda c: c.id)
def test_bad_input_raises_scenario_error(case: Bad, tmp_path: Path):
    arg, source = _materialise(case, tmp_path)
    with pytest.raises(ScenarioError) as info:
        load_scenario(arg, list(case.overrides))
    err = info.value
    assert err.key == case.key
    assert err.source == source
    for s in case.snippets:
        assert s in err.problem, f"{s!r} not in problem {err.problem!r}"
    assert str(err) == f"{err.source}: {err.key}: {err.problem}"
    assert "\n" not in str(err)  # one line for the CLI
    assert isinstance(err, ValueError)


@pytest.mark.parametrize("case", BAD_INPUTS, ids=lambda c: c.id)
@pytest.mark.sitl
def test_bad_input_through_the_cli(case: Bad, tmp_path: Path):
    arg, source = _materialise(case, tmp_path)
    # guard: only a row that fails to load in-process goes to the CLI, so no study ever runs
    # (the in-process test above checks the details; here the CLI's contract for the same row;
    # a row that crashes with another exception still runs, to show what a user would see)
    try:
        load_scenario(arg, list(case.overrides))
    except Exception:
        pass
    else:
        pytest.fail("the input loads: refusing to run a study from the CLI test")
    argv = [sys.executable, "-m", "mission.cli", "study", arg, "--out", str(tmp_path / "out"), "-q"]
    for o in case.overrides:
        argv += ["--set", o]
    proc = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=60, env=_env())
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    line = lines[0]
    assert line.startswith("towline: error: ")
    assert source in line  # the file (or --set / the name) ...
    assert f": {case.key}: " in line  # ... and the key
    assert proc.stdout == ""
    assert not (tmp_path / "out").exists()


def _env():
    env = dict(os.environ)
    env.pop("TOWLINE_PX4_BUILD", None)  # CI points it at the shared PX4 build; these cases test "no build given"
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


@pytest.mark.sitl
def test_cli_argparse_error_exits_2(tmp_path: Path):
    proc = subprocess.run(
        [sys.executable, "-m", "mission.cli", "study", "ch2_full_actuation", "--no-such-option"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
        env=_env(),
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "unrecognized arguments: --no-such-option" in proc.stderr
    proc = subprocess.run(
        [sys.executable, "-m", "mission.cli", "nosuchcommand"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
        env=_env(),
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr


# --- overrides ------------------------------------------------------------------------------


def test_override_changes_a_number():
    base = load_scenario("ch2_full_actuation")
    sc = load_scenario("ch2_full_actuation", ["payload.mass_kg=4"])
    assert base.payload.mass_kg == 10.0
    assert sc.payload.mass_kg == 4.0 and isinstance(sc.payload.mass_kg, float)
    # everything else is untouched
    assert sc.payload.inertia_kgm2 == base.payload.inertia_kgm2
    assert sc.law == base.law
    # a later --set wins
    sc2 = load_scenario("ch2_full_actuation", ["payload.mass_kg=4", "payload.mass_kg=5.5"])
    assert sc2.payload.mass_kg == 5.5


def test_override_parses_a_list():
    sc = load_scenario("ch2_full_actuation", ["reference.axis=[1,0,0]"])
    assert sc.reference.axis == (1.0, 0.0, 0.0)
    assert all(isinstance(v, float) for v in sc.reference.axis)
    sc = load_scenario("ch2_full_actuation", ["reference.axis = [0.5, -1, 2e0]"])
    assert sc.reference.axis == (0.5, -1.0, 2.0)


def test_override_bare_and_quoted_strings():
    sc = load_scenario("ch2_full_actuation", ["law.family=mrp_velocity"])
    assert sc.law.family == "mrp_velocity"
    sc = load_scenario("ch2_full_actuation", ['law.family="mrp_velocity"'])
    assert sc.law.family == "mrp_velocity"
    # a value that itself contains '=' is kept whole
    sc = load_scenario("ch2_full_actuation", ["scenario.description=a=b"])
    assert sc.scenario.description == "a=b"


def test_override_gain_shares_for_wrench_followers():
    shares = "[" + ",".join(["2"] + ["1"] * 10) + "]"
    sc = load_scenario("ch2_full_actuation", [f"agents.gain_shares={shares}"])
    assert sc.agents.gain_shares == (2.0,) + (1.0,) * 10
    assert sc.agents.n_agents == 11


def test_override_adds_a_section_missing_from_the_file(tmp_path: Path):
    path = tmp_path / "minimal.toml"
    path.write_text("[payload]\nmass_kg = 3\n", encoding="utf-8")
    sc = load_scenario(str(path), ["rates.control_rate_hz=500"])
    assert sc.name == "minimal"  # default name: the file stem
    assert sc.payload.mass_kg == 3.0
    assert sc.rates.control_rate_hz == 500.0
    assert sc.rates.physics_steps_per_control == 2


def test_int_for_float_key_and_integers_stay_integers():
    sc = load_scenario("ch2_full_actuation", ["law.k_sum=3", "agents.n_followers=4"])
    assert sc.law.k_sum == 3.0 and isinstance(sc.law.k_sum, float)
    assert sc.agents.n_followers == 4 and isinstance(sc.agents.n_followers, int)


# --- the table of bad command-line arguments (issue 7) --------------------------------------
#
# One row per bad argument of every subcommand, through the real CLI as a subprocess: exit code
# 2, exactly one line on stderr that names what was wrong and what is allowed, no traceback,
# nothing on stdout, nothing started. Placeholders: {missing} a path that does not exist,
# {badkey} a key file with bad content, {key} a good key file, {file} a regular file, {empty}
# an empty directory, {badtrace} a directory whose trace.npz is not a trace. As a safety net,
# the rows that could start something if a check were missing point their outputs under a
# regular file ({file}/out: no directory can be made there) and agents at unused loopback
# ports, so a row that wrongly passes fails without touching the standard SITL ports.

_SAFE_AGENT = ("--payload-stream", "udp://:47999")
_SAFE_OUT = ("--out", "{file}/out")


@dataclass(frozen=True)
class BadArg:
    id: str
    argv: tuple[str, ...]
    snippets: tuple[str, ...]  # the one stderr line must contain each of these


BAD_ARGS = [
    # study
    BadArg("study-duration-negative", ("study", "ch2_full_actuation", "--duration", "-1", *_SAFE_OUT),
           ("--duration", "> 0", "'-1'")),
    BadArg("study-duration-nan", ("study", "ch2_full_actuation", "--duration", "nan", *_SAFE_OUT),
           ("--duration", "> 0")),
    BadArg("study-seed-not-int", ("study", "ch2_full_actuation", "--seed", "x", *_SAFE_OUT), ("--seed", "int")),
    BadArg("study-unknown-scenario", ("study", "no_such", *_SAFE_OUT), ("no_such", "not a shipped scenario",
                                                                        "ch2_full_actuation")),
    BadArg("study-free-flight", ("study", "free_flight", *_SAFE_OUT), ("payload.present", "towline sim")),
    BadArg("study-infeasible-6dof", ("study", "ch5_three_leaders_6dof", "--set", "payload.mass_kg=30", "--out",
                                     "{empty}/study"),
           ("vehicles", "max_thrust_N")),
    BadArg("study-unknown-option", ("study", "ch2_full_actuation", "--frobnicate"),
           ("unrecognized arguments: --frobnicate", "--help")),
    # run
    BadArg("run-duration-zero", ("run", "ch5_three_leaders", "--duration", "0", *_SAFE_OUT), ("--duration", "> 0")),
    BadArg("run-duration-text", ("run", "ch5_three_leaders", "--duration", "long", *_SAFE_OUT),
           ("--duration", "'long'")),
    BadArg("run-unknown-scenario", ("run", "no_such", *_SAFE_OUT), ("no_such", "not a shipped scenario")),
    BadArg("run-not-towing", ("run", "ch2_full_actuation", *_SAFE_OUT), ("agents.leader_kind", "'uav'")),
    BadArg("run-winch-ground-start", ("run", "ch6_single_leader", "--set", "scenario.start=ground", *_SAFE_OUT),
           ("scenario.start", "'airborne'")),
    BadArg("run-bad-set", ("run", "ch5_three_leaders", "--set", "payload.mass_kg=-2", *_SAFE_OUT),
           ("payload.mass_kg", "> 0")),
    BadArg("run-vehicle-choice", ("run", "ch5_three_leaders", "--vehicle", "rocket", *_SAFE_OUT),
           ("--vehicle", "'rocket'", "point", "jsbsim")),
    BadArg("run-fault-drop-range", ("run", "ch5_three_leaders", "--fault", "drop=1.5", *_SAFE_OUT),
           ("--fault", "drop", "0..1")),
    BadArg("run-fault-unknown-key", ("run", "ch5_three_leaders", "--fault", "loss=0.1", *_SAFE_OUT),
           ("--fault", "loss", "drop, delay_ms, jitter_ms")),
    BadArg("run-fault-delay-negative", ("run", "ch5_three_leaders", "--fault", "delay_ms=-3", *_SAFE_OUT),
           ("delay_ms", ">= 0")),
    BadArg("run-fault-stream", ("run", "ch5_three_leaders", "--fault", "radio:drop=0.1", *_SAFE_OUT),
           ("stream", "'radio'", "payload, vehicle")),
    BadArg("run-fault-no-equals", ("run", "ch5_three_leaders", "--fault", "drop", *_SAFE_OUT), ("KEY=VALUE",)),
    BadArg("run-out-under-a-file", ("run", "ch5_three_leaders", "--out", "{file}/run"),
           ("{file}/run", "--out", "not a directory")),
    BadArg("study-out-is-a-file", ("study", "ch2_full_actuation", "--out", "{file}"), ("{file}", "not a directory")),
    # sim
    BadArg("sim-missing-key", ("sim", "ch5_three_leaders", "--key", "{missing}", *_SAFE_OUT), ("{missing}",
                                                                                               "no such file")),
    BadArg("sim-bad-key", ("sim", "ch5_three_leaders", "--key", "{badkey}", *_SAFE_OUT),
           ("{badkey}", "64 hex characters")),
    BadArg("sim-key-is-a-directory", ("sim", "ch5_three_leaders", "--key", "{empty}", *_SAFE_OUT),
           ("{empty}", "is a directory")),
    BadArg("sim-duration", ("sim", "free_flight", "--duration", "-3", *_SAFE_OUT), ("--duration", "> 0")),
    BadArg("sim-payload-fault", ("sim", "ch5_three_leaders", "--key", "{key}", "--fault", "drop=0.1", *_SAFE_OUT),
           ("--fault", "'payload'", "each agent", "vehicle")),
    BadArg("sim-autopilot-choice", ("sim", "free_flight", "--autopilot", "ardupilot", *_SAFE_OUT),
           ("--autopilot", "'ardupilot'", "embedded")),
    # agent
    BadArg("agent-uav-out-of-range", ("agent", "--scenario", "ch5_three_leaders", "--uav", "3", "--key", "{key}",
                                      *_SAFE_AGENT), ("--uav", "got 3", "0..2")),
    BadArg("agent-uav-negative", ("agent", "--scenario", "ch5_three_leaders", "--uav", "-1", "--key", "{key}",
                                  *_SAFE_AGENT), ("--uav", "0..2")),
    BadArg("agent-uav-not-int", ("agent", "--scenario", "ch5_three_leaders", "--uav", "one", "--key", "{key}"),
           ("--uav", "'one'")),
    BadArg("agent-missing-key-file", ("agent", "--scenario", "ch5_three_leaders", "--uav", "0", "--key", "{missing}",
                                      *_SAFE_AGENT), ("{missing}", "no such file")),
    BadArg("agent-bad-key-file", ("agent", "--scenario", "ch5_three_leaders", "--uav", "0", "--key", "{badkey}",
                                  *_SAFE_AGENT), ("{badkey}", "64 hex characters")),
    BadArg("agent-no-key", ("agent", "--scenario", "ch5_three_leaders", "--uav", "0"), ("--key", "required")),
    BadArg("agent-vehicle-url-scheme", ("agent", "--scenario", "ch5_three_leaders", "--uav", "0", "--key", "{key}",
                                        "--vehicle", "http://127.0.0.1:47998", *_SAFE_AGENT),
           ("--vehicle", "'http://127.0.0.1:47998'", "udpin", "serial")),
    BadArg("agent-vehicle-url-port", ("agent", "--scenario", "ch5_three_leaders", "--uav", "0", "--key", "{key}",
                                      "--vehicle", "udpin://0.0.0.0:99999", *_SAFE_AGENT),
           ("--vehicle", "1..65535")),
    BadArg("agent-payload-stream-url", ("agent", "--scenario", "ch5_three_leaders", "--uav", "0", "--key", "{key}",
                                        "--payload-stream", "udp://:port"), ("--payload-stream", "udp://:PORT")),
    BadArg("payload-node-dest", ("payload-node", "--scenario", "ch5_three_leaders", "--source", "udpin:127.0.0.1:47998",
                                 "--key", "{key}", "--dest", "nowhere"), ("--dest", "HOST:PORT")),
    BadArg("payload-node-mount", ("payload-node", "--scenario", "ch5_three_leaders", "--source",
                                  "udpin:127.0.0.1:47998", "--key", "{key}", "--mount-rpy-deg", "1,2"),
           ("--mount-rpy-deg", "R,P,Y")),
    BadArg("payload-node-no-source", ("payload-node", "--scenario", "ch5_three_leaders", "--key", "{key}"),
           ("--source", "required")),
    BadArg("agent-fault-spec", ("agent", "--scenario", "ch5_three_leaders", "--uav", "0", "--key", "{key}",
                                "--fault", "jitter_ms=abc", *_SAFE_AGENT), ("--fault", "jitter_ms", "not a number")),
    BadArg("agent-vehicle-fault", ("agent", "--scenario", "ch5_three_leaders", "--uav", "0", "--key", "{key}",
                                   "--fault", "vehicle:drop=0.1", *_SAFE_AGENT), ("--fault", "'vehicle'", "payload")),
    BadArg("agent-not-towing", ("agent", "--scenario", "free_flight", "--uav", "0", "--key", "{key}", *_SAFE_AGENT),
           ("agents.leader_kind", "towing")),
    BadArg("agent-unknown-scenario", ("agent", "--scenario", "no_such", "--uav", "0", "--key", "{key}", *_SAFE_AGENT),
           ("no_such", "not a shipped scenario")),
    BadArg("agent-mission-start-nan", ("agent", "--scenario", "ch5_three_leaders", "--uav", "0", "--key", "{key}",
                                       "--mission-start", "nan", *_SAFE_AGENT), ("--mission-start", "finite")),
    # monitor
    BadArg("monitor-connect-garbage", ("monitor", "--connect", "foo", "--no-bus", "--duration", "0.1"),
           ("--connect", "'foo'", "udpin:0.0.0.0:14550")),
    BadArg("monitor-connect-port", ("monitor", "--connect", "udpin:127.0.0.1:0", "--no-bus", "--duration", "0.1"),
           ("--connect", "1..65535")),
    BadArg("monitor-connect-no-device", ("monitor", "--connect", "{missing}", "--no-bus", "--duration", "0.1"),
           ("--connect", "no such serial device")),
    BadArg("monitor-bus-port", ("monitor", "--bus-port", "70000", "--duration", "0.1"), ("--bus-port", "1..65535")),
    BadArg("monitor-duration", ("monitor", "--duration", "-1", "--no-bus"), ("--duration", "> 0")),
    # report
    BadArg("report-no-directory", ("report", "{missing}"), ("{missing}", "no trace.npz")),
    # sweep
    BadArg("sweep-grid-no-values", ("sweep", "ch2_underactuated", "--grid", "law.k_sum", *_SAFE_OUT),
           ("--grid", "law.k_sum", "SECTION.KEY=")),
    BadArg("sweep-grid-unknown-key", ("sweep", "ch2_underactuated", "--grid", "law.nosuch=1,2", *_SAFE_OUT),
           ("--grid", "law.nosuch", "unknown key", "k_sum")),
    BadArg("report-no-trace", ("report", "{empty}"), ("{empty}", "no trace.npz", "towline study")),
    BadArg("report-bad-trace", ("report", "{badtrace}"), ("trace.npz", "not a readable towline trace")),
    # gains
    BadArg("gains-unknown-scenario", ("gains", "no_such"), ("no_such", "not a shipped scenario")),
    BadArg("gains-bad-set", ("gains", "ch2_full_actuation", "--set", "law.k_sum=-1"), ("law.k_sum", "out of range")),
    # ikp
    BadArg("ikp-angle-nan", ("ikp", "--angle-deg", "nan", "--axis", "1,0,0"), ("--angle-deg", "finite")),
    BadArg("ikp-axis-zero", ("ikp", "--angle-deg", "30", "--axis", "0,0,0"), ("--axis", "not all zero")),
    BadArg("ikp-axis-two", ("ikp", "--angle-deg", "30", "--axis", "1,2"), ("--axis", "three")),
    BadArg("ikp-mass-negative", ("ikp", "--angle-deg", "30", "--axis", "1,0,0", "--mass-kg", "-1"),
           ("--mass-kg", "> 0")),
    BadArg("ikp-dz-negative", ("ikp", "--angle-deg", "30", "--axis", "1,0,0", "--dz", "-1"), ("dz", "> 0")),
    BadArg("ikp-missing-angle", ("ikp", "--axis", "1,0,0"), ("--angle-deg", "required")),
    # keygen
    BadArg("keygen-exists", ("keygen", "{key}"), ("{key}", "already exists", "--force")),
    BadArg("keygen-no-directory", ("keygen", "{missing}/k.key"), ("{missing}/k.key", "no such directory")),
    BadArg("keygen-is-directory", ("keygen", "{empty}", "--force"), ("{empty}", "is a directory")),
    # reference (every row also names a missing key file: a row that wrongly passed would fail there,
    # before anything is sent)
    BadArg("reference-position-two", ("reference", "--key", "{missing}", "--position", "1,2", "--at", "10"),
           ("--position", "three finite numbers")),
    BadArg("reference-position-nan", ("reference", "--key", "{missing}", "--position", "1,nan,0", "--at", "10"),
           ("--position", "finite")),
    BadArg("reference-angle-range", ("reference", "--key", "{missing}", "--position", "1,0,0", "--angle-deg", "200",
                                     "--at", "10"), ("--angle-deg", "-180..180")),
    BadArg("reference-angle-nan", ("reference", "--key", "{missing}", "--position", "1,0,0", "--angle-deg", "nan",
                                   "--at", "10"), ("--angle-deg", "finite")),
    BadArg("reference-axis-zero", ("reference", "--key", "{missing}", "--position", "1,0,0", "--angle-deg", "30",
                                   "--axis", "0,0,0", "--at", "10"), ("--axis", "not all zero")),
    BadArg("reference-dest", ("reference", "--key", "{missing}", "--position", "1,0,0", "--dest", "nohost",
                              "--at", "10"), ("--dest", "HOST:PORT")),
    BadArg("reference-missing-key", ("reference", "--key", "{missing}", "--position", "1,0,0", "--at", "10"),
           ("{missing}", "no such file")),
    BadArg("reference-bad-key", ("reference", "--key", "{badkey}", "--position", "1,0,0", "--at", "10"),
           ("{badkey}", "64 hex characters")),
    BadArg("reference-no-time", ("reference", "--key", "{missing}", "--position", "1,0,0"), ("--at", "--in")),
    BadArg("reference-in-negative", ("reference", "--key", "{missing}", "--position", "1,0,0", "--in", "-2"),
           ("--in", "> 0")),
    BadArg("reference-expect-zero", ("reference", "--key", "{missing}", "--position", "1,0,0", "--at", "10",
                                     "--expect", "0"), ("--expect", ">= 1")),
    BadArg("reference-bus-port", ("reference", "--key", "{missing}", "--position", "1,0,0", "--in", "2",
                                  "--bus-port", "0"), ("--bus-port", "1..65535")),
    BadArg("agent-command-port", ("agent", "--scenario", "ch5_three_leaders", "--uav", "0", "--key", "{key}",
                                  "--command-port", "70000", *_SAFE_AGENT), ("--command-port", "1..65535")),
    BadArg("agent-bad-command-key", ("agent", "--scenario", "ch5_three_leaders", "--uav", "0", "--key", "{key}",
                                     "--command-key", "{badkey}", *_SAFE_AGENT), ("{badkey}", "64 hex characters")),
    BadArg("run-ready-timeout", ("run", "ch5_three_leaders", "--ready-timeout", "0", *_SAFE_OUT),
           ("--ready-timeout", "> 0")),
    BadArg("sim-px4-vehicle-fault", ("sim", "ch5_three_leaders", "--autopilot", "px4", "--fault", "vehicle:drop=0.1",
                                     *_SAFE_OUT), ("--fault", "embedded autopilot", "payload:")),
    BadArg("run-stream-outage", ("run", "ch5_three_leaders", "--stream-outage", "5", *_SAFE_OUT),
           ("--stream-outage", "T:D")),
    BadArg("sim-stream-outage-negative", ("sim", "ch5_three_leaders", "--stream-outage", "5:-1", *_SAFE_OUT),
           ("--stream-outage", "D > 0")),
    BadArg("run-ports-unknown-key", ("run", "ch5_three_leaders", "--ports", '{{"bogus": 1}}', *_SAFE_OUT),
           ("--ports", "bogus", "payload_stream")),
    BadArg("run-ports-not-json", ("run", "ch5_three_leaders", "--ports", "14650", *_SAFE_OUT),
           ("--ports", "JSON object")),
    BadArg("run-px4-without-build", ("run", "ch5_three_leaders", "--autopilot", "px4", *_SAFE_OUT),
           ("--px4", "required with --autopilot px4")),
    BadArg("run-px4-missing-build", ("run", "ch5_three_leaders", "--autopilot", "px4", "--px4", "{missing}",
                                     *_SAFE_OUT), ("--px4", "{missing}", "no such directory")),
    # no subcommand at all
    BadArg("no-command", (), ("COMMAND", "required")),
    BadArg("unknown-command", ("fly",), ("'fly'", "study")),
]  # fmt: skip


@pytest.fixture(scope="module")
def cli_places(tmp_path_factory) -> dict[str, str]:
    from towline.keys import write_key

    d = tmp_path_factory.mktemp("cli")
    places = {"missing": d / "does_not_exist", "badkey": d / "bad.key", "key": d / "good.key", "file": d / "a_file",
              "empty": d / "empty", "badtrace": d / "badtrace"}  # fmt: skip
    places["badkey"].write_text("not a key\n")
    write_key(places["key"])
    places["file"].write_text("x\n")
    places["empty"].mkdir()
    places["badtrace"].mkdir()
    (places["badtrace"] / "trace.npz").write_bytes(b"PK\x03\x04 this is not a zip archive")
    return {k: str(v) for k, v in places.items()}


@pytest.fixture(scope="module")
def cli_results(cli_places, tmp_path_factory):
    """Every row, run as a real process, a few at a time (each one only starts Python and fails)."""
    from concurrent.futures import ThreadPoolExecutor

    cwd = tmp_path_factory.mktemp("cwd")

    def one(case: BadArg):
        argv = [a.format(**cli_places) for a in case.argv]
        return subprocess.run([sys.executable, "-m", "mission.cli", *argv], cwd=cwd, capture_output=True, text=True,
                              timeout=60, env=_env())  # fmt: skip

    with ThreadPoolExecutor(max_workers=4) as pool:
        procs = dict(zip((c.id for c in BAD_ARGS), pool.map(one, BAD_ARGS), strict=True))
    return procs, cwd


@pytest.mark.parametrize("case", BAD_ARGS, ids=lambda c: c.id)
@pytest.mark.sitl
def test_bad_cli_argument(case: BadArg, cli_results, cli_places):
    procs, cwd = cli_results
    proc = procs[case.id]
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    line = lines[0]
    assert line.startswith("towline: error: "), line
    for s in case.snippets:
        s = s.format(**cli_places)
        assert s in line, f"{s!r} not in {line!r}"
    assert proc.stdout == ""
    assert not list(cwd.iterdir()) and not list(Path(cli_places["empty"]).iterdir())  # nothing written


def test_the_table_covers_every_subcommand():
    from mission.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, __import__("argparse")._SubParsersAction))
    covered = {c.argv[0] for c in BAD_ARGS if c.argv}
    assert set(sub.choices) <= covered, set(sub.choices) - covered


def test_sitl_overrides_apply_only_when_flown_and_before_the_command_line():
    """A scenario's own [sitl] set makes the thesis setup flyable in towline run/sim/agent; the study
    keeps the thesis values; --set still wins over both."""
    study = load_scenario("ch5_three_leaders_ten_followers")
    flown = load_scenario("ch5_three_leaders_ten_followers", sitl=True)
    mine = load_scenario("ch5_three_leaders_ten_followers", ["cables.lean=inward"], sitl=True)
    assert (study.cables.lean, study.vehicles.max_thrust_N, study.rates.physics_dt_s) == ("inward", 30.0, 0.001)
    assert (flown.cables.lean, flown.vehicles.max_thrust_N, flown.rates.physics_dt_s) == ("outward", 50.0, 0.002)
    assert flown.sitl.control_rate_hz == 100.0
    assert mine.cables.lean == "inward" and mine.vehicles.max_thrust_N == 50.0


def test_sitl_set_naming_a_bad_key_names_the_file(tmp_path: Path):
    path = tmp_path / "s.toml"
    path.write_text('[sitl]\nset = ["payload.mass=3"]\n', encoding="utf-8")
    load_scenario(str(path))  # not flown: the [sitl] overrides are not applied
    with pytest.raises(ScenarioError) as exc:
        load_scenario(str(path), sitl=True)
    assert "payload.mass" in str(exc.value) and "unknown key" in str(exc.value)
