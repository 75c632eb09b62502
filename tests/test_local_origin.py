"""Where an agent puts its vehicle's local frame in the shared one (agents.process.origin.local_origin).

GPS_GLOBAL_ORIGIN (the vehicle's estimator origin, which LOCAL_POSITION_NED is relative to) carries latitude and
longitude in 1e-7 deg, so the origin an agent derives from it is off by up to half a step (~5.6 mm north, ~3.4 mm
east at 52 deg); towline run passes the exact spawn point instead where it knows it (--local-origin), checked
against the reported origin."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.process.origin import LOCAL_ORIGIN_TOLERANCE_M, local_origin, origin_failure
from towline.geo import EARTH_RADIUS_M, geodetic_from_ned, ned_from_geodetic

ORIGIN = (52.0, 4.37, 0.0)  # the shipped scenarios' shared origin


def _home_as_sent(ned_m) -> np.ndarray:
    """A point as a HOME_POSITION carries it (degE7, mm) and an agent reads it back."""
    lat, lon, alt = geodetic_from_ned(ned_m, ORIGIN)
    return ned_from_geodetic(round(lat * 1e7) / 1e7, round(lon * 1e7) / 1e7, round(alt * 1e3) / 1e3, ORIGIN)


def _half_step_m() -> np.ndarray:
    step = math.radians(1e-7) * EARTH_RADIUS_M
    return 0.5 * np.array([step, step * math.cos(math.radians(ORIGIN[0])), 1e-3])


def test_the_home_position_rounds_a_spawn_point_to_about_a_centimetre():
    """Why the flag exists: over random spawn points the degE7/mm rounding errs by at most half a step per axis
    (1e-9 m: the float arithmetic of the round trip) and, somewhere, by most of it: a 1 m cable's direction
    then carries a bias of up to ~0.4 deg."""
    rng = np.random.default_rng(3)
    pts = rng.uniform(-20.0, 20.0, (400, 3))
    err = np.array([_home_as_sent(p) - p for p in pts])
    assert np.all(np.abs(err) <= _half_step_m() + 1e-9)
    assert np.max(np.abs(err[:, 0])) > 0.9 * _half_step_m()[0]  # not a non-issue: millimetres, every time
    assert np.max(np.linalg.norm(err, axis=1)) > 0.005


def test_without_a_given_origin_the_reported_one_is_used():
    home = np.array([1.0, -2.0, -5.0])
    use, info = local_origin(home, None)
    np.testing.assert_array_equal(use, home)
    assert info == {"source": "GPS_GLOBAL_ORIGIN", "reported_gap_m": 0.0, "origin_m": home.tolist()}


def test_a_given_origin_is_used_exactly_and_its_gap_to_the_home_reported():
    spawn = np.array([2.0834213, 1.2305671, -5.6683912])
    home = _home_as_sent(spawn)
    use, info = local_origin(home, tuple(spawn))
    np.testing.assert_array_equal(use, spawn)  # exactly, not the rounded home
    assert info["source"] == "--local-origin" and info["origin_m"] == spawn.tolist()
    assert info["reported_gap_m"] == pytest.approx(np.linalg.norm(home - spawn), abs=1e-12)
    assert 0.0 < info["reported_gap_m"] <= np.linalg.norm(_half_step_m()) + 1e-9


@pytest.mark.parametrize("offset_m", [0.06, 0.5, 30.0])
def test_an_origin_far_from_the_home_is_refused_with_the_reason(offset_m):
    """A wrong --local-origin (another vehicle's, a typo) would bend every cable direction: refused, and the
    exit reason names the flag, the gap and the allowed gap."""
    spawn = np.array([2.0, 1.0, -5.0])
    use, info = local_origin(spawn + [0.0, offset_m, 0.0], spawn)
    assert use is None
    assert info["reported_gap_m"] == pytest.approx(offset_m)
    msg = origin_failure(info)
    assert "--local-origin" in msg and f"{offset_m:.3f} m" in msg and str(LOCAL_ORIGIN_TOLERANCE_M) in msg


def test_the_tolerance_admits_the_rounding_and_nothing_like_a_vehicle_spacing():
    """0.05 m: over seven times the rounding's worst case, a tenth of the closest spacing the scenarios allow
    (vehicles.min_separation_m 0.5)."""
    assert 7.0 * np.linalg.norm(_half_step_m()) < LOCAL_ORIGIN_TOLERANCE_M <= 0.1 * 0.5


def test_the_loops_cpu_split_is_sampled_and_weighted():
    # Why: the loop times its parts on every CPU_SAMPLE_EVERY-th tick only (a thread CPU clock read is a system
    # call); a timed part is weighted by the sampling so the split still estimates the whole, and an untimed
    # tick reads no clock and changes nothing.
    import time

    from agents.process.options import CPU_PARTS, CPU_SAMPLE_EVERY, AgentStats

    st = AgentStats()
    assert st.charge("laws", None) is None and st.cpu_s == dict.fromkeys(CPU_PARTS, 0.0)
    t0 = time.thread_time()
    x = 0.0
    for i in range(200000):  # burn a few ms of this thread's CPU
        x += i * 1e-9
    t1 = st.charge("laws", t0)
    assert t1 is not None and t1 > t0
    assert abs(st.cpu_s["laws"] - CPU_SAMPLE_EVERY * (t1 - t0)) < 1e-12
