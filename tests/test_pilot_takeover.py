"""The pilot is in charge (issue 16): ``agents.process.failsafe.PilotWatch`` on synthetic mode reports, PX4's
custom_mode names, and the monitor's line for an agent's takeover report.  Runs on real processes are in
tests/test_pilot_takeover_run.py (embedded autopilot) and tests/test_pilot_takeover_px4.py (PX4)."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

from agents.process.failsafe import MODE_CONFIRM_S, PilotWatch, px4_mode_name
from mission.monitor import MonitorState, render
from towline.exit_reason import FROM_OUTSIDE, PLANNED, ExitReason
from towline.wiring import ONBOARD_COMPID


def _custom(main: int, sub: int = 0) -> int:
    return main << 16 | sub << 24  # PX4's encoding (px4_custom_mode.h): main mode bits 16-23, sub 24-31


def test_px4_mode_names_follow_px4s_encoding():
    # the values MAVSDK's offboard start / stop ask for: DO_SET_MODE [129, 6, 0] and [129, 4, 3]
    assert px4_mode_name(_custom(6)) == "OFFBOARD"
    assert px4_mode_name(_custom(4, 3)) == "HOLD"
    assert px4_mode_name(_custom(3)) == "POSCTL"
    assert px4_mode_name(_custom(4, 6)) == "LAND"
    assert px4_mode_name(_custom(9, 2)) == "9/0"  # a main mode PX4 may add later: named by its numbers
    assert px4_mode_name(_custom(4, 9)) == "4/9"


def test_nothing_is_watched_before_the_agent_switches():
    w = PilotWatch()
    for t, mode in ((0.0, "POSCTL"), (1.0, "HOLD"), (50.0, "MANUAL")):  # the vehicle before the agent flies it
        assert not w.observe(t, mode)
    assert w.taken is None


def test_a_switch_away_from_the_agents_confirmed_mode_is_a_takeover_at_once():
    w = PilotWatch()
    w.commanded(10.0, "OFFBOARD")
    assert not w.observe(10.05, "HOLD")  # the heartbeat sent before the switch took effect: not yet confirmed
    assert not w.observe(10.3, "OFFBOARD")  # confirmed
    assert not w.observe(20.0, "OFFBOARD")
    assert w.observe(20.01, "POSCTL")  # the first report of another mode: declared on that report, no delay
    assert (w.taken, w.taken_s) == ("POSCTL", 20.01)
    assert not w.observe(20.02, "POSCTL")  # declared once
    w.commanded(21.0, "OFFBOARD")  # final: nothing the agent does afterwards re-arms the watch
    assert not w.observe(22.0, "OFFBOARD")
    assert w.taken == "POSCTL" and w.expected == "OFFBOARD"


def test_a_switch_before_the_agents_mode_ever_showed_is_a_takeover_after_the_confirm_time():
    w = PilotWatch()
    w.commanded(5.0, "OFFBOARD")
    assert not w.observe(5.0 + MODE_CONFIRM_S - 0.01, "HOLD")  # the vehicle may still be about to show it
    assert w.observe(5.0 + MODE_CONFIRM_S, "HOLD")


def test_the_agents_own_hold_then_a_pilots_switch_is_a_takeover():
    """The stream-loss hold of the autopilot (the agent stops offboard: HOLD): a pilot who switches the vehicle
    on, meanwhile, takes it; before issue 16 the agent took offboard back once the stream returned."""
    w = PilotWatch()
    w.commanded(0.0, "OFFBOARD")
    assert not w.observe(0.1, "OFFBOARD")
    w.commanded(8.0, "HOLD")  # the agent's own switch: its hold
    assert not w.observe(8.02, "OFFBOARD")  # a report from before the switch
    assert not w.observe(8.1, "HOLD")
    assert w.observe(9.0, "ALTCTL")


def test_the_agents_own_switches_are_not_a_takeover():
    w = PilotWatch()
    for t, mode in ((0.0, "OFFBOARD"), (5.0, "HOLD"), (6.0, "OFFBOARD")):
        w.commanded(t, mode)
        assert not w.observe(t + 0.02, mode)
    assert w.taken is None


def test_a_disarmed_vehicle_is_not_watched():
    """After a landing PX4 disarms by itself and may change its mode: nothing flies, nothing to take."""
    w = PilotWatch()
    w.commanded(0.0, "OFFBOARD")
    assert not w.observe(0.1, "OFFBOARD")
    assert not w.observe(30.0, "LAND", armed=False)
    assert w.observe(31.0, "LAND", armed=True)


def test_the_autopilots_failsafe_is_told_from_a_pilots_switch_by_the_report_that_shows_it():
    """PX4 (mavlink's HEARTBEAT and CURRENT_MODE streams, Commander): in a failsafe the HEARTBEAT says
    MAV_STATE_CRITICAL, and CURRENT_MODE's intended mode (the user's intention) stays the agent's while the
    failsafe's mode replaces it; a pilot's switch changes the intention and leaves the state ACTIVE."""
    cases = [  # (failsafe flag, intended mode) of the report that showed the new mode -> by the autopilot?
        ((True, None), True),  # HEARTBEAT, system_status CRITICAL (battery failsafe: LAND)
        ((False, None), False),  # HEARTBEAT, ACTIVE: a pilot's or a ground station's switch
        ((False, "OFFBOARD"), True),  # CURRENT_MODE: the intention still the agent's mode
        ((False, "POSCTL"), False),  # CURRENT_MODE: the intention is the new mode
    ]
    for (failsafe, intended), by_autopilot in cases:
        w = PilotWatch()
        w.commanded(0.0, "OFFBOARD")
        assert not w.observe(0.1, "OFFBOARD")
        assert not w.observe(1.0, "OFFBOARD", failsafe=True)  # the agent's own mode: nothing to tell
        assert w.observe(2.0, "LAND" if by_autopilot else "POSCTL", failsafe=failsafe, intended=intended)
        assert w.by_autopilot is by_autopilot, (failsafe, intended)
        assert not w.observe(3.0, "POSCTL", failsafe=not failsafe)  # final: a later report changes nothing
        assert w.by_autopilot is by_autopilot


def test_an_autopilot_failsafe_is_an_end_from_outside_with_its_own_text():
    text = ExitReason.AUTOPILOT_FAILSAFE.text("the vehicle left OFFBOARD for LAND")
    assert text == "autopilot failsafe: the vehicle left OFFBOARD for LAND"
    assert ExitReason.of(text) is ExitReason.AUTOPILOT_FAILSAFE
    assert ExitReason.AUTOPILOT_FAILSAFE not in PLANNED and ExitReason.AUTOPILOT_FAILSAFE in FROM_OUTSIDE


def test_pilot_took_over_is_an_end_from_outside_not_a_planned_one():
    text = ExitReason.PILOT_TOOK_OVER.text("the vehicle left OFFBOARD for HOLD")
    assert ExitReason.of(text) is ExitReason.PILOT_TOOK_OVER
    assert ExitReason.PILOT_TOOK_OVER not in PLANNED and ExitReason.PILOT_TOOK_OVER in FROM_OUTSIDE


def test_the_monitor_shows_an_agents_takeover_report_once():
    mav = mavlink2.MAVLink(None, srcSystem=2, srcComponent=ONBOARD_COMPID)
    forged = mavlink2.MAVLink(None, srcSystem=2, srcComponent=1)  # not an agent's component
    st = MonitorState()
    text = b"uav 1: pilot took over (HOLD)"
    for _ in range(3):  # the agent repeats it (a lossy radio)
        st.feed_datagram(_parser(), mav.statustext_encode(mavlink2.MAV_SEVERITY_CRITICAL, text).pack(mav), 1.0)
    st.feed_datagram(_parser(), forged.statustext_encode(mavlink2.MAV_SEVERITY_CRITICAL, b"x").pack(forged), 1.0)
    assert st.events == [(2, "uav 1: pilot took over (HOLD)")]
    assert st.unexpected_source == 1
    assert "sysid 2: uav 1: pilot took over (HOLD)" in render(st, 1.0)


def _parser():
    p = mavlink2.MAVLink(None)
    p.robust_parsing = True
    return p
