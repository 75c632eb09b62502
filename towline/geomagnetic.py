"""The Earth's magnetic field from the World Magnetic Model (WMM), for simulated magnetometers.

PX4's EKF2 and its preflight checks compare the magnetometer with the field they expect at the
GNSS position (declination for the heading, inclination and strength for the consistency checks),
and PX4 takes that field from the WMM (``src/lib/world_magnetic_model``).  ``earth_field_ned_gauss`` is the
WMM's field at a place and date.

The spherical-harmonic evaluation is pygeomag's (NOAA's WMM coefficients, shipped with it): WMM-2020
for dates before 2025, WMM-2025 from then on; dates past a model's five-year life are extrapolated
with its secular variation, as receivers do.  Over a towing mission's few hundred metres the field
changes by less than 1e-4 of itself, so one value per vehicle (at its home) suffices.

PX4 does not evaluate the WMM, though: it looks the field up in a table (``geo_magnetic_tables.hpp``), the
WMM sampled every 10 degrees for one date and interpolated bilinearly between the grid's nodes
(``geo_mag_declination.cpp``).  Against today's WMM that table is off by the secular variation since its date
and by its grid: at the default home (52 N, 4.37 E, December 2026) its declination is 2.16 deg, the WMM's 2.63
deg, and EKF2 carries the 0.47 deg into every heading (measured: a payload pod's EKF2 yaw 0.3-0.6 deg off its
ground truth, roll and pitch within 0.05 deg).  PX4's own simulators serve PX4's table, so its heading is the
truth's; ``px4_table_field_ned_gauss`` is that table's field, for a simulator of PX4.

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


# PX4 v1.16's tables (geo_magnetic_tables.hpp): the WMM-2020 for 2024.41257 on a 10-degree grid of latitude
# -90..90 and longitude -180..180, each quantity stored as int16 in units of its largest magnitude on the grid /
# 32767 (declination and inclination in degrees, the total intensity in nT: WMM_*_SCALE_TO_*).  This model
# reproduces the release's declination and inclination tables bit for bit, and its intensity table to one unit
# (2 nT) at most (tests/test_geomagnetic.py, against the tables in the release's binary)
PX4_TABLE_YEAR = 2024.41257
PX4_TABLE_RES_DEG = 10.0
PX4_TABLE_LATS = tuple(range(-90, 91, 10))
PX4_TABLE_LONS = tuple(range(-180, 181, 10))


@lru_cache(maxsize=1)
def px4_tables() -> tuple[tuple[np.ndarray, float], ...]:
    """PX4 v1.16's three tables as (int16 array (19, 37), scale) each: declination (deg per unit), inclination
    (deg per unit), total intensity (nT per unit)."""
    grid = np.array([[field_angles(earth_field_ned_gauss(la, lo, 0.0, PX4_TABLE_YEAR)) for lo in PX4_TABLE_LONS]
                     for la in PX4_TABLE_LATS])  # fmt: skip
    out = []
    for v in (grid[..., 0], grid[..., 1], grid[..., 2] * 1e5):  # deg, deg, nT
        scale = float(np.abs(v).max()) / 32767.0
        out.append((np.round(v / scale).astype(np.int16), scale))
    return tuple(out)


def px4_table_angles(lat_deg: float, lon_deg: float) -> tuple[float, float, float]:
    """(declination deg, inclination deg, strength gauss) as PX4 v1.16 looks them up (``get_table_data``:
    latitude clamped to +-90, longitude wrapped, the cell's SW node clamped one cell inside the grid, bilinear
    between the cell's four nodes, then the table's scale).  PX4 ignores the altitude."""
    res = PX4_TABLE_RES_DEG
    lat = min(max(float(lat_deg), -90.0), 90.0)
    lon = float(lon_deg)
    if lon > 180.0:
        lon -= 360.0
    if lon < -180.0:
        lon += 360.0
    lat0 = min(max(math.floor(lat / res) * res, -90.0), 90.0 - res)
    lon0 = min(max(math.floor(lon / res) * res, -180.0), 180.0 - res)
    i, j = int(round((lat0 + 90.0) / res)), int(round((lon0 + 180.0) / res))
    ls = min(max((lat - lat0) / res, 0.0), 1.0)
    lo = min(max((lon - lon0) / res, 0.0), 1.0)
    out = []
    for table, scale in px4_tables():
        sw, se, nw, ne = (float(table[a, b]) for a, b in ((i, j), (i, j + 1), (i + 1, j), (i + 1, j + 1)))
        south, north = lo * (se - sw) + sw, lo * (ne - nw) + nw
        out.append((ls * (north - south) + south) * scale)
    return out[0], out[1], out[2] * 1e-5  # nT -> gauss


def px4_table_field_ned_gauss(lat_deg: float, lon_deg: float) -> np.ndarray:
    """The field (3,) NED in gauss that PX4 v1.16 expects at ``lat_deg``, ``lon_deg``: its tables' declination,
    inclination and strength (``px4_table_angles``) as a vector, as EKF2 builds it from them
    (``Dcmf(Eulerf(0, -inclination, declination)) * (strength, 0, 0)``)."""
    decl_deg, incl_deg, strength = px4_table_angles(lat_deg, lon_deg)
    d, i = math.radians(decl_deg), math.radians(incl_deg)
    return strength * np.array([math.cos(i) * math.cos(d), math.cos(i) * math.sin(d), math.sin(i)])
