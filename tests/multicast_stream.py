"""The payload stream over multicast, inside a network namespace of its own whose loopback carries multicast
(tests/test_payload_node_network.py runs it there): a pod (``tests/pod_source.py``) -> ``towline payload-node
--dest GROUP:PORT`` -> two of the agents' receivers that joined GROUP, and a monitoring-bus listener
(``mission.monitor.bus_socket``) on a second group.  Prints one JSON line: what each receiver took."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

from pod_source import PodSource

from agents.payload_node import Mounting
from agents.payload_stream import PayloadStreamReceiver
from mission.catalog import load_scenario
from mission.monitor import bus_socket
from towline.keys import generate_key

GROUP, BUS_GROUP = "239.255.16.1", "239.255.16.2"
SOURCE_PORT, STREAM_PORT, BUS_PORT = 24560, 24650, 24651


def main() -> None:
    tmp = Path(sys.argv[1])
    key = generate_key()
    (tmp / "k.key").write_text(key.hex())
    (tmp / "k.key").chmod(0o600)
    s = load_scenario("ch5_three_leaders_6dof", [], sitl=True).scenario
    env = {**os.environ}
    node = subprocess.Popen([sys.executable, "-m", "mission.cli", "payload-node", "--scenario",
                             "ch5_three_leaders_6dof", "--source", f"udpin:127.0.0.1:{SOURCE_PORT}", "--key",
                             str(tmp / "k.key"), "--dest", f"{GROUP}:{STREAM_PORT}", "--check-s", "1",
                             "--duration", "4"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)  # fmt: skip
    rx = [PayloadStreamReceiver(key, port=STREAM_PORT, bind_addr=GROUP) for _ in range(2)]
    bus = bus_socket(BUS_PORT, BUS_GROUP)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    counts = [0, 0]
    bus_got = 0
    with PodSource(SOURCE_PORT, Mounting(), (s.origin_lat_deg, s.origin_lon_deg, s.origin_alt_m)):
        end = time.monotonic() + 3.5
        while time.monotonic() < end:
            for i, r in enumerate(rx):
                r.poll()
                counts[i] = r.counters.get("HIGHRES_IMU", 0)
            tx.sendto(b"\xfd", (BUS_GROUP, BUS_PORT))  # anything: the bus listener only has to get it
            try:
                while bus.recv(65536):
                    bus_got += 1
            except BlockingIOError:
                pass
            time.sleep(0.01)
    node.wait(20)
    print(json.dumps({"imu": counts, "rejected": [r.rejected for r in rx], "bus": bus_got}))


if __name__ == "__main__":
    main()
