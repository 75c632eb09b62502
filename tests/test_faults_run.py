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

from agents.laws.setup import agent_layout
from mission.catalog import load_scenario
from mission.gcs import stream_time_from_bus

SCENARIO = "ch5_three_leaders_ten_followers"
OVERRIDES = ["agents.n_followers=3"]


def _agent_pid(out: Path, uav: int) -> int:
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            args = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if "agent" in args and "--uav" in args and args[args.index("--uav") + 1] == str(uav) and any(
            str(out) in a for a in args
        ):
            return int(pid)
    raise LookupError(f"no agent process for uav {uav}")


def test_a_follower_killed_mid_mission(tmp_path: Path):
    sc = load_scenario(SCENARIO, OVERRIDES, sitl=True)
    victim = int(agent_layout(sc).follower_rows[0])
    out = tmp_path / "run"
    sets = [a for o in OVERRIDES for a in ("--set", o)]
    proc = subprocess.Popen(
        [sys.executable, "-m", "mission.cli", "run", SCENARIO, *sets, "--duration", "24", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 150
        while not (out / "mission.json").exists():
            assert proc.poll() is None and time.monotonic() < deadline, "the run did not start its mission"
            time.sleep(0.2)
        start = json.loads((out / "mission.json").read_text())["mission_start_s"]
        now = stream_time_from_bus()
        time.sleep(max(0.0, start + 12.0 - now))  # t = 12 s of the mission (the step was at 4 s)
        os.kill(_agent_pid(out, victim), signal.SIGKILL)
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
