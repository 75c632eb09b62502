"""The ground start (``scenario.start = "ground"``): preflight checks, arming in offboard, and the lift of
``agents.liftoff`` flown with position setpoints, up to the mission start.

What a PX4 user does (../shared/reference/px4-mavlink.md): stream setpoints first (here: the vehicle's own
position on the ground, which PX4 answers with idle thrust), switch to offboard, arm, then fly offboard
setpoints -- position with velocity and acceleration fed forward.  No agent talks to another: the lift's times
come from the launcher's ``mission.json`` (``lift_start_s`` on the payload stream's clock) and the scenario.

``fly`` returns None when the lift is complete (the mission starts: the laws take over from the hover formation,
offboard still active), else the reason a check failed (``stats.exit_reason`` says which); the process then
exits cleanly (hold)."""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from agents.liftoff import GROUND_CLEARANCE_M, LiftPlanner, hover_formation, reference_clearance_m
from agents.process.context import AgentContext, Ticker
from agents.process.options import AgentOptions, take_mission_window
from agents.process.telemetry import OFFBOARD_AFTER_SETPOINTS, VehicleTelemetry, position_lost
from towline.exit_reason import ExitReason

if TYPE_CHECKING:
    from agents.payload_stream import PayloadStreamReceiver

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


async def preflight(opts: AgentOptions, rx: PayloadStreamReceiver, tel: VehicleTelemetry, dt_s: float) -> dict | str:
    """Wait for the vehicle and the payload stream, sample the payload at rest; a dict of what was found,
    or the reason a check failed (the exit reason's text: ``"preflight: ..."``)."""
    deadline = time.monotonic() + opts.preflight_timeout_s
    samples: list = []
    ticker = Ticker(dt_s)
    while True:
        rx.poll()
        now = time.monotonic()
        odom = rx.latest_odometry
        if tel.origin_rejected:
            return ExitReason.PREFLIGHT.text(tel.origin_rejected)
        if now > deadline:
            return ExitReason.PREFLIGHT.text(_missing(rx, tel))
        fresh = odom is not None and now - odom.arrival_s < opts.stream_timeout_s
        if tel.located() and fresh:
            if not samples or odom.time_usec != samples[-1].time_usec:
                samples.append(odom)
            if samples[-1].arrival_s - samples[0].arrival_s >= PREFLIGHT_SAMPLE_S:
                break
        await ticker.tick()
    pv = tel.pv
    if not (np.all(np.isfinite(pv.position_m)) and np.all(np.isfinite(pv.velocity_m_s))):
        return ExitReason.PREFLIGHT.text("vehicle local position invalid")
    if tel.armed:
        return ExitReason.PREFLIGHT.text("vehicle already armed (a ground start begins disarmed)")
    if tel.in_air:
        return ExitReason.PREFLIGHT.text("vehicle in the air (a ground start begins landed)")
    found = _payload_at_rest(samples)
    if isinstance(found, str):
        return ExitReason.PREFLIGHT.text(found)
    found.update(start_m=tel.origin_m + pv.position_m, stream_rejected=rx.rejected)
    return found


def _missing(rx: PayloadStreamReceiver, tel: VehicleTelemetry) -> str:
    """What the preflight did not get in its time."""
    if not tel.located():
        return "vehicle has no local position (no LOCAL_POSITION_NED/GPS_GLOBAL_ORIGIN)"
    if rx.latest_odometry is None:
        bad = rx.rejected
        if bad:
            return f"payload stream wrongly signed ({bad} packets rejected, none genuine)"
        return "no payload stream"
    return "payload stream stalled"


def _payload_at_rest(samples: list) -> dict | str:
    """The payload's pose on the ground from its stream ``samples``, or why it is not at rest there."""
    pos = np.array([o.position_m for o in samples])
    speed = max(float(np.linalg.norm(o.velocity_body_m_s)) for o in samples)
    rate = max(float(np.linalg.norm(o.omega_rad_s)) for o in samples)
    tilt = max(math.degrees(math.acos(min(1.0, max(-1.0, float(o.R[2, 2]))))) for o in samples)
    ground = pos.mean(axis=0)
    if speed > AT_REST_SPEED_M_S or rate > AT_REST_RATE_RAD_S:
        return f"payload not at rest ({speed:.2f} m/s, {rate:.2f} rad/s)"
    if tilt > AT_REST_TILT_DEG:
        return f"payload not lying level ({tilt:.0f} deg tilt)"
    if abs(ground[2]) > ON_GROUND_M:
        return f"payload not on the ground ({-ground[2]:.2f} m above the origin's altitude)"
    R = samples[-1].R
    return {"payload_ground_m": ground, "payload_yaw_rad": math.atan2(R[1, 0], R[0, 0])}


def _lift_start_known(opts: AgentOptions) -> bool:
    """The lift's start, from ``opts`` or (once the launcher wrote it) ``opts.mission_file``."""
    return opts.lift_start_s is not None or (take_mission_window(opts) and opts.lift_start_s is not None)


@dataclass
class _Lift:
    """The lift being flown: its plan and what its end is judged by."""

    plan: LiftPlanner
    formation: object  # agents.liftoff.HoverFormation
    payload_ground_m: np.ndarray
    origin_m: np.ndarray  # shared NED of the vehicle's LOCAL_NED origin (as the mission converts)
    yaw_deg: float
    cables_m: list
    heights_m: list


async def fly(ctx: AgentContext) -> ExitReason | None:
    """Preflight, arm, lift; None once the payload hangs at the hover formation (the mission follows)."""
    found = await preflight(ctx.opts, ctx.rx, ctx.vehicle.telemetry, ctx.dt_s)
    if isinstance(found, str):
        return ctx.fail_text(ExitReason.PREFLIGHT, found)
    lift = _plan(ctx, found)
    if isinstance(lift, ExitReason):
        return lift
    reason = await _fly_lift(ctx, lift)
    if reason is not None:
        return reason
    return _judge_lift(ctx, lift)


def _plan(ctx: AgentContext, found: dict) -> _Lift | ExitReason:
    """The lift from where the payload lies (``preflight``'s ``found``), reported in ``stats.ground``."""
    sc, uav, law = ctx.sc, ctx.uav, ctx.law
    formation = hover_formation(sc, found["payload_ground_m"], found["payload_yaw_rad"])
    try:
        plan = LiftPlanner(sc, uav, found["start_m"], formation)
    except ValueError as e:  # the scenario does not describe what stands there
        return ctx.fail(ExitReason.PREFLIGHT, f"scenario inconsistent: {e}")
    clearance = reference_clearance_m(sc)
    if law.is_leader and clearance < GROUND_CLEARANCE_M:  # followers do not know the reference
        hover = sc.scenario.start_altitude_m
        return ctx.fail(ExitReason.PREFLIGHT, f"scenario inconsistent: the reference takes the payload's rim to "
                                              f"{clearance:.2f} m above the ground (hover at {hover:g} m); "
                                              f"raise scenario.start_altitude_m")  # fmt: skip
    law.ref_origin_m = formation.hover_position_m.copy()  # references: relative to the lift-off hover pose
    ctx.stats.ground = {
        "payload_ground_m": found["payload_ground_m"].tolist(),
        "payload_yaw_deg": math.degrees(found["payload_yaw_rad"]), "start_m": found["start_m"].tolist(),
        "hover_position_m": formation.hover_position_m.tolist(),
        "lift_duration_s": plan.duration_s, "armed": False,
    }  # fmt: skip
    log.info("uav %d: preflight passed; payload on the ground at %s", uav, found["payload_ground_m"].round(2))
    if ctx.opts.ready_file is not None:
        ctx.opts.ready_file.write_text(json.dumps({"preflight": "passed"}))
    tel = ctx.vehicle.telemetry
    yaw_deg = float(tel.heading_deg) if tel.heading_deg is not None else math.nan  # keep the heading it stands with
    if not math.isfinite(yaw_deg):
        log.warning("uav %d: no heading from the vehicle: the lift holds north", uav)
        yaw_deg = 0.0
    return _Lift(plan, formation, found["payload_ground_m"], tel.origin_m.copy(), yaw_deg, [], [])


async def _fly_lift(ctx: AgentContext, lift: _Lift) -> ExitReason | None:
    """The setpoints from ``ARM_LEAD_S`` before the lift's start to its end; offboard and arming once they
    stream.  None when the plan's end is reached."""
    opts, rx, vehicle, stats, uav = ctx.opts, ctx.rx, ctx.vehicle, ctx.stats, ctx.uav
    ticker = Ticker(ctx.dt_s)
    stream_from, phase, last_usec = None, None, None
    while True:
        if (took := ctx.pilot_took_over()) is not None:
            return took
        rx.poll()
        odom, pv = rx.latest_odometry, vehicle.telemetry.pv
        now = time.monotonic()
        if position_lost(pv, now):
            return ctx.fail(ExitReason.VEHICLE_LINK_LOST)
        if not _lift_start_known(opts) or odom is None:
            await ticker.tick()
            continue
        if stream_from is not None and now - odom.arrival_s > LIFT_STREAM_LOSS_S:
            return ctx.fail(ExitReason.PAYLOAD_STREAM_LOST, f"for {LIFT_STREAM_LOSS_S:g} s during the lift: hold", " ")
        imu = rx.latest_imu  # the stream clock at its finest (HIGHRES_IMU, 250 Hz)
        t_us = max(odom.time_usec, imu.time_usec) if imu is not None else odom.time_usec
        t = t_us * 1e-6 - opts.lift_start_s  # from the lift start
        if t < -ARM_LEAD_S:
            await ticker.tick()
            continue
        sp = lift.plan.setpoint(max(t, 0.0))
        vehicle.send_position_velocity_acceleration(sp.position_m - lift.origin_m, sp.velocity_m_s, sp.accel_m_s2,
                                                    lift.yaw_deg)  # fmt: skip
        stats.setpoints += 1
        if stream_from is None:
            stream_from = stats.setpoints
        elif not stats.ground["armed"] and stats.setpoints - stream_from >= OFFBOARD_AFTER_SETPOINTS:
            try:  # PX4: the stream runs before the switch
                await vehicle.start_offboard_and_arm()
            except Exception as e:  # noqa: BLE001 - MAVSDK's OffboardError / ActionError carry the reason
                return ctx.fail(ExitReason.ARMING_REFUSED, str(e))
            stats.ground.update(armed=True, armed_at_s=odom.time_usec * 1e-6)
            log.info("uav %d: offboard and armed at t = %.2f s", uav, odom.time_usec * 1e-6)
        if stats.ground["armed"] and t >= 0.0 and sp.phase != phase:
            phase = sp.phase
            log.info("uav %d: lift phase %s at t = %.2f s", uav, phase, odom.time_usec * 1e-6)
        if t >= lift.plan.duration_s - CHECK_WINDOW_S and odom.time_usec != last_usec:
            last_usec = odom.time_usec
            attach = odom.position_m + odom.R @ ctx.law.ca.model.attachment_m[uav]
            lift.cables_m.append(float(np.linalg.norm(vehicle.telemetry.origin_m + pv.position_m - attach)))
            lift.heights_m.append(lift.payload_ground_m[2] - odom.position_m[2])
        if t >= lift.plan.duration_s:
            return None
        await ticker.tick()


def _judge_lift(ctx: AgentContext, lift: _Lift) -> ExitReason | None:
    """The lift is complete: airborne, this cable taut, the payload near the hover pose (None), or why not."""
    if not ctx.stats.ground["armed"]:
        return ctx.fail(ExitReason.ARMING, "the lift started before the vehicle was armed")
    if not lift.cables_m:
        return ctx.fail(ExitReason.LIFT_FAILED, "no payload stream at the end of the lift")
    odom = ctx.rx.latest_odometry
    cable, height = float(np.mean(lift.cables_m)), float(np.mean(lift.heights_m))
    ctx.stats.ground.update({
        "lift_end_payload_m": odom.position_m.tolist(), "lift_end_cable_m": cable, "lift_end_height_m": height,
        "lift_end_error_m": float(np.linalg.norm(odom.position_m - lift.formation.hover_position_m)),
    })  # fmt: skip
    if height < LIFT_ALTITUDE_TOLERANCE * ctx.sc.scenario.start_altitude_m:
        return ctx.fail(ExitReason.LIFT_FAILED, f"the payload is {height:.2f} m above the ground")
    length = lift.formation.cable_length_m
    if cable < TAUT_FRACTION * length:
        return ctx.fail(ExitReason.LIFT_FAILED, f"cable slack ({cable:.2f} m of {length:g} m)")
    log.info("uav %d: lift complete: payload %.2f m up, cable %.3f m; mission", ctx.uav, height, cable)
    return None
