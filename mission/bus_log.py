"""The run's record of the monitoring bus (``towline run``'s logger, ``towline reference --in``'s clock): every
datagram checked, not trusted (the bus is unsigned, DESIGN.md), the agents' published estimates and the server's
clock and health kept in memory and written to ``monitor.npz``."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mission.monitor import bus_socket
from towline import wiring
from towline.jsonfile import write_atomic
from towline.mavlink_signing import decode_datagram
from towline.wiring import AUTOPILOT_COMPID, ONBOARD_COMPID, SERVER_SYSID


class BusRecorder:
    """What the logger keeps of the monitoring bus: the agents' published estimates and the
    server's clock and health (DEBUG_VECT rows ``(t_s, sysid, name, x, y, z)``), in memory.

    The bus is unsigned (DESIGN.md: informational), so each datagram is checked, not trusted;
    a drop is counted once in ``counters``: ``malformed`` (not whole MAVLink frames), ``nonfinite``
    (NaN/inf in a row or its time), ``unexpected_source`` (not the server, sysid 250 / compid 1,
    nor an agent, compid 191), ``implausible_time`` (a server clock that runs ahead of the wall
    clock: the launcher fixes the mission start from it, so a forged far-future time would
    postpone the mission without end).

    ``late_join``: a reader that joins a running server (``towline reference --in``) cannot start its
    clock at zero; it takes the server's first reading as a candidate and accepts the clock once a
    second reading agrees with it (not behind, not ahead faster than ``MAX_CLOCK_RATE``), so one
    forged datagram cannot set it.
    """

    MAX_CLOCK_RATE = 2.0  # server seconds per wall second accepted (it runs at <= 1x real time)
    CLOCK_SLACK_S = 1.0

    def __init__(self, late_join: bool = False) -> None:
        self.late_join = late_join
        self._candidate: tuple[float, float] | None = None  # late join: (server time, wall) to be confirmed
        self.mav = mavlink2.MAVLink(None)
        self.mav.robust_parsing = True
        self.rows: list[tuple[float, int, str, float, float, float]] = []
        self.sim_time_s = 0.0
        self._clock_wall_s: float | None = None
        self.counters = {"datagrams": 0, "rows": 0, "malformed": 0, "nonfinite": 0, "unexpected_source": 0,
                         "implausible_time": 0}  # fmt: skip

    def handle(self, data: bytes, wall_s: float) -> None:
        """One datagram read at ``wall_s`` (``time.monotonic()``)."""
        c = self.counters
        c["datagrams"] += 1
        msgs, problems = decode_datagram(self.mav, data)
        c["malformed"] += len(problems)
        for m in msgs:
            if m.get_type() != "DEBUG_VECT":
                continue
            src, comp = m.get_srcSystem(), m.get_srcComponent()
            server = src == SERVER_SYSID and comp == AUTOPILOT_COMPID
            if not (server or comp == ONBOARD_COMPID):
                c["unexpected_source"] += 1
                continue
            t = m.time_usec * 1e-6
            if not all(math.isfinite(v) for v in (m.x, m.y, m.z)):
                c["nonfinite"] += 1
                continue
            if server and self.late_join and self._clock_wall_s is None:
                cand, self._candidate = self._candidate, (t, wall_s)
                if cand is None:
                    continue
                if not 0.0 <= t - cand[0] <= self.MAX_CLOCK_RATE * (wall_s - cand[1]) + self.CLOCK_SLACK_S:
                    c["implausible_time"] += 1
                    continue
                self.sim_time_s, self._clock_wall_s = t, wall_s
            if server:
                if self._clock_wall_s is None:
                    self._clock_wall_s = wall_s
                ahead = t - self.sim_time_s
                if ahead > self.MAX_CLOCK_RATE * (wall_s - self._clock_wall_s) + self.CLOCK_SLACK_S:
                    c["implausible_time"] += 1
                    continue
                if ahead > 0.0:
                    self.sim_time_s, self._clock_wall_s = t, wall_s
            name = m.name if isinstance(m.name, str) else m.name.decode(errors="replace")
            self.rows.append((t, src, name.rstrip("\x00"), m.x, m.y, m.z))
            c["rows"] += 1


class MonitorLogger(threading.Thread):
    """The logger: everything on the monitoring bus (the agents' published estimates, the
    server's health) into memory (a :class:`BusRecorder`), written to ``monitor.npz``."""

    def __init__(self, port: int = wiring.MONITOR_PORT):
        super().__init__(daemon=True)
        self.sock = bus_socket(port)
        self.sock.settimeout(0.2)
        self.recorder = BusRecorder()
        self._halt = threading.Event()

    @property
    def rows(self) -> list:
        return self.recorder.rows

    @property
    def sim_time_s(self) -> float:
        return self.recorder.sim_time_s

    def run(self) -> None:
        while not self._halt.is_set():
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            self.recorder.handle(data, time.monotonic())

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=2.0)
        self.sock.close()

    def save(self, path: Path) -> None:
        if not self.rows:
            return
        t, sysid, name, x, y, z = zip(*self.rows, strict=True)
        arrays = {"t_s": np.array(t), "sysid": np.array(sysid), "name": np.array(name), "xyz": np.stack([x, y, z], -1)}
        write_atomic(path, lambda f: np.savez_compressed(f, **arrays))  # whole or not at all (OutputWriteError)
