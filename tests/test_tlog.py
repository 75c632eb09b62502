"""The run's tlog holds each message once (issue 19): one datagram that several autopilots receive -- pymavlink's
``udpin`` sends a ground station's every message to all the vehicles it has heard -- is one record, as in the
ground station's own log; a sender's next message (a new sequence number) and the same bytes long after are not
dropped.  Read back with pymavlink, as MAVProxy's logs are."""

from __future__ import annotations

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge import tlog as tlog_mod
from sim_bridge.tlog import TlogWriter


def _frame(mav, cmd_seq: int) -> bytes:
    msg = mavlink.MAVLink_command_long_message(3, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0)
    mav.seq = cmd_seq
    return msg.pack(mav)


def test_one_datagram_received_by_six_autopilots_is_one_record(tmp_path, monkeypatch):
    path = tmp_path / "t.tlog"
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    now = [100.0]
    monkeypatch.setattr(tlog_mod.time, "monotonic", lambda: now[0])  # the writer's clock, stepped by hand
    with TlogWriter(path) as w:
        first = _frame(gcs, 0)
        for _ in range(6):  # the six vehicles' autopilots each tap the one DO_SET_MODE
            w.write(first)
            now[0] += 0.001
        w.write(_frame(gcs, 1))  # the ground station's next message: its own record
        now[0] += 2 * tlog_mod.DUPLICATE_WINDOW_S
        w.write(first)  # the same bytes again, later: a new transmission, kept
        assert (w.records, w.duplicates) == (3, 5)
    log = mavutil.mavlink_connection(str(path), dialect="common")
    seqs = []
    while (m := log.recv_match(type="COMMAND_LONG")) is not None:
        seqs.append(m.get_seq())
    assert seqs == [0, 1, 0]
