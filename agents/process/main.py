"""The agent process's entry (``towline agent``): build its context, connect the vehicle, fly the phases
(ground start, mission, landing), write the statistics."""

from __future__ import annotations

import asyncio
import gc
import json
import signal
from dataclasses import replace

from agents.estimation import PayloadEstimator
from agents.payload_stream import PayloadStreamReceiver
from agents.process import ground, landing, mission
from agents.process.context import AgentContext, MonitorTx
from agents.process.options import AgentOptions, AgentStats
from agents.process.params import check_params
from agents.process.vehicle import VehicleLink, connect
from agents.uav_law import AgentLaw, WinchAgentLaw
from towline.exit_reason import ExitReason
from towline.faults import FaultInjector, stream_seed
from towline.scenario import Scenario
from towline.wiring import vehicle_port, vehicle_sysid


def _fault(opts: AgentOptions, sc: Scenario) -> FaultInjector | None:
    """This agent's own fault layer (issue 7), seeded from the scenario seed and its UAV index."""
    f = opts.payload_fault
    return FaultInjector(f, stream_seed(f, sc.scenario.seed, opts.uav)) if f is not None and f.active else None


def _is_winch(sc: Scenario, opts: AgentOptions) -> bool:
    return sc.agents.leader_kind == "winch" and opts.uav == 0


def _resolve_limits(sc: Scenario, opts: AgentOptions) -> AgentOptions:
    """The limits the mission and the landing fly with: the options', else the scenario's vehicle; the winch
    leader, a fully actuated body, has its force not tilted (limit only its norm), up to the body's limit."""
    if _is_winch(sc, opts):
        from towline.winch_link import BODY_MAX_FORCE_N

        return replace(opts, max_thrust_N=opts.max_thrust_N or BODY_MAX_FORCE_N, max_tilt_deg=89.9)
    v = sc.vehicles
    return replace(opts, max_thrust_N=v.max_thrust_N if opts.max_thrust_N is None else opts.max_thrust_N,
                   max_tilt_deg=v.max_tilt_deg if opts.max_tilt_deg is None else opts.max_tilt_deg)  # fmt: skip


def _law(sc: Scenario, opts: AgentOptions) -> AgentLaw | WinchAgentLaw:
    """This UAV's laws, compiled before anything flies; with the winch leader as vehicle 0 the followers'
    cable rows start at 0 with vehicle 1."""
    row = opts.uav - 1 if sc.agents.leader_kind == "winch" else opts.uav
    law = WinchAgentLaw(sc) if _is_winch(sc, opts) else AgentLaw(sc, row)
    law.warm_up()
    return law


async def _fly(ctx: AgentContext) -> ExitReason:
    """The preflight's parameter check, then the phases in turn: a failed ground start has said why in
    exit_reason (hold and exit); a mission that completes lands if the scenario says so."""
    ctx.stats.preflight, refused = await check_params(ctx.vehicle, ctx.opts.required_params or {}, ctx.opts.params)
    if refused is not None:
        return ctx.fail(ExitReason.PREFLIGHT, refused)
    if ctx.sc.scenario.start == "ground":
        failed = await ground.fly(ctx)
        if failed is not None:
            return failed
    reason = await mission.fly(ctx)
    if ctx.sc.scenario.finish == "land" and reason is ExitReason.MISSION_COMPLETE:
        reason = await landing.fly(ctx)
    return reason


async def _fly_connected(sc: Scenario, opts: AgentOptions, parts: dict, vehicle: VehicleLink) -> None:
    """With the vehicle connected: its local origin looked up alongside, the phases flown."""
    ctx = AgentContext(sc, opts, vehicle=vehicle, **parts)
    geo_origin = (sc.scenario.origin_lat_deg, sc.scenario.origin_lon_deg, sc.scenario.origin_alt_m)  # shared NED

    async def origin() -> None:
        ctx.stats.origin = await vehicle.read_local_origin(geo_origin, opts.local_origin_m)

    origin_task = asyncio.ensure_future(origin())
    try:
        await _fly(ctx)
    finally:
        origin_task.cancel()


async def run_agent(sc: Scenario, opts: AgentOptions) -> dict:
    """One agent from start to exit; returns its statistics (also written to ``opts.stats_path``).  SIGTERM or
    SIGINT stop it cleanly: hold, statistics, exit."""
    task = asyncio.current_task()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, task.cancel)
    if not opts.key:
        raise ValueError("an agent needs the payload stream's key (--key)")
    opts = _resolve_limits(sc, opts)
    law = _law(sc, opts)
    stats = AgentStats()
    rx = PayloadStreamReceiver(opts.key, port=opts.stream_port, bind_addr=opts.stream_bind, fault=_fault(opts, sc))
    est = PayloadEstimator(gravity_m_s2=sc.payload.gravity_m_s2)
    est.warm_up()
    # what start-up loaded (numpy, MAVSDK, pymavlink, numba's kernels: ~130,000 objects) leaves the cyclic
    # collector's view: a full collection mid-mission would walk it all (~85 ms, eight ticks, measured here)
    gc.freeze()
    mon = MonitorTx(vehicle_sysid(opts.uav), opts.monitor_dest)
    cmd = None
    if law.is_leader and opts.command_key is not None:  # followers never bind the command port
        from agents.command_link import CommandReceiver

        cmd = CommandReceiver(
            opts.command_key, vehicle_sysid(opts.uav), opts.command_port, opts.geofence_m, bind_addr=opts.command_bind
        )
    parts = dict(law=law, rx=rx, est=est, monitor=mon, stats=stats, dt_s=1.0 / sc.sitl.control_rate_hz, command=cmd)
    url = opts.vehicle_url or f"udpin://0.0.0.0:{vehicle_port(opts.uav)}"
    try:
        async with connect(opts.uav, url, opts.connect_timeout_s, keep_attitude=_is_winch(sc, opts)) as vehicle:
            await _fly_connected(sc, opts, parts, vehicle)
    except TimeoutError:
        stats.exit_reason = ExitReason.NO_AUTOPILOT.text()
    except asyncio.CancelledError:  # SIGTERM/SIGINT (the launcher's teardown): the statistics still get written
        stats.exit_reason = stats.exit_reason or ExitReason.TERMINATED.text()
    finally:
        if cmd is not None:
            stats.command_link = dict(cmd.counters)
            cmd.close()
        summary = stats.summary(dict(rx.counters))
        rx.close()
        mon.close()
        if opts.stats_path is not None:
            opts.stats_path.write_text(json.dumps(summary, indent=2) + "\n")
    return summary
