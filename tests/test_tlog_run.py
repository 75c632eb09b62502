"""A run's ``telemetry.tlog`` read by pymavlink's own log tools as a ground station's log (issue 19): each message
once, in arrival order, each agent under its own identity (its vehicle's sysid, the onboard computer's compid 191).

``mavloss.py`` per sender: nothing lost (loopback; the autopilot's own counters say every datagram went out), where
a log holding both of an autopilot's links read as 97.6 % loss.  ``mavlogdump.py --source-system N -o`` keeps one
vehicle's messages and ``mavflighttime.py`` on it gives that vehicle's distance: the truth's horizontal path
through the same instants (GPS_RAW_INT.time_usec is the simulation clock), where the mixed log gave 2 km for a
flight of metres.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from sitl_helpers import start_run, stop_run

pytestmark = pytest.mark.sitl

SCENARIO = "ch5_three_leaders_ten_followers"
OVERRIDES = ["agents.n_followers=1"]  # 4 vehicles, 4 agents
TOOLS = Path(sys.executable).parent  # pymavlink installs its tools beside the interpreter
# PX4 v1.16's dialect (the autopilot sends CURRENT_MODE, #436, as PX4 does; the tools' default, ardupilotmega, lacks
# it, and a message it cannot decode reads as a gap in its sender's sequence: "lost")
DIALECT = ("--dialect", "development")


def _tool(name: str, *args: str) -> str:
    path = TOOLS / name
    assert path.is_file(), f"pymavlink's {name} not installed beside {sys.executable}"
    p = subprocess.run([sys.executable, str(path), *args], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    return p.stdout


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("tlog") / "run"
    proc = start_run(SCENARIO, OVERRIDES, 8, out)
    try:
        log, _ = proc.communicate(timeout=240)
    finally:
        stop_run(proc)
    assert proc.returncode == 0, log[-3000:]
    return out


def test_mavloss_finds_nothing_lost_per_sender(run_dir):
    tlog = str(run_dir / "sim" / "telemetry.tlog")
    stats = json.loads((run_dir / "sim" / "sim_stats.json").read_text())["autopilots"]
    assert all(a["send_errors"] == 0 for a in stats)  # every datagram left: a gap in the log would be the log's
    for sysid in range(1, len(stats) + 1):
        for compid in (1, 191):  # the autopilot, its agent
            got = _tool("mavloss.py", *DIALECT, "--sysid", str(sysid), "--compid", str(compid), tlog)
            m = re.search(rf"Total \[sysid={sysid},compid={compid}\]: (\d+) packets, (\d+) lost", got)
            assert m is not None, got[-500:]
            assert int(m[1]) > 100 and int(m[2]) == 0, (sysid, compid, got[-300:])
    total = re.search(r"Total: (\d+) packets, (\d+) lost", _tool("mavloss.py", *DIALECT, tlog))
    assert int(total[2]) == 0  # and over the whole log: no two senders share an identity


def test_mavflighttime_gives_each_vehicle_its_own_distance(run_dir):
    sim = run_dir / "sim"
    truth = np.load(sim / "truth.npz")
    ts, pos = truth["t_s"], truth["vehicle_pos"]
    for k in range(pos.shape[1]):
        one = sim / f"vehicle{k + 1}.tlog"
        _tool("mavlogdump.py", "-q", "--source-system", str(k + 1), "--source-component", "1", "-o", str(one),
              str(sim / "telemetry.tlog"))  # fmt: skip
        got = _tool("mavflighttime.py", str(one))
        dist = float(re.search(r"Total distance travelled: ([\d.]+) meters", got)[1])
        mlog = mavutil.mavlink_connection(str(one))
        t_us = []
        while (m := mlog.recv_match(type="GPS_RAW_INT")) is not None:
            assert m.get_srcSystem() == k + 1
            t_us.append(m.time_usec)
        t = np.array(t_us) * 1e-6
        p = np.stack([np.interp(t, ts, pos[:, k, j]) for j in (0, 1)], axis=1)
        d_true = float(np.sum(np.hypot(*np.diff(p, axis=0).T)))
        # 0.05 m: the tool prints one decimal; 0.15 m: the degE7 quantisation (0.6 cm per fix here) adds about
        # sigma^2 / (2 L) to each of ~200 short segments L (a few cm at 0.1-0.5 m/s and 5 Hz)
        assert abs(dist - d_true) < 0.2, (k, dist, d_true)
        v = np.hypot(*np.diff(p, axis=0).T) / np.diff(t)
        if v.max() < 3.0:  # the tool's in-air threshold (groundspeed > 3 m/s) never crossed
            assert "Total time in air: 0:00" in got
