"""Conformance of the embedded autopilot with PX4 v1.16: one vehicle, the same setpoints, both autopilots.

One JSBSim multirotor -- the vehicle of ``ch5_three_leaders_6dof`` (1 kg, 30 N, inertia 0.062 / 0.062 / 0.125
kg m^2), built as the server builds it in PX4 mode (``sim_bridge.world.World.make_vehicle`` with
``_px4_airframe``: PX4's none_iris rotor positions and moment ratio) for *both* autopilots -- takes off from
the ground and flies a list of setpoint sequences (:data:`SEQUENCES`) twice:

(a) behind the embedded autopilot (``sim_bridge.autopilot.EmbeddedAutopilot``, constructed as
    ``SimServer._build_autopilots`` does for a JSBSim vehicle on the ground), stepped as the server steps it;
(b) behind a real PX4 v1.16 SITL instance, started as ``towline run --autopilot px4`` starts it
    (``mission.px4_sitl``: ``prepare_instances``, ``instance_command`` through ``mission.px4_private_tmp``,
    ``instance_env``; then ``set_parameters`` with ``mission_params`` over MAVLink), coupled in lockstep through
    ``sim_bridge.px4_hil.Px4HilLink`` as ``SimServer._step_px4`` couples it (HIL_SENSOR every 4 ms, the physics
    waits for PX4's HIL_ACTUATOR_CONTROLS, ``JsbsimVehicle.step_rotors``).

The offboard side is the same for both: :class:`OffboardClient`, a pymavlink endpoint on the vehicle's offboard
port (UDP 14540, PX4's and the embedded autopilot's), sends HEARTBEAT, DO_SET_MODE offboard, the arm command and
SET_POSITION_TARGET_LOCAL_NED at 100 Hz of simulation time with the type masks the agents send (through MAVSDK:
position 2552, position + velocity + acceleration 2048, velocity 2503, acceleration 3135), driven from the
simulation loop so that both autopilots see the same setpoint at the same simulation time (PX4 reads it when its
MAVLink receiver runs: within a millisecond or two of wall time).

A sequence (:class:`Sequence`) starts from a hover held with a position setpoint, a constant downward external
force (``load_N``, a cable's pull, ``JsbsimVehicle``'s ``external_force_N``) ramped in over 1 s with its
compensation fed forward as the agents feed a cable's force forward; then the step.  Acceleration and ripple
sequences switch to acceleration-only setpoints ``preroll_s`` before the step (the mode switch is not the step).

Metric (:func:`compare`, the issue's): over the step window, the RMS of the difference between the two
autopilots' truth responses -- position displacement from the window start, velocity, attitude as the world-frame
rotation since the window start (``R(t) R(t0)^T``: a constant heading offset of PX4's estimate drops out) --
divided by the size of PX4's own response over the window (its largest displacement, velocity change and
rotation): "relative to the step".  For the ripple (a 4-6 Hz tone along the thrust, like the leaders' liveness
tone, ``agents.liveness.leader_tone``) the vertical position and velocity are compared after removing their
quadratic / linear trend over the window (the open-loop drift of acceleration-only setpoints is not the tone),
and the lock-in amplitude and phase of the vertical acceleration at the tone (what a follower's detector reads)
are reported for both.

Run as ``python -m mission.conformance --out DIR`` (inside a network namespace of its own: PX4's ports are
fixed); ``benchmarks/px4_conformance.py`` does that and prints the table.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mission.conformance_loops import EmbeddedLoop, OffboardClient, Px4Loop, Setpoint, make_vehicle, scenario
from mission.netns import Netns
from towline.attitude import quat_to_dcm

log = logging.getLogger(__name__)

HOVER_ALTITUDE_M = 5.0
SETPOINT_RATE_HZ = 100.0  # the agents' control rate (scenario [rates] control_rate_hz)
LOAD_RAMP_S = 1.0
SETTLE_S = 3.0  # after the load ramp, before the step
RECOVER_S = 4.0
SETTLED_M, SETTLED_M_S, SETTLED_FOR_S, SETTLE_MAX_S = 0.05, 0.05, 1.0, 15.0
CLIMB_RATE_M_S = 1.0

# SET_POSITION_TARGET_LOCAL_NED type masks (bits set = ignored): what MAVSDK sends for the agents' calls
MASK_POSITION = 2552  # set_position_ned: x y z, yaw
MASK_POS_VEL_ACC = 2048  # set_position_velocity_acceleration_ned: everything but the yaw rate (the lift)
MASK_VELOCITY = 2503  # set_velocity_ned: vx vy vz, yaw
MASK_VEL_ACC = 2055  # velocity + acceleration feed-forward, yaw (no MAVSDK call; the velocity step under a load)
MASK_ACCELERATION = 3135  # set_acceleration_ned: afx afy afz only (the agents' mission setpoints)


# ----------------------------------------------------------------------------------------------- the sequences


@dataclass(frozen=True)
class Sequence:
    """One setpoint sequence.  ``kind``: "position" (``step`` in m), "velocity" (m/s), "acceleration" (m/s^2,
    on top of the load's feed-forward), "ripple" (``step[0]`` the tone's amplitude in m/s^2 along the thrust,
    at ``ripple_hz``).  ``step`` is world NED.  ``load_N``: constant downward external force (N) during the
    sequence, fed forward as ``-load_N / m`` of vertical acceleration.  ``window_s``: the compared window."""

    name: str
    kind: str
    step: tuple[float, float, float]
    window_s: float
    load_N: float = 0.0
    ripple_hz: float = 0.0
    label: str = ""

    @property
    def preroll_s(self) -> float:
        return 0.5 if self.kind in ("acceleration", "ripple") else 0.0


_W = 9.81  # one vehicle weight (1 kg): the cable's pull in the loaded sequences
SEQUENCES: tuple[Sequence, ...] = (
    Sequence("pos_step", "position", (1.0, 0.0, 0.0), 5.0, label="position step 1 m N"),
    Sequence("pos_step_load", "position", (1.0, 0.0, 0.0), 5.0, _W, label="position step 1 m N, 9.81 N load"),
    Sequence("vel_step", "velocity", (1.0, 0.0, 0.0), 3.0, label="velocity step 1 m/s N"),
    Sequence("vel_step_load", "velocity", (1.0, 0.0, 0.0), 3.0, _W, label="velocity step 1 m/s N, 9.81 N load"),
    Sequence("acc_step", "acceleration", (2.0, 0.0, 0.0), 1.5, label="acceleration step 2 m/s^2 N"),
    Sequence(
        "acc_step_load", "acceleration", (2.0, 0.0, 0.0), 1.5, _W, label="acceleration step 2 m/s^2 N, 9.81 N load"
    ),  # fmt: skip
    Sequence("ripple_5hz", "ripple", (3.0, 0.0, 0.0), 2.0, ripple_hz=5.0, label="3 m/s^2 tone at 5 Hz"),
    Sequence(
        "ripple_5hz_load", "ripple", (3.0, 0.0, 0.0), 2.0, _W, ripple_hz=5.0, label="3 m/s^2 tone at 5 Hz, 9.81 N load"
    ),  # fmt: skip
    # beyond the thrust: 31 N asked of 30 (PX4 keeps MPC_THR_XY_MARG of it for the horizontal)
    Sequence(
        "acc_saturated_load",
        "acceleration",
        (12.0, 0.0, -10.0),
        0.8,
        _W,
        label="acceleration step 12 N / 10 up m/s^2, 9.81 N load (thrust-saturated)",
    ),  # fmt: skip
)
SEQUENCE_NAMES = tuple(s.name for s in SEQUENCES)


def load_ramp(t_rel_s: float) -> float:
    """0 -> 1 over ``LOAD_RAMP_S`` (cosine), the load's and its feed-forward's shape."""
    x = min(max(t_rel_s / LOAD_RAMP_S, 0.0), 1.0)
    return 0.5 - 0.5 * math.cos(math.pi * x)


def hold_setpoint(hold_m, load_accel_m_s2: float) -> Setpoint:
    """Position hold at ``hold_m`` (local NED) with the load's compensation fed forward (upward)."""
    h = tuple(float(v) for v in hold_m)
    if load_accel_m_s2 == 0.0:
        return Setpoint(MASK_POSITION, position_m=h)
    return Setpoint(MASK_POS_VEL_ACC, position_m=h, accel_m_s2=(0.0, 0.0, -load_accel_m_s2))


def step_setpoint(seq: Sequence, t_rel_s: float, hold_m, mass_kg: float) -> Setpoint:
    """The setpoint of ``seq`` at ``t_rel_s`` after its step (negative: the pre-roll), from the hold ``hold_m``."""
    ff = seq.load_N / mass_kg  # m/s^2 of upward feed-forward
    base = (0.0, 0.0, -ff)
    if seq.kind == "position":
        p = tuple(float(h + s) for h, s in zip(hold_m, seq.step, strict=True))
        return hold_setpoint(p, ff)
    if seq.kind == "velocity":
        if ff == 0.0:
            return Setpoint(MASK_VELOCITY, velocity_m_s=seq.step)
        return Setpoint(MASK_VEL_ACC, velocity_m_s=seq.step, accel_m_s2=base)
    if seq.kind == "acceleration":
        a = base if t_rel_s < 0.0 else tuple(b + s for b, s in zip(base, seq.step, strict=True))
        return Setpoint(MASK_ACCELERATION, accel_m_s2=a)
    if seq.kind == "ripple":
        # agents.liveness.leader_tone: A sin(2 pi f t) along the commanded force, here straight up (a hover)
        tone = seq.step[0] * math.sin(2.0 * math.pi * seq.ripple_hz * t_rel_s) if t_rel_s >= 0.0 else 0.0
        return Setpoint(MASK_ACCELERATION, accel_m_s2=(0.0, 0.0, -ff - tone))
    raise ValueError(f"unknown sequence kind {seq.kind!r}")


# ----------------------------------------------------------------------------------------------- the flight


@dataclass
class Flight:
    """What one autopilot did: the truth at every physics step and the sequences' windows (simulation time)."""

    autopilot: str
    t_s: list = field(default_factory=list)
    pos: list = field(default_factory=list)
    vel: list = field(default_factory=list)
    quat: list = field(default_factory=list)
    omega: list = field(default_factory=list)
    acc: list = field(default_factory=list)
    load_N: list = field(default_factory=list)
    sp_acc: list = field(default_factory=list)
    windows: dict = field(default_factory=dict)  # name -> {"step_s", "preroll_s", "end_s"}
    info: dict = field(default_factory=dict)
    wall_s: float = 0.0

    def arrays(self) -> dict[str, np.ndarray]:
        keys = ("t_s", "pos", "vel", "quat", "omega", "acc", "load_N", "sp_acc")
        return {k: np.asarray(getattr(self, k), dtype=float) for k in keys}

    def save(self, path: Path) -> None:
        np.savez_compressed(path, **self.arrays())
        meta = {"autopilot": self.autopilot, "windows": self.windows, "info": self.info, "wall_s": self.wall_s}
        path.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")


def load_flight(path: Path) -> Flight:
    meta = json.loads(path.with_suffix(".json").read_text())
    f = Flight(meta["autopilot"], windows=meta["windows"], info=meta["info"], wall_s=meta["wall_s"])
    with np.load(path) as z:
        for k in z.files:
            setattr(f, k, z[k])
    return f


class _Context:
    """What the flight script sets for the loop: the setpoint (a function of simulation time) and the load."""

    def __init__(self, mass_kg: float):
        self.client: OffboardClient | None = None  # once the autopilot is ready (PX4: its parameters set)
        self.mass_kg = mass_kg
        self.t = 0.0
        self.setpoint_fn: Callable[[float], Setpoint] | None = None
        self.load_N = 0.0
        self.windows: dict[str, dict] = {}

    def wait(self, duration_s: float) -> Iterator[None]:
        end = self.t + duration_s
        while self.t < end - 1e-9:
            yield


def _script(ctx: _Context, sequences, timeout_s: float = 120.0) -> Iterator[None]:
    """Take off and fly ``sequences``; one ``yield`` per physics step."""
    t0 = ctx.t
    while ctx.client is None or ctx.client.local_position is None or ctx.client.heartbeat is None:
        if ctx.t - t0 > timeout_s:
            raise RuntimeError(f"the vehicle did not come up within {timeout_s:g} s of simulation time")
        yield
    c = ctx.client
    ground = c.local_position_m.copy()
    ctx.setpoint_fn = lambda t: Setpoint(MASK_POSITION, position_m=tuple(ground))
    yield from ctx.wait(1.0)  # a setpoint stream before the switch (PX4's rule)
    next_try = ctx.t
    while not (c.offboard and c.armed):
        if ctx.t - t0 > timeout_s:
            last = [s for _, s in c.statustexts[-5:]]
            raise RuntimeError(f"not armed in offboard within {timeout_s:g} s of simulation time: {last}")
        if ctx.t >= next_try:
            if not c.offboard:
                c.command(mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
            elif not c.armed:
                c.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            next_try = ctx.t + 0.5
        yield
    log.info("  armed in offboard at t = %.1f s; climbing to %.1f m", ctx.t, HOVER_ALTITUDE_M)
    climb0, z0 = ctx.t, float(ground[2])
    z1 = z0 - HOVER_ALTITUDE_M
    dur = HOVER_ALTITUDE_M / CLIMB_RATE_M_S

    def climb(t):
        x = min(max((t - climb0) / dur, 0.0), 1.0)
        z = z0 + (z1 - z0) * (x * x * (3 - 2 * x))  # smoothstep
        return Setpoint(MASK_POSITION, position_m=(float(ground[0]), float(ground[1]), z))

    ctx.setpoint_fn = climb
    yield from ctx.wait(dur + 3.0)
    hold = np.array([ground[0], ground[1], z1])
    for seq in sequences:
        yield from _fly_sequence(ctx, seq, hold)
        lp = c.local_position_m
        hold = np.array([lp[0], lp[1], z1])  # the next sequence starts where the recovery began


def _fly_sequence(ctx: _Context, seq: Sequence, hold) -> Iterator[None]:
    m = ctx.mass_kg
    ff = seq.load_N / m
    t_load = ctx.t
    log.info("  %s: load %.2f N, hold at %s, t = %.1f s", seq.name, seq.load_N, np.round(hold, 2).tolist(), ctx.t)

    def settle(t):
        r = load_ramp(t - t_load)
        ctx.load_N = seq.load_N * r
        return hold_setpoint(hold, ff * r)

    ctx.setpoint_fn = settle
    yield from ctx.wait(LOAD_RAMP_S + SETTLE_S)
    # at rest before the step (the autopilot's own estimate, as an agent sees it): within SETTLED_M of the hold and
    # below SETTLED_M_S for SETTLED_FOR_S, else the previous sequence's recovery would be part of this one
    quiet_since, give_up = ctx.t, ctx.t + SETTLE_MAX_S
    while ctx.t < give_up and ctx.t - quiet_since < SETTLED_FOR_S:
        lp = ctx.client.local_position
        if lp is not None and (math.dist((lp.x, lp.y, lp.z), hold) > SETTLED_M
                               or math.hypot(lp.vx, lp.vy, lp.vz) > SETTLED_M_S):  # fmt: skip
            quiet_since = ctx.t
        yield
    if ctx.t >= give_up:
        log.warning("  %s: not at rest %g s after the load ramp; stepping anyway", seq.name, SETTLE_MAX_S)
    ctx.load_N = seq.load_N
    t_step = ctx.t + seq.preroll_s
    ctx.setpoint_fn = lambda t: step_setpoint(seq, t - t_step, hold, m)
    ctx.windows[seq.name] = {"preroll_s": ctx.t, "step_s": t_step, "end_s": t_step + seq.window_s}
    yield from ctx.wait(seq.preroll_s + seq.window_s)
    # recover: brake at the estimate's position where the window ended, then the load ramps out
    stop = ctx.client.local_position_m.copy()
    t_rec = ctx.t + 1.0

    def recover(t):
        r = 1.0 - load_ramp(t - t_rec)
        ctx.load_N = seq.load_N * r
        return hold_setpoint(stop, ff * r)

    ctx.setpoint_fn = recover
    yield from ctx.wait(RECOVER_S)
    ctx.load_N = 0.0


def fly(loop, sc, sequences, speed: float = 1.0) -> Flight:
    """Fly ``sequences`` behind ``loop`` (:class:`EmbeddedLoop` or :class:`Px4Loop`); ``speed``: at most this many
    simulated seconds per wall second once PX4's lockstep runs (0: as fast as the autopilot answers; before the
    lockstep PX4 boots on real time)."""
    ctx = _Context(sc.vehicles.mass_kg)
    script = _script(ctx, sequences)
    flight = Flight(loop.name)
    dt = loop.dt
    sp_every = max(1, int(round(1.0 / (SETPOINT_RATE_HZ * dt))))
    hb_every = int(round(1.0 / dt))
    wall0, sim0 = time.perf_counter(), 0.0
    paced_lockstep = False
    last_report = time.monotonic()
    sp = None
    k = 0
    try:
        while True:
            t = k * dt
            ctx.t = t
            client = ctx.client
            if client is None and loop.ready():  # PX4: set_parameters has let go of the offboard port
                client = ctx.client = OffboardClient()
            if client is not None:
                client.poll(t)
            try:
                next(script)
            except StopIteration:
                break
            if client is not None:
                if k % hb_every == 0:
                    client.send_heartbeat()
                if ctx.setpoint_fn is not None and k % sp_every == 0:
                    sp = ctx.setpoint_fn(t)
                    client.send_setpoint(t, sp)
            loop.step(k, (0.0, 0.0, ctx.load_N))
            st = loop.vehicle.state()
            flight.t_s.append(t + dt)
            flight.pos.append(st.position_m)
            flight.vel.append(st.velocity_m_s)
            flight.quat.append(st.quat_wxyz)
            flight.omega.append(st.omega_rad_s)
            flight.acc.append(st.accel_m_s2)
            flight.load_N.append(ctx.load_N)
            flight.sp_acc.append(sp.accel_m_s2 if sp is not None else (0.0, 0.0, 0.0))
            k += 1
            # pacing: real time while PX4 boots, then ``speed``
            if loop.lockstep and not paced_lockstep:
                paced_lockstep = True
                wall0, sim0 = time.perf_counter(), k * dt
            rate = speed if paced_lockstep else 1.0
            if rate > 0 and loop.name == "px4":  # the embedded autopilot runs on the simulation clock alone
                ahead = (k * dt - sim0) / rate - (time.perf_counter() - wall0)
                if ahead > 0.002:
                    time.sleep(ahead)
            if time.monotonic() - last_report > 10.0:
                last_report = time.monotonic()
                log.info("  %s: t = %.1f s simulated", loop.name, k * dt)
    finally:
        if ctx.client is not None:
            ctx.client.close()
    flight.windows = ctx.windows
    flight.info = loop.info()
    flight.info["statustexts"] = [[t, s] for t, s in ctx.client.statustexts] if ctx.client is not None else []
    flight.info["speed"] = speed
    return flight


# ----------------------------------------------------------------------------------------------- comparison


def _interp(t_src, x_src, t_dst) -> np.ndarray:
    x = np.asarray(x_src)
    return np.column_stack([np.interp(t_dst, t_src, x[:, j]) for j in range(x.shape[1])])


def _rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def window_response(f: Flight, seq: Sequence, grid_s: np.ndarray) -> dict[str, np.ndarray]:
    """The response over ``seq``'s window on ``grid_s`` (s after the step): position displacement (m), velocity
    (m/s), world-frame rotation since the step ``R(t) R(t0)^T`` (3, 3), vertical acceleration (m/s^2)."""
    w = f.windows[seq.name]
    t = np.asarray(f.t_s) - w["step_s"]
    pos = _interp(t, f.pos, grid_s)
    vel = _interp(t, f.vel, grid_s)
    acc = _interp(t, f.acc, grid_s)
    q = _interp(t, f.quat, grid_s)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = np.stack([quat_to_dcm(qi) for qi in q])
    rot = R @ R[0].T
    z = R[:, :, 2]  # the thrust axis (body z) in NED
    return {"pos": pos - pos[0], "vel": vel, "rot": rot, "tilt": z - z[0], "acc_z": acc[:, 2]}


def _detrend(x: np.ndarray, t: np.ndarray, deg: int) -> np.ndarray:
    return x - np.polyval(np.polyfit(t, x, deg), t)


def lockin(t_s: np.ndarray, x: np.ndarray, f_hz: float) -> tuple[float, float]:
    """Amplitude and phase (deg) of ``x`` at ``f_hz`` (least squares on sin, cos, 1, t)."""
    w = 2.0 * math.pi * f_hz
    A = np.column_stack([np.sin(w * t_s), np.cos(w * t_s), np.ones_like(t_s), t_s])
    c, *_ = np.linalg.lstsq(A, x, rcond=None)
    return float(math.hypot(c[0], c[1])), float(math.degrees(math.atan2(c[1], c[0])))


ATTITUDE_SCALE_MIN_DEG = 1.0  # below this PX4's own rotation is noise: the attitude is reported, not rated
TOLERANCE = 0.10  # the goal: within 10 % of the step


def compare(emb: Flight, px4: Flight, seq: Sequence, sample_s: float = 0.004) -> dict:
    """The issue's metric for one sequence (module docstring): RMS differences, PX4's response sizes, ratios."""
    grid = np.arange(0.0, seq.window_s + 1e-9, sample_s)
    e, p = window_response(emb, seq, grid), window_response(px4, seq, grid)
    att_diff = _rotation_angle_deg(e["rot"] @ np.transpose(p["rot"], (0, 2, 1)))
    att_scale = float(_rotation_angle_deg(p["rot"]).max())
    out: dict = {"sequence": seq.name, "label": seq.label, "window_s": seq.window_s}
    if seq.kind == "ripple":
        ez, pz = _detrend(e["pos"][:, 2], grid, 2), _detrend(p["pos"][:, 2], grid, 2)
        evz, pvz = _detrend(e["vel"][:, 2], grid, 1), _detrend(p["vel"][:, 2], grid, 1)
        pos_rms, pos_scale = _rms(ez - pz), float(np.abs(pz).max())
        vel_rms, vel_scale = _rms(evz - pvz), float(np.abs(pvz).max())
        settled = grid >= 0.5  # the tone's own start transient out of the lock-in
        ae, phe = lockin(grid[settled], e["acc_z"][settled], seq.ripple_hz)
        ap, php = lockin(grid[settled], p["acc_z"][settled], seq.ripple_hz)
        # the commanded tone (upward = -z) at the truth's sample times: each autopilot's lag behind it
        _, phc = lockin(
            grid[settled], -seq.step[0] * np.sin(2 * math.pi * seq.ripple_hz * grid[settled]), seq.ripple_hz
        )
        lag = {k: ((phc - ph) % 360.0) / 360.0 / seq.ripple_hz * 1e3 for k, ph in (("embedded", phe), ("px4", php))}
        out["tone"] = {
            "commanded_m_s2": seq.step[0],
            "embedded_m_s2": ae,
            "px4_m_s2": ap,
            "gain_ratio": ae / ap if ap > 0 else None,
            "phase_diff_deg": ((phe - php + 180) % 360) - 180,
            "embedded_lag_ms": lag["embedded"],
            "px4_lag_ms": lag["px4"],
        }
    else:
        dpos = np.linalg.norm(e["pos"] - p["pos"], axis=1)
        dvel = np.linalg.norm(e["vel"] - p["vel"], axis=1)
        pos_rms, pos_scale = _rms(dpos), float(np.linalg.norm(p["pos"], axis=1).max())
        vel_rms, vel_scale = _rms(dvel), float(np.linalg.norm(p["vel"] - p["vel"][0], axis=1).max())
    att_rms = _rms(att_diff)
    # the thrust axis alone (what moves the vehicle; PX4's heading, EKF2's, wanders by tenths of a degree)
    tilt_diff = np.degrees(np.linalg.norm(e["tilt"] - p["tilt"], axis=1))
    tilt_scale = float(np.degrees(np.linalg.norm(p["tilt"], axis=1)).max())
    out["tilt_rms_deg"], out["tilt_scale_deg"] = _rms(tilt_diff), tilt_scale
    out["tilt_rel"] = _rms(tilt_diff) / tilt_scale if tilt_scale >= ATTITUDE_SCALE_MIN_DEG else None
    out.update({
        "pos_rms_m": pos_rms, "pos_scale_m": pos_scale, "pos_rel": pos_rms / pos_scale if pos_scale > 0 else None,
        "vel_rms_m_s": vel_rms, "vel_scale_m_s": vel_scale, "vel_rel": vel_rms / vel_scale if vel_scale > 0 else None,
        "att_rms_deg": att_rms, "att_scale_deg": att_scale,
        "att_rel": att_rms / att_scale if att_scale >= ATTITUDE_SCALE_MIN_DEG else None,
        "end_pos_diff_m": float(np.linalg.norm(e["pos"][-1] - p["pos"][-1])),
        "end_vel_diff_m_s": float(np.linalg.norm(e["vel"][-1] - p["vel"][-1])),
    })  # fmt: skip
    rated = [out[k] for k in ("pos_rel", "vel_rel", "att_rel") if out[k] is not None]
    out["pass"] = bool(rated) and all(r <= TOLERANCE for r in rated)
    return out


def _rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def sequences_named(names) -> tuple[Sequence, ...]:
    by = {s.name: s for s in SEQUENCES}
    unknown = [n for n in names if n not in by]
    if unknown:
        raise ValueError(f"unknown sequence(s) {unknown}; known: {', '.join(by)}")
    return tuple(by[n] for n in names)


# ----------------------------------------------------------------------------------------------- isolation


def fly_both(out: Path, names, px4_build, *, speed: float = 1.0, netns: str | None = None, nice: int = 0,
             capture: bool = False, timeout_s: float = 1800.0) -> tuple[Flight, Flight]:  # fmt: skip
    """Both flights in a child process (``python -m mission.conformance``) inside network namespace ``netns``
    (default: one named after this process); returns (embedded, px4).  ``capture``: keep its log in
    ``out/conformance.log`` instead of passing it through (progress)."""
    out.mkdir(parents=True, exist_ok=True)
    repo = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, "-m", "mission.conformance", "--out", str(out), "--px4", str(px4_build),
           "--speed", str(speed), "--sequences", ",".join(names)]  # fmt: skip
    if nice:
        cmd = ["nice", "-n", str(nice), *cmd]
    with Netns(netns or f"tl-conf-{os.getpid()}") as ns:
        if capture:
            with (out / "conformance.log").open("w") as fh:
                proc = subprocess.run([*ns.prefix(), *cmd], cwd=repo, stdout=fh, stderr=subprocess.STDOUT,
                                      timeout=timeout_s)  # fmt: skip
        else:
            proc = subprocess.run([*ns.prefix(), *cmd], cwd=repo, timeout=timeout_s)
    if proc.returncode != 0:
        where = f" (see {out / 'conformance.log'})" if capture else ""
        raise RuntimeError(f"the conformance flights failed with exit code {proc.returncode}{where}")
    return load_flight(out / "embedded.npz"), load_flight(out / "px4.npz")


# ----------------------------------------------------------------------------------------------- command line


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mission.conformance", description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--px4", default=os.environ.get("TOWLINE_PX4_BUILD"), help="PX4 v1.16 SITL build directory")
    ap.add_argument("--autopilot", choices=("both", "embedded", "px4"), default="both")
    ap.add_argument("--sequences", default=",".join(SEQUENCE_NAMES))
    ap.add_argument("--speed", type=float, default=1.0, help="simulated s per wall s with PX4 (0: unpaced)")
    ap.add_argument("--full-rate-log", action="store_true", help="PX4 logs the control topics at every sample")
    ap.add_argument("--embedded-command-delay-ms", type=float, default=None,
                    help="experiments: the embedded autopilot's command delay to its vehicle (default: a run's, "
                         "sim_bridge.command_pipeline.PX4_PIPELINE_DELAY_S)")  # fmt: skip
    ap.add_argument("--px4-param", action="append", default=[], metavar="NAME=VALUE",
                    help="experiments: set or override a PX4 parameter (VALUE:int for an integer one)")  # fmt: skip
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    seqs = sequences_named([n for n in a.sequences.split(",") if n])
    extra = dict(p.split("=", 1) for p in a.px4_param)
    a.out.mkdir(parents=True, exist_ok=True)
    sc = scenario()
    for which in ("embedded", "px4"):
        if a.autopilot not in ("both", which):
            continue
        log.info("flying %d sequence(s) on the %s autopilot", len(seqs), which)
        w0 = time.monotonic()
        vehicle = make_vehicle(sc)
        delay = None if a.embedded_command_delay_ms is None else a.embedded_command_delay_ms * 1e-3
        loop = (
            EmbeddedLoop(sc, vehicle, command_delay_s=delay)
            if which == "embedded"
            else Px4Loop(sc, vehicle, a.px4, a.out, full_rate_log=a.full_rate_log, extra_params=extra)
        )
        try:
            f = fly(loop, sc, seqs, speed=a.speed)
        finally:
            loop.close()
        if which == "px4":
            f.info["ulog"] = loop.ulog()
        f.wall_s = time.monotonic() - w0
        f.save(a.out / f"{which}.npz")
        log.info("%s: %.1f s simulated in %.1f s", which, f.t_s[-1], f.wall_s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
