"""The field rehearsal's network and wiring without PX4 (issue 16): ``mission.field_net.FieldNetwork`` makes
the machines and the bridge, a subnet broadcast from the payload reaches every drone and the ground station's
seat and nothing else, everything is gone afterwards; the server's pod option and ``towline run --topology
field`` refuse what they cannot fly, with a clear error.  Needs root for the network part (skipped otherwise)."""

from __future__ import annotations

import os
import select
import socket
import subprocess
import sys
import time

import pytest

from mission.field_net import FieldNetwork
from mission.netns import call_in_netns, netns_available
from towline.scenario import ScenarioError

needs_root = pytest.mark.skipif(not netns_available(), reason="needs root and iproute2's ip")


def _listener(port: int) -> socket.socket:
    from agents.payload_stream import broadcast_receiver_socket

    return broadcast_receiver_socket(port)


def _broadcast(dest: tuple[str, int], payload: bytes) -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
    s.sendto(payload, dest)
    s.close()


def _received(socks, timeout_s: float = 2.0) -> list[tuple[bytes, str] | None]:
    got: list = [None] * len(socks)
    end = time.monotonic() + timeout_s
    while None in got and time.monotonic() < end:
        ready, _, _ = select.select([s for s, g in zip(socks, got, strict=True) if g is None], [], [], 0.1)
        for s in ready:
            data, addr = s.recvfrom(100)
            got[socks.index(s)] = (data, addr[0])
    return got


@needs_root
def test_a_subnet_broadcast_from_the_payload_reaches_every_drone_and_the_ground_station():
    port = 24731
    before = subprocess.run(["ip", "-o", "addr"], capture_output=True, text=True).stdout
    with FieldNetwork(2, format(os.getpid() % 0xFFFF, "x"), 7) as net:
        listeners = [call_in_netns(h.netns, _listener, port) for h in (*net.drones, net.server, net.gcs)]
        during = subprocess.run(["ip", "-o", "addr"], capture_output=True, text=True).stdout
        call_in_netns(net.payload.netns, _broadcast, (net.broadcast, port), b"pose")
        got = _received(listeners)
        made = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split()
        names = [h.netns for h in net.hosts] + [net.hub]
        payload = net.payload.address
    # every machine on the subnet hears it once, from the payload's address (10.77.7.3)
    assert got == [(b"pose", payload)] * 4, got
    assert payload == "10.77.7.3"
    assert all(n in made for n in names)
    assert during == before  # nothing of it on this machine's own network: no address, no bridge, no route
    after = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split()
    assert not [n for n in names if n in after], after  # and all of it gone: namespaces, veth pairs, the bridge


@needs_root
def test_the_network_of_a_launcher_killed_outright_is_removed_by_the_next_run():
    from mission.field_net import launcher_tag

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # a pid whose process is gone (a launcher killed with kill -9 tears nothing down)
    orphan = FieldNetwork(1, launcher_tag(dead.pid), 8).__enter__()  # never exited
    names = [h.netns for h in orphan.hosts] + [orphan.hub]
    before = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split()
    with FieldNetwork(1, launcher_tag(os.getpid()), 9):
        after = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split()
    assert all(n in before for n in names)
    assert not [n for n in names if n in after], after


def test_field_network_refuses_what_interface_names_cannot_hold():
    if not netns_available():
        with pytest.raises(RuntimeError, match="needs root"):
            FieldNetwork(1, "a", 0)
        return
    with pytest.raises(ValueError, match="up to 7 letters"):
        FieldNetwork(1, "toolongtag", 0)
    with pytest.raises(ValueError, match="1..240 drones"):
        FieldNetwork(0, "a", 0)
    with pytest.raises(ValueError, match="0..249"):
        FieldNetwork(1, "a", 250)


def test_a_payload_pod_needs_px4_and_a_payload():
    from mission.catalog import load_scenario
    from sim_bridge.server import SimServer
    from sim_bridge.server_options import ServerOptions

    sc = load_scenario("ch5_three_leaders_6dof", [], sitl=True)
    with pytest.raises(ScenarioError, match="payload sensor pod"):
        SimServer(sc, ServerOptions(vehicle="jsbsim", autopilot="embedded", payload_pod=True))


def test_towline_run_field_needs_px4(tmp_path):
    p = subprocess.run([sys.executable, "-m", "mission.cli", "run", "ch5_three_leaders_6dof", "--topology", "field",
                        "--out", str(tmp_path / "r")], capture_output=True, text=True, timeout=60)  # fmt: skip
    assert p.returncode == 2, p.stderr[-2000:]
    assert "--topology" in p.stderr and "--autopilot px4" in p.stderr, p.stderr[-2000:]
    assert not (tmp_path / "r").exists()  # refused before anything was made


def test_the_pods_mounted_sensor_is_what_the_payload_node_undoes():
    """The server's pod feed (``World.payload_state``: the payload's motion as a sensor mounted at the scenario's
    rotation and lever arm feels it) and the node's inverse (``agents.payload_node``) are two implementations of
    one rigid-body identity: the node must give back the payload's own pose, twist and specific force.  1e-9:
    both are exact formulas in float64 on values of order 1-10."""
    import numpy as np

    from agents.payload_node import Mounting, imu_to_payload, odometry_to_payload
    from mission.catalog import load_scenario
    from sim_bridge.server_options import ServerOptions
    from sim_bridge.world import World
    from towline.attitude import dcm_to_quat, quat_to_dcm, so3_exp

    mount, arm = (-30.0, 15.0, 120.0), (0.31, -0.22, 0.12)
    sc = load_scenario("ch5_three_leaders_6dof", [f"payload.sensor_mount_rpy_deg={list(mount)}",
                                                  f"payload.sensor_lever_arm_m={list(arm)}"], sitl=True)  # fmt: skip
    world = World(sc, ServerOptions(vehicle="jsbsim", autopilot="px4", payload_pod=True), {})
    R_NB = so3_exp(np.array([0.4, -0.3, 1.1]))
    w, dw = np.array([0.3, -0.5, 0.8]), np.array([1.5, 0.7, -2.0])
    v, a = np.array([1.0, -2.0, 0.5]), np.array([0.6, 0.2, -1.3])
    world.payload_x = np.concatenate([dcm_to_quat(R_NB), [2.0, 1.0, -4.0], w, v])
    world.accel = np.concatenate([dw, a])
    s = world.payload_state()
    m = Mounting.from_rpy_deg(mount, arm)
    p_O, q_O, v_B, w_B = odometry_to_payload(m, np.zeros(3), s.position_m, s.quat_wxyz, s.velocity_m_s,
                                             s.omega_rad_s, velocity_in_body=False)  # fmt: skip
    g = np.array([0.0, 0.0, sc.payload.gravity_m_s2])
    f_S = quat_to_dcm(s.quat_wxyz).T @ (s.accel_m_s2 - g)
    f_B, w_B2, _ = imu_to_payload(m, f_S, s.omega_rad_s, np.zeros(3), dw)
    np.testing.assert_allclose(p_O, [2.0, 1.0, -4.0], atol=1e-9)
    np.testing.assert_allclose(quat_to_dcm(q_O), R_NB, atol=1e-9)
    np.testing.assert_allclose(v_B, R_NB.T @ v, atol=1e-9)
    np.testing.assert_allclose(w_B, w, atol=1e-9)
    np.testing.assert_allclose(w_B2, w, atol=1e-9)
    np.testing.assert_allclose(f_B, R_NB.T @ (a - g), atol=1e-9)
    # and a mounting the node does not know is seen: the identity fails by the lever arm's effect
    p_wrong, *_ = odometry_to_payload(Mounting(), np.zeros(3), s.position_m, s.quat_wxyz, s.velocity_m_s,
                                      s.omega_rad_s, velocity_in_body=False)  # fmt: skip
    assert np.linalg.norm(p_wrong - [2.0, 1.0, -4.0]) > 0.3


def test_the_rehearsal_sets_on_its_pod_what_the_payload_node_checks():
    from agents.payload_node import POD_PARAM_RULES
    from mission.topology import POD_PARAMS

    assert set(POD_PARAMS) == set(POD_PARAM_RULES)
    for name, (value, _) in POD_PARAMS.items():
        assert not int(value) & POD_PARAM_RULES[name][0], name
    # and each keeps everything else PX4 v1.16 checks by default (1023: every GNSS check; 7: every IMU control)
    assert POD_PARAMS["EKF2_GPS_CHECK"][0] | POD_PARAM_RULES["EKF2_GPS_CHECK"][0] == 1023
    assert POD_PARAMS["EKF2_IMU_CTRL"][0] | POD_PARAM_RULES["EKF2_IMU_CTRL"][0] == 7
