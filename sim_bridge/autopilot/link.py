"""The autopilot's MAVLink links: PX4's port rule, the UDP sockets and what a poll may take in (``LinkIO``)."""

from __future__ import annotations

import logging
import math
import socket
import time
from collections import deque
from collections.abc import Callable, Mapping

from pymavlink.dialects.v20 import common as mavlink

from towline import wiring
from towline.faults import FaultInjector
from towline.mavlink_signing import decode_datagram

log = logging.getLogger("sim_bridge.autopilot")

Tap = Callable[[bytes], None]

# the port plan's one home is towline.wiring; the autopilot's names for its parts
OFFBOARD_LOCAL_BASE = wiring.OFFBOARD_LOCAL_BASE
OFFBOARD_REMOTE_BASE = wiring.VEHICLE_PORT_BASE
OFFBOARD_REMOTE_BASE_HIGH = (
    wiring.VEHICLE_PORT_HIGH_BASE
)  # Towline: instances >= 10 send to 14700+i (PX4: all to 14549)
GCS_LOCAL_BASE = wiring.GCS_LOCAL_BASE
GCS_REMOTE_PORT = wiring.GCS_PORT
PEER_TIMEOUT_S = 10.0  # an address that talked to a link keeps getting its traffic this long

MAX_PEERS = 8  # per link: a GCS, a MAVSDK script, a logger... each gets every stream, so the count is bounded

MAX_DATAGRAM_BYTES = 1600  # PX4's MavlinkReceiver reads UDP into a 1600-byte buffer; a MAVLink 2 frame is <= 280

POLL_MAX_BYTES = 32768  # per link per poll: ~100x what a 100 Hz setpoint stream and a GCS bring in one

POLL_BUDGET_S = 0.001  # per link per poll: a server step is 1-2 ms, and a few vehicles' polls share each one

COMP_ID = wiring.AUTOPILOT_COMPID  # MAV_COMP_ID_AUTOPILOT1


def offboard_remote_port(
    instance: int, base: int = OFFBOARD_REMOTE_BASE, base_high: int = OFFBOARD_REMOTE_BASE_HIGH
) -> int:
    """The port instance ``i`` sends its offboard link to: its vehicle's API port (``towline.wiring.vehicle_port``:
    ``base+i`` for i <= 9, ``base_high+i`` after)."""
    if instance < 0:
        raise ValueError("instance must be >= 0")
    return wiring.vehicle_port(instance, base, base_high)


def socket_pending(sock: socket.socket) -> bool:
    """A datagram waits on the non-blocking ``sock``."""
    try:
        sock.recv(1, socket.MSG_PEEK)
    except (BlockingIOError, InterruptedError):
        return False
    except OSError:  # an ICMP error queued: there is something, if not a datagram
        return True
    return True


class Link:
    """One UDP MAVLink link: socket, parser/packer (own sequence numbers), peers, stream schedule."""

    def __init__(
        self, name: str, bind: tuple[str, int], dest: tuple[str, int], sysid: int, rates_hz: Mapping[str, float]
    ) -> None:
        self.name = name
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setblocking(False)
            self.sock.bind(bind)
        except OSError:
            self.sock.close()
            raise
        self.dest = dest
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=COMP_ID)
        self.mav.robust_parsing = True
        self.peers: dict[tuple[str, int], float] = {}
        self.peers_refused = 0  # addresses not taken as peers: MAX_PEERS live ones already
        self.peer_cap_logged = False
        self.budget_hits = 0  # polls cut short by POLL_MAX_BYTES or POLL_BUDGET_S (the rest waited)
        self.param_lists: dict[tuple[int, int], float] = {}  # source (sysid, compid) -> time of its last list
        self.param_list_times: deque[float] = deque()  # lists sent within the last PARAM_LIST_INTERVAL_S
        self.default_rates = {k: float(v) for k, v in rates_hz.items()}
        self.interval_s: dict[str, float] = {}  # <= 0: off
        self.next_due: dict[str, float] = {}
        for k, hz in self.default_rates.items():
            self.set_rate(k, hz)
        self.setpoint_times: deque[float] = deque()
        self.setpoints = 0
        self.received = 0
        self.fault: FaultInjector | None = None  # inbound network faults (towline.faults), on the sim clock
        self.fault_out: FaultInjector | None = None  # outbound network faults

    def set_rate(self, stream: str, hz: float) -> None:
        self.interval_s[stream] = 1.0 / hz if hz > 0 else 0.0
        self.next_due[stream] = -math.inf

    def destinations(self, t: float) -> list[tuple[str, int]]:
        out = [self.dest]
        for addr, seen in self.peers.items():
            if t - seen <= PEER_TIMEOUT_S and addr != self.dest:
                out.append(addr)
        return out

    def heard_from(self, addr: tuple[str, int], t: float) -> bool:
        """``addr`` sent a valid frame at ``t``: it becomes (or stays) a peer unless ``MAX_PEERS`` live ones are
        already there; False if refused."""
        if addr == self.dest:  # the link's own destination gets everything anyway
            return True
        if addr in self.peers:
            self.peers[addr] = t
            return True
        if len(self.peers) >= MAX_PEERS:
            self.peers = {a: ts for a, ts in self.peers.items() if t - ts <= PEER_TIMEOUT_S}
            if len(self.peers) >= MAX_PEERS:
                self.peers_refused += 1
                return False
        self.peers[addr] = t
        return True


class LinkIO:
    """EmbeddedAutopilot's link (a mixin: its state lives in ``EmbeddedAutopilot.__init__``)."""

    # ------------------------------------------------------------------ I/O
    def _send(self, link: Link, msg) -> None:
        buf = msg.pack(link.mav)
        link.mav.seq = (link.mav.seq + 1) % 256
        if link.fault_out is not None:  # network faults on what this link sends: out when released
            link.fault_out.offer(buf, self._t)
            return
        self._transmit(link, buf)

    def _release_out(self) -> None:
        for link in self.links:
            if link.fault_out is not None:
                for _, buf in link.fault_out.release(self._t):
                    self._transmit(link, buf)

    def _transmit(self, link: Link, buf: bytes) -> None:
        for dest in link.destinations(self._t):
            try:
                link.sock.sendto(buf, dest)
                self.datagrams_sent += 1
            except OSError:
                self.send_errors += 1
        if self.tap is not None and link is self.offboard_link:
            self.tap(buf)  # each message once: the GCS link's copies of the streams (own sequence) stay out

    def _send_all(self, msg_factory: Callable[[], object]) -> None:
        for link in self.links:
            self._send(link, msg_factory())

    def poll(self, t_s: float, max_datagrams: int = 1000) -> int:
        """Drain both sockets (at most ``max_datagrams``, ``POLL_MAX_BYTES`` and ``POLL_BUDGET_S`` each) and
        handle what arrived; returns the number of datagrams read."""
        self._t = float(t_s)
        n = 0
        for link in self.links:  # each its own budget: a flood on one link does not starve the other
            budget, nbytes = max_datagrams, 0
            give_up = time.perf_counter() + POLL_BUDGET_S
            while budget > 0:
                if nbytes >= POLL_MAX_BYTES or time.perf_counter() > give_up:
                    if socket_pending(link.sock):  # a cut only if something waits (not a poll merely preempted)
                        link.budget_hits += 1
                    break
                budget -= 1
                try:  # one byte more than the limit: the kernel truncates a longer datagram, which tells
                    data, addr = link.sock.recvfrom(MAX_DATAGRAM_BYTES + 1)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # e.g. ICMP errors surfaced on some platforms
                    break
                n += 1
                nbytes += len(data)
                if self.tap is not None:
                    self.tap(data)
                if len(data) > MAX_DATAGRAM_BYTES:
                    self.rejected["oversized"] += 1
                    continue
                if link.fault is None:
                    self.feed(link, data, addr)
                else:
                    link.fault.offer((addr, data), self._t)
            if link.fault is not None:
                for _, (addr, data) in link.fault.release(self._t):
                    self.feed(link, data, addr)
        if self._status_dirty:
            self._status_dirty = False
            self._send_all(self._msg_heartbeat)
        return n

    def _heard_from(self, link: Link, addr) -> None:
        if not link.heard_from(addr, self._t) and not link.peer_cap_logged:
            link.peer_cap_logged = True
            log.warning("autopilot %d, %s link: %d peers already, %s:%d not added (MAX_PEERS; further refusals "
                        "counted in peers_refused)", self.sysid, link.name, MAX_PEERS, *addr)  # fmt: skip

    def feed(self, link: Link, data: bytes, addr: tuple[str, int] | None = None) -> int:
        """Handle one received datagram on ``link`` (what :meth:`poll` does per datagram, at the
        autopilot's current time): every message in it is handled; anything else (bad bytes, CRC,
        an unfinished frame, an unknown message id) is one count in ``rejected`` (``malformed`` /
        ``unsupported``) and dropped; nothing that arrives raises. A handler that fails on a
        message is a bug of ours: counted in ``handler_errors`` and logged, never fatal.  The sender ``addr``
        becomes a peer (before its messages are answered) only if there was a valid message; returns their number."""
        msgs, problems = decode_datagram(link.mav, data)
        if msgs and addr is not None:
            self._heard_from(link, addr)
        for reason in problems:
            self.rejected["unsupported" if "unknown MAVLink message ID" in reason else "malformed"] += 1
        for msg in msgs:
            try:
                self._handle(link, msg)
            except Exception:  # noqa: BLE001 - nothing that arrives may stop the simulation
                self.handler_errors += 1
                log.exception("autopilot %d: handling %s failed", self.sysid, msg.get_type())
        return len(msgs)

    # ------------------------------------------------------------------ dispatch
    def _handle(self, link: Link, msg) -> None:
        mtype = msg.get_type()
        link.received += 1
        self.messages_received += 1
        handler = self._handlers.get(mtype)
        if handler is not None:
            handler(self, link, msg)

    def _for_us(self, target_system: int, target_component: int) -> bool:
        if target_system in (0, self.sysid) and target_component in (0, COMP_ID):
            return True
        self.rejected["other_target"] += 1  # not ours (another vehicle's on a shared link): ignored, counted
        return False

    # ------------------------------------------------------------------ misc messages
    def _on_ping(self, link: Link, m) -> None:
        if m.target_system == 0 and m.target_component == 0:
            self._send(link, mavlink.MAVLink_ping_message(m.time_usec, m.seq, m.get_srcSystem(), m.get_srcComponent()))

    def _on_timesync(self, link: Link, m) -> None:
        if m.tc1 == 0:
            self._send(link, mavlink.MAVLink_timesync_message(int(self._t * 1e9), m.ts1))

    link_handlers: dict[str, Callable] = {
        "PING": _on_ping,
        "TIMESYNC": _on_timesync,
    }
