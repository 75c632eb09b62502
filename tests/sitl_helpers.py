"""Helpers for the autopilot tests: free loopback ports, a raw pymavlink client, a lockstep
simulation (fast, deterministic) and a real-time SITL runner thread (for MAVSDK).

Everything talks real UDP on 127.0.0.1 only.
"""

from __future__ import annotations

import inspect
import math
import os
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.autopilot import (
    GCS_LOCAL_BASE,
    OFFBOARD_LOCAL_BASE,
    EmbeddedAutopilot,
    offboard_remote_port,
)
from sim_bridge.payload_imu import PayloadImuNode
from sim_bridge.vehicles import GRAVITY_M_S2, PointVehicle

HOST = "127.0.0.1"
MASS_KG = 1.5
THRUST_TO_WEIGHT = 2.0
MAX_TILT_DEG = 50.0


# ----------------------------------------------------------------------------- processes
def _ancestors() -> set[int]:
    """This process and its parents (the test runner itself)."""
    pids, pid = set(), os.getpid()
    while pid > 1 and pid not in pids:
        pids.add(pid)
        try:
            pid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            break
    return pids


def processes_naming(path: Path) -> list[str]:
    """Every process (but this test process and its parents) whose command line names ``path``: a run's
    children left behind. (Not "every process but those naming pytest": a tmp_path names pytest too.)"""
    mine = _ancestors()
    alive = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) in mine:
            continue
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if str(path) in cmd:
            alive.append(f"{pid}: {cmd}")
    return alive


def start_run(scenario: str, overrides: list[str], duration_s: float, out: Path, *extra: str):
    """``towline run SCENARIO --set ... --duration D --out OUT EXTRA...`` as a real child process
    (standard ports), its output captured."""
    import subprocess
    import sys

    sets = [a for o in overrides for a in ("--set", o)]
    return subprocess.Popen(
        [sys.executable, "-m", "mission.cli", "run", scenario, *sets, "--duration", str(duration_s),
         "--out", str(out), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip


def stop_run(proc, timeout_s: float = 60.0) -> None:
    """End a ``towline run`` child a test is done with (or gave up on): SIGTERM, as Ctrl-C, so the launcher
    tears its own children down (a SIGKILL would leave its server and agents running on the standard
    ports, breaking every later test); SIGKILL only if it does not stop."""
    import subprocess

    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()


def wait_for_mission(proc, out: Path, timeout_s: float = 150.0) -> dict:
    """The run's mission.json once the launcher has written it (the run is still going)."""
    import json

    deadline = time.monotonic() + timeout_s
    while not (out / "mission.json").exists():
        assert proc.poll() is None and time.monotonic() < deadline, "the run did not start its mission"
        time.sleep(0.2)
    return json.loads((out / "mission.json").read_text())


# How fast the agents' 100 Hz loop runs is a speed figure of the host, measured by benchmarks/agent_scaling.py
# (and `towline run`'s summary), not by tests: a CI host's stall once gave 87 Hz p50 in the clean 6-agent run
# (server step lag p99 55 ms) where an idle host gives 100. The tests check that the loop ran at its own rate
# and not at the 50 Hz of the poses it waits for, and that it never bursts (late ticks are skipped).
POSE_RATE_HZ = inspect.signature(PayloadImuNode).parameters["odom_rate_hz"].default  # the server's ODOMETRY rate


def assert_setpoint_loop_ran(sitl: dict, loop_hz: float = 100.0) -> None:
    p50 = sitl["setpoint_rate_hz_p50"]
    assert 1.2 * POSE_RATE_HZ <= p50 <= loop_hz + 2.0, p50  # +2: a 1 s window's edges can hold 101 ticks


def agent_pids(out: Path) -> dict[int, int]:
    """UAV index -> pid of the agent processes of the run writing into ``out``."""
    pids = {}
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            args = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if "agent" in args and "--uav" in args and any(str(out) in a for a in args):
            pids[int(args[args.index("--uav") + 1])] = int(pid)
    return pids


# ----------------------------------------------------------------------------- ports
def udp_port_free(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((HOST, port))
        return True
    except OSError:
        return False
    finally:
        s.close()


_HANDED_OUT: set[int] = set()  # every port free_udp_port gave this process


def free_udp_port() -> int:
    """A port the kernel says is free now (tiny race until the caller binds it), never one this process was given
    before: the kernel hands a just-closed ephemeral port out again, so ``src, dst = free_udp_port(),
    free_udp_port()`` could be one port twice (seen: a payload node sending its stream to its own source port)."""
    while True:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((HOST, 0))
        port = s.getsockname()[1]
        s.close()
        if port not in _HANDED_OUT:
            _HANDED_OUT.add(port)
            return port


def find_free_instances(count: int = 1, start: int = 20, stop: int = 200) -> int:
    """First instance index i such that i..i+count-1 have their local offboard, local GCS and
    remote offboard ports free (standard Towline wiring)."""
    for i in range(start, stop - count + 1):
        ports = []
        for k in range(i, i + count):
            ports += [OFFBOARD_LOCAL_BASE + k, GCS_LOCAL_BASE + k, offboard_remote_port(k)]
        if all(udp_port_free(p) for p in ports):
            return i
    raise RuntimeError("no free autopilot instance ports")


def free_port_bases(count: int, start: int = 30000, stop: int = 60000) -> dict[str, int]:
    """Constructor port bases (``EmbeddedAutopilot`` kwargs) putting instances 0..count-1
    (sysids 1..count) on free non-standard ports, so tests never touch 14540-14599/18570+.  Three blocks of
    ``max(10, count)`` ports; the high remote base equals the low one, so instance 10 and above continue it."""
    if not 0 < count <= 100:
        raise ValueError("count must be 1..100")
    w = max(10, count)
    for b in range(start, stop, 3 * w + 10):
        ports = [b + j * w + k for j in range(3) for k in range(count)]
        if all(udp_port_free(p) for p in ports):
            return {
                "offboard_local_base": b,
                "offboard_remote_base": b + w,
                "offboard_remote_base_high": b + w,
                "gcs_local_base": b + 2 * w,
            }
    raise RuntimeError("no free port block")


def free_run_ports(count: int = 3) -> dict[str, int]:
    """A whole run's port plan on free loopback ports (``mission.run.RunPorts`` fields, ``towline run
    --ports``) for up to ``count`` vehicles."""
    b = free_port_bases(count)
    return {
        "payload_stream": free_udp_port(), "monitor": free_udp_port(), "command": free_udp_port(),
        "gcs": free_udp_port(), "offboard_local_base": b["offboard_local_base"],
        "offboard_remote_base": b["offboard_remote_base"], "offboard_remote_high_base": b["offboard_remote_base_high"],
        "gcs_local_base": b["gcs_local_base"],
    }  # fmt: skip


# ----------------------------------------------------------------------------- client
class MavClient:
    """A pymavlink endpoint on its own UDP socket (sysid 245, compid 190 like a GCS/MAVSDK)."""

    def __init__(
        self, bind_port: int = 0, dest: tuple[str, int] | None = None, sysid: int = 245, compid: int = 190
    ) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # room for a burst between two pumps: the default (212,992 bytes) holds 256 small datagrams (832 bytes of
        # kernel accounting each), and four parameter lists sent in one step are 4 x 68 (the kernel caps the ask
        # at twice net.core.rmem_max)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.setblocking(False)
        self.sock.bind((HOST, bind_port))
        self.port = self.sock.getsockname()[1]
        self.dest = dest
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.inbox: deque = deque(maxlen=20000)
        self.senders: set[tuple[str, int]] = set()

    def close(self) -> None:
        self.sock.close()

    def send(self, msg, dest: tuple[str, int] | None = None) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.sock.sendto(buf, dest or self.dest)

    def send_raw(self, data: bytes, dest: tuple[str, int] | None = None) -> None:
        self.sock.sendto(data, dest or self.dest)

    def pump(self) -> int:
        n = 0
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except BlockingIOError:
                return n
            self.senders.add(addr)
            for m in self.mav.parse_buffer(data) or ():
                if m.get_type() != "BAD_DATA":
                    self.inbox.append(m)
                    n += 1

    def take(self, mtype: str, pred: Callable | None = None) -> list:
        """Remove and return the inbox messages of a type (matching pred)."""
        out, keep = [], deque(maxlen=self.inbox.maxlen)
        for m in self.inbox:
            (out if m.get_type() == mtype and (pred is None or pred(m)) else keep).append(m)
        self.inbox = keep
        return out

    def command_long(self, target_sys: int, cmd: int, *params: float, target_comp: int = 1) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(mavlink.MAVLink_command_long_message(target_sys, target_comp, cmd, 0, *p))


# ----------------------------------------------------------------------------- lockstep sim
def make_vehicle(start_ned=(0.0, 0.0, 0.0), mass_kg: float = MASS_KG) -> PointVehicle:
    return PointVehicle(
        mass_kg, THRUST_TO_WEIGHT * mass_kg * GRAVITY_M_S2, math.radians(MAX_TILT_DEG), np.array(start_ned, dtype=float)
    )


def make_autopilot(instance: int, vehicle: PointVehicle, **kw) -> EmbeddedAutopilot:
    kw.setdefault("max_tilt_rad", vehicle.max_tilt_rad)
    kw.setdefault("start_ned_m", vehicle.position_m.copy())
    return EmbeddedAutopilot(instance, mass_kg=vehicle.mass_kg, max_thrust_N=vehicle.max_thrust_N, **kw)


class LockstepSim:
    """Autopilots + point vehicles stepped as fast as possible (sim time, no wall clock);
    clients are drained every few steps so their socket buffers never overflow."""

    def __init__(self, pairs: list[tuple[EmbeddedAutopilot, PointVehicle]], dt_s: float = 0.001) -> None:
        self.pairs = pairs
        self.dt = dt_s
        self.t = 0.0
        self.clients: list[MavClient] = []
        self.last_cmd = [None] * len(pairs)

    @property
    def ap(self) -> EmbeddedAutopilot:
        return self.pairs[0][0]

    @property
    def vehicle(self) -> PointVehicle:
        return self.pairs[0][1]

    def step(self) -> None:
        for k, (ap, veh) in enumerate(self.pairs):
            ap.poll(self.t)
            cmd = ap.update(self.t, veh.state())
            self.last_cmd[k] = cmd
            veh.step(self.dt, cmd, np.zeros(3))
        self.t += self.dt
        for ap, veh in self.pairs:
            ap.send_telemetry(self.t, veh.state())

    def advance(self, seconds: float) -> None:
        n = int(round(seconds / self.dt))
        for i in range(n):
            self.step()
            if i % 5 == 4:
                for c in self.clients:
                    c.pump()
        for c in self.clients:
            c.pump()

    def wait_for(self, client: MavClient, mtype: str, pred: Callable | None = None, timeout_s: float = 2.0):
        """Advance until ``client`` has a message of the type (and pred); returns it (None on timeout)."""
        t_end = self.t + timeout_s
        while self.t < t_end:
            got = client.take(mtype, pred)
            if got:
                return got[-1]
            self.advance(0.005)
        got = client.take(mtype, pred)
        return got[-1] if got else None

    def close(self) -> None:
        for ap, _ in self.pairs:
            ap.close()
        for c in self.clients:
            c.close()


# ----------------------------------------------------------------------------- real-time runner
class SitlRunner:
    """A background thread stepping one PointVehicle (starting on the ground) and its
    EmbeddedAutopilot in real time: physics at ``dt_s`` (1 kHz), paced to the wall clock,
    polling and streaming every step; the autopilot runs its controller at its own rate."""

    def __init__(
        self, instance: int, *, gcs_port: int, start_ned=(0.0, 0.0, 0.0), dt_s: float = 0.001, **autopilot_kw
    ) -> None:
        self.vehicle = make_vehicle(start_ned)
        self.autopilot = make_autopilot(instance, self.vehicle, gcs_remote_port=gcs_port, **autopilot_kw)
        self.dt = dt_s
        self.t = 0.0
        self.lock = threading.Lock()
        self.max_lag_s = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"sitl-{instance}", daemon=True)
        self._t0 = 0.0
        # (sim t, nav_state, measured offboard-link setpoint rate Hz), every 0.25 s
        self.history: list[tuple[float, str, float]] = []

    def start(self) -> SitlRunner:
        self._t0 = time.perf_counter()
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.autopilot.close()

    def __enter__(self) -> SitlRunner:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def sim_time_of_wall(self, wall_perf_s: float) -> float:
        """Sim time corresponding to a ``time.perf_counter()`` reading (sim time tracks the wall)."""
        return wall_perf_s - self._t0

    def snapshot(self):
        with self.lock:
            return self.t, self.vehicle.state(), self.autopilot.stats()

    def _run(self) -> None:
        ap, veh, dt = self.autopilot, self.vehicle, self.dt
        zero = np.zeros(3)
        next_sample = 0.0
        while not self._stop.is_set():
            now = time.perf_counter() - self._t0
            steps = 0
            while self.t + dt <= now and steps < 200:
                with self.lock:
                    ap.poll(self.t)
                    veh.step(dt, ap.update(self.t, veh.state()), zero)
                    self.t += dt
                    ap.send_telemetry(self.t, veh.state())
                    if self.t >= next_sample:
                        next_sample += 0.25
                        self.history.append((self.t, ap.nav_state, ap.setpoint_rate_hz("offboard")))
                steps += 1
            self.max_lag_s = max(self.max_lag_s, now - self.t)
            time.sleep(0.0005)


def small_server(out, duration_s, realtime: bool = False):
    """A SimServer of ch5_three_leaders (elastic cables, leaning outward) on free loopback ports, statistics every
    0.5 s: the small server the truth-log and pacing tests run in this process."""
    from mission.catalog import load_scenario
    from sim_bridge.server import SimServer
    from sim_bridge.server_options import ServerOptions
    from towline.keys import generate_key

    sc = load_scenario("ch5_three_leaders", ["cables.model=elastic", "cables.lean=outward"])
    b = free_port_bases(3, start=47200)
    opts = ServerOptions(
        key=generate_key(), out_dir=out, duration_s=duration_s, realtime=realtime, stats_interval_s=0.5,
        payload_stream_dest=("127.0.0.1", free_udp_port()), monitor_dest=("127.0.0.1", free_udp_port()),
        gcs_port=free_udp_port(), offboard_local_base=b["offboard_local_base"],
        offboard_remote_base=b["offboard_remote_base"], offboard_remote_high_base=b["offboard_remote_base_high"],
        gcs_local_base=b["gcs_local_base"],
    )  # fmt: skip
    return SimServer(sc, opts)
