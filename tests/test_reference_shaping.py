"""Reference shaping (agents.laws.setup.reference_at, DESIGN.md's optional shaping for SITL): the step made
a minimum-jerk move of the position and a constant-axis turn of the attitude, checked against what those
curves are by definition (end points, the midpoint, the peak speed 15/8 of the mean, one rotation axis)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.laws.setup import reference_at
from mission.catalog import load_scenario
from towline.attitude import antisym_vee, axis_angle_to_dcm, dcm_to_quat, quat_log
from towline.commands import ReferenceChange
from towline.scenario import ScenarioError

T = 6.0
SMOOTH = ["reference.shaping=smooth", f"reference.transition_s={T}"]


def _angle_axis(R):
    phi = quat_log(dcm_to_quat(R))
    return float(np.linalg.norm(phi)), phi / max(np.linalg.norm(phi), 1e-12)


def test_the_default_is_the_thesis_step():
    sc = load_scenario("ch5_three_leaders")
    t0 = sc.reference.step_time_s
    np.testing.assert_allclose(reference_at(sc, t0 - 1e-6).r, 0.0)
    np.testing.assert_allclose(reference_at(sc, t0).r, sc.reference.position_m)


def test_a_smooth_step_moves_from_the_start_to_the_target_in_the_transition_time():
    sc = load_scenario("ch5_three_leaders", SMOOTH)
    t0, target = sc.reference.step_time_s, np.array(sc.reference.position_m)
    axis = np.array(sc.reference.axis) / np.linalg.norm(sc.reference.axis)
    R_target = axis_angle_to_dcm(axis, math.radians(sc.reference.angle_deg))
    start, end, mid = reference_at(sc, t0), reference_at(sc, t0 + T), reference_at(sc, t0 + T / 2)
    np.testing.assert_allclose(start.r, 0.0, atol=1e-12)
    np.testing.assert_allclose(start.R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(end.r, target, atol=1e-12)
    np.testing.assert_allclose(end.R, R_target, atol=1e-12)
    # minimum jerk is symmetric: half way in time is half way in position and in angle, about the target's axis
    np.testing.assert_allclose(mid.r, target / 2, atol=1e-12)
    angle, ax = _angle_axis(mid.R)
    assert angle == pytest.approx(math.radians(sc.reference.angle_deg) / 2, abs=1e-9)
    np.testing.assert_allclose(ax, axis, atol=1e-9)
    # MRPs and matrix describe the same attitude
    from towline.attitude import mrp_to_dcm

    np.testing.assert_allclose(mrp_to_dcm(mid.sigma), mid.R, atol=1e-12)


def test_the_move_is_smooth_and_its_peak_speed_is_that_of_minimum_jerk():
    sc = load_scenario("ch5_three_leaders", SMOOTH)
    t0 = sc.reference.step_time_s
    target = np.array(sc.reference.position_m)
    ts = np.linspace(t0 - 0.5, t0 + T + 0.5, 1401)
    r = np.array([reference_at(sc, t).r for t in ts])
    v = np.linalg.norm(np.diff(r, axis=0), axis=1) / np.diff(ts)
    # s' = 30 u^2 (1 - u)^2 peaks at 15/8 at u = 1/2; the finite difference over 5 ms is within 1e-4 of it
    assert v.max() == pytest.approx(15 / 8 * np.linalg.norm(target) / T, rel=1e-4)
    assert v[0] == 0.0 and v[-1] == 0.0  # at rest before and after
    # no jump anywhere: the largest step between samples is the peak speed times the sample spacing
    assert np.linalg.norm(np.diff(r, axis=0), axis=1).max() <= v.max() * np.diff(ts).max() * (1 + 1e-9)
    # the attitude turns about one axis, monotonically
    angles = [_angle_axis(reference_at(sc, t).R)[0] for t in ts]
    assert np.all(np.diff(angles) >= -1e-12)


def test_a_live_change_starts_from_where_the_reference_is():
    # a GCS change arriving half way through the scenario's step: no jump, it moves on from there
    sc = load_scenario("ch5_three_leaders", SMOOTH)
    t0 = sc.reference.step_time_s
    tc = t0 + T / 2
    change = ReferenceChange(tc, (0.0, 0.0, 0.0), (0.0, 0.0, math.pi / 2))
    before, after = reference_at(sc, tc - 1e-6, [change]), reference_at(sc, tc + 1e-6, [change])
    assert np.linalg.norm(after.r - before.r) < 1e-5
    assert np.linalg.norm(antisym_vee(before.R.T @ after.R)) < 1e-5
    end = reference_at(sc, tc + T, [change])
    np.testing.assert_allclose(end.r, 0.0, atol=1e-12)
    np.testing.assert_allclose(end.R, axis_angle_to_dcm(np.array([0.0, 0.0, 1.0]), math.pi / 2), atol=1e-12)


@pytest.mark.parametrize(("override", "key"), [("reference.shaping=ramp", "reference.shaping"),
                                               ("reference.transition_s=0", "reference.transition_s")])  # fmt: skip
def test_bad_shaping_settings_name_their_key(override, key):
    with pytest.raises(ScenarioError) as err:
        load_scenario("ch5_three_leaders", [override])
    assert key in str(err.value)
