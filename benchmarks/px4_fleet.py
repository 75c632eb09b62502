"""What a fleet of real PX4 v1.16 SITL instances costs: real-time factor, setpoint rates and CPU per process.

    python benchmarks/px4_fleet.py [--px4 BUILD] [--duration 20] [--runs 3:0 3:3 3:10] [--scenario NAME]

Each ``L:F`` runs ``towline run SCENARIO --autopilot px4`` with L leaders and F followers (the scenario's
leaders; ``agents.n_followers=F``) for ``--duration`` seconds of mission, inside a network namespace of its own
when run as root, and samples every process of the run once a second from /proc (utime + stime): the server,
each PX4, each agent, the launcher.  It prints, per run, the server's real-time factor and step lag, the agents'
setpoint rate (p50 over agents, and the worst), the CPU each kind of process costs (cores, averaged over the
mission window), and the payload's final error; and says where real time breaks (real-time factor < 0.98 or
setpoints < 95 Hz).  The PX4 build: ``--px4``, else $TOWLINE_PX4_BUILD, else ../shared/px4-sitl-v1.16.0.
Run it on an otherwise idle machine: the figures are the machine's.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mission.netns import Netns

REPO = Path(__file__).resolve().parents[1]
CLK_TCK = os.sysconf("SC_CLK_TCK")


def _kind(cmd: list[str]) -> str | None:
    """Which part of a run a process is, from its command line (None: not one of ours)."""
    if not cmd:
        return None
    if cmd[0].endswith("/px4") or Path(cmd[0]).name == "px4":
        return "px4"
    if "mission.cli" in cmd or any(c.endswith("/towline") for c in cmd[:2]):
        sub = next((c for c in cmd if c in ("sim", "agent", "run")), None)
        return {"sim": "server", "agent": "agent", "run": "launcher"}.get(sub or "")
    return None


def _sample(out: Path) -> dict[int, tuple[str, float]]:
    """pid -> (kind, CPU seconds so far) of every process whose command line names ``out``."""
    found = {}
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            raw = Path(f"/proc/{pid}/cmdline").read_bytes()
            if str(out).encode() not in raw:
                continue
            cmd = raw.decode(errors="replace").split("\0")
            stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        kind = _kind(cmd)
        if kind is not None:
            found[int(pid)] = (kind, (int(stat[11]) + int(stat[12])) / CLK_TCK)
    return found


def run_one(build: Path, scenario: str, leaders: int, followers: int, duration_s: float, out: Path) -> dict:
    first: dict[int, tuple[str, float, float]] = {}  # pid -> (kind, cpu, wall) at the mission's start
    last: dict[int, tuple[str, float, float]] = {}
    out.parent.mkdir(parents=True, exist_ok=True)
    log_path = out.parent / f"{out.name}.log"
    with Netns(f"tl-fleet-{os.getpid()}") as ns, log_path.open("w") as log_file:
        argv = [*ns.prefix(), sys.executable, "-m", "mission.cli", "run", scenario, "--autopilot", "px4",
                "--px4", str(build), "--set", f"agents.n_leaders={leaders}", "--set", f"agents.n_followers={followers}",
                "--duration", str(duration_s), "--out", str(out), "--ready-timeout", "900"]  # fmt: skip
        t0 = time.monotonic()
        proc = subprocess.Popen(argv, cwd=REPO, stdout=log_file, stderr=subprocess.STDOUT, text=True)
        try:
            while proc.poll() is None:
                now = time.monotonic()
                started = (out / "mission.json").exists()
                for pid, (kind, cpu) in _sample(out).items():
                    if started and pid not in first:
                        first[pid] = (kind, cpu, now)
                    last[pid] = (kind, cpu, now)
                print(f"\r  {leaders}+{followers}: {now - t0:5.0f} s wall, {'mission' if started else 'start-up'}   ",
                      end="", flush=True, file=sys.stderr)  # fmt: skip
                time.sleep(1.0)
        finally:
            if proc.poll() is None:
                proc.terminate()
                proc.wait()
    log = log_path.read_text(errors="replace")
    print(file=sys.stderr)
    if not (out / "summary.json").exists():
        return {"error": log.strip().splitlines()[-3:]}
    s = json.loads((out / "summary.json").read_text())
    cores: dict[str, list[float]] = {}
    for pid, (kind, cpu0, w0) in first.items():
        kind, cpu1, w1 = last[pid]
        if w1 - w0 > 1.0:
            cores.setdefault(kind, []).append((cpu1 - cpu0) / (w1 - w0))
    agents = [json.loads(p.read_text()) for p in sorted((out / "agents").glob("uav_*.json"))]
    rates = [a.get("setpoint_rate_hz_p50") for a in agents if a.get("setpoint_rate_hz_p50") is not None]
    return {
        "vehicles": leaders + followers,
        "realtime_factor": s["timing"]["realtime_factor"],
        "step_lag_ms_p99": s["sitl"].get("step_lag_ms_p99"),
        "setpoint_rate_hz_p50": s["sitl"].get("setpoint_rate_hz_p50"),
        "setpoint_rate_hz_worst_agent": min(rates) if rates else None,
        "cores_per_process": {k: sum(v) / len(v) for k, v in cores.items()},
        "cores_total": {k: sum(v) for k, v in cores.items()},
        "final_position_error_m": s["payload"]["final_position_error_m"],
        "final_attitude_error_deg": s["payload"]["final_attitude_error_deg"],
        "px4_unhappy": (s.get("px4") or {}).get("unhappy"),
        "failed": s.get("failed") or s["sitl"].get("agents_failed"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    shared = REPO.parent / "shared" / "px4-sitl-v1.16.0"
    ap.add_argument("--px4", default=os.environ.get("TOWLINE_PX4_BUILD") or str(shared), help="PX4 SITL build")
    ap.add_argument("--scenario", default="ch5_three_leaders_6dof")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--runs", nargs="*", default=["3:0", "3:3"], help="L:F leaders and followers per run")
    ap.add_argument("--json", help="also write the figures here")
    a = ap.parse_args()
    results = []
    with tempfile.TemporaryDirectory(prefix="px4_fleet_") as tmp:
        for spec in a.runs:
            leaders, followers = (int(x) for x in spec.split(":"))
            r = run_one(Path(a.px4), a.scenario, leaders, followers, a.duration, Path(tmp) / spec.replace(":", "_"))
            results.append({"run": spec, **r})
            if "error" in r:
                print(f"{spec}: failed: {' | '.join(r['error'])}")
                continue
            per = ", ".join(f"{k} {v:.2f}" for k, v in sorted(r["cores_per_process"].items()))
            tot = ", ".join(f"{k} {v:.2f}" for k, v in sorted(r["cores_total"].items()))
            print(f"{spec}: {r['vehicles']} PX4s, real-time factor {r['realtime_factor']:.3f}, step lag p99 "
                  f"{r['step_lag_ms_p99']:.1f} ms, setpoints p50 {r['setpoint_rate_hz_p50']:.0f} Hz "
                  f"(worst agent {r['setpoint_rate_hz_worst_agent']}), final {r['final_position_error_m']:.3f} m / "
                  f"{r['final_attitude_error_deg']:.2f} deg")  # fmt: skip
            print(f"    cores per process: {per}")
            print(f"    cores in all:      {tot}")
            broke = r["realtime_factor"] < 0.98 or (r["setpoint_rate_hz_p50"] or 0) < 95.0
            if broke:
                print("    real time breaks here (real-time factor < 0.98 or setpoints < 95 Hz)")
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
