"""A stock MAVSDK 4 script (asyncio API, nothing Towline-specific) flies the embedded autopilot.

The vehicle is a real-time point-mass SITL (``sitl_helpers.SitlRunner``) on loopback UDP.  The
script connects, waits for health, arms, takes off, flies velocity then acceleration offboard
setpoints, drops its offboard plugin (so the setpoint stream stops without any mode command),
sees the autopilot fail over to Hold, then lands and waits for the auto-disarm.  MAVSDK's view
is checked against the commanded values and against the simulator's truth.
"""

from __future__ import annotations

import asyncio
import gc
import time

import numpy as np
import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import AccelerationNed, OffboardAsync, VelocityNedYaw
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync
from sitl_helpers import SitlRunner, find_free_instances, free_udp_port

from sim_bridge.autopilot import offboard_remote_port

pytestmark = pytest.mark.sitl  # starts a run's processes or a server on real sockets: -m 'not sitl' leaves it out

FLIGHT_TIMEOUT_S = 75.0  # hard limit for the whole flight (pytest-timeout is not installed)
# Velocity tracking 2-4 s after a step, MAVSDK-measured: PX4's default velocity PID
# (MPC_XY_VEL_P/I/D_ACC = 1.8/0.4/0.2) overshoots a step by up to 9.4 % (slow integrator pole;
# test_autopilot.py checks the response against that linear model), so allow 12 %.
VEL_TOL_REL = 0.12
ACC_TOL_REL = 0.15  # velocity change under an acceleration setpoint, relative
HOLD_LATENCY_MAX_S = 1.5  # last setpoint -> HOLD seen by MAVSDK (COM_OF_LOSS_T = 1 s)


class Watch:
    """Latest MAVSDK telemetry, with wall-clock stamps, filled by background subscriptions."""

    def __init__(self) -> None:
        self.pv = None
        self.samples: list[tuple[float, np.ndarray, np.ndarray]] = []
        self.mode = None
        self.mode_log: list[tuple[float, FlightMode]] = []
        self.armed = None
        self.landed = None

    def on_pv(self, pv) -> None:
        self.pv = pv
        p = np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m])
        v = np.array([pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s])
        self.samples.append((time.perf_counter(), p, v))

    def on_mode(self, mode) -> None:
        if mode != self.mode:
            self.mode_log.append((time.perf_counter(), mode))
        self.mode = mode

    def window(self, t0: float, t1: float):
        s = [x for x in self.samples if t0 <= x[0] <= t1]
        return np.array([x[0] for x in s]), np.array([x[1] for x in s]), np.array([x[2] for x in s])


async def _pump(gen, fn) -> None:
    async for item in gen:
        fn(item)


async def _until(pred, timeout_s: float, what: str, poll_s: float = 0.02) -> float:
    t_end = time.perf_counter() + timeout_s
    while not pred():
        if time.perf_counter() > t_end:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(poll_s)
    return time.perf_counter()


def _fit_velocity(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Least-squares slope of positions over time (m/s per axis)."""
    A = np.vstack([t - t[0], np.ones_like(t)]).T
    return np.linalg.lstsq(A, p, rcond=None)[0][0]


async def fly(url: str, w: Watch, report: dict) -> None:
    """The stock MAVSDK script."""
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(url)
        system = await mavsdk.first_autopilot(timeout_s=10.0)
        assert system is not None, "no autopilot discovered"
        action, tel = ActionAsync(system), TelemetryAsync(system)
        offboard = OffboardAsync(system)
        tasks = [
            asyncio.create_task(_pump(tel.subscribe_position_velocity_ned(), w.on_pv)),
            asyncio.create_task(_pump(tel.subscribe_flight_mode(), w.on_mode)),
            asyncio.create_task(_pump(tel.subscribe_armed(), lambda a: setattr(w, "armed", a))),
            asyncio.create_task(_pump(tel.subscribe_landed_state(), lambda s: setattr(w, "landed", s))),
        ]
        try:
            t_conn = time.perf_counter()
            async for ok in tel.subscribe_health_all_ok():
                if ok:
                    break
            report["health_s"] = time.perf_counter() - t_conn
            report["health"] = await tel.health()
            report["takeoff_alt_m"] = await action.get_takeoff_altitude()

            await action.arm()
            await action.takeoff()
            await _until(lambda: w.mode == FlightMode.TAKEOFF or w.mode == FlightMode.HOLD, 5.0, "takeoff mode")
            await _until(
                lambda: w.mode == FlightMode.HOLD and w.pv is not None and w.pv.position.down_m < -2.0,
                20.0,
                "takeoff complete (HOLD above 2 m)",
            )
            await asyncio.sleep(1.0)
            report["hover_before_offboard"] = w.samples[-1]

            # velocity setpoints
            v_cmd = np.array([1.0, 0.5, 0.0])
            await offboard.set_velocity_ned(VelocityNedYaw(*v_cmd, 0.0))
            await offboard.start()
            await _until(lambda: w.mode == FlightMode.OFFBOARD, 3.0, "OFFBOARD")
            await asyncio.sleep(2.0)  # settle on the commanded velocity
            t0 = time.perf_counter()
            await asyncio.sleep(2.0)
            t, p, _ = w.window(t0, time.perf_counter())
            report["vel_cmd"], report["vel_fit"], report["vel_disp"] = v_cmd, _fit_velocity(t, p), p[-1] - p[0]
            report["vel_window_s"] = t[-1] - t[0]

            await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            await asyncio.sleep(2.0)  # stop

            # acceleration setpoints: +1 m/s^2 east, then -1 m/s^2 back to rest
            a_e = 1.0
            await offboard.set_acceleration_ned(AccelerationNed(0.0, a_e, 0.0))
            ta = time.perf_counter()
            await asyncio.sleep(1.5)
            tb = time.perf_counter()
            await offboard.set_acceleration_ned(AccelerationNed(0.0, -a_e, 0.0))
            await asyncio.sleep(1.5)
            tc = time.perf_counter()
            await offboard.set_acceleration_ned(AccelerationNed(0.0, 0.0, 0.0))
            await asyncio.sleep(0.5)
            t, p, v = w.window(ta, tc)
            report["acc_cmd_e"] = a_e
            report["acc_phase"] = (t, p, v, ta, tb, tc)

            # stop streaming without any mode command: drop the offboard plugin
            del offboard
            gc.collect()
            t_drop = time.perf_counter()
            t_hold = await _until(lambda: w.mode == FlightMode.HOLD, 5.0, "HOLD after offboard loss", 0.005)
            report["t_drop"], report["t_hold_seen"] = t_drop, t_hold
            await asyncio.sleep(2.5)  # braking and settling
            th = time.perf_counter()
            await asyncio.sleep(2.0)
            report["hold_window"] = w.window(th, time.perf_counter())

            await action.land()
            await _until(lambda: w.mode == FlightMode.LAND, 3.0, "LAND")
            t_land = time.perf_counter()
            await _until(lambda: w.armed is False, 25.0, "auto-disarm after landing")
            report["land_to_disarm_s"] = time.perf_counter() - t_land
            await _until(lambda: w.landed == LandedState.ON_GROUND, 3.0, "ON_GROUND")
            report["final"] = w.samples[-1]
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)


def test_stock_mavsdk_script_flies_the_embedded_autopilot():
    instance = find_free_instances(1, start=40)
    port = offboard_remote_port(instance)
    w, report = Watch(), {}
    with SitlRunner(instance, gcs_port=free_udp_port()) as sitl:
        asyncio.run(asyncio.wait_for(fly(f"udpin://127.0.0.1:{port}", w, report), FLIGHT_TIMEOUT_S))
        _, truth, stats = sitl.snapshot()
        ap = sitl.autopilot
        # lateness of the simulator vs the wall clock (2 cores, MAVSDK in the same process)
        assert sitl.max_lag_s < 0.25, sitl.max_lag_s

        # health as MAVSDK sees it
        h = report["health"]
        assert h.is_global_position_ok and h.is_local_position_ok and h.is_home_position_ok and h.is_armable
        assert report["takeoff_alt_m"] == 2.5  # MIS_TAKEOFF_ALT read through the parameter protocol

        # velocity offboard: displacement direction and speed
        v_cmd, v_fit, disp = report["vel_cmd"], report["vel_fit"], report["vel_disp"]
        speed_cmd = np.linalg.norm(v_cmd)
        assert np.all(np.abs(v_fit - v_cmd) < VEL_TOL_REL * speed_cmd), (v_fit, v_cmd)
        cos = disp[:2] @ v_cmd[:2] / (np.linalg.norm(disp[:2]) * np.linalg.norm(v_cmd[:2]))
        assert cos > 0.999, cos
        speed = np.linalg.norm(disp[:2]) / report["vel_window_s"]
        assert abs(speed - speed_cmd) < VEL_TOL_REL * speed_cmd, speed
        assert abs(disp[2]) < 0.1  # altitude kept
        # measured setpoint rate while MAVSDK streamed (skip the first second of the window)
        t_on = next(t for (t, nav, _) in sitl.history if nav == "OFFBOARD")
        rates = [r for (t, nav, r) in sitl.history if nav == "OFFBOARD" and t_on + 1.0 <= t <= stats["last_setpoint_t"]]
        assert rates and min(rates) >= 15.0, rates  # MAVSDK resends the setpoint at 20 Hz

        # acceleration offboard: velocity change over each 1.5 s phase
        t, p, v, ta, tb, tc = report["acc_phase"]

        def v_at(tq):
            return v[np.argmin(np.abs(t - tq))]

        dv1 = v_at(tb) - v_at(ta + 0.05)
        dv2 = v_at(tc) - v_at(tb + 0.05)
        a_meas1, a_meas2 = dv1[1] / (tb - ta - 0.05), dv2[1] / (tc - tb - 0.05)
        assert abs(a_meas1 - report["acc_cmd_e"]) < ACC_TOL_REL * report["acc_cmd_e"], a_meas1
        assert abs(a_meas2 + report["acc_cmd_e"]) < ACC_TOL_REL * report["acc_cmd_e"], a_meas2
        assert np.all(np.abs(v[:, 0]) < 0.1) and np.all(np.abs(v[:, 2]) < 0.1)  # north/down unaffected
        assert abs(p[-1, 1] - p[0, 1]) > 1.5  # it moved east ~ a T^2

        # offboard loss -> Hold: not before COM_OF_LOSS_T, seen by MAVSDK within 1.5 s
        last_sp = stats["last_setpoint_t"]
        hold_sim = sitl.sim_time_of_wall(report["t_hold_seen"])
        t_failsafe = stats["last_failsafe_t"]
        report["hold_latency_s"] = hold_sim - last_sp
        report["failsafe_after_last_setpoint_s"] = t_failsafe - last_sp
        assert stats["offboard_loss_events"] == 1
        assert ap.param("COM_OF_LOSS_T") <= t_failsafe - last_sp <= ap.param("COM_OF_LOSS_T") + 0.02
        assert hold_sim - last_sp <= HOLD_LATENCY_MAX_S, hold_sim - last_sp
        t, p, v = report["hold_window"]
        assert np.max(np.linalg.norm(p - p.mean(axis=0), axis=1)) < 0.05  # position held
        assert np.max(np.linalg.norm(v, axis=1)) < 0.05

        # landed and disarmed (COM_DISARM_LAND after the land detector)
        _, p_final, _ = report["final"]
        assert abs(p_final[2]) < 0.05 and truth.landed and not ap.armed
        assert report["land_to_disarm_s"] < 20.0
        print(
            "\nMAVSDK flight:",
            f"health after {report['health_s']:.2f} s;",
            f"velocity fit {np.round(v_fit, 3)} for {v_cmd};",
            f"acc {a_meas1:.3f}/{a_meas2:.3f} m/s^2 for +/-{report['acc_cmd_e']};",
            f"setpoint rate in OFFBOARD {min(rates):.0f}-{max(rates):.0f} Hz (median {np.median(rates):.0f});",
            f"failsafe {report['failsafe_after_last_setpoint_s']:.3f} s and HOLD seen {report['hold_latency_s']:.3f} s",
            "after the last setpoint;",
            f"land->disarm {report['land_to_disarm_s']:.2f} s; max sim lag {sitl.max_lag_s * 1e3:.1f} ms",
        )
