"""The payload's own MAVLink system: sensor models and the signed broadcast stream.

The payload carries an onboard sensor node (DESIGN.md "Payload IMU stream"): HEARTBEAT
(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, compid MAV_COMP_ID_IMU 200, sysid
100 by default), HIGHRES_IMU at 250 Hz and ODOMETRY at 50 Hz. The server calls
:meth:`PayloadImuNode.update` every physics step with the truth; the node samples its
sensor models when a message is due, holds each sample for its latency, then sends every
message as ONE datagram to a broadcast address (so the cost does not grow with the number
of listeners), MAVLink 2 signed.

Frames and units (towline conventions): world NED with gravity ``+g e3``, body FRD,
quaternions Hamilton ``(w, x, y, z)`` with ``R(q)`` mapping FRD to NED (MAVLink's "from NED
to FRD" is the same quaternion), SI units except where MAVLink fixes others (gauss, hPa,
degC).

* HIGHRES_IMU (#105), body FRD: ``acc = R^T (a - g e3) + b_a + n`` (specific force: an
  upright body at rest reads ``[0, 0, -g]``), ``gyro = Omega + b_g + n``,
  ``mag = R^T m_world + n`` (gauss), barometer from the 1976 standard atmosphere at the
  altitude ``origin_alt_m - z``; ``time_usec`` = simulation time of the sample.
* ODOMETRY (#331): frame_id MAV_FRAME_LOCAL_NED (the scenario's shared origin),
  child_frame_id MAV_FRAME_BODY_FRD; the twist is in the child frame, so
  ``v = R^T v_world`` and the rates are the body rate. Covariances are the 21-element
  row-major upper triangles of the 6x6 matrices over (x, y, z, roll, pitch, yaw) and
  (vx, vy, vz, rollspeed, pitchspeed, yawspeed): the diagonal sits at indices
  0, 6, 11, 15, 18, 20 and holds the configured variances (never NaN = "unknown").

Signing timestamps follow the simulation clock mapped onto the signing epoch: t_s = 0 is
the wall-clock time at construction (so pymavlink/MAVProxy receivers, which reject a new
stream more than a minute behind their clock, accept it), 10 us ticks, strictly increasing.
"""

from __future__ import annotations

import logging
import math
import socket
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from towline.attitude import quat_multiply, quat_to_dcm
from towline.mavlink_signing import TIMESTAMP_MAX, signing_mavlink, unix_to_signing_timestamp
from towline.wiring import BROADCAST_ADDR, PAYLOAD_STREAM_PORT

logger = logging.getLogger(__name__)

G_M_S2 = 9.81
PAYLOAD_SYSID = 100
PAYLOAD_COMPID = mavlink2.MAV_COMP_ID_IMU  # 200
DEFAULT_MAG_FIELD_GAUSS = (0.18, 0.0, 0.45)  # mid-latitude field, NED

HIGHRES_IMU_FIELDS_UPDATED = (
    0x1FF  # x/y/z acc, gyro, mag
    | mavlink2.HIGHRES_IMU_UPDATED_ABS_PRESSURE
    | mavlink2.HIGHRES_IMU_UPDATED_PRESSURE_ALT
    | mavlink2.HIGHRES_IMU_UPDATED_TEMPERATURE
)  # 0x1BFF: everything but diff_pressure (the payload has no pitot)

COV21_DIAGONAL = (0, 6, 11, 15, 18, 20)  # diagonal of a 6x6 row-major upper triangle


def covariance21_from_diagonal(variances: Sequence[float]) -> list[float]:
    """The 21-element MAVLink upper-triangle covariance of a diagonal 6x6 matrix."""
    out = [0.0] * 21
    for i, v in zip(COV21_DIAGONAL, variances, strict=True):
        out[i] = float(v)
    return out


def standard_atmosphere(alt_m: float) -> tuple[float, float]:
    """(pressure [Pa], temperature [K]) of the ISA troposphere at geopotential altitude ``alt_m``."""
    T = 288.15 - 0.0065 * alt_m
    return 101325.0 * (T / 288.15) ** 5.255877, T


def pressure_altitude_m(p_Pa: float) -> float:
    """Inverse of :func:`standard_atmosphere` (troposphere)."""
    return (288.15 / 0.0065) * (1.0 - (p_Pa / 101325.0) ** (1.0 / 5.255877))


@dataclass(frozen=True)
class ImuNoise:
    """Sensor error model; every standard deviation is per axis.

    White noise figures are per-sample standard deviations (the defaults are those of a
    good MEMS IMU sampled at 250 Hz; they do not rescale if the rate changes). Bias random
    walks grow the bias variance by ``rw**2 * dt``. Latencies delay the message, not its
    ``time_usec`` (which stays the sampling time, as a real sensor stamps it).
    """

    accel_white_m_s2: float = 0.02
    accel_bias_rw_m_s2_per_sqrt_s: float = 1e-4
    accel_bias_init_m_s2: float = 0.0  # std of the turn-on bias
    gyro_white_rad_s: float = 0.002
    gyro_bias_rw_rad_s_per_sqrt_s: float = 1e-5
    gyro_bias_init_rad_s: float = 0.0
    mag_white_gauss: float = 0.002
    baro_white_Pa: float = 0.0
    position_white_m: float = 0.02  # RTK-grade pose (a 1 m cable's direction comes from positions)
    velocity_white_m_s: float = 0.02
    attitude_white_deg: float = 0.2
    odom_rate_white_rad_s: float = 0.002
    pose_latency_s: float = 0.02
    imu_latency_s: float = 0.002

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"ImuNoise.{f.name} must be a finite number >= 0, got {v!r}")

    @classmethod
    def none(cls) -> ImuNoise:
        """No noise, no bias, no latency: the node reports the truth (for tests)."""
        return cls(**{f.name: 0.0 for f in fields(cls)})


class _Schedule:
    """Due times ``t0 + k / rate``; at most one sample per update, a bounded backlog."""

    __slots__ = ("period", "t0", "k", "max_backlog")

    def __init__(self, rate_hz: float, max_backlog_s: float) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f"a message rate must be > 0 Hz, got {rate_hz!r}")
        self.period = 1.0 / rate_hz
        self.t0: float | None = None
        self.k = 0
        self.max_backlog = max(max_backlog_s, 2.0 * self.period)

    def due(self, t_s: float) -> tuple[bool, int]:
        """(whether a sample is due at ``t_s``, how many owed samples were skipped)."""
        if self.t0 is None:
            self.t0 = t_s
        if t_s + 1e-9 < self.t0 + self.k * self.period:
            return False, 0
        skipped = 0
        behind = t_s - (self.t0 + self.k * self.period)
        if behind > self.max_backlog:  # stalled too long: give up the owed samples
            skipped = int(behind / self.period)
            self.k += skipped
        self.k += 1
        return True, skipped


class PayloadImuNode:
    """The payload's onboard sensor node: sensor models + signed broadcast of the stream.

    key              32-byte signing key; None sends unsigned (only to test rejection)
    sysid, compid    the node's MAVLink identity (default 100, MAV_COMP_ID_IMU 200)
    dest             (address, port) the datagrams go to, once each (SO_BROADCAST is set)
    noise, seed      sensor error model and the seed of its numpy Generator
    imu_rate_hz, odom_rate_hz, heartbeat_rate_hz   message rates (sim time)
    mag_field_gauss  constant world (NED) magnetic field [gauss] at the scenario origin
    link_id          signing link id
    sock             an existing UDP socket to send on (not closed by :meth:`close`)
    tap              called with every datagram sent (the server's tlog)
    origin_alt_m     altitude [m AMSL] of the shared origin (barometer)
    timestamp_base_unix_s  UNIX time that simulation time 0 maps to (default: now)
    g_m_s2           gravity [m/s^2]

    At most one sample of each message is taken per :meth:`update`: the physics step must
    not exceed the sample period (1 ms vs 4 ms by default). After a stall the owed samples
    are caught up one per update; more than ``max_backlog_s`` of them are skipped and
    counted (``counters["imu_skipped"]``, ``["odom_skipped"]``).
    """

    def __init__(
        self,
        key: bytes | None,
        sysid: int = PAYLOAD_SYSID,
        compid: int = PAYLOAD_COMPID,
        dest: tuple[str, int] = (BROADCAST_ADDR, PAYLOAD_STREAM_PORT),
        noise: ImuNoise = ImuNoise(),  # noqa: B008 - frozen, immutable default
        seed: int = 0,
        imu_rate_hz: float = 250.0,
        odom_rate_hz: float = 50.0,
        mag_field_gauss: Sequence[float] = DEFAULT_MAG_FIELD_GAUSS,
        link_id: int = 0,
        sock: socket.socket | None = None,
        tap: Callable[[bytes], None] | None = None,
        *,
        heartbeat_rate_hz: float = 1.0,
        origin_alt_m: float = 0.0,
        timestamp_base_unix_s: float | None = None,
        g_m_s2: float = G_M_S2,
        max_backlog_s: float = 0.1,
    ) -> None:
        if key is not None and len(key) != 32:
            raise ValueError("a MAVLink signing key is 32 bytes")
        if not (1 <= sysid <= 255 and 0 <= compid <= 255 and 0 <= link_id <= 255):
            raise ValueError(f"bad MAVLink identity sysid={sysid} compid={compid} link_id={link_id}")
        mag = np.asarray(mag_field_gauss, dtype=float)
        if mag.shape != (3,) or not np.all(np.isfinite(mag)):
            raise ValueError("mag_field_gauss must be 3 finite numbers (NED, gauss)")
        self.key = key
        self.sysid, self.compid, self.link_id = sysid, compid, link_id
        self.dest = (str(dest[0]), int(dest[1]))
        self.noise = noise
        self.mag_field_gauss = mag
        self.origin_alt_m = float(origin_alt_m)
        self.g_m_s2 = float(g_m_s2)
        self.rng = np.random.default_rng(seed)
        self._imu = _Schedule(imu_rate_hz, max_backlog_s)
        self._odom = _Schedule(odom_rate_hz, max_backlog_s)
        self._hb = _Schedule(heartbeat_rate_hz, max_backlog_s)
        self._mav = signing_mavlink(key, sysid, compid, link_id)  # the timestamps: _signing_timestamp
        base = time.time() if timestamp_base_unix_s is None else float(timestamp_base_unix_s)
        self._ts_base = unix_to_signing_timestamp(base)
        self._ts_last = -1
        self._own_sock = sock is None
        if sock is None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            sock.setblocking(False)
        self.sock = sock
        self.tap = tap
        n = noise
        self._accel_bias = self.rng.normal(0.0, n.accel_bias_init_m_s2, 3) if n.accel_bias_init_m_s2 else np.zeros(3)
        self._gyro_bias = self.rng.normal(0.0, n.gyro_bias_init_rad_s, 3) if n.gyro_bias_init_rad_s else np.zeros(3)
        self._t_last_imu: float | None = None
        self._queue: deque[tuple[float, mavlink2.MAVLink_message]] = deque()  # (release time, message)
        self._pose_queue: deque[tuple[float, mavlink2.MAVLink_message]] = deque()
        self.reset_counter = 0
        self.last_sent: dict[str, mavlink2.MAVLink_message] = {}
        self.counters: dict[str, int] = {
            "HEARTBEAT": 0, "HIGHRES_IMU": 0, "ODOMETRY": 0,
            "send_errors": 0, "imu_skipped": 0, "odom_skipped": 0, "nonfinite_truth": 0,
        }  # fmt: skip
        d = n.attitude_white_deg * math.pi / 180.0
        self._pose_cov = covariance21_from_diagonal([n.position_white_m**2] * 3 + [d * d] * 3)
        self._vel_cov = covariance21_from_diagonal([n.velocity_white_m_s**2] * 3 + [n.odom_rate_white_rad_s**2] * 3)

    # --- public --------------------------------------------------------------------------

    @property
    def accel_bias_m_s2(self) -> np.ndarray:
        """Current accelerometer bias (3,) FRD [m/s^2] (truth of the model, for tests/logs)."""
        return self._accel_bias.copy()

    @property
    def gyro_bias_rad_s(self) -> np.ndarray:
        """Current gyro bias (3,) FRD [rad/s]."""
        return self._gyro_bias.copy()

    def notify_pose_reset(self) -> None:
        """The pose jumped (e.g. a re-initialised origin): bump ODOMETRY.reset_counter."""
        self.reset_counter = (self.reset_counter + 1) % 256

    def update(self, t_s: float, quat_wxyz, position_m, velocity_m_s, omega_rad_s, accel_m_s2) -> int:
        """Sample whatever is due at simulation time ``t_s`` and send what has come out of
        the latency queues. Returns the number of datagrams sent.

        t_s           simulation time [s] (monotonic)
        quat_wxyz     (4,) attitude, body FRD -> world NED (normalised here)
        position_m    (3,) NED, shared origin
        velocity_m_s  (3,) world NED
        omega_rad_s   (3,) body rate, FRD
        accel_m_s2    (3,) world acceleration dv/dt (the effect of all forces, gravity included)
        """
        t = float(t_s)
        hb_due, _ = self._hb.due(t)
        if hb_due:
            self._queue.append((t, self._heartbeat()))
        imu_due, imu_skip = self._imu.due(t)
        odom_due, odom_skip = self._odom.due(t)
        self.counters["imu_skipped"] += imu_skip
        self.counters["odom_skipped"] += odom_skip
        if imu_due or odom_due:
            q = np.asarray(quat_wxyz, dtype=float)
            p = np.asarray(position_m, dtype=float)
            v = np.asarray(velocity_m_s, dtype=float)
            w = np.asarray(omega_rad_s, dtype=float)
            a = np.asarray(accel_m_s2, dtype=float)
            qn = float(np.linalg.norm(q)) if q.shape == (4,) else 0.0
            ok = qn > 0.5 and all(x.shape == (3,) for x in (p, v, w, a))
            if not (ok and math.isfinite(qn) and np.all(np.isfinite(np.concatenate([p, v, w, a])))):
                self.counters["nonfinite_truth"] += 1
                if self.counters["nonfinite_truth"] == 1:
                    logger.error("payload IMU node: non-finite or malformed truth at t=%.4f s; not sending it", t)
            else:
                q = q / qn
                R = quat_to_dcm(q)
                if imu_due:
                    self._queue.append((t + self.noise.imu_latency_s, self._highres_imu(t, R, p, w, a)))
                if odom_due:
                    self._pose_queue.append((t + self.noise.pose_latency_s, self._odometry(t, q, R, p, v, w)))
        return self._flush(t)

    def close(self) -> None:
        """Close the socket if the node created it."""
        if self._own_sock:
            self.sock.close()

    def __enter__(self) -> PayloadImuNode:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- sensor models -------------------------------------------------------------------

    def _heartbeat(self) -> mavlink2.MAVLink_message:
        return mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE, 3
        )

    def _highres_imu(self, t: float, R, p, w, a) -> mavlink2.MAVLink_message:
        n, rng = self.noise, self.rng
        dt = 0.0 if self._t_last_imu is None else max(0.0, t - self._t_last_imu)
        self._t_last_imu = t
        if dt > 0.0:
            sq = math.sqrt(dt)
            if n.accel_bias_rw_m_s2_per_sqrt_s:
                self._accel_bias = self._accel_bias + rng.normal(0.0, n.accel_bias_rw_m_s2_per_sqrt_s * sq, 3)
            if n.gyro_bias_rw_rad_s_per_sqrt_s:
                self._gyro_bias = self._gyro_bias + rng.normal(0.0, n.gyro_bias_rw_rad_s_per_sqrt_s * sq, 3)
        Rt = R.T
        f = Rt @ (a - np.array([0.0, 0.0, self.g_m_s2])) + self._accel_bias + rng.normal(0.0, n.accel_white_m_s2, 3)
        gyro = w + self._gyro_bias + rng.normal(0.0, n.gyro_white_rad_s, 3)
        mag = Rt @ self.mag_field_gauss + rng.normal(0.0, n.mag_white_gauss, 3)
        alt = self.origin_alt_m - float(p[2])
        p_Pa, T_K = standard_atmosphere(alt)
        p_Pa += float(rng.normal(0.0, n.baro_white_Pa)) if n.baro_white_Pa else 0.0
        f0, f1, f2 = f.tolist()
        g0, g1, g2 = gyro.tolist()
        m0, m1, m2 = mag.tolist()
        return mavlink2.MAVLink_highres_imu_message(
            int(round(t * 1e6)), f0, f1, f2, g0, g1, g2, m0, m1, m2,
            p_Pa / 100.0, 0.0, pressure_altitude_m(p_Pa), T_K - 273.15, HIGHRES_IMU_FIELDS_UPDATED, 0,
        )  # fmt: skip

    def _odometry(self, t: float, q, R, p, v, w) -> mavlink2.MAVLink_message:
        n, rng = self.noise, self.rng
        pos = p + rng.normal(0.0, n.position_white_m, 3)
        dth = rng.normal(0.0, n.attitude_white_deg * math.pi / 180.0, 3)  # body-axis attitude error [rad]
        ang = float(np.linalg.norm(dth))
        if ang > 0.0:
            dq = np.concatenate([[math.cos(ang / 2)], math.sin(ang / 2) * dth / ang])
            q = quat_multiply(q, dq)
            q = q / np.linalg.norm(q)
        v_body = R.T @ v + rng.normal(0.0, n.velocity_white_m_s, 3)
        rate = w + rng.normal(0.0, n.odom_rate_white_rad_s, 3)
        x, y, z = pos.tolist()
        vx, vy, vz = v_body.tolist()
        r0, r1, r2 = rate.tolist()
        return mavlink2.MAVLink_odometry_message(
            int(round(t * 1e6)), mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD,
            x, y, z, q.tolist(), vx, vy, vz, r0, r1, r2, list(self._pose_cov), list(self._vel_cov),
            self.reset_counter, mavlink2.MAV_ESTIMATOR_TYPE_GPS_INS, 100,
        )  # fmt: skip

    # --- sending -------------------------------------------------------------------------

    def _flush(self, t: float) -> int:
        sent = 0
        qa, qb = self._queue, self._pose_queue
        lim = t + 1e-9
        while (qa and qa[0][0] <= lim) or (qb and qb[0][0] <= lim):
            if qb and qb[0][0] <= lim and not (qa and qa[0][0] <= qb[0][0]):
                t_rel, msg = qb.popleft()
            else:
                t_rel, msg = qa.popleft()
            sent += self._send(t_rel, msg)
        return sent

    def _signing_timestamp(self, t_send_s: float) -> int:
        ts = max(self._ts_base + int(t_send_s * 100_000), self._ts_last + 1)
        self._ts_last = min(ts, TIMESTAMP_MAX)
        return self._ts_last

    def _send(self, t_send_s: float, msg: mavlink2.MAVLink_message) -> int:
        mav = self._mav
        if self.key is not None:
            mav.signing.timestamp = self._signing_timestamp(t_send_s)
        frame = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        name = msg.get_type()
        try:
            self.sock.sendto(frame, self.dest)
        except OSError as e:  # a full buffer or a down interface drops telemetry, never the simulation
            self.counters["send_errors"] += 1
            if self.counters["send_errors"] in (1, 10, 100) or self.counters["send_errors"] % 10000 == 0:
                logger.warning("payload stream: send to %s:%d failed (%s), %d so far", *self.dest, e,
                               self.counters["send_errors"])  # fmt: skip
            return 0
        self.counters[name] += 1
        self.last_sent[name] = msg
        if self.tap is not None:
            self.tap(frame)
        return 1
