"""Hand-made payload-stream frames for the fuzz and fault tests: genuine ones signed with our
``towline.mavlink_signing.sign`` at timestamps the test chooses (so replay, late and future
cases are exact), and the messages the receiver decodes."""

from __future__ import annotations

import time

from pymavlink.dialects.v20 import common as mavlink2

from towline.mavlink_signing import sign, unix_to_signing_timestamp

KEY = bytes(range(32))
WRONG_KEY = bytes(range(1, 33))
G = 9.81
TICK_S = 1e-5  # a signing timestamp tick


def imu_msg(xacc: float = 0.0, zacc: float = -G, gyro=(0.0, 0.0, 0.0), time_usec: int = 5):
    return mavlink2.MAVLink_highres_imu_message(time_usec, xacc, 0.0, zacc, *gyro, 0.18, 0.0, 0.45, 1013.25, 0.0, 0.0,
                                                15.0, 0x1BFF)  # fmt: skip


def odom_msg(pos=(1.0, 2.0, -3.0), q=(1.0, 0.0, 0.0, 0.0), vel=(0.1, 0.0, 0.0), omega=(0.0, 0.0, 0.0),
             time_usec: int = 7):  # fmt: skip
    cov = [1e-4] + [0.0] * 20
    return mavlink2.MAVLink_odometry_message(time_usec, 1, 12, *pos, list(q), *vel, *omega, cov, cov, 0, 5, 100)


class Signer:
    """A genuine sender: our ``sign`` with increasing timestamps (10 us apart by default)."""

    def __init__(self, key: bytes = KEY, sysid: int = 100, compid: int = 200, link_id: int = 0,
                 t0_unix_s: float | None = None) -> None:  # fmt: skip
        self.key, self.link_id = key, link_id
        self.mav = mavlink2.MAVLink(None, sysid, compid)
        self.ts = unix_to_signing_timestamp(time.time() if t0_unix_s is None else t0_unix_s)

    def __call__(self, msg, ts: int | None = None, key: bytes | None = None) -> bytes:
        raw = msg.pack(self.mav)  # unsigned: the MAVLink object has no signing state
        self.mav.seq = (self.mav.seq + 1) % 256
        if ts is None:
            self.ts += 1
            ts = self.ts
        return sign(raw, self.key if key is None else key, self.link_id, ts)
