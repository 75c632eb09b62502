"""A leader's end of the GCS command link (``towline.commands``): signed reference changes in,
signed COMMAND_ACKs out.

Receiving uses Towline's own signature check (``towline.mavlink_signing.SignatureVerifier``:
signature before anything is decoded, replay state advanced only by verified frames — pymavlink
2.4.50's receive side lets one forged future-timestamped frame lock the genuine sender out);
sending the ACK uses pymavlink's signing.  Only leaders create one: a follower never binds the
command port, so it cannot receive the reference even by accident.
"""

from __future__ import annotations

import logging
import time

from pymavlink.dialects.v20 import common as mavlink2

from agents.payload_stream import broadcast_receiver_socket
from towline.commands import (
    DENY_REASONS,
    REFERENCE_COMMAND,
    ReferenceChange,
    reference_change_from_params,
)
from towline.mavlink_signing import (
    SignatureVerifier,
    Verdict,
    signing_mavlink,
    split_frames,
    unix_to_signing_timestamp,
)
from towline.wiring import COMMAND_PORT, ONBOARD_COMPID

log = logging.getLogger(__name__)


class CommandReceiver:
    """Non-blocking: ``poll(now_stream_s)`` returns the reference changes accepted since the last call.

    key         the GCS link's 32-byte signing key (not the payload stream's)
    sysid       this leader's system id (its vehicle's); it acks from (sysid, ONBOARD_COMPID)
    port        UDP port the GCS broadcasts to (14652); bound with SO_REUSEADDR like the payload stream
    geofence_m  the largest reference offset from the start pose it accepts
    """

    def __init__(self, key: bytes, sysid: int, port: int = COMMAND_PORT, geofence_m: float = 30.0,
                 bind_addr: str = "0.0.0.0") -> None:  # fmt: skip
        self.verifier = SignatureVerifier(key)
        self.geofence_m = float(geofence_m)
        self.sock = broadcast_receiver_socket(port, bind_addr)
        self._rx = mavlink2.MAVLink(None)
        self._tx = signing_mavlink(key, sysid, ONBOARD_COMPID)
        self.sysid = int(sysid)
        self.counters = {"datagrams": 0, "accepted": 0, "denied": 0, "not_for_us": 0, "malformed": 0,
                         **{v.value: 0 for v in Verdict if v is not Verdict.ACCEPTED}}  # fmt: skip
        self.accepted: list[ReferenceChange] = []

    def close(self) -> None:
        self.sock.close()

    @property
    def port(self) -> int:
        """The bound UDP port (useful after binding port 0)."""
        return self.sock.getsockname()[1]

    def poll(self, now_stream_s: float | None) -> list[ReferenceChange]:
        new: list[ReferenceChange] = []
        for _ in range(100):
            try:
                data, addr = self.sock.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            self.counters["datagrams"] += 1
            if not data:  # issue 7: an empty datagram is one malformed item, as on the payload stream
                self.counters["malformed"] += 1
            for item in split_frames(data, self.verifier.crc_extras):
                verdict = self.verifier.check_view(item)
                if verdict is not Verdict.ACCEPTED:
                    self.counters[verdict.value] += 1
                    continue
                try:
                    msg = self._rx.decode(bytearray(item.raw))
                except Exception:  # noqa: BLE001 - pymavlink raises several types; a bad frame is dropped
                    self.counters["malformed"] += 1
                    continue
                if msg.get_type() != "COMMAND_LONG" or msg.command != REFERENCE_COMMAND:
                    self.counters["not_for_us"] += 1
                    continue
                if msg.target_system not in (0, self.sysid) or msg.target_component not in (0, ONBOARD_COMPID):
                    self.counters["not_for_us"] += 1
                    continue
                params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
                change = reference_change_from_params(params, self.geofence_m, now_stream_s)
                if isinstance(change, int):
                    self.counters["denied"] += 1
                    log.warning("uav %d: reference change refused: %s", self.sysid - 1, DENY_REASONS[change])
                    self._ack(addr, msg, mavlink2.MAV_RESULT_DENIED, change)
                    continue
                self.counters["accepted"] += 1
                self.accepted.append(change)
                new.append(change)
                log.info("uav %d: reference change accepted: %s", self.sysid - 1, change.as_json())
                self._ack(addr, msg, mavlink2.MAV_RESULT_ACCEPTED, 0)
        return new

    def _ack(self, addr, msg, result: int, reason: int) -> None:
        self._tx.signing.timestamp = max(self._tx.signing.timestamp + 1, unix_to_signing_timestamp(time.time()))
        ack = mavlink2.MAVLink_command_ack_message(
            REFERENCE_COMMAND, result, 0, reason, msg.get_srcSystem(), msg.get_srcComponent()
        )
        try:
            self.sock.sendto(ack.pack(self._tx), addr)
        except OSError:
            pass
