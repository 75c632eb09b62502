"""MAVLink FTP (FILE_TRANSFER_PROTOCOL) as PX4's ``MavlinkFTP`` answers it on a vehicle with no file to serve
(``Ftp``).

The embedded autopilot has no file system, so it does not claim ``MAV_PROTOCOL_CAPABILITY_FTP``; but a ground
station may try FTP regardless -- MAVProxy 1.8 opens ArduPilot's ``@PARAM/param.pck`` before any PARAM_REQUEST_LIST,
whatever the capability bits say, and retries an unanswered request ten times (about 11 s) before falling back.
PX4 v1.16 SITL answers that open at once with a NAK ``kErrFileNotFound`` (its ``_workOpen``: stat fails with
ENOENT, reported as FileNotFound), and MAVProxy falls back to the parameter protocol immediately.  This answers
every request the way PX4's ``_process_request`` does when nothing exists and no session is open:

* reply: the request's payload with ``seq_number + 1``, ``req_opcode`` = the request's opcode, opcode ACK (128) or
  NAK (129) with ``size`` 1 and the error code in ``data[0]``; the session byte is echoed; addressed to the sender;
* ``size`` over 239 (the payload's data bytes): NAK InvalidDataSize;
* a request repeating the last one's sequence number (its answer was lost) gets the last answer again;
* None, ResetSessions: ACK; TerminateSession, ReadFile, BurstReadFile, WriteFile: NAK InvalidSession (no session
  is ever open); OpenFileRO, ListDirectory, CalcFileCRC32, RemoveFile, RemoveDirectory, Rename, TruncateFile: NAK
  FileNotFound (nothing exists, not even a root directory); CreateFile, OpenFileWO, CreateDirectory: NAK
  FileProtected (nothing may be written; PX4's answer for a protected path); any other opcode: NAK UnknownCommand.
"""

from __future__ import annotations

import struct
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.autopilot.link import Link

HEADER = struct.Struct("<HBBBBBBI")  # seq_number, session, opcode, size, req_opcode, burst_complete, padding, offset
MAX_DATA = 251 - HEADER.size  # PX4's kMaxDataLength: the payload (251 bytes) less the header

ACK, NAK = 128, 129  # kRspAck, kRspNak
ERR_INVALID_DATA_SIZE, ERR_INVALID_SESSION, ERR_UNKNOWN_COMMAND = 3, 4, 7
ERR_FILE_PROTECTED, ERR_FILE_NOT_FOUND = 9, 10

# opcode -> None (ACK) or the NAK's error code: what PX4 answers with no file and no open session
ANSWERS: dict[int, int | None] = {
    0: None,  # kCmdNone
    1: ERR_INVALID_SESSION,  # kCmdTerminateSession
    2: None,  # kCmdResetSessions
    3: ERR_FILE_NOT_FOUND,  # kCmdListDirectory
    4: ERR_FILE_NOT_FOUND,  # kCmdOpenFileRO
    5: ERR_INVALID_SESSION,  # kCmdReadFile
    6: ERR_FILE_PROTECTED,  # kCmdCreateFile
    7: ERR_INVALID_SESSION,  # kCmdWriteFile
    8: ERR_FILE_NOT_FOUND,  # kCmdRemoveFile
    9: ERR_FILE_PROTECTED,  # kCmdCreateDirectory
    10: ERR_FILE_NOT_FOUND,  # kCmdRemoveDirectory
    11: ERR_FILE_PROTECTED,  # kCmdOpenFileWO
    12: ERR_FILE_NOT_FOUND,  # kCmdTruncateFile
    13: ERR_FILE_NOT_FOUND,  # kCmdRename
    14: ERR_FILE_NOT_FOUND,  # kCmdCalcFileCRC32
    15: ERR_INVALID_SESSION,  # kCmdBurstReadFile
}


def ftp_reply_payload(request: bytes) -> bytes:
    """The 251-byte payload PX4 answers the request ``request`` (a FILE_TRANSFER_PROTOCOL payload) with."""
    seq, session, opcode, size, _req, _burst, _pad, offset = HEADER.unpack_from(bytes(request).ljust(HEADER.size))
    error = ERR_INVALID_DATA_SIZE if size > MAX_DATA else ANSWERS.get(opcode, ERR_UNKNOWN_COMMAND)
    if error is None:
        data = bytes(request[HEADER.size : HEADER.size + size])
        head = HEADER.pack((seq + 1) % 65536, session, ACK, size, opcode, 0, 0, offset)
    else:
        data = bytes([error])
        head = HEADER.pack((seq + 1) % 65536, session, NAK, 1, opcode, 0, 0, offset)
    return (head + data).ljust(HEADER.size + MAX_DATA, b"\0")


class Ftp:
    """EmbeddedAutopilot's MAVLink FTP answers (a mixin: ``_ftp_last`` lives in ``EmbeddedAutopilot.__init__``)."""

    def _on_file_transfer_protocol(self, link: Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        request = bytes(m.payload)
        seq = HEADER.unpack_from(request.ljust(HEADER.size))[0]
        last = self._ftp_last.get(link.name)
        if last is not None and HEADER.unpack_from(last)[0] == (seq + 1) % 65536:
            payload = last  # a retry: the answer was lost, send it again (PX4's _last_reply)
        else:
            payload = ftp_reply_payload(request)
            self._ftp_last[link.name] = payload
        self.ftp_requests += 1
        self._send(link, mavlink.MAVLink_file_transfer_protocol_message(0, m.get_srcSystem(), m.get_srcComponent(),
                                                                        list(payload)))  # fmt: skip

    ftp_handlers: dict[str, Callable] = {"FILE_TRANSFER_PROTOCOL": _on_file_transfer_protocol}
