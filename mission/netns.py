"""A network namespace of its own for a run: only its loopback, up; removed on exit.

A PX4 run's ports are fixed per instance (TCP 4560+i, UDP 14540+i, 14580+i, 18570+i ...), so two runs on one
machine meet there unless each sits in a namespace of its own (``ip netns add``; loopback only, so nothing of
it reaches beyond the machine).  Needs root and iproute2's ``ip``; without them, or with an empty name, it is a
no-op and the run uses the machine's loopback.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import socket
import subprocess
import threading

CLONE_NEWNET = 0x40000000  # <linux/sched.h>


def netns_available() -> bool:
    """Whether this process can make network namespaces (root, and ``ip`` on PATH)."""
    return os.geteuid() == 0 and shutil.which("ip") is not None


class Netns:
    """``with Netns("name") as ns: subprocess.run([*ns.prefix(), ...])`` runs the command inside ``name``."""

    def __init__(self, name: str):
        self.name = name if name and netns_available() else None  # None: the machine's network

    def __enter__(self) -> Netns:
        if self.name is not None:
            subprocess.run(["ip", "netns", "delete", self.name], capture_output=True)  # a leftover of a killed run
            subprocess.run(["ip", "netns", "add", self.name], check=True)
            subprocess.run(["ip", "netns", "exec", self.name, "ip", "link", "set", "lo", "up"], check=True)
        return self

    def prefix(self) -> list[str]:
        """What to put before a command to run it inside the namespace ([] without one)."""
        return ["ip", "netns", "exec", self.name] if self.name is not None else []

    def bind_udp(self, port: int) -> socket.socket:
        """A UDP socket bound to ``port`` inside the namespace (the machine's network without one), sharing the
        port as the monitoring bus' listeners do (``mission.monitor.bus_socket``).  A socket belongs to the
        namespace it was made in, whichever thread uses it later; setns(2) moves only the calling thread, so a
        short-lived thread enters the namespace, makes the socket and ends."""
        from mission.monitor import bus_socket

        if self.name is None:
            return bus_socket(port)
        made: dict = {}

        def enter_and_bind() -> None:
            try:
                libc = ctypes.CDLL(None, use_errno=True)
                with open(f"/var/run/netns/{self.name}") as fh:
                    if libc.setns(fh.fileno(), CLONE_NEWNET) != 0:
                        raise OSError(ctypes.get_errno(), f"setns into {self.name}")
                made["sock"] = bus_socket(port)
            except OSError as exc:
                made["error"] = exc

        t = threading.Thread(target=enter_and_bind)
        t.start()
        t.join()
        if "error" in made:
            raise made["error"]
        return made["sock"]

    def __exit__(self, *exc) -> None:
        if self.name is not None:
            subprocess.run(["ip", "netns", "delete", self.name], capture_output=True)
