"""Issue 15, bad input before anything runs: one line naming the file, the key and what is allowed, exit 2.

* class 6: the whole port plan is checked before anything starts; the most vehicles follows from it;
* class 7: every physical field has a floor the physics was checked at, rigid bodies have possible inertias,
  vehicles can lift themselves;
* class 8: a study of any duration (shorter than the step, a few samples) has its metrics, null where undefined;
* class 10: keys and scenarios that are FIFOs, directories, symlink loops say so (and never block);
* class 13: scenario.name is a plain name, all-zero and others-readable keys are refused, ``--ports`` is
  validated and complete.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mission.catalog import load_scenario
from mission.metrics import summarize
from mission.run import RunPorts
from mission.study import run_study
from sim_bridge.ports import max_vehicles, port_plan
from towline.keys import KeyFileError, load_key, load_signing_key, write_key
from towline.scenario import ScenarioError


def _cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mission.cli", *args], capture_output=True, text=True,
                          timeout=timeout)  # fmt: skip


def _one_line_error(p: subprocess.CompletedProcess, *snippets: str) -> None:
    assert p.returncode == 2, p.stderr[-2000:]
    # the error is one line, the last (log lines such as a feasibility warning may come first), no traceback
    lines = [ln for ln in p.stderr.strip().splitlines() if ln.startswith("towline: error:")]
    assert len(lines) == 1 and p.stderr.strip().endswith(lines[0]) and "Traceback" not in p.stderr, p.stderr[-2000:]
    for s in snippets:
        assert s in lines[0], (s, lines[0])


# ----------------------------------------------------------------------------- class 7: degenerate physics
FLOORS = {  # field -> (its floor, a value at the floor that must load)
    "payload.mass_kg": 0.1, "payload.radius_m": 0.1, "payload.gravity_m_s2": 1.0, "vehicles.mass_kg": 0.05,
    "cables.length_m": 0.1, "cables.stiffness_N_m": 100.0, "winch_leader.mass_kg": 0.05,
}  # fmt: skip
VECTOR_FLOORS = {"payload.inertia_kgm2": 0.01, "vehicles.inertia_kgm2": 1e-3, "winch_leader.inertia_kgm2": 1e-3}


@settings(max_examples=120)
@given(st.sampled_from(sorted(FLOORS) + sorted(VECTOR_FLOORS)),
       st.one_of(st.just(0.0), st.just(1e-300), st.floats(0.0, 0.999)))  # fmt: skip
def test_every_physical_field_below_its_floor_is_one_clear_error(key, fraction):
    floor = FLOORS.get(key, VECTOR_FLOORS.get(key))
    v = floor * fraction if fraction not in (0.0, 1e-300) else fraction
    value = repr(v) if key in FLOORS else f"[{v!r},{v!r},{v!r}]"
    with pytest.raises(ScenarioError) as e:
        load_scenario("ch5_three_leaders", [f"{key}={value}"])
    assert e.value.key == key and "out of range" in e.value.problem and f">= {floor:g}" in e.value.problem


@pytest.mark.parametrize("key", sorted(FLOORS))
def test_a_study_at_each_floor_runs_and_stays_finite(key):
    """The floors are where the physics was checked: a 5 s study (past the 4 s step) at each one runs and its
    summary is finite (the issue's 1e-300 ended in tracebacks)."""
    scenario = "ch6_single_leader" if key.startswith("winch_leader") else "ch5_three_leaders"
    extra = ["cables.model='elastic'"] if key == "cables.stiffness_N_m" else []
    sc = load_scenario(scenario, [f"{key}={FLOORS[key]!r}", "scenario.duration_s=5", *extra])
    s = summarize(run_study(sc, progress=False))
    assert math.isfinite(s["payload"]["final_position_error_m"]) and math.isfinite(s["leader"]["force_rms_N"])


@pytest.mark.parametrize("inertia", ["[1,1,3]", "[5,1,1]", "[1,4,1]"])
def test_impossible_inertias_are_refused(inertia):
    with pytest.raises(ScenarioError) as e:
        load_scenario("ch5_three_leaders", [f"payload.inertia_kgm2={inertia}"])
    assert e.value.key == "payload.inertia_kgm2" and "principal moments" in e.value.problem


def test_a_vehicle_that_cannot_lift_itself_is_refused():
    with pytest.raises(ScenarioError) as e:
        load_scenario("ch5_three_leaders", ["vehicles.max_thrust_N=9.8"])  # 1 kg at 9.81 m/s^2
    assert e.value.key == "vehicles.max_thrust_N" and "weight" in e.value.problem


@pytest.mark.parametrize("cmd", ["study", "sim"])
@pytest.mark.sitl
def test_the_issues_examples_are_one_line_and_exit_2(tmp_path, cmd):
    p = _cli(cmd, "ch5_three_leaders", "--set", "payload.gravity_m_s2=0", "--out", str(tmp_path / "o"),
             "--duration", "1")  # fmt: skip
    _one_line_error(p, "payload.gravity_m_s2", ">= 1")
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------- class 8: short durations
@pytest.mark.parametrize("scenario", ["ch5_three_leaders", "ch6_single_leader", "ch5_three_leaders_ten_followers"])
@pytest.mark.parametrize("duration", [2.0, 0.05])
def test_a_study_shorter_than_its_step_has_a_summary(scenario, duration):
    sc = load_scenario(scenario, [f"scenario.duration_s={duration}", "agents.n_followers=3"]
                       if "followers" in scenario else [f"scenario.duration_s={duration}"])  # fmt: skip
    assert duration < sc.reference.step_time_s
    from mission.towing_study import ideal_wrench_scenario

    res = run_study(sc, progress=False)
    s = summarize(res, None, run_study(ideal_wrench_scenario(sc), progress=False))
    json.dumps(s, allow_nan=False)  # a valid summary.json: nulls, never NaN
    assert s["duration_s"] == pytest.approx(duration, abs=sc.rates.physics_dt_s * 10)
    # nothing after the step to measure: null, not a traceback
    assert s["leader"]["force_rms_N"] is None and s["ideal_wrench"]["max_position_deviation_m"] is None
    assert s["payload"]["settling_time_s"] is None
    assert math.isfinite(s["payload"]["final_position_error_m"])


@pytest.mark.sitl
def test_the_cli_prints_a_short_studys_summary(tmp_path):
    """The same through ``towline study``: the printed summary shows the undefined metrics as n/a and exits 0."""
    p = _cli("study", "ch5_three_leaders", "--duration", "2", "--out", str(tmp_path / "o"))
    assert p.returncode == 0, p.stderr[-2000:]
    assert "Traceback" not in p.stderr and "largest deviation n/a m" in p.stdout
    assert (tmp_path / "o" / "summary.json").exists()


# ----------------------------------------------------------------------------- class 6: the port plan
def test_the_standard_plan_holds_70_vehicles_and_says_so():
    std = RunPorts()
    ports = dict(
        payload_stream=std.payload_stream,
        monitor=std.monitor,
        gcs=std.gcs,
        command=std.command,
        offboard_local_base=std.offboard_local_base,
        offboard_remote_base=std.offboard_remote_base,
        offboard_remote_high_base=std.offboard_remote_high_base,
        gcs_local_base=std.gcs_local_base,
    )
    # 14580 + 70 = 14650, the payload stream: the issue's "from 71 agents on"
    assert max_vehicles(**ports) == 70
    assert len(port_plan(70, **ports)) == 4 + 3 * 70  # every port distinct
    with pytest.raises(ValueError, match="14650"):
        port_plan(71, **ports)


@pytest.mark.sitl
def test_a_scenario_beyond_the_plan_is_refused_before_anything_starts(tmp_path):
    sc = load_scenario("ch5_three_leaders_ten_followers", ["agents.n_followers=80"], sitl=True)
    with pytest.raises(ScenarioError) as e:
        RunPorts().check(sc)
    assert "at most 70 vehicles" in e.value.problem and e.value.key == "agents.n_followers"
    out = tmp_path / "run"
    p = _cli("run", "ch5_three_leaders_ten_followers", "--set", "agents.n_followers=80", "--out", str(out))
    _one_line_error(p, "agents.n_followers", "at most 70 vehicles")
    assert not (out / "logs").exists()  # nothing started


@settings(max_examples=200)
@given(st.integers(1, 65535), st.integers(1, 65535), st.integers(1, 65535), st.integers(1, 65535),
       st.integers(1, 65000), st.integers(1, 65000), st.integers(1, 65000), st.integers(1, 40))  # fmt: skip
def test_any_plan_port_plan_accepts_has_no_shared_port(ps, mon, gcs, cmd, off_l, off_r, gcs_l, n):
    ports = dict(
        payload_stream=ps,
        monitor=mon,
        gcs=gcs,
        command=cmd,
        offboard_local_base=off_l,
        offboard_remote_base=off_r,
        offboard_remote_high_base=off_r,
        gcs_local_base=gcs_l,
    )
    try:
        plan = port_plan(n, **ports)
    except ValueError as e:
        assert "would be" in str(e)
        return
    assert len(plan) == 4 + 3 * n  # accepted: every use has its own port
    assert n <= max_vehicles(**ports)


# ----------------------------------------------------------------------------- classes 10 and 13: files, keys
@pytest.mark.sitl
def test_a_fifo_as_the_key_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "k.key"
    os.mkfifo(fifo)
    with pytest.raises(KeyFileError, match="is a FIFO"):
        load_key(fifo)  # returns at once: the open does not wait for a writer
    p = _cli("sim", "free_flight", "--key", str(fifo), "--duration", "1", "--out", str(tmp_path / "o"), timeout=30)
    _one_line_error(p, str(fifo), "FIFO")


@pytest.mark.parametrize("kind", ["directory", "fifo", "loop", "dangling"])
@pytest.mark.sitl
def test_a_scenario_that_is_not_a_file_says_what_it_is(tmp_path, kind):
    p = tmp_path / "s.toml"
    expected = {"directory": "is a directory", "fifo": "is a FIFO", "loop": "symlink loop",
                "dangling": "symlink to nothing"}[kind]  # fmt: skip
    if kind == "directory":
        p.mkdir()
    elif kind == "fifo":
        os.mkfifo(p)
    elif kind == "loop":
        p.symlink_to(p)
    else:
        p.symlink_to(tmp_path / "nowhere.toml")
    with pytest.raises(ScenarioError) as e:
        load_scenario(str(p))
    assert expected in e.value.problem
    _one_line_error(_cli("study", str(p), "--out", str(tmp_path / "o"), timeout=30), expected)


@pytest.mark.parametrize("byte", [0x00, 0xFF, 0x5A])
@pytest.mark.sitl
def test_a_one_byte_key_is_no_secret(tmp_path, byte):
    k = tmp_path / "k.key"
    write_key(k, bytes([byte]) * 32)
    with pytest.raises(KeyFileError, match="one byte repeated"):
        load_signing_key(k)
    _one_line_error(_cli("sim", "free_flight", "--key", str(k), "--duration", "1", "--out", str(tmp_path / "o")),
                    "one byte repeated")  # fmt: skip


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o620])
def test_a_key_others_can_read_or_write_is_refused(tmp_path, mode):
    k = tmp_path / "k.key"
    key = write_key(k)
    os.chmod(k, mode)
    assert load_key(k) == key  # readable as a file ...
    with pytest.raises(KeyFileError, match="chmod 600"):
        load_signing_key(k)  # ... but not a key to sign a run with
    os.chmod(k, 0o600)
    assert load_signing_key(k) == key


@pytest.mark.parametrize("name", ["/abs/path", "../up", ".hidden", "a/b", "", "x" * 101, "sp ace"])
def test_scenario_name_must_be_a_plain_name(tmp_path, name):
    if name == "":  # an empty name falls back to the file's stem: fine
        assert load_scenario("ch5_three_leaders", ["scenario.name=''"]).name == "ch5_three_leaders"
        return
    with pytest.raises(ScenarioError) as e:
        load_scenario("ch5_three_leaders", [f"scenario.name={json.dumps(name)}"])
    assert e.value.key == "scenario.name" and "plain name" in e.value.problem
    assert load_scenario("ch5_three_leaders", ["scenario.name='my_run-2.b'"]).name == "my_run-2.b"


@pytest.mark.parametrize("ports, snippet", [
    ('{"payload_stream": 30001}', "missing"),
    ('{"payload_stream": 0}', "bad payload_stream,"),
    ('{"bogus": 1}', "bad bogus,"),
    ('[1, 2]', "not a JSON object"),
    ('{"payload_stream": true}', "bad payload_stream,"),
])  # fmt: skip
@pytest.mark.sitl
def test_run_ports_must_be_a_complete_valid_plan(tmp_path, ports, snippet):
    _one_line_error(_cli("run", "ch5_three_leaders", "--ports", ports, "--out", str(tmp_path / "o")), "--ports",
                    snippet)  # fmt: skip


@pytest.mark.parametrize("ports, snippet", [
    ('{"gcs_port": 30001}', "missing"),
    ('{"payload_stream_dest": [1, 2]}', "bad payload_stream_dest,"),
    ('{"gcs_port": 70000}', "bad gcs_port,"),
])  # fmt: skip
@pytest.mark.sitl
def test_sim_ports_are_validated_too(tmp_path, ports, snippet):
    _one_line_error(_cli("sim", "free_flight", "--ports", ports, "--duration", "1", "--out", str(tmp_path / "o")),
                    "--ports", snippet)  # fmt: skip


@pytest.mark.sitl
def test_an_unwritable_out_is_refused_before_any_work(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, 0o500)
    try:
        if os.access(ro, os.W_OK) and os.geteuid() == 0:  # root writes anyway: a read-only mount is what stops it
            mnt = tmp_path / "mnt"
            mnt.mkdir()
            r = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(mnt)], capture_output=True)
            if r.returncode:
                pytest.fail(f"cannot make a read-only directory to test with: {r.stderr.decode()}")
            ro = mnt
        p = _cli("study", "ch5_three_leaders", "--duration", "1", "--out", str(ro / "o"))
        _one_line_error(p, "--out", "not writable")
    finally:
        os.chmod(tmp_path / "ro", 0o700)
        if (tmp_path / "mnt").exists():
            subprocess.run(["umount", str(tmp_path / "mnt")], capture_output=True)
