"""Real PX4 v1.16 SITL flies the towing mission (``towline run --autopilot px4``), and what Towline sets on it.

These tests start real PX4 processes (the build of ``tests/px4_helpers.py``: ``$TOWLINE_PX4_BUILD`` or the shared
``../shared/px4-sitl-v1.16.0``) and skip with the reason when there is none.  Each run sits in a network
namespace of its own when the tests run as root.  The parameter arithmetic (the inner-loop gains through the
vehicle's torque authority) is checked against closed-form answers without PX4.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
from px4_helpers import px4_build, require_px4, run_px4
from sitl_helpers import assert_setpoint_loop_ran, processes_naming

from mission.catalog import load_scenario
from mission.netns import Netns
from mission.px4_sitl import (
    INT32,
    Px4Build,
    check_build,
    inner_loop_params,
    instance_command,
    instance_env,
    link_modules,
    mission_params,
    module_names,
    prepare_instances,
    torque_authority_rad_s2,
)

# ----------------------------------------------------------------------------- parameter arithmetic (no PX4)


@pytest.mark.parametrize("arm_m,thrust_N,inertia", [(0.2, 7.5, (0.03, 0.03, 0.05)), (0.35, 12.0, (0.08, 0.09, 0.15))])
def test_torque_authority_of_a_symmetric_x_quad_is_closed_form(arm_m, thrust_N, inertia):
    """For rotors at (+-a, +-a) PX4's allocation turns a unit roll (pitch) setpoint into +-1/sqrt(2) of each
    rotor's maximum thrust (the pseudo-inverse column 1/(4a) per rotor, scaled to sqrt(|col|^2 / (n/2))), four
    rotors at lever a: 2 sqrt(2) a T_max / I.  A unit yaw setpoint is every rotor at +-1 (scaled to its largest
    entry), four moments k_m T_max: 4 k_m T_max / I_zz.  Float rounding only: 1e-12 relative."""
    a, km = arm_m, 0.05
    xy = ((a, a), (-a, -a), (a, -a), (-a, a))  # PX4's quad-X order: front right, rear left, front left, rear right
    got = torque_authority_rad_s2(xy, km, thrust_N, inertia)
    want = [2 * math.sqrt(2) * a * thrust_N / inertia[0], 2 * math.sqrt(2) * a * thrust_N / inertia[1],
            4 * km * thrust_N / inertia[2]]  # fmt: skip
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_inner_loop_params_give_the_embedded_loops_on_the_scenario_vehicle():
    """PX4's rate loop is K (P e + I int e + D de/dt) in normalised torque: K P times the torque authority must be
    the embedded autopilot's rate gain (60 / 60 / 20 rad/s), the D term the motor pole's cancellation (20 ms),
    the attitude P its attitude gain; every value inside PX4's parameter ranges (MC_*RATE_K 0.01-5,
    MC_*RATE_P 0.01-0.6 roll/pitch, <= 0.6 yaw)."""
    from sim_bridge.physics.inner_loops import InnerLoopGains
    from sim_bridge.px4_hil import PX4_IRIS_ROTOR_KM_M, PX4_IRIS_ROTOR_XY_M

    sc = load_scenario("ch5_three_leaders_6dof", sitl=True)
    p = inner_loop_params(sc)
    g = InnerLoopGains()
    auth = torque_authority_rad_s2(PX4_IRIS_ROTOR_XY_M, PX4_IRIS_ROTOR_KM_M, sc.vehicles.max_thrust_N / 4,
                                   sc.vehicles.inertia_kgm2)  # fmt: skip
    for axis, name in enumerate(("ROLL", "PITCH", "YAW")):
        k, kp = p[f"MC_{name}RATE_K"][0], p[f"MC_{name}RATE_P"][0]
        assert k * kp * auth[axis] == pytest.approx(g.rate_p[axis], rel=1e-12)
        assert 0.01 <= k <= 5.0 and 0.01 <= kp <= 0.6
        assert p[f"MC_{name}_P"][0] == g.attitude_p[axis]
        if axis < 2:
            assert p[f"MC_{name}RATE_D"][0] == pytest.approx(0.02 * kp, rel=1e-12)
    assert set(p) <= set(mission_params(sc))  # all of them go to PX4 with the rest


def test_the_mission_parameters_keep_the_force_contract():
    """a = F/m + g e3 (DESIGN.md): no hover-thrust estimator, no decoupling of horizontal from vertical
    acceleration (x1.6 horizontal force under a cable's load otherwise), and the height from the GNSS."""
    p = mission_params(load_scenario("ch5_three_leaders_6dof", sitl=True))
    assert p["MPC_USE_HTE"] == (0, INT32) and p["MPC_ACC_DECOUPLE"] == (0, INT32) and p["EKF2_HGT_REF"] == (1, INT32)
    # PX4's land detector counts "no thrust" at MPC_MANTHR_MIN + 0.01 in offboard acceleration control, and the
    # position controller's floor is MPC_THR_MIN: a vehicle at idle on the ground must pass that test
    assert p["MPC_MANTHR_MIN"][0] + 0.01 >= p["MPC_THR_MIN"][0]


# ----------------------------------------------------------------------------- the build as it is shipped


@pytest.fixture(scope="module")
def build() -> Px4Build:
    return check_build(require_px4())


def test_the_run_links_every_module_command_to_the_binary(build, tmp_path):
    """The shared runtime's bin/px4-* arrived as 3-byte regular files without the execute bit; the run's own
    link farm (OUT/px4/bin) gives PX4's start-up script every module command as a link to the binary."""
    names = module_names(build)
    assert {"px4-param", "px4-commander", "px4-ekf2", "px4-mavlink", "px4-simulator_mavlink"} <= set(names)
    d = link_modules(build, tmp_path)
    assert (d / "px4").resolve() == build.binary.resolve()
    for n in names:
        assert (d / n).resolve() == build.binary.resolve(), n
        assert os.access(d / n, os.X_OK)


def _boot_two(build, tmp_path, private: bool) -> list[str]:
    """Instance 0 of two runs at once, each in its own network namespace (their UDP ports cannot meet): what
    each printed by the time both waited for their simulator or one had exited (PX4 stops there without one)."""
    import subprocess
    import time

    pid = os.getpid()
    with Netns(f"tl-a-{pid}") as na, Netns(f"tl-b-{pid}") as nb:
        if na.name is None:
            pytest.skip("needs root and ip(8) for the network namespaces")
        procs, logs = [], []
        for ns, name in ((na, "a"), (nb, "b")):
            out = tmp_path / name
            rc = prepare_instances(out, 1, build=build)
            cmd = instance_command(build, out, 0)
            if not private:
                cmd = cmd[cmd.index("--") + 1 :]  # PX4 itself, on the machine's /tmp
            logs.append(tmp_path / f"{name}.log")
            with logs[-1].open("w") as fh:
                procs.append(subprocess.Popen([*ns.prefix(), *cmd], env=instance_env(rc), stdout=fh,
                                              stderr=subprocess.STDOUT, start_new_session=True))  # fmt: skip
            time.sleep(1.0)  # the first holds its lock before the second starts
        try:
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline:
                texts = [p.read_text(errors="replace") for p in logs]
                if all("Waiting for simulator" in t for t in texts) or any(p.poll() is not None for p in procs):
                    break
                time.sleep(0.2)
        finally:
            for p in procs:
                if p.poll() is None:
                    os.killpg(p.pid, 9)
                p.wait()
    return [p.read_text(errors="replace") for p in logs]


@pytest.mark.px4
def test_two_runs_side_by_side_each_get_their_own_px4_lock(build, tmp_path):
    """PX4 keeps its lock and socket at /tmp/px4_lock-<i> and /tmp/px4-sock-<i>: with the machine's /tmp the
    second run's instance 0 refuses to start (the control: the collision is real); behind
    mission.px4_private_tmp both boot to the point where they wait for their simulator."""
    shared = _boot_two(build, tmp_path / "shared", private=False)
    assert "Waiting for simulator" in shared[0]
    assert "already running" in shared[1] and "Waiting for simulator" not in shared[1], shared[1][-500:]
    private = _boot_two(build, tmp_path / "private", private=True)
    for text in private:
        assert "Waiting for simulator" in text and "already running" not in text, text[-800:]


# ----------------------------------------------------------------------------- flown on PX4


@pytest.fixture(scope="module")
def mission(tmp_path_factory):
    """ch5_three_leaders_6dof on three PX4 instances as a user flies it: the 40 s mission, then the landing
    (``--set scenario.finish=land``).  One flight for both (each PX4 flight costs about two minutes of CI): the
    mission's figures are over the mission window (mission.json), the landing's after its end."""
    build = require_px4()
    out = tmp_path_factory.mktemp("px4") / "run"
    s = run_px4(build, "ch5_three_leaders_6dof", out, 40.0, "--set", "scenario.finish=land")
    return s, out


@pytest.mark.px4
def test_px4_flies_the_mission_to_its_reference(mission):
    s, out = mission
    assert s["_returncode"] == 0, s["_output"]
    # the bar (5 cm / 2 deg at the end of a 40 s mission); measured 1.4 cm / 0.3-0.9 deg in three runs
    assert s["payload"]["final_position_error_m"] < 0.05
    assert s["payload"]["final_attitude_error_deg"] < 2.0
    assert s["payload"]["settling_time_s"] is not None
    assert s["cables"]["min_tension_N"] > 0.0  # never slack (measured >= 3.7 N)
    assert_setpoint_loop_ran(s["sitl"])
    assert s["sitl"]["agents_failed"] == []
    assert not processes_naming(out)


@pytest.mark.px4
def test_px4_saw_nothing_wrong(mission):
    """PX4's own account (its ULogs, mission.px4_ulog): no failsafe, no EKF2 validity loss, no reset but the
    one in-flight heading realignment, and every instance flew the mission in offboard."""
    s, out = mission
    px4 = s["px4"]
    assert px4["unhappy"] == [], px4["unhappy"]
    assert px4["failsafes"] == 0 and px4["ekf_validity_losses"] == 0
    assert len(px4["instances"]) == 3
    for inst in px4["instances"]:
        assert os.path.isfile(inst["ulog"])
        assert "OFFBOARD" in [m["to"] for m in inst["mode_changes"]], inst["mode_changes"]


@pytest.mark.px4
def test_px4s_estimate_agrees_with_the_truth(mission):
    """Independent of the agents: each instance's logged vehicle_local_position, put in the shared frame by the
    origin its agent read (GPS_GLOBAL_ORIGIN), against the server's truth at the same times over the mission.
    PX4 boots at the simulation's 0 in lockstep, so the ULog's clock is the truth's.  5 cm: the mission's
    budget (EKF2 on RTK-grade GNSS, measured ~1-3 cm); a wrong origin or clock would be off by metres."""
    from pyulog import ULog

    from sim_bridge.truth_log import load_truth

    s, out = mission
    truth = load_truth(out / "sim")
    mission_times = json.loads((out / "mission.json").read_text())
    t0, t1 = mission_times["mission_start_s"], mission_times["mission_end_s"]
    for inst in s["px4"]["instances"]:
        i = inst["instance"]
        origin = json.loads((out / "agents" / f"uav_{i:02d}.json").read_text())["origin"]
        assert origin["source"] == "GPS_GLOBAL_ORIGIN", origin
        lp = next(d.data for d in ULog(inst["ulog"], ["vehicle_local_position"]).data_list)
        t = lp["timestamp"] * 1e-6
        keep = (t > t0) & (t < t1)
        est = np.column_stack([lp["x"], lp["y"], lp["z"]])[keep] + np.asarray(origin["origin_m"])
        true = np.column_stack([np.interp(t[keep], truth["t_s"], truth["vehicle_pos"][:, i, k]) for k in range(3)])
        err = np.linalg.norm(est - true, axis=1)
        assert keep.sum() > 100 * (t1 - t0) * 0.5  # logged at its ~100 Hz or more over the mission
        assert np.percentile(err, 95) < 0.05, (i, np.percentile(err, [50, 95, 100]))


def test_px4_build_is_found_for_ci():
    """CI points TOWLINE_PX4_BUILD at the shared build (.ci/run): there the PX4 tests must run, not skip."""
    if os.environ.get("CI"):
        assert px4_build() is not None, "CI without a PX4 build: .ci/run should export TOWLINE_PX4_BUILD"


@pytest.mark.px4
def test_px4_lands_the_formation(mission):
    """``--set scenario.finish=land`` on PX4: after the mission the formation puts the payload down and lands
    beside it; every PX4 reports itself landed (its land detector) and disarmed (the agent disarms
    DISARM_WAIT_S after PX4 saw it landed: COM_DISARM_LAND is off, see mission.px4_sitl), every agent exits
    'landed'.  Bounds as for the embedded autopilot (tests/test_landing_run.py); measured on PX4: touchdown
    0.02-0.13 m/s, >= 8.2 N of cable while descending, the payload level to 0.004 deg."""
    from agents.liftoff import CLIMB_SPEED_M_S

    s, out = mission
    assert s["_returncode"] == 0, s["_output"]
    assert s["sitl"]["agent_exit_reasons"] == ["landed"] * 3, s["sitl"]["agent_exit_reasons"]
    g = s["landing"]
    assert g["vehicle_state_from"] == "PX4 ULog"
    assert g["all_landed_and_disarmed"], g
    assert g["payload_on_ground"] and abs(g["final_payload_height_m"]) < 0.02 and g["final_payload_tilt_deg"] < 2.0
    assert g["max_descent_speed_m_s"] < 1.2 * CLIMB_SPEED_M_S and g["touchdown_speed_m_s"] < 0.2
    assert g["min_tension_descent_N"] > 1.0  # carried all the way down
    assert g["final_vehicle_altitude_max_m"] < 0.05
    assert s["px4"]["failsafes"] == 0, s["px4"]["unhappy"]
    assert not processes_naming(out)
