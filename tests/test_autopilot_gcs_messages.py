"""What a ground station sends beyond commands and plans (issue 19): MAVLink FTP (``sim_bridge.autopilot.ftp``),
SET_MODE and CURRENT_MODE.  Real pymavlink on loopback UDP, the autopilot in lockstep with a point vehicle.

Independent answers: what PX4 v1.16 SITL sent MAVProxy 1.8 for its parameter-file open (seen on the wire,
docs/ground-stations.md: OpenFileRO "@PARAM/param.pck?withdefaults=1" seq 0 -> NAK, seq 1, req_opcode 4, size 1,
data [10], the session byte echoed); the MAVLink FTP specification's opcodes and error codes; PX4 v1.16 SITL's
CURRENT_MODE measured with pymavlink (0.5 Hz unasked, ~2 Hz when 10 Hz is asked, standard mode 8 in Takeoff).
"""

from __future__ import annotations

import struct

import pytest
from pymavlink.dialects.v20 import common as mavlink
from sitl_helpers import HOST, LockstepSim, MavClient, find_free_instances, free_udp_port, make_autopilot, make_vehicle

from sim_bridge.autopilot import OFFBOARD_LOCAL_BASE, offboard_remote_port

HEADER = struct.Struct("<HBBBBBBI")  # the specification's payload header
ACK, NAK = 128, 129


def _one_vehicle(start: int, mav=None):
    """One autopilot in a lockstep sim and a client on its offboard link (``mav``: the client's dialect, default
    common), 0.1 s run: (sim, client, autopilot)."""
    inst = find_free_instances(1, start=start)
    veh = make_vehicle((0.0, 0.0, 0.0))
    ap = make_autopilot(inst, veh, gcs_remote_port=free_udp_port())
    sim = LockstepSim([(ap, veh)], dt_s=0.004)
    client = MavClient(bind_port=offboard_remote_port(inst), dest=(HOST, OFFBOARD_LOCAL_BASE + inst))
    if mav is not None:
        client.mav = mav
    sim.clients.append(client)
    sim.advance(0.1)
    return sim, client, ap


@pytest.fixture
def ftp():
    sim, client, ap = _one_vehicle(140)

    def request(opcode, seq=0, session=7, data=b"", size=None, target=None):
        """Send one request, return the answer's (seq, session, opcode, size, req_opcode, data[:size]) or None."""
        head = HEADER.pack(seq, session, opcode, len(data) if size is None else size, 0, 0, 0, 0)
        client.send(mavlink.MAVLink_file_transfer_protocol_message(0, ap.sysid if target is None else target, 1,
                                                                   list((head + data).ljust(251, b"\0"))))  # fmt: skip
        m = sim.wait_for(client, "FILE_TRANSFER_PROTOCOL", timeout_s=0.3)
        if m is None:
            return None
        assert (m.target_system, m.target_component) == (client.mav.srcSystem, client.mav.srcComponent)
        p = bytes(m.payload)
        s, sess, op, size_, req, _b, _pad, _off = HEADER.unpack_from(p)
        return s, sess, op, size_, req, p[HEADER.size : HEADER.size + size_]

    yield ap, request
    sim.close()


def test_parameter_file_open_is_refused_as_px4_refuses_it(ftp):
    ap, request = ftp
    name = b"@PARAM/param.pck?withdefaults=1"
    assert request(4, seq=0, session=223, data=name) == (1, 223, NAK, 1, 4, bytes([10]))  # PX4 v1.16, as seen
    # MAVProxy then closes its session: none is open (InvalidSession, 4)
    assert request(1, seq=1, session=223) == (2, 223, NAK, 1, 1, bytes([4]))
    assert ap.stats()["ftp_requests"] == 2


def test_every_opcode_has_an_answer(ftp):
    _ap, request = ftp
    want = {0: (ACK, b""), 2: (ACK, b""), 3: (NAK, b"\x0a"), 5: (NAK, b"\x04"), 6: (NAK, b"\x09"), 8: (NAK, b"\x0a"),
            14: (NAK, b"\x0a"), 15: (NAK, b"\x04"), 16: (NAK, b"\x07"), 99: (NAK, b"\x07")}  # fmt: skip
    for seq, (opcode, (kind, data)) in enumerate(want.items(), start=10):
        got = request(opcode, seq=seq * 2, data=b"/" if opcode in (3, 6, 8, 14) else b"")
        assert got is not None and got[0] == seq * 2 + 1 and got[2] == kind and got[4] == opcode, (opcode, got)
        assert got[5] == data, (opcode, got)


def test_a_retry_gets_the_same_answer_and_bad_requests_are_answered_or_dropped(ftp):
    ap, request = ftp
    first = request(4, seq=40, data=b"/fs/microsd/x")
    assert request(4, seq=40, data=b"/fs/microsd/x") == first  # the answer was lost: the same one again
    assert request(4, seq=50, size=240) == (51, 7, NAK, 1, 4, bytes([3]))  # size over 239: InvalidDataSize
    assert request(4, seq=60, data=b"x", target=ap.sysid + 1) is None  # another vehicle's: not answered
    assert ap.handler_errors == 0


# ----------------------------------------------------------------------------- SET_MODE, CURRENT_MODE
def _set_mode(sim, client, ap, main, sub=0, target=None):
    """SET_MODE (#11) as pymavlink's ``set_mode_px4`` fallback sends it; the COMMAND_ACK for DO_SET_MODE or None."""
    client.take("COMMAND_ACK")
    custom = (main << 16) | (sub << 24)  # PX4's custom_mode
    client.send(mavlink.MAVLink_set_mode_message(ap.sysid if target is None else target,
                                                 mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom))  # fmt: skip
    ack = sim.wait_for(client, "COMMAND_ACK", lambda m: m.command == mavlink.MAV_CMD_DO_SET_MODE, timeout_s=0.3)
    return None if ack is None else ack.result


@pytest.fixture
def lockstep():
    from pymavlink.dialects.v20 import development

    mav = development.MAVLink(None, srcSystem=245, srcComponent=190)  # PX4's dialect: CURRENT_MODE
    mav.robust_parsing = True
    sim, client, ap = _one_vehicle(150, mav)
    yield sim, client, ap
    sim.close()


def test_set_mode_is_do_set_mode_as_px4_takes_it(lockstep):
    sim, client, ap = lockstep
    R = mavlink
    # disarmed, PX4 takes any mode (measured on PX4 v1.16 SITL): AUTO.MISSION without a mission, POSCTL without
    # sticks; the arming in them is what it refuses
    assert _set_mode(sim, client, ap, 4, 4) == R.MAV_RESULT_ACCEPTED and ap.nav_state == "AUTO_MISSION"
    assert _set_mode(sim, client, ap, 3) == R.MAV_RESULT_ACCEPTED and ap.nav_state == "POSCTL"
    assert _set_mode(sim, client, ap, 4, 2) == R.MAV_RESULT_ACCEPTED and ap.nav_state == "AUTO_TAKEOFF"
    assert _set_mode(sim, client, ap, 4, 3) == R.MAV_RESULT_ACCEPTED and ap.nav_state == "AUTO_LOITER"
    assert _set_mode(sim, client, ap, 4, 6, target=ap.sysid + 1) is None and ap.nav_state == "AUTO_LOITER"
    assert ap.commands[R.MAV_CMD_DO_SET_MODE] == 4  # the one for another vehicle is not taken


def test_current_mode_when_asked(lockstep):
    sim, client, ap = lockstep
    R = mavlink
    client.take("CURRENT_MODE")
    sim.advance(4.0)
    assert len(client.take("CURRENT_MODE")) == 2  # 0.5 Hz by default, as PX4 v1.16 SITL on both links (measured)
    client.command_long(ap.sysid, R.MAV_CMD_SET_MESSAGE_INTERVAL, 436, 100_000)  # 10 Hz asked
    m = sim.wait_for(client, "CURRENT_MODE", timeout_s=0.6)
    hb = sim.wait_for(client, "HEARTBEAT", timeout_s=1.5)
    assert m is not None and m.custom_mode == m.intended_custom_mode == hb.custom_mode == (4 << 16 | 3 << 24)
    assert m.standard_mode == 0  # Hold: no standard mode on a PX4 multicopter (mode_util)
    client.take("CURRENT_MODE")
    sim.advance(2.0)
    # PX4 sends it only on a new vehicle_status, published at 2 Hz when nothing changes: 7 in 3 s measured at 10 Hz
    assert 3 <= len(client.take("CURRENT_MODE")) <= 5
    client.command_long(ap.sysid, R.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    client.command_long(ap.sysid, R.MAV_CMD_NAV_TAKEOFF, *[float("nan")] * 6, ap.origin[2] + 3.0)
    t0 = sim.t
    m = sim.wait_for(client, "CURRENT_MODE", lambda m: m.custom_mode == (4 << 16 | 2 << 24), timeout_s=0.5)
    assert m is not None and m.standard_mode == 8  # MAV_STANDARD_MODE_TAKEOFF (PX4 measured: 8, then Land 7)
    assert sim.t - t0 < 0.15  # a change is a publication at once: the next 10 Hz tick sends it
