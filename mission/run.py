"""``towline run``: the full SITL system — one simulation server process, one agent
process per UAV, and a logger — real time, then ``summary.json`` from the truth.

Timeline: the server starts the vehicles airborne in hold (or landed) and streams; the
agents connect to their own vehicle and the payload stream and report ready; once all
are ready the launcher fixes the mission start on the shared (stream) clock, two
seconds ahead, in ``mission.json``; every agent starts its observer and offboard
control there; at the end of the mission the agents hand back to hold and exit (or, with
``scenario.finish = "land"``, land together from ``mission_end_s`` on, disarm and exit:
``agents.process.landing``), and the launcher stops the server.  Everything is torn down on success, failure or Ctrl-C:
each child runs in its own process group and is terminated, then killed.

Interruptions (issue 7): SIGTERM is handled like Ctrl-C (SIGINT).  Either one stops the run
where it is: the children are terminated (the server flushes ``truth.npz``, ``sim_stats.json``
and the tlog on its own SIGTERM, each agent writes its statistics), and ``summary.json`` is
still written from whatever was recorded, marked ``"partial": true`` with ``interrupted_by``
(the signal's name) and ``interrupted_at_s`` (mission time of the last truth sample; null
before the mission started).  A run that fails (a child exits early, a timeout) writes its
partial summary too, with ``failed`` saying why, before the error is raised.  A complete
run's summary says ``"partial": false``.

Failures and orphans (issue 15): an agent that ends before the mission's end for any reason but the plan
(not in ``towline.exit_reason.PLANNED``: "vehicle link lost", "geofence", a crash...) fails the run:
``sitl.agent_failures`` says which, why and when (mission time), ``failed`` and ``"partial": true`` are set
and :class:`RunFailed` is raised (``towline run`` exits 1).  An agent killed from outside (a signal: ``kill -9``)
is listed the same way, but the run goes on and succeeds if the others fly the mission to its end (unless
``towline run --strict``, which fails it too): that is the
fault the fleet's failsafes are for (its vehicle holds; followers detect a lost leader).  Every child gets
SIGTERM from the kernel if the launcher dies without tearing down (``towline.lifeline``), so none outlives it.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from agents.laws.setup import leader_agents
from mission.bus_log import MonitorLogger
from sim_bridge.server_options import check_simulable
from sim_bridge.truth_log import load_truth
from towline import wiring
from towline.exit_reason import FROM_OUTSIDE, PLANNED, ExitReason
from towline.jsonfile import OutputWriteError, write_json_atomic
from towline.keys import write_key
from towline.lifeline import die_with_parent
from towline.mission_window import MissionWindow, write_mission_window
from towline.scenario import Scenario, ScenarioError
from towline.wiring import vehicle_port

log = logging.getLogger(__name__)
# On one machine the simulator is the truth and must keep real time; the agents (14 processes
# on two cores for the largest scenario) yield to it: an agent that runs late sees a late stream
# (and says so in its latency figures), a late simulator would falsify the physics.
AGENT_NICE = 10
CLOCK_STALL_S = 30.0  # wall seconds without a new server clock reading after which a run stops waiting for it


@dataclass(frozen=True)
class RunPorts:
    """Every UDP port of a run (loopback).  The defaults are DESIGN.md's; tests move the whole plan to
    free ports so a run never touches the standard SITL ports."""

    payload_stream: int = wiring.PAYLOAD_STREAM_PORT
    monitor: int = wiring.MONITOR_PORT
    command: int = wiring.COMMAND_PORT
    gcs: int = wiring.GCS_PORT
    offboard_local_base: int = wiring.OFFBOARD_LOCAL_BASE
    offboard_remote_base: int = wiring.VEHICLE_PORT_BASE
    offboard_remote_high_base: int = wiring.VEHICLE_PORT_HIGH_BASE
    gcs_local_base: int = wiring.GCS_LOCAL_BASE

    def server_options(self) -> dict:
        """``ServerOptions`` fields (``towline sim --ports``)."""
        return {
            "payload_stream_dest": (wiring.BROADCAST_ADDR, self.payload_stream),
            "monitor_dest": (wiring.BROADCAST_ADDR, self.monitor),
            "gcs_port": self.gcs, "offboard_local_base": self.offboard_local_base,
            "offboard_remote_base": self.offboard_remote_base,
            "offboard_remote_high_base": self.offboard_remote_high_base, "gcs_local_base": self.gcs_local_base,
        }  # fmt: skip

    def check(self, sc: Scenario) -> None:
        """The whole plan for the scenario's vehicles, before anything starts (``sim_bridge.ports.port_plan``):
        a ScenarioError naming the collision and the most vehicles the plan allows."""
        from sim_bridge.ports import check_port_plan

        o = self.server_options()
        ports = {k: v for k, v in o.items() if not k.endswith("_dest") and k != "gcs_port"}
        ports.update(payload_stream=self.payload_stream, monitor=self.monitor, gcs=self.gcs, command=self.command)
        check_port_plan(sc, sc.agents.n_agents, ports)

    def agent_args(self, uav: int) -> list[str]:
        port = vehicle_port(uav, self.offboard_remote_base, self.offboard_remote_high_base)
        return ["--vehicle", f"udpin://0.0.0.0:{port}", "--payload-stream", f"udp://:{self.payload_stream}",
                "--command-port", str(self.command), "--monitor-port", str(self.monitor)]  # fmt: skip


@dataclass
class RunOptions:
    scenario_arg: str
    overrides: list[str]
    out: Path
    vehicle: str = "point"
    autopilot: str = "embedded"
    duration_s: float | None = None
    ready_timeout_s: float = 90.0
    lead_in_s: float = 2.0
    stream_outages: list = field(default_factory=list)  # [(mission T, D)]: towline sim --stream-outage
    sensor_noise: bool = True
    px4_build: object | None = None  # mission.px4_sitl.Px4Build with autopilot "px4"
    ports: RunPorts | None = None  # None: the standard ports (DESIGN.md)
    faults: list[str] = field(default_factory=list)  # --fault specs (towline.faults text), per stream
    strict: bool = False  # --strict: an agent killed from outside fails the run too (CI, acceptance runs)
    topology: str = "loopback"  # --topology: "field" puts each drone, the payload, the server on a machine of its own


class Children:
    """The run's processes: started in their own process groups, always torn down."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, argv: list[str], nice: int = 0, env: dict | None = None,
              on: list[str] = ()) -> subprocess.Popen:  # fmt: skip
        """``argv`` as child ``name``; ``on``: the prefix that puts it on another machine (``ip netns exec NS``,
        which execs it: the child is still the process the teardown signals)."""
        argv = [*on, *argv]
        fh = open(self.log_dir / f"{name}.log", "ab")  # noqa: SIM115 - owned by the child
        env = dict(os.environ if env is None else env, PYTHONUNBUFFERED="1")

        parent = os.getpid()

        def lower_priority() -> None:  # in the child, before exec
            # the parent blocks SIGINT/SIGTERM around the fork (below) and a child inherits the mask:
            # unblock them, or the child could never be stopped cleanly
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
            # issue 15: a launcher killed outright (kill -9) cannot tear down; the kernel then sends the child
            # the SIGTERM the teardown would have (it stops cleanly and flushes what it had)
            die_with_parent(signal.SIGTERM, parent)
            if nice:
                os.nice(nice)

        # its own process group (torn down with killpg; a terminal's Ctrl-C reaches only the launcher,
        # which tears down), but not its own session: with the kernel's autogroup scheduling (on by
        # default) every session is a group that gets an equal share of the CPU whatever its nice
        # value, so 13 agents in 13 sessions would starve the simulator to a fourteenth of the machine.
        # No signal handler may run between the fork and the bookkeeping (issue 7): a child started
        # but not recorded would never be torn down.
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        try:
            p = subprocess.Popen(
                argv, stdout=fh, stderr=subprocess.STDOUT, process_group=0, env=env, preexec_fn=lower_priority
            )
            self.procs[name] = p
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        return p

    def terminate(self, grace_s: float = 15.0) -> None:  # the server's final truth.npz of a long run takes seconds
        for p in self.procs.values():
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + grace_s
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(timeout=2.0)


def _local_origins(ready_file: Path, n: int) -> list | None:
    """Each vehicle's LOCAL_NED origin in the shared frame, from the server's ready file (embedded autopilots;
    None with PX4, whose origin is its own first GPS fix: the agents then ask for GPS_GLOBAL_ORIGIN)."""
    info = json.loads(ready_file.read_text())
    origins = info.get("local_origins_ned_m")
    if origins is None:
        return None
    if len(origins) != n:
        raise RuntimeError(f"{ready_file}: local_origins_ned_m has {len(origins)} vehicles, the scenario {n}")
    return origins


def _wait_for(pred, timeout_s: float, what: str, children: Children) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        dead = [n for n, p in children.procs.items() if p.poll() is not None]
        if dead:
            raise RuntimeError(f"{', '.join(dead)} exited while waiting for {what} (see {children.log_dir})")
        time.sleep(0.1)
    raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")


class RunFailed(RuntimeError):
    """The run went to its end but did not fly the mission as planned (an agent gave up early: class 4 of
    issue 15); its summary (``exc.summary``, also in summary.json) says which agents, why and when."""


# How an agent's mission ends by the plan (towline.exit_reason.PLANNED: the mission complete, landed, or a
# follower that held to the end after a leader's loss): anything else before the mission's end -- "vehicle link
# lost", "geofence", a failed ground start, no autopilot, a crash -- is a failure.


def agent_outcomes(sc: Scenario, out: Path, exit_at: dict[str, float],
                   running_ok: bool = False) -> tuple[list[dict], bool]:  # fmt: skip
    """Every agent that did not end its mission by the plan, as ``{"uav", "reason", "exit_code", "at_s"}``
    (``at_s``: mission time the launcher saw it gone, +-0.2 s; null if it never left before the teardown; with
    ``running_ok``, a run stopped early, those are not failures), and
    whether any of them failed on its own (rather than being killed by a signal from outside the run, a fault
    the fleet's failsafes are built to absorb: its vehicle holds, the others fly on)."""
    codes_path = out / "agents" / "exit_codes.json"
    try:
        codes = json.loads(codes_path.read_text())
    except (OSError, ValueError):
        codes = {}
    failures, own = [], False
    for i in range(sc.agents.n_agents):
        name = f"agent_{i:02d}"
        try:
            reason = json.loads((out / "agents" / f"uav_{i:02d}.json").read_text()).get("exit_reason")
        except (OSError, ValueError, AttributeError):
            reason = None
        code = codes.get(name)
        planned = code == 0 and isinstance(reason, str) and ExitReason.of(reason) in PLANNED
        if planned or (code is None and running_ok):
            continue
        if code is None:
            why = "still running at the end of the run (terminated)"
        elif code < 0:
            why = f"killed by {signal.Signals(-code).name}" if -code in signal.valid_signals() else f"signal {-code}"
        elif reason:
            why = reason if code == 0 else f"{reason} (exit code {code})"
        else:
            why = f"exit code {code}, no statistics"
        own = own or code is None or (code >= 0 and not (code == 0 and ExitReason.of(reason) in FROM_OUTSIDE))
        failures.append({"uav": i, "reason": why, "exit_code": code, "at_s": exit_at.get(name)})
    return failures, own


def judge_agents(sc: Scenario, out: Path, summary: dict, exit_at: dict[str, float],
                 running_ok: bool = False, strict: bool = False) -> str | None:  # fmt: skip
    """Put the agents' failures into ``summary`` (``sitl.agent_failures``, ``sitl.agents_failed``); returns what
    failed the run (also ``summary["failed"]``, with ``partial`` true), or None.  Agents killed from outside are
    failures of the fleet, not of the run, unless no agent flew the mission to its end or ``strict``
    (``towline run --strict``: every agent must end by the plan)."""
    failures, own = agent_outcomes(sc, out, exit_at, running_ok)
    sitl = summary.setdefault("sitl", {})
    sitl["agent_failures"] = failures
    sitl["agents_failed"] = sorted({f["uav"] for f in failures} | set(sitl.get("agents_failed") or ()))
    if not failures or not (own or strict or len(failures) == sc.agents.n_agents):
        return None
    at = [f"uav {f['uav']}: {f['reason']}" + (f" at {f['at_s']:.1f} s" if f["at_s"] is not None else "")
          for f in failures]  # fmt: skip
    failed = f"{len(failures)} of {sc.agents.n_agents} agents did not fly the mission to its end ({'; '.join(at)})"
    summary["failed"] = failed
    summary["partial"] = True
    return failed


class RunInterrupted(Exception):
    """SIGINT or SIGTERM arrived during a run (``signum``)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _interrupt(signum, _frame) -> None:
    raise RunInterrupted(signum)


def _during_teardown(signum, _frame) -> None:
    log.warning("%s during the teardown: finishing it first (no process is left behind)", signal.Signals(signum).name)


def _set_handlers(handler) -> dict:
    if threading.current_thread() is not threading.main_thread():
        return {}  # signals are delivered to the main thread only: nothing to install elsewhere
    return {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}


def partial_summary(sc: Scenario, out: Path, mission: dict | None, interrupted_by: str | None,
                     failed: str | None) -> dict:  # fmt: skip
    """summary.json of a run that did not finish: the metrics over what was recorded, if anything."""
    from mission.sitl_summary import sitl_summary

    s: dict = {}
    if mission is not None:
        try:
            s = sitl_summary(sc, out, mission)
        except Exception as exc:  # noqa: BLE001 - too little recorded for the metrics: say so, keep the rest
            log.warning("partial summary without metrics: %s: %s", type(exc).__name__, exc)
            s = {"metrics_error": f"{type(exc).__name__}: {exc}"}
    s.setdefault("scenario", sc.name)
    s.setdefault("mode", "sitl")
    s["partial"] = True
    s["interrupted_by"] = interrupted_by
    if failed is not None:
        s["failed"] = failed
    t_last = None
    if mission is not None:
        try:
            t = load_truth(out / "sim")["t_s"]
            t_last = float(t[-1]) - mission["mission_start_s"] if t.size else None
        except Exception as exc:  # noqa: BLE001 - nothing recorded, or a damaged file: the time stays unknown
            log.warning("%s: no truth to read: %s", out / "sim", exc)
    s["interrupted_at_s"] = t_last if t_last is None or t_last >= 0.0 else None  # before the mission: null
    return s


# --- PX4 mode (issue 6): one PX4 SITL instance per vehicle (mission.px4_sitl) -----------------------------


def _start_px4(sc: Scenario, opts: RunOptions, children: Children, n: int, topo) -> None:
    """PX4 instance i on drone i's machine; with a payload pod (``--topology field``) instance n on the payload's."""
    from mission.px4_sitl import instance_command, instance_env, prepare_instances

    pods = 1 if topo.payload_pod else 0
    rc = prepare_instances(opts.out, n + pods, build=opts.px4_build)
    for i in range(n + pods):
        role = f"drone{i}" if i < n else "payload"
        children.start(f"px4_{i:02d}" if i < n else "px4_pod", instance_command(opts.px4_build, opts.out, i),
                       env=instance_env(rc, sim_host=topo.sim_host), on=topo.prefix(role))  # fmt: skip
    log.info("started %d PX4 instance(s) from %s%s", n + pods, opts.px4_build.root, " (one the payload's pod)" * pods)


def _configure_px4(sc: Scenario, n: int, topo) -> None:
    """The mission's parameters on every instance, over its offboard port before the agent binds it (from the
    instance's own machine)."""
    from mission.px4_sitl import mission_params, set_parameters

    params = mission_params(sc)
    for i in range(n):
        topo.call(f"drone{i}", set_parameters, vehicle_port(i), i + 1, params)
        log.info("PX4 instance %d (sysid %d): %d parameters set", i, i + 1, len(params))
    if topo.payload_pod:
        from mission.topology import POD_PARAMS

        topo.call("payload", set_parameters, vehicle_port(n), n + 1, POD_PARAMS)
        log.info("PX4 instance %d (sysid %d, the payload's pod): %s set", n, n + 1, ", ".join(POD_PARAMS))


def mission_window(sc: Scenario, now_s: float, lead_in_s: float, duration_s: float) -> MissionWindow:
    """``mission.json`` on the stream clock, from ``now_s`` (all agents ready).  Airborne: the mission
    (observers, laws) starts ``lead_in_s`` ahead.  Ground: the agents arm ``agents.process.ground.ARM_LEAD_S``
    before the lift schedule starts at ``lift_start_s`` (that much further ahead), and the mission starts
    when the lift is complete (``agents.liftoff.lift_duration_s``: airborne, cables taut, settled)."""
    if sc.scenario.start == "ground":
        from agents.liftoff import lift_duration_s
        from agents.process.ground import ARM_LEAD_S

        lift = now_s + lead_in_s + ARM_LEAD_S
        start = lift + lift_duration_s(sc)
        return MissionWindow(start, start + duration_s, lift)
    start = now_s + lead_in_s
    return MissionWindow(start, start + duration_s)


def landing_bound_s(sc: Scenario) -> float:
    """How long the agents may take after the mission end (``scenario.finish = "land"``; 0 for "hold"): the
    landing from as high as the geofence lets the payload go (``AgentOptions.geofence_m`` above the start
    altitude), plus the agents' own timeout for landing and disarming.  The agents end the landing themselves;
    this only bounds how long the launcher waits for them."""
    if sc.scenario.finish != "land":
        return 0.0
    from agents.liftoff import landing_duration_s, landing_height_m
    from agents.process.landing import LANDING_TIMEOUT_S
    from agents.process.options import AgentOptions

    height = landing_height_m(sc.scenario.start_altitude_m + AgentOptions.geofence_m)
    return landing_duration_s(sc, height) + LANDING_TIMEOUT_S


def run(sc: Scenario, opts: RunOptions) -> dict:
    """Run the SITL system; returns the summary (also written to ``out/summary.json``). On SIGINT
    or SIGTERM the run stops, a partial summary is written and :class:`RunInterrupted` is raised
    with the summary as ``exc.summary``."""
    from mission.topology import make_topology

    previous = _set_handlers(_interrupt)
    try:
        with make_topology(opts.topology, sc.agents.n_agents) as topo:
            return _run(sc, opts, topo)
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)


@dataclass
class _Progress:
    """How far a run got, for its summary whatever ends it: the mission window once written, and when each agent
    was seen gone (agent name -> mission time, s)."""

    mission: dict | None = None
    exit_at: dict[str, float] = field(default_factory=dict)
    topology: dict = field(default_factory=dict)  # mission.topology's describe()

    def note_topology(self, summary: dict, out: Path) -> None:
        """``sitl.topology``, and the payload node's statistics where it ran (``--topology field``)."""
        sitl = summary.setdefault("sitl", {})
        sitl["topology"] = self.topology
        node = out / "payload_node.json"
        if node.exists():
            try:
                sitl["payload_node"] = json.loads(node.read_text())
            except (OSError, ValueError) as exc:
                sitl["payload_node"] = {"error": f"{type(exc).__name__}: {exc}"}


def _params_args(opts: RunOptions, topo) -> list[str]:
    """What each agent checks of its PX4 before arming (agents.process.params): on loopback everything the
    launcher wrote (the law set and the SITL rig's), in the field rehearsal the law set, as on a real vehicle;
    the embedded autopilot has few of PX4's parameters: nothing."""
    if opts.autopilot != "px4":
        return ["--params", "off"]
    return ["--params", "check", "--params-profile", "field" if topo.name == "field" else "sitl"]


def _run(sc: Scenario, opts: RunOptions, topo) -> dict:
    out = opts.out
    key_path, gcs_key_path = _prepare_out(sc, opts)
    children = Children(out / "logs")
    # on the ground station's seat: its socket in that machine's namespace (mission.topology), wherever it is read
    logger = topo.call("gcs", MonitorLogger, opts.ports.monitor if opts.ports is not None else wiring.MONITOR_PORT)
    logger.start()
    progress = _Progress(topology=topo.describe())
    t0 = time.monotonic()
    try:
        _start_processes(sc, opts, children, logger, key_path, gcs_key_path, topo)
        progress.mission = _start_mission(sc, opts, logger, t0)
        _watch_agents(sc, opts, children, logger, progress)
    except (RunInterrupted, RuntimeError, TimeoutError) as exc:
        _set_handlers(_during_teardown)
        interrupted = exc if isinstance(exc, RunInterrupted) else None
        if interrupted is not None:
            log.warning("%s: stopping the run; writing a partial summary", interrupted)
        refused = _teardown(children, logger, out)
        summary = partial_summary(sc, out, progress.mission, str(interrupted) if interrupted else None,
                                   None if interrupted else f"{type(exc).__name__}: {exc}")  # fmt: skip
        summary.setdefault("sitl", {})["monitor_bus"] = dict(logger.recorder.counters)
        progress.note_topology(summary, out)
        if progress.mission is not None:  # who had already given up (agents the teardown stopped had not)
            judge_agents(sc, out, summary, progress.exit_at, running_ok=True)
            if interrupted:
                summary.pop("failed", None)  # the interruption ended the run (interrupted_by)
            else:
                summary["failed"] = f"{type(exc).__name__}: {exc}"
        _mark_incomplete(out, summary, refused)
        _add_px4_view(summary, opts, out, sc.agents.n_agents)
        _write_summary(out, summary)
        exc.summary = summary
        raise
    except BaseException as exc:  # a bug of ours (or KeyboardInterrupt outside the handlers): still a summary
        _set_handlers(_during_teardown)
        _teardown(children, logger, out)
        try:
            summary = partial_summary(sc, out, progress.mission, None, f"{type(exc).__name__}: {exc}")
            _write_summary(out, summary)
        except Exception as inner:  # noqa: BLE001 - the original error is what must surface
            log.warning("no partial summary: %s: %s", type(inner).__name__, inner)
        raise
    _set_handlers(_during_teardown)
    refused = _teardown(children, logger, out)
    return _finish(sc, opts, logger, progress, refused)


def _prepare_out(sc: Scenario, opts: RunOptions) -> tuple[Path, Path]:
    """Before any process: the scenario and the port plan checked, ``--out``'s folders made, the stale readiness
    and mission files of an earlier run in it removed, the payload and GCS keys there (made if missing)."""
    out = opts.out
    if opts.autopilot != "px4":  # PX4 instances bring their own ports (mission.px4_sitl)
        (opts.ports or RunPorts()).check(sc)
    for sub in ("logs", "agents"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    # a reused --out: the readiness and mission files of an earlier run must not start this one
    for stale in [out / "sim_ready", out / "mission.json", *(out / "agents").glob("uav_*.ready")]:
        stale.unlink(missing_ok=True)
    key_path = out / "payload.key"
    if not key_path.exists():
        write_key(key_path)
    gcs_key_path = out / "gcs.key"  # the GCS -> leaders command link (towline reference --key)
    if not gcs_key_path.exists():
        write_key(gcs_key_path)
    if sc.free_flight or not sc.towed:
        raise ScenarioError(sc.source, "agents.leader_kind", "towline run flies a towing scenario ('uav' leaders)")
    check_simulable(sc)  # before any process starts
    return key_path, gcs_key_path


def _start_processes(sc: Scenario, opts: RunOptions, children: Children, logger: MonitorLogger, key_path: Path,
                     gcs_key_path: Path, topo) -> None:  # fmt: skip
    """The server (and PX4 per vehicle), then every agent, each once the previous is ready; each on its machine
    of ``topo`` (``mission.topology``)."""
    out, n = opts.out, sc.agents.n_agents
    sets = [a for o in opts.overrides for a in ("--set", o)]
    agent_faults = [a for f in opts.faults if f.startswith("payload:") for a in ("--fault", f)]
    sim_faults = [a for f in opts.faults if f.startswith("vehicle:") for a in ("--fault", f)]
    py = [sys.executable, "-m", "mission.cli"]
    ports = opts.ports
    port_args = ["--ports", json.dumps(ports.server_options())] if ports is not None else []
    mission_file = out / "mission.json"
    children.start(
        "sim", py + ["sim", opts.scenario_arg, *sets, "--vehicle", opts.vehicle, "--key", str(key_path),
                     "--autopilot", opts.autopilot, "--out", str(out / "sim"),
                     "--ready-file", str(out / "sim_ready"), "--mission-file", str(mission_file), *port_args,
                     *[a for t, d in opts.stream_outages for a in ("--stream-outage", f"{t}:{d}")],
                     *([] if opts.sensor_noise else ["--no-sensor-noise"]), *sim_faults, *topo.sim_args()],
        on=topo.prefix("server"),
    )  # fmt: skip
    if opts.autopilot == "px4":  # PX4 per vehicle: they connect to the server, whose clock then starts
        _start_px4(sc, opts, children, n, topo)
    _wait_for(lambda: (out / "sim_ready").exists(), opts.ready_timeout_s, "the simulation server", children)
    if opts.autopilot == "px4":
        _configure_px4(sc, n, topo)
    if topo.payload_pod:  # the payload's own computer: the pod's estimate -> the signed stream
        node = topo.payload_node_argv(opts.scenario_arg, sets, key_path, out / "payload_node.json")
        children.start("payload_node", node, on=topo.prefix("payload"))
    leaders = set(leader_agents(sc))  # the winch leader too: it takes live changes as UAV leaders do
    origins = _local_origins(out / "sim_ready", n)
    for i in range(n):
        command = ["--command-key", str(gcs_key_path)] if i in leaders else []  # followers: never
        if origins is not None:  # exact, not GPS_GLOBAL_ORIGIN's ~1 cm steps (agents.process.origin.local_origin)
            command += ["--local-origin=" + ",".join(repr(v) for v in origins[i])]  # '=': it may start with '-'
        if ports is not None:
            command += ports.agent_args(i)
        children.start(
            f"agent_{i:02d}",
            py + ["agent", "--scenario", opts.scenario_arg, *sets, "--uav", str(i), "--key", str(key_path),
                  "--mission-file", str(mission_file), "--ready-file", str(out / "agents" / f"uav_{i:02d}.ready"),
                  "--stats", str(out / "agents" / f"uav_{i:02d}.json"), *command, *agent_faults,
                  *_params_args(opts, topo), *topo.agent_args(i)],
            nice=AGENT_NICE, on=topo.prefix(f"drone{i}"),
        )  # fmt: skip

    def all_ready():
        return all((out / "agents" / f"uav_{i:02d}.ready").exists() for i in range(n))

    _wait_for(all_ready, opts.ready_timeout_s, f"{n} agents to connect", children)


def _start_mission(sc: Scenario, opts: RunOptions, logger: MonitorLogger, t0: float) -> dict:
    """The mission window on the server's clock, written for the agents and the server; its dict returned (the
    summary's and the launcher's view: towline.mission_window has the keys)."""
    duration = opts.duration_s if opts.duration_s is not None else sc.scenario.duration_s
    window = mission_window(sc, logger.sim_time_s, opts.lead_in_s, duration)
    write_mission_window(opts.out / "mission.json", window)
    log.info("%d agents ready after %.1f s; mission from t = %.1f s for %.1f s", sc.agents.n_agents,
             time.monotonic() - t0, window.mission_start_s, duration)  # fmt: skip
    return window.to_dict()


def _watch_agents(sc: Scenario, opts: RunOptions, children: Children, logger: MonitorLogger,
                  progress: _Progress) -> None:  # fmt: skip
    """Until every agent has exited or the mission and its landing are over (on the stream clock), noting when
    each agent left; a server that exits early is a RuntimeError."""
    mission, exit_at = progress.mission, progress.exit_at
    start = mission["mission_start_s"]
    agents = {name: p for name, p in children.procs.items() if name.startswith("agent_")}
    # the end on the stream clock, not the wall's: lockstepped PX4s may run the simulation below real time
    # (six on two cores: a real-time factor of 0.5-0.9), and a wall deadline then cut their missions short;
    # a clock that stands still for CLOCK_STALL_S of wall time (a stuck server) ends the wait as well
    end_s = mission["mission_end_s"] + landing_bound_s(sc) + 30.0
    clock_seen = (logger.sim_time_s, time.monotonic())

    def clock_runs() -> bool:
        nonlocal clock_seen
        if logger.sim_time_s > clock_seen[0]:
            clock_seen = (logger.sim_time_s, time.monotonic())
        return logger.sim_time_s < end_s and time.monotonic() - clock_seen[1] < CLOCK_STALL_S

    def note_exits() -> None:  # when each agent left, on the mission clock (the bus's server time)
        for name, p in agents.items():
            if name not in exit_at and p.poll() is not None:
                exit_at[name] = round(logger.sim_time_s - start, 2)
                log.log(logging.INFO if logger.sim_time_s >= mission["mission_end_s"] else logging.WARNING,
                        "%s exited at mission t = %.1f s", name, exit_at[name])  # fmt: skip

    while any(p.poll() is None for p in agents.values()) and clock_runs():
        if children.procs["sim"].poll() is not None:
            raise RuntimeError(f"the simulation server exited early (see {opts.out / 'logs' / 'sim.log'})")
        note_exits()
        time.sleep(0.2)
    note_exits()


def _finish(sc: Scenario, opts: RunOptions, logger: MonitorLogger, progress: _Progress,
            refused: dict[str, str]) -> dict:  # fmt: skip
    """The summary of a run that went its course: judged, written, and a RunFailed if it failed."""
    from mission.sitl_summary import sitl_summary

    out = opts.out
    try:
        summary = sitl_summary(sc, out, progress.mission)
    except Exception as exc:  # noqa: BLE001 - e.g. every agent gone before the mission start: say so, exit 1
        summary = partial_summary(sc, out, progress.mission, None, f"{type(exc).__name__}: {exc}")
    summary.setdefault("partial", False)
    summary.setdefault("sitl", {})["monitor_bus"] = dict(logger.recorder.counters)
    progress.note_topology(summary, out)
    failed = judge_agents(sc, out, summary, progress.exit_at, strict=opts.strict) or summary.get("failed")
    cut_short = _mark_incomplete(out, summary, refused)
    if cut_short and not failed:
        failed = summary["failed"] = cut_short
    _add_px4_view(summary, opts, out, sc.agents.n_agents)
    _write_summary(out, summary)
    if failed:
        exc = RunFailed(failed)
        exc.summary = summary
        raise exc
    return summary


def _add_px4_view(summary: dict, opts: RunOptions, out: Path, n: int) -> None:
    """PX4's own account (its ULogs, read once every instance has stopped): ``summary["px4"]``."""
    if opts.autopilot != "px4":
        return
    from mission.px4_ulog import fill_landing, px4_summary

    try:
        summary["px4"] = px4_summary(out / "px4", n)
    except Exception as exc:  # noqa: BLE001 - pyulog on a damaged log: say so, keep the rest of the summary
        log.warning("cannot read the PX4 ULogs under %s: %s", out / "px4", exc)
        summary["px4"] = {"error": f"{type(exc).__name__}: {exc}"}
    fill_landing(summary)


def _teardown(children: Children, logger: MonitorLogger, out: Path) -> dict[str, str]:
    """Every child stopped, the monitoring log and the agents' exit codes saved; what the output device refused
    (file -> why; issue 15, class 9), each writer stopped in turn, none taking the others down."""
    # how each agent ended before the teardown: 0, an error code, or -N killed by signal N
    codes = {name: p.poll() for name, p in children.procs.items() if name.startswith("agent_")}
    children.terminate()
    logger.stop()
    refused = {}
    for name, write in (("monitor.npz", lambda: logger.save(out / "monitor.npz")),
                        ("agents/exit_codes.json", lambda: write_json_atomic(out / "agents" / "exit_codes.json",
                                                                             codes, indent=2))):  # fmt: skip
        try:
            write()
        except OutputWriteError as exc:
            log.error("%s", exc)
            refused[name] = exc.strerror
    return refused


def _mark_incomplete(out: Path, summary: dict, refused: dict[str, str]) -> str | None:
    """``summary["incomplete"]``: the files the output device refused, the launcher's (``refused``) and the
    server's (its sim_stats.json); the run's failure if there are any (a run whose record is cut short is not a
    run that went as planned)."""
    from mission.sitl_summary import read_stats_json

    server = (read_stats_json(out / "sim" / "sim_stats.json") or {}).get("incomplete") or {}
    incomplete = {**{f"sim/{k}": v for k, v in server.items()}, **refused}
    summary["incomplete"] = incomplete
    if not incomplete:
        return None
    return "output incomplete (" + ", ".join(f"{k}: {v}" for k, v in incomplete.items()) + ")"


def _write_summary(out: Path, summary: dict) -> None:
    write_json_atomic(out / "summary.json", summary, indent=2)
