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
from collections.abc import Callable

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
        port as the monitoring bus' listeners do (``mission.monitor.bus_socket``); a socket belongs to the
        namespace it was made in, whichever thread uses it later (:func:`call_in_netns`)."""
        from mission.monitor import bus_socket

        return bus_socket(port) if self.name is None else call_in_netns(self.name, bus_socket, port)

    def __exit__(self, *exc) -> None:
        if self.name is not None:
            subprocess.run(["ip", "netns", "delete", self.name], capture_output=True)


def call_in_netns(netns: str, fn: Callable, *args, **kwargs):
    """``fn(*args, **kwargs)`` inside ``netns``: sockets it makes belong there.  setns(2) moves only the calling
    thread, so a thread of its own enters the namespace, runs ``fn`` and ends; its result (or exception) is
    returned (raised) here."""
    done: dict = {}

    def enter_and_call() -> None:
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            with open(f"/var/run/netns/{netns}") as fh:
                if libc.setns(fh.fileno(), CLONE_NEWNET) != 0:
                    raise OSError(ctypes.get_errno(), f"setns into {netns}: {os.strerror(ctypes.get_errno())}")
            done["result"] = fn(*args, **kwargs)
        except BaseException as exc:  # noqa: BLE001 - raised again in the caller's thread
            done["error"] = exc

    t = threading.Thread(target=enter_and_call, name=f"netns-{netns}")
    t.start()
    t.join()
    if "error" in done:
        raise done["error"]
    return done.get("result")
