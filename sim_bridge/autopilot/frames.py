"""Frames: the shared world NED frame, each vehicle's LOCAL_NED (origin at its start) and geodetic coordinates
(``towline.geo``'s flat earth); small angle helpers (``Frames``)."""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from towline.geo import geodetic_from_ned, ned_from_geodetic

Array = np.ndarray


def ned_to_geodetic(
    origin_lat_deg: float, origin_lon_deg: float, origin_alt_m: float, ned_m
) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_m AMSL) of a point ``ned_m`` metres from the origin: the
    project's one flat-earth mapping (``towline.geo``), which the agents invert."""
    return geodetic_from_ned(ned_m, (origin_lat_deg, origin_lon_deg, origin_alt_m))


def geodetic_to_ned(
    origin_lat_deg: float, origin_lon_deg: float, origin_alt_m: float, lat_deg: float, lon_deg: float, alt_m: float
) -> Array:
    """Inverse of ``ned_to_geodetic``."""
    return ned_from_geodetic(lat_deg, lon_deg, alt_m, (origin_lat_deg, origin_lon_deg, origin_alt_m))


def quat_to_euler(q) -> tuple[float, float, float]:
    w, x, y, z = (float(v) for v in q)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


MAX_ALT_M = 1e5  # |altitude| a command may ask for: HOME_POSITION / GLOBAL_POSITION_INT carry mm in int32


def geodetic_ok(lat_deg: float, lon_deg: float, alt_m: float) -> bool:
    """A commanded position the telemetry can carry back (degE7 and mm in int32): finite, on the globe."""
    return (math.isfinite(lat_deg) and math.isfinite(lon_deg) and math.isfinite(alt_m) and abs(lat_deg) <= 90.0
            and abs(lon_deg) <= 180.0 and abs(alt_m) <= MAX_ALT_M)  # fmt: skip


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class Frames:
    """EmbeddedAutopilot's frames (a mixin: its state lives in ``EmbeddedAutopilot.__init__``)."""

    # ------------------------------------------------------------------ frames
    def local_ned(self, shared_ned) -> Array:
        return np.asarray(shared_ned, dtype=float) - self.start_ned_m

    def shared_ned(self, local_ned) -> Array:
        return np.asarray(local_ned, dtype=float) + self.start_ned_m

    def geodetic(self, shared_ned) -> tuple[float, float, float]:
        return ned_to_geodetic(*self.origin, shared_ned)

    def _alt_to_z(self, alt: float, frame: int | None) -> float:
        """Shared NED z of an altitude parameter (AMSL, or relative to home for relative frames)."""
        if frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            return self.home_ned_m[2] - alt
        return self.origin[2] - alt
