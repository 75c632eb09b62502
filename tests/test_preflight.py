"""The agent on a real vehicle (issue 16): ``--vehicle serial://...`` through a real tty, and the preflight's
PX4 parameter check (``agents.process.params``): refuse with one line naming each wrong parameter, or set them
with ``--params set``; the statistics list what was checked.  Against the embedded autopilot (over a
pseudo-terminal: ``tests/serial_relay.py``) and against real PX4 v1.16 SITL with one parameter changed
(``tests/preflight_px4_rig.py``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from serial_relay import SerialRelay

from agents.process.params import ParamCheck, refusal
from mission.catalog import load_scenario
from mission.px4_sitl import INT32, SITL_RIG_PARAMS, law_params, mission_params, sitl_rig_params
from sim_bridge.autopilot import PARAM_SPECS
from sim_bridge.server import embedded_autopilot_params
from towline.keys import generate_key
from towline.wiring import OFFBOARD_LOCAL_BASE, vehicle_port

REPO = Path(__file__).resolve().parents[1]
SCENARIO = "ch5_three_leaders_6dof"


def test_a_parameter_is_right_when_the_vehicle_holds_the_value_the_mission_needs():
    assert ParamCheck("MPC_USE_HTE", 0.0, 0.0, True).ok
    assert not ParamCheck("MPC_USE_HTE", 0.0, 1.0, True).ok
    # a REAL32 travels as a float32: 0.3 comes back as 0.30000001192092896, which is right; 0.3001 is not
    assert ParamCheck("COM_OF_LOSS_T", 0.3, 0.30000001192092896, False).ok
    assert not ParamCheck("COM_OF_LOSS_T", 0.3, 0.3001, False).ok
    assert not ParamCheck("EKF2_HGT_REF", 1.0, None, True).ok


def test_the_refusal_is_one_line_naming_each_wrong_parameter():
    checks = [ParamCheck("MPC_USE_HTE", 0.0, 1.0, True), ParamCheck("MPC_THR_MAX", 1.0, 1.0, False),
              ParamCheck("COM_OF_LOSS_T", 0.3, 1.0, False), ParamCheck("EKF2_HGT_REF", 1.0, None, True)]  # fmt: skip
    line = refusal(checks)
    assert line == ("PX4 parameters: MPC_USE_HTE is 1 (needs 0); COM_OF_LOSS_T is 1 (needs 0.3); "
                    "EKF2_HGT_REF not on the vehicle (needs 1)")  # fmt: skip
    assert "\n" not in line
    assert refusal(checks[1:2]) is None


def _px4_defaults() -> dict[str, float]:
    """PX4 v1.16's own parameter defaults, from the build's metadata (``etc/extras/parameters.json.xz``, written
    by PX4's ``make parameters_metadata`` from its parameter files): a vehicle nobody tuned for the mission."""
    import lzma

    from px4_helpers import require_px4

    meta = require_px4() / "etc" / "extras" / "parameters.json.xz"
    if not meta.is_file():
        pytest.skip(f"no parameter metadata at {meta}")
    return {p["name"]: float(p["default"]) for p in json.loads(lzma.open(meta).read())["parameters"]}


def test_a_field_vehicle_with_an_rc_receiver_passes_the_law_set_and_the_rig_set_is_the_rest():
    """The law set (what the laws and failsafes need) and the SITL rig's (no RC, no GCS, the simulated GNSS,
    the simulated airframe's gains) split what ``towline run`` writes into PX4 SITL, each in its order.  A
    field vehicle: PX4 v1.16's defaults (COM_RC_IN_MODE 3, an RC receiver; the GCS-loss and RC-loss failsafes
    as PX4 ships them; its own gains) with the law set applied: the field check passes, while the full SITL
    set refuses it naming exactly the rig's parameters whose PX4 default is not the rig's value."""
    sc = load_scenario(SCENARIO, [], sitl=True)
    law, rig, every = law_params(sc), sitl_rig_params(sc), mission_params(sc)
    assert list(law) == [n for n in every if n in law] and list(rig) == [n for n in every if n in rig]
    assert set(law) | set(rig) == set(every) and not set(law) & set(rig)
    assert {"MPC_USE_HTE", "MPC_ACC_DECOUPLE", "MPC_TILTMAX_AIR", "COM_OF_LOSS_T", "COM_OBL_RC_ACT"} <= set(law)
    assert set(SITL_RIG_PARAMS) <= set(rig) and not any(n.startswith("MC_") for n in law)
    defaults = _px4_defaults()
    assert set(every) <= set(defaults)  # PX4 v1.16's names, all of them
    field = defaults | {n: float(v) for n, (v, _) in law.items()}
    assert field["COM_RC_IN_MODE"] == 3  # PX4's default: RC transmitter or joystick, the first valid kept

    def checks(need):
        return [ParamCheck(n, float(v), field[n], t == INT32) for n, (v, t) in need.items()]

    assert refusal(checks(law)) is None
    line = refusal(checks(every))
    wrong = sorted(n for n, (v, t) in rig.items() if not ParamCheck(n, float(v), defaults[n], t == INT32).ok)
    assert "COM_RC_IN_MODE" in wrong and "COM_RCL_EXCEPT" in wrong  # the test means something
    assert sorted(c.split(" ")[0] for c in line.split(": ", 1)[1].split("; ")) == wrong, line


def _agent(key: Path, stats: Path, *extra: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "mission.cli", "agent", "--scenario", SCENARIO, "--uav", "0", "--key", str(key),
           "--stats", str(stats), *extra]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=env)
    assert stats.exists(), p.stderr[-3000:]
    return json.loads(stats.read_text())


@pytest.mark.sitl
def test_the_preflight_over_a_serial_line_to_the_embedded_autopilot(tmp_path: Path):
    """The agent on a tty (``--vehicle serial:///dev/pts/N:921600``) to the embedded autopilot, which holds
    only a few of PX4's parameters at its own defaults: the refusal names exactly the parameters the embedded
    autopilot lacks or holds at another value than the mission's (the independent answer: its PARAM_SPECS);
    with ``--params set`` it sets those it has and names only the absent ones."""
    sc = load_scenario(SCENARIO, [], sitl=True)
    needs = law_params(sc)  # the default profile, field: what the laws depend on
    # what the server's autopilots hold: PARAM_SPECS' defaults with the server's own mission values over them
    held = {p.name: float(p.default) for p in PARAM_SPECS} | embedded_autopilot_params(sc)
    absent = [n for n in needs if n not in held]
    differ = [n for n in needs if n in held and not ParamCheck(n, needs[n][0], held[n], needs[n][1] == INT32).ok]
    assert absent and differ  # the test means something: both kinds occur (COM_DISARM_LAND 2 s vs -1: differ)
    key = tmp_path / "k.key"
    key.write_text(generate_key().hex())
    key.chmod(0o600)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    sim = subprocess.Popen([sys.executable, "-m", "mission.cli", "sim", SCENARIO, "--key", str(key), "--duration",
                            "60", "--out", str(tmp_path / "sim"), "--ready-file", str(tmp_path / "ready")],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)  # fmt: skip
    try:
        deadline = time.monotonic() + 30
        while not (tmp_path / "ready").exists():
            assert sim.poll() is None and time.monotonic() < deadline, "the server did not start"
            time.sleep(0.1)
        with SerialRelay(vehicle_port(0), ("127.0.0.1", OFFBOARD_LOCAL_BASE)) as tty:
            url = f"serial://{tty.device}:921600"
            checked = _agent(key, tmp_path / "check.json", "--vehicle", url)
            fixed = _agent(key, tmp_path / "set.json", "--vehicle", url, "--params", "set")
            assert tty.frames_to_vehicle > 0 and tty.datagrams_to_tty > 0
    finally:
        sim.terminate()
        sim.wait(20)
    named = [c.split(" ")[0] for c in checked["exit_reason"].split(": ", 2)[2].split("; ")]
    assert checked["exit_reason"].startswith("preflight: PX4 parameters: "), checked["exit_reason"]
    assert sorted(named) == sorted(absent + differ), checked["exit_reason"]
    assert set(checked["preflight"]["checked"]) == set(needs)  # the preflight lists all it checked
    assert sorted(fixed["preflight"]["set"]) == sorted(differ), fixed["preflight"]
    assert all(fixed["preflight"]["checked"][n]["ok"] for n in differ), fixed["preflight"]  # read back
    named = [c.split(" ")[0] for c in fixed["exit_reason"].split(": ", 2)[2].split("; ")]
    assert sorted(named) == sorted(absent), fixed["exit_reason"]


@pytest.mark.px4
def test_the_preflight_on_px4_with_one_parameter_changed(tmp_path: Path):
    """Real PX4 v1.16 with the mission's parameters but MPC_USE_HTE=1 (the hover-thrust estimator on, which
    would learn the cable load): the agent refuses naming that one alone; with ``--params set`` it sets it,
    passes its preflight and reaches a healthy stream; pymavlink then reads 0 back from PX4."""
    from px4_helpers import require_px4

    from mission.netns import Netns

    build = require_px4()
    key = tmp_path / "k.key"
    key.write_text(generate_key().hex())
    key.chmod(0o600)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    with Netns(f"tl-pre-{os.getpid()}") as ns:
        p = subprocess.run([*ns.prefix(), sys.executable, str(REPO / "tests" / "preflight_px4_rig.py"), "--build",
                            str(build), "--out", str(tmp_path / "rig"), "--key", str(key), "--param",
                            "MPC_USE_HTE=1"], capture_output=True, text=True, timeout=400, env=env)  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert r["check"]["exit_reason"] == "preflight: PX4 parameters: MPC_USE_HTE is 1 (needs 0)", r["check"]
    assert len(r["check"]["preflight"]["checked"]) == len(law_params(load_scenario(SCENARIO, [], sitl=True)))
    assert r["set"]["preflight"]["set"] == ["MPC_USE_HTE"], r["set"]
    assert all(c["ok"] for c in r["set"]["preflight"]["checked"].values()), r["set"]
    assert r["set"]["exit_reason"] == "terminated", r["set"]  # stopped by the rig after its preflight
    assert r["after"] == {"MPC_USE_HTE": 0.0}
