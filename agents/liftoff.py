"""The ground start's lift: from vehicles landed beside a payload on the ground to the hover formation
at ``scenario.start_altitude_m`` -- a pure planner (time -> position setpoint of one UAV), no I/O.

Every agent plans only its own vehicle, from what it knows: the scenario (its attachment point, the
cable, the hover formation of the scenario's cable angle and lean), the payload's pose on the ground
(from the payload stream) and its own start position.  No agent talks to another: they stay in step
because every plan has the same phase times, a function of the scenario alone, counted from the same
lift start on the shared stream clock (``mission.json``'s ``lift_start_s``).

Phases (``LIFT_PHASES``), each a smooth move (zero velocity and acceleration at both ends):

1. ``takeoff``   climb straight up from where the vehicle stands, cable slack;
2. ``approach``  to 90 % of the cable length along its hover direction ``eta`` (still slack: both ends
                 of the move lie inside the ball of radius 0.9 l about the attachment point, so the
                 whole straight move does);
3. ``taut``      out along ``eta`` to the cable's length: taut, no load yet;
4. ``tension``   hold the taut point (plus the hover stretch ``lambda / k``) while the feed-forward
                 acceleration ramps from 0 to the cable's hover force ``lambda eta / m``: the cables
                 take the payload's weight and the ground lets go of it;
5. ``climb``     the whole formation rises by ``start_altitude_m`` (velocity ramps up and down with
                 cosine steps, at most ``CLIMB_SPEED_M_S``), feed-forward kept;
6. ``settle``    hold the hover formation while the swing dies out.

The hover formation is the airborne start's (``towline.cables.hover_attachment_forces``: the forces the
laws ask for at the agreed equilibrium), so the laws take over at the pose an airborne start begins in.
The setpoint is what a PX4 user sends in offboard: position with velocity and acceleration fed forward
(MAVSDK ``set_position_velocity_acceleration_ned``).

The landing (``scenario.finish = "land"``, ``LandingPlanner``) is the same plan flown backwards from a level
hover formation above where the payload will rest -- descend, release the tension, slack the cable, move out
to the spot a ground start's vehicle stands on, land -- timed from the mission end on the same clock."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from towline.cables import hover_attachment_forces, mu_for_cable_angle
from towline.payload import E3, PayloadModel, rim_points
from towline.scenario import Scenario

Array = NDArray[np.float64]

CLIMB_SPEED_M_S = 0.5  # the formation's climb rate (the earlier trial climbed at 0.4 m/s)
CLIMB_RAMP_S = 2.0  # the climb's cosine acceleration and deceleration ramps
SLACK_FRACTION = 0.9  # the approach ends at this fraction of the cable length (slack)
PHASE_S = {"takeoff": 3.0, "approach": 3.0, "taut": 2.0, "tension": 3.0, "settle": 4.0}
LIFT_PHASES = ("takeoff", "approach", "taut", "tension", "climb", "settle")
GROUND_CLEARANCE_M = 0.5  # the reference must keep the payload's rim this high above the ground


def _yaw_matrix(yaw_rad: float) -> Array:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _smooth(u: float) -> tuple[float, float, float]:
    """Quintic smoothstep s(u) on [0, 1] with ds/du and d2s/du2 (zero velocity and acceleration at the ends)."""
    u = min(max(u, 0.0), 1.0)
    s = u * u * u * (10.0 + u * (-15.0 + 6.0 * u))
    ds = 30.0 * u * u * (1.0 - u) ** 2
    dds = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u)
    return s, ds, dds


def _climb_speed(height_m: float) -> float:
    """The cruise speed: ``CLIMB_SPEED_M_S``, or less for a climb too short to reach it."""
    return min(CLIMB_SPEED_M_S, height_m / CLIMB_RAMP_S)


def climb_duration_s(height_m: float) -> float:
    return height_m / _climb_speed(height_m) + CLIMB_RAMP_S


def _climb_profile(t: float, height_m: float) -> tuple[float, float, float]:
    """Distance, speed and acceleration of the climb ``t`` seconds into it: the speed ramps up over
    ``CLIMB_RAMP_S`` with a raised cosine (covering v r / 2), cruises, and ramps down the same way."""
    v, r = _climb_speed(height_m), CLIMB_RAMP_S
    total = climb_duration_s(height_m)
    t = min(max(t, 0.0), total)
    w = math.pi / r
    if t < r:
        return v / 2.0 * (t - math.sin(w * t) / w), v / 2.0 * (1.0 - math.cos(w * t)), v / 2.0 * w * math.sin(w * t)
    if t < total - r:
        return v * r / 2.0 + v * (t - r), v, 0.0
    u = t - (total - r)
    d = height_m - v * r / 2.0 + v / 2.0 * (u + math.sin(w * u) / w)
    return d, v / 2.0 * (1.0 + math.cos(w * u)), -v / 2.0 * w * math.sin(w * u)


def phase_times(sc: Scenario, height_m: float | None = None) -> dict[str, tuple[float, float]]:
    """(start, end) of every phase, seconds from the lift start; the same for every UAV of the scenario.
    ``height_m``: the climb's height (default ``scenario.start_altitude_m``; a landing's descent mirrors a
    climb of its own height)."""
    out, t = {}, 0.0
    height = sc.scenario.start_altitude_m if height_m is None else height_m
    for name in LIFT_PHASES:
        d = climb_duration_s(height) if name == "climb" else PHASE_S[name]
        out[name] = (t, t + d)
        t += d
    return out


def lift_duration_s(sc: Scenario) -> float:
    """From the lift start to the mission start (the lift complete: airborne, cables taut, settled)."""
    return phase_times(sc)["settle"][1]


@dataclass(frozen=True)
class LiftSetpoint:
    phase: str
    position_m: Array  # shared NED
    velocity_m_s: Array  # feed-forward
    accel_m_s2: Array  # feed-forward, the cable's hover force / m included once tensioned


@dataclass(frozen=True)
class HoverFormation:
    """The lift's geometry for a payload lying at ``ground_position_m`` with yaw ``ground_yaw_rad``: per cable
    (n rows) the attachment point on the ground (world), the hover direction ``eta`` and tension, and the hover
    pose's payload position (the lift-off hover pose references are relative to)."""

    attach_ground_m: Array
    eta: Array
    tension_N: Array
    stretch_m: Array
    hover_position_m: Array
    cable_length_m: float

    def taut_point(self, row: int, height_m: float = 0.0, loaded: bool = True) -> Array:
        length = self.cable_length_m + (self.stretch_m[row] if loaded else 0.0)
        return self.attach_ground_m[row] - height_m * E3 + length * self.eta[row]


def hover_formation(sc: Scenario, ground_position_m=(0.0, 0.0, 0.0), ground_yaw_rad: float = 0.0) -> HoverFormation:
    p, c = sc.payload, sc.cables
    n = sc.agents.n_agents
    attach = rim_points(n, p.radius_m, np.array(p.cog_offset_m))  # as the server lays them (chapter 5)
    model = PayloadModel(p.mass_kg, np.diag(p.inertia_kgm2), attach, p.gravity_m_s2)
    F = hover_attachment_forces(model, mu_for_cable_angle(p.mass_kg, p.gravity_m_s2, attach, c.angle_deg, c.lean))
    Rz = _yaw_matrix(ground_yaw_rad)
    lam = np.linalg.norm(F, axis=-1)
    eta = (F / lam[:, None]) @ Rz.T
    pos = np.asarray(ground_position_m, dtype=float)
    return HoverFormation(  # the stretch of the cables flown: elastic in SITL whatever the study's model
        attach_ground_m=pos + attach @ Rz.T, eta=eta, tension_N=lam, stretch_m=lam / c.stiffness_N_m,
        hover_position_m=pos - sc.scenario.start_altitude_m * E3, cable_length_m=c.length_m,
    )  # fmt: skip


class LiftPlanner:
    """The lift of UAV ``row``: ``setpoint(t)`` for ``t`` seconds since the lift start (clamped to the plan).

    ``start_m``: where the vehicle stands (shared NED); it must be within ``SLACK_FRACTION`` of the cable
    length from its attachment point (``ValueError`` otherwise: the cable would be taut on the ground, or
    the scenario does not describe what stands there).  ``height_m``: the climb (default
    ``scenario.start_altitude_m``)."""

    def __init__(self, sc: Scenario, row: int, start_m, formation: HoverFormation | None = None,
                 height_m: float | None = None):  # fmt: skip
        self.sc = sc
        self.row = row
        self.f = formation if formation is not None else hover_formation(sc)
        self.mass_kg = sc.vehicles.mass_kg
        self.height_m = sc.scenario.start_altitude_m if height_m is None else height_m
        self.times = phase_times(sc, self.height_m)
        self.duration_s = self.times["settle"][1]
        self.start_m = np.asarray(start_m, dtype=float)
        a = self.f.attach_ground_m[row]
        reach = SLACK_FRACTION * self.f.cable_length_m
        d = self.start_m - a
        rho = math.hypot(d[0], d[1])
        if float(np.linalg.norm(d)) >= reach:
            raise ValueError(
                f"UAV {row} stands {np.linalg.norm(d):.2f} m from its attachment point: the lift needs less than "
                f"{reach:.2f} m ({SLACK_FRACTION:.0%} of the {self.f.cable_length_m:g} m cable)"
            )
        self.slack_m = a + reach * self.f.eta[row]  # the approach's end
        # the takeoff's height above the attachment point: the approach's, or lower where the vertical line
        # above the start leaves the ball of radius `reach` about the attachment point (slack all the way)
        top = min(a[2] - self.slack_m[2], math.sqrt(reach * reach - rho * rho))
        top = max(top, a[2] - self.start_m[2])  # never down
        self.takeoff_m = np.array([self.start_m[0], self.start_m[1], a[2] - top])
        self.taut_m = self.f.taut_point(row, loaded=False)
        self.loaded_m = self.f.taut_point(row, loaded=True)
        self.ff_m_s2 = self.f.tension_N[row] * self.f.eta[row] / self.mass_kg

    def _move(self, t: float, phase: str, p0: Array, p1: Array) -> tuple[Array, Array, Array]:
        t0, t1 = self.times[phase]
        s, ds, dds = _smooth((t - t0) / (t1 - t0))
        d = p1 - p0
        T = t1 - t0
        return p0 + s * d, ds / T * d, dds / (T * T) * d

    def setpoint(self, t: float) -> LiftSetpoint:
        tm = self.times
        z3 = np.zeros(3)
        if t < tm["takeoff"][1]:
            p, v, a = self._move(t, "takeoff", self.start_m, self.takeoff_m)
            return LiftSetpoint("takeoff", p, v, a)
        if t < tm["approach"][1]:
            p, v, a = self._move(t, "approach", self.takeoff_m, self.slack_m)
            return LiftSetpoint("approach", p, v, a)
        if t < tm["taut"][1]:
            p, v, a = self._move(t, "taut", self.slack_m, self.taut_m)
            return LiftSetpoint("taut", p, v, a)
        if t < tm["tension"][1]:
            t0, t1 = tm["tension"]
            s, _, _ = _smooth((t - t0) / (t1 - t0))
            p = self.taut_m + s * (self.loaded_m - self.taut_m)
            return LiftSetpoint("tension", p, z3, s * self.ff_m_s2)
        if t < tm["climb"][1]:
            d, v, a = _climb_profile(t - tm["climb"][0], self.height_m)
            return LiftSetpoint("climb", self.loaded_m - d * E3, -v * E3, self.ff_m_s2 - a * E3)
        return LiftSetpoint("settle", self.loaded_m - self.height_m * E3, z3, self.ff_m_s2.copy())


# --- the landing (``scenario.finish = "land"``): the lift flown backwards ------------------------------------

LANDING_PHASES = ("level", "descend", "release", "slack", "out", "land")
# each landing phase after ``level`` is a lift phase run backwards in time (position the same, velocity negated,
# acceleration -- the second derivative and the cable's feed-forward -- the same)
MIRRORED = {"descend": "climb", "release": "tension", "slack": "taut", "out": "approach", "land": "takeoff"}
LEVEL_S = PHASE_S["settle"]  # the mirror of the settle: from where the mission ended to the level formation
LANDING_SPOT_FRACTION = 0.6  # the vehicles land this many cable lengths out from their attachment points,
# radially: where the simulation server stands them for a ground start, so a landing ends where a lift begins
LANDING_HEIGHT_STEP_M = 0.5  # the descent's height is the payload's, rounded to this (below)
DISC_MARGIN_M = 0.3  # a landing vehicle keeps this far outside the payload's disc (horizontally)


def landing_height_m(payload_height_m: float) -> float:
    """The descent's height (the formation is levelled to it first): the payload's height above the ground
    where it will rest, rounded to ``LANDING_HEIGHT_STEP_M`` and at least one step.  Rounded so that every
    agent computes the same phase times from the same payload-stream sample, and the same ones even when a
    dropped datagram makes them read samples centimetres apart."""
    return max(LANDING_HEIGHT_STEP_M, round(payload_height_m / LANDING_HEIGHT_STEP_M) * LANDING_HEIGHT_STEP_M)


def landing_phase_times(sc: Scenario, height_m: float) -> dict[str, tuple[float, float]]:
    """(start, end) of every landing phase, seconds from the landing start (the mission end), for a descent of
    ``height_m`` (``landing_height_m``); the same for every UAV of the scenario."""
    lift = phase_times(sc, height_m)
    out, t = {"level": (0.0, LEVEL_S)}, LEVEL_S
    for name in LANDING_PHASES[1:]:
        t0, t1 = lift[MIRRORED[name]]
        out[name] = (t, t + t1 - t0)
        t += t1 - t0
    return out


def landing_duration_s(sc: Scenario, height_m: float) -> float:
    """From the landing start to the vehicles on their landing spots (then they disarm)."""
    return landing_phase_times(sc, height_m)["land"][1]


def landing_spot(formation: HoverFormation, row: int) -> Array:
    """Where UAV ``row`` lands beside the payload resting under ``formation`` (shared NED): radially out from
    its attachment point by ``LANDING_SPOT_FRACTION`` cable lengths, on the plane of the attachment points."""
    a = formation.attach_ground_m
    radial = a[row] - a.mean(axis=0)
    radial[2] = 0.0
    spot = a[row] + LANDING_SPOT_FRACTION * formation.cable_length_m * radial / np.linalg.norm(radial)
    spot[2] = float(a[:, 2].mean())
    return spot


class LandingPlanner:
    """The landing of UAV ``row``: ``setpoint(t)`` for ``t`` seconds since the landing start (clamped to the plan).

    ``formation``: the hover formation about where the payload will rest (``hover_formation`` of its position on
    the ground below where the mission left it, and its yaw then); ``height_m``: the descent
    (``landing_height_m``); ``start_m``: where the vehicle is at the landing start (shared NED);
    ``start_accel_m_s2``: its last acceleration setpoint (the mission's ``F / m + g e3``: the feed-forward the
    level phase starts from, so the cable's load is handed over smoothly).

    Phases (``LANDING_PHASES``): ``level`` moves from ``start_m`` to the level hover formation ``height_m``
    above the resting pose while the feed-forward goes over to the hover force; then the lift of a vehicle
    standing on its landing spot (``landing_spot``), run backwards: ``descend`` (the climb: the payload
    comes down at most ``CLIMB_SPEED_M_S`` and rests on the ground), ``release`` (the tension: the feed-forward
    ramps out, the vehicle eases back to the cable's unstretched length), ``slack`` (in along the cable to
    ``SLACK_FRACTION``), ``out`` (to above its landing spot, outside the payload's disc), ``land`` (straight
    down onto the spot)."""

    def __init__(self, sc: Scenario, row: int, start_m, formation: HoverFormation, height_m: float,
                 start_accel_m_s2=None):  # fmt: skip
        self.row = row
        self.g = sc.payload.gravity_m_s2
        self.height_m = height_m
        self.spot_m = landing_spot(formation, row)
        self.lift = LiftPlanner(sc, row, self.spot_m, formation, height_m=height_m)
        self.times = landing_phase_times(sc, height_m)
        self.duration_s = self.times["land"][1]
        self.start_m = np.asarray(start_m, dtype=float)
        self._climb_end_s = self.lift.times["climb"][1]  # the lift's time at the descent's start
        self.hover_m = self.lift.setpoint(self._climb_end_s).position_m  # the level formation's point
        ff = self.lift.ff_m_s2
        self.start_accel_m_s2 = ff.copy() if start_accel_m_s2 is None else np.asarray(start_accel_m_s2, dtype=float)

    def setpoint(self, t: float) -> LiftSetpoint:
        t = min(max(t, 0.0), self.duration_s)
        t0, t1 = self.times["level"]
        if t < t1:
            T = t1 - t0
            s, ds, dds = _smooth((t - t0) / T)
            d = self.hover_m - self.start_m
            ff = self.start_accel_m_s2 + s * (self.lift.ff_m_s2 - self.start_accel_m_s2)
            kin = dds / (T * T) * d
            return LiftSetpoint("level", self.start_m + s * d, ds / T * d, kin + self._carrying(ff, kin))
        sp = self.lift.setpoint(self._climb_end_s - (t - t1))
        phase = next((n for n, m in MIRRORED.items() if m == sp.phase), "descend")  # the climb's end: "settle"
        if phase == "descend":
            kin = sp.accel_m_s2 - self.lift.ff_m_s2
            return LiftSetpoint(phase, sp.position_m, -sp.velocity_m_s, kin + self._carrying(self.lift.ff_m_s2, kin))
        return LiftSetpoint(phase, sp.position_m, -sp.velocity_m_s, sp.accel_m_s2)

    def _carrying(self, ff: Array, kin: Array) -> Array:
        """The cable's feed-forward while the formation (payload included) accelerates vertically by ``kin[2]``:
        the cables then carry ``m_o (g - a_z)`` rather than ``m_o g``, so every cable's hover force scales by
        ``1 - a_z / g`` (torque balance kept).  Without it the payload's inertia (10 kg on three vehicles) comes
        out of the vehicles' position error: late into the descent's cruise, and late out of it onto the ground."""
        return ff * (1.0 - kin[2] / self.g)


def reference_clearance_m(sc: Scenario) -> float:
    """How high above the ground the scenario's reference (after its step; relative to the lift-off hover pose,
    ``start_altitude_m`` up) leaves the lowest point of the payload's rim: a disc of ``payload.radius_m`` about
    the point ``cog_offset_m`` from the CoG, turned by the reference attitude.  Negative: underground.  A shaped
    reference (``reference.shaping = "smooth"``) is judged where its move ends: it goes there monotonically
    (minimum jerk along the position, a constant-axis turn), so no pose on the way is lower."""
    from agents.laws.setup import reference_at

    p = sc.payload
    r = sc.reference
    ref = reference_at(sc, r.step_time_s + (r.transition_s if r.shaping == "smooth" else 0.0))
    R = ref.R
    centre_z = -sc.scenario.start_altitude_m + ref.r[2] + float(R[2] @ np.asarray(p.cog_offset_m))
    return -(centre_z + p.radius_m * math.hypot(R[2, 0], R[2, 1]))
