"""The agent process's settings (``AgentOptions``: what ``towline agent`` passes) and what it reports
(``AgentStats``: ``agents/uav_NN.json``), and the mission window the launcher writes (``mission.json``)."""

from __future__ import annotations

import gc
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from towline.faults import FaultSpec
from towline.mission_window import read_mission_window
from towline.wiring import BROADCAST_ADDR, COMMAND_PORT, MONITOR_PORT, PAYLOAD_STREAM_PORT

CPU_PARTS = ("receive", "estimate", "laws", "setpoint", "monitor")  # the control loop's parts (AgentStats.cpu_s)
# the parts are timed on every CPU_SAMPLE_EVERY-th tick and weighted by it: a thread CPU clock read is a system
# call, and six a tick were ~5 % of the loop's own CPU (py-spy, holding the GIL)
CPU_SAMPLE_EVERY = 10


@dataclass
class AgentOptions:
    uav: int
    vehicle_url: str | None = None  # default udpin://0.0.0.0:<towline.wiring.vehicle_port(uav)>
    stream_port: int = PAYLOAD_STREAM_PORT
    stream_bind: str = "0.0.0.0"  # the payload stream's bind address, or a multicast group to join
    key: bytes | None = None
    mission_start_s: float = 3.0
    mission_end_s: float | None = None
    stream_timeout_s: float = 0.5
    stream_resume_s: float = 0.3  # after a stream loss: healthy this long before leaving hold
    max_thrust_N: float | None = None  # default: the scenario's vehicles.max_thrust_N
    max_tilt_deg: float | None = None  # default: the scenario's vehicles.max_tilt_deg
    geofence_m: float = 30.0
    monitor_dest: tuple[str, int] = (BROADCAST_ADDR, MONITOR_PORT)
    stats_path: Path | None = None
    connect_timeout_s: float = 60.0
    mission_file: Path | None = None  # by towline run: {"mission_start_s", "mission_end_s"[, "lift_start_s"]}
    lift_start_s: float | None = None  # ground start: the lift schedule's start on the stream clock
    command_key: bytes | None = None  # leaders: the GCS command link's key (towline.commands); None: no link
    command_port: int = COMMAND_PORT
    command_bind: str = "0.0.0.0"  # the command link's bind address, or a multicast group to join
    ready_file: Path | None = None  # touched once connected with a valid stream (ground: preflight passed)
    preflight_timeout_s: float = 20.0  # ground start: wall seconds for the vehicle and the payload stream
    payload_fault: FaultSpec | None = None  # issue 7: --fault, network faults on the received payload stream
    # the shared-frame NED of the vehicle's LOCAL_NED origin (towline run: the server's spawn point, exact); None:
    # from GPS_GLOBAL_ORIGIN, whose degE7 latitude/longitude are ~1.1 cm / ~0.7 cm steps (see local_origin)
    local_origin_m: tuple[float, float, float] | None = None
    # the preflight's PX4 parameter check (agents.process.params): "check" (refuse a wrong one), "set", "off"
    params: str = "off"
    required_params: dict | None = None  # name -> (value, MAV_PARAM_TYPE): towline agent's law_params


@dataclass
class AgentStats:
    setpoints: int = 0
    setpoint_times: list = field(default_factory=list)
    latencies_ms: list = field(default_factory=list)
    holds: list = field(default_factory=list)
    stream_rates_hz: list = field(default_factory=list)  # HIGHRES_IMU arrival rate, sampled once a second
    exit_reason: str = ""
    reference_changes: list = field(default_factory=list)  # accepted live changes (stream clock)
    command_link: dict | None = None  # the command receiver's counters (leaders with a link)
    # CPU seconds of the control loop's parts (thread CPU time) and of the whole process, over the mission
    cpu_s: dict = field(default_factory=lambda: dict.fromkeys(CPU_PARTS, 0.0))
    mission_cpu0: tuple | None = None  # (wall, process CPU) at the mission start
    mission_cpu1: tuple | None = None  # ... at the last timed tick (CPU_SAMPLE_EVERY)
    ground: dict | None = None  # ground start: preflight, arming and the lift (agents.process.ground)
    origin: dict | None = None  # where the vehicle's local frame sits in the shared one, and how it was found
    liveness: dict | None = None  # leaders: the tone they send (agents.liveness)
    watch: object | None = None  # followers: their LivenessDetector (its statistics: what they heard)
    landing: dict | None = None  # scenario.finish = "land": the plan and the touchdown (agents.process.landing)
    preflight: dict | None = None  # what the preflight checked before any phase (agents.process.params)
    takeover: dict | None = None  # someone else took the vehicle: modes and wall times (AgentContext.pilot_took_over)

    def charge(self, part: str, t0: float | None) -> float | None:
        """Add the thread CPU time since ``t0`` to ``part``, weighted by ``CPU_SAMPLE_EVERY`` (a tick that is
        not timed passes None: nothing is read); returns the new mark."""
        if t0 is None:
            return None
        t = time.thread_time()
        self.cpu_s[part] += (t - t0) * CPU_SAMPLE_EVERY
        return t

    def cpu_summary(self) -> dict | None:
        if self.mission_cpu0 is None or self.mission_cpu1 is None or self.mission_cpu1[0] <= self.mission_cpu0[0]:
            return None
        wall = self.mission_cpu1[0] - self.mission_cpu0[0]
        return {
            "process_percent": 100.0 * (self.mission_cpu1[1] - self.mission_cpu0[1]) / wall,
            "loop_percent": {k: 100.0 * v / wall for k, v in self.cpu_s.items()},
            # the cyclic collector's runs per generation over the process's life (a full one walks every object:
            # ~85 ms with MAVSDK, numpy and numba loaded)
            "gc_collections": [d["collections"] for d in gc.get_stats()],
        }

    def summary(self, rx_counters: dict) -> dict:
        t = np.array(self.setpoint_times)
        rates = 1.0 / np.diff(t) if t.size > 2 else np.array([0.0])
        # the rate over 1 s windows: robust to a single late tick
        windows = []
        if t.size > 2:
            for start in np.arange(t[0], t[-1] - 1.0, 1.0):
                windows.append(np.sum((t >= start) & (t < start + 1.0)))
        lat = np.array(self.latencies_ms) if self.latencies_ms else np.zeros(1)
        return {
            "setpoints": self.setpoints,
            "setpoint_rate_hz_p50": float(np.median(windows)) if windows else float(np.median(rates)),
            "setpoint_rate_hz_min": float(np.min(windows)) if windows else 0.0,
            "loop_latency_ms_p50": float(np.percentile(lat, 50)),
            "loop_latency_ms_p99": float(np.percentile(lat, 99)),
            "payload_stream": rx_counters,
            "holds": self.holds,
            "payload_stream_rate_hz": float(np.median(self.stream_rates_hz)) if self.stream_rates_hz else None,
            "exit_reason": self.exit_reason,
            "reference_changes": self.reference_changes,
            "command_link": self.command_link,
            "cpu": self.cpu_summary(),
            "ground": self.ground,
            "origin": self.origin,
            "liveness": self.watch.stats() if self.watch is not None else self.liveness,
            "landing": self.landing,
            "preflight": self.preflight,
            "takeover": self.takeover,
        }


def take_mission_window(opts: AgentOptions) -> bool:
    """Take the mission window from ``opts.mission_file`` once the launcher wrote it."""
    if opts.mission_file is None:
        return True
    w = read_mission_window(opts.mission_file)
    if w is None:
        return False
    opts.mission_start_s, opts.mission_end_s = w.mission_start_s, w.mission_end_s
    if w.lift_start_s is not None:  # ground starts
        opts.lift_start_s = w.lift_start_s
    return True
