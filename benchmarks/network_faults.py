"""Network faults against consensus and tracking (issue 7): one real ``towline run`` per cell.

    python benchmarks/network_faults.py [--quick] [--in-process] [--scenario ch5_three_leaders]
                                        [--duration 20] [--jitter-frac 0.25] [--vehicle-link] [--out DIR]

Cells: drop P in {0, 5, 20} % x delay D in {0, 20, 50} ms on every agent's payload stream
(``--fault drop=P,delay_ms=D,jitter_ms=J`` with J = jitter-frac x D, so a delayed stream is
also reordered); ``--vehicle-link`` puts the same fault on the agent<->vehicle links as well;
``--drops`` / ``--delays-ms`` replace the grid (to find where it breaks). ``--quick`` runs the
four corner cells for 12 s. Each cell is run sequentially and prints one progress line; the
final table has, per cell: settling time after the step, the final position and attitude
errors, the followers' time to 1 % disagreement (n/a without followers or if never), that of
its attitude part alone and the disagreement at the end, what reached the agents (frames late
/ rejected, datagrams the fault dropped), and what the agents did (holds and exit reasons):
``tracks`` (settled), ``degraded`` (never inside the settling band but bounded), ``held`` (an
agent held on a lost stream) or ``diverged`` (final position error above 1 m or attitude
error above 30 deg).

The scenario flies with its own ``[sitl]`` settings (what makes the thesis setup flyable);
``--set`` adds overrides. Each cell's run gets a free loopback port plan (``towline run --ports``,
up to 10 vehicles; ``--standard-ports`` for DESIGN.md's); it runs in real time, so give it an
otherwise idle machine.

``--in-process`` measures the same cells on the lockstep path instead, in this process on
private loopback ports (safe next to other runs; ~10x faster than real time): the real
server (``SimServer``, stepped unpaced), the real receivers with the real fault layer on the
simulation clock, and each agent's own law / estimator / safety-limit code at the control
rate, its setpoints fed to its autopilot through the autopilot's MAVLink parser. What it
leaves out: MAVSDK and the process boundaries, the vehicle's own telemetry (the agents read
their vehicle's state directly) and every wall-clock effect (CPU contention, scheduling). The
summary is the same ``sitl_summary`` a real run writes.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

DROPS = (0.0, 0.05, 0.20)
DELAYS_MS = (0.0, 20.0, 50.0)
DIVERGED_POSITION_M = 1.0
DIVERGED_ATTITUDE_DEG = 30.0


def fault_spec(drop: float, delay_ms: float, jitter_ms: float) -> str:
    return f"drop={drop:g},delay_ms={delay_ms:g},jitter_ms={jitter_ms:g}"


def run_cell(args, drop: float, delay_ms: float, out: Path) -> dict:
    jitter = args.jitter_frac * delay_ms
    spec = fault_spec(drop, delay_ms, jitter)
    faults = ["--fault", spec] + (["--fault", "vehicle:" + spec] if args.vehicle_link else [])
    sets = [a for o in (args.set or []) for a in ("--set", o)]
    cmd = [sys.executable, "-m", "mission.cli", "run", args.scenario, *sets, "--duration", str(args.duration),
           "--out", str(out), *faults, *([] if args.standard_ports else ["--ports", _free_ports()])]  # fmt: skip
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.duration + 240)
    wall = time.monotonic() - t0
    summary_path = out / "summary.json"
    if not summary_path.exists():
        return {"drop": drop, "delay_ms": delay_ms, "jitter_ms": jitter, "wall_s": wall, "rc": proc.returncode,
                "command": " ".join(cmd[1:]),
                "verdict": f"no summary (exit {proc.returncode}): {proc.stderr.strip().splitlines()[-1:]}"}  # fmt: skip
    return _row_from(out, drop, delay_ms, jitter, wall, proc.returncode, " ".join(cmd[1:]),
                     json.loads(summary_path.read_text()))  # fmt: skip


def _free_ports() -> str:
    """A RunPorts plan on free loopback ports (``towline run --ports``): the cell never touches the standard ports."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from sitl_helpers import free_run_ports

    return json.dumps(free_run_ports(10))


def _row_from(out: Path, drop: float, delay_ms: float, jitter: float, wall: float, rc: int, command: str,
              s: dict) -> dict:  # fmt: skip
    """One table row from a run directory's summary and agent statistics."""
    row = {"drop": drop, "delay_ms": delay_ms, "jitter_ms": jitter, "wall_s": wall, "rc": rc, "command": command}
    sitl, pay, cons = s.get("sitl", {}), s.get("payload", {}), s.get("consensus") or {}
    agents = []
    for p in sorted((out / "agents").glob("uav_*.json")):
        try:
            agents.append(json.loads(p.read_text()))
        except ValueError:
            pass
    holds = [h["reason"] for a in agents for h in a.get("holds", [])]
    fault_dropped = sum(a.get("payload_stream", {}).get("fault_dropped", 0) for a in agents)
    row.update(
        settling_s=pay.get("settling_time_s"),
        pos_err_m=pay.get("final_position_error_m"),
        att_err_deg=pay.get("final_attitude_error_deg"),
        consensus_s=cons.get("time_to_1pct_disagreement_s"),
        consensus_att_s=cons.get("disagreement_attitude_time_to_1pct_s"),
        disagreement_final=cons.get("disagreement_final"),
        late=sitl.get("payload_packets_late"),
        rejected=sitl.get("payload_packets_rejected"),
        fault_dropped=fault_dropped,
        holds=holds,
        exits=sorted(set(sitl.get("agent_exit_reasons") or [])),
        partial=s.get("partial"),
    )
    pe, ae = row["pos_err_m"], row["att_err_deg"]
    if pe is None or ae is None:
        row["verdict"] = "no metrics"
    elif pe > DIVERGED_POSITION_M or ae > DIVERGED_ATTITUDE_DEG:
        row["verdict"] = "diverged"
    elif holds:
        row["verdict"] = f"held ({len(holds)}x: {holds[0]})"
    elif row["settling_s"] is None:
        row["verdict"] = "degraded"
    else:
        row["verdict"] = "tracks"
    return row


def run_cell_in_process(args, drop: float, delay_ms: float, out: Path) -> dict:
    """One cell on the lockstep path (see the module docstring); writes the run directory layout."""
    import numpy as np
    from pymavlink.dialects.v20 import common as mavlink2

    from agents.limits import force_setpoint
    from agents.process.telemetry import OFFBOARD_AFTER_SETPOINTS
    from mission.catalog import load_scenario
    from mission.sitl_summary import sitl_summary
    from sim_bridge.server import SimServer
    from sim_bridge.server_options import ServerOptions
    from towline.faults import FaultSpec
    from towline.keys import generate_key

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from sitl_helpers import free_port_bases, free_udp_port

    jitter = args.jitter_frac * delay_ms
    sc = load_scenario(args.scenario, args.set or [], sitl=True)
    spec = FaultSpec("payload", drop, delay_ms, jitter)
    vspec = FaultSpec("vehicle", drop, delay_ms, jitter) if args.vehicle_link else None
    key = generate_key()
    b = free_port_bases(sc.agents.n_agents, start=47600)
    mission_start = 3.0
    mission = {"mission_start_s": mission_start, "mission_end_s": mission_start + args.duration}
    srv = SimServer(sc, ServerOptions(
        key=key, out_dir=out / "sim", duration_s=None, realtime=False,
        payload_stream_dest=("127.0.0.1", free_udp_port()), monitor_dest=("127.0.0.1", free_udp_port()),
        gcs_port=free_udp_port(), offboard_local_base=b["offboard_local_base"],
        offboard_remote_base=b["offboard_remote_base"], offboard_remote_high_base=b["offboard_remote_base_high"],
        gcs_local_base=b["gcs_local_base"], vehicle_fault=vspec,
    ))  # fmt: skip
    g, m = sc.payload.gravity_m_s2, sc.vehicles.mass_kg
    agents = _in_process_agents(sc, key, spec)
    clock = {"t": 0.0}
    tlog_tap = srv.imu.tap

    def tap(datagram: bytes) -> None:  # the broadcast: every receiver gets every datagram at "now"
        if tlog_tap is not None:
            tlog_tap(datagram)
        for a in agents:
            a["rx"].feed(datagram, clock["t"])

    srv.imu.tap = tap
    rows = []
    dt = srv.dt
    ctrl_every = max(1, int(round(1.0 / (dt * sc.sitl.control_rate_hz))))
    t_end = mission["mission_end_s"]
    srv.prepare()
    k = 0
    wall0 = time.perf_counter()
    try:
        while k * dt <= t_end + 1e-9:
            clock["t"] = t = k * dt
            srv.step(k)
            if k % ctrl_every == 0:
                for i, a in enumerate(agents):
                    _agent_tick(a, i, t, srv, mission, rows, g, m, sc, force_setpoint, OFFBOARD_AFTER_SETPOINTS,
                                np, mavlink2)  # fmt: skip
            k += 1
    finally:
        _close_in_process(srv, agents, rows, out, k, time.perf_counter() - wall0)
    s = sitl_summary(sc, out, mission)
    s["partial"] = False
    s["path"] = "in-process lockstep"
    (out / "summary.json").write_text(json.dumps(s, indent=2) + "\n")
    return _row_from(out, drop, delay_ms, jitter, time.perf_counter() - wall0, 0, "in-process", s)


def _in_process_agents(sc, key: bytes, spec) -> list[dict]:
    """Each agent's law, estimator, statistics, failsafe and fault-injected stream receiver (private port)."""
    from pymavlink.dialects.v20 import common as mavlink2

    from agents.estimation import PayloadEstimator
    from agents.payload_stream import PayloadStreamReceiver
    from agents.process.failsafe import Failsafe
    from agents.process.options import AgentOptions, AgentStats
    from agents.uav_law import AgentLaw
    from towline.faults import FaultInjector, stream_seed

    g = sc.payload.gravity_m_s2
    agents = []
    for i in range(sc.agents.n_agents):
        law = AgentLaw(sc, i)
        law.warm_up()
        fault = FaultInjector(spec, stream_seed(spec, sc.scenario.seed, i)) if spec.active else None
        defaults = AgentOptions(uav=i)  # the agent's stream timeout, as agents.process.mission judges it
        agents.append({
            "failsafe": Failsafe(defaults.stream_timeout_s, defaults.stream_resume_s), "law": law,
            "est": PayloadEstimator(gravity_m_s2=g), "stats": AgentStats(), "offboard": False,
            "rx": PayloadStreamReceiver(key, port=0, bind_addr="127.0.0.1", fault=fault), "started": False,
            "mav": mavlink2.MAVLink(None, srcSystem=i + 1, srcComponent=191), "last_rate": 0.0, "last_mon": -1.0,
        })  # fmt: skip
    return agents


def _close_in_process(srv, agents: list[dict], rows: list, out: Path, k: int, wall_s: float) -> None:
    """The server's books and files, each agent's statistics file and the monitoring bus's rows, as a run has them."""
    import numpy as np

    srv.stats.steps, srv.stats.sim_time_s = k, k * srv.dt
    srv.stats.wall_s = wall_s
    srv.stats.lags_ms = [np.zeros(1)]
    srv.close()
    for i, a in enumerate(agents):
        a["stats"].exit_reason = a["stats"].exit_reason or "mission complete"
        (out / "agents").mkdir(parents=True, exist_ok=True)
        summary = a["stats"].summary(dict(a["rx"].counters))
        (out / "agents" / f"uav_{i:02d}.json").write_text(json.dumps(summary, indent=2) + "\n")
        a["rx"].close()
    if rows:
        t_, sysid, name, x, y, z = zip(*rows, strict=True)
        np.savez_compressed(out / "monitor.npz", t_s=np.array(t_), sysid=np.array(sysid), name=np.array(name),
                            xyz=np.stack([x, y, z], -1))  # fmt: skip


def _agent_tick(a, i, t, srv, mission, rows, g, m, sc, force_setpoint, offboard_after, np, mavlink2) -> None:
    """One control tick of agent i on the simulation clock: the agent's estimator, stream-loss rule
    (``Failsafe.stream_ok``), law (``AgentLaw``) and setpoint limits (``force_setpoint``), as
    agents.process.mission composes them; what differs: a lost stream hands over to the autopilot's hold for
    good (the process flies a loaded hold and resumes once the stream is back), and the vehicle's state is read
    directly, not from its telemetry."""
    rx, est, law, stats = a["rx"], a["est"], a["law"], a["stats"]
    ap = srv.autopilots[i]
    if rx.fault is not None:
        rx.release_due(t)  # the fault layer on the simulation clock
    imu, odom = rx.latest_imu, rx.latest_odometry
    if imu is not None:
        est.update_imu_derivative(imu.time_usec * 1e-6, np.asarray(imu.gyro_rad_s))
    meas = est.measurement(odom, imu)
    stream_ok = meas is not None and a["failsafe"].stream_ok(t, odom.arrival_s if odom is not None else None)

    def send(msg) -> None:  # what reaching the autopilot's socket means: its fault layer first (poll releases)
        data = msg.pack(a["mav"])
        a["mav"].seq = (a["mav"].seq + 1) % 256
        link = ap.offboard_link
        if link.fault is not None:
            link.fault.offer(data, t)
        else:
            ap.feed(link, data)

    def set_mode(offboard: bool) -> None:  # DO_SET_MODE: OFFBOARD, or hold (what MAVSDK's start/stop send)
        send(mavlink2.MAVLink_command_long_message(i + 1, 1, 176, 0, 129, *((6, 0) if offboard else (4, 3)), 0, 0,
                                                   0, 0))  # fmt: skip
        a["mode_sent_t"] = t

    # MAVSDK resends a command that got no ACK (0.5 s apart): here, until the vehicle is in the mode
    want = "OFFBOARD" if a["offboard"] else "AUTO_LOITER"
    if a.get("mode_sent_t") is not None and ap.nav_state != want and t - a["mode_sent_t"] >= 0.5:
        set_mode(a["offboard"])
    if not stream_ok:
        if a["offboard"]:
            stats.holds.append({"t_sim": t, "reason": "payload stream lost"})
            a["offboard"] = False
            set_mode(False)
        return
    t_mission = meas.t_s - mission["mission_start_s"]
    if t_mission < 0.0:
        return
    if not a["started"]:
        law.start(meas)
        a["started"] = True
    st = srv.world.vehicles[i].state()
    F, e = law.force(t_mission, meas, 1.0 / sc.sitl.control_rate_hz, st.position_m, st.velocity_m_s)
    acc = force_setpoint(F, m, g, sc.vehicles.max_thrust_N / m, sc.vehicles.max_tilt_deg)
    send(mavlink2.MAVLink_set_position_target_local_ned_message(0, i + 1, 1, 1, 3135, 0, 0, 0, 0, 0, 0,
                                                                *map(float, acc), 0, 0))  # fmt: skip
    stats.setpoints += 1
    stats.setpoint_times.append(t)
    stats.latencies_ms.append((t - imu.arrival_s) * 1e3 if imu is not None else 0.0)
    if not a["offboard"] and stats.setpoints >= offboard_after:
        a["offboard"] = True
        set_mode(True)
    if t - a["last_mon"] >= 0.05 - 1e-9:  # the agent publishes its estimate at 20 Hz
        a["last_mon"] = t
        rows.append((t, i + 1, "est_mrp", *map(float, e[:3])))
        rows.append((t, i + 1, "est_pos", *map(float, e[3:])))
    if t - a["last_rate"] >= 1.0:
        stats.stream_rates_hz.append(rx.rates_hz(t).get("HIGHRES_IMU", 0.0))
        a["last_rate"] = t


def _g(x, fmt: str) -> str:
    width = "".join(c for c in fmt.split(".")[0] if c.isdigit())
    return format("n/a", f">{width}") if x is None else format(x, fmt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the four corner cells, 12 s each")
    ap.add_argument("--in-process", action="store_true", help="the lockstep path in this process (private ports)")
    ap.add_argument(
        "--standard-ports",
        action="store_true",
        help="towline run on the standard SITL ports (default: a free loopback port plan per cell)",
    )
    ap.add_argument("--scenario", default="ch5_three_leaders")
    ap.add_argument("--duration", type=float, default=None, help="mission seconds per cell (default 20, quick 12)")
    ap.add_argument("--jitter-frac", type=float, default=0.25, help="jitter_ms = this x delay_ms (default 0.25)")
    ap.add_argument("--vehicle-link", action="store_true", help="also fault the agent->vehicle links")
    ap.add_argument("--set", action="append", metavar="KEY=VALUE", help="scenario overrides (after its [sitl] ones)")
    ap.add_argument("--drops", help="comma-separated drop probabilities instead of 0,0.05,0.2 (to look further)")
    ap.add_argument("--delays-ms", help="comma-separated delays [ms] instead of 0,20,50")
    ap.add_argument("--out", default=f"runs/network-faults-{time.strftime('%Y%m%d-%H%M%S')}")
    args = ap.parse_args()
    if args.duration is None:
        args.duration = 12.0 if args.quick else 20.0
    drops, delays = (DROPS[::2], DELAYS_MS[::2]) if args.quick else (DROPS, DELAYS_MS)
    if args.drops:
        drops = tuple(float(x) for x in args.drops.split(","))
    if args.delays_ms:
        delays = tuple(float(x) for x in args.delays_ms.split(","))
    cells = [(p, d) for p in drops for d in delays]
    root = Path(args.out)
    rows = []
    for k, (p, d) in enumerate(cells, 1):
        out = root / f"drop{p * 100:g}_delay{d:g}"
        print(f"[{k}/{len(cells)}] drop {p * 100:g} %, delay {d:g} ms (+ jitter {args.jitter_frac * d:g} ms) -> {out}",
              flush=True)  # fmt: skip
        row = (run_cell_in_process if args.in_process else run_cell)(args, p, d, out)
        rows.append(row)
        print(f"        {row['verdict']}; settling {_g(row.get('settling_s'), '.2f')} s, position error "
              f"{_g(row.get('pos_err_m'), '.3f')} m, {row['wall_s']:.0f} s wall", flush=True)  # fmt: skip
    root.mkdir(parents=True, exist_ok=True)
    (root / "results.json").write_text(json.dumps(rows, indent=2) + "\n")
    print()
    print(f"{args.scenario}, {args.duration:g} s per cell, jitter = {args.jitter_frac:g} x delay, "
          + ("in-process lockstep path" if args.in_process else "towline run")
          + (", vehicle links faulted too" if args.vehicle_link else ""))  # fmt: skip
    print(f"{'drop %':>6s} {'delay ms':>8s} {'settle s':>8s} {'pos err m':>9s} {'att err deg':>11s} "
          f"{'consensus s':>11s} {'(attitude)':>10s} {'disagr end':>10s} {'late':>6s} {'rejected':>8s} "
          f"{'fault-dropped':>13s}  agents")  # fmt: skip
    for r in rows:
        print(f"{r['drop'] * 100:6g} {r['delay_ms']:8g} {_g(r.get('settling_s'), '8.2f')} "
              f"{_g(r.get('pos_err_m'), '9.3f')} {_g(r.get('att_err_deg'), '11.2f')} "
              f"{_g(r.get('consensus_s'), '11.2f')} {_g(r.get('consensus_att_s'), '10.2f')} "
              f"{_g(r.get('disagreement_final'), '10.4f')} {_g(r.get('late'), '6d')} {_g(r.get('rejected'), '8d')} "
              f"{_g(r.get('fault_dropped'), '13d')}  {r['verdict']}")  # fmt: skip
    broken = [r for r in rows if r["verdict"] not in ("tracks",)]
    if broken:
        first = min(broken, key=lambda r: (r["drop"], r["delay_ms"]))
        print(f"first cell that does not track: drop {first['drop'] * 100:g} %, delay {first['delay_ms']:g} ms "
              f"({first['verdict']})")  # fmt: skip
    else:
        print("every cell tracks")
    print(f"wrote {root / 'results.json'}")


if __name__ == "__main__":
    main()
