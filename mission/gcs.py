"""The ground station's end of the command link (``towline reference``): one signed reference change
to every leader, and their signed COMMAND_ACKs back (``towline.commands``).

The command is signed by pymavlink (``towline.mavlink_signing.signing_mavlink``); the answers are
checked with Towline's own ``SignatureVerifier`` (pymavlink's receive side has the future-timestamp
lockout bug).
"""

from __future__ import annotations

import socket
import time

from pymavlink.dialects.v20 import common as mavlink2

from mission.bus_log import BusRecorder
from mission.monitor import bus_socket
from towline.commands import DENY_REASONS, REFERENCE_COMMAND, ReferenceChange
from towline.mavlink_signing import SignatureVerifier, Verdict, signing_mavlink, split_frames
from towline.wiring import MONITOR_PORT, ONBOARD_COMPID

GCS_SYSID = 255  # QGroundControl's default system id


def stream_time_from_bus(port: int = MONITOR_PORT, timeout_s: float = 5.0, addr: str = "0.0.0.0") -> float:
    """The current shared (stream) clock, read from the server's messages on the monitoring bus through
    the run logger's checks (``mission.bus_log.BusRecorder``: the server's ids, finite values, a plausible
    clock — the bus is unsigned); ``addr``: the bus' multicast group, if it is one."""
    sock = bus_socket(port, addr)
    sock.settimeout(0.2)
    rec = BusRecorder(late_join=True)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            try:
                data = sock.recv(65536)
            except TimeoutError:
                continue
            rec.handle(data, time.monotonic())
            if rec.sim_time_s > 0.0:
                return rec.sim_time_s
    finally:
        sock.close()
    raise TimeoutError(f"no simulation clock on the monitoring bus (port {port}) within {timeout_s:g} s")


def send_reference_change(key: bytes, change: ReferenceChange, dest: tuple[str, int], expect: int | None = None,
                          timeout_s: float = 2.0) -> dict[int, tuple[int, str]]:  # fmt: skip
    """Broadcast ``change`` once, signed; collect the leaders' answers until ``expect`` of them answered
    or ``timeout_s``.  Returns {leader sysid: (MAV_RESULT, reason)}; forged or unsigned answers are ignored."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    sock.bind(("0.0.0.0", 0))
    sock.settimeout(0.1)
    mav = signing_mavlink(key, GCS_SYSID, mavlink2.MAV_COMP_ID_MISSIONPLANNER)
    msg = mavlink2.MAVLink_command_long_message(0, ONBOARD_COMPID, REFERENCE_COMMAND, 0, *change.params())
    verifier = SignatureVerifier(key)
    rx = mavlink2.MAVLink(None)
    answers: dict[int, tuple[int, str]] = {}
    try:
        sock.sendto(msg.pack(mav), dest)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and (expect is None or len(answers) < expect):
            try:
                data = sock.recv(4096)
            except TimeoutError:
                continue
            for item in split_frames(data, verifier.crc_extras):
                if verifier.check_view(item) is not Verdict.ACCEPTED:
                    continue
                ack = rx.decode(bytearray(item.raw))
                if ack.get_type() == "COMMAND_ACK" and ack.command == REFERENCE_COMMAND:
                    reason = "" if ack.result == mavlink2.MAV_RESULT_ACCEPTED else DENY_REASONS.get(
                        ack.result_param2, "denied")  # fmt: skip
                    answers[ack.get_srcSystem()] = (int(ack.result), reason)
    finally:
        sock.close()
    return answers
