"""What the PX4 HIL link costs: does the server keep real time in lockstep with N PX4-like clients?

    python benchmarks/px4_hil.py [--seconds 10] [SCENARIO ...]

Runs the server (``--autopilot px4``, ground start, JSBSim vehicles) in this process, paced to the wall
clock, and one responder process that plays every vehicle's PX4 (answers each HIL_SENSOR at once with a
disarmed HIL_ACTUATOR_CONTROLS in lockstep, so the measured cost is the server's and the round trip's,
not PX4's). Prints the real-time factor, the step lag and the unpaced cost per physics step. Uses TCP
ports from 46000 and loopback UDP ports it finds free; never PX4's 4560+ or the SITL ports.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import select
import socket
import statistics
import tempfile
import time
from pathlib import Path

from mission.catalog import load_scenario
from sim_bridge.server import SimServer
from sim_bridge.server_options import ServerOptions

HOST = "127.0.0.1"


def _free_udp() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((HOST, 0))
    port = s.getsockname()[1]
    s.close()
    return port


def responder(ports: list[int], seconds: float) -> None:
    from pymavlink.dialects.v20 import common as mavlink2

    socks, mavs = [], []
    for i, port in enumerate(ports):
        while True:
            try:
                socks.append(socket.create_connection((HOST, port)))
                break
            except OSError:
                time.sleep(0.05)
        mav = mavlink2.MAVLink(None, srcSystem=i + 1, srcComponent=1)
        mav.robust_parsing = True
        mavs.append(mav)
    zeros = [0.0] * 16
    end = time.monotonic() + seconds + 60.0
    while time.monotonic() < end:
        readable, _, _ = select.select(socks, [], [], 1.0)
        for s in readable:
            i = socks.index(s)
            data = s.recv(65536)
            if not data:
                return
            for m in mavs[i].parse_buffer(data) or []:
                if m.get_type() == "HIL_SENSOR":
                    s.sendall(mavs[i].hil_actuator_controls_encode(m.time_usec, zeros, 1, 1).pack(mavs[i]))


def measure(name: str, seconds: float) -> dict:
    sc = load_scenario(name, ["scenario.start=ground", "vehicles.model=jsbsim"])
    n = sc.agents.n_agents if sc.payload.present else sc.vehicles.count
    base = 46000
    with tempfile.TemporaryDirectory() as d:
        srv = SimServer(sc, ServerOptions(
            vehicle="jsbsim", autopilot="px4", out_dir=Path(d), duration_s=seconds, hil_port_base=base,
            monitor_dest=(HOST, _free_udp()), payload_stream_dest=(HOST, _free_udp()),
        ))  # fmt: skip
        proc = mp.get_context("spawn").Process(target=responder, args=([base + i for i in range(n)], seconds))
        proc.start()
        step, costs = srv.step, []

        def timed(k):
            t = time.perf_counter()
            step(k)
            costs.append(time.perf_counter() - t)

        srv.step = timed
        try:
            st = srv.run()
        finally:
            proc.join(timeout=5.0)
            if proc.is_alive():
                proc.terminate()
        st["hil"] = srv.hil.counters()
    st["n_vehicles"] = n
    st["dt_ms"] = sc.rates.physics_dt_s * 1e3
    st["cost_us_p50"] = statistics.median(costs) * 1e6
    return st


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", default=["ch5_three_leaders_6dof", "ch5_three_leaders_ten_followers_6dof"])
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    for name in args.scenarios:
        st = measure(name, args.seconds)
        hil = st["hil"]
        print(
            f"{name}: {st['n_vehicles']} vehicles, dt {st['dt_ms']:g} ms: "
            f"real-time factor {st['realtime_factor']:.3f}, "
            f"step lag p99 {st['step_lag_ms_p99']:.2f} ms, max {st['step_lag_ms_max']:.1f} ms, "
            f"cost p50 {st['cost_us_p50']:.0f} us/step; HIL sensors sent {sum(h['sensors_sent'] for h in hil)}, "
            f"actuators received {sum(h['actuators_received'] for h in hil)}, "
            f"lockstep timeouts {sum(h['lockstep_timeouts'] for h in hil)}"
        )


if __name__ == "__main__":
    main()
