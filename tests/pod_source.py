"""A sensor pod for tests of ``towline payload-node``: a thread that speaks as PX4 on a payload would (HEARTBEAT
with autopilot PX4, HIGHRES_IMU at 250 Hz, ODOMETRY at 50 Hz in its EKF's LOCAL_NED / BODY_FRD, ESTIMATOR_STATUS
at 5 Hz, GPS_GLOBAL_ORIGIN at 1 Hz) through pymavlink over real UDP, for a known rigid motion of the payload
(``truth``), seen from a sensor mounted with ``mounting`` whose EKF origin is ``ekf_origin_ned_m`` from the
shared origin.  It answers PARAM_REQUEST_READ for ``params`` (PX4's bytewise INT32; by default what a pod
needs, ``mission.topology.POD_PARAMS``'s values).  ``degrade(kind)`` from then on: ``"odom_rate"`` ODOMETRY at
10 Hz, ``"estimator"`` the estimator without an absolute horizontal position (a GNSS loss); ``restore()`` undoes it."""

from __future__ import annotations

import os
import struct
import threading
import time

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from agents.payload_node import ESTIMATOR_NEEDED, Mounting  # noqa: E402
from mission.topology import POD_PARAMS  # noqa: E402
from towline.attitude import axis_angle_to_dcm, dcm_to_quat, so3_exp  # noqa: E402
from towline.geo import geodetic_from_ned  # noqa: E402

G = 9.81
MAG_NED_GAUSS = np.array([0.18, 0.0, 0.45])


class Motion:
    """The payload body origin's truth: R_NB(t) = R0 expm(hat(omega) t) (a constant body rate), p(t) = p0 + v t."""

    R0 = axis_angle_to_dcm(np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0), 0.7)
    omega_B = np.array([0.1, -0.2, 0.3])  # rad/s, body
    p0 = np.array([2.0, -1.0, -4.0])  # m, shared NED
    v_N = np.array([0.5, 0.2, -0.1])  # m/s, world

    def at(self, t_s: float):
        return self.R0 @ so3_exp(self.omega_B * t_s), self.p0 + self.v_N * t_s


class PodSource:
    def __init__(self, port: int | None, mounting: Mounting, origin: tuple[float, float, float],
                 ekf_origin_ned_m=(5.0, -3.0, 1.0), link=None, params: dict | None = None):  # fmt: skip
        """To UDP ``port``, or over ``link`` (a pymavlink-like ``.mav`` and ``.close()``: a serial line,
        ``serial_relay.PtyLink``)."""
        self.conn = link or mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1,
                                                       source_component=1, dialect="common")  # fmt: skip
        self.m, self.motion, self.origin = mounting, Motion(), origin
        self.ekf_origin_geo = geodetic_from_ned(np.asarray(ekf_origin_ned_m, dtype=float), origin)
        self.usec0 = 1_000_000
        self.t0 = time.monotonic()
        self.mode: str | None = None
        self.degraded_at: float | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.sent = {"HIGHRES_IMU": 0, "ODOMETRY": 0, "PARAM_VALUE": 0}
        self.params = dict(params if params is not None else {k: v for k, (v, _t) in POD_PARAMS.items()})
        self._polled = not hasattr(self.conn, "handlers")  # a UDP link is read here; a serial one calls back
        if not self._polled:
            self.conn.handlers.append(self._on_message)

    def _on_message(self, m) -> None:
        if m.get_type() == "PARAM_REQUEST_READ" and m.param_id in self.params:
            raw = struct.unpack("<f", struct.pack("<i", int(self.params[m.param_id])))[0]
            self.conn.mav.param_value_send(m.param_id.encode(), raw, 6, len(self.params),
                                           sorted(self.params).index(m.param_id))  # fmt: skip
            self.sent["PARAM_VALUE"] += 1

    def truth_at_usec(self, time_usec: int):
        return self.motion.at((time_usec - self.usec0) * 1e-6)

    def degrade(self, kind: str) -> None:
        self.mode, self.degraded_at = kind, time.monotonic()

    def restore(self) -> None:
        self.mode = None

    def __enter__(self) -> PodSource:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.conn.close()

    def _run(self) -> None:
        mav, k = self.conn.mav, 0
        while not self._stop.is_set():
            k += 1  # 4 ms ticks on the wall clock
            due = self.t0 + k * 0.004
            time.sleep(max(0.0, due - time.monotonic()))
            t = time.monotonic() - self.t0
            usec = self.usec0 + int(round(t * 1e6))
            self._imu(mav, usec)
            while self._polled and (m := self.conn.recv_match(blocking=False)) is not None:
                self._on_message(m)
            odom_every = 25 if self.mode == "odom_rate" else 5  # 10 Hz / 50 Hz
            if k % odom_every == 0:
                self._odometry(mav, usec)
            if k % 50 == 0:
                flags = ESTIMATOR_NEEDED
                if self.mode == "estimator":
                    flags &= ~2 & ~16  # no horizontal velocity or absolute position: a GNSS loss
                mav.estimator_status_send(usec, flags, 0, 0, 0, 0, 0, 0, 0, 0)
            if k % 250 == 1:
                mav.heartbeat_send(2, 12, 1, 0, 4)
                lat, lon, alt = self.ekf_origin_geo
                mav.gps_global_origin_send(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1e3)), usec)

    def _sensor(self, usec: int):
        m = self.m
        R_NB, p = self.truth_at_usec(usec)
        w, r = self.motion.omega_B, m.lever_arm_m
        return R_NB, p, w, r, R_NB @ m.R_BS

    def _imu(self, mav, usec: int) -> None:
        R_NB, _, w, r, R_NS = self._sensor(usec)
        a_S = R_NB @ np.cross(w, np.cross(w, r))  # the sensor's acceleration, world (the origin's is zero)
        f = R_NS.T @ (a_S - np.array([0.0, 0.0, G]))
        g = self.m.R_BS.T @ w
        mag = R_NS.T @ MAG_NED_GAUSS
        mav.highres_imu_send(usec, *f.tolist(), *g.tolist(), *mag.tolist(), 1013.0, 0.0, 0.0, 20.0, 0x1BFF, 0)
        self.sent["HIGHRES_IMU"] += 1

    def _odometry(self, mav, usec: int) -> None:
        R_NB, p, w, r, R_NS = self._sensor(usec)
        p_S = p + R_NB @ r
        v_S = self.motion.v_N + R_NB @ np.cross(w, r)
        ekf = p_S - self._ekf_origin_ned()
        q = dcm_to_quat(R_NS)
        nan21 = [float("nan")] + [0.0] * 20
        mav.odometry_send(usec, 1, 12, *ekf.tolist(), q.tolist(), *(R_NS.T @ v_S).tolist(),
                          *(self.m.R_BS.T @ w).tolist(), nan21, nan21, 0, 6, 100)  # fmt: skip
        self.sent["ODOMETRY"] += 1

    def _ekf_origin_ned(self) -> np.ndarray:
        """The EKF origin in the shared NED as the node will compute it: from the degE7/mm integers it is sent as."""
        from towline.geo import ned_from_geodetic

        lat, lon, alt = self.ekf_origin_geo
        return ned_from_geodetic(round(lat * 1e7) * 1e-7, round(lon * 1e7) * 1e-7, round(alt * 1e3) * 1e-3,
                                 self.origin)  # fmt: skip
