"""Networks, not loopback (issue 16): the payload stream sent by ``towline payload-node`` to a multicast group
and received by two of the agents' receivers that joined it, and the monitoring bus' listener on a group, in
a network namespace of its own whose loopback carries multicast (``tests/multicast_stream.py``); and a unicast
list: every destination gets every message."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pod_source import PodSource
from sitl_helpers import free_udp_port

from agents.payload_node import Mounting
from agents.payload_stream import PayloadStreamReceiver
from mission.catalog import load_scenario
from mission.netns import Netns, netns_available
from towline.keys import generate_key

REPO = Path(__file__).resolve().parents[1]


def test_a_receiving_links_url_names_its_bind_address_or_group_and_port():
    from mission.cli_args import udp_url
    from towline.scenario import ScenarioError

    assert udp_url("udp://:14650", "--payload-stream", 14650) == ("0.0.0.0", 14650)  # the SITL default
    assert udp_url("udp://239.255.16.1:24650", "--payload-stream", 14650) == ("239.255.16.1", 24650)
    assert udp_url("udp://10.77.0.5:14652", "--command-link", 14652) == ("10.77.0.5", 14652)
    for bad in ("udp://:0", "tcp://:14650", "udp://host", "14650"):
        with pytest.raises(ScenarioError, match="expected udp://"):
            udp_url(bad, "--payload-stream", 14650)


@pytest.mark.sitl  # processes on real sockets
def test_the_stream_over_a_multicast_group(tmp_path: Path):
    if not netns_available():
        pytest.skip("needs network namespaces (root and ip): multicast on a loopback of its own")
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{REPO / 'tests'}"}
    with Netns(f"tl-mcast-{os.getpid()}") as ns:
        for cmd in (["ip", "link", "set", "lo", "multicast", "on"], ["ip", "route", "add", "224.0.0.0/4", "dev", "lo"]):
            subprocess.run([*ns.prefix(), *cmd], check=True)
        p = subprocess.run([*ns.prefix(), sys.executable, str(REPO / "tests" / "multicast_stream.py"), str(tmp_path)],
                           capture_output=True, text=True, timeout=60, env=env, cwd=REPO)  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    r = json.loads(p.stdout.strip().splitlines()[-1])
    # the node's start-up (~1.5 s) and its 1 s gate leave ~1 s of 250 Hz in the 3.5 s (measured 265 each): more
    # than 100 says it streamed; the two counts equal (within the poll's edge) say each receiver got every one
    assert min(r["imu"]) > 100 and abs(r["imu"][0] - r["imu"][1]) <= 2, r
    assert r["rejected"] == [0, 0] and r["bus"] > 100, r


@pytest.mark.sitl
def test_the_stream_to_a_list_of_unicast_addresses(tmp_path: Path):
    key = generate_key()
    kf = tmp_path / "k.key"
    kf.write_text(key.hex())
    kf.chmod(0o600)
    src, a, b = free_udp_port(), free_udp_port(), free_udp_port()
    s = load_scenario("ch5_three_leaders_6dof", [], sitl=True).scenario
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    node = subprocess.Popen([sys.executable, "-m", "mission.cli", "payload-node", "--scenario",
                             "ch5_three_leaders_6dof", "--source", f"udpin:127.0.0.1:{src}", "--key", str(kf),
                             "--dest", f"127.0.0.1:{a}", "--dest", f"127.0.0.2:{b}", "--check-s", "1", "--duration",
                             "4"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)  # fmt: skip
    with PayloadStreamReceiver(key, port=a) as ra, PayloadStreamReceiver(key, port=b) as rb:
        with PodSource(src, Mounting(), (s.origin_lat_deg, s.origin_lon_deg, s.origin_alt_m)):
            end = time.monotonic() + 3.5
            while time.monotonic() < end:
                ra.poll()
                rb.poll()
                time.sleep(0.01)
        node.wait(20)
        na, nb = ra.counters["HIGHRES_IMU"], rb.counters["HIGHRES_IMU"]
    assert na > 100 and abs(na - nb) <= 2, (na, nb)  # streamed (as above), and each address gets every message
