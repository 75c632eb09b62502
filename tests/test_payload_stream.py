"""The payload node (sim_bridge.payload_imu) and the receiver (agents.payload_stream).

Real UDP sockets on loopback (everything is sent to 127.0.0.0/8), real pymavlink. Each test
binds its receivers to a kernel-chosen free port (port 0, then the others join that port with
SO_REUSEADDR/SO_REUSEPORT), so concurrent test runs never hear each other.
"""

from __future__ import annotations

import math
import select
import socket
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from agents.payload_stream import COV21_DIAGONAL, PayloadStreamReceiver, covariance21_to_matrix
from sim_bridge.payload_imu import (
    HIGHRES_IMU_FIELDS_UPDATED,
    ImuNoise,
    PayloadImuNode,
    covariance21_from_diagonal,
)
from towline.attitude import quat_multiply, quat_to_dcm
from towline.keys import generate_key
from towline.mavlink_signing import sign, split_frames, unix_to_signing_timestamp

G = 9.81
BCAST = "127.255.255.255"
UPRIGHT = np.array([1.0, 0.0, 0.0, 0.0])
YAW90 = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
ROLL90 = np.array([math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0])


# --- helpers --------------------------------------------------------------------------------


def circle_truth(t: float):
    """A consistent truth: 2 m circle at 0.5 rad/s, 2 m up, yawing with the motion."""
    w, r = 0.5, 2.0
    c, s = math.cos(w * t), math.sin(w * t)
    q = np.array([math.cos(w * t / 2), 0.0, 0.0, math.sin(w * t / 2)])
    pos = np.array([r * c, r * s, -2.0])
    vel = np.array([-r * w * s, r * w * c, 0.0])
    acc = np.array([-r * w * w * c, -r * w * w * s, 0.0])
    return q, pos, vel, np.array([0.0, 0.0, w]), acc


def at_rest(q=UPRIGHT, z=-2.0):
    return np.asarray(q, float), np.array([0.0, 0.0, z]), np.zeros(3), np.zeros(3), np.zeros(3)


def sink():
    """A socket that absorbs a node's datagrams when a test only reads its tap."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def sender() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    return s


def deliver(rx: PayloadStreamReceiver, datagrams, tx: socket.socket | None = None, timeout_s: float = 2.0) -> None:
    """Send datagrams to the receiver's port (broadcast) and poll until it has read them all."""
    own = tx is None
    tx = tx or sender()
    target = rx.counters["datagrams"] + len(datagrams)
    for d in datagrams:
        tx.sendto(d, (BCAST, rx.port))
    end = time.monotonic() + timeout_s
    while rx.counters["datagrams"] < target and time.monotonic() < end:
        select.select([rx], [], [], 0.05)
        rx.poll()
    if own:
        tx.close()
    assert rx.counters["datagrams"] == target, "loopback lost a datagram"


def drain(rxs, settle_s: float = 0.05) -> None:
    end = time.monotonic() + settle_s
    while time.monotonic() < end:
        for r in rxs:
            r.poll()
        time.sleep(0.002)


def drive_wall(node: PayloadImuNode, rxs, duration_s: float, t0_sim: float = 0.0, truth=circle_truth) -> float:
    """Call node.update() at 1 kHz of wall time (sim time = wall time) polling every receiver."""
    t0 = time.monotonic()
    k = 0
    while True:
        t = time.monotonic() - t0
        if t > duration_s:
            return t0_sim + t
        node.update(t0_sim + t, *truth(t0_sim + t))
        for r in rxs:
            r.poll()
        k += 1
        delay = t0 + k * 1e-3 - time.monotonic()
        if delay > 0:
            time.sleep(delay)


def decode_all(frames, key=None):
    """pymavlink's own decoder (and, with a key, its own signature check) over tapped frames."""
    mav = mavlink2.MAVLink(None)
    if key is not None:
        mav.signing.secret_key = key
    return [mav.decode(bytearray(f)) for f in frames]


def f32(x) -> float:
    return float(np.float32(x))


class Tap:
    """Records every datagram a node sends together with the node's simulation time."""

    def __init__(self) -> None:
        self.t = 0.0
        self.frames: list[bytes] = []
        self.times: list[float] = []

    def __call__(self, frame: bytes) -> None:
        self.frames.append(frame)
        self.times.append(self.t)


def drive_sim(node: PayloadImuNode, tap: Tap | None, t_end: float, dt: float = 1e-3, truth=circle_truth, t0=0.0):
    """Step the node in simulation time only (no sleeping): update at t0, t0+dt, ..., t_end."""
    n = int(round((t_end - t0) / dt))
    for k in range(n + 1):
        t = t0 + k * dt
        if tap is not None:
            tap.t = t
        node.update(t, *truth(t))


# --- (a) several receivers, rates -----------------------------------------------------------


def test_three_receivers_each_get_every_datagram_at_the_stated_rates():
    key = generate_key()
    first = PayloadStreamReceiver(key, port=0)
    port = first.port
    rxs = [first, PayloadStreamReceiver(key, port=port), PayloadStreamReceiver(key, port=port)]
    node = PayloadImuNode(key, dest=(BCAST, port), seed=1)
    try:
        drive_wall(node, rxs, 2.0)
        rates = [r.rates_hz() for r in rxs]  # right after the last poll: the window is the last 1 s
        drain(rxs)
    finally:
        node.close()
        for r in rxs:
            r.close()
    sent = node.counters
    # sim time == wall time, so over 2 s the node emits 2 s x rate (+-1 sample at the ends,
    # minus the samples still inside the 2 ms / 20 ms latency queues)
    assert abs(sent["HIGHRES_IMU"] - 500) <= 2 and abs(sent["ODOMETRY"] - 100) <= 2 and sent["HEARTBEAT"] == 2
    total = sent["HIGHRES_IMU"] + sent["ODOMETRY"] + sent["HEARTBEAT"]
    for r, rate in zip(rxs, rates, strict=True):
        # broadcast: every receiver gets every datagram once, nothing lost, nothing rejected
        assert r.counters["accepted"] == total and r.rejected == 0 and r.counters["dropped"] == 0
        assert r.counters["HIGHRES_IMU"] == sent["HIGHRES_IMU"] and r.counters["ODOMETRY"] == sent["ODOMETRY"]
        # 1 s window: 250 (50) samples +-1 at the window edges; a scheduling stall of the test
        # loop is caught up one sample per update, so allow 4 % (10 / 2 samples).
        assert 240.0 <= rate["HIGHRES_IMU"] <= 260.0, rate
        assert 48.0 <= rate["ODOMETRY"] <= 52.0, rate
        assert r.latest_imu is not None and r.latest_odometry is not None


# --- (b) forgeries ----------------------------------------------------------------------------


def test_unsigned_wrong_key_replayed_and_future_forgeries_are_rejected():
    key, wrong = generate_key(), generate_key()
    tap = Tap()
    rx = PayloadStreamReceiver(key, port=0)
    node = PayloadImuNode(key, dest=(BCAST, rx.port), seed=2, tap=tap)
    tx = sender()
    try:
        t = drive_wall(node, [rx], 0.8)
        drain([rx])
        n1 = rx.counters["accepted"]
        assert n1 == len(tap.frames) and rx.rejected == 0
        # unsigned, same ids
        with PayloadImuNode(None, dest=(BCAST, rx.port)) as unsigned_node:
            drive_sim(unsigned_node, None, 0.02)
        # wrong key, same ids and a current timestamp
        with PayloadImuNode(wrong, dest=(BCAST, rx.port)) as wrong_node:
            drive_sim(wrong_node, None, 0.02)
        drain([rx])
        n_unsigned = sum(unsigned_node.counters[k] for k in ("HEARTBEAT", "HIGHRES_IMU", "ODOMETRY"))
        n_wrong = sum(wrong_node.counters[k] for k in ("HEARTBEAT", "HIGHRES_IMU", "ODOMETRY"))
        assert n_unsigned >= 6 and n_wrong >= 6  # HB + 5 IMU (+ ODOMETRY) in 20 ms
        assert rx.counters["unsigned"] == n_unsigned and rx.counters["bad_signature"] == n_wrong
        # replays of captured genuine datagrams: the newest (exact duplicate) and one 0.7 s older
        deliver(rx, [tap.frames[-1], tap.frames[10]], tx)
        assert rx.counters["replayed"] == 2
        # a future forgery: the right ids, 1 h ahead, signed with the wrong key
        unsigned = mavlink2.MAVLink_highres_imu_message(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(
            mavlink2.MAVLink(None, 100, 200)
        )
        future = unix_to_signing_timestamp(time.time() + 3600)
        deliver(rx, [sign(unsigned, wrong, 0, future)], tx)
        assert rx.counters["bad_signature"] == n_wrong + 1
        # genuine traffic goes on being accepted, all of it
        before, sent_before = rx.counters["accepted"], len(tap.frames)
        drive_wall(node, [rx], 0.3, t0_sim=t)
        drain([rx])
        assert rx.counters["accepted"] - before == len(tap.frames) - sent_before > 50
        assert rx.counters["accepted"] == len(tap.frames) and rx.counters["late"] == 0
        assert rx.rejected == n_unsigned + n_wrong + 1 + 2
    finally:
        node.close()
        rx.close()
        tx.close()


def test_pymavlink_setup_signing_receiver_is_locked_out_by_one_forgery_ours_is_not(monkeypatch):
    # Why: documents the pymavlink 2.4.50 bug on the real socket path (mavutil + setup_signing):
    # it stores the forged frame's timestamp before checking the signature, so every genuine
    # frame after it is "Invalid signature" (for an hour); our receiver on the same port keeps going.
    monkeypatch.setenv("MAVLINK20", "1")
    from pymavlink import mavutil

    key, wrong = generate_key(), generate_key()
    ours = PayloadStreamReceiver(key, port=0)
    conn = mavutil.mavlink_connection(f"udpin:0.0.0.0:{ours.port}", dialect="common")
    conn.setup_signing(key, sign_outgoing=False)
    tap = Tap()
    node = PayloadImuNode(key, dest=(BCAST, ours.port), seed=3, tap=tap)

    def drain_pymavlink():
        good = bad = 0
        end = time.monotonic() + 0.1
        while time.monotonic() < end:
            try:
                m = conn.recv_msg()
            except mavlink2.MAVError:
                bad += 1
                continue
            if m is None:
                time.sleep(0.002)
            elif m.get_type() == "BAD_DATA":  # mavutil parses robustly: rejects come back as BAD_DATA
                bad += "Invalid signature" in str(m.reason)
            elif m.get_type() in ("HIGHRES_IMU", "ODOMETRY", "HEARTBEAT"):
                good += 1
        return good, bad

    try:
        t = drive_wall(node, [ours], 0.3)
        good1, bad1 = drain_pymavlink()
        drain([ours])
        assert good1 == len(tap.frames) and bad1 == 0  # pymavlink works on genuine traffic
        unsigned = mavlink2.MAVLink_highres_imu_message(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(
            mavlink2.MAVLink(None, 100, 200)
        )
        forged = sign(unsigned, wrong, 0, unix_to_signing_timestamp(time.time() + 3600))
        deliver(ours, [forged])
        n_before, sent_before = ours.counters["accepted"], len(tap.frames)
        drive_wall(node, [ours], 0.3, t0_sim=t)
        good2, bad2 = drain_pymavlink()
        drain([ours])
        sent = len(tap.frames) - sent_before
        assert sent > 50
        assert good2 == 0 and bad2 == sent + 1  # pymavlink: locked out (the forgery + every genuine frame)
        assert conn.mav.signing.badsig_count == sent + 1
        assert ours.counters["accepted"] - n_before == sent and ours.counters["bad_signature"] == 1
    finally:
        node.close()
        conn.close()
        ours.close()


# --- (c) late ---------------------------------------------------------------------------------


def test_out_of_order_genuine_packets_are_late_not_rejected():
    key = generate_key()
    tap, s = Tap(), sink()
    node = PayloadImuNode(key, dest=s.getsockname(), sock=None, tap=tap, seed=4)
    drive_sim(node, tap, 0.1)
    node.close()
    s.close()
    f = [x for x in tap.frames if split_frames(x)[0].msgid == 105]  # HIGHRES_IMU, 4 ms apart
    with PayloadStreamReceiver(key, port=0) as rx:
        deliver(rx, [f[0], f[1], f[3], f[2]])
        assert rx.counters["accepted"] == 3 and rx.counters["late"] == 1 and rx.rejected == 0
        assert rx.counters["dropped"] == 1  # seq gap 1 -> 3 (the frame came, but too late to use)
        assert rx.latest_imu.time_usec == decode_all([f[3]])[0].time_usec  # the late one did not replace it
        deliver(rx, [f[2]])  # the same late frame again is a replay
        assert rx.counters["replayed"] == 1 and rx.counters["late"] == 1
        deliver(rx, [f[4]])
        assert rx.counters["accepted"] == 4


# --- (d) malformed, NaN, unexpected sources ---------------------------------------------------


class _Signer:
    """A genuine signer (pymavlink's) with increasing timestamps, for hand-made messages."""

    def __init__(self, key, sysid=100, compid=200):
        self.mav = mavlink2.MAVLink(None, sysid, compid)
        self.mav.signing.secret_key = key
        self.mav.signing.sign_outgoing = True
        self.mav.signing.timestamp = unix_to_signing_timestamp(time.time())

    def __call__(self, msg) -> bytes:
        f = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return f


def _imu_msg(xacc=0.0):
    return mavlink2.MAVLink_highres_imu_message(5, xacc, 0, -G, 0, 0, 0, 0.18, 0, 0.45, 1013.25, 0, 0, 15, 0x1BFF)


def _odom_msg(q=(1.0, 0.0, 0.0, 0.0), vx=0.1, cov0=1e-4, frame_id=1):
    cov = [cov0] + [0.0] * 20
    return mavlink2.MAVLink_odometry_message(7, frame_id, 12, 1, 2, -3, list(q), vx, 0, 0, 0, 0, 0, cov, cov, 0, 5, 100)


def test_malformed_nan_and_unexpected_sources_are_dropped_and_counted():
    key = generate_key()
    sig = _Signer(key)
    other = _Signer(key, sysid=42)
    bad_crc = bytearray(sig(_imu_msg()))
    bad_crc[15] ^= 0xFF
    cases = {
        "random": b"\x17\x42" * 30,
        "empty": b"",
        "truncated": sig(_imu_msg())[:-3],
        "bad_crc": bytes(bad_crc),
        "nan_imu": sig(_imu_msg(float("nan"))),
        "inf_odom": sig(_odom_msg(vx=float("inf"))),
        "zero_quat": sig(_odom_msg(q=(0.0, 0.0, 0.0, 0.0))),
        "wrong_frame": sig(_odom_msg(frame_id=mavlink2.MAV_FRAME_GLOBAL)),
        "nan_cov_elsewhere": sig(mavlink2.MAVLink_odometry_message(
            7, 1, 12, 1, 2, -3, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [1e-4] + [float("nan")] * 20, [1e-4] * 21, 0, 5, 100)),
    }  # fmt: skip
    with PayloadStreamReceiver(key, port=0) as rx:
        deliver(rx, list(cases.values()))
        assert rx.counters["malformed"] == len(cases) and rx.counters["accepted"] == 0
        assert rx.latest_imu is None and rx.latest_odometry is None
        deliver(rx, [other(_imu_msg())])  # genuinely signed, but not the payload node
        assert rx.counters["unexpected_source"] == 1
        # NaN in the first covariance element is MAVLink's "unknown", not an error
        deliver(rx, [sig(_odom_msg(cov0=float("nan"))), sig(_imu_msg(0.5))])
        assert rx.counters["accepted"] == 2 and rx.latest_odometry.pose_covariance is None
        assert rx.latest_imu.accel_m_s2[0] == 0.5
        assert rx.rejected == len(cases) + 1
        with pytest.raises(ValueError):
            rx.latest_imu.accel_m_s2[0] = 1.0  # samples are read-only


_KEY_FUZZ = bytes(range(32))
_fuzz_signer = _Signer(_KEY_FUZZ)
_GOOD = [_fuzz_signer(_imu_msg()), _fuzz_signer(_odom_msg())]


def _datagrams():
    mutated = st.tuples(st.sampled_from(_GOOD), st.integers(0, 200), st.integers(1, 255)).map(
        lambda a: a[0][: a[1] % len(a[0])] + bytes([a[0][a[1] % len(a[0])] ^ a[2]]) + a[0][a[1] % len(a[0]) + 1 :]
    )
    spliced = st.tuples(st.sampled_from(_GOOD), st.binary(max_size=40), st.sampled_from(_GOOD)).map(
        lambda a: a[0] + a[1] + a[2]
    )
    truncated = st.tuples(st.sampled_from(_GOOD), st.integers(0, 120)).map(lambda a: a[0][: a[1]])
    return st.one_of(st.binary(max_size=300), mutated, spliced, truncated)


@pytest.fixture(scope="module")
def fuzz_rx():
    rx = PayloadStreamReceiver(_KEY_FUZZ, port=0)
    tx = sender()
    yield rx, tx
    tx.close()
    rx.close()


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture])  # fmt: skip
@given(_datagrams())
def test_fuzz_receiver_never_raises_and_counts_everything(fuzz_rx, data):
    # Why: 300 hostile datagrams (random, bit-flipped, spliced, truncated genuine frames) through
    # the real socket: no exception, each datagram read once, every frame in it counted.
    rx, tx = fuzz_rx
    keys = ("accepted", "late", "unsigned", "bad_signature", "replayed", "malformed", "unexpected_source")
    before = sum(rx.counters[k] for k in keys)
    n_items = max(1, len(split_frames(data)))
    deliver(rx, [data], tx)
    assert sum(rx.counters[k] for k in keys) - before == n_items
    for s in (rx.latest_imu, rx.latest_odometry):
        if s is not None:
            assert all(np.all(np.isfinite(v)) for v in vars(s).values() if isinstance(v, np.ndarray))


# --- (e) sensor models ----------------------------------------------------------------------


def _run_tapped(noise: ImuNoise, t_end: float, truth, key=None, dt=1e-3, **kw):
    tap, s = Tap(), sink()
    node = PayloadImuNode(key, dest=s.getsockname(), noise=noise, tap=tap, **kw)
    drive_sim(node, tap, t_end, dt=dt, truth=truth)
    node.close()
    s.close()
    return node, tap, decode_all(tap.frames, key)


def _of(msgs, name):
    return [m for m in msgs if m.get_type() == name]


def test_noise_statistics_match_the_configuration():
    noise = ImuNoise(accel_bias_rw_m_s2_per_sqrt_s=0.0, gyro_bias_rw_rad_s_per_sqrt_s=0.0)
    _, _, msgs = _run_tapped(noise, 16.0, lambda t: at_rest(), dt=0.004, odom_rate_hz=250.0, seed=5)
    imu, odo = _of(msgs, "HIGHRES_IMU"), _of(msgs, "ODOMETRY")
    assert len(imu) >= 3990 and len(odo) >= 3990
    acc = np.array([[m.xacc, m.yacc, m.zacc] for m in imu])
    gyr = np.array([[m.xgyro, m.ygyro, m.zgyro] for m in imu])
    mag = np.array([[m.xmag, m.ymag, m.zmag] for m in imu])
    pos = np.array([[m.x, m.y, m.z] for m in odo])
    vel = np.array([[m.vx, m.vy, m.vz] for m in odo])
    # attitude error vector: 2 * vector part of q_true^-1 q_meas (q_true = identity here)
    att = np.array([2.0 * np.array(m.q[1:]) * np.sign(m.q[0]) for m in odo])
    # N ~ 4000 per axis: the sample std has a relative standard error 1/sqrt(2N) = 1.1 %; 5 % is > 4 sigma.
    for x, std, mean in [
        (acc, noise.accel_white_m_s2, [0, 0, -G]),
        (gyr, noise.gyro_white_rad_s, [0, 0, 0]),
        (mag, noise.mag_white_gauss, [0.18, 0.0, 0.45]),
        (pos, noise.position_white_m, [0, 0, -2.0]),
        (vel, noise.velocity_white_m_s, [0, 0, 0]),
        (att, math.radians(noise.attitude_white_deg), [0, 0, 0]),
    ]:
        np.testing.assert_allclose(x.std(axis=0, ddof=1), std, rtol=0.05)
        # the mean: within 5 standard errors of the truth (+ float32 rounding, ~1e-6)
        np.testing.assert_allclose(x.mean(axis=0), mean, atol=5 * std / math.sqrt(len(x)) + 1e-6)


def test_bias_random_walk_increments_and_variance_growth():
    rw_a, rw_g = 1e-4, 1e-5  # the defaults
    noise = ImuNoise(accel_white_m_s2=0.0, gyro_white_rad_s=0.0)
    dt = 0.004
    _, _, msgs = _run_tapped(noise, 16.0, lambda t: at_rest(), dt=dt, seed=6)
    imu = _of(msgs, "HIGHRES_IMU")
    acc_xy = np.array([[m.xacc, m.yacc] for m in imu])  # truth 0: the readings are the bias
    gyr = np.array([[m.xgyro, m.ygyro, m.zgyro] for m in imu])
    # independent Gaussian increments of variance rw^2 dt; N = 8000 / 12000 increments:
    # the variance estimate's relative standard error is sqrt(2/N) <= 1.6 %, so 8 % tolerance.
    for x, rw in ((acc_xy, rw_a), (gyr, rw_g)):
        d = np.diff(x, axis=0).ravel()
        assert abs(np.var(d) / (rw * rw * dt) - 1.0) < 0.08
        lag1 = np.corrcoef(np.diff(x, axis=0)[1:, 0], np.diff(x, axis=0)[:-1, 0])[0, 1]
        assert abs(lag1) < 0.06  # independent increments (SE 1/sqrt(4000) = 1.6 %)
    # variance across an ensemble grows like rw^2 t (and does not depend on the sample rate):
    # 200 nodes x 3 axes at 25 Hz; the variance estimate over 600 walks has a 5.8 % standard
    # error, so 25 % tolerance.
    s = sink()
    nodes = [PayloadImuNode(None, dest=s.getsockname(), sock=s, seed=100 + i, imu_rate_hz=25.0, odom_rate_hz=0.01,
                            heartbeat_rate_hz=0.01) for i in range(200)]  # fmt: skip
    var_at = {}
    for k in range(101):
        t = k * 0.04
        for n in nodes:
            n.update(t, *at_rest())
        if k in (25, 100):
            b = np.array([n.accel_bias_m_s2 for n in nodes]).ravel()
            var_at[t] = np.mean(b * b)
    for n in nodes:
        n.close()
    s.close()
    for t, v in var_at.items():
        assert abs(v / (rw_a * rw_a * t) - 1.0) < 0.25, (t, v)


def test_specific_force_magnetometer_and_barometer_are_exact_without_noise():
    cases = [  # (attitude, world accel) -> specific force in FRD (independent, by reasoning)
        (UPRIGHT, [0, 0, 0], [0, 0, -G]),  # at rest upright: the accelerometer reads -g on z
        (ROLL90, [0, 0, 0], [0, -G, 0]),  # rolled 90 deg right: "up" is body -y
        (UPRIGHT, [0, 0, G], [0, 0, 0]),  # free fall reads zero
        (UPRIGHT, [0, 0, -1.0], [0, 0, -G - 1.0]),  # accelerating upward
        (YAW90, [2.0, 0, 0], [0, -2.0, -G]),  # facing east, accelerating north: to the left
    ]
    for q, a, f in cases:
        _, _, msgs = _run_tapped(ImuNoise.none(), 0.0, lambda t, q=q, a=a: (q, np.zeros(3), np.zeros(3), np.zeros(3),
                                                                          np.array(a, float)))  # fmt: skip
        m = _of(msgs, "HIGHRES_IMU")[0]
        np.testing.assert_allclose([m.xacc, m.yacc, m.zacc], f, atol=1e-5)  # float32 of ~10: 1e-6
    # the magnetometer: R^T m_world; facing east the north component appears on body -y
    _, _, msgs = _run_tapped(ImuNoise.none(), 0.0, lambda t: at_rest(YAW90, z=-1000.0))
    m = _of(msgs, "HIGHRES_IMU")[0]
    np.testing.assert_allclose([m.xmag, m.ymag, m.zmag], [0.0, -0.18, 0.45], atol=1e-6)
    # ISA at 1000 m: 898.746 hPa, 8.5 degC; every field but diff_pressure flagged
    assert abs(m.abs_pressure - 898.746) < 0.01 and abs(m.temperature - 8.5) < 1e-4
    assert abs(m.pressure_alt - 1000.0) < 1e-3 and m.fields_updated == HIGHRES_IMU_FIELDS_UPDATED == 0x1BFF
    _, _, msgs = _run_tapped(ImuNoise.none(), 0.0, lambda t: at_rest(z=0.0))
    m = _of(msgs, "HIGHRES_IMU")[0]
    assert abs(m.abs_pressure - 1013.25) < 1e-3 and abs(m.temperature - 15.0) < 1e-5


def test_odometry_velocity_is_in_body_axes_and_the_covariance_layout():
    # facing east (yaw 90 deg), moving north at 1 m/s: in FRD that is 1 m/s to the left (-y)
    truth = lambda t: (YAW90, np.array([1.0, 2.0, -3.0]), np.array([1.0, 0, 0]), np.array([0.1, 0.2, 0.3]),  # noqa: E731
                       np.zeros(3))  # fmt: skip
    _, _, msgs = _run_tapped(ImuNoise.none(), 0.0, truth)
    o = _of(msgs, "ODOMETRY")[0]
    assert (o.frame_id, o.child_frame_id) == (mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD)
    np.testing.assert_allclose([o.vx, o.vy, o.vz], [0.0, -1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose([o.x, o.y, o.z], [1.0, 2.0, -3.0], atol=1e-6)
    np.testing.assert_allclose(o.q, YAW90, atol=1e-7)
    np.testing.assert_allclose([o.rollspeed, o.pitchspeed, o.yawspeed], [0.1, 0.2, 0.3], atol=1e-7)
    # covariances: MAVLink's row-major upper triangle, built here from the spec's wording
    # ("first six entries are the first ROW, next five entries are the second ROW, ...")
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    M = A + A.T
    np.testing.assert_array_equal(covariance21_to_matrix([M[i, j] for i in range(6) for j in range(i, 6)]), M)
    assert COV21_DIAGONAL == tuple(i * 6 - i * (i - 1) // 2 for i in range(6))
    n = ImuNoise()
    _, _, msgs = _run_tapped(n, 0.02, truth)  # the default 20 ms pose latency
    o = _of(msgs, "ODOMETRY")[0]
    var_att = math.radians(n.attitude_white_deg) ** 2
    np.testing.assert_allclose(covariance21_to_matrix(o.pose_covariance),
                               np.diag([n.position_white_m**2] * 3 + [var_att] * 3), rtol=1e-6)  # fmt: skip
    np.testing.assert_allclose(
        covariance21_to_matrix(o.velocity_covariance),
        np.diag([n.velocity_white_m_s**2] * 3 + [n.odom_rate_white_rad_s**2] * 3),
        rtol=1e-6,
    )
    assert covariance21_from_diagonal(range(6)) == [0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 2, 0, 0, 0, 3, 0, 0, 4, 0, 5]


def test_general_attitude_velocity_is_R_transpose_v():
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        v = rng.normal(size=3)
        _, _, msgs = _run_tapped(ImuNoise.none(), 0.0, lambda t, q=q, v=v: (q, np.zeros(3), v, np.zeros(3),
                                                                            np.zeros(3)))  # fmt: skip
        o = _of(msgs, "ODOMETRY")[0]
        Rq = quat_to_dcm(np.array(o.q))
        np.testing.assert_allclose(Rq @ [o.vx, o.vy, o.vz], v, atol=1e-6)  # back to world = the truth


def test_rates_latency_timestamps_identity_and_determinism():
    key = generate_key()
    base = 1.75e9
    node, tap, msgs = _run_tapped(ImuNoise(), 10.0, circle_truth, key=key, seed=7, timestamp_base_unix_s=base)
    c = node.counters
    # 10 s of sim time: 2501 IMU samples at t = 0, 4 ms, ..., 10 s (the last still in its 2 ms
    # latency), 501 ODOMETRY (the last 20 ms ones still queued), 11 HEARTBEATs at t = 0..10 s.
    assert c["HIGHRES_IMU"] == 2500 and c["ODOMETRY"] == 500 and c["HEARTBEAT"] == 11
    assert c["send_errors"] == c["imu_skipped"] == c["odom_skipped"] == 0
    # latency: sent exactly 2 ms / 20 ms after the sample time (the update grid is 1 ms)
    for m, t_sent in zip(msgs, tap.times, strict=True):
        if m.get_type() == "HIGHRES_IMU":
            assert abs(t_sent - m.time_usec * 1e-6 - 0.002) < 1e-6
        elif m.get_type() == "ODOMETRY":
            assert abs(t_sent - m.time_usec * 1e-6 - 0.020) < 1e-6
    # identity: an onboard sensor node, sysid 100, compid MAV_COMP_ID_IMU
    hb = _of(msgs, "HEARTBEAT")[0]
    assert (hb.type, hb.autopilot) == (18, 8) and (hb.get_srcSystem(), hb.get_srcComponent()) == (100, 200)
    # signing timestamps: the sim clock mapped onto the epoch, strictly increasing; seq contiguous
    views = [split_frames(f)[0] for f in tap.frames]
    ts = np.array([v.timestamp for v in views])
    assert np.all(np.diff(ts) > 0)
    expected = unix_to_signing_timestamp(base) + np.array(tap.times) * 1e5
    assert np.all(np.abs(ts - expected) <= 10)  # <= 100 us: the +1 tick tie-breaks of same-step messages
    assert all((b.seq - a.seq) % 256 == 1 for a, b in zip(views, views[1:], strict=False))
    # same seed and clock: identical bytes; another seed: different noise
    _, tap2, _ = _run_tapped(ImuNoise(), 1.0, circle_truth, key=key, seed=7, timestamp_base_unix_s=base)
    _, tap3, _ = _run_tapped(ImuNoise(), 1.0, circle_truth, key=key, seed=8, timestamp_base_unix_s=base)
    assert tap2.frames == tap.frames[: len(tap2.frames)] and tap3.frames[1] != tap2.frames[1]


def test_unsigned_node_sends_unsigned_frames():
    _, tap, _ = _run_tapped(ImuNoise(), 0.1, circle_truth, key=None)
    assert tap.frames and not any(split_frames(f)[0].signed for f in tap.frames)


def test_non_finite_truth_is_never_sent():
    bad = lambda t: (UPRIGHT, np.array([np.nan, 0, 0]), np.zeros(3), np.zeros(3), np.zeros(3))  # noqa: E731
    node, tap, msgs = _run_tapped(ImuNoise(), 0.05, bad)
    assert node.counters["nonfinite_truth"] > 0 and all(m.get_type() == "HEARTBEAT" for m in msgs)


def test_decode_round_trip_equals_what_the_node_encoded():
    # Why: what an agent reads is what the node packed, to float32 precision (the wire type).
    key = generate_key()
    with PayloadStreamReceiver(key, port=0) as rx:
        node = PayloadImuNode(key, dest=(BCAST, rx.port), seed=9)
        for k in range(200):
            t = k * 1e-3
            node.update(t, *circle_truth(t))
            rx.poll()
        node.close()
        drain([rx])
        imu, odo = node.last_sent["HIGHRES_IMU"], node.last_sent["ODOMETRY"]
        s, o = rx.latest_imu, rx.latest_odometry
    assert s.time_usec == imu.time_usec and o.time_usec == odo.time_usec
    assert list(s.accel_m_s2) == [f32(imu.xacc), f32(imu.yacc), f32(imu.zacc)]
    assert list(s.gyro_rad_s) == [f32(imu.xgyro), f32(imu.ygyro), f32(imu.zgyro)]
    assert list(s.mag_gauss) == [f32(imu.xmag), f32(imu.ymag), f32(imu.zmag)]
    assert s.abs_pressure_hPa == f32(imu.abs_pressure) and s.fields_updated == imu.fields_updated
    assert list(o.position_m) == [f32(odo.x), f32(odo.y), f32(odo.z)]
    q32 = np.array([f32(x) for x in odo.q])
    np.testing.assert_allclose(o.quat_wxyz, q32 / np.linalg.norm(q32), rtol=0, atol=1e-12)
    assert list(o.velocity_body_m_s) == [f32(odo.vx), f32(odo.vy), f32(odo.vz)]
    assert list(o.omega_rad_s) == [f32(odo.rollspeed), f32(odo.pitchspeed), f32(odo.yawspeed)]
    assert list(o.pose_covariance) == [f32(x) for x in odo.pose_covariance]
    assert (o.reset_counter, o.estimator_type, o.quality) == (0, mavlink2.MAV_ESTIMATOR_TYPE_GPS_INS, 100)
    # and the world velocity recovered from the sample matches the truth within the noise (5 sigma)
    q_true, _, v_true, _, _ = circle_truth(odo.time_usec * 1e-6)
    assert np.all(np.abs(o.velocity_world_m_s - v_true) < 5 * 0.02 + 0.02)
    err = quat_multiply(np.array([q_true[0], *(-q_true[1:])]), o.quat_wxyz)
    assert 2 * math.degrees(np.linalg.norm(err[1:])) < 5 * 0.2 * math.sqrt(3)


def test_wire_decode_agrees_with_pymavlink_including_truncated_payloads():
    # Why: the receiver unpacks HIGHRES_IMU and ODOMETRY straight from the payload with the dialect's struct
    # layout (payload_stream._Wire) instead of pymavlink's decode; both must give the same values, bit for bit
    # (same float32 -> double conversion), also when MAVLink 2 has cut the payload's trailing zero bytes.
    key = generate_key()
    rng = np.random.default_rng(5)
    tx = mavlink2.MAVLink(None, srcSystem=100, srcComponent=200)
    tx.signing.secret_key, tx.signing.sign_outgoing = key, True
    tx.signing.timestamp = unix_to_signing_timestamp(time.time())
    ref = mavlink2.MAVLink(None)
    truncated = {"HIGHRES_IMU": 0, "ODOMETRY": 0}
    with PayloadStreamReceiver(key, port=0) as rx:
        for k in range(400):
            f = rng.uniform(-50.0, 50.0, 40)
            if k % 2:  # zero the last fields: MAVLink 2 truncates the payload
                f[-25:] = 0.0
            if k % 4 < 2:
                msg = mavlink2.MAVLink_highres_imu_message(
                    int(rng.integers(0, 2**63)), *f[:13], int(rng.integers(0, 2**16)) if k % 2 == 0 else 0, 0
                )
            else:
                q = rng.normal(size=4)
                q /= np.linalg.norm(q)
                pose_cov = [float("nan"), *f[:20]] if k % 8 == 2 else list(f[:21])
                vel_cov = list(f[19:40]) if k % 2 == 0 else [0.0] * 21
                x, y, z, vx, vy, vz, p, qq, r = f[21:30]
                msg = mavlink2.MAVLink_odometry_message(
                    time_usec=int(rng.integers(0, 2**63)), frame_id=mavlink2.MAV_FRAME_LOCAL_NED,
                    child_frame_id=mavlink2.MAV_FRAME_BODY_FRD, x=x, y=y, z=z, q=list(q), vx=vx, vy=vy, vz=vz,
                    rollspeed=p, pitchspeed=qq, yawspeed=r, pose_covariance=pose_cov, velocity_covariance=vel_cov,
                    reset_counter=k % 256, estimator_type=k % 8, quality=0 if k % 2 else 50,
                )  # fmt: skip
            frame = msg.pack(tx)
            tx.seq = (tx.seq + 1) % 256
            view = split_frames(frame)[0]
            truncated[msg.get_type()] += view.payload_len < type(msg).unpacker.size
            m = ref.decode(bytearray(frame))
            rx.feed(frame, time.monotonic())
            if m.get_type() == "HIGHRES_IMU":
                s = rx.latest_imu
                assert (s.time_usec, s.fields_updated) == (m.time_usec, m.fields_updated)
                assert [*s.accel_m_s2, *s.gyro_rad_s, *s.mag_gauss] == [m.xacc, m.yacc, m.zacc, m.xgyro, m.ygyro,
                                                                        m.zgyro, m.xmag, m.ymag, m.zmag]  # fmt: skip
                assert (s.abs_pressure_hPa, s.pressure_alt_m, s.temperature_degC) == (
                    m.abs_pressure, m.pressure_alt, m.temperature)  # fmt: skip
            else:
                o = rx.latest_odometry
                assert o.time_usec == m.time_usec
                assert [*o.position_m, *o.velocity_body_m_s, *o.omega_rad_s] == [
                    m.x, m.y, m.z, m.vx, m.vy, m.vz, m.rollspeed, m.pitchspeed, m.yawspeed]  # fmt: skip
                np.testing.assert_allclose(o.quat_wxyz, np.array(m.q) / np.linalg.norm(m.q), rtol=0, atol=1e-15)
                if math.isnan(m.pose_covariance[0]):
                    assert o.pose_covariance is None
                else:
                    assert list(o.pose_covariance) == list(m.pose_covariance)
                assert list(o.velocity_covariance) == list(m.velocity_covariance)
                assert (o.reset_counter, o.estimator_type, o.quality) == (m.reset_counter, m.estimator_type, m.quality)
    assert rx.counters["accepted"] == 400 and rx.counters["malformed"] == 0
    assert truncated["HIGHRES_IMU"] > 50 and truncated["ODOMETRY"] > 50  # the zero-padding path was exercised
