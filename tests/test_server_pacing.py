"""The server's real-time pacing (DESIGN.md: behind real time it runs slower rather than taking bigger steps):
after a stall it catches up at most ``MAX_CATCH_UP_S`` in a burst and moves its schedule on for the rest, so
the physics never runs ahead of the agents for longer than one of their control periods. The server runs in
this process, paced, on private loopback ports, with one step made to stall."""

from __future__ import annotations

import time

import pytest
from sitl_helpers import small_server

from sim_bridge.pacing import MAX_CATCH_UP_S

pytestmark = pytest.mark.sitl  # starts a run's processes or a server on real sockets: -m 'not sitl' leaves it out

STALL_S = 0.2


def test_a_stalled_server_runs_slower_rather_than_bursting(tmp_path):
    srv = small_server(tmp_path / "sim", 1.5, realtime=True)
    dt = srv.dt
    k_stall = int(round(0.5 / dt))
    step = srv.step
    walls: dict[int, float] = {}

    def stalling_step(k):
        step(k)
        if k == k_stall:
            time.sleep(STALL_S)  # a host stall inside one step
        walls[k] = time.perf_counter()

    srv.step = stalling_step
    stats = srv.run()
    assert stats["slips"] >= 1
    # the stall less what was caught up; sleep never returns early, so this bound holds on any host (a host
    # stall of its own only adds slips)
    assert stats["slipped_s"] >= STALL_S - MAX_CATCH_UP_S - 1e-3
    assert stats["realtime_factor"] < 1.5 / (1.5 + STALL_S - MAX_CATCH_UP_S) + 1e-3
    # no burst: the steps done in the 50 ms after the stall are 50 ms of real time plus the catch-up, +10 steps
    # for scheduling jitter (a host stall there makes them fewer); catching the whole stall up would add 0.2 s
    t_end = walls[k_stall]
    burst = sum(1 for k, w in walls.items() if k > k_stall and w <= t_end + 0.05)
    assert burst <= (0.05 + MAX_CATCH_UP_S) / dt + 10, burst
