"""Leader liveness through the payload (issue 7) — a Towline extension, not in the thesis.

Followers never talk to anyone, so nobody can tell them that a leader stopped flying (its process
killed: PX4 holds its vehicle after COM_OF_LOSS_T and it becomes an anchor). What they can do is read
the payload. Each UAV leader ``k`` (its index among the leaders, ``agent_layout(sc).leader_rows``) adds
a small pilot tone to the force its cable law commands, along that force (its thrust),

    F_k  +=  A sin(2 pi f_k t) F_k / |F_k|,        f_k = tone_base_hz + k tone_spacing_hz,

so a multirotor modulates its collective only (a 4-6 Hz tilt is beyond its attitude loop) and the
cable, which the thrust nearly lines up with, passes it to the payload as a tension ripple.

Every follower lock-in detects every f_k in the payload's world acceleration (the estimator's
``R f + g e3``, one sample per new IMU message) over a sliding window (Hann, linear trend removed).
A tone weaker than ``detect_fraction`` of its expected amplitude for ``lost_after_s`` of clean
windows means leader k no longer flies its law; the follower then holds (``agents.process.mission``). A window
is clean when two guard frequencies above the tones (``GUARD_OFFSETS_HZ`` past the highest; no tone
leaks there) read below the threshold too: a reference step or the swing after a fault shakes the
payload broadband (measured in the 13-agent run: up to 0.19 m/s^2 at every frequency from 3.5 to
15.5 Hz for ~2 s after the step, twice a tone), and such a window can neither show a tone missing
nor prove it present — it resets the count.

Why a tone and not the observer's innovation (the issue's example): measured in SITL, a killed leader
and a legitimate reference step both show as a jump of the leaders' wrench that the observer then
explains, and after either the payload comes to rest with the followers' estimates near zero — nothing
persistent tells them apart, and a threshold on the innovation fires on every reference step, which is
exactly how the followers learn the intent. A missing tone is persistent and does not depend on the
reference.

Expected amplitude. At 4-6 Hz (above every closed loop: consensus below 1 rad/s, the cable-direction
loop 5-10 rad/s) the taut cables make the payload and the vehicles move together along the tone, so a
tone of force A accelerates the payload by about A / (m_o + m_uav) if only the leader's own vehicle
moves with it and by A / (m_o + n m_uav) if every vehicle does; the detector expects the smaller one
(conservative: a live tone measures above it; measured 1.1-1.3x it with point vehicles). Its cost:
the payload moves by A / (M w^2) — for 3 N on 10 kg at 4 Hz, 0.5 mm — and tilts by ~0.07 deg.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from towline.scenario import Scenario

Array = NDArray[np.float64]
_CAPACITY = 2048  # samples the detector's arrays hold at first (a 2 s window at 250 Hz is 500); they grow if needed
CHECK_EVERY_S = 0.1  # the lock-in is evaluated this often (each evaluation is one pass over the window)
GUARD_OFFSETS_HZ = (1.5, 2.5)  # guard frequencies past the highest tone: 3 and 5 bins of a 2 s window away


@dataclass(frozen=True)
class LivenessPlan:
    """The tones of one scenario: who sends which frequency, how strong, and what a follower expects."""

    enabled: bool
    tone_force_N: float
    frequencies_hz: tuple[float, ...]  # leader k's tone
    guard_hz: tuple[float, ...]  # no tone: the window's broadband level
    leader_rows: tuple[int, ...]  # the cable agents' rows of the leaders (leader k is leader_rows[k])
    expected_m_s2: float  # the payload acceleration amplitude a live tone gives at least
    threshold_m_s2: float
    window_s: float
    lost_after_s: float


def liveness_plan(sc: Scenario) -> LivenessPlan:
    """The scenario's ``[liveness]`` section made concrete. Enabled for UAV leaders with followers (nobody
    listens otherwise) and a positive tone force."""
    from agents.laws.setup import agent_layout

    spec = sc.liveness
    rows = tuple(int(r) for r in agent_layout(sc).leader_rows) if sc.agents.leader_kind == "uav" else ()
    freqs = tuple(spec.tone_base_hz + k * spec.tone_spacing_hz for k in range(len(rows)))
    top = freqs[-1] if freqs else spec.tone_base_hz
    guards = tuple(top + g * 2.0 / spec.window_s for g in GUARD_OFFSETS_HZ)
    n = sc.agents.n_leaders + sc.agents.n_followers
    expected = spec.tone_force_N / (sc.payload.mass_kg + n * sc.vehicles.mass_kg)
    enabled = bool(rows) and sc.agents.n_followers > 0 and spec.tone_force_N > 0.0
    return LivenessPlan(enabled, spec.tone_force_N, freqs, guards, rows, expected, spec.detect_fraction * expected,
                        spec.window_s, spec.lost_after_s)  # fmt: skip


def leader_tone(plan: LivenessPlan, k: int, t_s: float, thrust: Array) -> Array:
    """Leader k's tone force (3,) world at time ``t_s`` (its own continuous clock: the phase need not be
    shared) along ``thrust`` (the force its law commands on the vehicle; normalised here)."""
    d = np.asarray(thrust, dtype=float)
    norm = float(np.linalg.norm(d))
    if not plan.enabled or norm <= 0.0 or not math.isfinite(norm):
        return np.zeros(3)
    return plan.tone_force_N * math.sin(2.0 * math.pi * plan.frequencies_hz[k] * t_s) * (d / norm)


def tone_amplitudes(t_s: Array, accel: Array, frequencies_hz) -> Array:
    """Lock-in amplitude (m/s^2) of each frequency in the 3-axis samples ``accel`` (N, 3) taken at
    ``t_s`` (N,), irregular spacing allowed: a Hann window over the samples' span, each axis' linear trend
    removed, amplitude = |sum w a e^{-i w t}| * 2 / sum w, the norm over the three axes. A sinusoid of
    amplitude A on any axis (or split over axes) reads A."""
    t = np.asarray(t_s, dtype=float)
    a = np.asarray(accel, dtype=float)
    span = t[-1] - t[0]
    x = (t - t[0]) / span
    w = 0.5 - 0.5 * np.cos(2.0 * np.pi * x)
    # the least-squares line a ~ c0 + c1 x per axis, from its 2x2 normal equations (each follower evaluates ten
    # windows a second: np.linalg.lstsq and a complex exponential were two thirds of the cost)
    xm, am = x.mean(), a.mean(axis=0)
    dx = x - xm
    a = a - am - np.outer(dx, (dx @ (a - am)) / (dx @ dx))
    arg = (2.0 * np.pi) * np.outer(np.asarray(frequencies_hz, dtype=float), t)  # (F, N)
    wa = w[:, None] * a
    re, im = np.cos(arg) @ wa, np.sin(arg) @ wa  # sum w a e^{-i w t} = re - i im, (F, 3) each
    return 2.0 * np.sqrt(np.sum(re * re + im * im, axis=1)) / np.sum(w)


class LivenessDetector:
    """A follower's watch over the leaders' tones. ``update`` with every new payload sample; ``check``
    says which leader (its index k) has been silent for ``lost_after_s``, or None. ``reset`` forgets
    the window (a stream loss or a hold: the leaders hold too, their tones stop)."""

    def __init__(self, plan: LivenessPlan):
        self.plan = plan
        # the window's samples in order, in [lo, hi) of two preallocated arrays (moved to the front when full):
        # the lock-in reads them as they are, without building arrays from a queue at each evaluation
        self._T = np.empty(_CAPACITY)
        self._A = np.empty((_CAPACITY, 3))
        self._lo = self._hi = 0
        self._since = None  # first sample time after the last reset
        self._quiet_since: list = [None] * len(plan.frequencies_hz)
        self._next_check = -math.inf
        self.amplitudes: deque = deque(maxlen=3000)  # the tones' amplitudes of the last clean evaluations (5 min)
        self._min = np.full(len(plan.frequencies_hz), np.inf)  # the weakest each tone read, over all evaluations
        self.evaluations = 0
        self.dirty = 0  # evaluations whose guards read above the threshold (judged nothing)
        self.last_dirty_s: float | None = None  # the latest of them: a declaration comes lost_after_s after it at best
        self.lost: tuple | None = None  # (k, t_s) once declared

    def window(self) -> tuple[Array, Array]:
        """The samples in the window, oldest first (copies): stream times (N,), world accelerations (N, 3)."""
        return self._T[self._lo : self._hi].copy(), self._A[self._lo : self._hi].copy()

    def reset(self) -> None:
        self._lo = self._hi = 0
        self._since = None
        self._quiet_since = [None] * len(self.plan.frequencies_hz)

    def update(self, t_s: float, accel_world: Array) -> None:
        lo, hi, T = self._lo, self._hi, self._T
        if hi > lo and t_s <= T[hi - 1]:
            return  # the same IMU sample again (the loop runs faster than new ones arrive) or reordered
        ax, ay, az = (float(v) for v in accel_world)
        if not math.isfinite(ax + ay + az):
            return
        if self._since is None:
            self._since = t_s
        horizon = t_s - self.plan.window_s
        while lo < hi and T[lo] < horizon:
            lo += 1
        if hi == T.shape[0]:  # full: the window moves to the front, into arrays twice its size if it needs them
            n = hi - lo
            size = max(T.shape[0], 2 * (n + 1))
            T2, A2 = (T, self._A) if size == T.shape[0] else (np.empty(size), np.empty((size, 3)))
            T2[:n] = T[lo:hi]
            A2[:n] = self._A[lo:hi]
            self._T, self._A, T = T2, A2, T2
            lo, hi = 0, n
        T[hi] = t_s
        self._A[hi] = (ax, ay, az)
        self._lo, self._hi = lo, hi + 1

    def check(self, t_s: float) -> int | None:
        """The lost leader's index k (once declared, always the same), else None."""
        if self.lost is not None:
            return self.lost[0]
        if t_s < self._next_check or self._since is None or t_s - self._since < self.plan.window_s:
            return None
        self._next_check = t_s + CHECK_EVERY_S
        if self._hi - self._lo < 8:
            return None  # a window with (almost) no samples judges nothing: the stream-loss failsafe's case
        n = len(self.plan.frequencies_hz)
        freqs = self.plan.frequencies_hz + self.plan.guard_hz
        both = tone_amplitudes(self._T[self._lo : self._hi], self._A[self._lo : self._hi], freqs)
        amp, guard = both[:n], both[n:]
        self.evaluations += 1
        if guard.max() >= self.plan.threshold_m_s2:  # broadband motion: this window proves nothing either way
            self.dirty += 1
            self.last_dirty_s = t_s
            self._quiet_since = [None] * n
            return None
        self.amplitudes.append(amp)
        self._min = np.minimum(self._min, amp)
        for k, value in enumerate(amp):
            if value >= self.plan.threshold_m_s2:
                self._quiet_since[k] = None
                continue
            if self._quiet_since[k] is None:
                self._quiet_since[k] = t_s
            if t_s - self._quiet_since[k] >= self.plan.lost_after_s:
                self.lost = (k, t_s)
                return k
        return None

    def stats(self) -> dict:
        seen = bool(self.amplitudes)
        return {
            "frequencies_hz": list(self.plan.frequencies_hz),
            "expected_m_s2": self.plan.expected_m_s2,
            "threshold_m_s2": self.plan.threshold_m_s2,
            "evaluations": self.evaluations,
            "dirty_windows": self.dirty,
            "last_dirty_at_s": self.last_dirty_s,
            "amplitude_min_m_s2": self._min.tolist() if seen else None,
            "amplitude_median_m_s2": np.median(self.amplitudes, axis=0).tolist() if seen else None,
            "lost_leader_uav": None if self.lost is None else self.plan.leader_rows[self.lost[0]],
            "lost_at_s": None if self.lost is None else self.lost[1],
        }
