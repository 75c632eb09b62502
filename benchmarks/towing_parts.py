"""Where a chapter 5-6 study's control period goes: the compiled loop's parts timed one by one (us per call).

    python benchmarks/towing_parts.py [SCENARIO ...]      (default: the two ten-follower studies)

A profiler sees the compiled loop (``mission.towing_loop``) as ten calls, so this times its two big parts apart,
at the state a short run of the scenario ends in: the cable law of every single cable (``cable_commands_kernel``,
what ``agents.laws.towing.cable_commands`` runs for each agent) and the physics between two control instants
(``towing_rk4_step``: ``physics_steps_per_control`` RK4 steps with the rigid projections), beside the whole loop's
time per control period from a full run.  Each figure is the best of five batches (the machine is shared).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from agents.laws.setup import believed, cable_agents
from agents.laws.towing import cable_commands_kernel
from agents.laws.winch import build_winch_leader
from mission.catalog import load_scenario
from mission.study import run_study
from mission.towing_study import towing_spec
from sim_bridge.physics import towing
from sim_bridge.physics.towing_kernels import towing_rk4_step
from towline.attitude import quat_to_dcm, quat_to_mrp


def best_us(fn, *args, n: int = 500) -> float:
    fn(*args)
    out = []
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(n):
            fn(*args)
        out.append((time.perf_counter() - t) / n * 1e6)
    return min(out)


def parts(name: str) -> tuple[int, float, float, float]:
    """(single cables, cable law us, physics us, whole loop us) per control period of scenario ``name``."""
    sc = load_scenario(name)
    res = run_study(load_scenario(name, ["scenario.duration_s=2"]), progress=False)
    winch = build_winch_leader(sc) if sc.agents.leader_kind == "winch" else None
    spec = towing_spec(sc, False, winch)
    L, n = towing.layout(spec), spec.n
    x = np.zeros(L.size)
    x[L.payload] = res.state[-1]
    x[L.uav_pos] = res.towing.uav_pos[-1].ravel()
    x[L.uav_vel] = np.tile(res.state[-1][10:13], n)
    if winch is not None:
        x[L.leader] = np.concatenate([res.towing.leader_body_pose[-1], np.zeros(3), res.state[-1][10:13]])
    x, _, _ = towing.project(spec, x)
    st = towing.unpack(spec, x)
    ca = cable_agents(believed(sc))
    R, sigma = quat_to_dcm(st.payload_q), quat_to_mrp(st.payload_q)
    nu = np.concatenate([st.payload_omega, st.payload_v])
    e = np.ascontiguousarray(np.tile(res.leader_error6[-1], (n, 1)))
    rate = np.ascontiguousarray(np.tile(nu, (n, 1)))
    nd, ndd, out, lengths = np.empty((n, 6)), np.empty((n, 6)), np.empty((10, n, 3)), np.empty(n)
    D, pc, P, inertia, scal = ca.kernel_constants
    law = best_us(cable_commands_kernel, R, sigma, nu, st.payload_r.copy(), e, rate, st.uav_pos.copy(),
                  st.uav_vel.copy(), True, nd, ndd, ca.zeta, ca.K, ca.zeta_sum, ca.k_sum, D, pc, P, inertia,
                  ca.uav_mass_kg, ca.cable_length_m, scal, out, lengths)  # fmt: skip
    z = np.zeros(3)
    F = np.ascontiguousarray(res.towing.uav_force[-1])
    f_l, t_w = z, z  # the winch leader's last body force and winch tensions (its torque is not recorded: 0)
    if winch is not None:
        f_l, t_w = res.towing.leader_uav_force[-1, 0].copy(), res.towing.winch_tension[-1].copy()
    rates = (sc.rates.physics_dt_s, sc.rates.physics_steps_per_control)
    phys = best_us(towing_rk4_step, x, *spec.kernel_args, F, f_l, z, t_w, *rates, float(spec.projection_tol),
                   towing.PROJECTION_MAX_ITER)  # fmt: skip
    full = run_study(sc, progress=False)
    return n, law, phys, full.wall_s / full.t_s.size * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = ["ch5_three_leaders_ten_followers", "ch6_single_leader_ten_followers"]
    ap.add_argument("scenarios", nargs="*", default=default)
    args = ap.parse_args()
    print(f"load average at the start: {', '.join(f'{x:.1f}' for x in os.getloadavg())} ({os.cpu_count()} cores)")
    print(f"{'scenario':36s} {'cables':>6s} {'cable law us':>12s} {'physics us':>10s} {'whole loop us':>13s}")
    for name in args.scenarios:
        n, law, phys, full = parts(name)
        print(f"{name:36s} {n:6d} {law:12.1f} {phys:10.1f} {full:13.1f}", flush=True)


if __name__ == "__main__":
    main()
