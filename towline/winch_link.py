"""The chapter 6 winch leader's MAVLink command contract (issue 5): what its agent sends, what its
autopilot accepts, in one place so the two ends cannot drift.

The law (Prop 6-3.1) commands three things each control period; each goes in the closest standard
MAVLink message a stock client (MAVSDK's offboard plugin) already sends:

* the body force ``F_l`` (6-15, world NED, gravity excluded): SET_POSITION_TARGET_LOCAL_NED with the
  acceleration mask (3135, MAVSDK ``set_acceleration_ned``) carrying ``a = F_l / m_l + g e3``, exactly as
  the UAV agents send theirs (DESIGN.md).  PX4 rejects the FORCE bit, so a force is sent as acceleration.
* the body torque ``tau_l`` (6-16, body FRD axes) and the three winch tensions ``lambda_i`` (6-14):
  SET_ACTUATOR_CONTROL_TARGET (#139), the message MAVSDK's ``Offboard.set_actuator_control`` sends, one
  per control group, ``controls`` normalised as the message defines them:

  - group 0 (flight control): ``controls[0:3]`` = roll, pitch, yaw torque = ``tau_l / TORQUE_SCALE_NM``
    in [-1, 1] (MAVLink's standard group-0 mapping: roll, pitch, yaw, throttle, ...); the others 0 (the
    thrust is the acceleration setpoint above, so group 0's throttle is unused).
  - group 1: ``controls[0:3]`` = winch tension ``lambda_i / TENSION_SCALE_N`` in [0, 1] (a single-direction
    actuator, as MAVLink normalises a one-way throttle: a winch pulls, never pushes); the others 0.

  Why not MAV_CMD_DO_WINCH: it commands a line *length* or *rate* (WINCH_ACTIONS: relative length,
  rate control, lock, ...), one COMMAND_LONG with an ACK each, not a 100 Hz stream; the law commands
  *tensions*.  A real winch would need a tension (motor-current / load-cell) loop to realise these; with a
  position-controlled winch the agent would have to send lengths instead (6-14 would become a length law).
  Older PX4 (checked: a 2019-2020 mavlink_receiver.cpp) routes SET_ACTUATOR_CONTROL_TARGET to its
  actuator_controls groups; whether PX4 v1.16, after its control-allocation rework, still does is NOT
  checked here -- on a real vehicle the stream may have to go to a companion-side winch driver instead.
  The scales are part of the contract, like a mixer's.

The winch state comes back (and into the tlog) as two DEBUG_VECT messages: ``WINCH_L`` (the three cable
lengths ``|rho_i|``, m) and ``WINCH_T`` (the three applied tensions, N).  WINCH_STATUS (#9005) would be the
semantic match, but it has no instance field: three winches on one component could not be told apart.

Validation (``decode_actuator_controls``): a NaN/inf control, a control outside its range, or a group other
than 0/1 is dropped whole and the reason returned, so it never reaches the physics.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

TORQUE_SCALE_NM = 100.0  # N m at |control| = 1; the fig 6-10 step peaks at ~46 N m on the payload, less on the body
TENSION_SCALE_N = 500.0  # N at control = 1; fig 6-10 peaks at ~110 N
BODY_MAX_FORCE_N = 400.0  # the leader body's force limit (6-15): fig 6-10's step needs ~150 N, the hover 108 N
GROUP_TORQUE = 0  # MAVLink group 0: roll, pitch, yaw (body FRD torques)
GROUP_WINCH = 1
WINCH_LENGTH_NAME = b"WINCH_L"
WINCH_TENSION_NAME = b"WINCH_T"


def encode_actuator_controls(torque_Nm: Array, tension_N: Array) -> tuple[list[float], list[float]]:
    """The two groups' eight controls each for torque ``torque_Nm`` (3,) N m body FRD and tensions
    ``tension_N`` (3,) N, saturated to the contract's ranges (the agent's safety limit: a winch cannot push,
    and nothing beyond full scale is sent).  Non-finite inputs raise ValueError (never sent)."""
    tau = np.asarray(torque_Nm, dtype=float)
    lam = np.asarray(tension_N, dtype=float)
    if tau.shape != (3,) or lam.shape != (3,) or not (np.all(np.isfinite(tau)) and np.all(np.isfinite(lam))):
        raise ValueError(f"torque and tension must be finite (3,) vectors, got {tau!r}, {lam!r}")
    g0 = [float(v) for v in np.clip(tau / TORQUE_SCALE_NM, -1.0, 1.0)] + [0.0] * 5
    g1 = [float(v) for v in np.clip(lam / TENSION_SCALE_N, 0.0, 1.0)] + [0.0] * 5
    return g0, g1


def decode_actuator_controls(group: int, controls) -> tuple[Array | None, str | None]:
    """One SET_ACTUATOR_CONTROL_TARGET group -> (torque N m (3,) for group 0 / tensions N (3,) for group 1,
    None) or (None, the reason it is dropped: "nonfinite", "range" or "group")."""
    c = [float(v) for v in controls]
    if not all(math.isfinite(v) for v in c):
        return None, "nonfinite"
    if group == GROUP_TORQUE:
        if any(abs(v) > 1.0 for v in c):
            return None, "range"
        return np.array(c[:3]) * TORQUE_SCALE_NM, None
    if group == GROUP_WINCH:
        if any(not 0.0 <= v <= 1.0 for v in c[:3]) or any(abs(v) > 1.0 for v in c[3:]):
            return None, "range"
        return np.array(c[:3]) * TENSION_SCALE_N, None
    return None, "group"
