"""The payload-stream receiver every agent (and the monitor) uses.

Binds the payload node's broadcast port with SO_REUSEADDR (and SO_REUSEPORT where the OS
has it), so several receivers on one host each get every datagram. :meth:`poll` drains the
socket without blocking; every frame goes through the shared
:class:`towline.mavlink_signing.SignatureVerifier` first (length, CRC, source, signature,
replay) and only ACCEPTED frames are decoded: HIGHRES_IMU and ODOMETRY (~300 a second)
straight from their payload with the dialect's own struct layout (``_Wire``; pymavlink's
decode builds a message object per frame and checks the CRC a second time, half the
receiver's cost), anything else by pymavlink. The newest HIGHRES_IMU and ODOMETRY are kept
with their local arrival time (``time.monotonic()``).

Nothing that arrives can raise: a malformed, unsigned, forged, replayed, late or
non-finite frame is dropped and counted. NaN/inf in a field the loop would use is
``malformed`` (no NaN may reach a setpoint), as is a value beyond the physical bounds
``MAX_*`` below; so is an ODOMETRY in frames other than LOCAL_NED / BODY_FRD or with a
non-unit quaternion. The MAVLink convention "NaN in the
first covariance element = unknown" is honoured: the covariance is then None.
"""

from __future__ import annotations

import ipaddress
import logging
import math
import operator
import socket
import struct
import time
from collections import deque
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink2

from towline.attitude import quat_to_dcm
from towline.faults import FaultInjector
from towline.mavlink_signing import FrameView, SignatureVerifier, Verdict, split_frames
from towline.wiring import PAYLOAD_STREAM_PORT

logger = logging.getLogger(__name__)

Array = NDArray[np.float64]

COV21_DIAGONAL = (0, 6, 11, 15, 18, 20)  # diagonal of a 6x6 row-major upper triangle (MAVLink)
_QUAT_NORM_TOL = 1e-3  # float32 rounding of a unit quaternion is ~1e-7; anything worse is not a rotation
# Bounds [SI] on the fields the loop uses (issue 7): far beyond any sensor's range (MEMS accelerometers
# saturate at 16-32 g, gyros near 35 rad/s) and any towing flight, so only damage or nonsense from a
# key holder trips them; a finite but absurd float32 (up to 3.4e38) would overflow downstream.
MAX_ACCEL_M_S2 = 2000.0
MAX_RATE_RAD_S = 100.0
MAX_POSITION_M = 1e6  # from the shared origin
MAX_SPEED_M_S = 1e3

_REJECT_KEYS = ("unsigned", "bad_signature", "replayed", "malformed", "unexpected_source")
# Linux SO_TIMESTAMP / SCM_TIMESTAMP (struct timeval): the kernel's receive time of a datagram (Python has no
# name for them). Used only behind the fault layer: datagrams read in one burst keep their real spacing.
_SO_TIMESTAMP = 29
_TIMEVAL = struct.Struct("@ll")


def wall_minus_monotonic_s(tries: int = 3) -> float:
    """``time.time() - time.monotonic()`` now, from the tightest of ``tries`` monotonic brackets around one
    wall-clock read: a process descheduled between two clock reads (tens of ms on a loaded two-core host)
    would otherwise shift an arrival time by the whole pause."""
    best_width, best = float("inf"), 0.0
    for _ in range(tries):
        a = time.monotonic()
        w = time.time()
        b = time.monotonic()
        if b - a < best_width:
            best_width, best = b - a, w - 0.5 * (a + b)
    return best


def covariance21_to_matrix(cov21) -> Array:
    """A MAVLink 21-element row-major upper triangle -> the symmetric (6, 6) matrix."""
    c = np.asarray(cov21, dtype=float)
    if c.shape != (21,):
        raise ValueError("a MAVLink covariance has 21 elements")
    M = np.zeros((6, 6))
    M[np.triu_indices(6)] = c
    return M + np.triu(M, 1).T


def _ro(a) -> Array:
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class ImuSample:
    """One HIGHRES_IMU: body FRD, SI (MAVLink's gauss / hPa / degC where named).

    time_usec         the node's sample time [us] (simulation clock)
    arrival_s         local ``time.monotonic()`` when the datagram was read
    accel_m_s2 (3,)   specific force (an upright body at rest reads [0, 0, -g])
    gyro_rad_s (3,)   body rate
    mag_gauss (3,)    magnetic field in body axes
    """

    time_usec: int
    arrival_s: float
    accel_m_s2: Array
    gyro_rad_s: Array
    mag_gauss: Array
    abs_pressure_hPa: float
    pressure_alt_m: float
    temperature_degC: float
    fields_updated: int
    sysid: int
    compid: int


@dataclass(frozen=True, eq=False)
class OdometrySample:
    """One ODOMETRY: pose in LOCAL_NED (shared origin), twist in BODY_FRD.

    position_m (3,)           NED
    quat_wxyz (4,)            attitude, FRD -> NED (unit norm)
    velocity_body_m_s (3,)    velocity in body axes (``R^T v_world``)
    omega_rad_s (3,)          body rate
    pose_covariance (21,) | None       upper triangle over (x, y, z, roll, pitch, yaw); None = unknown
    velocity_covariance (21,) | None   over (vx, vy, vz, rollspeed, pitchspeed, yawspeed)
    """

    time_usec: int
    arrival_s: float
    position_m: Array
    quat_wxyz: Array
    velocity_body_m_s: Array
    omega_rad_s: Array
    pose_covariance: Array | None
    velocity_covariance: Array | None
    reset_counter: int
    estimator_type: int
    quality: int
    sysid: int
    compid: int

    @cached_property
    def R(self) -> Array:
        """Body (FRD) -> world (NED) rotation matrix (3, 3)."""
        return quat_to_dcm(self.quat_wxyz)

    @property
    def velocity_world_m_s(self) -> Array:
        """Velocity in world NED axes (3,) = R v_body."""
        return self.R @ self.velocity_body_m_s

    @property
    def position_variance_m2(self) -> Array | None:
        """Diagonal (x, y, z) of the pose covariance [m^2] or None if unknown."""
        c = self.pose_covariance
        return None if c is None else c[list(COV21_DIAGONAL[:3])]

    @property
    def attitude_variance_rad2(self) -> Array | None:
        c = self.pose_covariance
        return None if c is None else c[list(COV21_DIAGONAL[3:])]

    @property
    def velocity_variance_m2_s2(self) -> Array | None:
        c = self.velocity_covariance
        return None if c is None else c[list(COV21_DIAGONAL[:3])]


class _BadMessage(ValueError):
    pass


def _finite_f32(xs) -> bool:
    """Every one of ``xs`` (decoded float32 fields) finite, in one C-level sum: a float32 is at most 3.4e38,
    so a sum of a few of them in double precision is finite exactly when every term is (NaN and inf
    propagate, inf - inf is NaN)."""
    return math.isfinite(sum(xs))


class _Wire:
    """One message type's payload as the tuple of its struct fields, in MAVLink's wire order, and where each
    named field sits in it (an array field as a slice): what pymavlink's decode unpacks, without its message
    object. MAVLink 2 drops a payload's trailing zero bytes; they are put back, as pymavlink does.
    tests/test_payload_stream.py checks both decodes agree."""

    def __init__(self, msgtype) -> None:
        self.msgid = msgtype.id
        self.struct = msgtype.unpacker
        self.at: dict[str, int | slice] = {}
        pos = 0
        for name, n in zip(msgtype.ordered_fieldnames, msgtype.lengths, strict=True):
            self.at[name] = pos if n == 1 else slice(pos, pos + n)
            pos += n
        if pos != len(self.struct.unpack(bytes(self.struct.size))):  # a char[] field would break the offsets
            raise TypeError(f"{msgtype.msgname}: not a fixed-layout numeric message")

    def getter(self, *names: str):
        """``operator.itemgetter`` of the named fields (arrays as tuples)."""
        return operator.itemgetter(*(self.at[n] for n in names))

    def fields(self, payload: bytes) -> tuple:
        size = self.struct.size
        n = len(payload)
        return self.struct.unpack(payload + bytes(size - n) if n < size else payload[:size])


_IMU_WIRE = _Wire(mavlink2.MAVLink_highres_imu_message)
_IMU_VALUES = _IMU_WIRE.getter(
    "xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro", "xmag", "ymag", "zmag",
    "abs_pressure", "diff_pressure", "pressure_alt", "temperature",
)  # fmt: skip
_IMU_INTS = _IMU_WIRE.getter("time_usec", "fields_updated")
_ODOM_WIRE = _Wire(mavlink2.MAVLink_odometry_message)
_ODOM_VALUES = _ODOM_WIRE.getter("x", "y", "z", "vx", "vy", "vz", "rollspeed", "pitchspeed", "yawspeed")
_ODOM_Q = _ODOM_WIRE.getter("q")
_ODOM_COV = _ODOM_WIRE.getter("pose_covariance", "velocity_covariance")
_ODOM_INTS = _ODOM_WIRE.getter("time_usec", "frame_id", "child_frame_id", "reset_counter", "estimator_type", "quality")


def _covariance(c) -> Array | None:
    if len(c) != 21:
        raise _BadMessage("covariance length")
    if math.isnan(c[0]):
        return None  # MAVLink: NaN in the first element = unknown
    if not _finite_f32(c):
        raise _BadMessage("non-finite covariance")
    return _ro(c)


def is_multicast(addr: str) -> bool:
    """``addr`` is an IPv4 multicast group (224.0.0.0/4)."""
    try:
        return ipaddress.ip_address(addr).is_multicast
    except ValueError:
        return False


def broadcast_receiver_socket(port: int, bind_addr: str = "0.0.0.0", rcvbuf_bytes: int | None = None,
                              interface: str = "0.0.0.0") -> socket.socket:  # fmt: skip
    """A non-blocking UDP socket bound to ``port`` with SO_REUSEADDR (and SO_REUSEPORT where the kernel
    allows), so that every receiver on the machine gets every broadcast datagram; ``bind_addr`` a multicast
    group: bound to every address and the group joined on ``interface`` (0.0.0.0: the kernel's choice by its
    routes); ``rcvbuf_bytes``: the SO_RCVBUF asked for (the kernel may cap it)."""
    group = bind_addr if is_multicast(bind_addr) else None
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if hasattr(socket, "SO_REUSEPORT"):
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            except OSError:  # some kernels/containers refuse it; SO_REUSEADDR suffices for broadcast
                pass
        if rcvbuf_bytes is not None:
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(rcvbuf_bytes))
            except OSError:
                pass
        sock.bind(("0.0.0.0" if group else bind_addr, int(port)))
        if group is not None:
            mreq = struct.pack("4s4s", socket.inet_aton(group), socket.inet_aton(interface))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        sock.setblocking(False)
    except BaseException:
        sock.close()
        raise
    return sock


class PayloadStreamReceiver:
    """Receives, verifies and decodes the signed payload stream.

    key            32-byte signing key
    port           UDP port (14650)
    bind_addr      "0.0.0.0" receives the 127.255.255.255 broadcast (a unicast address would not); a multicast
                   group (224.0.0.0/4) is joined
    source         (sysid, compid) of the payload node, or None to accept any signed source
    late_window_s  see SignatureVerifier
    rate_window_s  sliding window of :meth:`rates_hz`
    rcvbuf_bytes   requested SO_RCVBUF (the kernel may cap it)
    fault          optional network-fault layer (``towline.faults``, ``--fault``): every datagram
                   goes through it before :meth:`feed` handles it, and a delayed one is handled
                   when it is due, with its release time as its arrival time (what the network
                   would have delivered). Its counts appear as ``fault_dropped`` / ``fault_delayed``.
    """

    def __init__(
        self,
        key: bytes,
        port: int = PAYLOAD_STREAM_PORT,
        bind_addr: str = "0.0.0.0",
        source: tuple[int, int] | None = (100, 200),
        late_window_s: float = 0.5,
        *,
        rate_window_s: float = 1.0,
        rcvbuf_bytes: int = 1 << 20,
        fault: FaultInjector | None = None,
    ) -> None:
        self.verifier = SignatureVerifier(key, late_window_s, None if source is None else {tuple(source)})
        self.source = None if source is None else tuple(source)
        self.rate_window_s = float(rate_window_s)
        self.sock = broadcast_receiver_socket(port, bind_addr, rcvbuf_bytes)
        self._mav = mavlink2.MAVLink(None)  # no signing state: frames reaching decode are verified already
        self.latest_imu: ImuSample | None = None
        self.latest_odometry: OdometrySample | None = None
        self.latest_heartbeat_arrival_s: float | None = None
        self.counters: dict[str, int] = {
            "datagrams": 0, "accepted": 0, "late": 0, "unsigned": 0, "bad_signature": 0, "replayed": 0,
            "malformed": 0, "unexpected_source": 0, "dropped": 0, "socket_errors": 0,
            "HEARTBEAT": 0, "HIGHRES_IMU": 0, "ODOMETRY": 0,
        }  # fmt: skip
        self._last_seq: dict[tuple[int, int], int] = {}
        self._arrivals: dict[str, deque[float]] = {}
        self._first_arrival: dict[str, float] = {}
        # --- issue 7: the fault layer sits in front of feed(); the plain path is untouched ---
        self.fault = fault
        self._kernel_time = False
        self._last_arrival_s = float("-inf")  # behind the fault layer: arrivals kept in receive order
        if fault is not None:
            self.counters.update(fault_dropped=0, fault_delayed=0)
            self.feed = self._feed_through_fault  # type: ignore[method-assign]
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMP, 1)
                self._kernel_time = True
            except OSError:  # not Linux: the read time stands in for the arrival time
                pass

    # --- socket --------------------------------------------------------------------------

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> PayloadStreamReceiver:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def port(self) -> int:
        """The bound UDP port (useful after binding port 0)."""
        return self.sock.getsockname()[1]

    @property
    def rejected(self) -> int:
        """unsigned + bad_signature + replayed + malformed + unexpected_source."""
        return sum(self.counters[k] for k in _REJECT_KEYS)

    # --- receiving -----------------------------------------------------------------------

    def poll(self, max_datagrams: int = 1000) -> int:
        """Drain up to ``max_datagrams`` datagrams without blocking; returns frames accepted."""
        if self.fault is not None:
            return self._poll_faulty(max_datagrams)
        accepted = 0
        recv = self.sock.recv
        for _ in range(max_datagrams):
            try:
                data = recv(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:
                self.counters["socket_errors"] += 1
                logger.debug("payload stream recv failed: %s", e)
                break
            accepted += self.feed(data, time.monotonic())
        return accepted

    def feed(self, datagram: bytes, arrival_s: float) -> int:
        """Handle one datagram's bytes (what :meth:`poll` does per datagram); returns frames accepted."""
        c = self.counters
        c["datagrams"] += 1
        try:
            items = split_frames(datagram, self.verifier.crc_extras)
        except Exception:  # defensive: the parser is written not to raise
            logger.exception("payload stream: frame parser failed")
            c["malformed"] += 1
            return 0
        if not items:  # an empty datagram
            c["malformed"] += 1
            return 0
        n = 0
        for item in items:
            try:
                v = self.verifier.check_view(item)
                if v is not Verdict.ACCEPTED:
                    c[v.value] += 1
                    continue
                n += self._accept(item, arrival_s)
            except Exception:  # defensive: nothing that arrives may stop the control loop
                logger.exception("payload stream: unexpected error on a frame")
                c["malformed"] += 1
        return n

    def _poll_faulty(self, max_datagrams: int) -> int:
        """:meth:`poll` behind the fault layer. The arrival time offered is the kernel's receive time of
        the datagram (SO_TIMESTAMP), not the time it was read: a loop that polls at 100 Hz reads two or
        three stream datagrams at once (hundreds after a stall), and jitter applied to one read time
        would reorder datagrams that really arrived far apart (and count genuine ones as replayed)."""
        accepted = self.release_due(time.monotonic())
        sock = self.sock
        offset = wall_minus_monotonic_s() if self._kernel_time else 0.0  # once per poll: one pause shifts all
        burst: list[tuple[bytes, float]] = []
        for _ in range(max_datagrams):
            try:
                data, anc, _, _ = sock.recvmsg(65535, 64)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:
                self.counters["socket_errors"] += 1
                logger.debug("payload stream recv failed: %s", e)
                break
            now = time.monotonic()
            arrival = now
            for level, kind, raw in anc:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMP and len(raw) >= _TIMEVAL.size:
                    sec, usec = _TIMEVAL.unpack_from(raw)
                    arrival = min(now, sec + usec * 1e-6 - offset)  # wall -> monotonic clock; not after the read
            burst.append((data, arrival))
        # A socket's queue is first in, first out, so a datagram arrived no later than any read after it. The
        # kernel stamps a datagram that came before its timestamping was switched on (Linux defers that switch
        # after the first SO_TIMESTAMP socket, on a fresh host seen to miss the burst's first datagram) when
        # it is read instead: 0.6 s late, and that one genuine frame was counted as replayed. The earliest
        # stamp read after it bounds it. Nor did it arrive before what an earlier poll read (a clock step).
        later = float("inf")
        for k in range(len(burst) - 1, -1, -1):
            later = min(later, burst[k][1])
            burst[k] = (burst[k][0], max(later, self._last_arrival_s))
        for data, arrival in burst:
            self._last_arrival_s = arrival
            accepted += self.feed(data, arrival)
        return accepted

    def _feed_through_fault(self, datagram: bytes, arrival_s: float) -> int:
        """:meth:`feed` behind the fault layer: offer the datagram, handle whatever is due now."""
        self.fault.offer(datagram, arrival_s)
        return self.release_due(arrival_s)

    def release_due(self, now_s: float) -> int:
        """Handle the datagrams the fault layer holds that are due by ``now_s`` (:meth:`poll` calls it
        on the wall clock; a caller feeding on another clock, e.g. a lockstep simulation, calls it)."""
        n = 0
        for t_arrival, datagram in self.fault.release(now_s):
            n += PayloadStreamReceiver.feed(self, datagram, t_arrival)
        self.counters["fault_dropped"] = self.fault.counters["dropped"]
        self.counters["fault_delayed"] = self.fault.counters["delayed"]
        return n

    def _accept(self, f: FrameView, arrival_s: float) -> int:
        c = self.counters
        src = (f.sysid, f.compid)
        last = self._last_seq.get(src)
        if last is not None:
            c["dropped"] += (f.seq - last - 1) & 0xFF
        self._last_seq[src] = f.seq
        try:
            if f.msgid == _IMU_WIRE.msgid:
                name = "HIGHRES_IMU"
                self.latest_imu = self._imu_sample(_IMU_WIRE.fields(f.payload), f, arrival_s)
            elif f.msgid == _ODOM_WIRE.msgid:
                name = "ODOMETRY"
                self.latest_odometry = self._odometry_sample(_ODOM_WIRE.fields(f.payload), f, arrival_s)
            else:
                name = self._mav.decode(bytearray(f.raw)).get_type()
                if name == "HEARTBEAT":
                    self.latest_heartbeat_arrival_s = arrival_s
        except Exception as e:  # pymavlink MAVError, struct errors, our own checks
            c["malformed"] += 1
            logger.debug("payload stream: dropped a genuine but unusable msgid %d: %s", f.msgid, e)
            return 0
        c["accepted"] += 1
        c[name] = c.get(name, 0) + 1
        dq = self._arrivals.get(name)
        if dq is None:
            dq = self._arrivals[name] = deque()
            self._first_arrival[name] = arrival_s
        dq.append(arrival_s)
        horizon = arrival_s - self.rate_window_s
        while dq and dq[0] < horizon:
            dq.popleft()
        return 1

    @staticmethod
    def _imu_sample(t: tuple, f: FrameView, arrival_s: float) -> ImuSample:
        """An ImuSample from HIGHRES_IMU's wire fields ``t`` (``_IMU_WIRE``)."""
        vals = _IMU_VALUES(t)
        if not _finite_f32(vals):
            raise _BadMessage("non-finite HIGHRES_IMU field")
        if max(map(abs, vals[0:3])) > MAX_ACCEL_M_S2 or max(map(abs, vals[3:6])) > MAX_RATE_RAD_S:
            raise _BadMessage("HIGHRES_IMU accel/gyro out of range")
        v = _ro(vals[0:9])  # one read-only array; its views are read-only too
        time_usec, fields_updated = _IMU_INTS(t)
        return ImuSample(time_usec, arrival_s, v[0:3], v[3:6], v[6:9], vals[9], vals[11], vals[12], fields_updated,
                         f.sysid, f.compid)  # fmt: skip

    @staticmethod
    def _odometry_sample(t: tuple, f: FrameView, arrival_s: float) -> OdometrySample:
        """An OdometrySample from ODOMETRY's wire fields ``t`` (``_ODOM_WIRE``)."""
        time_usec, frame_id, child_frame_id, reset_counter, estimator_type, quality = _ODOM_INTS(t)
        if frame_id != mavlink2.MAV_FRAME_LOCAL_NED or child_frame_id != mavlink2.MAV_FRAME_BODY_FRD:
            raise _BadMessage(f"unsupported ODOMETRY frames {frame_id}/{child_frame_id}")
        vals = _ODOM_VALUES(t)  # x y z, vx vy vz, rollspeed pitchspeed yawspeed
        q = _ODOM_Q(t)
        if not _finite_f32(vals) or not _finite_f32(q):
            raise _BadMessage("non-finite ODOMETRY field")
        if (max(map(abs, vals[0:3])) > MAX_POSITION_M or max(map(abs, vals[3:6])) > MAX_SPEED_M_S
                or max(map(abs, vals[6:9])) > MAX_RATE_RAD_S):  # fmt: skip
            raise _BadMessage("ODOMETRY position/velocity/rate out of range")
        qn = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        if abs(qn - 1.0) > _QUAT_NORM_TOL:
            raise _BadMessage(f"ODOMETRY quaternion norm {qn}")
        v = _ro(vals)
        pose_cov, vel_cov = _ODOM_COV(t)
        return OdometrySample(
            time_usec, arrival_s, v[0:3], _ro([q[0] / qn, q[1] / qn, q[2] / qn, q[3] / qn]), v[3:6], v[6:9],
            _covariance(pose_cov), _covariance(vel_cov), reset_counter, estimator_type, quality, f.sysid, f.compid,
        )  # fmt: skip

    # --- statistics ----------------------------------------------------------------------

    def rates_hz(self, now_s: float | None = None) -> dict[str, float]:
        """Arrival rate [Hz] per message type over the last ``rate_window_s`` (local clock).

        Counts arrivals in (now - window, now] over the window, or over the time since the
        type's first arrival while that is shorter than the window.
        """
        now = time.monotonic() if now_s is None else now_s
        out: dict[str, float] = {}
        W = self.rate_window_s
        for name, dq in self._arrivals.items():
            horizon = now - W
            while dq and dq[0] <= horizon:
                dq.popleft()
            span = min(W, now - self._first_arrival[name])
            if span <= 0.0 or not dq:
                out[name] = 0.0
            elif span < W:
                out[name] = (len(dq) - 1) / (dq[-1] - dq[0]) if len(dq) > 1 and dq[-1] > dq[0] else 0.0
            else:
                out[name] = len(dq) / W
        return out
