"""The server's real-time pacing: step k is due at a schedule's ``k dt``; a late server catches up at most
``MAX_CATCH_UP_S`` in a burst and otherwise moves its schedule on (slower than real time, said in the statistics),
every stall recorded and logged at a bounded rate.  ``ServerStats`` is what a run's ``sim_stats.json`` reports."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)

# The most a late server catches up in one burst of steps. Behind by more (a host stall: measured 100-170 ms
# lags on a loaded two-core host), it moves its schedule on and runs slower than real time (DESIGN.md): a
# catch-up burst steps the physics faster than the agents can answer, i.e. open loop for as long as the stall,
# which made the 6-DoF followers of tests/test_sitl_run.py lose the payload (4 m, cables slack). One agent
# control period at 100 Hz: a burst never outruns the agents by more than one of their ticks.
MAX_CATCH_UP_S = 0.01
# A step this late is a stall (issue 15): ten agent control periods without physics, the agents flying open
# loop on old data. Every one is recorded (ServerStats.stalls) and logged, at most one line per STALL_LOG_S of
# wall time (with the count since the last line), never only once per run.
STALL_S = 0.1
STALL_LOG_S = 1.0
MAX_STALLS_LISTED = 1000


@dataclass
class ServerStats:
    steps: int = 0
    sim_time_s: float = 0.0
    wall_s: float = 0.0
    lags_ms: list = field(default_factory=list)  # one array per stats interval
    behind_since_s: float | None = None
    slips: int = 0  # times the schedule was moved on instead of caught up (MAX_CATCH_UP_S)
    slipped_s: float = 0.0  # wall time given up in those: sim_time_s = wall_s - slipped_s, give or take a step
    stalls: list = field(default_factory=list)  # (sim t_s, lag_ms) of every step late by > STALL_S (the first
    stall_count: int = 0  # MAX_STALLS_LISTED listed; all counted)
    pinned_until_s: float | None = None  # an airborne start held as set up until then (sim clock)

    def summary(self) -> dict:
        lags = np.concatenate(self.lags_ms) if self.lags_ms else np.zeros(1)
        return {
            "steps": self.steps,
            "sim_time_s": self.sim_time_s,
            "wall_s": self.wall_s,
            "realtime_factor": self.sim_time_s / self.wall_s if self.wall_s > 0 else None,
            "step_lag_ms_p50": float(np.percentile(lags, 50)),
            "step_lag_ms_p99": float(np.percentile(lags, 99)),
            "step_lag_ms_max": float(lags.max()),
            "slips": self.slips,
            "slipped_s": self.slipped_s,
            "pinned_until_s": self.pinned_until_s,
            "stall_count": self.stall_count,
            "stall_max_ms": max((lag for _, lag in self.stalls), default=None),
            "stalls": [{"t_s": t, "lag_ms": lag} for t, lag in self.stalls],
        }


class Pacer:
    """The wall-clock schedule of the server's loop, from the moment it is made: step k is due at ``wall0 + k dt``.

    ``after_step(k)`` once step k - 1 is done (sleeps until step k is due, or books the lag: a slip moves the
    schedule on by what exceeds ``MAX_CATCH_UP_S``, a stall is recorded and logged); ``interval()`` at each
    statistics interval (the lags since the last one, the health the monitoring bus reports); ``finish(k)`` at
    the end (the books: steps, sim and wall time)."""

    def __init__(self, dt: float, stats: ServerStats, realtime: bool):
        self.dt, self.stats, self.realtime = dt, stats, realtime
        self.wall0 = time.perf_counter() - dt
        self.wall_start = self.wall0
        self.chunk: list[float] = []  # step lags (ms) since the last interval
        self._behind_logged = False
        self._stall_logged_at, self._stalls_logged, self._worst_unlogged = -math.inf, 0, 0.0

    def after_step(self, k: int) -> None:
        now = time.perf_counter()
        lag = now - (self.wall0 + k * self.dt)
        self.chunk.append(max(lag, 0.0) * 1e3)
        if not self.realtime:
            return
        if lag < -2e-4:
            time.sleep(-lag)
        elif lag > MAX_CATCH_UP_S:
            self.wall0 += lag - MAX_CATCH_UP_S  # slower than real time from here, not a burst of steps
            self.stats.slips += 1
            self.stats.slipped_s += lag - MAX_CATCH_UP_S
            if lag > STALL_S:
                self._stall(k * self.dt, lag, now)
            elif not self._behind_logged:
                log.warning(
                    "fell behind real time by %.0f ms: running slower rather than catching up in a burst "
                    "(slips and slipped_s in the statistics)", lag * 1e3,
                )  # fmt: skip
                self._behind_logged = True

    def _stall(self, t: float, lag: float, now: float) -> None:
        st = self.stats
        st.stall_count += 1
        if len(st.stalls) < MAX_STALLS_LISTED:
            st.stalls.append((t, lag * 1e3))
        self._worst_unlogged = max(self._worst_unlogged, lag)
        if now - self._stall_logged_at >= STALL_LOG_S:
            log.warning(
                "STALL: step at t = %.2f s ran %.0f ms late (%d stall(s) since the last report, the "
                "worst %.0f ms; %d in all): the physics stood still meanwhile",
                t, lag * 1e3, st.stall_count - self._stalls_logged, self._worst_unlogged * 1e3, st.stall_count,
            )  # fmt: skip
            self._stall_logged_at, self._stalls_logged, self._worst_unlogged = now, st.stall_count, 0.0

    def interval(self, t: float) -> dict:
        """The statistics interval ending at sim time ``t``: its lags booked; the health (real-time factor, p99
        step lag in ms) returned; the stalls the log's rate limit held back since the last report said."""
        self.stats.lags_ms.append(np.array(self.chunk))
        self.chunk = []
        wall = time.perf_counter() - self.wall_start
        health = {"rtf": t / wall, "lag_ms": float(np.percentile(self.stats.lags_ms[-1], 99))}
        log.info("sim t=%.1f s, real-time factor %.3f, step lag p99 %.2f ms", t, health["rtf"], health["lag_ms"])
        st = self.stats
        if st.stall_count > self._stalls_logged:
            log.warning(
                "STALL: %d more step(s) late by > %.0f ms since the last report, the worst %.0f ms",
                st.stall_count - self._stalls_logged, STALL_S * 1e3, self._worst_unlogged * 1e3,
            )  # fmt: skip
            self._stall_logged_at, self._stalls_logged, self._worst_unlogged = time.perf_counter(), st.stall_count, 0.0
        return health

    def finish(self, k: int) -> None:
        """The books at the end of a loop that ran ``k`` steps."""
        if self.chunk:
            self.stats.lags_ms.append(np.array(self.chunk))
            self.chunk = []
        self.stats.steps = k
        self.stats.sim_time_s = k * self.dt
        self.stats.wall_s = time.perf_counter() - self.wall_start
