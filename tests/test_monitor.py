"""The monitor's bookkeeping on real pymavlink-encoded messages, and a live view of a
running server through its GCS port and the monitoring bus."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mission.monitor import MonitorState, render
from sim_bridge.autopilot import px4_custom_mode


def _decode(sysid: int, build, compid: int = 1) -> object:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    raw = build(mav).pack(mav)
    return mavlink2.MAVLink(None).parse_buffer(raw)[0]


def test_state_from_messages():
    st = MonitorState()
    st.feed(_decode(1, lambda m: m.heartbeat_encode(2, 12, 1 | 128, px4_custom_mode(6), 4)), 10.0)
    st.feed(_decode(2, lambda m: m.heartbeat_encode(2, 12, 1, px4_custom_mode(4, 3), 3)), 10.0)
    st.feed(_decode(250, lambda m: m.debug_vect_encode(b"v00_pos", 0, 1.0, 2.0, -5.0)), 10.0)
    st.feed(_decode(250, lambda m: m.named_value_float_encode(0, b"rtf", 0.99)), 10.0)
    # two agents' estimates (agents publish as compid 191): disagreement = max distance to their mean
    for sysid, e in ((4, [0.1, 0, 0, 1, 0, 0]), (5, [-0.1, 0, 0, -1, 0, 0])):
        st.feed(_decode(sysid, lambda m, e=e: m.debug_vect_encode(b"est_mrp", 0, *e[:3]), 191), 10.0)
        st.feed(_decode(sysid, lambda m, e=e: m.debug_vect_encode(b"est_pos", 0, *e[3:]), 191), 10.0)
    assert st.vehicles[1].mode == "OFFBOARD" and st.vehicles[1].armed
    assert st.vehicles[2].mode == "HOLD" and not st.vehicles[2].armed
    np.testing.assert_allclose(st.vehicles[1].position_m, [1.0, 2.0, -5.0])
    assert abs(st.disagreement() - np.hypot(0.1, 1.0)) < 1e-6  # float32 on the wire
    text = render(st, 11.0)
    assert "OFFBOARD" in text and "HOLD" in text and "0.990" in text
    assert "lost" in render(st, 20.0)  # no heartbeat for 10 s


@pytest.mark.sitl
def test_live_view_of_a_running_server(tmp_path):
    ready = tmp_path / "ready"
    sim = subprocess.Popen(
        [sys.executable, "-m", "mission.cli", "sim", "free_flight", "--set", "vehicles.count=3", "--out",
         str(tmp_path / "sim"), "--ready-file", str(ready), "--duration", "20"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while not ready.exists():
            assert sim.poll() is None and time.monotonic() < deadline
            time.sleep(0.1)
        out = subprocess.run(
            [sys.executable, "-m", "mission.cli", "monitor", "--connect", "udpin:127.0.0.1:14550", "--duration", "2.5"],
            capture_output=True, text=True, timeout=30,
        ).stdout  # fmt: skip
    finally:
        sim.send_signal(2)
        sim.wait(timeout=20)
    rows = [line.split() for line in out.splitlines() if line.strip()[:1].isdigit()]
    assert [int(r[0]) for r in rows] == [1, 2, 3]
    modes = {"MANUAL", "ALTCTL", "POSCTL", "READY", "TAKEOFF", "HOLD", "MISSION", "RTL", "LAND", "OFFBOARD"}
    assert all(r[1] in modes and r[2] == "no" and r[3] == "ok" for r in rows), out  # a PX4 mode, disarmed, linked
