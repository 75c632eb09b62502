"""The agent's landing (``scenario.finish = "land"``): after the mission, the landing of ``agents.liftoff``
(``LandingPlanner``: level, descend with the payload until it rests on the ground, release the tension, slack
the cable, move out beside the payload, land), then the autopilot's own land detector and auto-disarm.

No agent talks to another: every agent times the landing from the mission end (``mission_end_s`` of the
launcher's ``mission.json``, on the payload stream's clock) and plans it from the first payload-stream sample
at or after that instant -- the same datagram every agent receives -- so the formation, the descent's height
and the phase times are the same for all, followers included.

How it is flown: acceleration setpoints, as the mission's (``a = a_ff + k_p (p_sp - p) + k_d (v_sp - v)``
from the plan's position, velocity and feed-forward, through the mission's safety limits), not the
autopilot's position loop.  A PX4 position loop that was last used before the mission (an airborne start's
hold, a ground start's lift) kept its velocity integrator through the acceleration-only mission (PX4 freezes
it while the velocity setpoint is NaN): switched back to position setpoints it would add that stale load to
the plan's feed-forward.  At the plan's end every vehicle stands on its landing spot; it then keeps coming
down at ``TOUCHDOWN_SPEED_M_S`` and, standing, eases its thrust down towards idle: PX4's land detector
reads that as landed (``LNDMC_TRIG_TIME``), and PX4 disarms by itself ``COM_DISARM_LAND`` later;
if it has not after ``DISARM_WAIT_S`` on the ground, the agent disarms it (MAVSDK ``ActionAsync.disarm``,
accepted once landed).

``land`` returns True once the vehicle is disarmed on the ground (``stats.exit_reason`` 'landed'), False after
a failure (the payload stream lost for ``LIFT_STREAM_LOSS_S`` during the landing, the vehicle link lost, the
vehicle out of offboard on its own (a failsafe) or disarmed in the air, not landed and disarmed within
``LANDING_TIMEOUT_S`` of the plan's end) with ``exit_reason`` saying which; the caller then hands the vehicle
to hold."""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from agents.ground import LIFT_STREAM_LOSS_S, _fail, _tick
from agents.liftoff import LandingPlanner, hover_formation, landing_height_m

log = logging.getLogger(__name__)

# the tracking of the plan (per kg of vehicle): 4 rad/s, critically damped for the vehicle alone; with a third of
# the 10 kg payload on its cable ~1.9 rad/s, damping ~0.5.  Soft next to the cables (2e4 N/m: the cables carry
# the feed-forward, the vehicle's error only trims it), and slow enough for 50 Hz LOCAL_POSITION_NED and tens of
# ms of latency (~18 deg of phase at 8 rad/s).  PX4's default position loops (MPC_XY_P 0.95 x MPC_XY_VEL_P_ACC
# 1.8, the lift's) are ~4x softer: flown with them (4 / 3 here) the payload hung 10-20 cm off the plan and
# touched the ground a second early at 0.5 m/s.
LAND_KP_S2 = 16.0
LAND_KD_S = 8.0
# after the plan: come down at this speed until standing (a vehicle still above its spot touches at it); standing
# (within STANDING_M of the spot's height, slower than 0.1 m/s), the thrust asked for ramps down over IDLE_RAMP_S
# to the least limit_accel allows (10 % of g): PX4's land detector wants the thrust near MPC_THR_MIN ("maybe
# landed" needs it below MPC_THR_MIN + 0.3 (MPC_THR_HOVER - MPC_THR_MIN)), not merely below the weight
TOUCHDOWN_SPEED_M_S = 0.3
STANDING_M = 0.15  # the spot is the attachment points' plane; a JSBSim quad's origin rests 5 cm above the ground
IDLE_RAMP_S = 1.0
DISARM_WAIT_S = 5.0  # PX4: LNDMC_TRIG_TIME (1 s) + COM_DISARM_LAND (2 s) after touchdown, plus margin
LANDING_TIMEOUT_S = 10.0  # from the plan's end: landed and disarmed by then, or the landing failed


def ground_z_m(stats) -> float:
    """The resting payload's height on the shared NED axis: where a ground start found it lying, else the
    shared origin's altitude (the simulated ground: the server lays the payload's CoG plane on z = 0)."""
    g = stats.ground
    return float(g["payload_ground_m"][2]) if g else 0.0


async def land(sc, opts, rx, own, off, action, stats, dt, last_accel, in_offboard: bool) -> bool:
    from mavsdk.asyncio.plugins.offboard import AccelerationNed

    from agents.agent import OFFBOARD_AFTER_SETPOINTS, _switch, limit_accel, track_accel

    uav, g, m = opts.uav, sc.payload.gravity_m_s2, sc.vehicles.mass_kg
    max_thrust, max_tilt = opts.max_thrust_N, opts.max_tilt_deg  # resolved by run_agent
    end_s = opts.mission_end_s
    a = np.asarray(last_accel, dtype=float) if last_accel is not None else None  # None: no mission setpoint
    offboard = in_offboard
    offboard_since = time.monotonic() if offboard else None
    sent = 0

    def left_offboard() -> str | None:
        """The vehicle's mode if it left offboard on its own (a failsafe: PX4's offboard loss -> Hold) while the
        agent flies it offboard: the landing is then not the agent's to fly (a second of grace after a switch)."""
        mode = own.get("flight_mode")
        name = getattr(mode, "name", None)
        if not offboard or name in (None, "OFFBOARD", "UNKNOWN") or time.monotonic() - offboard_since < 1.0:
            return None
        return name

    def send(acc) -> None:
        nonlocal sent
        off._plugin.set_acceleration_ned(AccelerationNed(float(acc[0]), float(acc[1]), float(acc[2])))
        stats.setpoints += 1
        sent += 1

    # the plan's data: the first payload sample at or after the mission end (the mission's last setpoint held)
    next_tick = time.monotonic()
    deadline = next_tick + LIFT_STREAM_LOSS_S
    while True:
        rx.poll()
        odom, pv = rx.latest_odometry, own["pv"]
        if pv is None or time.monotonic() - pv[2] > 2.0:
            return _fail(stats, uav, "vehicle link lost")
        if odom is not None and odom.time_usec * 1e-6 >= end_s:
            break
        if time.monotonic() > deadline:
            return _fail(stats, uav, f"landing: no payload stream {LIFT_STREAM_LOSS_S:g} s after the mission end: hold")
        if a is not None:
            send(a)
        next_tick = await _tick(next_tick, dt)
    if (mode := left_offboard()) is not None:
        return _fail(stats, uav, f"landing: the vehicle left offboard for {mode} (failsafe?) before the landing")
    ground_z = ground_z_m(stats)
    R = odom.R
    height = ground_z - float(odom.position_m[2])
    descent = landing_height_m(height)
    formation = hover_formation(sc, (float(odom.position_m[0]), float(odom.position_m[1]), ground_z),
                                math.atan2(R[1, 0], R[0, 0]))  # fmt: skip
    origin = own["origin"].copy()  # shared NED of the vehicle's LOCAL_NED origin
    plan = LandingPlanner(sc, uav, origin + pv[0], formation, descent, a)
    stats.landing = {
        "landing_start_s": end_s, "plan_sample_s": odom.time_usec * 1e-6,
        "payload_start_m": odom.position_m.tolist(), "payload_height_m": height, "descent_height_m": descent,
        "phase_times_s": {k: [end_s + t0, end_s + t1] for k, (t0, t1) in plan.times.items()},
        "spot_m": plan.spot_m.tolist(), "landed_at_s": None, "disarmed_at_s": None, "disarmed_by": None,
    }  # fmt: skip
    log.info("uav %d: landing: payload %.2f m up, descent %.1f m, on the ground at t = %.2f s",
             uav, height, descent, end_s + plan.duration_s)  # fmt: skip
    phase, t_stream = None, odom.time_usec * 1e-6
    disarm_sent = False
    on_spot_wall = landed_wall = standing_wall = None  # wall clock: the stream may stop once the payload is down
    while True:
        rx.poll()
        odom, imu, pv = rx.latest_odometry, rx.latest_imu, own["pv"]
        now = time.monotonic()
        if pv is None or now - pv[2] > 2.0:
            return _fail(stats, uav, "vehicle link lost")
        # the plan runs on the stream's clock: while the stream is silent it pauses (the last setpoint tracked)
        t_us = max(odom.time_usec, imu.time_usec) if imu is not None else odom.time_usec
        t_stream = max(t_stream, t_us * 1e-6)
        t = t_stream - end_s
        flying = t < plan.duration_s
        if flying and now - odom.arrival_s > LIFT_STREAM_LOSS_S:
            return _fail(stats, uav, f"landing: payload stream lost for {LIFT_STREAM_LOSS_S:g} s: hold")
        if own.get("armed") is False and flying:
            return _fail(stats, uav, f"landing: vehicle disarmed in the air ({phase} phase)")
        if own.get("armed") is False:
            stats.landing["disarmed_at_s"] = t_stream
            stats.landing["disarmed_by"] = stats.landing["disarmed_by"] or "autopilot"
            stats.exit_reason = "landed"
            log.info("uav %d: landed and disarmed at t = %.2f s", uav, t_stream)
            return True
        if (mode := left_offboard()) is not None:
            return _fail(stats, uav, f"landing: the vehicle left offboard for {mode} (failsafe?) in the {phase} phase")
        pos, vel = origin + pv[0], pv[1]
        if flying:
            sp = plan.setpoint(t)
            if sp.phase != phase:
                phase = sp.phase
                log.info("uav %d: landing phase %s at t = %.2f s", uav, phase, t_stream)
            a = track_accel(sp.accel_m_s2, sp.position_m, sp.velocity_m_s, pos, vel, LAND_KP_S2, LAND_KD_S)
            a = limit_accel(a, g, max_thrust / m, max_tilt)
        else:
            a = track_accel(np.zeros(3), plan.spot_m, np.zeros(3), pos, vel, LAND_KP_S2, LAND_KD_S)  # over the spot ...
            a[2] = LAND_KD_S * (TOUCHDOWN_SPEED_M_S - vel[2])  # ... coming down (or pressing down) at the speed
            standing = abs(pos[2] - plan.spot_m[2]) < STANDING_M and abs(vel[2]) < 0.1
            standing_wall = (standing_wall or now) if standing else None
            if standing_wall is not None:  # on the ground: ease the thrust down towards idle
                u = min(1.0, (now - standing_wall) / IDLE_RAMP_S)
                a[:2] *= 1.0 - u
                a[2] += u * (g - a[2])
            a = limit_accel(a, g, max_thrust / m, max_tilt)
            on_spot_wall = on_spot_wall or now
            if own.get("in_air") is False and landed_wall is None:
                stats.landing["landed_at_s"] = t_stream
                landed_wall = now
            if landed_wall is not None and now - landed_wall > DISARM_WAIT_S and not disarm_sent:
                disarm_sent = True  # PX4 has not disarmed by itself: the agent does (accepted once landed)
                log.warning("uav %d: still armed %.0f s after landing: disarm", uav, DISARM_WAIT_S)
                try:
                    await action.disarm()
                    stats.landing["disarmed_by"] = "command"
                except Exception as e:  # noqa: BLE001 - MAVSDK's ActionError carries the reason
                    return _fail(stats, uav, f"landing: disarm refused: {e}")
            if now - on_spot_wall > LANDING_TIMEOUT_S:
                what = "disarmed" if landed_wall is not None else "landed"
                return _fail(stats, uav, f"landing failed: not {what} {LANDING_TIMEOUT_S:g} s after the plan's end")
        if np.all(np.isfinite(a)):
            send(a)
        if not offboard and sent >= OFFBOARD_AFTER_SETPOINTS:  # the mission ended in hold (stream lost)
            offboard = await _switch(off.start, "start", uav)
            offboard_since = time.monotonic()
        next_tick = await _tick(next_tick, dt)
