"""The network-fault layer (towline.faults) and the payload-stream receiver behind it.

Independent answers: the binomial distribution of the drop count, the delay bounds the spec
states, and the receiver's own verdicts (a reordered genuine frame is LATE, never rejected).
No sockets are needed to exercise the model; the receiver tests bind 127.0.0.1 port 0.
"""

from __future__ import annotations

import math
import time

import pytest
from frames import KEY, Signer, imu_msg

from agents.payload_stream import PayloadStreamReceiver
from towline.faults import FaultInjector, FaultSpec, parse_fault_spec, parse_fault_specs, stream_seed
from towline.scenario import ScenarioError


def test_spec_parser_round_trip_and_defaults():
    s = parse_fault_spec("drop=0.05,delay_ms=20,jitter_ms=5")
    assert s == FaultSpec("payload", 0.05, 20.0, 5.0, None) and s.active
    assert parse_fault_spec("drop=5%") == FaultSpec(drop=0.05)
    assert parse_fault_spec(" vehicle: delay_ms = 50 , seed=3 ") == FaultSpec("vehicle", 0.0, 50.0, 0.0, 3)
    assert not parse_fault_spec("drop=0").active
    for spec in (s, FaultSpec("vehicle", 0.2, 0.0, 7.5, 11)):
        assert parse_fault_spec(spec.text()) == spec
    both = parse_fault_specs(["drop=0.1", "vehicle:delay_ms=5"])
    assert set(both) == {"payload", "vehicle"}


@pytest.mark.parametrize(
    "text, key, snippets",
    [
        ("drop=1.5", "drop", ("1.5", "0..1")),
        ("drop=-0.1", "drop", ("0..1",)),
        ("drop=150%", "drop", ("percentage",)),
        ("drop=lots", "drop", ("not a number",)),
        ("drop=nan", "drop", ("not finite",)),
        ("delay_ms=-5", "delay_ms", ("-5", ">= 0")),
        ("jitter_ms=1e9", "jitter_ms", ("out of range", "10000")),
        ("seed=1.5", "seed", ("integer",)),
        ("latency=20", "latency", ("unknown key", "drop", "delay_ms", "jitter_ms")),
        ("drop", "drop", ("KEY=VALUE",)),
        ("", "spec", ("KEY=VALUE",)),
        ("radio:drop=0.1", "stream", ("'radio'", "payload", "vehicle")),
        ("drop=0.1,drop=0.2", "drop", ("twice",)),
    ],
)
def test_bad_specs_name_the_key_and_what_is_allowed(text, key, snippets):
    with pytest.raises(ScenarioError) as info:
        parse_fault_spec(text)
    e = info.value
    assert e.source == "--fault" and e.key == key
    for s in snippets:
        assert s in e.problem, (s, e.problem)
    assert "\n" not in str(e)


def test_same_stream_twice_is_an_error():
    with pytest.raises(ScenarioError, match="given twice"):
        parse_fault_specs(["drop=0.1", "payload:delay_ms=3"])


def test_drop_rate_is_binomial():
    # Why: N Bernoulli(p) drops; the count is Binomial(N, p). 5 standard deviations: a false
    # failure has probability ~6e-7, and the derandomised seed makes the run reproducible anyway.
    N = 20_000
    for p in (0.0, 0.05, 0.2):
        f = FaultInjector(FaultSpec(drop=p), seed=stream_seed(FaultSpec(drop=p), 1, 0))
        kept = sum(f.offer(i, i * 1e-3) for i in range(N))
        dropped = N - kept
        sd = math.sqrt(N * p * (1 - p))
        assert abs(dropped - N * p) <= 5 * sd + 1e-9, (p, dropped)
        assert f.counters["dropped"] == dropped
        assert len(f.release(math.inf)) == kept
        assert f.counters["offered"] == f.counters["dropped"] + f.counters["released"] + f.pending


def test_delay_and_jitter_bounds_and_uniformity():
    d, j = 0.020, 0.005
    f = FaultInjector(FaultSpec(delay_ms=d * 1e3, jitter_ms=j * 1e3), seed=7)
    N = 5000
    for i in range(N):
        f.offer(i, i * 1e-3)
    assert f.release(d - 1e-9) == []  # nothing is due before the fixed delay
    out = f.release(math.inf)
    lags = [t - item * 1e-3 for t, item in out]
    assert len(out) == N and f.counters["delayed"] == N
    assert all(d - 1e-12 <= lag <= d + j + 1e-12 for lag in lags)
    # uniform on [d, d + j]: mean d + j/2 with sd j/sqrt(12)/sqrt(N); 5 sd
    mean = sum(lags) / N
    assert abs(mean - (d + j / 2)) <= 5 * j / math.sqrt(12 * N)
    # release order is by time, and with 5 ms jitter on 1 ms spacing datagrams are reordered
    times = [t for t, _ in out]
    assert times == sorted(times)
    items = [item for _, item in out]
    assert items != sorted(items)


def test_no_fault_is_a_pass_through_and_seeds_make_streams_independent():
    f = FaultInjector(FaultSpec(), seed=0)
    assert f.offer("a", 1.0) and f.release(1.0) == [(1.0, "a")]
    spec = FaultSpec(drop=0.5)
    a, b, a2 = (FaultInjector(spec, stream_seed(spec, 0, k)) for k in (0, 1, 0))
    pat = [[x.offer(i, 0.0) for i in range(200)] for x in (a, b, a2)]
    assert pat[0] == pat[2] and pat[0] != pat[1]  # same (seed, uav) repeats; another UAV draws its own


def test_receiver_counts_reordered_genuine_frames_as_late_not_rejected():
    # Why: with 20 ms of jitter on frames 4 ms apart, the fault layer reorders them; the receiver
    # must accept the newest, count the overtaken ones as late and reject nothing, and every
    # frame offered must be accounted for exactly once.
    spec = FaultSpec(drop=0.05, delay_ms=10.0, jitter_ms=20.0)
    fault = FaultInjector(spec, seed=3)
    sig = Signer(KEY)
    with PayloadStreamReceiver(KEY, port=0, bind_addr="127.0.0.1", fault=fault) as rx:
        N = 2000
        for k in range(N):
            t = k * 0.004
            sig.ts += 400  # 4 ms of signing clock per frame
            rx.feed(sig(imu_msg(time_usec=int(t * 1e6)), ts=sig.ts), t)
        rx.release_due(math.inf)  # what the next polls would release
        c = rx.counters
        assert c["fault_dropped"] == fault.counters["dropped"] > 0
        assert rx.rejected == 0
        assert c["late"] > 0.05 * N  # substantial reordering ...
        assert c["accepted"] + c["late"] == N - c["fault_dropped"]  # ... and nothing counted twice
        assert c["datagrams"] == N - c["fault_dropped"]
        # the sample kept is the newest frame sent (nothing overtakes the last one by more than
        # the jitter), and its arrival time is its release time: sent + 10..30 ms
        last_sent = (N - 1) * 0.004
        assert rx.latest_imu.time_usec >= int((last_sent - 0.020) * 1e6)
        assert last_sent - 0.020 + 0.010 <= rx.latest_imu.arrival_s <= last_sent + 0.030


def test_receiver_delay_shifts_arrival_time():
    fault = FaultInjector(FaultSpec(delay_ms=30.0), seed=0)
    sig = Signer(KEY)
    with PayloadStreamReceiver(KEY, port=0, bind_addr="127.0.0.1", fault=fault) as rx:
        assert rx.feed(sig(imu_msg()), 1.0) == 0  # held back
        assert rx.latest_imu is None and fault.pending == 1
        assert rx.release_due(1.0299) == 0
        assert rx.release_due(1.031) == 1
        assert rx.latest_imu.arrival_s == pytest.approx(1.030)


def test_vehicle_link_fault_drops_and_delays_on_the_simulation_clock():
    # The server-side fault layer (--fault vehicle:...): what the autopilot's offboard link
    # receives is dropped or handled later on the simulation clock. Private loopback ports.
    import socket
    import time

    from pymavlink.dialects.v20 import common as mavlink2
    from sitl_helpers import free_port_bases, make_autopilot, make_vehicle

    from sim_bridge.autopilot import MASK_VELOCITY

    def setpoint():
        return mavlink2.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, MASK_VELOCITY, 0, 0, 0, 1.0, 0, 0,
                                                                      0, 0, 0, 0, 0)  # fmt: skip

    client = mavlink2.MAVLink(None, 245, 190)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for spec, expect in ((FaultSpec("vehicle", drop=1.0), "dropped"), (FaultSpec("vehicle", delay_ms=100.0), "late")):
        bases = free_port_bases(1, start=47400)
        fault = FaultInjector(spec, seed=1)
        ap = make_autopilot(0, make_vehicle((0.0, 0.0, -3.0)), start_armed=True, offboard_fault=fault,
                            gcs_remote_port=bases["gcs_local_base"] + 5, **bases)  # fmt: skip
        try:
            dest = ("127.0.0.1", bases["offboard_local_base"])
            for _ in range(10):
                tx.sendto(setpoint().pack(client), dest)
            time.sleep(0.05)  # loopback delivery
            ap.poll(1.0)
            assert fault.counters["offered"] == 10
            if expect == "dropped":
                assert fault.counters["dropped"] == 10 and ap.offboard_link.setpoints == 0
            else:
                assert ap.offboard_link.setpoints == 0 and fault.pending == 10  # held back ...
                ap.poll(1.0999)
                assert ap.offboard_link.setpoints == 0
                ap.poll(1.1001)  # ... until 100 ms of simulation time have passed
                assert ap.offboard_link.setpoints == 10 and ap.last_setpoint_t == pytest.approx(1.1001)
        finally:
            ap.close()
    tx.close()


def test_vehicle_link_fault_on_what_the_vehicle_sends():
    # the other direction of --fault vehicle:...: telemetry (and acks) leave late, or not at all
    import socket

    from sitl_helpers import free_port_bases, make_autopilot, make_vehicle

    for spec, expect in ((FaultSpec("vehicle", drop=1.0), "dropped"), (FaultSpec("vehicle", delay_ms=100.0), "late")):
        bases = free_port_bases(1, start=47500)
        out = FaultInjector(spec, seed=2)
        veh = make_vehicle((0.0, 0.0, -3.0))
        ap = make_autopilot(0, veh, start_armed=True, offboard_fault_out=out,
                            gcs_remote_port=bases["gcs_local_base"] + 5, **bases)  # fmt: skip
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.bind(("127.0.0.1", bases["offboard_remote_base"]))
        rx.setblocking(False)

        def received(sock=rx) -> int:
            n = 0
            time.sleep(0.05)  # loopback delivery
            while True:
                try:
                    sock.recv(65535)
                    n += 1
                except BlockingIOError:
                    return n

        try:
            ap.update(1.0, veh.state())
            ap.send_telemetry(1.0, veh.state())
            n0 = out.counters["offered"]  # what the offboard link sent at t = 1 s (the GCS link is not faulted)
            assert n0 > 0
            assert received() == 0  # nothing left at once
            if expect == "dropped":
                ap.send_telemetry(5.0, veh.state())
                assert received() == 0 and out.counters["dropped"] == out.counters["offered"] > n0
            else:
                ap.send_telemetry(1.0999, veh.state())
                assert received() == 0
                ap.send_telemetry(1.1001, veh.state())  # 100 ms of simulation time later
                assert received() == n0
        finally:
            rx.close()
            ap.close()


def test_an_unanswered_or_refused_offboard_switch_does_not_stop_the_agent():
    # Under --fault vehicle:... MAVSDK's retries of DO_SET_MODE can all go unanswered; it then raises
    # OffboardError (TIMEOUT), as it does when the vehicle refuses. The agent tries again instead of dying.
    import asyncio

    from mavsdk.asyncio.plugins.offboard import OffboardError, OffboardResult

    from agents.process.vehicle import switch_offboard

    calls = []

    async def flaky():
        calls.append(1)
        if len(calls) < 3:
            raise OffboardError(OffboardResult.TIMEOUT, "start()")

    async def attempt_until_switched():
        results = []
        while not results or not results[-1]:
            results.append(await switch_offboard(flaky, "start", 0))
        return results

    assert asyncio.run(attempt_until_switched()) == [False, False, True] and len(calls) == 3


def _send_spaced(frames, port: int, spacing_s: float) -> float:
    """Send ``frames`` to ``port`` on loopback ``spacing_s`` apart (busy wait); returns the worst lateness [s]."""
    import socket

    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    worst = 0.0
    t0 = time.monotonic()
    for k, f in enumerate(frames):
        due = t0 + spacing_s * k
        while time.monotonic() < due:
            pass
        tx.sendto(f, ("127.0.0.1", port))
        worst = max(worst, time.monotonic() - due)
    tx.close()
    return worst


def test_a_burst_read_at_once_keeps_its_real_spacing_behind_the_fault_layer():
    # Why: an agent polls at 100 Hz, so it reads several stream datagrams at once (hundreds after a
    # stall). The fault layer must delay and jitter each from its real (kernel) arrival time: with a
    # read-time arrival, 5 ms of jitter shuffled a 0.6 s burst and counted genuine frames as replayed.
    # The premise is frames 4 ms apart on the wire; a sender descheduled for 0.5 s (seen once in CI) bunches
    # 125 frames whose 5 ms jitter then reorders them by more than the 0.5 s late window: that is a real
    # replay by the policy, not the receiver's fault. Such a try is repeated (lateness bound 10 ms: it
    # bunches at most 3 frames, 10 ms of signing time).
    import select

    for _attempt in range(5):
        sig = Signer(KEY)
        fault = FaultInjector(FaultSpec(delay_ms=20.0, jitter_ms=5.0), seed=4)
        with PayloadStreamReceiver(KEY, port=0, bind_addr="127.0.0.1", fault=fault) as rx:
            frames = []
            for _ in range(150):  # 0.6 s of 250 Hz stream, 4 ms apart in signing time and on the wire
                sig.ts += 400
                frames.append(sig(imu_msg(), ts=sig.ts))
            # Linux switches receive timestamps on for the first SO_TIMESTAMP socket with a deferred work item:
            # datagrams before it are stamped when read (a fresh CI host: 1 and ~20 frames counted replayed).
            # The receiver bounds those by the stamps read after them; an agent's receiver lives for minutes,
            # so the burst comes after the switch, as in a run
            time.sleep(0.3)
            late_s = _send_spaced(frames, rx.port, 0.004)
            time.sleep(0.1)  # the receiver "stalled": everything is read in one burst below
            select.select([rx], [], [], 1.0)
            rx.poll()
            time.sleep(0.05)
            rx.poll()
            c = rx.counters
        if late_s <= 0.010:
            break
    else:
        raise AssertionError(f"the sender could not keep 4 ms spacing in 5 tries (last {late_s * 1e3:.0f} ms late)")
    assert c["datagrams"] == 150 and rx.rejected == 0, c  # nothing genuine counted as an attack
    assert c["accepted"] + c["late"] == 150
    assert c["late"] <= 0.25 * 150  # only neighbours (4 ms apart) swap under 5 ms of jitter
