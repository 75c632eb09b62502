"""MAVLink 2 frames and message signing on bytes: split, check CRC, sign, verify.

Pure functions and one policy class; no sockets. Everything that receives the payload
stream (agents, monitor, server) shares :class:`SignatureVerifier`, so they agree on what
counts as genuine.

Wire format (checked against pymavlink 2.4.50's generated ``dialects/v20/common.py``:
``MAVLink_header.pack``, ``MAVLink_message._pack``/``sign_packet``, ``MAVLink.decode``,
``check_signature`` and ``__parse_char_legacy``)::

    MAVLink 2:  0xFD len incompat compat seq sysid compid msgid(3, LE) payload(len) crc(2, LE)
                [link_id(1) timestamp(6, LE) signature(6)]        present iff incompat & 0x01
    MAVLink 1:  0xFE len seq sysid compid msgid(1) payload(len) crc(2, LE)   (never signed)

* ``crc`` is X.25 (CRC-16/MCRF4XX, pymavlink's ``x25crc``) over every byte after the magic
  up to the end of the payload, then the message's CRC_EXTRA byte (``mavlink_map[id]``).
  The CRC covers ``incompat_flags``, so signing a frame changes its CRC.
* ``timestamp``: 10 us units since 2015-01-01T00:00:00Z (UNIX 1420070400).
* ``signature`` = first 6 bytes of SHA-256(key(32) + header(10, incl. magic) + payload +
  crc(2) + link_id(1) + timestamp(6)), i.e. of the key and the whole frame but the last 6.
* MAVLink 2 senders strip trailing zero bytes of the payload; a receiver zero-pads. So a
  payload shorter than the message's nominal length is legal, not truncation.
* incompat_flags bits other than 0x01 are undefined: a receiver must drop such frames.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import logging
import struct
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import ModuleType
from typing import NamedTuple

from pymavlink.dialects.v20 import common as _common

logger = logging.getLogger(__name__)

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
HEADER_LEN_V1 = 6
HEADER_LEN_V2 = 10
CRC_LEN = 2
SIGNATURE_BLOCK_LEN = 13  # link_id(1) + timestamp(6) + signature(6)
SIGNATURE_LEN = 6
IFLAG_SIGNED = 0x01
SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z
TIMESTAMP_TICKS_PER_S = 100_000  # 10 us units
TIMESTAMP_MAX = (1 << 48) - 1

x25crc = _common.x25crc  # pymavlink's own CRC (the fast one when fastcrc is installed)

_HDR_V2 = struct.Struct("<BBBBBBBHB")
_HDR_V1 = struct.Struct("<BBBBBB")
_CRC = struct.Struct("<H")


def crc_extras_of(dialect: ModuleType = _common) -> dict[int, int]:
    """msgid -> CRC_EXTRA for every message of a pymavlink dialect module."""
    return {msgid: cls.crc_extra for msgid, cls in dialect.mavlink_map.items()}


DEFAULT_CRC_EXTRAS: Mapping[int, int] = crc_extras_of(_common)


def unix_to_signing_timestamp(t_unix_s: float) -> int:
    """UNIX time [s] -> MAVLink signing timestamp [10 us ticks since 2015-01-01]."""
    return max(0, int((t_unix_s - SIGNING_EPOCH_UNIX_S) * TIMESTAMP_TICKS_PER_S))


def signing_timestamp_to_unix(timestamp: int) -> float:
    """MAVLink signing timestamp [10 us ticks since 2015-01-01] -> UNIX time [s]."""
    return SIGNING_EPOCH_UNIX_S + timestamp / TIMESTAMP_TICKS_PER_S


class FrameView(NamedTuple):
    """One well-formed MAVLink frame (length and CRC checked) inside a datagram.

    ``raw`` is the whole frame; ``offset`` its position in the datagram. The signature
    fields are None for an unsigned frame. Nothing of the payload has been decoded.
    (A named tuple: immutable, and built ~5x faster than a frozen dataclass; every agent
    makes ~300 a second.)
    """

    raw: bytes
    offset: int
    version: int  # 1 or 2
    incompat_flags: int
    compat_flags: int
    seq: int
    sysid: int
    compid: int
    msgid: int
    payload_len: int
    crc: int
    link_id: int | None = None
    timestamp: int | None = None  # 10 us ticks since 2015-01-01
    signature: bytes | None = None

    @property
    def signed(self) -> bool:
        return self.signature is not None

    @property
    def header_len(self) -> int:
        return HEADER_LEN_V2 if self.version == 2 else HEADER_LEN_V1

    @property
    def payload(self) -> bytes:
        h = self.header_len
        return self.raw[h : h + self.payload_len]


@dataclass(frozen=True, slots=True)
class Malformed:
    """Bytes of a datagram that are not a usable frame, and why (``reason``)."""

    reason: str
    offset: int
    raw: bytes


def _frame_crc(buf: bytes, start: int, end: int, crc_extra: int) -> int:
    crc = x25crc(buf[start + 1 : end])
    crc.accumulate(bytes((crc_extra,)))
    return crc.crc


def split_frames(buf: bytes, crc_extras: Mapping[int, int] | None = None) -> list[FrameView | Malformed]:
    """Split a datagram into frames, checking each one's length and CRC.

    buf         the datagram's bytes (may hold several frames back to back)
    crc_extras  msgid -> CRC_EXTRA (default: pymavlink's v2.0 ``common`` dialect)

    Returns one item per frame, in order: a :class:`FrameView` for a frame whose length
    and CRC are right, a :class:`Malformed` otherwise. Garbage before a magic byte is one
    ``Malformed`` (parsing resumes at the next magic byte); a bad CRC, an unknown message id
    (no CRC_EXTRA to check against) or undefined incompat flags skip the declared frame
    length; a truncated frame ends the datagram. Never raises on any bytes.
    """
    extras = DEFAULT_CRC_EXTRAS if crc_extras is None else crc_extras
    buf = bytes(buf)
    n = len(buf)
    out: list[FrameView | Malformed] = []
    pos = 0
    while pos < n:
        magic = buf[pos]
        if magic != MAGIC_V2 and magic != MAGIC_V1:
            nxt = [i for i in (buf.find(b"\xfd", pos), buf.find(b"\xfe", pos)) if i >= 0]
            end = min(nxt) if nxt else n
            out.append(Malformed("bad magic", pos, buf[pos:end]))
            pos = end
            continue
        if magic == MAGIC_V2:
            if n - pos < HEADER_LEN_V2:
                out.append(Malformed("truncated header", pos, buf[pos:]))
                break
            _, plen, iflags, cflags, seq, sysid, compid, id_lo, id_hi = _HDR_V2.unpack_from(buf, pos)
            msgid = id_lo | (id_hi << 16)
            signed = bool(iflags & IFLAG_SIGNED)
            hlen = HEADER_LEN_V2
        else:
            if n - pos < HEADER_LEN_V1:
                out.append(Malformed("truncated header", pos, buf[pos:]))
                break
            _, plen, seq, sysid, compid, msgid = _HDR_V1.unpack_from(buf, pos)
            iflags = cflags = 0
            signed = False
            hlen = HEADER_LEN_V1
        crc_end = pos + hlen + plen
        end = crc_end + CRC_LEN + (SIGNATURE_BLOCK_LEN if signed else 0)
        if end > n:
            out.append(Malformed(f"truncated frame ({n - pos} of {end - pos} bytes)", pos, buf[pos:]))
            break
        raw = buf[pos:end]
        if iflags & ~IFLAG_SIGNED:
            out.append(Malformed(f"unsupported incompat_flags 0x{iflags:02x}", pos, raw))
        elif msgid not in extras:
            out.append(Malformed(f"unknown message id {msgid}", pos, raw))
        else:
            (crc,) = _CRC.unpack_from(buf, crc_end)
            if crc != _frame_crc(buf, pos, crc_end, extras[msgid]):
                out.append(Malformed(f"bad CRC (msgid {msgid})", pos, raw))
            elif signed:
                s = crc_end + CRC_LEN
                out.append(
                    FrameView(
                        raw, pos, 2, iflags, cflags, seq, sysid, compid, msgid, plen, crc,
                        buf[s], int.from_bytes(buf[s + 1 : s + 7], "little"), buf[s + 7 : s + 13],
                    )
                )  # fmt: skip
            else:
                out.append(FrameView(raw, pos, 2 if magic == MAGIC_V2 else 1, iflags, cflags, seq, sysid, compid,
                                     msgid, plen, crc))  # fmt: skip
        pos = end
    return out


def parse_frame(frame: bytes, crc_extras: Mapping[int, int] | None = None) -> FrameView | Malformed:
    """Exactly one frame: a FrameView, or Malformed (also when there are extra bytes)."""
    items = split_frames(frame, crc_extras)
    if not items:
        return Malformed("empty", 0, b"")
    first = items[0]
    if len(items) > 1:
        return Malformed("more than one frame (use split_frames)", 0, bytes(frame))
    return first


def compute_signature(key: bytes, signed_part: bytes) -> bytes:
    """First 6 bytes of SHA-256(key + signed_part); ``signed_part`` = the frame but its last 6 bytes."""
    return hashlib.sha256(bytes(key) + bytes(signed_part)).digest()[:SIGNATURE_LEN]


def sign(
    frame_unsigned: bytes, key: bytes, link_id: int, timestamp: int, crc_extras: Mapping[int, int] | None = None
) -> bytes:
    """Sign one unsigned MAVLink 2 frame: set the signed flag, redo the CRC, append the block.

    frame_unsigned  one well-formed unsigned MAVLink 2 frame (e.g. ``msg.pack(mav)`` with
                    signing off)
    key             32-byte secret
    link_id         0..255
    timestamp       0..2**48-1, 10 us ticks since 2015-01-01 (must increase per stream)

    Raises ValueError for anything else (a signed or MAVLink 1 frame, bad CRC, bad ranges).
    """
    extras = DEFAULT_CRC_EXTRAS if crc_extras is None else crc_extras
    if len(key) != 32:
        raise ValueError("a MAVLink signing key is 32 bytes")
    if not 0 <= link_id <= 255:
        raise ValueError(f"link_id {link_id} not in 0..255")
    if not 0 <= timestamp <= TIMESTAMP_MAX:
        raise ValueError(f"timestamp {timestamp} not in 0..2**48-1")
    view = parse_frame(frame_unsigned, extras)
    if isinstance(view, Malformed):
        raise ValueError(f"not a well-formed frame: {view.reason}")
    if view.version != 2 or view.signed:
        raise ValueError("sign() takes an unsigned MAVLink 2 frame")
    crc_end = HEADER_LEN_V2 + view.payload_len
    body = bytearray(view.raw[:crc_end])
    body[2] |= IFLAG_SIGNED
    body += _CRC.pack(_frame_crc(bytes(body), 0, crc_end, extras[view.msgid]))
    body.append(link_id)
    body += timestamp.to_bytes(6, "little")
    return bytes(body) + compute_signature(key, body)


def signing_mavlink(key: bytes | None, sysid: int, compid: int, link_id: int = 0,
                    timestamp: int | None = None) -> _common.MAVLink:  # fmt: skip
    """A pymavlink MAVLink 2 encoder whose outgoing frames pymavlink signs with ``key`` (what
    ``mavutil``'s ``setup_signing`` does on a connection), or an unsigned one for ``key=None``.
    ``timestamp``: the first signing timestamp (default: now); pymavlink advances it per frame and a
    sender may set ``mav.signing.timestamp`` itself (it must increase per stream)."""
    mav = _common.MAVLink(None, srcSystem=int(sysid), srcComponent=int(compid))
    if key is not None:
        mav.signing.secret_key = bytes(key)
        mav.signing.sign_outgoing = True
        mav.signing.link_id = int(link_id)
        mav.signing.timestamp = unix_to_signing_timestamp(time.time()) if timestamp is None else int(timestamp)
    return mav


class Verdict(enum.Enum):
    """What a receiver does with a frame. Only ACCEPTED frames may be decoded and used."""

    ACCEPTED = "accepted"  # well formed, correctly signed, newer than anything seen on its stream
    LATE = "late"  # genuine but older than the newest accepted one (out of order): drop, not an attack
    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "bad_signature"
    REPLAYED = "replayed"  # genuine signature, but a duplicate or older than the late window
    MALFORMED = "malformed"
    UNEXPECTED_SOURCE = "unexpected_source"


REJECTIONS = (Verdict.UNSIGNED, Verdict.BAD_SIGNATURE, Verdict.REPLAYED, Verdict.MALFORMED, Verdict.UNEXPECTED_SOURCE)


class _Stream:
    """Replay state of one (sysid, compid, link_id): newest accepted timestamp + recent signatures."""

    __slots__ = ("last", "recent", "order")

    def __init__(self, timestamp: int) -> None:
        self.last = timestamp
        self.recent: set[tuple[int, bytes]] = set()
        self.order: deque[tuple[int, bytes]] = deque()


class SignatureVerifier:
    """The receiving side's signing policy: one instance per receiver (agent, monitor, server).

    key             32-byte secret shared by the run
    late_window_s   a genuine frame up to this much older (signing-timestamp difference) than
                    the newest accepted one of its stream is LATE (reordered), beyond it REPLAYED
    allowed         optional set of (sysid, compid) sources; others are UNEXPECTED_SOURCE
    crc_extras      msgid -> CRC_EXTRA (default pymavlink's common dialect)
    new_stream_max_age_s  optional: the first frame of a stream is REPLAYED if its timestamp is
                    older than ``clock() - new_stream_max_age_s`` (pymavlink uses 60 s). Off by
                    default: the payload node maps the *simulation* clock onto the signing epoch
                    and a server running slower than real time falls behind the wall clock
                    without bound, so a freshly started receiver would lock itself out.
    clock           UNIX time source for ``new_stream_max_age_s`` (default ``time.time``)

    Order of checks, cheapest first and nothing decoded before the signature verified
    (a flood costs every receiver): length/magic/CRC (MALFORMED) -> source (UNEXPECTED_SOURCE)
    -> signed at all (UNSIGNED) -> signature (BAD_SIGNATURE) -> timestamp (REPLAYED / LATE /
    ACCEPTED).

    Replay state is per (sysid, compid, link_id) and is created and advanced ONLY by frames
    whose signature verified. (pymavlink 2.4.50 records the timestamp before comparing the
    signature, so one forged frame with a future timestamp locks every genuine frame out
    until the sender's clock passes it.) So state can only be created by the key holder and
    memory stays bounded by the genuine streams.

    No upper bound on the future: a correctly signed timestamp far ahead of the local clock
    is accepted. Only the key holder can produce one, and a key holder can already send
    anything it likes; an upper bound would need the sender's and every receiver's clocks
    synchronised (the node's timestamps follow the simulation clock, a field companion
    computer may have no RTC), and would turn the sender's own clock step into a denial
    of service of its genuine traffic. A genuine sender whose clock jumps ahead and back
    sees its later frames REPLAYED; the counters make that visible.

    LATE frames are never to be used (the caller drops them); they are counted apart because
    they are reordering, not an attack. Accepting them would not be a replay hole either:
    each (timestamp, signature) of the window is remembered, so an exact duplicate of a
    frame seen before is REPLAYED.
    """

    def __init__(
        self,
        key: bytes,
        late_window_s: float = 0.5,
        allowed: set[tuple[int, int]] | None = None,
        *,
        crc_extras: Mapping[int, int] | None = None,
        new_stream_max_age_s: float | None = None,
        clock: Callable[[], float] = time.time,
        recent_capacity: int = 4096,
    ) -> None:
        if len(key) != 32:
            raise ValueError("a MAVLink signing key is 32 bytes")
        if not late_window_s >= 0.0:
            raise ValueError("late_window_s must be >= 0")
        self._key_hash = hashlib.sha256(bytes(key))
        self.late_window_ticks = int(round(late_window_s * TIMESTAMP_TICKS_PER_S))
        self.allowed = None if allowed is None else frozenset(allowed)
        self.crc_extras = DEFAULT_CRC_EXTRAS if crc_extras is None else crc_extras
        self.new_stream_max_age_s = new_stream_max_age_s
        self.clock = clock
        self.recent_capacity = int(recent_capacity)
        self._streams: dict[tuple[int, int, int], _Stream] = {}
        self.counters: dict[str, int] = {v.value: 0 for v in Verdict}

    # --- queries -------------------------------------------------------------------------

    def last_timestamp(self, sysid: int, compid: int, link_id: int) -> int | None:
        """Newest accepted signing timestamp of a stream (None if never accepted)."""
        s = self._streams.get((sysid, compid, link_id))
        return None if s is None else s.last

    @property
    def rejected(self) -> int:
        return sum(self.counters[v.value] for v in REJECTIONS)

    # --- checks --------------------------------------------------------------------------

    def check(self, frame: bytes) -> Verdict:
        """The verdict on one frame's bytes (a buffer holding more than one frame is MALFORMED)."""
        try:
            item = parse_frame(frame, self.crc_extras)
        except Exception:  # defensive: never raise on input bytes
            logger.exception("frame parser failed")
            item = Malformed("parser error", 0, b"")
        return self.check_view(item)

    def check_datagram(self, buf: bytes) -> list[tuple[FrameView | Malformed, Verdict]]:
        """Split a datagram and judge every frame in it (each one is counted)."""
        return [(item, self.check_view(item)) for item in split_frames(buf, self.crc_extras)]

    def check_view(self, item: FrameView | Malformed) -> Verdict:
        """The verdict on one :func:`split_frames` item; updates ``counters`` and replay state."""
        v = self._judge(item)
        self.counters[v.value] += 1
        return v

    def _judge(self, item: FrameView | Malformed) -> Verdict:
        if not isinstance(item, FrameView):
            return Verdict.MALFORMED
        if self.allowed is not None and (item.sysid, item.compid) not in self.allowed:
            return Verdict.UNEXPECTED_SOURCE
        if item.signature is None:
            return Verdict.UNSIGNED
        h = self._key_hash.copy()
        h.update(item.raw[:-SIGNATURE_LEN])
        sig = item.signature
        if not hmac.compare_digest(h.digest()[:SIGNATURE_LEN], sig):
            return Verdict.BAD_SIGNATURE
        # Genuine from here on: only now may the stream's replay state be touched.
        ts = item.timestamp
        key = (item.sysid, item.compid, item.link_id)
        st = self._streams.get(key)
        if st is None:
            if self.new_stream_max_age_s is not None:
                oldest = unix_to_signing_timestamp(self.clock() - self.new_stream_max_age_s)
                if ts < oldest:
                    return Verdict.REPLAYED
            st = self._streams[key] = _Stream(ts)
            self._remember(st, ts, sig)
            return Verdict.ACCEPTED
        if ts > st.last:
            st.last = ts
            self._remember(st, ts, sig)
            return Verdict.ACCEPTED
        if (ts, sig) in st.recent or st.last - ts > self.late_window_ticks:
            return Verdict.REPLAYED
        self._remember(st, ts, sig)  # a second copy of this late frame is a replay
        return Verdict.LATE

    def _remember(self, st: _Stream, ts: int, sig: bytes) -> None:
        entry = (ts, sig)
        st.recent.add(entry)
        st.order.append(entry)
        horizon = st.last - self.late_window_ticks
        order = st.order
        while order and (order[0][0] < horizon or len(order) > self.recent_capacity):
            st.recent.discard(order.popleft())


def decode_datagram(mav, data: bytes) -> tuple[list, list[str]]:
    """Decode one datagram with a pymavlink parser (``mav``, ``robust_parsing`` on) for the
    UNSIGNED links (the vehicle links, the monitoring bus): ``(messages, problems)``.

    A datagram holds whole frames: whatever pymavlink reports as BAD_DATA, raises on, hands on
    as ``UNKNOWN_<id>`` (a message id the dialect lacks: its CRC cannot be checked, so it may
    be a damaged known one) or leaves as an unfinished frame at the end is one ``problems``
    entry each (its reason text), as is an empty datagram, and the parser is reset so that
    nothing carries over into the next datagram.
    Never raises on any bytes.
    """
    n = len(data)
    if n > HEADER_LEN_V2 and data[0] == MAGIC_V2 and data[2] == 0 and n == HEADER_LEN_V2 + data[1] + CRC_LEN:
        # the usual case, one unsigned MAVLink 2 frame filling the datagram: pymavlink's decode (length, CRC,
        # payload) without its byte-by-byte parser, ~1.6x cheaper (the server reads ~1,500 setpoints a second);
        # anything it does not take whole (an unknown id, a bad CRC) goes the general way below, which says why
        try:
            m = mav.decode(bytearray(data))
        except Exception:  # noqa: BLE001 - judged again below
            m = None
        if m is not None and not m.get_type().startswith("UNKNOWN_"):
            mav.total_packets_received += 1  # as the parser counts
            return [m], []
    problems: list[str] = []
    try:
        parsed = mav.parse_buffer(data) or []
        raised = False
    except Exception as e:  # noqa: BLE001 - robust parsing still raises on some damage
        parsed, raised = [], True
        problems.append(f"parser error: {type(e).__name__}: {e}")
    if not data:
        problems.append("empty datagram")
    msgs = []
    for m in parsed:
        mtype = m.get_type()
        if mtype == "BAD_DATA":
            problems.append(str(getattr(m, "reason", "bad data")))
        elif mtype.startswith("UNKNOWN_"):  # pymavlink hands these on without any CRC check (no CRC_EXTRA)
            problems.append(f"unknown MAVLink message ID {mtype[8:]}")
        else:
            msgs.append(m)
    if mav.buf_len() and not raised:  # (after a raise the datagram is already counted once)
        problems.append("truncated frame at the end of the datagram")
    mav.buf, mav.buf_index = bytearray(), 0  # a datagram holds whole frames: nothing carries over
    mav.expected_length = _common.HEADER_LEN_V1 + 2
    return msgs, problems
