"""The field rehearsal's network (issue 16, ``towline run --topology field``): every drone, the payload, the
physics server and the ground station's seat each a network namespace of its own, all joined by a bridge (in a
namespace of its own too) on a private subnet that the run creates and removes itself; nothing of it is on the
machine's own network.

    10.77.<net>.1      the ground station's seat: the launcher's monitoring-bus logger (its socket made there)
    10.77.<net>.2      the physics server (PX4's HIL simulator for every flight controller and the payload's pod)
    10.77.<net>.3      the payload: its PX4 sensor pod and ``towline payload-node``
    10.77.<net>.10+i   drone i: its PX4 instance (the flight controller) and its agent (the companion computer)

Inside a namespace its PX4 and its agent talk over the namespace's own loopback, as a flight controller and its
companion computer on a TELEM cable do; everything between machines crosses the bridge: PX4's simulator link to
the server (TCP 4560+i), the payload stream (the node's subnet broadcast), the monitoring bus (each sender's subnet
broadcast).  veth pairs and a Linux bridge; the kernel's netem qdisc is not available on these machines, so link
faults come from the project's own injector (``towline run --fault``).  Needs root and iproute2's ``ip``.
"""

from __future__ import annotations

import os
import re
import subprocess
from dataclasses import dataclass

from mission.netns import netns_available

SUBNET_FIRST_OCTETS = "10.77"
SERVER_HOST, PAYLOAD_HOST, GCS_HOST, DRONE_HOST_BASE = 2, 3, 1, 10
MAX_DRONES = 240  # .10 .. .249


def launcher_tag(pid: int) -> str:
    """The tag of a rehearsal launched by process ``pid`` ("p" and its pid in hex): what lets a later run tell
    the network of a launcher that was killed outright (kill -9: no teardown) and remove it."""
    return f"p{pid:x}"


def remove_orphans() -> list[str]:
    """Remove the namespaces and bridge of every rehearsal whose launcher (``launcher_tag``) is gone; returns
    the namespaces removed."""
    names = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split()
    gone = []
    for name in names:
        m = re.fullmatch(r"tl(p[0-9a-f]{1,6})-(hub|gcs|server|payload|drone\d+)", name)
        if m is None:
            continue
        try:
            os.kill(int(m[1][1:], 16), 0)
            continue  # its launcher still runs
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        subprocess.run(["ip", "netns", "delete", name], capture_output=True)
        gone.append(name)
    return gone


def _ip(*args: str) -> None:
    r = subprocess.run(["ip", *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip() or r.returncode}")


@dataclass(frozen=True)
class Host:
    """One machine of the rehearsal: its namespace and its address on the bridge."""

    role: str
    netns: str
    address: str

    def prefix(self) -> list[str]:
        """What to put before a command to run it on this machine."""
        return ["ip", "netns", "exec", self.netns]


class FieldNetwork:
    """``with FieldNetwork(n_drones, tag) as net:`` the namespaces, veth pairs and bridge of a rehearsal with
    ``n_drones`` drones, removed on exit (and a leftover of a killed run with the same ``tag`` before it starts).
    ``net`` (0..249) picks the subnet 10.77.<net>.0/24.  The bridge sits in a namespace of its own (``hub``) and
    the ground station's seat is one too (``gcs``): nothing of the rehearsal touches the machine's own network
    (its addresses and routes, which may well have a 10.77 subnet of their own), so two rehearsals at once only
    need different tags."""

    def __init__(self, n_drones: int, tag: str, net: int):
        if not netns_available():
            raise RuntimeError("--topology field needs root and iproute2's ip (network namespaces, veth, a bridge)")
        if not 1 <= n_drones <= MAX_DRONES:
            raise ValueError(f"--topology field: 1..{MAX_DRONES} drones, got {n_drones}")
        if not (tag.isalnum() and len(tag) <= 7):
            raise ValueError(f"FieldNetwork tag {tag!r}: up to 7 letters or digits (interface names are short)")
        if not 0 <= net <= 249:
            raise ValueError(f"FieldNetwork net {net}: 0..249")
        self.tag, self.prefix = tag, f"{SUBNET_FIRST_OCTETS}.{net}"
        self.hub, self.bridge = f"tl{tag}-hub", "br0"
        self.gcs = Host("gcs", f"tl{tag}-gcs", self.addr(GCS_HOST))
        self.server = Host("server", f"tl{tag}-server", self.addr(SERVER_HOST))
        self.payload = Host("payload", f"tl{tag}-payload", self.addr(PAYLOAD_HOST))
        self.drones = [Host(f"drone{i}", f"tl{tag}-drone{i}", self.addr(DRONE_HOST_BASE + i)) for i in range(n_drones)]

    def addr(self, host: int) -> str:
        return f"{self.prefix}.{host}"

    @property
    def broadcast(self) -> str:
        """The subnet's broadcast address (the payload stream's and the monitoring bus' destination)."""
        return f"{self.prefix}.255"

    @property
    def hosts(self) -> list[Host]:
        return [self.gcs, self.server, self.payload, *self.drones]

    def __enter__(self) -> FieldNetwork:
        self._remove()  # a leftover of a killed run with this tag
        remove_orphans()
        try:
            _ip("netns", "add", self.hub)
            _ip("-n", self.hub, "link", "add", self.bridge, "type", "bridge")
            _ip("-n", self.hub, "link", "set", self.bridge, "up")
            for k, h in enumerate(self.hosts):
                _ip("netns", "add", h.netns)
                veth = f"v{k}"
                _ip("-n", self.hub, "link", "add", veth, "type", "veth", "peer", "name", "eth0", "netns", h.netns)
                _ip("-n", self.hub, "link", "set", veth, "master", self.bridge, "up")
                _ip("-n", h.netns, "addr", "add", f"{h.address}/24", "brd", "+", "dev", "eth0")
                _ip("-n", h.netns, "link", "set", "eth0", "up")
                _ip("-n", h.netns, "link", "set", "lo", "up")
        except BaseException:
            self._remove()
            raise
        return self

    def _remove(self) -> None:
        # a namespace's end of a veth pair goes with it, the bridge with the hub
        for name in [*(h.netns for h in self.hosts), self.hub]:
            subprocess.run(["ip", "netns", "delete", name], capture_output=True)

    def __exit__(self, *exc) -> None:
        self._remove()
