"""Does the simulation server keep real time? (issue 4's target: the 13-vehicle
``ch5_three_leaders_ten_followers_6dof`` with JSBSim vehicles hovering under hold holds
real-time factor >= 0.98, step lag p99 < 5 ms and max < 50 ms on a 2-core machine.)

    python benchmarks/sim_realtime.py [--seconds 20] [--vehicle jsbsim] [SCENARIO ...]

Runs the server in this process, paced to the wall clock, with nothing else connected
(the vehicles hold), and prints the real-time factor, the step lag percentiles and the
unpaced cost per physics step. Uses the standard ports: run it on an idle machine.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from mission.catalog import load_scenario
from sim_bridge.server import SimServer
from sim_bridge.server_options import ServerOptions
from towline.keys import generate_key


def measure(name: str, vehicle: str, seconds: float, realtime: bool) -> dict:
    sc = load_scenario(name, [f"vehicles.model={vehicle}"], sitl=True)  # as towline sim loads it
    with tempfile.TemporaryDirectory() as d:
        srv = SimServer(
            sc,
            ServerOptions(vehicle=vehicle, key=generate_key(), out_dir=Path(d), duration_s=seconds, realtime=realtime),
        )
        step, costs = srv.step, []

        def timed(k):
            t = time.perf_counter()
            step(k)
            costs.append(time.perf_counter() - t)

        srv.step = timed
        st = srv.run()
    st["n_vehicles"] = len(srv.world.vehicles)
    st["dt_ms"] = sc.rates.physics_dt_s * 1e3
    st["cost_us_p50"] = statistics.median(costs) * 1e6
    return st


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", default=["free_flight", "ch5_three_leaders_ten_followers_6dof"])
    ap.add_argument("--vehicle", default=None, help="point or jsbsim (default: both)")
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    vehicles = [args.vehicle] if args.vehicle else ["point", "jsbsim"]
    print(f"{'scenario':40s} {'vehicle':7s} {'n':>3s} {'dt ms':>5s} {'RTF':>6s} {'lag p50':>8s} {'lag p99':>8s} "
          f"{'lag max':>8s} {'step us':>8s}")  # fmt: skip
    for name in args.scenarios:
        for v in vehicles:
            st = measure(name, v, args.seconds, realtime=True)
            print(
                f"{name:40s} {v:7s} {st['n_vehicles']:3d} {st['dt_ms']:5.1f} {st['realtime_factor']:6.3f} "
                f"{st['step_lag_ms_p50']:8.2f} {st['step_lag_ms_p99']:8.2f} {st['step_lag_ms_max']:8.2f} "
                f"{st['cost_us_p50']:8.0f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
