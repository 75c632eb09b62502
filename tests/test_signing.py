"""MAVLink 2 signing on bytes (towline.mavlink_signing) and the key file (towline.keys).

Independent answers: pymavlink 2.4.50's own packer/signer and verifier (both directions,
byte for byte), the published CRC-16/MCRF4XX check value, hashlib directly, and the
documented rules of the verifier's policy.
"""

from __future__ import annotations

import hashlib
import os
import stat

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from towline import keys
from towline.mavlink_signing import (
    SIGNING_EPOCH_UNIX_S,
    FrameView,
    Malformed,
    SignatureVerifier,
    Verdict,
    decode_datagram,
    parse_frame,
    sign,
    signing_timestamp_to_unix,
    split_frames,
    unix_to_signing_timestamp,
    x25crc,
)

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
TS0 = unix_to_signing_timestamp(1.75e9)  # a 2025 timestamp (> 2**32 ticks: exercises all 6 bytes)


def _imu(t_us: int = 1000, zacc: float = -9.81):
    return mavlink2.MAVLink_highres_imu_message(t_us, 0.1, -0.2, zacc, 0.01, 0.02, 0.03, 0.18, 0.0, 0.45,
                                               1013.25, 0.0, 0.0, 15.0, 0x1BFF, 0)  # fmt: skip


def _odom(t_us: int = 1000):
    return mavlink2.MAVLink_odometry_message(t_us, 1, 12, 1.0, 2.0, -3.0, [1.0, 0.0, 0.0, 0.0], 0.3, 0.2, 0.1,
                                             0.0, 0.0, 0.0, [0.0] * 21, [0.0] * 21, 0, 5, 100)  # fmt: skip


def _pymav_signer(key=KEY, sysid=100, compid=200, link_id=0, timestamp=TS0) -> mavlink2.MAVLink:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id
    mav.signing.timestamp = timestamp
    return mav


def _signed(msg=None, *, key=KEY, sysid=100, compid=200, link_id=0, timestamp=TS0, seq=0) -> bytes:
    """A frame signed by pymavlink itself (the reference implementation)."""
    mav = _pymav_signer(key, sysid, compid, link_id, timestamp)
    mav.seq = seq
    return (msg or _imu()).pack(mav)


def _unsigned(msg=None, *, sysid=100, compid=200, seq=0) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = seq
    return (msg or _imu()).pack(mav)


# --- wire-format facts, checked against pymavlink and by hand ---------------------------------


def test_x25crc_is_crc16_mcrf4xx():
    # Why: the frame CRC must be CRC-16/MCRF4XX; its published check value over "123456789" is 0x6F91.
    assert x25crc(b"123456789").crc == 0x6F91


def test_signed_frame_layout_matches_the_spec_by_hand():
    # Why: the byte layout stated in the module docstring, recomputed with hashlib and x25crc only.
    f = _signed(link_id=7, timestamp=TS0)
    plen = f[1]
    assert f[0] == 0xFD and f[2] & 0x01 and len(f) == 10 + plen + 2 + 13
    assert (f[5], f[6], int.from_bytes(f[7:10], "little")) == (100, 200, 105)
    crc = x25crc(f[1 : 10 + plen])
    crc.accumulate(bytes([mavlink2.MAVLink_highres_imu_message.crc_extra]))
    assert int.from_bytes(f[10 + plen : 12 + plen], "little") == crc.crc
    s = 12 + plen
    assert f[s] == 7 and int.from_bytes(f[s + 1 : s + 7], "little") == TS0
    assert f[s + 7 :] == hashlib.sha256(KEY + f[: s + 7]).digest()[:6]
    # the timestamp epoch: 2015-01-01, 10 us units
    assert signing_timestamp_to_unix(unix_to_signing_timestamp(SIGNING_EPOCH_UNIX_S + 1.0)) == SIGNING_EPOCH_UNIX_S + 1


@pytest.mark.parametrize("msg", [_imu(), _odom(), mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)])
@pytest.mark.parametrize("link_id", [0, 3, 255])
def test_pymavlink_signed_frames_verify_with_ours(msg, link_id):
    # Why: our verifier must accept what the reference signer produces, for any message/link id.
    f = _signed(msg, link_id=link_id)
    view = parse_frame(f)
    assert isinstance(view, FrameView) and view.signed
    ids = (view.sysid, view.compid, view.msgid, view.link_id, view.timestamp)
    assert ids == (100, 200, msg.get_msgId(), link_id, TS0)
    assert SignatureVerifier(KEY).check(f) is Verdict.ACCEPTED
    assert SignatureVerifier(OTHER_KEY).check(f) is Verdict.BAD_SIGNATURE


@pytest.mark.parametrize("msg", [_imu(), _odom()])
def test_our_signature_is_byte_identical_and_accepted_by_pymavlink(msg):
    # Why: sign() must produce exactly pymavlink's bytes, and pymavlink's own verifier
    # (MAVLink.decode with a secret key: CRC, then check_signature) must accept it.
    ours = sign(_unsigned(msg), KEY, link_id=5, timestamp=TS0 + 123)
    assert ours == _signed(msg, link_id=5, timestamp=TS0 + 123)
    rx = mavlink2.MAVLink(None)
    rx.signing.secret_key = KEY
    m = rx.decode(bytearray(ours))
    assert m.get_type() == msg.get_type() and m._signed and rx.signing.goodsig_count == 1
    rx_bad = mavlink2.MAVLink(None)
    rx_bad.signing.secret_key = OTHER_KEY
    with pytest.raises(mavlink2.MAVError, match="Invalid signature"):
        rx_bad.decode(bytearray(ours))


def test_sign_rejects_bad_input():
    with pytest.raises(ValueError):
        sign(_signed(), KEY, 0, TS0)  # already signed
    with pytest.raises(ValueError):
        sign(_unsigned()[:-1], KEY, 0, TS0)
    with pytest.raises(ValueError):
        sign(_unsigned(), KEY[:16], 0, TS0)
    with pytest.raises(ValueError):
        sign(_unsigned(), KEY, 256, TS0)
    with pytest.raises(ValueError):
        sign(_unsigned(), KEY, 0, 1 << 48)


# --- split_frames ---------------------------------------------------------------------------


def test_split_frames_several_frames_and_damage():
    a, b = _signed(seq=1), _signed(_odom(), seq=2, timestamp=TS0 + 1)
    v1 = mavlink2.MAVLink(None, 1, 1)
    v1_frame = mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(v1, force_mavlink1=True)
    items = split_frames(a + b + v1_frame)
    assert [type(i) for i in items] == [FrameView, FrameView, FrameView]
    assert [i.msgid for i in items] == [105, 331, 0] and items[2].version == 1 and not items[2].signed
    assert items[1].offset == len(a) and items[1].raw == b
    # garbage before a frame: one Malformed, then the frame
    items = split_frames(b"\x00\x01\x02" + a)
    assert isinstance(items[0], Malformed) and items[0].reason == "bad magic" and items[1].raw == a
    # truncated: the last frame is cut
    items = split_frames(a + b[:-1])
    assert isinstance(items[0], FrameView) and isinstance(items[1], Malformed) and "truncated" in items[1].reason
    # bad CRC (a payload byte flipped), unknown message id, undefined incompat flag
    bad = bytearray(a)
    bad[12] ^= 0x40
    assert "CRC" in split_frames(bytes(bad))[0].reason
    unk = bytearray(_unsigned())
    unk[7:10] = (65000).to_bytes(3, "little")
    assert "unknown message id" in split_frames(bytes(unk))[0].reason
    flg = bytearray(_unsigned())
    flg[2] = 0x02
    assert "incompat" in split_frames(bytes(flg))[0].reason
    assert split_frames(b"") == [] and isinstance(parse_frame(b""), Malformed)
    assert isinstance(parse_frame(a + b), Malformed)  # check() takes exactly one frame


def test_trailing_zero_truncated_payload_is_legal():
    # Why: MAVLink 2 senders strip trailing zero bytes (pymavlink does); a shorter payload is not truncation.
    f = _signed(_imu(zacc=0.0))
    assert f[1] < mavlink2.MAVLink_highres_imu_message.unpacker.size
    assert SignatureVerifier(KEY).check(f) is Verdict.ACCEPTED


# --- the verifier's policy ------------------------------------------------------------------


def test_verdicts_and_counters():
    v = SignatureVerifier(KEY, allowed={(100, 200)})
    assert v.check(_signed(timestamp=TS0)) is Verdict.ACCEPTED
    assert v.check(_signed(timestamp=TS0)) is Verdict.REPLAYED  # exact duplicate
    assert v.check(_unsigned()) is Verdict.UNSIGNED
    assert v.check(_signed(key=OTHER_KEY, timestamp=TS0 + 10)) is Verdict.BAD_SIGNATURE
    assert v.check(_signed(sysid=1, timestamp=TS0 + 11)) is Verdict.UNEXPECTED_SOURCE
    assert v.check(b"\xfd\x00") is Verdict.MALFORMED
    assert v.check(_signed(timestamp=TS0 + 12)) is Verdict.ACCEPTED
    assert v.counters == {"accepted": 2, "late": 0, "unsigned": 1, "bad_signature": 1, "replayed": 1,
                          "malformed": 1, "unexpected_source": 1}  # fmt: skip
    assert v.rejected == 5


def test_late_window():
    # Why: a genuine older frame within late_window_s of the newest is reordering (LATE), beyond it or
    # an exact duplicate it is a replay; LATE frames never advance the stream.
    v = SignatureVerifier(KEY, late_window_s=0.5)
    newest = TS0 + 100_000  # +1 s
    assert v.check(_signed(timestamp=newest)) is Verdict.ACCEPTED
    late = _signed(_odom(), timestamp=newest - 40_000)  # 0.4 s older
    assert v.check(late) is Verdict.LATE
    assert v.check(late) is Verdict.REPLAYED  # the same late frame again
    assert v.check(_signed(timestamp=newest - 60_000)) is Verdict.REPLAYED  # 0.6 s older
    assert v.check(_signed(_odom(7), timestamp=newest)) is Verdict.LATE  # same timestamp, another frame
    assert v.last_timestamp(100, 200, 0) == newest
    assert v.check(_signed(timestamp=newest + 1)) is Verdict.ACCEPTED


def test_streams_are_per_sysid_compid_link():
    v = SignatureVerifier(KEY)
    assert v.check(_signed(timestamp=TS0 + 50)) is Verdict.ACCEPTED
    assert v.check(_signed(link_id=1, timestamp=TS0)) is Verdict.ACCEPTED
    assert v.check(_signed(compid=201, timestamp=TS0)) is Verdict.ACCEPTED
    assert v.check(_signed(sysid=101, timestamp=TS0)) is Verdict.ACCEPTED
    # the first stream saw TS0+50; TS0 is 0.5 ms older there, a new frame: reordered, not a replay
    assert v.check(_signed(timestamp=TS0)) is Verdict.LATE


def test_forged_future_timestamp_does_not_lock_out_genuine_traffic():
    # Why: the pymavlink 2.4.50 bug (stream timestamp recorded before the signature is checked).
    v = SignatureVerifier(KEY)
    assert v.check(_signed(timestamp=TS0)) is Verdict.ACCEPTED
    hour = 3600 * 100_000
    assert v.check(_signed(key=OTHER_KEY, timestamp=TS0 + hour)) is Verdict.BAD_SIGNATURE
    assert v.last_timestamp(100, 200, 0) == TS0
    assert v.check(_signed(timestamp=TS0 + 1)) is Verdict.ACCEPTED
    # a forged frame never creates a stream either
    assert v.check(_signed(key=OTHER_KEY, link_id=9, timestamp=TS0)) is Verdict.BAD_SIGNATURE
    assert v.last_timestamp(100, 200, 9) is None


def test_pymavlink_2_4_50_receiver_is_locked_out_by_one_forgery():
    # Why: documents the bug the project must not inherit, with pymavlink's own verifier. If a
    # future pymavlink fixes it this test fails and says so.
    rx = mavlink2.MAVLink(None)
    rx.signing.secret_key = KEY
    rx.signing.timestamp = TS0
    rx.decode(bytearray(_signed(timestamp=TS0 + 1)))
    with pytest.raises(mavlink2.MAVError):
        rx.decode(bytearray(_signed(key=OTHER_KEY, timestamp=TS0 + 3600 * 100_000)))
    with pytest.raises(mavlink2.MAVError, match="Invalid signature"):
        rx.decode(bytearray(_signed(timestamp=TS0 + 2)))  # genuine, newer than the last genuine one
    ours = SignatureVerifier(KEY)
    for f in (_signed(timestamp=TS0 + 1), _signed(key=OTHER_KEY, timestamp=TS0 + 3600 * 100_000)):
        ours.check(f)
    assert ours.check(_signed(timestamp=TS0 + 2)) is Verdict.ACCEPTED


def test_genuine_far_future_timestamp_is_accepted():
    # Why: documented policy: only the key holder can sign a future timestamp, so it is accepted.
    v = SignatureVerifier(KEY)
    assert v.check(_signed(timestamp=TS0 + 10 * 365 * 86400 * 100_000)) is Verdict.ACCEPTED


def test_new_stream_max_age_option():
    now = signing_timestamp_to_unix(TS0)
    v = SignatureVerifier(KEY, new_stream_max_age_s=60.0, clock=lambda: now)
    assert v.check(_signed(timestamp=TS0 - 61 * 100_000)) is Verdict.REPLAYED
    assert v.check(_signed(timestamp=TS0 - 59 * 100_000)) is Verdict.ACCEPTED


def test_recent_set_stays_bounded():
    v = SignatureVerifier(KEY, late_window_s=0.01, recent_capacity=64)
    mav = _pymav_signer(timestamp=TS0)
    for k in range(2000):
        mav.signing.timestamp = TS0 + 10 * k
        assert v.check(_imu(k).pack(mav)) is Verdict.ACCEPTED
    st = v._streams[(100, 200, 0)]
    assert len(st.order) <= 64 and len(st.recent) == len(st.order)


# --- fuzzing --------------------------------------------------------------------------------

_GENUINE = _signed(timestamp=TS0, seq=3)
_FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@_FUZZ
@given(st.binary(max_size=400))
def test_fuzz_random_bytes_never_raise(data):
    # Why: any datagram must yield a counted verdict, never an exception.
    v = SignatureVerifier(KEY)
    verdict = v.check(data)
    assert isinstance(verdict, Verdict) and sum(v.counters.values()) == 1
    assert verdict is not Verdict.ACCEPTED  # forging a signature by chance: probability 2**-48
    pairs = v.check_datagram(data)
    assert sum(v.counters.values()) == 1 + len(pairs)


@_FUZZ
@given(st.integers(0, len(_GENUINE) - 1), st.integers(1, 255), st.integers(0, len(_GENUINE)))
def test_fuzz_any_damage_to_a_genuine_frame_is_rejected(pos, xor, cut):
    # Why: every byte of a signed frame is covered by the CRC or the signature, so flipping any
    # bits of any byte, or truncating it, can never give an accepted frame.
    damaged = bytearray(_GENUINE)
    damaged[pos] ^= xor
    v = SignatureVerifier(KEY)
    assert v.check(bytes(damaged)) is not Verdict.ACCEPTED
    assert v.counters["accepted"] == 0 and sum(v.counters.values()) == 1
    if cut < len(_GENUINE):
        assert SignatureVerifier(KEY).check(_GENUINE[:cut]) is Verdict.MALFORMED
    assert SignatureVerifier(KEY).check(_GENUINE) is Verdict.ACCEPTED


@_FUZZ
@given(st.lists(st.sampled_from(["genuine", "dup", "old", "forged", "unsigned", "junk"]), max_size=30))
def test_fuzz_sequences_keep_the_invariants(kinds):
    # Why: whatever mix arrives, only genuine fresh frames are accepted, every frame is counted
    # once, and forged frames never move the stream's timestamp.
    v = SignatureVerifier(KEY, late_window_s=0.5)
    ts = TS0
    sent_genuine: list[bytes] = []
    checked = 0
    for k in kinds:
        if k == "dup" and not sent_genuine:
            continue
        checked += 1
        if k == "genuine":
            ts += 400
            f = _signed(timestamp=ts)
            sent_genuine.append(f)
            assert v.check(f) is Verdict.ACCEPTED
        elif k == "dup":
            assert v.check(sent_genuine[-1]) is Verdict.REPLAYED
        elif k == "old":  # 1 s older than the newest: a replay once the stream exists
            expected = Verdict.ACCEPTED if v.last_timestamp(100, 200, 0) is None else Verdict.REPLAYED
            assert v.check(_signed(timestamp=ts - 100_000)) is expected
        elif k == "forged":
            assert v.check(_signed(key=OTHER_KEY, timestamp=ts + 10**9)) is Verdict.BAD_SIGNATURE
        elif k == "unsigned":
            assert v.check(_unsigned()) is Verdict.UNSIGNED
        else:
            assert v.check(os.urandom(40)) is not Verdict.ACCEPTED
    assert sum(v.counters.values()) == checked
    if sent_genuine:
        assert v.last_timestamp(100, 200, 0) == ts


# --- keys -----------------------------------------------------------------------------------


def test_key_round_trip_and_mode(tmp_path):
    p = tmp_path / "k.key"
    k = keys.write_key(p)
    assert len(k) == 32 and keys.load_key(p) == k
    assert stat.S_IMODE(os.stat(p).st_mode) == 0o600
    text = p.read_text()
    assert len(text) == 65 and text.endswith("\n") and bytes.fromhex(text.strip()) == k
    assert keys.generate_key() != keys.generate_key()
    with pytest.raises(keys.KeyFileError, match="already exists"):
        keys.write_key(p)
    assert keys.load_key(p) == k  # untouched
    os.chmod(p, 0o644)
    k2 = keys.write_key(p, bytes(32), overwrite=True)
    assert keys.load_key(p) == k2 == bytes(32) and stat.S_IMODE(os.stat(p).st_mode) == 0o600
    p.write_text(KEY.hex())  # no newline is fine
    assert keys.load_key(p) == KEY
    with pytest.raises(ValueError):
        keys.write_key(tmp_path / "short.key", b"123")


@pytest.mark.parametrize(
    "content, problem",
    [
        ("ab" * 31 + "\n", "not 64 hex characters"),
        ("zz" * 32 + "\n", "not 64 hex characters"),
        ("ab" * 32 + "\n\n", "not 64 hex characters"),
        ("", "not 64 hex characters"),
        (None, "no such file"),
        ("dir", "is a directory"),
    ],
)
def test_bad_key_files(tmp_path, content, problem):
    p = tmp_path / "bad.key"
    if content == "dir":
        p.mkdir()
    elif content is not None:
        p.write_text(content)
    with pytest.raises(keys.KeyFileError) as e:
        keys.load_key(p)
    assert str(e.value).startswith(f"{p}: ") and problem in str(e.value)
    assert e.value.path == str(p) and isinstance(e.value, ValueError)


def _parser():
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    return mav


def _slow_decode(data: bytes):
    """pymavlink's byte parser alone (decode_datagram's general way)."""
    mav = _parser()
    return [m for m in (mav.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]


def test_decode_datagram_single_frame_shortcut_matches_the_parser():
    # Why: a datagram holding exactly one unsigned MAVLink 2 frame skips pymavlink's byte parser (the server
    # reads ~1,500 setpoints a second); what comes out must be what the parser gives, and damage must still be
    # reported with its reason.
    tx = mavlink2.MAVLink(None, srcSystem=245, srcComponent=191)
    msgs = [
        mavlink2.MAVLink_set_position_target_local_ned_message(
            123, 1, 1, 1, 0b110000111111, 0, 0, 0, 0, 0, 0, 0.1, 0.2, -9.7, 0, 0
        ),  # fmt: skip
        mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3),
        mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
        mavlink2.MAVLink_debug_vect_message(b"est_mrp", 5, 0.0, 0.0, 0.0),  # trailing zeros: a truncated payload
        mavlink2.MAVLink_statustext_message(4, b"hello"),
    ]
    mav = _parser()
    parse_buffer = mav.parse_buffer
    mav.parse_buffer = None  # the shortcut must not need the byte parser (calling it here would raise)
    for k, msg in enumerate(msgs):
        data = msg.pack(tx)
        tx.seq = (tx.seq + 1) % 256
        got, problems = decode_datagram(mav, data)
        (want,) = _slow_decode(data)
        assert problems == [] and len(got) == 1
        assert got[0].get_type() == want.get_type() and got[0].to_dict() == want.to_dict()
        assert (got[0].get_srcSystem(), got[0].get_srcComponent(), got[0].get_seq()) == (245, 191, k)
    assert mav.total_packets_received == len(msgs)
    mav.parse_buffer = parse_buffer
    good = msgs[0].pack(tx)
    bad_crc = good[:-1] + bytes([good[-1] ^ 0xFF])
    assert decode_datagram(mav, bad_crc)[0] == [] and "CRC" in decode_datagram(mav, bad_crc)[1][0]
    unknown = bytearray(good)
    unknown[7] = 0xEE  # a message id the dialect lacks
    assert decode_datagram(mav, bytes(unknown)) == ([], ["unknown MAVLink message ID 238"])
    two, problems = decode_datagram(mav, good + msgs[1].pack(tx))  # two frames: the parser's way, both out
    assert [m.get_type() for m in two] == ["SET_POSITION_TARGET_LOCAL_NED", "HEARTBEAT"] and problems == []
    assert decode_datagram(mav, good[:-3])[0] == []  # truncated: nothing out, a problem named
    assert decode_datagram(mav, good[:-3])[1]
