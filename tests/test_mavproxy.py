"""MAVProxy 1.8 (a stock ground station, a real process) against ``towline sim free_flight``: its parameter
download, and the mission, fence and rally uploads and downloads, as a user types them (issue 19).

MAVProxy opens MAVLink FTP's ``@PARAM/param.pck`` before any PARAM_REQUEST_LIST, whatever AUTOPILOT_VERSION
claims; PX4 v1.16 answers that open at once with a NAK FileNotFound, and so does the embedded autopilot
(``sim_bridge.autopilot.ftp``), so MAVProxy falls back to the parameter protocol without its ~11 s FTP timeout.
MAVProxy listens on 14550, where the autopilot's GCS link sends (PX4's port): the simulator and MAVProxy share a
network namespace of their own.  The commands and their answers are in docs/ground-stations.md.
"""

from __future__ import annotations

import json
import queue
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from sim_bridge.autopilot import PARAM_SPECS

INT_FRAME = {0: 5, 3: 6}  # MAV_FRAME_GLOBAL -> GLOBAL_INT, GLOBAL_RELATIVE_ALT -> GLOBAL_RELATIVE_ALT_INT

# a small mission as MAVProxy's files hold one (QGC WPL 110: seq, current, frame, command, p1-p4, lat, lon, alt,
# autocontinue); item 0 is ArduPilot's home slot, which MAVProxy sends as any other item
MISSION = [
    (0, 16, 47.397742, 8.545594, 488.0),  # MAV_FRAME_GLOBAL, NAV_WAYPOINT
    (3, 22, 47.397742, 8.545594, 10.0),  # GLOBAL_RELATIVE_ALT, NAV_TAKEOFF
    (3, 16, 47.398000, 8.545594, 10.0),
    (3, 16, 47.398000, 8.546000, 12.0),
    (3, 21, 47.397742, 8.546000, 0.0),  # NAV_LAND
]
FENCE = [  # an inclusion polygon of 4 vertices (param1 = 4) around home, an exclusion circle of 20 m in it
    *(
        (0, 5001, lat, lon, 0.0, 4.0)
        for lat, lon in ((47.3972, 8.5450), (47.3983, 8.5450), (47.3983, 8.5462), (47.3972, 8.5462))
    ),  # fmt: skip
    (0, 5004, 47.3981, 8.5460, 0.0, 20.0),
]
RALLY = [(3, 5100, 47.3980, 8.5453, 15.0), (3, 5100, 47.3975, 8.5459, 20.0)]
DEG_TOL = 1.5e-7  # degE7 on the wire, and MAVProxy truncates lat*1e7 to an int: 8.5453 comes back 8.5452999


def _wpl(items) -> str:
    rows = ["QGC WPL 110"]
    for i, (frame, cmd, lat, lon, alt, *p1) in enumerate(items):
        rows.append("\t".join(map(str, (i, 0, frame, cmd, p1[0] if p1 else 0.0, 0, 0, 0, lat, lon, alt, 1))))
    return "\n".join(rows) + "\n"


class MavProxy:
    """``mavproxy.py`` on the GCS port, typed into through its stdin; ``expect`` waits for a line of its output."""

    def __init__(self, prefix: list[str], state: Path) -> None:
        exe = shutil.which("mavproxy.py") or str(Path(sys.executable).with_name("mavproxy.py"))
        cmd = [*prefix, sys.executable, exe, "--master=udpin:0.0.0.0:14550", f"--state-basedir={state}"]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, bufsize=1)  # fmt: skip
        self.lines: queue.Queue[str] = queue.Queue()
        self.out: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def send(self, command: str) -> None:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def expect(self, pattern: str, timeout_s: float) -> re.Match:
        """The first line (after those read so far) matching ``pattern``; fails after ``timeout_s``."""
        give_up = time.monotonic() + timeout_s
        while True:
            try:
                line = self.lines.get(timeout=max(0.0, give_up - time.monotonic()))
            except queue.Empty:
                raise AssertionError(
                    f"no line matching {pattern!r} in {timeout_s} s; output:\n" + "\n".join(self.out)
                ) from None
            self.out.append(line)
            m = re.search(pattern, line)
            if m:
                return m

    def items(self, n: int, timeout_s: float) -> list[tuple[int, int, float, float, float, float]]:
        """The ``n`` items ``wp list`` / ``fence list`` / ``rally list`` prints: command, frame, lat, lon, alt, p1."""
        got = []
        for _ in range(n):
            m = self.expect(r"(\d+) (\d+) (-?[\d.]+) (-?[\d.]+) (-?[\d.]+) p1=(-?[\d.]+)", timeout_s)
            c, f, lat, lon, alt, p1 = m.groups()
            got.append((int(c), int(f), float(lat), float(lon), float(alt), float(p1)))
        return got

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.send("exit")
                self.proc.wait(10)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()


def _check_round_trip(sent, got) -> None:
    assert len(got) == len(sent)
    for (frame, cmd, lat, lon, alt, *p1), (c, f, la, lo, al, q1) in zip(sent, got, strict=True):
        assert (c, f) == (cmd, INT_FRAME.get(frame, frame))  # PX4 v1.16 answers with the _INT frames (5, 6), too
        assert abs(la - lat) <= DEG_TOL and abs(lo - lon) <= DEG_TOL
        assert abs(al - alt) < 1e-4 and abs(q1 - (p1[0] if p1 else 0.0)) < 1e-6  # floats on the wire, as sent


@pytest.mark.sitl
def test_mavproxy_parameters_mission_fence_rally(tmp_path):
    from test_mavsdk_examples import Simulator

    from mission.netns import netns_available

    if not netns_available():
        pytest.skip("needs a network namespace of its own (root and ip): MAVProxy listens on PX4's GCS port 14550")
    if shutil.which("mavproxy.py") is None and not Path(sys.executable).with_name("mavproxy.py").exists():
        pytest.skip("MAVProxy is not installed (pip install -e '.[dev]')")
    for name, items in (("wp.txt", MISSION), ("fence.txt", FENCE), ("rally.txt", RALLY)):
        (tmp_path / name).write_text(_wpl(items))
    sim = Simulator(tmp_path)
    mp = None
    try:
        mp = MavProxy(sim.ns.prefix(), tmp_path / "state")
        mp.expect(r"Detected vehicle 1:1", 30)
        # the download at connection: FTP refused at once (as PX4: NAK FileNotFound), then PARAM_REQUEST_LIST
        n = int(mp.expect(r"Received (\d+) parameters", 15).group(1))
        assert n == len(PARAM_SPECS)  # every parameter the autopilot has
        mp.send("param show MPC_XY_CRUISE")
        assert float(mp.expect(r"MPC_XY_CRUISE\s+([\d.]+)", 5).group(1)) == 5.0  # PX4's default
        mp.send("param set MPC_XY_CRUISE 6.5")  # queued, sent from MAVProxy's idle loop, retried until echoed
        for _ in range(20):  # MAVProxy's cache changes only with the autopilot's PARAM_VALUE: the set is done
            mp.send("param show MPC_XY_CRUISE")
            if float(mp.expect(r"MPC_XY_CRUISE\s+([\d.]+)", 5).group(1)) == 6.5:
                break
            time.sleep(0.25)
        mp.send("param fetch MPC_XY_CRUISE")
        assert float(mp.expect(r"MPC_XY_CRUISE = ([\d.]+)", 5).group(1)) == 6.5  # read back from the autopilot
        mp.send("wp list")
        mp.expect(r"Requesting 0 waypoints", 5)
        for what, kind, items in (("wp", "waypoints", MISSION), ("fence", "fence items", FENCE),
                                  ("rally", "rally items", RALLY)):  # fmt: skip
            mp.send(f"{what} load {tmp_path / (what + '.txt')}")
            mp.expect(rf"Sent all {len(items)} {kind}", 10)
            mp.expect(r"Got MISSION_ACK: TYPE_\w+: ACCEPTED", 5)
            mp.send(f"{what} list")
            mp.expect(rf"Requesting {len(items)} {kind}", 5)
            _check_round_trip(items, mp.items(len(items), 5))
        out = "\n".join(mp.out)
        assert "timed out" not in out and "FTP" not in out  # FTP refused quietly: no retry ran out
    finally:
        if mp is not None:
            mp.close()
        sim.close()
    ap = json.loads((tmp_path / "sim" / "sim_stats.json").read_text())["autopilots"][0]
    assert ap["ftp_requests"] >= 2  # MAVProxy's open of @PARAM/param.pck and its TerminateSession, answered
    assert ap["handler_errors"] == 0
