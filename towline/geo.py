"""Shared-origin conversions (DESIGN.md: one world origin per scenario).

Flat-earth (local tangent plane) mapping between geodetic coordinates and NED metres
about the scenario origin: exact enough over the few hundred metres of a towing
mission (the error grows as (distance / Earth radius)^2: 1 cm at 350 m)."""

from __future__ import annotations

import math

import numpy as np

EARTH_RADIUS_M = 6_378_137.0  # WGS-84 equatorial radius


def ned_from_geodetic(lat_deg: float, lon_deg: float, alt_m: float, origin: tuple[float, float, float]) -> np.ndarray:
    """NED metres of a point relative to ``origin = (lat_deg, lon_deg, alt_m)`` (alt up, metres)."""
    lat0, lon0, alt0 = origin
    north = math.radians(lat_deg - lat0) * EARTH_RADIUS_M
    east = math.radians(lon_deg - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
    return np.array([north, east, -(alt_m - alt0)])


def geodetic_from_ned(ned_m, origin: tuple[float, float, float]) -> tuple[float, float, float]:
    """Inverse of ``ned_from_geodetic``: (lat_deg, lon_deg, alt_m)."""
    lat0, lon0, alt0 = origin
    n, e, d = (float(v) for v in ned_m)
    lat = lat0 + math.degrees(n / EARTH_RADIUS_M)
    lon = lon0 + math.degrees(e / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return lat, lon, alt0 - d
