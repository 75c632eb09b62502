"""Microseconds per ``towing.step`` call (dt = 1 ms, n_sub = 1), rigid and elastic cables, n = 3, 13, 25 UAVs,
with and without the chapter 6 leader body.

    python benchmarks/physics_speed.py [--steps N] [--repeat R]

Each case steps a hanging payload (App. C geometry: disc r = 1.59 m, 10 kg, CoG offset [0.1, 0, 0], 1 kg UAVs on
1 m cables leaning 45 deg outward) under hover forces plus noise, through the public ``step`` (Python call
overhead included: that is what the lockstep study pays).  The best of ``--repeat`` runs is printed (the machine is
shared, the best run is the least disturbed).  Target: n = 13 rigid well under 60 us (a 1 kHz study at >= 5x real
time leaves 200 us per step for everything).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sim_bridge.physics import towing
from towline.payload import PayloadModel, disc_attachment_points
from towline.winch_geometry import LeaderBodySpec

INERTIA = np.diag([6.333, 6.333, 12.665])


def case(n: int, model: str, with_leader: bool):
    """A spec, its hanging initial state and the held UAV hover forces."""
    p = disc_attachment_points(n, 1.59, [0.1, 0.0, 0.0])
    payload = PayloadModel(10.0, INERTIA, p)
    leader = None
    leader_state = None
    if with_leader:
        wp = disc_attachment_points(3, 0.5, [0.0, 0.0, 0.0], phase_slots=3)
        leader = LeaderBodySpec(2.0, np.diag([0.05, 0.05, 0.09]), wp * 0.4, wp)
        leader_state = np.zeros(13)
        leader_state[0] = 1.0
        leader_state[4:7] = [0.0, 0.0, -2.0]
    spec = towing.TowingSpec(
        payload, np.ones(n), np.ones(n), cable_model=model, stiffness_N_m=2e4, damping_N_s_m=50.0, leader=leader
    )
    radial = p - p.mean(axis=0)
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    eta = (radial + np.array([0.0, 0.0, -1.0])) / np.sqrt(2.0)
    uav = p + eta
    x = towing.initial_state(spec, [1.0, 0, 0, 0], np.zeros(3), np.zeros(3), np.zeros(3), uav, np.zeros((n, 3)),
                             leader_state)  # fmt: skip
    hover = np.zeros((n, 3))
    hover[:, 2] = -(1.0 + 10.0 / n) * 9.81
    hover[:, :2] = 0.5 * 9.81 * 10.0 / n * radial[:, :2]
    return spec, x, hover


def time_case(n: int, model: str, with_leader: bool, steps: int, repeat: int) -> float:
    spec, x0, hover = case(n, model, with_leader)
    rng = np.random.default_rng(0)
    noise = rng.standard_normal((steps, n, 3))
    winch = np.array([2.0, 2.0, 2.0]) if with_leader else None
    lf = np.array([0.0, 0.0, -2.0 * 9.81 - 6.0]) if with_leader else None
    best = np.inf
    for _ in range(repeat):
        x = x0
        t0 = time.perf_counter()
        for k in range(steps):
            x = towing.step(spec, x, hover + noise[k], lf, None, winch, 1e-3, 1).x
        best = min(best, (time.perf_counter() - t0) / steps)
    return best * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    towing.warm_up()
    print(f"{'model':8s} {'n':>3s} {'leader':>6s} {'us/step':>8s}")
    for model in towing.CABLE_MODELS:
        for with_leader in (False, True):
            for n in (3, 13, 25):
                us = time_case(n, model, with_leader, args.steps, args.repeat)
                print(f"{model:8s} {n:3d} {str(with_leader):>6s} {us:8.1f}", flush=True)


if __name__ == "__main__":
    main()
