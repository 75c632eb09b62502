"""The embedded autopilot's command delay (``sim_bridge.command_pipeline``): what reaches the motors when."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.command_pipeline import PX4_PIPELINE_DELAY_S, CommandPipeline
from sim_bridge.vehicles import IDLE, VehicleCommand

DT = 0.001  # the server's physics step


def _cmd(fz: float) -> VehicleCommand:
    return VehicleCommand(np.array([0.0, 0.0, fz]), 0.0, True)


def test_a_command_reaches_the_motors_delay_after_it_was_issued_and_not_a_step_sooner():
    """Issued at a 100 Hz tick on the 1 ms grid: the motors get it exactly 7 steps later (the grid's k dt is
    summed in floating point, so the due test carries 1e-9 s), the previous command until then, the idle one
    before anything was issued."""
    p = CommandPipeline(IDLE, 0.007)
    a, b = _cmd(-10.0), _cmd(-12.0)
    applied = []
    for k in range(40):
        t = k * DT
        if k == 0:
            p.push(t, a)
        if k == 10:
            p.push(t, b)
        applied.append(p.at(t))
    assert all(c is IDLE for c in applied[:7])
    assert all(c is a for c in applied[7:17])
    assert all(c is b for c in applied[17:])


def test_a_held_command_is_queued_once():
    """The autopilot returns the same command object between its control ticks; the server pushes it at every
    tick anyway: the queue does not grow with it."""
    p = CommandPipeline(IDLE, 0.007)
    a = _cmd(-10.0)
    for k in range(1000):
        p.push(k * DT, a)
    assert len(p._queue) == 2  # the initial command and a


def test_a_tone_through_the_pipeline_lags_by_the_delay():
    """Identity: a 5 Hz tone issued every 10 ms comes out as the same samples shifted by the delay, whose phase at
    5 Hz is 2 pi f d (10.8 deg for PX4's 6 ms).  The lock-in phase of the applied thrust minus the issued one over
    whole periods: the hold between ticks shifts both by the same half tick, so only the delay is left, to 1e-9 rad
    (the applied samples are the issued ones moved by 7 steps, and a sum over whole periods does not see the move)."""
    f_hz, d = 5.0, PX4_PIPELINE_DELAY_S
    p = CommandPipeline(_cmd(0.0), d)
    issued, applied, t = [], [], np.arange(0, 2000) * DT
    held = _cmd(0.0)
    for k, tk in enumerate(t):
        if k % 10 == 0:
            held = _cmd(math.sin(2 * math.pi * f_hz * tk))
            p.push(tk, held)
        issued.append(held.force_N[2])
        applied.append(p.at(tk).force_N[2])
    sel = t >= 0.2  # past the initial command; 1.8 s, 9 whole periods: both sums cover whole periods of their signal

    def phase(x):
        z = np.sum(np.asarray(x)[sel] * np.exp(-2j * math.pi * f_hz * t[sel]))
        return math.atan2(z.imag, z.real)

    lag = (phase(issued) - phase(applied)) % (2 * math.pi)
    assert lag == pytest.approx(2 * math.pi * f_hz * d, abs=1e-9)


def test_a_negative_delay_is_refused():
    with pytest.raises(ValueError, match="command delay"):
        CommandPipeline(IDLE, -0.001)
