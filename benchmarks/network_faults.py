"""Network faults against consensus and tracking (issue 7): one real ``towline run`` per cell.

    python benchmarks/network_faults.py [--quick] [--scenario ch5_three_leaders] [--duration 20]
                                        [--jitter-frac 0.25] [--vehicle-link] [--out runs/faults]

Cells: drop P in {0, 5, 20} % x delay D in {0, 20, 50} ms on every agent's payload stream
(``--fault drop=P,delay_ms=D,jitter_ms=J`` with J = jitter-frac x D, so a delayed stream is
also reordered); ``--vehicle-link`` puts the same fault on the agent->vehicle links as well.
``--quick`` runs the four corner cells for 12 s. Each cell is run sequentially and prints
one progress line; the final table has, per cell: settling time after the step, the final
position and attitude errors, the followers' time to 1 % disagreement (n/a without
followers), what reached the agents (frames late / rejected, datagrams the fault dropped),
and what the agents did (holds and exit reasons): ``tracks`` (settled), ``degraded``
(never inside the settling band but bounded), ``held`` (an agent held on a lost stream) or
``diverged`` (final position error above 1 m or attitude error above 30 deg).

The default ``--set`` overrides are the flyable settings of tests/test_sitl_run.py (elastic
cables leaning outward, 100 Hz control, PX4-like thrust and tilt limits); ``--set`` replaces
them. Uses the standard SITL ports: run it on an otherwise idle machine, one run at a time.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

FLYABLE = [
    "cables.model=elastic",
    "cables.lean=outward",
    "rates.control_rate_hz=100",
    "vehicles.max_thrust_N=100",
    "vehicles.max_tilt_deg=60",
]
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
    sets = [a for o in (args.set or FLYABLE) for a in ("--set", o)]
    cmd = [sys.executable, "-m", "mission.cli", "run", args.scenario, *sets, "--duration", str(args.duration),
           "--out", str(out), *faults]  # fmt: skip
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.duration + 240)
    wall = time.monotonic() - t0
    row = {"drop": drop, "delay_ms": delay_ms, "jitter_ms": jitter, "wall_s": wall, "rc": proc.returncode,
           "command": " ".join(cmd[1:])}  # fmt: skip
    summary_path = out / "summary.json"
    if not summary_path.exists():
        row["verdict"] = f"no summary (exit {proc.returncode}): {proc.stderr.strip().splitlines()[-1:]}"
        return row
    s = json.loads(summary_path.read_text())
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


def _g(x, fmt: str) -> str:
    return "n/a" if x is None else format(x, fmt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the four corner cells, 12 s each")
    ap.add_argument("--scenario", default="ch5_three_leaders")
    ap.add_argument("--duration", type=float, default=None, help="mission seconds per cell (default 20, quick 12)")
    ap.add_argument("--jitter-frac", type=float, default=0.25, help="jitter_ms = this x delay_ms (default 0.25)")
    ap.add_argument("--vehicle-link", action="store_true", help="also fault the agent->vehicle links")
    ap.add_argument("--set", action="append", metavar="KEY=VALUE", help="scenario overrides (replace the defaults)")
    ap.add_argument("--out", default=f"runs/network-faults-{time.strftime('%Y%m%d-%H%M%S')}")
    args = ap.parse_args()
    if args.duration is None:
        args.duration = 12.0 if args.quick else 20.0
    drops, delays = (DROPS[::2], DELAYS_MS[::2]) if args.quick else (DROPS, DELAYS_MS)
    cells = [(p, d) for p in drops for d in delays]
    root = Path(args.out)
    rows = []
    for k, (p, d) in enumerate(cells, 1):
        out = root / f"drop{p * 100:g}_delay{d:g}"
        print(f"[{k}/{len(cells)}] drop {p * 100:g} %, delay {d:g} ms (+ jitter {args.jitter_frac * d:g} ms) -> {out}",
              flush=True)  # fmt: skip
        row = run_cell(args, p, d, out)
        rows.append(row)
        print(f"        {row['verdict']}; settling {_g(row.get('settling_s'), '.2f')} s, position error "
              f"{_g(row.get('pos_err_m'), '.3f')} m, {row['wall_s']:.0f} s wall", flush=True)  # fmt: skip
    root.mkdir(parents=True, exist_ok=True)
    (root / "results.json").write_text(json.dumps(rows, indent=2) + "\n")
    print()
    print(f"{args.scenario}, {args.duration:g} s per cell, jitter = {args.jitter_frac:g} x delay"
          + (", vehicle links faulted too" if args.vehicle_link else ""))  # fmt: skip
    print(f"{'drop %':>6s} {'delay ms':>8s} {'settle s':>8s} {'pos err m':>9s} {'att err deg':>11s} "
          f"{'consensus s':>11s} {'late':>6s} {'rejected':>8s} {'fault-dropped':>13s}  agents")  # fmt: skip
    for r in rows:
        print(f"{r['drop'] * 100:6g} {r['delay_ms']:8g} {_g(r.get('settling_s'), '8.2f')} "
              f"{_g(r.get('pos_err_m'), '9.3f')} {_g(r.get('att_err_deg'), '11.2f')} "
              f"{_g(r.get('consensus_s'), '11.2f')} {_g(r.get('late'), '6d')} {_g(r.get('rejected'), '8d')} "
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
