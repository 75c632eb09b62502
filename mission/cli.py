"""The ``towline`` command line (DESIGN.md, CLI contract).

Errors a user can cause (a bad scenario, key, value or argument) print one line
naming the file, key and what is allowed, and exit with code 2; no traceback.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from pathlib import Path

from mission import cli_args as ca
from mission import cli_summary, payload_node_cli, sweep_cli
from towline import wiring
from towline.jsonfile import OutputWriteError, is_output_error, write_json_atomic
from towline.scenario import ScenarioError

log = logging.getLogger("towline")
PX4_DEFAULTS = ("scenario.start=ground",)  # with --autopilot px4, before the user's --set (which win)


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", metavar="SCENARIO", help="a shipped scenario name or a path to a TOML file")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario field, e.g. --set payload.mass_kg=4 (repeatable)",
    )


def _load(args, extra: list[str] = (), sitl: bool = False):
    from mission.catalog import load_scenario

    return load_scenario(args.scenario, list(args.overrides) + list(extra), sitl)


def _feasibility(sc) -> list[str]:
    """What a real vehicle could not do in a towing scenario: logged for point masses (the
    thesis' setups, DESIGN.md), refused for 6-DoF vehicles."""
    if not sc.towed:
        return []
    from mission.towing_study import feasibility

    issues = feasibility(sc)
    if sc.vehicles.model != "point" and issues:
        raise ScenarioError(sc.source, "vehicles", issues[0])
    for line in issues:
        log.warning("feasibility: %s", line)
    return issues


def cmd_study(args) -> int:
    extra = []
    if args.duration is not None:
        extra.append(f"scenario.duration_s={args.duration}")
    if args.seed is not None:
        extra.append(f"scenario.seed={args.seed}")
    sc = _load(args, extra)
    if sc.free_flight:
        raise ScenarioError(sc.source, "payload.present", "a study needs a payload; fly free_flight with towline sim")
    out = ca.check_out(
        Path(args.out) if args.out else Path("runs") / f"{sc.name}-study-{time.strftime('%Y%m%d-%H%M%S')}"
    )
    issues = _feasibility(sc)
    out.mkdir(parents=True, exist_ok=True)
    from mission.metrics import summarize  # the heavy modules only once every input is known good
    from mission.study import run_study
    from mission.trace import write_trace

    ideal = None
    res = run_study(sc, progress=not args.quiet)
    bench = run_study(sc, alone=True, progress=not args.quiet) if args.benchmark else None
    if sc.towed:
        from mission.towing_study import ideal_wrench_scenario

        ideal = run_study(ideal_wrench_scenario(sc), progress=False)
    summary = summarize(res, bench, ideal)
    if sc.towed:
        summary["feasibility"] = issues
    # the trace first, the summary last: a summary.json says whether its trace.npz is whole (issue 15, class 9)
    refused = None
    try:
        write_trace(out / "trace.npz", res, bench)
    except OutputWriteError as exc:
        refused = exc
        summary["incomplete"] = {"trace.npz": exc.strerror}
    write_json_atomic(out / "summary.json", summary, indent=2)  # refused too: main says so, one line
    if refused is not None:
        print(f"towline: error: {refused}; the summary is in {out / 'summary.json'}", file=sys.stderr)
        return 1
    cli_summary.print_summary(summary, out)
    return 0


def cmd_gains(args) -> int:
    from mission.gains import design, format_design

    sc = _load(args)
    d = design(sc)
    print(json.dumps(d.as_json(), indent=2) if args.json else format_design(d, sc))
    return 0


def cmd_ikp(args) -> int:
    import numpy as np

    from agents.laws.ikp import as_json, default_geometry_6_2_5, format_solution, solve_ikp
    from towline.attitude import axis_angle_to_dcm

    if args.scenario:
        from agents.laws.winch import build_winch_leader

        sc = _load(args)
        law = build_winch_leader(sc)
        geom, dz = law.geometry, law.dz_m if args.dz is None else args.dz
    else:
        geom, dz = default_geometry_6_2_5(args.mass_kg), 1.5 if args.dz is None else args.dz
    if not (dz > 0):
        raise ScenarioError("--dz", "dz", "the payload hangs below the leader: dz must be > 0 m")
    R = axis_angle_to_dcm(np.array(ca.axis(args.axis)), np.radians(args.angle_deg))
    sol = solve_ikp(geom, R, dz)
    print(json.dumps(as_json(sol), indent=2) if args.json else format_solution(sol))
    return 0 if sol.converged else 1


def cmd_keygen(args) -> int:
    from towline.keys import KeyFileError, write_key

    try:
        write_key(args.file, overwrite=args.force)
    except KeyFileError as exc:
        if "already exists" in exc.problem:
            raise KeyFileError(exc.path, "already exists (refusing to overwrite a key; --force does)") from None
        raise
    print(f"wrote a MAVLink signing key (64 hex characters) to {args.file}")
    return 0


def cmd_sim(args) -> int:
    from towline.keys import load_signing_key as load_key  # refuses others-readable and one-byte keys

    extra = [f"vehicles.model={args.vehicle}"] if args.vehicle else []
    if args.autopilot == "px4":  # PX4 boots disarmed on the ground and flies rotors (6-DoF vehicles)
        args.overrides = [*PX4_DEFAULTS, *args.overrides]
        extra = extra or ["vehicles.model=jsbsim"]
    sc = _load(args, extra, sitl=True)
    # every user input is checked before anything is printed or started
    faults = ca.faults(
        args.fault, ("vehicle",), "towline sim (payload: faults are applied by each agent)", args.autopilot
    )
    outages = tuple(ca.outage(x) for x in args.stream_outage)
    key = load_key(args.key) if args.key else None
    out = ca.check_out(Path(args.out) if args.out else Path("runs") / f"{sc.name}-sim-{time.strftime('%Y%m%d-%H%M%S')}")
    _feasibility(sc)
    if key is None:
        log.warning("no --key: the payload stream is sent unsigned (agents will reject it)")
    from sim_bridge.server import SimServer
    from sim_bridge.server_options import ServerOptions

    opts = ServerOptions(
        vehicle=sc.vehicles.model,
        autopilot=args.autopilot,
        key=key,
        out_dir=out,
        duration_s=args.duration,
        ready_file=Path(args.ready_file) if args.ready_file else None,
        vehicle_fault=faults.get("vehicle"),
        stream_outages=outages,
        mission_file=Path(args.mission_file) if args.mission_file else None,
        sensor_noise=not args.no_sensor_noise,
        hil_host=args.hil_host,
        payload_pod=args.payload_pod,
        **ca.port_plan(args.ports),
    )
    if args.monitor_dest:
        opts.monitor_dest = ca.host_port(args.monitor_dest, "--monitor-dest")
    if args.payload_pod and args.stream_outage:
        raise ScenarioError("--stream-outage", "stream-outage", "the server sends no payload stream with "
                            "--payload-pod (towline payload-node does)")  # fmt: skip
    if sc.agents.leader_kind == "winch":  # issue 5: the leader body hovers where its law's IKP puts it
        from mission.towing_study import winch_start

        opts.winch_start = winch_start(sc)
    if opts.stream_outages and opts.mission_file is None:
        raise ScenarioError("--stream-outage", "stream-outage", "needs --mission-file (towline run passes it)")
    server = SimServer(sc, opts)
    server.install_signal_handlers()
    log.info("%s: serving %d vehicle(s); Ctrl-C stops", sc.name, len(server.world.vehicles))
    stats = server.run()
    print(
        f"{sc.name}: {stats['sim_time_s']:.1f} s simulated in {stats['wall_s']:.1f} s, real-time factor "
        f"{stats['realtime_factor']:.3f}, step lag p99 {stats['step_lag_ms_p99']:.2f} ms, max "
        f"{stats['step_lag_ms_max']:.2f} ms; wrote {out}"
    )
    return 0


def cmd_agent(args) -> int:
    from towline.keys import load_signing_key as load_key  # refuses others-readable and one-byte keys

    sc = _load(argparse.Namespace(scenario=args.scenario, overrides=args.overrides), sitl=True)
    if not sc.towed:
        raise ScenarioError(sc.source, "agents.leader_kind", "an agent flies a towing scenario ('uav' leaders)")
    if not 0 <= args.uav < sc.agents.n_agents:
        raise ScenarioError(sc.source, "--uav", f"got {args.uav}; must be 0..{sc.agents.n_agents - 1} "
                                                f"({sc.agents.n_agents} UAVs in {sc.name})")  # fmt: skip
    stream_bind, port = ca.udp_url(args.payload_stream, "--payload-stream", wiring.PAYLOAD_STREAM_PORT)
    command_bind, command_port = ca.udp_url(args.command_link or f"udp://:{args.command_port}", "--command-link",
                                            wiring.COMMAND_PORT)  # fmt: skip
    monitor = ca.host_port(args.monitor, "--monitor") if args.monitor else (wiring.BROADCAST_ADDR, args.monitor_port)
    if args.vehicle is not None:
        ca.check_vehicle_url(args.vehicle)
    faults = ca.faults(args.fault, ("payload",), "an agent (vehicle: faults are applied by the server)")
    key = load_key(args.key)
    command_key = load_key(args.command_key) if args.command_key else None
    import asyncio

    from agents.process.main import run_agent
    from agents.process.options import AgentOptions
    from mission.px4_sitl import law_params, mission_params

    required = mission_params if args.params_profile == "sitl" else law_params  # field: what the laws depend on

    opts = AgentOptions(
        uav=args.uav,
        vehicle_url=args.vehicle,
        stream_port=port,
        stream_bind=stream_bind,
        key=key,
        mission_start_s=args.mission_start,
        mission_end_s=args.mission_end,
        mission_file=Path(args.mission_file) if args.mission_file else None,
        ready_file=Path(args.ready_file) if args.ready_file else None,
        stats_path=Path(args.stats) if args.stats else None,
        command_key=command_key,
        command_port=command_port,
        command_bind=command_bind,
        payload_fault=faults.get("payload"),
        monitor_dest=monitor,
        local_origin_m=ca.three_floats(args.local_origin, "--local-origin") if args.local_origin else None,
        params=args.params,
        required_params=None if args.params == "off" else required(sc),
    )
    if args.lift_start is not None:  # a ground start without towline run's mission file
        from agents.liftoff import lift_duration_s

        opts.lift_start_s = args.lift_start
        opts.mission_start_s = args.lift_start + lift_duration_s(sc)
    summary = asyncio.run(run_agent(sc, opts))  # SIGTERM/SIGINT: run_agent holds, writes its statistics, returns
    log.info("uav %d: %s", args.uav, summary.get("exit_reason"))
    return 0


def cmd_run(args) -> int:
    build = None
    vehicle = [f"vehicles.model={args.vehicle}"] if args.vehicle else []
    if args.autopilot == "px4":
        from mission.px4_sitl import check_build

        build_dir = args.px4 or os.environ.get("TOWLINE_PX4_BUILD") or None
        build = check_build(build_dir, any_version=args.px4_any_version)  # before anything starts
        args.overrides = [*PX4_DEFAULTS, *args.overrides]
        vehicle = vehicle or ["vehicles.model=jsbsim"]
    elif args.px4 is not None:
        log.warning("--px4 is only used with --autopilot px4")
    sc = _load(args, vehicle, sitl=True)
    faults = ca.faults(args.fault, ("payload", "vehicle"), "towline run", args.autopilot)
    outages = [ca.outage(x) for x in args.stream_outage]
    ports = ca.run_ports(args.ports)
    if args.topology == "field":
        from mission.netns import netns_available

        if args.autopilot != "px4":
            raise ScenarioError("--topology", "topology", "field rehearses PX4 flight controllers: needs "
                                "--autopilot px4 (and --px4)")  # fmt: skip
        if ports is not None or outages:
            raise ScenarioError("--topology", "topology", "field puts every machine on the standard ports of "
                                "its own network, and the payload node makes the stream: no --ports, "
                                "no --stream-outage")  # fmt: skip
        if not netns_available():
            raise ScenarioError("--topology", "topology", "field needs root and iproute2's ip (namespaces, veth, "
                                "a bridge)")  # fmt: skip
    if sc.free_flight or not sc.towed:
        raise ScenarioError(sc.source, "agents.leader_kind", "towline run flies a towing scenario ('uav' leaders)")
    if args.autopilot == "px4" and sc.agents.leader_kind == "winch":
        raise ScenarioError(sc.source, "agents.leader_kind", "the winch leader cannot fly on PX4 v1.16: it commands "
                            "body torques and winch tensions (SET_ACTUATOR_CONTROL_TARGET), "
                            "which PX4 dropped in v1.14, "
                            "and PX4 has no airframe for a fully actuated body; use the embedded autopilot "
                            "(docs/winch-leader-sitl.md)")  # fmt: skip
    from sim_bridge.server_options import check_simulable

    check_simulable(sc)  # what the server cannot fly yet (e.g. a winch leader on the ground), said before --out
    if sc.agents.leader_kind == "winch" and sc.agents.n_followers:
        log.warning("the winch leader with followers in SITL: the payload pose's noise keeps it wandering "
                    "2-3 deg / 3-5 cm about the reference (only the leader's 1/n of the gain holds it; "
                    "docs/winch-leader-sitl.md)")  # fmt: skip
    out = ca.check_out(Path(args.out) if args.out else Path("runs") / f"{sc.name}-run-{time.strftime('%Y%m%d-%H%M%S')}")
    _feasibility(sc)
    from mission.run import RunOptions, run

    opts = RunOptions(
        scenario_arg=args.scenario,
        overrides=list(args.overrides) + vehicle,
        out=out,
        vehicle=sc.vehicles.model,
        autopilot=args.autopilot,
        duration_s=args.duration,
        ready_timeout_s=args.ready_timeout,
        px4_build=build,
        faults=[f.text() for f in faults.values()],
        strict=args.strict,
        stream_outages=outages,
        sensor_noise=not args.no_sensor_noise,
        ports=ports,
        topology=args.topology,
    )
    from mission.run import RunInterrupted

    try:
        s = run(sc, opts)
    except RunInterrupted as exc:  # SIGINT / SIGTERM: torn down, partial summary written
        print(f"towline: {exc}: run stopped after {cli_summary.fmt_s(exc.summary.get('interrupted_at_s'))} of mission; "
              f"partial summary in {out / 'summary.json'}", file=sys.stderr)  # fmt: skip
        return 128 + exc.signum
    except (RuntimeError, TimeoutError) as exc:  # a child failed or never came up: its log says why
        print(f"towline: error: run failed: {exc} (partial summary in {out / 'summary.json'})", file=sys.stderr)
        return 1
    cli_summary.print_summary(s, out)
    return 0


def cmd_reference(args) -> int:

    from mission.gcs import send_reference_change, stream_time_from_bus
    from towline.commands import DENY_REASONS, reference_change_from_params
    from towline.keys import load_signing_key as load_key  # refuses others-readable and one-byte keys

    position = ca.three_floats(args.position, "--position")
    if not -180.0 <= args.angle_deg <= 180.0:
        raise ScenarioError("--angle-deg", "angle-deg", f"must be in -180..180, got {args.angle_deg}")
    axis = ca.axis(args.axis)
    n = math.sqrt(sum(a * a for a in axis))
    rv = [a / n * math.radians(args.angle_deg) for a in axis]
    dest = ca.host_port(args.dest, "--dest")
    key = load_key(args.key)
    try:
        t_act = args.at if args.at is not None else stream_time_from_bus(args.bus_port, addr=args.bus_addr) + args.in_s
    except TimeoutError as exc:
        raise ScenarioError("--in", "in", f"{exc}: give the activation time with --at instead") from None
    change = reference_change_from_params([*position, *rv, t_act], geofence_m=1e9)
    if isinstance(change, int):
        raise ScenarioError("reference", "reference", DENY_REASONS[change])
    answers = send_reference_change(key, change, dest, expect=args.expect)
    print(f"reference change for t = {t_act:.3f} s (stream clock): position {position} m, "
          f"{args.angle_deg:g} deg about {axis}")  # fmt: skip
    for sysid, (result, reason) in sorted(answers.items()):
        print(f"  uav {sysid - 1}: {'accepted' if result == 0 else 'refused: ' + reason}")
    if not answers:
        print("  no leader answered (are they running with --command-key, on this network?)")
    refused = [s for s, (r, _) in answers.items() if r != 0]
    missing = args.expect is not None and len(answers) < args.expect
    return 1 if refused or missing or not answers else 0


def cmd_monitor(args) -> int:
    if args.connect is not None:
        ca.check_connect_url(args.connect)
    from mission.monitor import run_monitor

    run_monitor(args.connect, None if args.no_bus else args.bus_port, args.duration, bus_addr=args.bus_addr)
    return 0


def cmd_report(args) -> int:
    from mission.report import make_report

    paths = make_report(Path(args.dir))
    for p in paths:
        print(p)
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = ca.Parser(prog="towline", description="Cooperative aerial towing: studies, SITL runs, reports")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_study(sub)
    _add_gains(sub)
    _add_ikp(sub)
    _add_sim(sub)
    _add_agent(sub)
    _add_reference(sub)
    _add_run(sub)
    _add_keygen(sub)
    _add_monitor(sub)
    sweep_cli.add_parser(sub)
    _add_report(sub)
    payload_node_cli.add_parser(sub)  # towline payload-node (issue 16)
    return ap


def _add_study(sub) -> None:
    p = sub.add_parser("study", help="in-process lockstep study of a scenario, as fast as possible")
    _scenario_args(p)
    p.add_argument("--duration", type=ca.seconds, metavar="S", help="simulated seconds (scenario.duration_s)")
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/SCENARIO-study-TIME)")
    p.add_argument("--seed", type=int, metavar="N", help="seed of the followers' initial estimates")
    p.add_argument("--benchmark", action="store_true", help="also run the leader alone with the full gains")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=cmd_study)


def _add_gains(sub) -> None:
    p = sub.add_parser("gains", help="the LQ design of the tracking and observer gains")
    _scenario_args(p)
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_gains)


def _add_ikp(sub) -> None:
    p = sub.add_parser("ikp", help="solve the inverse kinematics problem of the chapter 6 leader (Prop 6-2.1)")
    p.add_argument("--angle-deg", type=ca.finite, required=True, help="desired payload rotation angle")
    p.add_argument("--axis", required=True, metavar="X,Y,Z", help="rotation axis, e.g. 3,2,1")
    p.add_argument("--dz", type=ca.finite, metavar="M", help="vertical distance leader -> payload (default 1.5 m)")
    p.add_argument(
        "--mass-kg",
        type=ca.positive("a mass in kg"),
        default=10.0,
        help="payload mass for the 6-2-5 geometry (default 10)",
    )
    p.add_argument("--scenario", metavar="SCENARIO", help="take geometry and mass from a chapter 6 scenario")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_ikp)


def _add_sim(sub) -> None:
    p = sub.add_parser("sim", help="the real-time simulation server alone (bring your own agents or MAVLink client)")
    _scenario_args(p)
    p.add_argument("--vehicle", choices=("point", "jsbsim"), help="vehicle model (default: the scenario's)")
    p.add_argument("--autopilot", choices=("embedded", "px4"), default="embedded",
                   help="embedded: PX4-compatible autopilot inside; px4: be PX4's simulator (TCP 4560+i)")  # fmt: skip
    p.add_argument("--key", metavar="FILE", help="MAVLink signing key for the payload stream (towline keygen)")
    p.add_argument("--duration", type=ca.seconds, metavar="S", help="stop after S simulated seconds (default: Ctrl-C)")
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/SCENARIO-sim-TIME)")
    p.add_argument("--ready-file", metavar="FILE", help=argparse.SUPPRESS)
    p.add_argument("--fault", action="append", default=[], metavar="vehicle:SPEC",
                   help="network faults on each vehicle's offboard link (both directions), e.g. "
                        "vehicle:drop=0.05,delay_ms=20,jitter_ms=5")  # fmt: skip
    p.add_argument("--stream-outage", action="append", default=[], metavar="T:D",
                   help="fault injection: stop the payload stream at mission time T for D seconds (repeatable; "
                        "needs --mission-file)")  # fmt: skip
    p.add_argument("--mission-file", metavar="FILE", help=argparse.SUPPRESS)
    p.add_argument("--no-sensor-noise", action="store_true",
                   help="the payload IMU reports the truth: no noise, bias or latency (experiments)")  # fmt: skip
    p.add_argument("--ports", metavar="JSON", help=argparse.SUPPRESS)  # mission.run.RunPorts
    p.add_argument(
        "--hil-host",
        default="127.0.0.1",
        metavar="ADDR",
        help="with --autopilot px4: the address PX4 connects to (0.0.0.0: every one; default 127.0.0.1)",
    )
    p.add_argument("--payload-pod", action="store_true",
                   help="with --autopilot px4: the payload carries a PX4 sensor pod, one more instance (TCP "
                        "4560+vehicles) fed the payload's motion; towline payload-node makes the stream from its "
                        "estimate and the server sends none")  # fmt: skip
    p.add_argument(
        "--monitor-dest",
        metavar="HOST:PORT",
        help=f"where the monitoring bus goes (default {wiring.BROADCAST_ADDR}:{wiring.MONITOR_PORT})",
    )
    p.set_defaults(func=cmd_sim)


def _add_agent(sub) -> None:
    p = sub.add_parser("agent", help="one UAV agent: the process a companion computer runs")
    p.add_argument("--scenario", required=True, metavar="SCENARIO")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--uav", type=int, required=True, metavar="N", help="this UAV's index (0-based)")
    p.add_argument(
        "--vehicle", metavar="URL", help="MAVSDK connection URL (default udpin://0.0.0.0:14540+N, 14700+N from N = 10)"
    )
    p.add_argument("--payload-stream", metavar="URL", default=f"udp://:{wiring.PAYLOAD_STREAM_PORT}",
                   help="the stream to receive: udp://[BIND]:PORT, BIND an address or multicast group")  # fmt: skip
    p.add_argument("--key", required=True, metavar="FILE", help="the payload stream's signing key")
    p.add_argument(
        "--mission-start", type=ca.finite, default=3.0, metavar="S", help="mission start on the stream clock"
    )
    p.add_argument("--mission-end", type=ca.finite, metavar="S", help="mission end on the stream clock")
    p.add_argument("--lift-start", type=ca.finite, metavar="S",
                   help="ground start: the lift's start on the stream clock (the mission follows it)")  # fmt: skip
    p.add_argument("--mission-file", metavar="FILE", help=argparse.SUPPRESS)
    p.add_argument("--ready-file", metavar="FILE", help=argparse.SUPPRESS)
    p.add_argument("--stats", metavar="FILE", help="write the agent's statistics (JSON) here at exit")
    p.add_argument("--local-origin", metavar="N,E,D",
                   help="where the vehicle's LOCAL_NED origin is in the shared frame, m (towline run: the spawn "
                        "point); default: the vehicle's GPS_GLOBAL_ORIGIN "
                        "(1e-7 deg latitude/longitude: ~1 cm steps)")  # fmt: skip
    p.add_argument("--command-key", metavar="FILE",
                   help="leaders: the GCS command link's key (live reference changes: towline reference)")  # fmt: skip
    p.add_argument("--command-port", type=ca.port, default=wiring.COMMAND_PORT, metavar="PORT",
                   help="the command link's UDP port")  # fmt: skip
    p.add_argument("--command-link", metavar="URL", help="the command link to receive: udp://[BIND]:PORT "
                                                         "(overrides --command-port)")  # fmt: skip
    p.add_argument("--monitor-port", type=ca.port, default=wiring.MONITOR_PORT, metavar="PORT",
                   help="the monitoring bus's UDP port")  # fmt: skip
    p.add_argument("--monitor", metavar="HOST:PORT", help="where this agent's monitoring telemetry goes (default "
                   f"{wiring.BROADCAST_ADDR}:--monitor-port)")  # fmt: skip
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="network faults on the received payload stream, e.g. drop=0.05,delay_ms=20,jitter_ms=5 "
                        "(keys drop, delay_ms, jitter_ms, seed)")  # fmt: skip
    p.add_argument("--params", choices=("check", "set", "off"), default="check",
                   help="before arming: check the PX4 parameters the mission needs and refuse a wrong one "
                        "(default), set them, or skip the check (the embedded autopilot)")  # fmt: skip
    p.add_argument("--params-profile", choices=("field", "sitl"), default="field",
                   help="which parameters --params checks: those the laws depend on, which any vehicle must hold "
                        "(field, the default), or those and the SITL rig's (no RC, no GCS, the simulated GNSS, "
                        "the simulated airframe's gains: all towline run writes into PX4 SITL)")  # fmt: skip
    p.set_defaults(func=cmd_agent)


def _add_reference(sub) -> None:
    p = sub.add_parser("reference", help="change the leaders' reference live: one signed command to all leaders")
    p.add_argument("--key", required=True, metavar="FILE", help="the GCS command link's signing key (gcs.key of a run)")
    p.add_argument("--position", required=True, metavar="N,E,D", help="new payload position, m, from the start pose")
    p.add_argument("--axis", default="0,0,1", metavar="X,Y,Z", help="rotation axis of the new attitude (NED)")
    p.add_argument("--angle-deg", type=ca.finite, default=0.0, metavar="A", help="rotation angle, -180..180 deg")
    when = p.add_mutually_exclusive_group(required=True)
    when.add_argument("--at", type=ca.finite, metavar="T", help="activation time on the shared stream clock, s")
    when.add_argument(
        "--in",
        dest="in_s",
        type=ca.seconds,
        metavar="S",
        help="activate S seconds from now (the clock read from the monitoring bus)",
    )
    p.add_argument(
        "--dest",
        default=f"{wiring.BROADCAST_ADDR}:{wiring.COMMAND_PORT}",
        metavar="HOST:PORT",
        help="where the leaders listen",
    )
    p.add_argument("--bus-port", type=ca.port, default=wiring.MONITOR_PORT, help="the monitoring bus port (for --in)")
    p.add_argument("--bus-addr", default="0.0.0.0", help="the bus' bind address or multicast group (for --in)")
    p.add_argument("--expect", type=ca.count, metavar="N", help="wait for N leaders' answers (default: 2 s)")
    p.set_defaults(func=cmd_reference)


def _add_run(sub) -> None:
    p = sub.add_parser("run", help="the full SITL run: server, one agent process per UAV, logger; real time")
    _scenario_args(p)
    p.add_argument("--duration", type=ca.seconds, metavar="S", help="mission seconds (scenario.duration_s)")
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/SCENARIO-run-TIME)")
    p.add_argument("--vehicle", choices=("point", "jsbsim"), help="vehicle model (default: the scenario's)")
    p.add_argument("--autopilot", choices=("embedded", "px4"), default="embedded",
                   help="embedded autopilot, or one PX4 SITL instance per vehicle (needs --px4)")  # fmt: skip
    p.add_argument(
        "--px4",
        metavar="PX4_BUILD_DIR",
        help="PX4 SITL build, e.g. PX4-Autopilot/build/px4_sitl_default (default: $TOWLINE_PX4_BUILD)",
    )
    p.add_argument("--px4-any-version", action="store_true", help="run a PX4 build other than v1.16")
    p.add_argument(
        "--stream-outage",
        action="append",
        default=[],
        metavar="T:D",
        help="fault injection: stop the payload stream at mission time T for D seconds (repeatable)",
    )
    p.add_argument("--no-sensor-noise", action="store_true", help="the payload IMU reports the truth (experiments)")
    p.add_argument("--strict", action="store_true",
                   help="fail (exit 1) if any agent ends before the mission's end, one killed from outside "
                        "included (default: a killed agent is a fault the fleet absorbs)")  # fmt: skip
    p.add_argument(
        "--ready-timeout",
        type=ca.seconds,
        default=90.0,
        metavar="S",
        help="seconds to wait for the server and for every agent to be ready (default 90)",
    )
    p.add_argument("--fault", action="append", default=[], metavar="[STREAM:]SPEC",
                   help="network faults, e.g. drop=0.05,delay_ms=20,jitter_ms=5 on every agent's payload stream "
                        "(payload:, the default) or vehicle:SPEC on the agent<->vehicle links; repeatable")  # fmt: skip
    p.add_argument("--ports", metavar="JSON", help=argparse.SUPPRESS)  # mission.run.RunPorts: the port plan moved
    p.add_argument("--topology", choices=("loopback", "field"), default="loopback",
                   help="loopback: every process on this machine's network; field (with --autopilot px4, as root): "
                        "each drone (PX4 + agent), the payload (a PX4 sensor pod + towline payload-node) and the "
                        "server a network namespace of its own on a private subnet "
                        "(docs/field-deployment.md)")  # fmt: skip
    p.set_defaults(func=cmd_run)


def _add_keygen(sub) -> None:
    p = sub.add_parser("keygen", help="write a MAVLink signing key file (64 hex characters)")
    p.add_argument("file", metavar="FILE")
    p.add_argument("--force", action="store_true", help="overwrite an existing file")
    p.set_defaults(func=cmd_keygen)


def _add_monitor(sub) -> None:
    p = sub.add_parser("monitor", help="live terminal ground-station view of a run or of any PX4 fleet")
    p.add_argument("--connect", metavar="URL", help="a MAVLink GCS connection, e.g. udpin:0.0.0.0:14550")
    p.add_argument("--bus-port", type=ca.port, default=wiring.MONITOR_PORT,
                   help=f"the monitoring bus port (default {wiring.MONITOR_PORT})")  # fmt: skip
    p.add_argument("--bus-addr", default="0.0.0.0", help="the bus' bind address or multicast group to join")
    p.add_argument("--no-bus", action="store_true", help="do not listen to the monitoring bus")
    p.add_argument("--duration", type=ca.seconds, metavar="S", help="stop after S seconds and print the last view")
    p.set_defaults(func=cmd_monitor)


def _add_report(sub) -> None:
    p = sub.add_parser("report", help="thesis-style figures of a study or run directory into DIR/figures/")
    p.add_argument("dir", metavar="DIR")
    p.set_defaults(func=cmd_report)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(message)s", stream=sys.stderr)
    try:
        return args.func(args)
    except ScenarioError as exc:
        print(f"towline: error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        if type(exc).__name__ != "KeyFileError":  # towline.keys.KeyFileError: a bad key file, one line
            raise
        print(f"towline: error: {exc}", file=sys.stderr)
        return 2
    except (FileNotFoundError, NotADirectoryError) as exc:
        print(f"towline: error: {exc.filename}: {exc.strerror}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader (e.g. `| head`) went away: not an error of ours
        sys.stderr.close()
        return 0
    except OSError as exc:  # the output device (full, over a limit, read-only): one line, what was complete kept
        if not is_output_error(exc):
            raise
        what = exc if isinstance(exc, OutputWriteError) else f"{exc.filename or 'output'}: {exc.strerror}"
        print(f"towline: error: {what}", file=sys.stderr)
        return 1
    except RuntimeError as exc:
        if type(exc).__name__ != "Px4SetupError":  # mission.px4_sitl: a PX4 instance refused the setup, one line
            raise
        print(f"towline: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C outside a run's own handling: no traceback
        print("towline: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
