"""The landing planner (agents/liftoff.py, ``LandingPlanner``), checked against geometry it does not compute
itself: the plan is continuous in position and velocity (the velocity fed forward is the position's
derivative) across every phase boundary, every agent has the same phase times, the vehicles never go below
the ground, never pull their cable past its length, keep it slack once released, keep clear of the payload's
disc when they come down, and end where the simulation server stands vehicles for a ground start."""

from __future__ import annotations

import numpy as np
import pytest

from agents.liftoff import (
    CLIMB_SPEED_M_S,
    DISC_MARGIN_M,
    LANDING_PHASES,
    SLACK_FRACTION,
    LandingPlanner,
    hover_formation,
    landing_duration_s,
    landing_height_m,
    landing_phase_times,
    phase_times,
)
from mission.catalog import load_scenario
from sim_bridge.world import ground_start_positions
from towline.payload import E3

SCENARIOS = [
    ("ch5_three_leaders", []),  # the [sitl] section: outward, 10 kg
    ("ch5_three_leaders_6dof", ["cables.lean=inward"]),  # inward: the taut cables end over the payload's disc
    ("ch5_three_leaders_ten_followers", ["agents.n_followers=3"]),
]
DT = 0.005


def _plans(name, overrides, height=3.0, where=(1.0, -0.5, 0.0), yaw=0.4):
    """Every UAV's landing from a payload hanging ``height`` above ``where`` (turned by ``yaw``), each vehicle a
    few centimetres off its formation point (where a mission leaves it), with a mission-like last setpoint."""
    sc = load_scenario(name, overrides, sitl=True)
    f = hover_formation(sc, where, yaw)
    h = landing_height_m(height)
    rng = np.random.default_rng(1)
    plans = []
    for i in range(sc.agents.n_agents):
        start = f.taut_point(i, height) + rng.normal(0.0, 0.05, 3)
        a0 = f.tension_N[i] * f.eta[i] / sc.vehicles.mass_kg + rng.normal(0.0, 0.5, 3)
        plans.append(LandingPlanner(sc, i, start, f, h, a0))
    return sc, f, h, plans


def _sample(plans, t):
    sps = [[p.setpoint(tk) for p in plans] for tk in t]
    pos = np.array([[s.position_m for s in row] for row in sps])  # (T, n, 3)
    vel = np.array([[s.velocity_m_s for s in row] for row in sps])
    acc = np.array([[s.accel_m_s2 for s in row] for row in sps])
    phases = [[s.phase for s in row] for row in sps]
    return pos, vel, acc, phases


@pytest.mark.parametrize(("name", "overrides"), SCENARIOS)
def test_landing_is_continuous_and_in_step(name, overrides):
    sc, f, h, plans = _plans(name, overrides)
    times = landing_phase_times(sc, h)
    assert list(times) == list(LANDING_PHASES)
    assert all(p.times == times and p.duration_s == landing_duration_s(sc, h) for p in plans)
    # the mirror of the lift: the same phase lengths, backwards, after the level phase (the settle's length)
    lift = phase_times(sc, h)
    lengths = [t1 - t0 for t0, t1 in times.values()]
    assert lengths == pytest.approx([lift["settle"][1] - lift["settle"][0]]
                                    + [lift[k][1] - lift[k][0] for k in ("climb", "tension", "taut", "approach",
                                                                           "takeoff")])  # fmt: skip
    t = np.arange(0.0, plans[0].duration_s + DT / 2, DT)
    pos, vel, acc, phases = _sample(plans, t)
    # the same phase at the same time for every vehicle: they stay in step without talking
    assert all(len(set(row)) == 1 for row in phases)
    for i, p in enumerate(plans):
        np.testing.assert_allclose(pos[0, i], p.start_m, atol=1e-12)  # from where the mission left it
        np.testing.assert_allclose(vel[0, i], 0.0, atol=1e-12)
        np.testing.assert_allclose(acc[0, i], p.start_accel_m_s2, atol=1e-12)  # the mission's last setpoint
        # continuous: no step in position or velocity anywhere (a phase boundary included) beyond what the
        # largest speed (< 1 m/s) and acceleration (the cable's feed-forward ramps, < 200 m/s^3 here) allow in DT
        assert np.abs(np.diff(pos[:, i], axis=0)).max() < 1.0 * DT
        assert np.abs(np.diff(vel[:, i], axis=0)).max() < 0.05
        fd = (pos[2:, i] - pos[:-2, i]) / (2 * DT)  # central differences: O(DT^2) off the true derivative
        np.testing.assert_allclose(fd, vel[1:-1, i], atol=5e-3)
        # and at every boundary the two sides agree to the sampling step
        for name_, (t0, _) in times.items():
            if t0 == 0.0:
                continue
            a, b = p.setpoint(t0 - 1e-6), p.setpoint(t0 + 1e-6)
            np.testing.assert_allclose(a.position_m, b.position_m, atol=1e-5, err_msg=name_)
            np.testing.assert_allclose(a.velocity_m_s, b.velocity_m_s, atol=1e-4, err_msg=name_)
        # it ends on the ground where a ground start begins (sim_bridge/server.py's layout), at rest, no load
        end = p.setpoint(p.duration_s + 5.0)
        np.testing.assert_allclose(
            end.position_m, ground_start_positions(f.attach_ground_m, sc.cables.length_m)[i], atol=1e-9
        )
        np.testing.assert_allclose(end.velocity_m_s, 0.0, atol=1e-12)
        np.testing.assert_allclose(end.accel_m_s2, 0.0, atol=1e-12)


@pytest.mark.parametrize(("name", "overrides"), SCENARIOS)
def test_landing_keeps_cables_within_length_and_vehicles_clear(name, overrides):
    sc, f, h, plans = _plans(name, overrides)
    times = landing_phase_times(sc, h)
    t = np.arange(0.0, plans[0].duration_s + DT / 2, DT)
    pos, vel, _, _ = _sample(plans, t)
    l = sc.cables.length_m
    # the payload where the plan has it: the descent's height left above its resting pose, then on the ground
    t0, t1 = times["descend"]
    lift_climb = plans[0].lift.times["climb"]
    left = np.array([h if tk < t0 else (0.0 if tk >= t1 else _climbed(plans[0], lift_climb, t1 - tk))
                     for tk in t])  # fmt: skip
    attach = f.attach_ground_m[None] - left[:, None, None] * E3  # (T, n, 3)
    dist = np.linalg.norm(pos - attach, axis=-1)
    after_level = t >= times["level"][1]
    # never past the cable's length plus the hover stretch lambda / k the vehicle holds it at
    assert dist[after_level].max() <= l + f.stretch_m.max() + 1e-9
    # released: at most the unstretched length; from the slack phase's end on, slack (as the lift's approach)
    assert dist[t >= times["release"][1]].max() <= l + 1e-9
    assert dist[t >= times["slack"][1]].max() <= SLACK_FRACTION * l + 1e-9
    # the descent brings the payload down at most CLIMB_SPEED_M_S, and never up
    desc = (t >= t0) & (t <= t1)
    assert vel[desc][..., 2].max() <= CLIMB_SPEED_M_S + 1e-9 and vel[desc][..., 2].min() >= -1e-12
    # never below the ground (the plane the payload rests on: z = 0 here)
    assert pos[..., 2].max() <= 1e-9
    # clear of the payload: a vehicle coming down to its spot stays DISC_MARGIN_M outside the disc, and while its
    # cable is slack it is over the disc only at least the slack height up (SLACK_FRACTION l cos(cable angle):
    # inward cables end over the disc, and the vehicle moves out at the height the released cable left it)
    centre = f.attach_ground_m.mean(axis=0)
    radial = np.linalg.norm(pos[..., :2] - centre[:2], axis=-1)
    outside = radial >= sc.payload.radius_m + DISC_MARGIN_M
    land = t >= times["land"][0]
    assert outside[land].all()
    slack = t >= times["slack"][1]
    up = -pos[..., 2] + centre[2]
    assert (outside | (up >= 0.5 * SLACK_FRACTION * l * np.cos(np.radians(sc.cables.angle_deg))))[slack].all()
    # and apart from each other throughout
    n = len(plans)
    gaps = [np.linalg.norm(pos[:, i] - pos[:, j], axis=-1).min() for i in range(n) for j in range(i + 1, n)]
    assert min(gaps) >= sc.vehicles.min_separation_m


def _climbed(plan, climb, tau):
    """How far the mirrored lift has climbed ``tau`` seconds into its climb (its vehicle's altitude gain)."""
    lift = plan.lift
    return float(lift.setpoint(climb[0]).position_m[2] - lift.setpoint(climb[0] + tau).position_m[2])


def test_the_descent_height_is_the_same_for_nearby_samples():
    """Two agents reading payload samples a few centimetres apart (2 cm RTK-grade noise, a dropped datagram)
    get the same descent, hence the same phase times; heights round to half a metre, at least one step."""
    for h in (0.3, 1.0, 2.0, 4.96, 5.0, 5.04, 12.3):
        heights = {landing_height_m(h + d) for d in (-0.04, 0.0, 0.04)}
        assert len(heights) == 1
        (x,) = heights
        assert abs(x - h) <= 0.25 or h < 0.5
        assert x >= 0.5


@pytest.mark.parametrize("name", ["ch5_three_leaders", "ch5_three_leaders_6dof", "ch5_three_leaders_ten_followers"])
def test_an_unloaded_vehicle_can_come_down(name):
    """The autopilot's least thrust (MPC_THR_MIN, as the server and mission.px4_sitl set it) is below the vehicle's
    own weight: ch5_three_leaders' 100 N vehicles (1 kg, under 46 N of cable) at PX4's default 12 % could not
    descend once their cables were released -- measured: they hung 0.93 m up on 2.4 N of cable."""
    from sim_bridge.autopilot import thrust_min_fraction

    sc = load_scenario(name, [], sitl=True)
    v = sc.vehicles
    weight = v.mass_kg * sc.payload.gravity_m_s2
    least = thrust_min_fraction(v.mass_kg, v.max_thrust_N, sc.payload.gravity_m_s2) * v.max_thrust_N
    assert least < 0.6 * weight  # half the weight, or PX4's 5 % floor: room to descend at a useful rate


@pytest.mark.parametrize(("name", "overrides"), SCENARIOS)
def test_the_descent_feeds_forward_what_the_payload_needs(name, overrides):
    """Newton on the payload, which the planner does not integrate: while the formation (payload included) comes
    down with acceleration a (the vehicles' own, the position's second derivative), the cables' feed-forward
    (each vehicle's acceleration setpoint less its own a, times its mass) must sum to m_o (g e3 - a) upward --
    the payload's weight less what its descent takes -- and still exert no torque about its CoG."""
    sc, f, h, plans = _plans(name, overrides)
    t0, t1 = landing_phase_times(sc, h)["descend"]
    m, mo, g = sc.vehicles.mass_kg, sc.payload.mass_kg, sc.payload.gravity_m_s2
    for t in np.linspace(t0 + 0.01, t1 - 0.01, 37):
        sps = [p.setpoint(t) for p in plans]
        pos = np.array([s.position_m for s in sps])
        # the formation's acceleration, by central differences of the positions (O(DT^2) off)
        kin = np.array([(p.setpoint(t + DT).position_m - 2 * pos[i] + p.setpoint(t - DT).position_m) / DT**2
                        for i, p in enumerate(plans)])  # fmt: skip
        np.testing.assert_allclose(kin, kin[0][None].repeat(len(plans), 0), atol=1e-3)  # rigidly
        cable = m * (np.array([s.accel_m_s2 for s in sps]) - kin)  # the cable force each vehicle carries
        np.testing.assert_allclose(cable.sum(axis=0), mo * (kin[0] - g * E3), atol=2e-3 * mo * g)
        # the attachment points about the CoG (the formation translates rigidly: the same arms at any height)
        arms = f.attach_ground_m - (f.hover_position_m + sc.scenario.start_altitude_m * E3)
        np.testing.assert_allclose(np.cross(arms, cable).sum(axis=0), 0.0, atol=2e-3 * mo * g)
