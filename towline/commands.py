"""The GCS -> leaders command contract: a live change of the payload reference.

One signed MAVLink 2 COMMAND_LONG, broadcast once to every leader (followers never bind its
port), carries the new reference and the instant all leaders switch to it together:

    command           MAV_CMD_USER_1 (31010): MAVLink has no standard "payload pose" command;
                      a user command keeps QGroundControl and MAVProxy from acting on it
    target_system     0 (every leader), target_component MAV_COMP_ID_ONBOARD_COMPUTER (191)
    param1..3         the new payload position, NED metres, relative to the start pose (as the
                      scenario's ``reference.position_m``)
    param4..6         the new payload attitude as a rotation vector (axis * angle, rad, NED) from
                      the start attitude (as ``reference.axis`` and ``reference.angle_deg``)
    param7            the activation time on the shared payload-stream clock, seconds (float32:
                      ~1 ms resolution for a run of hours)

Each leader answers with a signed COMMAND_ACK (ACCEPTED, or DENIED with ``result_param2``
naming the reason: see ``DENY_REASONS``) to the sender's address.  Signing and sockets live
above (``agents.command_link``, ``mission.gcs``); this module is the pure contract.  Its port and the leaders'
component id: ``towline.wiring`` (``COMMAND_PORT``, ``ONBOARD_COMPID``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from towline.attitude import axis_angle_to_dcm, axis_angle_to_mrp

REFERENCE_COMMAND = 31010  # MAV_CMD_USER_1
MAX_ANGLE_RAD = math.pi  # a rotation vector longer than pi names the same attitude the short way round
DENY_REASONS = {1: "a field is not finite", 2: "rotation angle above 180 deg", 3: "outside the geofence",
                4: "activation time already past"}  # fmt: skip


@dataclass(frozen=True)
class ReferenceChange:
    """A new reference from ``t_activate_s`` (stream clock) on."""

    t_activate_s: float
    position_m: tuple[float, float, float]
    rotation_vector_rad: tuple[float, float, float]

    def params(self) -> tuple[float, ...]:
        """COMMAND_LONG param1..7."""
        return (*self.position_m, *self.rotation_vector_rad, self.t_activate_s)

    @property
    def angle_rad(self) -> float:
        return float(np.linalg.norm(self.rotation_vector_rad))

    def sigma_R(self) -> tuple[np.ndarray, np.ndarray]:
        """The attitude as MRPs and as a matrix."""
        rv = np.array(self.rotation_vector_rad)
        th = float(np.linalg.norm(rv))
        if th == 0.0:
            return np.zeros(3), np.eye(3)
        return axis_angle_to_mrp(rv / th, th), axis_angle_to_dcm(rv / th, th)

    def as_json(self) -> dict:
        return {"t_activate_s": self.t_activate_s, "position_m": list(self.position_m),
                "rotation_vector_rad": list(self.rotation_vector_rad)}  # fmt: skip


def reference_change_from_params(params, geofence_m: float, now_s: float | None = None) -> ReferenceChange | int:
    """COMMAND_LONG param1..7 -> the change, or the DENY_REASONS code that refuses it.

    ``geofence_m``: the largest position offset accepted; ``now_s``: the receiver's stream clock
    (a change for the past is refused: every leader must switch at the same instant)."""
    p = [float(v) for v in params]
    if len(p) != 7 or not all(math.isfinite(v) for v in p):
        return 1
    change = ReferenceChange(p[6], (p[0], p[1], p[2]), (p[3], p[4], p[5]))
    if change.angle_rad > MAX_ANGLE_RAD + 1e-6:
        return 2
    if float(np.linalg.norm(change.position_m)) > geofence_m:
        return 3
    if now_s is not None and change.t_activate_s < now_s:
        return 4
    return change
