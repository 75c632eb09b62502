"""A serial line for tests: a pseudo-terminal whose far end is a vehicle's UDP link, so that an agent started
with ``--vehicle serial:///dev/pts/N:921600`` talks to the embedded autopilot (or PX4) through a real tty, as a
companion computer on a flight controller's TELEM port does.  Bytes from the tty are cut into whole MAVLink
frames (pymavlink's parser) and sent one datagram each, as a UDP autopilot expects; datagrams from the
vehicle are written to the tty as they come."""

from __future__ import annotations

import os
import pty
import select
import socket
import threading
import tty

from pymavlink.dialects.v20 import common as mavlink2


class SerialRelay:
    def __init__(self, listen_port: int, vehicle: tuple[str, int]):
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        self.device = os.ttyname(self.slave)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", listen_port))  # where the vehicle's link sends (the agent's port)
        self.vehicle = vehicle
        self.frames_to_vehicle = 0
        self.datagrams_to_tty = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> SerialRelay:
        self._thread.start()
        return self

    def _run(self) -> None:
        parser = mavlink2.MAVLink(None)
        parser.robust_parsing = True
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master, self.sock], [], [], 0.1)
            if self.master in ready:
                try:
                    data = os.read(self.master, 4096)
                except OSError:
                    return
                for m in parser.parse_buffer(data) or []:
                    if m.get_type() != "BAD_DATA":
                        self.sock.sendto(m.get_msgbuf(), self.vehicle)
                        self.frames_to_vehicle += 1
            if self.sock in ready:
                data = self.sock.recv(65536)
                os.write(self.master, data)
                self.datagrams_to_tty += 1

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()
        os.close(self.master)
        os.close(self.slave)


class PtyLink:
    """A sensor pod's end of a serial line: a pseudo-terminal whose far end (``device``) a process opens as its
    serial port; ``mav`` (pymavlink, sysid 1 / compid 1) writes to it, and a thread reads back what that process
    sends (``received``: count per message type), so the line never fills.  ``close`` as a pymavlink link's."""

    def __init__(self):
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        self.device = os.ttyname(self.slave)
        self.mav = mavlink2.MAVLink(self, srcSystem=1, srcComponent=1)
        self.received: dict[str, int] = {}
        self.handlers: list = []  # called with every message the far end sent (a pod answering its requests)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def write(self, data: bytes) -> None:  # pymavlink's file interface
        os.write(self.master, data)

    def _read(self) -> None:
        parser = mavlink2.MAVLink(None)
        parser.robust_parsing = True
        while not self._stop.is_set():
            if not select.select([self.master], [], [], 0.1)[0]:
                continue
            try:
                data = os.read(self.master, 4096)
            except OSError:  # the far end closed and reopened: EIO until it does
                self._stop.wait(0.05)
                continue
            for m in parser.parse_buffer(data) or []:
                self.received[m.get_type()] = self.received.get(m.get_type(), 0) + 1
                for handle in self.handlers:
                    handle(m)

    def close(self) -> None:
        """Both ends closed (the far end's reads then fail: a pulled cable); a second call does nothing."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(2.0)
        os.close(self.master)
        os.close(self.slave)
