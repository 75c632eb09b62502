"""Real-time factor of every shipped study scenario (simulated s per wall s).

    python benchmarks/study_speed.py [--repeat N] [SCENARIO ...]

Runs each scenario's main run (no benchmark run) ``--repeat`` times in this
process and prints the best and median figure: the machine is shared, the best run
is the one least disturbed. Issue 2's target: ch2_underactuated >= 10x.
"""

from __future__ import annotations

import argparse
import statistics

from mission.catalog import load_scenario, shipped
from mission.study import run_study


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", help="default: every shipped scenario")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    names = args.scenarios or shipped()
    print(f"{'scenario':34s} {'followers':>9s} {'control Hz':>10s} {'sim s':>6s} {'best x':>7s} {'median x':>8s}")
    for name in names:
        sc = load_scenario(name)
        rtf = []
        for _ in range(args.repeat):
            res = run_study(sc, progress=False)
            rtf.append(sc.scenario.duration_s / res.wall_s)
        print(
            f"{name:34s} {sc.agents.n_followers:9d} {sc.rates.control_rate_hz:10.0f} {sc.scenario.duration_s:6.1f} "
            f"{max(rtf):7.1f} {statistics.median(rtf):8.1f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
