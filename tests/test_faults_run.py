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

from sitl_helpers import agent_pids, start_run, wait_for_mission

from agents.laws.setup import agent_layout
from mission.catalog import load_scenario
from mission.gcs import stream_time_from_bus

SCENARIO = "ch5_three_leaders_ten_followers"
OVERRIDES = ["agents.n_followers=3"]


def test_a_follower_killed_mid_mission(tmp_path: Path):
    sc = load_scenario(SCENARIO, OVERRIDES, sitl=True)
    victim = int(agent_layout(sc).follower_rows[0])
    out = tmp_path / "run"
    proc = start_run(SCENARIO, OVERRIDES, 24, out)
    try:
        start = wait_for_mission(proc, out)["mission_start_s"]
        now = stream_time_from_bus()
        time.sleep(max(0.0, start + 12.0 - now))  # t = 12 s of the mission (the step was at 4 s)
        os.kill(agent_pids(out)[victim], signal.SIGKILL)
        log, _ = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, log[-3000:]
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


def test_the_payload_stream_stops_for_two_seconds_and_resumes(tmp_path: Path):
    """The server stops the payload stream at mission t = 10 s for 2 s (fault injection): every agent
    notices within its stream timeout (0.5 s) and hands its vehicle to hold; when the stream resumes
    they take offboard again and the payload still reaches the reference."""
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
        held = [t for t, m in modes if m == "AUTO_LOITER" and 10.0 < t < 12.0]
        back = [t for t, m in modes if m == "OFFBOARD" and t > 12.0]
        assert held and back, modes  # hold inside the outage, offboard again after it
    # 10 s after the outage: inside the settling band again (the clean run ends at ~5 cm / 1 deg)
    assert s["payload"]["final_position_error_m"] < 0.19
    assert s["payload"]["final_attitude_error_deg"] < 3.0
