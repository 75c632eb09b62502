"""The mission phase (and, airborne, the wait for it): every control period the payload stream, the estimate,
the laws (``agents.uav_law``) and one acceleration setpoint ``a = F / m + g e3`` within the safety limits.

Airborne, the vehicle holds until a few setpoints have streamed, then switches to offboard (PX4's rule); after
a ground start it already flies offboard at the hover formation.  The observers start at ``mission_start_s``
on the stream clock.  The failsafes (``agents.process.failsafe``): a payload stream older than
``stream_timeout_s`` -> hold where it is, in offboard, still carrying its cable's share at the last attitude
seen (``agents.uav_law.loaded_hold``; the winch leader, or a UAV agent that never saw the payload, hands over
to the autopilot's hold), back to the mission once the stream is healthy for ``stream_resume_s``; a follower
that hears a leader's tone stop (``agents.liveness``) holds, loaded, to the end; vehicle link lost or outside
the geofence -> exit.  ``fly`` returns why the mission ended; ``ctx.last_accel`` and ``ctx.vehicle.offboard``
are where a landing takes over."""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, replace

import numpy as np

from agents.limits import force_setpoint
from agents.liveness import LivenessDetector, LivenessPlan, leader_tone, liveness_plan
from agents.process.context import AgentContext, Ticker
from agents.process.failsafe import Action, Failsafe, Stream
from agents.process.options import CPU_PARTS, CPU_SAMPLE_EVERY, take_mission_window
from agents.process.telemetry import OFFBOARD_AFTER_SETPOINTS, position_lost
from agents.uav_law import AgentLaw, hold_accel, loaded_hold
from towline.exit_reason import ExitReason

log = logging.getLogger(__name__)

MONITOR_PERIOD_S = 0.05  # the estimate on the monitoring bus at ~20 Hz
STREAM_RATE_PERIOD_S = 1.0  # the payload stream's arrival rate sampled this often (AgentStats.stream_rates_hz)


@dataclass
class _Mission:
    """The mission's state between ticks."""

    failsafe: Failsafe
    plan: LivenessPlan
    tone_k: int | None  # a leader's pilot tone (its index in the plan), None: no tone
    watch: LivenessDetector | None  # a follower's ear for the leaders' tones
    have_window: bool  # the launcher's mission window is read (or none is expected)
    ready: bool  # the ready file is written (or none is expected)
    started: bool = False  # the observers started (mission_start_s passed)
    start_pos: np.ndarray | None = None  # shared NED, m: the geofence's centre
    hold_sp: tuple[np.ndarray, np.ndarray] | None = None  # a loaded hold: (position shared NED, feed-forward)
    last_meas: object | None = None  # the last measurement of a healthy stream: the stream-loss hold's attitude
    tick: int = 0
    last_mon_s: float = 0.0
    last_rate_s: float = 0.0


def _begin(ctx: AgentContext) -> _Mission:
    """The mission's state; leaders send their pilot tone, followers watch every leader's (issue 7)."""
    plan = liveness_plan(ctx.sc)
    law = ctx.law
    tone_k = plan.leader_rows.index(law.row) if plan.enabled and law.is_leader else None
    watch = ctx.stats.watch = LivenessDetector(plan) if plan.enabled and not law.is_leader else None
    if tone_k is not None:
        ctx.stats.liveness = {"tone_hz": plan.frequencies_hz[tone_k], "tone_force_N": plan.tone_force_N}
    fs = Failsafe(ctx.opts.stream_timeout_s, ctx.opts.stream_resume_s)
    have_window = take_mission_window(ctx.opts)
    # after a ground start the vehicle already flies offboard at the hover formation, and the preflight said ready
    return _Mission(fs, plan, tone_k, watch, have_window, ready=ctx.vehicle.offboard, last_rate_s=time.monotonic())


async def fly(ctx: AgentContext) -> ExitReason:
    """The mission to its end (``mission_end_s``) or the exit a failsafe takes."""
    m = _begin(ctx)
    ticker = Ticker(ctx.dt_s)
    while True:
        ticker.advance()
        reason = await _step(ctx, m)
        if reason is not None:
            return reason
        await ticker.sleep()


async def _step(ctx: AgentContext, m: _Mission) -> ExitReason | None:
    """One control tick; the reason the mission ends, or None."""
    rx, stats = ctx.rx, ctx.stats
    if (took := ctx.pilot_took_over()) is not None:
        return took
    m.tick += 1
    timed = m.tick % CPU_SAMPLE_EVERY == 0
    c0 = time.thread_time() if timed else None
    rx.poll()
    c0 = stats.charge("receive", c0)
    imu, odom = rx.latest_imu, rx.latest_odometry
    if imu is not None:
        ctx.est.update_imu_derivative(imu.time_usec * 1e-6, np.asarray(imu.gyro_rad_s))
    meas = ctx.est.measurement(odom, imu)
    stats.charge("estimate", c0)
    now = time.monotonic()
    tel = ctx.vehicle.telemetry
    pv, origin = tel.pv, tel.origin_m
    if pv is None or origin is None:
        return ctx.end_text(ExitReason.ORIGIN_REJECTED, tel.origin_rejected) if tel.origin_rejected else None
    if position_lost(pv, now):
        return ctx.end(ExitReason.VEHICLE_LINK_LOST)
    pos, vel = origin + pv.position_m, pv.velocity_m_s
    if m.start_pos is None:
        m.start_pos = pos.copy()
    arrival = odom.arrival_s if meas is not None and odom is not None else None
    action = m.failsafe.step(now, arrival, ctx.vehicle.offboard)
    if action is not Action.FLY:
        await _hold(ctx, m, action, pos, vel, now)
        return None
    m.last_meas = meas
    if not _window(ctx, m, meas.t_s):
        return None
    reason = _bounds(ctx, m, meas.t_s, pos, now)
    if reason is not None:
        return reason
    if meas.t_s - ctx.opts.mission_start_s >= 0.0 and not m.started:
        ctx.law.start(meas)
        m.started = True
    _watch_leaders(ctx, m, meas, pos, now)
    if m.failsafe.leader_lost is not None:
        # a leader no longer flies: this follower stops amplifying what it cannot interpret and holds where
        # it is, still carrying its cable's share of the payload's weight (loaded_hold)
        _send_hold(ctx, m, pos, vel)
        if not ctx.vehicle.offboard:  # back from a stream-loss hold: offboard again once setpoints flow
            await ctx.vehicle.start_offboard()
        return None
    e = await _fly_laws(ctx, m, meas, (imu, odom), (pos, vel), now, timed)
    _report(ctx, m, meas.t_s, e, now, timed)
    return None


async def _hold(ctx: AgentContext, m: _Mission, action: Action, pos, vel, now: float) -> None:
    """A tick without a healthy stream (``Action.HOLD`` / ``ENTER_HOLD``): enter the hold, or keep it."""
    fs = m.failsafe
    if fs.stream is not Stream.RESUMING and m.watch is not None:
        m.watch.reset()  # the leaders hold too (their tones stop): judge afresh once flying again
    if action is Action.ENTER_HOLD:
        log.warning("uav %d: payload stream lost: hold", ctx.uav)
        loaded = fs.loaded  # a leader-loss hold needs no stream and goes on
        if not loaded and m.last_meas is not None and isinstance(ctx.law, AgentLaw):
            # a UAV agent in the mission holds where it is with its cable's share of the payload's weight at the
            # last attitude it saw (loaded_hold): PX4's own hold has no feed-forward and, measured, let the
            # payload sink 1.4 m in a 2 s outage (tests/test_faults_run.py)
            m.hold_sp, loaded = loaded_hold(ctx.law, m.last_meas, pos, ctx.mass_kg, ctx.g_m_s2), True
        # the winch leader, or an agent that has seen no pose yet, hands over to the autopilot's hold (else: again
        # next tick)
        if loaded or await ctx.vehicle.stop_offboard():
            ctx.stats.holds.append({"t_wall": now, "reason": "payload stream lost"})
            fs.held(loaded)
    if fs.loaded and ctx.vehicle.offboard:
        _send_hold(ctx, m, pos, vel)


def _send_hold(ctx: AgentContext, m: _Mission, pos, vel) -> None:
    """One tick of the loaded hold ``m.hold_sp``."""
    a = hold_accel(m.hold_sp, pos, vel, ctx.g_m_s2, ctx.max_thrust_accel, ctx.opts.max_tilt_deg)
    ctx.vehicle.send_acceleration(a)
    ctx.last_accel = a
    ctx.stats.setpoints += 1


def _window(ctx: AgentContext, m: _Mission, t_sim_s: float) -> bool:
    """The ready file written once the stream is healthy, and the launcher's mission window read: False while
    it is not there yet."""
    opts = ctx.opts
    if not m.ready and opts.ready_file is not None:
        opts.ready_file.write_text(json.dumps({"t_sim_s": t_sim_s}))
        m.ready = True
    if not m.have_window:
        m.have_window = take_mission_window(opts)
    return m.have_window


def _bounds(ctx: AgentContext, m: _Mission, t_sim_s: float, pos, now: float) -> ExitReason | None:
    """A leader's live reference changes; the mission's end and the geofence (the reason, or None)."""
    opts, stats = ctx.opts, ctx.stats
    if ctx.command is not None:
        for change in ctx.command.poll(t_sim_s):  # activation on the stream clock -> the laws' mission clock
            stats.reference_changes.append(change.as_json())
            ctx.law.reference_changes.append(replace(change, t_activate_s=change.t_activate_s - opts.mission_start_s))
    if opts.mission_end_s is not None and t_sim_s >= opts.mission_end_s:
        lost = m.failsafe.leader_lost
        return ctx.end(ExitReason.MISSION_COMPLETE) if lost is None else ctx.end(ExitReason.LEADER_LOST, f"uav {lost}")
    if math.dist(pos, m.start_pos) > opts.geofence_m:
        log.warning("uav %d: geofence: at %s, started at %s", ctx.uav, pos.round(2), m.start_pos.round(2))
        stats.holds.append({"t_wall": now, "reason": "geofence"})
        return ctx.end(ExitReason.GEOFENCE)
    return None


def _watch_leaders(ctx: AgentContext, m: _Mission, meas, pos, now: float) -> None:
    """A follower in the mission listens for every leader's tone; a tone gone is a leader lost: hold."""
    fs = m.failsafe
    if m.watch is None or not m.started or fs.leader_lost is not None or not ctx.vehicle.offboard:
        return
    m.watch.update(meas.t_s, meas.accel_m_s2)
    k = m.watch.check(meas.t_s)
    if k is None:
        return
    lost = m.plan.leader_rows[k]
    log.warning("uav %d: leader uav %d's tone is gone: hold", ctx.uav, lost)
    ctx.stats.holds.append({"t_wall": now, "reason": "leader lost", "leader_uav": lost})
    m.hold_sp = loaded_hold(ctx.law, meas, pos, ctx.mass_kg, ctx.g_m_s2)
    fs.lose_leader(lost)


async def _fly_laws(ctx: AgentContext, m: _Mission, meas, samples, state, now: float, timed: bool) -> np.ndarray:
    """The laws' setpoint for this tick (none before the mission: the vehicle holds where it is); returns the
    6-vector estimate e for the monitor.  ``samples``: the stream's latest (imu, odometry); ``state``: the UAV's
    (position, velocity) shared NED; ``timed``: a tick whose parts' CPU time is measured."""
    law, stats, uav_pos, uav_vel = ctx.law, ctx.stats, state[0], state[1]
    if not m.started:
        return np.zeros(6)
    if stats.mission_cpu0 is None:
        stats.mission_cpu0 = (now, time.process_time())
        stats.cpu_s = dict.fromkeys(CPU_PARTS, 0.0)
    c0 = time.thread_time() if timed else None
    if law.needs_attitude:
        law.attitude = ctx.vehicle.telemetry.attitude
    F, e = law.force(meas.t_s - ctx.opts.mission_start_s, meas, ctx.dt_s, uav_pos, uav_vel)
    imu, odom = samples
    if m.tone_k is not None:
        # on the stream clock, as the followers hear it: the vehicles' time, whatever the wall's (lockstepped
        # PX4s may run below real time), carried on by the wall clock from the latest sample's arrival so
        # it stays continuous between samples and through a stream outage until the hold takes over
        # (frozen there, the tone was a static 3 N push: the payload moved 4.7 cm, not < 3)
        latest = imu if imu is not None else odom
        F = F + leader_tone(m.plan, m.tone_k, meas.t_s + max(0.0, now - latest.arrival_s), F)
    c0 = stats.charge("laws", c0)
    if F is None:
        return e
    a = force_setpoint(F, ctx.mass_kg, ctx.g_m_s2, ctx.max_thrust_accel, ctx.opts.max_tilt_deg)  # never NaN
    ctx.vehicle.send_acceleration(a)
    if law.actuators is not None:  # the winch leader: torque and tensions, same tick
        ctx.vehicle.send_actuators(*law.actuators)
    ctx.last_accel = a
    stats.setpoints += 1
    stats.setpoint_times.append(time.monotonic())
    stats.latencies_ms.append((time.monotonic() - imu.arrival_s) * 1e3 if imu is not None else 0.0)
    if not ctx.vehicle.offboard and stats.setpoints >= OFFBOARD_AFTER_SETPOINTS:
        await ctx.vehicle.start_offboard()  # PX4's rule: setpoints before the switch
    stats.charge("setpoint", c0)
    return e


def _report(ctx: AgentContext, m: _Mission, t_sim_s: float, e: np.ndarray, now: float, timed: bool) -> None:
    """The estimate on the monitoring bus; the mission's CPU and stream-rate samples."""
    stats = ctx.stats
    if now - m.last_mon_s > MONITOR_PERIOD_S:
        c0 = time.thread_time() if timed else None
        ctx.monitor.send(t_sim_s, e)
        m.last_mon_s = now
        stats.charge("monitor", c0)
    if m.started and timed:
        stats.mission_cpu1 = (time.monotonic(), time.process_time())
    if m.started and now - m.last_rate_s > STREAM_RATE_PERIOD_S:
        stats.stream_rates_hz.append(ctx.rx.rates_hz(now).get("HIGHRES_IMU", 0.0))
        m.last_rate_s = now
