"""The payload stream over a field-like network (issue 16, a first part of the rehearsal): every drone and the
payload in a network namespace of its own, joined by a bridge on a private subnet (10.77.0.0/24) that this
script creates and removes itself (``mission.field_net.FieldNetwork``, the network of ``towline run --topology
field``).  The payload namespace holds a sensor pod (``tests/pod_source.py``, a
pymavlink PX4 look-alike) and ``towline payload-node``, which broadcasts to the subnet (10.77.0.255); each drone
namespace holds the agents' own receiver (``agents.payload_stream.PayloadStreamReceiver``) on every address.

    sudo python benchmarks/field_network.py [--drones 3] [--seconds 6]

Prints, per drone, the samples taken, the frames rejected and the one-way latency from the pod's send to the
receiver's arrival (p50 / p99 / max, ms: the pod stamps CLOCK_MONOTONIC, which every namespace shares), i.e.
the node's parse, transform, sign and broadcast plus the bridge.  Needs root and ``ip``."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PORT, SOURCE_PORT = 14650, 14560


def receiver(key_hex: str, seconds: float) -> None:
    """A drone: the agents' receiver for ``seconds``; prints its figures."""
    import numpy as np

    from agents.payload_stream import PayloadStreamReceiver

    lat, last = [], None
    with PayloadStreamReceiver(bytes.fromhex(key_hex), port=PORT) as rx:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rx.poll()
            s = rx.latest_imu
            if s is not None and s is not last:
                lat.append((s.arrival_s - s.time_usec * 1e-6) * 1e3)
                last = s
            time.sleep(0.0005)
        a = np.array(lat) if lat else np.full(1, np.nan)
        p50, p99 = (float(np.percentile(a, q)) for q in (50, 99))
        print(json.dumps({"imu": rx.counters["HIGHRES_IMU"], "odometry": rx.counters["ODOMETRY"],
                          "rejected": rx.rejected, "latency_ms_p50": p50, "latency_ms_p99": p99,
                          "latency_ms_max": float(a.max())}))  # fmt: skip


def pod(seconds: float) -> None:
    """The payload: the sensor pod stamping CLOCK_MONOTONIC as its time_usec, for ``seconds``."""
    sys.path.insert(0, str(REPO / "tests"))
    from pod_source import PodSource

    from agents.payload_node import Mounting
    from mission.catalog import load_scenario

    s = load_scenario("ch5_three_leaders_6dof", [], sitl=True).scenario
    with PodSource(SOURCE_PORT, Mounting(), (s.origin_lat_deg, s.origin_lon_deg, s.origin_alt_m)) as p:
        p.usec0 = int(round(p.t0 * 1e6))  # time_usec = monotonic: latency readable in every namespace
        time.sleep(seconds)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--drones", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--role", choices=("receiver", "pod"), help=argparse.SUPPRESS)
    ap.add_argument("--key", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "receiver":
        return receiver(args.key, args.seconds)
    if args.role == "pod":
        return pod(args.seconds)
    from towline.keys import generate_key

    key = generate_key()
    tmp = Path(f"/tmp/tlf-{time.monotonic_ns()}")
    tmp.mkdir()
    (tmp / "k.key").write_text(key.hex())
    (tmp / "k.key").chmod(0o600)
    env = {"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}
    me = [sys.executable, str(Path(__file__).resolve())]
    from mission.field_net import FieldNetwork

    with FieldNetwork(args.drones, "fnb", 0) as net:
        rx = [subprocess.Popen([*d.prefix(), *me, "--role", "receiver", "--key", key.hex(),
                                "--seconds", str(args.seconds + 2)], stdout=subprocess.PIPE, text=True, env=env)
              for d in net.drones]  # fmt: skip
        node = subprocess.Popen([*net.payload.prefix(), sys.executable, "-m", "mission.cli", "payload-node",
                                 "--scenario", "ch5_three_leaders_6dof", "--source", f"udpin:127.0.0.1:{SOURCE_PORT}",
                                 "--key", str(tmp / "k.key"), "--dest", f"{net.broadcast}:{PORT}", "--check-s", "1",
                                 "--duration", str(args.seconds + 1)], env=env, cwd=REPO,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        subprocess.run([*net.payload.prefix(), *me, "--role", "pod", "--seconds", str(args.seconds)],
                       env=env, check=True)  # fmt: skip
        node.wait(30)
        rows = [json.loads(p.communicate(timeout=30)[0].strip().splitlines()[-1]) for p in rx]
        subnet, broadcast = f"{net.prefix}.0/24", net.broadcast
    print(f"payload stream over {subnet} (bridge, broadcast {broadcast}), {args.seconds:g} s of pod data:")
    print(f"{'drone':>5s} {'IMU':>6s} {'ODOM':>5s} {'rejected':>8s} {'p50 ms':>7s} {'p99 ms':>7s} {'max ms':>7s}")
    for i, r in enumerate(rows):
        print(f"{i:5d} {r['imu']:6d} {r['odometry']:5d} {r['rejected']:8d} {r['latency_ms_p50']:7.2f} "
              f"{r['latency_ms_p99']:7.2f} {r['latency_ms_max']:7.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
