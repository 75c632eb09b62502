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
down at ``TOUCHDOWN_SPEED_M_S`` (over the spot, the last ``NEAR_GROUND_M`` only damped sideways) and,
standing, eases its thrust down towards idle: PX4's land detector
reads that as landed (``LNDMC_TRIG_TIME``), and PX4 disarms by itself ``COM_DISARM_LAND`` later;
if it has not after ``DISARM_WAIT_S`` on the ground, the agent disarms it (accepted once landed).

``fly`` returns ``ExitReason.LANDED`` once the vehicle is disarmed on the ground, else the reason of a failure
(the payload stream lost for ``LIFT_STREAM_LOSS_S`` during the landing, the vehicle link lost, the vehicle out
of offboard on its own (a failsafe) or disarmed in the air, not landed and disarmed within
``LANDING_TIMEOUT_S`` of the plan's end), ``exit_reason`` saying which; the process then hands the vehicle to
hold."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from agents.liftoff import LandingPlanner, hover_formation, landing_height_m
from agents.limits import limit_accel, track_accel
from agents.process.context import AgentContext, Ticker
from agents.process.ground import LIFT_STREAM_LOSS_S
from agents.process.options import AgentStats
from agents.process.telemetry import OFFBOARD_AFTER_SETPOINTS, position_lost
from towline.exit_reason import ExitReason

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
# the last NEAR_GROUND_M above the spot: no more chasing the spot sideways, only the horizontal velocity damped
# (the vehicle lands where it is).  On PX4 a vehicle dragged off its plan by its cable touched down 14 cm from its
# spot, and the position loop's 1.6-2.7 m/s^2 sideways then tipped it on the ground to 45 deg for seconds: never
# landed (PX4's land detector wants it level, still and near idle thrust).  As high as the worst gap seen
# between PX4's height estimate and the truth near the ground (a 36 cm excursion of EKF2 after the release)
NEAR_GROUND_M = 0.4
# standing also when told to come down and not coming down for STILL_S that near the ground: PX4's height
# estimate was 5-16 cm off on the ground (above), so the spot's height alone did not always say so
STILL_S = 0.5
IDLE_RAMP_S = 1.0
DISARM_WAIT_S = 5.0  # PX4: LNDMC_TRIG_TIME (1 s) + COM_DISARM_LAND (2 s) after touchdown, plus margin
LANDING_TIMEOUT_S = 10.0  # from the plan's end: landed and disarmed by then, or the landing failed


@dataclass
class _Landing:
    """The landing being flown."""

    plan: LandingPlanner
    origin_m: np.ndarray  # shared NED of the vehicle's LOCAL_NED origin
    t_stream_s: float  # the stream clock, never going back
    phase: str | None = None
    disarm_sent: bool = False
    on_spot_wall_s: float | None = None  # wall clock: the stream may stop once the payload is down
    landed_wall_s: float | None = None
    standing_wall_s: float | None = None
    still_wall_s: float | None = None  # near the ground and not coming down since (wall clock)


class _Setpoints:
    """The landing's acceleration setpoints and its offboard state (the mission may have ended in hold)."""

    def __init__(self, ctx: AgentContext):
        self.ctx = ctx
        self.sent = 0
        self.offboard_since_s = time.monotonic() if ctx.vehicle.offboard else None

    def send(self, a_m_s2: np.ndarray) -> None:
        self.ctx.vehicle.send_acceleration(a_m_s2)
        self.ctx.stats.setpoints += 1
        self.sent += 1

    async def keep_offboard(self) -> None:
        """Offboard again once setpoints flow (the mission ended in hold: stream lost)."""
        if not self.ctx.vehicle.offboard and self.sent >= OFFBOARD_AFTER_SETPOINTS:
            await self.ctx.vehicle.start_offboard()
            self.offboard_since_s = time.monotonic()

    def left_offboard(self) -> str | None:
        """The vehicle's mode if it left offboard on its own (a failsafe: PX4's offboard loss -> Hold) while the
        agent flies it offboard: the landing is then not the agent's to fly (a second of grace after a switch)."""
        name = self.ctx.vehicle.telemetry.flight_mode
        if not self.ctx.vehicle.offboard or name in (None, "OFFBOARD", "UNKNOWN"):
            return None
        return None if time.monotonic() - self.offboard_since_s < 1.0 else name


def ground_z_m(stats: AgentStats) -> float:
    """The resting payload's height on the shared NED axis: where a ground start found it lying, else the
    shared origin's altitude (the simulated ground: the server lays the payload's CoG plane on z = 0)."""
    g = stats.ground
    return float(g["payload_ground_m"][2]) if g else 0.0


async def fly(ctx: AgentContext) -> ExitReason:
    """The landing after the mission's end, from the last mission setpoint (``ctx.last_accel``)."""
    sp = _Setpoints(ctx)
    odom = await _plan_sample(ctx, sp)
    if isinstance(odom, ExitReason):
        return odom
    if (mode := sp.left_offboard()) is not None:
        return ctx.fail(ExitReason.LANDING, f"the vehicle left offboard for {mode} (failsafe?) before the landing")
    ld = _plan(ctx, odom)
    ticker = Ticker(ctx.dt_s)
    while True:
        reason = await _land_tick(ctx, ld, sp)
        if reason is not None:
            return reason
        await ticker.tick()


async def _plan_sample(ctx: AgentContext, sp: _Setpoints):
    """The plan's data: the first payload sample at or after the mission end (the mission's last setpoint held
    meanwhile), or the reason there is none."""
    end_s = ctx.opts.mission_end_s
    a = np.asarray(ctx.last_accel, dtype=float) if ctx.last_accel is not None else None  # None: no mission setpoint
    ticker = Ticker(ctx.dt_s)
    deadline = ticker.next_s + LIFT_STREAM_LOSS_S
    while True:
        if (took := ctx.pilot_took_over()) is not None:
            return took
        ctx.rx.poll()
        odom = ctx.rx.latest_odometry
        if ctx.vehicle.telemetry.link_lost(time.monotonic()):
            return ctx.fail(ExitReason.VEHICLE_LINK_LOST)
        if odom is not None and odom.time_usec * 1e-6 >= end_s:
            return odom
        if time.monotonic() > deadline:
            return ctx.fail(
                ExitReason.LANDING, f"no payload stream {LIFT_STREAM_LOSS_S:g} s after the mission end: hold"
            )
        if a is not None:
            sp.send(a)
        await ticker.tick()


def _plan(ctx: AgentContext, odom) -> _Landing:
    """The landing from the payload sample ``odom`` (the same for every agent), reported in ``stats.landing``."""
    sc, uav, end_s, tel = ctx.sc, ctx.uav, ctx.opts.mission_end_s, ctx.vehicle.telemetry
    ground_z = ground_z_m(ctx.stats)
    R = odom.R
    height = ground_z - float(odom.position_m[2])
    descent = landing_height_m(height)
    formation = hover_formation(sc, (float(odom.position_m[0]), float(odom.position_m[1]), ground_z),
                                math.atan2(R[1, 0], R[0, 0]))  # fmt: skip
    origin = tel.origin_m.copy()
    a = np.asarray(ctx.last_accel, dtype=float) if ctx.last_accel is not None else None
    plan = LandingPlanner(sc, uav, origin + tel.pv.position_m, formation, descent, a)
    ctx.stats.landing = {
        "landing_start_s": end_s, "plan_sample_s": odom.time_usec * 1e-6,
        "payload_start_m": odom.position_m.tolist(), "payload_height_m": height, "descent_height_m": descent,
        "phase_times_s": {k: [end_s + t0, end_s + t1] for k, (t0, t1) in plan.times.items()},
        "spot_m": plan.spot_m.tolist(), "landed_at_s": None, "disarmed_at_s": None, "disarmed_by": None,
    }  # fmt: skip
    log.info("uav %d: landing: payload %.2f m up, descent %.1f m, on the ground at t = %.2f s",
             uav, height, descent, end_s + plan.duration_s)  # fmt: skip
    return _Landing(plan, origin, odom.time_usec * 1e-6)


async def _land_tick(ctx: AgentContext, ld: _Landing, sp: _Setpoints) -> ExitReason | None:
    """One tick of the landing: the plan's setpoint, then the touchdown; the landing's end, or None."""
    rx, tel, landing = ctx.rx, ctx.vehicle.telemetry, ctx.stats.landing
    if (took := ctx.pilot_took_over()) is not None:
        return took
    rx.poll()
    odom, imu, pv = rx.latest_odometry, rx.latest_imu, tel.pv
    now = time.monotonic()
    if position_lost(pv, now):
        return ctx.fail(ExitReason.VEHICLE_LINK_LOST)
    # the plan runs on the stream's clock: while the stream is silent it pauses (the last setpoint tracked)
    t_us = max(odom.time_usec, imu.time_usec) if imu is not None else odom.time_usec
    ld.t_stream_s = max(ld.t_stream_s, t_us * 1e-6)
    t = ld.t_stream_s - ctx.opts.mission_end_s
    flying = t < ld.plan.duration_s
    if flying and now - odom.arrival_s > LIFT_STREAM_LOSS_S:
        return ctx.fail(ExitReason.LANDING, f"payload stream lost for {LIFT_STREAM_LOSS_S:g} s: hold")
    if tel.armed is False and flying:
        return ctx.fail(ExitReason.LANDING, f"vehicle disarmed in the air ({ld.phase} phase)")
    if tel.armed is False:
        landing["disarmed_at_s"] = ld.t_stream_s
        landing["disarmed_by"] = landing["disarmed_by"] or "autopilot"
        log.info("uav %d: landed and disarmed at t = %.2f s", ctx.uav, ld.t_stream_s)
        return ctx.end(ExitReason.LANDED)
    if (mode := sp.left_offboard()) is not None:
        return ctx.fail(ExitReason.LANDING, f"the vehicle left offboard for {mode} (failsafe?) in the {ld.phase} phase")
    pos, vel = ld.origin_m + pv.position_m, pv.velocity_m_s
    if flying:
        a = _plan_accel(ctx, ld, t, pos, vel)
    else:
        a = await _touchdown(ctx, ld, pos, vel, now)
        if isinstance(a, ExitReason):
            return a
    if np.all(np.isfinite(a)):
        sp.send(a)
    await sp.keep_offboard()
    return None


def _plan_accel(ctx: AgentContext, ld: _Landing, t: float, pos, vel) -> np.ndarray:
    """The plan's setpoint at ``t`` from the mission end, tracked by acceleration."""
    s = ld.plan.setpoint(t)
    if s.phase != ld.phase:
        ld.phase = s.phase
        log.info("uav %d: landing phase %s at t = %.2f s", ctx.uav, ld.phase, ld.t_stream_s)
    a = track_accel(s.accel_m_s2, s.position_m, s.velocity_m_s, pos, vel, LAND_KP_S2, LAND_KD_S)
    return limit_accel(a, ctx.g_m_s2, ctx.opts.max_thrust_N / ctx.sc.vehicles.mass_kg, ctx.opts.max_tilt_deg)


async def _touchdown(ctx: AgentContext, ld: _Landing, pos, vel, now: float) -> np.ndarray | ExitReason:
    """After the plan: over the spot, coming down until standing, then the thrust eased towards idle; the
    autopilot's land detector and disarm, or the agent's disarm ``DISARM_WAIT_S`` after landing."""
    g, spot, landing = ctx.g_m_s2, ld.plan.spot_m, ctx.stats.landing
    near = spot[2] - pos[2] < NEAR_GROUND_M
    if near:  # near the ground: the horizontal velocity damped, the spot no longer chased
        a = np.array([-LAND_KD_S * vel[0], -LAND_KD_S * vel[1], 0.0])
    else:  # over the spot ...
        a = track_accel(np.zeros(3), spot, np.zeros(3), pos, vel, LAND_KP_S2, LAND_KD_S)
    a[2] = LAND_KD_S * (TOUCHDOWN_SPEED_M_S - vel[2])  # ... coming down (or pressing down) at the speed
    still = near and abs(vel[2]) < 0.1
    ld.still_wall_s = (ld.still_wall_s or now) if still else None
    standing = (abs(pos[2] - spot[2]) < STANDING_M and abs(vel[2]) < 0.1) or (
        ld.still_wall_s is not None and now - ld.still_wall_s >= STILL_S
    )
    ld.standing_wall_s = (ld.standing_wall_s or now) if standing else None
    if ld.standing_wall_s is not None:  # on the ground: ease the thrust down towards idle
        u = min(1.0, (now - ld.standing_wall_s) / IDLE_RAMP_S)
        a[:2] *= 1.0 - u
        a[2] += u * (g - a[2])
    a = limit_accel(a, g, ctx.opts.max_thrust_N / ctx.sc.vehicles.mass_kg, ctx.opts.max_tilt_deg)
    ld.on_spot_wall_s = ld.on_spot_wall_s or now
    if ctx.vehicle.telemetry.in_air is False and ld.landed_wall_s is None:
        landing["landed_at_s"] = ld.t_stream_s
        ld.landed_wall_s = now
    if ld.landed_wall_s is not None and now - ld.landed_wall_s > DISARM_WAIT_S and not ld.disarm_sent:
        ld.disarm_sent = True  # PX4 has not disarmed by itself: the agent does (accepted once landed)
        log.warning("uav %d: still armed %.0f s after landing: disarm", ctx.uav, DISARM_WAIT_S)
        try:
            await ctx.vehicle.disarm()
            landing["disarmed_by"] = "command"
        except Exception as e:  # noqa: BLE001 - MAVSDK's ActionError carries the reason
            return ctx.fail(ExitReason.LANDING, f"disarm refused: {e}")
    if now - ld.on_spot_wall_s > LANDING_TIMEOUT_S:
        what = "disarmed" if ld.landed_wall_s is not None else "landed"
        return ctx.fail(ExitReason.LANDING_FAILED, f"not {what} {LANDING_TIMEOUT_S:g} s after the plan's end")
    return a
