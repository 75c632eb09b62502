"""MAVSDK 4's own examples (the MAVSDK repository, ``py/mavsdk/examples/asyncio``) against ``towline sim
free_flight`` -- and, where a PX4 v1.16 SITL build is at hand, the same calls against PX4 on the same simulator
(``--autopilot px4``), so the two answers can be compared (issue 19).

The examples are not vendored: each is written here from the same API calls in the same order with the same
arguments (``takeoff_and_land``, ``telemetry``, ``params`` get_all / get / set, ``mission`` with its six Zurich
waypoints, pause, resume and Return), each run as its own process (``python tests/test_mavsdk_examples.py NAME
URL``) with the examples' own URL, ``udpin://0.0.0.0:14540`` (the second vehicle's ``14541``), inside a network
namespace of its own (``mission.netns``), so PX4's fixed ports meet nothing else on the machine.  Vehicle 1 stands
where PX4 SITL's default home is (47.397742 N, 8.545594 E, 488 m: the mission example's waypoints are around it).
Not applicable here and left out: ``calibration`` (no sensors to calibrate), ``camera-client`` / ``camera-server``
(no camera), ``mavlink_direct*`` (a custom dialect).  MAVSDK-Python 3.x examples whose calls MAVSDK 4 has are run
the same way (firmware version, log list, IMU rate, orbit, manual control, geofence).

Each example must end as on PX4 (exit 0, its last line printed), and the simulator's truth must agree with what it
asked for: the takeoff altitude it read (MIS_TAKEOFF_ALT), the Return altitude (RTL_RETURN_ALT), the parameter it
set, the mission's waypoints flown and the vehicle back at home, the fence's vertices.  One simulator per module,
two vehicles on it: each vehicle's examples run one after the other (``LANES``), waiting for the vehicle to be
disarmed on the ground between flights, the two vehicles' lanes at once.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from towline.geo import geodetic_from_ned, ned_from_geodetic

REPO = Path(__file__).resolve().parents[1]
URLS = ("udpin://0.0.0.0:14540", "udpin://0.0.0.0:14541")  # the examples' own, and the second vehicle's
HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL's default home (PX4_HOME_LAT/LON/ALT)
HOME_NED = np.array([0.0, -1.0, 0.0])  # vehicle 1 in the simulator's frame: 1 m west of the two vehicles' centre
ORIGIN = geodetic_from_ned(-HOME_NED, HOME)  # that centre, the scenario's origin
MISSION_WPS = [  # the mission example's waypoints, 10 m above home
    (47.398170327054473, 8.5456490218639658),
    (47.398241338125118, 8.5455360114574432),
    (47.398139363821485, 8.5453846156597137),
    (47.398058617228855, 8.5454618036746979),
    (47.398100366082858, 8.5456969141960144),
    (47.398001890458097, 8.5455576181411743),
]


# ============================================================================ the examples' calls
async def _discover(url: str):
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    await mavsdk.add_any_connection(url)
    async for _ in mavsdk.on_new_system():
        for system in await mavsdk.get_systems():
            if await system.has_autopilot() and await system.is_connected():
                return mavsdk, system
    raise RuntimeError("no autopilot")


async def ex_takeoff_and_land(url: str) -> int:
    from mavsdk.asyncio.plugins.action import ActionAsync

    _m, drone = await _discover(url)
    action = ActionAsync(drone)
    print(f"Takeoff altitude: {await action.get_takeoff_altitude()}")
    print(f"RTL altitude: {await action.get_return_to_launch_altitude()}")
    await action.arm()
    await action.takeoff()
    await asyncio.sleep(2)
    await action.land()
    print("Mission complete!")
    return 0


async def ex_telemetry(url: str) -> int:
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.telemetry import LandedState, TelemetryAsync

    _m, drone = await _discover(url)
    action, telemetry = ActionAsync(drone), TelemetryAsync(drone)

    async def positions():
        async for p in telemetry.subscribe_position():
            lat, lon, alt = p.latitude_deg, p.longitude_deg, p.relative_altitude_m
            print(f"Position update: Lat={lat:.6f}, Lon={lon:.6f}, Alt={alt:.1f}m")

    task = asyncio.create_task(positions())
    await action.arm()
    await action.takeoff()
    await asyncio.sleep(10)
    pos = await telemetry.position()
    print(f"  Alt: {pos.relative_altitude_m:.1f}m")
    await action.land()
    async for state in telemetry.subscribe_landed_state():
        if state == LandedState.ON_GROUND:
            break
    print("Mission complete!")
    task.cancel()
    return 0


async def ex_params(url: str, action_str: str, *args: str) -> int:
    from mavsdk.asyncio.plugins.param import ParamAsync

    _m, drone = await _discover(url)
    param = ParamAsync(drone)
    if action_str == "get_all":
        allp = await param.get_all_params()
        for p in allp.int_params:
            print(f"{p.name}: {p.value}")
        for p in allp.float_params:
            print(f"{p.name}: {p.value}")
    elif action_str == "get":
        try:
            print(f"{args[0]}: {await param.get_param_float(args[0])}")
        except Exception as e:  # noqa: BLE001 - the example's own fallback to the int getter
            if "WRONG_TYPE" not in str(e):
                print(f"Failed: {e}")
                return 1
            print(f"{args[0]}: {await param.get_param_int(args[0])}")
    elif action_str == "set":
        try:
            await param.set_param_int(args[0], int(args[1]))
        except ValueError:
            await param.set_param_float(args[0], float(args[1]))
        print("Ok")
    return 0


async def ex_mission(url: str) -> int:
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    _m, drone = await _discover(url)
    action, mission, telemetry = ActionAsync(drone), MissionAsync(drone), TelemetryAsync(drone)
    while True:
        h = await telemetry.health()
        if (h.is_gyrometer_calibration_ok and h.is_accelerometer_calibration_ok and h.is_magnetometer_calibration_ok
                and h.is_local_position_ok and h.is_global_position_ok and h.is_home_position_ok):  # fmt: skip
            break
        await asyncio.sleep(1)
    CA = MissionItem.CameraAction
    spec = [(10.0, 5.0, False, 20.0, 60.0, CA.NONE), (10.0, 2.0, True, 0.0, -60.0, CA.TAKE_PHOTO),
            (10.0, 5.0, True, -45.0, 0.0, CA.START_VIDEO), (10.0, 2.0, False, -90.0, 30.0, CA.STOP_VIDEO),
            (10.0, 5.0, False, -45.0, -30.0, CA.START_PHOTO_INTERVAL),
            (10.0, 5.0, False, 0.0, 0.0, CA.STOP_PHOTO_INTERVAL)]  # fmt: skip
    items = []
    for (lat, lon), (alt, speed, through, pitch, yaw, cam) in zip(MISSION_WPS, spec, strict=True):
        it = MissionItem()
        it.latitude_deg, it.longitude_deg, it.relative_altitude_m, it.speed_m_s = lat, lon, alt, speed
        it.is_fly_through, it.gimbal_pitch_deg, it.gimbal_yaw_deg, it.camera_action = through, pitch, yaw, cam
        it.loiter_time_s, it.camera_photo_interval_s, it.acceptance_radius_m, it.yaw_deg = 0.0, 1.0, 1.0, 0.0
        it.camera_photo_distance_m, it.vehicle_action = 0.0, MissionItem.VehicleAction.NONE
        items.append(it)
    await mission.upload_mission(MissionPlan(items))
    await action.arm()
    want_to_pause = asyncio.Event()

    async def progress():
        async for p in mission.subscribe_mission_progress():
            print(f"Mission status update: {p.current} / {p.total}")
            if p.current >= 2:
                want_to_pause.set()
                return

    task = asyncio.create_task(progress())
    await mission.start_mission()
    await want_to_pause.wait()
    await mission.pause_mission()
    print("Mission paused.")
    await asyncio.sleep(5)
    await mission.start_mission()
    task.cancel()
    while not await mission.is_mission_finished():
        await asyncio.sleep(1)
    await action.return_to_launch()
    print("Commanded RTL.")
    await asyncio.sleep(2)
    while await telemetry.armed():
        await asyncio.sleep(1)
    print("Disarmed, exiting.")
    return 0


# ---- MAVSDK-Python 3.x examples, their calls through MAVSDK 4's API (waits shortened, noted where)
async def ex_firmware_version(url: str) -> int:
    from mavsdk.asyncio.plugins.info import InfoAsync

    _m, drone = await _discover(url)
    v = await InfoAsync(drone).get_version()
    print(f"Version: {v.flight_sw_major}.{v.flight_sw_minor}.{v.flight_sw_patch} git {v.flight_sw_git_hash}")
    return 0


async def ex_logfile_entries(url: str) -> int:
    from mavsdk.asyncio.plugins.log_files import LogFilesAsync, LogFilesError

    _m, drone = await _discover(url)
    try:
        print(f"Log entries: {len(await LogFilesAsync(drone).get_entries())}")
    except LogFilesError as e:  # MAVSDK's answer to LOG_ENTRY num_logs 0: the example stops here
        if "NO_LOGFILES" not in str(e):
            raise
        print("Log entries: 0")
    return 0


async def ex_geofence(url: str) -> int:
    from mavsdk.asyncio.plugins.geofence import FenceType, GeofenceAsync, GeofenceData, Point, Polygon
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    _m, drone = await _discover(url)
    # the example's ``async for terrain_info in drone.telemetry.home()``: the first HOME_POSITION (MAVSDK 4's
    # ``home()`` is a poll of the cached value, NaN until one has come: an upload of NaN vertices, INVALID_ARGUMENT)
    async for home in TelemetryAsync(drone).subscribe_home():
        lat, lon = home.latitude_deg, home.longitude_deg
        break
    await asyncio.sleep(1)
    d = 0.0001  # about 11 m (the example's offset)
    pts = [Point(lat - d, lon - d), Point(lat + d, lon - d), Point(lat + d, lon + d), Point(lat - d, lon + d)]
    await GeofenceAsync(drone).upload_geofence(GeofenceData([Polygon(pts, FenceType.INCLUSION)], []))
    print("Geofence uploaded!")
    print(f"Fence centre: {lat:.7f} {lon:.7f}")
    return 0


async def ex_imu(url: str) -> int:
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    _m, drone = await _discover(url)
    telemetry = TelemetryAsync(drone)
    await telemetry.set_rate_imu(50.0)
    n, t0, last = 0, time.monotonic(), None
    async for imu in telemetry.subscribe_imu():
        n, last = n + 1, imu
        if n == 100:
            break
    print(f"IMU rate: {n / (time.monotonic() - t0):.0f} Hz")
    print(f"IMU accel z: {last.acceleration_frd.down_m_s2:.2f}")
    return 0


async def ex_do_orbit(url: str) -> int:
    from mavsdk.asyncio.plugins.action import ActionAsync, OrbitYawBehavior
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

    _m, drone = await _discover(url)
    action, telemetry = ActionAsync(drone), TelemetryAsync(drone)
    await action.arm()
    await action.takeoff()
    await asyncio.sleep(10)
    pos = await telemetry.position()
    await action.do_orbit(radius_m=10.0, velocity_ms=2.0, yaw_behavior=OrbitYawBehavior.HOLD_FRONT_TO_CIRCLE_CENTER,
                          latitude_deg=pos.latitude_deg, longitude_deg=pos.longitude_deg,
                          absolute_altitude_m=pos.absolute_altitude_m)  # fmt: skip
    await asyncio.sleep(20)  # the example: 60 s
    print(f"Flight mode in orbit: {FlightMode(await telemetry.flight_mode()).name}")
    await action.land()  # the example: return_to_launch
    print("Orbit done.")
    return 0


async def ex_manual_control(url: str) -> int:
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.manual_control import ManualControlAsync
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

    _m, drone = await _discover(url)
    action, manual, telemetry = ActionAsync(drone), ManualControlAsync(drone), TelemetryAsync(drone)
    sticks = [0.0, 0.0, 0.5, 0.0]  # x, y, z (0.5: centred throttle), r

    async def send():
        while True:
            await manual.set_manual_control_input(*sticks)
            await asyncio.sleep(0.1)

    task = asyncio.create_task(send())
    await asyncio.sleep(1)
    await action.arm()
    await action.takeoff()
    await asyncio.sleep(8)
    await manual.start_position_control()
    sticks[0] = 0.5
    await asyncio.sleep(1.5)  # PX4 tells its mode in the 1 Hz HEARTBEAT: read it after one
    print(f"Flight mode: {FlightMode(await telemetry.flight_mode()).name}")
    await asyncio.sleep(3.5)
    pv, att = await telemetry.position_velocity_ned(), await telemetry.attitude_euler()
    yaw = math.radians(att.yaw_deg)  # the nose: the stick's forward (its heading is whatever the last flight left)
    print(f"Velocity forward: {pv.velocity.north_m_s * math.cos(yaw) + pv.velocity.east_m_s * math.sin(yaw):.2f}")
    sticks[0] = 0.0
    await asyncio.sleep(3)
    await action.land()
    task.cancel()
    print("Manual control done.")
    return 0


async def wait_disarmed_on_ground(url: str) -> int:
    """Between examples: until the vehicle is disarmed, on the ground and armable (not an example)."""
    from mavsdk.asyncio.plugins.telemetry import LandedState, TelemetryAsync

    _m, drone = await _discover(url)
    telemetry = TelemetryAsync(drone)
    while await telemetry.armed() or await telemetry.landed_state() != LandedState.ON_GROUND:
        await asyncio.sleep(0.5)
    while True:  # and ready to arm again (PX4 after boot: its estimator converging)
        h = await telemetry.health()
        if h.is_armable and h.is_global_position_ok and h.is_home_position_ok:
            break
        await asyncio.sleep(0.5)
    print("idle")
    return 0


EXAMPLES = {
    "takeoff_and_land": ex_takeoff_and_land,
    "telemetry": ex_telemetry,
    "params": ex_params,
    "mission": ex_mission,
    "firmware_version": ex_firmware_version,
    "logfile_entries": ex_logfile_entries,
    "geofence": ex_geofence,
    "imu": ex_imu,
    "do_orbit": ex_do_orbit,
    "manual_control": ex_manual_control,
    "wait": wait_disarmed_on_ground,
}


# ============================================================================ the harness
class Simulator:
    """``towline sim free_flight`` with two vehicles in a namespace of its own, vehicle 1 standing at PX4 SITL's
    home (the mission example's waypoints are around it), vehicle 2 two metres east (``sim_bridge.world``'s
    spacing); with ``px4`` two PX4 v1.16 SITL instances on it as well (sysids 1 and 2, MAVSDK ports 14540 and
    14541)."""

    def __init__(self, out: Path, px4_build=None) -> None:
        from mission.netns import Netns

        self.out = out
        self.ns = Netns(f"tl-mx-{os.getpid()}-{'px4' if px4_build else 'emb'}").__enter__()
        sets = [f"scenario.origin_lat_deg={ORIGIN[0]}", f"scenario.origin_lon_deg={ORIGIN[1]}",
                f"scenario.origin_alt_m={ORIGIN[2]}", f"vehicles.count={len(URLS)}"]  # fmt: skip
        cmd = [*self.ns.prefix(), sys.executable, "-m", "mission.cli", "sim", "free_flight", "--duration", "900",
               "--out", str(out / "sim"), *(a for s in sets for a in ("--set", s))]  # fmt: skip
        self.procs = []
        self.log = open(out / "sim.log", "w")  # noqa: SIM115 - closed in close()
        if px4_build is not None:
            cmd += ["--autopilot", "px4", "--vehicle", "jsbsim"]
        self.procs.append(subprocess.Popen(cmd, cwd=REPO, stdout=self.log, stderr=subprocess.STDOUT))
        if px4_build is not None:
            from mission import px4_sitl

            rc = px4_sitl.prepare_instances(out, len(URLS), build=px4_build)
            for i in range(len(URLS)):
                px4 = [*self.ns.prefix(), *px4_sitl.instance_command(px4_build, out, i)]
                self.procs.append(subprocess.Popen(px4, cwd=out / "px4" / str(i), env=px4_sitl.instance_env(rc),
                                                   stdout=self.log, stderr=subprocess.STDOUT))  # fmt: skip

    def run(self, name: str, *args: str, url: str = URLS[0], timeout_s: float = 240.0) -> subprocess.CompletedProcess:
        env = dict(os.environ, PYTHONPATH=str(REPO))
        cmd = [*self.ns.prefix(), sys.executable, str(Path(__file__).resolve()), name, url, *args]
        return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout_s)

    def close(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(30)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        self.log.close()
        self.ns.__exit__(None, None, None)


def _lines(proc) -> list[str]:
    return proc.stdout.splitlines()


def _value(proc, key: str) -> str:
    return next(ln.split(": ", 1)[1] for ln in _lines(proc) if ln.startswith(key + ": "))


# Two lanes, one vehicle each, run at once (they share nothing but the simulator): the mission vehicle's lane
# holds the parameter examples (MPC_XY_CRUISE set to 6.5 before the mission flies, as one vehicle had it), the
# mission and, once it is down, the geofence upload (which would fence in any flight after it); the other
# vehicle's lane flies the rest.  Each flying example, and the IMU one (at rest), waits for its vehicle to be
# disarmed, on the ground and armable first.
LANES = (
    (URLS[0], (("params", ("get_all",), False), ("params", ("get", "MPC_XY_CRUISE"), False),
               ("params", ("set", "MPC_XY_CRUISE", "6.5"), False), ("params", ("get", "MPC_XY_CRUISE"), False),
               ("firmware_version", (), False), ("logfile_entries", (), False), ("mission", (), True),
               ("geofence", (), True))),
    (URLS[1], (("takeoff_and_land", (), True), ("telemetry", (), True), ("imu", (), True), ("do_orbit", (), True),
               ("manual_control", (), True))),
)  # fmt: skip


def _run_lane(sim: Simulator, url: str, examples, results: dict) -> None:
    """One lane's examples in turn; what each printed and returned goes into ``results`` (also on failure)."""
    for name, args, idle_first in examples:
        if idle_first:
            w = sim.run("wait", url=url, timeout_s=120)
            assert w.returncode == 0, w.stdout[-2000:] + w.stderr[-2000:]
        t0 = time.monotonic()
        p = sim.run(name, *args, url=url)
        key = " ".join((name, *args))
        key = key if key not in results else key + " (again)"
        results[key] = (p.returncode, time.monotonic() - t0, p)
        assert p.returncode == 0, (key, p.stdout[-3000:], p.stderr[-3000:])


def _check_examples(sim: Simulator, results: dict) -> None:
    """Both lanes at once (``LANES``); the first failure of either is raised once both have ended."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(len(LANES)) as pool:
        lanes = [pool.submit(_run_lane, sim, url, examples, results) for url, examples in LANES]
    for lane in lanes:
        lane.result()


def _answers(results: dict) -> dict:
    """What the examples printed that tells the autopilots apart (for the report)."""
    want = [("firmware_version", "Version"), ("logfile_entries", "Log entries"), ("imu", "IMU rate"),
            ("imu", "IMU accel z"), ("do_orbit", "Flight mode in orbit"), ("manual_control", "Flight mode"),
            ("manual_control", "Velocity forward"), ("takeoff_and_land", "RTL altitude")]  # fmt: skip
    out = {}
    for name, key in want:
        try:
            out[f"{name}: {key}"] = _value(results[name][2], key)
        except (KeyError, StopIteration):
            out[f"{name}: {key}"] = None
    return out


def _assert_answers(results: dict, truth_path: Path) -> None:
    tl = results["takeoff_and_land"][2]
    assert float(_value(tl, "Takeoff altitude")) == 2.5  # MIS_TAKEOFF_ALT, PX4's default
    assert float(_value(tl, "RTL altitude")) == 30.0  # RTL_RETURN_ALT, PX4 v1.16's multicopter default
    tel = results["telemetry"][2]
    assert abs(float(_value(tel, "  Alt").rstrip("m")) - 2.5) < 0.3  # hovering at MIS_TAKEOFF_ALT, 0.1 m display
    allp = results["params get_all"][2]
    names = {ln.split(":")[0] for ln in _lines(allp) if ": " in ln}
    assert {"RTL_RETURN_ALT", "MIS_TAKEOFF_ALT", "MPC_XY_CRUISE", "NAV_ACC_RAD", "GF_ACTION"} <= names
    assert float(_value(results["params get MPC_XY_CRUISE"][2], "MPC_XY_CRUISE")) == 5.0
    # set, then read back by a new process: the value the autopilot keeps
    assert results["params set MPC_XY_CRUISE 6.5"][0] == 0
    assert float(_value(results["params get MPC_XY_CRUISE (again)"][2], "MPC_XY_CRUISE")) == 6.5
    assert "Mission status update: 2 / 6" in results["mission"][2].stdout
    assert _lines(results["mission"][2])[-1] == "Disarmed, exiting."
    assert _value(results["firmware_version"][2], "Version").startswith("1.16.0")
    assert int(_value(results["logfile_entries"][2], "Log entries")) >= 0
    assert abs(float(_value(results["imu"][2], "IMU accel z")) + 9.81) < 0.3  # on the ground: -g (noise on PX4)
    assert 40 <= float(_value(results["imu"][2], "IMU rate").split()[0]) <= 60  # asked for 50 Hz
    # half stick forward: along the nose, whichever way it points (the orbit before it leaves the heading where the
    # orbit ended: CI once printed a north velocity of -1.48 m/s after it)
    assert float(_value(results["manual_control"][2], "Velocity forward")) > 1.0
    assert _value(results["manual_control"][2], "Flight mode") == "POSCTL"
    assert _value(results["do_orbit"][2], "Flight mode in orbit") == "POSCTL"  # PX4's orbit: POSCTL.ORBIT
    assert "Geofence uploaded!" in results["geofence"][2].stdout
    truth = np.load(truth_path)
    p = truth["vehicle_pos"][:, 0, :]  # vehicle 1: the mission's
    top = int(np.argmin(p[:, 2]))  # the mission's Return: its only flight above 10 m
    assert abs(-p[top, 2] - 30.0) < 0.8  # climbed to RTL_RETURN_ALT (NAV_MC_ALT_RAD)
    down = top + int(np.argmax(-p[top:, 2] < 0.05))
    assert np.hypot(*(p[down, :2] - HOME_NED[:2])) < 0.5  # down at home (where the mission armed)
    p = p[: np.argmax(-p[:, 2] > 10.5)]  # up to that climb (the mission at 10 m)
    for lat, lon in MISSION_WPS:  # every waypoint passed within MAVSDK's 1 m acceptance radius (+ a 10 cm margin)
        wp = ned_from_geodetic(lat, lon, HOME[2], ORIGIN)
        d = np.hypot(p[:, 0] - wp[0], p[:, 1] - wp[1])
        near = d < 1.1
        assert near.any(), (lat, lon, d.min())
        assert np.all(np.abs(-p[near, 2] - 10.0) < 1.0)  # at the items' 10 m


def _assert_fence_arrived(tlog: Path) -> None:
    """The geofence example's polygon, in the run's tlog: four inclusion vertices 1e-4 deg about vehicle 1's home
    (the example's square), and the autopilot's MISSION_ACK ACCEPTED for the fence plan."""
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tlog), dialect="common")
    vertices, acked = [], False
    while (m := log.recv_match(type=["MISSION_ITEM_INT", "MISSION_ACK"])) is not None:
        if m.mission_type != mavutil.mavlink.MAV_MISSION_TYPE_FENCE:
            continue
        if m.get_type() == "MISSION_ITEM_INT" and m.target_system == 1:
            vertices.append((m.command, m.x * 1e-7 - HOME[0], m.y * 1e-7 - HOME[1]))
        elif m.get_type() == "MISSION_ACK" and m.get_srcSystem() == 1:
            acked = m.type == mavutil.mavlink.MAV_MISSION_ACCEPTED
    assert acked and len(vertices) == 4, (acked, vertices)
    for cmd, dlat, dlon in vertices:  # degE7 on the wire: 1e-7 deg
        assert cmd == mavutil.mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
        assert abs(abs(dlat) - 1e-4) < 2e-7 and abs(abs(dlon) - 1e-4) < 2e-7, (dlat, dlon)


def _fly(out: Path, px4_build=None) -> dict:
    """Every example, both lanes at once, against one simulator (the embedded autopilot, or PX4 v1.16 SITL with
    ``px4_build``): what each printed and returned (``_run_lane``); the simulator's outputs under ``out/sim``."""
    sim = Simulator(out, px4_build=px4_build)
    results: dict = {}
    try:
        _check_examples(sim, results)
    finally:
        sim.close()
        who = "PX4 v1.16" if px4_build is not None else "embedded"
        print(f"\nMAVSDK examples ({who}):", {k: (v[0], round(v[1], 1)) for k, v in results.items()}, _answers(results))
    return results


@pytest.fixture(scope="module")
def embedded_flight(tmp_path_factory):
    """The examples against the embedded autopilot, started at once in a thread of their own (its output
    directory and the flight's future).  They spend their time waiting on the vehicle (about 5 % of a core
    over 105 s, the mission example's flight the longest), so the PX4 flight, which asks for this fixture
    first, flies beside them instead of after them."""
    from concurrent.futures import ThreadPoolExecutor

    from mission.netns import netns_available

    if not netns_available():
        pytest.skip("needs a network namespace of its own (root and ip): the examples use PX4's fixed ports")
    out = tmp_path_factory.mktemp("mavsdk_embedded")
    with ThreadPoolExecutor(1) as pool:
        yield out, pool.submit(_fly, out)


@pytest.fixture(scope="module")
def px4_flight(embedded_flight, tmp_path_factory):
    """The same examples against PX4 v1.16 SITL on the same simulator (while the embedded flight goes on)."""
    from px4_helpers import require_px4

    from mission.px4_sitl import check_build

    build = check_build(require_px4())
    out = tmp_path_factory.mktemp("mavsdk_px4")
    return out, _fly(out, px4_build=build)


@pytest.mark.sitl
@pytest.mark.px4
def test_mavsdk_examples_against_px4_sitl(embedded_flight, px4_flight):
    """The calls against PX4 v1.16 SITL: the answers PX4 gives (the parameters' values, the mission flown, back at
    home), the same the embedded autopilot must give (the next test)."""
    out, results = px4_flight
    _assert_answers(results, out / "sim" / "truth.npz")


@pytest.mark.sitl
def test_mavsdk_examples_against_the_embedded_autopilot(embedded_flight):
    out, flight = embedded_flight
    results = flight.result(timeout=600)
    _assert_answers(results, out / "sim" / "truth.npz")
    for stats in json.loads((out / "sim" / "sim_stats.json").read_text())["autopilots"]:
        assert stats["handler_errors"] == 0 and stats["geofence_breaches"] == 0
    _assert_fence_arrived(out / "sim" / "telemetry.tlog")


@pytest.mark.sitl
@pytest.mark.px4
def test_half_stick_in_position_mode_is_the_same_speed_on_both(embedded_flight, px4_flight):
    """The manual-control example's half stick forward, 5 s after the switch to Position mode: the embedded
    autopilot flies PX4 v1.16's stick law (``sim_bridge.autopilot.manual``: expo, StickAccelerationXY's drag), so
    both give the speed that law's setpoint reaches by then: 2.09 m/s integrated from PX4's code (2.30 m/s is
    its steady value, 0.2305 of MPC_VEL_MANUAL).  Measured, both at once: PX4 2.13 m/s, the embedded autopilot 2.18 m/s.
    0.3 m/s: the examples' sleeps are on the wall clock, PX4's lockstep is not (at 0.9x real time the stick has
    had 4.5 s: 1.97 m/s), and each velocity loop lags its setpoint by its own 0.1-0.2 s"""
    emb = float(_value(embedded_flight[1].result(timeout=600)["manual_control"][2], "Velocity forward"))
    px4 = float(_value(px4_flight[1]["manual_control"][2], "Velocity forward"))
    assert abs(emb - px4) < 0.3, (emb, px4)


def main() -> int:
    name, url, *args = sys.argv[1:]
    return asyncio.run(EXAMPLES[name](url, *args))


if __name__ == "__main__":
    sys.exit(main())
