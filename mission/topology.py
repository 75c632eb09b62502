"""Where a run's processes sit (``towline run --topology``): all on this machine's loopback (``loopback``, the
default), or each drone, the payload and the server a machine of its own on a private subnet (``field``, issue
16's rehearsal: ``mission.field_net``).

``field``: drone i's namespace holds PX4 instance i (the flight controller) and agent i (the companion computer),
talking over their own loopback; the payload's holds one more PX4 instance (index n, the payload's sensor pod,
the server its simulator over HIL like every other) and ``towline payload-node``, which turns the pod's EKF2
estimate into the signed payload stream and broadcasts it on the subnet; the server's sends nothing of its own
on the stream.  The server and every agent send the monitoring bus to the subnet's broadcast address; the
launcher's logger hears it from the ground station's seat (its socket made in that namespace).  The ports
inside each namespace are the standard ones.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from agents.payload_node import POD_PARAM_RULES
from mission.px4_sitl import INT32
from towline import wiring
from towline.wiring import vehicle_port

TOPOLOGIES = ("loopback", "field")
# the pod's clock is the lockstep simulator's, at its real-time factor: 0.9 on an idle two-core machine with
# four PX4 instances, 0.4-0.5 for long stretches with other work beside it (measured: with the node's real-sensor
# tolerance of 0.5 the stream stopped and restarted nine times in a 30 s mission and every stop cost the agents
# the node's 2 s re-check: the payload fell to 0.6 m above the ground).  What the wall-clock check is for in the
# field, a source replaying old samples at another speed, cannot happen to a pod fed by the server; a clock that
# stops is still caught (no sample for 0.25 s: the node's silence check).  So 0.1-1.9 s per wall second
POD_CLOCK_TOLERANCE = 0.9
# a pod's EKF2 as the payload node wants it (agents.payload_node.POD_PARAM_RULES says which bits and why:
# a never-armed pod is "landed" and "at rest" all flight, docs/field-deployment.md section 1): PX4 v1.16's
# defaults without those bits; everything else it checks by default stays
PX4_V116_DEFAULTS = {"EKF2_GPS_CHECK": 1023, "EKF2_IMU_CTRL": 7}
POD_PARAMS = {name: (value & ~POD_PARAM_RULES[name][0], INT32) for name, value in PX4_V116_DEFAULTS.items()}


class Loopback:
    """Every process on this machine's network (the launcher's namespace): nothing to make."""

    name = "loopback"
    payload_pod = False

    def __enter__(self) -> Loopback:
        return self

    def __exit__(self, *exc) -> None:
        pass

    def prefix(self, role: str) -> list[str]:
        return []

    def sim_args(self) -> list[str]:
        return []

    sim_host = None  # PX4 finds its simulator on 127.0.0.1

    def agent_args(self, i: int) -> list[str]:
        return []

    def call(self, role: str, fn, *args):
        return fn(*args)

    def describe(self) -> dict:
        return {"kind": self.name}


class Field:
    """The rehearsal's machines (``mission.field_net.FieldNetwork``), made on ``__enter__`` and removed on exit.
    Roles: ``"gcs"``, ``"server"``, ``"payload"``, ``"drone<i>"``."""

    name = "field"
    payload_pod = True

    def __init__(self, n_drones: int, tag: str | None = None, net: int | None = None):
        from mission.field_net import FieldNetwork, launcher_tag

        pid = os.getpid()
        self.net = FieldNetwork(n_drones, tag or launcher_tag(pid), 0 if net is None else net)
        self.n = n_drones

    def __enter__(self) -> Field:
        self.net.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.net.__exit__(*exc)

    def host(self, role: str):
        if role == "gcs":
            return self.net.gcs
        if role == "server":
            return self.net.server
        if role == "payload":
            return self.net.payload
        if role.startswith("drone") and role[5:].isdigit() and int(role[5:]) < self.n:
            return self.net.drones[int(role[5:])]
        raise ValueError(f"no machine {role!r} in the field topology")

    def prefix(self, role: str) -> list[str]:
        return self.host(role).prefix()

    @property
    def monitor_dest(self) -> str:
        return f"{self.net.broadcast}:{wiring.MONITOR_PORT}"

    def sim_args(self) -> list[str]:
        return ["--hil-host", "0.0.0.0", "--payload-pod", "--monitor-dest", self.monitor_dest]

    @property
    def sim_host(self) -> str:
        return self.net.server.address  # every PX4's simulator: the server's machine

    def agent_args(self, i: int) -> list[str]:
        return ["--monitor", self.monitor_dest]

    def call(self, role: str, fn, *args):
        """``fn(*args)`` on that machine (its sockets in its namespace)."""
        from mission.netns import call_in_netns

        return call_in_netns(self.host(role).netns, fn, *args)

    def payload_node_argv(self, scenario_arg: str, sets: list[str], key: Path, stats: Path) -> list[str]:
        """``towline payload-node`` on the payload: the pod (instance n) on its onboard port, the stream to the
        subnet's broadcast."""
        return [sys.executable, "-m", "mission.cli", "payload-node", "--scenario", scenario_arg, *sets,
                "--source", f"udpin:0.0.0.0:{vehicle_port(self.n)}", "--key", str(key),
                "--dest", f"{self.net.broadcast}:{wiring.PAYLOAD_STREAM_PORT}", "--stats", str(stats),
                "--clock-tolerance", str(POD_CLOCK_TOLERANCE)]  # fmt: skip

    def describe(self) -> dict:
        n = self.net
        return {"kind": self.name, "subnet": f"{n.prefix}.0/24", "hub": n.hub,
                "hosts": {h.role: {"netns": h.netns, "address": h.address} for h in n.hosts}}  # fmt: skip


def make_topology(kind: str, n_drones: int):
    if kind == "loopback":
        return Loopback()
    if kind == "field":
        return Field(n_drones)
    raise ValueError(f"--topology {kind!r}: one of {', '.join(TOPOLOGIES)}")
