"""``towline payload-node`` (issue 16): a sensor pod's raw IMU and EKF estimate turned into the payload stream
contract.  The conversions against the forward rigid-body model of a mounted sensor (``tests/pod_source.py``
builds the sensor's readings from the payload's motion; the node must give that motion back); the source gate
on synthetic arrival times; and the node as a process between a real pymavlink source over UDP and the agents'
own receiver (``agents.payload_stream``): a good source streams, a degraded one stops the stream, a source
that is bad from the start never starts it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pod_source import MAG_NED_GAUSS, Motion, PodSource
from sitl_helpers import free_udp_port

from agents.payload_node import (
    ESTIMATOR_NEEDED,
    POD_PARAM_RULES,
    Mounting,
    SourceHealth,
    contract_covariance,
    imu_to_payload,
    odometry_to_payload,
)
from agents.payload_stream import PayloadStreamReceiver
from mission.catalog import load_scenario
from towline.attitude import axis_angle_to_dcm, dcm_to_quat, rotation_angle_rad
from towline.keys import generate_key

REPO = Path(__file__).resolve().parents[1]
SCENARIO = "ch5_three_leaders_6dof"
MOUNT_RPY_DEG, LEVER_ARM_M = (10.0, -20.0, 90.0), (0.3, -0.2, 0.1)


def test_the_mounting_angles_are_z_y_x():
    m = Mounting.from_rpy_deg((10.0, -20.0, 90.0), (0, 0, 0))
    Rz, Ry, Rx = (axis_angle_to_dcm(np.eye(3)[i], np.radians(a)) for i, a in ((2, 90.0), (1, -20.0), (0, 10.0)))
    np.testing.assert_allclose(m.R_BS, Rz @ Ry @ Rx, atol=1e-12)  # exact but for rounding


def test_the_sensor_readings_give_the_payloads_motion_back():
    """The forward model (the sensor's position, velocity, specific force from the payload's rigid motion) and
    the node's inverse must agree to rounding."""
    m = Mounting.from_rpy_deg(MOUNT_RPY_DEG, LEVER_ARM_M)
    R_NB, p = Motion().at(1.7)
    w, r, dw = Motion.omega_B, m.lever_arm_m, np.array([0.05, 0.0, -0.1])
    R_NS = R_NB @ m.R_BS
    origin = np.array([5.0, -3.0, 1.0])
    p_S, v_S = p + R_NB @ r, Motion.v_N + R_NB @ np.cross(w, r)
    p_O, q_NB, v_B, w_B = odometry_to_payload(m, origin, p_S - origin, dcm_to_quat(R_NS), R_NS.T @ v_S,
                                              m.R_BS.T @ w)  # fmt: skip
    np.testing.assert_allclose(p_O, p, atol=1e-12)
    assert rotation_angle_rad(R_NB.T @ _R(q_NB)) < 1e-9
    np.testing.assert_allclose(v_B, R_NB.T @ Motion.v_N, atol=1e-12)
    np.testing.assert_allclose(w_B, w, atol=1e-12)
    # PX4 v1.16's form: the sensor's velocity in NED (child_frame_id LOCAL_NED), the same answer
    _, _, v_B_ned, _ = odometry_to_payload(m, origin, p_S - origin, dcm_to_quat(R_NS), v_S, m.R_BS.T @ w, False)
    np.testing.assert_allclose(v_B_ned, R_NB.T @ Motion.v_N, atol=1e-12)
    a_S = R_NB @ (np.cross(dw, r) + np.cross(w, np.cross(w, r)))  # the origin does not accelerate
    f_S = R_NS.T @ (a_S - [0.0, 0.0, 9.81])
    f, g, mag = imu_to_payload(m, f_S, m.R_BS.T @ w, R_NS.T @ MAG_NED_GAUSS, dw)
    np.testing.assert_allclose(f, R_NB.T @ [0.0, 0.0, -9.81], atol=1e-12)
    np.testing.assert_allclose(g, w, atol=1e-12)
    np.testing.assert_allclose(mag, R_NB.T @ MAG_NED_GAUSS, atol=1e-12)


def test_a_covariance_keeps_its_diagonal_and_an_unknown_one_stays_unknown():
    nan = float("nan")
    px4 = [nan] * 21  # PX4 v1.16: variances on the diagonal, NaN elsewhere
    for k, i in enumerate((0, 6, 11, 15, 18, 20)):
        px4[i] = 0.01 * (k + 1)
    out = contract_covariance(px4)
    assert [out[i] for i in (0, 6, 11, 15, 18, 20)] == [0.01, 0.02, 0.03, 0.04, 0.05, 0.06]
    assert sum(out) == sum([0.01, 0.02, 0.03, 0.04, 0.05, 0.06])  # zeros elsewhere
    unknown = contract_covariance([nan] + [0.0] * 20)
    assert np.isnan(unknown[0]) and unknown[1:] == [0.0] * 20


def _R(q):
    from towline.attitude import quat_to_dcm

    return quat_to_dcm(q)


def _feed(h: SourceHealth, t0: float, t1: float, odom_hz: float = 50.0, flags: int = ESTIMATOR_NEEDED,
          clock: float = 1.0) -> None:  # fmt: skip
    """Arrivals over wall [t0, t1): HIGHRES_IMU at 250 Hz, ODOMETRY at ``odom_hz``, status at 5 Hz; the source's
    clock runs ``clock`` times the wall's."""
    for k in range(int(round((t1 - t0) * 250))):
        t = t0 + k / 250
        usec = int(1e6 + t * clock * 1e6)
        h.sample("HIGHRES_IMU", t, usec, [0.0] * 9)
        if k % int(round(250 / odom_hz)) == 0:
            h.sample("ODOMETRY", t, usec, [0.0] * 13)
        if k % 50 == 0:
            h.estimator(t, flags)


def test_rates_count_on_the_source_clock_and_a_silent_source_has_none():
    """A lockstep SITL pod at a real-time factor of 0.7 delivers every sample, 175 IMU samples per wall second
    (< 200): counted on its own clock it is a full 250 Hz, and with the clock check widened to 0.5
    healthy (a real sensor's 0.2 refuses it); a source that stops is at 0 Hz once silent for 0.25 s of wall time."""
    h = SourceHealth(clock_tolerance=0.5)
    h.origin_known = True
    _feed(h, 0.0, 3.0, clock=0.7)
    assert h.problems(3.0) == []
    assert SourceHealth().clock_tolerance == 0.2  # a real sensor's default: that same source would be refused
    assert h.problems(3.2) == []  # 0.2 s without a sample: not yet silent
    assert h.problems(3.3) == ["HIGHRES_IMU at 0 Hz (< 200)", "ODOMETRY at 0 Hz (< 40)"]


def test_the_gate_passes_a_good_source_and_names_what_is_wrong_with_a_bad_one():
    h = SourceHealth()
    assert "no EKF origin (GPS_GLOBAL_ORIGIN)" in h.problems(0.0)
    h.origin_known = True
    _feed(h, 0.0, 3.0)
    assert h.problems(3.0) == []
    _feed(h, 3.0, 4.0, odom_hz=10.0)  # a second of 10 Hz poses: 10 in the window (< 40)
    assert h.problems(4.0) == ["ODOMETRY at 10 Hz (< 40)"]
    h = SourceHealth()
    h.origin_known = True
    _feed(h, 0.0, 2.0, flags=ESTIMATOR_NEEDED & ~16)
    assert h.problems(2.0) == [f"estimator not valid (ESTIMATOR_STATUS.flags 0x{ESTIMATOR_NEEDED & ~16:x})"]
    assert h.problems(3.5)[-1] == "no ESTIMATOR_STATUS for 1.7 s"  # silent since its last, at 1.8 s: stale
    h = SourceHealth()
    h.origin_known = True
    _feed(h, 0.0, 2.5, clock=0.5)  # a source clock at half the wall's: stale or replayed samples
    p = h.problems(2.5)  # the latest fault is named (both streams' clocks run slow here)
    assert len(p) == 1 and p[0].endswith("'s clock runs at 0.50 s per wall second"), p
    h = SourceHealth()
    h.sample("ODOMETRY", 0.0, 500, [0.0])
    h.sample("ODOMETRY", 0.02, 500, [0.0])
    assert h.fault == "ODOMETRY time_usec went from 500 to 500 (not increasing)"
    h.sample("HIGHRES_IMU", 0.0, 600, [float("nan")])
    assert h.fault == "HIGHRES_IMU carries a non-finite value"


def _node(tmp: Path, source_port: int, stream_port: int, key_file: Path, duration_s: float) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen(
        [sys.executable, "-m", "mission.cli", "payload-node", "--scenario", SCENARIO, "--source",
         f"udpin:127.0.0.1:{source_port}", "--key", str(key_file), "--dest", f"127.0.0.1:{stream_port}",
         "--mount-rpy-deg", ",".join(map(str, MOUNT_RPY_DEG)), "--lever-arm-m", ",".join(map(str, LEVER_ARM_M)),
         "--check-s", "1", "--duration", str(duration_s), "--stats", str(tmp / "node.json")],
        stdout=subprocess.DEVNULL, stderr=open(tmp / "node.log", "w"), env=env)  # fmt: skip


def _key(tmp: Path) -> tuple[bytes, Path]:
    key = generate_key()
    f = tmp / "payload.key"
    f.write_text(key.hex())
    f.chmod(0o600)
    return key, f


def _origin():
    s = load_scenario(SCENARIO, [], sitl=True).scenario
    return s.origin_lat_deg, s.origin_lon_deg, s.origin_alt_m


def _listen(rx: PayloadStreamReceiver, until_s: float, pod: PodSource | None = None, degrade_at_s: float = 0.0,
            kind: str = "odom_rate") -> dict:  # fmt: skip
    """Every new sample the agents' receiver takes until wall ``until_s`` (monotonic); ``pod`` degraded at
    ``degrade_at_s``."""
    imu, odom, last = [], [], (None, None)
    while time.monotonic() < until_s:
        if pod is not None and pod.mode is None and time.monotonic() >= degrade_at_s > 0.0:
            pod.degrade(kind)
        rx.poll()
        i, o = rx.latest_imu, rx.latest_odometry
        if i is not None and i is not last[0]:
            imu.append(i)
        if o is not None and o is not last[1]:
            odom.append(o)
        last = (i, o)
        time.sleep(0.002)
    return {"imu": imu, "odom": odom}


@pytest.mark.sitl
def test_a_good_source_streams_the_payloads_motion_then_a_degraded_one_stops_it(tmp_path: Path):
    key, key_file = _key(tmp_path)
    m = Mounting.from_rpy_deg(MOUNT_RPY_DEG, LEVER_ARM_M)
    src, dst = free_udp_port(), free_udp_port()
    node = _node(tmp_path, src, dst, key_file, 7.0)
    with PayloadStreamReceiver(key, port=dst) as rx:
        time.sleep(0.5)  # the node's socket bound
        with PodSource(src, m, _origin()) as pod:
            t_start = time.monotonic()
            got = _listen(rx, t_start + 6.0, pod, degrade_at_s=t_start + 4.0)
        node.wait(20)
    stats = json.loads((tmp_path / "node.json").read_text())
    assert stats["counters"]["starts"] == 1 and stats["counters"]["stops"] == 1, stats
    assert stats["stops"][0]["why"].startswith("ODOMETRY at "), stats["stops"]
    assert rx.rejected == 0, rx.counters  # every frame signed with the key, from the contract's ids
    # streamed: ~2.5 s at the contract's rates before the degradation (the gate needs 1 s of health first)
    before = [s for s in got["odom"] if s.arrival_s < pod.degraded_at]
    assert len(before) > 80 and len([s for s in got["imu"] if s.arrival_s < pod.degraded_at]) > 400
    for s in got["odom"]:  # every pose the agents got is the payload body origin's truth at its time
        R_NB, p = pod.truth_at_usec(s.time_usec)
        np.testing.assert_allclose(s.position_m, p, atol=1e-4)  # float32 of metres: ~1e-6 m
        assert rotation_angle_rad(R_NB.T @ s.R) < 1e-5  # float32 quaternion
        np.testing.assert_allclose(s.velocity_body_m_s, R_NB.T @ Motion.v_N, atol=1e-5)
        np.testing.assert_allclose(s.omega_rad_s, Motion.omega_B, atol=1e-5)
    for s in got["imu"]:  # specific force at the body origin (which does not accelerate): gravity alone
        R_NB, _ = pod.truth_at_usec(s.time_usec)
        np.testing.assert_allclose(s.accel_m_s2, R_NB.T @ [0.0, 0.0, -9.81], atol=1e-3)  # float32 + dOmega
        np.testing.assert_allclose(s.gyro_rad_s, Motion.omega_B, atol=1e-5)
    # stopped: the 1 s rate window falls below 40 poses ~0.25 s after ODOMETRY drops to 10 Hz; nothing after
    last = max(s.arrival_s for s in got["imu"] + got["odom"])
    assert pod.degraded_at < last < pod.degraded_at + 0.6, last - pod.degraded_at


@pytest.mark.sitl
def test_a_source_whose_estimator_is_not_valid_never_starts_the_stream(tmp_path: Path):
    key, key_file = _key(tmp_path)
    m = Mounting.from_rpy_deg(MOUNT_RPY_DEG, LEVER_ARM_M)
    src, dst = free_udp_port(), free_udp_port()
    node = _node(tmp_path, src, dst, key_file, 6.5)
    with PayloadStreamReceiver(key, port=dst) as rx:
        time.sleep(0.5)
        with PodSource(src, m, _origin()) as pod:
            pod.degrade("estimator")  # no absolute position: a GNSS that has not got its fix
            t0 = time.monotonic()
            bad = _listen(rx, t0 + 3.0)
            pod.restore()
            t_fix = time.monotonic()
            good = _listen(rx, t_fix + 2.5)
        t_gone = time.monotonic()  # the pod stops: the node's stream must stop with it
        node.wait(20)
    assert bad["imu"] == [] and bad["odom"] == []  # nothing while the estimator is not valid
    first = min(s.arrival_s for s in good["imu"] + good["odom"])
    # the status comes at 5 Hz, then the gate wants 1 s of health
    assert t_fix + 1.0 <= first < t_fix + 1.6, first - t_fix
    stats = json.loads((tmp_path / "node.json").read_text())
    assert stats["counters"]["starts"] == 1, stats
    assert [s["t_wall"] > t_gone for s in stats["stops"]] == [True], stats["stops"]  # once: when the pod fell silent


def test_the_pods_parameters_gate_the_stream_and_a_px4_int32_decodes_bytewise():
    """A pod whose EKF2 would drift once carried (POD_PARAM_RULES: the on-ground GNSS drift checks, the in-run
    gyro bias learnt 'at rest') is refused by name; unread parameters hold the stream too; PX4's INT32 comes as
    the integer's bits in PARAM_VALUE's float (bytewise), another autopilot's as the value itself."""
    import struct

    from agents.payload_node import param_int

    assert param_int(struct.unpack("<f", struct.pack("<i", 543))[0], 6) == 543  # MAV_PARAM_TYPE_INT32
    assert param_int(6.0, 9) == 6  # REAL32: a C cast
    h = SourceHealth(pod_params=True)
    h.origin_known = True
    _feed(h, 0.0, 3.0)
    assert h.problems(3.0) == ["pod parameter EKF2_GPS_CHECK not read yet", "pod parameter EKF2_IMU_CTRL not read yet"]
    h.pod_params.update(EKF2_GPS_CHECK=1023, EKF2_IMU_CTRL=6)  # PX4 v1.16's default GNSS checks
    assert h.problems(3.0) == [f"pod parameter EKF2_GPS_CHECK = 1023: {POD_PARAM_RULES['EKF2_GPS_CHECK'][1]}"]
    h.pod_params.update(EKF2_GPS_CHECK=543, EKF2_IMU_CTRL=7)  # PX4 v1.16's default IMU control
    assert h.problems(3.0) == [f"pod parameter EKF2_IMU_CTRL = 7: {POD_PARAM_RULES['EKF2_IMU_CTRL'][1]}"]
    h.pod_params.update(EKF2_IMU_CTRL=6)
    assert h.problems(3.0) == []
    assert SourceHealth().pod_params == {}  # the class alone does not ask (towline payload-node does by default)


@pytest.mark.sitl
def test_a_pod_with_px4s_default_imu_control_never_streams(tmp_path: Path):
    key, key_file = _key(tmp_path)
    src, dst = free_udp_port(), free_udp_port()
    node = _node(tmp_path, src, dst, key_file, 4.0)
    with PayloadStreamReceiver(key, port=dst) as rx:
        time.sleep(0.5)
        with PodSource(src, Mounting(), _origin(), params={"EKF2_GPS_CHECK": 543, "EKF2_IMU_CTRL": 7}) as pod:
            got = _listen(rx, time.monotonic() + 3.0)
        node.wait(20)
    assert got["imu"] == [] and got["odom"] == [] and pod.sent["PARAM_VALUE"] >= 2
    stats = json.loads((tmp_path / "node.json").read_text())
    assert stats["counters"]["starts"] == 0, stats
    # still named at the end, beside the silence of the pod that went away
    assert f"pod parameter EKF2_IMU_CTRL = 7: {POD_PARAM_RULES['EKF2_IMU_CTRL'][1]}" in stats["waiting_for"], stats
