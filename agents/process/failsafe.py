"""The mission's failsafes as one state machine, pure (no clock, no I/O): the caller passes the times.

Payload-stream loss: a stream whose newest pose is older than ``stream_timeout_s`` is lost.  Flying offboard,
the vehicle then holds (``Action.ENTER_HOLD``: the caller holds with its cable's share of the load, a loaded
hold, or hands over to the autopilot's hold and reports which with ``held``); a stop the vehicle did not
confirm is asked again next tick.  A returning stream must be healthy for ``stream_resume_s`` before the
vehicle leaves the hold: its first samples may pair a fresh IMU with a stale pose, and a flapping stream must
not flap the vehicle.  Then the mission goes on from where the laws left it (a stream's loaded hold ends).

Leader loss (followers, ``agents.liveness``): once declared (``lose_leader``) the follower holds, loaded, to the
end of the mission, through any later stream loss.

A hold is loaded when the agent flies it itself (``loaded``: its hold setpoint, acceleration with the cable's
share fed forward); otherwise the autopilot holds, or nothing is held yet."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class Stream(Enum):
    HEALTHY = "healthy"
    LOST = "lost"  # lost, not held (not flying offboard, or the hold's stop not confirmed yet)
    HELD = "held"  # lost, the vehicle holds
    RESUMING = "resuming"  # back, healthy for less than stream_resume_s: still holding


class Hold(Enum):
    NONE = "none"
    STREAM_LOADED = "stream, loaded"  # the agent's loaded hold for a stream loss (ends when the stream is back)
    AUTOPILOT = "autopilot"  # the autopilot's hold (offboard stopped) for a stream loss
    LEADER_LOADED = "leader, loaded"  # the agent's loaded hold after a leader loss (to the end)


class Action(Enum):
    FLY = "fly"  # the stream is healthy: the mission's step (a lost leader's hold included: ``leader_lost``)
    ENTER_HOLD = "enter hold"  # the stream is lost while flying offboard: hold now, then ``held``
    HOLD = "hold"  # the stream is lost or resuming: fly the loaded hold if there is one, else wait


@dataclass
class Failsafe:
    stream_timeout_s: float
    stream_resume_s: float
    stream: Stream = Stream.HEALTHY
    hold: Hold = Hold.NONE
    healthy_since_s: float | None = None
    leader_lost: int | None = None  # the lost leader's UAV index, once declared

    @property
    def loaded(self) -> bool:
        """The agent flies a hold setpoint of its own (a stream's or a leader's loaded hold)."""
        return self.hold in (Hold.STREAM_LOADED, Hold.LEADER_LOADED)

    def stream_ok(self, now_s: float, pose_arrival_s: float | None) -> bool:
        """Whether a stream whose newest pose arrived at ``pose_arrival_s`` (None: none) is healthy at ``now_s``."""
        return pose_arrival_s is not None and now_s - pose_arrival_s < self.stream_timeout_s

    def step(self, now_s: float, pose_arrival_s: float | None, offboard: bool) -> Action:
        """One tick at ``now_s``; ``offboard``: the agent flies the vehicle offboard."""
        if not self.stream_ok(now_s, pose_arrival_s):
            self.healthy_since_s = None
            if self.stream in (Stream.HELD, Stream.RESUMING):
                self.stream = Stream.HELD
                return Action.HOLD
            self.stream = Stream.LOST
            return Action.ENTER_HOLD if offboard else Action.HOLD
        if self.healthy_since_s is None:
            self.healthy_since_s = now_s
        if self.stream in (Stream.HELD, Stream.RESUMING):
            if now_s - self.healthy_since_s < self.stream_resume_s:
                self.stream = Stream.RESUMING
                return Action.HOLD
            if self.hold in (Hold.STREAM_LOADED, Hold.AUTOPILOT):
                self.hold = Hold.NONE  # the stream is back: the mission goes on from where the laws left it
        self.stream = Stream.HEALTHY
        return Action.FLY

    def held(self, loaded: bool) -> None:
        """The caller held after ``Action.ENTER_HOLD``: ``loaded`` (its own hold setpoint: a new stream hold, or
        the leader loss's going on) or the autopilot's (offboard stopped and confirmed)."""
        if self.hold is not Hold.LEADER_LOADED:
            self.hold = Hold.STREAM_LOADED if loaded else Hold.AUTOPILOT
        self.stream = Stream.HELD

    def lose_leader(self, uav: int) -> None:
        """A leader's loss is declared: a loaded hold to the end."""
        self.leader_lost = uav
        self.hold = Hold.LEADER_LOADED


# PX4's custom_mode (HEARTBEAT, CURRENT_MODE): main mode in bits 16-23, sub mode (AUTO's) in bits 24-31
PX4_MODE_NAMES = {
    (1, 0): "MANUAL", (2, 0): "ALTCTL", (3, 0): "POSCTL", (4, 1): "READY", (4, 2): "TAKEOFF", (4, 3): "HOLD",
    (4, 4): "MISSION", (4, 5): "RTL", (4, 6): "LAND", (5, 0): "ACRO", (6, 0): "OFFBOARD", (7, 0): "STABILIZED",
}  # fmt: skip
OFFBOARD_MODE = "OFFBOARD"
HOLD_MODE = "HOLD"  # what MAVSDK's offboard stop asks for: DO_SET_MODE [129, 4, 3], AUTO.LOITER
# After its own switch the agent waits this long for the vehicle to show the mode it asked for before it reads
# any other mode as someone else's: MAVSDK's own rule (the heartbeat shows OFFBOARD within 3 s)
MODE_CONFIRM_S = 3.0


def px4_mode_name(custom_mode: int) -> str:
    """The name of PX4's ``custom_mode`` (``PX4_MODE_NAMES``; an unknown one as ``"main/sub"``)."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    key = (main, sub if main == 4 else 0)
    return PX4_MODE_NAMES.get(key, f"{key[0]}/{key[1]}")


@dataclass
class PilotWatch:
    """Whether someone other than the agent (a pilot's RC mode switch, a ground station's command, the
    autopilot's own failsafe) took the vehicle out of the mode the agent put it in: pure, the caller passes the
    times.  The agent tells it each mode it switched the vehicle to (``commanded``, once the switch is
    acknowledged) and every mode the vehicle reports (``observe``).  A reported mode other than the agent's is a
    takeover once the agent's mode has been seen (the vehicle had switched, so this is a later switch), or
    ``MODE_CONFIRM_S`` after the agent's switch (the vehicle never showed it: it was switched away at once).
    Before the agent's first switch nothing is watched (a vehicle on the ground is in whatever mode its pilot
    left it); a disarmed vehicle is not watched (nothing flies).  A takeover is final: ``taken`` keeps the mode
    the vehicle was switched to, and the agent never commands that vehicle again.

    Whose hand (``by_autopilot``): the autopilot's own failsafe (battery, offboard or link loss) when the report
    that showed the new mode says so -- PX4's HEARTBEAT ``system_status`` MAV_STATE_CRITICAL or worse (armed and
    ``vehicle_status.failsafe``: mavlink's HEARTBEAT stream), or its CURRENT_MODE's ``intended_custom_mode``
    still the agent's mode (the user's intention, ``nav_state_user_intention``, which a failsafe leaves alone
    while it replaces ``nav_state``: Commander); a pilot's or a ground station's switch otherwise."""

    confirm_s: float = MODE_CONFIRM_S
    expected: str | None = None  # the mode the agent last switched the vehicle to (None: none yet)
    since_s: float = 0.0  # when
    confirmed: bool = False  # the vehicle has shown ``expected`` since
    taken: str | None = None  # the mode someone else switched the vehicle to, once declared
    taken_s: float | None = None  # when the takeover was declared (the caller's clock)
    by_autopilot: bool = False  # the autopilot's own failsafe took it, not a pilot (see the class)

    def commanded(self, now_s: float, mode: str) -> None:
        """The agent switched the vehicle to ``mode`` at ``now_s`` (its command acknowledged)."""
        if self.taken is None:
            self.expected, self.since_s, self.confirmed = mode, now_s, False

    def observe(self, now_s: float, mode: str, armed: bool = True, failsafe: bool = False,
                intended: str | None = None) -> bool:  # fmt: skip
        """The vehicle reports ``mode`` at ``now_s`` (``failsafe``: the report says the autopilot is in a failsafe;
        ``intended``: the mode its user intends, where the report carries one); True the once a takeover is
        declared."""
        if self.taken is not None or self.expected is None or not armed:
            return False
        if mode == self.expected:
            self.confirmed = True
            return False
        if self.confirmed or now_s - self.since_s >= self.confirm_s:
            self.taken, self.taken_s = mode, now_s
            self.by_autopilot = failsafe or intended == self.expected
            return True
        return False
