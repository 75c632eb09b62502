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
