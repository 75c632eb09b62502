"""Attack on the payload stream during a SITL run (issue 7): a rogue process floods the broadcast port
with unsigned, wrong-key future-timestamped and replayed HIGHRES_IMU/ODOMETRY claiming a wild payload
motion, plus random bytes, at 3,000 datagrams/s.  The run must fly as without it, and count them."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest
from sitl_helpers import assert_setpoint_loop_ran, start_run, stop_run, wait_for_mission
from spoofer import flood

pytestmark = pytest.mark.sitl  # starts a run's processes or a server on real sockets: -m 'not sitl' leaves it out

SCENARIO = "ch5_three_leaders_ten_followers"
OVERRIDES = ["agents.n_followers=3"]  # the clean run of tests/test_sitl_run.py, under attack


def test_a_spoofing_flood_changes_nothing_and_is_counted(tmp_path: Path):
    out = tmp_path / "run"
    proc = start_run(SCENARIO, OVERRIDES, 20, out)
    sent = {}
    try:
        wait_for_mission(proc, out)
        # from just before the mission start to its end (the start is 2 s after mission.json appears)
        attacker = threading.Thread(
            target=lambda: sent.update(flood(3000.0, 22.0, ("127.255.255.255", 14650), listen_port=14650)),
            daemon=True,
        )
        attacker.start()
        log, _ = proc.communicate(timeout=240)
        attacker.join(30)
    finally:
        stop_run(proc)
    assert proc.returncode == 0, log[-3000:]
    s = json.loads((out / "summary.json").read_text())
    sitl = s["sitl"]
    # as the clean run (tests/test_sitl_run.py): inside the 5 % / 3 deg band for good
    assert s["payload"]["final_position_error_m"] < 0.19
    assert s["payload"]["final_attitude_error_deg"] < 3.0
    assert s["payload"]["settling_time_s"] is not None
    assert_setpoint_loop_ran(s["sitl"])
    # the forged future timestamps did not lock the genuine stream out: its full rate was accepted
    # HIGHRES_IMU is sent at 250 Hz of simulation time and counted per wall second: a server that fell behind
    # real time on a loaded host (its realtime_factor; 227 Hz on a CI host) delivers that much less.  4 %: the
    # median of one-second windows against the run's mean pace, one packet of window edge each
    assert sitl["payload_stream_rate_hz"] >= 0.96 * 250.0 * sitl["realtime_factor"], sitl
    # every agent receives every forged datagram (broadcast); each is dropped and counted at least once
    # (a random datagram can hold several malformed pieces); 5 % slack for datagrams the kernel dropped
    # from a full socket buffer while an agent was descheduled
    assert sent["total"] > 50_000
    assert sitl["payload_packets_rejected"] >= 0.95 * 6 * sent["total"]
