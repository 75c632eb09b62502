"""`towline sim` as a real process: a stock MAVSDK script flies a free_flight vehicle on
the standard port 14540; a GCS on 14550 sees every vehicle of a scenario; the server's
tlog is readable by pymavlink; the monitoring bus carries the fleet."""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2
from test_autopilot_mavsdk import FLIGHT_TIMEOUT_S, Watch, fly

pytestmark = pytest.mark.sitl  # starts a run's processes or a server on real sockets: -m 'not sitl' leaves it out


def _start_sim(tmp_path, *args):
    out = tmp_path / "sim"
    ready = tmp_path / "ready"
    p = subprocess.Popen(
        [sys.executable, "-m", "mission.cli", "sim", *args, "--out", str(out), "--ready-file", str(ready)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip
    deadline = time.monotonic() + 60
    while not ready.exists():
        assert p.poll() is None, p.stdout.read().decode()[-2000:]
        assert time.monotonic() < deadline, "server not ready"
        time.sleep(0.1)
    return p, out


def _stop(p):
    p.send_signal(2)  # SIGINT: a clean stop, everything flushed
    try:
        p.wait(timeout=20)
    except subprocess.TimeoutExpired:
        p.kill()
        raise
    return p.returncode


def test_stock_mavsdk_script_flies_free_flight(tmp_path):
    p, out = _start_sim(tmp_path, "free_flight")
    try:
        w, report = Watch(), {}
        asyncio.run(asyncio.wait_for(fly("udpin://127.0.0.1:14540", w, report), FLIGHT_TIMEOUT_S))
    finally:
        assert _stop(p) == 0
    # it flew as commanded (the detailed tolerances are the embedded autopilot's tests)
    v_cmd, v_fit = report["vel_cmd"], report["vel_fit"]
    assert np.all(np.abs(v_fit - v_cmd) < 0.12 * np.linalg.norm(v_cmd))
    assert abs(report["vel_disp"][2]) < 0.1
    t, pos, vel = report["hold_window"]  # offboard loss -> hold: position held
    assert np.max(np.linalg.norm(pos - pos.mean(axis=0), axis=1)) < 0.05
    _, p_final, _ = report["final"]
    assert abs(p_final[2]) < 0.1  # landed
    stats = json.loads((out / "sim_stats.json").read_text())
    assert stats["realtime_factor"] > 0.95
    # the tlog holds both directions: the vehicle's heartbeats and MAVSDK's setpoints
    mlog = mavutil.mavlink_connection(str(out / "telemetry.tlog"))
    types = set()
    while (m := mlog.recv_match(blocking=False)) is not None:
        types.add(m.get_type())
    assert {"HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG", "LOCAL_POSITION_NED"} <= types


def _listen(port: int, seconds: float, reuse: bool = False):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    if reuse:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("", port))
    s.settimeout(0.2)
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    msgs = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            data = s.recv(65536)
        except TimeoutError:
            continue
        msgs.extend(mav.parse_buffer(data) or [])
    s.close()
    return msgs


@pytest.mark.parametrize("vehicle", ["point"])
def test_gcs_port_lists_every_vehicle_and_the_monitor_bus_carries_the_fleet(tmp_path, vehicle):
    """What `mavproxy.py --master udpin:127.0.0.1:14550` shows: a heartbeat from every
    sysid of a towing scenario; and the monitoring bus has every vehicle's position."""
    key = tmp_path / "k.key"
    subprocess.run([sys.executable, "-m", "mission.cli", "keygen", str(key)], check=True)
    p, out = _start_sim(
        tmp_path, "ch5_three_leaders_ten_followers_6dof", "--vehicle", vehicle, "--key", str(key),
        "--set", "agents.n_followers=3",
    )  # fmt: skip
    try:
        gcs = _listen(14550, 2.5)
        bus = _listen(14651, 1.5, reuse=True)
    finally:
        assert _stop(p) == 0
    sysids = {m.get_srcSystem() for m in gcs if m.get_type() == "HEARTBEAT"}
    assert sysids == {1, 2, 3, 4, 5, 6}
    names = {m.name for m in bus if m.get_type() == "DEBUG_VECT"}
    assert {f"v{i:02d}_pos" for i in range(6)} <= names and "pl_pos" in names
