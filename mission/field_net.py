"""The field rehearsal's network (issue 16, ``towline run --topology field``): every drone, the payload and the
physics server each a network namespace of its own, all joined by a bridge on a private subnet that the run
creates and removes itself.  The launcher (the ground station's seat: its monitoring-bus logger) sits on the
bridge's own address in the machine's namespace.

    10.77.<net>.1      the bridge: the launcher, the monitoring bus' logger (a ground station on the field network)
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

import subprocess
from dataclasses import dataclass

from mission.netns import netns_available

SUBNET_FIRST_OCTETS = "10.77"
SERVER_HOST, PAYLOAD_HOST, GCS_HOST, DRONE_HOST_BASE = 2, 3, 1, 10
MAX_DRONES = 240  # .10 .. .249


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
    ``net`` (0..249) picks the subnet 10.77.<net>.0/24; two rehearsals at once need different ``tag`` and ``net``."""

    def __init__(self, n_drones: int, tag: str, net: int):
        if not netns_available():
            raise RuntimeError("--topology field needs root and iproute2's ip (network namespaces, veth, a bridge)")
        if not 1 <= n_drones <= MAX_DRONES:
            raise ValueError(f"--topology field: 1..{MAX_DRONES} drones, got {n_drones}")
        if not (tag.isalnum() and len(tag) <= 6):
            raise ValueError(f"FieldNetwork tag {tag!r}: up to 6 letters or digits (interface names are short)")
        if not 0 <= net <= 249:
            raise ValueError(f"FieldNetwork net {net}: 0..249")
        self.tag, self.prefix = tag, f"{SUBNET_FIRST_OCTETS}.{net}"
        self.bridge = f"tlbr{tag}"
        self.gcs = Host("gcs", "", self.addr(GCS_HOST))
        self.server = Host("server", f"tl{tag}-server", self.addr(SERVER_HOST))
        self.payload = Host("payload", f"tl{tag}-payload", self.addr(PAYLOAD_HOST))
        self.drones = [Host(f"drone{i}", f"tl{tag}-drone{i}", self.addr(DRONE_HOST_BASE + i)) for i in range(n_drones)]
        self._made: list[str] = []

    def addr(self, host: int) -> str:
        return f"{self.prefix}.{host}"

    @property
    def broadcast(self) -> str:
        """The subnet's broadcast address (the payload stream's and the monitoring bus' destination)."""
        return f"{self.prefix}.255"

    @property
    def hosts(self) -> list[Host]:
        return [self.server, self.payload, *self.drones]

    def __enter__(self) -> FieldNetwork:
        self._remove()  # a leftover of a killed run
        try:
            _ip("link", "add", self.bridge, "type", "bridge")
            self._made.append(self.bridge)
            _ip("addr", "add", f"{self.gcs.address}/24", "brd", "+", "dev", self.bridge)
            _ip("link", "set", self.bridge, "up")
            for k, h in enumerate(self.hosts):
                _ip("netns", "add", h.netns)
                self._made.append(h.netns)
                veth = f"tl{self.tag}v{k}"
                _ip("link", "add", veth, "type", "veth", "peer", "name", "eth0", "netns", h.netns)
                _ip("link", "set", veth, "master", self.bridge, "up")
                _ip("-n", h.netns, "addr", "add", f"{h.address}/24", "brd", "+", "dev", "eth0")
                _ip("-n", h.netns, "link", "set", "eth0", "up")
                _ip("-n", h.netns, "link", "set", "lo", "up")
        except BaseException:
            self._remove()
            raise
        return self

    def _remove(self) -> None:
        # a namespace's end of a veth pair goes with it, and the machine's end with its peer
        for h in self.hosts:
            subprocess.run(["ip", "netns", "delete", h.netns], capture_output=True)
        subprocess.run(["ip", "link", "delete", self.bridge], capture_output=True)
        self._made.clear()

    def __exit__(self, *exc) -> None:
        self._remove()
