"""Serial links in the field (issue 16): ``serial://DEVICE:BAUD`` for the agent's vehicle (MAVSDK) and the payload
node's sensor pod (pymavlink over pyserial), its checks and their errors; the sensor's mounting from the
scenario (``payload.sensor_mount_rpy_deg``, ``payload.sensor_lever_arm_m``), the node's flags overriding it;
and ``towline payload-node`` reading a real pseudo-terminal fed with MAVLink by a pymavlink sensor pod
(``tests/pod_source.py`` over ``serial_relay.PtyLink``), its stream the payload's truth through that mounting."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pod_source import Motion, PodSource
from serial_relay import PtyLink
from sitl_helpers import free_udp_port
from test_payload_node import _key, _listen, _origin

from agents.payload_node import Mounting, open_source
from agents.payload_stream import PayloadStreamReceiver
from mission.catalog import load_scenario
from mission.cli_args import check_vehicle_url
from mission.payload_node_cli import mounting
from towline.attitude import rotation_angle_rad
from towline.scenario import ScenarioError
from towline.wiring import parse_serial_url

REPO = Path(__file__).resolve().parents[1]
SCENARIO = "ch5_three_leaders_6dof"
REBOOTED_USEC0 = 60_000_000  # the second pod's clock at its start, us (the first's starts at 1 s)
# a mounting with every part non-trivial: turned about all three axes, off the body origin on all three
MOUNT = ("payload.sensor_mount_rpy_deg=[-30.0, 15.0, 120.0]", "payload.sensor_lever_arm_m=[-0.25, 0.4, 0.15]")


def test_a_serial_url_is_a_device_and_a_baud_rate_and_a_bad_one_says_what_is_allowed(tmp_path: Path):
    assert parse_serial_url("serial:///dev/ttyAMA0:921600") == ("/dev/ttyAMA0", 921600)
    assert parse_serial_url("serial:///dev/ttyACM0:57600") == ("/dev/ttyACM0", 57600)
    for bad, says in [("serial:///dev/ttyAMA0", "needs a device and a baud rate"),
                      ("serial://ttyAMA0:921600", "absolute path"),
                      ("serial:///dev/serial/by-path/pci-0:1.0:921600", "without ':'"),
                      ("serial:///dev/ttyAMA0:921601", "not one of"), ("serial:///dev/ttyAMA0:fast", "not one of"),
                      ("/dev/ttyAMA0:921600", "not a serial URL")]:  # fmt: skip
        with pytest.raises(ValueError, match=says):
            parse_serial_url(bad)
    link = PtyLink()  # a device that exists
    try:
        assert check_vehicle_url(f"serial://{link.device}:921600") == f"serial://{link.device}:921600"
    finally:
        link.close()
    with pytest.raises(ScenarioError, match=r"--vehicle: url: .*no such serial device /dev/ttyNONE"):
        check_vehicle_url("serial:///dev/ttyNONE:921600")
    with pytest.raises(ScenarioError, match=r"--vehicle: url: .*baud rate '9'"):
        check_vehicle_url("serial:///dev/ttyAMA0:9")
    with pytest.raises(ValueError, match="no such serial device /dev/ttyNONE"):
        open_source("serial:///dev/ttyNONE:921600")
    with pytest.raises(ValueError, match="cannot open"):  # a path that is not a tty: pyserial refuses it
        (tmp_path / "file").write_text("")
        open_source(f"serial://{tmp_path / 'file'}:921600")


def test_the_mounting_comes_from_the_scenario_and_each_flag_overrides_its_part():
    sc = load_scenario(SCENARIO, list(MOUNT), True)
    assert mounting(sc, None, None) == ((-30.0, 15.0, 120.0), (-0.25, 0.4, 0.15))
    assert mounting(sc, "1,2,3", None) == ((1.0, 2.0, 3.0), (-0.25, 0.4, 0.15))
    assert mounting(sc, None, "0,0,-0.5") == ((-30.0, 15.0, 120.0), (0.0, 0.0, -0.5))
    assert mounting(load_scenario(SCENARIO, [], True), None, None) == ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    with pytest.raises(ScenarioError, match=r"payload\.sensor_mount_rpy_deg: .*out of range; allowed: three numbers "
                                            r"\(degrees\), each in -180\.\.180"):  # fmt: skip
        load_scenario(SCENARIO, ["payload.sensor_mount_rpy_deg=[0, 0, 181]"], True)
    with pytest.raises(ScenarioError, match=r"ch5_three_leaders_6dof\.toml: payload\.sensor_lever_arm_m: expected 3"):
        load_scenario(SCENARIO, ["payload.sensor_lever_arm_m=[0.1, 0.2]"], True)


@pytest.mark.sitl
def test_the_node_streams_the_payloads_truth_from_a_pod_on_a_serial_line_mounted_as_the_scenario_says(tmp_path):
    """The pod writes what its sensor, mounted as the scenario's keys say, reads of a known rigid motion
    (``PodSource``: the forward model); the node, told nothing but ``--scenario ... --set`` those keys and
    ``--source serial://DEVICE:921600``, must give the payload body origin's motion back: the mounting undone.
    DEVICE is a symbolic link to the pseudo-terminal, as udev names a USB pod: the cable pulled (the terminal
    closed), the stream stops at once, loudly; plugged again (a new terminal behind the same name, a pod that
    rebooted: its clock starts again), the node reopens it and streams again after its check."""
    key, key_file = _key(tmp_path)
    sc = load_scenario(SCENARIO, list(MOUNT), True)
    m = Mounting.from_rpy_deg(sc.payload.sensor_mount_rpy_deg, sc.payload.sensor_lever_arm_m)
    dst = free_udp_port()
    device = tmp_path / "ttyPOD"
    first = PtyLink()
    device.symlink_to(first.device)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    sets = [a for s in MOUNT for a in ("--set", s)]
    node = subprocess.Popen([sys.executable, "-m", "mission.cli", "payload-node", "--scenario", SCENARIO, *sets,
                             "--source", f"serial://{device}:921600", "--key", str(key_file), "--dest",
                             f"127.0.0.1:{dst}", "--check-s", "1", "--duration", "9", "--stats",
                             str(tmp_path / "node.json")], stdout=subprocess.DEVNULL,
                            stderr=open(tmp_path / "node.log", "w"), env=env)  # fmt: skip
    second = None
    try:
        deadline = time.monotonic() + 20
        while not first.received.get("COMMAND_LONG"):  # the node has the line open: its stream requests arrive
            assert node.poll() is None and time.monotonic() < deadline, (tmp_path / "node.log").read_text()[-2000:]
            time.sleep(0.05)
        with PayloadStreamReceiver(key, port=dst) as rx:
            with PodSource(None, m, _origin(), link=_Keep(first)) as pod:
                got = _listen(rx, time.monotonic() + 3.5)
            t_pulled = time.monotonic()
            first.close()  # the cable pulled
            second = PtyLink()
            os.replace(_symlink(tmp_path / "ttyPOD.new", second.device), device)  # plugged again, same name
            pod2 = PodSource(None, m, _origin(), link=_Keep(second))
            pod2.usec0 = REBOOTED_USEC0  # another clock: its samples told from the first pod's still queued
            with pod2:
                again = _listen(rx, time.monotonic() + 4.0)
                node.wait(20)
    finally:
        first.close()
        if second is not None:
            second.close()
    stats = json.loads((tmp_path / "node.json").read_text())
    c = stats["counters"]
    assert (c["starts"], c["stops"], c["source_errors"], c["reopens"]) == (2, 1, 1, 1), stats
    assert "source link failed" in stats["stops"][0]["why"], stats["stops"]
    assert rx.rejected == 0, rx.counters
    # ~1.5 s of stream (the gate: a 1 s rate window, then 1 s of health): at 50 / 250 Hz ~75 poses, ~375 samples
    assert len(got["odom"]) > 50 and len(got["imu"]) > 250, (len(got["odom"]), len(got["imu"]))
    _is_the_truth(got, pod)
    # the pull: the stream stopped at once (the node's CLOCK_MONOTONIC, this process's clock too)
    assert 0.0 <= stats["stops"][0]["t_wall"] - t_pulled < 0.1, (stats["stops"], t_pulled)
    again = {k: [x for x in v if x.time_usec >= REBOOTED_USEC0] for k, v in again.items()}
    assert len(again["odom"]) > 25, len(again["odom"])  # streaming again, from the plugged-in pod
    _is_the_truth(again, pod2)
    # the identity is not a trivial one: the sensor's own pose is ~0.5 m and 120+ deg from the body origin's
    assert np.linalg.norm(m.lever_arm_m) > 0.4 and rotation_angle_rad(m.R_BS) > 2.0


def _symlink(path: Path, target: str) -> Path:
    path.symlink_to(target)
    return path


def _is_the_truth(got: dict, pod: PodSource) -> None:
    """Every pose and IMU sample the agents' receiver took is the payload body origin's truth at its time."""
    for s in got["odom"]:  # as in test_payload_node
        R_NB, p = pod.truth_at_usec(s.time_usec)
        np.testing.assert_allclose(s.position_m, p, atol=1e-4)  # float32 of metres: ~1e-6 m
        assert rotation_angle_rad(R_NB.T @ s.R) < 1e-5  # float32 quaternion
        np.testing.assert_allclose(s.velocity_body_m_s, R_NB.T @ Motion.v_N, atol=1e-5)
        np.testing.assert_allclose(s.omega_rad_s, Motion.omega_B, atol=1e-5)
    for s in got["imu"]:  # the body origin does not accelerate: gravity alone; the lever arm's terms removed
        R_NB, _ = pod.truth_at_usec(s.time_usec)
        np.testing.assert_allclose(s.accel_m_s2, R_NB.T @ [0.0, 0.0, -9.81], atol=1e-3)  # float32 + dOmega
        np.testing.assert_allclose(s.gyro_rad_s, Motion.omega_B, atol=1e-5)


class _Keep:
    """``link`` for ``PodSource``, whose exit would close it: the test closes it once the node has exited."""

    def __init__(self, link: PtyLink):
        self.mav = link.mav
        self.handlers = link.handlers

    def close(self) -> None:
        pass
