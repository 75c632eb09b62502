"""End to end: `towline run` with real processes — the server, one agent per UAV (MAVSDK
offboard over loopback UDP), the signed payload broadcast — three leaders and three
followers on point vehicles, ~20 s of mission. Asserts convergence toward the
reference, that every agent streamed setpoints, that no process is left behind, and
that the tlog is readable by pymavlink."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink import mavutil

SCENARIO = "ch5_three_leaders_ten_followers"
OVERRIDES = [
    "agents.n_followers=3",
    # the rest of what makes the thesis setup flyable comes from the scenario's own [sitl] section
    # (outward lean, PX4-like thrust and tilt limits, 100 Hz agents)
]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sitl") / "run"
    sets = [a for o in OVERRIDES for a in ("--set", o)]
    proc = subprocess.run(
        [sys.executable, "-m", "mission.cli", "run", SCENARIO, *sets, "--duration", "20", "--out", str(out)],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out


def _children_alive(out: Path) -> list[str]:
    """Any process still running with the run directory in its command line."""
    alive = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if str(out) in cmd and "pytest" not in cmd:
            alive.append(cmd)
    return alive


def test_sitl_run_converges_and_cleans_up(run_dir):
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["mode"] == "sitl"
    # 20 s of mission after a 4 s step toward a 3.7 m / 60 deg reference: well inside the 5 % band
    assert s["payload"]["final_position_error_m"] < 0.19
    assert s["payload"]["final_attitude_error_deg"] < 3.0
    assert s["payload"]["settling_time_s"] is not None  # inside the 5 % / 3 deg band for good
    sitl = s["sitl"]
    assert sitl["agents_reporting"] == 6
    assert sitl["setpoint_rate_hz_p50"] >= 90.0
    assert sitl["payload_packets_rejected"] == 0
    assert sitl["payload_stream_rate_hz"] >= 240.0  # HIGHRES_IMU is sent at 250 Hz
    assert not _children_alive(run_dir)


def test_tlog_is_readable(run_dir):
    mlog = mavutil.mavlink_connection(str(run_dir / "sim" / "telemetry.tlog"))
    types = set()
    for _ in range(20000):
        m = mlog.recv_match(blocking=False)
        if m is None:
            break
        types.add(m.get_type())
    assert {"HEARTBEAT", "HIGHRES_IMU", "ODOMETRY"} <= types


def test_study_and_run_agree(run_dir):
    """DESIGN.md: a study and a SITL run of the same scenario at the same control rate are comparable.
    The study here flies what the run flew: the scenario's [sitl] overrides, the agents' 100 Hz, the
    server's elastic cables, and no initial payload twist (SITL starts at rest: the vehicles hold for
    seconds before the mission, an initial twist would have decayed)."""
    from mission.catalog import load_scenario
    from mission.metrics import summarize
    from mission.study import run_study

    run = json.loads((run_dir / "summary.json").read_text())
    sc = load_scenario(SCENARIO, OVERRIDES + [
        "cables.model=elastic", "rates.control_rate_hz=100", "payload.initial_omega_rad_s=[0,0,0]",
        "payload.initial_velocity_m_s=[0,0,0]", f"scenario.duration_s={run['duration_s']}",
    ], sitl=True)  # fmt: skip
    study = summarize(run_study(sc, progress=False))
    # settling "within about a second" (the issue): the run adds 2 cm RTK-grade pose noise, the agents'
    # 2-3 ms loop latency and the autopilot's 100 Hz position controller between the law and the force
    assert abs(run["payload"]["settling_time_s"] - study["payload"]["settling_time_s"]) < 1.0
    # both end on the reference: the study to round-off, the run within its sensor noise (a few cm and
    # a fraction of a degree), so their final states agree to that noise
    assert study["payload"]["final_position_error_m"] < 1e-3
    assert abs(run["payload"]["final_position_error_m"] - study["payload"]["final_position_error_m"]) < 0.1
    assert abs(run["payload"]["final_attitude_error_deg"] - study["payload"]["final_attitude_error_deg"]) < 2.0
