"""Agent loop latency and where real time breaks as the followers grow (issue 5).

    python benchmarks/agent_scaling.py [--followers 10 25 50] [--duration 20] [--scenario NAME]

For each follower count it runs the full SITL (``towline run``: one server, one agent process per UAV,
real time) of ``ch5_three_leaders_ten_followers`` with ``agents.n_followers=N`` and prints, from the
run's ``summary.json`` and the agents' own statistics:

- the agent loop latency (arrival of the payload sample the loop used -> its setpoint sent) p50/p99,
- the setpoint rate p50 (median over agents of each agent's 1 s windows) and the worst agent's p50,
- the server's real-time factor and step lag p99,
- the CPU an agent costs (process, and the control loop's parts: receive, estimate, laws, setpoint,
  monitor; the rest is asyncio and MAVSDK), averaged over agents,
- the final payload errors,

and says where real time breaks: the first count whose agents fall below 95 Hz (p50) or whose server
falls below a real-time factor of 0.98.  Uses the standard SITL ports: run it on an otherwise idle
machine (each run takes the mission duration plus the agents' start-up).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def run_one(scenario: str, n_followers: int, duration_s: float, out: Path) -> dict:
    argv = [sys.executable, "-m", "mission.cli", "run", scenario, "--set", f"agents.n_followers={n_followers}",
            "--duration", str(duration_s), "--out", str(out), "--ready-timeout", "600"]  # fmt: skip
    t0 = time.monotonic()
    proc = subprocess.run(argv, capture_output=True, text=True)
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        tail = (proc.stdout + proc.stderr).strip().splitlines()[-3:]
        return {"n_followers": n_followers, "error": " | ".join(tail), "wall_s": wall}
    s = json.loads((out / "summary.json").read_text())
    agents = [json.loads(p.read_text()) for p in sorted((out / "agents").glob("uav_*.json"))]
    cpus = [a["cpu"] for a in agents if a.get("cpu")]
    parts = {}
    if cpus:
        for k in cpus[0]["loop_percent"]:
            parts[k] = statistics.fmean(c["loop_percent"][k] for c in cpus)
    rates = [a["setpoint_rate_hz_p50"] for a in agents]
    return {
        "n_followers": n_followers,
        "agents": len(agents),
        "latency_p50_ms": s["sitl"]["agent_loop_latency_ms_p50"],
        "latency_p99_ms": s["sitl"]["agent_loop_latency_ms_p99"],
        "rate_p50_hz": s["sitl"]["setpoint_rate_hz_p50"],
        "rate_worst_agent_hz": min(rates) if rates else None,
        "server_rtf": s["sitl"]["realtime_factor"],
        "step_lag_p99_ms": s["sitl"]["step_lag_ms_p99"],
        "agent_cpu_percent": statistics.fmean(c["process_percent"] for c in cpus) if cpus else None,
        "agent_loop_parts_percent": parts,
        "final_position_error_m": s["payload"]["final_position_error_m"],
        "final_attitude_error_deg": s["payload"]["final_attitude_error_deg"],
        "wall_s": wall,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--followers", type=int, nargs="+", default=[10, 25, 50])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--scenario", default="ch5_three_leaders_ten_followers")
    ap.add_argument("--json", type=Path, help="also write the rows here")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for n in args.followers:
            print(f"running {args.scenario} with {n} followers ({n + 3} agent processes) ...", flush=True)
            rows.append(run_one(args.scenario, n, args.duration, Path(d) / f"f{n}"))
            print("  " + json.dumps(rows[-1]), flush=True)
    print()
    print(f"{'followers':>9} {'agents':>6} {'lat p50':>8} {'lat p99':>8} {'rate p50':>8} {'worst':>6} {'RTF':>6} "
          f"{'lag p99':>8} {'agent CPU':>9}  loop parts % (receive/estimate/laws/setpoint/monitor)"
          "  final error")  # fmt: skip
    broke = None
    for r in rows:
        if "error" in r:
            print(f"{r['n_followers']:9d}  failed: {r['error']}")
            broke = broke or r["n_followers"]
            continue
        p = r["agent_loop_parts_percent"]
        parts = "/".join(f"{p[k]:.1f}" for k in ("receive", "estimate", "laws", "setpoint", "monitor")) if p else "n/a"
        print(f"{r['n_followers']:9d} {r['agents']:6d} {r['latency_p50_ms']:7.1f}ms {r['latency_p99_ms']:7.1f}ms "
              f"{r['rate_p50_hz']:7.0f}Hz {r['rate_worst_agent_hz']:5.0f} {r['server_rtf']:6.3f} "
              f"{r['step_lag_p99_ms']:7.1f}ms {r['agent_cpu_percent']:8.1f}%  {parts:52s} "
              f"{r['final_position_error_m']:.3f} m / {r['final_attitude_error_deg']:.1f} deg")  # fmt: skip
        if broke is None and (r["rate_p50_hz"] < 95.0 or r["server_rtf"] < 0.98):
            broke = r["n_followers"]
    print()
    if broke is None:
        print("real time holds for every follower count measured")
    else:
        print(f"real time breaks at {broke} followers ({broke + 3} agent processes) on this machine: agents below "
              "95 Hz or the server below a real-time factor of 0.98 (the server runs at normal priority, the agents "
              "niced, so the agents fall behind first)")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
