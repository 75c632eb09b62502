"""What the model-based laws tolerate: a wrong payload model (issue 7).

    python benchmarks/model_error.py [--scenario NAME ...] [--duration S]

The agents' laws run on a payload model with the mass and the inertia off by +-20 % and the CoG off by
5 cm (``[model_error]`` of the scenario; ``agents.laws.setup.believed``), the physics on the truth.  Each
case is a lockstep study (the same laws and observers as the SITL agents, no sensor noise) and the
table prints the final errors, the settling time and the largest offset during the last 5 s.

What to expect: the laws compensate gravity and the Coriolis terms with the model (the (C + G)/n share of
every agent, 2-3/4-1); a wrong mass leaves a static force error the followers cannot see (a payload at
rest tells them the error is zero), so only the leaders' share K_l of the gain answers it:
offset ~ dW / (m K_l), with K_l = K_sum n_l / n.  Ten followers divide K_l by 13/3.
"""

from __future__ import annotations

import argparse

import numpy as np

from mission.catalog import load_scenario
from mission.metrics import summarize
from mission.study import run_study

CASES = [
    ("true model", []),
    ("mass +20 %", ["model_error.mass_scale=1.2"]),
    ("mass -20 %", ["model_error.mass_scale=0.8"]),
    ("inertia +20 %", ["model_error.inertia_scale=1.2"]),
    ("inertia -20 %", ["model_error.inertia_scale=0.8"]),
    ("CoG 5 cm off (x)", ["model_error.cog_error_m=[0.05,0,0]"]),
    ("CoG 5 cm off (y)", ["model_error.cog_error_m=[0,0.05,0]"]),
]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", nargs="+", default=["ch5_three_leaders", "ch5_three_leaders_ten_followers"])
    ap.add_argument("--duration", type=float, default=30.0)
    args = ap.parse_args()
    print(f"{'scenario':32s} {'case':18s} {'final pos m':>11s} {'final att deg':>13s} {'settling s':>10s} "
          f"{'last 5 s max pos m':>18s}")  # fmt: skip
    for name in args.scenario:
        for label, ov in CASES:
            sc = load_scenario(name, [*ov, f"scenario.duration_s={args.duration}"])
            res = run_study(sc, progress=False)
            s = summarize(res)
            last = res.t_s >= res.t_s[-1] - 5.0
            pos_err = np.linalg.norm(res.state[last, 4:7] - res.ref[last, 3:], axis=-1).max()
            st = s["payload"]["settling_time_s"]
            print(f"{name:32s} {label:18s} {s['payload']['final_position_error_m']:11.4f} "
                  f"{s['payload']['final_attitude_error_deg']:13.3f} {'-' if st is None else f'{st:.2f}':>10s} "
                  f"{pos_err:18.4f}", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
