"""What every phase of the agent process flies with (``AgentContext``), its pacing (``Ticker``) and its
sender on the monitoring bus (``MonitorTx``)."""

from __future__ import annotations

import asyncio
import logging
import socket
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from agents.process.options import AgentOptions, AgentStats
from towline.exit_reason import ExitReason
from towline.wiring import ONBOARD_COMPID

if TYPE_CHECKING:  # annotations only: the launcher reads the phases' constants without the laws and MAVSDK
    from agents.command_link import CommandReceiver
    from agents.estimation import PayloadEstimator
    from agents.payload_stream import PayloadStreamReceiver
    from agents.process.vehicle import VehicleLink
    from agents.uav_law import AgentLaw, WinchAgentLaw
    from towline.scenario import Scenario

log = logging.getLogger(__name__)


class Ticker:
    """A fixed-rate loop on the wall clock (``time.monotonic``), period ``dt_s``: a loop running late skips
    ticks instead of bursting."""

    def __init__(self, dt_s: float):
        self.dt_s = dt_s
        self.next_s = time.monotonic()

    def advance(self) -> None:
        """The next tick's due time."""
        self.next_s += self.dt_s
        if time.monotonic() - self.next_s > self.dt_s:  # running late: skip ticks instead of bursting
            self.next_s = time.monotonic()

    async def sleep(self) -> None:
        """Until the current tick is due."""
        await asyncio.sleep(max(0.0, self.next_s - time.monotonic()))

    async def tick(self) -> None:
        self.advance()
        await self.sleep()


class MonitorTx:
    """This agent's estimate on the monitoring bus (DEBUG_VECT ``est_mrp``, ``est_pos``)."""

    def __init__(self, sysid: int, dest):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        self.sock.setblocking(False)
        self.dest = dest
        outer = self

        class _W:
            def write(self, data):
                try:
                    outer.sock.sendto(data, outer.dest)
                except OSError:
                    pass

        self.mav = mavlink2.MAVLink(_W(), srcSystem=sysid, srcComponent=ONBOARD_COMPID)

    def status(self, text: str, repeat: int = 3) -> None:
        """A STATUSTEXT (severity CRITICAL, at most 50 characters) on the bus, ``repeat`` times: an event the
        monitor must not miss on a lossy radio (it keeps one line per agent and text)."""
        data = text.encode()[:50]
        for _ in range(repeat):
            self.mav.statustext_send(mavlink2.MAV_SEVERITY_CRITICAL, data)

    def send(self, t_s: float, e: np.ndarray) -> None:
        us = int(t_s * 1e6)
        self.mav.debug_vect_send(b"est_mrp", us, float(e[0]), float(e[1]), float(e[2]))
        self.mav.debug_vect_send(b"est_pos", us, float(e[3]), float(e[4]), float(e[5]))

    def close(self) -> None:
        self.sock.close()


@dataclass
class AgentContext:
    """One agent process: its scenario and options (``opts.max_thrust_N`` and ``max_tilt_deg`` resolved), its
    laws, its links (vehicle, payload stream, monitoring bus, a leader's command link) and what it reports."""

    sc: Scenario
    opts: AgentOptions
    law: AgentLaw | WinchAgentLaw
    vehicle: VehicleLink
    rx: PayloadStreamReceiver
    est: PayloadEstimator
    monitor: MonitorTx
    stats: AgentStats
    dt_s: float  # the control period
    command: CommandReceiver | None = None
    last_accel: np.ndarray | None = None  # the last acceleration setpoint sent (m/s^2 NED; None: none yet)

    @property
    def uav(self) -> int:
        return self.opts.uav

    @property
    def g_m_s2(self) -> float:
        return self.sc.payload.gravity_m_s2

    @property
    def mass_kg(self) -> float:
        return self.law.mass_kg

    @property
    def max_thrust_accel(self) -> float:
        """The most thrust per kg of vehicle, m/s^2 (the setpoints' limit)."""
        return self.opts.max_thrust_N / self.law.mass_kg

    def end(self, reason: ExitReason, detail: str | None = None, sep: str = ": ") -> ExitReason:
        """The process ends for ``reason``: its text (``ExitReason.text``) goes into the statistics."""
        return self.end_text(reason, reason.text(detail, sep))

    def end_text(self, reason: ExitReason, text: str) -> ExitReason:
        """``end`` with the reason's whole ``text`` already written."""
        self.stats.exit_reason = text
        return reason

    def pilot_took_over(self) -> ExitReason | None:
        """None while the agent flies its vehicle; once someone else switched the vehicle's mode (``VehicleLink``
        watches it: ``agents.process.failsafe.PilotWatch``), the vehicle released, the takeover on the monitoring
        bus and in the statistics (``stats.takeover``), and the exit: "pilot took over", or "autopilot failsafe"
        when the autopilot's own failsafe switched it."""
        v = self.vehicle
        if not v.taken_over:
            return None
        v.release()
        w = v.pilot
        reason = ExitReason.AUTOPILOT_FAILSAFE if w.by_autopilot else ExitReason.PILOT_TOOK_OVER
        self.stats.takeover = {"from_mode": w.expected, "to_mode": w.taken, "by": "autopilot" if w.by_autopilot
                               else "pilot", "report": v.takeover_report, "seen_wall_s": w.taken_s,
                               "exit_wall_s": time.monotonic(),
                               "last_setpoint_wall_s": v.last_setpoint_s}  # fmt: skip
        self.monitor.status(f"uav {self.uav}: {reason.value} ({w.taken})")
        return self.fail(reason, f"the vehicle left {w.expected} for {w.taken}")

    def fail(self, reason: ExitReason, detail: str | None = None, sep: str = ": ") -> ExitReason:
        """A phase failed for ``reason``: logged and in the statistics; the vehicle is handed to hold at exit."""
        return self.fail_text(reason, reason.text(detail, sep))

    def fail_text(self, reason: ExitReason, text: str) -> ExitReason:
        """``fail`` with the reason's whole ``text`` (``ExitReason.text``) already written."""
        log.error("uav %d: %s", self.uav, text)
        return self.end_text(reason, text)
