"""A network namespace of its own for a run: only its loopback, up; removed on exit.

A PX4 run's ports are fixed per instance (TCP 4560+i, UDP 14540+i, 14580+i, 18570+i ...), so two runs on one
machine meet there unless each sits in a namespace of its own (``ip netns add``; loopback only, so nothing of
it reaches beyond the machine).  Needs root and iproute2's ``ip``; without them, or with an empty name, it is a
no-op and the run uses the machine's loopback.
"""

from __future__ import annotations

import os
import shutil
import subprocess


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

    def __exit__(self, *exc) -> None:
        if self.name is not None:
            subprocess.run(["ip", "netns", "delete", self.name], capture_output=True)
