"""What the agent knows of its own vehicle (``VehicleTelemetry``, written by the vehicle link,
``agents.process.vehicle``) and the offboard rules its phases follow; no MAVSDK here."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LINK_TIMEOUT_S = 2.0  # no LOCAL_POSITION_NED for this long (wall seconds, 50 Hz expected): the vehicle link is lost
OFFBOARD_AFTER_SETPOINTS = 5  # streamed before switching to offboard (>= 2 Hz for PX4 by then)


@dataclass(frozen=True)
class PositionVelocity:
    """One LOCAL_POSITION_NED sample: position (3,) m and velocity (3,) m/s in the vehicle's LOCAL_NED (its
    estimator's origin, not the shared one), and ``received_s`` its arrival (``time.monotonic``)."""

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    received_s: float


def position_lost(pv: PositionVelocity | None, now_s: float) -> bool:
    """``pv`` (a sample read once, for a tick) is none, or older than ``LINK_TIMEOUT_S`` at ``now_s``."""
    return pv is None or now_s - pv.received_s > LINK_TIMEOUT_S


@dataclass
class VehicleTelemetry:
    """What the agent reads of its vehicle.  MAVSDK's callback thread writes it, one attribute assignment per
    sample (atomic under the GIL: a position and a velocity always come from the same sample); the async
    subscriptions would wake the event loop for every sample, ~60 times a second."""

    pv: PositionVelocity | None = None
    origin_m: np.ndarray | None = None  # shared-frame NED (3,) of the vehicle's LOCAL_NED origin, once known
    origin_rejected: str | None = None  # a refused --local-origin: the exit reason's text (origin_failure)
    armed: bool | None = None
    in_air: bool | None = None
    heading_deg: float | None = None
    flight_mode: str | None = None  # MAVSDK's FlightMode name ("OFFBOARD", "HOLD", ...)
    attitude: tuple[np.ndarray, np.ndarray] | None = None  # winch leader: (q (4,) FRD -> NED, Omega (3,) rad/s)

    def link_lost(self, now_s: float) -> bool:
        """No position yet, or none for ``LINK_TIMEOUT_S`` at ``now_s`` (``time.monotonic``)."""
        return position_lost(self.pv, now_s)

    def located(self) -> bool:
        """A position and the origin that puts it in the shared frame."""
        return self.pv is not None and self.origin_m is not None
