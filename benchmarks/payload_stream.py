"""Payload-stream receiver throughput and the cost of rejecting a flood, on loopback.

    python benchmarks/payload_stream.py [--count N] [--batch B] [--max-seconds S]

Pre-built datagrams are sent from one socket to a PayloadStreamReceiver on 127.255.255.255
(a kernel-chosen free port) in batches of B, and only the time the receiver spends in
``poll()`` is counted, so the figures are the receiver's CPU cost per datagram (recv,
split, CRC, SHA-256 signature check, and for accepted frames the pymavlink decode and the
NaN checks). Batches stay below the socket buffer, so nothing is lost; each phase stops
after N datagrams or S seconds of receiver time. Cases:

* genuine signed HIGHRES_IMU (accepted msgs/s);
* forged flood: the payload node's ids, future timestamps, signed with the wrong key
  (the costliest reject: CRC + SHA-256), with one genuine frame per 100 forged, which must
  all be accepted;
* unsigned flood and random garbage (rejected before any hashing);
* the verifier alone on pre-split frames (no socket), and the node's send cost.

Needs: the stream is ~300 msgs/s per node (250 Hz IMU + 50 Hz odometry + 1 Hz heartbeat);
a receiver must sustain that in a small fraction of a core and shed a flood far above it.
"""

from __future__ import annotations

import argparse
import os
import select
import socket
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from agents.payload_stream import PayloadStreamReceiver  # noqa: E402
from sim_bridge.payload_imu import ImuNoise, PayloadImuNode  # noqa: E402
from towline.keys import generate_key  # noqa: E402
from towline.mavlink_signing import SignatureVerifier, split_frames, unix_to_signing_timestamp  # noqa: E402


def signed_frames(key: bytes, n: int, ts0: int, sysid: int = 100, compid: int = 200) -> list[bytes]:
    mav = mavlink2.MAVLink(None, sysid, compid)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = ts0
    out = []
    for k in range(n):
        msg = mavlink2.MAVLink_highres_imu_message(4000 * k, 0.01, -0.02, -9.81, 0.001, 0.002, 0.003, 0.18, 0.0,
                                                   0.45, 1013.2, 0.0, 1.0, 15.0, 0x1BFF, 0)  # fmt: skip
        out.append(msg.pack(mav))
        mav.seq = (mav.seq + 1) % 256
    return out


def unsigned_frames(n: int) -> list[bytes]:
    mav = mavlink2.MAVLink(None, 100, 200)
    msg = mavlink2.MAVLink_highres_imu_message(0, 0.01, -0.02, -9.81, 0, 0, 0, 0.18, 0, 0.45, 1013.2, 0, 1, 15, 0x1BFF)
    return [msg.pack(mav) for _ in range(n)]


def pump(rx: PayloadStreamReceiver, datagrams: list[bytes], batch: int, max_s: float) -> tuple[int, float]:
    """Send in batches, poll each batch until read; returns (datagrams read, receiver seconds)."""
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    dest = ("127.255.255.255", rx.port)
    busy = 0.0
    done = 0
    for i in range(0, len(datagrams), batch):
        chunk = datagrams[i : i + batch]
        for d in chunk:
            tx.sendto(d, dest)
        target = rx.counters["datagrams"] + len(chunk)
        deadline = time.monotonic() + 2.0
        while rx.counters["datagrams"] < target and time.monotonic() < deadline:
            select.select([rx], [], [], 0.05)
            t0 = time.perf_counter()
            rx.poll(max_datagrams=batch)
            busy += time.perf_counter() - t0
        done = rx.counters["datagrams"]
        if busy > max_s:
            break
    tx.close()
    return done, busy


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--count", type=int, default=20000, help="datagrams per case (default 20000)")
    ap.add_argument("--batch", type=int, default=200, help="datagrams per send burst (default 200)")
    ap.add_argument("--max-seconds", type=float, default=5.0, help="receiver time cap per case")
    a = ap.parse_args(argv)
    n = max(100, a.count)
    key, wrong = generate_key(), generate_key()
    ts0 = unix_to_signing_timestamp(time.time())
    print(f"payload stream on loopback, {n} datagrams per case, batches of {a.batch}")

    # genuine signed HIGHRES_IMU
    genuine = signed_frames(key, n, ts0)
    with PayloadStreamReceiver(key, port=0) as rx:
        got, busy = pump(rx, genuine, a.batch, a.max_seconds)
        acc = rx.counters["accepted"]
        print(f"  genuine signed HIGHRES_IMU : {acc / busy:9.0f} accepted msgs/s  ({acc}/{got} accepted, "
              f"{1e6 * busy / got:.1f} us each)")  # fmt: skip

    # forged flood, with a genuine frame every 100 forged ones
    forged = signed_frames(wrong, n, ts0 + 3600 * 100_000)
    real = signed_frames(key, n // 100 + 1, ts0)
    mixed = []
    for i, f in enumerate(forged):
        mixed.append(f)
        if i % 100 == 0:
            mixed.append(real[i // 100])
    with PayloadStreamReceiver(key, port=0) as rx:
        got, busy = pump(rx, mixed, a.batch, a.max_seconds)
        bad, acc = rx.counters["bad_signature"], rx.counters["accepted"]
        real_set = set(real)
        sent_real = sum(1 for d in mixed[:got] if d in real_set)
        print(f"  forged flood (wrong key)   : {bad / busy:9.0f} forged msgs/s dropped  "
              f"({bad} dropped; genuine inside the flood accepted {acc}/{sent_real})")  # fmt: skip

    for name, data in (
        ("unsigned flood", unsigned_frames(n)),
        ("random garbage", [os.urandom(80) for _ in range(n)]),
    ):
        with PayloadStreamReceiver(key, port=0) as rx:
            got, busy = pump(rx, data, a.batch, a.max_seconds)
            print(f"  {name:<27}: {got / busy:9.0f} datagrams/s dropped  ({rx.rejected} rejected frames "
                  f"in {got} datagrams, {rx.counters['accepted']} accepted)")  # fmt: skip

    # the verifier alone (no socket, no decode)
    views = [split_frames(f)[0] for f in genuine]
    v = SignatureVerifier(key)
    t0 = time.perf_counter()
    for f in views:
        v.check_view(f)
    dt = time.perf_counter() - t0
    t0 = time.perf_counter()
    for f in genuine:
        split_frames(f)
    ds = time.perf_counter() - t0
    print(f"  verifier alone             : {len(views) / dt:9.0f} checks/s   split_frames alone: "
          f"{len(genuine) / ds:.0f} frames/s")  # fmt: skip

    # the node's cost (sensor models + pack + sign + sendto) per simulated second
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    node = PayloadImuNode(key, dest=s.getsockname(), sock=s, noise=ImuNoise())
    q, z3 = np.array([1.0, 0, 0, 0]), np.zeros(3)
    steps = 5000
    t0 = time.perf_counter()
    for k in range(steps):
        node.update(k * 1e-3, q, z3, z3, z3, z3)
    dt = time.perf_counter() - t0
    sent = sum(node.counters[k] for k in ("HEARTBEAT", "HIGHRES_IMU", "ODOMETRY"))
    print(f"  node at 1 kHz physics      : {1e6 * dt / steps:6.1f} us per update(), {1e6 * dt / sent:.1f} us per "
          f"datagram sent, {100 * dt / (steps * 1e-3):.1f} % of a core in real time")  # fmt: skip
    s.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
