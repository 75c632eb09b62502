"""End to end: `towline run` with real processes — the server, one agent per UAV (MAVSDK
offboard over loopback UDP), the signed payload broadcast — three leaders and three
followers on point vehicles, ~20 s of mission. Asserts convergence toward the
reference, that every agent streamed setpoints, that no process is left behind, and
that the tlog is readable by pymavlink."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from sitl_helpers import agent_pids, assert_setpoint_loop_ran, processes_naming, start_run, stop_run, wait_for_mission

pytestmark = pytest.mark.sitl  # starts a run's processes or a server on real sockets: -m 'not sitl' leaves it out

SCENARIO = "ch5_three_leaders_ten_followers"
OVERRIDES = [
    "agents.n_followers=3",
    # the rest of what makes the thesis setup flyable comes from the scenario's own [sitl] section
    # (outward lean, PX4-like thrust and tilt limits, 100 Hz agents)
]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sitl") / "run"
    proc = start_run(SCENARIO, OVERRIDES, 20, out)
    sockets = {}
    try:
        wait_for_mission(proc, out)
        time.sleep(3.0)  # into the mission: every agent has its links open and has sent setpoints
        for uav, pid in agent_pids(out).items():
            sockets[uav] = _udp_sockets(pid)
        log, _ = proc.communicate(timeout=240)
    finally:
        stop_run(proc)
    assert proc.returncode == 0, log[-3000:]
    (out / "agent_sockets.json").write_text(json.dumps({str(k): sorted(v) for k, v in sockets.items()}))
    return out


def _udp_sockets(pid: int) -> set[tuple[str, int, str, int]]:
    """The process's UDP sockets as (local ip, local port, remote ip, remote port), from /proc."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])

    def addr(hexaddr: str) -> tuple[str, int]:
        ip, port = hexaddr.split(":")
        return ".".join(str(int(ip[i : i + 2], 16)) for i in (6, 4, 2, 0)), int(port, 16)

    found = set()
    for line in Path(f"/proc/{pid}/net/udp").read_text().splitlines()[1:]:
        f = line.split()
        if f[9] in inodes:
            found.add((*addr(f[1]), *addr(f[2])))
    return found


def test_sitl_run_converges_and_cleans_up(run_dir):
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["mode"] == "sitl"
    # 20 s of mission after a 4 s step toward a 3.7 m / 60 deg reference: well inside the 5 % band
    assert s["payload"]["final_position_error_m"] < 0.19
    assert s["payload"]["final_attitude_error_deg"] < 3.0
    assert s["payload"]["settling_time_s"] is not None  # inside the 5 % / 3 deg band for good
    sitl = s["sitl"]
    assert sitl["agents_reporting"] == 6
    assert_setpoint_loop_ran(s["sitl"])
    assert sitl["payload_packets_rejected"] == 0
    # HIGHRES_IMU is sent at 250 Hz of simulation time and counted per wall second: a server that fell behind
    # real time on a loaded host (its realtime_factor; 227 Hz on a CI host) delivers that much less.  4 %: the
    # median of one-second windows against the run's mean pace, one packet of window edge each
    assert sitl["payload_stream_rate_hz"] >= 0.96 * 250.0 * sitl["realtime_factor"], sitl
    assert not processes_naming(run_dir)


def test_each_agent_places_its_vehicle_at_its_true_spawn_point(run_dir):
    """towline run passes each agent its vehicle's LOCAL_NED origin from the server (agents.process.origin):
    the truth's first position of that vehicle to float precision (the airborne start spawns it there), and
    within GPS_GLOBAL_ORIGIN's degE7 half step (<= 6.6 mm here, tests/test_local_origin.py) of the origin the
    autopilot reports."""
    import numpy as np

    from sim_bridge.truth_log import load_truth

    first = load_truth(run_dir / "sim")["vehicle_pos"][0]
    for uav in range(6):
        origin = json.loads((run_dir / "agents" / f"uav_{uav:02d}.json").read_text())["origin"]
        assert origin["source"] == "--local-origin", origin
        np.testing.assert_allclose(origin["origin_m"], first[uav], atol=1e-9)
        assert origin["checked_against"] == "GPS_GLOBAL_ORIGIN" and origin["reported_gap_m"] <= 0.0066, origin


def test_followers_hear_every_leader_tone(run_dir):
    """The clean run is the leader-liveness detector's false-alarm check (agents.liveness): through the
    reference step and the convergence every follower reads every leader's pilot tone above the detection
    threshold, so nobody holds; and a live tone reads at least the conservative expectation's order."""
    for uav in (1, 3, 5):  # the followers (leaders at 0, 2, 4: default_leader_slots(6, 3))
        a = json.loads((run_dir / "agents" / f"uav_{uav:02d}.json").read_text())
        lv = a["liveness"]
        assert lv["lost_leader_uav"] is None and a["holds"] == [], (uav, lv, a["holds"])
        assert lv["evaluations"] > 100  # judged all mission long (10 a second after the first 2 s window)
        # margin over the threshold (0.25 x expected) the run keeps at its weakest (clean windows)
        assert min(lv["amplitude_min_m_s2"]) > 1.5 * lv["threshold_m_s2"], lv
        # the median of a live tone is near its expectation A / (m_o + n m_uav), between it and A / (m_o + m_uav)
        assert all(0.7 * lv["expected_m_s2"] < m < 2.0 * lv["expected_m_s2"] for m in lv["amplitude_median_m_s2"]), lv


def test_tlog_is_readable(run_dir):
    mlog = mavutil.mavlink_connection(str(run_dir / "sim" / "telemetry.tlog"))
    types = set()
    for _ in range(20000):
        m = mlog.recv_match(blocking=False)
        if m is None:
            break
        types.add(m.get_type())
    assert {"HEARTBEAT", "HIGHRES_IMU", "ODOMETRY"} <= types


def test_study_and_run_agree(run_dir):
    """DESIGN.md: a study and a SITL run of the same scenario at the same control rate are comparable.
    The study here flies what the run flew: the scenario's [sitl] overrides, the agents' 100 Hz, the
    server's elastic cables, and no initial payload twist (SITL starts at rest: the vehicles hold for
    seconds before the mission, an initial twist would have decayed)."""
    from mission.catalog import load_scenario
    from mission.metrics import summarize
    from mission.study import run_study

    run = json.loads((run_dir / "summary.json").read_text())
    sc = load_scenario(SCENARIO, OVERRIDES + [
        "cables.model=elastic", "rates.control_rate_hz=100", "payload.initial_omega_rad_s=[0,0,0]",
        "payload.initial_velocity_m_s=[0,0,0]", f"scenario.duration_s={run['duration_s']}",
    ], sitl=True)  # fmt: skip
    study = summarize(run_study(sc, progress=False))
    # settling "within about a second" (the issue): the run adds 2 cm RTK-grade pose noise, the agents'
    # 2-3 ms loop latency and the autopilot's 100 Hz position controller between the law and the force
    assert abs(run["payload"]["settling_time_s"] - study["payload"]["settling_time_s"]) < 1.0
    # both end on the reference: the study to round-off, the run within its sensor noise (a few cm and
    # a fraction of a degree), so their final states agree to that noise
    assert study["payload"]["final_position_error_m"] < 1e-3
    assert abs(run["payload"]["final_position_error_m"] - study["payload"]["final_position_error_m"]) < 0.1
    assert abs(run["payload"]["final_attitude_error_deg"] - study["payload"]["final_attitude_error_deg"]) < 2.0


def test_a_follower_listens_to_its_vehicle_and_the_payload_stream_only(run_dir):
    """What each agent process has open during the mission, read from /proc: a follower's bound ports are
    its own vehicle's API port and the payload stream's; it sends to the monitoring bus but never binds
    it (DESIGN: no agent listens to it), and it has no command link; the leaders have one (14652)."""
    raw = json.loads((run_dir / "agent_sockets.json").read_text())
    sockets = {int(k): {tuple(x) for x in v} for k, v in raw.items()}
    assert sorted(sockets) == list(range(6))
    from agents.laws.setup import agent_layout
    from mission.catalog import load_scenario

    lay = agent_layout(load_scenario(SCENARIO, OVERRIDES, sitl=True))
    leaders = set(lay.leader_rows.tolist())
    for uav, socks in sockets.items():
        # the well-known ports, not the ephemeral ones senders get (Linux: 32768 and up)
        bound = {port for ip, port, rip, rport in socks if port < 32768}
        expected = {14540 + uav, 14650} | ({14652} if uav in leaders else set())
        assert bound == expected, (uav, socks)
        assert 14651 not in bound
        # its only connected peer, if any, is its own vehicle's offboard port
        peers = {rport for ip, port, rip, rport in socks if rport}
        assert peers <= {14580 + uav}, (uav, peers)


def test_jsbsim_vehicles_fly_the_cable_law(tmp_path):
    """6-DoF multirotors (JSBSim, the embedded autopilot's PX4-like inner loops) between the agents' force
    and the cables: three leader processes bring the 2 kg payload of ch5_three_leaders_6dof to the
    reference with the cable loop retuned to 5 rad/s (the scenario file says why; the thesis' 10 rad/s drops
    the payload). The 3.7 m / 60 deg step is shaped into a 6 s move, as ch5_three_leaders_ten_followers_6dof
    flies it: with the bare step this run ended 4.7 cm / 0.6 deg from the reference after 16 s, but twice in
    about ten runs on a two-core AMD EPYC host it lost the payload (2.9 m / 68 deg, cables slack), at 100 Hz
    and without server stalls, so the step itself was at the edge of what these vehicles can follow."""
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "mission.cli", "run", "ch5_three_leaders_6dof", "--vehicle", "jsbsim",
         "--set", "reference.shaping=smooth", "--set", "reference.transition_s=6",
         "--duration", "16", "--out", str(out)],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert_setpoint_loop_ran(s["sitl"])
    # twice the measured final error: the run has sensor noise and real-time jitter
    assert s["payload"]["final_position_error_m"] < 0.1
    assert s["payload"]["final_attitude_error_deg"] < 2.0
    assert s["payload"]["settling_time_s"] is not None
    assert s["cables"]["min_tension_N"] > 0.0  # never slack (measured >= 3.9 N shaped; the bare step's failure)
    assert not processes_naming(out)


def test_jsbsim_followers_amplify_a_shaped_move(tmp_path):
    """Followers on 6-DoF multirotors: three leaders and three followers (JSBSim) on ch5_three_leaders_6dof's
    2 kg payload with what ch5_three_leaders_ten_followers_6dof flies (its file says why): the reference
    step shaped into a 6 s move and the followers' initial estimates within +-30 deg / 0.2 m. Measured
    7 mm / 0.7 deg, tensions 1-8 N; with the thesis' step and spread the cables went slack and the payload
    fell (3.5 m / 60 deg off)."""
    out = tmp_path / "run"
    sets = ["agents.n_followers=3", "reference.shaping=smooth", "reference.transition_s=6",
            "followers.init_angle_min_deg=-30", "followers.init_angle_max_deg=30",
            "followers.init_position_spread_m=0.2", "followers.init_velocity_spread=0.05"]  # fmt: skip
    proc = subprocess.run(
        [sys.executable, "-m", "mission.cli", "run", "ch5_three_leaders_6dof", "--vehicle", "jsbsim",
         *[a for o in sets for a in ("--set", o)], "--duration", "20", "--out", str(out)],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    # a few times the measured final error: sensor noise and real-time jitter
    assert s["payload"]["final_position_error_m"] < 0.05
    assert s["payload"]["final_attitude_error_deg"] < 2.0
    assert s["payload"]["settling_time_s"] is not None  # 6 s of move + ~1 s
    assert s["cables"]["min_tension_N"] > 0.0  # never slack (the step's failure)
    assert s["sitl"]["leader_lost"] == {}  # and the liveness tones pass through 6-DoF vehicles: no false alarm
    assert not processes_naming(out)
