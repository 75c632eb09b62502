"""The embedded autopilot's battery drains with the power drawn and triggers PX4's battery failsafe (issue 19).

Independent answers: the hover power is the vehicle's weight at hover (the truth's thrust) through the documented
power law, the energy a 100 mAh 4S pack holds, PX4's thresholds (BAT_LOW_THR, BAT_CRIT_THR, BAT_EMERGEN_THR) and
actions (COM_LOW_BAT_ACT 3: Return at critical, Land at emergency).
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink
from test_autopilot_navigator import command, sim_factory, take_off  # noqa: F401 - the fixture, shared

from sim_bridge.autopilot.battery import HOVER_W_PER_KG, NOMINAL_CELL_V

R = mavlink


def test_battery_drains_with_hover_power_and_fails_over_to_return_then_land(sim_factory):  # noqa: F811
    sim, client = sim_factory(params={"BAT1_CAPACITY": 100.0})
    ap = sim.ap
    energy_J = 0.1 * 3600.0 * 4 * NOMINAL_CELL_V  # 100 mAh, 4 cells
    assert ap.battery_remaining == 1.0 and abs(ap.battery_voltage() - 4 * 4.05) < 1e-9  # full: BAT1_V_CHARGED
    take_off(sim, client, 2.5)
    r0, t0 = ap.battery_remaining, sim.t
    sim.advance(3.0)
    hover_W = HOVER_W_PER_KG * sim.vehicle.mass_kg  # thrust = weight at hover: (T / mg)^1.5 = 1
    drained = (r0 - ap.battery_remaining) * energy_J
    assert abs(drained - hover_W * (sim.t - t0)) < 0.01 * hover_W * (sim.t - t0)  # hover thrust within 0.7 %
    client.take("BATTERY_STATUS")
    assert command(sim, client, R.MAV_CMD_REQUEST_MESSAGE, R.MAVLINK_MSG_ID_BATTERY_STATUS) == R.MAV_RESULT_ACCEPTED
    bs = client.take("BATTERY_STATUS")[-1]  # sent with the ACK: now
    v_pack = 4 * bs.voltages[0] / 1000.0  # the voltage it reported with that current
    assert abs(bs.current_battery / 100.0 - hover_W / v_pack) < 0.02  # cA and mV rounding, 1 % thrust
    assert abs(bs.battery_remaining - 100 * ap.battery_remaining) <= 1
    step = 0.02
    tol = 1.5 * hover_W * step / energy_J  # one loop step's drain (climbing draws up to 1.5x hover here)
    texts = []
    t_end = sim.t + 60.0
    while ap.nav_state != "AUTO_RTL" and sim.t < t_end:
        sim.advance(step)
        texts += [m.text for m in client.take("STATUSTEXT")]
    assert ap.nav_state == "AUTO_RTL"  # COM_LOW_BAT_ACT 3: Return at BAT_CRIT_THR
    assert ap.param("BAT_CRIT_THR") - tol < ap.battery_remaining < ap.param("BAT_CRIT_THR")
    assert any("Battery low" in t for t in texts) and any("Battery critical" in t for t in texts)
    while ap.nav_state == "AUTO_RTL" and sim.t < t_end:
        sim.advance(step)
    assert ap.nav_state == "AUTO_LAND"  # BAT_EMERGEN_THR: Land where it is
    assert ap.param("BAT_EMERGEN_THR") - tol < ap.battery_remaining < ap.param("BAT_EMERGEN_THR")
    client.take("SYS_STATUS")
    assert command(sim, client, R.MAV_CMD_REQUEST_MESSAGE, R.MAVLINK_MSG_ID_SYS_STATUS) == R.MAV_RESULT_ACCEPTED
    assert abs(client.take("SYS_STATUS")[-1].battery_remaining - 100 * ap.battery_remaining) <= 1


def test_a_battery_failsafe_says_critical_in_the_heartbeat_until_a_commanded_mode_ends_it(sim_factory):  # noqa: F811
    """PX4's HEARTBEAT stream: system_status MAV_STATE_CRITICAL while armed in a failsafe (vehicle_status.failsafe),
    ACTIVE otherwise; a commanded mode change ends the failsafe's mode (the user's takeover).  What an agent reads
    to tell the autopilot's own failsafe from a pilot's switch (agents.process.failsafe.PilotWatch)."""
    sim, client = sim_factory()
    ap = sim.ap
    take_off(sim, client, 2.5)
    client.take("HEARTBEAT")
    sim.advance(1.2)
    assert [m.system_status for m in client.take("HEARTBEAT")][-1] == R.MAV_STATE_ACTIVE
    # a ground station shrinks the pack (PARAM_SET): the energy drawn so far is past BAT_EMERGEN_THR at once
    client.send(R.MAVLink_param_set_message(ap.sysid, 1, b"BAT1_CAPACITY", 1.0, R.MAV_PARAM_TYPE_REAL32))
    sim.advance(0.1)
    assert ap.nav_state == "AUTO_LAND" and ap.armed  # COM_LOW_BAT_ACT 3 at the emergency level: Land
    hb = client.take("HEARTBEAT")  # sent at once on the mode change, and at 1 Hz after
    assert hb and all(m.system_status == R.MAV_STATE_CRITICAL for m in hb), [m.system_status for m in hb]
    assert hb[0].custom_mode == 4 << 16 | 6 << 24  # the report that shows LAND says CRITICAL
    assert command(sim, client, R.MAV_CMD_DO_SET_MODE, 1, 4, 3) == R.MAV_RESULT_ACCEPTED  # a pilot: Hold
    sim.advance(0.1)
    hb = client.take("HEARTBEAT")
    assert ap.nav_state == "AUTO_LOITER" and hb and hb[-1].system_status == R.MAV_STATE_ACTIVE
