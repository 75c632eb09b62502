"""The agent's ground start (``scenario.start = "ground"``): preflight checks, arming in offboard, and the
lift of ``agents.liftoff`` flown with position setpoints, up to the mission start.

What a PX4 user does (../shared/reference/px4-mavlink.md): stream setpoints first (here: the vehicle's own
position on the ground, which PX4 answers with idle thrust), switch to offboard, arm (MAVSDK
``ActionAsync.arm``), then fly offboard setpoints -- position with velocity and acceleration fed forward
(``set_position_velocity_acceleration_ned``).  No agent talks to another: the lift's times come from the
launcher's ``mission.json`` (``lift_start_s`` on the payload stream's clock) and the scenario.

``ground_start`` returns True when the lift is complete (the mission starts: the laws take over from the
hover formation, offboard still active), False after a failed check, with ``stats.exit_reason`` saying
which; the caller then exits cleanly (hold)."""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time

import numpy as np

from agents.liftoff import GROUND_CLEARANCE_M, LiftPlanner, hover_formation, reference_clearance_m

log = logging.getLogger(__name__)

PREFLIGHT_SAMPLE_S = 1.0  # wall seconds of payload stream averaged for its pose on the ground
ARM_LEAD_S = 2.0  # setpoints stream and the vehicle arms this long before the lift starts
AT_REST_SPEED_M_S = 0.2  # the payload "at rest": speed, body rate, tilt, height above the ground (the
AT_REST_RATE_RAD_S = 0.2  # scenario origin's altitude) below these (2 cm RTK-grade pose noise and a
AT_REST_TILT_DEG = 10.0  # payload lying on uneven ground stay well inside)
ON_GROUND_M = 0.3
LIFT_ALTITUDE_TOLERANCE = 0.5  # lift complete: the payload above this fraction of the hover altitude
TAUT_FRACTION = 0.95  # ... and this vehicle's cable longer than this fraction of its length (the approach
# ends at 0.9: slack); both averaged over the settle phase's last CHECK_WINDOW_S (one sample of the stream's
# pose is off by centimetres: 2 cm of position noise, and the attitude's across the 1.6 m lever to the rim)
CHECK_WINDOW_S = 1.0
# the lift runs on the stream's clock: while the stream is silent its plan pauses (the vehicle holds its last
# setpoint; every agent's clock stops alike), and after this long the agent gives up (hold, exit)
LIFT_STREAM_LOSS_S = 5.0


def _fail(stats, uav: int, reason: str) -> bool:
    log.error("uav %d: %s", uav, reason)
    stats.exit_reason = reason
    return False


async def _tick(next_tick: float, dt: float) -> float:
    next_tick += dt
    if time.monotonic() - next_tick > dt:  # running late: skip ticks instead of bursting
        next_tick = time.monotonic()
    await asyncio.sleep(max(0.0, next_tick - time.monotonic()))
    return next_tick


async def _preflight(opts, rx, own, dt) -> dict | str:
    """Wait for the vehicle and the payload stream, sample the payload at rest; a dict of what was found,
    or the reason a check failed."""
    deadline = time.monotonic() + opts.preflight_timeout_s
    samples: list = []
    next_tick = time.monotonic()
    while True:
        rx.poll()
        now = time.monotonic()
        odom = rx.latest_odometry
        pv = own["pv"]
        if own.get("origin_rejected"):
            return f"preflight: {own['origin_rejected']}"
        if now > deadline:
            if pv is None or own["origin"] is None:
                return "preflight: vehicle has no local position (no LOCAL_POSITION_NED/GPS_GLOBAL_ORIGIN)"
            if odom is None:
                bad = rx.rejected
                if bad:
                    return f"preflight: payload stream wrongly signed ({bad} packets rejected, none genuine)"
                return "preflight: no payload stream"
            return "preflight: payload stream stalled"
        fresh = odom is not None and now - odom.arrival_s < opts.stream_timeout_s
        if pv is not None and own["origin"] is not None and fresh:
            if not samples or odom.time_usec != samples[-1].time_usec:
                samples.append(odom)
            if samples[-1].arrival_s - samples[0].arrival_s >= PREFLIGHT_SAMPLE_S:
                break
        next_tick = await _tick(next_tick, dt)
    p, v = own["pv"][0], own["pv"][1]
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
        return "preflight: vehicle local position invalid"
    if own.get("armed"):
        return "preflight: vehicle already armed (a ground start begins disarmed)"
    if own.get("in_air"):
        return "preflight: vehicle in the air (a ground start begins landed)"
    pos = np.array([o.position_m for o in samples])
    speed = max(float(np.linalg.norm(o.velocity_body_m_s)) for o in samples)
    rate = max(float(np.linalg.norm(o.omega_rad_s)) for o in samples)
    tilt = max(math.degrees(math.acos(min(1.0, max(-1.0, float(o.R[2, 2]))))) for o in samples)
    ground = pos.mean(axis=0)
    if speed > AT_REST_SPEED_M_S or rate > AT_REST_RATE_RAD_S:
        return f"preflight: payload not at rest ({speed:.2f} m/s, {rate:.2f} rad/s)"
    if tilt > AT_REST_TILT_DEG:
        return f"preflight: payload not lying level ({tilt:.0f} deg tilt)"
    if abs(ground[2]) > ON_GROUND_M:
        return f"preflight: payload not on the ground ({-ground[2]:.2f} m above the origin's altitude)"
    R = samples[-1].R
    yaw = math.atan2(R[1, 0], R[0, 0])
    return {"payload_ground_m": ground, "payload_yaw_rad": yaw, "start_m": own["origin"] + p,
            "stream_rejected": rx.rejected}  # fmt: skip


def _read_lift_start(opts) -> bool:
    """The lift's start, from ``opts`` or (once the launcher wrote it) ``opts.mission_file``."""
    from agents.agent import _read_mission

    return opts.lift_start_s is not None or (_read_mission(opts) and opts.lift_start_s is not None)


async def ground_start(sc, opts, law, rx, own, off, action, stats, dt) -> bool:
    from mavsdk.asyncio.plugins.offboard import AccelerationNed, PositionNedYaw, VelocityNedYaw

    uav = opts.uav
    found = await _preflight(opts, rx, own, dt)
    if isinstance(found, str):
        return _fail(stats, uav, found)
    formation = hover_formation(sc, found["payload_ground_m"], found["payload_yaw_rad"])
    try:
        plan = LiftPlanner(sc, uav, found["start_m"], formation)
    except ValueError as e:  # the scenario does not describe what stands there
        return _fail(stats, uav, f"preflight: scenario inconsistent: {e}")
    clearance = reference_clearance_m(sc)
    if law.is_leader and clearance < GROUND_CLEARANCE_M:  # followers do not know the reference
        return _fail(stats, uav, f"preflight: scenario inconsistent: the reference takes the payload's rim to "
                                 f"{clearance:.2f} m above the ground (hover at {sc.scenario.start_altitude_m:g} m); "
                                 f"raise scenario.start_altitude_m")  # fmt: skip
    law.ref_origin_m = formation.hover_position_m.copy()  # references: relative to the lift-off hover pose
    stats.ground = {
        "payload_ground_m": found["payload_ground_m"].tolist(),
        "payload_yaw_deg": math.degrees(found["payload_yaw_rad"]), "start_m": found["start_m"].tolist(),
        "hover_position_m": formation.hover_position_m.tolist(),
        "lift_duration_s": plan.duration_s, "armed": False,
    }  # fmt: skip
    log.info("uav %d: preflight passed; payload on the ground at %s", uav, found["payload_ground_m"].round(2))
    if opts.ready_file is not None:
        opts.ready_file.write_text(json.dumps({"preflight": "passed"}))
    origin = own["origin"].copy()  # shared NED of the vehicle's LOCAL_NED origin (as the mission loop converts)
    heading = own.get("heading_deg")
    yaw_deg = float(heading) if heading is not None else math.nan  # keep the heading it stands with
    if not math.isfinite(yaw_deg):
        log.warning("uav %d: no heading from the vehicle: the lift holds north", uav)
        yaw_deg = 0.0
    next_tick = time.monotonic()
    streaming = offboard = False
    phase = None
    last_usec, cables, heights = None, [], []
    while True:
        rx.poll()
        odom = rx.latest_odometry
        pv = own["pv"]
        now = time.monotonic()
        if pv is None or now - pv[2] > 2.0:
            return _fail(stats, uav, "vehicle link lost")
        if not _read_lift_start(opts) or odom is None:
            next_tick = await _tick(next_tick, dt)
            continue
        if streaming and now - odom.arrival_s > LIFT_STREAM_LOSS_S:
            return _fail(stats, uav, f"payload stream lost for {LIFT_STREAM_LOSS_S:g} s during the lift: hold")
        imu = rx.latest_imu  # the stream clock at its finest (HIGHRES_IMU, 250 Hz)
        t_us = max(odom.time_usec, imu.time_usec) if imu is not None else odom.time_usec
        t = t_us * 1e-6 - opts.lift_start_s  # from the lift start
        if t < -ARM_LEAD_S:
            next_tick = await _tick(next_tick, dt)
            continue
        sp = plan.setpoint(max(t, 0.0))
        p, v, a = sp.position_m - origin, sp.velocity_m_s, sp.accel_m_s2
        off._plugin.set_position_velocity_acceleration_ned(
            PositionNedYaw(float(p[0]), float(p[1]), float(p[2]), yaw_deg),
            VelocityNedYaw(float(v[0]), float(v[1]), float(v[2]), yaw_deg),
            AccelerationNed(float(a[0]), float(a[1]), float(a[2])),
        )
        stats.setpoints += 1
        if not streaming:
            streaming = True
            stream_from = stats.setpoints
        elif not offboard and stats.setpoints - stream_from >= 5:  # PX4: the stream runs before the switch
            try:
                await off.start()
                await action.arm()
            except Exception as e:  # noqa: BLE001 - MAVSDK's OffboardError / ActionError carry the reason
                return _fail(stats, uav, f"arming refused: {e}")
            offboard = True
            stats.ground["armed"] = True
            stats.ground["armed_at_s"] = odom.time_usec * 1e-6
            log.info("uav %d: offboard and armed at t = %.2f s", uav, odom.time_usec * 1e-6)
        if offboard and t >= 0.0 and sp.phase != phase:
            phase = sp.phase
            log.info("uav %d: lift phase %s at t = %.2f s", uav, phase, odom.time_usec * 1e-6)
        if t >= plan.duration_s - CHECK_WINDOW_S and odom.time_usec != last_usec:
            last_usec = odom.time_usec
            attach = odom.position_m + odom.R @ law.ca.model.attachment_m[uav]
            cables.append(float(np.linalg.norm(own["origin"] + pv[0] - attach)))
            heights.append(found["payload_ground_m"][2] - odom.position_m[2])
        if t >= plan.duration_s:
            break
        next_tick = await _tick(next_tick, dt)
    if not offboard:
        return _fail(stats, uav, "arming: the lift started before the vehicle was armed")
    if not cables:
        return _fail(stats, uav, "lift failed: no payload stream at the end of the lift")
    # the lift is complete: airborne, this cable taut, the payload near the hover pose
    cable, height = float(np.mean(cables)), float(np.mean(heights))
    stats.ground.update({
        "lift_end_payload_m": odom.position_m.tolist(), "lift_end_cable_m": cable, "lift_end_height_m": height,
        "lift_end_error_m": float(np.linalg.norm(odom.position_m - formation.hover_position_m)),
    })  # fmt: skip
    if height < LIFT_ALTITUDE_TOLERANCE * sc.scenario.start_altitude_m:
        return _fail(stats, uav, f"lift failed: the payload is {height:.2f} m above the ground")
    if cable < TAUT_FRACTION * formation.cable_length_m:
        return _fail(stats, uav, f"lift failed: cable slack ({cable:.2f} m of {formation.cable_length_m:g} m)")
    log.info("uav %d: lift complete: payload %.2f m up, cable %.3f m; mission", uav, height, cable)
    return True
