"""Why an agent process ended: the ``exit_reason`` of its statistics (``agents/uav_NN.json``).

Each member's value is the text written for it, or the start of it: a reason with a detail is written
``"<value>: <detail>"`` (``"preflight: no payload stream"``, ``"leader lost: uav 2"``), one exception
(``PAYLOAD_STREAM_LOST``'s ``"payload stream lost for 5 s during the lift: hold"``) joined by a space.  The
launcher and the tests read the text back with ``ExitReason.of``.  ``PLANNED`` are the ends the mission
plans for; anything else before the mission's end is a failure."""

from __future__ import annotations

from enum import StrEnum


class ExitReason(StrEnum):
    MISSION_COMPLETE = "mission complete"
    LANDED = "landed"
    LEADER_LOST = "leader lost"  # a follower held to the end after a leader's loss: "leader lost: uav N"
    TERMINATED = "terminated"  # SIGTERM / SIGINT from outside (the launcher's teardown)
    VEHICLE_LINK_LOST = "vehicle link lost"
    NO_AUTOPILOT = "vehicle link: no autopilot within the connect timeout"
    ORIGIN_REJECTED = "vehicle link"  # "vehicle link: --local-origin is ... m from the vehicle's ..."
    GEOFENCE = "geofence"
    PREFLIGHT = "preflight"  # a ground start's failed check: "preflight: <which>"
    ARMING = "arming"  # "arming: the lift started before the vehicle was armed"
    ARMING_REFUSED = "arming refused"  # "arming refused: <MAVSDK's error>"
    PAYLOAD_STREAM_LOST = "payload stream lost"  # during the lift: "payload stream lost for N s during the lift: hold"
    LIFT_FAILED = "lift failed"
    LANDING = "landing"  # "landing: <what went wrong>"
    LANDING_FAILED = "landing failed"  # "landing failed: not landed N s after the plan's end"
    PILOT_TOOK_OVER = "pilot took over"  # someone else switched the vehicle's mode: "pilot took over: POSCTL ..."
    # the autopilot's own failsafe (battery, offboard or link loss) switched it: "autopilot failsafe: the vehicle
    # left OFFBOARD for LAND" (agents.process.failsafe.PilotWatch: whose hand)
    AUTOPILOT_FAILSAFE = "autopilot failsafe"

    def text(self, detail: str | None = None, sep: str = ": ") -> str:
        """What is written for this reason with ``detail`` (none: the value alone)."""
        return self.value if detail is None else f"{self.value}{sep}{detail}"

    @classmethod
    def of(cls, text: str | None) -> ExitReason | None:
        """The reason a written ``text`` names (the longest value it starts with, followed by its end, ": " or
        " "); None for anything else (no statistics, an empty reason)."""
        best = None
        for r in cls:
            v = r.value
            if text is not None and (text == v or text.startswith((v + ": ", v + " "))):
                if best is None or len(v) > len(best.value):
                    best = r
        return best


PLANNED = frozenset({ExitReason.MISSION_COMPLETE, ExitReason.LANDED, ExitReason.LEADER_LOST})
# Ends from outside the fleet's software: a pilot (or a ground station) took the vehicle, or the autopilot's own
# failsafe did (before the two were told apart both read "pilot took over").  Not planned, so the run lists the
# agent, but like an agent killed from outside it is a fault the others' failsafes absorb (a leader's tone stops:
# the followers hold), not a failure of the run.  (An offboard-loss failsafe that the agent's own stalled
# setpoints caused is the agent's: its statistics' setpoint_rate_hz_min near 0 says so.)
FROM_OUTSIDE = frozenset({ExitReason.PILOT_TOOK_OVER, ExitReason.AUTOPILOT_FAILSAFE})
