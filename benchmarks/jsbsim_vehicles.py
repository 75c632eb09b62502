"""Steps per second of ``JsbsimVehicle`` at dt = 1 ms, hovering: 1 vehicle and 13 in lockstep, and where a step's
time goes (JSBSim's ``FGFDMExec.run`` vs our Python + numba inner loops).

    python benchmarks/jsbsim_vehicles.py [--steps N] [--repeat R]

Each case flies airborne vehicles under a hover command with a cable force that changes every step (so the three
cable-force property writes are paid, as in the server).  "step" is ``vehicle.step``; "step+state" adds the
``state()`` call a server makes every step; "new cmd" builds a new ``VehicleCommand`` every step (the
``limit_force`` path).  The best of ``--repeat`` runs is printed (the machine is shared).  Target: the server steps
13 of these per 1 ms in real time on 2 cores with other work, so one step must cost well under 40 us.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sim_bridge.physics.inner_loops import rate_control
from sim_bridge.physics.jsbsim_vehicle import JsbsimVehicle
from sim_bridge.vehicles import VehicleCommand

DT = 0.001
HOVER = VehicleCommand(np.array([0.0, 0.0, -9.81]), 0.0, True)


def fleet(n: int) -> list[JsbsimVehicle]:
    vs = [JsbsimVehicle(position_m=(2.0 * i, 0.0, -10.0), seed=i) for i in range(n)]
    for v in vs:
        v.step(DT, HOVER, np.zeros(3))  # compile / warm up
    return vs


def time_steps(vs, steps: int, with_state: bool, new_cmd: bool) -> float:
    """Seconds per vehicle-step."""
    ext = [np.array([0.0, 0.0, 0.0]) + 1e-3 * k for k in range(16)]
    cmds = [VehicleCommand(np.array([0.0, 0.0, -9.81 - 1e-6 * k]), 0.0, True) for k in range(16)]
    t0 = time.perf_counter()
    for k in range(steps):
        e = ext[k & 15]
        c = cmds[k & 15] if new_cmd else HOVER
        for v in vs:
            v.step(DT, c, e)
            if with_state:
                v.state()
    return (time.perf_counter() - t0) / (steps * len(vs))


def split(v: JsbsimVehicle, steps: int) -> tuple[float, float, float]:
    """Seconds per call of JSBSim's run, of the numba kernel, and of the 6 property reads."""
    run, p, s, meas = v.fdm.run, v._p, v._s, v._meas
    t0 = time.perf_counter()
    for _ in range(steps):
        run()
    t_run = (time.perf_counter() - t0) / steps
    t0 = time.perf_counter()
    for _ in range(steps):
        rate_control(p, s, *meas)
    t_kernel = (time.perf_counter() - t0) / steps
    t0 = time.perf_counter()
    for _ in range(steps):
        v._measure()
    t_read = (time.perf_counter() - t0) / steps
    return t_run, t_kernel, t_read


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000, help="lockstep steps per run")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print(f"JsbsimVehicle, dt = {DT * 1e3:g} ms, hovering; best of {args.repeat} runs of {args.steps} steps")
    for n in (1, 13):
        vs = fleet(n)
        for label, ws, nc in (("step", False, False), ("step+state", True, False), ("step new cmd", False, True)):
            best = min(time_steps(vs, args.steps, ws, nc) for _ in range(args.repeat))
            per_lockstep = best * n
            print(
                f"  {n:2d} vehicle(s)  {label:<13s} {best * 1e6:6.2f} us/vehicle-step  {1 / best:9.0f} vehicle-steps/s"
                f"  {1 / per_lockstep:8.0f} lockstep steps/s  (real time needs 1000)"
            )
    v = fleet(1)[0]
    t_run, t_kernel, t_read = min((split(v, args.steps) for _ in range(args.repeat)), key=lambda x: x[0])
    t_step = min(time_steps([v], args.steps, False, False) for _ in range(args.repeat))
    print(
        f"  split of one step ({t_step * 1e6:.2f} us): JSBSim run {t_run * 1e6:.2f} us,"
        f" ours {(t_step - t_run) * 1e6:.2f} us = numba kernel {t_kernel * 1e6:.2f}"
        f" + 6 property reads {t_read * 1e6:.2f}"
        f" + 4 rotor writes, cable writes, velocity reads and Python glue"
        f" {(t_step - t_run - t_kernel - t_read) * 1e6:.2f}"
    )


if __name__ == "__main__":
    main()
