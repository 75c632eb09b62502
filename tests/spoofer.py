"""A rogue process on the run's network (issue 7's attack): it floods the payload-stream port with
forged traffic claiming a wild payload motion.

    python tests/spoofer.py [--rate 3000] [--seconds S] [--port 14650] [--dest 127.255.255.255]

Per second, ``rate`` datagrams in all, a quarter each of:
- unsigned HIGHRES_IMU / ODOMETRY from the payload node's ids (100, 200): 5 g, 3 rad/s, the payload 20 m away,
- the same signed with a wrong key, timestamps a year in the future (pymavlink 2.4.50's lockout),
- genuine frames captured from the stream and sent again later (replays),
- random bytes (sometimes with a MAVLink magic byte first).
It prints what it sent as JSON at exit.  Loopback only.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import socket
import sys
import time

from pymavlink.dialects.v20 import common as mavlink2

from towline.keys import generate_key
from towline.mavlink_signing import signing_mavlink, unix_to_signing_timestamp

PAYLOAD_IDS = (100, 200)


def _wild_messages(t_us: int) -> list:
    imu = mavlink2.MAVLink_highres_imu_message(
        t_us, 49.0, -30.0, 5.0, 3.0, -3.0, 3.0, 0.2, 0.0, 0.4, 1013.0, 0.0, 20.0, 25.0, 0x1FFF, 0
    )
    odom = mavlink2.MAVLink_odometry_message(
        t_us, mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD, 20.0, -15.0, -30.0, [0.0, 1.0, 0.0, 0.0],
        8.0, -8.0, 4.0, 3.0, -3.0, 3.0, [float("nan")] * 21, [float("nan")] * 21, 0, 0, 100,
    )  # fmt: skip
    return [imu, odom]


def _forged_datagrams(rate_hz: float, seconds: float) -> tuple[list[bytes], list[bytes]]:
    """The unsigned and the wrong-key datagrams of a whole flood, built before it starts (in send order, the
    wild messages' time fields on the flood's schedule): packing and signing in the send loop cost the
    attacker a quarter of a core, taken from the agents it attacks on a two-core test host (a real attacker
    runs on its own machine)."""
    unsigned = mavlink2.MAVLink(None, srcSystem=PAYLOAD_IDS[0], srcComponent=PAYLOAD_IDS[1])
    future = unix_to_signing_timestamp(time.time() + 365 * 86400.0)
    forged = signing_mavlink(generate_key(), *PAYLOAD_IDS, timestamp=future)
    plain, signed = [], []
    for j in range(int(rate_hz * seconds) // 4 + 1):  # one of each per four datagrams
        t_us = int(4 * j / rate_hz * 1e6) + 10_000_000
        msg = _wild_messages(t_us)[j % 2]
        plain.append(msg.pack(unsigned))
        signed.append(msg.pack(forged))
    return plain, signed


def flood(rate_hz: float, seconds: float, dest: tuple[str, int], listen_port: int | None = None) -> dict:
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    out.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    captured: list[bytes] = []
    cap = None
    if listen_port is not None:  # capture genuine frames to replay them
        cap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        cap.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        cap.bind(("0.0.0.0", listen_port))
        cap.setblocking(False)
    plain, signed = _forged_datagrams(rate_hz, seconds)
    sent = {"unsigned": 0, "wrong_key_future": 0, "replayed": 0, "random": 0, "send_errors": 0}
    rng = random.Random(7)
    burst = max(1, int(rate_hz / 500.0))  # datagrams per wake-up: a sleep per datagram costs more than the send
    period = burst / rate_hz
    t0 = time.monotonic()
    next_t = t0
    k = 0
    while time.monotonic() - t0 < seconds:
        if cap is not None:
            for _ in range(50):
                try:
                    captured.append(cap.recv(4096))
                except BlockingIOError:
                    break
            del captured[:-500]
        for _ in range(burst):
            kind = k % 4
            if kind == 0:
                data, key = plain[min(k // 4, len(plain) - 1)], "unsigned"
            elif kind == 1:
                data, key = signed[min(k // 4, len(signed) - 1)], "wrong_key_future"
            elif kind == 2 and len(captured) > 100:
                data, key = captured[rng.randrange(len(captured) - 100)], "replayed"  # at least ~0.3 s old
            else:
                n = rng.randrange(1, 300)
                data = (b"\xfd" if rng.random() < 0.5 else b"") + os.urandom(n)
                key = "random"
            try:
                out.sendto(data, dest)
                sent[key] += 1
            except OSError:
                sent["send_errors"] += 1
            k += 1
        next_t += period
        delay = next_t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    out.close()
    if cap is not None:
        cap.close()
    sent["total"] = sum(v for kk, v in sent.items() if kk != "send_errors")
    sent["seconds"] = time.monotonic() - t0
    return sent


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=3000.0)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--port", type=int, default=14650)
    ap.add_argument("--dest", default="127.255.255.255")
    args = ap.parse_args()
    if not args.dest.startswith("127."):
        print("spoofer: loopback destinations only", file=sys.stderr)
        return 2
    print(json.dumps(flood(args.rate, args.seconds, (args.dest, args.port), listen_port=args.port)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
