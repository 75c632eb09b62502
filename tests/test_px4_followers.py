"""Followers on real PX4 v1.16 SITL: three leaders and three followers, each vehicle a PX4 instance; the followers
join and amplify; in a second run a killed follower is held by its PX4, then a killed leader is noticed through PX4's
controllers.

The build and the namespaces as in tests/test_px4_sitl.py (``tests/px4_helpers.py``); skipped without a build.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from px4_helpers import require_px4, run_px4, start_px4_run
from sitl_helpers import agent_pids, stop_run, wait_for_mission

from mission.catalog import load_scenario

pytestmark = pytest.mark.px4

# three JSBSim followers beside the three leaders.  Their initial estimates start exact: after a ground start
# the thesis-style spread (+-30 deg / 0.2 m, what tests/test_sitl_run.py gives the airborne followers) loses the
# payload on the embedded autopilot as on PX4 (measured: 4.0 m / 61 deg and 5.7 m off; airborne it converges),
# so the lift's hover is no place to start a consensus from far off (the closing note says more)
FOLLOWERS = ["agents.n_followers=3", "followers.init_angle_min_deg=0", "followers.init_angle_max_deg=0",
             "followers.init_position_spread_m=0", "followers.init_velocity_spread=0"]  # fmt: skip
FOLLOWER_ARGS = [a for o in FOLLOWERS for a in ("--set", o)] + ["--ready-timeout", "300"]  # six PX4s boot slower


def test_px4_followers_join_and_amplify(tmp_path):
    """Three leaders and three followers, all on PX4: the payload reaches the reference, the followers' tones
    raise no false alarm, and the leaders' force is well below what the same leaders need alone (the followers
    carry part of the move: their estimate of the leaders' intent, amplified through their own cables)."""
    build = require_px4()
    s = run_px4(build, "ch5_three_leaders_6dof", tmp_path / "run", 30.0, *FOLLOWER_ARGS, timeout_s=600)
    assert s["_returncode"] == 0, s["_output"]
    # measured 5.4 cm / 2.65 deg at the end, the payload wandering 3-7 cm about the reference over the last 16 s
    # (the embedded autopilot: 1.2 cm / 0.4 deg): each PX4's EKF2 puts its vehicle 1-3 cm off the truth, the
    # cable directions carry it, and at rest only the leaders' half of the gain answers (the followers see no
    # motion to estimate).  10 cm / 4 deg: about twice that, still a converged run (the step is 3.7 m / 60 deg)
    assert s["payload"]["final_position_error_m"] < 0.10
    assert s["payload"]["final_attitude_error_deg"] < 4.0
    assert s["payload"]["settling_time_s"] is not None
    assert s["cables"]["min_tension_N"] > 0.0  # never slack (measured >= 1.0 N)
    assert s["sitl"]["leader_lost"] == {}  # no false alarm through PX4's controllers
    assert s["px4"]["failsafes"] == 0, s["px4"]["unhappy"]
    # the leaders' own force: 8.8 N RMS without followers (three PX4 runs), 4.6 N with them (measured)
    assert s["leader"]["force_rms_N"] < 0.7 * 8.8, s["leader"]


def _kill_on_px4(build, kills: list[tuple[int, float]], duration_s: float, out):
    """A PX4 run with followers in which each agent ``victim`` of ``kills`` gets SIGKILL at its mission time
    ``t_mission_s`` (on the stream clock, read from the run's monitoring bus): the clock at each kill and the
    run's summary."""
    import signal
    import time

    from mission.bus_log import BusRecorder
    from mission.netns import Netns

    t_kills = []
    with Netns(f"tl-kill-{os.getpid()}") as ns:
        proc = start_px4_run(ns, build, "ch5_three_leaders_6dof", out, duration_s, *FOLLOWER_ARGS)
        sock = ns.bind_udp(14651)  # the run's monitoring bus, inside its namespace
        sock.settimeout(0.2)
        try:
            start = wait_for_mission(proc, out, timeout_s=400)["mission_start_s"]
            # six PX4s in lockstep may run below real time: wait on the stream clock itself (the server's readings
            # on the monitoring bus, through the launcher's own checks), not on the wall clock
            rec = BusRecorder(late_join=True)
            for victim, t_mission_s in kills:
                while rec.sim_time_s < start + t_mission_s:
                    assert proc.poll() is None, "the run ended before the kill"
                    try:
                        rec.handle(sock.recv(65536), time.monotonic())
                    except TimeoutError:
                        continue
                t_kills.append(rec.sim_time_s)
                os.kill(agent_pids(out)[victim], signal.SIGKILL)
            log, _ = proc.communicate(timeout=400)
        finally:
            sock.close()
            stop_run(proc)
    s = json.loads((out / "summary.json").read_text())
    s["_output"] = log[-3000:]
    return t_kills, s


def test_a_killed_follower_is_held_by_px4_then_a_killed_leader_is_noticed_by_the_others(tmp_path):
    """One PX4 run, two faults (each PX4 run costs about two minutes of CI; these were two runs):

    1. kill -9 of a follower's agent at mission t = 12 s: its PX4 sees the offboard setpoints stop and fails
       safe to hold (COM_OF_LOSS_T, COM_OBL_RC_ACT) -- PX4's own log says so, and no other PX4 fails safe
       before the second fault -- and the payload stays bounded, the held vehicle an anchor the others fly
       around (as on the embedded autopilot, tests/test_faults_run.py: 0.5 m / 15 deg).  Measured in four
       runs of that fault alone: 0.16-0.20 m / 3.3-3.8 deg from the reference 12 s after the kill, no cable
       slack (>= 0.36 N).  Before the HIL accelerometer gave PX4 the mean over its sensor interval
       (sim_bridge.px4_hil.Px4HilLink.send_sensors), one of three runs lost the formation 4-5 s after the kill
       (2.9 m / 39 deg), the two others 0.18 m / 3.2-3.5 deg.  0.5 m / 10 deg: 2.5x the worst measured, far
       below the loss.
    2. kill -9 of a leader's agent 12 s later (t = 24 s): its pilot tone stops, and both remaining followers,
       hearing it through PX4's controllers and the payload's motion, hand their vehicles to hold:
       lost_after_s of clean windows (agents.liveness) within 12 s of the kill.

    Measured in this one run: 0.136 m / 3.79 deg 12 s after the follower's kill, the leader declared lost by both
    followers 2.1 s after its own, and 0.063 m / 10.3 deg at the end (0.66x real time)."""
    from agents.laws.setup import agent_layout
    from mission.trace import read_trace
    from towline.attitude import attitude_error_deg, mrp_to_dcm, quat_to_dcm

    build = require_px4()
    sc = load_scenario("ch5_three_leaders_6dof", FOLLOWERS, sitl=True)
    lay = agent_layout(sc)
    follower, leader = int(lay.follower_rows[0]), int(lay.leader_rows[1])
    out = tmp_path / "run"
    (t_f, t_l), s = _kill_on_px4(build, [(follower, 12.0), (leader, 24.0)], 38.0, out)
    # the follower: killed, not exited; held by its own PX4
    assert sorted(s["sitl"]["agents_failed"]) == sorted([follower, leader]), s["_output"]
    assert s["sitl"]["agent_exit_codes"][follower] == -9 and s["sitl"]["agent_exit_codes"][leader] == -9
    px4 = {x["instance"]: x for x in s["px4"]["instances"]}
    fs = px4[follower]["failsafes"]
    assert fs and "offboard_control_signal_lost" in fs[0]["reasons"], fs
    assert t_f < fs[0]["t_s"] < t_f + 3.0  # COM_OF_LOSS_T after the last setpoint, on PX4's clock
    assert fs[0]["mode"] == "AUTO_LOITER", fs  # COM_OBL_RC_ACT 5: hold
    for i in px4:  # no other PX4 failed safe before the leader's kill (whose own PX4 then does)
        assert i == follower or all(f["t_s"] > t_l for f in px4[i]["failsafes"]), (i, s["px4"]["unhappy"])
    meta, tr = read_trace(out / "trace.npz")
    k = int(np.searchsorted(tr["t_s"], t_f - s["mission_start_s"] + 12.0))  # 12 s after it, as measured alone
    pos = np.linalg.norm(tr["payload_position_m"][k] - tr["reference_position_m"][k])
    att = attitude_error_deg(mrp_to_dcm(tr["reference_mrp"][k]), quat_to_dcm(tr["payload_quat_wxyz"][k]))
    print(f"12 s after the follower's kill: {pos:.3f} m, {float(att):.2f} deg")
    assert pos < 0.5 and att < 10.0, (pos, att)
    # the leader: noticed by both followers still flying
    flying = [u for u in lay.follower_rows.tolist() if u != follower]
    for uav in flying:
        lv = json.loads((out / "agents" / f"uav_{uav:02d}.json").read_text())["liveness"]
        assert lv["lost_leader_uav"] == leader, (uav, lv)
        # the detector declares lost_after_s of clean, quiet windows after the silence has filled its window and
        # after the last window the swing made dirty (liveness.last_dirty_at_s); on PX4 the dead leader's vehicle,
        # held by PX4 without its cable's share (MPC_USE_HTE off), swings the payload longer than on the embedded
        # autopilot (its bound: 6 s, tests/test_faults_run.py), and PX4's hold can also put a few seconds of 5 Hz
        # motion above the threshold into clean windows after the swing (measured under a real-time factor of 0.46:
        # declared 1-5 s after the last dirty window).  Measured 2-4 s after the kill on a quiet machine, 7.9 s on
        # CI with PX4's 1 s COM_OF_LOSS_T (the leader's fault alone); 12 s leaves the run 2 s after it
        print(f"uav {uav}: leader {leader} lost {lv['lost_at_s'] - t_l:.1f} s after its kill")
        assert t_l < lv["lost_at_s"] < t_l + 12.0, (uav, lv["lost_at_s"] - t_l, lv)
    assert s["sitl"]["leader_lost"] == {str(u): leader for u in flying}
    assert s["payload"]["final_position_error_m"] < 0.8
    assert s["payload"]["final_attitude_error_deg"] < 35.0
