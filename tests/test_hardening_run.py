"""Issue 15, ``towline run`` when things go wrong around it: real processes on free loopback ports.

* class 4: a run whose agents give up (here: the server frozen with SIGSTOP for 3 s, so every agent loses its
  vehicle link) reports failure -- exit code 1, ``failed``, ``"partial": true``, which agents, why and when --
  and the stall that caused it is in the statistics and the log (class 2's loud stall report);
* class 5: ``kill -9`` of the launcher, before and during the mission, takes every child with it, and what
  they had is flushed;
* the failure rules (``mission.run.agent_outcomes``) on every kind of ending, and ``towline.lifeline`` on a
  bare process tree.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sitl_helpers import agent_pids, free_run_ports, processes_naming

from mission.catalog import load_scenario
from mission.run import agent_outcomes, judge_agents

SCENARIO = "ch5_three_leaders"


def _start(out: Path, duration_s: float = 20.0) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "mission.cli", "run", SCENARIO, "--duration", str(duration_s), "--out", str(out),
         "--ports", json.dumps(free_run_ports())],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def _wait(pred, timeout_s: float, proc: subprocess.Popen, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not pred():
        assert proc.poll() is None, f"towline run exited while waiting for {what}: {proc.communicate()}"
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.1)


def _pid_of(role: str, out: Path) -> int:
    """The pid of the run's ``sim`` (server) process."""
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            args = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if role in args and "mission.cli" in args and any(str(out) in a for a in args):
            return int(pid)
    raise AssertionError(f"no {role} process for {out}")


@pytest.mark.sitl
def test_a_run_whose_agents_all_give_up_fails_loudly(tmp_path: Path):
    out = tmp_path / "run"
    proc = _start(out)
    try:
        _wait(lambda: (out / "mission.json").exists(), 150, proc, "the mission to be scheduled")
        time.sleep(2.0 + 3.0)  # lead-in, then 3 s of mission
        sim = _pid_of("sim", out)
        os.kill(sim, signal.SIGSTOP)  # the physics and every vehicle link stand still
        time.sleep(3.0)  # > the agents' 2 s vehicle-link timeout
        os.kill(sim, signal.SIGCONT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.communicate(timeout=60)
    assert proc.returncode == 1, stderr[-3000:]
    assert "run failed" in stderr and "vehicle link lost" in stderr, stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["partial"] is True and "did not fly the mission to its end" in s["failed"]
    fails = s["sitl"]["agent_failures"]
    assert [f["uav"] for f in fails] == [0, 1, 2] and s["sitl"]["agents_failed"] == [0, 1, 2]
    for f in fails:
        assert f["reason"] == "vehicle link lost" and f["exit_code"] == 0, f
        # frozen from mission t ~3 s for 3 s: the agents leave once the server runs again (its bus clock
        # stood still meanwhile) after their 2 s timeout; a loaded host shifts this by a second or two
        assert 2.0 <= f["at_s"] <= 10.0, f
    # the stall itself: one step ~3 s late, recorded and logged (not one quiet warning per run)
    assert s["sitl"]["stall_count"] >= 1 and s["sitl"]["stall_max_ms"] >= 2500.0, s["sitl"]
    assert "STALL" in (out / "logs" / "sim.log").read_text()
    assert processes_naming(out) == []


@pytest.mark.parametrize("when", ["before the mission", "mid-mission"])
@pytest.mark.sitl
def test_kill_9_of_the_launcher_takes_every_child_with_it(tmp_path: Path, when: str):
    out = tmp_path / "run"
    proc = _start(out, duration_s=30.0)
    try:
        if when == "mid-mission":
            _wait(lambda: (out / "mission.json").exists(), 150, proc, "the mission to be scheduled")
            time.sleep(4.0)
        else:
            _wait(lambda: (out / "sim_ready").exists(), 150, proc, "the server")
            time.sleep(1.0)  # the agents are starting (compiling, connecting)
            assert not (out / "mission.json").exists()
        proc.kill()
        proc.communicate(timeout=30)
        deadline = time.monotonic() + 30.0  # the server's final truth.npz and the agents' hold take seconds
        while processes_naming(out) and time.monotonic() < deadline:
            time.sleep(0.2)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert processes_naming(out) == []
    # what they had is flushed: the server's statistics and truth, each agent's statistics once it was flying
    stats = json.loads((out / "sim" / "sim_stats.json").read_text())
    assert stats["steps"] > 0
    assert (out / "sim" / "truth.npz").exists() and (out / "sim" / "telemetry.tlog").stat().st_size > 0
    if when == "mid-mission":
        for i in range(3):
            a = json.loads((out / "agents" / f"uav_{i:02d}.json").read_text())
            assert a["exit_reason"] == "terminated" and a["setpoints"] > 0, a


def _outcome_dir(tmp_path: Path, endings: list[tuple[object, str | None]]) -> Path:
    out = tmp_path / "run"
    (out / "agents").mkdir(parents=True)
    codes = {}
    for i, (code, reason) in enumerate(endings):
        codes[f"agent_{i:02d}"] = code
        if reason is not None:
            (out / "agents" / f"uav_{i:02d}.json").write_text(json.dumps({"exit_reason": reason}))
    (out / "agents" / "exit_codes.json").write_text(json.dumps(codes))
    return out


@pytest.mark.parametrize("endings, failed_uavs, own", [
    ([(0, "mission complete")] * 3, [], False),
    ([(0, "landed"), (0, "mission complete"), (0, "leader lost: uav 0")], [], False),
    ([(0, "vehicle link lost")] * 3, [0, 1, 2], True),
    ([(0, "mission complete"), (0, "geofence"), (0, "mission complete")], [1], True),
    ([(0, "mission complete"), (-signal.SIGKILL, None), (0, "mission complete")], [1], False),
    ([(1, None), (0, "mission complete"), (None, "terminated")], [0, 2], True),
    ([(0, "mission complete"), (0, "ground start: payload not at rest"), (0, "mission complete")], [1], True),
])  # fmt: skip
def test_what_counts_as_an_agent_failure(tmp_path, endings, failed_uavs, own):
    sc = load_scenario(SCENARIO, sitl=True)
    out = _outcome_dir(tmp_path, endings)
    failures, by_itself = agent_outcomes(sc, out, {"agent_01": 2.5})
    assert [f["uav"] for f in failures] == failed_uavs and by_itself is own
    for f in failures:
        assert f["reason"] and f["at_s"] == (2.5 if f["uav"] == 1 else None)
    if failed_uavs == [1] and endings[1][0] == -signal.SIGKILL:
        assert failures[0]["reason"] == "killed by SIGKILL"


@pytest.mark.parametrize("strict", [False, True])
def test_a_killed_agent_fails_the_run_only_when_strict(tmp_path, strict):
    """kill -9 of one agent: by default a fault the fleet absorbs (listed, the run not failed); with
    ``towline run --strict`` the run fails on it, naming it.  An agent that gave up on its own fails it either
    way."""
    sc = load_scenario(SCENARIO, sitl=True)
    killed = _outcome_dir(tmp_path / "k", [(0, "mission complete"), (-signal.SIGKILL, None), (0, "mission complete")])
    summary: dict = {}
    failed = judge_agents(sc, killed, summary, {"agent_01": 2.5}, strict=strict)
    assert summary["sitl"]["agents_failed"] == [1]
    if strict:
        assert failed is not None and "uav 1: killed by SIGKILL at 2.5 s" in failed and summary["partial"] is True
    else:
        assert failed is None and "failed" not in summary
    gave_up = _outcome_dir(tmp_path / "g", [(0, "mission complete"), (0, "geofence"), (0, "mission complete")])
    assert judge_agents(sc, gave_up, {}, {}, strict=strict) is not None


@pytest.mark.sitl
def test_lifeline_sends_the_signal_when_the_parent_dies(tmp_path: Path):
    """A parent starting a child with ``die_with_parent`` in its preexec, then SIGKILLed: the child gets SIGTERM
    (its handler writes a file) instead of living on under PID 1."""
    flag = tmp_path / "got_sigterm"
    child = (f"import signal, sys, time, pathlib\n"
             f"signal.signal(signal.SIGTERM, lambda *a: (pathlib.Path({str(flag)!r}).write_text('1'), sys.exit(0)))\n"
             f"print('ready', flush=True)\ntime.sleep(60)\n")  # fmt: skip
    parent = (f"import os, signal, subprocess, sys\nfrom towline.lifeline import die_with_parent\n"
              f"me = os.getpid()\n"
              f"p = subprocess.Popen([sys.executable, '-c', {child!r}], stdout=sys.stdout,\n"
              f"                     preexec_fn=lambda: die_with_parent(signal.SIGTERM, me))\n"
              f"print(p.pid, flush=True)\np.wait()\n")  # fmt: skip
    proc = subprocess.Popen([sys.executable, "-c", parent], stdout=subprocess.PIPE, text=True)
    try:
        lines = {proc.stdout.readline().strip() for _ in range(2)}  # the child's pid and its "ready", either order
        assert "ready" in lines
        child_pid = int((lines - {"ready"}).pop())
        proc.kill()
        proc.wait(timeout=10)
        deadline = time.monotonic() + 10.0
        while Path(f"/proc/{child_pid}").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert flag.exists() and flag.read_text() == "1"
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.sitl
def test_an_airborne_start_holds_as_set_up_while_the_agents_are_late(tmp_path: Path):
    """Class 12: the agents frozen (SIGSTOP) for 12 s before they connect, as on a loaded machine. The server holds
    the payload and the vehicles as set up until the mission starts, so the mission starts from the pose the run
    was set up in, and the run flies as usual."""
    out = tmp_path / "run"
    proc = _start(out, duration_s=8.0)
    try:
        _wait(lambda: (out / "sim_ready").exists(), 150, proc, "the server")
        _wait(lambda: len(agent_pids(out)) == 3, 30, proc, "the agents to start")
        pids = list(agent_pids(out).values())
        for pid in pids:
            os.kill(pid, signal.SIGSTOP)
        time.sleep(12.0)
        for pid in pids:
            os.kill(pid, signal.SIGCONT)
        stdout, stderr = proc.communicate(timeout=150)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    mission = json.loads((out / "mission.json").read_text())
    assert s["sitl"]["held_until_s"] == pytest.approx(mission["mission_start_s"], abs=0.01)  # one check period
    assert s["sitl"]["held_until_s"] > 12.0  # the wait was real
    # held, not hovering in the autopilots' hold: the payload at the mission start is where it was set up
    # (measured 3e-6 m: the one physics step before the clock starts; without the hold it sank 5.0 m onto the
    # ground, the 5.1 m)
    assert s["sitl"]["start_pose_error_m"] < 1e-3, s["sitl"]
    assert s["payload"]["final_position_error_m"] < 0.5  # and the mission flew (8 s: past the 4 s step)
