"""The Earth's magnetic field from the World Magnetic Model (WMM), for simulated magnetometers.

PX4's EKF2 and its preflight checks compare the magnetometer with the field they expect at the
GNSS position (declination for the heading, inclination and strength for the consistency checks),
and PX4 takes that field from the WMM (``src/lib/world_magnetic_model``).  A simulator therefore
serves the WMM field at the vehicle's home: ``earth_field_ned_gauss``.

The spherical-harmonic evaluation is pygeomag's (NOAA's WMM coefficients, shipped with it): WMM-2020
for dates before 2025, WMM-2025 from then on; dates past a model's five-year life are extrapolated
with its secular variation, as receivers do.  Over a towing mission's few hundred metres the field
changes by less than 1e-4 of itself, so one value per vehicle (at its home) suffices.

Units: gauss (1 G = 1e5 nT = 1e-4 T), NED components (north, east, down); angles in degrees.
"""

from __future__ import annotations

import datetime as _dt
import math
from functools import lru_cache

import numpy as np


@lru_cache(maxsize=4)
def _model(cof_file: str):
    from pygeomag import GeoMag

    return GeoMag(coefficients_file=cof_file)


def decimal_year(when: _dt.date | None = None) -> float:
    """``when`` (default: today, UTC) as a decimal year, e.g. 2026-07-02 -> 2026.5."""
    d = when or _dt.datetime.now(_dt.UTC).date()
    start = _dt.date(d.year, 1, 1)
    days = (_dt.date(d.year + 1, 1, 1) - start).days
    return d.year + (d - start).days / days


def earth_field_ned_gauss(lat_deg: float, lon_deg: float, alt_m: float = 0.0, year: float | None = None) -> np.ndarray:
    """WMM main field (3,) NED in gauss at geodetic ``lat_deg``, ``lon_deg`` and ``alt_m`` above the ellipsoid
    (metres; the WMM's height, close enough to MSL for a field that changes ~0.3 %/km), at the decimal ``year``
    (default: today)."""
    y = decimal_year() if year is None else float(year)
    cof = "wmm/WMM_2020.COF" if y < 2025.0 else "wmm/WMM_2025.COF"
    r = _model(cof).calculate(
        glat=float(lat_deg), glon=float(lon_deg), alt=float(alt_m) / 1000.0, time=y, allow_date_outside_lifespan=True
    )
    return np.array([r.x, r.y, r.z]) * 1e-5  # nT -> gauss


def field_angles(field_ned) -> tuple[float, float, float]:
    """(declination deg east of true north, inclination deg below the horizontal, strength) of a NED field."""
    x, y, z = (float(v) for v in field_ned)
    h = math.hypot(x, y)
    return math.degrees(math.atan2(y, x)), math.degrees(math.atan2(z, h)), math.sqrt(h * h + z * z)
