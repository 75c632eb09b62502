"""``towline sweep`` throughput against workers, the overhead per run, and a 10,000-run projection.

    python benchmarks/sweep_scaling.py [--scenario S] [--runs N] [--duration S] [--workers 1,2] [--dask]

For each worker count: a sweep of ``--runs`` runs (the scenario over seeds, in a fresh directory) on the
local process pool, and with ``--dask`` on a Dask cluster of that many workers started on loopback
(``mission.sweep_engines.LocalDaskCluster``). Per run it reports the study itself (``timing.wall_s``,
the closed loop), the run in its worker (``run_wall_s``: loading the scenario, the study, the summary),
and the overhead of the engine: ``workers x sweep wall / runs - run_wall_s`` (scheduling, pickling
the task and the row, the row appended to runs.jsonl and fsynced, the progress). The projection of a
10,000-run sweep is that many runs at the best measured rate.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

from mission.sweep import build_spec, expand, run_sweep
from mission.sweep_engines import DaskCluster, LocalDaskCluster, LocalPool, default_workers


def measure(spec, engine, out: Path) -> dict:
    t0 = time.perf_counter()
    res = run_sweep(spec, out, engine, progress=False, figures=False)
    wall = time.perf_counter() - t0
    from mission.sweep import read_table

    rows = read_table(res.table)
    assert res.n_computed == len(rows) and res.n_failed == 0, f"{res.n_failed} runs failed"
    run = statistics.mean(r["run_wall_s"] for r in rows)
    study = statistics.mean(r["timing.wall_s"] for r in rows)
    return {"wall_s": wall, "runs_per_s": len(rows) / wall, "run_s": run, "study_s": study, "n": len(rows)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="ch2_underactuated")
    ap.add_argument("--runs", type=int, default=40, help="runs per measurement (default 40)")
    ap.add_argument("--duration", type=float, help="simulated seconds per run (default: the scenario's)")
    ap.add_argument("--workers", default=",".join(str(w) for w in sorted({1, default_workers()})))
    ap.add_argument("--dask", action="store_true", help="also on a local Dask cluster (needs the cluster extra)")
    args = ap.parse_args()
    workers = [int(w) for w in args.workers.split(",")]
    print(f"load average at the start: {', '.join(f'{x:.1f}' for x in os.getloadavg())} ({os.cpu_count()} cores)")
    results = []
    with tempfile.TemporaryDirectory(prefix="sweep-scaling-") as tmp:
        # one warm-up run: numba's cache loaded, the scenario's code paths imported
        warm = build_spec(args.scenario, seed_list=[10_000], duration_s=args.duration)
        run_sweep(warm, Path(tmp) / "warm", LocalPool(1), progress=False, figures=False)
        for engine_name in ["local"] + (["dask"] if args.dask else []):
            for w in workers:
                seeds = list(range(1 + len(results) * args.runs, 1 + (len(results) + 1) * args.runs))
                spec = build_spec(args.scenario, seed_list=seeds, duration_s=args.duration)
                assert len(expand(spec)) == args.runs
                out = Path(tmp) / f"{engine_name}-{w}"
                if engine_name == "local":
                    m = measure(spec, LocalPool(w), out)
                else:
                    with LocalDaskCluster(Path(tmp) / f"dask-{w}", w) as cluster:
                        engine = DaskCluster(cluster.address)
                        try:
                            engine.client.wait_for_workers(w, timeout=60)
                            measure(warm, engine, Path(tmp) / f"warm-dask-{w}")  # the workers' numba cache
                            m = measure(spec, engine, out)
                        finally:
                            engine.close()
                m.update(engine=engine_name, workers=w)
                results.append(m)
    sc_dur = args.duration
    print(f"{args.scenario}, {args.runs} runs per line" + (f", {sc_dur:g} s simulated each" if sc_dur else ""))
    print(f"{'engine':7s} {'workers':>7s} {'runs/s':>7s} {'study s':>8s} {'run s':>7s} {'overhead/run s':>14s} "
          f"{'vs first':>8s}")  # fmt: skip
    base = {}
    for m in results:
        overhead = m["workers"] * m["wall_s"] / m["n"] - m["run_s"]
        base.setdefault(m["engine"], m["runs_per_s"])  # the engine's first line (fewest workers)
        up = m["runs_per_s"] / base[m["engine"]]
        print(f"{m['engine']:7s} {m['workers']:7d} {m['runs_per_s']:7.2f} {m['study_s']:8.3f} {m['run_s']:7.3f} "
              f"{overhead:14.4f} {up:8.2f}")  # fmt: skip
    best = max(results, key=lambda m: m["runs_per_s"])
    s = 10_000 / best["runs_per_s"]
    print(f"projected 10,000-run sweep at the best rate ({best['engine']}, {best['workers']} workers): "
          f"{s / 3600:.2f} h ({s:.0f} s); a cluster of W such workers: /W while the overhead stays small")  # fmt: skip
    print(f"load average at the end: {', '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
