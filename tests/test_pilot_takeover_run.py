"""The pilot is in charge (issue 16), on real processes: during a run a stock ground station
(``tests/gcs_mode_switch.py``: pymavlink's ``set_mode``, a process of its own) switches one leader's vehicle to
Hold.  Its agent stops commanding that vehicle within 0.1 s, never takes offboard back, says so on the
monitoring bus and exits "pilot took over"; the followers, hearing that leader's tone stop, hold as for a lost
leader; the run itself goes on (a takeover is an end from outside, ``towline.exit_reason.FROM_OUTSIDE``).

The embedded autopilot's run is measured from the run's tlog (the server taps every MAVLink message its
autopilots receive: the GCS's DO_SET_MODE and every setpoint of the agent, on one clock); PX4's from the agent's
own record of its last setpoint against the ground station's send time (CLOCK_MONOTONIC, shared by every process
on the machine), PX4's links being outside the server."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from sitl_helpers import start_run, stop_run, wait_for_mission

from agents.laws.setup import agent_layout
from mission.catalog import load_scenario
from mission.gcs import stream_time_from_bus
from mission.monitor import bus_socket
from towline.wiring import MONITOR_PORT, vehicle_sysid

pytestmark = pytest.mark.sitl  # starts a run's processes on real sockets

SCENARIO = "ch5_three_leaders_ten_followers"
OVERRIDES = ["agents.n_followers=3"]
REPO = Path(__file__).resolve().parents[1]
HOLD = 4 << 16 | 3 << 24  # PX4's custom_mode for AUTO.LOITER (Hold)
STOP_WITHIN_S = 0.1  # issue 16: the agent's commands stop within 0.1 s of the pilot's switch


def gcs_switch(sysid: int, watch_s: float, prefix: list[str] = (), *extra: str) -> dict:
    """``tests/gcs_mode_switch.py`` for vehicle ``sysid`` (inside a namespace with ``prefix``): its JSON line."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [*prefix, sys.executable, str(REPO / "tests" / "gcs_mode_switch.py"), "--sysid", str(sysid),
           "--watch-s", str(watch_s), *extra]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=watch_s + 40, env=env)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def bus_statustexts(sock, stop: threading.Event, into: list) -> None:
    """The monitoring bus' STATUSTEXTs as (sysid, compid, text) into ``into`` until ``stop``."""
    from pymavlink.dialects.v20 import common as mavlink2

    from towline.mavlink_signing import decode_datagram

    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    sock.settimeout(0.2)
    while not stop.is_set():
        try:
            data = sock.recv(65536)
        except (TimeoutError, OSError):
            continue
        for m in decode_datagram(parser, data)[0]:
            if m.get_type() == "STATUSTEXT":
                into.append((m.get_srcSystem(), m.get_srcComponent(), m.text.rstrip("\x00")))


def tlog_after_switch(path: Path, sysid: int) -> dict:
    """From the run's tlog: the time the GCS's DO_SET_MODE reached vehicle ``sysid``, the times of every
    setpoint it received after it, every DO_SET_MODE to it after it, and the modes it reported after it."""
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(path), dialect="common")
    t_switch, setpoints, modes, set_modes = None, [], [], []
    while (m := log.recv_match()) is not None:
        t, mt = m._timestamp, m.get_type()
        if mt == "COMMAND_LONG" and m.command == 176 and m.target_system == sysid:
            if t_switch is None and m.get_srcSystem() == 255:
                t_switch = t
            elif t_switch is not None:
                set_modes.append((t, m.get_srcSystem(), m.get_srcComponent(), m.param2))
        elif t_switch is None:
            continue
        elif mt == "SET_POSITION_TARGET_LOCAL_NED" and m.target_system == sysid:
            setpoints.append(t)
        elif mt == "HEARTBEAT" and m.get_srcSystem() == sysid and m.get_srcComponent() == 1:
            modes.append(m.custom_mode)
    return {"t_switch": t_switch, "setpoints": setpoints, "modes": modes, "set_modes": set_modes}


def run_with_gcs(scenario: str, overrides: list[str], duration_s: float, out: Path, at_s: float, sysid: int,
                 watch_s: float, *gcs_args: str) -> tuple[dict, str, list, int]:  # fmt: skip
    """A ``towline run`` on the embedded autopilot with ``tests/gcs_mode_switch.py`` acting on vehicle ``sysid`` at
    mission time ``at_s``: (the ground station's JSON line, the run's output, the monitoring bus' STATUSTEXTs,
    the run's exit code)."""
    texts: list = []
    stop = threading.Event()
    sock = bus_socket(MONITOR_PORT)
    listener = threading.Thread(target=bus_statustexts, args=(sock, stop, texts), daemon=True)
    proc = start_run(scenario, overrides, duration_s, out)
    try:
        listener.start()
        start = wait_for_mission(proc, out)["mission_start_s"]
        time.sleep(max(0.0, start + at_s - stream_time_from_bus()))
        gcs = gcs_switch(sysid, watch_s, (), *gcs_args)
        log, _ = proc.communicate(timeout=240)
    finally:
        stop.set()
        stop_run(proc)
        listener.join(2.0)
        sock.close()
    return gcs, log, texts, proc.returncode


def test_a_pilots_mode_switch_on_the_embedded_autopilot(tmp_path: Path):
    sc = load_scenario(SCENARIO, OVERRIDES, sitl=True)
    lay = agent_layout(sc)
    victim = int(lay.leader_rows[1])
    out = tmp_path / "run"
    # 16 s after the switch: the followers' tone detector takes 3-6 s after a leader's loss on a quiet host
    # (tests/test_faults_run.py); measured here under load 4.5-11.7 s (two runs, three followers each); the
    # switch at mission t = 12 s (the step was at 4 s)
    gcs, log, texts, code = run_with_gcs(SCENARIO, OVERRIDES, 28, out, 12.0, vehicle_sysid(victim), 6.0)
    assert code == 0, log[-3000:]
    assert gcs["ack_result"] == 0, gcs  # MAV_RESULT_ACCEPTED
    a = json.loads((out / "agents" / f"uav_{victim:02d}.json").read_text())
    assert a["exit_reason"] == "pilot took over: the vehicle left OFFBOARD for HOLD", a["exit_reason"]
    tl = tlog_after_switch(out / "sim" / "telemetry.tlog", vehicle_sysid(victim))
    assert tl["t_switch"] is not None
    # what the autopilot received: setpoints that were on their way when the switch arrived, none after 0.1 s
    # (measured: the last 10-30 ms after the switch, one agent tick plus the heartbeat's way back)
    late = [t - tl["t_switch"] for t in tl["setpoints"]]
    assert not late or max(late) < STOP_WITHIN_S, late
    # the agent never took offboard back: no mode command to the vehicle after the ground station's, which is in
    # the tlog once (pymavlink's udpin sent it to all six vehicles' GCS links: six receptions, one message)
    assert tl["set_modes"] == [], tl["set_modes"]
    assert tl["modes"] and all(m == HOLD for m in tl["modes"]), tl["modes"]  # held to the end of the run
    assert all(m == HOLD for _, m, _ in gcs["modes"]) and len(gcs["modes"]) >= 4, gcs  # as the ground station saw it
    t = a["takeover"]  # the agent's own record, on the ground station's clock
    assert 0.0 < t["seen_wall_s"] - gcs["sent_monotonic_s"] < STOP_WITHIN_S, (t, gcs)
    assert t["last_setpoint_wall_s"] - gcs["sent_monotonic_s"] < STOP_WITHIN_S, (t, gcs)
    # on the monitoring bus, from the agent (its vehicle's sysid, the onboard computer's compid 191)
    assert (vehicle_sysid(victim), 191, f"uav {victim}: pilot took over (HOLD)") in texts, texts
    # the others: the followers hear the leader's tone stop and hold, as for a lost leader; the leaders fly on
    s = json.loads((out / "summary.json").read_text())
    assert s["sitl"]["agents_failed"] == [victim], s["sitl"]["agent_failures"]
    for uav in lay.follower_rows.tolist():
        f = json.loads((out / "agents" / f"uav_{uav:02d}.json").read_text())
        assert f["exit_reason"] == f"leader lost: uav {victim}", (uav, f["exit_reason"])
    for uav in lay.leader_rows.tolist():
        if uav != victim:
            assert json.loads((out / "agents" / f"uav_{uav:02d}.json").read_text())["exit_reason"] == "mission complete"
    print("takeover (embedded): tlog last setpoint after the switch", max(late, default=None), "s; agent", t,
          "gcs sent", gcs["sent_monotonic_s"])  # fmt: skip


LAND = 4 << 16 | 6 << 24  # PX4's custom_mode for AUTO.LAND


def test_the_autopilots_battery_failsafe_is_not_a_pilot(tmp_path: Path):
    """The embedded autopilot's battery failsafe (PX4's COM_LOW_BAT_ACT 3: Land at the emergency level) takes one
    leader out of offboard: a ground station only sets the pack's capacity (PARAM_SET BAT1_CAPACITY 1 mAh: what
    was drawn is past every threshold), the mode change is the autopilot's own.  Its agent stops as for a
    pilot, but exits "autopilot failsafe" and says so on the monitoring bus (the HEARTBEAT that showed LAND said
    MAV_STATE_CRITICAL: PX4's failsafe state)."""
    sc = load_scenario("ch5_three_leaders_6dof", [], sitl=True)
    victim = int(agent_layout(sc).leader_rows[1])
    out = tmp_path / "run"
    gcs, log, texts, code = run_with_gcs("ch5_three_leaders_6dof", [], 7, out, 3.0, vehicle_sysid(victim), 2.0,
                                         "--param", "BAT1_CAPACITY=1")  # fmt: skip
    assert code == 0, log[-3000:]
    assert gcs["ack_result"] == 1.0, gcs  # PARAM_VALUE echoed the new capacity
    assert gcs["modes"] and gcs["modes"][0][1:] == [LAND, mavlink_state("CRITICAL")], gcs  # at once, failsafe
    a = json.loads((out / "agents" / f"uav_{victim:02d}.json").read_text())
    assert a["exit_reason"] == "autopilot failsafe: the vehicle left OFFBOARD for LAND", a["exit_reason"]
    assert a["takeover"]["by"] == "autopilot" and a["takeover"]["report"] == "HEARTBEAT", a["takeover"]
    assert 0.0 < a["takeover"]["seen_wall_s"] - gcs["sent_monotonic_s"] < STOP_WITHIN_S, (a["takeover"], gcs)
    assert (vehicle_sysid(victim), 191, f"uav {victim}: autopilot failsafe (LAND)") in texts, texts
    s = json.loads((out / "summary.json").read_text())
    assert s["sitl"]["agents_failed"] == [victim], s["sitl"]["agent_failures"]  # listed, as an end from outside


def mavlink_state(name: str) -> int:
    from pymavlink.dialects.v20 import common as mavlink2

    return getattr(mavlink2, f"MAV_STATE_{name}")


@pytest.mark.px4
def test_a_pilots_mode_switch_on_px4(tmp_path: Path):
    """The same switch on real PX4 v1.16 (three leaders, each a PX4 instance, in a namespace of its own): PX4's
    heartbeat is 1 Hz and its rate cannot be raised, so the agent reads the switch from PX4's CURRENT_MODE
    (asked at 50 Hz): seen, and the last setpoint sent, within 0.1 s of the ground station's command."""
    from px4_helpers import require_px4, start_px4_run

    from mission.bus_log import BusRecorder
    from mission.netns import Netns

    build = require_px4()
    sc = load_scenario("ch5_three_leaders_6dof", [], sitl=True)
    victim = int(agent_layout(sc).leader_rows[1])
    out = tmp_path / "run"
    with Netns(f"tl-pilot-{os.getpid()}") as ns:
        proc = start_px4_run(ns, build, "ch5_three_leaders_6dof", out, 22.0)
        sock = ns.bind_udp(MONITOR_PORT)
        sock.settimeout(0.2)
        try:
            target = wait_for_mission(proc, out, timeout_s=400)["mission_start_s"] + 12.0
            rec = BusRecorder(late_join=True)  # PX4 in lockstep may run below real time: wait on the stream clock
            while rec.sim_time_s < target:
                assert proc.poll() is None, "the run ended before the switch"
                try:
                    rec.handle(sock.recv(65536), time.monotonic())
                except TimeoutError:
                    continue
            gcs = gcs_switch(vehicle_sysid(victim), watch_s=6.0, prefix=ns.prefix())
            log, _ = proc.communicate(timeout=400)
        finally:
            sock.close()
            stop_run(proc)
    assert gcs["ack_result"] == 0, gcs
    a = json.loads((out / "agents" / f"uav_{victim:02d}.json").read_text())
    assert a["exit_reason"] == "pilot took over: the vehicle left OFFBOARD for HOLD", (a["exit_reason"], log[-3000:])
    t = a["takeover"]
    assert 0.0 < t["seen_wall_s"] - gcs["sent_monotonic_s"] < STOP_WITHIN_S, (t, gcs)
    assert t["last_setpoint_wall_s"] - gcs["sent_monotonic_s"] < STOP_WITHIN_S, (t, gcs)
    assert len(gcs["modes"]) >= 4 and all(m == HOLD for _, m, _ in gcs["modes"]), gcs  # PX4 stayed in Hold
    s = json.loads((out / "summary.json").read_text())
    assert s["sitl"]["agents_failed"] == [victim], s["sitl"].get("agent_failures")
    assert proc.returncode == 0, log[-3000:]
    print("takeover (px4): agent", t, "gcs sent", gcs["sent_monotonic_s"])
