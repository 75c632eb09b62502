"""Agent faults during a SITL run (issue 7): `kill -9` of a follower's agent process mid-mission.
Its vehicle fails safe as PX4 does (offboard setpoints stop -> hold after COM_OF_LOSS_T), the other
agents keep the payload bounded, the run completes and its summary says who was lost."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from sitl_helpers import agent_pids, start_run, stop_run, wait_for_mission

from agents.laws.setup import agent_layout
from mission.catalog import load_scenario
from mission.gcs import stream_time_from_bus
from mission.trace import read_trace

pytestmark = pytest.mark.sitl  # starts a run's processes or a server on real sockets: -m 'not sitl' leaves it out

SCENARIO = "ch5_three_leaders_ten_followers"
OVERRIDES = ["agents.n_followers=3"]


def _kill_at(victim: int, t_mission_s: float, duration_s: float, out: Path) -> tuple[float, str, int]:
    """A run of the scenario in which agent ``victim`` gets SIGKILL at mission time ``t_mission_s``: the stream
    clock just before the kill, the run's output and its exit code."""
    proc = start_run(SCENARIO, OVERRIDES, duration_s, out)
    try:
        start = wait_for_mission(proc, out)["mission_start_s"]
        time.sleep(max(0.0, start + t_mission_s - stream_time_from_bus()))
        t_kill = stream_time_from_bus()
        os.kill(agent_pids(out)[victim], signal.SIGKILL)
        log, _ = proc.communicate(timeout=240)
    finally:
        stop_run(proc)
    return t_kill, log, proc.returncode


def test_a_follower_killed_mid_mission(tmp_path: Path):
    sc = load_scenario(SCENARIO, OVERRIDES, sitl=True)
    victim = int(agent_layout(sc).follower_rows[0])
    out = tmp_path / "run"
    _, log, code = _kill_at(victim, 12.0, 24, out)  # t = 12 s of the mission (the step was at 4 s)
    assert code == 0, log[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["sitl"]["agents_failed"] == [victim]
    assert s["sitl"]["agent_exit_codes"][victim] == -signal.SIGKILL
    # its vehicle noticed the setpoints stop and held (PX4's offboard-loss failsafe)
    modes = s["sitl"]["vehicle_failsafes"][str(victim)]
    assert any("HOLD" in m or "LOITER" in m for _, m in modes), modes
    # the others keep the payload bounded: after losing one of six agents (its vehicle now an anchor
    # holding position) it stays near the reference instead of diverging
    assert s["payload"]["final_position_error_m"] < 0.5
    assert s["payload"]["final_attitude_error_deg"] < 15.0
    assert all(s["sitl"]["agent_exit_reasons"][i] == "mission complete" for i in range(6) if i != victim)


def test_a_leader_killed_mid_mission_brings_the_followers_to_hold(tmp_path: Path):
    """kill -9 of a leader's agent at mission t = 12 s. Nobody can tell the followers; its pilot tone
    (agents.liveness) stops with it, and every follower, hearing that tone fall silent, hands its vehicle
    to hold within the window (2 s) + lost_after_s (1 s) + a margin; the other leaders keep theirs and fly
    on; the payload stays bounded (every vehicle but two leaders now holds position)."""
    sc = load_scenario(SCENARIO, OVERRIDES, sitl=True)
    lay = agent_layout(sc)
    victim = int(lay.leader_rows[1])
    out = tmp_path / "run"
    t_kill, log, code = _kill_at(victim, 12.0, 22, out)
    assert code == 0, log[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["sitl"]["agents_failed"] == [victim]
    for uav in lay.follower_rows.tolist():
        a = json.loads((out / "agents" / f"uav_{uav:02d}.json").read_text())
        lv = a["liveness"]
        assert lv["lost_leader_uav"] == victim, (uav, lv)
        # the silence must fill ~65 % of the 2 s Hann window before the tone reads below 25 %, then last
        # lost_after_s (1 s) of clean windows; the payload's swing after the kill makes ~1 s of windows dirty
        # (agents.liveness: they judge nothing): measured 3.4 s after the kill (2.4-3.9 s without the guard)
        assert t_kill < lv["lost_at_s"] < t_kill + 6.0, (uav, lv["lost_at_s"] - t_kill)
        assert [h["reason"] for h in a["holds"]] == ["leader lost"], a["holds"]
        assert a["exit_reason"] == f"leader lost: uav {victim}"
    for uav in lay.leader_rows.tolist():
        if uav != victim:
            a = json.loads((out / "agents" / f"uav_{uav:02d}.json").read_text())
            assert a["exit_reason"] == "mission complete" and a["holds"] == [], a
    assert s["sitl"]["leader_lost"] == {str(u): victim for u in lay.follower_rows.tolist()}
    # bounded and at rest: the payload hangs from the followers holding position (their cable's static share
    # fed forward), the dead leader's anchor and the two live leaders; measured 0.40-0.44 m / 11-21 deg off
    # the reference at the mission end, depending on the swing before the hold (without the trigger:
    # 0.33 m / 28 deg; with PX4's own hold instead of the loaded one: 0.83 m / 28 deg, the payload sank
    # while the autopilots' integrators caught up)
    assert s["payload"]["final_position_error_m"] < 0.8
    assert s["payload"]["final_attitude_error_deg"] < 35.0


def test_the_payload_stream_stops_for_two_seconds_and_resumes(tmp_path: Path):
    """The server stops the payload stream at mission t = 10 s for 2 s (fault injection): every agent
    notices within its stream timeout (0.5 s) and holds where it is, still carrying its cable's share of the
    payload (agents.uav_law.loaded_hold, in offboard); when the stream resumes the mission goes on and the
    payload still reaches the reference."""
    out = tmp_path / "run"
    sets = [a for o in OVERRIDES for a in ("--set", o)]
    proc = subprocess.run(
        [sys.executable, "-m", "mission.cli", "run", SCENARIO, *sets, "--duration", "22", "--out", str(out),
         "--stream-outage", "10:2"],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    for i in range(6):
        a = json.loads((out / "agents" / f"uav_{i:02d}.json").read_text())
        assert [h["reason"] for h in a["holds"]] == ["payload stream lost"], (i, a["holds"])
        assert a["exit_reason"] == "mission complete"
    start = s["mission_start_s"]
    sim = json.loads((out / "sim" / "sim_stats.json").read_text())
    for ap in sim["autopilots"]:
        modes = [(t - start, m) for t, m in ap["mode_changes"]]
        assert [m for t, m in modes if 1.0 < t < 21.0] == [], modes  # the hold is the agent's, in offboard
    # the payload hangs where it was through the outage and the resumption (measured 0.7 cm, 1.1 cm / 0.5 deg
    # from the reference; PX4's own hold, which the agents used before, let it sink 1.44 m, 47 deg): bounds 4x
    # the measured figures
    _, tr = read_trace(out / "trace.npz")
    t, z, e6 = tr["t_s"], tr["payload_position_m"][:, 2], tr["leader_error6"]
    before, during = (t > 9.0) & (t < 10.0), (t >= 10.0) & (t <= 14.0)
    assert np.abs(z[during] - z[before].mean()).max() < 0.03
    assert np.linalg.norm(e6[during, 3:], axis=1).max() < 0.05
    assert np.degrees(4 * np.arctan(np.linalg.norm(e6[during, :3], axis=1))).max() < 2.0
    assert tr["tension"][during].min() > 0.0  # no cable went slack
    # 10 s after the outage: inside the settling band again (the clean run ends at ~5 cm / 1 deg)
    assert s["payload"]["final_position_error_m"] < 0.19
    assert s["payload"]["final_attitude_error_deg"] < 3.0
