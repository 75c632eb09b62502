"""The time a command takes from the autopilot's position controller to the vehicle's motors.

PX4 v1.16 passes a setpoint through staged controllers, each running on the next IMU sample (250 Hz in lockstep):
the position controller (``vehicle_attitude_setpoint``), then the attitude controller (``vehicle_rates_setpoint``,
6.5 ms later on average), then the rate controller (``vehicle_thrust_setpoint``, 3.5 ms later), measured in PX4's
own ULog with every sample logged (``docs/px4-conformance.md``, item 2).  The embedded autopilot computes its
force at once and the vehicle model's inner loops run at 1 kHz, so without a delay its thrust path is ~6.5 ms ahead
of PX4's: a 5 Hz pilot tone lagged its command by 27.8 ms on the embedded autopilot and 34.5 ms on PX4, 12 deg of
phase and 12-13 % of the tone apart (``benchmarks/px4_conformance.py``).  :class:`CommandPipeline` gives the
vehicle the command the autopilot issued ``delay_s`` before, on the physics clock.
"""

from __future__ import annotations

from collections import deque

from sim_bridge.vehicles import VehicleCommand

# PX4's pipeline beyond the embedded autopilot's: the two tone lags differ by 6.5 ms.  The conformance vehicle steps
# at 2 ms, where a delay is due on the next step: 6 ms gives a lag of 33.8 ms against PX4's 34.3 and the tone's
# velocity within 2.7-3.4 % (7 ms would act as 8: 35.8 ms, 4.0-4.5 %); the steps move by less than 0.5 %
# (benchmarks/px4_conformance.py, docs/px4-conformance.md)
PX4_PIPELINE_DELAY_S = 0.006


class CommandPipeline:
    """A delay line for one vehicle's commands: ``push`` each command the autopilot issues (at its own rate),
    ``at(t_s)`` is what reaches the motors at ``t_s`` -- the latest issued no later than ``t_s - delay_s``, ``initial``
    while nothing is that old yet (the idle command; an airborne start's hover)."""

    def __init__(self, initial: VehicleCommand, delay_s: float = PX4_PIPELINE_DELAY_S):
        if not delay_s >= 0.0:
            raise ValueError(f"command delay must be >= 0 s, got {delay_s!r}")
        self.delay_s = float(delay_s)
        self._queue: deque[tuple[float, VehicleCommand]] = deque([(float("-inf"), initial)])

    def push(self, t_s: float, command: VehicleCommand) -> None:
        if self._queue and self._queue[-1][1] is command:
            return  # the autopilot held its command between control ticks: nothing new
        self._queue.append((float(t_s), command))

    def at(self, t_s: float) -> VehicleCommand:
        q = self._queue
        due = t_s - self.delay_s + 1e-9  # the physics clock is k dt: a command pushed exactly delay_s ago is due
        while len(q) > 1 and q[1][0] <= due:
            q.popleft()
        return q[0][1]
