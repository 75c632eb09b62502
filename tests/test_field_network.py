"""The field rehearsal's network and wiring without PX4 (issue 16): ``mission.field_net.FieldNetwork`` makes
the machines and the bridge, a subnet broadcast from the payload reaches every drone and the ground station's
seat and nothing else, everything is gone afterwards; the server's pod option and ``towline run --topology
field`` refuse what they cannot fly, with a clear error.  Needs root for the network part (skipped otherwise)."""

from __future__ import annotations

import os
import select
import socket
import subprocess
import sys
import time

import pytest

from mission.field_net import FieldNetwork
from mission.netns import Netns, call_in_netns, netns_available
from towline.scenario import ScenarioError

needs_root = pytest.mark.skipif(not netns_available(), reason="needs root and iproute2's ip")


def _listener(port: int) -> socket.socket:
    from agents.payload_stream import broadcast_receiver_socket

    return broadcast_receiver_socket(port)


def _broadcast(dest: tuple[str, int], payload: bytes) -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    s.sendto(payload, dest)
    s.close()


def _received(socks, timeout_s: float = 2.0) -> list[tuple[bytes, str] | None]:
    got: list = [None] * len(socks)
    end = time.monotonic() + timeout_s
    while None in got and time.monotonic() < end:
        ready, _, _ = select.select([s for s, g in zip(socks, got, strict=True) if g is None], [], [], 0.1)
        for s in ready:
            data, addr = s.recvfrom(100)
            got[socks.index(s)] = (data, addr[0])
    return got


@needs_root
def test_a_subnet_broadcast_from_the_payload_reaches_every_drone_and_the_ground_station():
    port = 24731
    # inside a namespace of its own: the bridge (and its ground-station address) never touch the machine's network
    with Netns(f"tl-fnet-{os.getpid()}") as outer:

        def scenario() -> dict:
            with FieldNetwork(2, format(os.getpid() % 0xFFFF, "x"), 7) as net:
                drones = [call_in_netns(d.netns, _listener, port) for d in net.drones]
                server = call_in_netns(net.server.netns, _listener, port)
                gcs = _listener(port)  # this thread is in ``outer``: the bridge's side
                call_in_netns(net.payload.netns, _broadcast, (net.broadcast, port), b"pose")
                got = _received([*drones, server, gcs])
                made = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
                names = [h.netns for h in net.hosts]
                return {"got": got, "payload": net.payload.address, "made": made, "names": names,
                        "bridge": net.bridge}  # fmt: skip

        r = call_in_netns(outer.name, scenario)
        links = subprocess.run([*outer.prefix(), "ip", "-o", "link"], capture_output=True, text=True).stdout
    # every machine on the subnet hears it once, from the payload's address (10.77.7.3)
    assert r["got"] == [(b"pose", r["payload"])] * 4, r["got"]
    assert r["payload"] == "10.77.7.3"
    assert all(n in r["made"] for n in r["names"])
    # and all of it is gone: the namespaces, the veth pairs, the bridge
    after = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not [n for n in r["names"] if n in after.split()], after
    assert r["bridge"] not in links


def test_field_network_refuses_what_interface_names_cannot_hold():
    if not netns_available():
        with pytest.raises(RuntimeError, match="needs root"):
            FieldNetwork(1, "a", 0)
        return
    with pytest.raises(ValueError, match="up to 6 letters"):
        FieldNetwork(1, "toolongtag", 0)
    with pytest.raises(ValueError, match="1..240 drones"):
        FieldNetwork(0, "a", 0)
    with pytest.raises(ValueError, match="0..249"):
        FieldNetwork(1, "a", 250)


def test_a_payload_pod_needs_px4_and_a_payload():
    from mission.catalog import load_scenario
    from sim_bridge.server import SimServer
    from sim_bridge.server_options import ServerOptions

    sc = load_scenario("ch5_three_leaders_6dof", [], sitl=True)
    with pytest.raises(ScenarioError, match="payload sensor pod"):
        SimServer(sc, ServerOptions(vehicle="jsbsim", autopilot="embedded", payload_pod=True))


def test_towline_run_field_needs_px4(tmp_path):
    p = subprocess.run([sys.executable, "-m", "mission.cli", "run", "ch5_three_leaders_6dof", "--topology", "field",
                        "--out", str(tmp_path / "r")], capture_output=True, text=True, timeout=60)  # fmt: skip
    assert p.returncode == 2, p.stderr[-2000:]
    assert "--topology" in p.stderr and "--autopilot px4" in p.stderr, p.stderr[-2000:]
    assert not (tmp_path / "r").exists()  # refused before anything was made
