"""``towline monitor``: a live terminal ground-station view.

Two sources, both optional:
- the monitoring bus (``127.255.255.255:14651``, shared: any number of listeners) — the
  server's payload truth and reference, every vehicle's position, the server's health
  (real-time factor, step lag), and each agent's published estimate (DEBUG_VECT
  ``est_mrp``/``est_pos`` from sysid = its vehicle's): the followers' disagreement;
- a MAVLink GCS connection (``--connect udpin:0.0.0.0:14550``, as QGroundControl or MAVProxy
  would take it; single consumer) — per vehicle: mode, armed, position, link health —
  which also works on any PX4 fleet.

The view is recomputed from the latest samples twice a second.  ``MonitorState.feed`` is
pure bookkeeping on decoded messages; rendering is a plain function of it.

Both sources are unsigned (MAVSDK cannot sign; the bus is informational), so what arrives is
checked, not trusted: a datagram that is not whole MAVLink frames is ``bad_datagrams``; a value
that is not finite is ``nonfinite``; an estimate not from an agent (compid 191 and a vehicle
sysid) or server data not from the server (sysid 250, compid 1) is ``unexpected_source``.  Each
is dropped and counted once, and nothing that arrives raises.
"""

from __future__ import annotations

import math
import socket
import sys
import time
from dataclasses import dataclass, field

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from agents.payload_stream import broadcast_receiver_socket
from sim_bridge.autopilot import decode_px4_custom_mode
from towline.attitude import mrp_to_dcm, rotation_angle_rad
from towline.mavlink_signing import decode_datagram
from towline.wiring import AUTOPILOT_COMPID, ONBOARD_COMPID, SERVER_SYSID

PX4_MODES = {
    (1, 0): "MANUAL", (2, 0): "ALTCTL", (3, 0): "POSCTL", (4, 1): "READY", (4, 2): "TAKEOFF", (4, 3): "HOLD",
    (4, 4): "MISSION", (4, 5): "RTL", (4, 6): "LAND", (6, 0): "OFFBOARD",
}  # fmt: skip


def _finite(*xs) -> bool:
    return all(math.isfinite(x) for x in xs)


def _name(msg) -> str:
    raw = msg.name if isinstance(msg.name, str) else msg.name.decode(errors="replace")
    return raw.rstrip("\x00")


def _text(msg) -> str:
    raw = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
    return raw.rstrip("\x00")


@dataclass
class VehicleView:
    sysid: int
    mode: str = "?"
    armed: bool = False
    last_heartbeat_s: float = 0.0
    position_m: np.ndarray | None = None  # shared NED (bus) or local NED (GCS link)
    heartbeats: int = 0


@dataclass
class MonitorState:
    vehicles: dict[int, VehicleView] = field(default_factory=dict)
    payload: dict[str, np.ndarray] = field(default_factory=dict)
    health: dict[str, float] = field(default_factory=dict)
    estimates: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)
    events: list[tuple[int, str]] = field(default_factory=list)  # agents' STATUSTEXT (sysid, text), once each
    bad_datagrams: int = 0
    nonfinite: int = 0
    unexpected_source: int = 0

    def vehicle(self, sysid: int) -> VehicleView:
        return self.vehicles.setdefault(sysid, VehicleView(sysid))

    def feed_datagram(self, parser, data: bytes, now_s: float) -> int:
        """Decode one datagram (``parser``: a pymavlink MAVLink with robust_parsing) and feed every
        message in it; a datagram with anything else in it counts once in ``bad_datagrams``.
        Returns the number of messages fed."""
        msgs, problems = decode_datagram(parser, data)
        if problems:
            self.bad_datagrams += 1
        for m in msgs:
            self.feed(m, now_s)
        return len(msgs)

    def feed(self, msg, now_s: float) -> None:
        t = msg.get_type()
        src = msg.get_srcSystem()
        if t in ("DEBUG_VECT", "LOCAL_POSITION_NED", "NAMED_VALUE_FLOAT"):
            vals = (msg.value,) if t == "NAMED_VALUE_FLOAT" else (msg.x, msg.y, msg.z)
            if not _finite(*vals):
                self.nonfinite += 1
                return
        if (
            t == "HEARTBEAT"
            and msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID
            and msg.get_srcComponent() == AUTOPILOT_COMPID
        ):
            v = self.vehicle(src)
            main, sub = decode_px4_custom_mode(msg.custom_mode)
            v.mode = PX4_MODES.get((main, sub if main == 4 else 0), f"{main}/{sub}")
            v.armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
            v.last_heartbeat_s = now_s
            v.heartbeats += 1
        elif t == "LOCAL_POSITION_NED" and src != SERVER_SYSID:
            v = self.vehicle(src)
            if v.position_m is None:  # the bus' shared-frame position wins when present
                v.position_m = np.array([msg.x, msg.y, msg.z])
        elif t == "DEBUG_VECT":
            name = _name(msg)
            vec = np.array([msg.x, msg.y, msg.z])
            comp = msg.get_srcComponent()
            if src == SERVER_SYSID and comp == AUTOPILOT_COMPID:
                if name in ("pl_pos", "pl_mrp", "ref_pos", "ref_mrp"):
                    self.payload[name] = vec
                elif len(name) == 7 and name[0] == "v" and name[1:3].isdigit() and name[3:] == "_pos":
                    self.vehicle(int(name[1:3]) + 1).position_m = vec  # v{i:02d}_pos (sim_bridge.monitor_bus)
                else:
                    self.unexpected_source += 1
            elif comp == ONBOARD_COMPID and 1 <= src < SERVER_SYSID and name in ("est_mrp", "est_pos"):
                self.estimates.setdefault(src, {})[name] = vec
            else:
                self.unexpected_source += 1
        elif t == "STATUSTEXT":
            text = _text(msg)
            if msg.get_srcComponent() != ONBOARD_COMPID or not 1 <= src < SERVER_SYSID:
                self.unexpected_source += 1
            elif (src, text) not in self.events:  # agents repeat an event (a lossy radio): one line each
                self.events.append((src, text))
        elif t == "NAMED_VALUE_FLOAT":
            if src == SERVER_SYSID and msg.get_srcComponent() == AUTOPILOT_COMPID:
                self.health[_name(msg)] = float(msg.value)
            else:
                self.unexpected_source += 1

    def disagreement(self) -> float | None:
        """max_i || e_i - mean_j e_j || over the agents that published both parts (the
        followers; a leader publishes its true error, which takes part as the thesis' mean does not,
        so it is included only when nothing else is available)."""
        rows = [np.concatenate([e["est_mrp"], e["est_pos"]]) for e in self.estimates.values() if len(e) == 2]
        if len(rows) < 2:
            return None
        E = np.array(rows)
        return float(np.linalg.norm(E - E.mean(axis=0), axis=1).max())


def render(state: MonitorState, now_s: float) -> str:
    lines = []
    h = state.health
    if h:
        lines.append(f"server: real-time factor {h.get('rtf', float('nan')):.3f}, step lag p99 "
                     f"{h.get('lag_ms', float('nan')):.2f} ms")  # fmt: skip
    p = state.payload
    if "pl_pos" in p:
        line = f"payload: position {np.round(p['pl_pos'], 2)} m"
        if "pl_mrp" in p:
            line += f", attitude {np.degrees(rotation_angle_rad(mrp_to_dcm(p['pl_mrp']))):.1f} deg"
        lines.append(line)
    d = state.disagreement()
    if d is not None:
        lines.append(f"agents publishing estimates: {len(state.estimates)}, disagreement {d:.4f}")
    lines.append(f"{'sysid':>5s} {'mode':>9s} {'armed':>5s} {'link':>6s} {'north':>8s} {'east':>8s} {'down':>8s}")
    for sysid in sorted(state.vehicles):
        v = state.vehicles[sysid]
        age = now_s - v.last_heartbeat_s if v.heartbeats else float("inf")
        link = "ok" if age < 3.0 else ("lost" if v.heartbeats else "-")  # MAVSDK's 3 s rule
        pos = v.position_m if v.position_m is not None else np.full(3, np.nan)
        lines.append(f"{sysid:5d} {v.mode:>9s} {('yes' if v.armed else 'no'):>5s} {link:>6s} "
                     f"{pos[0]:8.2f} {pos[1]:8.2f} {pos[2]:8.2f}")  # fmt: skip
    lines.extend(f"sysid {sysid}: {text}" for sysid, text in state.events[-5:])
    dropped = {"malformed datagrams": state.bad_datagrams, "non-finite values": state.nonfinite,
               "from unexpected sources": state.unexpected_source}  # fmt: skip
    if any(dropped.values()):
        lines.append("dropped: " + ", ".join(f"{n} {what}" for what, n in dropped.items() if n))
    return "\n".join(lines)


def bus_socket(port: int, addr: str = "0.0.0.0") -> socket.socket:
    """A non-blocking listener on the monitoring bus that shares the port with every other one; ``addr`` a
    multicast group: joined (``agents.payload_stream.broadcast_receiver_socket``, the agents' own)."""
    return broadcast_receiver_socket(port, addr)


def run_monitor(connect: str | None, bus_port: int | None, duration_s: float | None, refresh_s: float = 0.5,
                bus_addr: str = "0.0.0.0") -> str:  # fmt: skip
    state = MonitorState()
    bus = bus_socket(bus_port, bus_addr) if bus_port else None
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    gcs = mavutil.mavlink_connection(connect, source_system=255) if connect else None
    t0 = time.monotonic()
    next_draw = t0
    text = ""
    interactive = sys.stdout.isatty()
    try:
        while duration_s is None or time.monotonic() - t0 < duration_s:
            now = time.monotonic()
            got = False
            if bus is not None:
                while True:
                    try:
                        data = bus.recv(65536)
                    except BlockingIOError:
                        break
                    got = True
                    state.feed_datagram(parser, data, now)
            if gcs is not None:
                while (m := gcs.recv_match(blocking=False)) is not None:
                    got = True
                    if m.get_type() != "BAD_DATA":
                        state.feed(m, now)
                    else:
                        state.bad_datagrams += 1
            if now >= next_draw:
                text = render(state, now)
                if interactive:
                    print("\x1b[2J\x1b[H" + text, flush=True)
                next_draw = now + refresh_s
            if not got:
                time.sleep(0.01)
    except KeyboardInterrupt:
        pass
    finally:
        if bus is not None:
            bus.close()
        if gcs is not None:
            gcs.close()
    text = render(state, time.monotonic())
    if not interactive:
        print(text)
    return text
