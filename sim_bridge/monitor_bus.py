"""The monitoring bus (DESIGN.md): telemetry broadcast to 127.255.255.255:14651 so the
monitor, the logger and more can listen at once; no agent ever listens to it.

The server publishes as its own MAVLink system (sysid 250, compid 1): a HEARTBEAT
(MAV_TYPE_GCS is wrong for a simulator; MAV_TYPE_GENERIC, autopilot INVALID), the payload
truth and reference as DEBUG_VECT (names ``pl_pos`` NED m, ``pl_mrp``, ``ref_pos``,
``ref_mrp``), every vehicle's position as DEBUG_VECT ``v{i:02d}_pos`` (NED m, shared
origin), and the server's health as NAMED_VALUE_FLOAT (``rtf``, ``lag_ms``)."""

from __future__ import annotations

import socket
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from towline.wiring import BROADCAST_ADDR, MONITOR_PORT, SERVER_SYSID


class _Sink:
    def __init__(self, sock: socket.socket, dest: tuple[str, int], tap: Callable[[bytes], None] | None):
        self.sock, self.dest, self.tap = sock, dest, tap

    def write(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.dest)
        except OSError:
            return  # nobody listening is fine; a full buffer drops telemetry, never the simulation
        if self.tap is not None:
            self.tap(data)


class MonitorPublisher:
    def __init__(
        self,
        dest: tuple[str, int] = (BROADCAST_ADDR, MONITOR_PORT),
        sysid: int = SERVER_SYSID,
        rate_hz: float = 20.0,
        tap: Callable[[bytes], None] | None = None,
    ):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        self.sock.setblocking(False)
        self.mav = mavlink2.MAVLink(_Sink(self.sock, dest, tap), srcSystem=sysid, srcComponent=1)
        self.period_s = 1.0 / rate_hz
        self._next = 0.0
        self._next_hb = 0.0

    def _vect(self, t_s: float, name: str, v) -> None:
        self.mav.debug_vect_send(name.encode()[:10], int(t_s * 1e6), float(v[0]), float(v[1]), float(v[2]))

    def publish(self, t_s: float, payload: dict | None, vehicles: list[np.ndarray], health: dict) -> bool:
        """Send one monitoring frame if it is due; returns whether it sent."""
        if t_s < self._next:
            return False
        self._next = t_s + self.period_s
        if t_s >= self._next_hb:
            self._next_hb = t_s + 1.0
            self.mav.heartbeat_send(mavlink2.MAV_TYPE_GENERIC, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        if payload is not None:
            for key in ("pl_pos", "pl_mrp", "ref_pos", "ref_mrp"):
                if key in payload:
                    self._vect(t_s, key, payload[key])
        for i, p in enumerate(vehicles):
            self._vect(t_s, f"v{i:02d}_pos", p)
        boot_ms = int(t_s * 1e3) & 0xFFFFFFFF
        for key, value in health.items():
            self.mav.named_value_float_send(boot_ms, key.encode()[:10], float(value))
        return True

    def close(self) -> None:
        self.sock.close()
