"""End to end: `towline run` with real processes — the server, one agent per UAV (MAVSDK
offboard over loopback UDP), the signed payload broadcast — three leaders and three
followers on point vehicles, ~20 s of mission. Asserts convergence toward the
reference, that every agent streamed setpoints, that no process is left behind, and
that the tlog is readable by pymavlink."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from pymavlink import mavutil
from sitl_helpers import processes_naming

SCENARIO = "ch5_three_leaders_ten_followers"
OVERRIDES = [
    "agents.n_followers=3",
    "cables.model=elastic",
    # leaning outward: with inward-leaning cables the position-held hover before the mission is
    # unstable in yaw (the payload turns over, then the laws recover it); outward it is not
    "cables.lean=outward",
    "rates.control_rate_hz=100",
    "vehicles.max_thrust_N=100",  # the thesis load (~25 N each) within PX4-like thrust limits (min 12 %)
    "vehicles.max_tilt_deg=60",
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
    assert not processes_naming(run_dir)


def test_tlog_is_readable(run_dir):
    mlog = mavutil.mavlink_connection(str(run_dir / "sim" / "telemetry.tlog"))
    types = set()
    for _ in range(20000):
        m = mlog.recv_match(blocking=False)
        if m is None:
            break
        types.add(m.get_type())
    assert {"HEARTBEAT", "HIGHRES_IMU", "ODOMETRY"} <= types
