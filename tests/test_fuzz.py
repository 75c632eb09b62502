"""Malformed input everywhere (issue 7): the parsers of every process, fuzzed.

Targets, each fed bytes directly (the socket is not what is under test; real sockets are only
bound on 127.0.0.1 where a constructor needs one):

* the agents' payload-stream receiver (``PayloadStreamReceiver.feed``) and its verifier,
* the embedded autopilot's inbound handling (``EmbeddedAutopilot.feed`` + ``update``),
* a leader's GCS command link (``CommandReceiver.poll``, through loopback),
* the monitor's bookkeeping (``MonitorState.feed_datagram``),
* the run's logger (``BusRecorder.handle``).

What every test asserts: no exception escapes; every frame (receiver) or datagram (others) is
counted exactly once (the counters add up to what was sent); no non-finite number reaches a
payload sample, a VehicleCommand or an agent's acceleration setpoint. Hypothesis runs the
derandomised profile of conftest.py; the number of examples is stated on each test (3,360
generated examples, most of them several datagrams, plus ~1,650 exhaustive cases: every
truncation length of two genuine frames and every bit of a signed frame and of a setpoint).
The whole file takes 6-40 s on a loaded 2-core machine.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from frames import KEY, WRONG_KEY, Signer, imu_msg, odom_msg
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2
from sitl_helpers import free_port_bases, make_autopilot, make_vehicle

from agents.payload_stream import PayloadStreamReceiver
from mission.bus_log import BusRecorder
from mission.monitor import MonitorState, render
from sim_bridge.autopilot import MASK_ACCELERATION, MASK_POSITION, MASK_VELOCITY
from towline.mavlink_signing import HEADER_LEN_V2, TIMESTAMP_TICKS_PER_S, split_frames
from towline.payload import E3

VERDICTS = ("accepted", "late", "unsigned", "bad_signature", "replayed", "malformed", "unexpected_source")
SLOW_OK = [HealthCheck.too_slow, HealthCheck.function_scoped_fixture, HealthCheck.data_too_large]
f32 = st.floats(width=32)  # every float32, NaN and +-inf included: what a MAVLink float field can carry
u32 = st.integers(0, 2**32 - 1)


def _verdict_total(rx: PayloadStreamReceiver) -> int:
    return sum(rx.counters[k] for k in VERDICTS)


def _frames_in(datagram: bytes) -> int:
    return max(1, len(split_frames(datagram)))  # an empty datagram is one malformed item


def _assert_samples_finite(rx: PayloadStreamReceiver) -> None:
    for s in (rx.latest_imu, rx.latest_odometry):
        if s is None:
            continue
        for v in vars(s).values():
            if isinstance(v, np.ndarray):
                assert np.all(np.isfinite(v)), s
            elif isinstance(v, float):
                assert math.isfinite(v), s


def _receiver() -> PayloadStreamReceiver:
    return PayloadStreamReceiver(KEY, port=0, bind_addr="127.0.0.1")


@pytest.fixture
def rx():
    """One receiver for a whole test (hypothesis reuses it across examples: assert on deltas)."""
    r = _receiver()
    yield r
    r.close()


def _delta(rx: PayloadStreamReceiver, datagram: bytes) -> dict[str, int]:
    before = {k: rx.counters[k] for k in VERDICTS}
    rx.feed(datagram, 0.0)
    return {k: rx.counters[k] - before[k] for k in VERDICTS}


# ============================================================================= payload stream

_SIGNER = Signer(KEY)
GOOD_IMU = _SIGNER(imu_msg(0.3))
GOOD_ODOM = _SIGNER(odom_msg())


@settings(max_examples=400, suppress_health_check=SLOW_OK)
@given(st.lists(st.binary(max_size=400), min_size=1, max_size=5))
def test_receiver_random_bytes(rx, datagrams):
    before = _verdict_total(rx)
    for d in datagrams:
        rx.feed(d, 0.0)
    assert _verdict_total(rx) - before == sum(_frames_in(d) for d in datagrams)
    assert rx.counters["accepted"] == 0  # random bytes are never a signed frame (2^-48)
    _assert_samples_finite(rx)


def test_receiver_every_truncation_of_a_genuine_frame(rx):
    # Exhaustive: each genuine frame cut at every length 0..len-1 (~200 cases), alone and with a
    # valid frame in front (which must still be accepted: a damaged tail does not spoil it).
    n = 0
    for good in (GOOD_IMU, GOOD_ODOM):
        for cut in range(len(good)):
            before = _verdict_total(rx)
            rx.feed(good[:cut], 0.0)
            assert rx.counters["accepted"] == 0 and _verdict_total(rx) - before == 1
            n += 1
    assert rx.counters["malformed"] == n
    s = Signer(KEY)
    for cut in range(1, len(GOOD_IMU)):
        acc = rx.counters["accepted"]
        rx.feed(s(imu_msg()) + GOOD_IMU[:cut], 0.0)
        assert rx.counters["accepted"] == acc + 1
    assert rx.counters["malformed"] == n + len(GOOD_IMU) - 1


def test_receiver_every_bit_flip_of_a_genuine_frame(rx):
    # Exhaustive over every bit of a signed HIGHRES_IMU frame (~600 flips). A flip in what the
    # CRC covers (header, payload, CRC) must fail the CRC; a flip in the signature block (not
    # covered by the CRC) must fail the signature. Nothing damaged is ever accepted.
    frame = GOOD_IMU
    crc_end = HEADER_LEN_V2 + frame[1] + 2
    for bit in range(8 * len(frame)):
        damaged = bytearray(frame)
        damaged[bit // 8] ^= 1 << (bit % 8)
        before = {k: rx.counters[k] for k in VERDICTS}
        rx.feed(bytes(damaged), 0.0)
        delta = {k: rx.counters[k] - before[k] for k in VERDICTS}
        assert delta["accepted"] == 0 and delta["late"] == 0, bit
        assert sum(delta.values()) == _frames_in(bytes(damaged))
        if bit // 8 >= crc_end:
            assert delta == dict.fromkeys(VERDICTS, 0) | {"bad_signature": 1}, bit
        else:
            assert delta["malformed"] >= 1 and delta["bad_signature"] == 0, bit
    assert rx.latest_imu is None


def _imu_fields():
    return st.tuples(*[f32] * 9, f32, f32, f32, f32)


@settings(max_examples=400, suppress_health_check=SLOW_OK)
@given(_imu_fields())
def test_receiver_signed_imu_with_any_field_values(rx, v):
    # Genuine signature, any float32 in every field: accepted only if every field is finite and
    # within the physical bounds the loop can use; otherwise malformed. Independent oracle.
    msg = mavlink2.MAVLink_highres_imu_message(1, *v, 0x1BFF)
    ok = all(math.isfinite(x) for x in v) and max(map(abs, v[0:3])) <= 2000.0 and max(map(abs, v[3:6])) <= 100.0
    d = _delta(rx, _SIGNER(msg))
    assert d == dict.fromkeys(VERDICTS, 0) | {"accepted" if ok else "malformed": 1}, v
    _assert_samples_finite(rx)


@settings(max_examples=400, suppress_health_check=SLOW_OK)
@given(st.tuples(*[f32] * 13), st.sampled_from([None, "unit"]), st.tuples(f32, f32))
def test_receiver_signed_odometry_with_any_field_values(rx, v, unit, cov0):
    pos, q, vel, omega = v[0:3], list(v[3:7]), v[7:10], v[10:13]
    if unit and all(math.isfinite(x) for x in q) and 1e-3 < math.sqrt(sum(x * x for x in q)) < 1e18:
        n = math.sqrt(sum(x * x for x in q))
        q = [float(np.float32(x / n)) for x in q]
    cov = [cov0[0]] + [cov0[1]] * 20
    msg = mavlink2.MAVLink_odometry_message(1, 1, 12, *pos, q, *vel, *omega, cov, cov, 0, 0, 0)
    finite = all(math.isfinite(x) for x in (*pos, *q, *vel, *omega))
    ok = (finite and abs(math.sqrt(sum(x * x for x in q)) - 1.0) <= 1e-3 and max(map(abs, pos)) <= 1e6
          and max(map(abs, vel)) <= 1e3 and max(map(abs, omega)) <= 100.0
          and (math.isnan(cov0[0]) or (math.isfinite(cov0[0]) and math.isfinite(cov0[1]))))  # fmt: skip
    d = _delta(rx, _SIGNER(msg))
    assert d == dict.fromkeys(VERDICTS, 0) | {"accepted" if ok else "malformed": 1}, (v, q, cov0)
    _assert_samples_finite(rx)


@settings(max_examples=200, suppress_health_check=SLOW_OK)
@given(st.integers(1, 255), st.integers(0, 255), st.booleans())
def test_receiver_unexpected_sources(rx, sysid, compid, signed):
    s = Signer(KEY, sysid=sysid, compid=compid)
    frame = s(imu_msg()) if signed else imu_msg().pack(mavlink2.MAVLink(None, sysid, compid))
    expected = "accepted" if (sysid, compid) == (100, 200) and signed else (
        "unsigned" if (sysid, compid) == (100, 200) else "unexpected_source")  # fmt: skip
    assert _delta(rx, frame) == dict.fromkeys(VERDICTS, 0) | {expected: 1}


# A hostile sequence: every step is one frame, and a model says what the receiver must answer.
_ACTIONS = st.lists(
    st.one_of(
        st.tuples(st.just("genuine"), st.integers(1, 3000)),  # next genuine frame, dt in ticks (10 us)
        st.tuples(st.just("reordered"), st.integers(1, 80_000)),  # a genuine frame from up to 0.8 s back
        st.tuples(st.just("replay"), st.integers(0, 50)),  # re-send the k-th newest genuine frame
        st.tuples(st.just("wrong_key"), st.integers(-(10**6), 10**12)),  # forged, any timestamp offset
        st.tuples(st.just("future_forgery"), st.integers(10**5, 2**47)),  # forged, far ahead
        st.tuples(st.just("unsigned"), st.just(0)),
        st.tuples(st.just("other_link"), st.integers(1, 255)),  # genuine, another link_id: its own stream
    ),
    min_size=1,
    max_size=40,
)


@settings(max_examples=300, suppress_health_check=SLOW_OK)
@given(_ACTIONS)
def test_receiver_replay_forgery_and_lockout_model(actions):
    # Why: the verifier's contract as an executable model: per-(sysid, compid, link_id) replay
    # windows that only genuine frames create or advance; a forged future timestamp (pymavlink
    # 2.4.50's lockout) never stops the genuine stream; replays of anything seen are REPLAYED;
    # a never-seen genuine frame inside the late window (0.5 s) is LATE, beyond it REPLAYED.
    with _receiver() as rx:
        _replay_model(rx, actions)


def _replay_model(rx: PayloadStreamReceiver, actions) -> None:
    window = int(0.5 * TIMESTAMP_TICKS_PER_S)
    sig = Signer(KEY)
    t0 = sig.ts
    last: dict[int, int] = {}  # link_id -> newest accepted timestamp
    sent: list[bytes] = []
    expected = dict.fromkeys(VERDICTS, 0)
    for kind, arg in actions:
        link = 0
        if kind == "genuine":
            ts = last.get(0, t0) + arg
            frame = sig(imu_msg(), ts=ts)
        elif kind == "reordered":
            ts = max(1, last.get(0, t0) - arg)
            frame = sig(imu_msg(), ts=ts)
        elif kind == "replay":
            if not sent:
                continue
            frame = sent[-1 - arg % len(sent)]
            ts = None
        elif kind in ("wrong_key", "future_forgery"):
            ts = max(0, last.get(0, t0) + arg)
            frame = sig(imu_msg(), ts=ts, key=WRONG_KEY)
        elif kind == "unsigned":
            frame = imu_msg().pack(mavlink2.MAVLink(None, 100, 200))
        else:
            link = arg
            other = Signer(KEY, link_id=link)
            ts = last.get(link, t0) + 1
            frame = other(imu_msg(), ts=ts)
        # the model
        if kind in ("wrong_key", "future_forgery"):
            v = "bad_signature"
        elif kind == "unsigned":
            v = "unsigned"
        elif kind == "replay":
            v = "replayed"
        elif link not in last or ts > last[link]:
            v = "accepted"
            last[link] = ts
        elif last[link] - ts > window:
            v = "replayed"
        else:
            v = "late"
        if v in ("accepted", "late"):
            sent.append(frame)
        expected[v] += 1
        rx.feed(frame, 0.0)
        assert {k: rx.counters[k] for k in VERDICTS} == expected, (kind, arg)
    # and after all of it the genuine stream still gets through
    acc = rx.counters["accepted"]
    rx.feed(sig(imu_msg(), ts=max(last.values(), default=t0) + 1), 0.0)
    assert rx.counters["accepted"] == acc + 1


# ============================================================================= agent: stream -> setpoint


@pytest.fixture(scope="module")
def agent_chain():
    """A leader's and a follower's laws as the agent process runs them (compiled once)."""
    from agents.laws.setup import agent_layout
    from agents.uav_law import AgentLaw
    from mission.catalog import load_scenario

    sc = load_scenario("ch5_three_leaders_ten_followers", ["agents.n_followers=3"])
    lay = agent_layout(sc)
    laws = []
    for row in (int(lay.leader_rows[0]), int(lay.follower_rows[0])):
        law = AgentLaw(sc, row)
        law.warm_up()
        laws.append(law)
    return sc, laws


# signed frames whose every field is within the receiver's bounds, so they are accepted
_bounded = st.floats(-1e3, 1e3, width=32)
_quat = st.tuples(*[st.floats(-1.0, 1.0, width=32)] * 4).filter(lambda q: sum(x * x for x in q) > 1e-2)


@settings(max_examples=60, suppress_health_check=SLOW_OK)
@given(st.tuples(*[_bounded] * 3), _quat, st.tuples(*[_bounded] * 3), st.tuples(*[st.floats(-100, 100, width=32)] * 3),
       st.tuples(*[st.floats(-2000, 2000, width=32)] * 3), st.tuples(*[st.floats(-100, 100, width=32)] * 3),
       st.integers(0, 10**7))  # fmt: skip
def test_extreme_but_accepted_stream_never_gives_a_non_finite_setpoint(agent_chain, pos, q, vel, omega, acc, gyro,
                                                                       dt_us):  # fmt: skip
    # Why: the receiver's bounds are what stands between the wire and the laws. Anything it
    # accepts, however extreme, must give a finite acceleration setpoint after the agent's own
    # chain (estimator -> laws -> limit_accel), for a leader and for a follower.
    from agents.estimation import PayloadEstimator
    from agents.limits import limit_accel

    sc, laws = agent_chain
    n = math.sqrt(sum(x * x for x in q))
    s = Signer(KEY)
    with PayloadStreamReceiver(KEY, port=0, bind_addr="127.0.0.1") as r:
        r.feed(s(odom_msg(pos, [x / n for x in q], vel, omega, time_usec=1_000_000)), 0.0)
        r.feed(s(imu_msg(acc[0], acc[2], gyro, time_usec=1_000_000 + dt_us)), 0.0)
        assert r.counters["accepted"] == 2, r.counters
        est = PayloadEstimator(gravity_m_s2=sc.payload.gravity_m_s2)
        est.update_imu_derivative(1.0, np.zeros(3))
        est.update_imu_derivative(r.latest_imu.time_usec * 1e-6, np.asarray(r.latest_imu.gyro_rad_s))
        meas = est.measurement(r.latest_odometry, r.latest_imu)
    if meas is None:  # a pose older than max_pose_age_s: no estimate (the agent holds)
        return
    g, m = sc.payload.gravity_m_s2, sc.vehicles.mass_kg
    for law in laws:
        saved = (law.state, law._t_last)
        law.start(meas)
        F, e = law.force(1.0, meas, 0.01, np.asarray(pos, float) + [0.0, 0.0, -1.0], np.zeros(3))
        law.state, law._t_last = saved
        a = limit_accel(F / m + g * E3, g, sc.vehicles.max_thrust_N / m, sc.vehicles.max_tilt_deg)
        assert np.all(np.isfinite(a)), (law.is_leader, F, a)


# ============================================================================= embedded autopilot


@pytest.fixture(scope="module")
def autopilot():
    bases = free_port_bases(1, start=47000)  # loopback, far from every standard SITL port
    veh = make_vehicle((0.0, 0.0, -3.0))
    ap = make_autopilot(0, veh, start_armed=True, gcs_remote_port=bases["gcs_local_base"] + 5, **bases)
    ap.update(0.0, veh.state())
    modes_seen: set[str] = set()
    yield ap, veh, modes_seen
    assert "OFFBOARD" in modes_seen, modes_seen  # the fuzzed setpoints did reach the offboard controller
    ap.close()


_CLIENT = mavlink2.MAVLink(None, srcSystem=245, srcComponent=190)


def _pack(msg) -> bytes:
    b = msg.pack(_CLIENT)
    _CLIENT.seq = (_CLIENT.seq + 1) % 256
    return b


def _setpoints():
    masks = st.one_of(st.sampled_from([MASK_POSITION, MASK_VELOCITY, MASK_ACCELERATION]), st.integers(0, 0xFFFF))
    local = st.builds(
        lambda tgt, frame, mask, v: mavlink2.MAVLink_set_position_target_local_ned_message(0, tgt, 1, frame, mask, *v),
        st.sampled_from([0, 1, 2, 255]), st.sampled_from([1, 8, 0, 7]), masks, st.tuples(*[f32] * 11),
    )  # fmt: skip
    att = st.builds(
        lambda tgt, mask, q, r, thr: mavlink2.MAVLink_set_attitude_target_message(0, tgt, 1, mask, list(q), *r, thr),
        st.sampled_from([0, 1, 3]), st.integers(0, 255), st.tuples(*[f32] * 4), st.tuples(*[f32] * 3), f32,
    )  # fmt: skip
    cmd = st.builds(
        lambda tgt, c, p: mavlink2.MAVLink_command_long_message(tgt, 1, c, 0, *p),
        st.sampled_from([0, 1, 9]), st.sampled_from([400, 176, 22, 21, 192, 179, 185, 511, 512, 520, 401, 1, 65535]),
        st.tuples(*[f32] * 7),
    )  # fmt: skip
    cmd_int = st.builds(
        lambda c, f, p, xy, z: mavlink2.MAVLink_command_int_message(1, 1, f, c, 0, 0, *p, *xy, z),
        st.sampled_from([192, 179, 22, 176]), st.integers(0, 20), st.tuples(*[f32] * 4),
        st.tuples(st.integers(-2**31, 2**31 - 1), st.integers(-2**31, 2**31 - 1)), f32,
    )  # fmt: skip
    param = st.builds(lambda name, v, t: mavlink2.MAVLink_param_set_message(1, 1, name, v, t),
                      st.sampled_from([b"MPC_XY_P", b"COM_OF_LOSS_T", b"MPC_USE_HTE", b"NOPE", b""]), f32,
                      st.integers(0, 10))  # fmt: skip
    # the mode switches that put what follows through the offboard controller or the auto modes
    modes = st.sampled_from([(129, 6, 0), (129, 4, 3), (129, 4, 2), (129, 4, 6)]).map(
        lambda mode: mavlink2.MAVLink_command_long_message(1, 1, 176, 0, *mode, 0, 0, 0, 0)
    )
    return st.one_of(local, att, cmd, cmd_int, param, modes)


def _datagram():
    msgs = st.lists(_setpoints(), min_size=1, max_size=3).map(lambda ms: b"".join(_pack(m) for m in ms))
    cut = st.tuples(_setpoints(), st.integers(0, 60)).map(lambda a: _pack(a[0])[: a[1]])
    flip = st.tuples(_setpoints(), st.integers(0, 10**4)).map(
        lambda a: (lambda b, i: b[:i] + bytes([b[i] ^ (1 << (a[1] % 8))]) + b[i + 1:])(_pack(a[0]), a[1] // 8 % len(
            _pack(a[0]))))  # fmt: skip
    return st.one_of(msgs, msgs, st.binary(max_size=300), cut, flip)


@settings(max_examples=500, suppress_health_check=SLOW_OK)
@given(st.lists(_datagram(), min_size=1, max_size=6))
def test_autopilot_inbound_never_raises_and_never_commands_nan(autopilot, datagrams):
    ap, veh, modes_seen = autopilot
    link = ap.offboard_link
    for d in datagrams:
        seen = ap.messages_received + sum(ap.rejected.values())
        ap.feed(link, d)
        # every datagram leaves a trace: a message handled or a rejection counted (never silence)
        assert ap.messages_received + sum(ap.rejected.values()) > seen
        ap._t += 0.004
        cmd = ap.update(ap._t, veh.state())
        veh.step(0.004, cmd, np.zeros(3))
        assert ap.handler_errors == 0
        assert np.all(np.isfinite(cmd.force_N)) and math.isfinite(cmd.yaw_rad), cmd
        assert float(np.linalg.norm(cmd.force_N)) <= ap.max_thrust_N * (1 + 1e-9)
        modes_seen.add(ap.nav_state)
        if cmd.attitude_wxyz is not None:
            assert np.all(np.isfinite(cmd.attitude_wxyz)) and 0.0 <= cmd.thrust_fraction <= 1.0
        assert all(math.isfinite(v) for v in ap.params.values())


@settings(max_examples=200, suppress_health_check=SLOW_OK)
@given(st.integers(0, 255), st.integers(0, 255), st.sampled_from(["local", "attitude", "command", "param"]))
def test_autopilot_counts_and_ignores_other_targets(autopilot, tsys, tcomp, kind):
    ap, veh, _ = autopilot
    if tsys in (0, ap.sysid) and tcomp in (0, 1):
        tsys = ap.sysid + 1  # make it someone else's
    msg = {
        "local": lambda: mavlink2.MAVLink_set_position_target_local_ned_message(0, tsys, tcomp, 1, MASK_VELOCITY, 0, 0,
                                                                                0, 5.0, 0, 0, 0, 0, 0, 0, 0),
        "attitude": lambda: mavlink2.MAVLink_set_attitude_target_message(0, tsys, tcomp, 7, [1, 0, 0, 0], 0, 0, 0, 1.0),
        "command": lambda: mavlink2.MAVLink_command_long_message(tsys, tcomp, 400, 0, 0, 21196, 0, 0, 0, 0, 0),
        "param": lambda: mavlink2.MAVLink_param_set_message(tsys, tcomp, b"MPC_XY_P", 4.0, 9),
    }[kind]()  # fmt: skip
    before = (ap.rejected["other_target"], ap.last_setpoint_t, ap.armed, ap.param("MPC_XY_P"), ap.datagrams_sent)
    ap.feed(ap.offboard_link, _pack(msg))
    after = (ap.rejected["other_target"], ap.last_setpoint_t, ap.armed, ap.param("MPC_XY_P"), ap.datagrams_sent)
    assert after == (before[0] + 1, *before[1:])  # counted once, nothing changed, nothing answered


def test_autopilot_bit_flips_never_reach_a_handler(autopilot):
    # Exhaustive over every bit of one setpoint frame: MAVLink's CRC must catch every flip (a
    # damaged setpoint is never handled), and each damaged datagram is counted.
    ap, veh, _ = autopilot
    frame = _pack(mavlink2.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, MASK_VELOCITY, 0, 0, 0, 1.0, 0,
                                                                         0, 0, 0, 0, 0, 0))  # fmt: skip
    for bit in range(8 * len(frame)):
        d = bytearray(frame)
        d[bit // 8] ^= 1 << (bit % 8)
        handled, rejected = ap.messages_received, sum(ap.rejected.values())
        ap.feed(ap.offboard_link, bytes(d))
        assert ap.messages_received == handled, bit
        assert sum(ap.rejected.values()) > rejected, bit


# ============================================================================= leaders: the GCS command link


@pytest.fixture(scope="module")
def command_rx():
    import socket

    from agents.command_link import CommandReceiver

    rx = CommandReceiver(KEY, sysid=1, port=0, geofence_m=30.0, bind_addr="127.0.0.1")
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    yield rx, tx
    assert rx.counters["accepted"] > 0 and rx.counters["denied"] > 0  # both outcomes were exercised
    tx.close()
    rx.close()


_GCS = Signer(KEY, sysid=255, compid=190)


def _command_datagram():
    flyable = st.tuples(*[st.floats(-20, 20, width=32)] * 3, *[st.floats(-1.75, 1.75, width=32)] * 3,
                        st.floats(0, 1e4, width=32))  # fmt: skip
    params = st.one_of(st.tuples(*[f32] * 7), flyable)
    cmd_ids = st.sampled_from([31010, 31010, 31010, 400, 176, 0])
    targets = st.tuples(st.sampled_from([0, 0, 1, 2, 255]), st.sampled_from([191, 191, 0, 1, 200]))
    genuine = st.builds(lambda c, t, p: _GCS(mavlink2.MAVLink_command_long_message(*t, c, 0, *p)), cmd_ids, targets,
                        params)  # fmt: skip
    forged = st.builds(
        lambda p, dt: _GCS(mavlink2.MAVLink_command_long_message(0, 191, 31010, 0, *p), ts=_GCS.ts + dt, key=WRONG_KEY),
        params,
        st.integers(-(10**6), 2**46),
    )
    unsigned = st.builds(lambda p: mavlink2.MAVLink_command_long_message(0, 191, 31010, 0, *p).pack(
        mavlink2.MAVLink(None, 255, 190)), params)  # fmt: skip
    damaged = st.tuples(genuine, st.integers(0, 10**4)).map(
        lambda a: a[0][: a[1] % len(a[0])] + bytes([a[0][a[1] % len(a[0])] ^ 0x10]) + a[0][a[1] % len(a[0]) + 1 :]
    )
    return st.one_of(genuine, genuine, forged, unsigned, damaged, st.binary(max_size=120))


@settings(max_examples=300, suppress_health_check=SLOW_OK)
@given(st.lists(_command_datagram(), min_size=1, max_size=4))
def test_leader_command_link_survives_anything_and_counts_every_frame(command_rx, datagrams):
    import select

    rx, tx = command_rx
    keys = [k for k in rx.counters if k != "datagrams"]
    before = sum(rx.counters[k] for k in keys)
    n_items = 0
    got = []
    for d in datagrams:
        tx.sendto(d, ("127.0.0.1", rx.port))
        select.select([rx.sock], [], [], 1.0)
        got += rx.poll(0.0)
        n_items += _frames_in(d)
    assert sum(rx.counters[k] for k in keys) - before == n_items  # each frame counted exactly once
    for c in got:  # whatever is accepted is a change the leaders can fly
        vals = (*c.position_m, *c.rotation_vector_rad, c.t_activate_s)
        assert all(math.isfinite(v) for v in vals), c
        assert float(np.linalg.norm(c.position_m)) <= 30.0 and c.angle_rad <= math.pi + 1e-6 and c.t_activate_s >= 0


# ============================================================================= monitor and logger


def _bus(sysid, compid, build) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return build(mav).pack(mav)


def _bus_message():
    names = st.one_of(st.sampled_from([b"est_mrp", b"est_pos", b"pl_pos", b"ref_mrp", b"v00_pos", b"v-1_pos",
                                       b"vab_pos", b"v99_pos", b"rtf", b""]), st.binary(max_size=10))  # fmt: skip
    src = st.tuples(st.sampled_from([1, 2, 5, 250, 255, 0]), st.sampled_from([1, 191, 0, 200]))
    vect = st.builds(lambda s, n, t, v: _bus(*s, lambda m: m.debug_vect_encode(n, t, *v)), src, names,
                     st.integers(0, 2**64 - 1), st.tuples(f32, f32, f32))  # fmt: skip
    nvf = st.builds(lambda s, n, v: _bus(*s, lambda m: m.named_value_float_encode(0, n, v)), src, names, f32)
    hb = st.builds(lambda s, cm, bm: _bus(*s, lambda m: m.heartbeat_encode(2, 12, bm, cm, 4)), src, u32,
                   st.integers(0, 255))  # fmt: skip
    lpos = st.builds(lambda s, v: _bus(*s, lambda m: m.local_position_ned_encode(0, *v, 0, 0, 0)), src,
                     st.tuples(f32, f32, f32))  # fmt: skip
    return st.one_of(vect, nvf, hb, lpos)


def _bus_datagram():
    whole = st.lists(_bus_message(), min_size=1, max_size=4).map(b"".join)
    cut = st.tuples(_bus_message(), st.integers(0, 40)).map(lambda a: a[0][: a[1]])
    return st.one_of(whole, whole, cut, st.binary(max_size=200))


def _state_is_finite(state: MonitorState) -> bool:
    arrays = [v.position_m for v in state.vehicles.values() if v.position_m is not None]
    arrays += list(state.payload.values()) + [e for d in state.estimates.values() for e in d.values()]
    return all(np.all(np.isfinite(a)) for a in arrays) and all(math.isfinite(x) for x in state.health.values())


@settings(max_examples=300, suppress_health_check=SLOW_OK)
@given(st.lists(_bus_datagram(), min_size=1, max_size=8))
def test_monitor_state_survives_anything_on_the_bus(datagrams):
    state = MonitorState()
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    for d in datagrams:
        state.feed_datagram(parser, d, 1.0)
    assert _state_is_finite(state)
    assert all(1 <= s < 250 for s in state.estimates)  # estimates only from agents
    text = render(state, 2.0)  # the view renders whatever is there
    d = state.disagreement()
    assert d is None or math.isfinite(d)
    assert isinstance(text, str)


@settings(max_examples=300, suppress_health_check=SLOW_OK)
@given(st.lists(_bus_datagram(), min_size=1, max_size=8))
def test_logger_records_only_finite_rows_and_counts_every_drop(datagrams):
    rec = BusRecorder()
    n_vect = 0
    for k, d in enumerate(datagrams):
        rec.handle(d, 0.1 * k)
        parser = mavlink2.MAVLink(None)
        parser.robust_parsing = True
        n_vect += sum(1 for m in (parser.parse_buffer(d) or []) if m.get_type() == "DEBUG_VECT")
    c = rec.counters
    assert c["datagrams"] == len(datagrams)
    # every DEBUG_VECT decoded is either a row or exactly one of the drop counters
    assert c["rows"] + c["nonfinite"] + c["unexpected_source"] + c["implausible_time"] == n_vect
    assert len(rec.rows) == c["rows"]
    assert all(all(math.isfinite(x) for x in (r[0], *r[3:])) for r in rec.rows)
    assert math.isfinite(rec.sim_time_s) and rec.sim_time_s <= 2.0 * 0.1 * len(datagrams) + 1.0


def test_logger_ignores_a_forged_far_future_server_clock():
    # Why: the launcher fixes the mission start from the server's clock on the (unsigned) bus; a
    # forged far-future time must not postpone the mission, and the genuine clock goes on.
    rec = BusRecorder()
    for k in range(10):
        rec.handle(_bus(250, 1, lambda m, k=k: m.debug_vect_encode(b"pl_pos", int(k * 0.05e6), 0, 0, 0)), k * 0.05)
    rec.handle(_bus(250, 1, lambda m: m.debug_vect_encode(b"pl_pos", 10**15, 0, 0, 0)), 0.5)
    rec.handle(_bus(250, 1, lambda m: m.debug_vect_encode(b"pl_pos", int(0.55e6), 0, 0, 0)), 0.55)
    assert rec.counters["implausible_time"] == 1
    assert rec.sim_time_s == pytest.approx(0.55)


def test_a_late_reader_takes_the_running_clock_after_two_readings_agree():
    # Why: `towline reference --in` joins a run whose clock is long past zero (it read the clock fine at
    # mission t = 8 s and timed out at 26 s, when the zero-start check had to wait ~13 s of wall time);
    # a lone forged reading must not set it, and two readings that disagree start the check again.
    rec = BusRecorder(late_join=True)

    def clock(t_s, wall_s):
        rec.handle(_bus(250, 1, lambda m: m.debug_vect_encode(b"pl_pos", int(t_s * 1e6), 0, 0, 0)), wall_s)

    clock(1e9, 0.0)  # forged: a candidate only
    assert rec.sim_time_s == 0.0
    clock(40.0, 0.05)  # genuine, behind the candidate: rejected, and now itself the candidate
    assert rec.sim_time_s == 0.0 and rec.counters["implausible_time"] == 1
    clock(40.05, 0.1)  # agrees with the candidate (0.05 s in 0.05 s of wall time)
    assert rec.sim_time_s == pytest.approx(40.05)
    clock(41.0, 0.15)  # from here the ordinary check: 0.95 s ahead in 0.05 s is within the 1 s slack
    clock(1e9, 0.2)
    assert rec.sim_time_s == pytest.approx(41.0) and rec.counters["implausible_time"] == 2


def test_float_fields_carry_any_float32():
    # the strategies above draw float32: what pack() can carry (a float64 beyond it raises in
    # pymavlink before anything is sent, so it cannot reach a receiver)
    with pytest.raises((struct.error, OverflowError)):
        imu_msg(1e300).pack(mavlink2.MAVLink(None, 100, 200))
