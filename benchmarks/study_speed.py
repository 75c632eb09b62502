"""Real-time factor of every shipped study scenario (simulated s per wall s), against issue 18's targets.

    python benchmarks/study_speed.py [--repeat N] [--python] [SCENARIO ...]

Runs each scenario's main run (no benchmark run) ``--repeat`` times in this process and prints the best
and median figure: the machine is shared, the best run is the one least disturbed. ``--python`` also
times each study through the step-by-step Python loop (``run_study(compiled=False)``, the loop before the
compiled one) in the same process, for a before/after on the same machine and load.  Every shipped scenario runs
the compiled loop (chapter 6's winch leader too since issue 18; only its MRP torque law, B-95, keeps the Python
loop: ``mission.towing_study.compiles``).
Targets (issue 18, median, 2 cores): chapters 2-4 >= 100x, chapters 5-6 >= 50x. Scenarios without a
payload (free_flight) have no study and are left out.
"""

from __future__ import annotations

import argparse
import os
import statistics

from mission.catalog import load_scenario, shipped
from mission.study import run_study


def target(sc) -> float:
    return 50.0 if sc.towed else 100.0


def rtf(sc, repeat: int, compiled: bool) -> list[float]:
    out = []
    for _ in range(repeat):
        res = run_study(sc, progress=False, compiled=compiled)
        out.append(sc.scenario.duration_s / res.wall_s)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", help="default: every shipped scenario with a payload")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--python", action="store_true", help="also time the step-by-step Python loop")
    args = ap.parse_args()
    names = args.scenarios or shipped()
    print(f"load average at the start: {', '.join(f'{x:.1f}' for x in os.getloadavg())} ({os.cpu_count()} cores)")
    head = f"{'scenario':38s} {'followers':>9s} {'ctrl Hz':>7s} {'sim s':>6s} {'best x':>7s} {'median x':>8s} "
    head += f"{'target':>7s}"
    print(head + ("  python loop median x" if args.python else ""))
    for name in names:
        sc = load_scenario(name)
        if sc.free_flight:
            continue
        r = rtf(sc, args.repeat, True)
        med = statistics.median(r)
        line = (f"{name:38s} {sc.agents.n_followers:9d} {sc.rates.control_rate_hz:7.0f} {sc.scenario.duration_s:6.1f} "
                f"{max(r):7.1f} {med:8.1f} {'>=' + format(target(sc), '.0f'):>7s}"
                f"{'' if med >= target(sc) else ' (below)'}")  # fmt: skip
        if args.python:
            line += f"  {statistics.median(rtf(sc, args.repeat, False)):8.1f}"
        print(line, flush=True)
    print(f"load average at the end: {', '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
