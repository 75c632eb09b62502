"""One agent's control tick without the network: the estimator and the laws, per tick, hot (issue 5).

    python benchmarks/agent_tick.py [--scenario NAME] [--ticks N]

Builds the agent laws of one leader and one follower of the scenario (``AgentLaw``, as ``towline agent``
does), feeds them a synthetic noisy 100 Hz stream (a pose 10 ms older than each IMU sample) and prints the
CPU time per tick of ``PayloadEstimator.measurement`` (with the angular-acceleration filter) and of
``AgentLaw.force``. These are the compiled paths' costs with warm caches; in a 13-agent run on two cores the
same parts cost 3-6x more (cold caches), which ``benchmarks/agent_scaling.py`` reports from the agents'
own accounting.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from agents.estimation import PayloadEstimator  # noqa: E402
from agents.laws.setup import agent_layout  # noqa: E402
from agents.payload_stream import ImuSample, OdometrySample  # noqa: E402
from agents.uav_law import AgentLaw  # noqa: E402
from mission.catalog import load_scenario  # noqa: E402


def _stream(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        t = 10.0 + 0.01 * k
        q = np.array([1.0, 0.01, 0.02, 0.0]) + 0.001 * rng.standard_normal(4)
        r = np.array([0.1, 0.2, -2.0]) + 0.01 * rng.standard_normal(3)
        odom = OdometrySample(int(t * 1e6) - 10000, t, r, q / np.linalg.norm(q), np.full(3, 0.01), np.zeros(3),
                              None, None, 0, 0, 100, 100, 200)  # fmt: skip
        imu = ImuSample(int(t * 1e6), t, np.array([0.1, 0.0, -9.8]), 0.01 * rng.standard_normal(3), np.zeros(3),
                        1000.0, 10.0, 20.0, 0, 100, 200)  # fmt: skip
        out.append((odom, imu))
    return out


def measure(sc, row: int, ticks: int) -> tuple[float, float]:
    law = AgentLaw(sc, row)
    law.warm_up()
    est = PayloadEstimator(gravity_m_s2=sc.payload.gravity_m_s2)
    est.warm_up()
    stream = _stream(ticks)
    pos = law.ca.model.attachment_m[row] + np.array([0.1, 0.2, -3.0])
    vel = np.zeros(3)
    law.start(est.measurement(*stream[0]))
    t_est = t_law = 0.0
    for k, (odom, imu) in enumerate(stream):
        a = time.thread_time()
        est.update_imu_derivative(imu.time_usec * 1e-6, imu.gyro_rad_s)
        meas = est.measurement(odom, imu)
        b = time.thread_time()
        law.force(0.01 * k, meas, 0.01, pos, vel)
        t_est += b - a
        t_law += time.thread_time() - b
    return 1e6 * t_est / ticks, 1e6 * t_law / ticks


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="ch5_three_leaders_ten_followers")
    ap.add_argument("--ticks", type=int, default=3000)
    a = ap.parse_args(argv)
    sc = load_scenario(a.scenario, sitl=True)
    lay = agent_layout(sc)
    for kind, rows in (("leader", lay.leader_rows), ("follower", lay.follower_rows)):
        if rows.size == 0:
            continue
        measure(sc, int(rows[0]), 300)  # warm the caches and the compiled kernels
        est_us, law_us = measure(sc, int(rows[0]), a.ticks)
        print(f"{a.scenario} {kind} (row {int(rows[0])}): estimate {est_us:.1f} us, laws {law_us:.1f} us per tick")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
