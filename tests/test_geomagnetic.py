"""The field a simulator of PX4 serves (``towline.geomagnetic``) against PX4 v1.16 itself.

Independent answers:
* the release's binary (``bin/px4`` of the PX4 build the SITL tests fly): its three int16 tables are in it, so the
  tables this model builds from the WMM must be found in it byte for byte;
* the release's own log at the default home (the values ``tests/test_px4_hil.py`` types in from a ULog:
  ``estimator_status.mag_inclination_ref_deg``, ``mag_strength_ref_gs``, and the declination EKF2 saved on
  disarm);
* identities of the lookup (a grid node is its own value, the longitude wraps, the latitude clamps)."""

from __future__ import annotations

import numpy as np
import pytest
from px4_helpers import px4_build
from test_px4_hil import PX4_FIELD_AT_HOME

from towline.geomagnetic import (
    PX4_TABLE_LATS,
    PX4_TABLE_LONS,
    earth_field_ned_gauss,
    field_angles,
    px4_table_angles,
    px4_table_field_ned_gauss,
    px4_tables,
)


def test_the_tables_are_the_releases_own():
    build = px4_build()
    if build is None:
        pytest.skip("no PX4 SITL build (TOWLINE_PX4_BUILD) to read the release's tables from")
    binary = (build / "bin" / "px4").read_bytes()
    (dec, _), (inc, _), (intensity, _) = px4_tables()
    assert dec.shape == inc.shape == intensity.shape == (len(PX4_TABLE_LATS), len(PX4_TABLE_LONS)) == (19, 37)
    # declination and inclination: bit for bit (little-endian int16, row-major as the C arrays)
    assert binary.find(dec.astype("<i2").tobytes()) >= 0
    assert binary.find(inc.astype("<i2").tobytes()) >= 0
    # total intensity: PX4's generator took NOAA's web calculator, ours pygeomag, and a node or two round the other
    # way (measured: one unit, 2 nT of 49,000, at most); the table is found by its row at 50 N, which is exact
    row = intensity[PX4_TABLE_LATS.index(50)].astype("<i2").tobytes()
    at = binary.find(row)
    assert at >= 0
    start = at - PX4_TABLE_LATS.index(50) * 37 * 2
    theirs = np.frombuffer(binary, dtype="<i2", count=19 * 37, offset=start).reshape(19, 37)
    assert np.abs(theirs.astype(int) - intensity.astype(int)).max() <= 1


def test_the_lookup_gives_what_px4_reported_at_home():
    decl, incl, strength = px4_table_angles(52.0, 4.37)
    # PX4 keeps these in float32 (7 significant digits): 1e-5 deg / 1e-7 G is float32's rounding at their sizes
    assert decl == pytest.approx(PX4_FIELD_AT_HOME[0], abs=1e-5)
    assert incl == pytest.approx(PX4_FIELD_AT_HOME[1], abs=1e-4)  # logged with 5 decimals
    assert strength == pytest.approx(PX4_FIELD_AT_HOME[2], abs=1e-7)
    # the vector carries the same three numbers (EKF2's Dcmf(Eulerf(0, -incl, decl)) * (strength, 0, 0))
    assert field_angles(px4_table_field_ned_gauss(52.0, 4.37)) == pytest.approx((decl, incl, strength), abs=1e-12)


def test_the_tables_differ_from_todays_wmm_by_their_age():
    # what the served field is chosen over: the WMM on 2026-12-20 at home is 0.38 deg of declination east of the
    # tables' (secular variation since 2024.4 plus the 10-degree grid); a heading error of that size in EKF2
    d_wmm = field_angles(earth_field_ned_gauss(52.0, 4.37, 0.0, 2026.97))[0]
    assert d_wmm - px4_table_angles(52.0, 4.37)[0] == pytest.approx(0.38, abs=0.02)


def test_lookup_identities():
    (dec, s_dec), (inc, s_inc), (f, s_f) = px4_tables()
    i, j = PX4_TABLE_LATS.index(50), PX4_TABLE_LONS.index(10)
    # on a node: that node's value times the table's scale (the interpolation weights are 0 and 1)
    assert px4_table_angles(50.0, 10.0) == pytest.approx((dec[i, j] * s_dec, inc[i, j] * s_inc, f[i, j] * s_f * 1e-5))
    # the longitude wraps (PX4: lon > 180 -> lon - 360) and the latitude clamps to the poles
    assert px4_table_angles(52.0, 364.37) == pytest.approx(px4_table_angles(52.0, 4.37))
    assert px4_table_angles(95.0, 20.0) == pytest.approx(px4_table_angles(90.0, 20.0))
    # at the north pole the SW node is one cell inside (80 N) and the weight 1 picks the 90 N row
    n90 = PX4_TABLE_LATS.index(90)
    assert px4_table_angles(90.0, 20.0)[1] == pytest.approx(inc[n90, PX4_TABLE_LONS.index(20)] * s_inc)
    # halfway between two nodes along a parallel: their mean
    j0 = PX4_TABLE_LONS.index(0)
    assert px4_table_angles(50.0, 5.0)[0] == pytest.approx(0.5 * (dec[i, j0] + dec[i, j]) * s_dec)
    # every value finite and within its physical range, anywhere
    for lat in np.linspace(-90, 90, 13):
        for lon in np.linspace(-180, 180, 13):
            d, incl, strength = px4_table_angles(lat, lon)
            assert abs(d) <= 180.0 and abs(incl) <= 90.0 and 0.2 < strength < 0.7, (lat, lon)
    for table, _ in px4_tables():
        assert np.abs(table).max() == 32767  # each table's largest node fills int16: the scale is max / 32767
