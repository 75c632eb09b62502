"""The ground start's lift planner (agents/liftoff.py), checked against geometry and statics it does not
compute itself: the hover formation holds the payload (forces and torques balance), every cable is taut at
its end and slack before the tension phase, vehicles never come closer than the scenario's minimum
separation, the climb is monotone and ends at the hover altitude, and the setpoints are continuous with the
velocity fed forward the derivative of the position."""

from __future__ import annotations

import numpy as np
import pytest

from agents.liftoff import (
    LIFT_PHASES,
    LiftPlanner,
    hover_formation,
    lift_duration_s,
    phase_times,
    reference_clearance_m,
)
from mission.catalog import load_scenario
from sim_bridge.world import ground_start_positions

SCENARIOS = [
    ("ch5_three_leaders", ["scenario.start=ground"]),  # the [sitl] section: outward, 10 kg
    ("ch5_three_leaders_6dof", ["scenario.start=ground"]),  # outward, 2 kg
    ("ch5_three_leaders_6dof", ["scenario.start=ground", "cables.lean=inward", "scenario.start_altitude_m=2"]),
    ("ch5_three_leaders_ten_followers", ["scenario.start=ground", "agents.n_followers=3"]),
]


def _plans(name, overrides):
    sc = load_scenario(name, overrides, sitl=True)
    f = hover_formation(sc)
    starts = ground_start_positions(f.attach_ground_m, sc.cables.length_m)  # the server's layout
    return sc, f, [LiftPlanner(sc, i, starts[i], f) for i in range(sc.agents.n_agents)]


@pytest.mark.parametrize(("name", "overrides"), SCENARIOS)
def test_hover_formation_holds_the_payload(name, overrides):
    sc, f, plans = _plans(name, overrides)
    # the cables' pull on the payload carries its weight and exerts no torque about the CoG (payload level)
    pull = f.tension_N[:, None] * f.eta
    weight = sc.payload.mass_kg * sc.payload.gravity_m_s2
    np.testing.assert_allclose(pull.sum(axis=0), [0.0, 0.0, -weight], atol=1e-9 * weight)
    hover_attach = f.attach_ground_m - sc.scenario.start_altitude_m * np.array([0, 0, 1.0])
    arm = hover_attach - f.hover_position_m
    np.testing.assert_allclose(np.cross(arm, pull).sum(axis=0), 0.0, atol=1e-9 * weight)
    # the cable angle the scenario asks for, and the lean (outward: the UAV outside its attachment point)
    tilt = np.degrees(np.arccos(-f.eta[:, 2]))
    np.testing.assert_allclose(tilt.mean(), sc.cables.angle_deg, atol=5.0)
    radial = np.einsum("ij,ij->i", f.eta[:, :2], arm[:, :2])
    assert np.all(radial > 0) if sc.cables.lean == "outward" else np.all(radial < 0)
    for i, p in enumerate(plans):
        end = p.setpoint(p.duration_s + 1.0)
        assert end.phase == "settle"
        d = end.position_m - hover_attach[i]
        # taut at the hover formation: one cable length plus the hover stretch lambda / k, along eta
        stretch = f.tension_N[i] / sc.cables.stiffness_N_m
        assert np.linalg.norm(d) == pytest.approx(sc.cables.length_m + stretch, rel=1e-9)
        np.testing.assert_allclose(d / np.linalg.norm(d), f.eta[i], atol=1e-9)
        # the acceleration fed forward is the cable's hover pull on the vehicle, divided by its mass
        np.testing.assert_allclose(end.accel_m_s2 * sc.vehicles.mass_kg, pull[i], rtol=1e-9)
        np.testing.assert_allclose(end.velocity_m_s, 0.0)


@pytest.mark.parametrize(("name", "overrides"), SCENARIOS)
def test_cables_stay_slack_until_tensioned_and_vehicles_apart(name, overrides):
    sc, f, plans = _plans(name, overrides)
    times = phase_times(sc)
    t = np.arange(0.0, lift_duration_s(sc) + 0.01, 0.01)
    pos = np.array([[p.setpoint(tk).position_m for p in plans] for tk in t])  # (T, n, 3)
    dist = np.linalg.norm(pos - f.attach_ground_m[None], axis=-1)
    before = t < times["taut"][1] - 1e-9
    assert dist[before].max() <= sc.cables.length_m + 1e-9  # slack (at most just taut) on the ground
    approach = t < times["approach"][1]
    assert dist[approach].max() <= 0.9 * sc.cables.length_m + 1e-9
    # tension: the vehicles hold the cable's length plus the hover stretch, no further
    tens = (t >= times["tension"][0]) & (t < times["climb"][0])
    assert dist[tens].min() >= sc.cables.length_m - 1e-9
    assert dist[tens].max() <= sc.cables.length_m + f.stretch_m.max() + 1e-9
    n = len(plans)
    gaps = [np.linalg.norm(pos[:, i] - pos[:, j], axis=-1).min() for i in range(n) for j in range(i + 1, n)]
    assert min(gaps) >= sc.vehicles.min_separation_m
    # every vehicle stays above the ground and above its own attachment point's plane
    assert pos[..., 2].max() <= 1e-9


@pytest.mark.parametrize(("name", "overrides"), SCENARIOS)
def test_monotone_climb_to_the_hover_altitude_with_consistent_feed_forward(name, overrides):
    sc, f, plans = _plans(name, overrides)
    times = phase_times(sc)
    assert list(times) == list(LIFT_PHASES)
    dt = 0.005
    t = np.arange(0.0, lift_duration_s(sc) + dt / 2, dt)
    for p in plans:
        sps = [p.setpoint(tk) for tk in t]
        pos = np.array([s.position_m for s in sps])
        vel = np.array([s.velocity_m_s for s in sps])
        alt = -pos[:, 2]
        assert np.all(np.diff(alt) >= -1e-12)  # never down, all lift long
        climb = (t >= times["climb"][0]) & (t <= times["climb"][1])
        rise = alt[climb][-1] - alt[climb][0]
        assert rise == pytest.approx(sc.scenario.start_altitude_m, abs=1e-9)
        assert np.diff(alt[climb]).max() / dt <= 0.5 + 1e-6  # at most CLIMB_SPEED_M_S
        # continuous, and the velocity fed forward is the position's derivative (central differences)
        assert np.abs(np.diff(pos, axis=0)).max() < 0.5 * dt * 2
        fd = (pos[2:] - pos[:-2]) / (2 * dt)
        np.testing.assert_allclose(fd, vel[1:-1], atol=5e-3)
        # the same phase at the same time for every vehicle: they stay in step without talking
        assert [s.phase for s in sps] == [plans[0].setpoint(tk).phase for tk in t]


def test_a_vehicle_out_of_reach_of_its_cable_is_refused():
    sc = load_scenario("ch5_three_leaders", ["scenario.start=ground"], sitl=True)
    f = hover_formation(sc)
    far = f.attach_ground_m[1] + np.array([0.0, 0.95 * sc.cables.length_m, 0.0])
    with pytest.raises(ValueError, match="UAV 1 stands 0.95 m from its attachment point"):
        LiftPlanner(sc, 1, far, f)


def test_the_formation_follows_the_payload_where_it_lies():
    """A payload lying elsewhere and turned: the formation moves and turns with it, rigidly."""
    sc = load_scenario("ch5_three_leaders_6dof", ["scenario.start=ground"], sitl=True)
    f0 = hover_formation(sc)
    f1 = hover_formation(sc, (3.0, -2.0, 0.0), np.radians(30.0))
    c, s = np.cos(np.radians(30.0)), np.sin(np.radians(30.0))
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    np.testing.assert_allclose(f1.attach_ground_m, f0.attach_ground_m @ Rz.T + [3.0, -2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(f1.eta, f0.eta @ Rz.T, atol=1e-12)
    np.testing.assert_allclose(f1.hover_position_m, [3.0, -2.0, -sc.scenario.start_altitude_m])


@pytest.mark.parametrize(("altitude", "expect_above"), [(5.0, True), (2.0, False)])
def test_reference_clearance_against_the_rim_sampled(altitude, expect_above):
    """The lowest rim point at the reference pose, against the rim sampled at 3600 points (a 2 m hover put the
    payload on the ground in a run: its reference goes 1 m down and tilts the 1.59 m disc by ~60 deg)."""
    from agents.laws.setup import reference_at
    from towline.payload import rim_points

    sc = load_scenario("ch5_three_leaders_6dof", ["scenario.start=ground", f"scenario.start_altitude_m={altitude}"])
    ref = reference_at(sc, 1e3)
    rim = rim_points(3600, sc.payload.radius_m, np.array(sc.payload.cog_offset_m)) @ ref.R.T
    lowest = altitude - ref.r[2] - rim[:, 2].max()
    assert reference_clearance_m(sc) == pytest.approx(lowest, abs=1e-5)
    assert (lowest > 0.5) == expect_above
