"""The GCS -> leaders command link (towline.commands, agents.command_link, mission.gcs): a live,
signed reference change that every leader switches to at one instant, and nothing else gets in.

Unit part: real UDP sockets on loopback (ephemeral ports), pymavlink signing on the sending side,
Towline's verifier on the receiving side.  End to end: `towline run ch5_three_leaders` with
`towline reference` sent mid-mission; the summary's errors are against the reference flown."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2
from sitl_helpers import start_run, stop_run, wait_for_mission

from agents.command_link import CommandReceiver
from agents.laws.setup import reference_at
from mission.catalog import load_scenario
from mission.gcs import send_reference_change
from towline.commands import REFERENCE_COMMAND, ReferenceChange
from towline.keys import generate_key
from towline.mavlink_signing import signing_mavlink, unix_to_signing_timestamp

# COMMAND_LONG params are float32: 3 m and 0.5 rad survive to ~1e-7 relative
F32 = 1e-6


class Leader:
    """A CommandReceiver polled in a thread, as the agent's control loop polls it."""

    def __init__(self, key: bytes, sysid: int, now_s: float = 10.0):
        self.rx = CommandReceiver(key, sysid, port=0, geofence_m=30.0, bind_addr="127.0.0.1")
        self.now_s = now_s
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._loop, daemon=True)
        self._t.start()

    def _loop(self):
        while not self._stop.is_set():
            self.rx.poll(self.now_s)  # what it accepts: self.rx.accepted
            time.sleep(0.002)

    def close(self):
        self._stop.set()
        self._t.join(2.0)
        self.rx.close()


@pytest.fixture
def key():
    return generate_key()


def _signed_command(key: bytes, params, ts: int | None = None) -> bytes:
    mav = signing_mavlink(key, 255, 190, timestamp=ts)
    return mavlink2.MAVLink_command_long_message(0, 191, REFERENCE_COMMAND, 0, *params).pack(mav)


def test_a_signed_change_is_accepted_acked_and_read_back(key):
    leader = Leader(key, sysid=3)
    try:
        change = ReferenceChange(12.5, (3.0, -2.0, 0.5), (0.0, 0.0, 0.5))
        answers = send_reference_change(key, change, ("127.0.0.1", leader.rx.port), expect=1)
        assert answers == {3: (mavlink2.MAV_RESULT_ACCEPTED, "")}
        # recorded before it acked (the poll that returns it may still be running in the thread)
        assert len(leader.rx.accepted) == 1
        got = leader.rx.accepted[0]
        assert got.t_activate_s == 12.5
        np.testing.assert_allclose(got.position_m, change.position_m, rtol=F32)
        np.testing.assert_allclose(got.rotation_vector_rad, change.rotation_vector_rad, rtol=F32)
    finally:
        leader.close()


def test_wrong_key_unsigned_and_replayed_commands_are_dropped_and_counted(key):
    leader = Leader(key, sysid=1)
    try:
        dest = ("127.0.0.1", leader.rx.port)
        params = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 20.0)
        answers = send_reference_change(generate_key(), ReferenceChange(20.0, (1.0, 0, 0), (0, 0, 0)), dest,
                                        timeout_s=0.5)  # fmt: skip
        assert answers == {}  # a forged command gets no answer
        s = __import__("socket").socket(2, 2)
        unsigned = mavlink2.MAVLink_command_long_message(0, 191, REFERENCE_COMMAND, 0, *params).pack(
            mavlink2.MAVLink(None, srcSystem=255, srcComponent=190))  # fmt: skip
        s.sendto(unsigned, dest)
        genuine = _signed_command(key, params)
        s.sendto(genuine, dest)
        s.sendto(genuine, dest)  # the same bytes again: a replay
        time.sleep(0.3)
        c = leader.rx.counters
        assert (c["bad_signature"], c["unsigned"], c["replayed"], c["accepted"]) == (1, 1, 1, 1)
        assert len(leader.rx.accepted) == 1
        s.close()
    finally:
        leader.close()


def test_a_forged_future_timestamp_does_not_lock_the_gcs_out(key):
    """pymavlink 2.4.50 records the timestamp of a forged frame; Towline's verifier must not."""
    leader = Leader(key, sysid=1)
    try:
        dest = ("127.0.0.1", leader.rx.port)
        s = __import__("socket").socket(2, 2)
        future = unix_to_signing_timestamp(time.time() + 3600 * 24 * 365)
        s.sendto(_signed_command(generate_key(), (1.0, 0, 0, 0, 0, 0, 20.0), ts=future), dest)
        time.sleep(0.1)
        answers = send_reference_change(key, ReferenceChange(20.0, (1.0, 0, 0), (0, 0, 0)), dest, expect=1)
        assert answers == {1: (mavlink2.MAV_RESULT_ACCEPTED, "")}
        s.close()
    finally:
        leader.close()


@pytest.mark.parametrize(
    "params, reason",
    [
        ((1.0, 0.0, 0.0, 0.0, 0.0, math.nan, 20.0), "not finite"),
        ((1.0, 0.0, 0.0, 0.0, 0.0, 3.5, 20.0), "180 deg"),
        ((100.0, 0.0, 0.0, 0.0, 0.0, 0.0, 20.0), "geofence"),
        ((1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 5.0), "already past"),  # the leader's clock reads 10 s
    ],
)
def test_bad_changes_are_denied_with_the_reason(key, params, reason):
    leader = Leader(key, sysid=2)
    try:
        sock = __import__("socket").socket(2, 2)
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(2.0)
        sock.sendto(_signed_command(key, params), ("127.0.0.1", leader.rx.port))
        data = sock.recv(4096)
        ack = mavlink2.MAVLink(None).decode(bytearray(data))
        from towline.commands import DENY_REASONS

        assert ack.get_type() == "COMMAND_ACK" and ack.result == mavlink2.MAV_RESULT_DENIED
        assert reason in DENY_REASONS[ack.result_param2]
        assert leader.rx.accepted == [] and leader.rx.counters["denied"] == 1
        sock.close()
    finally:
        leader.close()


def test_reference_at_takes_the_latest_activated_change():
    sc = load_scenario("ch5_three_leaders")
    a = ReferenceChange(10.0, (1.0, 0.0, 0.0), (0.0, 0.0, math.pi / 2))
    b = ReferenceChange(12.0, (0.0, 2.0, 0.0), (0.0, 0.0, 0.0))
    before = reference_at(sc, 9.99, [a, b])
    np.testing.assert_allclose(before.r, sc.reference.position_m)  # the scenario's step still holds
    mid = reference_at(sc, 11.0, [b, a])
    np.testing.assert_allclose(mid.r, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(mid.R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)  # 90 deg about down
    np.testing.assert_allclose(reference_at(sc, 30.0, [a, b]).r, [0.0, 2.0, 0.0])


@pytest.mark.sitl
def test_live_change_in_a_sitl_run(tmp_path: Path):
    """Three leader processes get one `towline reference` and switch together; the payload goes there."""
    out = tmp_path / "run"
    proc = start_run("ch5_three_leaders", [], 18, out)
    try:
        start = wait_for_mission(proc, out, timeout_s=120)["mission_start_s"]
        # step at 4 s to 3.7 m / 60 deg; at 9 s a smaller, different pose
        ref = subprocess.run(
            [sys.executable, "-m", "mission.cli", "reference", "--key", str(out / "gcs.key"), "--position", "1,1,0",
             "--axis", "0,0,1", "--angle-deg", "20", "--at", str(start + 9.0), "--expect", "3"],
            capture_output=True, text=True, timeout=30,
        )  # fmt: skip
        assert ref.returncode == 0, ref.stdout + ref.stderr
        assert ref.stdout.count("accepted") == 3
        log, _ = proc.communicate(timeout=180)
    finally:
        stop_run(proc)
    assert proc.returncode == 0, log[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert len(s["reference_changes"]) == 1 and s["reference_changes_leaders_agree"]
    # 9 s after the change (the chapter 5 law settles a 60 deg step in ~3 s): at the new pose, within the
    # run's sensor noise (2 cm RTK-grade pose, 0.2 deg attitude) and the settling band
    assert s["payload"]["final_position_error_m"] < 0.1
    assert s["payload"]["final_attitude_error_deg"] < 3.0
