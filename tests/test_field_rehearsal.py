"""The field rehearsal on real PX4 v1.16 (issue 16): ``towline run --topology field`` puts each drone (its PX4
and its agent), the payload (a PX4 sensor pod the server feeds over HIL, and ``towline payload-node``) and the
server in network namespaces of their own on a bridge the run makes and removes; the payload stream is the
pod's own EKF2 estimate, broadcast on the subnet.  One flight (about 100 s), then its summary, its
network's removal and the unit parts (the topology's wiring, the pod's HIL link).

Skipped without a PX4 build or without root (namespaces, veth, a bridge)."""

from __future__ import annotations

import subprocess

import pytest
from px4_helpers import require_px4, run_px4

from mission.netns import netns_available

pytestmark = pytest.mark.px4


@pytest.fixture(scope="module")
def rehearsal(tmp_path_factory):
    if not netns_available():
        pytest.skip("the field topology needs root and iproute2's ip")
    build = require_px4()
    out = tmp_path_factory.mktemp("field") / "run"
    # the mission only: the landing after it is tests/test_px4_sitl.py's (the same agents and PX4s on loopback);
    # here it cost 35 s of CI for no part of the field path that the mission does not already cross
    return run_px4(build, "ch5_three_leaders_6dof", out, 30.0, "--topology", "field", timeout_s=600)


def test_the_rehearsal_converges_on_the_pods_own_estimate(rehearsal):
    s = rehearsal
    assert s["_returncode"] == 0, s["_output"]
    topo = s["sitl"]["topology"]
    assert topo["kind"] == "field"
    hosts = topo["hosts"]
    assert set(hosts) == {"gcs", "server", "payload", "drone0", "drone1", "drone2"}
    assert len({h["address"] for h in hosts.values()}) == 6 and len({h["netns"] for h in hosts.values()}) == 6
    # the stream is the node's (from the pod's EKF2), and the server sent none of its own
    node = s["sitl"]["payload_node"]
    assert node["sent"]["HIGHRES_IMU"] > 0 and node["sent"]["ODOMETRY"] > 0 and node["sent"]["send_errors"] == 0
    assert s["sitl"]["payload_packets_rejected"] == 0
    # the contract's 250 Hz on the mission clock, counted by the agents on the wall's: four PX4s in lockstep run
    # below real time on two cores (measured 197 Hz at a real-time factor of 0.786, i.e. 250.6 Hz on the
    # mission clock; CI's 189 Hz failed a wall-clock 200), so the bound of tests/test_sitl_run.py: 0.96 of it
    assert s["sitl"]["payload_stream_rate_hz"] >= 0.96 * 250.0 * s["sitl"]["realtime_factor"], s["sitl"]
    # converged: the loopback PX4 run of the same mission ends 1.0 cm / 0.76 deg off (tests/test_px4_sitl.py
    # asserts 5 cm / 2 deg there; over its last 10 s the attitude wanders 1.05 deg RMS, 1.64 at most); through
    # the pod's EKF2 the payload's pose carries the estimator's error (measured 1.5 cm RMS / 0.33 deg RMS, 0.65 deg
    # at most, against the truth over the mission; the run itself ended 0.5 cm / 0.78 deg off, its last 10 s 1.37
    # deg RMS and 2.02 at most: benchmarks/field_rehearsal.py), so those bounds doubled: 10 cm / 4 deg, still a
    # converged run after a 3.7 m / 60 deg step.  (Before the server served PX4's own magnetic tables the pod's
    # yaw was 0.3-0.9 deg off and runs ended up to 2.95 deg off.)
    assert s["payload"]["final_position_error_m"] < 0.10, s["payload"]
    assert s["payload"]["final_attitude_error_deg"] < 4.0, s["payload"]
    assert s["cables"]["min_tension_N"] > 0.0
    assert s["px4"]["failsafes"] == 0, s["px4"]["unhappy"]
    assert s["sitl"]["agent_exit_reasons"] == ["mission complete"] * 3


def test_the_rehearsal_removes_its_network(rehearsal):
    names = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    topo = rehearsal["sitl"]["topology"]
    tag_netns = {h["netns"] for h in topo["hosts"].values()} | {topo["hub"]}
    assert not [n for n in tag_netns if n in names.split()], names
