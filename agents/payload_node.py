"""``towline payload-node``: the process on the payload's own computer (issue 16).  It reads a MAVLink device
mounted on the payload -- typically a flight controller running PX4 as a sensor pod, its raw IMU (HIGHRES_IMU)
and its EKF2 estimate (ODOMETRY, ESTIMATOR_STATUS, GPS_GLOBAL_ORIGIN) -- over serial or UDP, turns it into the
payload stream contract (DESIGN.md "Payload IMU stream", the simulator's producer ``sim_bridge.payload_imu``,
the receiver ``agents.payload_stream``), signs it and sends each message once to every destination (a subnet
broadcast, a list of unicast addresses, a multicast group).

The contract: HIGHRES_IMU in the payload's body frame (FRD) at the payload's body origin, ODOMETRY with the pose
of the payload's body origin in the shared origin's NED (frame_id LOCAL_NED), its twist in body axes
(child_frame_id BODY_FRD), from sysid 100 / compid 200 (MAV_COMP_ID_IMU), MAVLink 2 signed.

From the sensor to the payload (``Mounting``: ``R_BS`` maps the sensor's FRD axes to the payload's, ``r`` is the
sensor's position in the payload's body frame from its body origin, m), for a rigid payload:
    gyro_B = R_BS gyro_S;  mag_B = R_BS mag_S
    f_B = R_BS f_S - (dOmega x r + Omega x (Omega x r))       (specific force moved to the body origin)
    R_NB = R_NS R_BS^T;  p_O = o + p_S - R_NB r               (o: the EKF origin in the shared frame)
    v_O = R_NS v_S - R_NB (Omega x r),  twist v_B = R_NB^T v_O
with dOmega from consecutive gyro samples.  The EKF's origin (GPS_GLOBAL_ORIGIN) is put in the shared frame of
the scenario's origin (``towline.geo``); EKF2's NED axes are the shared ones (true north, down).  Covariances pass
through unrotated, diagonal only (they describe the sensor's estimate; the agents use the diagonal only as a
quality hint).
``time_usec`` passes through: the source's clock is the stream's (the mission) clock every agent shares.

The gate (``SourceHealth``, pure: the caller passes the times): the stream starts only once the source has
been healthy for ``check_s`` -- HIGHRES_IMU and ODOMETRY arriving at no less than ``min_rate_fraction`` of their
rates over the last second, their ``time_usec`` strictly increasing and advancing with the wall clock, the
estimator's status fresh with attitude, velocity and position valid and no GPS glitch or accelerometer error,
the EKF origin known, every value finite, the pod's parameters read and none of POD_PARAM_RULES' bits set
(a PX4 pod's EKF2 with them drifts once carried) -- and it stops, loudly (an error in the log, a STATUSTEXT on the
stream, ``counters["stops"]``), the moment any of that fails, rather than send stale or invalid data; it starts
again only after ``check_s`` of health.  A source whose link fails (a read raises: a serial cable pulled, a USB pod
re-enumerating) stops the stream the same way; the node reopens it every ``REOPEN_S`` and goes through the gate
again."""

from __future__ import annotations

import logging
import math
import socket
import struct
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from towline.attitude import dcm_to_quat, quat_to_dcm, rpy_deg_to_dcm
from towline.geo import ned_from_geodetic
from towline.mavlink_signing import TIMESTAMP_MAX, signing_mavlink, unix_to_signing_timestamp
from towline.wiring import parse_serial_url

log = logging.getLogger(__name__)

NODE_SYSID, NODE_COMPID = 100, mavlink2.MAV_COMP_ID_IMU  # the contract's source (agents.payload_stream)
IMU_RATE_HZ, ODOM_RATE_HZ, STATUS_RATE_HZ = 250.0, 50.0, 5.0  # asked of the source (SET_MESSAGE_INTERVAL)
# ESTIMATOR_STATUS.flags: what must be set, and what must not
ESTIMATOR_NEEDED = (mavlink2.ESTIMATOR_ATTITUDE | mavlink2.ESTIMATOR_VELOCITY_HORIZ | mavlink2.ESTIMATOR_VELOCITY_VERT
                    | mavlink2.ESTIMATOR_POS_HORIZ_REL | mavlink2.ESTIMATOR_POS_HORIZ_ABS
                    | mavlink2.ESTIMATOR_POS_VERT_ABS)  # fmt: skip
# (not CONST_POS_MODE: PX4 v1.16 SITL reports it beside a valid GNSS position and velocity, flags 0x3bf measured
# on the ground with EKF2 fusing HIL_GPS)
ESTIMATOR_BAD = mavlink2.ESTIMATOR_GPS_GLITCH | mavlink2.ESTIMATOR_ACCEL_ERROR
HIGHRES_IMU_FIELDS = 0x1FF  # accel, gyro, mag (x, y, z each)
# A PX4 pod never arms, so PX4 thinks it landed for the whole flight, and "at rest" whenever it turns slower
# than 3 deg/s for a second; two of EKF2's on-ground behaviours then corrupt a carried payload's estimate
# (measured in the field rehearsal, docs/field-deployment.md section 1).  Each: the bits that must be clear, why.
POD_PARAM_RULES = {
    "EKF2_GPS_CHECK": (
        0b1111 << 5,
        "bits 5-8 (the on-ground GNSS drift checks) must be clear: they fail as the "
        "payload is lifted and EKF2 stops fusing GNSS (543: PX4 v1.16's 1023 without them)",
    ),
    "EKF2_IMU_CTRL": (
        0b1,
        "bit 0 (gyro bias) must be clear: 'at rest', EKF2 learns a slowly turning payload as "
        "gyro bias and the attitude drifts with it (6: accel bias and gravity vector)",
    ),
}
# ODOMETRY's twist frames taken: body axes (the contract's), or NED (PX4 v1.16: EKF2's velocity frame)
ODOM_TWIST_FRAMES = (mavlink2.MAV_FRAME_BODY_FRD, mavlink2.MAV_FRAME_LOCAL_NED)
REOPEN_S = 1.0  # a failed source link is reopened this often


@dataclass(frozen=True)
class Mounting:
    """The sensor on the payload: ``R_BS`` (3, 3) maps sensor FRD vectors to payload body FRD, ``lever_arm_m``
    (3,) the sensor's position in the payload body frame from the payload's body origin, m."""

    R_BS: np.ndarray = field(default_factory=lambda: np.eye(3))
    lever_arm_m: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @classmethod
    def from_rpy_deg(cls, roll_pitch_yaw_deg, lever_arm_m) -> Mounting:
        """``R_BS`` from the sensor's roll, pitch, yaw in the payload frame (deg, z-y-x: R = Rz(yaw) Ry(pitch)
        Rx(roll), as PX4's SENS_BOARD_ROT angles: ``towline.attitude.rpy_deg_to_dcm``)."""
        R = rpy_deg_to_dcm(roll_pitch_yaw_deg)
        return cls(R, np.asarray(lever_arm_m, dtype=float).reshape(3))


def param_int(value: float, param_type: int) -> int:
    """An integer parameter as PARAM_VALUE carries it: PX4 sends an INT32's bits in the float (bytewise
    encoding); other autopilots its value as a float (C cast)."""
    if param_type == mavlink2.MAV_PARAM_TYPE_INT32:
        return struct.unpack("<i", struct.pack("<f", value))[0]
    return int(round(value))


def imu_to_payload(m: Mounting, accel_S, gyro_S, mag_S, omega_dot_B) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One IMU sample (specific force m/s^2, rate rad/s, field gauss, all (3,) sensor FRD) as the payload's body
    origin feels it, body FRD; ``omega_dot_B`` (3,) rad/s^2 the body's angular acceleration."""
    R, r = m.R_BS, m.lever_arm_m
    w = R @ np.asarray(gyro_S, dtype=float)
    f = R @ np.asarray(accel_S, dtype=float) - (np.cross(omega_dot_B, r) + np.cross(w, np.cross(w, r)))
    return f, w, R @ np.asarray(mag_S, dtype=float)


def odometry_to_payload(m: Mounting, origin_m, p_S, q_NS, v_S, w_S_body, velocity_in_body: bool = True):
    """One estimate of the sensor (position (3,) m in its EKF's NED, quaternion (4,) sensor FRD -> NED, velocity
    (3,) m/s in sensor axes, or in NED if not ``velocity_in_body`` (PX4 v1.16 sends EKF2's velocity in NED:
    child_frame_id LOCAL_NED), rate (3,) rad/s in sensor axes) as the payload body origin's: (position shared
    NED, quaternion body FRD -> NED, velocity (3,) body axes, rate (3,) body axes).  ``origin_m`` (3,): the EKF
    origin in the shared NED."""
    R_NS = quat_to_dcm(np.asarray(q_NS, dtype=float))
    R_NB = R_NS @ m.R_BS.T
    w_B = m.R_BS @ np.asarray(w_S_body, dtype=float)
    arm_N = R_NB @ m.lever_arm_m
    p_O = np.asarray(origin_m, dtype=float) + np.asarray(p_S, dtype=float) - arm_N
    v_N = R_NS @ np.asarray(v_S, dtype=float) if velocity_in_body else np.asarray(v_S, dtype=float)
    v_O = v_N - R_NB @ np.cross(w_B, m.lever_arm_m)
    return p_O, dcm_to_quat(R_NB), R_NB.T @ v_O, w_B


COV21_DIAGONAL = (0, 6, 11, 15, 18, 20)  # the diagonal of a 6x6 row-major upper triangle (MAVLink)


def contract_covariance(cov21) -> list[float]:
    """The source's 21-element covariance as the contract carries it: its diagonal, zeros elsewhere (PX4 v1.16
    fills the off-diagonal terms with NaN, which the agents would drop as malformed); a diagonal that is not all
    finite becomes "unknown" (NaN first, MAVLink's convention)."""
    diag = [float(cov21[i]) for i in COV21_DIAGONAL]
    out = [0.0] * 21
    if not all(math.isfinite(d) for d in diag):
        out[0] = float("nan")
        return out
    for i, d in zip(COV21_DIAGONAL, diag, strict=True):
        out[i] = d
    return out


class SourceHealth:
    """Whether the source may feed the stream (see the module's gate); pure: ``now_s`` is the caller's wall
    clock (``time.monotonic``) at each sample's arrival.

    A rate is counted on the source's own clock: the samples whose ``time_usec`` lies within the second before
    the newest one (what the source measured, whatever the network did to the arrivals), and a stream that has
    not arrived for ``silence_s`` of wall time counts as none.  The source's clock must advance with the wall's
    within ``clock_tolerance``: 0.2 for a real sensor; a SITL rehearsal's pod runs on a lockstep simulator at
    its real-time factor (0.4-1.0 measured on two cores) and is started with a wider one
    (``mission.topology.POD_CLOCK_TOLERANCE``)."""

    def __init__(self, imu_rate_hz: float = IMU_RATE_HZ, odom_rate_hz: float = ODOM_RATE_HZ,
                 min_rate_fraction: float = 0.8, status_timeout_s: float = 1.0,
                 clock_tolerance: float = 0.2, silence_s: float = 0.25, pod_params: bool = False):  # fmt: skip
        self.min_hz = {"HIGHRES_IMU": min_rate_fraction * imu_rate_hz, "ODOMETRY": min_rate_fraction * odom_rate_hz}
        self.status_timeout_s = status_timeout_s
        self.clock_tolerance = clock_tolerance
        self.silence_s = silence_s
        # POD_PARAM_RULES' names -> the pod's value (None: not read yet); empty: not checked (towline payload-node
        # checks them unless --pod-params off)
        self.pod_params: dict[str, int | None] = dict.fromkeys(POD_PARAM_RULES) if pod_params else {}
        self.arrivals: dict[str, deque] = {k: deque() for k in self.min_hz}  # (wall arrival, time_usec)
        self.last_usec: dict[str, int] = {}
        self.clock: dict[str, tuple[float, int]] = {}  # type -> (wall, usec) a second or more ago
        self.status: tuple[float, int] | None = None  # (arrival, ESTIMATOR_STATUS.flags)
        self.origin_known = False
        self.fault: str | None = None  # a sample-level fault (time backwards, non-finite), until the next check

    def sample(self, kind: str, now_s: float, time_usec: int, values) -> None:
        """A HIGHRES_IMU or ODOMETRY from the source: its arrival, its clock, its values (finite?)."""
        last = self.last_usec.get(kind)
        if last is not None and time_usec <= last:
            self.fault = f"{kind} time_usec went from {last} to {time_usec} (not increasing)"
        elif not all(math.isfinite(float(x)) for x in values):
            self.fault = f"{kind} carries a non-finite value"
        self.last_usec[kind] = time_usec
        q = self.arrivals[kind]
        q.append((now_s, time_usec))
        while q and q[0][1] < time_usec - 2_000_000:  # (the count's window is the newest second of any kind)
            q.popleft()
        ref = self.clock.get(kind)
        if ref is None or now_s - ref[0] > 2.0:
            self.clock[kind] = (now_s, time_usec)
        elif now_s - ref[0] >= 1.0:
            rate = (time_usec - ref[1]) * 1e-6 / (now_s - ref[0])
            if abs(rate - 1.0) > self.clock_tolerance:
                self.fault = f"{kind}'s clock runs at {rate:.2f} s per wall second"
            self.clock[kind] = (now_s, time_usec)

    def estimator(self, now_s: float, flags: int) -> None:
        self.status = (now_s, int(flags))

    def problems(self, now_s: float) -> list[str]:
        """Why the source may not feed the stream at ``now_s`` (empty: healthy)."""
        out = []
        src_now = max((q[-1][1] for q in self.arrivals.values() if q), default=0)  # the source's clock, newest
        for kind, hz in self.min_hz.items():
            q = self.arrivals[kind]
            n = 0 if not q or now_s - q[-1][0] > self.silence_s else sum(1 for _, u in q if u > src_now - 1_000_000)
            if n < hz:
                out.append(f"{kind} at {n} Hz (< {hz:g})")
        if self.status is None or now_s - self.status[0] > self.status_timeout_s:
            out.append("no ESTIMATOR_STATUS" + ("" if self.status is None else f" for {now_s - self.status[0]:.1f} s"))
        else:
            flags = self.status[1]
            if flags & ESTIMATOR_NEEDED != ESTIMATOR_NEEDED or flags & ESTIMATOR_BAD:
                out.append(f"estimator not valid (ESTIMATOR_STATUS.flags 0x{flags:x})")
        if not self.origin_known:
            out.append("no EKF origin (GPS_GLOBAL_ORIGIN)")
        for name, value in self.pod_params.items():
            if value is None:
                out.append(f"pod parameter {name} not read yet")
            elif value & POD_PARAM_RULES[name][0]:
                out.append(f"pod parameter {name} = {value}: {POD_PARAM_RULES[name][1]}")
        if self.fault is not None:
            out.append(self.fault)
        return out

    def clear_fault(self) -> None:
        self.fault = None


class StreamSender:
    """The signed stream: each message packed once (sysid 100, compid 200) and sent to every destination.
    Signing timestamps from the wall clock, strictly increasing."""

    def __init__(self, key: bytes, dests: list[tuple[str, int]], link_id: int = 0, multicast_ttl: int = 1):
        self.dests = dests
        self.mav = signing_mavlink(key, NODE_SYSID, NODE_COMPID, link_id)
        self._ts_last = -1
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        self.sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, multicast_ttl)
        self.counters = {"HIGHRES_IMU": 0, "ODOMETRY": 0, "HEARTBEAT": 0, "STATUSTEXT": 0, "send_errors": 0}

    def send(self, msg) -> None:
        ts = max(unix_to_signing_timestamp(time.time()), self._ts_last + 1)
        self._ts_last = min(ts, TIMESTAMP_MAX)
        self.mav.signing.timestamp = self._ts_last
        frame = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        for d in self.dests:
            try:
                self.sock.sendto(frame, d)
            except OSError:
                self.counters["send_errors"] += 1
        self.counters[msg.get_type()] = self.counters.get(msg.get_type(), 0) + 1

    def close(self) -> None:
        self.sock.close()


class PayloadNode:
    """The node: ``source`` a pymavlink connection to the sensor pod (``open_source``), ``origin`` the shared
    origin (lat deg, lon deg, alt m), ``check_s`` how long the source must be healthy before the stream
    (re)starts.  ``step`` handles one message; ``run`` loops until ``duration_s`` or a signal."""

    def __init__(self, source, sender: StreamSender, mounting: Mounting, origin: tuple[float, float, float],
                 health: SourceHealth | None = None, check_s: float = 2.0,
                 reopen: Callable[[], object] | None = None):  # fmt: skip
        """``reopen``: a new connection to the source (``open_source``), tried every ``REOPEN_S`` once its link
        failed (a serial cable pulled, a USB pod re-enumerated); without it the node stays stopped."""
        self.source, self.sender, self.mounting, self.origin = source, sender, mounting, origin
        self.reopen = reopen
        self._next_reopen_s = 0.0
        self.health = health or SourceHealth()
        self.check_s = check_s
        self.streaming = False
        self.healthy_since_s: float | None = None
        self.ekf_origin_m: np.ndarray | None = None
        self.last_gyro: tuple[int, np.ndarray] | None = None  # (time_usec, body rate) for dOmega
        self.omega_dot = np.zeros(3)
        self.stops: list[dict] = []  # every stop: {"t_wall", "why"}
        self.counters = {"source_messages": 0, "dropped_while_stopped": 0, "starts": 0, "stops": 0,
                         "source_errors": 0, "reopens": 0}  # fmt: skip
        self._next_request_s = 0.0
        self._next_hb_s = 0.0
        self.waiting_for: list[str] = []  # while not streaming: what the gate still wants (logged every 5 s)
        self._next_wait_log_s = 0.0

    # -- the source
    def request_streams(self) -> None:
        """The rates the contract needs (SET_MESSAGE_INTERVAL) and the EKF origin (REQUEST_MESSAGE)."""
        s, t = self.source, self.source.target_system or 1
        for mid, hz in ((105, IMU_RATE_HZ), (331, ODOM_RATE_HZ), (230, STATUS_RATE_HZ)):
            s.mav.command_long_send(t, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, 1e6 / hz, 0, 0, 0, 0, 0)
        if self.ekf_origin_m is None:
            s.mav.command_long_send(t, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, 49, 0, 0, 0, 0, 0, 0)
        for name, value in self.health.pod_params.items():
            if value is None:
                s.mav.param_request_read_send(t, 1, name.encode(), -1)

    def step(self, msg, now_s: float) -> None:
        """One message from the source at wall time ``now_s``."""
        self.counters["source_messages"] += 1
        kind, h = msg.get_type(), self.health
        if kind == "HIGHRES_IMU":
            gyro = np.array([msg.xgyro, msg.ygyro, msg.zgyro])
            h.sample(kind, now_s, msg.time_usec, (msg.xacc, msg.yacc, msg.zacc, *gyro, msg.xmag, msg.ymag, msg.zmag))
            w_B = self.mounting.R_BS @ gyro
            if self.last_gyro is not None and msg.time_usec > self.last_gyro[0] and np.all(np.isfinite(w_B)):
                self.omega_dot = (w_B - self.last_gyro[1]) / ((msg.time_usec - self.last_gyro[0]) * 1e-6)
            self.last_gyro = (msg.time_usec, w_B)
            self._gate(now_s)
            if self.streaming:
                self._send_imu(msg)
        elif kind == "ODOMETRY":
            h.sample(kind, now_s, msg.time_usec, (msg.x, msg.y, msg.z, *msg.q, msg.vx, msg.vy, msg.vz,
                                                  msg.rollspeed, msg.pitchspeed, msg.yawspeed))  # fmt: skip
            if msg.frame_id != mavlink2.MAV_FRAME_LOCAL_NED or msg.child_frame_id not in ODOM_TWIST_FRAMES:
                h.fault = f"ODOMETRY in frames {msg.frame_id}/{msg.child_frame_id}, not LOCAL_NED/BODY_FRD or NED"
            self._gate(now_s)
            if self.streaming:
                self._send_odometry(msg)
        elif kind == "ESTIMATOR_STATUS":
            h.estimator(now_s, msg.flags)
        elif kind == "PARAM_VALUE" and msg.param_id in h.pod_params:
            h.pod_params[msg.param_id] = param_int(msg.param_value, msg.param_type)
        elif kind == "GPS_GLOBAL_ORIGIN":
            o = ned_from_geodetic(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3, self.origin)
            if self.ekf_origin_m is not None and np.linalg.norm(o - self.ekf_origin_m) > 0.01:
                h.fault = "the EKF origin moved"  # a reset: everything before it is in another frame
            self.ekf_origin_m = o
            h.origin_known = True

    def _gate(self, now_s: float) -> None:
        problems = self.health.problems(now_s)
        self.waiting_for = problems
        if problems and not self.streaming and now_s >= self._next_wait_log_s:
            self._next_wait_log_s = now_s + 5.0
            log.warning("payload node: not streaming: %s", "; ".join(problems))
        if problems:
            self.healthy_since_s = None
            if self.streaming:
                self.streaming = False
                why = "; ".join(problems)
                self.stops.append({"t_wall": now_s, "why": why})
                self.counters["stops"] += 1
                log.error("payload node: STREAM STOPPED: the source degraded: %s", why)
                self.sender.send(mavlink2.MAVLink_statustext_message(
                    mavlink2.MAV_SEVERITY_CRITICAL, f"payload stream stopped: {why}"[:50].encode()))  # fmt: skip
            self.health.clear_fault()
            return
        if self.healthy_since_s is None:
            self.healthy_since_s = now_s
        if not self.streaming and now_s - self.healthy_since_s >= self.check_s:
            self.streaming = True
            self.counters["starts"] += 1
            log.info("payload node: the source is healthy (%.1f s): streaming", self.check_s)

    # -- the stream
    def _send_imu(self, m) -> None:
        f, w, mag = imu_to_payload(self.mounting, (m.xacc, m.yacc, m.zacc), (m.xgyro, m.ygyro, m.zgyro),
                                   (m.xmag, m.ymag, m.zmag), self.omega_dot)  # fmt: skip
        self.sender.send(mavlink2.MAVLink_highres_imu_message(
            m.time_usec, *f.tolist(), *w.tolist(), *mag.tolist(), m.abs_pressure, m.diff_pressure,
            m.pressure_alt, m.temperature, HIGHRES_IMU_FIELDS | (m.fields_updated & ~0x1FF), 0))  # fmt: skip

    def _send_odometry(self, m) -> None:
        p, q, v, w = odometry_to_payload(self.mounting, self.ekf_origin_m, (m.x, m.y, m.z), m.q, (m.vx, m.vy, m.vz),
                                         (m.rollspeed, m.pitchspeed, m.yawspeed),
                                         m.child_frame_id == mavlink2.MAV_FRAME_BODY_FRD)  # fmt: skip
        self.sender.send(mavlink2.MAVLink_odometry_message(
            m.time_usec, mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD, *p.tolist(), q.tolist(),
            *v.tolist(), *w.tolist(), contract_covariance(m.pose_covariance),
            contract_covariance(m.velocity_covariance), m.reset_counter, mavlink2.MAV_ESTIMATOR_TYPE_GPS_INS,
            m.quality))  # fmt: skip

    def housekeeping(self, now_s: float) -> None:
        """Once a loop: the node's HEARTBEAT (1 Hz; MAV_STATE_CRITICAL while the stream is stopped), the rate and
        origin requests (every 2 s: a source that rebooted forgets them), the gate on a silent source."""
        if now_s >= self._next_hb_s:
            self._next_hb_s = now_s + 1.0
            state = mavlink2.MAV_STATE_ACTIVE if self.streaming else mavlink2.MAV_STATE_CRITICAL
            self.sender.send(mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, state, 3))  # fmt: skip
        if now_s >= self._next_request_s and self.source is not None:
            unread = any(v is None for v in self.health.pod_params.values())
            self._next_request_s = now_s + (0.5 if unread else 2.0)  # parameters: asked again soon until read
            self.request_streams()
        self._gate(now_s)

    # -- the source's link
    def source_failed(self, now_s: float, error: Exception) -> None:
        """The source's link failed (a read raised: pyserial's SerialException is an OSError): the stream stops
        at once (the gate's fault), the link is closed, ``reopen`` tried from now on."""
        self.counters["source_errors"] += 1
        log.error("payload node: the source's link failed: %s", error)
        self.health.fault = f"source link failed ({error})"
        try:
            self.source.close()
        except OSError:
            pass
        self.source = None
        self._next_reopen_s = now_s

    def try_reopen(self, now_s: float) -> None:
        """Once every ``REOPEN_S`` while the link is down: a new connection, or the reason it failed logged."""
        if self.reopen is None or now_s < self._next_reopen_s:
            return
        self._next_reopen_s = now_s + REOPEN_S
        try:
            self.source = self.reopen()
        except (ValueError, OSError) as e:  # open_source's ValueError: the device is not there (yet)
            log.warning("payload node: reopening the source: %s", e)
            return
        self.counters["reopens"] += 1
        self._next_request_s = now_s  # ask the (perhaps rebooted) source for its streams at once
        self.health.pod_params = dict.fromkeys(self.health.pod_params)  # and its parameters again
        log.warning("payload node: the source's link is open again; streaming after %.1f s of health", self.check_s)

    def receive(self):
        """The source's next message (0.05 s at most), or None; a failed link handed to ``source_failed``."""
        if self.source is None:
            self.try_reopen(time.monotonic())
            time.sleep(0.05)
            return None
        try:
            return self.source.recv_match(blocking=True, timeout=0.05)
        except OSError as e:
            self.source_failed(time.monotonic(), e)
            return None

    def run(self, duration_s: float | None = None) -> dict:
        """Until ``duration_s`` (wall) or KeyboardInterrupt/SIGTERM (the caller's); returns the statistics."""
        t_end = None if duration_s is None else time.monotonic() + duration_s
        try:
            while t_end is None or time.monotonic() < t_end:
                msg = self.receive()
                now = time.monotonic()
                if msg is not None and msg.get_type() != "BAD_DATA":
                    self.step(msg, now)
                self.housekeeping(now)
        finally:
            self.sender.close()
        return self.stats()

    def stats(self) -> dict:
        return {"streaming": self.streaming, "waiting_for": self.waiting_for, "stops": self.stops,
                "counters": dict(self.counters),
                "sent": dict(self.sender.counters),
                "ekf_origin_m": None if self.ekf_origin_m is None else self.ekf_origin_m.tolist()}  # fmt: skip


def open_source(url: str):
    """A pymavlink connection to the sensor pod: ``udpin:HOST:PORT`` / ``udpout:`` / ``tcp:``, or
    ``serial:///dev/ttyACM0:921600`` (``towline.wiring.parse_serial_url``; pymavlink's serial needs pyserial).
    A ValueError saying what is wrong with the URL or the device."""
    import os

    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    ids = {"source_system": NODE_SYSID, "source_component": NODE_COMPID, "dialect": "common"}
    if not url.startswith("serial://"):
        return mavutil.mavlink_connection(url, **ids)
    device, baud = parse_serial_url(url)
    try:
        import serial  # pymavlink's serial transport
    except ImportError:
        raise ValueError(f"{url}: a serial source needs pyserial (pip install pyserial)") from None
    if not os.path.exists(device):
        raise ValueError(f"{url!r}: no such serial device {device}")
    mavutil.set_dialect(ids.pop("dialect"))
    try:  # mavserial itself: mavlink_connection would read a regular file at that path as a log
        return mavutil.mavserial(device, baud=baud, **ids)
    except (serial.SerialException, OSError) as e:  # e.g. not a tty, or not in the dialout group
        raise ValueError(f"{url!r}: cannot open {device}: {e}") from None
